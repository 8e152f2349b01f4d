"""The closed-loop estimator: gating, staleness, bad fixes, gaps, numerical faults, feedback."""

import math

import numpy as np
import pytest

from companion import earth, eskf, frames
from companion.estimator import Estimator, FilterConfig
from companion.reasons import Reason
from companion.strapdown import ImuLimits, NavState
from companion.vision import PoseFix
from companion.photogrammetry.pose import table1_sd
from sitl.ps_model import statistical_fix
from sitl.trajectory import Motion

LAT, LON, H = math.radians(55.0), math.radians(37.0), 150.0
NOISE = eskf.ImuNoise(math.radians(0.15) / 60, 0.03 / 60, math.radians(1.0) / 3600, 0.01)


def stationary(rpy=(0.0, 0.0, 0.5)):
    motion = Motion.stationary(LAT, LON, H, np.asarray(rpy))
    omega, f = motion.imu_rates(np.array([0.0]))
    C = frames.C_nb_from_euler(*rpy)
    return NavState(0.0, LAT, LON, H, np.zeros(3), frames.q_from_C(C)), omega[0].tolist(), f[0].tolist(), C


def run_imu(est, omega, f, t_end, dt=0.005, t0=0.0):
    n = round((t_end - t0) / dt)
    for k in range(n + 1):
        est.on_imu(t0 + k * dt, *omega, *f)


def offset_fix(t, C, north_m, range_m):
    sd_h, sd_v, sd_r, sd_p, sd_y = table1_sd(range_m)
    R_N, _ = earth.radii(LAT)
    return PoseFix(t, LAT + north_m / (R_N + H), LON, H, frames.q_from_C(C),
                   np.diag([sd_h, sd_h, sd_v, sd_r, sd_p, sd_y]) ** 2)


def test_a_50_m_outlier_at_100_m_range_is_gated_and_changes_nothing(rng):
    nav, omega, f, C = stationary()
    est = Estimator(nav, FilterConfig(NOISE, pos_sd=5.0))
    lla = np.array([LAT, LON, H])
    for k in range(1, 101):  # 10 s of good fixes at 100 m range
        run_imu(est, omega, f, k * 0.1, t0=(k - 1) * 0.1 + 0.005)
        assert est.on_pose_fix(statistical_fix(est.sins.t, lla, C, 100.0, rng)).accepted
    run_imu(est, omega, f, 10.1, t0=10.005)
    # sd(100 m) = 2 + 0.58 * 10 = 7.8 m; with P_pos below 1 m^2 a 50 m offset gives
    # NIS ~ 50^2 / 7.8^2 ~ 41 against the 0.999 gate of chi2(6), 22.5
    before_nav, before_P = est.nav(), est.P.copy()
    result = est.on_pose_fix(offset_fix(est.sins.t, C, 50.0, 100.0))
    assert result.reason is Reason.GATED and not result.accepted and result.nis > 22.5
    after = est.nav()
    assert (after.lat, after.lon, after.h) == (before_nav.lat, before_nav.lon, before_nav.h)
    assert np.array_equal(after.v_eb_n, before_nav.v_eb_n) and np.array_equal(after.q_nb, before_nav.q_nb)
    # P was brought to the fix time (a propagation with no elapsed time) but not updated
    np.testing.assert_allclose(est.P, before_P, rtol=1e-12)
    assert est.fix_counts[Reason.GATED] == 1
    # the same 50 m offset at 1000 m range (sd 60 m) is believable and is applied
    result = est.on_pose_fix(offset_fix(est.sins.t, C, 50.0, 1000.0))
    assert result.accepted and est.nav().lat > before_nav.lat


def test_accepted_fixes_pull_the_state_and_shrink_P(rng):
    nav, omega, f, C = stationary()
    est = Estimator(nav, FilterConfig(NOISE, pos_sd=20.0))
    est.sins.correct_inplace([-15.0, 10.0, 0.0], np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3))
    lla = np.array([LAT, LON, H])
    for k in range(1, 101):
        run_imu(est, omega, f, k * 0.1, t0=(k - 1) * 0.1 + 0.005)
        assert est.on_pose_fix(statistical_fix(est.sins.t, lla, C, 10.0, rng)).accepted
    err = eskf.nav_error(est.nav(), NavState(est.sins.t, LAT, LON, H, np.zeros(3), frames.q_from_C(C)))
    # 100 fixes with sd 2.58 m: the mean error is ~0.26 m; 1.5 m is > 5 sd
    assert np.all(np.abs(err[:3]) < 1.5)
    assert np.all(np.sqrt(np.diag(est.P)[:3]) < 1.0)


