"""`companion-sitl reproduce` as a user runs it: files, schema, reproducibility, bad input, and the
image mode (rendered frames through the product's detector and P3P)."""

import json
import subprocess
import sys

import pytest

from companion.reasons import Reason

KEYS = {f"{g}_{a}_{u}" for g, u in (("pos", "m"), ("vel", "mps"), ("att", "deg")) for a in "ned"} | {
    f"{s}_bias_{a}_{u}" for s, u in (("gyro", "degph"), ("accel", "mps2")) for a in "xyz"}


def reproduce(*args):
    return subprocess.run([sys.executable, "-m", "sitl", "reproduce", *args], capture_output=True,
                          text=True, timeout=600)


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    """The same seed on two workers and on one: the reports must agree."""
    out = tmp_path_factory.mktemp("reproduce")
    common = ("--scenario", "fog", "--runs", "4", "--seed", "5")
    a = reproduce(*common, "--out", str(out / "a"), "--workers", "2")
    b = reproduce(*common, "--out", str(out / "b"), "--workers", "1")
    assert a.returncode == 0, a.stderr
    assert b.returncode == 0, b.stderr
    return out / "a", out / "b"


def test_writes_report_figures_and_comparison(two_runs):
    out, _ = two_runs
    report = json.loads((out / "report.json").read_text())
    assert report["schema"] == 1 and report["scenario"] == "fog" and report["runs"] == 4
    assert (report["profile"], report["ps_mode"], report["measurements"]) == ("paper", "table", 5)
    assert set(report["series"]) == KEYS and set(report["final"]) == KEYS
    n = len(report["t_s"])
    assert n >= 100 and report["t_s"][-1] <= 100.0  # >= 1 Hz over the 100 s approach
    assert all(len(report["series"][k][f]) == n for k in KEYS for f in ("rms", "sigma", "mean"))
    assert set(report["nees"]) == {"pos", "vel", "att"} and len(report["nees"]["pos"]["mean"]) == n
    assert report["nis"]["accepted"] + report["nis"]["rejected"] == 4 * 1000
    for name in ("position", "velocity", "attitude", "gyro_bias", "accel_bias"):
        assert (out / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    compare = (out / "compare.md").read_text()
    assert "| position, latitude channel (north), m | 5 / 7" in compare
    assert "## Observability on this approach" in compare


def test_same_seed_same_report_whatever_the_workers(two_runs):
    a, b = (json.loads((d / "report.json").read_text()) for d in two_runs)
    a.pop("wall_s"), b.pop("wall_s")
    assert a == b


def test_the_filter_reaches_the_papers_level(two_runs):
    final = json.loads((two_runs[0] / "report.json").read_text())["final"]
    # the paper's sigma at ~100 s: position 7-8 m, velocity 0.1-0.2 m/s, tilt 0.1 deg
    assert final["pos_n_m"]["sigma"] < 7.0 and final["pos_e_m"]["sigma"] < 8.0
    assert final["vel_n_mps"]["sigma"] < 0.1 and final["att_n_deg"]["sigma"] < 0.1


def test_bad_input_exits_2_with_a_message(tmp_path):
    r = reproduce("--scenario", "nonesuch", "--runs", "1", "--out", str(tmp_path / "x"))
    assert r.returncode == 2 and "nonesuch" in r.stderr and "Traceback" not in r.stderr
    r = reproduce("--ps", "video", "--runs", "1", "--out", str(tmp_path / "y"))
    assert r.returncode == 2 and "invalid choice" in r.stderr
    r = reproduce("--runs", "0", "--out", str(tmp_path / "z"))
    assert r.returncode == 2 and "at least 1" in r.stderr


def test_demo_prints_error_against_sigma_along_the_approach():
    r = subprocess.run([sys.executable, "-m", "sitl", "demo", "--runs", "2"], capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    rows = [line for line in r.stdout.splitlines() if line.strip()[:1].isdigit()]
    assert [int(line.split("|")[0]) for line in rows] == [1000, 800, 600, 400, 200, 100, 50, 10]
    assert "mean NIS of accepted" in r.stdout


@pytest.fixture(scope="module")
def image_run(tmp_path_factory):
    """One fixed-wing approach (45 s, 454 frames at 10 Hz: ~10 s) with --ps image."""
    out = tmp_path_factory.mktemp("reproduce_image")
    r = reproduce("--ps", "image", "--scenario", "mems", "--profile", "fixed-wing", "--runs", "1",
                  "--workers", "1", "--seed", "2", "--out", str(out))
    assert r.returncode == 0, r.stderr
    return json.loads((out / "report.json").read_text()), (out / "compare.md").read_text()


def test_image_mode_fixes_come_from_rendered_frames(image_run):
    report, compare = image_run
    assert report["ps_mode"] == "image" and "PS mode image" in compare
    outcomes = report["fix_outcomes"]
    assert sum(outcomes.values()) == 454  # every frame, 10 Hz over 45.4 s
    reasons = {Reason(k) for k in outcomes}  # the product's wire strings (ValueError if not)
    # every frame from 1000 m to 100 m before touchdown gives a fix; in the flare the depression
    # to B falls under a degree and its disc becomes a sliver (docs/photogrammetry.md)
    assert outcomes["accepted"] >= 400 and Reason.TOO_SMALL in reasons
    final = report["final"]
    # the fixes' own (pixel) covariance is centimetres where Table 1 says metres: the filter's
    # horizontal sigma ends below 0.5 m (Table 1 mode: ~5 m) and the error is within it
    for key in ("pos_n_m", "pos_e_m"):
        assert final[key]["sigma"] < 0.5 and final[key]["rms"] < 3.0 * final[key]["sigma"] + 0.05
    # and the filter is consistent with them (a single run: the 95 % band is 0.2-9.3)
    nees = report["nees"]
    assert all(nees[k]["band95"][0] < sum(nees[k]["mean"]) / len(nees[k]["mean"]) < nees[k]["band95"][1]
               for k in ("pos", "att"))
