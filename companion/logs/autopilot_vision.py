"""What the autopilot did with our vision, from its own log (:attr:`AutopilotLog.extra`).

ArduPilot DataFlash: the vision messages it received (``VISP`` VISION_POSITION_ESTIMATE with its
reset counter ``Rst`` (``RstCnt`` in older versions) and, where logged, ``Ign`` (ignored), ``VISV``
VISION_SPEED_ESTIMATE, ``VISO`` VISION_POSITION_DELTA / ODOMETRY), EKF3 core 0's innovations
(``XKF3`` IPN/IPE/IPD m, the position innovations of the source in use) and test ratios (``XKF4``
SP position, SV velocity, SH height; above 1 the sample is rejected), and its events (``EV``: the
source set switched to primary, secondary or tertiary, ids 85-87, and ``XKFS`` SS where logged:
what ``EK3_SRC*`` and an RC switch or a script do).
PX4 ULog: ``vehicle_visual_odometry`` (what the mavlink receiver made of our VPE or ODOMETRY),
``estimator_innovation_test_ratios`` ev_hpos / ev_vpos / ev_hvel (above 1: rejected),
``estimator_innovations`` ev_hpos (m), ``estimator_status_flags`` cs_ev_pos / cs_ev_yaw / cs_ev_hgt /
cs_ev_vel (fused), ``estimator_status`` reset counters.

Times are the log's t (s from its start); :func:`to_session` puts them on a session's clock.
"""

import numpy as np

DF_SOURCE_EVENTS = {85: "source set primary", 86: "source set secondary", 87: "source set tertiary"}
PX4_RESETS = ("reset_count_pos_ne", "reset_count_pod_d", "reset_count_vel_ne", "reset_count_vel_d",
              "reset_count_quat")


def _span_rate(t):
    return float((len(t) - 1) / (t[-1] - t[0])) if len(t) > 1 and t[-1] > t[0] else None


def _during(t, values, t0, t1):
    keep = (t >= t0) & (t <= t1)
    return t[keep], values[keep]


def summary(log):
    """dict of what the autopilot logged of our vision, or None when the log has none of it:
    received (count), source, rate_hz, t (received times), test_ratio {median, above_1, source,
    t, values}, fused_fraction, fused_source, fused_t/fused (flags), innovation_t/innovation
    (m, horizontal), events [(t, text)], resets {name: count}."""
    x = log.extra
    if log.format == "DataFlash":
        return _dataflash(x)
    if log.format == "ULog":
        return _ulog(x)
    return None


def _ratio(t, r, t0, t1, source):
    t, r = _during(t, r, t0, t1)
    r = np.where(np.isfinite(r), r, np.nan)
    ok = np.isfinite(r)
    if not ok.any():
        return None
    return {"median": float(np.median(r[ok])), "above_1": float(np.mean(r[ok] > 1.0)), "source": source,
            "t": t, "values": r}