def test_fixes_that_cannot_be_used_are_refused():
    nav, omega, f, C = stationary()
    est = Estimator(nav, FilterConfig(NOISE, max_fix_age=0.01, fusion_horizon=0.5))
    run_imu(est, omega, f, 1.0)
    assert est.on_pose_fix(offset_fix(0.4, C, 0.0, 100.0)).reason is Reason.STALE  # beyond the horizon
    assert est.on_pose_fix(offset_fix(1.02, C, 0.0, 100.0)).reason is Reason.STALE  # from the future
    assert est.on_pose_fix(offset_fix(1.0, C, math.nan, 100.0)).reason is Reason.NON_FINITE
    assert est.nav().lat == LAT
    assert est.on_pose_fix(offset_fix(0.9, C, 0.0, 100.0)).accepted
    # fixes must come in capture order
    assert est.on_pose_fix(offset_fix(0.8, C, 0.0, 100.0)).reason is Reason.STALE
    assert est.fix_counts[Reason.STALE] == 3 and est.fix_counts[Reason.NON_FINITE] == 1
    without_horizon = Estimator(nav, FilterConfig(NOISE, fusion_horizon=0.0))
    run_imu(without_horizon, omega, f, 1.0)
    assert without_horizon.on_pose_fix(offset_fix(0.9, C, 0.0, 100.0)).reason is Reason.STALE


def test_a_late_fix_gives_the_same_state_as_the_same_fix_on_time(rng):
    # a moving, biased IMU so that the replay has real work to do
    from sitl.trajectory import PROFILES, landing_approach

    td = np.array([LAT, LON, H])
    motion, _ = landing_approach(td, PROFILES["paper"])
    t = np.arange(0, 701) / 200.0  # fixes up to 3 s, then time for the late ones to arrive
    omega, f = motion.imu_rates(t)
    omega, f = (omega + 1e-5).tolist(), (f + 0.01).tolist()
    lla, v, _, C = motion.truth(t)
    config = FilterConfig(NOISE, max_fix_age=0.001, fusion_horizon=0.5)
    on_time = Estimator(NavState(0.0, *lla[0], v[0], frames.q_from_C(C[0])), config)
    late = Estimator(NavState(0.0, *lla[0], v[0], frames.q_from_C(C[0])), config)
    fixes = {k: statistical_fix(t[k], lla[k], C[k], 900.0, rng) for k in range(40, 601, 40)}
    latency = 23  # samples: 115 ms
    for k in range(t.size):
        on_time.on_imu(float(t[k]), *omega[k], *f[k])
        if k in fixes:
            assert on_time.on_pose_fix(fixes[k]).accepted
        late.on_imu(float(t[k]), *omega[k], *f[k])
        if k - latency in fixes:
            assert late.on_pose_fix(fixes[k - latency]).accepted
    a, b = on_time.nav(), late.nav()
    assert (a.t, a.lat, a.lon, a.h) == (b.t, b.lat, b.lon, b.h)  # bit-identical
    assert np.array_equal(a.v_eb_n, b.v_eb_n) and np.array_equal(a.q_nb, b.q_nb)
    assert np.array_equal(on_time.P, late.P)
    assert on_time.sins.counts == late.sins.counts  # replays are not counted twice
    # and the late one did go back: fusing the fix now instead would give another state
    now = Estimator(NavState(0.0, *lla[0], v[0], frames.q_from_C(C[0])), FilterConfig(NOISE, max_fix_age=0.2))
    for k in range(t.size):
        now.on_imu(float(t[k]), *omega[k], *f[k])
        if k - latency in fixes:
            now.on_pose_fix(fixes[k - latency])
    assert now.nav().lat != a.lat


