"""Offline mechanisation of an IMU file (``companion ins``): parse, integrate, write.

Files
-----
IMU.csv
    Header exactly ``t_s,gx,gy,gz,ax,ay,az``; body axes forward-right-down. Rate sensors:
    omega_ib_b (rad/s) and f_ib_b (m/s^2) sampled at t_s. Increment sensors (``increments``):
    dtheta (rad) and dv (m/s) accumulated over the interval ending at t_s.
INIT.yaml
    ``lat_deg``, ``lon_deg``, ``h_m`` (ellipsoidal, WGS-84), ``v_ned_mps: [vn, ve, vd]``,
    ``rpy_deg: [roll, pitch, yaw]`` (ZYX) and ``t_s``: optional for rates (default: the first
    row's time), required for increments (the first increment covers t_s to the first row's
    time). Any other key is an error.
NAV.csv
    Header ``t_s,lat_deg,lon_deg,h_m,vn_mps,ve_mps,vd_mps,roll_deg,pitch_deg,yaw_deg``, one row per
    integrated sample, every value written with ``repr`` (shortest round-trip form, so no
    precision is lost: 1e-9 deg of latitude is 0.1 mm).

Autopilot logs (``companion ins --log``)
---------------------------------------
:func:`run_log` takes an :class:`~companion.logs.readers.AutopilotLog`, starts the SINS from the
autopilot's own solution at the first IMU sample at or after the start time (position, velocity
and attitude interpolated there; ``origin`` replaces the position, and the vehicle is taken at
rest where the log has no velocity), runs it free-inertial on the logged IMU and returns our
trajectory with its :class:`Drift` against the autopilot's solution. NAV.csv is the file above,
its time the log's.

Outcomes
--------
A malformed file (wrong header, wrong column count, unparsable number) is a caller problem:
:class:`~companion.errors.InputFileError` naming the file, line and column, and no output is
left behind (the output is written to a temporary file in the target folder and moved into place
with ``os.replace`` only at the end). Rows that parse but cannot be integrated (NaN/inf values,
time not increasing, out of range, a gap) are data: :class:`~companion.strapdown.Strapdown`
refuses them with a :class:`~companion.reasons.Reason` and :class:`InsSummary` lists them by line
number. This module raises and returns; only ``companion.__main__`` prints and exits.
"""

import dataclasses
import math
import os
import re
import secrets

import numpy as np
import yaml

from companion import earth, frames
from companion.config import check_range, number, read_regular_file, refuse_aliases, type_name, vector
from companion.errors import ConfigError, InputFileError, OutputFileError
from companion.reasons import Reason
from companion.strapdown import COMPILED_FROM_SAMPLES, ImuLimits, NavState, Strapdown, VerticalMode

IMU_COLUMNS = ("t_s", "gx", "gy", "gz", "ax", "ay", "az")
IMU_HEADER = ",".join(IMU_COLUMNS)
NAV_COLUMNS = ("t_s", "lat_deg", "lon_deg", "h_m", "vn_mps", "ve_mps", "vd_mps",
               "roll_deg", "pitch_deg", "yaw_deg")
NAV_HEADER = ",".join(NAV_COLUMNS)
INIT_KEYS = ("lat_deg", "lon_deg", "h_m", "v_ned_mps", "rpy_deg", "t_s")
# INIT.yaml's physical ranges (config.check_range): a start beyond them integrates to NaN
INIT_RANGES = {
    "lon_deg": (-180.0, 180.0, "deg"),
    "h_m": (-12000.0, 100000.0, "m (ellipsoidal)"),
    "v_ned_mps[0]": (-3000.0, 3000.0, "m/s"), "v_ned_mps[1]": (-3000.0, 3000.0, "m/s"),
    "v_ned_mps[2]": (-3000.0, 3000.0, "m/s"),
    "rpy_deg[0]": (-180.0, 180.0, "deg"), "rpy_deg[1]": (-90.0, 90.0, "deg"),
    "rpy_deg[2]": (-360.0, 360.0, "deg"),
    "t_s": (-1e9, 1e9, "s"),
}
MAX_INIT_BYTES = 65536
_DEFAULT_LIMITS = ImuLimits()
DEFAULT_MAX_GAP = _DEFAULT_LIMITS.max_gap


