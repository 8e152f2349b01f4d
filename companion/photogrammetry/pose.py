"""Camera pose from the three landmarks (P3P), the body pose through the mount, its covariance.

Frames: w is the landmark map (NED about the touchdown point), c the camera, b the body (IMU,
FRD). A fix is the body pose in w: ``r_bw_w`` and ``C_wb``; :meth:`PsFix.to_pose_fix` turns it
into the filter's :class:`companion.vision.PoseFix` (geodetic position, local-level attitude).

Solution
--------
1. The detected centroids are undistorted to normalised coordinates and P3P is solved with
   OpenCV's ``solveP3P`` (Gao et al. 2003, ``SOLVEPNP_P3P``): up to four poses. Three points
   have no redundancy, so there is no RANSAC; instead each solution is checked:
   *physical* - all landmarks in front of the camera, the camera above the landmarks' plane,
   the body inside the flight envelope (``|roll| <= 60 deg``, ``|pitch| <= 45 deg``: along an
   approach P3P's second solution is the camera beyond the landmarks, upside down, looking
   back; the envelope check removes it, so without a prior the solution is normally unique);
   *consistent* - with a prior (the SINS prediction with its sigma), the 6-dof Mahalanobis
   distance ``|dr|^2 / s_r^2 + angle^2 / s_a^2`` with ``s^2 = sigma_prior^2 + sigma_table1^2``
   is inside the chi-square gate (22.46, 6 dof, 0.999).
   Solutions closer than 1 % of the range and 0.5 deg are one (they merge near the danger
   cylinder). No solution left: ``no_consistent_solution``; two or more distinct ones:
   ``ambiguous_solution``.
2. **Perspective centroid**: the area centroid of a disc's image is not the image of its
   centre (see ``landmarks.disc_ellipse``). At the chosen pose the bias of each centroid is
   computed in raw pixels (the ellipse sampled, distorted and area-weighted by the distortion's
   Jacobian), subtracted from the measurement, and P3P solved again; the solution nearest the
   first is kept. One pass suffices: the bias changes by far less than the pixel noise over the
   pose change it causes.

Covariance (:class:`CovarianceMode`), order (north, east, down m, roll, pitch, yaw rad):

* ``table1``: the paper's Table 1 sigma(D) at the range to the landmarks, diagonal
  (sd = sd_min + k D / 10 m; D = distance from the camera to the landmarks' centroid);
* ``pixel``: first-order propagation of the detector's centroid sigmas through the whole chain
  (undistortion, P3P, mount, Euler angles) with a central-difference Jacobian (6 x 6, step
  0.1 px), so each fix carries its own geometry, cross terms included.
"""

import dataclasses
import enum
import math

import cv2
import numpy as np

from companion import earth, frames
from companion.photogrammetry.camera import body_pose_from_camera, camera_pose_from_body
from companion.photogrammetry.landmarks import (DetectionResult, DetectorConfig, Prediction,
                                                 detect, disc_ellipse)
from companion.reasons import Reason


class CovarianceMode(enum.StrEnum):
    TABLE1 = "table1"
    PIXEL = "pixel"


def table1_sd(range_m):
    """The paper's Table 1 one-sigma PS errors at range D (m).

    Returns (horizontal m, height m, roll, pitch, yaw rad); ``sd = sd_min + k D / 10 m``,
    extrapolated (growing) beyond 1000 m. The simulator's statistical PS uses this one too.
    """
    steps = max(float(range_m), 0.0) / 10.0
    return (2.0 + 0.58 * steps, 1.5 + 0.435 * steps, math.radians(0.5 + 0.025 * steps),
            math.radians(0.1 + 0.014 * steps), math.radians(0.25 + 0.0175 * steps))


def table1_cov(range_m):
    """Diagonal (6, 6) covariance of Table 1 at range_m, order (n, e, d m, roll, pitch, yaw rad)."""
    h, v, r, p, y = table1_sd(range_m)
    return np.diag(np.array([h, h, v, r, p, y]) ** 2)


@dataclasses.dataclass(frozen=True, slots=True, eq=False)
class Prior:
    """The predicted body pose (the SINS solution) and how far to trust it.

    r_bw_w (3,) m and C_wb (3, 3) in the map frame; sigma_pos m and sigma_att rad, one sigma per
    axis.
    """

    r_bw_w: np.ndarray
    C_wb: np.ndarray
    sigma_pos: float = 30.0
    sigma_att: float = math.radians(5.0)


@dataclasses.dataclass(frozen=True, slots=True)
class PoseLimits:
    """Solution checks: the flight envelope (deg), the prior's chi-square gate (6 dof), when two
    solutions are the same (fraction of range or metres, whichever is larger, and deg), and the
    camera's least height above the landmarks' plane (m)."""

    max_roll_deg: float = 60.0
    max_pitch_deg: float = 45.0
    gate_chi2: float = 22.46
    same_pos_frac: float = 0.01
    same_pos_m: float = 0.5
    same_att_deg: float = 0.5
    min_height_m: float = 0.0


