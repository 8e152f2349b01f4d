"""``companion-sitl reproduce``: the paper's simulation (its Fig. 4) made real, with a report.

Runs a seeded Monte Carlo of one scenario on one approach profile and writes into the output
folder: ``report.json`` (schema 1, below), one PNG per state group (the paper's Fig. 5-14 again:
the error of one run and the RMS over runs, with the filter's +-sigma, versus time) and
``compare.md`` (our figures beside the paper's, row by row, with the observability of each
bias on this approach).

report.json, schema 1::

    {"schema": 1, "scenario", "profile", "runs", "seed", "imu_rate_hz", "ps_rate_hz",
     "ps_mode": "table"|"image", "measurements": 5|6,
     "t_s": [...],                        # 2 Hz grid from the start of the approach
     "series": {KEY: {"rms": [...], "sigma": [...], "mean": [...]}},
     "final": {KEY: {"rms", "sigma"}},    # at the last grid time before touchdown
     "nees": {"pos"|"vel"|"att": {"mean": [...], "band95": [lo, hi]}},
     "nis": {"mean", "band95": [lo, hi], "accepted", "rejected"},
     "fix_outcomes": {REASON: count},     # every frame's outcome: accepted, the filter's gate,
                                          # or (--ps image) the photogrammetry's rejection
     "wall_s"}

"rms" is the RMS over runs of (estimate - truth), "sigma" the square root of the mean over runs
of the filter's variance, "mean" the mean error. Attitude errors are the small rotation between
estimated and true attitude resolved in NED, in degrees (att_n, att_e: the two horizontal tilts,
the paper's alpha and gamma; att_d: heading). Biases are in body axes. The same seed gives the
same report, wall_s aside.
"""

import collections
import json
import math
import pathlib
import time

import numpy as np
from scipy import stats

from companion import eskf
from companion.vision import FixForm
from sitl import scenario as scenarios
from sitl.montecarlo import Experiment, run_monte_carlo

DEG_PER_H = math.radians(1.0) / 3600.0
# (key, error-state column, scale from SI to the key's unit)
KEYS = (("pos_n_m", 0, 1.0), ("pos_e_m", 1, 1.0), ("pos_d_m", 2, 1.0),
        ("vel_n_mps", 3, 1.0), ("vel_e_mps", 4, 1.0), ("vel_d_mps", 5, 1.0),
        ("att_n_deg", 6, math.degrees(1.0)), ("att_e_deg", 7, math.degrees(1.0)),
        ("att_d_deg", 8, math.degrees(1.0)),
        ("gyro_bias_x_degph", 9, 1.0 / DEG_PER_H), ("gyro_bias_y_degph", 10, 1.0 / DEG_PER_H),
        ("gyro_bias_z_degph", 11, 1.0 / DEG_PER_H),
        ("accel_bias_x_mps2", 12, 1.0), ("accel_bias_y_mps2", 13, 1.0), ("accel_bias_z_mps2", 14, 1.0))
GRID_EVERY = 5  # fixes at 10 Hz -> a 2 Hz report grid
PS_MODES = ("table", "image")

FIGURES = (("position", "Position error, m", ("pos_n_m", "pos_e_m")),
           ("velocity", "Velocity error, m/s", ("vel_n_mps", "vel_e_mps")),
           ("attitude", "Attitude error, deg", ("att_n_deg", "att_e_deg", "att_d_deg")),
           ("gyro_bias", "Gyro bias estimation error, deg/h",
            ("gyro_bias_x_degph", "gyro_bias_y_degph", "gyro_bias_z_degph")),
           ("accel_bias", "Accelerometer bias estimation error, m/s^2",
            ("accel_bias_x_mps2", "accel_bias_y_mps2", "accel_bias_z_mps2")))

