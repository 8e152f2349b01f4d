"""``companion ins`` and ``companion-sitl ideal-imu`` end to end, through the console scripts.

Known answers (docs: known-answers.md items 1 and 2): a body at rest on the rotating Earth with an
ideal IMU must stay put; with a 0.1 m/s initial north-velocity error its horizontal position error
follows the Schuler oscillation (dv / omega_s) |sin(omega_s t)| while the Earth rate turns the
oscillation's plane at Omega sin(lat) (Foucault).
"""

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from companion import __main__ as companion_main
from companion import earth
from sitl import __main__ as sitl_main
from sitl import ideal_imu
from sitl.trajectory import Motion
from tests.scripted import console_script

LAT0, LON0 = math.radians(55.0), math.radians(37.0)


COMPANION = console_script("companion", "companion")
SITL = console_script("companion-sitl", "sitl")


def run(cmd, *args):
    return subprocess.run([*cmd, *map(str, args)], capture_output=True, text=True, timeout=120)


def sitl(out_dir, case, *extra):
    res = run(SITL, "ideal-imu", "--case", case, "--out-dir", out_dir, *extra)
    assert res.returncode == 0, res.stderr
    return out_dir / "imu.csv", out_dir / "init.yaml"


def ins(imu, init, out, *extra):
    return run(COMPANION, "ins", "--imu", imu, "--init", init, "--out", out, *extra)


def read_nav(path):
    with open(path) as f:
        assert f.readline() == ("t_s,lat_deg,lon_deg,h_m,vn_mps,ve_mps,vd_mps,"
                                "roll_deg,pitch_deg,yaw_deg\n")
        return np.loadtxt(f, delimiter=",", ndmin=2).reshape(-1, 10)


def horizontal_error_m(nav, lat0=LAT0, lon0=LON0, h0=0.0):
    """(n, 2) north/east position error, m, of NAV rows about the truth point (curvilinear)."""
    R_N, R_E = earth.radii(lat0)
    dlat = np.radians(nav[:, 1]) - lat0
    dlon = np.radians(nav[:, 2]) - lon0
    return np.stack([(R_N + h0) * dlat, (R_E + h0) * math.cos(lat0) * dlon], -1)


def angle_error_deg(nav, rpy_deg):
    return (nav[:, 7:10] - np.asarray(rpy_deg) + 180.0) % 360.0 - 180.0


# -- the scripts exist and answer ------------------------------------------------------------

def test_module_entry_points_work():
    for module in ("companion", "sitl"):
        res = run([sys.executable, "-m", module], "--help")
        assert res.returncode == 0, res.stderr
        assert "COMMAND" in res.stdout


@pytest.mark.parametrize("main", [companion_main.main, sitl_main.main])
def test_no_subcommand_is_a_usage_error(main, capsys):
    with pytest.raises(SystemExit) as exc:
        main([])
    assert exc.value.code == 2
    assert "COMMAND" in capsys.readouterr().err


def test_ideal_imu_matches_the_analytic_truth_motion():
    # two independent routes to the same ideal IMU: first principles here, the chain-rule
    # truth motion in sitl.trajectory; both are a few float operations, hence 1e-15 relative
    case = ideal_imu.CASES["stationary"]
    rpy = np.radians(case.rpy_deg)
    omega, f = ideal_imu.stationary_imu(LAT0, case.h_m, rpy)
    omega_m, f_m = Motion.stationary(LAT0, LON0, case.h_m, rpy).imu_rates(np.array([0.0]))
    np.testing.assert_allclose(omega, omega_m[0], rtol=0, atol=1e-19)
    np.testing.assert_allclose(f, f_m[0], rtol=0, atol=1e-14)
    # the known-answer table's values: the rates to 10 digits (half a unit of the last digit is
    # 5e-15); the specific force to 7 digits with down-only gravity, while ours has the
    # -1.1e-6 m/s^2 north component of normal gravity at 150 m: hence 2e-6
    np.testing.assert_allclose(omega, [-3.715339945e-06, -3.381035615e-05, -6.450232696e-05],
                               rtol=0, atol=5e-15)
    np.testing.assert_allclose(f, [1.704289, 0.842404, -9.628725], rtol=0, atol=2e-6)


# -- (1) stationary known answer ---------------------------------------------------------------

