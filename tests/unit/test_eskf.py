"""The error model and the Kalman algebra: closed forms, finite differences, linear vs non-linear."""

import math

import numpy as np
import pytest
import scipy.linalg

from companion import earth, eskf, frames, vision
from companion.reasons import Reason
from companion.strapdown import NavState, Strapdown
from sitl.trajectory import Motion, Term

LAT, LON, H = math.radians(55.0), math.radians(37.0), 500.0


# -- Kalman algebra (known answers 7) -------------------------------------------------------

def test_update_known_answer():
    dx, P, result = eskf.correct(np.diag([2.0, 1.0]), np.array([1.0, 2.0]), np.eye(2), np.diag([3.0, 2.0]))
    np.testing.assert_allclose(dx, [0.4, 2.0 / 3.0], rtol=1e-14)
    np.testing.assert_allclose(P, np.diag([1.2, 2.0 / 3.0]), rtol=1e-14, atol=1e-15)
    assert result.accepted and result.reason is Reason.ACCEPTED
    assert result.nis == pytest.approx(1.0 / 5.0 + 4.0 / 3.0, rel=1e-14)


def test_van_loan_double_integrator():
    Phi, Qd = eskf.van_loan(np.array([[0.0, 1.0], [0.0, 0.0]]), np.diag([1.0, 3.0]), 10.0)
    np.testing.assert_allclose(Phi, [[1.0, 10.0], [0.0, 1.0]], atol=1e-12)
    np.testing.assert_allclose(Qd, [[1010.0, 150.0], [150.0, 30.0]], rtol=1e-12)


def test_van_loan_satisfies_the_lyapunov_identity(rng):
    F = rng.normal(size=(15, 15)) * 0.3
    A = rng.normal(size=(15, 15))
    Q = A @ A.T + np.eye(15)
    Phi, Qd = eskf.van_loan(F, Q, 0.5)
    # d(Qd)/dt = F Qd + Qd F^T + Q = Phi Q Phi^T
    np.testing.assert_allclose(F @ Qd + Qd @ F.T + Q - Phi @ Q @ Phi.T, 0.0, atol=1e-12)
    np.testing.assert_allclose(Phi, scipy.linalg.expm(F * 0.5), atol=1e-13)


def test_gated_and_faulty_updates_leave_the_state_alone():
    P = np.diag([1.0, 1.0])
    dx, P1, result = eskf.correct(P, np.array([10.0, 0.0]), np.eye(2), np.eye(2), gate=9.0)
    assert result.reason is Reason.GATED and not result.accepted and result.nis == pytest.approx(50.0)
    assert P1 is P and not dx.any()
    # singular innovation covariance
    _, P2, result = eskf.correct(np.zeros((2, 2)), np.array([1.0, 0.0]), np.eye(2), np.zeros((2, 2)))
    assert result.reason is Reason.NUMERICAL_FAULT and not P2.any()
    # a NaN in P
    _, _, result = eskf.correct(np.diag([math.nan, 1.0]), np.array([1.0, 0.0]), np.eye(2), np.eye(2))
    assert result.reason is Reason.NUMERICAL_FAULT


def test_chi2_gate():
    assert eskf.chi2_gate(0.999, 6) == pytest.approx(22.4577, rel=1e-5)
    assert eskf.chi2_gate(0.95, 1) == pytest.approx(3.841459, rel=1e-6)


# -- error model against finite differences of the non-linear equations ----------------------

def nav_derivative(x, omega_ib_b, f_ib_b):
    """Continuous navigation equations (Groves eqs. 5.44-5.54), written independently of the
    strapdown code. x = (lat, lon, h, v_eb_n (3,), C_nb (3, 3)); returns its time derivative."""
    lat, lon, h, v, C = x
    R_N, R_E = earth.radii(lat)
    w_ie = earth.omega_ie_n(lat)
    w_en = earth.omega_en_n(lat, h, v)
    v_dot = C @ f_ib_b + earth.gravity_n(lat, h) - np.cross(2 * w_ie + w_en, v)
    return (v[0] / (R_N + h), v[1] / ((R_E + h) * math.cos(lat)), -v[2], v_dot, w_ie + w_en, omega_ib_b)


def step(x, dt, omega_ib_b, f_ib_b):
    """x advanced by dt along its tangent (attitude by exact exponentials)."""
    lat_dot, lon_dot, h_dot, v_dot, w_in, w_ib = nav_derivative(x, omega_ib_b, f_ib_b)
    lat, lon, h, v, C = x
    C1 = frames.C_from_rotvec(-w_in * dt) @ C @ frames.C_from_rotvec(w_ib * dt)
    return lat + lat_dot * dt, lon + lon_dot * dt, h + h_dot * dt, v + v_dot * dt, C1


