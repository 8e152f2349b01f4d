"""Unit tests of companion.ins: IMU.csv and INIT.yaml parsing, NAV rows, mechanise, run_ins."""

import dataclasses
import math
import os

import numpy as np
import pytest

from companion import ins
from companion.errors import ConfigError, InputFileError, OutputFileError
from companion.reasons import Reason
from companion.strapdown import ImuLimits, VerticalMode

GOOD_INIT = """\
lat_deg: 55.0
lon_deg: 37.0
h_m: 150.0
v_ned_mps: [0.0, 0.0, 0.0]
rpy_deg: [-5.0, 10.0, 110.0]
t_s: 0.0
"""


# -- IMU.csv -------------------------------------------------------------------------------------

def test_header_must_be_exact():
    ins.check_imu_header("t_s,gx,gy,gz,ax,ay,az", "imu.csv")
    for header, column in [("t,gx,gy,gz,ax,ay,az", 1), ("t_s,gx,gy,gz,ax,ay", 7),
                           ("t_s,gx,gy,gz,ax,ay,az,mag", 8), ("t_s, gx,gy,gz,ax,ay,az", 2),
                           ("", 1)]:
        with pytest.raises(InputFileError) as exc:
            ins.check_imu_header(header, "imu.csv")
        assert (exc.value.line, exc.value.column) == (1, column)
        assert str(exc.value).startswith(f"imu.csv: line 1, column {column}: header")


def test_row_parses_floats_including_nan_and_inf():
    row = ins.parse_imu_row("0.1,1e-3,-2,3.5,nan,inf,-Infinity", 2, "imu.csv")
    assert row[:4] == (0.1, 1e-3, -2.0, 3.5)
    assert math.isnan(row[4]) and row[5] == math.inf and row[6] == -math.inf


@pytest.mark.parametrize("line, column, name", [
    ("0.1,1,2,x,4,5,6", 4, "gz"),
    ("0.1,1,2,3,4,5,", 7, "az"),
    ("0.1,1,2,3,4,5,6e", 7, "az"),
    ("abc,1,2,3,4,5,6", 1, "t_s"),
])
def test_unparsable_number_names_line_and_column(line, column, name):
    with pytest.raises(InputFileError) as exc:
        ins.parse_imu_row(line, 17, "imu.csv")
    assert (exc.value.line, exc.value.column, exc.value.column_name) == (17, column, name)
    assert f"imu.csv: line 17, column {column} ({name}): cannot read" in str(exc.value)


@pytest.mark.parametrize("line, column", [("0.1,1,2,3,4,5", 7), ("0.1", 2),
                                          ("0.1,1,2,3,4,5,6,7", 8), ("0.1,1,2,3,4,5,6,", 8),
                                          ("0.1;1;2;3;4;5;6", 1), ("0.1,1;2,3,4,5,6", 2)])
def test_wrong_column_count_names_line_and_column(line, column):
    # a field that does not parse is the first thing reported (a wrong separator makes both)
    with pytest.raises(InputFileError) as exc:
        ins.parse_imu_row(line, 5, "imu.csv")
    assert (exc.value.line, exc.value.column) == (5, column)
    assert "expected 7" in str(exc.value)


def test_iter_rows_numbers_lines_and_allows_trailing_blank_lines_only():
    lines = ["t_s,gx,gy,gz,ax,ay,az\r\n", "0.0,0,0,0,0,0,-9.8\r\n", "0.1,0,0,0,0,0,-9.8\n",
             "\n", "   \n"]
    rows = list(ins.iter_imu_rows(lines, "imu.csv"))
    assert [n for n, _ in rows] == [2, 3]
    assert rows[1][1] == (0.1, 0.0, 0.0, 0.0, 0.0, 0.0, -9.8)
    with pytest.raises(InputFileError) as exc:
        list(ins.iter_imu_rows(lines[:2] + ["\n", lines[2]], "imu.csv"))
    assert exc.value.line == 3 and "blank line" in str(exc.value)
    with pytest.raises(InputFileError) as exc:
        list(ins.iter_imu_rows([], "imu.csv"))
    assert exc.value.line == 1 and "empty" in str(exc.value)
    # the header is checked before any row is yielded
    with pytest.raises(InputFileError):
        next(ins.iter_imu_rows(["t_s,gx,gy,gz,ax,ay\n", "0,0,0,0,0,0,0\n"], "imu.csv"))


