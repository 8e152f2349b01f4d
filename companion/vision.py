"""The photogrammetric (PS) fix as a filter measurement: residual, H, R.

A fix gives the body (IMU point) position and attitude with their 6 x 6 covariance. The measurement
is SINS minus PS, as in the paper:

* position rows: ``dr_n = curvilinear NED difference (SINS - PS)`` at the fix point, metres;
* attitude rows: ``rotvec(C_nb_sins C_nb_ps^T)``, the rotation difference resolved in n. It is
  not a difference of Euler angles, so nothing wraps at +-180 deg. The fix's covariance is
  given in roll/pitch/yaw (as the paper's Table 1 gives it) and is mapped to the rotation
  vector by the Euler-angle Jacobian at the current SINS attitude: ``J R_rpy J^T``.

Two forms (:class:`FixForm`): the paper's five rows (x, y and the three attitude rows; the
vertical channel is then unobserved) and six rows with height (the service's default).
"""

import dataclasses
import enum
import math

import numpy as np

from companion import earth, eskf


class FixForm(enum.StrEnum):
    XY_ATT = "xy_att"  # the paper's Z: x, y, heading, pitch, roll
    XYZ_ATT = "xyz_att"  # with height


_POS_ROWS = {FixForm.XY_ATT: (0, 1), FixForm.XYZ_ATT: (0, 1, 2)}
# R's rows and columns of each form, as an index (None: all six)
_ROWS = {FixForm.XY_ATT: np.ix_([0, 1, 3, 4, 5], [0, 1, 3, 4, 5]), FixForm.XYZ_ATT: None}
# J's entries that are not 0 or 1, as flat indices of T = blockdiag(I, J) (6, 6)
_J_INDEX = np.array([3 * 6 + 3, 3 * 6 + 4, 4 * 6 + 3, 4 * 6 + 4, 5 * 6 + 3])
_EYE6 = np.eye(6)
_EYE6.flags.writeable = False
_all = np.logical_and.reduce  # ndarray.all goes through a Python-level wrapper


@dataclasses.dataclass(frozen=True, slots=True)
class PoseFix:
    """A photogrammetric fix of the body (IMU point), valid at t (s, on the IMU clock).

    lat, lon rad; h m, ellipsoidal; q_nb (4,) scalar first; cov (6, 6): the covariance of
    (north m, east m, down m, roll rad, pitch rad, yaw rad), cross terms included (a P3P fix's
    position and attitude errors are correlated through the geometry).
    """

    t: float
    lat: float
    lon: float
    h: float
    q_nb: np.ndarray
    cov: np.ndarray

    def is_finite(self):
        return bool(math.isfinite(self.t) and math.isfinite(self.lat) and math.isfinite(self.lon)
                    and math.isfinite(self.h) and _all(np.isfinite(self.q_nb), axis=None)
                    and _all(np.isfinite(self.cov), axis=None))


def residual(nav, fix, form):
    """SINS minus PS: (m,) metres then rad. nav: NavState; fix: PoseFix; form: FixForm.

    Position: :func:`companion.earth.curvilinear_ned_difference` of the SINS point about the
    fix's; attitude: ``rotvec(C_nb_sins C_nb_fix^T)``, taken from the quaternion product
    ``q_nb_sins * conj(q_nb_fix)`` (shortest rotation, angle in [0, pi]). Written in float math
    (it runs at every fix; the numpy helpers took ~17 us, this ~4 us); the tests hold it to
    those helpers.
    """
    lat, h = fix.lat, fix.h
    sl, cl = math.sin(lat), math.cos(lat)
    d = 1.0 - earth.E2 * sl * sl
    R_E = earth.A / math.sqrt(d)
    R_N = R_E * (1.0 - earth.E2) / d
    dlon = (nav.lon - fix.lon + math.pi) % (2.0 * math.pi) - math.pi
    dr = ((R_N + h) * (nav.lat - lat), (R_E + h) * cl * dlon, -(nav.h - h))
    p0, p1, p2, p3 = map(float, nav.q_nb)
    f0, f1, f2, f3 = map(float, fix.q_nb)
    norm = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2 + f3 * f3)
    # q_sins * conj(q_fix), over |q_fix| (a fix's quaternion need not be exactly unit)
    e0 = (p0 * f0 + p1 * f1 + p2 * f2 + p3 * f3) / norm
    e1 = (p1 * f0 - p0 * f1 - p2 * f3 + p3 * f2) / norm
    e2 = (p2 * f0 - p0 * f2 + p1 * f3 - p3 * f1) / norm
    e3 = (p3 * f0 - p0 * f3 - p1 * f2 + p2 * f1) / norm
    if e0 < 0.0:
        e0, e1, e2, e3 = -e0, -e1, -e2, -e3
    s = math.sqrt(e1 * e1 + e2 * e2 + e3 * e3)
    # angle / s = 2 asin(s) / s; near s = 0 (no 0 / 0) by its series, 3 s^4 / 20 < 2e-25 off
    k = 2.0 + s * s / 3.0 if s < 1e-6 else 2.0 * math.atan2(s, e0) / s
    return np.array([dr[r] for r in _POS_ROWS[form]] + [k * e1, k * e2, k * e3])


def H_matrix(form):
    """Measurement matrix (m, 15) of the residual w.r.t. the error state."""
    rows = _POS_ROWS[form]
    H = np.zeros((len(rows) + 3, eskf.N_STATES))
    for i, r in enumerate(rows):
        H[i, r] = 1.0
    H[len(rows):, eskf.ATT] = np.eye(3)
    return H


def R_matrix(fix, form, rpy):
    """Measurement noise (m, m): the fix's covariance with its roll/pitch/yaw part mapped to the
    rotation vector at attitude rpy (3,) rad (the SINS's current attitude): ``T cov T^T`` with
    ``T = blockdiag(I, J)``, then the rows of the form."""
    cp, sp = math.cos(rpy[1]), math.sin(rpy[1])
    cy, sy = math.cos(rpy[2]), math.sin(rpy[2])
    # J of frames.theta_n_from_rpy_jacobian, in floats, into the identity's lower block
    T = _EYE6.copy()
    T.ravel()[_J_INDEX] = [cp * cy, -sy, cp * sy, cy, -sp]
    R = T @ fix.cov @ T.T
    rows = _ROWS[form]
    return R if rows is None else R[rows]


def capture_time_cov(v_eb_n, omega_nb_b, rpy, time_sd):
    """The covariance (6, 6) of a fix's (north, east, down m, roll, pitch, yaw rad) that an
    uncertain capture time adds: a frame taken dt later than its stamp shows the pose of then,
    ``(v_eb_n, rpy rates) dt`` away, all six together (rank one). v_eb_n (3,) m/s; omega_nb_b
    (3,) rad/s, the body's rate about its axes; rpy (3,) rad; time_sd s (exposure, trigger and
    clock jitter, one sigma). At 9 deg/s and 5 ms that is 0.045 deg, as much as a fix's attitude
    sigma at 300 m; at 10 m/s, 5 cm.
    """
    p, q, r = omega_nb_b
    roll, pitch = rpy[0], rpy[1]
    sr, cr = math.sin(roll), math.cos(roll)
    cp = max(math.cos(pitch), 1e-6)
    qr = q * sr + r * cr
    rates = (p + qr * math.sin(pitch) / cp, q * cr - r * sr, qr / cp)
    d = np.array([*v_eb_n, *rates]) * time_sd
    return np.outer(d, d)
