"""``companion analyze SESSION``: the report on a recorded ``companion run`` session.

A folder ``companion run`` recorded (:mod:`companion.logs.recording`), or a recording root
(its newest session): the session is replayed through the same core
(:func:`companion.logs.replay.replay`, bit-identical) with a hook that samples the Session as
it goes, and read beside its recorded events and tlog. Figures: the timeline of phases,
alignments, resets and the output starting and stopping (``timeline.png``); the solution and
its sigma, sampled every SAMPLE_S of IMU time (``nav.png``, ``sigma.png``); the NIS of every
fix against the chi-square band and the gate (``nis.png``); the fix outcomes by reason
(``fixes.png``); the IMU's intervals, the rate the Session measured, the TIMESYNC offset
(``imu.png``); what was sent (our VISION_POSITION_ESTIMATE from the tlog) against the
autopilot's own estimate and, when a ``truth.csv`` is in the session folder or its parent,
against truth, with the wrong positions (``output.png``). ``summary.json`` holds the numbers
of the report. See docs/logs.md, "Sessions".
"""

import collections
import contextlib
import dataclasses
import math
import os

import numpy as np

from companion.errors import InputFileError, OutputFileError
from companion.logs import autopilot_vision, readers, replay, verdict
from companion.logs.report import GAP_FACTOR, Report
from companion.logs.report import fmt as _fmt
from companion.logs.report import save as _save
from companion.logs.session_figures import (NIS_BAND, NIS_WINDOW, SAMPLE_S, T_LABEL,  # noqa: F401
                                            fixes_figure, imu_session_figure, nav_figure, nis_figure,
                                            output_figure, sigma_figure, timeline_figure)
from companion.logs.session_report import STAMP_OFF_S, session_markdown


WRONG_POSITION_PROBABILITY = 1.0 - 1e-9  # a wrong position: d^2 above chi2_3 of this (44.8)
TRACK_MAX_GAP_S = 0.5  # the autopilot's estimate and truth are not interpolated over longer gaps
TRUTH_FILE = "truth.csv"
TRUTH_COLUMNS = ("usec", "x_m", "y_m", "z_m")


class _Sampler:
    """The replay's ``on_call`` hook: the Session's state after each call. nav rows: (now_ns,
    IMU t s, lat, lon rad, h m, v_eb_n (3) m/s, roll, pitch, yaw rad, sqrt(diag P) (15)), one
    every SAMPLE_S of IMU time and one at each new alignment; calls: (now_ns, the latest IMU
    time_usec or -1); timesync: (now_ns, converged, offset_ns, last_rtt_ns) at each change;
    imu_rate: (now_ns, Hz) at each tick_second; events: (now_ns, event) as replayed."""

    def __init__(self):
        self.session = None
        self.nav, self.calls, self.timesync, self.imu_rate, self.events = [], [], [], [], []
        self._estimator, self._next_t, self._ts_key = None, -math.inf, None

    def __call__(self, session, record):
        n = int(record["n"])
        self.session = session
        est = session.estimator
        if est is not None and (est is not self._estimator or est.sins.t >= self._next_t):
            nav = est.nav()
            with np.errstate(invalid="ignore"):
                sd = np.sqrt(np.diag(est.P))
            self.nav.append((n, nav.t, nav.lat, nav.lon, nav.h, *nav.v_eb_n, *nav.rpy, *sd))
            self._estimator = est
            # the 1e-6 slack: k * 0.005 s sums to a multiple of 0.1 s only to rounding
            self._next_t = (math.floor(nav.t / SAMPLE_S + 1e-6) + 1) * SAMPLE_S - 1e-6
        imu_us = session.imu_time_usec
        self.calls.append((n, -1 if imu_us is None else imu_us))
        ts = session.timesync
        key = (ts.converged, ts.offset_ns, ts.last_rtt_ns)
        if key != self._ts_key:
            self._ts_key = key
            self.timesync.append((n, *key))
        if record["c"] == "tick_second":
            self.imu_rate.append((n, math.nan if session.imu_rate_hz is None else session.imu_rate_hz))
        self.events += [(n, e) for e in session.events]