def _dataflash(x):
    kind = next((k for k in ("VISP", "VISO", "VISV") if k in x and len(x[k]["t"])), None)
    events = [(float(t), DF_SOURCE_EVENTS[int(i)]) for t, i in
              zip(x.get("EV", {}).get("t", []), x.get("EV", {}).get("Id", []), strict=False)
              if int(i) in DF_SOURCE_EVENTS]
    xkfs = x.get("XKFS", {})
    if "SS" in xkfs and len(xkfs["SS"]) > 1:  # EKF3 core 0's source set, 0-based, where logged
        change = np.flatnonzero(np.diff(xkfs["SS"]) != 0) + 1
        events += [(float(xkfs["t"][i]), f"XKFS source set {int(xkfs['SS'][i]) + 1}") for i in change]
        events.sort()
    if kind is None and not events:
        return None
    out = {"received": 0, "source": None, "events": events, "resets": {}}
    if kind is None:
        return out
    t = x[kind]["t"]
    out.update(received=len(t), source=kind, rate_hz=_span_rate(t), t=t)
    rst = next((k for k in ("Rst", "RstCnt") if k in x[kind]), None)  # the name differs by version
    if rst is not None:
        out["resets"][f"{kind} reset counter changes"] = int(np.sum(np.diff(x[kind][rst]) != 0))
    if "XKF4" in x and "SP" in x["XKF4"]:
        out["test_ratio"] = _ratio(x["XKF4"]["t"], x["XKF4"]["SP"], t[0], t[-1], "XKF4 SP (position)")
    if "XKF3" in x and "IPN" in x["XKF3"]:
        ti, inn = _during(x["XKF3"]["t"], np.hypot(x["XKF3"]["IPN"], x["XKF3"]["IPE"]), t[0], t[-1])
        out.update(innovation_t=ti, innovation=inn)
    if "Ign" in x[kind]:  # VISP's own "ignored" flag: the message arrived but was not used
        ign = x[kind]["Ign"] != 0
        out.update(fused_fraction=float(np.mean(~ign)), fused_source=f"{kind} Ign = 0 (not ignored)",
                   fused_t=t, fused=(~ign).astype(float))
    return out


def _ulog(x):
    odo = x.get("vehicle_visual_odometry")
    flags = x.get("estimator_status_flags")
    if odo is None or not len(odo["t"]):
        return None
    t = odo["t"]
    out = {"received": len(t), "source": "vehicle_visual_odometry", "rate_hz": _span_rate(t), "t": t,
           "events": [], "resets": {}}
    tr = x.get("estimator_innovation_test_ratios")
    if tr is not None and "ev_hpos[0]" in tr:
        r = np.fmax(tr["ev_hpos[0]"], tr["ev_hpos[1]"]) if "ev_hpos[1]" in tr else tr["ev_hpos[0]"]
        out["test_ratio"] = _ratio(tr["t"], r, t[0], t[-1], "estimator_innovation_test_ratios ev_hpos")
    inn = x.get("estimator_innovations")
    if inn is not None and "ev_hpos[0]" in inn:
        ti, v = _during(inn["t"], np.hypot(inn["ev_hpos[0]"], inn["ev_hpos[1]"]), t[0], t[-1])
        out.update(innovation_t=ti, innovation=v)
    if flags is not None and "cs_ev_pos" in flags:
        ft, f = _during(flags["t"], flags["cs_ev_pos"], t[0], t[-1])
        if len(ft):
            out.update(fused_fraction=float(np.mean(f != 0)), fused_t=ft, fused=(f != 0).astype(float),
                       fused_source="estimator_status_flags cs_ev_pos")
            for name in ("cs_ev_yaw", "cs_ev_hgt", "cs_ev_vel"):
                if name in flags:
                    on = _during(flags["t"], flags[name], t[0], t[-1])[1] != 0
                    out[f"{name}_fraction"] = float(np.mean(on))
    st = x.get("estimator_status")
    if st is not None:
        out["resets"] = {k: int(np.sum(np.diff(st[k]) > 0)) for k in PX4_RESETS if k in st}
    return out


def to_session(t_log, log, timesync, t0_ns):
    """Log times t (n,) s -> s from a session's start on companion's clock, through the log's
    own boot clock (``info['t0_boot_us']``) and the session's TIMESYNC: timesync is its rows
    (companion ns, converged, offset ns = autopilot minus companion, ...) at each change; the
    autopilot's boot time of each converged row against its companion time is interpolated
    (extrapolated with the first and last offsets), so a drifting offset is followed. None when
    the log's clock is not the autopilot's boot clock or TIMESYNC never converged."""
    boot0 = log.info.get("t0_boot_us")
    rows = [(float(r[0]), float(r[0]) + float(r[2])) for r in timesync if r[1]]
    if boot0 is None or not rows:
        return None
    comp = np.array([c for c, _ in rows])
    boot = np.array([b for _, b in rows])
    keep = np.concatenate([[True], np.diff(boot) > 0])
    comp, boot = comp[keep], boot[keep]
    b = np.asarray(t_log, dtype=float) * 1e9 + boot0 * 1e3
    c = np.interp(b, boot, comp)
    c = np.where(b < boot[0], b - (boot[0] - comp[0]), c)
    c = np.where(b > boot[-1], b - (boot[-1] - comp[-1]), c)
    return (c - t0_ns) * 1e-9


