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
import math

import numpy as np
from scipy.special import chdtri

from companion import earth, frames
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
    Written element by element in floats: it is built at every covariance step.
    """
    vn, ve, vd = (float(c) for c in v_eb_n)
    fn, fe, fd = (float(c) for c in f_ib_n)
    R_N, R_E = earth.radii(lat)
    dR_N, dR_E = earth.radii_lat_derivatives(lat)
    rn, re = R_N + h, R_E + h
    sl, cl = math.sin(lat), math.cos(lat)
    tl = sl / cl
    W = earth.OMEGA_IE
    # frame rates: omega_ie_n, omega_en_n (Groves eqs. 2.123, 5.44)
    ie_n, ie_d = W * cl, -W * sl
    en_n, en_e, en_d = ve / re, -vn / rn, -ve * tl / re
    # d(omega_ie)/dlat and d(omega_en)/d(lat, h), chained to dr: dlat = dr_N / rn, dh = -dr_D
    die_n, die_d = -W * sl, -W * cl
    den_lat = (-ve * dR_E / re**2, vn * dR_N / rn**2, -ve / (cl * cl * re) + ve * tl * dR_E / re**2)
    in_dN = ((die_n + den_lat[0]) / rn, den_lat[1] / rn, (die_d + den_lat[2]) / rn)
    in_dD = (ve / re**2, -vn / rn**2, -ve * tl / re**2)  # -d(omega_en)/dh
    cor_dN = (in_dN[0] + die_n / rn, in_dN[1], in_dN[2] + die_d / rn)
    dg_dlat, dg_dh = earth.gravity_n_derivatives(lat, h)
    v = (vn, ve, vd)

    F = np.zeros((N_STATES, N_STATES))
    # position rows: exact first-order rates of the curvilinear errors expressed in metres
    F[0, 0] = -vd / rn
    F[0, 2] = vn / rn
    F[1, 0] = ve * (tl - dR_E / re) / rn
    F[1, 1] = vn * dR_E / (rn * re) - vd / re - vn * tl / rn
    F[1, 2] = ve / re
    F[0, 3] = F[1, 4] = F[2, 5] = 1.0
    # velocity rows: v x d(2 omega_ie + omega_en) + dg, Coriolis, specific force, accel bias
    F[3:6, 0] = _cross(v, cor_dN) + dg_dlat / rn
    F[3:6, 2] = _cross(v, in_dD) - dg_dh
    cn, ce, cd = 2.0 * ie_n + en_n, en_e, 2.0 * ie_d + en_d
    # -skew(2 omega_ie + omega_en) + v x d(omega_en)/dv, with
    # d(omega_en)/dvN = (0, -1/rn, 0) and d(omega_en)/dvE = (1/re, 0, -tl/re)
    F[3:6, 3:6] = ((0.0, cd, -ce), (-cd, 0.0, cn), (ce, -cn, 0.0))
    F[3:6, 3] += _cross(v, (0.0, -1.0 / rn, 0.0))
    F[3:6, 4] += _cross(v, (1.0 / re, 0.0, -tl / re))
    F[3:6, 6:9] = ((0.0, fd, -fe), (-fd, 0.0, fn), (fe, -fn, 0.0))
    F[3:6, 12:15] = C_nb
    # attitude rows: -d(omega_in), -omega_in x psi, gyro bias
    F[6:9, 0] = (-in_dN[0], -in_dN[1], -in_dN[2])
    F[6:9, 2] = (-in_dD[0], -in_dD[1], -in_dD[2])
    F[6, 4] = -1.0 / re
    F[7, 3] = 1.0 / rn
    F[8, 4] = tl / re
    wn, we, wd = ie_n + en_n, en_e, ie_d + en_d
    F[6:9, 6:9] = ((0.0, wd, -we), (-wd, 0.0, wn), (we, -wn, 0.0))
    F[6:9, 9:12] = C_nb
    if gyro_bias_tau is not None:
        F[GYRO_BIAS, GYRO_BIAS] = -np.eye(3) / gyro_bias_tau
    if accel_bias_tau is not None:
        F[ACCEL_BIAS, ACCEL_BIAS] = -np.eye(3) / accel_bias_tau
    return F


def _cross(a, b):
    """a x b for 3-tuples of floats, as a (3,) array."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def van_loan(F, Q, T):
    """Discretise dx/dt = F x + w, E[w w^T] = Q delta(t), over T seconds: Van Loan's integrals
    ``Phi = exp(F T)`` and ``Qd = int_0^T exp(F s) Q exp(F s)^T ds``.

    Both are summed as their Taylor series, ``Phi = sum (F h)^k / k!`` and
    ``Qd = sum h^(k+1) / (k+1)! L^k(Q)`` with ``L(X) = F X + X F^T``, over h = T / 2^s chosen so
    that ``|F h|_1 <= 2``, until the terms fall below 1e-17 of the sums; then doubled s times
    with ``Qd(2h) = Phi(h) Qd(h) Phi(h)^T + Qd(h)``, ``Phi(2h) = Phi(h)^2``. The error-model F is
    nearly nilpotent (bias -> attitude -> velocity -> position): at T = 0.1 s the terms fall by
    ~1e-5 per order after the third and the sum ends at the sixth, a dozen 15 x 15 products,
    where scipy.linalg.expm on the 30 x 30 block matrix costs 0.3-0.5 ms (measured here).
    F, Q: (n, n). Returns (Phi, Qd), both (n, n), Qd symmetric.
    """
    norm = float(np.abs(F).sum(axis=0).max()) * T
    squarings = math.ceil(math.log2(norm / 2.0)) if norm > 2.0 else 0
    h = T / 2.0**squarings
    A = F * h
    term_phi = A
    Phi = np.eye(F.shape[0]) + A
    term_q = Q * h
    Qd = term_q
    q_scale = float(np.abs(term_q).max())
    for k in range(2, 40):
        term_phi = (A @ term_phi) / k
        Y = A @ term_q
        term_q = (Y + Y.T) / k
        Phi = Phi + term_phi
        Qd = Qd + term_q
        # |Phi| >= 1 and |Qd| >= |Q h|: terms below these scales add nothing
        if np.abs(term_phi).max() <= 1e-17 and np.abs(term_q).max() <= 1e-17 * q_scale:
            break
    for _ in range(squarings):
        Qd = Phi @ Qd @ Phi.T + Qd
        Phi = Phi @ Phi
    return Phi, 0.5 * (Qd + Qd.T)