@pytest.fixture(scope="module")
def stationary_files(tmp_path_factory):
    """sensor -> (imu.csv, init.yaml) of the 1 h stationary case, written once per module."""
    files = {}
    for sensor in ("rates", "increments"):
        folder = tmp_path_factory.mktemp(f"stationary_{sensor}")
        files[sensor] = sitl(folder, "stationary", *(["--increments"] * (sensor == "increments")))
    return files


@pytest.mark.parametrize("sensor, vertical", [("rates", "hold"), ("increments", "hold"),
                                              ("rates", "free")])
def test_stationary_stays_put(tmp_path, stationary_files, sensor, vertical):
    extra = ["--increments"] if sensor == "increments" else []
    imu, init = stationary_files[sensor]
    nav_path = tmp_path / "nav.csv"
    res = ins(imu, init, nav_path, "--vertical", vertical, *extra)
    assert res.returncode == 0, res.stderr
    assert "36000 rows integrated, 0 skipped" in res.stderr
    nav = read_nav(nav_path)
    assert nav.shape == (36000, 10)
    np.testing.assert_allclose(nav[:, 0], np.arange(1, 36001) / 10.0, rtol=0, atol=0)
    # pass criteria of the known-answer table (item 1; pyins: 1.3e-4 m, 2e-7 m/s, 2e-9 deg).
    # This run reaches 5e-5 m, 7e-8 m/s and 4e-10 deg: the IMU is exact and the attitude
    # update of a body turning with the n frame is exact, so what is left is rounding
    dr_h = horizontal_error_m(nav, h0=150.0)
    assert np.abs(dr_h).max() < 1e-3
    assert np.abs(nav[:, 4:6]).max() < 1e-6
    assert np.abs(angle_error_deg(nav, (-5.0, 10.0, 110.0))).max() < 1e-8
    if vertical == "hold":
        assert np.all(nav[:, 3] == 150.0) and np.all(nav[:, 6] == 0.0)
    else:
        # the free vertical channel diverges as exp(t sqrt(2g/R)) from rounding-level residuals:
        # 1.3e-3 m and 2.3e-6 m/s after 1 h (pyins: 4.1e-3 m) against the table's 1e-2, 1e-5
        assert np.abs(nav[:, 3] - 150.0).max() < 1e-2
        assert np.abs(nav[:, 6]).max() < 1e-5


# -- (2) Schuler and Foucault --------------------------------------------------------------------

@pytest.fixture(scope="module")
def schuler_nav(tmp_path_factory):
    folder = tmp_path_factory.mktemp("schuler")
    imu, init = sitl(folder, "schuler")
    nav_path = folder / "nav.csv"
    res = ins(imu, init, nav_path, "--vertical", "hold")
    assert res.returncode == 0, res.stderr
    return read_nav(nav_path)


def _peaks(t, r, floor):
    """Local maxima of r above floor, refined by a parabola through the three samples around
    each: (times (k,), values (k,), sample indices (k,))."""
    i = np.flatnonzero((r[1:-1] > r[:-2]) & (r[1:-1] >= r[2:]) & (r[1:-1] > floor)) + 1
    y0, y1, y2 = r[i - 1], r[i], r[i + 1]
    offset = 0.5 * (y0 - y2) / (y0 - 2.0 * y1 + y2)
    dt = t[1] - t[0]
    return t[i] + offset * dt, y1 - 0.25 * (y0 - y2) * offset, i


