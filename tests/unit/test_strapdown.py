"""Known-answer tests of the NED mechanisation (values from shared/design/known-answers.md)."""

import math

import numpy as np
import pytest

from companion import eskf, frames, strapdown
from companion.reasons import Reason
from companion.strapdown import (ImuLimits, NavState, Strapdown, VerticalMode, coning_sculling,
                                 increments_from_rates, nav_step_reference)
from sitl.trajectory import Motion, Term

LAT, LON, H = math.radians(55.0), math.radians(37.0), 150.0


def nav_at(motion, t):
    lla, v, _, C = motion.truth(np.array([t]))
    return NavState(t, *lla[0], v[0], frames.q_from_C(C[0]))


def run(motion, t, *, increments, vertical=VerticalMode.FREE, coning_sculling=True):
    """Mechanise the ideal IMU of motion over times t; returns the final Strapdown."""
    sd = Strapdown(nav_at(motion, t[0]), increments=increments, vertical=vertical,
                   coning_sculling=coning_sculling)
    times = t.tolist()  # Python floats: numpy scalars would take the slow arithmetic path
    if increments:
        dtheta, dv = (a.tolist() for a in motion.imu_increments(t))
        for k in range(len(dtheta)):
            assert sd.push_increments(times[k + 1], *dtheta[k], *dv[k]) is Reason.ACCEPTED
    else:
        omega, f = (a.tolist() for a in motion.imu_rates(t))
        for k in range(len(times)):
            assert sd.push_rates(times[k], *omega[k], *f[k]) is Reason.ACCEPTED
    return sd


def final_error(sd, motion):
    """(position NED m, velocity m/s, rpy error deg) at the Strapdown's time."""
    truth = nav_at(motion, sd.t)
    e = eskf.nav_error(sd.state(), truth)
    rpy_err = np.degrees(frames.wrap_pi(sd.state().rpy - truth.rpy))
    return e[0:3], e[3:6], rpy_err


@pytest.mark.parametrize("increments", [False, True])
@pytest.mark.parametrize("vertical", [VerticalMode.FREE, VerticalMode.HOLD])
def test_stationary_one_hour(increments, vertical):
    # known answer 1: pass criteria N, E 1e-3 m; D 1e-2 m; VN, VE 1e-6; VD 1e-5; angles 1e-8 deg.
    # The IMU is built from our own gravity model: a 1e-7 m/s^2 mismatch alone would grow to
    # ~9 m of height in 1 h with the vertical channel free.
    motion = Motion.stationary(LAT, LON, H, np.radians([-5.0, 10.0, 110.0]))
    sd = run(motion, np.arange(36001) * 0.1, increments=increments, vertical=vertical)
    dr, dv, drpy = final_error(sd, motion)
    assert np.all(np.abs(dr[:2]) < 1e-3) and abs(dr[2]) < 1e-2
    assert np.all(np.abs(dv[:2]) < 1e-6) and abs(dv[2]) < 1e-5
    assert np.all(np.abs(drpy) < 1e-8)
    if vertical is VerticalMode.HOLD:
        assert dr[2] == 0.0 and dv[2] == 0.0


@pytest.mark.parametrize("increments, angle_deg, pos_m", [(True, 1e-8, 1e-4), (False, 2e-6, 1e-3)])
def test_constant_rate_spin(increments, angle_deg, pos_m):
    # known answer 3: heading = 90 deg/s t, stationary, 100 s at 200 Hz
    motion = Motion(Term(LAT), Term(LON), Term(H), yaw=Term(0.0, math.radians(90.0)))
    sd = run(motion, np.arange(20001) / 200.0, increments=increments)
    dr, _, drpy = final_error(sd, motion)
    assert np.all(np.abs(drpy) < angle_deg)
    assert np.all(np.abs(dr) < pos_m)


def coning_motion():
    # known answer 4: roll = 1 deg sin(2 pi 5 t), pitch = 1 deg cos(2 pi 5 t), heading 30 deg
    a = math.radians(1.0)
    return Motion(Term(LAT), Term(LON), Term(H), roll=Term(sines=((a, 5.0, 0.0),)),
                  pitch=Term(sines=((a, 5.0, math.pi / 2),)), yaw=Term(math.radians(30.0)))


