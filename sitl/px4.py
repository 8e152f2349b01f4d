"""``companion-sitl px4 SESSION``: what PX4's EKF2 makes of a recorded session's vision output.

PX4's EKF2 estimator library (PX4-ECL, PX4 v1.12's EKF2) driven by the tool in
``../shared/tools/px4-ekf2`` (its README: ``build.sh`` builds ``ecl_consumer`` into a cache
folder, ``from_session.py`` feeds it the session's tlog the way PX4's mavlink receiver and EKF2
module take each message) is run on the session for the documented PX4 set-ups, and EKF2's own
solution is compared with the simulator's truth:

* ``gps``: EKF2_AID_MASK 25 (GPS + EV position + EV yaw), baro height, GPS kept in the mask;
* ``switch``: the same, set to 24 (EV only) at the GNSS loss, as docs/autopilot-setup.md tells a
  PX4 user to do;
* ``ev``: 24 from the start, EKF2_HGT_MODE vision.

Always EKF2_EV_DELAY 0 (our ``usec`` is the state's time through TIMESYNC), EKF2_EVP_NOISE
0.1 m, EKF2_EVA_NOISE 0.05 rad, EKF2_EVP_GATE 5 (the tool's defaults).

The figures asserted on and printed are EKF2's *global* position (its local position through
its own map projection, what PX4 publishes and flies its mission's landing point on) against
truth over the GNSS-free, vision-aided part: RMS, the error at the last sample before
touchdown, EV positions fused / rejected after EKF2 started fusing them, horizontal position
resets. For that the truth must be the true geometry: ``truth.csv`` (written by ``companion-sitl
landing --record`` in the emulated autopilot's local frame, ArduPilot's unless it emulated a
PX4) is read back through that frame and handed to the tool as the WGS-84 tangent plane at the
EKF origin. The tool's "local" and "VPE itself" figures compare PX4-frame numbers with that
tangent truth, so they carry the two frames' difference; :func:`vpe_figures` reads the VPEs
through the frame they were written in instead.

:func:`record` flies a SITL landing whose companion writes PX4's local frame
(``output.local_frame: px4``; the emulated autopilot stays an ArduPilot in every other way), so
that the session is what a PX4 would have received.
"""

import concurrent.futures
import json
import math
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile

import numpy as np

from companion import earth, local_frame
from companion.cli import write_json

REPO = pathlib.Path(__file__).resolve().parents[1]
MODES = ("gps", "switch", "ev")
MODE_LABELS = {"gps": "GPS + EV pos + EV yaw (AID_MASK 25), baro height",
               "switch": "25, then EV only (24) at the GNSS loss",
               "ev": "EV only (24) from the start, EV height"}
MAV_AUTOPILOT_FRAMES = {3: "ardupilot", 12: "px4"}


class ToolMissing(RuntimeError):
    """The EKF2 tool, its sources or a compiler is not there (the message says which)."""


def tool_dir():
    """The px4-ekf2 tool's folder: $COMPANION_PX4_EKF2_TOOL, else ../shared/tools/px4-ekf2 beside
    the repository."""
    default = REPO.parent / "shared" / "tools" / "px4-ekf2"
    return pathlib.Path(os.environ.get("COMPANION_PX4_EKF2_TOOL", default))


def missing():
    """Why the EKF2 tool cannot run here (a sentence), or None when it can."""
    tool = tool_dir()
    for need in ("build.sh", "from_session.py", "driver.cpp"):
        if not (tool / need).is_file():
            return f"no {need} in {tool} (the PX4 EKF2 tool of ../shared; COMPANION_PX4_EKF2_TOOL moves it)"
    ecl = tool.parent.parent / "third_party" / "px4-ecl" / "EKF" / "ekf.cpp"
    if not ecl.is_file() and "ECL_SRC" not in os.environ:
        return f"no PX4-ECL sources at {ecl.parent.parent}"
    for exe in ("cmake", "g++"):
        if shutil.which(exe) is None:
            return f"no {exe} on PATH (a C++ compiler and cmake build the EKF2 consumer)"
    return None