def _check_records(folder, records):
    """Refuse a core record that is whole JSON but not a call replay can make (InputFileError),
    before replay meets it, by the replay's own checks (replay.CALLS, replay.call_time_args);
    returns [(now_ns, event)] of the recorded events."""
    events, n = [], None
    for i, record in enumerate(records):
        if "e" in record:
            if not isinstance(record["e"], dict):
                raise InputFileError(folder, f"core record {i + 1}: an event that is not an object")
            events.append((n, record["e"]))
            continue
        problem = None
        if record.get("c") not in replay.CALLS:
            problem = f"unknown call {str(record.get('c'))[:40]!r}"
        elif not isinstance(record.get("a", []), list):
            problem = "no argument list 'a'"
        else:
            try:
                n, _ = replay.call_time_args(record)
            except replay.CALL_ERRORS as exc:
                problem = f"a malformed call ({type(exc).__name__}: {str(exc)[:80]})"
        if problem is not None:
            raise InputFileError(folder, f"core record {i + 1} after the header: {problem}")
    return events


def _read_tlog(folder, unix0_ns):
    """The session's tlog parts decoded: [(t s from the recording's start, message)], a
    readers.Truncation when the last part ends inside a record (else None), the parts' count."""
    from companion import mavlink_io

    parts = sorted(folder.glob("session-[0-9][0-9][0-9][0-9].tlog"))
    codec = mavlink_io.Codec(255)
    out, cut = [], None
    for k, path in enumerate(parts):
        packets = replay.read_tlog(path)
        used, size = sum(8 + len(p) for _, p in packets), path.stat().st_size
        if used < size:
            if k < len(parts) - 1:
                raise InputFileError(path, f"byte {used}: a cut record, and a later part follows")
            cut = readers.Truncation(used, size, f"{path.name}: its last record is cut")
        for unix_us, data in packets:
            t = (unix_us * 1000 - unix0_ns) * 1e-9
            out += [(t, msg) for msg in codec.feed(data)]
    return out, cut, len(parts)


def _tlog_missing(folder, result, messages):
    """A readers.Truncation when the core made navigation outputs but the tlog, missing or empty,
    holds no message: the tlog was lost or cut (a crash, a copy cut short), not a session that
    sent nothing; else None. (A tlog cut inside a record is _read_tlog's.)"""
    if messages:
        return None
    sent = len(replay.nav_messages(result.outputs))
    if not sent:
        return None
    why = replay.tlog_cut(folder) or "the tlog holds no message"
    size = sum(p.stat().st_size for p in folder.glob("session-[0-9][0-9][0-9][0-9].tlog"))
    return readers.Truncation(0, size, f"{why}, though the core log's replay sent {sent} navigation "
                                       "outputs: the tlog is missing or cut; what was sent is not known")


