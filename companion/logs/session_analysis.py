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
from companion.logs import readers, replay
from companion.logs.report import GAP_FACTOR, Report
from companion.logs.report import figure as _figure
from companion.logs.report import fmt as _fmt
from companion.logs.report import save as _save


SAMPLE_S = 0.1  # the estimator is sampled every this much IMU time
NIS_BAND = (0.025, 0.975)  # the two-sided 95 % band of one NIS
NIS_WINDOW = 10  # fixes in the running mean of the NIS
WRONG_POSITION_PROBABILITY = 1.0 - 1e-9  # a wrong position: d^2 above chi2_3 of this (44.8)
TRACK_MAX_GAP_S = 0.5  # the autopilot's estimate and truth are not interpolated over longer gaps
STAMP_OFF_S = 0.02  # a VPE whose usec is further than this from its state's time is stamped off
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
    before replay meets it; returns [(now_ns, event)] of the recorded events."""
    import base64
    import binascii

    events, n = [], None
    for i, record in enumerate(records):
        if "e" in record:
            if not isinstance(record["e"], dict):
                raise InputFileError(folder, f"core record {i + 1}: an event that is not an object")
            events.append((n, record["e"]))
            continue
        args = record.get("a", [])
        problem = None
        if record.get("c") not in replay.CALLS:
            problem = f"unknown call {record.get('c')!r}"
        elif not isinstance(record.get("n"), int) or not isinstance(args, list):
            problem = "no integer time 'n' or no argument list 'a'"
        else:
            for a in args:
                # a blob is what replay._arg takes for one: a dict of the one key "b64"; any
                # other dict is JSON data (on_frame_detection's detection record)
                if isinstance(a, dict) and "b64" in a and len(a) == 1:
                    try:
                        base64.b64decode(a["b64"], validate=True)
                    except (KeyError, TypeError, binascii.Error):
                        problem = "an argument that is neither JSON data nor {\"b64\": bytes}"
        if problem is not None:
            raise InputFileError(folder, f"core record {i + 1} after the header: {problem}")
        n = record["n"]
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


def _read_truth(path):
    """truth.csv -> (usec (n,) int, r (n, 3) m): our VPE clock, the true IMU point in the output
    frame. InputFileError (with the line) for anything else."""
    with open(path, encoding="utf-8") as f:
        lines = f.read().splitlines()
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
    for key in ("unix_ns", "monotonic_ns", "reset_counter", "config"):
        if key not in header:
            raise InputFileError(folder / "core-0000.jsonl", f"byte 0: the header has no {key!r}")
    events = _check_records(folder, records)
    truncated = None
    if cut is not None:
        cut_path, offset = cut.rsplit(" at byte ", 1)
        truncated = readers.Truncation(int(offset), os.path.getsize(cut_path),
                                       f"{os.path.basename(cut_path)}: its last line is cut")
    return folder, header, records, events, replay.session_service(folder, header).settings, truncated


def analyze_session(path, out_dir, *, start=None, duration=None, origin=None, max_gap=None):
    """The session report (see the module docstring). The autopilot-log options start and origin
    do not apply (InputFileError when given); duration and max_gap are ignored. Returns a
    :class:`Report`."""
    import json
    import pathlib
    import time

    from companion import earth, mavlink_io

    if start is not None or origin is not None:
        raise InputFileError(path, "--start and --origin are for autopilot logs, not for a session")
    folder, header, records, recorded_events, settings, truncated = _open_session(path)
    t0_ns = int(header["monotonic_ns"])

    def sec(n):
        return (np.asarray(n, dtype=float) - t0_ns) * 1e-9

    # the files that may be bad, before the replay's time is spent
    messages, tlog_cut, tlog_parts = _read_tlog(folder, int(header["unix_ns"]))
    truncated = truncated or tlog_cut
    truth_path = _find_truth(folder)
    truth = None if truth_path is None else _read_truth(truth_path)
    _nis_summary([], settings)  # scipy.stats imported now, not inside the replay's timing
    sampler = _Sampler()
    started = time.perf_counter()
    with _collect_log() as session_log:
        result = replay.replay(folder, on_call=sampler)
    replay_wall_s = time.perf_counter() - started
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
    figures = [_save(_timeline_figure(name, events, end_s), out_dir, "timeline.png")]
    if len(nav):
        r_td = earth.ned_from_lla(nav[:, 2:5], np.array(settings.touchdown_lla))
        figures += [_save(_nav_figure(name, nav_t, r_td, nav), out_dir, "nav.png"),
                    _save(_sigma_figure(name, nav_t, nav), out_dir, "sigma.png")]
    if fixes:
        figures += [_save(_nis_figure(name, fixes, nis), out_dir, "nis.png"),
                    _save(_fixes_figure(name, fixes), out_dir, "fixes.png")]
    figures.append(_save(_imu_session_figure(name, imu, settings.imu_rate_hz, sampler.timesync, sec),
                         out_dir, "imu.png"))
    if len(sent["t"]):
        figures.append(_save(_output_figure(name, sent, vs_ap, vs_truth, limit), out_dir, "output.png"))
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
    text = _session_markdown(summary, settings, events, figures, nav_t, nav, sent)
    for target, content in ((os.path.join(out_dir, "summary.json"),
                             json.dumps(_plain(summary), indent=1, allow_nan=False)),
                            (os.path.join(out_dir, "report.md"), text)):
        try:
            pathlib.Path(target).write_text(content, encoding="utf-8")
        except OSError as exc:
            raise OutputFileError(f"{target}: cannot write: {exc.strerror or exc}") from None
    same = "identical to" if summary["events_identical"] else "DIFFERENT from"
    fix_text = ", ".join(f"{k} {v}" for k, v in sorted(summary["fixes"].items())) or "none"
    lines = [f"{folder}: {summary['span_s']:.1f} s, {result.calls} calls replayed in {replay_wall_s:.2f} s; "
             f"events {same} the recorded ones",
             f"fixes: {fix_text}; NIS median {_fmt(nis.get('median'))} (dof {nis['dof']}, chi2 median "
             f"{nis['chi2_median']:.2f})",
             f"sent: {len(sent['t'])} VISION_POSITION_ESTIMATE; wrong positions: "
             + ("n/a (no truth.csv)" if vs_truth is None else f"{len(wrong)} of {vs_truth['compared']}")]
    return Report(os.path.join(out_dir, "report.md"), tuple(figures), truncated, tuple(lines))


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


# -- session figures ------------------------------------------------------------------------------

_T_LABEL = "t, s from the recording's start (companion's clock)"


def _broken(t, y, gap_s=0.5):
    """t (n,), y (n, ...) with a NaN row inserted where t jumps by more than gap_s (no line drawn
    across an alignment's restart or a reset)."""
    idx = np.flatnonzero(np.diff(t) > gap_s) + 1
    return np.insert(t, idx, np.nan), np.insert(np.asarray(y, dtype=float), idx, np.nan, axis=0)


def _phase_spans(events, end_s):
    """[(phase, from s, to s)] from the phase events (the Session starts idle)."""
    spans, phase, since = [], "idle", 0.0
    for t, e in events:
        if e.get("event") == "phase":
            spans.append((phase, since, t))
            phase, since = e["new"], t
    spans.append((phase, since, max(end_s, since)))
    return spans


def _timeline_figure(name, events, end_s):
    fig, (ax_p, ax_o) = _figure(2, f"{name}: phases, alignment, resets, output", fast=True)
    spans = _phase_spans(events, end_s)
    names = list(dict.fromkeys(p for p, _, _ in spans))
    for p, t0, t1 in spans:
        ax_p.barh(names.index(p), t1 - t0, left=t0, height=0.7, color=f"C{names.index(p)}")
    ax_p.set_yticks(range(len(names)), names, fontsize=8)
    for t, e in events:
        if e.get("event") == "aligned":
            ax_p.axvline(t, color="g", lw=0.8)
            ax_p.annotate(f"aligned ({e.get('source')})", (t, len(names) - 0.5), fontsize=7, color="g")
        elif e.get("event") == "reset":
            ax_p.axvline(t, color="r", lw=1.2)
            ax_p.annotate(f"reset: {e.get('why')}", (t, len(names) - 0.8), fontsize=7, color="r")
    out = [(t, e) for t, e in events if e.get("event") == "output"]
    ts = [0.0] + [t for t, _ in out] + [end_s]
    on = [0] + [1 if e.get("state") == "started" else 0 for _, e in out]
    ax_o.step(ts, on + on[-1:], where="post", color="C0")
    for t, e in out:
        if e.get("state") == "stopped":
            ax_o.annotate(str(e.get("why")), (t, 0.5), fontsize=7, rotation=90, color="C3")
    ax_o.set_yticks([0, 1], ["off", "on"])
    ax_o.set_ylim(-0.2, 1.2)
    ax_o.set_title("vision output (stops annotated with their reason)", fontsize=8)
    ax_o.set_xlabel(_T_LABEL)
    return fig


def _nav_figure(name, t, r_td, nav):
    fig, (ax_r, ax_v, ax_a) = _figure(3, f"{name}: the solution, every {SAMPLE_S:g} s of IMU time", fast=True)
    tt, r = _broken(t, r_td)
    _, v = _broken(t, nav[:, 5:8])
    _, a = _broken(t, np.degrees(nav[:, 8:11]))
    for i, axis in enumerate("NED"):
        ax_r.plot(tt, r[:, i], label=f"r_{axis}")
        ax_v.plot(tt, v[:, i], label=f"v_{axis}")
    for i, axis in enumerate(("roll", "pitch", "yaw")):
        ax_a.plot(tt, a[:, i], label=axis)
    for ax, unit in ((ax_r, "position about the touchdown point (NED), m"), (ax_v, "v_eb_n, m/s"),
                     (ax_a, "attitude (ZYX), deg")):
        ax.set_ylabel(unit, fontsize=8)
        ax.legend(loc="upper left", fontsize=7)
        ax.grid(alpha=0.3)
    ax_a.set_xlabel(_T_LABEL)
    return fig


def _sigma_figure(name, t, nav):
    fig, axes = _figure(5, f"{name}: the filter's one-sigma, sqrt(diag P)", fast=True)
    sd = nav[:, 11:26]
    groups = ((0, 1.0, "position, m", "NED"), (3, 1.0, "velocity, m/s", "NED"),
              (6, math.degrees(1.0), "attitude, deg", "NED"),
              (9, math.degrees(1.0) * 3600, "gyro bias, deg/h", "xyz"),
              (12, 1.0, "accel bias, m/s^2", "xyz"))
    for ax, (i0, scale, unit, axes_names) in zip(axes, groups, strict=True):
        tt, y = _broken(t, sd[:, i0:i0 + 3] * scale)
        for j, axis in enumerate(axes_names):
            # the biases' sigma moves by a few per cent: a log axis would be all tick labels
            (ax.plot if i0 >= 9 else ax.semilogy)(tt, y[:, j], label=axis)
        ax.set_ylabel(unit, fontsize=8)
        ax.legend(loc="upper right", fontsize=7)
        ax.grid(alpha=0.3, which="both")
    axes[-1].set_xlabel(_T_LABEL)
    return fig


def _nis_figure(name, fixes, summary):
    fig, (ax, ax_m) = _figure(2, f"{name}: NIS of the fixes (dof {summary['dof']})", fast=True)
    t = np.array([tt for tt, _ in fixes])
    nis = summary["values"]
    accepted = np.array([e.get("reason") == "accepted" for _, e in fixes])
    ok = np.isfinite(nis)
    ax.semilogy(t[ok & accepted], nis[ok & accepted], ".", ms=4, label="accepted")
    ax.semilogy(t[ok & ~accepted], nis[ok & ~accepted], "x", color="C3", ms=5, label="rejected (gated)")
    lo, hi = summary["band_95"]
    ax.axhline(lo, color="k", ls="--", lw=0.8, label=f"chi2 95 % band ({lo:.2f}, {hi:.2f})")
    ax.axhline(hi, color="k", ls="--", lw=0.8)
    ax.axhline(summary["gate"], color="C3", lw=0.8, label=f"gate {summary['gate']:.1f}")
    ax.axhline(summary["dof"], color="gray", lw=0.6, label=f"dof {summary['dof']}")
    ax.set_ylabel("NIS")
    ax.legend(loc="upper right", fontsize=7)
    v, tv = nis[ok & accepted], t[ok & accepted]
    if len(v) >= NIS_WINDOW:
        from scipy.stats import chi2

        mean = np.convolve(v, np.ones(NIS_WINDOW) / NIS_WINDOW, mode="valid")
        ax_m.semilogy(tv[NIS_WINDOW - 1:], mean, label=f"mean of the last {NIS_WINDOW} accepted")
        m = summary["dof"] * NIS_WINDOW
        for p in NIS_BAND:
            ax_m.axhline(chi2.ppf(p, m) / NIS_WINDOW, color="k", ls="--", lw=0.8)
        ax_m.axhline(summary["dof"], color="gray", lw=0.6)
        ax_m.legend(loc="upper right", fontsize=7)
    ax_m.set_ylabel(f"running mean NIS\n(95 % band of a mean of {NIS_WINDOW})", fontsize=8)
    ax_m.set_xlabel(_T_LABEL + "; fixes at their arrival")
    return fig


def _fixes_figure(name, fixes):
    fig, (ax, ax_c) = _figure(2, f"{name}: fix outcomes by reason", fast=True)
    reasons = sorted({str(e.get("reason")) for _, e in fixes}, key=lambda r: (r != "accepted", r))
    for k, reason in enumerate(reasons):
        t = np.array([tt for tt, e in fixes if str(e.get("reason")) == reason])
        ax.plot(t, np.full(len(t), k), "|", ms=8, color=f"C{k}")
        ax_c.step(t, np.arange(1, len(t) + 1), where="post", color=f"C{k}", label=f"{reason} ({len(t)})")
    ax.set_yticks(range(len(reasons)), reasons, fontsize=8)
    ax_c.set_ylabel("cumulative count")
    ax_c.legend(loc="upper left", fontsize=7)
    ax_c.set_xlabel(_T_LABEL)
    return fig


def _imu_session_figure(name, imu, requested_hz, timesync, sec):
    fig, (ax_dt, ax_r, ax_o, ax_rtt) = _figure(4, f"{name}: IMU and clock", fast=True)
    imu_t, imu_dt = imu["t"], imu["dt"]
    gap_s = GAP_FACTOR * imu.get("median_interval_s", math.nan)
    if len(imu_dt):
        ax_dt.semilogy(imu_t[1:], np.where(imu_dt > 0, imu_dt, np.nan) * 1e3, ".", ms=2,
                       label="between samples, autopilot's clock")
        ax_dt.semilogy(imu_t[1:], np.maximum(np.diff(imu_t), 1e-6) * 1e3, ".", ms=1, alpha=0.4,
                       label="between arrivals, our clock")
        ax_dt.axhline(gap_s * 1e3, color="r", lw=0.8, label=f"gap: > {GAP_FACTOR:g} x median")
        ax_dt.legend(loc="upper right", fontsize=7)
    ax_dt.set_ylabel("IMU interval, ms", fontsize=8)
    ax_r.plot(imu["rate_t"], imu["rate"], ".-", ms=3, label="measured by the Session (each second)")
    ax_r.axhline(requested_hz, color="gray", lw=0.8, label=f"requested {requested_hz:g} Hz")
    ax_r.set_ylabel("IMU rate, Hz", fontsize=8)
    ax_r.legend(loc="lower right", fontsize=7)
    rows = [r for r in timesync if r[1]]
    if rows:
        t = sec([r[0] for r in rows])
        off = np.array([r[2] for r in rows], dtype=float)
        ax_o.step(t, (off - off[0]) * 1e-3, where="post")
        ax_o.set_title(f"TIMESYNC offset (remote - local) minus {off[0] * 1e-9:.6f} s", fontsize=8)
    ax_o.set_ylabel("offset change, us", fontsize=8)
    rtt = [(r[0], r[3]) for r in timesync if r[3] is not None]
    if rtt:
        ax_rtt.plot(sec([r[0] for r in rtt]), np.array([r[1] for r in rtt]) * 1e-6, ".", ms=3)
    ax_rtt.set_ylabel("TIMESYNC round trip, ms", fontsize=8)
    ax_rtt.set_xlabel(_T_LABEL)
    return fig


def _output_figure(name, sent, vs_ap, vs_truth, limit):
    rows = 4 if vs_truth is not None else 3
    fig, axes = _figure(rows, f"{name}: what was sent (VISION_POSITION_ESTIMATE) against the "
                              "autopilot's estimate" + (" and truth" if vs_truth else ""), fast=True)
    t = sent["t"]
    sd = np.sqrt(np.diagonal(sent["P"], axis1=1, axis2=2))
    for i, axis in enumerate("NED"):
        ax = axes[i]
        if vs_ap is not None and "d" in vs_ap:
            ax.plot(*_broken(t, vs_ap["d"][:, i]), lw=0.8, label="ours - autopilot's")
        if vs_truth is not None:
            ax.plot(*_broken(t, vs_truth["e"][:, i]), lw=0.8, label="ours - truth")
        tt, s = _broken(t, 3 * sd[:, i])
        ax.fill_between(tt, -s, s, color="gray", alpha=0.25, label="+-3 sigma sent")
        ax.set_ylabel(f"{axis}, m")
        ax.legend(loc="upper right", fontsize=7)
        ax.grid(alpha=0.3)
    if vs_truth is not None:
        ax = axes[3]
        ax.semilogy(t, vs_truth["d2"], ".", ms=3)
        ax.axhline(limit, color="r", lw=0.8, label=f"wrong position: d^2 > {limit:.1f}")
        ax.set_ylabel("Mahalanobis d^2 vs truth", fontsize=8)
        ax.legend(loc="upper right", fontsize=7)
    axes[-1].set_xlabel(_T_LABEL + "; at the send")
    return fig


def _event_rows(events):
    """The timeline's rows [(t s, IMU t s or None, text)]: every event but the fixes, a run of
    re-alignments from one source as one row."""
    rows = []
    for t, e in events:
        kind, imu_t = e.get("event"), e.get("imu_t_s")
        if kind == "fix":
            continue
        if kind == "aligned":
            text = f"aligned from {e.get('source')}"
            if rows and rows[-1][2].startswith(text):
                count = int(rows[-1][3]) + 1
                rows[-1] = (rows[-1][0], rows[-1][1], f"{text} (x{count}, the last at {t:.3f} s)", count)
                continue
            rows.append((t, imu_t, text, 1))
            continue
        if kind == "phase":
            text = f"phase {e.get('old')} -> {e.get('new')}: {e.get('why')}"
        elif kind == "reset":
            text = f"**filter reset**: {e.get('why')} (reset counter {e.get('reset_counter')})"
        elif kind == "output":
            text = f"output {e.get('state')}" + (f": {e.get('why')}" if e.get("state") == "stopped" else "")
            if e.get("height_m") is not None:
                text += f" at {e['height_m']:.1f} m above the touchdown point"
        else:
            text = f"{kind}: {e}"
        rows.append((t, imu_t, text, 1))
    return rows


def _session_markdown(s, settings, events, figures, nav_t, nav, sent):
    names = {os.path.basename(f) for f in figures}

    def fig(name, title):
        return [f"![{title}]({name})", ""] if name in names else []

    st = s["status"]
    span = s["span_s"]
    out = [f"# Session {os.path.basename(s['session'])}", "",
           f"- folder: `{s['session']}`",
           f"- {span:.1f} s on companion's clock, {s['calls']} calls ("
           + ", ".join(f"{k} {v}" for k, v in sorted(s["calls_by_kind"].items())) + ")",
           f"- replayed through today's core in {s['replay_wall_s']:.2f} s "
           f"({span / max(s['replay_wall_s'], 1e-9):.0f}x real time); the events it made ({s['events']}) are "
           + ("identical to the recorded ones" if s["events_identical"] else
              "**not** those recorded (the code changed since the recording?): the figures of the "
              "solution are today's code on the recorded inputs; the events are the recorded ones. "
              f"First difference: {s['events_first_difference']}")]
    out.append(f"- tlog: {s['tlog']['parts']} parts, {s['tlog']['messages']} messages"
               + ("" if s["tlog"]["parts"] else " (**no tlog**: nothing on what was sent or received)"))
    if s["handler_errors"]:
        out.append(f"- **{s['handler_errors']} replayed calls raised** (see the log)")
    if s["truncated"] is not None:
        tr = s["truncated"]
        out.append(f"- **truncated**: {tr['problem']} at byte {tr['offset']} of {tr['size']}: analysed up "
                   "to the last whole record")
    f = settings.filter
    nis = s["nis"]
    out += ["", "## Configuration", "",
            "| output frame | mode | messages | rate | measurements (NIS dof) | gate | min fixes | "
            "coast limit | sigma limit |", "|---|---|---|---:|---|---:|---:|---:|---:|",
            f"| {settings.output_frame} | {settings.output_mode} | {', '.join(settings.messages)} | "
            f"{settings.output_rate_hz:g} Hz | {f.fix_form.value} ({nis['dof']}) | "
            f"{nis['gate']:.2f} (P = {f.gate_probability:g}) | {settings.min_fixes} | "
            f"{settings.coast_limit_s:g} s | {settings.pos_sd_limit_m:g} m |", "",
            "## Timeline", "", "t: seconds from the recording's start on companion's clock; IMU t: the "
            "autopilot's IMU clock, s (empty before alignment).", "",
            "| t, s | IMU t, s | what |", "|---:|---:|---|"]
    out += [f"| {t:.3f} | {_fmt(it, 3)} | {text} |" for t, it, text, _ in _event_rows(events)]
    last = next((e for _, e in reversed(events) if e.get("event") == "output"), None)
    output = ("never started" if last is None else "on" if last.get("state") == "started"
              else f"stopped ({last.get('why')})")
    out += ["", f"At the end: phase **{st.get('phase')}**, output {output}, {st.get('resets', 0)} resets.",
            ""] + fig("timeline.png", "timeline")
    out += ["## Navigation", ""]
    if len(nav):
        last = nav[-1]
        sd = last[11:26]
        out += [f"{len(nav)} samples of the estimator from t = {nav_t[0]:.3f} to {nav_t[-1]:.3f} s. At the "
                f"last (IMU t = {last[1]:.3f} s) its one-sigma: position {_fmt(sd[0])} / {_fmt(sd[1])} / "
                f"{_fmt(sd[2])} m (N/E/D), velocity {_fmt(sd[3], 3)} / {_fmt(sd[4], 3)} / "
                f"{_fmt(sd[5], 3)} m/s, "
                f"attitude {_fmt(math.degrees(sd[6]), 3)} / {_fmt(math.degrees(sd[7]), 3)} / "
                f"{_fmt(math.degrees(sd[8]), 3)} deg, gyro bias {_fmt(max(sd[9:12]) * 206264.8)} deg/h, "
                f"accel bias {_fmt(max(sd[12:15]), 4)} m/s^2 (largest axis).", ""]
        out += fig("nav.png", "solution") + fig("sigma.png", "sigma")
    else:
        out += ["The SINS never started (no alignment): nothing to sample.", ""]
    counters = st.get("fixes", {})
    out += ["## Fixes and NIS", "", "| outcome | fix events | Session counter `fix_<outcome>` |",
            "|---|---:|---:|"]
    for reason in sorted(set(s["fixes"]) | set(counters), key=lambda r: (r != "accepted", r)):
        out.append(f"| {reason} | {s['fixes'].get(reason, 0)} | {counters.get(reason, 0)} |")
    out += ["", "(`no_sins`, `held_for_imu` and `dropped_future_full` are counted, not fix events: a "
            "held fix is fused, and counted by its outcome, once the IMU time reaches it.)", ""]
    if nis.get("count"):
        lo, hi = nis["band_95"]
        mean = "" if "mean_accepted" not in nis else (
            f"; mean of the {nis['accepted']} accepted {nis['mean_accepted']:.2f} (95 % band of such a "
            f"mean: {nis['mean_band_95'][0]:.2f} to {nis['mean_band_95'][1]:.2f})")
        out += [f"NIS of {nis['count']} fixes (those that reached the filter): median "
                f"**{nis['median']:.2f}** (chi2_{nis['dof']} median {nis['chi2_median']:.2f}){mean}; "
                f"{100 * nis['inside_band']:.1f} % inside the 95 % band of one NIS, {lo:.2f} to {hi:.2f}; "
                f"{nis['above_gate']} above the gate {nis['gate']:.2f}. Below the band: the fixes are "
                "better than their covariance says (R too large); above: worse, or the filter is "
                "over-confident.", ""]
    else:
        out += ["No fix reached the filter: no NIS.", ""]
    out += fig("nis.png", "NIS") + fig("fixes.png", "fixes")
    imu, ts = s["imu"], s["timesync"]
    out += ["## IMU and clock", "", f"{imu['message']}: {imu['samples']} samples in the tlog"]
    if "rate_hz" in imu:
        out[-1] += (f", median interval {imu['median_interval_s'] * 1e3:.3f} ms ({imu['rate_hz']:.1f} Hz) on "
                    f"the autopilot's clock; {len(imu['gaps'])} intervals longer than {GAP_FACTOR:g} "
                    "medians; "
                    f"{imu['backwards']} with time not increasing; the longest wait between arrivals "
                    f"{imu['max_arrival_gap_s'] * 1e3:.1f} ms.")
        if imu["gaps"]:
            out += ["", "| at t, s | gap, s |", "|---:|---:|"]
            out += [f"| {t:.3f} | {g:.3f} |" for t, g in imu["gaps"][:10]]
            if len(imu["gaps"]) > 10:
                out.append(f"| ... | {len(imu['gaps']) - 10} more |")
    lo_hz, hi_hz = imu["session_rate_hz"]
    out += ["", f"Rate measured by the Session each second: {_fmt(lo_hz, 1)} to {_fmt(hi_hz, 1)} Hz "
            f"(requested {settings.imu_rate_hz:g}). Counters: "
            + (", ".join(f"`{k}` {v}" for k, v in sorted(imu["counters"].items())) or "none") + ".",
            "", "TIMESYNC: " + (f"converged at t = {ts['converged_at_s']:.3f} s; offset (autopilot minus "
            f"companion) {ts['offset_ns'] * 1e-9:.6f} s at the end, moving over "
            f"{ts['offset_span_us']:.0f} us "
            f"after convergence; round trip median {ts['rtt_median_ms']:.2f} ms, max "
            f"{ts['rtt_max_ms']:.2f} ms; {ts.get('resets', 0)} restarts, {ts.get('refused_rtt', 0)} replies "
            "refused (round trip too long)." if "converged_at_s" in ts else "never converged (the "
            "outputs are stamped with their arrival time)."), ""] + fig("imu.png", "IMU and clock")
    vpe = s["vpe"]
    out += ["## What was sent", "", "Navigation outputs in the tlog: "
            + (", ".join(f"{k} {v}" for k, v in sorted(s["outputs_sent"].items())) or "none") + "."]
    if vpe["count"]:
        age = vpe["state_age_s"]
        out[-1] += (f" {vpe['count']} VISION_POSITION_ESTIMATE from t = {sent['t'][0]:.3f} to "
                    f"{sent['t'][-1]:.3f} s; the state's age at the send (send time minus `usec`): median "
                    f"{age[0] * 1e3:.2f} ms, max {age[2] * 1e3:.2f} ms.")
        stamp = vpe["stamp_error_s"]
        if stamp[0] is not None:
            out[-1] += (f" `usec` against the state's own time (its IMU time through the TIMESYNC offset): "
                        f"median {stamp[0] * 1e3:.2f} ms, max {stamp[2] * 1e3:.1f} ms; "
                        f"**{vpe['stamp_off']}** stamped more than {STAMP_OFF_S * 1e3:.0f} ms off. "
                        f"{vpe['before_timesync']} were sent before TIMESYNC converged, stamped with "
                        "their arrival time: late by the link's delay, and by any stall.")
        out += [""]
        for title, key in (("the autopilot's estimate", "vs_autopilot"), ("truth", "vs_truth")):
            v = s[key]
            if v is None or "why_not" in v:
                continue
            h, z = v["horizontal_m"], v["vertical_m"]
            what = v["source"] if key == "vs_autopilot" else f"`{v['file']}`"
            out += [f"Against {title} ({what}): {v['compared']} compared; horizontal median {_fmt(h[0])} m, "
                    f"95 % {_fmt(h[1])} m, max {_fmt(h[2])} m; vertical median {_fmt(z[0])} m, 95 % "
                    f"{_fmt(z[1])} m, max {_fmt(z[2])} m.", ""]
        if s["vs_autopilot"] is None or "why_not" in s["vs_autopilot"]:
            why = (s["vs_autopilot"] or {}).get("why_not", "nothing to compare")
            out += [f"Not compared with the autopilot's estimate: {why}.", ""]
        out += fig("output.png", "output")
    else:
        out += ["", "No VISION_POSITION_ESTIMATE was sent.", ""]
    out += ["## Wrong positions", ""]
    limit = s["wrong_position_d2"]
    if s["vs_truth"] is None:
        out += ["Not computable: no `truth.csv` (columns `usec,x_m,y_m,z_m`) in the session folder or "
                "its parent" + ("." if vpe["count"] else ", and nothing was sent."), ""]
    elif not s["wrong_positions"]:
        out += [f"**None** among {s['vs_truth']['compared']} positions compared with truth (a wrong "
                f"position: Mahalanobis d^2 of its error under the sent 3 x 3 covariance above "
                f"chi2_3(1 - 1e-9) = {limit:.1f}); the largest d^2 {_fmt(s['vs_truth']['d2_max'])}.", ""]
    else:
        out += [f"**{len(s['wrong_positions'])} wrong positions** among {s['vs_truth']['compared']} "
                f"(d^2 above {limit:.1f}):", "", "| sent at t, s | usec | d^2 | error N, E, D, m |",
                "|---:|---:|---:|---|"]
        out += [f"| {t:.3f} | {usec} | {_fmt(d2, 1)} | {', '.join(f'{x:.2f}' for x in e)} |"
                for t, usec, d2, e in s["wrong_positions"][:20]]
        out.append("")
    if s["session_log"]:
        out += ["## The Session's log (warnings, as the live run logged them)", "", "```text"]
        more = len(s["session_log"]) - 30
        out += s["session_log"][:30] + ([f"... {more} more"] if more > 0 else [])
        out += ["```", ""]
    out += ["## Not in the recording", "", "The innovation vector of each fix: the events hold its NIS "
            "only.", ""]
    return "\n".join(out)