# The paper's results (steady state near 100 s): (row, our key, {scenario: (error, sigma, note)}).
# Its sensor axes are the base axes 1 = north, 2 = vertical (azimuth), 3 = east; with the runway
# heading north, body x ~ 1, z ~ 2, y ~ 3.
PAPER = (
    ("position, latitude channel (north), m", "pos_n_m",
     {"mems": (3.0, 7.0, "main convergence by 10 s"), "fog": (5.0, 7.0, "sigma settles after 25 s")}),
    ("position, longitude channel (east), m", "pos_e_m",
     {"mems": (10.0, 8.0, ""), "fog": (15.0, 8.0, "")}),
    ("velocity north, m/s", "vel_n_mps",
     {"mems": (0.05, 0.1, "sigma settles after 10 s"), "fog": (0.1, 0.1, "sigma settles after 3 s")}),
    ("velocity east, m/s", "vel_e_mps",
     {"mems": (0.2, 0.2, "sigma settles after 40 s"), "fog": (0.1, 0.1, "")}),
    ("attitude alpha (tilt about north), deg", "att_n_deg",
     {"mems": (0.1, 0.1, "sigma settles after 5 s"), "fog": (0.1, 0.1, "after 5 s")}),
    ("attitude gamma (tilt about east), deg", "att_e_deg",
     {"mems": (0.1, 0.1, "sigma settles after 5 s"), "fog": (0.1, 0.1, "after 5 s")}),
    ("gyro 1 (north) drift, deg/h", "gyro_bias_x_degph",
     {"mems": (0.2, 0.9, "error 1 -> 0.2, sigma 1 -> 0.9 (slow)"), "fog": (None, None, "not estimated")}),
    ("gyro 2 (azimuth) drift, deg/h", "gyro_bias_z_degph",
     {"mems": (None, None, "not estimated"), "fog": (None, None, "not estimated")}),
    ("accelerometer 1 (north) bias, m/s^2", "accel_bias_x_mps2",
     {"mems": (0.004, 0.007, "error 0.01 -> 0.004, sigma 0.01 -> 0.007"),
      "fog": (0.004, 0.007, "same as scenario 1")}),
    ("accelerometer 2 (vertical) bias, m/s^2", "accel_bias_z_mps2",
     {"mems": (None, None, "not estimated"), "fog": (None, None, "not estimated")}),
)


def run(scenario, runs, seed, out_dir, *, profile="paper", ps_mode="table", measurements=5,
        workers=2, progress=True, world="nominal"):
    """Run the reproduction and write report.json, the figures and compare.md into out_dir.

    ps_mode: "table" (the paper's Table 1 statistics) or "image" (frames rendered at the true
    pose through the product's detector and P3P, :func:`sitl.ps_model.image_fix`; ~10 ms a
    frame: 1000 frames a run on the paper's profile). world: "nominal", or "random" (with
    ps_mode "image" only): each run flies the approach of its own :mod:`sitl.world` (heading,
    wind, attitude oscillation) and its frames are that world's (:func:`fly_world`), the IMU
    staying the scenario's. Returns the report (a dict); an unknown ps_mode or world is
    ValueError.
    """
    if ps_mode not in PS_MODES:
        raise ValueError(f"--ps {ps_mode}: expected one of {', '.join(PS_MODES)}")
    if world not in ("nominal", "random"):
        raise ValueError(f"--world {world}: expected nominal or random")
    if world == "random" and ps_mode != "image":
        raise ValueError("--world random renders frames: it needs --ps image")
    sc = scenarios.load_scenario(scenario)
    form = FixForm.XY_ATT if measurements == 5 else FixForm.XYZ_ATT
    experiment = Experiment(sc.imu, scenarios.filter_config(sc, form), profile=profile,
                            imu_rate_hz=sc.imu_rate_hz, ps_mode=ps_mode)
    start = time.perf_counter()
    if world == "nominal":
        records = run_monte_carlo(experiment, runs, seed, workers=workers, progress=progress)
    else:
        records = run_world_monte_carlo(experiment, runs, seed, workers=workers)
    report = build_report(records, sc.name, profile, runs, seed, sc.imu_rate_hz,
                          experiment.ps_rate_hz, ps_mode, measurements)
    report["world"] = world
    report["wall_s"] = time.perf_counter() - start
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.json").write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
    write_figures(records, report, out)
    (out / "compare.md").write_text(compare_markdown(report, records), encoding="utf-8")
    return report


# -- --world random: each run in its own world ----------------------------------------------------

WORLD_LATENCY_S = 0.05  # a frame is fused this long after its capture (the delayed-fusion horizon)


def world_seed(seed_sequence):
    """The sitl.world seed (an int) of one run's SeedSequence."""
    return int(seed_sequence.generate_state(1)[0])