def test_an_imu_gap_grows_the_covariance_over_the_gap():
    nav, omega, f, _ = stationary()
    est = Estimator(nav, FilterConfig(NOISE))
    run_imu(est, omega, f, 1.0)
    P_before = est.P.copy()
    assert est.on_imu(3.0, *omega, *f) is Reason.IMU_GAP
    # 2 s of velocity random walk at least: sd^2 grows by psd^2 * 2 s
    assert est.P[3, 3] - P_before[3, 3] >= NOISE.accel_noise_psd**2 * 2.0 * 0.99
    # and the position uncertainty grows with the velocity's: ~ (1 m/s * 2 s)^2
    assert est.P[0, 0] > P_before[0, 0] + 3.0


def test_the_gap_growth_covers_the_unseen_motion_and_a_fix_inside_the_gap_is_refused():
    nav, omega, f, C = stationary()
    config = FilterConfig(NOISE)
    est = Estimator(nav, config, limits=ImuLimits(max_gap=0.05))  # the service's: 10 samples at 200 Hz
    run_imu(est, omega, f, 1.0)
    P_before = est.P.copy()
    assert est.on_imu(1.2, *omega, *f) is Reason.IMU_GAP  # 0.2 s without samples
    # what the coast misses, on top of the IMU noise: (gap_rate_sd * T)^2 of attitude and
    # (gap_accel_sd * T)^2 of velocity (the noise over 0.2 s is orders of magnitude smaller)
    T = 0.2
    assert est.P[6, 6] - P_before[6, 6] == pytest.approx((config.gap_rate_sd * T) ** 2, rel=0.01)
    assert est.P[3, 3] - P_before[3, 3] == pytest.approx((config.gap_accel_sd * T) ** 2, rel=0.05)
    run_imu(est, omega, f, 1.5, t0=1.205)
    before = (est.nav(), est.P.copy())
    # a fix captured at 1.1 s, inside the gap: no state at its time, refused, nothing changes
    result = est.on_pose_fix(offset_fix(1.1, C, 0.0, 100.0))
    assert result.reason is Reason.IMU_GAP and not result.accepted
    after = est.nav()
    assert np.array_equal(before[1], est.P) and (after.lat, after.lon, after.h) == (
        before[0].lat, before[0].lon, before[0].h)
    # one after the gap is taken
    assert est.on_pose_fix(offset_fix(1.3, C, 0.0, 100.0)).accepted


def test_a_numerical_fault_resets_the_covariance_once_per_episode(caplog):
    nav, omega, f, C = stationary()
    est = Estimator(nav, FilterConfig(NOISE))
    run_imu(est, omega, f, 0.1)
    est.P[0, 0] = math.nan  # an upstream fault poisons P
    with caplog.at_level("WARNING"):
        r1 = est.on_pose_fix(offset_fix(est.sins.t, C, 0.0, 100.0))
        assert r1.reason is Reason.NUMERICAL_FAULT and est.fault and est.fault_resets == 1
        np.testing.assert_array_equal(est.P, est.config.P0())
        r2 = est.on_pose_fix(offset_fix(est.sins.t, C, 0.0, 100.0))
    assert r2.accepted and not est.fault
    assert sum("numerical fault" in m for m in caplog.messages) == 1


def test_bias_feedback_compensates_later_samples():
    nav, omega, f, _ = stationary()
    est = Estimator(nav, FilterConfig(NOISE))
    dx = np.zeros(15)
    dx[eskf.GYRO_BIAS] = [1e-5, 0.0, 0.0]
    dx[eskf.ACCEL_BIAS] = [0.0, 0.0, 0.02]
    est.sins.correct_inplace(dx[0:3], dx[3:6], dx[6:9], dx[9:12], dx[12:15])
    # the IMU itself carries exactly these biases: compensated, nothing drifts
    biased_omega = [omega[0] + 1e-5, omega[1], omega[2]]
    biased_f = [f[0], f[1], f[2] + 0.02]
    run_imu(est, biased_omega, biased_f, 10.0)
    err = eskf.nav_error(est.nav(), nav)
    assert np.all(np.abs(err[:3]) < 1e-6) and np.all(np.abs(err[6:9]) < 1e-10)


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="gate_probability"):
        FilterConfig(NOISE, gate_probability=1.0)
    with pytest.raises(ValueError, match="covariance_interval"):
        FilterConfig(NOISE, covariance_interval=0.0)
    with pytest.raises(ValueError, match="max_fix_age"):
        FilterConfig(NOISE, max_fix_age=-1.0)