def perturb(x, dx):
    """SINS state carrying the navigation error dx (9,) w.r.t. truth x, per eskf's definitions."""
    lat, lon, h, v, C = x
    R_N, R_E = earth.radii(lat)
    return (lat + dx[0] / (R_N + h), lon + dx[1] / ((R_E + h) * math.cos(lat)), h - dx[2],
            v + dx[3:6], frames.C_from_rotvec(dx[6:9]) @ C)


def error(x_hat, x):
    as_nav = [NavState(0.0, s[0], s[1], s[2], s[3], frames.q_from_C(s[4])) for s in (x_hat, x)]
    return eskf.nav_error(*as_nav)


def error_rate(dx, x, omega, f, tau=1.0):
    """d/dt of the error between the truth x and a SINS state carrying dx (15,), by central
    differences along both trajectories; the SINS senses omega + dgyro, f + daccel."""
    x_hat = perturb(x, dx[:9])
    w_hat, f_hat = omega + dx[9:12], f + dx[12:15]
    plus = error(step(x_hat, tau, w_hat, f_hat), step(x, tau, omega, f))
    minus = error(step(x_hat, -tau, w_hat, f_hat), step(x, -tau, omega, f))
    return np.concatenate([(plus - minus) / (2 * tau), np.zeros(6)])


def test_F_against_finite_differences_of_the_navigation_equations():
    C = frames.C_nb_from_euler(0.1, 0.05, 2.0)
    v = np.array([20.0, -10.0, 3.0])
    x = (LAT, LON, H, v, C)
    omega = np.array([0.1, -0.05, 0.2])
    f = np.array([0.5, 0.3, -9.7])
    F = eskf.F_matrix(LAT, H, v, C @ f, C)
    eps = np.array([100.0] * 3 + [0.1] * 3 + [1e-3] * 3 + [1e-6] * 3 + [1e-3] * 3)
    # Time step of the central difference along the trajectories: 1 s where the column does not
    # involve the body's rotation (position, velocity), 1 ms where it does (attitude and
    # biases enter through C_nb, which turns 0.2 rad/s: (0.2 tau)^2 relative truncation).
    tau = np.array([1.0] * 6 + [1e-3] * 9)
    F_num = np.zeros((15, 15))
    for j in range(15):
        d = np.zeros(15)
        d[j] = eps[j]
        rate_plus = error_rate(d, x, omega, f, tau[j])
        F_num[:, j] = (rate_plus - error_rate(-d, x, omega, f, tau[j])) / (2 * eps[j])
    # Central differences in the perturbation cancel the quadratic terms; what is left is the
    # cubic remainder (~1e-6 relative) and rounding: lat/lon to 1e-16 rad (~6e-10 m) over 2 s
    # and 200 m gives 2e-12 per metre; rotation vectors to 1e-16 rad over 2 ms and 2e-3 rad
    # gives 3e-11. The tolerances sit above those and below the smallest modelled terms
    # (curvature and Schuler ~1e-7..1e-6, earth rate 7e-5 in the attitude rows).
    np.testing.assert_allclose(F_num[:, :6], F[:, :6], rtol=1e-6, atol=1e-11)
    np.testing.assert_allclose(F_num[:, 6:], F[:, 6:], rtol=1e-5, atol=1e-9)
    # and the terms that make the physics are there
    assert F[3, 0] != 0.0 and F[5, 2] == pytest.approx(2 * 9.81 / 6.37e6, rel=0.01)


def test_gauss_markov_bias_states():
    C = np.eye(3)
    F = eskf.F_matrix(LAT, H, np.zeros(3), [0, 0, -9.8], C, gyro_bias_tau=100.0, accel_bias_tau=50.0)
    np.testing.assert_allclose(np.diag(F)[9:], [-0.01] * 3 + [-0.02] * 3)
    noise = eskf.ImuNoise(1e-4, 1e-3, 1e-5, 1e-2, gyro_bias_tau=100.0, accel_bias_tau=50.0)
    Q = noise.Q()
    # steady-state variance of a first-order Gauss-Markov process: q tau / 2 = sd^2
    assert Q[9, 9] * 100.0 / 2 == pytest.approx(1e-10) and Q[12, 12] * 50.0 / 2 == pytest.approx(1e-4)
    np.testing.assert_allclose(np.diag(Q)[3:9], [1e-6] * 3 + [1e-8] * 3)
    assert not eskf.ImuNoise(1e-4, 1e-3, 1e-5, 1e-2).Q()[9:].any()
    walk = eskf.ImuNoise(1e-4, 1e-3, 1e-5, 1e-2, gyro_bias_walk_psd=1e-7, accel_bias_walk_psd=1e-4).Q()
    np.testing.assert_allclose(np.diag(walk)[9:], [1e-14] * 3 + [1e-8] * 3)