def _read_truth(path):
    """truth.csv -> (usec (n,) int, r (n, 3) m): our VPE clock, the true IMU point in the output
    frame. InputFileError (with the line) for anything else."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as exc:
        raise InputFileError(path, f"cannot read: {exc.strerror or exc}") from None
    try:
        lines = data.decode("utf-8").splitlines()
    except UnicodeDecodeError as exc:  # a binary file: it was a traceback
        raise InputFileError(path, f"byte {exc.start}: not UTF-8 text (a CSV of usec,x_m,y_m,z_m)") from None
    if not lines:
        raise InputFileError(path, "empty file")
    names = [c.strip() for c in lines[0].split(",")]
    if any(c not in names for c in TRUTH_COLUMNS):
        raise InputFileError(path, f"the header must name {', '.join(TRUTH_COLUMNS)}", line=1)
    cols = [names.index(c) for c in TRUTH_COLUMNS]
    rows = []
    for k, line in enumerate(lines[1:], start=2):
        fields = line.split(",")
        try:
            row = [float(fields[c]) for c in cols]
        except (ValueError, IndexError):
            raise InputFileError(path, "not a row of numbers", line=k) from None
        if not all(math.isfinite(x) for x in row) or (rows and row[0] <= rows[-1][0]):
            raise InputFileError(path, "not finite, or usec not increasing", line=k)
        rows.append(row)
    if len(rows) < 2:
        raise InputFileError(path, "fewer than two rows")
    a = np.array(rows)
    return a[:, 0].astype(np.int64), a[:, 1:]


def _interp(tq, t, values, max_gap):
    """values (n, k) on increasing t, linearly at tq (m,) -> (m, k); NaN outside t or across an
    interval longer than max_gap."""
    out = np.full((len(tq), values.shape[1]), np.nan)
    if len(t) < 2:
        return out
    i = np.clip(np.searchsorted(t, tq, side="right"), 1, len(t) - 1)
    ok = (tq >= t[0]) & (tq <= t[-1]) & (t[i] - t[i - 1] <= max_gap)
    for j in range(values.shape[1]):
        out[ok, j] = np.interp(tq[ok], t, values[:, j])
    return out


def _step_at(n, times, values):
    """The value in force at each n (values[k] from times[k] on); None before the first."""
    k = np.searchsorted(times, n, side="right") - 1
    return [values[j] if j >= 0 else None for j in k]


def _sent(messages, t0_ns, calls, timesync):
    """Our VISION_POSITION_ESTIMATEs from the tlog: dict of arrays. t: send time (s from the
    start), usec, r (n, 3) m and rpy (n, 3) rad in the output frame, P (n, 3, 3) m^2, imu_us:
    the state's time on the autopilot's clock (usec through the TIMESYNC offset in force, or
    before it converged, the latest IMU time at the send)."""
    from companion import mavlink_io

    vpe = [(t, m) for t, m in messages if m.get_srcComponent() == mavlink_io.COMPONENT_ID
           and m.get_type() == "VISION_POSITION_ESTIMATE"]
    idx = [0, 1, 2, 1, 6, 7, 2, 7, 11]  # the position block of the upper-triangular 6 x 6
    out = {"t": np.array([t for t, _ in vpe]), "usec": np.array([m.usec for _, m in vpe], dtype=np.int64),
           "r": np.array([[m.x, m.y, m.z] for _, m in vpe]).reshape(-1, 3),
           "rpy": np.array([[m.roll, m.pitch, m.yaw] for _, m in vpe]).reshape(-1, 3),
           "P": np.array([[m.covariance[i] for i in idx] for _, m in vpe]).reshape(-1, 3, 3),
           "reset_counter": np.array([m.reset_counter for _, m in vpe], dtype=int)}
    # our clock at the send: the tlog keeps whole us, so up to 1 us before the call that sent it
    send_ns = np.array([int(round(t * 1e9)) + t0_ns + 1000 for t, _ in vpe], dtype=np.int64)
    ts_n = np.array([row[0] for row in timesync], dtype=np.int64)
    ts = _step_at(send_ns, ts_n, timesync)
    call_n = np.array([c[0] for c in calls], dtype=np.int64)
    latest = _step_at(send_ns, call_n, [c[1] for c in calls])
    out["imu_us"] = np.array([u + s[2] // 1000 if s is not None and s[1] else (lt if lt is not None else -1)
                              for u, s, lt in zip(out["usec"], ts, latest, strict=True)], dtype=np.int64)
    # usec minus the state's time on our clock, through the first converged offset: 0 to within
    # the offset's drift once TIMESYNC converged; before, the arrival time's lag behind the state
    first = next((row[2] for row in timesync if row[1]), None)
    out["stamp_error_s"] = (np.full(len(vpe), np.nan) if first is None else
                            (out["usec"] - (out["imu_us"] - first // 1000)) * 1e-6)
    return out


def _from_autopilot(messages):
    """The messages of the autopilot: the system and component of the first HEARTBEAT that is
    neither MAV_AUTOPILOT_INVALID (a companion, us) nor a ground station, as the Session takes it."""
    for _, m in messages:
        if m.get_type() == "HEARTBEAT" and m.autopilot != 8 and m.type != 6:
            ap = (m.get_srcSystem(), m.get_srcComponent())
            return [(t, m) for t, m in messages if (m.get_srcSystem(), m.get_srcComponent()) == ap]
    return []


def _autopilot_estimate(messages, settings):
    """The autopilot's own position in our output frame, on its clock: (boot us (n,), r (n, 3) m,
    source text), or (None, None, why not). LOCAL_POSITION_NED when it sends it and our frame is
    its EKF origin; else GLOBAL_POSITION_INT about GPS_GLOBAL_ORIGIN (MSL heights on both sides:
    the undulation cancels) or about the touchdown point (MSL + the undulation GPS_RAW_INT
    gives)."""
    from companion import earth

    mine = _from_autopilot(messages)
    if not mine:
        return None, None, "no autopilot HEARTBEAT in the tlog"
    frame = settings.output_frame
    lpn = [m for _, m in mine if m.get_type() == "LOCAL_POSITION_NED"]
    if lpn and frame == "ekf_origin":
        return (np.array([m.time_boot_ms * 1000 for m in lpn], dtype=np.int64),
                np.array([[m.x, m.y, m.z] for m in lpn]), "LOCAL_POSITION_NED")
    gpi = [(t, m) for t, m in mine if m.get_type() == "GLOBAL_POSITION_INT"]
    if not gpi:
        return None, None, "no LOCAL_POSITION_NED or GLOBAL_POSITION_INT from the autopilot"
    lla = np.array([[math.radians(m.lat * 1e-7), math.radians(m.lon * 1e-7), m.alt * 1e-3] for _, m in gpi])
    boot_us = np.array([m.time_boot_ms * 1000 for _, m in gpi], dtype=np.int64)
    if frame == "ekf_origin":
        origins = [(t, m) for t, m in mine if m.get_type() == "GPS_GLOBAL_ORIGIN"]
        if not origins:
            return None, None, "no GPS_GLOBAL_ORIGIN from the autopilot (our frame is its EKF origin)"
        at = _step_at(np.array([t for t, _ in gpi]), np.array([t for t, _ in origins]),
                      [np.array([math.radians(m.latitude * 1e-7), math.radians(m.longitude * 1e-7),
                                 m.altitude * 1e-3]) for _, m in origins])
        r = np.array([np.full(3, np.nan) if o is None else earth.ned_from_lla(p, o)
                      for p, o in zip(lla, at, strict=True)])
        return boot_us, r, "GLOBAL_POSITION_INT about GPS_GLOBAL_ORIGIN"
    und = [(m.alt_ellipsoid - m.alt) * 1e-3 for _, m in mine
           if m.get_type() == "GPS_RAW_INT" and getattr(m, "alt_ellipsoid", 0)]
    lla[:, 2] += und[-1] if und else 0.0
    return (boot_us, earth.ned_from_lla(lla, np.array(settings.touchdown_lla)),
            "GLOBAL_POSITION_INT about the touchdown point"
            + ("" if und else " (no undulation known: MSL taken as ellipsoidal)"))


def _find_truth(folder):
    for candidate in (folder / TRUTH_FILE, folder.parent / TRUTH_FILE):
        if candidate.is_file():
            return candidate
    return None


def _mahalanobis2(e, P):
    """e (n, 3), P (n, 3, 3) -> d^2 (n,); NaN where e is NaN, inf where P is singular."""
    d2 = np.full(len(e), np.nan)
    for k in range(len(e)):
        if np.isfinite(e[k]).all():
            try:
                d2[k] = float(e[k] @ np.linalg.solve(P[k], e[k]))
            except np.linalg.LinAlgError:
                d2[k] = math.inf
    return d2


def _stats(x):
    """(median, 95th percentile, max) of the finite values of x, or Nones."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if not len(x):
        return None, None, None
    return float(np.median(x)), float(np.percentile(x, 95)), float(np.max(x))


