"""``companion analyze SESSION --autopilot-log`` on what PX4's EKF2 itself made of a recorded SITL
flight: the PX4 EKF2 tool (../shared/tools/px4-ekf2, PX4-ECL driven as PX4 v1.12 drives it) runs
on the session, and its output becomes the ULog PX4's logger would have written
(:mod:`tests.px4_ekf2`). The analysis must find what the tool counted itself: every VPE received,
the share fused, none rejected.

Opt-in (a 30 s flight and the EKF2 run, ~1 min): COMPANION_EKF2_TEST=1, with the tool built
(``bash ../shared/tools/px4-ekf2/build.sh``). Measured (20261222, 30 s of the copter approach, GNSS
lost at 15 s, ``--mode switch``): 815 sent, 815 received at 30.0 Hz, EV position fused 82 % of
the samples while vision came (the tool: 669 of 813 at the horizon), 0 % above the test ratio 1,
3 position resets.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.px4_ekf2 import ulog_from_ekf2
from tests.scripted import console_script

TOOL = Path(__file__).resolve().parents[2] / ".." / "shared" / "tools" / "px4-ekf2"
BUILD = Path(os.environ.get("PX4_EKF2_BUILD", Path.home() / ".cache" / "px4-ekf2"))
BINARY = BUILD / "build" / "ecl_consumer"
pytestmark = pytest.mark.skipif(os.environ.get("COMPANION_EKF2_TEST") != "1" or not BINARY.exists(),
                                reason="opt-in: COMPANION_EKF2_TEST=1 and the px4-ekf2 tool built")


def test_ekf2_side_by_side(tmp_path):
    rec = tmp_path / "rec"
    fly = subprocess.run([*console_script("companion-sitl", "sitl"), "landing", "--vehicle", "copter",
                          "--gnss-lost-s", "15", "--duration-s", "30", "--record", str(rec)],
                         capture_output=True, text=True, timeout=300)
    assert fly.returncode == 0, fly.stdout[-2000:]
    events, ekf = tmp_path / "events.csv", tmp_path / "ekf2.csv"
    tool = subprocess.run([sys.executable, str(TOOL / "from_session.py"), str(rec), "--mode", "switch",
                           "--bin", str(BINARY), "--events", str(events), "--ekf-csv", str(ekf),
                           "--json", str(tmp_path / "ekf2.json")], capture_output=True, text=True,
                          timeout=300)
    assert tool.returncode == 0, tool.stderr[-2000:]
    ev = ulog_from_ekf2(events, ekf, tmp_path / "px4.ulg")
    out = tmp_path / "report"
    r = subprocess.run([*console_script("companion", "companion"), "analyze", str(rec), "--out", str(out),
                        "--autopilot-log", str(tmp_path / "px4.ulg")], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    s = json.loads((out / "summary.json").read_text())
    v = s["autopilot_log"]["vision"]
    assert v["received"] == ev == s["vpe"]["count"]
    last = ekf.read_text().splitlines()[-1].split(",")
    names = ekf.read_text().splitlines()[0].split(",")
    row = dict(zip(names, last, strict=True))
    assert int(row["ev_pos_rejected"]) == 0
    checks = {c["name"]: c for c in s["checks"]}
    assert checks["autopilot's innovation test"]["result"] == "pass"
    assert checks["autopilot fused vision"]["result"] == "pass"
    # the share of the output samples with cs_ev_pos while vision came, against the tool's count
    tool_share = int(row["ev_pos_fused"]) / int(row["ev_at_horizon"])
    assert v["fused_fraction"] == pytest.approx(tool_share, abs=0.05)