# -- INIT.yaml -----------------------------------------------------------------------------------

def test_init_parses_to_si_units():
    init = ins.parse_init(GOOD_INIT, "init.yaml", increments=True)
    assert init.lat == math.radians(55.0) and init.lon == math.radians(37.0)
    assert init.h == 150.0 and init.v_eb_n == (0.0, 0.0, 0.0) and init.t == 0.0
    np.testing.assert_allclose(init.rpy, np.radians([-5.0, 10.0, 110.0]), rtol=0, atol=0)
    nav = init.nav_state(2.5)
    assert nav.t == 2.5
    # the quaternion reproduces the Euler angles to rounding (1e-15 rad)
    np.testing.assert_allclose(nav.rpy, init.rpy, rtol=0, atol=1e-15)


def test_init_t_s_is_optional_for_rates_only_and_integers_are_numbers():
    text = GOOD_INIT.replace("t_s: 0.0\n", "").replace("h_m: 150.0", "h_m: 150")
    init = ins.parse_init(text, "init.yaml", increments=False)
    assert init.t is None and init.h == 150.0
    with pytest.raises(ConfigError) as exc:
        ins.parse_init(text, "init.yaml", increments=True)
    assert exc.value.key == "t_s" and "missing" in str(exc.value)


@pytest.mark.parametrize("old, new, key, words", [
    ("lat_deg:", "latitude:", "latitude", "unknown key"),
    ("lon_deg: 37.0\n", "", "lon_deg", "missing"),
    ("h_m: 150.0", "h_m: high", "h_m", "expected a number, got str 'high'"),
    ("h_m: 150.0", "h_m: 1e2", "h_m", "decimal point"),
    ("h_m: 150.0", "h_m: true", "h_m", "got bool"),
    ("h_m: 150.0", "h_m:", "h_m", "got null"),
    ("h_m: 150.0", "h_m: .inf", "h_m", "finite"),
    ("lat_deg: 55.0", "lat_deg: .nan", "lat_deg", "finite"),
    ("lat_deg: 55.0", "lat_deg: 90.0", "lat_deg", "between -90 and 90"),
    ("v_ned_mps: [0.0, 0.0, 0.0]", "v_ned_mps: [0.0, 0.0]", "v_ned_mps", "list of 3"),
    ("v_ned_mps: [0.0, 0.0, 0.0]", "v_ned_mps: 0.0", "v_ned_mps", "list of 3"),
    ("rpy_deg: [-5.0, 10.0, 110.0]", "rpy_deg: [-5.0, x, 110.0]", "rpy_deg[1]", "number"),
    ("t_s: 0.0", "t_s: .nan", "t_s", "finite"),
    ("t_s: 0.0", "t_s: 0.0\nh_m: 151.0", "h_m", "given twice (lines 3 and 7)"),
])
def test_bad_init_names_file_and_key(old, new, key, words):
    text = GOOD_INIT.replace(old, new)
    assert text != GOOD_INIT
    with pytest.raises(ConfigError) as exc:
        ins.parse_init(text, "cfg/init.yaml", increments=False)
    assert exc.value.key == key
    message = str(exc.value)
    assert message.startswith(f"cfg/init.yaml: key '{key}'") and words in message


@pytest.mark.parametrize("text, words", [("", "empty"), ("- 1\n- 2\n", "mapping"),
                                         ("lat_deg: [1,\n", "not valid YAML at line"),
                                         ("!!python/object:os.system {}\n", "not valid YAML")])
def test_init_that_is_not_a_mapping_names_the_file(text, words):
    with pytest.raises(ConfigError) as exc:
        ins.parse_init(text, "init.yaml", increments=False)
    assert exc.value.key is None
    assert str(exc.value).startswith("init.yaml: ") and words in str(exc.value)


