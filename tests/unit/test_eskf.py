"""The error model and the Kalman algebra: closed forms, finite differences, linear vs non-linear."""

import math

import numpy as np
import pytest
import scipy.linalg

from companion import earth, eskf, frames, mavlink_io, vision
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


# -- the discretisation and F against independent formulations ------------------------------

def van_loan_expm(F, Q, T):
    """Van Loan's block exponential by scipy.linalg.expm (the reference): Phi and Qd (n, n)."""
    n = F.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n], M[:n, n:], M[n:, n:] = -F, Q, F.T
    E = scipy.linalg.expm(M * T)
    Phi = E[n:, n:].T
    return Phi, Phi @ E[:n, n:]


def approach_F(rng, f_scale=1.0, **taus):
    """The error model on a landing approach: 20-60 m/s, ~1 g specific force (times f_scale)."""
    C = frames.C_from_rotvec(rng.normal(size=3) * 0.3)
    v = rng.normal(0.0, 20.0, 3) + [40.0, 0.0, 2.0]
    f_n = (np.array([0.0, 0.0, -9.8]) + rng.normal(0.0, 2.0, 3)) * f_scale
    return eskf.F_matrix(LAT, H, v, f_n, C, **taus)


@pytest.mark.parametrize("case", ["constant biases", "Gauss-Markov 0.5 s", "4 g, squared"])
def test_van_loan_against_the_block_exponential(rng, case):
    noise = eskf.ImuNoise(math.radians(0.2) / 60, 0.002, math.radians(20.0) / 3600, 0.02,
                          **({"gyro_bias_tau": 0.5, "accel_bias_tau": 0.5}
                             if case == "Gauss-Markov 0.5 s" else {}))
    F = approach_F(rng, 4.0 if case == "4 g, squared" else 1.0,
                   gyro_bias_tau=noise.gyro_bias_tau, accel_bias_tau=noise.accel_bias_tau)
    if case == "4 g, squared":
        assert np.abs(F).sum(axis=1).max() * 0.1 > 2.0  # the scaling and squaring path
    Q = noise.Q()
    Phi, Qd = eskf.van_loan(F, noise.Q_diagonal(), 0.1)
    Phi_ref, Qd_ref = van_loan_expm(F, Q, 0.1)
    # The truncation bound (2^-52 of |Phi| >= 1, see van_loan) sits below the rounding of both
    # computations: expm's Pade approximant and ours each carry ~1e-16 of |Phi|_1 ~ 2 (which
    # holds the specific force x 0.1 s); 1e-14 of it is ~50 roundings. Qd's entries span ten
    # decades (velocity ~5e-8, gyro-bias-driven position terms ~1e-18): each is held to 1e-9
    # of itself or 1e-13 of the largest, both far below what a 1 % covariance error would be.
    np.testing.assert_allclose(Phi, Phi_ref, rtol=0, atol=1e-14 * np.abs(Phi_ref).max())
    np.testing.assert_allclose(Qd, Qd_ref, rtol=1e-9, atol=1e-13 * np.abs(Qd_ref).max())
    assert np.array_equal(Qd, Qd.T)
    # the same with Q given whole
    Phi2, Qd2 = eskf.van_loan(F, Q, 0.1)
    np.testing.assert_allclose(Phi2, Phi, rtol=0, atol=1e-16)
    np.testing.assert_allclose(Qd2, Qd, rtol=1e-12, atol=1e-16 * np.abs(Qd).max())


def test_van_loan_stopped_before_its_bound_fails_the_comparison(rng, monkeypatch):
    # Gauss-Markov biases of 0.5 s put -0.2 on the diagonal of F T: the series needs terms past
    # the sixth, and only the bound adds them. Without it (any sum passes) the comparison with
    # the block exponential above fails.
    monkeypatch.setattr(eskf, "_VL_TOL", math.inf)
    with pytest.raises(AssertionError):
        test_van_loan_against_the_block_exponential(rng, "Gauss-Markov 0.5 s")


def test_van_loan_of_a_non_finite_F_ends_with_nan():
    F = np.zeros((15, 15))
    F[3, 7] = math.nan
    Phi, Qd = eskf.van_loan(F, np.ones(15), 0.1)  # the series stops at its last term
    assert np.isnan(Phi).any() and np.isnan(Qd).any()


def F_reference(lat, h, v_eb_n, f_ib_n, C_nb):
    """F (15, 15) written with earth's array functions and block slices (the former F_matrix)."""
    vn, ve, vd = v_eb_n
    fn, fe, fd = f_ib_n
    R_N, R_E = earth.radii(lat)
    dR_N, dR_E = earth.radii_lat_derivatives(lat)
    rn, re = R_N + h, R_E + h
    tl = math.tan(lat)
    W = earth.OMEGA_IE
    ie_n, ie_d = W * math.cos(lat), -W * math.sin(lat)
    en_n, en_e, en_d = ve / re, -vn / rn, -ve * tl / re
    die_n, die_d = -W * math.sin(lat), -W * math.cos(lat)
    den_lat = np.array([-ve * dR_E / re**2, vn * dR_N / rn**2,
                        -ve / (math.cos(lat) ** 2 * re) + ve * tl * dR_E / re**2])
    in_dN = (np.array([die_n, 0.0, die_d]) + den_lat) / rn
    in_dD = np.array([ve / re**2, -vn / rn**2, -ve * tl / re**2])
    cor_dN = in_dN + np.array([die_n, 0.0, die_d]) / rn
    dg_dlat, dg_dh = earth.gravity_n_derivatives(lat, h)
    v = np.array([vn, ve, vd])
    F = np.zeros((15, 15))
    F[0, 0], F[0, 2] = -vd / rn, vn / rn
    F[1, 0] = ve * (tl - dR_E / re) / rn
    F[1, 1] = vn * dR_E / (rn * re) - vd / re - vn * tl / rn
    F[1, 2] = ve / re
    F[0:3, 3:6] = np.eye(3)
    F[3:6, 0] = np.cross(v, cor_dN) + dg_dlat / rn
    F[3:6, 2] = np.cross(v, in_dD) - dg_dh
    F[3:6, 3:6] = (-frames.skew([2 * ie_n + en_n, en_e, 2 * ie_d + en_d])
                   + np.column_stack([np.cross(v, [0.0, -1.0 / rn, 0.0]),
                                      np.cross(v, [1.0 / re, 0.0, -tl / re]), np.zeros(3)]))
    F[3:6, 6:9] = -frames.skew(f_ib_n)
    F[3:6, 12:15] = C_nb
    F[6:9, 0], F[6:9, 2] = -in_dN, -in_dD
    F[6, 4], F[7, 3], F[8, 4] = -1.0 / re, 1.0 / rn, tl / re
    F[6:9, 6:9] = -frames.skew([ie_n + en_n, en_e, ie_d + en_d])
    F[6:9, 9:12] = C_nb
    return F


