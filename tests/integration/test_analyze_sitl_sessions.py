"""The README's flow through the console scripts: ``companion-sitl landing --camera images|detections
--record REC`` then ``companion analyze REC --out REPORT``.

A session recorded with camera frames holds ``on_frame_detection`` calls whose argument is the
detection record (a JSON object): the analysis once took every object argument for a ``{"b64": ...}``
blob and refused the session (issue 15). Each segment is 8 s of the copter approach at 2x.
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
                          "--duration-s", "8", "--speed", "2", "--json", str(tmp / "landing.json")],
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
    if landed["camera"] == "images":
        assert calls.get("on_frame_detection", 0) > 20
    else:
        assert calls.get("on_detections", 0) > 20
    assert summary["events_identical"]
    assert summary["fixes"].get("accepted", 0) > 10
    assert summary["vpe"]["count"] > 50
    # the landing's truth.csv sits in the recording root: every VPE compared, none wrong
    assert summary["vs_truth"]["compared"] >= summary["vpe"]["count"] - 1
    assert summary["wrong_positions"] == []
    report = (landed["out"] / "report.md").read_text()
    assert "## Fixes and NIS" in report


def test_replay_check_agrees(landed):
    r = subprocess.run([*COMPANION, "replay", str(landed["rec"]), "--check"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