def test_read_init_of_a_missing_file(tmp_path):
    with pytest.raises(ConfigError) as exc:
        ins.read_init(tmp_path / "nope.yaml", increments=False)
    assert "nope.yaml" in str(exc.value) and "cannot read" in str(exc.value)


# -- NAV rows ------------------------------------------------------------------------------------

def test_nav_row_format_round_trips():
    values = (0.1, 55.123456789012345, -37.000000000001, 150.25, 1e-17, -0.0, 3.0,
              -5.0, 10.0, 179.99999999999997)
    line = ins.format_nav_row(values)
    assert line.endswith("\n") and line.count(",") == 9
    assert tuple(float(x) for x in line.split(",")) == values


def test_line_ranges():
    assert ins.line_ranges(()) == ""
    assert ins.line_ranges((7,)) == "7"
    assert ins.line_ranges((3, 4, 5, 9, 11, 12)) == "3-5, 9, 11-12"


# -- mechanise -----------------------------------------------------------------------------------

def _stationary_rows(init, times, increments=False, first_line=2):
    """Ideal IMU rows of a body at rest at init's position and attitude (lines from first_line)."""
    from sitl.ideal_imu import stationary_imu

    omega, f = stationary_imu(init.lat, init.h, init.rpy)
    rows, prev = [], init.t
    for k, t in enumerate(times):
        scale = (t - prev) if increments else 1.0
        # plain floats, as iter_imu_rows yields (numpy scalars would repr as np.float64(...))
        rows.append((first_line + k, (t, *(omega * scale).tolist(), *(f * scale).tolist())))
        prev = t
    return rows


def test_mechanise_rates_seed_then_integrate_and_count():
    init = ins.parse_init(GOOD_INIT, "init.yaml", increments=False)
    rows = _stationary_rows(init, [0.0, 0.1, 0.2, 0.3, 0.4, 0.5])
    bad = list(rows)
    bad[2] = (4, (0.2, math.nan, 0.0, 0.0, 0.0, 0.0, 0.0))
    bad[4] = (6, (0.25, *rows[4][1][1:]))  # back in time after 0.3
    emitted = []
    s = ins.mechanise(bad, init, vertical=VerticalMode.HOLD, emit=emitted.append)
    assert (s.rows_read, s.rows_integrated, s.rows_seeded, s.rows_skipped) == (6, 3, 1, 2)
    assert s.skipped == {Reason.NON_FINITE: (4,), Reason.TIME_NOT_INCREASING: (6,)}
    assert [row[0] for row in emitted] == [0.1, 0.3, 0.5]
    assert s.final.t == 0.5
    # ideal IMU: the solution stays at the truth to rounding (1e-12 deg is 0.1 um)
    assert abs(emitted[-1][1] - 55.0) < 1e-12 and abs(emitted[-1][9] - 110.0) < 1e-10


def test_mechanise_rates_without_t_s_starts_at_the_first_finite_time():
    init = ins.parse_init(GOOD_INIT.replace("t_s: 0.0\n", ""), "init.yaml", increments=False)
    rows = _stationary_rows(dataclasses.replace(init, t=0.0), [5.0, 5.1, 5.2])
    rows = [(1, (math.nan,) * 7)] + rows
    s = ins.mechanise(rows, init)
    assert s.skipped == {Reason.NON_FINITE: (1,)}
    assert (s.rows_seeded, s.rows_integrated, s.final.t) == (1, 2, 5.2)


def test_mechanise_increments_and_gap_rows_are_not_written():
    init = ins.parse_init(GOOD_INIT, "init.yaml", increments=True)
    rows = _stationary_rows(init, [0.1, 0.2, 0.9, 1.0], increments=True)
    emitted = []
    s = ins.mechanise(rows, init, increments=True, limits=ImuLimits(max_gap=0.5),
                      emit=emitted.append)
    # 0.2 -> 0.9 is a 0.7 s gap: refused, and the interval restarts at 0.9
    assert s.skipped == {Reason.IMU_GAP: (4,)}
    assert [row[0] for row in emitted] == [0.1, 0.2, 1.0]
    assert s.rows_seeded == 0
    with pytest.raises(ValueError, match="init.t"):
        ins.mechanise([], ins.InsInit(0.0, 0.0, 0.0, (0.0,) * 3, (0.0,) * 3, None),
                      increments=True)


