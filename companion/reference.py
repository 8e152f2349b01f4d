"""The autopilot's own solution as a measurement: transfer alignment.

While the autopilot's GNSS-aided solution is trusted (before the GNSS is lost, through the
approach's first part), its position, velocity and attitude (GLOBAL_POSITION_INT,
ATTITUDE_QUATERNION) are fused into our filter as a measurement instead of restarting the SINS
from them: the filter then estimates our IMU's biases in flight, so that when the GNSS goes and
before the camera sees the landmarks the SINS coasts on biases it has learnt, not on turn-on
priors.

Residual, SINS minus reference, 9 rows: the curvilinear NED position difference (m), the NED
velocity difference (m/s), and ``rotvec(C_nb_sins C_nb_ref^T)`` (rad), as the camera fix's
(:mod:`companion.vision`). Noise (one sigma, :class:`ReferenceNoise`): what the autopilot's
estimate is worth as an absolute measurement, not its internal precision — its GNSS's slowly
varying position error (metres, correlated over minutes: so the rate is low and the sigma large,
or the filter would average it away), its velocity (GNSS Doppler, ~0.1-0.3 m/s), its attitude
(the level from the same IMU corrected by the GNSS, the heading from the magnetometer or the
GNSS track). The autopilot's attitude shares our gyro's noise; at 2 Hz and 0.5 deg that
correlation is far below the sigma and is left out.
"""

import dataclasses
import math

import numpy as np

from companion import eskf, frames, vision


@dataclasses.dataclass(frozen=True, slots=True)
class ReferenceNoise:
    """One-sigma errors of the autopilot's solution as a measurement: pos_sd (m, horizontal),
    h_sd (m), vel_sd (m/s per axis), level_sd and heading_sd (rad)."""

    pos_sd: float = 3.0
    h_sd: float = 5.0
    vel_sd: float = 0.3
    level_sd: float = math.radians(0.5)
    heading_sd: float = math.radians(2.0)

    def cov(self):
        """The (9, 9) covariance of (north, east, down m, vn, ve, vd m/s, roll, pitch, yaw rad)."""
        return np.diag(np.array([self.pos_sd, self.pos_sd, self.h_sd, self.vel_sd, self.vel_sd,
                                 self.vel_sd, self.level_sd, self.level_sd, self.heading_sd]) ** 2)


@dataclasses.dataclass(frozen=True, slots=True)
class ReferenceFix:
    """The autopilot's solution at t (s, on the IMU clock): lat, lon rad; h m, ellipsoidal; v_eb_n
    (3,) m/s; q_nb (4,) scalar first; cov (9, 9) as :meth:`ReferenceNoise.cov`."""

    t: float
    lat: float
    lon: float
    h: float
    v_eb_n: np.ndarray
    q_nb: np.ndarray
    cov: np.ndarray

    def is_finite(self):
        return bool(all(math.isfinite(x) for x in (self.t, self.lat, self.lon, self.h))
                    and np.isfinite(self.v_eb_n).all() and np.isfinite(self.q_nb).all()
                    and np.isfinite(self.cov).all())


H = np.zeros((9, eskf.N_STATES))
H[0:3, eskf.POS] = np.eye(3)
H[3:6, eskf.VEL] = np.eye(3)
H[6:9, eskf.ATT] = np.eye(3)
H.flags.writeable = False


def residual(nav, fix):
    """SINS minus reference (9,): position m, velocity m/s, attitude rad. nav: NavState."""
    pose = vision.residual(nav, fix, vision.FixForm.XYZ_ATT)  # the pose rows, as a camera fix's
    return np.concatenate((pose[:3], np.asarray(nav.v_eb_n, dtype=float) - fix.v_eb_n, pose[3:]))


def R_matrix(fix, rpy):
    """Measurement noise (9, 9): the fix's covariance with its roll/pitch/yaw block mapped to the
    rotation vector at attitude rpy (3,) rad."""
    T = np.eye(9)
    T[6:, 6:] = frames.theta_n_from_rpy_jacobian(rpy[1], rpy[2])
    return T @ fix.cov @ T.T
