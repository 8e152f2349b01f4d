"""`companion-sitl soak`, short: one daemon, approach segments back to back (images first), the
totals and the JSON it writes. The 30-minute soak is a command (docs/reliability.md), not a test."""

import json
import subprocess
import sys


def test_a_short_soak_flies_back_to_back_and_reports(tmp_path):
    out = tmp_path / "soak.json"
    proc = subprocess.run([sys.executable, "-m", "sitl", "soak", "--minutes", "0.2", "--segment-s", "12",
                           "--seed", "3", "--json", str(out)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr[-3000:]
    r = json.loads(out.read_text())
    assert set(r) >= {"approaches", "faults", "wrong_positions", "restarts", "rss_start_mb", "rss_end_mb",
                      "peak_rss_mb", "cpu_pct"}
    # 0.2 min: the first 12 s segment (~17 s with its start) ends past it, so one approach here
    # (two on a faster machine)
    assert r["approaches"] >= 1 and r["wrong_positions"] == 0 and r["detail"]["failed_approaches"] == 0
    assert r["detail"]["vpe"] > 0.8 * 30 * 7 * r["approaches"]  # from ~5 s (TIMESYNC, convergence) on
    # the daemon's memory is a figure, not a test: here only that it was read and is sane
    assert 20.0 < r["rss_start_mb"] <= r["peak_rss_mb"] < 1000.0 and 0.0 < r["cpu_pct"] < 200.0
    assert "approach 1: images" in proc.stdout and "companion-sitl soak:" in proc.stdout
