"""`companion status` as a process against a real `companion run` process fed by the scripted
autopilot and camera over loopback UDP: the daemon's state and counters as JSON from its Unix
socket; exit 2 once nothing listens."""

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from companion import config
from sitl.landing import free_port as free_udp_port
from tests.scripted import LoopbackAutopilot, approach_events, loopback_config

FLIGHT_S = 8.0


def companion(*args):
    return subprocess.run([sys.executable, "-m", "companion", *args], capture_output=True, text=True,
                          timeout=30)


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("status")
    mav_port, det_port = free_udp_port(), free_udp_port()
    cfg = loopback_config(tmp, f"udpin:127.0.0.1:{mav_port}", det_port,
                          "service: {state_dir: state, status_socket: run/status.sock}")
    proc = subprocess.Popen([sys.executable, "-m", "companion", "run", "--config", str(cfg)],
                            stderr=subprocess.PIPE, text=True)
    link = LoopbackAutopilot(mav_port, det_port)
    settings = config.load_service(cfg).settings
    time.sleep(1.0)  # the daemon's start-up
    early = []

    def ask_early():  # while flying: a process that does not block the scripted autopilot
        early.append(subprocess.Popen([sys.executable, "-m", "companion", "status", "--config", str(cfg)],
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))

    events = approach_events(np.random.default_rng(5), settings.camera, settings.mount, settings.landmark_map,
                             duration_s=FLIGHT_S, baro_hz=10)
    link.fly(events, hooks=[(2.0, ask_early)])
    late = companion("status", "--socket", str(tmp / "run" / "status.sock"))
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=20)
    early_out, early_err = early[0].communicate(timeout=30)
    after = companion("status", "--config", str(cfg))
    link.close()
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
    assert st["timesync"]["converged"] and st["fixes"]["accepted"] > 20, json.dumps(st)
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