def build(build_dir=None):
    """Build (once; later calls only check) the EKF2 consumer; returns its path. build_dir: the
    build folder (default: the tool's, in the user's cache; never in ../shared)."""
    why = missing()
    if why:
        raise ToolMissing(why)
    env = dict(os.environ)
    if build_dir is not None:
        env["PX4_EKF2_BUILD"] = str(build_dir)
    res = subprocess.run(["bash", str(tool_dir() / "build.sh")], capture_output=True, text=True, env=env)
    if res.returncode != 0:
        raise ToolMissing("the EKF2 consumer did not build:\n" + res.stderr[-2000:])
    return res.stdout.strip().splitlines()[-1]


def _session_folder(path):
    path = pathlib.Path(path)
    if (path / "core-0000.jsonl").exists():
        return path
    subs = sorted(p for p in path.iterdir() if (p / "core-0000.jsonl").exists()) if path.is_dir() else []
    if not subs:
        raise ValueError(f"no session (core-0000.jsonl) in {path}")
    return subs[-1]


def _link_facts(folder):
    """From the session's tlog: the autopilot's MAV_AUTOPILOT, its first EKF origin (lat, lon rad,
    ellipsoidal h m, through GPS_RAW_INT's undulation), and the companion's recorded config."""
    from pymavlink import mavutil

    autopilot, origin, undulation = None, None, None
    for part in sorted(folder.glob("session-*.tlog")):
        log = mavutil.mavlink_connection(str(part), dialect="ardupilotmega", robust_parsing=True)
        while True:
            m = log.recv_match(type=["HEARTBEAT", "GPS_GLOBAL_ORIGIN", "GPS_RAW_INT"])
            if m is None:
                break
            kind = m.get_type()
            if kind == "HEARTBEAT" and m.get_srcComponent() == 1 and autopilot is None:
                autopilot = m.autopilot
            elif kind == "GPS_GLOBAL_ORIGIN" and origin is None:
                origin = (math.radians(m.latitude * 1e-7), math.radians(m.longitude * 1e-7),
                          m.altitude * 1e-3)
            elif kind == "GPS_RAW_INT" and undulation is None and getattr(m, "alt_ellipsoid", 0):
                undulation = (m.alt_ellipsoid - m.alt) * 1e-3
            if autopilot is not None and origin is not None and undulation is not None:
                break
    if origin is None:
        raise ValueError(f"{folder}: no GPS_GLOBAL_ORIGIN in the tlog: the VPE's frame is unknown")
    origin = (origin[0], origin[1], origin[2] + (undulation or 0.0))
    return autopilot, origin


def sent_frame(folder, autopilot):
    """The local frame the companion wrote (its recorded config's output.local_frame; auto: the
    autopilot's), or "touchdown" for a touchdown-frame session."""
    import yaml

    out = {}
    try:  # the config as it ran, kept in the session (docs/logs.md)
        data = yaml.safe_load((folder / "config" / "companion.yaml").read_text()) or {}
    except (OSError, yaml.YAMLError):
        data = {}
    if isinstance(data, dict) and isinstance(data.get("output"), dict):
        out = data["output"]
    if out.get("frame", "ekf_origin") == "touchdown":
        return "touchdown"
    return local_frame.frame_for_autopilot(autopilot, out.get("local_frame", "auto"))


def tangent_truth(truth_csv, frame, origin):
    """truth.csv rows (usec, x, y, z in ``frame`` about origin) as the tangent plane's numbers."""
    rows = np.loadtxt(truth_csv, delimiter=",", skiprows=1, ndmin=2)
    out = rows.copy()
    for k, (_, n, e, d) in enumerate(rows):
        lla = local_frame.lla_from_ned(frame, n, e, d, origin)
        out[k, 1:4] = earth.ned_point(*lla, origin)
    return out


