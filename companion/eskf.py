"""The 15-state SINS error model and the error-state Kalman filter algebra.

Error state, in the paper's order (named slices below)::

    x = [dr_n (3) | dv_n (3) | psi_n (3) | dgyro_bias_b (3) | daccel_bias_b (3)]

Parametrisation (chosen for a landing approach in a local frame, documented in docs/design.md):

* ``dr_n``: SINS minus true position as NED metres at the true point,
  ``[(R_N+h) dlat, (R_E+h) cos(lat) dlon, -dh]``. Metres keep the state well scaled and match
  the photogrammetric fix, which is metric; the curvature terms are kept exactly.
* ``dv_n``: SINS minus true v_eb_n.
* ``psi_n``: attitude error on the navigation side, ``C_nb_sins = exp(skew(psi_n)) C_nb_true``
  (Groves's phi-angle form, eq. 14.47 with the opposite residual sign; Sola's "global" error).
  It is the full misalignment against the true local-level frame, so it compares directly with
  an attitude fix: the residual is ``rotvec(C_nb_sins C_nb_fix^T)``, SINS minus PS as in the paper.
* biases: true minus estimated gyro (rad/s) and accelerometer (m/s^2) biases in body axes,
  random constants by default or first-order Gauss-Markov with a time constant; they enter
  through C_nb as the paper's projection of drifts onto the base axes.

With measured ``omega_hat = omega + dgyro_bias + w_g`` and ``f_hat = f + daccel_bias + w_a``
the linearised dynamics are (derived in docs/design.md; Groves eqs. 14.48-14.69 rewritten for
metres)::

    d(dr)/dt  = dv + F_rr dr
    d(dv)/dt  = -[f_n x] psi + C_nb daccel + [v x] d(2 omega_ie + omega_en)
                - [(2 omega_ie + omega_en) x] dv + dg
    d(psi)/dt = -[omega_in x] psi - d(omega_in) + C_nb dgyro

Discretisation is Van Loan's (exact for a constant F over the interval; Van Loan 1978), summed
as series (:func:`van_loan`).
"""

import dataclasses
import functools
import math

import numpy as np
from scipy.special import chdtri

from companion import earth, frames, kernels
from companion.reasons import Reason

POS = slice(0, 3)
VEL = slice(3, 6)
ATT = slice(6, 9)
GYRO_BIAS = slice(9, 12)
ACCEL_BIAS = slice(12, 15)
N_STATES = 15


@dataclasses.dataclass(frozen=True, slots=True)
class ImuNoise:
    """The filter's belief about the IMU.

    gyro_noise_psd: rad/s/sqrt(Hz) (angle random walk, rad/sqrt(s)); accel_noise_psd:
    m/s^2/sqrt(Hz) (velocity random walk). gyro_bias_sd, accel_bias_sd: one-sigma bias
    (rad/s, m/s^2), the initial uncertainty and, for Gauss-Markov biases, the steady state.
    gyro_bias_tau, accel_bias_tau: Gauss-Markov time constants (s); None for random constants
    (or random walks). gyro_bias_walk_psd (rad/s/sqrt(s)), accel_bias_walk_psd
    (m/s^2/sqrt(s)): random-walk drive of biases without a time constant (0: constant).
    """

    gyro_noise_psd: float
    accel_noise_psd: float
    gyro_bias_sd: float
    accel_bias_sd: float
    gyro_bias_tau: float | None = None
    accel_bias_tau: float | None = None
    gyro_bias_walk_psd: float = 0.0
    accel_bias_walk_psd: float = 0.0

    def Q(self):
        """Continuous process-noise PSD on the error state, (15, 15) diagonal.

        The sensor noises are the same on every axis, so their projection through C_nb,
        ``C_nb (q I) C_nb^T = q I``, does not depend on the attitude: Q is constant.
        """
        q = np.zeros(N_STATES)
        q[ATT] = self.gyro_noise_psd**2
        q[VEL] = self.accel_noise_psd**2
        q[GYRO_BIAS] = (2.0 * self.gyro_bias_sd**2 / self.gyro_bias_tau
                        if self.gyro_bias_tau is not None else self.gyro_bias_walk_psd**2)
        q[ACCEL_BIAS] = (2.0 * self.accel_bias_sd**2 / self.accel_bias_tau
                         if self.accel_bias_tau is not None else self.accel_bias_walk_psd**2)
        return np.diag(q)

    def Q_diagonal(self):
        """The diagonal of :meth:`Q`, (15,)."""
        return np.diagonal(self.Q()).copy()


