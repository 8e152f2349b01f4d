"""``companion analyze SESSION`` through the console script, on a session ``companion run``
recorded against the scripted autopilot and camera (10 s of the approach over loopback UDP).

The report's numbers are checked against what the live session said itself (the daemon's final
counters), against an independent reading of the recording (pymavlink on the tlog, JSON on the
core log) and against the truth the test knows (the scripted autopilot's clock and trajectory).
A copy with the truth moved, fewer measurement rows and its core log cut must show the wrong
positions exactly where the truth moved, the dof of the config, the replay no longer identical,
and exit 3; bad sessions exit 2 naming the file and byte.
"""

import json
import shutil
import signal
import subprocess
import time

import numpy as np
import pytest
import yaml
from pymavlink import mavutil
from scipy.stats import chi2

from companion import config
from companion.logs import recording
from sitl.landing import free_port
from tests.scripted import (BOOT_US, LoopbackAutopilot, approach_events, console_script, is_wrong,
                            loopback_config, truth_ned, wait_bound)

FLIGHT_S = 10.0
FIGURES = ("timeline.png", "nav.png", "sigma.png", "nis.png", "fixes.png", "imu.png", "output.png")
# the truth moved north by this much over a window: every VPE there is wrong (the sent sigma
# carries the calibration's 1 % of the range, ~10 m a km out: 30 m was d^2 ~ 9 there)
MOVED_M = 300.0


COMPANION = console_script("companion", "companion")


def analyze(path, out):
    return subprocess.run([*COMPANION, "analyze", str(path), "--out", str(out)], capture_output=True,
                          text=True, timeout=120)


def write_truth(path, start_ns, shift=None):
    """truth.csv: the true IMU point in the output frame on our clock. The scripted autopilot's
    clock (its IMU stamps and its TIMESYNC replies) reads BOOT_US at start_ns on our monotonic
    clock, so approach time t is our start_ns + t; its EKF origin is the touchdown point, about
    which truth_ned is. shift: (usec from, usec to, (3,) m) added there."""
    t = np.arange(0.0, FLIGHT_S + 1.0, 0.005)
    usec = start_ns // 1000 + np.round(t * 1e6).astype(np.int64)
    r = truth_ned(t)
    if shift is not None:
        inside = (usec >= shift[0]) & (usec <= shift[1])
        r[inside] += shift[2]
    with open(path, "w") as f:
        f.write("usec,x_m,y_m,z_m\n")
        for u, p in zip(usec.tolist(), r.tolist(), strict=True):
            f.write(f"{u},{p[0]!r},{p[1]!r},{p[2]!r}\n")


def tlog_messages(folder):
    """Every message of the session's tlog parts, decoded by pymavlink (not by the analyzer)."""
    out = []
    for path in sorted(folder.glob("session-*.tlog")):
        log = mavutil.mavlink_connection(str(path))
        while (msg := log.recv_match()) is not None:
            out.append(msg)
    return out