def _first_difference(replayed, recorded):
    """Where the replayed events first differ from the recorded ones (text), or None."""
    for k, (a, b) in enumerate(zip(replayed, recorded, strict=False)):
        if a != b:
            fields = [f for f in sorted(set(a) | set(b)) if a.get(f) != b.get(f)]
            return (f"event {k + 1} ({b.get('event')}): " + "; ".join(
                f"{f} {a.get(f)!r} replayed, {b.get(f)!r} recorded" for f in fields[:3]))
    if len(replayed) != len(recorded):
        return f"{len(replayed)} events replayed, {len(recorded)} recorded"
    return None


def _nis_summary(fixes, settings):
    """The NIS of the fix events against chi2 with the fixes' dof: dict (see the report)."""
    from scipy.stats import chi2

    from companion import eskf, vision

    dof = vision.H_matrix(settings.filter.fix_form).shape[0]
    nis = np.array([e["nis"] if isinstance(e.get("nis"), int | float) else np.nan for _, e in fixes],
                   dtype=float)
    band = tuple(float(chi2.ppf(p, dof)) for p in NIS_BAND)
    out = {"dof": dof, "gate": eskf.chi2_gate(settings.filter.gate_probability, dof), "band_95": band,
           "chi2_median": float(chi2.median(dof)), "count": int(np.isfinite(nis).sum()), "values": nis}
    v = nis[np.isfinite(nis)]
    if len(v):
        acc = nis[np.isfinite(nis) & np.array([e.get("reason") == "accepted" for _, e in fixes])]
        out.update(median=float(np.median(v)), inside_band=float(np.mean((v >= band[0]) & (v <= band[1]))),
                   above_gate=int(np.sum(v > out["gate"])), accepted=len(acc))
        if len(acc):  # the accepted ones only: one gated NIS of thousands would make the mean
            out.update(mean_accepted=float(np.mean(acc)), mean_band_95=tuple(
                float(chi2.ppf(p, dof * len(acc)) / len(acc)) for p in NIS_BAND))
    return out