def fly_world(experiment, seed_sequence):
    """One approach in the world of this run (:func:`sitl.world.draw_world` of
    :func:`world_seed`, on the experiment's profile): its trajectory, its frames (true camera
    and mount, textured ground, distractors, rolling shutter, effects) captured WORLD_LATENCY_S
    before the IMU sample that fuses them and stamped with the world's offset and jitter, the
    product's detector and P3P with the nominal calibration and mount and the surveyed layout;
    the IMU errors are the experiment's scenario's. A RunRecord like
    :func:`sitl.montecarlo.fly`'s (the same error, sigma and NEES conventions)."""
    from companion import earth
    from companion.photogrammetry.landmarks import detect
    from companion.photogrammetry.pose import Prior, predict, solve
    from companion.reasons import Reason
    from sitl.montecarlo import fix_row, run_record, start_run
    from sitl.world import draw_world

    e = experiment
    world = draw_world(world_seed(seed_sequence), e.profile)
    rng = np.random.default_rng(seed_sequence)
    motion, t_td = world.approach()
    t = np.arange(int(round(t_td * e.imu_rate_hz)) + 1) / e.imu_rate_hz
    omega, f = motion.imu_rates(t)
    lla, v, _, C = motion.truth(t)
    td = np.array(e.touchdown_lla)
    ranges = np.linalg.norm(earth.ecef_from_lla(lla) - earth.ecef_from_lla(td), axis=1)
    biases, omega_m, f_m, estimator, fix_every = start_run(e, t, omega, f, lla, v, C, rng)
    camera, mount, lmap = world.camera_nominal(), world.mount_nominal(), world.landmark_map()
    renderer, patches, noise = world.renderer(), world.patches(), world.rng("noise")
    jitter = world.rng("jitter")
    C_wn0 = earth.C_en(td[0], td[1]).T
    true_bias = np.concatenate(biases)
    times, omega_l, f_l = t.tolist(), omega_m.tolist(), f_m.tolist()
    rows, outcomes = [], []
    for k in range(len(times)):
        estimator.on_imu(times[k], *omega_l[k], *f_l[k])
        if k == 0 or k % fix_every or times[k] < WORLD_LATENCY_S:
            continue
        t_cap = times[k] - WORLD_LATENCY_S
        t_stamp = t_cap + world.time_offset_s + float(np.clip(jitter.normal(), -3.0, 3.0)) * world.jitter_sd_s
        image = world.render(renderer, motion, t_cap, noise, patches)
        nav, P = estimator.nav(), estimator.P
        sd = np.sqrt(np.diag(P))
        prior = Prior(earth.ned_from_lla(np.array([nav.lat, nav.lon, nav.h]), td),
                      C_wn0 @ earth.C_en(nav.lat, nav.lon) @ nav.C_nb, sigma_pos=float(max(sd[0:3].max(), 1.0)),
                      sigma_att=float(max(sd[6:9].max(), math.radians(0.5))))
        det = detect(image, camera, lmap, predict(prior, camera, mount, lmap))
        reason = det.reason
        if reason is Reason.ACCEPTED:
            uv = np.array([det.detections[n].uv_px for n in lmap.names])
            sigma = np.maximum(np.array([det.detections[n].sigma_px for n in lmap.names]), 0.5)
            ps = solve(t_stamp, uv, sigma, camera, mount, lmap, prior)
            reason = ps.reason
        if reason is Reason.ACCEPTED:
            result = estimator.on_pose_fix(ps.to_pose_fix(td))
        else:
            result = eskf.CorrectionResult(t_stamp, False, math.nan, 0, reason)
        rows.append(fix_row(estimator, times[k], lla[k], v[k], C[k], ranges[k], true_bias))
        outcomes.append(result)
    return run_record(rows, outcomes)


def run_world_monte_carlo(experiment, runs, seed, *, workers=2):
    """``runs`` approaches, each in its own world (:func:`fly_world`), from one seed: RunRecords
    in run-index order (the same on one worker or two). The runs' approaches differ in length
    only with the profile, which they share, so their records align."""
    import concurrent.futures

    seeds = np.random.SeedSequence(seed).spawn(runs)
    if workers <= 1:
        return [fly_world(experiment, s) for s in seeds]
    with concurrent.futures.ProcessPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(fly_world, [experiment] * runs, seeds))


def _report_errors(records):
    """(runs, m, 15) errors as estimate - truth in report units, and (runs, m, 15) sigmas."""
    err = np.array([r.error for r in records])
    err[..., 9:] *= -1.0  # the filter's bias states are true - estimated
    sd = np.array([r.sd for r in records])
    scale = np.array([s for _, _, s in KEYS])
    return err * scale, sd * scale


