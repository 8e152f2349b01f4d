"""``companion analyze PATH --out DIR``: DIR/report.md with its PNG figures beside it.

What PATH is decides what is analysed (:func:`input_kind`, then :data:`ANALYZERS`):

``autopilot log``
    A file :func:`companion.logs.readers.read_log` reads (ArduPilot DataFlash, PX4 ULog, MAVLink
    tlog, the ansfl CSV pair): the IMU's rate and gaps (``imu.png``), our free-inertial SINS
    from the autopilot's own solution against that solution (``drift.png``, through
    :func:`companion.ins.run_log`), and the modes, arming and GNSS fix timeline where the log has
    them (``modes.png``).

``session``
    A folder ``companion run`` recorded, or a recording root: :mod:`companion.logs.session_analysis`.

Figures are drawn on :class:`matplotlib.figure.Figure` objects with the Agg canvas (no pyplot
state, no display).
"""

import dataclasses
import os

import numpy as np

from companion import ins
from companion.errors import InputFileError, OutputFileError
from companion.logs import readers
from companion.logs.report import GAP_FACTOR, Report
from companion.logs.report import figure as _figure
from companion.logs.report import fmt as _fmt
from companion.logs.report import save as _save
from companion.logs.session_analysis import analyze_session


def input_kind(path):
    """The kind of input PATH is (a key of :data:`ANALYZERS`); InputFileError when none."""
    path = os.fspath(path)
    if os.path.isdir(path):
        return "session"
    if not os.path.exists(path):
        raise InputFileError(path, "no such file")
    return "autopilot log"


def analyze(path, out_dir, **options):
    """Analyse PATH into out_dir (created) by its kind; options go to the kind's analyzer."""
    return ANALYZERS[input_kind(path)](os.fspath(path), os.fspath(out_dir), **options)


# -- autopilot logs -------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True, slots=True)
class ImuTiming:
    """rate_hz: 1 / median interval; gaps: (t s, length s) of the intervals longer than
    GAP_FACTOR medians, longest first; backwards: intervals <= 0 (time not increasing)."""

    rate_hz: float
    median_s: float
    gaps: tuple
    backwards: int


def imu_timing(imu):
    """The :class:`ImuTiming` of an ImuStream."""
    dt = np.diff(imu.t)
    median = float(np.median(dt))
    idx = np.flatnonzero(dt > GAP_FACTOR * median)
    idx = idx[np.argsort(-dt[idx], kind="stable")]
    return ImuTiming(1.0 / median, median, tuple((float(imu.t[i]), float(dt[i])) for i in idx),
                     int(np.sum(dt <= 0.0)))


def default_start(log, origin=None):
    """The first IMU time at which the autopilot's solution needed to start the SINS exists."""
    sol = log.solution
    tracks = [sol.attitude] + ([sol.position, sol.velocity] if origin is None else [])
    firsts = [tr.t[0] for tr in tracks if tr is not None]
    return max([float(log.imu.t[0]), *firsts])


def analyze_autopilot_log(path, out_dir, *, start=None, duration=60.0, origin=None,
                          max_gap=ins.DEFAULT_MAX_GAP):
    """The autopilot-log report (see the module docstring). Returns a :class:`Report`."""
    log = readers.read_log(path)
    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as exc:
        raise OutputFileError(f"{out_dir}: cannot create: {exc.strerror or exc}") from None
    timing = imu_timing(log.imu)
    figures = [_save(_imu_figure(log, timing), out_dir, "imu.png")]
    run, why_not = None, None
    t_start = default_start(log, origin) if start is None else start
    try:
        run = ins.run_log(log, t_start, duration=duration, max_gap=max_gap, origin=origin)
    except InputFileError as exc:
        why_not = exc.problem
    if run is not None:
        figures.append(_save(_drift_figure(run), out_dir, "drift.png"))
    if log.modes or log.gps is not None:
        figures.append(_save(_modes_figure(log), out_dir, "modes.png"))
    text = _markdown(log, timing, run, why_not, figures)
    report = os.path.join(out_dir, "report.md")
    try:
        with open(report, "w", encoding="utf-8") as f:
            f.write(text)
    except OSError as exc:
        raise OutputFileError(f"{report}: cannot write: {exc.strerror or exc}") from None
    lines = [f"{path}: {log.format}, IMU {log.imu.source} at {timing.rate_hz:.1f} Hz, "
             f"{len(timing.gaps)} gaps"]
    if run is not None:
        end = ins.drift_table(run.drift)[-1]
        lines.append(f"free-inertial from t = {run.init.t:.3f} s: after {end[0]:.1f} s "
                     f"{_fmt(end[1])} m horizontal, {_fmt(end[2])} m height, yaw {_fmt(end[6])} "
                     "deg")
    else:
        lines.append(f"no free-inertial run: {why_not}")
    return Report(report, tuple(figures), log.truncated, tuple(lines))