def _imu_summary(messages, status, sampler, sec):
    """The IMU message in use from the tlog (its intervals on the autopilot's clock, its arrival
    on ours), the rate the Session measured, its imu_ counters: dict, with arrays t, dt, rate."""
    kind = status.get("imu", {}).get("message") or "HIGHRES_IMU"
    msgs = [(t, m) for t, m in _from_autopilot(messages) if m.get_type() == kind]
    t = np.array([t for t, _ in msgs])
    dt = np.diff(np.array([m.time_usec for _, m in msgs], dtype=np.int64)) * 1e-6
    rate = np.array(sampler.imu_rate, dtype=float).reshape(-1, 2)
    out = {"message": kind, "samples": len(msgs), "t": t, "dt": dt, "rate_t": sec(rate[:, 0]),
           "rate": rate[:, 1], "session_rate_hz": _stats(rate[:, 1])[0::2],
           "counters": {k: v for k, v in status.get("counters", {}).items() if k.startswith("imu_")}}
    if (dt > 0).any():
        med = float(np.median(dt[dt > 0]))
        gaps = np.flatnonzero(dt > GAP_FACTOR * med)
        gaps = gaps[np.argsort(-dt[gaps], kind="stable")]
        out.update(median_interval_s=med, rate_hz=1.0 / med, backwards=int(np.sum(dt <= 0)),
                   gaps=[(float(t[i + 1]), float(dt[i])) for i in gaps],
                   max_arrival_gap_s=float(np.max(np.diff(t))))
    return out


def _timesync_summary(sampler, status, sec):
    out = dict(status.get("timesync", {}))
    rows = [r for r in sampler.timesync if r[1]]
    rtts = np.array([r[3] for r in sampler.timesync if r[3] is not None], dtype=float)
    if rows:
        offsets = np.array([r[2] for r in rows], dtype=float)
        out.update(converged_at_s=float(sec(rows[0][0])), offset_span_us=float(np.ptp(offsets) * 1e-3),
                   rtt_median_ms=float(np.median(rtts) * 1e-6), rtt_max_ms=float(np.max(rtts) * 1e-6))
    return out


def _comparisons(sent, messages, settings, truth, truth_path):
    """(against the autopilot's estimate, against truth, wrong positions [(t s, usec, d2, error
    (3,) m)], the d2 limit): the first two dicts with the difference arrays d / e, d2, or None."""
    from scipy.stats import chi2

    vs_ap, vs_truth, wrong = None, None, []
    ap_us, ap_r, source = _autopilot_estimate(messages, settings)
    if ap_us is not None and len(sent["t"]):
        order = np.argsort(ap_us, kind="stable")
        d = sent["r"] - _interp(sent["imu_us"].astype(float), ap_us[order].astype(float), ap_r[order],
                                TRACK_MAX_GAP_S * 1e6)
        vs_ap = {"source": source, "d": d, "compared": int(np.isfinite(d).all(axis=1).sum()),
                 "horizontal_m": _stats(np.hypot(d[:, 0], d[:, 1])), "vertical_m": _stats(np.abs(d[:, 2]))}
    elif ap_us is None:
        vs_ap = {"why_not": source}
    limit = float(chi2.ppf(WRONG_POSITION_PROBABILITY, 3))
    if truth is not None and len(sent["t"]):
        tu, tr = truth
        e = sent["r"] - _interp(sent["usec"].astype(float), tu.astype(float), tr, TRACK_MAX_GAP_S * 1e6)
        d2 = _mahalanobis2(e, sent["P"])
        covered = np.isfinite(e).all(axis=1)
        bad = covered & ~(d2 <= limit)  # a NaN or singular covariance is wrong too
        wrong = [(float(sent["t"][k]), int(sent["usec"][k]), float(d2[k]), e[k].tolist())
                 for k in np.flatnonzero(bad)]
        vs_truth = {"file": str(truth_path), "e": e, "d2": d2, "compared": int(covered.sum()),
                    "horizontal_m": _stats(np.hypot(e[:, 0], e[:, 1])),
                    "vertical_m": _stats(np.abs(e[:, 2])), "d2_max": _stats(d2[covered])[2],
                    "wrong": len(wrong)}
    return vs_ap, vs_truth, wrong, limit


