"""Seeded Monte Carlo of the closed-loop filter on the simulated approach: NEES and NIS."""

import math

import numpy as np
import pytest
from scipy import stats

from companion import eskf
from companion.estimator import FilterConfig
from sitl.imu_model import ImuErrorModel, SensorErrors
from sitl.montecarlo import Experiment, run_monte_carlo

N_RUNS = 30
# MEMS-class IMU: 1 deg/h gyro bias with 0.15 deg/sqrt(h) ARW, 0.01 m/s^2 accel bias with
# 0.03 m/s/sqrt(h) VRW; the filter is told exactly this (a consistency test, not a robustness one)
GYRO_BIAS_SD = math.radians(1.0) / 3600.0
GYRO_PSD = math.radians(0.15) / 60.0
ACCEL_BIAS_SD = 0.01
ACCEL_PSD = 0.03 / 60.0


@pytest.fixture(scope="module")
def runs():
    imu = ImuErrorModel(SensorErrors(GYRO_BIAS_SD, GYRO_PSD), SensorErrors(ACCEL_BIAS_SD, ACCEL_PSD))
    config = FilterConfig(eskf.ImuNoise(GYRO_PSD, ACCEL_PSD, GYRO_BIAS_SD, ACCEL_BIAS_SD),
                          pos_sd=5.0, vel_sd=0.5, level_sd=math.radians(0.5),
                          heading_sd=math.radians(2.0))
    # 100 s approach with flare at 200 Hz, 6-row fixes at 10 Hz
    return run_monte_carlo(Experiment(imu, config), N_RUNS, seed=1, workers=2)


@pytest.mark.parametrize("name, column", [("position", 0), ("velocity", 1), ("attitude", 2)])
def test_nees_is_in_its_chi_square_band(runs, name, column):
    anees = np.mean([r.nees[:, column] for r in runs], axis=0)  # over runs, at each fix time
    lo, hi = stats.chi2.ppf([0.025, 0.975], 3 * N_RUNS) / N_RUNS
    assert lo <= anees.mean() <= hi, (name, anees.mean(), lo, hi)
    inside = np.mean((anees >= lo) & (anees <= hi))
    assert inside >= 0.90, (name, inside)


def test_nis_of_accepted_updates_follows_the_truncated_chi_square(runs):
    dof = 6
    gate = eskf.chi2_gate(0.999, dof)
    nis = np.concatenate([r.nis[r.accepted] for r in runs])
    gated = sum(reason == "gated" for r in runs for reason in r.reasons)
    n = sum(r.accepted.size for r in runs)
    # chi2(6) truncated at the 0.999 gate: its mean and variance
    p = stats.chi2.cdf(gate, dof)
    mean = stats.chi2.expect(lambda x: x, args=(dof,), ub=gate, conditional=True)
    var = stats.chi2.expect(lambda x: (x - mean) ** 2, args=(dof,), ub=gate, conditional=True)
    # innovations of a consistent filter are white, so the sample mean has sd sqrt(var / n);
    # 3.3 sd is a 0.1 % two-sided test
    assert abs(nis.mean() - mean) < 3.3 * math.sqrt(var / nis.size), (nis.mean(), mean)
    assert stats.kstest(nis, lambda x: np.minimum(stats.chi2.cdf(x, dof) / p, 1.0)).pvalue > 0.001
    # about 0.2 % refused: the single gate's 0.1 % and as much again of the sequential test (five
    # fixes' NIS together within chi2 0.999 of their 30 rows: companion.consistency), a binomial
    # count of 1000 * 30 fixes, 4 sd above its mean at most (measured 57)
    rate = 2.0 * (1 - p)
    assert gated <= rate * n + 4.0 * math.sqrt(rate * n)


def test_filter_converges_to_the_paper_level(runs):
    # final horizontal position error is well inside the fixes' own 2 m sd at the threshold
    final = np.array([r.error[-1, 0:2] for r in runs])
    assert np.sqrt(np.mean(final**2)) < 2.0