def prepared(session, work):
    """A folder in work that the tool reads as the session with a tangent-plane truth.csv;
    returns (that folder, facts: autopilot, frames, origin)."""
    folder = _session_folder(session)
    truth_csv = next((p for p in (folder / "truth.csv", folder.parent / "truth.csv") if p.exists()), None)
    if truth_csv is None:
        raise ValueError(f"no truth.csv in {folder} or its parent "
                         "(companion-sitl landing --record writes it)")
    autopilot, origin = _link_facts(folder)
    truth_frame = MAV_AUTOPILOT_FRAMES.get(autopilot, "tangent")  # the emulator's own
    view = pathlib.Path(work) / "session"
    view.mkdir(parents=True, exist_ok=True)
    link = view / folder.name
    if not link.exists():
        link.symlink_to(folder.resolve(), target_is_directory=True)
    rows = tangent_truth(truth_csv, truth_frame, origin)
    np.savetxt(view / "truth.csv", rows, delimiter=",", header="usec,x_m,y_m,z_m", comments="",
               fmt=["%d", "%.4f", "%.4f", "%.4f"])
    facts = {"autopilot": autopilot, "truth_frame": truth_frame, "sent_frame": sent_frame(folder, autopilot),
             "origin_deg": [math.degrees(origin[0]), math.degrees(origin[1]), origin[2]],
             "session": folder.name}
    return view, facts


def run_mode(view, mode, binary, work, extra=(), name=None):
    """One EKF2 run of the tool (from_session.py) on the prepared view; its figures (a dict).
    name: its files' name in work (default: the mode)."""
    name = name or mode
    out, csv = pathlib.Path(work) / f"{name}.json", pathlib.Path(work) / f"{name}-ekf2.csv"
    cmd = [sys.executable, str(tool_dir() / "from_session.py"), str(view), "--mode", mode,
           "--bin", str(binary), "--json", str(out), "--ekf-csv", str(csv), "--quiet", *extra]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0 or not out.exists():
        raise RuntimeError(f"from_session.py --mode {mode} failed ({res.returncode}):\n{res.stderr[-2000:]}")
    fig = json.loads(out.read_text())
    # EV positions rejected once EKF2 settled (3 s after its last horizontal reset in the
    # GNSS-free part: the tool's "steady" start) to touchdown, from its per-output counters
    cols = csv.read_text().splitlines()
    names = cols[0].split(",")
    i_t, i_rej = names.index("time_us"), names.index("ev_pos_rejected")
    series = [(float(r.split(",")[i_t]), float(r.split(",")[i_rej])) for r in cols[1:]]
    before = [n for t, n in series if t < fig["steady_from_us"]]
    until = [n for t, n in series if t <= fig["window_us"][1]]
    fig["ev_pos_rejected_settled"] = int((until[-1] if until else 0) - (before[-1] if before else 0))
    # horizontal position resets later than 0.5 s after the GNSS loss (the switch's own is at it)
    fig["resets_pos_ne_after_loss"] = sum(
        1 for line in fig.get("events", []) if ",reset_posNE," in line
        and int(line.split(",")[1]) > fig["gnss_lost_us"] + 500_000)
    return fig


def summary(fig):
    """The figures asserted on, from one run of the tool: EKF2's global position against truth
    over the GNSS-free part (RMS, at the last sample before touchdown, after the last reset
    settled), EV positions fused / rejected after EKF2 started fusing them, resets, the VPEs'."""
    g, steady = fig["ekf_global"], fig["ekf_global_steady"]
    cw, rw = fig["ev_counts_window"], fig["resets_window"]
    return {"rms_m": g and g["rms_3d_m"], "at_touchdown_m": g and g["last_before_touchdown"]["err_3d_m"],
            "at_touchdown_s_before": g and g["last_before_touchdown"]["t_s_before_td"],
            "steady_rms_m": steady and steady["rms_3d_m"], "max_m": g and g["max_3d_m"],
            "ev_pos_fused": cw["ev_pos_fused"], "ev_pos_rejected": cw["ev_pos_rejected"],
            "ev_pos_rejected_whole_run": fig["ev_counts_total"]["ev_pos_rejected"],
            "ev_pos_rejected_settled": fig["ev_pos_rejected_settled"],
            "resets_pos_ne_after_loss": fig["resets_pos_ne_after_loss"],
            "resets_pos_ne": rw["resets_posNE"], "resets_pos_d": rw["resets_posD"],
            "resets_vel_ne": rw["resets_velNE"], "resets_quat": rw["resets_quat"],
            "window_s": fig["window_s"], "ev_pos_test_ratio_max": fig["ev_pos_test_ratio_window"]["max"],
            "local_at_touchdown_m": fig["ekf_local"]
            and fig["ekf_local"]["last_before_touchdown"]["err_3d_m"]}


