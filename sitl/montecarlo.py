"""Experiment harness: fly simulated approaches through companion's estimator, one or many.

Truth from :mod:`sitl.trajectory`, IMU errors from :mod:`sitl.imu_model`, PS fixes from
:mod:`sitl.ps_model` (Table 1 statistics, or rendered frames through the product's detector and
P3P); the estimator is companion's own. Each run draws everything random
from its own ``numpy.random.SeedSequence`` child, spawned from one seed in run-index order, and
results are reduced in that order: a seed gives the same Monte Carlo on one worker or two.
"""

import concurrent.futures
import dataclasses
import functools
import math

import numpy as np

from companion import earth, eskf, frames
from companion.estimator import Estimator
from companion.strapdown import NavState
from sitl import ps_model
from sitl.trajectory import PROFILES, landing_approach

NEES_BLOCKS = (eskf.POS, eskf.VEL, eskf.ATT)


@dataclasses.dataclass(frozen=True)
class Experiment:
    """What every run of a Monte Carlo shares.

    imu: ImuErrorModel; config: the filter's FilterConfig; profile: a key of PROFILES;
    touchdown_lla: (lat rad, lon rad, ellipsoidal h m), the landmark frame's origin;
    imu_rate_hz, ps_rate_hz; range_m: horizontal range at the start; heading_deg: runway;
    ps_mode: "table" (Table 1 statistics) or "image" (rendered frames, the shipped camera, mount
    and landmarks, 2 DN read noise, pixel covariance).
    """

    imu: object
    config: object
    profile: str = "paper"
    touchdown_lla: tuple = (0.9599310885968813, 0.6457718232379019, 150.0)  # 55 N, 37 E
    imu_rate_hz: float = 200.0
    ps_rate_hz: float = 10.0
    range_m: float = 1000.0
    heading_deg: float = 0.0
    ps_mode: str = "table"


@dataclasses.dataclass(frozen=True)
class RunRecord:
    """One approach, sampled after every fix.

    t (m,) s; range_m (m,) to the touchdown point; error (m, 15): the true error state in the
    filter's layout and convention (navigation: estimate minus truth; biases: residual biases of
    the compensated sensors, true minus estimated); sd (m, 15): the filter's sigmas;
    nees (m, 3): NEES of the position, velocity and attitude blocks; nis (m,), accepted (m,),
    reasons (m,): the fix outcomes.
    """

    t: np.ndarray
    range_m: np.ndarray
    error: np.ndarray
    sd: np.ndarray
    nees: np.ndarray
    nis: np.ndarray
    accepted: np.ndarray
    reasons: tuple


@functools.lru_cache(maxsize=4)
def _truth(profile, touchdown_lla, imu_rate_hz, range_m, heading_deg):
    """Truth and ideal IMU of an approach, shared by all runs (computed once per process)."""
    motion, t_td = landing_approach(np.array(touchdown_lla), PROFILES[profile], range_m=range_m,
                                    heading_deg=heading_deg)
    t = np.arange(int(round(t_td * imu_rate_hz)) + 1) / imu_rate_hz
    omega, f = motion.imu_rates(t)
    lla, v, _, C = motion.truth(t)
    ranges = np.linalg.norm(earth.ecef_from_lla(lla) - earth.ecef_from_lla(np.array(touchdown_lla)), axis=1)
    return t, omega, f, lla, v, C, ranges