def test_coning_compensation_from_increments():
    # known answer 4 for increments: roll/pitch ~1e-6 deg, heading 5e-4 deg, horizontal 2e-4 m.
    # Without compensation, summing increments as rotation vectors drifts in heading at the
    # analytic coning rate beta^2 Omega / 2 * (1 - sin(Omega T) / (Omega T)): 0.113 deg in 100 s.
    # The two-sample term cancels that to relative order (Omega T)^2 = 0.025; the 1e-3 deg bound
    # is that residue with a factor of ~3 margin (the reference INS measured 5e-4 deg).
    motion = coning_motion()
    t = np.arange(20001) / 200.0
    _, _, with_comp = final_error(run(motion, t, increments=True), motion)
    _, _, without = final_error(run(motion, t, increments=True, coning_sculling=False), motion)
    beta, omega, T = math.radians(1.0), 2 * math.pi * 5.0, 1 / 200.0
    analytic_deg = math.degrees(beta**2 * omega / 2 * (1 - math.sin(omega * T) / (omega * T)) * 100.0)
    assert abs(without[2]) == pytest.approx(analytic_deg, rel=0.02)
    assert abs(with_comp[2]) < 1e-3
    assert np.all(np.abs(with_comp[:2]) < 1e-5)
    assert abs(without[2]) > 10.0 * abs(with_comp[2])


def test_coning_from_sampled_rates_is_second_order_only():
    # known answer 4 for rate sensors: heading 0.11 deg over 100 s. Sampled rates do not carry
    # the within-interval coning; our linear-rate model recovers part of it. It must not be worse.
    motion = coning_motion()
    _, _, drpy = final_error(run(motion, np.arange(20001) / 200.0, increments=False), motion)
    assert abs(drpy[2]) < 0.12


def test_coning_sculling_unit_check():
    # known answer 6: identical increments -> coning terms cancel; dv = dv + 1/2 dtheta x dv
    dtheta = np.tile([0.01, 0.0, -0.01], (10, 1))
    dv = np.tile([0.0, 0.0, 0.1], (10, 1))
    phi, dv_b = coning_sculling(dtheta, dv)
    np.testing.assert_allclose(phi, dtheta, rtol=1e-10)
    np.testing.assert_allclose(dv_b, np.tile([0.0, -5e-4, 0.1], (10, 1)), rtol=1e-10, atol=1e-16)


def sine_motion(h=150.0):
    # a sine-velocity flight: ~5/-3 m/s mean with 1 m/s, 60 s oscillations, attitude following
    R = 6.4e6
    return Motion(Term(LAT, 5.0 / R, ((60.0 / (2 * math.pi) / R, 1 / 60.0, 0.0),)),
                  Term(LON, -3.0 / (R * math.cos(LAT)), ((60.0 / (2 * math.pi) / R, 1 / 60.0, 1.0),)),
                  Term(h, -0.2, ((3.0, 1 / 60.0, 0.5),)),
                  roll=Term(0.0, 0.0, ((0.1, 0.2, 0.0),)), pitch=Term(0.05, 0.0, ((0.05, 0.1, 0.3),)),
                  yaw=Term(1.0, 0.01, ((0.2, 1 / 60.0, 0.0),)))


@pytest.mark.parametrize("increments, pos_m, vel_mps, angle_deg",
                         [(True, 1e-4, 1e-6, 1e-7), (False, 2e-3, 1e-4, 1e-5)])
def test_sine_flight_100_s(increments, pos_m, vel_mps, angle_deg):
    # known answer 5, benchmark variant (dt 0.005, 100 s): increments <= 3.1e-5 m, 5.8e-7 m/s,
    # 6.5e-10 deg; rates 4.8e-5 m, 2.2e-6 m/s, 5.6e-7 deg. Our motion is livelier (attitude
    # oscillates at up to 0.2 Hz), so the bounds sit above those figures: increments at the
    # reference INS's "about 1e-4 m" level, rates an order of magnitude looser.
    motion = sine_motion()
    sd = run(motion, np.arange(20001) * 0.005, increments=increments)
    dr, dv, drpy = final_error(sd, motion)
    assert np.all(np.abs(dr) < pos_m)
    assert np.all(np.abs(dv) < vel_mps)
    assert np.all(np.abs(drpy) < angle_deg)