WRONG_POSITION = 44.8  # chi2_3(1 - 1e-9): the product's wrong position (sitl.autopilot)


def vpe_figures(session):
    """The VPEs themselves against truth up to touchdown, each read back through the frame it was
    written in (the tool's own "VPE itself" compares PX4-frame numbers with tangent truth, and
    the emulated autopilot reads them in its own frame): RMS and mean NED, the last one's error,
    wrong positions (Mahalanobis distance under the sent covariance above WRONG_POSITION), and
    how far the last one's numbers would have named had they been read as the other frame
    (tangent for px4 numbers, px4 for any other). Touchdown: where truth.csv stops moving (the
    SITL holds its last sample on the ground, while the IMU it sends does not decelerate: the
    VPEs sent after it, before the landed state stops the output, are counted apart)."""
    from pymavlink import mavutil

    folder = _session_folder(session)
    autopilot, origin = _link_facts(folder)
    frame, truth_frame = sent_frame(folder, autopilot), MAV_AUTOPILOT_FRAMES.get(autopilot, "tangent")
    if frame == "touchdown":
        return None
    truth_csv = next(p for p in (folder / "truth.csv", folder.parent / "truth.csv") if p.exists())
    rows = np.loadtxt(truth_csv, delimiter=",", skiprows=1, ndmin=2)
    truth = {int(r[0]): r[1:] for r in rows}
    still = np.linalg.norm(rows[:, 1:4] - rows[-1, 1:4], axis=1) < 1e-3
    k = len(still) - 1
    while k > 0 and still[k - 1]:
        k -= 1
    usec_touchdown = int(rows[k, 0]) if still[-1] and k < len(still) - 1 else None
    other = "tangent" if frame == "px4" else "px4"
    errors, other_offsets, wrong, after = [], [], 0, 0
    for part in sorted(folder.glob("session-*.tlog")):
        log = mavutil.mavlink_connection(str(part), dialect="ardupilotmega", robust_parsing=True)
        while (m := log.recv_match(type="VISION_POSITION_ESTIMATE")) is not None:
            if m.usec not in truth:
                continue
            if usec_touchdown is not None and m.usec > usec_touchdown:
                after += 1
                continue
            lla_true = local_frame.lla_from_ned(truth_frame, *truth[m.usec], origin)
            r_true = earth.ned_point(*lla_true, origin)
            r_sent = earth.ned_point(*local_frame.lla_from_ned(frame, m.x, m.y, m.z, origin), origin)
            r_other = earth.ned_point(*local_frame.lla_from_ned(other, m.x, m.y, m.z, origin), origin)
            errors.append(np.subtract(r_sent, r_true))
            c = m.covariance
            P = np.array([[c[0], c[1], c[2]], [c[1], c[6], c[7]], [c[2], c[7], c[11]]])
            try:
                d2 = float(errors[-1] @ np.linalg.solve(P, errors[-1]))
            except np.linalg.LinAlgError:
                d2 = math.inf
            wrong += not d2 <= WRONG_POSITION
            other_offsets.append(float(np.linalg.norm(np.subtract(r_other, r_sent))))
    if not errors:
        return None
    e = np.array(errors)
    return {"frame": frame, "count": len(e), "rms_m": float(np.sqrt(np.mean(np.sum(e**2, axis=1)))),
            "mean_n_e_d_m": [float(x) for x in e.mean(axis=0)], "last_m": float(np.linalg.norm(e[-1])),
            "wrong_positions": wrong, "after_touchdown": after,
            "read_as": other, "read_as_offset_last_m": other_offsets[-1],
            "read_as_offset_max_m": max(other_offsets)}


