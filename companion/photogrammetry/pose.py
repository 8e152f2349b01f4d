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
   computed in raw pixels (the ellipse integrated, distorted and area-weighted by the
   distortion's Jacobian) and the pose moved by the linear step that removes it from the
   measurement (the pose Jacobian below, :func:`camera_pose_jacobian`). One pass suffices: the
   bias changes by far less than the pixel noise over the pose change it causes, and the step
   is within 1 mm of re-solving P3P at 170 m.

Covariance (:class:`CovarianceMode`), order (north, east, down m, roll, pitch, yaw rad):

* ``table1``: the paper's Table 1 sigma(D) at the range to the landmarks, diagonal
  (sd = sd_min + k D / 10 m; D = distance from the camera to the landmarks' centroid);
* ``pixel``: first-order propagation of the detector's centroid sigmas through the whole chain
  (undistortion, P3P, mount, Euler angles), so each fix carries its own geometry, cross terms
  included. The Jacobian is analytic: P3P with three points is exact, so the solution is the
  inverse of the projection ``uv = h(pose)`` (6 equations, 6 unknowns) and, by the implicit
  function theorem, ``d pose / d uv = (d h / d pose)^-1`` at the solution; ``d h / d pose``
  is the projection's Jacobian (OpenCV's, distortion included) times the pose's, and the body
  state follows through the mount and the Euler-angle rates (``frames.theta_n_from_rpy_jacobian``).
  It is the limit of the central difference of twelve re-solved P3Ps (the test compares them).
  A pose whose projection is singular (landmarks on a line through the camera, or the camera on
  the danger cylinder) has no finite covariance: ``no_consistent_solution``.
"""

import dataclasses
import enum
import math

import cv2
import numpy as np

from companion import earth, frames
from companion.photogrammetry.camera import body_pose_from_camera, camera_pose_from_body
from companion.photogrammetry.landmarks import (DetectionResult, DetectorConfig, Prediction,
                                                 detect, disc_ellipses)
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
    return _range(r_cw_w, landmark_map.positions_w)


def _range(r_cw_w, P_w):
    d = P_w.sum(0) / len(P_w) - r_cw_w
    return math.sqrt(float(d @ d))


# -- prediction ----------------------------------------------------------------------------------

def predict(prior, camera, mount, landmark_map, n_sigma=3.0, min_half_px=6.0):
    """Where the landmarks should appear under the prior pose (for windowed search and checks).

    Returns a :class:`~companion.photogrammetry.landmarks.Prediction`; the search half-widths
    are ``n_sigma`` times the prior's pixel sigma (position sigma over the distance plus the
    attitude sigma, times the focal length) plus the blob's half extent.
    """
    r_c, C_wc = camera_pose_from_body(prior.r_bw_w, prior.C_wb, mount)
    P_w = landmark_map.positions_w
    c, M, _, ok = disc_ellipses(r_c, C_wc, P_w, landmark_map.diameters_m)
    f = camera.f_px
    n = len(P_w)
    if ok.all():
        uv = camera.px_from_normalised(c)
    else:
        uv = camera.px_from_normalised(np.where(ok[:, None], c, 0.0))
        uv[~ok] = np.nan
    half = np.ones((n, 2))
    area = np.zeros(n)
    span = np.ones(n)
    # scalar code: three landmarks, and numpy's per-call cost would be most of the time
    for k, ((pn, pe, pd), ((m00, m01), (_, m11)), good) in enumerate(
            zip((P_w - r_c).tolist(), M.tolist(), ok.tolist(), strict=True)):
        if not good:
            continue
        depth = math.sqrt(pn * pn + pe * pe + pd * pd)
        s_px = f * math.hypot(prior.sigma_pos / depth, prior.sigma_att)
        # the blob's semi-axes along u and v, px, beyond n_sigma of the pose's pixel sigma
        half[k] = (max(n_sigma * s_px + 2.0 * math.sqrt(m00) * f + 2.0, min_half_px),
                   max(n_sigma * s_px + 2.0 * math.sqrt(m11) * f + 2.0, min_half_px))
        area[k] = math.pi * 4.0 * math.sqrt(max(m00 * m11 - m01 * m01, 0.0)) * f * f
        # a flat disc seen from height h at distance D covers ~ h / D^3: a position error moves
        # ln(area) by sigma_pos sqrt(1 / h^2 + 9 / D^2); near the ground an uncertain height
        # leaves the area open (the 5-measurement form does not fix the height)
        height = pd  # the disc's down coordinate minus the camera's: its height above it
        s_ln = (prior.sigma_pos * math.sqrt(1.0 / (height * height) + 9.0 / (depth * depth))
                if height > 0.0 else math.inf)
        span[k] = math.exp(min(n_sigma * s_ln, 50.0))
    W, H = camera.width_px - 0.5, camera.height_px - 0.5  # the image's outer pixel edges
    inside = np.array([bool(good) and -0.5 <= u <= W and -0.5 <= v <= H
                       for (u, v), good in zip(uv.tolist(), ok.tolist(), strict=True)])
    return Prediction(uv, half, area, inside, span)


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
        C_wc = cv2.Rodrigues(r)[0].T
        r_c = -(C_wc @ t.reshape(3))
        if math.isfinite(float(C_wc.sum())) and math.isfinite(float(r_c.sum())):
            out.append((r_c, C_wc))
    return out


_EYE3 = np.eye(3)
_ZERO3 = np.zeros(3)


def _angle(C_a, C_b):
    """Rotation angle (rad) between two DCMs."""
    c = (float(np.vdot(C_a, C_b)) - 1.0) / 2.0  # trace(C_a C_b^T) = sum of the products
    return math.acos(min(1.0, max(-1.0, c)))


def _physical(r_c, C_wc, C_wb, P_w, limits):
    # scalar code: it runs for each of P3P's up to four solutions
    (rn, re, rd), C, P = r_c.tolist(), C_wc.tolist(), P_w.tolist()
    for pn, pe, pd in P:  # landmarks in front: (C_cw (p - r_c))_z > 0
        if not (pn - rn) * C[0][2] + (pe - re) * C[1][2] + (pd - rd) * C[2][2] > 0.0:
            return False
    (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = P
    u0, u1, u2 = b0 - a0, b1 - a1, b2 - a2
    v0, v1, v2 = c0 - a0, c1 - a1, c2 - a2
    n0, n1, n2 = u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0
    if n2 > 0.0:
        n0, n1, n2 = -n0, -n1, -n2  # point up (negative down)
    height = (n0 * (rn - a0) + n1 * (re - a1) + n2 * (rd - a2)) / math.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
    if not height > limits.min_height_m:
        return False
    roll = math.atan2(C_wb[2, 1], C_wb[2, 2])  # ZYX (frames.rpy_from_q), from the DCM
    pitch = -math.asin(min(1.0, max(-1.0, C_wb[2, 0])))
    return abs(math.degrees(roll)) <= limits.max_roll_deg and \
        abs(math.degrees(pitch)) <= limits.max_pitch_deg


def _same(a, b, range_m, limits):
    tol = max(limits.same_pos_m, limits.same_pos_frac * range_m)
    return (np.linalg.norm(a[0] - b[0]) <= tol
            and math.degrees(_angle(a[1], b[1])) <= limits.same_att_deg)


# Radon's 7-point rule for the unit disc (exact for polynomials to degree 5): the centre with
# weight 1/4 and six points at radius sqrt(2/3) with 1/8 each. Over the approach it matches a
# 4000-point sampling of the distorted ellipse to 4e-6 px (2e-5 px with k1 = -0.3), where the
# 61-point sampling it replaced was 3e-4 px off, at a ninth of the projections.
_DISC = np.vstack([[0.0, 0.0], math.sqrt(2.0 / 3.0) * np.column_stack(
    [np.cos(np.arange(6) * math.pi / 3.0), np.sin(np.arange(6) * math.pi / 3.0)])])
_DISC_W = np.array([0.25] + [0.125] * 6)


def centroid_bias_px(camera, r_cw_w, C_wc, landmark):
    """Raw-pixel centroid of a disc's image minus the image of its centre, (2,) px (zeros if the
    disc does not image to an ellipse). One landmark of :func:`centroid_biases_px`."""
    return centroid_biases_px(camera, r_cw_w, C_wc, np.asarray(landmark.position_w)[None],
                              np.array([landmark.diameter_m], dtype=float))[0]


def centroid_biases_px(camera, r_cw_w, C_wc, positions_w, diameters_m):
    """Centroid bias (n, 2) px of n discs (positions_w (n, 3) m, diameters_m (n,) m): the
    area-weighted centroid of each image ellipse after distortion (a 7-point quadrature of the
    distorted points, weighted by the distortion's area change, the determinant of its
    Jacobian), minus the distorted image of the disc's centre; zeros where a disc does not image
    to an ellipse. One projection call, with its Jacobian, for all discs (this runs every fix)."""
    c, M, ctr, ok = disc_ellipses(r_cw_w, C_wc, positions_w, diameters_m)
    n = len(c)
    bias = np.zeros((n, 2))
    if not ok.all():
        if not ok.any():
            return bias
        bias[ok] = centroid_biases_px(camera, r_cw_w, C_wc, np.asarray(positions_w)[ok],
                                      np.asarray(diameters_m)[ok])
        return bias
    # the ellipse is c + L (unit disc) with L L^T = 4 M: its Cholesky factor, written out
    l00 = np.sqrt(4.0 * M[:, 0, 0])
    l10 = 4.0 * M[:, 1, 0] / l00
    l11 = np.sqrt(np.maximum(4.0 * M[:, 1, 1] - l10 * l10, 0.0))
    k = len(_DISC)
    pts = np.ones((n * k + n, 1, 3))  # camera-frame points [x, y, 1]: the samples, the centres
    s = pts[:n * k, 0, :2].reshape(n, k, 2)
    s[..., 0] = c[:, None, 0] + _DISC[None, :, 0] * l00[:, None]
    s[..., 1] = c[:, None, 1] + _DISC[None, :, 0] * l10[:, None] + _DISC[None, :, 1] * l11[:, None]
    pts[n * k:, 0, :2] = ctr
    uv, jac = cv2.projectPoints(pts, _ZERO3, _ZERO3, camera.K, camera.dist)
    uv = uv.reshape(-1, 2)
    d = jac[:2 * n * k, 3:5].reshape(n * k, 2, 2)  # d uv / d (x, y): the translation columns
    w = (np.abs(d[:, 0, 0] * d[:, 1, 1] - d[:, 0, 1] * d[:, 1, 0]).reshape(n, k) * _DISC_W)
    cen = np.matmul(w[:, None, :], uv[:n * k].reshape(n, k, 2))[:, 0] / w.sum(1)[:, None]
    return cen - uv[n * k:]


_MAX_CONDITION = 1e12


def pixel_jacobian(camera, mount, r_cw_w, C_wc, P_w):
    """d state / d uv (6, 6) of the body state (north, east, down m, roll, pitch, yaw rad) with
    respect to the raw centroids (u_R, v_R, u_G, v_G, u_B, v_B) px, at the camera pose
    (r_cw_w (3,) m, C_wc (3, 3)) that images the points P_w (3, 3) m exactly; None if the
    projection is singular there (see the module docstring).

    The body shares the camera's dtheta and moves by ``dr + [(C_wb r_cb_b) x] dtheta``; roll,
    pitch, yaw change by ``J_E^-1 dtheta`` (:func:`camera_pose_jacobian` for dr, dtheta).
    """
    dpose = camera_pose_jacobian(camera, r_cw_w, C_wc, P_w)
    return None if dpose is None else _body_state_jacobian(mount, C_wc) @ dpose


def camera_pose_jacobian(camera, r_cw_w, C_wc, P_w):
    """d (dr, dtheta) / d uv (6, 6): the camera pose's change (position m, and the rotation
    ``C_wc -> (I + [dtheta x]) C_wc``, rad, both in the map frame) per raw pixel of the three
    centroids, at a pose that images P_w (3, 3) m exactly; None if the projection is singular.

    With that perturbation a point's camera coordinates change by
    ``-C_cw dr + C_cw [(p - r_c) x] dtheta``; through the projection's Jacobian (OpenCV's,
    distortion included) that is ``d uv = A (dr, dtheta)``, and P3P's solution moves by
    ``A^-1 d uv`` (implicit function theorem: three points, six equations, six unknowns).
    """
    d_w = P_w - r_cw_w
    C_cw = C_wc.T
    _, G = camera.project_jacobian(d_w @ C_wc)           # (3, 2, 3) px per m, camera frame
    GC = G @ C_cw                                         # (3, 2, 3) px per m, map frame
    S = np.zeros((3, 3, 3))                               # [d x] per point
    S[:, 0, 1], S[:, 0, 2], S[:, 1, 2] = -d_w[:, 2], d_w[:, 1], -d_w[:, 0]
    S[:, 1, 0], S[:, 2, 0], S[:, 2, 1] = d_w[:, 2], -d_w[:, 1], d_w[:, 0]
    A = np.concatenate([-GC, GC @ S], axis=2).reshape(6, 6)
    invertible, A_inv = cv2.invert(A, flags=cv2.DECOMP_LU)
    if not invertible:
        return None
    # numerically singular: a 1-norm condition beyond 1e12 (the approach spans 1e3-3e5; on the
    # danger cylinder itself it is ~1e18) leaves no digits in the covariance
    if float(np.abs(A).sum(0).max()) * float(np.abs(A_inv).sum(0).max()) > _MAX_CONDITION:
        return None
    return A_inv


def _body_state_jacobian(mount, C_wc):
    """d (r_b, roll, pitch, yaw) / d (dr, dtheta) (6, 6) of the camera pose's perturbation."""
    C_wb = C_wc @ mount.C_bc.T
    sp = min(1.0, max(-1.0, -float(C_wb[2, 0])))
    cp = math.sqrt(1.0 - sp * sp)
    yaw = math.atan2(C_wb[1, 0], C_wb[0, 0])
    cy, sy = math.cos(yaw), math.sin(yaw)
    T = np.zeros((6, 6))
    T[:3, :3] = _EYE3
    T[:3, 3:] = frames.skew(C_wb @ mount.r_cb_b)
    # the inverse of frames.theta_n_from_rpy_jacobian(pitch, yaw), written out
    T[3:, 3:] = [[cy / cp, sy / cp, 0.0], [-sy, cy, 0.0], [sp * cy / cp, sp * sy / cp, 1.0]]
    return T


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
        r_b, C_wb = body_pose_from_camera(s[0], s[1], mount)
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
            sd = table1_sd(_range(s[0], P_w))
            s_r2 = prior.sigma_pos ** 2 + sd[0] ** 2
            s_a2 = prior.sigma_att ** 2 + max(sd[2:]) ** 2
            dr = r_b - prior.r_bw_w
            d2 = float(dr @ dr) / s_r2 + _angle(C_wb, prior.C_wb) ** 2 / s_a2
            if d2 <= limits.gate_chi2:
                kept.append((d2, s, r_b, C_wb))
        kept.sort(key=lambda k: k[0])
        cands = [k[1:] for k in kept]
    else:
        cands = phys
    if not cands:
        return rejected(Reason.NO_CONSISTENT_SOLUTION)
    best = cands[0]
    rng = _range(best[0][0], P_w)
    if any(not _same(best[0], c[0], rng, limits) for c in cands[1:]):
        return rejected(Reason.AMBIGUOUS_SOLUTION)

    r_c, C_wc = best[0]
    dpose = camera_pose_jacobian(camera, r_c, C_wc, P_w)
    if dpose is None:
        return rejected(Reason.NO_CONSISTENT_SOLUTION)
    if correct_centroids:
        # one linear step: the pose of the centroids less their bias is A^-1 (-bias) away (the
        # bias is < 1 px: the step is within 1 mm of a second P3P at 170 m, 3 % of the sigma
        # of 0.1 px, and far closer beyond)
        step = dpose @ -centroid_biases_px(camera, r_c, C_wc, P_w, landmark_map.diameters_m).reshape(-1)
        r_c, C_wc = r_c + step[:3], cv2.Rodrigues(step[3:])[0] @ C_wc
    r_b, C_wb = body_pose_from_camera(r_c, C_wc, mount)
    rng = _range(r_c, P_w)
    if covariance is CovarianceMode.TABLE1:
        cov = table1_cov(rng)
    else:
        J = _body_state_jacobian(mount, C_wc) @ dpose
        cov = (J * sigma_px.reshape(-1) ** 2) @ J.T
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