def core_events(folder):
    return [json.loads(line)["e"] for path in sorted(folder.glob("core-*.jsonl"))
            for line in path.read_text().splitlines() if line.startswith('{"e"')]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A session recorded by `companion run` (0.2 MB parts: the core log and the tlog rotate),
    its truth.csv in the recording root (the session folder's parent), and its analysis."""
    tmp = tmp_path_factory.mktemp("analyze_session")
    mav_port, det_port = free_port(), free_port()
    cfg = loopback_config(tmp, f"udpin:127.0.0.1:{mav_port}", det_port,
                          "output: {rate_hz: 30, frame: ekf_origin}\n"
                          "service: {state_dir: state, log_interval_s: 1.0, status_socket: status.sock}\n"
                          "recording: {dir: rec, max_part_mb: 0.2}")
    proc = subprocess.Popen([*COMPANION, "run", "--config", str(cfg)], stderr=subprocess.PIPE, text=True)
    link = LoopbackAutopilot(mav_port, det_port)
    settings = config.load_service(cfg).settings
    wait_bound(mav_port)  # the daemon is up (its Session built, its kernels loaded): a fixed 1 s was
    # not always enough on a loaded 2-core machine, and the approach's first seconds went unheard
    events = approach_events(np.random.default_rng(7), settings.camera, settings.mount,
                             settings.landmark_map, duration_s=FLIGHT_S)
    link.fly(events)
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=20)
    link.close()
    assert proc.returncode == 0, stderr[-2000:]
    # the daemon's last counters line: logged at its stop, after the recording closed
    counters = json.loads([x for x in stderr.splitlines() if "counters: " in x][-1].split("counters: ", 1)[1])
    root = tmp / "rec"
    folder = recording.session_folder(root)
    write_truth(root / "truth.csv", link.start_ns)
    out = tmp / "report"
    started = time.perf_counter()
    r = analyze(root, out)
    wall_s = time.perf_counter() - started
    assert r.returncode == 0, r.stderr
    return {"root": root, "folder": folder, "start_ns": link.start_ns, "counters": counters, "run": r,
            "out": out, "wall_s": wall_s, "received": link.received,
            "summary": json.loads((out / "summary.json").read_text()),
            "report": (out / "report.md").read_text()}


def test_the_report_agrees_with_the_live_session(recorded):
    r, s, text, counters = recorded["run"], recorded["summary"], recorded["report"], recorded["counters"]
    assert "Traceback" not in r.stderr and f"wrote {recorded['out'] / 'report.md'}" in r.stderr
    # the same code replayed the session: the events it made are those recorded
    assert s["events_identical"] and "identical to the recorded ones" in text
    # the fixes: the report's events and the replayed Session's counters against the live daemon's
    assert s["fixes"]["accepted"] > 50
    for reason, n in s["fixes"].items():
        assert counters[f"fix_{reason}"] == n, reason
        assert f"| {reason} | {n} | {n} |" in text
    for key, value in s["status"]["counters"].items():
        assert counters[key] == value, key
    # what was sent: the tlog read by pymavlink, the live count, what the autopilot received
    messages = tlog_messages(recorded["folder"])
    vpe = [m for m in messages if m.get_type() == "VISION_POSITION_ESTIMATE" and m.get_srcComponent() == 197]
    received = [m for _, m in recorded["received"] if m.get_type() == "VISION_POSITION_ESTIMATE"]
    assert s["vpe"]["count"] == len(vpe) == counters["tx_vision_position_estimate"] >= len(received) > 100
    assert f"{len(vpe)} VISION_POSITION_ESTIMATE from" in text
    # the timeline: the phase changes of the core log, in order
    phases = [(e["old"], e["new"]) for e in core_events(recorded["folder"]) if e["event"] == "phase"]
    assert [(p[1], p[2]) for p in s["phases"]] == phases
    assert ("idle", "approach") in phases and ("approach", "fusing") in phases
    assert "phase approach -> fusing" in text and "| output started |" in text


def test_nis_against_the_chi_square_of_the_fixes_dof(recorded):
    s, text = recorded["summary"], recorded["report"]
    nis = [e["nis"] for e in core_events(recorded["folder"]) if e["event"] == "fix" and e["nis"] is not None]
    assert s["nis"]["dof"] == 6 and s["nis"]["count"] == len(nis)
    assert s["nis"]["median"] == pytest.approx(float(np.median(nis)), rel=1e-12)
    assert s["nis"]["band_95"] == pytest.approx([chi2.ppf(0.025, 6), chi2.ppf(0.975, 6)])
    assert s["nis"]["gate"] == pytest.approx(chi2.ppf(0.999, 6))
    assert f"median **{s['nis']['median']:.2f}**" in text
    # The scripted camera's centroids have 0.3 px of noise, the config says 0.5 px, and the fix
    # noise budget adds the calibration's and the mount's terms to R (docs/photogrammetry.md),
    # which the scripted camera does not have: the NIS is well below a chi2_6 (0.2-0.3 measured;
    # it was 1.9 with the pixel term alone). Above the chi2_6 median, or at zero, would mean the
    # NIS (or its dof) is not what it says.
    assert 0.05 < s["nis"]["median"] < chi2.median(6)


