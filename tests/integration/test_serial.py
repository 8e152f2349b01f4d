"""`companion run` on a serial device: a pseudo-terminal pair stands in for the autopilot's UART.
The daemon (a process) opens the slave side raw at the configured baud; the test, on the master
side, is the scripted autopilot: it hears our HEARTBEAT there, streams HEARTBEAT, IMU and the rest,
and gets stream requests and vision back. Closing the master (the cable pulled) is survived."""

import json
import os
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


def companion_status(path):
    done = subprocess.run([sys.executable, "-m", "companion", "status", "--socket", str(path)],
                          capture_output=True, text=True, timeout=30)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("serial")
    master, slave = os.openpty()
    os.set_blocking(master, False)
    det_port = free_udp_port()
    cfg = tmp / "companion.yaml"
    cfg.write_text(f"""
mavlink: {{connection: "{os.ttyname(slave)},921600"}}
camera: {{detections: "udpin:127.0.0.1:{det_port}", mount: {{rpy_deg: [0, -2, 0], r_cb_b_m: [0.5, 0, 0.1]}}}}
touchdown: {{lat_deg: 55.0, lon_deg: 37.0, h_m: 150.0}}
imu: {{gyro_noise_dph_rthz: 10.0, gyro_bias_dph: 5.0, accel_noise_mps2_rthz: 5.0e-4, accel_bias_mps2: 0.02}}
service: {{state_dir: state, status_socket: status.sock}}
""")
    proc = subprocess.Popen([sys.executable, "-m", "companion", "run", "--config", str(cfg)],
                            stderr=subprocess.PIPE, text=True)
    det = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ap, ground = autopilot_packer(), mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    settings = config.load_service(cfg).settings
    received = []
    start = time.monotonic_ns()

    def poll():
        try:
            data = os.read(master, 65536)
        except BlockingIOError:
            return False
        for msg in ground.parse_buffer(data) or []:
            received.append(msg)
            reply = timesync_reply(ap, msg, start)
            if reply is not None:
                os.write(master, reply)
        return True

    # before anything is written: the daemon must have the line raw (no echo, no CR/LF mangling)
    deadline = time.monotonic() + 10.0
    while not any(m.get_type() == "HEARTBEAT" for m in received) and time.monotonic() < deadline:
        if not poll():
            time.sleep(0.01)
    heard_first = [m.get_type() for m in received]
    start = time.monotonic_ns()

    def send(kind, payload):
        if kind == "mavlink":
            os.write(master, payload.pack(ap))
        else:
            det.sendto(json.dumps({"time_usec": payload[0], "uv_px": payload[1].tolist()}).encode(),
                       ("127.0.0.1", det_port))

    events = approach_events(np.random.default_rng(11), settings.camera, settings.mount,
                             settings.landmark_map, duration_s=FLIGHT_S)
    play_realtime(events, start, send=send, poll=poll)
    status = companion_status(tmp / "status.sock")
    os.close(master)  # the cable pulled: the daemon's reads fail, it retries every second
    time.sleep(2.5)
    alive = proc.poll() is None
    after = companion_status(tmp / "status.sock") if alive else None
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=20)
    os.close(slave)
    det.close()
    return {"heard_first": heard_first, "received": received, "status": status, "after": after,
            "alive": alive, "rc": proc.returncode, "stderr": stderr}


def test_our_heartbeat_on_the_serial_line(flight):
    assert "HEARTBEAT" in flight["heard_first"], flight["stderr"][-2000:]
    hb = next(m for m in flight["received"] if m.get_type() == "HEARTBEAT")
    assert (hb.type, hb.autopilot, hb.get_srcComponent()) == (18, 8, 197)


def test_the_daemon_reacts_to_the_scripted_autopilot(flight):
    kinds = [m.get_type() for m in flight["received"]]
    texts = [m.text for m in flight["received"] if m.get_type() == "STATUSTEXT"]
    assert any("autopilot 3 type 1 on system 1" in t for t in texts), texts
    asked = {int(m.param1) for m in flight["received"] if m.get_type() == "COMMAND_LONG" and m.command == 511}
    assert mavlink.MAVLINK_MSG_ID_HIGHRES_IMU in asked
    assert kinds.count("VISION_POSITION_ESTIMATE") > 30 * 2  # fusing for the last seconds, at 30 Hz
    st = flight["status"]
    assert st["daemon"]["link"] == "serial" and st["phase"] == "fusing" and st["bad_data"] == 0
    assert 190.0 <= st["imu"]["rate_hz"] <= 200.5  # as in test_status: nothing gained, little lost


def test_a_pulled_cable_is_survived(flight):
    assert flight["alive"], flight["stderr"][-2000:]
    assert flight["after"]["daemon"]["counters"]["link_errors"] >= 1
    assert flight["rc"] == 0 and "Traceback" not in flight["stderr"]