@dataclasses.dataclass(frozen=True, slots=True, eq=False)
class PsFix:
    """One photogrammetric fix (or a frame that gave none).

    t: time of the frame, s; reason: Reason.ACCEPTED for a fix; r_bw_w (3,) m and C_wb (3, 3):
    body pose in the map frame (None when rejected); cov (6, 6): covariance of (north, east,
    down m, roll, pitch, yaw rad) or None; range_m: camera to landmarks' centroid, m, or None;
    detection: the DetectionResult (None if centroids were given directly); n_solutions: how
    many P3P solutions survived the physical checks; uv_px: name -> (2,) raw centroids used.
    """

    t: float
    reason: Reason
    r_bw_w: np.ndarray | None = None
    C_wb: np.ndarray | None = None
    cov: np.ndarray | None = None
    range_m: float | None = None
    detection: DetectionResult | None = None
    n_solutions: int = 0
    uv_px: dict = dataclasses.field(default_factory=dict)

    @property
    def rpy(self):
        """(roll, pitch, yaw) rad of C_wb, ZYX; None without a pose."""
        return None if self.C_wb is None else frames.rpy_from_q(frames.q_from_C(self.C_wb))

    def to_pose_fix(self, touchdown_lla):
        """The filter's :class:`~companion.vision.PoseFix`.

        touchdown_lla: (3,) lat, lon rad and ellipsoidal h m of the map origin. The position
        goes through ECEF (``earth.lla_from_ned``); attitude and the position covariance are
        turned from the touchdown NED axes into the local NED axes at the fix (1 km is
        0.009 deg; the roll/pitch/yaw covariance is left as it is, a second-order change).
        Raises ValueError for a rejected fix.
        """
        from companion.vision import PoseFix

        if self.reason is not Reason.ACCEPTED:
            raise ValueError(f"to_pose_fix: the fix was rejected ({self.reason})")
        lla0 = np.asarray(touchdown_lla, dtype=float)
        lla = earth.lla_from_ned(self.r_bw_w, lla0)
        C_nw = earth.C_en(lla[0], lla[1]).T @ earth.C_en(lla0[0], lla0[1])
        T = np.eye(6)
        T[:3, :3] = C_nw
        return PoseFix(float(self.t), float(lla[0]), float(lla[1]), float(lla[2]),
                       frames.q_from_C(C_nw @ self.C_wb), T @ self.cov @ T.T)


def range_to_landmarks(r_cw_w, landmark_map):
    """Distance (m) from the camera (3,) m to the centroid of the landmarks."""
    return float(np.linalg.norm(landmark_map.positions_w.mean(0) - r_cw_w))


# -- prediction ----------------------------------------------------------------------------------

def predict(prior, camera, mount, landmark_map, n_sigma=3.0, min_half_px=6.0):
    """Where the landmarks should appear under the prior pose (for windowed search and checks).

    Returns a :class:`~companion.photogrammetry.landmarks.Prediction`; the search half-widths
    are ``n_sigma`` times the prior's pixel sigma (position sigma over the distance plus the
    attitude sigma, times the focal length) plus the blob's half extent.
    """
    r_c, C_wc = camera_pose_from_body(prior.r_bw_w, prior.C_wb, mount)
    f = camera.f_px
    uv, half, area, inside = [], [], [], []
    for lm in landmark_map.landmarks:
        ell = disc_ellipse(r_c, C_wc, lm)
        depth = float(np.linalg.norm(lm.position_w - r_c))
        if ell is None:
            uv.append((np.nan, np.nan))
            half.append((1.0, 1.0))
            area.append(0.0)
            inside.append(False)
            continue
        c, M, _ = ell
        p = camera.px_from_normalised(c)[0]
        ext = 2.0 * np.sqrt(np.diag(M)) * f  # semi-axes along u and v, px
        s_px = f * math.hypot(prior.sigma_pos / depth, prior.sigma_att)
        half.append(np.maximum(n_sigma * s_px + ext + 2.0, min_half_px))
        uv.append(p)
        area.append(math.pi * 4.0 * math.sqrt(max(np.linalg.det(M), 0.0)) * f * f)
        inside.append(bool(camera.in_image(p[None, :], margin_px=0.0)[0]))
    return Prediction(np.array(uv, dtype=float), np.array(half, dtype=float),
                      np.array(area), np.array(inside))


# -- P3P -----------------------------------------------------------------------------------------

