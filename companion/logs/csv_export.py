"""``companion analyze --csv``: every plotted series as a CSV file in ``DIR/csv/`` (one header row
of names with units, then numbers; for PlotJuggler and spreadsheets). Times are the figures' own:
seconds from the log's start (autopilot logs) or the recording's start (sessions).
"""

import math
import os

import numpy as np

from companion.errors import OutputFileError


def write(out_dir, name, columns):
    """DIR/csv/NAME.csv of columns {header: (n,) values}, all of one length; returns its path."""
    folder = os.path.join(out_dir, "csv")
    path = os.path.join(folder, f"{name}.csv")
    names = list(columns)
    values = [np.asarray(columns[k]) for k in names]
    n = min((len(v) for v in values), default=0)
    try:
        os.makedirs(folder, exist_ok=True)
        with open(path, "w", encoding="utf-8") as f:
            f.write(",".join(names) + "\n")
            for i in range(n):
                f.write(",".join(_cell(v[i]) for v in values) + "\n")
    except OSError as exc:
        raise OutputFileError(f"{path}: cannot write: {exc.strerror or exc}") from None
    return path


def _cell(x):
    if isinstance(x, str | np.str_):
        return '"' + str(x).replace('"', '""') + '"'
    if isinstance(x, bool | np.bool_):
        return "1" if x else "0"
    x = float(x)
    return "" if not math.isfinite(x) else repr(x)


def autopilot_log(out_dir, log, st, run, vision):
    """The series of an autopilot-log report: imu, vibration, allan_gyro/allan_accel, drift,
    modes, messages, vision (what exists)."""
    from companion.logs import imu_stats

    paths = []
    w, f = imu_stats.rates(log.imu)
    axes = ("x", "y", "z")
    cols = {"t_s": log.imu.t}
    cols.update({f"gyro_{a}_deg_s": np.degrees(w[:, k]) for k, a in enumerate(axes)})
    cols.update({f"accel_{a}_m_s2": f[:, k] for k, a in enumerate(axes)})
    paths.append(write(out_dir, "imu", cols))
    if st.get("vibration") is not None and len(st["vibration"][0]):
        vt, vib = st["vibration"]
        paths.append(write(out_dir, "vibration", {"t_s": vt, **{f"vibration_{a}_m_s2": vib[:, k]
                                                                 for k, a in enumerate(axes)}}))
    for key, name, unit, scale in (("gyro_allan", "allan_gyro", "deg_h", 1.0 / imu_stats.DEG_H),
                                   ("accel_allan", "allan_accel", "m_s2", 1.0)):
        a = st.get(key)
        if a is not None:
            paths.append(write(out_dir, name, {"tau_s": a.tau, **{f"adev_{x}_{unit}": a.adev[:, k] * scale
                                                                  for k, x in enumerate(axes)}}))
    if run is not None:
        d = run.drift
        cols = {"t_s": d.t}
        ned = ("north", "east", "down")
        cols.update({f"position_error_{a}_m": d.dr_n[:, k] for k, a in enumerate(ned)})
        cols.update({f"velocity_error_{a}_m_s": d.dv_n[:, k] for k, a in enumerate(ned)})
        cols.update({f"{a}_error_deg": np.degrees(d.drpy[:, k])
                     for k, a in enumerate(("roll", "pitch", "yaw"))})
        paths.append(write(out_dir, "drift", cols))
    if log.modes:
        paths.append(write(out_dir, "modes", {"t_s": [m.t for m in log.modes],
                                              "mode": [m.mode for m in log.modes],
                                              "armed": [m.armed for m in log.modes]}))
    if log.messages:
        paths.append(write(out_dir, "messages", {"t_s": [m[0] for m in log.messages],
                                                 "severity": [m[1] or "" for m in log.messages],
                                                 "text": [m[2] for m in log.messages]}))
    paths += _vision(out_dir, vision)
    return paths


def _vision(out_dir, vision):
    paths = []
    if vision is None or not vision.get("received"):
        return paths
    paths.append(write(out_dir, "vision_received", {"t_s": vision["t"]}))
    tr = vision.get("test_ratio")
    if tr is not None:
        paths.append(write(out_dir, "vision_test_ratio", {"t_s": tr["t"], "test_ratio": tr["values"]}))
    if vision.get("fused_t") is not None:
        paths.append(write(out_dir, "vision_fused", {"t_s": vision["fused_t"], "fused": vision["fused"]}))
    return paths


def session(out_dir, nav_t, nav, fixes, nis, sent, imu, vision):
    """The series of a session report: nav (the solution and its sigma), fixes (outcome, NIS),
    sent (our VPEs and their sigma), imu_intervals, and the autopilot's side."""
    paths = []
    if len(nav):
        names = ["t_s", "imu_t_s", "lat_deg", "lon_deg", "h_m", "v_north_m_s", "v_east_m_s",
                 "v_down_m_s", "roll_deg", "pitch_deg", "yaw_deg"]
        cols = dict(zip(names, [nav_t, nav[:, 1], np.degrees(nav[:, 2]), np.degrees(nav[:, 3]),
                                nav[:, 4], nav[:, 5], nav[:, 6], nav[:, 7], *np.degrees(nav[:, 8:11]).T],
                        strict=True))
        states = ([f"sd_position_{a}_m" for a in ("north", "east", "down")]
                  + [f"sd_velocity_{a}_m_s" for a in ("north", "east", "down")]
                  + [f"sd_attitude_{a}_deg" for a in ("north", "east", "down")]
                  + [f"sd_gyro_bias_{a}_deg_h" for a in "xyz"] + [f"sd_accel_bias_{a}_m_s2" for a in "xyz"])
        scale = [1.0] * 6 + [math.degrees(1.0)] * 3 + [math.degrees(1.0) * 3600] * 3 + [1.0] * 3
        cols.update({k: nav[:, 11 + j] * scale[j] for j, k in enumerate(states)})
        paths.append(write(out_dir, "nav", cols))
    if fixes:
        paths.append(write(out_dir, "fixes", {"t_s": [t for t, _ in fixes],
                                              "reason": [str(e.get("reason")) for _, e in fixes],
                                              "nis": nis["values"]}))
    if len(sent["t"]):
        sd = np.sqrt(np.diagonal(sent["P"], axis1=1, axis2=2))
        paths.append(write(out_dir, "sent", {"t_s": sent["t"], "usec": sent["usec"],
                                             "x_m": sent["r"][:, 0], "y_m": sent["r"][:, 1],
                                             "z_m": sent["r"][:, 2], "sd_x_m": sd[:, 0], "sd_y_m": sd[:, 1],
                                             "sd_z_m": sd[:, 2]}))
    if len(imu["dt"]):
        paths.append(write(out_dir, "imu_intervals", {"t_s": imu["t"][1:], "interval_s": imu["dt"]}))
    return paths + _vision(out_dir, vision)