@pytest.mark.parametrize("increments", [False, True])
@pytest.mark.parametrize("vertical", [VerticalMode.FREE, VerticalMode.HOLD, VerticalMode.AIDED])
def test_scalar_path_matches_vectorised_reference(increments, vertical):
    motion = sine_motion()
    t = np.arange(401) * 0.005
    sd = Strapdown(nav_at(motion, 0.0), increments=increments, vertical=vertical)
    ref = sd.state()
    sd.h_aid = H + 1.0
    if increments:
        dtheta, dv = motion.imu_increments(t)
        phi, dv_b = coning_sculling(dtheta, dv)
        for k in range(dtheta.shape[0]):
            sd.push_increments(t[k + 1], *dtheta[k], *dv[k])
            ref = nav_step_reference(ref, phi[k], dv_b[k], t[k + 1], vertical=vertical, h_aid=H + 1.0)
    else:
        omega, f = motion.imu_rates(t)
        sd.push_rates(t[0], *omega[0], *f[0])
        for k in range(1, t.size):
            sd.push_rates(t[k], *omega[k], *f[k])
            phi, dv_b = increments_from_rates(omega[k - 1], omega[k], f[k - 1], f[k], t[k] - t[k - 1])
            ref = nav_step_reference(ref, phi, dv_b, t[k], vertical=vertical, h_aid=H + 1.0)
    out = sd.state()
    # same algorithm, different rounding: agreement to ~1e-12 relative over 400 steps
    np.testing.assert_allclose([out.lat, out.lon], [ref.lat, ref.lon], rtol=0, atol=1e-14)
    np.testing.assert_allclose(out.h, ref.h, atol=1e-8)
    np.testing.assert_allclose(out.v_eb_n, ref.v_eb_n, atol=1e-9)
    np.testing.assert_allclose(out.q_nb, ref.q_nb, atol=1e-12)


def test_bad_samples_are_refused_counted_and_not_integrated():
    motion = Motion.stationary(LAT, LON, H, np.zeros(3))
    omega, f = motion.imu_rates(np.array([0.0]))
    w, a = omega[0].tolist(), f[0].tolist()
    sd = Strapdown(nav_at(motion, 0.0), limits=ImuLimits(max_gap=0.5))
    assert sd.push_rates(0.0, *w, *a) is Reason.ACCEPTED
    assert sd.push_rates(0.01, *w, *a) is Reason.ACCEPTED
    before = sd.state()
    assert sd.push_rates(0.02, math.nan, *w[1:], *a) is Reason.NON_FINITE
    assert sd.push_rates(0.02, *w, *a[:2], math.inf) is Reason.NON_FINITE
    assert sd.push_rates(0.01, *w, *a) is Reason.TIME_NOT_INCREASING
    assert sd.push_rates(0.005, *w, *a) is Reason.TIME_NOT_INCREASING
    assert sd.push_rates(0.02, 100.0, *w[1:], *a) is Reason.OUT_OF_RANGE
    assert sd.push_rates(0.02, *w, *a[:2], -200.0) is Reason.OUT_OF_RANGE
    after = sd.state()
    assert (after.t, after.lat, after.lon, after.h) == (before.t, before.lat, before.lon, before.h)
    assert np.array_equal(after.q_nb, before.q_nb) and np.array_equal(after.v_eb_n, before.v_eb_n)
    assert sd.push_rates(5.0, *w, *a) is Reason.IMU_GAP
    assert sd.t == 5.0 and sd.lat == before.lat  # restarted at the gap's end, nothing integrated
    assert sd.push_rates(5.01, *w, *a) is Reason.ACCEPTED
    counts = {r: n for r, n in sd.counts.items() if n}
    assert counts == {Reason.ACCEPTED: 3, Reason.NON_FINITE: 2, Reason.TIME_NOT_INCREASING: 2,
                      Reason.OUT_OF_RANGE: 2, Reason.IMU_GAP: 1}