def _p3p(xy, P_w):
    """All P3P poses (r_cw_w (3,), C_wc (3, 3)) for normalised xy (3, 2) of points P_w (3, 3)."""
    try:
        n, rvecs, tvecs = cv2.solveP3P(np.ascontiguousarray(P_w, dtype=np.float64).reshape(3, 1, 3),
                                       np.ascontiguousarray(xy, dtype=np.float64).reshape(3, 1, 2),
                                       _EYE3, None, flags=cv2.SOLVEPNP_P3P)
    except cv2.error:
        return []
    out = []
    for r, t in zip(rvecs[:n], tvecs[:n], strict=True):
        C_cw = cv2.Rodrigues(r)[0]
        if np.isfinite(C_cw).all() and np.isfinite(t).all():
            out.append((-C_cw.T @ t.ravel(), C_cw.T))
    return out


_EYE3 = np.eye(3)


def _angle(C_a, C_b):
    """Rotation angle (rad) between two DCMs."""
    c = (np.trace(C_a @ C_b.T) - 1.0) / 2.0
    return math.acos(min(1.0, max(-1.0, c)))


def _physical(r_c, C_wc, C_wb, P_w, limits):
    r_c_c = (P_w - r_c) @ C_wc  # rows: C_cw (p - r_c)
    if not (r_c_c[:, 2] > 0.0).all():
        return False
    nrm = np.cross(P_w[1] - P_w[0], P_w[2] - P_w[0])
    if nrm[2] > 0.0:
        nrm = -nrm  # point up (negative down)
    height = float(nrm @ (r_c - P_w[0])) / float(np.linalg.norm(nrm))
    if not height > limits.min_height_m:
        return False
    roll, pitch, _ = frames.rpy_from_q(frames.q_from_C(C_wb))
    return abs(math.degrees(roll)) <= limits.max_roll_deg and \
        abs(math.degrees(pitch)) <= limits.max_pitch_deg


def _same(a, b, range_m, limits):
    tol = max(limits.same_pos_m, limits.same_pos_frac * range_m)
    return (np.linalg.norm(a[0] - b[0]) <= tol
            and math.degrees(_angle(a[1], b[1])) <= limits.same_att_deg)


def _sunflower(n=61):
    k = np.arange(n) + 0.5
    r = np.sqrt(k / n)
    th = math.pi * (3.0 - math.sqrt(5.0)) * k
    pts = np.column_stack([r * np.cos(th), r * np.sin(th)])
    # exact first and second moments of the unit disc (mean 0, covariance I/4), so that
    # without distortion the weighted mean is the conic's centre to round-off
    pts -= pts.mean(0)
    cov = pts.T @ pts / n
    return pts @ np.linalg.inv(np.linalg.cholesky(cov)).T * 0.5


_DISC = _sunflower()


def centroid_bias_px(camera, r_cw_w, C_wc, landmark):
    """Raw-pixel centroid of a disc's image minus the image of its centre, (2,) px (zeros if the
    disc does not image to an ellipse)."""
    ell = disc_ellipse(r_cw_w, C_wc, landmark)
    if ell is None:
        return np.zeros(2)
    c, M, ctr = ell
    L = np.linalg.cholesky(4.0 * M)
    pts = c + _DISC @ L.T
    eps = 1e-6
    p0 = camera.px_from_normalised(np.vstack([pts, pts + [eps, 0.0], pts + [0.0, eps], ctr]))
    n = len(pts)
    d_u, d_v = (p0[n:2 * n] - p0[:n]) / eps, (p0[2 * n:3 * n] - p0[:n]) / eps
    w = np.abs(d_u[:, 0] * d_v[:, 1] - d_u[:, 1] * d_v[:, 0])
    cen = (w[:, None] * p0[:n]).sum(0) / w.sum()
    return cen - p0[-1]


def _body(sol, mount):
    r_b, C_wb = body_pose_from_camera(sol[0], sol[1], mount)
    return r_b, C_wb


def _state(r_b, C_wb):
    return np.concatenate([r_b, frames.rpy_from_q(frames.q_from_C(C_wb))])