def propagate(P, Phi, Qd):
    """Covariance prediction ``Phi P Phi^T + Qd``, symmetrised. All (n, n); returns a new array."""
    P = Phi @ P @ Phi.T + Qd
    return 0.5 * (P + P.T)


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
    m = z.shape[0]
    PHt = P @ H.T
    S = H @ PHt + R
    try:
        sol = np.linalg.solve(S, np.column_stack([z, PHt.T]))
    except np.linalg.LinAlgError:
        return np.zeros(P.shape[0]), P, CorrectionResult(t, False, math.nan, m, Reason.NUMERICAL_FAULT)
    nis = float(z @ sol[:, 0])
    if not math.isfinite(nis) or nis < 0.0:
        return np.zeros(P.shape[0]), P, CorrectionResult(t, False, nis, m, Reason.NUMERICAL_FAULT)
    if nis > gate:
        return np.zeros(P.shape[0]), P, CorrectionResult(t, False, nis, m, Reason.GATED)
    K = sol[:, 1:].T
    dx = K @ z
    I_KH = np.eye(P.shape[0]) - K @ H
    P_new = I_KH @ P @ I_KH.T + K @ R @ K.T
    return dx, 0.5 * (P_new + P_new.T), CorrectionResult(t, True, nis, m, Reason.ACCEPTED)


def nav_error(est, truth):
    """Navigation part of the error state, estimate minus truth: (9,) [dr_n m, dv_n m/s, psi_n rad].

    est, truth: :class:`companion.strapdown.NavState`.
    """
    dr = earth.curvilinear_ned_difference((est.lat, est.lon, est.h), (truth.lat, truth.lon, truth.h))
    psi = frames.rotvec_from_C(est.C_nb @ truth.C_nb.T)
    return np.concatenate([dr, est.v_eb_n - truth.v_eb_n, psi])