def _imu_figure(log, timing):
    imu = log.imu
    fig, (ax_dt, ax_norm) = _figure(2, f"{os.path.basename(log.path)}: IMU {imu.source}")
    dt = np.diff(imu.t)
    ax_dt.semilogy(imu.t[1:], np.where(dt > 0, dt, np.nan) * 1e3, ".", ms=2)
    ax_dt.axhline(GAP_FACTOR * timing.median_s * 1e3, color="r", lw=0.8,
                  label=f"gap: > {GAP_FACTOR:g} x median ({timing.rate_hz:.1f} Hz)")
    ax_dt.set_ylabel("interval, ms")
    ax_dt.legend(loc="upper right", fontsize=8)
    # norms of rates: per-sample increments are divided by the interval
    span = np.diff(imu.t, prepend=np.nan) if imu.increments else np.ones(len(imu.t))
    with np.errstate(invalid="ignore", divide="ignore"):
        w = np.degrees(np.linalg.norm(imu.gyro_b, axis=1) / span)
        f = np.linalg.norm(imu.accel_b, axis=1) / span
    ax_norm.plot(imu.t, f, lw=0.5, label="|f_ib_b|, m/s^2")
    ax_norm.plot(imu.t, w, lw=0.5, label="|omega_ib_b|, deg/s")
    ax_norm.set_ylabel("norm")
    ax_norm.set_xlabel("t, s from the log's start")
    ax_norm.legend(loc="upper right", fontsize=8)
    return fig


def _drift_figure(run):
    d = run.drift
    fig, (ax_r, ax_v, ax_a) = _figure(3, f"{os.path.basename(run.log.path)}: free-inertial SINS "
                                         "minus the autopilot's solution")
    for i, name in enumerate("NED"):
        ax_r.plot(d.t, d.dr_n[:, i], label=f"d{name}")
        ax_v.plot(d.t, d.dv_n[:, i], label=f"dv{name}")
    for i, name in enumerate(("roll", "pitch", "yaw")):
        ax_a.plot(d.t, np.degrees(d.drpy[:, i]), label=name)
    for ax, unit in ((ax_r, "position, m"), (ax_v, "velocity, m/s"), (ax_a, "attitude, deg")):
        ax.set_ylabel(unit)
        ax.legend(loc="upper left", fontsize=8)
        ax.grid(alpha=0.3)
    ax_a.set_xlabel("t, s from the log's start")
    return fig


def _modes_figure(log):
    fig, (ax_m, ax_g) = _figure(2, f"{os.path.basename(log.path)}: modes and GNSS")
    end = float(log.imu.t[-1])
    names = sorted({m.mode for m in log.modes})
    for i, m in enumerate(log.modes):
        t1 = log.modes[i + 1].t if i + 1 < len(log.modes) else end
        y = names.index(m.mode)
        ax_m.barh(y, t1 - m.t, left=m.t, height=0.8, color="C3" if m.armed else "C0")
    ax_m.set_yticks(range(len(names)), names, fontsize=7)
    ax_m.set_title("mode (red: armed, blue: disarmed)", fontsize=8)
    if log.gps is not None:
        ax_g.step(log.gps.t, log.gps.values[:, 0], where="post", label="fix type")
        ax_g.step(log.gps.t, log.gps.values[:, 1], where="post", label="satellites")
        ax_g.legend(loc="upper right", fontsize=8)
    ax_g.set_title(f"GNSS ({log.gps.source})" if log.gps is not None else "no GNSS in the log",
                   fontsize=8)
    ax_g.set_xlabel("t, s from the log's start")
    return fig


