"""The figures of the session report (:mod:`companion.logs.session_analysis`): timeline, solution,
sigma, NIS, fixes, IMU and clock, output. Drawn on :class:`matplotlib.figure.Figure` objects with
the Agg canvas (no pyplot state, no display).
"""

import math

import numpy as np

from companion.logs.report import GAP_FACTOR
from companion.logs.report import figure as _figure

SAMPLE_S = 0.1  # the estimator is sampled every this much IMU time
NIS_BAND = (0.025, 0.975)  # the two-sided 95 % band of one NIS
NIS_WINDOW = 10  # fixes in the running mean of the NIS

T_LABEL = "t, s from the recording's start (companion's clock)"


def broken(t, y, gap_s=0.5):
    """t (n,), y (n, ...) with a NaN row inserted where t jumps by more than gap_s (no line drawn
    across an alignment's restart or a reset)."""
    idx = np.flatnonzero(np.diff(t) > gap_s) + 1
    return np.insert(t, idx, np.nan), np.insert(np.asarray(y, dtype=float), idx, np.nan, axis=0)


def phase_spans(events, end_s):
    """[(phase, from s, to s)] from the phase events (the Session starts idle)."""
    spans, phase, since = [], "idle", 0.0
    for t, e in events:
        if e.get("event") == "phase":
            spans.append((phase, since, t))
            phase, since = e["new"], t
    spans.append((phase, since, max(end_s, since)))
    return spans


def timeline_figure(name, events, end_s):
    fig, (ax_p, ax_o) = _figure(2, f"{name}: phases, alignment, resets, output", fast=True)
    spans = phase_spans(events, end_s)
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
    ax_o.set_xlabel(T_LABEL)
    return fig


def nav_figure(name, t, r_td, nav):
    fig, (ax_r, ax_v, ax_a) = _figure(3, f"{name}: the solution, every {SAMPLE_S:g} s of IMU time", fast=True)
    tt, r = broken(t, r_td)
    _, v = broken(t, nav[:, 5:8])
    _, a = broken(t, np.degrees(nav[:, 8:11]))
    for i, axis in enumerate(("north", "east", "down")):
        ax_r.plot(tt, r[:, i], label=axis)
        ax_v.plot(tt, v[:, i], label=axis)
    for i, axis in enumerate(("roll", "pitch", "yaw")):
        ax_a.plot(tt, a[:, i], label=axis)
    for ax, unit in ((ax_r, "position about the touchdown point (NED), m"),
                     (ax_v, "velocity over the ground (NED), m/s"),
                     (ax_a, "attitude (ZYX), deg")):
        ax.set_ylabel(unit, fontsize=8)
        ax.legend(loc="upper left", fontsize=7)
        ax.grid(alpha=0.3)
    ax_a.set_xlabel(T_LABEL)
    return fig


def sigma_figure(name, t, nav):
    fig, axes = _figure(5, f"{name}: the filter's one-sigma, sqrt(diag P)", fast=True)
    sd = nav[:, 11:26]
    groups = ((0, 1.0, "position, m", "NED"), (3, 1.0, "velocity, m/s", "NED"),
              (6, math.degrees(1.0), "attitude, deg", "NED"),
              (9, math.degrees(1.0) * 3600, "gyro bias, deg/h", "xyz"),
              (12, 1.0, "accel bias, m/s^2", "xyz"))
    for ax, (i0, scale, unit, axes_names) in zip(axes, groups, strict=True):
        tt, y = broken(t, sd[:, i0:i0 + 3] * scale)
        for j, axis in enumerate(axes_names):
            # the biases' sigma moves by a few per cent: a log axis would be all tick labels
            (ax.plot if i0 >= 9 else ax.semilogy)(tt, y[:, j], label=axis)
        ax.set_ylabel(unit, fontsize=8)
        ax.legend(loc="upper right", fontsize=7)
        ax.grid(alpha=0.3, which="both")
    axes[-1].set_xlabel(T_LABEL)
    return fig


def nis_figure(name, fixes, summary):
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
    ax_m.set_xlabel(T_LABEL + "; fixes at their arrival")
    return fig


def fixes_figure(name, fixes):
    fig, (ax, ax_c) = _figure(2, f"{name}: fix outcomes by reason", fast=True)
    reasons = sorted({str(e.get("reason")) for _, e in fixes}, key=lambda r: (r != "accepted", r))
    for k, reason in enumerate(reasons):
        t = np.array([tt for tt, e in fixes if str(e.get("reason")) == reason])
        ax.plot(t, np.full(len(t), k), "|", ms=8, color=f"C{k}")
        ax_c.step(t, np.arange(1, len(t) + 1), where="post", color=f"C{k}", label=f"{reason} ({len(t)})")
    ax.set_yticks(range(len(reasons)), reasons, fontsize=8)
    ax_c.set_ylabel("cumulative count")
    ax_c.legend(loc="upper left", fontsize=7)
    ax_c.set_xlabel(T_LABEL)
    return fig


def imu_session_figure(name, imu, requested_hz, timesync, sec):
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
    ax_rtt.set_xlabel(T_LABEL)
    return fig


def output_figure(name, sent, vs_ap, vs_truth, limit):
    rows = 4 if vs_truth is not None else 3
    fig, axes = _figure(rows, f"{name}: what was sent (VISION_POSITION_ESTIMATE) against the "
                              "autopilot's estimate" + (" and truth" if vs_truth else ""), fast=True)
    t = sent["t"]
    sd = np.sqrt(np.diagonal(sent["P"], axis1=1, axis2=2))
    for i, axis in enumerate("NED"):
        ax = axes[i]
        if vs_ap is not None and "d" in vs_ap:
            ax.plot(*broken(t, vs_ap["d"][:, i]), lw=0.8, label="ours - autopilot's")
        if vs_truth is not None:
            ax.plot(*broken(t, vs_truth["e"][:, i]), lw=0.8, label="ours - truth")
        tt, s = broken(t, 3 * sd[:, i])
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
    axes[-1].set_xlabel(T_LABEL + "; at the send")
    return fig