def test_imu_rate_gaps_and_clock_offset(recorded):
    s = recorded["summary"]
    # the script stamps its IMU at exactly k * 5000 us
    assert s["imu"]["message"] == "HIGHRES_IMU" and s["imu"]["rate_hz"] == pytest.approx(200.0, abs=1e-9)
    imu_us = np.array([m.time_usec for m in tlog_messages(recorded["folder"])
                       if m.get_type() == "HIGHRES_IMU"])
    gaps = np.diff(imu_us) > 2 * 5000
    assert len(s["imu"]["gaps"]) == int(gaps.sum()) and s["imu"]["samples"] == len(imu_us)
    # the autopilot's clock reads BOOT_US at start_ns on ours: the offset (remote - local) is known.
    # Replies with a round trip over 10 ms are refused, so an asymmetric path errs by < 5 ms.
    ts = s["timesync"]
    assert ts["converged"] and abs(ts["offset_ns"] - (BOOT_US * 1000 - recorded["start_ns"])) < 5e6


def test_sent_against_the_autopilot_and_truth(recorded):
    s, text = recorded["summary"], recorded["report"]
    vpe = [m for m in tlog_messages(recorded["folder"])
           if m.get_type() == "VISION_POSITION_ESTIMATE" and m.get_srcComponent() == 197]
    # the wrong positions, judged independently: each VPE at its usec against the analytic truth
    t = np.array([(m.usec * 1000 - recorded["start_ns"]) * 1e-9 for m in vpe])
    r_true = truth_ned(t)
    wrong = [k for k, m in enumerate(vpe) if is_wrong(m, r_true[k])]
    assert s["vs_truth"]["compared"] == len(vpe)
    assert len(s["wrong_positions"]) == len(wrong) == s["vs_truth"]["wrong"]
    assert ("**None** among" in text) == (not wrong)
    # the scripted autopilot's GLOBAL_POSITION_INT is the truth, so ours minus its estimate is
    # our error: after convergence the sent sigma is ~1 m or less, so a consistent filter's
    # median horizontal error is well under 3 m
    ap = s["vs_autopilot"]
    assert ap["source"] == "GLOBAL_POSITION_INT about GPS_GLOBAL_ORIGIN"
    assert ap["compared"] >= 0.9 * len(vpe) and ap["horizontal_m"][0] < 3.0


def test_the_figures_are_drawn(recorded):
    from matplotlib.image import imread

    for name in FIGURES:
        path = recorded["out"] / name
        assert path.stat().st_size > 10_000, name
        img = imread(path)[..., :3]
        # not a blank canvas: a real plot has lines and text on a good share of its pixels
        assert (img.min(axis=2) < 0.9).mean() > 0.02 and img.std() > 0.05, name
        assert f"]({name})" in recorded["report"]


def test_analysis_time(recorded):
    # replay of a 10 s session takes < 1 s of CPU; matplotlib's import and the 7 figures ~2 s
    assert recorded["wall_s"] < 20.0, recorded["wall_s"]