def markdown(v, log_name, on_session=False):
    """The report's section on the autopilot's side."""
    out = [f"## The autopilot's side ({log_name})", ""]
    if v is None:
        return out + ["The log holds no vision messages (no VISP/VISO/VISV, no vehicle_visual_odometry): "
                      "the autopilot received none, or does not log them.", ""]
    clock = "on this session's clock (through TIMESYNC)" if on_session else "t: s from the log's start"
    if v["received"]:
        out.append(f"- received: {v['received']} {v['source']} from t = {v['t'][0]:.3f} to {v['t'][-1]:.3f} s"
                   f" ({clock})" + (f", {v['rate_hz']:.1f} Hz" if v.get("rate_hz") else ""))
    tr = v.get("test_ratio")
    if tr is not None:
        out.append(f"- innovation test ratio ({tr['source']}): median {tr['median']:.2f}, "
                   f"{100 * tr['above_1']:.1f} % above 1 (rejected)")
    if v.get("fused_fraction") is not None:
        names = ("cs_ev_yaw_fraction", "cs_ev_hgt_fraction", "cs_ev_vel_fraction")
        extra = ", ".join(f"{k[3:-9]} {100 * v[k]:.0f} %" for k in names if k in v)
        out.append(f"- fused ({v['fused_source']}): {100 * v['fused_fraction']:.0f} % of the samples while "
                   "vision came" + (f"; also {extra}" if extra else ""))
    if v.get("innovation") is not None and len(v["innovation"]):
        out.append(f"- horizontal position innovation: median {np.median(v['innovation']):.2f} m, "
                   f"max {np.max(v['innovation']):.2f} m")
    for t, text in v["events"]:
        out.append(f"- at t = {t:.3f} s: {text}")
    if v["resets"]:
        out.append("- resets: " + ", ".join(f"{k} {n}" for k, n in v["resets"].items()))
    return out + [""]


def figure(v, name, t_label, sent_t=None):
    """received (and, on a session, sent) per second, the test ratio, the fusion flag."""
    from companion.logs.report import figure as _figure

    fig, (ax_n, ax_r, ax_f) = _figure(3, f"{name}: the autopilot's side of our vision", fast=True)
    first = min(v["t"][0], sent_t[0]) if sent_t is not None and len(sent_t) else v["t"][0]
    edges = np.arange(np.floor(first), np.ceil(v["t"][-1]) + 1.0, 1.0)
    ax_n.stairs(np.histogram(v["t"], edges)[0], edges, label=f"received ({v['source']})")
    if sent_t is not None and len(sent_t):
        ax_n.stairs(np.histogram(sent_t, edges)[0], edges, label="sent (our tlog)", ls="--")
    ax_n.set_ylabel("messages per second", fontsize=8)
    ax_n.legend(loc="lower right", fontsize=7)
    tr = v.get("test_ratio")
    if tr is not None:
        ax_r.semilogy(tr["t"], np.maximum(tr["values"], 1e-3), ".", ms=3, label=tr["source"])
        ax_r.axhline(1.0, color="r", lw=0.8, label="1: rejected above")
        ax_r.legend(loc="upper right", fontsize=7)
    ax_r.set_ylabel("innovation test ratio", fontsize=8)
    if v.get("fused_t") is not None:
        ax_f.step(v["fused_t"], v["fused"], where="post", label=v["fused_source"])
        ax_f.legend(loc="lower right", fontsize=7)
    ax_f.set_yticks([0, 1], ["not fused", "fused"])
    ax_f.set_xlabel(t_label)
    return fig
