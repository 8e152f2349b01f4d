"""Fault-injection row on a real `companion run` (docs/reliability.md): the log disk fills while
the daemon records its session. The disk is made full for the daemon alone: its largest file
size is capped (RLIMIT_FSIZE, set in the child before exec; CPython ignores SIGXFSZ, so a write
past the cap fails with EFBIG "File too large", as a write to a full disk fails with ENOSPC).
The recording must stop with the error logged and counted; navigation and vision go on."""

import json
import resource
import signal
import time

import numpy as np
import pytest

from companion import config, daemon
from sitl.landing import free_port
from tests.scripted import (
    LoopbackAutopilot,
    approach_events,
    fly_while,
    is_wrong,
    logged_counters,
    loopback_config,
    start_daemon,
    statustexts,
    truth_ned,
    wait_bound,
)

# the core log grows ~40 kB/s (200 Hz IMU calls in base64 JSON): full after ~6 s, with the
# output running; the daemon's own log (stderr, a file here) stays far below it
FSIZE_BYTES = 256 * 1024
AFTER_FULL_S = 4.0  # flown on after the recording stopped


def cap_file_size():
    resource.setrlimit(resource.RLIMIT_FSIZE, (FSIZE_BYTES, FSIZE_BYTES))


@pytest.fixture(scope="module")
def disk_full(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("disk_full")
    mav_port, det_port = free_port(), free_port()
    cfg = loopback_config(tmp, f"udpin:127.0.0.1:{mav_port}", det_port,
                          "output: {rate_hz: 30, frame: ekf_origin}\n"
                          "service: {state_dir: state, log_interval_s: 1.0, status_socket: status.sock}\n"
                          "recording: {dir: rec, max_part_mb: 64}")
    settings = config.load_service(cfg).settings
    proc = start_daemon(cfg, tmp / "daemon.log", preexec_fn=cap_file_size)
    link = LoopbackAutopilot(mav_port, det_port)
    st = {"next_poll": 0.0}

    def now_s():
        return (time.monotonic_ns() - link.start_ns) * 1e-9

    def step(t):
        if "full" not in st and now_s() >= st["next_poll"]:
            st["next_poll"] = now_s() + 0.25
            rec = json.loads(daemon.read_status(tmp / "status.sock"))["daemon"]["recording"]
            if rec["failed"] is not None:
                st["full"] = now_s()
        return "full" not in st or now_s() < st["full"] + AFTER_FULL_S

    wait_bound(mav_port)
    wall = time.monotonic()
    events = approach_events(np.random.default_rng(29), settings.camera, settings.mount,
                             settings.landmark_map, duration_s=30.0, gnss_lost_s=30.0)
    fly_while(link, events, step)
    status = json.loads(daemon.read_status(tmp / "status.sock"))
    alive = proc.poll() is None
    proc.send_signal(signal.SIGTERM)
    proc.wait(20)
    link.close()
    return {**st, "received": link.received, "start": link.start_ns, "alive": alive, "rc": proc.returncode,
            "log": (tmp / "daemon.log").read_text(), "status": status, "root": tmp / "rec",
            "wall_s": time.monotonic() - wall}


def test_the_recording_stops_with_the_error_logged_and_counted(disk_full):
    assert "full" in disk_full, disk_full["log"][-2000:]  # the cap was reached while flying
    rec = disk_full["status"]["daemon"]["recording"]
    assert rec["errors"] == 1 and "File too large" in rec["failed"], rec
    log = disk_full["log"]
    assert log.count("recording stopped (navigation goes on)") == 1, log[-3000:]
    assert "File too large" in log
    # nothing grew past the cap (the kernel refused the rest), and the session folder is there
    sizes = [p.stat().st_size for p in disk_full["root"].rglob("*") if p.is_file()]
    assert sizes and max(sizes) <= FSIZE_BYTES


def test_navigation_and_vision_go_on_after_the_disk_is_full(disk_full):
    assert disk_full["alive"], disk_full["log"][-2000:]
    vpe = [((t_ns - disk_full["start"]) * 1e-9, (m.usec * 1000 - disk_full["start"]) * 1e-9, m)
           for t_ns, m in disk_full["received"] if m.get_type() == "VISION_POSITION_ESTIMATE"]
    after = np.array([a for a, _, _ in vpe if a > disk_full["full"]])
    # the 30 Hz output goes on (+- 10 %) for the seconds flown after the failure
    rate = (after.size - 1) / (after[-1] - after[0])
    assert after[-1] - after[0] > AFTER_FULL_S - 1.0 and 27.0 <= rate <= 33.0, (after.size, rate)
    assert not [(a, t) for a, t, m in vpe if is_wrong(m, truth_ned(t)[0])]
    assert disk_full["status"]["output"]["blocked"] is None
    # the STATUSTEXTs are the navigation's own: the recording is the log's business
    texts = [text for _, text in statustexts(disk_full["received"])]
    assert "companion: vision output started" in texts
    assert not any("stopped" in text for text in texts), texts
    assert logged_counters(disk_full["log"]).get("handler_errors", 0) == 0


def test_a_full_disk_stops_cleanly(disk_full):
    # SIGTERM after the failure: the recorder's close must not raise out of its thread
    assert disk_full["rc"] == 0, disk_full["log"][-2000:]
    assert "Traceback" not in disk_full["log"], disk_full["log"][-3000:]
