"""Experiment harness: fly a simulated approach through companion's estimator, once or many times.

Truth from :mod:`sitl.trajectory`, IMU errors from :mod:`sitl.imu_model`, statistical PS fixes
from :mod:`sitl.ps_model`; the estimator is companion's own. Everything random comes from the
numpy Generator passed in, so a run is reproducible from its seed.
"""

import dataclasses

import numpy as np

from companion import earth, eskf, frames
from companion.estimator import Estimator
from companion.strapdown import NavState
from sitl import ps_model


@dataclasses.dataclass(frozen=True)
class RunRecord:
    """One approach, sampled after every fix.

    t (m,) s; range_m (m,); error (m, 15): the true error state in the filter's layout and
    convention (navigation: estimate minus truth; biases: the residual biases of the
    compensated sensors, true minus estimated);
    P (m, 15, 15); results: the fixes' CorrectionResults (all, in order).
    """

    t: np.ndarray
    range_m: np.ndarray
    error: np.ndarray
    P: np.ndarray
    results: tuple


def fly(motion, t, imu_model, config, rng, *, touchdown_lla, fix_every=20, init_errors=True):
    """Fly one approach: returns a :class:`RunRecord`.

    motion: sitl.trajectory.Motion; t (n,) IMU sample times, s; imu_model: ImuErrorModel;
    config: companion FilterConfig; touchdown_lla (3,): the landmarks' point (range is measured
    to it); fix_every: IMU samples between fixes; init_errors: start the estimator with errors
    drawn from the filter's own P0 (so that NEES is meaningful from the first fix).
    """
    omega, f = motion.imu_rates(t)
    lla, v, _, C = motion.truth(t)
    biases = imu_model.draw_biases(rng)
    omega_m, f_m = imu_model.sample_rates(omega, f, float(t[1] - t[0]), biases, rng)
    truth0 = NavState(t[0], *lla[0], v[0], frames.q_from_C(C[0]))
    estimator = Estimator(truth0, config)
    if init_errors:
        dx0 = rng.multivariate_normal(np.zeros(9), config.P0()[:9, :9])
        estimator.sins.correct_inplace(-dx0[0:3], -dx0[3:6], -dx0[6:9], np.zeros(3), np.zeros(3))
    r_td_e = earth.ecef_from_lla(touchdown_lla)
    r_e = earth.ecef_from_lla(lla)
    ranges = np.linalg.norm(r_e - r_td_e, axis=1)
    times, omega_m, f_m = t.tolist(), omega_m.tolist(), f_m.tolist()
    out_t, out_range, out_err, out_P, results = [], [], [], [], []
    true_bias = np.concatenate(biases)
    for k in range(len(times)):
        estimator.on_imu(times[k], *omega_m[k], *f_m[k])
        if k > 0 and k % fix_every == 0:
            fix = ps_model.statistical_fix(times[k], lla[k], C[k], ranges[k], rng)
            results.append(estimator.on_pose_fix(fix))
            truth = NavState(times[k], *lla[k], v[k], frames.q_from_C(C[k]))
            s = estimator.sins
            bias_err = true_bias - np.concatenate([s.gyro_bias_b, s.accel_bias_b])
            out_t.append(times[k])
            out_range.append(ranges[k])
            out_err.append(np.concatenate([eskf.nav_error(estimator.nav(), truth), bias_err]))
            out_P.append(estimator.P.copy())
    return RunRecord(np.array(out_t), np.array(out_range), np.array(out_err), np.array(out_P),
                     tuple(results))