def analyse(session, modes=MODES, binary=None, extra=(), variants=()):
    """EKF2 on a recorded session for each set-up: {"facts": ..., "modes": {name: summary},
    "vpe": vpe_figures}. variants: more runs, (name, mode, extra arguments of from_session.py)."""
    binary = binary or build()
    with tempfile.TemporaryDirectory(prefix="companion-px4-") as work:
        view, facts = prepared(session, work)
        result = {"facts": facts, "modes": {}, "raw": {}, "vpe": vpe_figures(session)}
        runs = [(m, m, ()) for m in modes] + list(variants)
        # two at a time: each is a Python conversion and a single-threaded EKF2 (~3 s)
        with concurrent.futures.ThreadPoolExecutor(max_workers=2) as pool:
            figs = list(pool.map(lambda run: run_mode(view, run[1], binary, work, [*extra, *run[2]], run[0]),
                                 runs))
        for (name, _, _), fig in zip(runs, figs, strict=True):
            result["modes"][name] = summary(fig)
            result["modes"][name]["mean_n_e_d_m"] = fig["ekf_global"] and fig["ekf_global"]["mean_n_e_d_m"]
            keep = ("timesync", "frame_scale_px4_vs_tangent", "vpe", "events", "params")
            result["raw"][name] = {k: fig[k] for k in keep if k in fig}
    return result


def print_result(result, stream=sys.stdout):
    f = result["facts"]
    lines = [f"PX4 EKF2 (PX4-ECL, v1.12) on {f['session']}: EKF2's global position against truth, "
             "GNSS-free vision-aided part",
             f"  the companion wrote the {f['sent_frame']} frame (its autopilot said MAV_AUTOPILOT "
             f"{f['autopilot']}); EKF origin {f['origin_deg'][0]:.7f}, {f['origin_deg'][1]:.7f} deg"]
    if f["sent_frame"] != "px4":
        lines.append(f"  NOTE: PX4 reads VPE numbers in its own map projection; these were written in the "
                     f"{f['sent_frame']} frame, so EKF2 is fed positions off by the frames' difference "
                     "(output.local_frame: px4, or a PX4 HEARTBEAT, writes PX4's)")
    lines.append(f"  {'set-up':50s} {'RMS m':>6s} {'at TD':>6s} {'steady':>6s} {'EV fused/rej':>13s} "
                 f"{'resets NE':>9s}")
    def num(x):
        return "-" if x is None else f"{x:.2f}"

    for mode, s in result["modes"].items():
        label = mode + ": " + MODE_LABELS.get(mode, "")
        lines.append(f"  {label:50s} {num(s['rms_m']):>6s} {num(s['at_touchdown_m']):>6s} "
                     f"{num(s['steady_rms_m']):>6s} {s['ev_pos_fused']:>6d}/{s['ev_pos_rejected']:<6d} "
                     f"{s['resets_pos_ne']:>9d}")
    v = result.get("vpe")
    if v:
        label = f"the VPEs themselves (read in the {v['frame']} frame)"
        lines.append(f"  {label:50s} {num(v['rms_m']):>6s} {num(v['last_m']):>6s}   mean NED "
                     f"[{', '.join(num(x) for x in v['mean_n_e_d_m'])}] m")
        lines.append(f"  the same numbers read as the {v['read_as']} frame name a point "
                     f"{num(v['read_as_offset_last_m'])} m away at the last VPE (up to "
                     f"{num(v['read_as_offset_max_m'])} m on the approach)")
    print("\n".join(lines), file=stream)


