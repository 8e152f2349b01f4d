"""`companion run` as a real process on loopback, against a scripted autopilot and camera paced in
real time: vision at the configured rate, no wrong position, bad input survived, clean stop."""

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
from tests.scripted import BOOT_US, approach_events, autopilot_packer, is_wrong, truth_ned

FLIGHT_S = 14.0


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("daemon")
    mav_port, det_port = free_udp_port(), free_udp_port()
    cfg = tmp / "companion.yaml"
    cfg.write_text(f"""
mavlink: {{connection: "udpin:127.0.0.1:{mav_port}"}}
camera: {{detections: "udpin:127.0.0.1:{det_port}", mount: {{rpy_deg: [0, -2, 0], r_cb_b_m: [0.5, 0, 0.1]}}}}
touchdown: {{lat_deg: 55.0, lon_deg: 37.0, h_m: 150.0}}
imu: {{gyro_noise_dph_rthz: 10.0, gyro_bias_dph: 5.0, accel_noise_mps2_rthz: 5.0e-4, accel_bias_mps2: 0.02}}
output: {{rate_hz: 30, frame: ekf_origin}}
service: {{state_dir: state, log_interval_s: 1.0, status_socket: status.sock}}
""")
    proc = subprocess.Popen([sys.executable, "-m", "companion", "run", "--config", str(cfg)],
                            stderr=subprocess.PIPE, text=True)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    det = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ap, ground = autopilot_packer(), mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    settings = config.load_service(cfg).settings
    received = []  # (monotonic ns at arrival, message)
    time.sleep(1.0)  # the daemon's start-up
    start = time.monotonic_ns()
    rng = np.random.default_rng(3)
    events = approach_events(rng, settings.camera, settings.mount, settings.landmark_map, duration_s=FLIGHT_S)
    bad_sent = False
    for t, kind, payload in events:
        while time.monotonic_ns() - start < t * 1e9:
            try:
                data = sock.recv(65536)
            except BlockingIOError:
                time.sleep(0.0005)
                continue
            for msg in ground.parse_buffer(data) or []:
                received.append((time.monotonic_ns(), msg))
                if msg.get_type() == "TIMESYNC" and msg.tc1 == 0:  # answer on the autopilot's clock
                    remote_ns = BOOT_US * 1000 + time.monotonic_ns() - start
                    sock.sendto(ap.timesync_encode(remote_ns, msg.ts1).pack(ap), ("127.0.0.1", mav_port))
        if kind == "mavlink":
            sock.sendto(payload.pack(ap), ("127.0.0.1", mav_port))
        else:
            time_usec, uv = payload
            det.sendto(json.dumps({"time_usec": time_usec, "uv_px": uv.tolist()}).encode(),
                       ("127.0.0.1", det_port))
        if t >= 8.0 and not bad_sent:  # bad input mid-approach, once
            bad_sent = True
            sock.sendto(b"\xfd\x09garbage, not MAVLink" * 3, ("127.0.0.1", mav_port))
            det.sendto(b"{not json", ("127.0.0.1", det_port))
            det.sendto(b'{"time_usec": 1, "uv_px": [[1, 2]]}', ("127.0.0.1", det_port))
    alive = proc.poll() is None
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=20)
    sock.close()
    det.close()
    return {"received": received, "start": start, "alive": alive, "rc": proc.returncode,
            "stderr": stderr, "state": tmp / "state"}


def test_daemon_survives_and_stops_cleanly(flight):
    assert flight["alive"], flight["stderr"][-2000:]
    assert flight["rc"] == 0, flight["stderr"][-2000:]
    assert "Traceback" not in flight["stderr"]
    assert (flight["state"] / "reset_counter").read_text().strip() == "0"
    last = [line for line in flight["stderr"].splitlines() if "counters:" in line][-1]
    counters = json.loads(last.split("counters: ", 1)[1])
    assert counters["bad_data"] >= 1 and counters["detections_malformed"] == 2


def test_heartbeat_and_stream_requests(flight):
    kinds = [m.get_type() for _, m in flight["received"]]
    assert kinds.count("HEARTBEAT") >= FLIGHT_S - 2
    hb = next(m for _, m in flight["received"] if m.get_type() == "HEARTBEAT")
    assert (hb.type, hb.autopilot, hb.get_srcSystem(), hb.get_srcComponent()) == (18, 8, 1, 197)
    asked = {int(m.param1) for _, m in flight["received"]
             if m.get_type() == "COMMAND_LONG" and m.command == 511}
    assert mavlink.MAVLINK_MSG_ID_HIGHRES_IMU in asked


def test_vision_at_the_configured_rate_and_never_wrong(flight):
    vpe = [(t, m) for t, m in flight["received"] if m.get_type() == "VISION_POSITION_ESTIMATE"]
    assert vpe, flight["stderr"][-2000:]
    arrivals = np.array([t for t, _ in vpe]) * 1e-9
    window = arrivals[arrivals > arrivals[-1] - 4.0]
    rate = (window.size - 1) / (window[-1] - window[0])
    assert 27.0 <= rate <= 33.0, rate  # 30 Hz +- 10 %
    # usec is on the daemon's monotonic clock (shared with ours): the state time on our timeline
    for _, m in vpe:
        t_state = (m.usec * 1000 - flight["start"]) * 1e-9
        assert not is_wrong(m, truth_ned(t_state)[0]), (t_state, m)