def build_report(records, scenario, profile, runs, seed, imu_rate_hz, ps_rate_hz, ps_mode, measurements):
    err, sd = _report_errors(records)
    grid = slice(GRID_EVERY - 1, None, GRID_EVERY)
    t = records[0].t
    rms = np.sqrt(np.mean(err**2, axis=0))
    sigma = np.sqrt(np.mean(sd**2, axis=0))
    mean = np.mean(err, axis=0)
    last = t[grid].size - 1
    series = {key: {"rms": rms[grid, c].tolist(), "sigma": sigma[grid, c].tolist(),
                    "mean": mean[grid, c].tolist()} for key, c, _ in KEYS}
    final = {key: {"rms": series[key]["rms"][last], "sigma": series[key]["sigma"][last]}
             for key, _, _ in KEYS}
    band = (stats.chi2.ppf([0.025, 0.975], 3 * runs) / runs).tolist()
    nees = {name: {"mean": np.mean([r.nees[grid, i] for r in records], axis=0).tolist(), "band95": band}
            for i, name in enumerate(("pos", "vel", "att"))}
    nis = np.concatenate([r.nis[r.accepted] for r in records])
    rejected = int(sum((~r.accepted).sum() for r in records))
    outcomes = collections.Counter(reason for r in records for reason in r.reasons)
    return {"schema": 1, "scenario": scenario, "profile": profile, "runs": runs, "seed": seed,
            "imu_rate_hz": imu_rate_hz, "ps_rate_hz": ps_rate_hz, "ps_mode": ps_mode,
            "measurements": measurements, "t_s": t[grid].tolist(), "series": series, "final": final,
            "nees": nees, "nis": {"mean": float(nis.mean()) if nis.size else math.nan,
                                  "band95": nis_band(nis.size, measurements) if nis.size else [math.nan] * 2,
                                  "accepted": int(nis.size), "rejected": rejected},
            "fix_outcomes": dict(sorted(outcomes.items()))}


def nis_band(n, dof, probability=0.999):
    """95 % band of the mean of n NIS values of a chi2(dof) truncated at the filter's gate."""
    gate = eskf.chi2_gate(probability, dof)
    mean = stats.chi2.expect(lambda x: x, args=(dof,), ub=gate, conditional=True)
    var = stats.chi2.expect(lambda x: (x - mean) ** 2, args=(dof,), ub=gate, conditional=True)
    half = 1.96 * math.sqrt(var / n)
    return [mean - half, mean + half]


def write_figures(records, report, out):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    err, sd = _report_errors(records)
    t = records[0].t
    rms = np.sqrt(np.mean(err**2, axis=0))
    sigma = np.sqrt(np.mean(sd**2, axis=0))
    column = {key: c for key, c, _ in KEYS}
    for name, title, keys in FIGURES:
        fig, axes = plt.subplots(len(keys), 1, figsize=(8, 2.4 * len(keys)), sharex=True, squeeze=False)
        for ax, key in zip(axes[:, 0], keys, strict=True):
            c = column[key]
            ax.plot(t, err[0, :, c], lw=0.7, color="0.5", label="one run")
            ax.plot(t, rms[:, c], lw=1.6, color="C0", label=f"RMS over {len(records)} runs")
            ax.plot(t, sigma[:, c], "--", color="C3", lw=1.2, label="filter sigma")
            ax.plot(t, -sigma[:, c], "--", color="C3", lw=1.2)
            ax.set_ylabel(key)
            ax.grid(alpha=0.3)
        axes[0, 0].set_title(f"{title}: {report['scenario']}, {report['profile']} profile, "
                             f"{report['measurements']} measurements")
        axes[0, 0].legend(loc="upper right", fontsize=8)
        axes[-1, 0].set_xlabel("time from the start of the approach, s")
        fig.tight_layout()
        fig.savefig(out / f"{name}.png", dpi=90)
        plt.close(fig)


def settling_time(t, sigma, sigma0):
    """90 % settling: the first time sigma has made 90 % of its fall from sigma0 (its prior) to
    its final value. (Sigma keeps falling along the approach as the fixes sharpen with range,
    so "within 10 % of the final value" would only say when the approach ends.)"""
    level = sigma[-1] + 0.1 * (sigma0 - sigma[-1])
    below = np.nonzero(sigma <= level)[0]
    return float(t[below[0]]) if below.size else float(t[-1])