def test_an_update_that_leaves_P_indefinite_is_not_applied():
    nav, omega, f, C = stationary()
    est = Estimator(nav, FilterConfig(NOISE))
    run_imu(est, omega, f, 0.1)
    est.P[12, 12] = -1.0  # a negative variance in a state the fix does not see
    before = est.nav()
    result = est.on_pose_fix(offset_fix(est.sins.t, C, 3.0, 100.0))
    assert result.reason is Reason.NUMERICAL_FAULT and est.fault
    assert est.nav().lat == before.lat
    np.testing.assert_array_equal(est.P, est.config.P0())


def on_time_and_late(rng, latency, *, samples=None, limits=ImuLimits(), fix_every=40, first_fix=40):
    """The same approach IMU (biased) through two estimators: one offered every fix right after
    its sample, one offered it ``latency`` samples later. samples(k, t, omega, f) may return a
    replacement sample list for index k (to insert refused samples or gaps). Returns both."""
    from sitl.trajectory import PROFILES, landing_approach

    motion, _ = landing_approach(np.array([LAT, LON, H]), PROFILES["paper"])
    t = np.arange(0, 801) / 200.0
    omega, f = motion.imu_rates(t)
    omega, f = (omega + 1e-5).tolist(), (f + 0.01).tolist()
    lla, v, _, C = motion.truth(t)
    config = FilterConfig(NOISE, max_fix_age=0.001, fusion_horizon=0.5)
    nav = NavState(0.0, *lla[0], v[0], frames.q_from_C(C[0]))
    on_time, late = Estimator(nav, config, limits=limits), Estimator(nav, config, limits=limits)
    fixes = {k: statistical_fix(t[k], lla[k], C[k], 900.0, rng) for k in range(first_fix, 701, fix_every)}
    for k in range(t.size):
        stream = samples(k, float(t[k]), omega[k], f[k]) if samples else None
        for sample in [(float(t[k]), *omega[k], *f[k])] if stream is None else stream:
            on_time.on_imu(*sample)
            late.on_imu(*sample)
        if k in fixes:
            assert on_time.on_pose_fix(fixes[k]).accepted
        if k - latency in fixes:
            assert late.on_pose_fix(fixes[k - latency]).accepted
    return on_time, late


def assert_same(a, b):
    x, y = a.nav(), b.nav()
    assert (x.t, x.lat, x.lon, x.h) == (y.t, y.lat, y.lon, y.h)  # bit-identical
    assert np.array_equal(x.v_eb_n, y.v_eb_n) and np.array_equal(x.q_nb, y.q_nb)
    assert np.array_equal(a.P, b.P)
    assert a.sins.counts == b.sins.counts


def test_a_late_fix_at_the_first_samples_gives_the_same_state_as_on_time(rng):
    # the first fix 10 ms in, fused 50 ms late: it goes back to the records of the first
    # samples (the seeding sample at the initial time is in them; the checkpoints of the
    # former horizon started before it, and their replay integrated the second sample as if
    # it were the first)
    assert_same(*on_time_and_late(rng, 10, first_fix=2))


def test_a_late_fix_over_refused_samples_and_a_gap_gives_the_same_state_as_on_time(rng):
    def samples(k, t, omega, f):
        if k == 201:  # out of range and a repeated time, inside the horizon of the fix at 200
            return [(t, 100.0, *omega[1:], *f), (t, *omega, *f), (t, *omega, *f)]
        if 380 <= k < 400:
            return []  # 0.1 s without samples: a gap
        return None

    on_time, late = on_time_and_late(rng, 30, samples=samples, limits=ImuLimits(max_gap=0.05))
    assert_same(on_time, late)
    counts = late.sins.counts
    assert counts[Reason.OUT_OF_RANGE] == 1 and counts[Reason.TIME_NOT_INCREASING] == 1
    assert counts[Reason.IMU_GAP] == 1


def test_the_delayed_fusion_records_span_the_horizon_only(rng):
    on_time, late = on_time_and_late(rng, 30)
    # 0.5 s at 200 Hz, and the record at or before the horizon
    assert len(late._history) == 101 and late._history[0][0] <= late.sins.t - 0.5