def record(record_dir, *, vehicle="plane", gnss_lost_s=15.0, seed=1, speed=1.0, scenario="consumer-mems",
           frame="px4", messages=None):
    """Fly a SITL landing whose companion writes PX4's local frame (output.local_frame: px4; frame:
    another, e.g. "tangent" for what it wrote before) and record it in record_dir (with
    truth.csv, in the emulated autopilot's frame, as ``companion-sitl landing --record`` writes
    it); messages: the output.messages list (None: the default VPE + VSE). Returns the emulated
    autopilot's report."""
    from sitl import landing

    record_dir = pathlib.Path(record_dir)
    record_dir.mkdir(parents=True, exist_ok=True)
    profile = "fixed-wing" if vehicle == "plane" else "paper"
    with tempfile.TemporaryDirectory(prefix="companion-px4-rec-") as folder:
        ports = landing.Ports.free()
        cfg = landing.service_config(folder, ports.mav, ports.det, scenario, record_dir=record_dir)
        text = cfg.read_text()
        if "frame: ekf_origin}" not in text:
            raise RuntimeError("sitl.landing.service_config's output line changed: cannot set local_frame")
        more = f", messages: [{', '.join(messages)}]" if messages else ""
        cfg.write_text(text.replace("frame: ekf_origin}", f"frame: ekf_origin, local_frame: {frame}{more}}}"))
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
        daemon = landing.start_daemon(cfg, env)
        try:
            ap_rc, cam_rc, report, _ = landing.fly_children(
                folder, ports, vehicle=vehicle, profile=profile, scenario=scenario, seed=seed, env=env,
                speed=speed, gnss_lost_s=gnss_lost_s)
        finally:
            daemon_rc = daemon.stop()
    if report is None or ap_rc != 0 or cam_rc != 0 or daemon_rc != 0:
        raise RuntimeError(f"the recorded landing failed: autopilot {ap_rc}, camera {cam_rc}, "
                           f"daemon {daemon_rc}:\n"
                           + "".join(daemon.lines[-15:]))
    truth = report.pop("vpe_truth", [])
    lines = ["usec,x_m,y_m,z_m"] + [",".join(map(str, row)) for row in truth]
    (record_dir / "truth.csv").write_text("\n".join(lines) + "\n")
    return report


def main(argv=None):
    """``companion-sitl px4 SESSION [--mode ...] [--json OUT] [--record --vehicle V]``; exit 0, 1
    when the tool cannot run here, 2 for a bad session."""
    import argparse

    ap = argparse.ArgumentParser(prog="companion-sitl px4", description=__doc__.split("\n\n")[0])
    add_arguments(ap)
    return command(ap.parse_args(argv))


def add_arguments(ap):
    ap.add_argument("session",
                    help="a recorded session folder or recording root (companion-sitl landing --record)")
    ap.add_argument("--mode", action="append", choices=MODES, default=None,
                    help="EKF2 set-up (repeatable; default: all three)")
    ap.add_argument("--record", action="store_true",
                    help="first fly a SITL landing into SESSION with the companion writing PX4's frame")
    ap.add_argument("--vehicle", choices=("plane", "copter"), default="plane", help="with --record")
    ap.add_argument("--gnss-lost-s", type=float, default=15.0, help="with --record (default: %(default)s)")
    ap.add_argument("--json", default=None, help="write the figures here")
    ap.set_defaults(handler=command)


def command(args):
    try:
        binary = build()
    except ToolMissing as exc:
        print(f"companion-sitl px4: {exc}", file=sys.stderr)
        return 1
    try:
        if args.record:
            record(args.session, vehicle=args.vehicle, gnss_lost_s=args.gnss_lost_s)
        result = analyse(args.session, tuple(args.mode or MODES), binary)
    except (ValueError, OSError) as exc:
        print(f"companion-sitl px4: {exc}", file=sys.stderr)
        return 2
    except RuntimeError as exc:
        print(f"companion-sitl px4: {exc}", file=sys.stderr)
        return 1
    print_result(result)
    if args.json:
        write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