@dataclasses.dataclass(frozen=True, slots=True)
class CorrectionResult:
    """Outcome of one measurement update.

    accepted: the fix was applied; nis: normalised innovation squared (nan when not computed);
    dof: number of measurement rows; reason: :class:`Reason` (``accepted`` or why not).
    """

    t: float
    accepted: bool
    nis: float
    dof: int
    reason: Reason


def F_matrix(lat, h, v_eb_n, f_ib_n, C_nb, gyro_bias_tau=None, accel_bias_tau=None):
    """Continuous error-model matrix F (15, 15) at a navigation state.

    lat rad, h m (ellipsoidal), v_eb_n (3,) m/s, f_ib_n (3,) m/s^2 specific force in n,
    C_nb (3, 3); optional Gauss-Markov time constants (s) of the bias states.
    Written element by element in floats and placed with one indexed assignment (it is built
    at every covariance step; per-slice numpy assignments made it ~45 us, this ~8 us). The
    radii, their latitude derivatives and the gravity derivatives are those of
    :func:`companion.earth.radii`, :func:`~companion.earth.radii_lat_derivatives` and
    :func:`~companion.earth.gravity_n_derivatives`, inlined in float math (the tests hold
    them to earth's).
    """
    vn, ve, vd = map(float, v_eb_n)
    fn, fe, fd = np.asarray(f_ib_n, dtype=float).tolist()
    sl, cl = math.sin(lat), math.cos(lat)
    s2 = sl * sl
    d = 1.0 - _E2 * s2
    root = math.sqrt(d)
    R_E = _A / root
    R_N = R_E * (1.0 - _E2) / d
    dR_E = R_E * _E2 * sl * cl / d
    dR_N = 3.0 * R_N * _E2 * sl * cl / d
    rn, re = R_N + h, R_E + h
    tl = sl / cl
    W = _OMEGA
    # frame rates: omega_ie_n, omega_en_n (Groves eqs. 2.123, 5.44)
    ie_n, ie_d = W * cl, -W * sl
    en_n, en_e, en_d = ve / re, -vn / rn, -ve * tl / re
    # d(omega_ie)/dlat and d(omega_en)/d(lat, h), chained to dr: dlat = dr_N / rn, dh = -dr_D
    die_n, die_d = -W * sl, -W * cl
    re2, rn2 = re * re, rn * rn
    den_n, den_e, den_d = -ve * dR_E / re2, vn * dR_N / rn2, -ve / (cl * cl * re) + ve * tl * dR_E / re2
    in_dN_n, in_dN_e, in_dN_d = (die_n + den_n) / rn, den_e / rn, (die_d + den_d) / rn
    in_dD_n, in_dD_e, in_dD_d = ve / re2, -vn / rn2, -ve * tl / re2  # -d(omega_en)/dh
    cor_n, cor_e, cor_d = in_dN_n + die_n / rn, in_dN_e, in_dN_d + die_d / rn
    # normal gravity's derivatives (Groves eqs. 2.134, 2.139, 2.140 differentiated)
    g0 = _G_EQUATOR * (1.0 + _K_SOMIGLIANA * s2) / root
    dg0 = _G_EQUATOR * sl * cl * (2.0 * _K_SOMIGLIANA / root + (1.0 + _K_SOMIGLIANA * s2) * _E2 / (root * d))
    height_coef = _TWO_OVER_A * (_ONE_F_M - _TWO_F * s2)
    height = 1.0 - height_coef * h + _THREE_OVER_A2 * h * h
    dgd_dlat = dg0 * height + g0 * (8.0 / _A * earth.F_FLATTENING * sl * cl * h)
    dgn_dlat = -8.08e-9 * h * 2.0 * (cl * cl - s2)
    dgn_dh = -8.08e-9 * 2.0 * sl * cl
    dgd_dh = g0 * (2.0 * _THREE_OVER_A2 * h - height_coef)
    cn, ce, cd = 2.0 * ie_n + en_n, en_e, 2.0 * ie_d + en_d
    wn, we, wd = ie_n + en_n, en_e, ie_d + en_d
    values = [
        # position rows: exact first-order rates of the curvilinear errors expressed in metres
        -vd / rn, vn / rn, 1.0,
        ve * (tl - dR_E / re) / rn, vn * dR_E / (rn * re) - vd / re - vn * tl / rn, ve / re, 1.0,
        1.0,
        # velocity rows, column dr_N: v x d(2 omega_ie + omega_en) + dg
        ve * cor_d - vd * cor_e + dgn_dlat / rn, vd * cor_n - vn * cor_d,
        vn * cor_e - ve * cor_n + dgd_dlat / rn,
        # column dr_D: v x d(omega_en)/dh (sign folded into in_dD) - dg/dh
        ve * in_dD_d - vd * in_dD_e - dgn_dh, vd * in_dD_n - vn * in_dD_d,
        vn * in_dD_e - ve * in_dD_n - dgd_dh,
        # dv columns: -skew(2 omega_ie + omega_en) + v x d(omega_en)/dv, with
        # d(omega_en)/dvN = (0, -1/rn, 0) and d(omega_en)/dvE = (1/re, 0, -tl/re)
        vd / rn, cd - ve * tl / re, -ce,
        -cd, vd / re + vn * tl / re, cn,
        ce - vn / rn, -cn - ve / re,
        # psi columns: -skew(f_ib_n)
        fd, -fe, -fd, fn, fe, -fn,
        # attitude rows: -d(omega_in) (position and velocity columns), -omega_in x psi
        -in_dN_n, -in_dD_n, -1.0 / re, wd, -we,
        -in_dN_e, -in_dD_e, 1.0 / rn, -wd, wn,
        -in_dN_d, -in_dD_d, tl / re, we, -wn,
    ]
    values += np.asarray(C_nb, dtype=float).ravel().tolist() * 2  # the accel and gyro bias columns
    F = np.zeros(N_STATES * N_STATES)
    F[_F_INDEX] = values
    F = F.reshape(N_STATES, N_STATES)
    if gyro_bias_tau is not None:
        F[GYRO_BIAS, GYRO_BIAS] = -np.eye(3) / gyro_bias_tau
    if accel_bias_tau is not None:
        F[ACCEL_BIAS, ACCEL_BIAS] = -np.eye(3) / accel_bias_tau
    return F