# -- INIT.yaml ------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True, slots=True)
class InsInit:
    """Initial solution from INIT.yaml, in SI units and radians.

    lat, lon: rad; h: ellipsoidal height, m; v_eb_n: (3,) m/s NED; rpy: (3,) rad ZYX;
    t: initial time (s), or None to start at the first IMU row (rate sensors only).
    """

    lat: float
    lon: float
    h: float
    v_eb_n: tuple
    rpy: tuple
    t: float | None

    def nav_state(self, t):
        """The :class:`~companion.strapdown.NavState` of this solution, valid at time t (s)."""
        C_nb = frames.C_nb_from_euler(*self.rpy)
        return NavState(float(t), self.lat, self.lon, self.h,
                        np.array(self.v_eb_n, dtype=float), frames.q_from_C(C_nb))


def _check_duplicate_keys(text, path):
    """PyYAML keeps the last of two equal keys silently; find them on the node graph instead.

    ``yaml.compose`` builds nodes only (no Python objects), so it is as safe as safe_load.
    """
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.YAMLError:
        return  # safe_load reports it
    if not isinstance(node, yaml.MappingNode):
        return
    seen = {}
    for key_node, _ in node.value:
        if not isinstance(key_node, yaml.ScalarNode):
            continue
        line = key_node.start_mark.line + 1
        if key_node.value in seen:
            raise ConfigError(path, key_node.value,
                              f"given twice (lines {seen[key_node.value]} and {line})")
        seen[key_node.value] = line


def parse_init(text, path, *, increments):
    """Parse INIT.yaml text into an :class:`InsInit`.

    Parameters
    ----------
    text : str
        The YAML document.
    path : str or os.PathLike
        The file it came from (for messages only).
    increments : bool
        True for increment sensors, for which ``t_s`` is required.

    Raises
    ------
    ConfigError
        Invalid YAML, not a mapping, an unknown, missing, duplicated, mistyped, non-finite or
        out-of-range key; the message names the file and the key.
    """
    refuse_aliases(text, path)
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise ConfigError(path, None, f"not valid YAML{where}: {problem}") from None
    if data is None:
        raise ConfigError(path, None, f"empty; expected the keys {', '.join(INIT_KEYS)}")
    if not isinstance(data, dict):
        raise ConfigError(path, None, f"expected a mapping of keys {', '.join(INIT_KEYS)}, "
                                      f"got {type_name(data)}")
    _check_duplicate_keys(text, path)
    unknown = [k for k in data if k not in INIT_KEYS]
    if unknown:
        raise ConfigError(path, str(unknown[0]),
                          f"unknown key; the allowed keys are {', '.join(INIT_KEYS)}")
    required = INIT_KEYS if increments else INIT_KEYS[:-1]
    for key in required:
        if key not in data:
            why = " (with increment sensors the first increment starts at t_s)" \
                if key == "t_s" else ""
            raise ConfigError(path, key, f"missing{why}")
    lat_deg = number(data["lat_deg"], path, "lat_deg")
    if not -90.0 < lat_deg < 90.0:
        # the NED mechanisation is singular at the poles (tan(lat), 1/cos(lat))
        raise ConfigError(path, "lat_deg", f"must be strictly between -90 and 90, got {lat_deg!r}")
    lon_deg = number(data["lon_deg"], path, "lon_deg")
    h = number(data["h_m"], path, "h_m")
    v_eb_n = vector(data["v_ned_mps"], path, "v_ned_mps", ("vn", "ve", "vd"))
    rpy_deg = vector(data["rpy_deg"], path, "rpy_deg", ("roll", "pitch", "yaw"))
    t = number(data["t_s"], path, "t_s") if "t_s" in data else None
    values = {"lon_deg": lon_deg, "h_m": h, "t_s": t,
              **{f"v_ned_mps[{i}]": v for i, v in enumerate(v_eb_n)},
              **{f"rpy_deg[{i}]": a for i, a in enumerate(rpy_deg)}}
    for key, value in values.items():
        if value is not None:
            check_range(value, path, key, INIT_RANGES)
    return InsInit(math.radians(lat_deg), math.radians(lon_deg), h, v_eb_n,
                   tuple(math.radians(a) for a in rpy_deg), t)


def read_init(path, *, increments):
    """Read and parse an INIT.yaml file (see :func:`parse_init`); unreadable -> ConfigError."""
    raw = read_regular_file(path, MAX_INIT_BYTES)  # not a FIFO or a device; size capped
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ConfigError(path, None, f"cannot read: {_os_reason(exc)}") from None
    return parse_init(text, path, increments=increments)


def _os_reason(exc):
    return exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)


# -- IMU.csv --------------------------------------------------------------------------------------

