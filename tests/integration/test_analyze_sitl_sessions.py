"""The README's flow through the console scripts: ``companion-sitl landing --camera images|detections
--record REC`` then ``companion analyze REC --out REPORT``.

A session recorded with camera frames holds ``on_frame_detection`` calls whose argument is the
detection record (a JSON object): the analysis once took every object argument for a ``{"b64": ...}``
blob and refused the session (issue 15). Each segment is 6 s of the copter approach (at 1x: at 2x
a loaded machine skips frames); the images one is analysed again with the autopilot's DataFlash
log of the same flight beside it.
"""

import json
import subprocess

import pytest

from tests.scripted import console_script

COMPANION = console_script("companion", "companion")
SITL = console_script("companion-sitl", "sitl")


@pytest.fixture(scope="module", params=["images", "detections"])
def landed(request, tmp_path_factory):
    tmp = tmp_path_factory.mktemp(f"sitl_{request.param}")
    rec = tmp / "rec"
    fly = subprocess.run([*SITL, "landing", "--camera", request.param, "--record", str(rec),
                          "--vehicle", "copter", "--duration-s", "6", "--json", str(tmp / "landing.json")],
                         capture_output=True, text=True, timeout=90)
    assert fly.returncode == 0, fly.stdout[-2000:] + fly.stderr[-2000:]
    out = tmp / "report"
    r = subprocess.run([*COMPANION, "analyze", str(rec), "--out", str(out)], capture_output=True,
                       text=True, timeout=90)
    return {"camera": request.param, "rec": rec, "run": r, "out": out,
            "landing": json.loads((tmp / "landing.json").read_text())}


def test_a_sitl_session_is_analysed(landed):
    r = landed["run"]
    assert r.returncode == 0, r.stderr
    summary = json.loads((landed["out"] / "summary.json").read_text())
    calls = summary["calls_by_kind"]
    # (a loaded machine renders fewer frames: 19 in 6 s at a load of 10 on 2 cores)
    if landed["camera"] == "images":
        assert calls.get("on_frame_detection", 0) > 5
    else:
        assert calls.get("on_detections", 0) > 5
    assert summary["events_identical"]
    assert summary["fixes"].get("accepted", 0) > 3
    assert summary["vpe"]["count"] > 10
    # the landing's truth.csv sits in the recording root: every VPE compared, none wrong
    assert summary["vs_truth"]["compared"] >= summary["vpe"]["count"] - 1
    assert summary["wrong_positions"] == []
    report = (landed["out"] / "report.md").read_text()
    assert "## Fixes and NIS" in report
    assert report.splitlines()[2].startswith("## Verdict: ")
    checks = {c["name"]: c for c in summary["checks"]}
    assert checks["wrong positions"]["result"] == "pass" and checks["fixes accepted"]["result"] == "pass"
    # the IMU of the tlog against the autopilot's attitude, judged against the recorded imu:
    assert "against the autopilot's attitude" in checks["gyro bias"]["value"]
    assert "## The IMU characterised (the autopilot's IMU messages in the tlog)" in report


def test_the_readme_flow_replays_the_frames_session(landed):
    """record -> replay -> analyze: the replay of the frames session gives the recorded outputs."""
    if landed["camera"] != "images":
        pytest.skip("the frames session is the one that was refused")
    r = subprocess.run([*COMPANION, "replay", str(landed["rec"]), "--check"], capture_output=True,
                       text=True, timeout=90)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert " 0 differ" in r.stdout