@pytest.fixture(scope="module")
def altered(recorded, tmp_path_factory):
    """A copy of the session with 5 measurement rows in its config, its truth moved north by
    MOVED_M over 1 s of its output, and its core log cut inside its last line; analysed."""
    copy = tmp_path_factory.mktemp("altered") / recorded["folder"].name
    shutil.copytree(recorded["folder"], copy)
    cfg_path = copy / "config" / "companion.yaml"
    cfg = yaml.safe_load(cfg_path.read_text())
    cfg["filter"] = {**(cfg.get("filter") or {}), "measurements": 5}
    cfg_path.write_text(yaml.safe_dump(cfg))
    usec = sorted(m.usec for m in tlog_messages(copy) if m.get_type() == "VISION_POSITION_ESTIMATE"
                  and m.get_srcComponent() == 197)
    window = (usec[len(usec) // 2], usec[len(usec) // 2] + 1_000_000)
    write_truth(copy / "truth.csv", recorded["start_ns"], (*window, np.array([MOVED_M, 0.0, 0.0])))
    last = sorted(copy.glob("core-*.jsonl"))[-1]
    data = last.read_bytes()
    last.write_bytes(data[:-7])  # a crash mid-line
    cut_at = data[:-1].rfind(b"\n") + 1
    r = analyze(copy, copy.parent / "report")
    return {"run": r, "window": window, "usec": usec, "last": last, "cut_at": cut_at,
            "summary": json.loads((copy.parent / "report" / "summary.json").read_text()),
            "report": (copy.parent / "report" / "report.md").read_text()}


def test_a_cut_session_is_analysed_to_its_last_record_with_exit_3(altered):
    r = altered["run"]
    assert r.returncode == 3, r.stderr
    assert "Traceback" not in r.stderr
    assert f"truncated at byte {altered['cut_at']} of" in r.stderr and altered["last"].name in r.stderr
    assert altered["summary"]["truncated"]["offset"] == altered["cut_at"]
    assert "**truncated**" in altered["report"]


def test_wrong_positions_where_the_truth_moved_and_the_dof_of_the_config(recorded, altered):
    s = altered["summary"]
    assert s["nis"]["dof"] == 5 and s["nis"]["gate"] == pytest.approx(chi2.ppf(0.999, 5))
    # five rows give other NIS (and so other events) than the six the session ran with
    assert not s["events_identical"] and "First difference: event" in altered["report"]
    # every VPE inside the window is 300 m off against a sigma of ~10 m at most (d^2 > 44.8 by
    # far), those outside are judged as before; the cut core log does not cut what was sent.
    # Truth is interpolated between its 5 ms samples: within 5 ms of the window's edges a VPE is
    # moved only in part, and may or may not be wrong.
    lo, hi = altered["window"]
    moved = {u for u in altered["usec"] if lo + 5000 <= u <= hi - 5000}
    edges = {u for u in altered["usec"] if lo - 5000 < u < hi + 5000} - moved
    before = {w[1] for w in recorded["summary"]["wrong_positions"]}
    wrong = {w[1] for w in s["wrong_positions"]}
    assert len(moved) > 20 and moved <= wrong <= moved | edges | before
    assert f"**{len(s['wrong_positions'])} wrong positions**" in altered["report"]


def test_bad_sessions_exit_2_naming_the_file_and_byte(recorded, tmp_path):
    cases = []
    (tmp_path / "empty").mkdir()
    cases.append((tmp_path / "empty", ["not a recorded session (no core-0000.jsonl)"]))

    corrupt = tmp_path / "corrupt"
    shutil.copytree(recorded["folder"], corrupt)
    first = corrupt / "core-0000.jsonl"
    lines = first.read_bytes().splitlines(keepends=True)
    lines[5] = b"{corrupt\n"
    first.write_bytes(b"".join(lines))
    cases.append((corrupt, [f"{first}: byte {sum(len(x) for x in lines[:5])}: corrupt record"]))

    tlog = tmp_path / "tlog"
    shutil.copytree(recorded["folder"], tlog)
    part = tlog / "session-0000.tlog"
    data = bytearray(part.read_bytes())
    data[8] = 0x00  # the first record's MAVLink start marker
    part.write_bytes(bytes(data))
    cases.append((tlog, [f"{part}: byte 8: not a MAVLink packet"]))

    truth = tmp_path / "truth"
    shutil.copytree(recorded["folder"], truth)
    (truth / "truth.csv").write_text("usec,x_m,y_m,z_m\n1,0,0,0\n2,zero,0,0\n")
    cases.append((truth, [f"{truth / 'truth.csv'}: line 3: not a row of numbers"]))

    for path, needles in cases:
        r = analyze(path, tmp_path / "out")
        assert r.returncode == 2, (path, r.stderr)
        assert "Traceback" not in r.stderr
        for needle in needles:
            assert needle in r.stderr, (needle, r.stderr)
    assert not (tmp_path / "out" / "report.md").exists()
