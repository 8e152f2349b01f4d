"""Faults on the SITL loopback, one per test: ``companion-sitl landing`` (detections mode) flies a
segment of the fixed-wing approach with ``--fault``; the daemon is a real ``companion run``
process. None may crash the daemon or send a wrong position (Mahalanobis distance of the sent
position under its sent covariance above chi2_3(1 - 1e-9) = 44.8).

Timeline of every segment (simulated seconds): the daemon aligns from the autopilot's GNSS at
~3-4 s, converges on the first fixes and sends vision; GNSS is lost at 5 s (later where the test
needs it back); the fault comes at FAULT_S, when vision has flowed for a few seconds."""

import json
import subprocess
import sys

import numpy as np

from sitl import landing

FAULT_S = 8.0


def fly(tmp_path, *args, duration_s=16.0, seed=4):
    """One segment from the start of the approach. RAW_IMU (an ArduPilot build without
    HIGHRES_IMU): with HIGHRES_IMU the daemon, started seconds before the autopilot, asks for
    RAW_IMU first and then HIGHRES_IMU, gets both at 200 Hz, and its fixes were gated from the
    first second of fusion in 5 of 9 runs (see the issue-6 report); the faults here are not
    about the IMU message (test_landing flies both)."""
    out = tmp_path / "landing.json"
    proc = subprocess.run([sys.executable, "-m", "sitl", "landing", "--json", str(out), "--start-s", "0",
                           "--duration-s", str(duration_s), "--seed", str(seed), "--imu", "raw", *args],
                          capture_output=True, text=True, timeout=300)
    assert out.exists(), proc.stderr[-3000:]
    return proc, json.loads(out.read_text())


def series(r):
    return {k: np.array(v) for k, v in r["vpe_series"].items()}


def ran_cleanly(proc, r):
    """The daemon ran to the end and stopped cleanly, nothing crashed."""
    tail = "".join(r.get("daemon_log_tail") or [])[-3000:]
    assert r["daemon_alive_at_end"] and r["daemon_exit_code"] == 0, tail
    assert r["autopilot_exit_code"] == 0 and r["camera_exit_code"] == 0, proc.stderr[-2000:]
    assert "Traceback" not in tail and r["daemon_counters"].get("handler_errors", 0) == 0, tail


def survived(proc, r):
    """Nothing wrong was sent, before or after the fault."""
    assert r["wrong_positions"] == 0, (r["wrong_positions"], proc.stdout)
    assert r["mavlink1_frames"] == 0 and r["attitude_beyond_10deg"] == 0


def vision_again(s, t0, span_s=2.0):
    """Vision back after the fault: at least half the 30 Hz in the span from t0 (a fix refused
    now and then may hold the output for a few ticks: the point is that it comes back)."""
    back = s["t_s"][(s["t_s"] > t0) & (s["t_s"] <= t0 + span_s)]
    assert back.size >= 0.5 * 30 * span_s, f"vision after the fault: {back.size} VPE from {t0} s"


def vision_before_the_fault(r, s, t0=FAULT_S, span_s=2.0):
    """The precondition of every fault: vision flowed right before t0 at 30 Hz (+- 20 %: the
    span is short) and nothing wrong was sent before it."""
    before = s["t_s"][(s["t_s"] > t0 - span_s) & (s["t_s"] <= t0)]
    wrong = int((s["d2"][s["t_s"] <= t0] > 44.8).sum()) if s["t_s"].size else 0
    assert before.size >= 0.8 * 30 * span_s and not wrong, (
        f"daemon, nominal approach before the fault: {before.size} VPE in the {span_s:g} s before it, "
        f"{wrong} wrong positions before it, fixes {r['fixes_accepted']} accepted / {r['rejected']}")
    return before


def expect(ok, what):
    assert ok, f"daemon: {what}"


def statustext(r, word, t0, t1):
    return [s for s in r["statustext"] if word in s["text"] and t0 <= s["t_s"] <= t1]


