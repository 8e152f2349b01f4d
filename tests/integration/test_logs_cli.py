"""``companion ins --log`` and ``companion analyze`` on autopilot logs, through the console script.

Known answers: a DataFlash log of a vehicle standing still with an ideal IMU must stay put; the
SINS must start exactly on the autopilot's solution; on the real ansfl flight our free-inertial
drift against RTK must stay inside the error budget of a consumer MEMS IMU (and leave it when
the axes or units are wrong). Bad files exit 2 naming the file and byte offset, truncated ones
exit 3 after processing, never with a traceback.
"""

import math
import subprocess

import numpy as np
import pytest

from companion import __main__ as companion_main
from companion import earth, ins, strapdown
from companion.logs import readers
from tests.scripted import console_script
from tests.unit.test_readers import (
    ANSFL_IMU,
    BENCH_ULOG,
    REAL_TLOG,
    SITL_ULOG,
    STATION,
    df_record,
    stationary_records,
    write_dataflash,
)


COMPANION = console_script("companion", "companion")


def run(*args):
    return subprocess.run([*COMPANION, *map(str, args)], capture_output=True, text=True,
                          timeout=120)


def read_nav(path):
    with open(path) as f:
        assert f.readline().startswith("t_s,lat_deg,lon_deg,h_m,")
        return np.loadtxt(f, delimiter=",", ndmin=2)


@pytest.fixture(scope="module")
def still(tmp_path_factory):
    """A 20 s DataFlash log of a vehicle standing still (ideal IMU at 200 Hz) and its records."""
    recs, _, _ = stationary_records(duration_s=20.0)
    return write_dataflash(tmp_path_factory.mktemp("still") / "still.bin", recs), recs


def test_ins_log_stationary_dataflash_stays_put(still, tmp_path):
    path, _ = still
    nav_path = tmp_path / "nav.csv"
    res = run("ins", "--log", path, "--start", 1.0, "--out", nav_path)
    assert res.returncode == 0, res.stderr
    # the run's summary on stdout (issue 15)
    assert "started at t = 1.000 s from POS" in res.stdout and "Traceback" not in res.stderr
    nav = read_nav(nav_path)
    assert len(nav) == 3800 and nav[0, 0] == pytest.approx(1.005) and nav[-1, 0] == 20.0
    lat0, lon0 = math.radians(STATION["lat_deg"]), math.radians(STATION["lon_deg"])
    R_N, R_E = earth.radii(lat0)
    horizontal = np.hypot((np.radians(nav[:, 1]) - lat0) * R_N,
                          (np.radians(nav[:, 2]) - lon0) * R_E * math.cos(lat0))
    # the IMU is float32 in the file: 6e-8 of g is 6e-7 m/s^2, 0.1 mm over 19 s; the
    # reference position is degE7 (1.1 cm), the angles are exact in centidegrees
    assert horizontal.max() < 1e-3
    assert np.abs(nav[:, 3] - STATION["h_m"]).max() < 1e-3
    assert np.abs(nav[:, 4:7]).max() < 1e-4
    assert np.abs(nav[:, 7:10] - STATION["rpy_deg"]).max() < 1e-6