def _autopilot_dataflash(path, folder):
    """The DataFlash log an ArduPilot would have written of this flight: a VISP record for each
    VPE we sent, stamped on its boot clock 3 ms after the VPE reached the tlog (the boot clock
    there: the last HIGHRES_IMU's time_usec, advanced by the receive time since); EKF3's
    position test ratio 2 (rejected) for every fifth; an IMU at 50 Hz (read_log needs one).
    Returns the path, the VPE count and the first VPE's receive time (unix s)."""
    from pymavlink import mavutil

    from companion import mavlink_io
    from tests.unit.test_readers import df_fmt_records, df_record, write_dataflash

    boot, first, imu = [], None, None
    for part in sorted(folder.glob("session-*.tlog")):
        log = mavutil.mavlink_connection(str(part))
        while (m := log.recv_match(type=["VISION_POSITION_ESTIMATE", "HIGHRES_IMU"])) is not None:
            if m.get_type() == "HIGHRES_IMU" and m.get_srcComponent() != mavlink_io.COMPONENT_ID:
                imu = (m.time_usec, m._timestamp)
            elif m.get_type() == "VISION_POSITION_ESTIMATE" and imu is not None:
                boot.append(imu[0] + round((m._timestamp - imu[1]) * 1e6) + 3000)
                first = m._timestamp if first is None else first
    recs = df_fmt_records() + [df_record("MSG", boot[0] - 2_000_000, "ArduCopter V4.5.0 (test)")]
    for t_us in range(boot[0] - 2_000_000, boot[-1] + 20_000, 20_000):
        recs.append(df_record("IMU", t_us, 0, 0.0, 0.0, 0.0, 0.0, 0.0, -9.8))
    for k, t_us in enumerate(boot):
        recs.append(df_record("VISP", t_us, t_us, t_us, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.2, 0.05, 0, 0))
        recs.append(df_record("XKF4", t_us + 1000, 0, 0.1, 2.0 if k % 5 == 0 else 0.3, 0.2, 0.1))
    return write_dataflash(path, recs), len(boot), first


def test_the_autopilots_log_side_by_side_on_the_sessions_clock(landed, tmp_path):
    if landed["camera"] != "images":
        pytest.skip("one camera is enough")
    folder = next(landed["rec"].glob("2*"))
    bin_path, sent, first_rx = _autopilot_dataflash(tmp_path / "ap.bin", folder)
    out = tmp_path / "report"
    r = subprocess.run([*COMPANION, "analyze", str(landed["rec"]), "--out", str(out), "--autopilot-log",
                        str(bin_path), "--csv"], capture_output=True, text=True, timeout=90)
    assert r.returncode == 0, r.stderr
    s = json.loads((out / "summary.json").read_text())
    v = s["autopilot_log"]["vision"]
    assert v["received"] == sent == s["vpe"]["count"]
    # on the session's clock (s from its start), through TIMESYNC: 3 ms after the first VPE left
    header = json.loads((folder / "core-0000.jsonl").read_text().splitlines()[0])["h"]
    # (to 20 ms: the TIMESYNC's accuracy and the tlog's stamping on a loaded machine; a wrong
    # clock is seconds off)
    assert v["t_first"] == pytest.approx(first_rx - header["unix_ns"] * 1e-9 + 0.003, abs=0.02)
    checks = {c["name"]: c for c in s["checks"]}
    assert checks["vision received by the autopilot"]["result"] == "pass"
    tr = checks["autopilot's innovation test"]
    # every fifth from the first; the last XKF4 (1 ms after the last VISP) is outside the span
    rejected = ((sent - 2) // 5 + 1) / (sent - 1)
    assert tr["value"].startswith(f"{100 * rejected:.0f} % above 1")
    assert tr["result"] == ("attention" if rejected <= 0.3 else "fail")
    assert s["verdict"] in ("attention", "fail")
    text = (out / "report.md").read_text()
    assert "## The autopilot's side (ap.bin)" in text and (out / "vision.png").exists()
    # --csv: what was sent and what the autopilot received, row for row
    assert len((out / "csv" / "sent.csv").read_text().splitlines()) == 1 + sent
    assert len((out / "csv" / "vision_received.csv").read_text().splitlines()) == 1 + sent
    assert (out / "csv" / "nav.csv").read_text().startswith("t_s,imu_t_s,lat_deg,lon_deg,h_m,")