def test_bad_increments_are_refused():
    motion = Motion.stationary(LAT, LON, H, np.zeros(3))
    sd = Strapdown(nav_at(motion, 0.0), increments=True)
    # 2000 deg/s full scale over 10 ms is 0.349 rad: 0.5 rad is beyond it
    assert sd.push_increments(0.01, 0.5, 0.0, 0.0, 0.0, 0.0, -0.098) is Reason.OUT_OF_RANGE
    assert sd.push_increments(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -0.098) is Reason.TIME_NOT_INCREASING
    assert sd.push_increments(0.01, 0.0, 0.0, 0.0, 0.0, 0.0, -0.098) is Reason.ACCEPTED
    assert sd.counts[Reason.OUT_OF_RANGE] == 1


def test_aided_vertical_channel_follows_the_external_height():
    # with a 5 s critically damped loop, a 10 m height offset decays as (1 + t/tau) e^(-t/tau):
    # 100 s is 20 time constants, leaving < 1e-5 m
    motion = Motion.stationary(LAT, LON, H, np.zeros(3))
    t = np.arange(10001) * 0.01
    omega, f = motion.imu_rates(t)
    sd = Strapdown(nav_at(motion, 0.0), vertical=VerticalMode.AIDED)
    sd.h_aid = H - 10.0
    for k in range(t.size):
        sd.push_rates(t[k], *omega[k], *f[k])
    assert sd.h == pytest.approx(H - 10.0, abs=1e-3)
    assert sd.vd == pytest.approx(0.0, abs=1e-3)


def test_correction_is_the_inverse_of_the_error_definition(rng):
    motion = sine_motion()
    truth = nav_at(motion, 0.0)
    sd = Strapdown(truth)
    dx = np.concatenate([rng.normal(0, 5, 3), rng.normal(0, 0.5, 3), rng.normal(0, 0.01, 3)])
    # build a SINS state carrying error dx, then feed dx back: the truth must come out
    sd.correct_inplace(-dx[0:3], -dx[3:6], -dx[6:9], np.zeros(3), np.zeros(3))
    np.testing.assert_allclose(eskf.nav_error(sd.state(), truth), dx, rtol=1e-4, atol=1e-9)
    sd.correct_inplace(dx[0:3], dx[3:6], dx[6:9], [1e-5, 0, 0], [0, 0, 0.01])
    # first-order inversion: second-order residue |dr|^2 / R ~ 1e-5 m
    np.testing.assert_allclose(eskf.nav_error(sd.state(), truth), 0.0, atol=1e-5)
    assert sd.gyro_bias_b == (1e-5, 0.0, 0.0) and sd.accel_bias_b == (0.0, 0.0, 0.01)


def test_state_stays_in_python_floats_after_a_correction():
    # numpy scalars in the state would double the cost of every later step
    sd = Strapdown(nav_at(Motion.stationary(LAT, LON, H, np.zeros(3)), 0.0))
    sd.correct_inplace(np.array([1.0, 2.0, 3.0]), np.ones(3), np.full(3, 1e-3), np.ones(3), np.ones(3))
    values = (sd.lat, sd.lon, sd.h, sd.vn, sd.ve, sd.vd, sd.q0, sd.q1, sd.q2, sd.q3,
              *sd.gyro_bias_b, *sd.accel_bias_b)
    assert all(type(v) is float for v in values)


def test_a_gap_is_coasted_on_the_last_velocity_not_integrated():
    motion = Motion.stationary(LAT, LON, H, np.zeros(3))
    omega, f = (a[0].tolist() for a in motion.imu_rates(np.array([0.0])))
    nav = nav_at(motion, 0.0)
    moving = NavState(0.0, nav.lat, nav.lon, nav.h, np.array([10.0, -5.0, 1.0]), nav.q_nb)
    sd = Strapdown(moving, limits=ImuLimits(max_gap=0.5))
    sd.push_rates(0.0, *omega, *f)
    assert sd.push_rates(2.0, *omega, *f) is Reason.IMU_GAP
    dr = eskf.nav_error(sd.state(), NavState(2.0, LAT, LON, H, np.zeros(3), nav.q_nb))[:3]
    # 2 s at (10, -5, 1) m/s; the velocity and attitude are held, nothing of the IMU is used
    np.testing.assert_allclose(dr, [20.0, -10.0, 2.0], atol=1e-3)
    np.testing.assert_array_equal(sd.state().v_eb_n, [10.0, -5.0, 1.0])