def compare_markdown(report, records):
    """compare.md: ours beside the paper's, then the observability of the bias states."""
    scenario = report["scenario"]
    t = np.array(report["t_s"])
    lines = [f"# {scenario}, {report['profile']} profile: ours against the paper",
             "",
             f"{report['runs']} runs, seed {report['seed']}, {report['measurements']} measurements, "
             f"PS mode {report['ps_mode']}, fixes at {report['ps_rate_hz']:g} Hz, IMU at "
             f"{report['imu_rate_hz']:g} Hz. Steady state: the last report time before touchdown, "
             f"t = {t[-1]:.1f} s. Settling: when sigma has made 90 % of its fall from its prior "
             "to its final value. Our prior is the autopilot's GNSS-aided hand-over (5 m, 0.2 m/s), "
             "better than one fix at long range (60 m at 1 km), so our sigma falls with the range "
             "along the whole approach: the settling time says when the fixes overtake the prior, "
             "not an initial transient as in the paper.",
             "",
             "| quantity | paper error / sigma | ours RMS / sigma | our sigma settles | reading |",
             "|---|---|---|---|---|"]
    paper_key = scenario if scenario in ("mems", "fog") else "mems"
    if paper_key != scenario:
        lines[2] += " The paper has no such scenario: its scenario 1 (mems) is the reference."
    _, sd = _report_errors(records)
    column = {key: c for key, c, _ in KEYS}
    for label, key, paper in PAPER:
        p_err, p_sd, note = paper[paper_key]
        ours = report["final"][key]
        sigma0 = float(np.sqrt(np.mean(sd[:, 0, column[key]] ** 2)))
        settle = settling_time(t, np.array(report["series"][key]["sigma"]), sigma0)
        paper_text = "not estimated" if p_err is None else f"{p_err:g} / {p_sd:g}"
        if note and p_err is not None:
            paper_text += f" ({note})"
        lines.append(f"| {label} | {paper_text} | {ours['rms']:.3g} / {ours['sigma']:.3g} | "
                     f"{settle:.1f} s | {_reading(p_err, p_sd, ours, key)} |")
    lines += ["", "## Observability on this approach", "",
              "A bias is estimated here when the filter's sigma falls clearly below its initial "
              "value (the prior is the scenario's 1-sigma); the ratio is final sigma / initial "
              "sigma, averaged over the runs.", "",
              "| bias (body axis ~ paper axis) | initial sigma | final sigma | ratio | estimated? |",
              "|---|---|---|---|---|"]
    axis_names = {"x": "x ~ 1 (north)", "y": "y ~ 3 (east)", "z": "z ~ 2 (vertical)"}
    for key, c, _ in KEYS[9:]:
        sig = report["series"][key]["sigma"]
        initial = float(np.sqrt(np.mean(sd[:, 0, c] ** 2)))
        ratio = sig[-1] / initial
        verdict = "yes" if ratio < 0.7 else ("partly" if ratio < 0.95 else "no")
        lines.append(f"| {key.split('_bias_')[0]} {axis_names[key.split('_')[2]]} | {initial:.3g} | "
                     f"{sig[-1]:.3g} | {ratio:.2f} | {verdict} |")
    nees = {k: np.mean(v["mean"]) for k, v in report["nees"].items()}
    lo, hi = report["nees"]["pos"]["band95"]
    lines += ["", _observability_text(report), "",
              f"NEES (time average; 95 % band of the mean over runs {lo:.2f}-{hi:.2f}): position "
              f"{nees['pos']:.2f}, velocity {nees['vel']:.2f}, attitude {nees['att']:.2f}. "
              "NIS of accepted fixes "
              f"{report['nis']['mean']:.2f} (band {report['nis']['band95'][0]:.2f}-"
              f"{report['nis']['band95'][1]:.2f}); {report['nis']['accepted']} accepted, "
              f"{report['nis']['rejected']} rejected ("
              + ", ".join(f"{k} {v}" for k, v in report["fix_outcomes"].items() if k != "accepted")
              + ").", ""]
    return "\n".join(lines)


def _reading(p_err, p_sd, ours, key):
    if p_err is None:
        return "the paper does not estimate it; see observability below"
    if ours["sigma"] <= p_sd and ours["rms"] <= max(p_err, p_sd):
        return "at or below the paper"
    if "bias" in key:
        return "above the paper: see observability below"
    return "above the paper's sigma"


def _observability_text(report):
    z_observed = report["measurements"] == 6
    return ("Why: the fixes measure position and attitude directly. A horizontal accelerometer "
            "bias shows as a velocity error growing against a measured tilt, so it separates "
            "from the tilt within seconds; the vertical one (z) needs the height row"
            + (" (present here, so it is estimated)" if z_observed else
               " (absent in the paper's 5-measurement form, so it stays at its prior, as the "
               "paper's accelerometer 2)")
            + ". A gyro bias shows only as an attitude drift of bias x time: 1 deg/h over 100 s "
            "is 0.03 deg, far below the fixes' attitude sigma (0.1-3 deg), so the gyro biases, "
            "and the azimuth one above all (heading sigma 0.25-2 deg), are barely observable on "
            "one approach, as the paper found for gyro 2.")