def test_camera_stops_the_daemon_coasts_on_and_says_so(tmp_path):
    """Given vision flowing, when the camera stops at FAULT_S, then the daemon goes on sending its
    coasting solution (the SINS on the biases the filter learnt) with a growing covariance, as long
    as that stays within output.pos_sd_limit_m (the shipped config sets no time limit: the
    landmarks leave the view near touchdown), and says that it coasts."""
    proc, r = fly(tmp_path, "--fault", f"camera-stop@{FAULT_S:g}")
    s = series(r)
    ran_cleanly(proc, r)
    vision_before_the_fault(r, s)
    survived(proc, r)
    last_fix = FAULT_S - 0.1  # the last frame's capture (10 Hz)
    after = s["t_s"] > FAULT_S
    coasting = s["t_s"][after]
    # it coasted to the segment's end (16 s) at the output rate (10 % for the link and the stop)
    assert coasting.size > 0.9 * 30 * (16.0 - 0.5 - FAULT_S) and coasting.max() > 16.0 - 0.5, coasting[-3:]
    # the covariance grew while coasting: the largest position sigma sent at the end of the coast
    # is above the one at the camera's stop by at least what 8 s of a consumer MEMS adds in
    # quadrature (the accelerometer bias sigma alone: 0.5 * 5e-3 * 9.8 * 64 = 1.6 m) to a sigma
    # that 900 m out is mostly the calibration's floor (1 % of the range: measured 9.7 -> 13.5 m)
    sd_stop = s["sd_m"][~after][-1]
    sd_end = s["sd_m"][after][-1]
    assert sd_end**2 - sd_stop**2 > 1.6**2, (sd_stop, sd_end)
    # and it said so once the last fix was COAST_SAY_S (1 s) old (+ an output period and the link)
    said = statustext(r, "coasting", last_fix + 0.9, last_fix + 2.0)
    expect(said, "a STATUSTEXT saying the output coasts within 2 s of the last fix")


def test_spurious_landmark_is_refused(tmp_path):
    """Given vision flowing, when R's detection is a distractor 28 m away for 3 s, then those
    fixes are refused (no wrong position), and vision resumes once R is seen again."""
    proc, r = fly(tmp_path, "--fault", f"spurious=R@{FAULT_S:g}:3")
    s = series(r)
    ran_cleanly(proc, r)
    vision_before_the_fault(r, s)
    survived(proc, r)
    rejected = sum(r["rejected"].get(k, 0) for k in ("gated", "no_consistent_solution", "rejected_streak"))
    assert rejected >= 25, r["rejected"]  # 30 frames carried the distractor
    vision_again(s, FAULT_S + 3.0 + 2.0)


def test_occluded_landmark_gives_no_fix_and_no_wrong_position(tmp_path):
    """Given vision flowing, when G is occluded for 3 s (null in the detections), then the daemon
    counts the frames as landmark_missing, sends nothing wrong, and fuses again once G is back."""
    proc, r = fly(tmp_path, "--fault", f"occlude=G@{FAULT_S:g}:3")
    s = series(r)
    ran_cleanly(proc, r)
    vision_before_the_fault(r, s)
    survived(proc, r)
    assert r["camera"]["with_null"] >= 30, r["camera"]  # the camera sent the frames, with a null
    vision_again(s, FAULT_S + 3.0 + 2.0)
    counted = r["rejected"].get("landmark_missing", 0)
    expect(counted >= 28, f"frames with a null entry counted as landmark_missing (got {counted} of 30; "
                           f"detections_malformed {r['daemon_counters'].get('detections_malformed', 0)})")