def check_imu_header(line, path):
    """Check the header line (without its newline) is exactly :data:`IMU_HEADER`.

    Raises InputFileError at line 1 and the first column that differs.
    """
    if line == IMU_HEADER:
        return
    fields = line.split(",")
    for i, expected in enumerate(IMU_COLUMNS):
        if i >= len(fields):
            raise InputFileError(path, f"header: column '{expected}' missing; "
                                       f"expected exactly '{IMU_HEADER}'", line=1, column=i + 1)
        if fields[i] != expected:
            raise InputFileError(path, f"header: expected '{expected}', got {fields[i]!r}; "
                                       f"expected exactly '{IMU_HEADER}'", line=1, column=i + 1)
    raise InputFileError(path, f"header: unexpected extra column {fields[len(IMU_COLUMNS)]!r}; "
                               f"expected exactly '{IMU_HEADER}'",
                         line=1, column=len(IMU_COLUMNS) + 1)


# a decimal number as a CSV writer writes it (and nan, inf), with optional spaces around: what
# float() reads besides (1_000, non-ASCII digits) is refused
_CSV_NUMBER = re.compile(r"\s*[+-]?(?:(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|nan|inf|infinity)\s*",
                         re.IGNORECASE | re.ASCII)


def parse_imu_row(line, lineno, path):
    """Parse one data line (without its newline) into 7 floats (t_s, gx, gy, gz, ax, ay, az).

    NaN and inf parse (they are data, refused later by the mechanisation); anything else that
    ``float`` cannot read, and a wrong number of fields, raise InputFileError naming the line and
    column.
    """
    fields = line.split(",")
    n = len(fields)
    # float() also reads Python's digit separators ("-9_8" is -98) and non-ASCII digits: a line
    # with either takes the strict path below
    if n == 7 and line.isascii() and "_" not in line:
        try:
            t, a, b, c, d, e, f = map(float, fields)
            return t, a, b, c, d, e, f
        except ValueError:
            pass
    # the first unparsable field is the most precise report, also when the count is wrong
    # (a wrong separator makes both: "0.1;2,..." has too few fields and a bad first one)
    count = "" if n == 7 else f" (and the line has {n} columns, expected 7)"
    for i, field in enumerate(fields[:7]):
        if not _CSV_NUMBER.fullmatch(field):
            raise InputFileError(path, f"cannot read {field!r} as a number{count}", line=lineno,
                                 column=i + 1, column_name=IMU_COLUMNS[i])
    if n == 7:
        return tuple(map(float, fields))
    if n < 7:
        raise InputFileError(path, f"expected 7 columns, got {n}", line=lineno, column=n + 1,
                             column_name=IMU_COLUMNS[n])
    raise InputFileError(path, f"expected 7 columns, got {n}", line=lineno, column=8)


def iter_imu_rows(lines, path):
    """Yield (line number, 7-tuple of floats) for each data row of an IMU.csv.

    Parameters
    ----------
    lines : iterable of str
        The file's lines, with or without newlines (an open text file will do).
    path : str or os.PathLike
        The file they came from (for messages only).

    Blank lines are allowed only at the end of the file. Raises InputFileError (with line and
    column) for a missing or wrong header, a blank line inside the data, a wrong column count or
    an unparsable number.
    """
    it = iter(lines)
    try:
        header = next(it)
    except StopIteration:
        raise InputFileError(path, f"empty; expected the header '{IMU_HEADER}'", line=1) from None
    check_imu_header(header.rstrip("\r\n"), path)
    blank = None
    for lineno, line in enumerate(it, start=2):
        line = line.rstrip("\r\n")
        if not line.strip():
            if blank is None:
                blank = lineno
            continue
        if blank is not None:
            raise InputFileError(path, "blank line inside the data", line=blank, column=1)
        yield lineno, parse_imu_row(line, lineno, path)


# -- NAV.csv --------------------------------------------------------------------------------------

def nav_row(sd):
    """The NAV.csv values (t_s, lat_deg, lon_deg, h_m, vn, ve, vd, roll_deg, pitch_deg, yaw_deg)
    of a :class:`~companion.strapdown.Strapdown`'s current solution, as a 10-tuple of floats."""
    roll, pitch, yaw = frames.rpy_from_q((sd.q0, sd.q1, sd.q2, sd.q3))
    deg = math.degrees
    return (sd.t, deg(sd.lat), deg(sd.lon), sd.h, sd.vn, sd.ve, sd.vd,
            deg(roll), deg(pitch), deg(yaw))


