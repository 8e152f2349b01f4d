"""The photogrammetric system of the simulator: the paper's Table 1 statistics, or rendered frames.

**Statistical mode** (``--ps table``, :func:`statistical_fix`): the paper's Table 1 error model.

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
photogrammetry's Table 1 covariance mode).

**Image mode** (``--ps image``, :class:`ImagePs`, :func:`image_fix`): a frame rendered at the
true pose through the product's detector and P3P, the filter's prediction as the prior.

This module is part of the experiment harness and makes companion's PoseFix.
"""

import dataclasses
import functools
import math

import numpy as np

from companion import earth, frames
from companion.photogrammetry.camera import camera_pose_from_body
from companion.photogrammetry.landmarks import detect
from companion.photogrammetry.pose import Prior, predict, solve, table1_sd
from companion.reasons import Reason
from companion.vision import PoseFix
from sitl.camera_model import landmark_patches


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


# -- image mode -----------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True, eq=False)
class ImagePs:
    """The PS in image mode: each fix is a frame rendered at the true camera pose
    (:mod:`sitl.camera_model`: textured ground, the landmark discs at their size and colour,
    distortion, read noise) and put through the product's own detector and P3P in the windows
    of the filter's prediction, as ``companion run`` does on a camera's frames: the detector's
    centroid sigma floored at ``sigma_floor_px`` (the service's ``detection_sigma_px``, 0.5 px:
    what the detector's noise model does not see - the perspective correction's residual, the
    ground under the disc - is common to successive frames, so the filter must not average it
    away), and the pixel-noise covariance of each fix's own geometry. camera, mount,
    landmark_map: the photogrammetry's objects; renderer: a ``sitl.camera_model.Renderer`` of
    that camera; effects: its ``Effects``."""

    camera: object
    mount: object
    landmark_map: object
    renderer: object
    effects: object
    sigma_floor_px: float = 0.5


@functools.lru_cache(maxsize=4)
def default_image_ps(noise_sd=2.0, blur_sd_px=0.0, jpeg_quality=None):
    """ImagePs with the shipped camera, mount and landmarks (companion/data), built once per
    process (the renderer undistorts every pixel once: ~0.3 s)."""
    from companion import config
    from sitl.camera_model import Effects, Renderer

    camera = config.load_calibration(isolated=False)
    return ImagePs(camera, config.load_mount(), config.load_landmarks(), Renderer.for_camera(camera),
                   Effects(noise_sd=noise_sd, blur_sd_px=blur_sd_px, jpeg_quality=jpeg_quality))


def image_fix(ps, t, lla, C_nb, touchdown_lla, nav, P, rng):
    """A PS fix from a rendered frame: (PoseFix or None, Reason).

    t s; lla (3,) true lat, lon rad, ellipsoidal h m and C_nb (3, 3) true attitude of the body;
    touchdown_lla (3,): the landmark map's origin; nav: the filter's NavState at t and P its
    (15, 15) covariance, for the prior (position and attitude sigma, at least 1 m and 0.5 deg,
    as the service's); rng: numpy Generator for the sensor noise.
    """
    td = np.asarray(touchdown_lla, dtype=float)
    C_wn0 = earth.C_en(td[0], td[1]).T
    r_bw_w = earth.ned_from_lla(np.asarray(lla, dtype=float), td)
    C_wb = C_wn0 @ earth.C_en(lla[0], lla[1]) @ C_nb
    r_cw_w, C_wc = camera_pose_from_body(r_bw_w, C_wb, ps.mount)
    lmap = ps.landmark_map
    patches = landmark_patches(lmap.positions_w, [lm.diameter_m for lm in lmap.landmarks],
                               ("red", "green", "blue"))
    image = ps.renderer.render(r_cw_w, C_wc, patches, ps.effects, rng)
    sd = np.sqrt(np.diag(P))
    nav_lla = np.array([nav.lat, nav.lon, nav.h])
    prior = Prior(earth.ned_from_lla(nav_lla, td), C_wn0 @ earth.C_en(nav.lat, nav.lon) @ nav.C_nb,
                  sigma_pos=float(max(sd[0:3].max(), 1.0)),
                  sigma_att=float(max(sd[6:9].max(), math.radians(0.5))))
    det = detect(image, ps.camera, lmap, predict(prior, ps.camera, ps.mount, lmap))
    if det.reason is not Reason.ACCEPTED:
        return None, det.reason
    uv = np.array([det.detections[n].uv_px for n in lmap.names])
    sigma = np.maximum(np.array([det.detections[n].sigma_px for n in lmap.names]), ps.sigma_floor_px)
    fix = solve(t, uv, sigma, ps.camera, ps.mount, lmap, prior)
    if fix.reason is not Reason.ACCEPTED:
        return None, fix.reason
    return fix.to_pose_fix(td), fix.reason