def _open_session(path):
    """(folder, header, records, recorded events, settings, Truncation or None) of a session."""
    from companion.logs import recording

    try:
        folder = recording.session_folder(path)
    except FileNotFoundError:
        raise InputFileError(path, "is a folder: companion analyze reads autopilot log files (.bin, "
                                   ".ulg, .tlog, the ansfl IMU CSV) or a recorded session; this is "
                                   "not a recorded session (no core-0000.jsonl) nor a folder of "
                                   "them") from None
    header, records, cut = replay.read_core(folder)
    for key in ("unix_ns", "monotonic_ns"):  # replay.read_core checked the rest of the header
        if key not in header:
            raise InputFileError(folder / "core-0000.jsonl", f"byte 0: the header has no {key!r}")
    events = _check_records(folder, records)
    truncated = None
    if cut is not None:
        cut_path, offset = cut.rsplit(" at byte ", 1)
        truncated = readers.Truncation(int(offset), os.path.getsize(cut_path),
                                       f"{os.path.basename(cut_path)}: its last line is cut")
    return folder, header, records, events, replay.session_service(folder, header).settings, truncated


def analyze_session(path, out_dir, *, start=None, duration=None, origin=None, max_gap=None, config=None,
                    autopilot_log=None, csv=False, progress=None):
    """The session report (see the module docstring). The autopilot-log options start, origin
    and config do not apply (InputFileError when given: a session's filter settings are those it
    recorded); duration and max_gap are ignored. autopilot_log: the autopilot's own log of the
    same flight, read for what it did with our vision and put on the session's clock. csv: every
    plotted series also as CSV in out_dir/csv/. progress: None, or called with each stage's name.
    Returns a :class:`Report`."""
    import json
    import pathlib
    import time

    from companion import earth, mavlink_io

    if start is not None or origin is not None or config is not None:
        raise InputFileError(path, "--start, --origin and --config are for autopilot logs, not for a "
                                   "session (it analyses the config it recorded)")
    ap_log = None if autopilot_log is None else readers.read_log(autopilot_log)
    folder, header, records, recorded_events, settings, truncated = _open_session(path)
    t0_ns = int(header["monotonic_ns"])

    def sec(n):
        return (np.asarray(n, dtype=float) - t0_ns) * 1e-9

    # the files that may be bad, before the replay's time is spent
    step = progress or (lambda stage: None)
    step("reading the tlog")
    messages, tlog_cut, tlog_parts = _read_tlog(folder, int(header["unix_ns"]))
    truncated = truncated or tlog_cut
    truth_path = _find_truth(folder)
    truth = None if truth_path is None else _read_truth(truth_path)
    _nis_summary([], settings)  # scipy.stats imported now, not inside the replay's timing
    sampler = _Sampler()
    started = time.perf_counter()
    with _collect_log() as session_log:
        step("replaying the session")
        result = replay.replay(folder, on_call=sampler)
    replay_wall_s = time.perf_counter() - started
    tlog_missing = _tlog_missing(folder, result, messages)
    truncated = truncated or tlog_missing
    status = sampler.session.status() if sampler.session is not None else {}

    replayed = [json.loads(json.dumps(e)) for _, e in sampler.events]
    events = [(float(sec(n)) if n is not None else 0.0, e) for n, e in recorded_events]
    fixes = [(t, e) for t, e in events if e.get("event") == "fix"]
    nis = _nis_summary(fixes, settings)
    nav = np.array(sampler.nav, dtype=float).reshape(-1, 26)
    imu = _imu_summary(messages, status, sampler, sec)
    ts = _timesync_summary(sampler, status, sec)
    sent = _sent(messages, t0_ns, sampler.calls, sampler.timesync)
    vs_ap, vs_truth, wrong, limit = _comparisons(sent, messages, settings, truth, truth_path)
    age_s = sent["t"] - (sent["usec"] * 1000 - t0_ns) * 1e-9  # send time minus the stamp

    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as exc:
        raise OutputFileError(f"{out_dir}: cannot create: {exc.strerror or exc}") from None
    name, nav_t = folder.name, sec(nav[:, 0])
    end_s = float(sec(result.last_ns)) if result.last_ns is not None else 0.0
    step("drawing the figures")
    figures = [_save(timeline_figure(name, events, end_s), out_dir, "timeline.png")]
    if len(nav):
        r_td = earth.ned_from_lla(nav[:, 2:5], np.array(settings.touchdown_lla))
        figures += [_save(nav_figure(name, nav_t, r_td, nav), out_dir, "nav.png"),
                    _save(sigma_figure(name, nav_t, nav), out_dir, "sigma.png")]
    if fixes:
        figures += [_save(nis_figure(name, fixes, nis), out_dir, "nis.png"),
                    _save(fixes_figure(name, fixes), out_dir, "fixes.png")]
    figures.append(_save(imu_session_figure(name, imu, settings.imu_rate_hz, sampler.timesync, sec),
                         out_dir, "imu.png"))
    if len(sent["t"]):
        figures.append(_save(output_figure(name, sent, vs_ap, vs_truth, limit), out_dir, "output.png"))
    vision = _autopilot_side(ap_log, sampler.timesync, t0_ns)
    if vision is not None and vision.get("received"):
        figures.append(_save(autopilot_vision.figure(vision, name, T_LABEL, sent["t"]), out_dir,
                             "vision.png"))
    stamp = np.abs(sent["stamp_error_s"])
    summary = {
        "session": str(folder), "span_s": replay.span_s(result), "calls": result.calls,
        "tlog": {"parts": tlog_parts, "messages": len(messages)},
        "calls_by_kind": dict(collections.Counter(r["c"] for r in records if "c" in r)),
        "replay_wall_s": replay_wall_s, "events": len(events),
        "events_identical": replayed == [e for _, e in recorded_events],
        "events_first_difference": _first_difference(replayed, [e for _, e in recorded_events]),
        "handler_errors": result.handler_errors,
        "truncated": None if truncated is None else dataclasses.asdict(truncated),
        "aligned_at_s": next((t for t, e in events if e.get("event") == "aligned"), None),
        "phases": [(t, e.get("old"), e.get("new"), e.get("why")) for t, e in events
                   if e.get("event") == "phase"],
        "fixes": dict(collections.Counter(str(e.get("reason")) for _, e in fixes)),
        "nis": {k: v for k, v in nis.items() if k != "values"},
        "imu": {k: v for k, v in imu.items() if k not in ("t", "dt", "rate_t", "rate")}, "timesync": ts,
        "outputs_sent": dict(collections.Counter(m.get_type() for _, m in messages
                                                 if m.get_srcComponent() == mavlink_io.COMPONENT_ID
                                                 and m.get_type() in replay.NAV_OUTPUTS)),
        "vpe": {"count": len(sent["t"]), "state_age_s": _stats(age_s), "stamp_error_s": _stats(stamp),
                "stamp_off": int(np.sum(stamp > STAMP_OFF_S)),
                "before_timesync": int(np.sum(sent["t"] < ts.get("converged_at_s", math.inf)))},
        "vs_autopilot": None if vs_ap is None else {k: v for k, v in vs_ap.items() if k != "d"},
        "vs_truth": None if vs_truth is None else {k: v for k, v in vs_truth.items() if k not in ("e", "d2")},
        "wrong_position_d2": limit, "wrong_positions": wrong, "session_log": session_log,
        "status": status}
    step("the IMU and the verdict")
    sensor, sensor_st, imu_settings = _sensor(folder, settings)
    checks = verdict.session_checks(summary) + sensor + verdict.vision_checks(vision)
    summary = {**verdict.as_json(checks), **summary}
    if ap_log is not None:
        summary["autopilot_log"] = {"log": ap_log.path, "format": ap_log.format, "info": ap_log.info,
                                    "vision": None if vision is None else {
                                        k: v for k, v in vision.items()
                                        if not isinstance(v, np.ndarray | dict)}}
    title, rest = session_markdown(summary, settings, events, figures, nav_t, nav, sent).split("\n", 1)
    question = ("Did this flight's vision work? What the session's own records say"
                + (", and what the autopilot's log says it did with it." if ap_log is not None else "."))
    text = "\n".join([title, "", *verdict.markdown(checks, question)]) + rest
    if sensor_st is not None:
        from companion.logs import analyze

        text += "\n".join(analyze.characterisation(sensor_st, imu_settings)).replace(
            "## The IMU characterised", "## The IMU characterised (the autopilot's IMU messages in the "
                                        "tlog)", 1)
    if ap_log is not None:
        text += "\n".join(autopilot_vision.markdown(vision, os.path.basename(ap_log.path), on_session=True)
                          + (["![the autopilot's side](vision.png)", ""] if vision and vision.get("received")
                             else []))
    for target, content in ((os.path.join(out_dir, "summary.json"),
                             json.dumps(_plain(summary), indent=1, allow_nan=False)),
                            (os.path.join(out_dir, "report.md"), text)):
        try:
            pathlib.Path(target).write_text(content, encoding="utf-8")
        except OSError as exc:
            raise OutputFileError(f"{target}: cannot write: {exc.strerror or exc}") from None
    if csv:
        from companion.logs import csv_export

        csv_export.session(out_dir, nav_t, nav, fixes, nis, sent, imu, vision)
    same = "identical to" if summary["events_identical"] else "DIFFERENT from"
    fix_text = ", ".join(f"{k} {v}" for k, v in sorted(summary["fixes"].items())) or "none"
    lines = [f"{folder}: {summary['span_s']:.1f} s, {result.calls} calls replayed in {replay_wall_s:.2f} s; "
             f"events {same} the recorded ones",
             f"fixes: {fix_text}; NIS median {_fmt(nis.get('median'))} (dof {nis['dof']}, chi2 median "
             f"{nis['chi2_median']:.2f})",
             f"sent: {len(sent['t'])} VISION_POSITION_ESTIMATE; wrong positions: "
             + ("n/a (no truth.csv)" if vs_truth is None else f"{len(wrong)} of {vs_truth['compared']}")
             + ("" if tlog_missing is None else "; the tlog is missing or cut (see the warning)")]
    lines.append(f"verdict: {verdict.overall(checks)} ("
                 + ", ".join(f"{c.name} {c.result}" for c in checks if c.result != verdict.PASS) + ")")
    return Report(os.path.join(out_dir, "report.md"), tuple(figures), truncated, tuple(lines),
                  verdict.overall(checks),
                  None if summary["vpe"]["count"] or summary["calls"] else "nothing replayed")