@pytest.mark.parametrize("form", list(vision.FixForm))
def test_H_against_finite_differences_of_the_measurement(form):
    C = frames.C_nb_from_euler(0.2, -0.1, 3.1)  # near +-180 deg yaw: no Euler wrap involved
    x = (LAT, LON, H, np.array([20.0, -10.0, 3.0]), C)
    fix = vision.PoseFix(0.0, LAT, LON, H, frames.q_from_C(C), np.eye(6))
    H_matrix = vision.H_matrix(form)
    # 1 m keeps lat/lon rounding (6e-10 m) at 3e-10 relative; the model is linear in position
    eps_all = [1.0] * 3 + [0.1] * 3 + [1e-4] * 3
    for j in range(9):
        eps = eps_all[j]
        d = np.zeros(9)
        d[j] = eps
        nav = [NavState(0.0, s[0], s[1], s[2], s[3], frames.q_from_C(s[4]))
               for s in (perturb(x, d), perturb(x, -d))]
        col = (vision.residual(nav[0], fix, form) - vision.residual(nav[1], fix, form)) / (2 * eps)
        np.testing.assert_allclose(col, H_matrix[:, j], atol=1e-9)
    assert not H_matrix[:, 9:].any()


def test_measurement_residual_has_no_wrap_at_180_degrees():
    C_sins = frames.C_nb_from_euler(0.0, 0.0, math.radians(179.9))
    C_fix = frames.C_nb_from_euler(0.0, 0.0, math.radians(-179.9))
    nav = NavState(0.0, LAT, LON, H, np.zeros(3), frames.q_from_C(C_sins))
    fix = vision.PoseFix(0.0, LAT, LON, H, frames.q_from_C(C_fix), np.eye(6))
    z = vision.residual(nav, fix, vision.FixForm.XYZ_ATT)
    np.testing.assert_allclose(z[3:], [0.0, 0.0, math.radians(-0.2)], atol=1e-12)


def test_R_maps_euler_covariance_to_the_rotation_vector(rng):
    rpy = np.array([0.3, 0.4, 1.0])
    A = rng.normal(size=(6, 6))
    cov = A @ A.T  # full, with position-attitude cross terms
    fix = vision.PoseFix(0.0, LAT, LON, H, np.array([1.0, 0, 0, 0]), cov)
    J = frames.theta_n_from_rpy_jacobian(rpy[1], rpy[2])
    R6 = vision.R_matrix(fix, vision.FixForm.XYZ_ATT, rpy)
    np.testing.assert_allclose(R6[:3, :3], cov[:3, :3])
    np.testing.assert_allclose(R6[3:, 3:], J @ cov[3:, 3:] @ J.T)
    np.testing.assert_allclose(R6[:3, 3:], cov[:3, 3:] @ J.T)
    R5 = vision.R_matrix(fix, vision.FixForm.XY_ATT, rpy)
    np.testing.assert_allclose(R5, R6[np.ix_([0, 1, 3, 4, 5], [0, 1, 3, 4, 5])])
    # a pure yaw variance stays about the vertical
    fix_yaw = vision.PoseFix(0.0, LAT, LON, H, np.array([1.0, 0, 0, 0]), np.diag([1, 1, 1, 0, 0, 1e-4]))
    R_yaw = vision.R_matrix(fix_yaw, vision.FixForm.XYZ_ATT, rpy)
    np.testing.assert_allclose(R_yaw[3:, 3:], np.diag([0, 0, 1e-4]), atol=1e-20)


# -- linear error model against the non-linear mechanisation --------------------------------