def test_analyze_dataflash_writes_the_report_and_its_figures(still, tmp_path):
    path, _ = still
    out = tmp_path / "report"
    res = run("analyze", path, "--out", out, "--duration", 10)
    assert res.returncode == 0, res.stderr
    text = (out / "report.md").read_text()
    assert "200.00 Hz); 0 intervals longer than 2 medians" in text
    row = next(line for line in text.splitlines() if line.startswith("| 10.0 |"))
    assert np.abs([float(x) for x in row.strip("| ").split(" | ")[1:]]).max() < 0.005
    assert "| 0.000 | LOITER | no |" in text and "| 2.000 | LAND | yes |" in text
    for name in ("imu.png", "drift.png", "modes.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"({name})" in text


def _corrupt_middle(recs):
    """The records with the header of the middle one spoiled, and that record's offset."""
    offsets = np.cumsum([0] + [len(r) for r in recs])
    k = len(recs) // 2
    data = b"".join(recs)
    return data[:offsets[k]] + b"\x00\x00" + data[offsets[k] + 2:], int(offsets[k])


@pytest.mark.parametrize("case", ["empty", "wrong_format", "corrupt"])
def test_bad_files_exit_2_naming_file_and_offset(still, tmp_path, case):
    _, recs = still
    if case == "empty":
        path, offset, command, needle = tmp_path / "empty.bin", 0, "ins", "empty file"
        path.write_bytes(b"")
    elif case == "wrong_format":
        path, offset, command, needle = tmp_path / "notes.ulg", 0, "analyze", "not a ULog"
        path.write_text("these are my notes, not a log\n")
    else:
        data, offset = _corrupt_middle(recs)
        path, command, needle = tmp_path / "corrupt.bin", "ins", "no record header"
        path.write_bytes(data)
    nav = tmp_path / "nav.csv"
    args = ("--log", path, "--start", 1, "--out", nav) if command == "ins" else (path, "--out",
                                                                                tmp_path / "r")
    res = run(command, *args)
    assert res.returncode == 2
    assert f"companion {command}: error: {path}: at byte {offset}: " in res.stderr
    assert needle in res.stderr and "Traceback" not in res.stderr
    assert not nav.exists() and not (tmp_path / "r" / "report.md").exists()


@pytest.mark.parametrize("kind", ["dataflash", "ulog"])
def test_truncated_logs_are_processed_and_exit_3(still, tmp_path, kind):
    if kind == "dataflash":
        _, recs = still
        data = b"".join(recs)
        good = int(np.cumsum([len(r) for r in recs])[-600])
        path = tmp_path / "crash.bin"
        path.write_bytes(data[:good + 5])
        res = run("ins", "--log", path, "--start", 1.0, "--out", tmp_path / "nav.csv")
        assert len(read_nav(tmp_path / "nav.csv")) > 3000  # processed to the end of the data
    else:
        data = SITL_ULOG.read_bytes()
        path = tmp_path / "crash.ulg"
        path.write_bytes(data[:1_000_001])
        good = readers.read_log(path).truncated.offset
        res = run("analyze", path, "--out", tmp_path / "r")
        assert (tmp_path / "r" / "report.md").read_text().count("**truncated**") == 1
    assert res.returncode == 3, res.stderr
    assert f"warning: {path}: truncated at byte {good} of {path.stat().st_size}" in res.stderr
    assert "read up to the last whole record" in res.stderr and "Traceback" not in res.stderr


def test_usage_and_input_errors_exit_2(still, tmp_path, capsys):
    path, _ = still
    nav = str(tmp_path / "nav.csv")
    slow = tmp_path / "slow.bin"  # an IMU at 1 Hz, as a telemetry stream brings it
    recs, _, _ = stationary_records(duration_s=0.0)
    write_dataflash(slow, recs + [df_record("IMU", 5_000_000 + k * 1_000_000, 0, 0, 0, 0, 0, 0,
                                            -9.8) for k in range(1, 5)])
    cases = [
        (["--log", str(path), "--start", "1", "--init", "x.yaml", "--out", nav], "only with --imu"),
        (["--imu", "imu.csv", "--out", nav], "--imu needs --init"),
        (["--imu", "imu.csv", "--init", "i.yaml", "--start", "1", "--out", nav], "only with --log"),
        (["--log", str(path), "--start", "25", "--out", nav], "--start 25 s is outside the IMU"),
        (["--log", str(BENCH_ULOG), "--start", "1", "--out", nav], "give the place with --origin"),
        (["--log", str(slow), "--start", "0", "--out", nav], "comes at 1.00 Hz"),
    ]
    for argv, needle in cases:
        assert companion_main.main(["ins", *argv]) == 2
        err = capsys.readouterr().err
        assert needle in err, (argv, err)
    for bad in ("91,0,0", "45,0", "nan,0,0"):
        with pytest.raises(SystemExit) as exc:
            companion_main.main(["ins", "--log", str(path), "--start", "1", "--origin", bad,
                                 "--out", nav])
        assert exc.value.code == 2
    assert companion_main.main(["analyze", str(tmp_path), "--out", str(tmp_path / "r")]) == 2
    assert "is a folder: companion analyze reads autopilot log files" in capsys.readouterr().err
    assert not (tmp_path / "nav.csv").exists()


def test_bench_log_with_origin_starts_at_rest(tmp_path, capsys):
    nav = tmp_path / "nav.csv"
    assert companion_main.main(["ins", "--log", str(BENCH_ULOG), "--start", "1", "--duration", "2",
                                "--origin", "47.4,8.5,400", "--out", str(nav)]) == 0
    out = capsys.readouterr().out
    assert "from --origin, at rest (no velocity in the log there), vehicle_attitude q" in out
    # one 4 ms step from the origin at rest: under 1 mm (1e-8 deg) by hand motion
    first = read_nav(nav)[0]
    assert first[1:3] == pytest.approx((47.4, 8.5), abs=1e-8) and first[3] == pytest.approx(400.0, abs=1e-3)


def test_sitl_ulog_starts_on_the_autopilots_solution():
    log = readers.read_log(SITL_ULOG)
    result = ins.run_log(log, 12.0, duration=5.0)
    t0 = result.init.t
    assert 12.0 <= t0 < 12.004  # the first IMU sample from the start (250 Hz)
    lat, lon, h = log.solution.position.at(t0)
    assert (result.lla[0] == (lat, lon, h)).all()
    np.testing.assert_array_equal(result.v_eb_n[0], log.solution.velocity.at(t0))
    # the drift starts at zero and the run covers the duration at the IMU's rate
    assert np.nanmax(np.abs(result.drift.dr_n[0])) < 1e-9
    assert result.summary.rows_integrated == 1250 and result.summary.rows_skipped == 0


def test_ins_log_without_start_starts_where_analyze_does(tmp_path, capsys):
    nav = tmp_path / "nav.csv"
    assert companion_main.main(["ins", "--log", str(SITL_ULOG), "--duration", "2", "--out", str(nav)]) == 0
    out = capsys.readouterr().out
    assert "no --start: from t = 9.708 s, the first IMU sample where the autopilot's solution" in out
    assert read_nav(nav)[0][0] == pytest.approx(9.712, abs=1e-3)  # the first step after the start


def test_start_needs_the_autopilots_solution_there():
    import dataclasses

    log = readers.read_log(SITL_ULOG)
    sol = log.solution

    def with_solution(**tracks):
        return dataclasses.replace(log, solution=dataclasses.replace(sol, **tracks))

    cases = [
        (with_solution(attitude=None), 12.0, "no attitude of the autopilot in the log"),
        (log, 5.0, "no position of the autopilot at t = 5.0"),  # before the EKF's origin (9.7 s)
        (with_solution(velocity=None), 12.0, "no velocity of the autopilot at t = 12.0"),
        (log, -5.0, "--start -5 s is outside the IMU"),
        (log, 40.0, "--start 40 s is outside the IMU"),
    ]
    for bad_log, start, needle in cases:
        with pytest.raises(ins.InputFileError, match=needle):
            ins.run_log(bad_log, start, duration=1.0)
    short = with_solution(attitude=dataclasses.replace(sol.attitude, t=sol.attitude.t[:2],
                                                       values=sol.attitude.values[:2]))
    with pytest.raises(ins.InputFileError, match="no attitude of the autopilot at t = 12.0"):
        ins.run_log(short, 12.0, duration=1.0)
    # from --origin the position is ours to give: not compared with the autopilot's
    moved = ins.run_log(log, 12.0, duration=1.0, origin=(10.0, 20.0, 30.0))
    assert moved.lla[0].tolist() == [math.radians(10.0), math.radians(20.0), 30.0]
    assert np.isnan(moved.drift.dr_n).all() and np.isfinite(moved.drift.dv_n).all()


def test_outputs_that_cannot_be(tmp_path, capsys):
    log = readers.read_log(SITL_ULOG)
    with pytest.raises(ins.OutputFileError, match="is the input file"):
        ins.run_log_file(log, SITL_ULOG, 12.0)
    with pytest.raises(ValueError, match="free' or 'hold'"):
        ins.run_log_file(log, tmp_path / "nav.csv", 12.0, vertical="aided")
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    assert companion_main.main(["analyze", str(SITL_ULOG), "--out", str(blocker / "r")]) == 2
    assert "cannot create" in capsys.readouterr().err
    assert companion_main.main(["analyze", str(tmp_path / "nothing.bin"), "--out", "r"]) == 2
    assert "nothing.bin: no such file" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        companion_main.main(["ins", "--log", "x.bin", "--start", "nan", "--out", "n.csv"])
    assert exc.value.code == 2


def test_analyze_without_a_run_or_modes(tmp_path, capsys):
    """The ansfl pair has no modes: no modes figure; a 1-Hz IMU: the report says why no drift."""
    out = tmp_path / "ansfl"
    assert companion_main.main(["analyze", str(ANSFL_IMU), "--out", str(out), "--duration", "2"]) == 0
    text = (out / "report.md").read_text()
    assert "The log has no modes." in text and not (out / "modes.png").exists()
    assert "| 1.0 |" in text and (out / "drift.png").exists()
    slow = tmp_path / "slow.bin"
    recs, _, _ = stationary_records(duration_s=0.0)
    write_dataflash(slow, recs + [df_record("IMU", 5_000_000 + k * 1_000_000, 0, 0, 0, 0, 0, 0,
                                            -9.8) for k in range(1, 5)])
    # the report is written; the IMU cannot be integrated: exit 4, the reason on stdout
    assert companion_main.main(["analyze", str(slow), "--out", str(tmp_path / "slow")]) == 4
    text = (tmp_path / "slow" / "report.md").read_text()
    assert "Not computed: the IMU (IMU[0]) comes at 1.00 Hz" in text
    assert "no free-inertial run" in capsys.readouterr().out


# -- our SINS against the real RTK ground truth -------------------------------------------------

# Horizontal free-inertial error budget after t seconds (Groves 2nd ed. sec. 14.2.6, the
# short-time terms of the error growth), for this IMU and this reference:
R_REF = 0.05  # m: the RTK position (cm-level) and its linear interpolation at 10 Hz
DV0 = 0.15  # m/s: the GT velocity is rounded to 0.1 m/s and differs from the RTK position's
#             derivative by 0.05-0.07 m/s rms (0.23 at most)
TILT0 = math.radians(1.5)  # rad: the Xsens mounting is not corrected (its own roll/pitch differ
#             from the drone's by -0.8 / +0.55 deg on average) plus the drone's attitude (0.6
#             deg sd of that difference)
ACCEL_BIAS = 0.2  # m/s^2: consumer MEMS accelerometer offset, uncalibrated (20 mg)
GYRO_BIAS = math.radians(1.0)  # rad/s: consumer MEMS gyro zero-rate offset, uncalibrated
G = 9.795  # m/s^2 at 32.8 deg N


def budget_m(t):
    """dr(t) <= r_ref + dv0 t + (b_a + g tilt0) t^2 / 2 + g b_g t^3 / 6."""
    return R_REF + DV0 * t + 0.5 * (ACCEL_BIAS + G * TILT0) * t**2 + G * GYRO_BIAS * t**3 / 6.0


def _worst_ratio(log, starts, duration):
    """The largest horizontal error / budget over runs from each start."""
    worst = 0.0
    for start in starts:
        d = ins.run_log(log, start, duration=duration).drift
        elapsed = d.t - d.t[0]
        err = np.hypot(d.dr_n[:, 0], d.dr_n[:, 1])
        ok = np.isfinite(err) & (elapsed > 0)
        worst = max(worst, float(np.max(err[ok] / budget_m(elapsed[ok]))))
    return worst


def test_ansfl_free_inertial_drift_against_rtk_inside_the_consumer_mems_budget():
    """Windows of 10 s from every 2 s of the 24-s segment, and the whole segment. Measured: at
    most 0.76 of the budget (at 1 s of the first window, as the drone pitches down by 8 deg);
    the whole segment drifts 283 m in 23.8 s, the gyro bias's t^3 (its ~0.7 deg/s show as the
    attitude divergence)."""
    log = readers.read_log(ANSFL_IMU)
    starts = np.arange(0.0, 13.0, 2.0)
    assert _worst_ratio(log, starts, 10.0) < 1.0
    assert _worst_ratio(log, [0.0], None) < 1.0
    # the budget is tight enough to see a wrong conversion: the Xsens axes taken as FRD, or
    # its deg/s taken as rad/s
    import dataclasses

    for wrong in (dict(gyro_b=log.imu.gyro_b * [1, -1, -1], accel_b=log.imu.accel_b * [1, -1, -1]),
                  dict(gyro_b=np.degrees(log.imu.gyro_b))):
        bad = dataclasses.replace(log, imu=dataclasses.replace(log.imu, **wrong))
        assert _worst_ratio(bad, starts, 10.0) > 1.0


@pytest.mark.skipif(not REAL_TLOG.exists(), reason="../shared is absent (the tlog has no licence "
                                                   "and is not copied into the project)")
def test_real_tlog_analyze_reports_the_slow_imu_and_the_six_flights(tmp_path):
    res = run("analyze", REAL_TLOG, "--out", tmp_path)
    # the report is written, but a 1.2 Hz IMU cannot be integrated: not exit 0 (issue 15)
    assert res.returncode == 4, res.stderr
    text = (tmp_path / "report.md").read_text()
    assert "Not computed: the IMU (RAW_IMU) comes at 1.25 Hz" in text
    assert "| IMU rate | **FAIL** | 1.2 Hz |" in text and "no gaps table" in text
    assert "| 244.574 | critical | GPS Glitch |" in text  # the autopilot's STATUSTEXT
    # six AUTO flights, each armed (../shared/data/real-logs/README.md)
    assert text.count("| AUTO | yes |") == 6
    assert (tmp_path / "modes.png").exists() and not (tmp_path / "drift.png").exists()


def test_a_short_log_steps_in_the_interpreter_with_the_same_floats(still, tmp_path, monkeypatch):
    # below COMPILED_FROM_SAMPLES numba's import and cache load would cost more than they save:
    # the interpreter runs the same kernel, and NAV.csv comes out the same, byte for byte
    path, _ = still
    log = readers.read_log(path)
    made, out = [], {}

    def strapdown_made(*args, **kwargs):
        made.append(strapdown.Strapdown(*args, **kwargs))
        return made[-1]

    monkeypatch.setattr(ins, "Strapdown", strapdown_made)
    for threshold in (0, 10**9):
        monkeypatch.setattr(ins, "COMPILED_FROM_SAMPLES", threshold)
        ins.run_log_file(log, tmp_path / f"nav{threshold}.csv", 1.0)
        out[threshold] = (tmp_path / f"nav{threshold}.csv").read_bytes()
    assert [sd._mechanise is strapdown.mechanise for sd in made] == [False, True]
    assert out[0] == out[10**9] and len(out[0]) > 100_000