# (row, column) of the values of F_matrix, in its order
_F_ENTRIES = (
    [(0, 0), (0, 2), (0, 3), (1, 0), (1, 1), (1, 2), (1, 4), (2, 5),
     (3, 0), (4, 0), (5, 0), (3, 2), (4, 2), (5, 2),
     (3, 3), (3, 4), (3, 5), (4, 3), (4, 4), (4, 5), (5, 3), (5, 4),
     (3, 7), (3, 8), (4, 6), (4, 8), (5, 6), (5, 7),
     (6, 0), (6, 2), (6, 4), (6, 7), (6, 8),
     (7, 0), (7, 2), (7, 3), (7, 6), (7, 8),
     (8, 0), (8, 2), (8, 4), (8, 6), (8, 7)]
    + [(3 + i, 12 + j) for i in range(3) for j in range(3)]
    + [(6 + i, 9 + j) for i in range(3) for j in range(3)])
_F_INDEX = np.array([r * N_STATES + c for r, c in _F_ENTRIES])
_A, _E2, _OMEGA = earth.A, earth.E2, earth.OMEGA_IE
_G_EQUATOR, _K_SOMIGLIANA = earth.G_EQUATOR, earth._K_SOMIGLIANA
_TWO_OVER_A, _THREE_OVER_A2 = 2.0 / earth.A, 3.0 / earth.A**2
_ONE_F_M, _TWO_F = 1.0 + earth.F_FLATTENING + earth._M, 2.0 * earth.F_FLATTENING


