"""report.md of the session report (:mod:`companion.logs.session_analysis`): the markdown of its
summary dict."""

import math
import os

from companion.logs.report import GAP_FACTOR
from companion.logs.report import fmt as _fmt

STAMP_OFF_S = 0.02  # a VPE whose usec is further than this from its state's time is stamped off

def event_rows(events):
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


def session_markdown(s, settings, events, figures, nav_t, nav, sent):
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
    coast = "none" if settings.coast_limit_s is None else f"{settings.coast_limit_s:g} s"
    out += ["", "## Configuration", "",
            "| output frame | mode | messages | rate | measurements (NIS dof) | gate | min fixes | "
            "coast limit | sigma limit |", "|---|---|---|---:|---|---:|---:|---:|---:|",
            f"| {settings.output_frame} | {settings.output_mode} | {', '.join(settings.messages)} | "
            f"{settings.output_rate_hz:g} Hz | {f.fix_form.value} ({nis['dof']}) | "
            f"{nis['gate']:.2f} (P = {f.gate_probability:g}) | {settings.min_fixes} | "
            f"{coast} | {settings.pos_sd_limit_m:g} m |", "",
            "## Timeline", "", "t: seconds from the recording's start on companion's clock; IMU t: the "
            "autopilot's IMU clock, s (empty before alignment).", "",
            "| t, s | IMU t, s | what |", "|---:|---:|---|"]
    out += [f"| {t:.3f} | {_fmt(it, 3)} | {text} |" for t, it, text, _ in event_rows(events)]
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