def test_F_matrix_matches_its_array_reference(rng):
    for _ in range(50):
        lat, h = rng.uniform(-1.4, 1.4), rng.uniform(-100.0, 3000.0)
        v, f = rng.normal(0.0, 30.0, 3), rng.normal(0.0, 5.0, 3)
        C = frames.C_from_rotvec(rng.normal(size=3))
        F, F_ref = eskf.F_matrix(lat, h, v, f, C), F_reference(lat, h, v, f, C)
        assert np.array_equal(F != 0.0, F_ref != 0.0)
        # the same terms in a different order of rounding: 1e-12 of each (the curvature
        # derivatives, ~1e-14 of their terms, are the least precise)
        np.testing.assert_allclose(F, F_ref, rtol=1e-12, atol=0.0)


def test_residual_matches_the_dcm_formulation(rng):
    # vision.residual is float math on the quaternions; the reference is the definition:
    # earth's curvilinear difference and rotvec(C_nb_sins C_nb_fix^T)
    for k in range(200):
        lat, lon, h = rng.uniform(-1.4, 1.4), rng.uniform(-3.1, 3.1), rng.uniform(-100.0, 3000.0)
        q = frames.q_from_C(frames.C_from_rotvec(rng.normal(size=3)))
        dq = frames.q_from_rotvec(rng.normal(size=3) * 10.0 ** rng.uniform(-9.0, 0.4))
        q_fix = frames.q_multiply(dq, q) * (-1.0 if k % 2 else 1.0)  # either sign, same rotation
        nav = NavState(0.0, lat + rng.normal() * 1e-5, lon + rng.normal() * 1e-5, h + rng.normal(),
                       np.zeros(3), q)
        fix = vision.PoseFix(0.0, lat, lon, h, q_fix, np.eye(6))
        dr = earth.curvilinear_ned_difference((nav.lat, nav.lon, nav.h), (lat, lon, h))
        dpsi = frames.rotvec_from_C(nav.C_nb @ frames.C_from_q(q_fix).T)
        for form, rows in ((vision.FixForm.XYZ_ATT, [0, 1, 2]), (vision.FixForm.XY_ATT, [0, 1])):
            z = vision.residual(nav, fix, form)
            # metres to 1e-15 of themselves (radii by another grouping of the same terms);
            # angles to 4 ulp of pi, the DCM path's own rounding
            np.testing.assert_allclose(z[:-3], dr[rows], rtol=1e-14, atol=1e-12)
            np.testing.assert_allclose(z[-3:], dpsi, rtol=0.0, atol=2e-15)


# -- the output's covariances ----------------------------------------------------------------

def _random_P(rng):
    A = rng.normal(size=(15, 15)) * rng.uniform(0.01, 10.0, 15)
    return A @ A.T


def test_pose_covariance_is_the_rpy_mapping_of_P_with_the_floor(rng):
    for _ in range(50):
        P = _random_P(rng)
        pitch, yaw = rng.uniform(-1.4, 1.4), rng.uniform(-math.pi, math.pi)
        cov21, cov9 = eskf.pose_covariance(P, pitch, yaw, 0.04)
        T = np.eye(6)
        T[3:, 3:] = frames.rpy_from_theta_n_jacobian(pitch, yaw)
        rows = [0, 1, 2, 6, 7, 8]
        expected = T @ P[np.ix_(rows, rows)] @ T.T + np.diag([0.04] * 3 + [0.0] * 3)
        # the same sums in another order (BLAS): rounding, ~1e-15 of the largest element
        scale = np.abs(expected).max()
        np.testing.assert_allclose(mavlink_io.covariance_from_upper_triangle(cov21), expected,
                                   rtol=0, atol=1e-13 * scale)
        assert cov9 == tuple(P[3:6, 3:6].ravel())


def test_the_compiled_pose_covariance_gives_the_interpreters_floats_bit_for_bit(rng):
    # as the mechanisation (companion.kernels): equal, not close
    numba = pytest.importorskip("numba")
    kernel = eskf.pose_covariance_kernel()
    assert isinstance(kernel, numba.core.registry.CPUDispatcher)
    for _ in range(300):
        P = _random_P(rng)
        args = (P, rng.uniform(-1.5, 1.5), rng.uniform(-math.pi, math.pi), rng.uniform(0.0, 1.0))
        assert kernel(*args) == eskf.pose_covariance(*args)