_NAV_ROW_FORMAT = ",".join(["%r"] * len(NAV_COLUMNS)) + "\n"


def format_nav_row(values):
    """One NAV.csv line (with newline) from 10 floats, each written with repr (round-trip)."""
    return _NAV_ROW_FORMAT % tuple(values)


# -- integration ----------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True, slots=True)
class InsSummary:
    """What :func:`mechanise` / :func:`run_ins` did.

    rows_read: data rows parsed; rows_integrated: rows that advanced the solution (one NAV.csv
    row each); rows_seeded: rate rows at the initial time, which only start the interval;
    skipped: Reason -> tuple of line numbers of the refused rows (in order of first refusal);
    final: the last NavState, or None when the solution never started (rates without t_s and
    no row with a finite time); imu_path, out_path: the files (None when not run on files).
    """

    rows_read: int
    rows_integrated: int
    rows_seeded: int
    skipped: dict
    final: NavState | None
    imu_path: str | None = None
    out_path: str | None = None

    @property
    def rows_skipped(self):
        return sum(len(v) for v in self.skipped.values())


def mechanise(rows, init, *, increments=False, vertical=VerticalMode.FREE,
              limits=_DEFAULT_LIMITS, emit=None):
    """Integrate parsed IMU rows from an initial solution.

    Parameters
    ----------
    rows : iterable of (int, tuple)
        (line number, 7-tuple of Python floats (t_s, x, y, z, u, v, w)) as from
        :func:`iter_imu_rows`: rates (rad/s, m/s^2) or, with ``increments``, dtheta (rad) and
        dv (m/s), body axes FRD.
    init : InsInit
        Initial solution; ``init.t`` None (rates only) starts at the first row with a finite time.
    increments : bool
    vertical : VerticalMode
    limits : ImuLimits
    emit : callable or None
        Called with the :func:`nav_row` 10-tuple after each integrated row.

    Returns
    -------
    InsSummary
        Without file paths.
    """
    if increments and init.t is None:
        raise ValueError("init.t is required with increment sensors")
    sd = push = None
    if init.t is not None:
        sd = Strapdown(init.nav_state(init.t), increments=increments, vertical=vertical,
                       limits=limits)
        push = sd.push_increments if increments else sd.push_rates
    skipped = {}
    n_read = n_integrated = n_seeded = 0
    accepted = Reason.ACCEPTED
    for lineno, row in rows:
        n_read += 1
        if sd is None:
            if not math.isfinite(row[0]):
                skipped.setdefault(Reason.NON_FINITE, []).append(lineno)
                continue
            sd = Strapdown(init.nav_state(row[0]), increments=increments, vertical=vertical,
                           limits=limits)
            push = sd.push_rates
        t_before = sd.t
        reason = push(*row)
        if reason is accepted:
            # a rate row at the initial time is accepted but only seeds the interval
            if sd.t != t_before:
                n_integrated += 1
                if emit is not None:
                    emit(nav_row(sd))
            else:
                n_seeded += 1
        else:
            # an imu_gap refusal moves sd.t too (the interval restarts there): not a NAV row
            skipped.setdefault(reason, []).append(lineno)
    return InsSummary(n_read, n_integrated, n_seeded,
                      {r: tuple(v) for r, v in skipped.items()},
                      sd.state() if sd is not None else None)