# Van Loan by truncated series: at least this many terms (the error-model F at 0.1 s needs
# six: its powers fall from 1.6e-3 at the third to 1e-8, 1e-12 and 8e-18 at the sixth), at
# most _VL_MAX_TERMS (|A|_1 <= 2 meets the bound by the 25th whatever F is)
_VL_MIN_TERMS = 6  # the unrolled powers of van_loan
_VL_MAX_TERMS = 30
_VL_TOL = 2.0**-52
_add, _max = np.add.reduce, np.maximum.reduce


def van_loan(F, Q, T):
    """Discretise dx/dt = F x + w, E[w w^T] = Q delta(t), over T seconds: Van Loan's integrals
    ``Phi = exp(F T)`` and ``Qd = int_0^T exp(F s) Q exp(F s)^T ds`` (Van Loan 1978).

    With h = T / 2^s chosen so that ``a = |F h|_1 <= 2`` and ``A = F h``, ``exp(A x)`` for x in
    [0, 1] is its Taylor polynomial of degree K, ``Phi_K(x) = sum_{k<=K} A^k x^k / k!``, and
    ``Qd(h) = h int_0^1 Phi_K(x) Q Phi_K(x)^T dx`` is summed by Gauss-Legendre quadrature on
    K + 1 nodes, which is exact for that degree-2K polynomial (and symmetric positive
    semi-definite by construction). Then doubled s times with
    ``Qd(2h) = Phi(h) Qd(h) Phi(h)^T + Qd(h)``, ``Phi(2h) = Phi(h)^2``.

    Truncation: the remainder ``E = sum_{k>K} A^k / k!`` obeys, in the 1-norm,
    ``|E| <= |A^K| / K! * sum_{j>=1} (a / (K+1))^j = |A^K| / K! * r / (1 - r)``, r = a / (K+1);
    K grows from six until that bound is at most 2^-52 (|Phi| >= 1: below its rounding).
    (The 1-norm here is that of A^T, i.e. the infinity norm of A; any submultiplicative norm
    gives the bound.)
    The error of Qd(h) is then at most ``h |Q| (2 |E| e^a + |E|^2)``, about 1e-15 of h |Q|.
    The error-model F is nearly nilpotent (bias -> attitude -> velocity -> position): at
    T = 0.1 s, a ~ 1, the bound is 1.4e-18 at K = 6: six 15 x 15 products, where the term by
    term Van Loan series took ~95 us and scipy.linalg.expm of the 30 x 30 block 0.3-0.5 ms.
    F: (n, n); Q: (n, n), or its diagonal (n,) when it is diagonal (ImuNoise.Q_diagonal).
    Returns (Phi, Qd), both (n, n), Qd symmetric.
    """
    n = F.shape[0]
    # the transposes B = A^T are summed, so that the nodes' matrices come out stacked for one
    # product (below); |B|_1 = |A|_inf, the norm the bound is taken in. (The reductions are
    # the ufuncs' own: ndarray.sum and .max go through Python-level wrappers.)
    norm = float(_max(_add(np.abs(F), axis=1))) * T
    squarings = math.ceil(math.log2(norm / 2.0)) if norm > 2.0 else 0
    h = T / 2.0**squarings
    a = norm / 2.0**squarings
    powers = np.empty((_VL_MAX_TERMS + 1, n, n))
    powers[0] = _identity(n)
    B = np.multiply(F.T, h, out=powers[1])
    B2 = np.matmul(B, B, out=powers[2])
    # B^3, B^4 and B^5, B^6 two at a time (fewer numpy calls: the covariance step runs between
    # samples, with numpy's code out of the caches)
    np.matmul(B2, powers[1:3], out=powers[3:5])
    np.matmul(B2, powers[3:5], out=powers[5:7])
    K = _VL_MIN_TERMS
    # a finite F meets the bound by K = 25 (|A|_1 <= 2); a NaN in F stops at the last term
    while K < _VL_MAX_TERMS:
        r = a / (K + 1)
        if float(_max(_add(np.abs(powers[K]), axis=0))) / math.factorial(K) * r / (1.0 - r) <= _VL_TOL:
            break
        np.matmul(B, powers[K], out=powers[K + 1])
        K += 1
    m = K + 1
    # rows 0..K: M_j = sqrt(w_j) Phi_K(x_j)^T at the nodes; row K + 1: Phi_K(1)^T
    rows = _van_loan_coefficients(K) @ powers[:m].reshape(m, n * n)
    Phi = rows[m].reshape(n, n).T
    M = rows[:m].reshape(m, n, n)
    # Qd(h) = h sum_j w_j Phi_K(x_j) Q Phi_K(x_j)^T = sum_j M_j^T (Q h) M_j
    if Q.ndim == 1:
        # = Y^T Y with Y the M_j's rows scaled by sqrt(q h), stacked: symmetric as computed
        Y = (M * np.sqrt(Q * h)[:, None]).reshape(m * n, n)
        Qd = Y.T @ Y
    else:
        Qd = M.reshape(m * n, n).T @ ((Q * h) @ M).reshape(m * n, n)
        Qd = 0.5 * (Qd + Qd.T)
    for _ in range(squarings):
        Qd = Phi @ Qd @ Phi.T + Qd
        Phi = Phi @ Phi
    if squarings:
        Qd = 0.5 * (Qd + Qd.T)
    return Phi, Qd


