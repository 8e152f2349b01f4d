"""`companion-sitl landing`, the main job: companion run, the emulated autopilot and the camera as
three processes on loopback UDP, a full approach. Real processes, real sockets."""

import json
import subprocess
import sys

import pytest


def landing(tmp_path, *args):
    out = tmp_path / "landing.json"
    proc = subprocess.run([sys.executable, "-m", "sitl", "landing", "--json", str(out), *args],
                          capture_output=True, text=True, timeout=900)
    return proc, (json.loads(out.read_text()) if out.exists() else None)


# HIGHRES_IMU flies the whole 45 s approach; RAW_IMU (the other decoding path) its first 20 s,
# which is where the hand-over, convergence and the first fixes from 1000 m are (the suite's
# wall time: CI has 2 cores)
@pytest.mark.parametrize("imu, segment, flown_s", [("highres", (), 45.0),
                                                   ("raw", ("--start-s", "0", "--duration-s", "20"), 20.0)])
def test_plane_lands_on_vision(tmp_path, imu, segment, flown_s):
    proc, r = landing(tmp_path, "--vehicle", "plane", "--imu", imu, "--seed", "3", *segment)
    assert proc.returncode == 0, proc.stdout + proc.stderr[-3000:]
    assert r["daemon_exit_code"] == 0 and r["wrong_positions"] == 0 and r["mavlink1_frames"] == 0
    # 30 Hz +- 10 % on the simulated clock (the daemon's output runs on the autopilot's IMU time)
    assert 27.0 <= r["vpe_rate_hz"] <= 33.0, r
    assert r["vse_count"] == r["vpe_count"]
    # vision from the first seconds (fixes from 1000 m; the output once the filter converged and
    # TIMESYNC too, ~5 s in) to the end
    assert r["first_vpe_range_m"] > 800.0 and r["vpe_count"] > 0.8 * 30 * (flown_s - 5.0)
    # Bounds from the simulator's Monte Carlo on this approach with pixel-covariance fixes:
    # position sigma < 0.1 m after the first seconds, attitude < 0.05 deg; the RMS over the whole
    # approach includes the first seconds of convergence from the 5 m hand-over.
    assert r["pos_err_rms_m"] < 2.0 and r["att_err_rms_deg"] < 0.5
    assert r["attitude_beyond_10deg"] == 0
    assert r["fixes_accepted"] > 0.7 * 10 * (flown_s - 3.0)  # 10 Hz frames from alignment (~3 s) on
    # every VPE's usec is its state's time on the daemon's clock (mapped through TIMESYNC): the
    # positions are compared with truth at it (none wrong, above); "off" counts those that arrived
    # more than 100 ms after it (a backlog of a loaded machine) or ahead of it: at most 0.5 %
    assert r["vpe_usec_off"] <= 0.005 * r["vpe_count"], r["vpe_usec_off"]
    # the daemon asks TIMESYNC at 5 Hz until its window of 15 replies is full, not only until 5
    # are in (then 1 Hz: a line through 1 s of samples, extrapolated over 1 s gaps, was tens of ms
    # off): 15 within 4 s of its first request (a loaded machine's refused replies only add more)
    asked = r["timesync_requests_s"]
    assert sum(t < asked[0] + 4.0 for t in asked) >= 15, asked[:20]
    texts = [s["text"] for s in r["statustext"]]
    assert any("fusing" in t for t in texts), texts  # what the daemon said reached the autopilot


def test_landing_refuses_a_segment_outside_the_approach(tmp_path):
    proc, r = landing(tmp_path, "--start-s", "60")  # the fixed-wing approach lasts 45 s
    assert proc.returncode == 2 and r is None
    assert "start_s must be in [0, 44.5]" in proc.stderr, proc.stderr
    proc, _ = landing(tmp_path, "--fault", "occlude=X@3")
    assert proc.returncode == 2 and "needs a landmark" in proc.stderr, proc.stderr
