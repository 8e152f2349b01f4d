"""companion-sitl campaign, the fixed-seed subset CI keeps (issue 19 item 7): two landings over the
randomised world (sitl/world.py), each flown in process with the shipped defaults, through the
command line; the JSON has the issue's keys and no wrong position was sent. Availability is
reported, not asserted (the filter work that makes the world available is separate)."""

import json
import subprocess
import sys
import time

from tests.scripted import console_script

KEYS = ("runs", "availability_median", "availability_min", "pos_err_rms_m_median", "pos_err_last_m_median",
        "wrong_positions", "stopped_runs", "resets", "per_run")
RUN_KEYS = ("world_seed", "world", "availability", "pos_err_rms_m", "pos_err_last_m", "wrong_positions",
            "resets", "adaptation", "stopped", "vpe_count", "fixes", "wall_s")
SEED = 101


def test_fixed_seed_campaign(tmp_path):
    out = tmp_path / "campaign.json"
    t0 = time.monotonic()
    proc = subprocess.run([*console_script("companion-sitl", "sitl"), "campaign", "--runs", "2", "--world", "random",
                           "--seed", str(SEED), "--profile", "fixed-wing", "--workers", "2", "--json", str(out)],
                          capture_output=True, text=True, timeout=300)
    wall = time.monotonic() - t0
    print(proc.stdout[-3000:], proc.stderr[-2000:], f"wall {wall:.1f} s", file=sys.stderr)
    result = json.loads(out.read_text())
    for key in KEYS:
        assert key in result, key
    assert result["runs"] == 2 and len(result["per_run"]) == 2
    assert [r["world_seed"] for r in result["per_run"]] == [SEED, SEED + 1]
    assert result["failed_runs"] == 0, [r.get("traceback") for r in result["per_run"]]
    for run in result["per_run"]:
        for key in RUN_KEYS:
            assert key in run, key
        assert run["frame_errors"] == 0, run["frame_error_text"]  # no exception out of the detector
    assert result["wrong_positions"] == 0, [(r["world_seed"], r["wrong_positions"]) for r in result["per_run"]]
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "availability median" in proc.stdout