def _sensor(folder, settings):
    """The IMU of the session's tlog characterised (imu_stats.characterise: the biases against the
    autopilot's ATTITUDE in the tlog, noise at rest if it stood still) and judged against the
    imu: settings it was recorded with: (checks, the statistics or None, the settings)."""
    import tempfile

    from companion.logs import imu_stats

    imu_settings = verdict.imu_settings_of(settings.filter.imu_noise, "the session's config")
    parts = sorted(folder.glob("session-[0-9][0-9][0-9][0-9].tlog"))
    if not parts:
        return [], None, imu_settings
    with tempfile.NamedTemporaryFile(suffix=".tlog") as tmp:
        for part in parts:
            tmp.write(part.read_bytes())
        tmp.flush()
        try:
            log = readers.read_log(tmp.name)
        except InputFileError:
            return [], None, imu_settings
    rate = 1.0 / float(np.median(np.diff(log.imu.t)))
    if rate < verdict.RATE_FAIL_HZ:
        return [], None, imu_settings
    st = imu_stats.characterise(log)
    return verdict.sensor_checks(st, imu_settings), st, imu_settings


def _autopilot_side(log, timesync, t0_ns):
    """What the autopilot's log says it did with our vision, its times on the session's clock
    (through TIMESYNC: :func:`autopilot_vision.to_session`), or None."""
    if log is None:
        return None
    v = autopilot_vision.summary(log)
    if v is None:
        return None
    if autopilot_vision.to_session(np.zeros(1), log, timesync, t0_ns) is None:
        raise InputFileError(log.path, "its clock is not the autopilot's boot clock, or the session's "
                                       "TIMESYNC never converged: it cannot be put on the session's clock")

    def shift(t):
        return autopilot_vision.to_session(t, log, timesync, t0_ns)

    out = dict(v)
    for key in ("t", "fused_t", "innovation_t"):
        if key in out:
            out[key] = shift(out[key])
    if out.get("test_ratio"):
        out["test_ratio"] = {**out["test_ratio"], "t": shift(out["test_ratio"]["t"])}
    out["events"] = [(float(shift([t])[0]), text) for t, text in out["events"]]
    if len(out.get("t", ())):
        out["t_first"], out["t_last"] = float(out["t"][0]), float(out["t"][-1])
    return out


@contextlib.contextmanager
def _collect_log():
    """What the replayed core logs at WARNING and above, as [text] for the report (the live run
    logged the same), instead of on the terminal."""
    import logging

    lines = []

    class Collect(logging.Handler):
        def emit(self, record):
            lines.append(f"{record.levelname} {record.name}: {record.getMessage()}")

    logger = logging.getLogger("companion")
    handler = Collect(logging.WARNING)
    logger.addHandler(handler)
    try:
        yield lines
    finally:
        logger.removeHandler(handler)


def _plain(x):
    """x with numpy values made Python ones and non-finite floats None (strict JSON)."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple | np.ndarray):
        return [_plain(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x
