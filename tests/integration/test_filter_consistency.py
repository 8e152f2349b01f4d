"""Seeded Monte Carlo of the closed-loop filter on a simulated glide approach: NEES and NIS."""

import math

import numpy as np
import pytest
from scipy import stats

from companion import eskf
from companion.estimator import FilterConfig
from sitl.imu_model import ImuErrorModel
from sitl.montecarlo import fly
from sitl.trajectory import glide_approach

N_RUNS = 30
TOUCHDOWN = np.array([math.radians(55.0), math.radians(37.0), 150.0])
# MEMS-class IMU: 1 deg/h gyro bias with 0.15 deg/sqrt(h) ARW, 0.01 m/s^2 accel bias with
# 0.03 m/s/sqrt(h) VRW; the filter is told exactly this (a consistency test, not a robustness one)
GYRO_BIAS_SD = math.radians(1.0) / 3600.0
GYRO_PSD = math.radians(0.15) / 60.0
ACCEL_BIAS_SD = 0.01
ACCEL_PSD = 0.03 / 60.0


@pytest.fixture(scope="module")
def runs():
    rng = np.random.default_rng(1)
    imu = ImuErrorModel(GYRO_BIAS_SD, GYRO_PSD, ACCEL_BIAS_SD, ACCEL_PSD)
    config = FilterConfig(eskf.ImuNoise(GYRO_PSD, ACCEL_PSD, GYRO_BIAS_SD, ACCEL_BIAS_SD),
                          pos_sd=5.0, vel_sd=0.5, level_sd=math.radians(0.5),
                          heading_sd=math.radians(2.0))
    motion = glide_approach(TOUCHDOWN, range_m=1000.0, speed=10.0)
    t = np.arange(0, 20001) / 200.0  # 100 s at 200 Hz, fixes at 10 Hz
    return [fly(motion, t, imu, config, rng, touchdown_lla=TOUCHDOWN) for _ in range(N_RUNS)]


def nees(runs, block):
    """(runs, time) NEES of one 3-state block."""
    out = []
    for r in runs:
        e = r.error[:, block]
        P = r.P[:, block, block]
        out.append(np.einsum("ki,kij,kj->k", e, np.linalg.inv(P), e))
    return np.array(out)


@pytest.mark.parametrize("name, block", [("position", eskf.POS), ("velocity", eskf.VEL),
                                         ("attitude", eskf.ATT)])
def test_nees_is_in_its_chi_square_band(runs, name, block):
    anees = nees(runs, block).mean(axis=0)  # average over runs at each fix time
    lo, hi = stats.chi2.ppf([0.025, 0.975], 3 * N_RUNS) / N_RUNS
    assert lo <= anees.mean() <= hi, (name, anees.mean(), lo, hi)
    inside = np.mean((anees >= lo) & (anees <= hi))
    assert inside >= 0.90, (name, inside)


def test_nis_of_accepted_updates_follows_the_truncated_chi_square(runs):
    results = [r for run in runs for r in run.results]
    dof = results[0].dof
    gate = eskf.chi2_gate(0.999, dof)
    nis = np.array([r.nis for r in results if r.accepted])
    gated = sum(r.reason.value == "gated" for r in results)
    # chi2(6) truncated at the 0.999 gate: its mean and variance
    p = stats.chi2.cdf(gate, dof)
    mean = stats.chi2.expect(lambda x: x, args=(dof,), ub=gate, conditional=True)
    var = stats.chi2.expect(lambda x: (x - mean) ** 2, args=(dof,), ub=gate, conditional=True)
    # innovations of a consistent filter are white, so the sample mean has sd sqrt(var / n);
    # 3.3 sd is a 0.1 % two-sided test
    assert abs(nis.mean() - mean) < 3.3 * math.sqrt(var / nis.size), (nis.mean(), mean)
    assert stats.kstest(nis, lambda x: np.minimum(stats.chi2.cdf(x, dof) / p, 1.0)).pvalue > 0.001
    # about 0.1 % gated: a binomial count of 1000 * 30 fixes
    n = len(results)
    assert gated <= (1 - p) * n + 4.0 * math.sqrt((1 - p) * n)


def test_filter_converges_to_the_paper_level(runs):
    # final horizontal position error is well inside the fixes' own 2 m sd at the threshold
    final = np.array([r.error[-1, 0:2] for r in runs])
    assert np.sqrt(np.mean(final**2)) < 2.0
