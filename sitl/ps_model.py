"""The photogrammetric system in statistical mode: the paper's Table 1 error model.

At range D (m) to the landmarks the PS errors are white Gaussian with
``sd(D) = sd_min + k D / 10 m`` (measured for 0..1000 m; beyond, the line is extrapolated,
growing, never optimistic):

=====================  =============  ==========  ==========
quantity               k per 10 m     sd at 0 m   sd at 1 km
=====================  =============  ==========  ==========
horizontal coordinate  0.58 m         2 m         60 m
height                 0.435 m        1.5 m       45 m
roll                   0.025 deg      0.5 deg     3 deg
pitch                  0.014 deg      0.1 deg     1.5 deg
heading                0.0175 deg     0.25 deg    2 deg
=====================  =============  ==========  ==========

A simulated fix carries the same sd(D) as its covariance, so the filter is told the truth
about its R. The line itself is the product's (``companion.photogrammetry.pose.table1_sd``, the
photogrammetry's Table 1 covariance mode); this module is part of the experiment harness and
makes companion's PoseFix.
"""

import math

import numpy as np

from companion import earth, frames
from companion.photogrammetry.pose import table1_sd
from companion.vision import PoseFix


def statistical_fix(t, lla, C_nb, range_m, rng):
    """A PS fix of the true pose with Table 1 errors at range_m.

    t s; lla (3,) true lat, lon rad and ellipsoidal h m; C_nb (3, 3) true attitude; rng: numpy
    Generator. The position error is drawn in NED metres, the attitude error in roll/pitch/yaw
    (applied to the true Euler angles), as the table gives them.
    """
    sd_h, sd_v, sd_roll, sd_pitch, sd_yaw = table1_sd(range_m)
    pos_sd = np.array([sd_h, sd_h, sd_v])
    rpy_sd = np.array([sd_roll, sd_pitch, sd_yaw])
    dr_n = rng.normal(0.0, pos_sd)
    lat, lon, h = lla
    R_N, R_E = earth.radii(lat)
    rpy = np.array(frames.rpy_from_q(frames.q_from_C(C_nb))) + rng.normal(0.0, rpy_sd)
    return PoseFix(t, lat + dr_n[0] / (R_N + h), lon + dr_n[1] / ((R_E + h) * math.cos(lat)),
                   h - dr_n[2], frames.q_from_C(frames.C_nb_from_euler(*rpy)),
                   np.diag(np.concatenate([pos_sd, rpy_sd]) ** 2))
