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
    d(dv)/dt  = -[f_n x] psi + C_nb daccel + [v x] d(2 omega_ie + omega_en) - [(2 omega_ie + omega_en) x] dv + dg
    d(psi)/dt = -[omega_in x] psi - d(omega_in) + C_nb dgyro

Discretisation is Van Loan's (exact for a constant F over the interval; Van Loan 1978).
"""

import dataclasses
import math

import numpy as np
import scipy.linalg

from companion import earth, frames
from companion.reasons import Reason

POS = slice(0, 3)
VEL = slice(3, 6)
ATT = slice(6, 9)
GYRO_BIAS = slice(9, 12)
ACCEL_BIAS = slice(12, 15)
N_STATES = 15
N_NOISES = 12  # gyro white, accel white, gyro bias driving, accel bias driving


@dataclasses.dataclass(frozen=True, slots=True)
class ImuNoise:
    """The filter's belief about the IMU.

    gyro_noise_psd: rad/s/sqrt(Hz) (angle random walk, rad/sqrt(s)); accel_noise_psd:
    m/s^2/sqrt(Hz) (velocity random walk). gyro_bias_sd, accel_bias_sd: one-sigma bias
    (rad/s, m/s^2), the initial uncertainty and, for Gauss-Markov biases, the steady state.
    gyro_bias_tau, accel_bias_tau: Gauss-Markov time constants (s); None for random constants.
    """

    gyro_noise_psd: float
    accel_noise_psd: float
    gyro_bias_sd: float
    accel_bias_sd: float
    gyro_bias_tau: float | None = None
    accel_bias_tau: float | None = None

    def Qc(self):
        """Continuous white-noise PSD matrix (12, 12) for the inputs of :func:`noise_G`."""
        q = np.zeros(N_NOISES)
        q[0:3] = self.gyro_noise_psd**2
        q[3:6] = self.accel_noise_psd**2
        if self.gyro_bias_tau is not None:
            q[6:9] = 2.0 * self.gyro_bias_sd**2 / self.gyro_bias_tau
        if self.accel_bias_tau is not None:
            q[9:12] = 2.0 * self.accel_bias_sd**2 / self.accel_bias_tau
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
    """
    vn, ve, vd = v_eb_n
    R_N, R_E = earth.radii(lat)
    dR_N, dR_E = earth.radii_lat_derivatives(lat)
    rn, re = R_N + h, R_E + h
    sl, cl, tl = math.sin(lat), math.cos(lat), math.tan(lat)
    omega_ie = earth.omega_ie_n(lat)
    omega_en = earth.omega_en_n(lat, h, v_eb_n)

    F = np.zeros((N_STATES, N_STATES))
    # position: exact first-order rates of the curvilinear errors expressed in metres
    F[0, 0] = -vd / rn
    F[0, 2] = vn / rn
    F[1, 0] = ve * (tl - dR_E / re) / rn
    F[1, 1] = vn * dR_E / (rn * re) - vd / re - vn * tl / rn
    F[1, 2] = ve / re
    F[POS, VEL] = np.eye(3)

    # partial derivatives of the frame rates and gravity w.r.t. dlat, dh and dv
    d_omega_ie_dlat = earth.OMEGA_IE * np.array([-sl, 0.0, -cl])
    d_omega_en_dlat = np.array([-ve * dR_E / re**2, vn * dR_N / rn**2,
                                -ve / (cl * cl * re) + ve * tl * dR_E / re**2])
    d_omega_en_dh = np.array([-ve / re**2, vn / rn**2, ve * tl / re**2])
    d_omega_en_dv = np.array([[0.0, 1.0 / re, 0.0], [-1.0 / rn, 0.0, 0.0], [0.0, -tl / re, 0.0]])
    dg_dlat, dg_dh = earth.gravity_n_derivatives(lat, h)
    # dlat = dr_N / rn, dh = -dr_D
    dlat_dr = np.array([1.0 / rn, 0.0, 0.0])
    dh_dr = np.array([0.0, 0.0, -1.0])
    d_omega_in_dr = np.outer(d_omega_ie_dlat + d_omega_en_dlat, dlat_dr) + np.outer(d_omega_en_dh, dh_dr)
    d_coriolis_dr = d_omega_in_dr + np.outer(d_omega_ie_dlat, dlat_dr)
    d_g_dr = np.outer(dg_dlat, dlat_dr) + np.outer(dg_dh, dh_dr)

    v_skew = frames.skew(v_eb_n)
    F[VEL, POS] = v_skew @ d_coriolis_dr + d_g_dr
    F[VEL, VEL] = -frames.skew(2.0 * omega_ie + omega_en) + v_skew @ d_omega_en_dv
    F[VEL, ATT] = -frames.skew(f_ib_n)
    F[VEL, ACCEL_BIAS] = C_nb
    F[ATT, POS] = -d_omega_in_dr
    F[ATT, VEL] = -d_omega_en_dv
    F[ATT, ATT] = -frames.skew(omega_ie + omega_en)
    F[ATT, GYRO_BIAS] = C_nb
    if gyro_bias_tau is not None:
        F[GYRO_BIAS, GYRO_BIAS] = -np.eye(3) / gyro_bias_tau
    if accel_bias_tau is not None:
        F[ACCEL_BIAS, ACCEL_BIAS] = -np.eye(3) / accel_bias_tau
    return F


def noise_G(C_nb):
    """Noise input matrix G (15, 12) for [gyro white, accel white, gyro bias, accel bias drive]."""
    G = np.zeros((N_STATES, N_NOISES))
    G[ATT, 0:3] = C_nb
    G[VEL, 3:6] = C_nb
    G[GYRO_BIAS, 6:9] = np.eye(3)
    G[ACCEL_BIAS, 9:12] = np.eye(3)
    return G


def van_loan(F, GQGt, T):
    """Discretise dx/dt = F x + w, E[w w^T] = GQGt delta(t), over T seconds.

    F, GQGt: (n, n). Returns (Phi, Qd), both (n, n), with Qd symmetrised (Van Loan 1978).
    """
    n = F.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -F * T
    M[:n, n:] = GQGt * T
    M[n:, n:] = F.T * T
    E = scipy.linalg.expm(M)
    Phi = E[n:, n:].T
    Qd = Phi @ E[:n, n:]
    return Phi, 0.5 * (Qd + Qd.T)


def propagate(P, Phi, Qd):
    """Covariance prediction ``Phi P Phi^T + Qd``, symmetrised. All (n, n); returns a new array."""
    P = Phi @ P @ Phi.T + Qd
    return 0.5 * (P + P.T)


def chi2_gate(probability, dof):
    """NIS threshold: the chi-square quantile of the gate probability for dof measurement rows."""
    from scipy.stats import chi2  # scipy.stats is slow to import; only the filter set-up needs it

    return float(chi2.ppf(probability, dof))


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
