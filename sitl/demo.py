"""``companion-sitl demo``: the paper's landing approach flown through companion's estimator.

A 5 deg glide from 1000 m at 10 m/s (the paper's ~100 s plots), 200 Hz IMU with the paper's
scenario errors, statistical PS fixes from Table 1 at 10 Hz, the closed-loop 15-state filter
with the 6-row fix. Prints, at ranges along the approach, the RMS over the runs of the true
error next to the filter's own sigma and the fix's Table 1 sigma. (The daemon-in-the-loop
landing replaces this as the main job when the SITL loopback exists.)

Scenario IMUs. The paper gives "constant and random" errors of the same size; we read the
random part as white noise whose one-sigma over a 1 s average equals the figure, i.e. a root
PSD of the figure per sqrt(Hz) (1 deg/h -> 1 deg/h/sqrt(Hz) = 0.0167 deg/sqrt(h) ARW;
0.01 m/s^2 -> 0.01 m/s^2/sqrt(Hz) = 0.6 m/s/sqrt(h) VRW). The filter's Q uses the same reading.
"""

import math

import numpy as np

from companion import eskf
from companion.estimator import FilterConfig
from companion.vision import FixForm
from sitl.imu_model import ImuErrorModel
from sitl.montecarlo import fly
from sitl.ps_model import table1_sd
from sitl.trajectory import glide_approach

DEG_PER_H = math.radians(1.0) / 3600.0
SCENARIOS = {  # gyro bias, gyro psd (rad/s, rad/s/sqrt(Hz)), accel bias, accel psd
    "mems": (1.0 * DEG_PER_H, 1.0 * DEG_PER_H, 0.01, 0.01),
    "fog": (0.1 * DEG_PER_H, 0.1 * DEG_PER_H, 0.01, 0.01),
}
TOUCHDOWN = (math.radians(55.0), math.radians(37.0), 150.0)
REPORT_RANGES_M = (1000.0, 800.0, 600.0, 400.0, 200.0, 100.0, 50.0, 10.0)


def run_demo(scenario="mems", runs=10, seed=1, fix_form=FixForm.XYZ_ATT):
    """Fly ``runs`` approaches; returns the report as a list of lines."""
    gyro_bias, gyro_psd, accel_bias, accel_psd = SCENARIOS[scenario]
    imu = ImuErrorModel(gyro_bias, gyro_psd, accel_bias, accel_psd)
    config = FilterConfig(eskf.ImuNoise(gyro_psd, accel_psd, gyro_bias, accel_bias),
                          pos_sd=20.0, vel_sd=1.0, level_sd=math.radians(1.0),
                          heading_sd=math.radians(3.0), fix_form=fix_form)
    motion = glide_approach(np.array(TOUCHDOWN), range_m=1000.0, speed=10.0)
    t = np.arange(20001) / 200.0
    rng = np.random.default_rng(seed)
    records = [fly(motion, t, imu, config, rng, touchdown_lla=np.array(TOUCHDOWN))
               for _ in range(runs)]
    lines = [f"companion-sitl demo: scenario {scenario}, {runs} runs (seed {seed}), "
             f"{fix_form.value} fixes at 10 Hz, 200 Hz IMU, 5 deg glide from 1000 m at 10 m/s",
             "",
             f"{'range':>7} | {'horizontal m':>21} | {'height m':>15} | {'v_h m/s':>13} | "
             f"{'level deg':>13} | {'heading deg':>13}",
             f"{'m':>7} | {'err':>6} {'sd':>6} {'fix sd':>7} | {'err':>7} {'sd':>7} | "
             f"{'err':>6} {'sd':>6} | {'err':>6} {'sd':>6} | {'err':>6} {'sd':>6}"]
    for range_m in REPORT_RANGES_M:
        k = int(np.argmin(np.abs(records[0].range_m - range_m)))
        err = np.array([r.error[k] for r in records])
        sd = np.sqrt(np.mean([np.diag(r.P[k]) for r in records], axis=0))
        rms = np.sqrt(np.mean(err**2, axis=0))
        h_err, h_sd = math.hypot(rms[0], rms[1]), math.hypot(sd[0], sd[1])
        v_err, v_sd = math.hypot(rms[3], rms[4]), math.hypot(sd[3], sd[4])
        l_err, l_sd = math.hypot(rms[6], rms[7]), math.hypot(sd[6], sd[7])
        fix_sd = math.sqrt(2.0) * table1_sd(records[0].range_m[k])[0]
        lines.append(f"{records[0].range_m[k]:7.0f} | {h_err:6.2f} {h_sd:6.2f} {fix_sd:7.2f} | "
                     f"{rms[2]:7.2f} {sd[2]:7.2f} | {v_err:6.3f} {v_sd:6.3f} | "
                     f"{math.degrees(l_err):6.3f} {math.degrees(l_sd):6.3f} | "
                     f"{math.degrees(rms[8]):6.3f} {math.degrees(sd[8]):6.3f}")
    results = [res for r in records for res in r.results]
    nis = np.array([res.nis for res in results if res.accepted])
    gated = sum(not res.accepted for res in results)
    lines += ["",
              "err: RMS over the runs of the true error; sd: the filter's own sigma; fix sd: the "
              "Table 1 horizontal sigma of one fix",
              f"fixes: {len(results)} offered, {len(results) - gated} accepted, {gated} refused; "
              f"mean NIS of accepted {nis.mean():.2f} (expected ~{results[0].dof})"]
    return lines