def solve(t, uv_px, sigma_px, camera, mount, landmark_map, prior=None,
          covariance=CovarianceMode.PIXEL, limits=PoseLimits(), correct_centroids=True):
    """Body pose from the three landmark centroids.

    Parameters
    ----------
    t : float
        Frame time, s.
    uv_px : ndarray (3, 2)
        Raw (distorted) centroids of R, G, B, px, rows in the map's order.
    sigma_px : ndarray (3, 2)
        Their one-sigma in u and v, px (used by the pixel covariance).
    camera, mount, landmark_map :
        Camera, Mount, LandmarkMap.
    prior : Prior or None
        The predicted pose; without one the solution must be unique after the physical checks.
    covariance : CovarianceMode
    limits : PoseLimits
    correct_centroids : bool
        Remove the perspective centroid bias (one pass).

    Returns
    -------
    PsFix
    """
    uv_px = np.asarray(uv_px, dtype=float).reshape(3, 2)
    sigma_px = np.asarray(sigma_px, dtype=float).reshape(3, 2)
    P_w = landmark_map.positions_w
    names = landmark_map.names
    used = {n: uv_px[k] for k, n in enumerate(names)}
    if not np.isfinite(uv_px).all():
        raise ValueError("uv_px: must be finite")
    sols = _p3p(camera.normalised_from_px(uv_px), P_w)
    phys = []
    for s in sols:
        r_b, C_wb = _body(s, mount)
        if _physical(s[0], s[1], C_wb, P_w, limits):
            phys.append((s, r_b, C_wb))
    n_phys = len(phys)

    def rejected(reason):
        return PsFix(t, reason, n_solutions=n_phys, uv_px=used)

    if not phys:
        return rejected(Reason.NO_CONSISTENT_SOLUTION)
    if prior is not None:
        kept = []
        for s, r_b, C_wb in phys:
            rng = range_to_landmarks(s[0], landmark_map)
            sd = table1_sd(rng)
            s_r2 = prior.sigma_pos ** 2 + sd[0] ** 2
            s_a2 = prior.sigma_att ** 2 + max(sd[2:]) ** 2
            d2 = (float(np.sum((r_b - prior.r_bw_w) ** 2)) / s_r2
                  + _angle(C_wb, prior.C_wb) ** 2 / s_a2)
            if d2 <= limits.gate_chi2:
                kept.append((d2, s, r_b, C_wb))
        kept.sort(key=lambda k: k[0])
        cands = [k[1:] for k in kept]
    else:
        cands = phys
    if not cands:
        return rejected(Reason.NO_CONSISTENT_SOLUTION)
    best = cands[0]
    rng = range_to_landmarks(best[0][0], landmark_map)
    if any(not _same(best[0], c[0], rng, limits) for c in cands[1:]):
        return rejected(Reason.AMBIGUOUS_SOLUTION)

    def resolve(uv, near):
        """The solution for centroids uv nearest to the pose near (r_c, C_wc), or None."""
        s2 = _p3p(camera.normalised_from_px(uv), P_w)
        if not s2:
            return None
        return min(s2, key=lambda s: np.linalg.norm(s[0] - near[0]) + rng * _angle(s[1], near[1]))

    sol = best[0]
    uv = uv_px
    if correct_centroids:
        bias = np.array([centroid_bias_px(camera, sol[0], sol[1], lm)
                         for lm in landmark_map.landmarks])
        uv = uv_px - bias
        again = resolve(uv, sol)
        if again is not None:
            sol = again
    r_b, C_wb = _body(sol, mount)
    rng = range_to_landmarks(sol[0], landmark_map)
    if covariance is CovarianceMode.TABLE1:
        cov = table1_cov(rng)
    else:
        J = np.zeros((6, 6))
        h = 0.1  # px: well inside the linear range (pixel sigmas are 0.05-0.5 px)
        flat = uv.reshape(-1)
        for j in range(6):
            cols = []
            for sign in (1.0, -1.0):
                pert = flat.copy()
                pert[j] += sign * h
                s = resolve(pert.reshape(3, 2), sol)
                if s is None:
                    return rejected(Reason.NO_CONSISTENT_SOLUTION)
                cols.append(_state(*_body(s, mount)))
            d = cols[0] - cols[1]
            d[3:] = frames.wrap_pi(d[3:])
            J[:, j] = d / (2.0 * h)
        S = np.diag(sigma_px.reshape(-1) ** 2)
        cov = J @ S @ J.T
    cov = 0.5 * (cov + cov.T)
    return PsFix(t, Reason.ACCEPTED, r_b, C_wb, cov, rng, None, n_phys, used)


def process_frame(t, image, camera, mount, landmark_map, prior=None, *,
                  covariance=CovarianceMode.PIXEL, detector=DetectorConfig(),
                  limits=PoseLimits(), windowed=True):
    """Detection and pose for one BGR frame (H, W, 3) uint8. With a prior, the landmarks are
    searched in windows around their predicted positions (``windowed``) and checked against
    the predicted sizes. Returns a PsFix whose ``detection`` holds the detector's result."""
    prediction = None
    if prior is not None:
        prediction = predict(prior, camera, mount, landmark_map)
    det = detect(image, camera, landmark_map, prediction, detector,
                 windowed=None if windowed else False)
    uv_all = {n: d.uv_px for n, d in det.detections.items()}
    if det.reason is not Reason.ACCEPTED:
        return PsFix(t, det.reason, detection=det, uv_px=uv_all)
    names = landmark_map.names
    uv = np.array([det.detections[n].uv_px for n in names])
    sig = np.array([det.detections[n].sigma_px for n in names])
    fix = solve(t, uv, sig, camera, mount, landmark_map, prior, covariance, limits)
    return dataclasses.replace(fix, detection=det)
