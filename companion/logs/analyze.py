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
import json
import os

import numpy as np

from companion import ins
from companion.errors import InputFileError, OutputFileError
from companion.logs import autopilot_vision, imu_figures, imu_stats, readers, verdict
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
    """Analyse PATH into out_dir (created) by its kind; options go to the kind's analyzer (each
    takes progress: None, or a callable given the name of each stage as it starts, STAGES[kind]
    of them)."""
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
                          max_gap=ins.DEFAULT_MAX_GAP, config=None, autopilot_log=None, csv=False,
                          progress=None):
    """The autopilot-log report (see the module docstring). config: the service config whose
    ``imu:`` the measured IMU is judged against (default: the shipped companion.yaml). Returns a
    :class:`Report`. csv: every plotted series also as CSV in out_dir/csv/."""
    if autopilot_log is not None:
        raise InputFileError(path, "--autopilot-log goes with a session; this is an autopilot log")
    step = progress or (lambda stage: None)
    step("reading the log")
    log = readers.read_log(path)
    settings = verdict.imu_settings(config)
    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as exc:
        raise OutputFileError(f"{out_dir}: cannot create: {exc.strerror or exc}") from None
    timing = imu_timing(log.imu)
    integrable = timing.rate_hz >= verdict.RATE_FAIL_HZ and timing.median_s <= max_gap
    step("characterising the IMU")
    st = imu_statistics(log) if integrable else {}
    step("drawing the IMU")
    figures = [_save(imu_figures.imu_figure(log, timing, st), out_dir, "imu.png")]
    if st.get("gyro_allan") is not None:
        figures.append(_save(imu_figures.allan_figure(log, st, settings), out_dir, "allan.png"))
    step("the free-inertial run")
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
    step("the autopilot's vision, the report")
    vision = autopilot_vision.summary(log)
    if vision is not None and vision.get("received"):
        figures.append(_save(autopilot_vision.figure(vision, os.path.basename(path),
                                                     "t, s from the log's start"), out_dir, "vision.png"))
    checks = (verdict.imu_checks(log, timing, run, why_not, st, settings, max_gap)
              + verdict.vision_checks(vision))
    text = "\n".join(_markdown(log, timing, integrable, run, why_not, figures, checks, st, settings,
                                vision))
    report = os.path.join(out_dir, "report.md")
    summary = _summary(log, timing, run, why_not, st, settings, vision, checks)
    for target, content in ((report, text), (os.path.join(out_dir, "summary.json"),
                                              json.dumps(summary, indent=1, allow_nan=False))):
        try:
            with open(target, "w", encoding="utf-8") as f:
                f.write(content)
        except OSError as exc:
            raise OutputFileError(f"{target}: cannot write: {exc.strerror or exc}") from None
    if csv:
        from companion.logs import csv_export

        csv_export.autopilot_log(out_dir, log, st, run, vision)
    lines = [f"{path}: {log.format}, IMU {log.imu.source} at {timing.rate_hz:.1f} Hz"
             + (f", {len(timing.gaps)} gaps" if integrable else " (too slow to integrate)"),
             f"verdict: {verdict.overall(checks)} ("
             + ", ".join(f"{c.name} {c.result}" for c in checks if c.result != verdict.PASS) + ")"]
    if run is not None:
        end = ins.drift_table(run.drift)[-1]
        lines.append(f"free-inertial from t = {run.init.t:.3f} s: after {end[0]:.1f} s "
                     f"{_fmt(end[1])} m horizontal, {_fmt(end[2])} m height, yaw {_fmt(end[6])} "
                     "deg")
    else:
        lines.append(f"no free-inertial run: {why_not}")
    return Report(report, tuple(figures), log.truncated, tuple(lines), verdict.overall(checks),
                  None if integrable else f"the IMU at {timing.rate_hz:.2f} Hz cannot be integrated")


def imu_statistics(log):
    """The IMU's characterisation (:func:`companion.logs.imu_stats.characterise`)."""
    return imu_stats.characterise(log)