@functools.cache
def _identity(n):
    identity = np.eye(n)
    identity.flags.writeable = False
    return identity


@functools.cache
def _van_loan_coefficients(K):
    """(K + 2, K + 1): row j < K + 1 is sqrt(w_j) x_j^k / k! at the Gauss-Legendre nodes x_j on
    [0, 1] (weights w_j summing to 1); the last row is 1 / k! (x = 1)."""
    t, w = np.polynomial.legendre.leggauss(K + 1)
    x = np.append(0.5 * (t + 1.0), 1.0)
    scale = np.append(np.sqrt(0.5 * w), 1.0)
    k = np.arange(K + 1)
    coefficients = scale[:, None] * x[:, None] ** k / np.array([float(math.factorial(i)) for i in k])
    coefficients.flags.writeable = False
    return coefficients


def propagate(P, Phi, Qd):
    """Covariance prediction ``Phi P Phi^T + Qd``, symmetrised. All (n, n); returns a new array."""
    P = Phi @ P @ Phi.T + Qd
    return 0.5 * (P + P.T)


def pose_covariance(P, pitch, yaw, pos_floor_var):
    """The covariances the vision messages carry, from the filter's P (15, 15): the upper
    triangle (21,), row-major (MAVLink's layout), of the 6 x 6 covariance of (position m,
    roll, pitch, yaw rad), with pos_floor_var m^2 added to the position variances; and the
    velocity block (9,) row-major, (m/s)^2.

    The attitude error psi_n is mapped to roll/pitch/yaw by the inverse Euler Jacobian J at
    (pitch, yaw) rad (frames.rpy_from_theta_n_jacobian's, written here: the tests hold them
    equal): ``T P_pa T^T`` with ``T = blockdiag(I, J)``. Scalar float code, compiled by
    :func:`pose_covariance_kernel` (the output instant's numpy calls, 30 times a second, had
    cost more than their own ~10 us: evicted from the caches, the rest ran slower)."""
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    T = np.zeros((6, 6))
    T[0, 0] = T[1, 1] = T[2, 2] = T[5, 5] = 1.0
    T[3, 3], T[3, 4] = cy / cp, sy / cp
    T[4, 3], T[4, 4] = -sy, cy
    T[5, 3], T[5, 4] = sp * cy / cp, sp * sy / cp
    rows = (0, 1, 2, 6, 7, 8)  # position and attitude
    TA = np.empty((6, 6))
    for i in range(6):
        for j in range(6):
            total = 0.0
            for k in range(6):
                total += T[i, k] * P[rows[k], rows[j]]
            TA[i, j] = total
    C = np.empty((6, 6))
    for i in range(6):
        for j in range(6):
            total = 0.0
            for k in range(6):
                total += TA[i, k] * T[j, k]
            C[i, j] = total
    for i in range(3):
        C[i, i] += pos_floor_var
    cov21 = (C[0, 0], C[0, 1], C[0, 2], C[0, 3], C[0, 4], C[0, 5], C[1, 1], C[1, 2], C[1, 3], C[1, 4],
             C[1, 5], C[2, 2], C[2, 3], C[2, 4], C[2, 5], C[3, 3], C[3, 4], C[3, 5], C[4, 4], C[4, 5],
             C[5, 5])
    cov9 = (P[3, 3], P[3, 4], P[3, 5], P[4, 3], P[4, 4], P[4, 5], P[5, 3], P[5, 4], P[5, 5])
    return cov21, cov9


