"""The landing through a real MAVLink router: MAVProxy from PyPI between the emulated autopilot
and ``companion run`` (``mavproxy.py --master=udpin:... --out=udpout:...``), as many companion
boards run it: the daemon's requests, TIMESYNC, STATUSTEXT and vision cross it both ways.
Images mode, the full fixed-wing approach, as test_landing_images does it directly."""

import json
import subprocess
import sys

import pytest

from sitl import landing

pytestmark = pytest.mark.skipif(
    landing.mavproxy_command(1, 2, ".") is None,
    reason="MAVProxy is not installed (it is in the test extra: pip install -e '.[test]')")


def test_images_plane_full_approach_through_mavproxy(tmp_path):
    """Bounds as test_images_plane_full_approach (from the simulator's Monte Carlo), with what a
    router adds: its own HEARTBEATs reach the autopilot (it is in the path), and nothing of
    the daemon's is lost or mangled (30 Hz, MAVLink 2 extensions, TIMESYNC mapping)."""
    from tests.integration.test_landing_images import check_images_approach

    out = tmp_path / "landing.json"
    proc = subprocess.run([sys.executable, "-m", "sitl", "landing", "--json", str(out), "--camera", "images",
                           "--router", "mavproxy", "--seed", "7"],
                          capture_output=True, text=True, timeout=900)
    assert out.exists(), proc.stderr[-3000:]
    r = json.loads(out.read_text())
    assert r["router"] == "mavproxy" and r["router_exit_code"] is not None, r.get("router_log_tail")
    # the router is in the path: the autopilot hears MAVProxy (a GCS, system 255) and the daemon
    # (component 197) only through it; the daemon found the autopilot through it
    assert any(k.startswith("255/") for k in r["sources"]), r["sources"]
    assert r["sources"].get("1/197", 0) > 0, r["sources"]
    assert any("autopilot 3 type 1" in s["text"] for s in r["statustext"]), r["statustext"]
    assert r["timesync_pairs"] >= 5  # TIMESYNC crosses the router both ways
    check_images_approach(r, proc, first_range_m=800.0, err_rms_m=2.0, err_touchdown_m=3.1)