def fly(experiment, seed):
    """Fly one approach with randomness from seed (a SeedSequence or an int): a RunRecord."""
    rng = np.random.default_rng(seed)
    e = experiment
    t, omega, f, lla, v, C, ranges = _truth(e.profile, tuple(e.touchdown_lla), e.imu_rate_hz,
                                            e.range_m, e.heading_deg)
    biases, omega_m, f_m, estimator, fix_every = start_run(e, t, omega, f, lla, v, C, rng)
    image_ps = ps_model.default_image_ps() if e.ps_mode == "image" else None
    true_bias = np.concatenate(biases)
    times, omega_m, f_m = t.tolist(), omega_m.tolist(), f_m.tolist()
    rows, outcomes = [], []
    for k in range(len(times)):
        estimator.on_imu(times[k], *omega_m[k], *f_m[k])
        if k == 0 or k % fix_every:
            continue
        if e.ps_mode == "image":
            fix, reason = ps_model.image_fix(image_ps, times[k], lla[k], C[k], e.touchdown_lla,
                                             estimator.nav(), estimator.P, rng)
            result = (estimator.on_pose_fix(fix) if fix is not None
                      else eskf.CorrectionResult(times[k], False, math.nan, 0, reason))
        else:
            result = estimator.on_pose_fix(ps_model.statistical_fix(times[k], lla[k], C[k], ranges[k], rng))
        rows.append(fix_row(estimator, times[k], lla[k], v[k], C[k], ranges[k], true_bias))
        outcomes.append(result)
    return run_record(rows, outcomes)


def start_run(e, t, omega, f, lla, v, C, rng):
    """A run's start on the truth (t, omega, f, lla, v, C as motion.imu_rates/truth give them):
    (the IMU's drawn biases, its measured rates and specific force, the estimator started from
    the truth off by a draw of P0, the IMU samples between fixes)."""
    biases = e.imu.draw_biases(rng)
    omega_m, f_m = e.imu.sample_rates(omega, f, 1.0 / e.imu_rate_hz, biases, rng)
    estimator = Estimator(NavState(t[0], *lla[0], v[0], frames.q_from_C(C[0])), e.config)
    dx0 = rng.normal(0.0, np.sqrt(np.diag(e.config.P0())[:9]))
    estimator.sins.correct_inplace(-dx0[0:3], -dx0[3:6], -dx0[6:9], np.zeros(3), np.zeros(3))
    return biases, omega_m, f_m, estimator, int(round(e.imu_rate_hz / e.ps_rate_hz))


def fix_row(estimator, t, lla, v_eb_n, C_nb, range_m, true_bias):
    """One fix instant of a run: (t, range m, error (15,) estimate minus truth with the biases'
    residuals, the filter's sigma (15,), NEES of NEES_BLOCKS) against the truth there."""
    s = estimator.sins
    truth = NavState(t, *lla, v_eb_n, frames.q_from_C(C_nb))
    err = np.concatenate([eskf.nav_error(estimator.nav(), truth),
                          true_bias - np.concatenate([s.gyro_bias_b, s.accel_bias_b])])
    P = estimator.P
    nees = [float(err[b] @ np.linalg.solve(P[b, b], err[b])) for b in NEES_BLOCKS]
    return t, range_m, err, np.sqrt(np.diag(P)), nees


def run_record(rows, outcomes):
    """The RunRecord of a run's fix_row rows and their CorrectionResults."""
    return RunRecord(np.array([r[0] for r in rows]), np.array([r[1] for r in rows]),
                     np.array([r[2] for r in rows]), np.array([r[3] for r in rows]),
                     np.array([r[4] for r in rows]), np.array([o.nis for o in outcomes]),
                     np.array([o.accepted for o in outcomes]),
                     tuple(o.reason.value for o in outcomes))


def run_monte_carlo(experiment, runs, seed, *, workers=2, progress=False):
    """``runs`` approaches from one seed: a list of RunRecord in run-index order.

    workers: processes (1 runs in this process); progress: a tqdm bar on stderr.
    """
    seeds = np.random.SeedSequence(seed).spawn(runs)
    bar = None
    if progress:
        import tqdm

        bar = tqdm.tqdm(total=runs, unit="run", desc="monte carlo", disable=None)  # off when not a tty
    records = []
    if workers <= 1:
        for s in seeds:
            records.append(fly(experiment, s))
            if bar is not None:
                bar.update()
    else:
        with concurrent.futures.ProcessPoolExecutor(max_workers=workers) as pool:
            for record in pool.map(fly, [experiment] * runs, seeds):
                records.append(record)
                if bar is not None:
                    bar.update()
    if bar is not None:
        bar.close()
    return records
