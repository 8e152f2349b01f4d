"""`companion check` as a process: ready against the scripted autopilot and camera over loopback
UDP (exit 0, the report as JSON, no vision sent, nothing persisted); not ready when nothing talks
(exit 1 with the reasons); a bad config is exit 2 naming the key."""

import json
import subprocess
import sys
import time

import numpy as np
import pytest

from companion import config
from sitl.landing import free_port as free_udp_port
from tests.scripted import LoopbackAutopilot, approach_events, loopback_config, play_realtime

@pytest.fixture(scope="module")
def ready_check(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("check")
    mav_port, det_port = free_udp_port(), free_udp_port()
    cfg = loopback_config(tmp, f"udpin:127.0.0.1:{mav_port}", det_port)
    proc = subprocess.Popen([sys.executable, "-m", "companion", "check", "--config", str(cfg),
                             "--seconds", "4", "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    link = LoopbackAutopilot(mav_port, det_port)
    settings = config.load_service(cfg).settings
    time.sleep(0.8)  # the check's start-up

    def send(kind, payload):
        if proc.poll() is None:
            link.send(kind, payload)

    # GNSS kept for the whole check: the autopilot's solution stays trusted
    events = approach_events(np.random.default_rng(9), settings.camera, settings.mount, settings.landmark_map,
                             duration_s=5.5, gnss_lost_s=100.0, baro_hz=10)
    link.start_ns = time.monotonic_ns()
    play_realtime(events, link.start_ns, send=send, poll=link.poll)
    out, err = proc.communicate(timeout=20)
    link.close()
    return {"rc": proc.returncode, "out": out, "err": err, "received": [m for _, m in link.received],
            "tmp": tmp}


def test_ready_against_the_scripted_autopilot(ready_check):
    assert ready_check["rc"] == 0, ready_check["out"] + ready_check["err"][-2000:]
    r = json.loads(ready_check["out"])
    assert r["ready"] and r["reasons"] == [] and r["warnings"] == []
    assert r["autopilot"]["found"] and (r["autopilot"]["autopilot"], r["autopilot"]["system_id"]) == (3, 1)
    assert r["imu"]["message"] == "HIGHRES_IMU" and 190.0 <= r["imu"]["rate_hz"] <= 200.5
    assert r["timesync"]["converged"] and r["autopilot"]["trusted"]
    # aligned from the autopilot's attitude and realigned while idle: well inside the 10 deg limit
    assert max(r["attitude_vs_autopilot_deg"].values()) < 1.0
    assert r["output"]["frame"] == "ekf_origin" and r["output"]["origin_known"]
    assert r["camera"]["detections"] > 10 and r["baro"]["samples"] > 10


def test_check_sends_no_vision_and_persists_nothing(ready_check):
    kinds = {m.get_type() for m in ready_check["received"]}
    assert "HEARTBEAT" in kinds and "TIMESYNC" in kinds
    assert "VISION_POSITION_ESTIMATE" not in kinds and "VISION_SPEED_ESTIMATE" not in kinds
    assert not (ready_check["tmp"] / "state").exists()
    assert not (ready_check["tmp"] / "status.sock").exists()


def test_not_ready_when_nothing_talks(tmp_path):
    cfg = loopback_config(tmp_path, f"udpin:127.0.0.1:{free_udp_port()}", free_udp_port())
    done = subprocess.run([sys.executable, "-m", "companion", "check", "--config", str(cfg),
                           "--seconds", "1"], capture_output=True, text=True, timeout=30)
    assert done.returncode == 1, done.stderr
    last = done.stdout.strip().splitlines()[-1]
    assert last.startswith("NOT READY: no_autopilot, no_imu, timesync_not_converged"), done.stdout
    assert "autopilot: no HEARTBEAT" in done.stdout


def test_a_bad_config_is_exit_2_naming_the_key(tmp_path):
    cfg = loopback_config(tmp_path, "/dev/ttyS0,123456", free_udp_port())
    done = subprocess.run([sys.executable, "-m", "companion", "check", "--config", str(cfg)],
                          capture_output=True, text=True, timeout=30)
    assert done.returncode == 2 and "mavlink.connection" in done.stderr and str(cfg) in done.stderr
    assert "123456 baud" in done.stderr and done.stdout == ""