def _markdown(log, timing, run, why_not, figures):
    imu, sol = log.imu, log.solution
    out = [f"# {os.path.basename(log.path)}", "",
           f"- file: `{log.path}` ({os.path.getsize(log.path)} bytes), format {log.format}",
           f"- IMU: {imu.source}, {'increments' if imu.increments else 'rates'}, body axes FRD, "
           f"{len(imu.t)} samples over {imu.t[0]:.3f} to {imu.t[-1]:.3f} s "
           "(t: seconds from the log's start)"]
    for name in ("position", "velocity", "attitude"):
        tr = getattr(sol, name)
        out.append(f"- autopilot's {name}: " + ("not in the log" if tr is None else
                   f"{tr.source}, {len(tr.t)} samples over {tr.t[0]:.3f} to {tr.t[-1]:.3f} s"))
    height = "ellipsoidal (WGS-84)" if sol.height == "ellipsoidal" else "above mean sea level"
    out.append(f"- height: {height}")
    if log.truncated is not None:
        tr = log.truncated
        out.append(f"- **truncated**: read up to byte {tr.offset} of {tr.size} ({tr.problem})")
    out += [f"- note: {n}" for n in log.notes]
    out += ["", "## IMU rate and gaps", "",
            f"Median interval {timing.median_s * 1e3:.3f} ms ({timing.rate_hz:.2f} Hz); "
            f"{len(timing.gaps)} intervals longer than {GAP_FACTOR:g} medians; "
            f"{timing.backwards} intervals with time not increasing.", ""]
    if timing.gaps:
        out += ["| at t, s | gap, s |", "|---:|---:|"]
        out += [f"| {t:.3f} | {g:.3f} |" for t, g in timing.gaps[:10]]
        if len(timing.gaps) > 10:
            out.append(f"| ... | {len(timing.gaps) - 10} more |")
        out.append("")
    out += ["![IMU](imu.png)", "", "## Free-inertial drift against the autopilot's solution", ""]
    if run is None:
        out += [f"Not computed: {why_not}.", ""]
    else:
        s = run.summary
        out += [f"Our SINS starts at t = {run.init.t:.3f} s from {run.init_from} and runs on "
                f"the IMU alone ({s.rows_integrated} samples integrated, {s.rows_skipped} "
                "skipped). Ours minus the autopilot's; height positive when ours is above:", "",
                "| after, s | horizontal, m | height, m | speed, m/s | roll, deg | pitch, deg "
                "| yaw, deg |", "|---:|---:|---:|---:|---:|---:|---:|"]
        for row in ins.drift_table(run.drift):
            out.append("| " + " | ".join([_fmt(row[0], 1)] + [_fmt(x) for x in row[1:]]) + " |")
        out += ["", "![drift](drift.png)", ""]
    out += ["## Modes", ""]
    if log.modes:
        out += ["| from t, s | mode | armed |", "|---:|---|---|"]
        out += [f"| {m.t:.3f} | {m.mode} | {'yes' if m.armed else 'no'} |" for m in log.modes]
    else:
        out.append("The log has no modes.")
    if any(f.endswith("modes.png") for f in figures):
        out += ["", "![modes](modes.png)"]
    return "\n".join(out) + "\n"


# -- recorded sessions ----------------------------------------------------------------------------


ANALYZERS = {"autopilot log": analyze_autopilot_log, "session": analyze_session}