def test_linear_model_tracks_the_nonlinear_mechanisation_over_300_s():
    R = 6.4e6
    motion = Motion(Term(LAT, 15.0 / R, ((200.0 / R, 1 / 80.0, 0.0),)),
                    Term(LON, 10.0 / (R * math.cos(LAT)), ((150.0 / R, 1 / 70.0, 1.0),)),
                    Term(H, -1.0, ((5.0, 1 / 60.0, 0.5),)),
                    roll=Term(0.0, 0.0, ((0.2, 0.05, 0.0),)), pitch=Term(0.02, 0.0, ((0.05, 0.03, 0.3),)),
                    yaw=Term(0.5, 0.003, ((0.3, 1 / 80.0, 0.0),)))
    dt = 0.01
    t = np.arange(30001) * dt
    times = t.tolist()
    omega, f = motion.imu_rates(t)
    lla, v, _, C = motion.truth(t)
    # Errors small enough for the model to be linear: the second-order tilt term
    # g |psi|^2 / 2 (psi ~ 1e-3 rad after 300 s of this gyro bias) stays below 1 % of the
    # vertical error, which the other terms drive to tens of metres.
    gyro_bias = np.radians([0.5, -1.0, 0.3]) / 3600.0
    accel_bias = np.array([5e-3, -5e-3, 1e-3])
    omega_biased, f_biased = (omega + gyro_bias).tolist(), (f + accel_bias).tolist()
    omega, f = omega.tolist(), f.tolist()  # Python floats: the scalar path's fast case

    def nav(k):
        return NavState(t[k], *lla[k], v[k], frames.q_from_C(C[k]))

    reference = Strapdown(nav(0))
    perturbed = Strapdown(nav(0))
    perturbed.correct_inplace([-10.0, 8.0, 3.0], [-0.05, 0.1, 0.02], np.radians([-0.01, 0.015, -0.1]),
                              np.zeros(3), np.zeros(3))
    x = np.concatenate([eskf.nav_error(perturbed.state(), nav(0)), gyro_bias, accel_bias])
    reference.push_rates(t[0], *omega[0], *f[0])
    perturbed.push_rates(t[0], *omega_biased[0], *f_biased[0])
    linear, nonlinear = [], []
    for k in range(1, t.size):
        reference.push_rates(times[k], *omega[k], *f[k])
        perturbed.push_rates(times[k], *omega_biased[k], *f_biased[k])
        if k % 10 == 0:  # the filter's covariance interval: 0.1 s
            T, f_n, C_nb = reference.take_interval_means()
            F = eskf.F_matrix(reference.lat, reference.h, (reference.vn, reference.ve, reference.vd),
                              f_n, C_nb)
            x = scipy.linalg.expm(F * T) @ x
            linear.append(x[:9])
            nonlinear.append(eskf.nav_error(perturbed.state(), nav(k)))
    linear, nonlinear = np.array(linear), np.array(nonlinear)
    rms = np.sqrt(np.mean(nonlinear**2, axis=0))
    # floors for columns near zero: 0.05 m, 1e-4 m/s, 1e-6 rad
    floor = np.array([0.05] * 3 + [1e-4] * 3 + [1e-6] * 3)
    worst = np.max(np.abs(linear - nonlinear), axis=0)
    assert np.all(worst <= 0.05 * np.maximum(rms, floor / 0.05)), (worst, rms)
    # the errors grew well beyond their start: the test is not trivially linear
    assert rms[0] > 30.0 and np.abs(nonlinear[-1, 2]) > 10.0


def test_process_noise_is_G_Qc_Gt_for_any_attitude(rng):
    # G maps [gyro white, accel white, gyro-bias drive, accel-bias drive] into the error state:
    # psi gets C_nb w_g, dv gets C_nb w_a; with the same noise on every axis C q I C^T = q I,
    # which is why ImuNoise.Q() needs no attitude.
    noise = eskf.ImuNoise(2e-5, 3e-3, 1e-5, 1e-2, gyro_bias_tau=300.0, accel_bias_tau=100.0)
    qc = np.diag([noise.gyro_noise_psd**2] * 3 + [noise.accel_noise_psd**2] * 3
                 + [2 * noise.gyro_bias_sd**2 / 300.0] * 3 + [2 * noise.accel_bias_sd**2 / 100.0] * 3)
    for _ in range(5):
        C = frames.C_from_rotvec(rng.normal(size=3))
        G = np.zeros((15, 12))
        G[eskf.ATT, 0:3] = C
        G[eskf.VEL, 3:6] = C
        G[eskf.GYRO_BIAS, 6:9] = np.eye(3)
        G[eskf.ACCEL_BIAS, 9:12] = np.eye(3)
        # rounding of C q I C^T: ~1e-16 of the largest variance (9e-6)
        np.testing.assert_allclose(G @ qc @ G.T, noise.Q(), rtol=1e-12, atol=1e-20)
