"""`companion run` as a real process on loopback, against a scripted autopilot and camera paced in
real time: vision at the configured rate, no wrong position, bad input survived, clean stop."""

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion import config
from sitl.landing import free_port as free_udp_port
from tests.scripted import LoopbackAutopilot, approach_events, is_wrong, loopback_config, truth_ned

FLIGHT_S = 14.0


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("daemon")
    mav_port, det_port = free_udp_port(), free_udp_port()
    cfg = loopback_config(tmp, f"udpin:127.0.0.1:{mav_port}", det_port,
                          "output: {rate_hz: 30, frame: ekf_origin}\n"
                          "service: {state_dir: state, log_interval_s: 1.0, status_socket: status.sock}")
    proc = subprocess.Popen([sys.executable, "-m", "companion", "run", "--config", str(cfg)],
                            stderr=subprocess.PIPE, text=True)
    link = LoopbackAutopilot(mav_port, det_port)
    settings = config.load_service(cfg).settings
    time.sleep(1.0)  # the daemon's start-up

    def bad_input():  # mid-approach, once
        link.sock.sendto(b"\xfd\x09garbage, not MAVLink" * 3, link.mav)
        link.det.sendto(b"{not json", link.det_addr)
        link.det.sendto(b'{"time_usec": 1, "uv_px": [[1, 2]]}', link.det_addr)

    events = approach_events(np.random.default_rng(3), settings.camera, settings.mount,
                             settings.landmark_map, duration_s=FLIGHT_S)
    link.fly(events, hooks=[(8.0, bad_input)])
    alive = proc.poll() is None
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=20)
    link.close()
    return {"received": link.received, "start": link.start_ns, "alive": alive, "rc": proc.returncode,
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