class _AtomicTextFile:
    """A text file written under a temporary name in the target folder and moved into place by
    :meth:`commit`; :meth:`discard` (or leaving the ``with`` block by an exception) deletes it."""

    def __init__(self, path):
        self.path = os.fspath(path)
        folder, name = os.path.split(os.path.abspath(self.path))
        for _ in range(100):
            self.tmp_path = os.path.join(folder, f".{name}.{secrets.token_hex(4)}.tmp")
            try:
                # O_EXCL: never reuse a file; mode 0o666 lets the umask decide, as for open()
                fd = os.open(self.tmp_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
                break
            except FileExistsError:
                continue
            except OSError as exc:
                raise OutputFileError(f"{self.path}: cannot create: {_os_reason(exc)}") from None
        else:
            raise OutputFileError(f"{self.path}: cannot find a free temporary name")
        self.file = os.fdopen(fd, "w", encoding="utf-8", newline="\n")

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            self.discard()
        return False

    def commit(self):
        try:
            self.file.close()
            os.replace(self.tmp_path, self.path)
        except OSError as exc:
            self.discard()
            raise OutputFileError(f"{self.path}: cannot write: {_os_reason(exc)}") from None

    def discard(self):
        try:
            self.file.close()
        except OSError:
            pass  # the flush failed (disk full?): the file goes anyway
        try:
            os.unlink(self.tmp_path)
        except FileNotFoundError:
            pass


def _read_lines(file, path):
    """The lines of an open text file; a read failure becomes InputFileError."""
    try:
        yield from file
    except OSError as exc:
        raise InputFileError(path, f"cannot read: {_os_reason(exc)}") from None


def _same_file(a, b):
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def run_ins(imu_path, init_path, out_path, *, increments=False, vertical=VerticalMode.FREE,
            max_gap=DEFAULT_MAX_GAP):
    """Mechanise IMU.csv from INIT.yaml and write NAV.csv (the ``companion ins`` command).

    Parameters
    ----------
    imu_path, init_path, out_path : str or os.PathLike
        IMU.csv, INIT.yaml and NAV.csv (see the module docstring). NAV.csv appears only if the
        whole IMU file was read; an existing one is replaced.
    increments : bool
        The IMU file holds increments (dtheta rad, dv m/s) instead of rates.
    vertical : VerticalMode or str
        ``free`` or ``hold`` (no height aiding is available offline).
    max_gap : float
        Longest interval (s) that is integrated; after a longer one the solution restarts its
        interval at the refused row without integrating the gap.

    Returns
    -------
    InsSummary

    Raises
    ------
    ConfigError
        INIT.yaml cannot be used.
    InputFileError
        IMU.csv cannot be read or is malformed (file, line, column in the message).
    OutputFileError
        NAV.csv cannot be written, or would overwrite an input.
    ValueError
        ``vertical`` is ``aided`` or ``max_gap`` is not a positive number.
    """
    vertical = VerticalMode(vertical)
    if vertical is VerticalMode.AIDED:
        raise ValueError("vertical must be 'free' or 'hold' offline: "
                         "there is no height to aid with")
    if not (isinstance(max_gap, (int, float)) and max_gap > 0.0 and math.isfinite(max_gap)):
        raise ValueError(f"max_gap must be a positive number of seconds, got {max_gap!r}")
    for source in (imu_path, init_path):
        if _same_file(out_path, source):
            raise OutputFileError(f"{os.fspath(out_path)}: is the input file "
                                  f"{os.fspath(source)}; choose another output")
    init = read_init(init_path, increments=increments)
    limits = dataclasses.replace(_DEFAULT_LIMITS, max_gap=float(max_gap))
    try:
        imu_file = open(imu_path, encoding="utf-8-sig", errors="replace")
    except OSError as exc:
        raise InputFileError(imu_path, f"cannot read: {_os_reason(exc)}") from None
    with imu_file, _AtomicTextFile(out_path) as out:
        write = out.file.write

        def emit(values):
            try:
                write(format_nav_row(values))
            except OSError as exc:
                raise OutputFileError(f"{out.path}: cannot write: {_os_reason(exc)}") from None

        try:
            write(NAV_HEADER + "\n")
        except OSError as exc:
            raise OutputFileError(f"{out.path}: cannot write: {_os_reason(exc)}") from None
        summary = mechanise(iter_imu_rows(_read_lines(imu_file, imu_path), imu_path), init,
                            increments=increments, vertical=vertical, limits=limits, emit=emit)
        out.commit()
    return dataclasses.replace(summary, imu_path=os.fspath(imu_path),
                               out_path=os.fspath(out_path))


# -- reporting ------------------------------------------------------------------------------------

def line_ranges(lines):
    """Compact text for sorted line numbers: (3, 4, 5, 9) -> '3-5, 9'."""
    parts = []
    start = prev = None
    for n in lines:
        if prev is not None and n == prev + 1:
            prev = n
            continue
        if start is not None:
            parts.append(f"{start}" if start == prev else f"{start}-{prev}")
        start = prev = n
    if start is not None:
        parts.append(f"{start}" if start == prev else f"{start}-{prev}")
    return ", ".join(parts)


def summary_lines(summary):
    """Human-readable report of an :class:`InsSummary`: one line per refusal reason (with the
    line numbers), then the one-line total. Returns a list of str without newlines."""
    imu = summary.imu_path or "IMU"
    out = []
    for reason, lines in summary.skipped.items():
        plural = "s" if len(lines) != 1 else ""
        out.append(f"{imu}: skipped {len(lines)} row{plural} ({reason}) at line{plural} "
                   f"{line_ranges(lines)}")
    by_reason = ", ".join(f"{reason} {len(lines)}" for reason, lines in summary.skipped.items())
    total = (f"{summary.rows_integrated} rows integrated, {summary.rows_skipped} skipped"
             + (f" ({by_reason})" if by_reason else ""))
    if summary.rows_seeded:
        total += f", {summary.rows_seeded} seeded the start"
    if summary.out_path:
        total += f"; wrote {summary.out_path}"
    out.append(total)
    return out



# -- autopilot logs -------------------------------------------------------------------------------

DRIFT_STEP = 0.1  # s between drift samples (10 Hz: the slowest solution of the formats read)
DRIFT_AFTER_S = (1.0, 2.0, 5.0, 10.0, 20.0, 30.0, 60.0, 120.0, 300.0, 600.0)


@dataclasses.dataclass(frozen=True, slots=True)
class Drift:
    """Our free-inertial solution minus the autopilot's, on a DRIFT_STEP grid from the start.

    t: (n,) s (log time); dr_n: (n, 3) m, NED position difference (curvilinear, at the
    autopilot's point); dv_n: (n, 3) m/s; drpy: (n, 3) rad, roll/pitch/yaw differences (yaw
    wrapped). NaN where the autopilot's solution has no sample around.
    """

    t: np.ndarray
    dr_n: np.ndarray
    dv_n: np.ndarray
    drpy: np.ndarray


@dataclasses.dataclass(frozen=True, slots=True)
class LogRun:
    """What :func:`run_log` did: the log, the initial NavState, how it was chosen (``init_from``),
    the InsSummary (skipped samples by 0-based sample index), our trajectory at every integrated
    sample (t (n,), lla (n, 3) rad/rad/m, v_eb_n (n, 3), q_nb (n, 4)) and the Drift."""

    log: object
    init: NavState
    init_from: str
    summary: InsSummary
    t: np.ndarray
    lla: np.ndarray
    v_eb_n: np.ndarray
    q_nb: np.ndarray
    drift: Drift


def imu_interval_s(imu):
    """Median interval (s) between the IMU samples of an ImuStream."""
    return float(np.median(np.diff(imu.t)))


def _initial_state(log, t0, origin):
    """The NavState at t0 from the autopilot's solution (see the module docstring), and a note."""
    sol, path = log.solution, log.path

    def span(track):
        return f"{track.source} covers {track.t[0]:.3f} to {track.t[-1]:.3f} s"

    if sol.attitude is None:
        raise InputFileError(path, "no attitude of the autopilot in the log: cannot start the SINS")
    if not sol.attitude.covers(t0):
        raise InputFileError(path, f"no attitude of the autopilot at t = {t0:.3f} s "
                                   f"({span(sol.attitude)}); choose another --start")
    if origin is not None:
        lat, lon, h = math.radians(origin[0]), math.radians(origin[1]), float(origin[2])
        where = "--origin"
    elif sol.position is None:
        raise InputFileError(path, "no global position in the log (a bench log?): give the "
                                   "place with --origin LAT_DEG,LON_DEG,H_M")
    elif not sol.position.covers(t0):
        raise InputFileError(path, f"no position of the autopilot at t = {t0:.3f} s "
                                   f"({span(sol.position)}); choose another --start")
    else:
        lat, lon, h = (float(x) for x in sol.position.at(t0))
        where = f"{sol.position.source} ({sol.height} height)"
    if sol.velocity is not None and sol.velocity.covers(t0):
        v = sol.velocity.at(t0)
        where += f", {sol.velocity.source}"
    elif origin is not None:
        v = np.zeros(3)
        where += ", at rest (no velocity in the log there)"
    else:
        raise InputFileError(path, f"no velocity of the autopilot at t = {t0:.3f} s"
                             + (f" ({span(sol.velocity)})" if sol.velocity is not None else ""))
    return (NavState(t0, lat, lon, h, np.asarray(v, dtype=float), sol.q_nb_at(t0)),
            f"{where}, {sol.attitude.source}")


def run_log(log, start, *, duration=None, vertical=VerticalMode.FREE, max_gap=DEFAULT_MAX_GAP,
            origin=None, emit=None):
    """Free-inertial SINS on a log's IMU from the autopilot's solution at ``start`` (s, log time).

    Parameters
    ----------
    log : AutopilotLog
    start : float
        The SINS starts at the first IMU sample at or after it.
    duration : float or None
        Seconds to run (None: to the end of the IMU).
    vertical : VerticalMode or str
        ``free`` or ``hold``.
    max_gap : float
        Longest interval integrated, s.
    origin : (lat_deg, lon_deg, h_m) or None
        The place to start from instead of the log's position (a bench log has none).
    emit : callable or None
        Called with the :func:`nav_row` 10-tuple after each integrated sample.

    Returns
    -------
    LogRun

    Raises
    ------
    InputFileError
        The IMU is too slow to integrate (its median interval is longer than ``max_gap``), the
        start is outside it, or the autopilot's solution is missing there.
    """
    vertical = VerticalMode(vertical)
    imu = log.imu
    t_all = imu.t
    interval = imu_interval_s(imu)
    if interval > max_gap:
        raise InputFileError(log.path, f"the IMU ({imu.source}) comes at {1.0 / interval:.2f} Hz: "
                                       f"its {interval:.2f} s intervals are longer than the "
                                       f"{max_gap:g} s the SINS integrates (--max-gap)")
    k0 = int(np.searchsorted(t_all, start))
    if not 0.0 <= start - t_all[0] or k0 >= len(t_all) - 1:
        raise InputFileError(log.path, f"--start {start:g} s is outside the IMU "
                                       f"({t_all[0]:.3f} to {t_all[-1]:.3f} s)")
    t_end = math.inf if duration is None else t_all[k0] + duration
    k1 = int(np.searchsorted(t_all, t_end, side="right"))
    init, init_from = _initial_state(log, float(t_all[k0]), origin)
    limits = dataclasses.replace(_DEFAULT_LIMITS, max_gap=float(max_gap))
    sd = Strapdown(init, increments=imu.increments, vertical=vertical, limits=limits,
                   compiled=k1 - k0 >= COMPILED_FROM_SAMPLES)
    push = sd.push_increments if imu.increments else sd.push_rates
    # Python floats: per-sample numpy scalars would cost more than the mechanisation
    t_list = t_all[k0:k1].tolist()
    g_list, a_list = imu.gyro_b[k0:k1].tolist(), imu.accel_b[k0:k1].tolist()
    if not imu.increments:
        push(t_list[0], *g_list[0], *a_list[0])  # seeds the interval at the initial time
    out = []
    skipped = {}
    accepted = Reason.ACCEPTED
    for k in range(1, len(t_list)):
        t = t_list[k]
        g, a = g_list[k], a_list[k]
        reason = push(t, g[0], g[1], g[2], a[0], a[1], a[2])
        if reason is accepted:
            out.append((t, sd.lat, sd.lon, sd.h, sd.vn, sd.ve, sd.vd, sd.q0, sd.q1, sd.q2, sd.q3))
            if emit is not None:
                emit(nav_row(sd))
        else:
            skipped.setdefault(reason, []).append(k0 + k)
    traj = np.array(out, dtype=float).reshape(-1, 11)
    # the first sample is the start: it seeds the interval (rates) or ends at it (increments)
    summary = InsSummary(len(t_list), len(out), 1,
                         {r: tuple(v) for r, v in skipped.items()}, sd.state())
    t = np.concatenate([[init.t], traj[:, 0]])
    lla = np.vstack([[init.lat, init.lon, init.h], traj[:, 1:4]])
    v = np.vstack([init.v_eb_n, traj[:, 4:7]])
    q = np.vstack([init.q_nb, traj[:, 7:11]])
    return LogRun(log, init, init_from, summary, t, lla, v, q,
                  _drift(log.solution, t, lla, v, q, origin is not None))


def _drift(sol, t, lla, v, q, moved):
    """Our trajectory against the autopilot's solution (see :class:`Drift`); ``moved``: we were
    placed elsewhere (--origin), so positions are not compared."""
    grid = np.arange(t[0], t[-1] + 1e-9, DRIFT_STEP)
    n = len(grid)
    ours = np.column_stack([np.interp(grid, t, c) for c in np.column_stack([lla, v, q]).T])
    dr = np.full((n, 3), np.nan)
    dv = np.full((n, 3), np.nan)
    drpy = np.full((n, 3), np.nan)
    for i, tg in enumerate(grid):
        if sol.position is not None and not moved and sol.position.covers(tg):
            lat, lon, h = sol.position.at(tg)
            dr[i] = earth.curvilinear_ned_difference(ours[i, 0:3], (lat, lon, h))
        if sol.velocity is not None and sol.velocity.covers(tg):
            dv[i] = ours[i, 3:6] - sol.velocity.at(tg)
        if sol.attitude.covers(tg):
            mine = frames.rpy_from_q(ours[i, 6:10] / np.linalg.norm(ours[i, 6:10]))
            theirs = frames.rpy_from_q(sol.q_nb_at(tg))
            drpy[i] = frames.wrap_pi(np.subtract(mine, theirs))
    return Drift(grid, dr, dv, drpy)


def drift_table(drift):
    """Rows (after_s, horizontal_m, height_m (ours above theirs), speed_mps (|dv|), roll_deg,
    pitch_deg, yaw_deg) at DRIFT_AFTER_S within the run and at its end; NaN where not known."""
    elapsed = drift.t - drift.t[0]
    # the end: the last sample where every quantity the autopilot has is compared
    ok = [np.isfinite(x[:, 0]) for x in (drift.dr_n, drift.dv_n, drift.drpy)]
    known = np.flatnonzero(np.logical_and.reduce([k for k in ok if k.any()] or ok))
    last = elapsed[known[-1]] if len(known) else elapsed[-1]
    marks = [s for s in DRIFT_AFTER_S if s < last - 0.5 * DRIFT_STEP] + [last]
    rows = []
    for s in marks:
        i = int(np.argmin(np.abs(elapsed - s)))
        dr, dv, da = drift.dr_n[i], drift.dv_n[i], np.degrees(drift.drpy[i])
        rows.append((float(elapsed[i]), float(np.hypot(dr[0], dr[1])), float(-dr[2]),
                     float(np.linalg.norm(dv)), *(float(x) for x in da)))
    return rows


def run_log_file(log, out_path, start, *, duration=None, vertical=VerticalMode.FREE,
                 max_gap=DEFAULT_MAX_GAP, origin=None):
    """:func:`run_log` writing NAV.csv (atomically, as :func:`run_ins`). Returns the LogRun."""
    vertical = VerticalMode(vertical)
    if vertical is VerticalMode.AIDED:
        raise ValueError("vertical must be 'free' or 'hold' offline")
    if _same_file(out_path, log.path):
        raise OutputFileError(f"{os.fspath(out_path)}: is the input file {log.path}; "
                              "choose another output")
    with _AtomicTextFile(out_path) as out:
        write = out.file.write

        def emit(values):
            write(format_nav_row(values))

        try:
            write(NAV_HEADER + "\n")
            run = run_log(log, start, duration=duration, vertical=vertical, max_gap=max_gap,
                          origin=origin, emit=emit)
        except OSError as exc:
            raise OutputFileError(f"{out.path}: cannot write: {_os_reason(exc)}") from None
        out.commit()
    return dataclasses.replace(run, summary=dataclasses.replace(run.summary,
                                                                imu_path=log.path,
                                                                out_path=os.fspath(out_path)))


def log_run_lines(run):
    """The report of a :class:`LogRun` for stderr: lines without newlines."""
    log, imu, s = run.log, run.log.imu, run.summary
    kind = "increments" if imu.increments else "rates"
    lines = [f"{log.path}: {log.format}; IMU {imu.source} ({kind}) at "
             f"{1.0 / imu_interval_s(imu):.1f} Hz, {len(imu.t)} samples over {imu.t[0]:.3f} to "
             f"{imu.t[-1]:.3f} s"]
    lines += [f"note: {n}" for n in log.notes]
    lines.append(f"started at t = {run.init.t:.3f} s from {run.init_from}")
    for reason, idx in s.skipped.items():
        times = ", ".join(f"{log.imu.t[k]:.3f}" for k in idx[:5]) + (" ..." if len(idx) > 5 else "")
        lines.append(f"skipped {len(idx)} samples ({reason}) at t = {times} s")
    lines.append(f"{s.rows_integrated} samples integrated over {run.t[-1] - run.t[0]:.3f} s, "
                 f"{s.rows_skipped} skipped" + (f"; wrote {s.out_path}" if s.out_path else ""))
    lines.append("free-inertial drift, ours minus the autopilot's:")
    lines.append("  after_s  horiz_m  height_m  speed_mps  roll_deg  pitch_deg  yaw_deg")
    for row in drift_table(run.drift):
        lines.append("  " + "  ".join(f"{x:{w}.{p}f}" for x, (w, p) in zip(
            row, ((7, 1), (7, 2), (8, 2), (9, 3), (8, 3), (9, 3), (7, 3)), strict=True)))
    return lines
