"""`companion status` as a process against a real `companion run` process fed by the scripted
autopilot and camera over loopback UDP: the daemon's state and counters as JSON from its Unix
socket; exit 2 once nothing listens."""

import json
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion import config
from sitl.landing import free_port as free_udp_port
from tests.scripted import approach_events, autopilot_packer, play_realtime, timesync_reply

FLIGHT_S = 8.0


def companion(*args):
    return subprocess.run([sys.executable, "-m", "companion", *args], capture_output=True, text=True,
                          timeout=30)


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("status")
    mav_port, det_port = free_udp_port(), free_udp_port()
    cfg = tmp / "companion.yaml"
    cfg.write_text(f"""
mavlink: {{connection: "udpin:127.0.0.1:{mav_port}"}}
camera: {{detections: "udpin:127.0.0.1:{det_port}", mount: {{rpy_deg: [0, -2, 0], r_cb_b_m: [0.5, 0, 0.1]}}}}
touchdown: {{lat_deg: 55.0, lon_deg: 37.0, h_m: 150.0}}
imu: {{gyro_noise_dph_rthz: 10.0, gyro_bias_dph: 5.0, accel_noise_mps2_rthz: 5.0e-4, accel_bias_mps2: 0.02}}
service: {{state_dir: state, status_socket: run/status.sock}}
""")
    proc = subprocess.Popen([sys.executable, "-m", "companion", "run", "--config", str(cfg)],
                            stderr=subprocess.PIPE, text=True)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    det = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ap, ground = autopilot_packer(), mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    settings = config.load_service(cfg).settings
    time.sleep(1.0)  # the daemon's start-up
    start = time.monotonic_ns()
    early = []

    def poll():
        try:
            data = sock.recv(65536)
        except BlockingIOError:
            return False
        for msg in ground.parse_buffer(data) or []:
            reply = timesync_reply(ap, msg, start)
            if reply is not None:
                sock.sendto(reply, ("127.0.0.1", mav_port))
        return True

    def send(kind, payload):
        if kind == "mavlink":
            sock.sendto(payload.pack(ap), ("127.0.0.1", mav_port))
        else:
            det.sendto(json.dumps({"time_usec": payload[0], "uv_px": payload[1].tolist()}).encode(),
                       ("127.0.0.1", det_port))

    def ask_early():  # while flying: a process that does not block the scripted autopilot
        early.append(subprocess.Popen([sys.executable, "-m", "companion", "status", "--config", str(cfg)],
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))

    events = approach_events(np.random.default_rng(5), settings.camera, settings.mount, settings.landmark_map,
                             duration_s=FLIGHT_S, baro_hz=10)
    play_realtime(events, start, send=send, poll=poll, hooks=[(2.0, ask_early)])
    late = companion("status", "--socket", str(tmp / "run" / "status.sock"))
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=20)
    early_out, early_err = early[0].communicate(timeout=30)
    after = companion("status", "--config", str(cfg))
    sock.close()
    det.close()
    return {"late": late, "early": (early[0].returncode, early_out, early_err), "after": after,
            "rc": proc.returncode, "stderr": stderr, "socket": tmp / "run" / "status.sock"}


def test_status_while_flying(flight):
    late = flight["late"]
    assert late.returncode == 0, late.stderr + flight["stderr"][-2000:]
    st = json.loads(late.stdout)
    assert st["phase"] == "fusing" and st["aligned"] and st["autopilot"]["system_id"] == 1
    assert st["imu"]["message"] == "HIGHRES_IMU"
    # the scripted autopilot paces 200 Hz in real time; on its clock the window holds what
    # arrived: loopback may lose a datagram under load, never gain one
    assert 190.0 <= st["imu"]["rate_hz"] <= 200.5, st["imu"]
    assert st["timesync"]["converged"] and st["fixes"]["accepted"] > 20
    assert st["output"]["blocked"] is None and st["output"]["sent"] > 0
    # 6-row fixes are coming: the camera holds the height, the barometer waits for them to end
    assert st["baro"]["samples"] > 50 and not st["baro"]["aiding"] and st["baro"]["offset_m"] is not None
    assert st["messages"]["heartbeat"] >= FLIGHT_S - 1 and st["reset_counter"] == 0
    assert st["daemon"]["link"] == "udpin" and st["daemon"]["uptime_s"] > FLIGHT_S


def test_status_early_through_the_config(flight):
    rc, out, err = flight["early"]
    assert rc == 0, err
    st = json.loads(out)
    assert st["phase"] in ("approach", "fusing") and st["imu"]["samples"] > 0


def test_no_daemon_is_exit_2_with_a_clear_message(flight):
    assert flight["rc"] == 0 and "Traceback" not in flight["stderr"]
    assert not flight["socket"].exists()  # removed at a clean stop
    after = flight["after"]
    assert after.returncode == 2 and after.stdout == ""
    assert "nothing listens on" in after.stderr and str(flight["socket"]) in after.stderr