def test_schuler_oscillation_and_foucault_rotation(schuler_nav):
    nav = schuler_nav
    t = nav[:, 0]
    assert t[-1] == 10800.0 and nav.shape[0] == 108000
    dr = horizontal_error_m(nav)
    r = np.hypot(dr[:, 0], dr[:, 1])
    R_N, R_E = earth.radii(LAT0)
    g = earth.gravity_n(LAT0, 0.0)[2]
    omega_s = math.sqrt(g / math.sqrt(R_N * R_E))
    period_s = 2.0 * math.pi / omega_s
    dv = 0.1
    t_peak, r_peak, i_peak = _peaks(t, r, 0.5 * dv / omega_s)
    # |sin| peaks every half period: 4 of them in 3 h (at 1/4, 3/4, 5/4, 7/4 of 5068 s)
    assert len(t_peak) == 4
    measured_period = 2.0 * np.mean(np.diff(t_peak))
    print(f"Schuler: period {measured_period:.1f} s (omega_s: {period_s:.1f} s), "
          f"first peak {r_peak[0]:.3f} m at {t_peak[0]:.1f} s (dv/omega_s {dv / omega_s:.3f} m)")
    # tolerances of the known-answer table: period +-0.5 % holds the Foucault-shifted period
    # 2 pi / sqrt(omega_s^2 + (Omega sin lat)^2) (-0.12 %) and the 0.1 s sampling
    assert abs(measured_period / period_s - 1.0) < 0.005
    assert abs(period_s / 5068.0 - 1.0) < 1e-3
    # amplitude +-1 %: the coupling with the Earth rate takes about 0.2 % off dv/omega_s
    assert abs(r_peak[0] / (dv / omega_s) - 1.0) < 0.01
    assert abs(r_peak[0] / 80.66 - 1.0) < 0.01
    # the error vector flips between peaks; its plane turns with -Omega sin(lat) about down,
    # i.e. the azimuth grows (clockwise seen from above in the northern hemisphere)
    n1, e1 = dr[i_peak[0]]
    n2, e2 = -dr[i_peak[1]]
    turn_deg = math.degrees(math.atan2(n1 * e2 - e1 * n2, n1 * n2 + e1 * e2))
    expected_deg = math.degrees(earth.OMEGA_IE * math.sin(LAT0) * (t_peak[1] - t_peak[0]))
    print(f"Foucault: azimuth turns {turn_deg:.3f} deg between peaks (expected {expected_deg:.3f})")
    # +-0.3 deg: the peak sample times are 0.1 s apart and the rotation is 8.66 deg per 2530 s
    assert abs(turn_deg - expected_deg) < 0.3
    # vertical hold: the vertical channel is out of the experiment
    assert np.all(nav[:, 3] == 0.0) and np.all(nav[:, 6] == 0.0)


# -- (3) malformed files ---------------------------------------------------------------------------

@pytest.fixture
def short_case(tmp_path):
    """A 10 s stationary rates file: header on line 1, rows t = 0.0 .. 10.0 on lines 2 .. 102.

    Written in-process (the console script is exercised above) to keep the tests quick."""
    imu, init = (Path(p) for p in ideal_imu.write_case(tmp_path, "stationary", duration_s=10.0))
    return imu, init, imu.read_text().splitlines()


def _rewrite(path, lines):
    path.write_text("\n".join(lines) + "\n")


def _assert_no_output(folder):
    names = sorted(p.name for p in folder.iterdir())
    assert names == ["imu.csv", "init.yaml"], names


@pytest.mark.parametrize("damage, line, column", [
    ("header", 1, 3),
    ("number", 50, 4),
    ("short_row", 70, 7),
    ("long_row", 80, 8),
])
def test_malformed_imu_file_stops_with_file_line_column(short_case, damage, line, column):
    imu, init, lines = short_case
    if damage == "header":
        lines[0] = "t_s,gx,gyy,gz,ax,ay,az"
    elif damage == "number":
        fields = lines[line - 1].split(",")
        fields[column - 1] = "1.2.3"
        lines[line - 1] = ",".join(fields)
    elif damage == "short_row":
        lines[line - 1] = ",".join(lines[line - 1].split(",")[:6])
    else:
        lines[line - 1] += ",0.0"
    _rewrite(imu, lines)
    res = ins(imu, init, imu.parent / "nav.csv")
    assert res.returncode == 2
    message = res.stderr.strip()
    assert str(imu) in message
    assert f"line {line}, column {column}" in message
    assert "Traceback" not in res.stderr
    # rows before line 50/70/80 were integrated and written to the temporary file: it is gone
    _assert_no_output(imu.parent)


# -- (4) refused rows are skipped, counted and listed ----------------------------------------------