def _pose_covariance_signature(numba):
    f64, tup = numba.float64, numba.types.UniTuple
    return numba.types.Tuple((tup(f64, 21), tup(f64, 9)))(f64[:, :], f64, f64, f64)


@functools.cache
def pose_covariance_kernel():
    """:func:`pose_covariance` compiled (:mod:`companion.kernels`)."""
    return kernels.compiled(pose_covariance, _pose_covariance_signature)


def chi2_gate(probability, dof):
    """NIS threshold: the chi-square quantile of the gate probability for dof measurement rows.
    (scipy.special's inverse survival function: importing scipy.stats for chi2.ppf took 0.7-1.3 s,
    which, done lazily at the first alignment, stalled the daemon's loop and lost IMU messages.)"""
    return float(chdtri(dof, 1.0 - probability))


def correct(P, z, H, R, gate=math.inf, t=math.nan):
    """Kalman measurement update in Joseph form with an innovation gate.

    P (n, n), innovation z (m,) (measured minus predicted, with the error state at zero before
    the update), H (m, n), R (m, m), gate: NIS threshold. Returns (dx (n,), P_new (n, n),
    CorrectionResult). A gated or ill-conditioned fix returns dx = 0 and P unchanged.
    """
    m, n = H.shape
    PHt = P @ H.T
    S = H @ PHt + R
    try:
        sol = np.linalg.solve(S, np.concatenate((z[:, None], PHt.T), axis=1))
    except np.linalg.LinAlgError:
        return np.zeros(P.shape[0]), P, CorrectionResult(t, False, math.nan, m, Reason.NUMERICAL_FAULT)
    nis = float(z @ sol[:, 0])
    if not math.isfinite(nis) or nis < 0.0:
        return np.zeros(P.shape[0]), P, CorrectionResult(t, False, nis, m, Reason.NUMERICAL_FAULT)
    if nis > gate:
        return np.zeros(P.shape[0]), P, CorrectionResult(t, False, nis, m, Reason.GATED)
    K = sol[:, 1:].T
    dx = K @ z
    I_KH = _identity(n) - K @ H
    P_new = I_KH @ P @ I_KH.T + K @ R @ K.T
    return dx, 0.5 * (P_new + P_new.T), CorrectionResult(t, True, nis, m, Reason.ACCEPTED)


def nav_error(est, truth):
    """Navigation part of the error state, estimate minus truth: (9,) [dr_n m, dv_n m/s, psi_n rad].

    est, truth: :class:`companion.strapdown.NavState`.
    """
    dr = earth.curvilinear_ned_difference((est.lat, est.lon, est.h), (truth.lat, truth.lon, truth.h))
    psi = frames.rotvec_from_C(est.C_nb @ truth.C_nb.T)
    return np.concatenate([dr, est.v_eb_n - truth.v_eb_n, psi])
