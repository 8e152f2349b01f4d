"""``companion-sitl demo``: the paper's landing approach flown through companion's estimator.

A 5 deg glide from 1000 m at 10 m/s with a flare (the paper's ~100 s plots), 200 Hz IMU with a
scenario's errors (:mod:`sitl.scenario`), statistical PS fixes from Table 1 at 10 Hz, the
closed-loop 15-state filter. Prints, at ranges along the approach, the RMS over the runs of the
true error next to the filter's own sigma and one fix's Table 1 sigma. (The daemon-in-the-loop
landing replaces this as the main job when the SITL loopback exists.)
"""

import math

import numpy as np

from companion.vision import FixForm
from sitl import scenario as scenarios
from sitl.montecarlo import Experiment, run_monte_carlo
from companion.photogrammetry.pose import table1_sd

REPORT_RANGES_M = (1000.0, 800.0, 600.0, 400.0, 200.0, 100.0, 50.0, 10.0)


def run_demo(scenario="mems", runs=10, seed=1, fix_form=FixForm.XYZ_ATT, workers=2):
    """Fly ``runs`` approaches; returns the report as a list of lines."""
    sc = scenarios.load_scenario(scenario)
    experiment = Experiment(sc.imu, scenarios.filter_config(sc, fix_form), imu_rate_hz=sc.imu_rate_hz)
    records = run_monte_carlo(experiment, runs, seed, workers=workers)
    lines = [f"companion-sitl demo: scenario {sc.name} ({sc.description}), {runs} runs (seed {seed}),",
             f"  {fix_form.value} fixes at 10 Hz, {sc.imu_rate_hz:g} Hz IMU, 5 deg glide from 1000 m "
             "at 10 m/s with flare",
             "",
             f"{'range':>7} | {'horizontal m':>21} | {'height m':>15} | {'v_h m/s':>13} | "
             f"{'level deg':>13} | {'heading deg':>13}",
             f"{'m':>7} | {'err':>6} {'sd':>6} {'fix sd':>7} | {'err':>7} {'sd':>7} | "
             f"{'err':>6} {'sd':>6} | {'err':>6} {'sd':>6} | {'err':>6} {'sd':>6}"]
    for range_m in REPORT_RANGES_M:
        k = int(np.argmin(np.abs(records[0].range_m - range_m)))
        rms = np.sqrt(np.mean([r.error[k] ** 2 for r in records], axis=0))
        sd = np.sqrt(np.mean([r.sd[k] ** 2 for r in records], axis=0))
        h_err, h_sd = math.hypot(rms[0], rms[1]), math.hypot(sd[0], sd[1])
        v_err, v_sd = math.hypot(rms[3], rms[4]), math.hypot(sd[3], sd[4])
        l_err, l_sd = math.hypot(rms[6], rms[7]), math.hypot(sd[6], sd[7])
        fix_sd = math.sqrt(2.0) * table1_sd(records[0].range_m[k])[0]
        lines.append(f"{records[0].range_m[k]:7.0f} | {h_err:6.2f} {h_sd:6.2f} {fix_sd:7.2f} | "
                     f"{rms[2]:7.2f} {sd[2]:7.2f} | {v_err:6.3f} {v_sd:6.3f} | "
                     f"{math.degrees(l_err):6.3f} {math.degrees(l_sd):6.3f} | "
                     f"{math.degrees(rms[8]):6.3f} {math.degrees(sd[8]):6.3f}")
    accepted = np.concatenate([r.accepted for r in records])
    nis = np.concatenate([r.nis[r.accepted] for r in records])
    lines += ["",
              "err: RMS over the runs of the true error; sd: the filter's own sigma; fix sd: the "
              "Table 1 horizontal sigma of one fix",
              f"fixes: {accepted.size} offered, {accepted.sum()} accepted, "
              f"{accepted.size - accepted.sum()} refused; mean NIS of accepted {nis.mean():.2f} "
              f"(expected ~{6 if fix_form is FixForm.XYZ_ATT else 5})"]
    return lines
