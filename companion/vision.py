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

import numpy as np

from companion import earth, eskf, frames


class FixForm(enum.StrEnum):
    XY_ATT = "xy_att"  # the paper's Z: x, y, heading, pitch, roll
    XYZ_ATT = "xyz_att"  # with height


_POS_ROWS = {FixForm.XY_ATT: (0, 1), FixForm.XYZ_ATT: (0, 1, 2)}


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
        return bool(np.isfinite([self.t, self.lat, self.lon, self.h]).all()
                    and np.isfinite(self.q_nb).all() and np.isfinite(self.cov).all())


def residual(nav, fix, form):
    """SINS minus PS: (m,) metres then rad. nav: NavState; fix: PoseFix; form: FixForm."""
    dr = earth.curvilinear_ned_difference((nav.lat, nav.lon, nav.h), (fix.lat, fix.lon, fix.h))
    dpsi = frames.rotvec_from_C(nav.C_nb @ frames.C_from_q(fix.q_nb).T)
    return np.concatenate([dr[list(_POS_ROWS[form])], dpsi])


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
    T = np.eye(6)
    T[3:, 3:] = frames.theta_n_from_rpy_jacobian(rpy[1], rpy[2])
    rows = list(_POS_ROWS[form]) + [3, 4, 5]
    return (T @ fix.cov @ T.T)[np.ix_(rows, rows)]