def test_bad_rows_are_skipped_listed_and_the_rest_integrates(short_case):
    imu, init, lines = short_case
    # line L holds t = (L - 2) / 10
    f = lines[9].split(",")
    f[1] = "nan"
    lines[9] = ",".join(f)  # line 10
    f = lines[10].split(",")
    f[6] = "inf"
    lines[10] = ",".join(f)  # line 11
    f = lines[19].split(",")
    f[0] = "1.55"
    lines[19] = ",".join(f)  # line 20: t 1.55 after 1.7, time going backwards
    f = lines[29].split(",")
    f[3] = "100.0"
    lines[29] = ",".join(f)  # line 30: 100 rad/s beyond the 2000 deg/s gyro range
    _rewrite(imu, lines)
    nav_path = imu.parent / "nav.csv"
    res = ins(imu, init, nav_path, "--vertical", "hold")
    assert res.returncode == 0, res.stderr
    err = res.stderr
    assert "skipped 2 rows (non_finite) at lines 10-11" in err
    assert "skipped 1 row (time_not_increasing) at line 20" in err
    assert "skipped 1 row (out_of_range) at line 30" in err
    assert ("96 rows integrated, 4 skipped (non_finite 2, time_not_increasing 1, "
            "out_of_range 1)") in err.splitlines()[-1]
    nav = read_nav(nav_path)
    kept = [n for n in range(3, 103) if n not in (10, 11, 20, 30)]
    np.testing.assert_array_equal(nav[:, 0], [(n - 2) / 10.0 for n in kept])
    # a 0.3 s interval bridged with constant (ideal) rates: the solution is still the truth
    assert np.abs(horizontal_error_m(nav, h0=150.0)).max() < 1e-6
    assert np.abs(angle_error_deg(nav, (-5.0, 10.0, 110.0))).max() < 1e-9


def test_gap_is_refused_listed_and_integration_restarts(short_case):
    imu, init, lines = short_case
    # drop lines 30..39 (t 2.8 .. 3.7): line 40 (t 3.8) comes 1.1 s after line 29 (t 2.7)
    _rewrite(imu, lines[:29] + lines[39:])
    nav_path = imu.parent / "nav.csv"
    res = ins(imu, init, nav_path, "--vertical", "hold")
    assert res.returncode == 0, res.stderr
    # the gap row sits on line 30 of the shortened file
    assert "skipped 1 row (imu_gap) at line 30" in res.stderr
    nav = read_nav(nav_path)
    assert 3.8 not in nav[:, 0] and 3.9 in nav[:, 0]
    # the same file passes with a longer --max-gap
    res = ins(imu, init, nav_path, "--vertical", "hold", "--max-gap", 2)
    assert res.returncode == 0 and "0 skipped" in res.stderr


# -- (5) INIT.yaml errors ------------------------------------------------------------------------

@pytest.mark.parametrize("edit, key", [
    (lambda text: text.replace("lat_deg:", "latitude_deg:"), "latitude_deg"),
    (lambda text: text.replace("h_m: 150.0", "h_m: .nan"), "h_m"),
    (lambda text: text.replace("rpy_deg: [-5.0, 10.0, 110.0]", "rpy_deg: [-5.0, 10.0]"),
     "rpy_deg"),
    (lambda text: "\n".join(x for x in text.splitlines() if not x.startswith("t_s")), "t_s"),
])
def test_bad_init_yaml_names_key_and_file(short_case, edit, key):
    imu, init, _ = short_case
    init.write_text(edit(init.read_text()))
    # --increments so that a missing t_s is an error (the rates in the file do not matter)
    res = ins(imu, init, imu.parent / "nav.csv", "--increments")
    assert res.returncode == 2
    assert str(init) in res.stderr and f"'{key}'" in res.stderr
    assert "Traceback" not in res.stderr
    _assert_no_output(imu.parent)


def test_usage_errors_exit_2(short_case, capsys):
    imu, init, _ = short_case
    nav = imu.parent / "nav.csv"
    res = ins(imu, init, nav, "--vertical", "aided")
    assert res.returncode == 2 and "--vertical" in res.stderr
    # the rest in-process (same main, no interpreter start-up)
    for argv in (["--max-gap", "-1"], ["--max-gap", "nan"], ["--bogus"]):
        with pytest.raises(SystemExit) as exc:
            companion_main.main(["ins", "--imu", str(imu), "--init", str(init),
                                 "--out", str(nav), *argv])
        assert exc.value.code == 2
    capsys.readouterr()
    for imu_arg, out_arg, needle in [(imu.parent / "missing.csv", nav, "missing.csv"),
                                     (imu, imu.parent / "no_such_dir" / "nav.csv", "no_such_dir"),
                                     (imu, imu, "input")]:
        code = companion_main.main(["ins", "--imu", str(imu_arg), "--init", str(init),
                                    "--out", str(out_arg)])
        err = capsys.readouterr().err
        assert code == 2 and needle in err and "Traceback" not in err
    _assert_no_output(imu.parent)
    assert os.path.getsize(imu) > 0