def test_summary_lines_list_reasons_and_total():
    s = ins.InsSummary(10, 6, 1, {Reason.NON_FINITE: (3, 4, 5), Reason.IMU_GAP: (9,)}, None,
                       imu_path="a/imu.csv", out_path="a/nav.csv")
    lines = ins.summary_lines(s)
    assert lines == [
        "a/imu.csv: skipped 3 rows (non_finite) at lines 3-5",
        "a/imu.csv: skipped 1 row (imu_gap) at line 9",
        "6 rows integrated, 4 skipped (non_finite 3, imu_gap 1), 1 seeded the start; "
        "wrote a/nav.csv",
    ]


# -- run_ins (files) -----------------------------------------------------------------------------

def _write_case(folder, n_rows=20, bad_line=None):
    init = ins.parse_init(GOOD_INIT, "init.yaml", increments=False)
    rows = _stationary_rows(init, [k / 10.0 for k in range(n_rows)])
    lines = [ins.IMU_HEADER] + [",".join(map(repr, values)) for _, values in rows]
    if bad_line is not None:
        lines[bad_line - 1] = lines[bad_line - 1].replace(",", ",x", 1)
    (folder / "imu.csv").write_text("\n".join(lines) + "\n")
    (folder / "init.yaml").write_text(GOOD_INIT)
    return folder / "imu.csv", folder / "init.yaml"


def test_run_ins_writes_header_and_rows(tmp_path):
    imu, init = _write_case(tmp_path)
    s = ins.run_ins(imu, init, tmp_path / "nav.csv", vertical="hold")
    lines = (tmp_path / "nav.csv").read_text().splitlines()
    assert lines[0] == ins.NAV_HEADER and len(lines) == 1 + 19 == 1 + s.rows_integrated
    assert s.out_path == str(tmp_path / "nav.csv") and s.imu_path == str(imu)
    assert sorted(os.listdir(tmp_path)) == ["imu.csv", "init.yaml", "nav.csv"]


def test_run_ins_leaves_nothing_behind_on_a_malformed_file(tmp_path):
    imu, init = _write_case(tmp_path, bad_line=15)
    (tmp_path / "nav.csv").write_text("old\n")
    with pytest.raises(InputFileError) as exc:
        ins.run_ins(imu, init, tmp_path / "nav.csv")
    assert (exc.value.line, exc.value.column) == (15, 2)
    # the previous output is untouched and the temporary file is gone
    assert (tmp_path / "nav.csv").read_text() == "old\n"
    assert sorted(os.listdir(tmp_path)) == ["imu.csv", "init.yaml", "nav.csv"]


def test_run_ins_guards(tmp_path):
    imu, init = _write_case(tmp_path)
    with pytest.raises(OutputFileError, match="input"):
        ins.run_ins(imu, init, imu)
    with pytest.raises(OutputFileError, match="input"):
        ins.run_ins(imu, init, init)
    with pytest.raises(OutputFileError, match="cannot create"):
        ins.run_ins(imu, init, tmp_path / "missing" / "nav.csv")
    with pytest.raises(InputFileError, match="cannot read"):
        ins.run_ins(tmp_path / "none.csv", init, tmp_path / "nav.csv")
    with pytest.raises(ValueError, match="vertical"):
        ins.run_ins(imu, init, tmp_path / "nav.csv", vertical="aided")
    for bad in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(ValueError, match="max_gap"):
            ins.run_ins(imu, init, tmp_path / "nav.csv", max_gap=bad)
    assert sorted(os.listdir(tmp_path)) == ["imu.csv", "init.yaml"]