def test_autopilot_reboot_resets_the_filter_and_bumps_reset_counter(tmp_path):
    """Given vision flowing, when the autopilot reboots at FAULT_S (its clock back to 0, streams
    at their defaults, a new EKF origin; silent for 1 s), then the daemon resets its filter,
    re-asks for the IMU, re-aligns (GNSS is still there: lost at 13 s), and sends vision again
    with reset_counter bumped, stamped on its own clock."""
    proc, r = fly(tmp_path, "--gnss-lost-s", "13", "--fault", f"reboot@{FAULT_S:g}:1", duration_s=18.0)
    s = series(r)
    ran_cleanly(proc, r)
    vision_before_the_fault(r, s)
    survived(proc, r)
    assert r["reboots_s"] == [FAULT_S]
    counter = s["reset_counter"][s["t_s"] <= FAULT_S][-1]
    assert (s["reset_counter"][s["t_s"] <= FAULT_S] == counter).all()
    assert statustext(r, "reset", FAULT_S, FAULT_S + 3.0), r["statustext"]
    assert r["daemon_counters"].get("resets", 0) == 1, r["daemon_counters"]
    after = s["t_s"] > FAULT_S + 1.0
    # everything sent after the reboot carries the bumped counter (the autopilot's EKF origin
    # moved: without the bump the autopilot would take the new frame for a jump)
    assert (s["reset_counter"][after] == (counter + 1) % 256).all(), np.unique(s["reset_counter"][after])
    # the streams came back at their rate: the IMU was asked for again after the reboot
    imu_acks = [a for a in r["acks"] if a[0] in ("HIGHRES_IMU", "RAW_IMU")]
    n_after = s["t_s"][after & (s["t_s"] < FAULT_S + 8.0)].size
    expect(n_after >= 30, f"vision again within 7 s of the reboot (got {n_after} VPE; fixes "
                           f"{r['rejected']}; IMU requests acked {len(imu_acks)}): after the clock goes "
                           "back, forget the IMU rate measured before it (it re-aligns at once on the "
                           "2 Hz trickle) and ask for the streams again")
    off = int(s["usec_off"][after].sum())
    expect(off == 0, f"{off} VPE after the reboot stamped with a stale TIMESYNC offset (their usec is "
                      "not the state's time on the daemon's clock): restart TimeSync when the "
                      "autopilot's clock goes back")


def test_imu_stops_vision_stops_and_resumes(tmp_path):
    """Given vision flowing, when the IMU messages stop for 2 s (the rest of the stream goes on),
    then no vision goes out on a frozen state, and it comes back after the IMU does."""
    proc, r = fly(tmp_path, "--fault", f"imu-stop@{FAULT_S:g}:2")
    s = series(r)
    ran_cleanly(proc, r)
    vision_before_the_fault(r, s)
    survived(proc, r)
    # one output period (33 ms) after the last sample, plus the link: nothing until the IMU is back
    during = s["t_s"][(s["t_s"] > FAULT_S + 0.1) & (s["t_s"] < FAULT_S + 2.0)]
    assert during.size == 0, during
    assert r["vpe_usec_off"] == 0
    back = s["t_s"][(s["t_s"] > FAULT_S + 4.0) & (s["t_s"] <= FAULT_S + 6.0)]
    expect(back.size >= 30, f"vision again within 4 s of the IMU's return (got {back.size} VPE in the 2 s "
                             f"from {FAULT_S + 4.0:g} s; fixes {r['rejected']}): after a 2 s IMU gap the "
                             "filter must take fixes again (its covariance has grown over the gap)")


def test_garbage_on_the_link_is_counted_and_survived(tmp_path):
    """Given vision flowing, when 50 datagrams a second of garbage (random bytes, bad-CRC and
    truncated frames, junk before a frame, MAVLink 1 with a bad CRC) share the link for 6 s, then
    the daemon counts them as bad data and keeps sending vision at its rate."""
    proc, r = fly(tmp_path, "--fault", f"garbage@{FAULT_S:g}:6")
    s = series(r)
    ran_cleanly(proc, r)
    vision_before_the_fault(r, s)
    survived(proc, r)
    assert r["garbage_sent"] >= 290, r["garbage_sent"]
    # most datagrams hold at least one bad byte run (kind 3's frame is whole: it parses)
    assert r["daemon_counters"].get("bad_data", 0) >= 0.5 * r["garbage_sent"], r["daemon_counters"]
    during = s["t_s"][(s["t_s"] > FAULT_S + 1.0) & (s["t_s"] <= FAULT_S + 6.0)]
    assert during.size >= 0.9 * 30 * 5.0, during.size  # 30 Hz - 10 % through the garbage


def test_bad_config_at_start_exits_naming_the_key(tmp_path):
    """The landing's own config with one bad value: the daemon stops at start, exit 2, naming the
    key and the file, without a traceback."""
    cfg = landing.service_config(tmp_path, landing.free_port(), landing.free_port(), "consumer-mems")
    cfg.write_text(cfg.read_text().replace("rate_hz: 30", "rate_hz: -30"))
    proc = subprocess.run([sys.executable, "-m", "companion", "run", "--config", str(cfg)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert "output.rate_hz" in proc.stderr and str(cfg) in proc.stderr, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