def _summary(log, timing, run, why_not, st, settings, vision, checks):
    """summary.json of an autopilot log: the verdict and the report's numbers (strict JSON)."""
    from companion.logs.session_analysis import _plain

    def allan(a):
        return None if a is None else {"noise_density": a.noise_density,
                                       "bias_instability": a.bias_instability, "segment_s": a.segment}

    out = {**verdict.as_json(checks), "log": log.path, "format": log.format, "info": log.info,
           "imu": {"source": log.imu.source, "samples": len(log.imu.t), "rate_hz": timing.rate_hz,
                   "gaps": len(timing.gaps), "longest_gap_s": timing.gaps[0][1] if timing.gaps else 0.0,
                   "backwards": timing.backwards, "stationary_s": st.get("still"),
                   "gyro_allan_rad_s": allan(st.get("gyro_allan")),
                   "accel_allan_m_s2": allan(st.get("accel_allan")),
                   "gyro_bias_dph": st.get("gyro_bias_dph"), "accel_bias_mps2": st.get("accel_bias_mps2"),
                   "vibration_max_m_s2": st.get("vibration_max"), "clipping": st.get("clipping")},
           "imu_settings": settings, "messages": [list(m) for m in log.messages],
           "modes": [[m.t, m.mode, m.armed] for m in log.modes],
           "free_inertial": None if run is None else {
               "start_s": run.init.t, "drift": [list(r) for r in ins.drift_table(run.drift)],
               "columns": ["after_s", "horizontal_m", "height_m", "speed_m_s", "roll_deg", "pitch_deg",
                           "yaw_deg"]},
           "free_inertial_why_not": why_not,
           "vision": None if vision is None else {k: v for k, v in vision.items()
                                                  if not isinstance(v, np.ndarray) and k != "test_ratio"},
           "truncated": None if log.truncated is None else dataclasses.asdict(log.truncated)}
    if vision is not None and vision.get("test_ratio"):
        out["vision"]["test_ratio"] = {k: v for k, v in vision["test_ratio"].items()
                                       if k not in ("t", "values")}
    return _plain(out)


def _drift_figure(run):
    d = run.drift
    ref = "the RTK reference" if run.log.format == "ansfl" else "the autopilot's solution"
    fig, (ax_r, ax_v, ax_a) = _figure(3, f"{os.path.basename(run.log.path)}: free-inertial SINS "
                                         f"minus {ref}", fast=True)
    for i, name in enumerate(("north", "east", "down")):
        ax_r.plot(d.t, d.dr_n[:, i], label=name)
        ax_v.plot(d.t, d.dv_n[:, i], label=name)
    for i, name in enumerate(("roll", "pitch", "yaw")):
        ax_a.plot(d.t, np.degrees(d.drpy[:, i]), label=name)
    for ax, unit, values, what in ((ax_r, "position error, m", d.dr_n, "position"),
                                   (ax_v, "velocity error, m/s", d.dv_n, "velocity"),
                                   (ax_a, "attitude error, deg", d.drpy, "attitude")):
        ax.set_ylabel(unit, fontsize=8)
        if not np.isfinite(values).any():  # an empty panel says why
            ax.text(0.5, 0.5, f"the log has no {what} to compare with", transform=ax.transAxes,
                    ha="center", va="center", fontsize=9, color="gray")
        else:
            ax.legend(loc="upper left", fontsize=8)
        ax.grid(alpha=0.3)
    ax_a.set_xlabel("t, s from the log's start")
    return fig


def _modes_figure(log):
    fig, (ax_m, ax_g) = _figure(2, f"{os.path.basename(log.path)}: modes and GNSS", fast=True)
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