def test_the_limits_are_inclusive_on_the_fast_path_and_the_checked_one():
    # push_rates takes a valid sample on a sufficient test of its own and leaves every other
    # to _check: at the limits both must agree
    motion = Motion.stationary(LAT, LON, H, np.zeros(3))
    omega, f = (a[0].tolist() for a in motion.imu_rates(np.array([0.0])))
    limits = ImuLimits(gyro_range=1.0, accel_range=20.0, max_gap=0.25)
    sd = Strapdown(nav_at(motion, 0.0), limits=limits)
    assert sd.push_rates(0.0, *omega, *f) is Reason.ACCEPTED  # the seeding sample
    assert sd.push_rates(0.25, 1.0, -1.0, 1.0, 20.0, -20.0, -9.8) is Reason.ACCEPTED  # at every limit
    assert sd.push_rates(0.5, 1.0 + 1e-12, 0.0, 0.0, *f) is Reason.OUT_OF_RANGE
    assert sd.push_rates(0.5, *omega, 0.0, -20.0 - 1e-12, -9.8) is Reason.OUT_OF_RANGE
    assert sd.push_rates(0.5 + 1e-9, *omega, *f) is Reason.IMU_GAP
    assert sd.push_rates(0.5, *omega, *f) is Reason.TIME_NOT_INCREASING
    assert sd.push_rates(math.inf, *omega, *f) is Reason.NON_FINITE
    assert sd.push_rates(0.6, *omega, math.nan, *f[1:]) is Reason.NON_FINITE
    assert sd.push_rates(0.6, *omega, *f) is Reason.ACCEPTED


def test_the_compiled_mechanisation_gives_the_interpreters_floats_bit_for_bit(rng):
    # a session recorded where numba compiles the kernel must replay identically where the
    # interpreter runs it (companion.kernels): equal, not close, on states and samples drawn
    # over the flight envelope, both input forms, every vertical code, and rotations below the
    # series' threshold
    numba = pytest.importorskip("numba")
    kernel = strapdown.mechanise_kernel()
    assert isinstance(kernel, numba.core.registry.CPUDispatcher)
    for k in range(3000):
        scale = 1e-9 if k % 7 == 0 else 1.0  # |phi|^2 < 1e-12: the series branch
        q = rng.normal(size=4)
        nav = (rng.uniform(-1.4, 1.4), rng.uniform(-math.pi, math.pi), rng.uniform(-100.0, 5000.0),
               *rng.normal(0.0, 30.0, 3), *(q / np.linalg.norm(q)))
        args = (bool(k % 2), rng.uniform(1e-4, 0.05), tuple(rng.normal(0.0, 2.0, 6) * scale),
                tuple(rng.normal(0.0, 2.0, 6) * scale), tuple(rng.normal(0.0, 1e-3, 3)),
                tuple(rng.normal(0.0, 0.1, 3)), nav, k % 3, rng.uniform(-100.0, 5000.0), 0.4, 0.04,
                tuple(rng.normal(0.0, 1.0, 13)))
        args = tuple(tuple(np.asarray(a).tolist()) if isinstance(a, tuple) else a for a in args)
        assert kernel(*args) == strapdown.mechanise(*args), k


@pytest.mark.parametrize("increments", [False, True])
def test_a_strapdown_on_the_interpreted_kernel_matches_the_compiled_one(increments, monkeypatch):
    t = np.arange(2001) * 0.005
    compiled = run(sine_motion(), t, increments=increments, vertical=VerticalMode.AIDED)
    monkeypatch.setattr(strapdown, "mechanise_kernel", lambda: strapdown.mechanise)
    interpreted = run(sine_motion(), t, increments=increments, vertical=VerticalMode.AIDED)
    assert interpreted._mechanise is strapdown.mechanise
    assert interpreted.snapshot() == compiled.snapshot()