def _markdown(log, timing, integrable, run, why_not, figures, checks, st, settings, vision):
    imu, sol, info = log.imu, log.solution, log.info
    names = {os.path.basename(f) for f in figures}
    reference = "the reference" if log.format == "ansfl" else "the autopilot's"
    out = [f"# {os.path.basename(log.path)}", ""]
    out += verdict.markdown(checks, "Can I land on this IMU? The docs' checks (docs/logs.md, \"How to "
                            "judge an IMU\"), then the measured noise and biases against the filter's "
                            f"`imu:` settings (`{settings['file']}`).")
    sitl = {True: "yes (simulated sensors)", False: "no", None: "cannot tell"}[info.get("sitl")]
    out += ["## The log", "",
            f"- file: `{log.path}` ({os.path.getsize(log.path)} bytes), format {log.format}",
            f"- hardware: {info.get('hardware') or 'not logged'}; "
            f"firmware: {info.get('firmware') or 'not logged'}"
            + (f"; vehicle: {info['vehicle']}" if info.get("vehicle") else "") + f"; SITL: {sitl}",
            f"- IMU: {imu.source}, {'increments' if imu.increments else 'rates'}, body axes FRD, "
            f"{len(imu.t)} samples over {imu.t[0]:.3f} to {imu.t[-1]:.3f} s "
            "(t: seconds from the log's start)",
            f"- reference solution: {info.get('reference', reference)}"]
    for name in ("position", "velocity", "attitude"):
        tr = getattr(sol, name)
        out.append(f"- {reference} {name}: " + ("none (see the notes)" if tr is None else
                   f"{tr.source}, {len(tr.t)} samples over {tr.t[0]:.3f} to {tr.t[-1]:.3f} s"))
    if sol.position is not None:
        height = "ellipsoidal (WGS-84)" if sol.height == "ellipsoidal" else "above mean sea level"
        out.append(f"- height: {height}")
    if log.truncated is not None:
        tr = log.truncated
        out.append(f"- **truncated**: read up to byte {tr.offset} of {tr.size} ({tr.problem})")
    out += [f"- note: {n}" for n in log.notes]
    out += ["", "## IMU rate and gaps", ""]
    if not integrable:
        out += [f"Median interval {timing.median_s:.3f} s ({timing.rate_hz:.2f} Hz): a telemetry-rate "
                "stream, not an IMU the SINS can integrate; no gaps table, no characterisation.", ""]
    else:
        out += [f"Median interval {timing.median_s * 1e3:.3f} ms ({timing.rate_hz:.2f} Hz); "
                f"{len(timing.gaps)} intervals longer than {GAP_FACTOR:g} medians; "
                f"{timing.backwards} intervals with time not increasing.", ""]
        if timing.gaps:
            out += ["| at t, s | gap, s |", "|---:|---:|"]
            out += [f"| {t:.3f} | {g:.3f} |" for t, g in timing.gaps[:10]]
            if len(timing.gaps) > 10:
                out.append(f"| ... | {len(timing.gaps) - 10} more |")
            out.append("")
    out += ["![IMU](imu.png)", ""] if "imu.png" in names else []
    if integrable:
        out += characterisation(st, settings) + (["![Allan deviation](allan.png)", ""]
                                                  if "allan.png" in names else [])
    out += [f"## Free-inertial drift against {reference} solution", ""]
    if run is None:
        out += [f"Not computed: {why_not}.", ""]
    else:
        s = run.summary
        out += [f"Our SINS starts at t = {run.init.t:.3f} s from {run.init_from} and runs on "
                f"the IMU alone ({s.rows_integrated} samples integrated, {s.rows_skipped} "
                f"skipped). Ours minus {reference}; height positive when ours is above:", "",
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
    if "modes.png" in names:
        out += ["", "![modes](modes.png)"]
    out += ["", "## The autopilot's messages", ""]
    if log.messages:
        out += ["| t, s | severity | text |", "|---:|---|---|"]
        out += [f"| {t:.3f} | {sev or ''} | {text.strip().replace('|', '/')} |"
                for t, sev, text in log.messages[:60]]
        if len(log.messages) > 60:
            out.append(f"| ... | | {len(log.messages) - 60} more (summary.json has them all) |")
    else:
        out.append("None in the log.")
    out.append("")
    if log.format in ("DataFlash", "ULog"):
        out += autopilot_vision.markdown(vision, os.path.basename(log.path))
        out += ["![vision](vision.png)", ""] if "vision.png" in names else []
    return out


def characterisation(st, settings):
    """The IMU characterisation section (lines): at rest, Allan, implied biases, vibration,
    clipping."""
    out = ["## The IMU characterised", ""]
    dph = imu_stats.DEG_H
    if st.get("still") is not None:
        a, b = st["still"]
        r, ga, aa = st["rest"], st["gyro_allan"], st["accel_allan"]
        out += [f"Stationary from t = {a:.1f} to {b:.1f} s ({b - a:.0f} s). Per axis (x forward, y right, "
                "z down), against the filter's `imu:` settings:", "",
                "| | x | y | z | imu: setting |", "|---|---:|---:|---:|---|",
                "| gyro mean at rest, deg/h | " + " | ".join(f"{v / dph:.1f}" for v in r["gyro_mean"])
                + f" | gyro_bias_dph {settings['gyro_bias_dph']:g} (1 sigma; earth rate up to 15 deg/h "
                "included) |",
                "| gyro noise density (Allan), deg/h/rtHz | "
                + " | ".join(f"{v / dph:.2f}" for v in ga.noise_density)
                + f" | gyro_noise_dph_rthz {settings['gyro_noise_dph_rthz']:g} |",
                "| gyro bias instability (Allan), deg/h | "
                + " | ".join(f"{v / dph:.2f}" for v in ga.bias_instability)
                + (" | an upper bound: the segment ends before the deviation's minimum |" if ga.bound
                   else " | |"),
                "| accel mean at rest, m/s^2 | " + " | ".join(f"{v:.4f}" for v in r["accel_mean"])
                + f" | norm {r['accel_norm']:.4f}: {r['accel_norm_minus_g']:+.4f} from 9.80665 |",
                "| accel noise density (Allan), m/s^2/rtHz | "
                + " | ".join(f"{v:.2e}" for v in aa.noise_density)
                + f" | accel_noise_mps2_rthz {settings['accel_noise_mps2_rthz']:g} |",
                "| accel bias instability (Allan), m/s^2 | "
                + " | ".join(f"{v:.2e}" for v in aa.bias_instability)
                + (" (upper bounds)" if aa.bound else "")
                + f" | accel_bias_mps2 {settings['accel_bias_mps2']:g} (1 sigma) |", ""]
    else:
        out += ["No stationary segment of 10 s or more (the rate's spread under 2.9 deg/s and |f|'s "
                "under 0.05 m/s^2 in every second): no Allan deviation, no biases at rest.", ""]
    imp = st.get("implied")
    if imp is not None:
        whose = "the reference" if st.get("reference_is_truth") else "the autopilot"
        out += [f"Against {whose}'s own attitude "
                f"(median of {imp['windows']} windows of "
                f"{imu_stats.BIAS_WINDOW_S:g} s; its attitude error included): gyro bias "
                + " / ".join(f"{v / dph:.1f}" for v in imp["gyro_b"]) + " deg/h (x / y / z)"
                + ("" if imp["accel_n"] is None else "; accelerometer error in NED "
                   + " / ".join(f"{v:.3f}" for v in imp["accel_n"]) + " m/s^2 (north / east / down)")
                + ".", ""]
    if st.get("vibration_max") is not None:
        out.append(f"Vibration: {st['vibration_max']:.2f} m/s^2 ({st['vibration_source']}).")
    if st.get("clipping") is not None:
        out.append(f"Clipping: {st['clipping']} ({st['clipping_source']}).")
    return out + [""]


# -- recorded sessions ----------------------------------------------------------------------------


ANALYZERS = {"autopilot log": analyze_autopilot_log, "session": analyze_session}
STAGES = {"autopilot log": 5, "session": 4}  # how many times each analyzer calls progress
