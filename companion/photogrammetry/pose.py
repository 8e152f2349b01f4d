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
                                                 detect, disc_ellipse_tuples, disc_ellipses)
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
    many P3P solutions survived the physical checks; uv_px: name -> (2,) raw centroids used;
    cov_bias (6, 6): the part of cov from the calibration and the mount (included in cov), errors
    that are the same fix after fix and that no averaging of fixes removes (None: none);
    jacobian (6, 6): d state / d uv of the fix (None: none), for a caller that knows of more pixel
    noise than the detector did (the image's motion over a rolling shutter's readout).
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
    cov_bias: np.ndarray | None = None
    jacobian: np.ndarray | None = None
    # to_pose_fix's results by touchdown point (a replay's prefetch makes them ahead)
    _pose_fixes: dict = dataclasses.field(default_factory=dict, init=False, repr=False)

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
        key = tuple(map(float, touchdown_lla))
        if key not in self._pose_fixes:
            self._pose_fixes[key] = self._pose_fix(key, PoseFix)
        return self._pose_fixes[key]

    def _pose_fix(self, touchdown_lla, PoseFix):
        lla0 = np.asarray(touchdown_lla, dtype=float)
        lat, lon, h = earth.lla_from_ned(self.r_bw_w, lla0).tolist()
        lat0, lon0, _ = lla0.tolist()
        C_nw = earth.C_en(lat, lon).T @ earth.C_en(lat0, lon0)
        T = np.eye(6)
        T[:3, :3] = C_nw
        return PoseFix(float(self.t), lat, lon, h, frames.q_from_C(C_nw @ self.C_wb),
                       T @ self.cov @ T.T)


def range_to_landmarks(r_cw_w, landmark_map):
    """Distance (m) from the camera (3,) m to the centroid of the landmarks."""
    return _range(np.asarray(r_cw_w, dtype=float).tolist(), landmark_map.centroid_w.tolist())


def _range(r_a, r_b):
    """Distance (m) between two points, 3 floats each (m)."""
    (an, ae, ad), (bn, be, bd) = r_a, r_b
    return math.sqrt((an - bn) ** 2 + (ae - be) ** 2 + (ad - bd) ** 2)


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
    return Prediction(uv, half, area, inside, span, r_c, float(prior.sigma_pos))


# -- P3P -----------------------------------------------------------------------------------------
# The solution search is scalar code: it runs for each of P3P's up to four solutions, and numpy's
# per-call cost (~1 us) would be most of its time. Its poses are (r_cw_w, C_wc) as 3 floats (m)
# and 3 rows of 3 floats; only the chosen one becomes arrays.

def _p3p(xy, P_w):
    """All P3P camera poses for normalised xy (3, 2) of points P_w (3, 3) m: a list of
    (r_cw_w, C_wc), floats (see above)."""
    try:
        n, rvecs, tvecs = cv2.solveP3P(np.ascontiguousarray(P_w, dtype=np.float64).reshape(3, 1, 3),
                                       np.ascontiguousarray(xy, dtype=np.float64).reshape(3, 1, 2),
                                       _EYE3, None, flags=cv2.SOLVEPNP_P3P)
    except cv2.error:
        return []
    out = []
    for rvec, tvec in zip(rvecs[:n], tvecs[:n], strict=True):
        # OpenCV's pose takes map points into the camera, x_c = C_cw x_w + t: the camera is at
        # r_c = -C_wc t
        (a, b, c), (d, e, f), (g, h, i) = cv2.Rodrigues(rvec)[0].tolist()  # C_cw
        t0, t1, t2 = tvec.ravel().tolist()
        r_c = (-(a * t0 + d * t1 + g * t2), -(b * t0 + e * t1 + h * t2), -(c * t0 + f * t1 + i * t2))
        # a non-finite entry of C_cw or t makes r_c non-finite
        if math.isfinite(r_c[0] + r_c[1] + r_c[2]):
            out.append((r_c, ((a, d, g), (b, e, h), (c, f, i))))
    return out


_EYE3 = np.eye(3)
_ZERO3 = np.zeros(3)


def _angle(C_a, C_b):
    """Rotation angle (rad) between two DCMs ((3, 3) arrays, or 3 rows of 3 floats)."""
    (a0, a1, a2), (a3, a4, a5), (a6, a7, a8) = C_a
    (b0, b1, b2), (b3, b4, b5), (b6, b7, b8) = C_b
    # trace(C_a C_b^T) = the sum of the elementwise products
    c = (a0 * b0 + a1 * b1 + a2 * b2 + a3 * b3 + a4 * b4 + a5 * b5 + a6 * b6 + a7 * b7 + a8 * b8
         - 1.0) / 2.0
    return math.acos(min(1.0, max(-1.0, c)))


def _physical(r_cw_w, C_wc, C_bc, P_w, up_w, limits):
    """The physical checks of one camera pose (r_cw_w, C_wc): every landmark of P_w (rows of
    3 floats, m) in front of the camera, the camera above their plane (up_w: its upward unit
    normal, 3 floats) by more than limits.min_height_m, and the body (``C_wb = C_wc C_bc^T``,
    C_bc the mount's, 3 rows of 3 floats) inside the flight envelope."""
    rn, re, rd = r_cw_w
    (_, _, z0), (_, _, z1), (_, _, z2) = C_wc  # the optical axis, map frame
    for pn, pe, pd in P_w:  # landmarks in front: (C_cw (p - r_c))_z > 0
        if not (pn - rn) * z0 + (pe - re) * z1 + (pd - rd) * z2 > 0.0:
            return False
    (an, ae, ad), (un, ue, ud) = P_w[0], up_w
    if not un * (rn - an) + ue * (re - ae) + ud * (rd - ad) > limits.min_height_m:
        return False
    w0, w1, w2 = C_wc[2]
    s20, s21, s22 = (w0 * b0 + w1 * b1 + w2 * b2 for b0, b1, b2 in C_bc)  # C_wb's last row
    roll = math.atan2(s21, s22)  # ZYX (frames.rpy_from_q), from the DCM
    pitch = -math.asin(min(1.0, max(-1.0, s20)))
    return abs(math.degrees(roll)) <= limits.max_roll_deg and \
        abs(math.degrees(pitch)) <= limits.max_pitch_deg


def _consistent(poses, prior, mount, centroid_w, limits):
    """The camera poses (r_cw_w, C_wc) inside the prior's gate (module docstring), nearest
    first. centroid_w: the landmarks' centroid, 3 floats, m."""
    x, y, z = mount.r_cb_c.tolist()
    pn, pe, pd = np.asarray(prior.r_bw_w, dtype=float).tolist()
    # C_wb = C_wc C_bc^T: the angle between two body attitudes is that between the cameras'
    C_wc_prior = (np.asarray(prior.C_wb, dtype=float) @ mount.C_bc).tolist()
    kept = []
    for pose in poses:
        r_c, ((c00, c01, c02), (c10, c11, c12), (c20, c21, c22)) = pose
        sd = table1_sd(_range(r_c, centroid_w))
        s_r2 = prior.sigma_pos ** 2 + sd[0] ** 2
        s_a2 = prior.sigma_att ** 2 + max(sd[2:]) ** 2
        # the body (r_c - C_wc r_cb_c) minus the prior's
        dn = r_c[0] - (c00 * x + c01 * y + c02 * z) - pn
        de = r_c[1] - (c10 * x + c11 * y + c12 * z) - pe
        dd = r_c[2] - (c20 * x + c21 * y + c22 * z) - pd
        d2 = (dn * dn + de * de + dd * dd) / s_r2 + _angle(pose[1], C_wc_prior) ** 2 / s_a2
        if d2 <= limits.gate_chi2:
            kept.append((d2, pose))
    kept.sort(key=lambda k: k[0])
    return [pose for _, pose in kept]


def _same(a, b, range_m, limits):
    """Whether two camera poses (r_cw_w, C_wc) are one solution (module docstring)."""
    (an, ae, ad), (bn, be, bd) = a[0], b[0]
    tol = max(limits.same_pos_m, limits.same_pos_frac * range_m)
    return (math.sqrt((an - bn) ** 2 + (ae - be) ** 2 + (ad - bd) ** 2) <= tol
            and math.degrees(_angle(a[1], b[1])) <= limits.same_att_deg)


# -- linearisation at the chosen pose: the centroid bias and the pose Jacobian --------------------
# Both need the projection's Jacobian (OpenCV's, distortion included): one projectPoints call
# serves them (:func:`_projection`), the landmarks' centres first, then the bias's samples.

# Radon's 7-point rule for the unit disc (exact for polynomials to degree 5): the centre with
# weight 1/4 and six points at radius sqrt(2/3) with 1/8 each. Over the approach it matches a
# 4000-point sampling of the distorted ellipse to 4e-6 px (2e-5 px with k1 = -0.3), where the
# 61-point sampling it replaced was 3e-4 px off, at a ninth of the projections.
_DISC = tuple(zip([0.0] + (math.sqrt(2.0 / 3.0) * np.cos(np.arange(6) * math.pi / 3.0)).tolist(),
                  [0.0] + (math.sqrt(2.0 / 3.0) * np.sin(np.arange(6) * math.pi / 3.0)).tolist(),
                  [0.25] + [0.125] * 6, strict=True))  # (x, y, weight)


def _projection(camera, r_cw_w, C_wc, P_w, diameters_m=None):
    """Raw pixels and their Jacobian of the landmarks P_w (n rows of 3 floats, m) seen from the
    camera pose (r_cw_w: 3 floats, m; C_wc: 3 rows of 3 floats), followed, if diameters_m (n
    floats, m) is given, by the quadrature samples of each disc that images to an ellipse.

    Returns (d_w: the landmarks less the camera, rows of 3 floats, m, map frame; imaged: the
    sampled discs' indices; uv (n + 7 len(imaged), 2) px; jac (2 (n + 7 len(imaged)), 3):
    d (u, v) / d (camera-frame point), the translation columns of projectPoints).
    """
    rn, re, rd = r_cw_w
    (c00, c01, c02), (c10, c11, c12), (c20, c21, c22) = C_wc
    d_w = [(pn - rn, pe - re, pd - rd) for pn, pe, pd in P_w]
    points = []  # camera frame, flat: C_wc^T d for the landmarks, then [x, y, 1] samples
    for g0, g1, g2 in d_w:
        points += (c00 * g0 + c10 * g1 + c20 * g2, c01 * g0 + c11 * g1 + c21 * g2,
                   c02 * g0 + c12 * g1 + c22 * g2)
    imaged = []
    if diameters_m is not None:
        for k, ellipse in enumerate(disc_ellipse_tuples(r_cw_w, C_wc, P_w, diameters_m)):
            if ellipse is None:
                continue
            imaged.append(k)
            (cx, cy), (m00, m01, m11), _ = ellipse
            # the ellipse is c + L (unit disc) with L L^T = 4 M: its Cholesky factor, written out
            l00 = math.sqrt(4.0 * m00)
            l10 = 4.0 * m01 / l00
            l11 = math.sqrt(max(4.0 * m11 - l10 * l10, 0.0))
            for x, y, _ in _DISC:
                points += (cx + x * l00, cy + x * l10 + y * l11, 1.0)
    uv, jac = cv2.projectPoints(np.array(points, dtype=float).reshape(-1, 1, 3), _ZERO3, _ZERO3,
                                camera.K, camera.dist)
    return d_w, imaged, uv.reshape(-1, 2), jac[:, 3:6]


def _biases(n, imaged, uv, jac):
    """Centroid biases (n, 2) px from :func:`_projection`'s output for n landmarks: per sampled
    disc the samples' pixels weighted by the quadrature weight times the distortion's area
    change (the determinant of d (u, v) / d (x, y)), minus the pixel of the disc's centre."""
    bias = [0.0, 0.0] * n
    if imaged:
        centres = uv[:n].tolist()
        samples = iter(uv[n:].tolist())
        rows = iter(jac[2 * n:, :2].tolist())  # per sample (du/dx, du/dy) then (dv/dx, dv/dy)
        for k in imaged:
            w_sum = u_sum = v_sum = 0.0
            # the shared iterators move on to the next disc's samples (hence not strict)
            for (_, _, weight), (a, b), (c, d), (u, v) in zip(_DISC, rows, rows, samples,
                                                              strict=False):
                w = abs(a * d - b * c) * weight
                w_sum += w
                u_sum += w * u
                v_sum += w * v
            u0, v0 = centres[k]
            bias[2 * k:2 * k + 2] = u_sum / w_sum - u0, v_sum / w_sum - v0
    return np.array(bias).reshape(n, 2)


def _pose_matrix(d_w, jac, C_wc):
    """A (6, 6) of :func:`camera_pose_jacobian`, px per (m, rad), from :func:`_projection`'s d_w
    and jac (the first six rows: the three landmarks) at C_wc (3 rows of 3 floats).

    A row ``g^T`` of the projection's Jacobian (px per m, camera frame) gives the row
    ``[-a^T, (a x d)^T]`` of A, with ``a = C_wc g`` and ``d = p - r_c`` (``a^T [d x] = (a x d)^T``).
    """
    (c00, c01, c02), (c10, c11, c12), (c20, c21, c22) = C_wc
    g = jac[:6].tolist()
    A = []
    for k, (d0, d1, d2) in enumerate(d_w):
        for g0, g1, g2 in g[2 * k:2 * k + 2]:
            a0 = c00 * g0 + c01 * g1 + c02 * g2
            a1 = c10 * g0 + c11 * g1 + c12 * g2
            a2 = c20 * g0 + c21 * g1 + c22 * g2
            A += (-a0, -a1, -a2, a1 * d2 - a2 * d1, a2 * d0 - a0 * d2, a0 * d1 - a1 * d0)
    return np.array(A, dtype=float).reshape(6, 6)


_MAX_CONDITION = 1e12


def _inverse(A):
    """A^-1 (6, 6), or None if A is singular or numerically so: a 1-norm condition beyond 1e12
    (the approach spans 1e3-3e5; on the danger cylinder itself it is ~1e18) leaves no digits
    in the covariance."""
    invertible, A_inv = cv2.invert(A, flags=cv2.DECOMP_LU)
    if not invertible:
        return None
    if float(np.abs(A).sum(0).max()) * float(np.abs(A_inv).sum(0).max()) > _MAX_CONDITION:
        return None
    return A_inv


def centroid_bias_px(camera, r_cw_w, C_wc, landmark):
    """Raw-pixel centroid of a disc's image minus the image of its centre, (2,) px (zeros if the
    disc does not image to an ellipse). One landmark of :func:`centroid_biases_px`."""
    return centroid_biases_px(camera, r_cw_w, C_wc, np.asarray(landmark.position_w)[None],
                              np.array([landmark.diameter_m], dtype=float))[0]


def centroid_biases_px(camera, r_cw_w, C_wc, positions_w, diameters_m):
    """Centroid bias (n, 2) px of n discs (positions_w (n, 3) m, diameters_m (n,) m) seen from
    the camera pose (r_cw_w (3,) m, C_wc (3, 3)): the area-weighted centroid of each image
    ellipse after distortion (a 7-point quadrature of the distorted points, weighted by the
    distortion's area change, the determinant of its Jacobian), minus the distorted image of
    the disc's centre; zeros where a disc does not image to an ellipse. One projection call,
    with its Jacobian, for all discs (this runs every fix)."""
    P = np.asarray(positions_w, dtype=float).reshape(-1, 3).tolist()
    _, imaged, uv, jac = _projection(camera, np.asarray(r_cw_w, dtype=float).tolist(),
                                     np.asarray(C_wc, dtype=float).tolist(), P,
                                     np.ravel(diameters_m).tolist())
    return _biases(len(P), imaged, uv, jac)


def camera_pose_jacobian(camera, r_cw_w, C_wc, P_w):
    """d (dr, dtheta) / d uv (6, 6): the camera pose's change (position m, and the rotation
    ``C_wc -> (I + [dtheta x]) C_wc``, rad, both in the map frame) per raw pixel of the three
    centroids, at a pose (r_cw_w (3,) m, C_wc (3, 3)) that images P_w (3, 3) m exactly; None if
    the projection is singular.

    With that perturbation a point's camera coordinates change by
    ``-C_cw dr + C_cw [(p - r_c) x] dtheta``; through the projection's Jacobian (OpenCV's,
    distortion included) that is ``d uv = A (dr, dtheta)``, and P3P's solution moves by
    ``A^-1 d uv`` (implicit function theorem: three points, six equations, six unknowns).
    """
    C = np.asarray(C_wc, dtype=float).tolist()
    d_w, _, _, jac = _projection(camera, np.asarray(r_cw_w, dtype=float).tolist(), C,
                                 np.asarray(P_w, dtype=float).tolist())
    return _inverse(_pose_matrix(d_w, jac, C))


def pixel_jacobian(camera, mount, r_cw_w, C_wc, P_w):
    """d state / d uv (6, 6) of the body state (north, east, down m, roll, pitch, yaw rad) with
    respect to the raw centroids (u_R, v_R, u_G, v_G, u_B, v_B) px, at the camera pose
    (r_cw_w (3,) m, C_wc (3, 3)) that images the points P_w (3, 3) m exactly; None if the
    projection is singular there (see the module docstring).

    The body shares the camera's dtheta and moves by ``dr + [(C_wb r_cb_b) x] dtheta``; roll,
    pitch, yaw change by ``J_E^-1 dtheta`` (:func:`camera_pose_jacobian` for dr, dtheta).
    """
    dpose = camera_pose_jacobian(camera, r_cw_w, C_wc, P_w)
    return None if dpose is None else _body_state_jacobian(C_wc @ mount.C_bc.T, mount) @ dpose


def _body_state_jacobian(C_wb, mount):
    """d (r_b, roll, pitch, yaw) / d (dr, dtheta) (6, 6) of the camera pose's perturbation, at
    the body attitude C_wb (3, 3)."""
    (c00, c01, c02), (c10, c11, c12), (c20, c21, c22) = C_wb.tolist()
    x, y, z = np.asarray(mount.r_cb_b, dtype=float).tolist()
    ln, le, ld = c00 * x + c01 * y + c02 * z, c10 * x + c11 * y + c12 * z, c20 * x + c21 * y + c22 * z
    sp = min(1.0, max(-1.0, -c20))
    cp = math.sqrt(1.0 - sp * sp)
    yaw = math.atan2(c10, c00)
    cy, sy = math.cos(yaw), math.sin(yaw)
    # the position rows: dr + [(C_wb r_cb_b) x] dtheta; the angle rows: the inverse of
    # frames.theta_n_from_rpy_jacobian(pitch, yaw), written out
    return np.array([1.0, 0.0, 0.0, 0.0, -ld, le,
                     0.0, 1.0, 0.0, ld, 0.0, -ln,
                     0.0, 0.0, 1.0, -le, ln, 0.0,
                     0.0, 0.0, 0.0, cy / cp, sy / cp, 0.0,
                     0.0, 0.0, 0.0, -sy, cy, 0.0,
                     0.0, 0.0, 0.0, sp * cy / cp, sp * sy / cp, 1.0]).reshape(6, 6)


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
    return select(candidates(t, uv_px, sigma_px, camera, mount, landmark_map, covariance, limits,
                             correct_centroids), prior, limits)


class Candidates:
    """What :func:`solve` finds in three centroids before it looks at a prior: the P3P camera
    poses (r_cw_w, C_wc as floats) that pass the physical checks, and the fix each one gives if
    it is the solution (made on first use by :meth:`fix`: solve needs one, a prefetch all of
    them). Built by :func:`candidates`; the prior then picks in :func:`select`."""

    def __init__(self, t, uv_px, sigma_px, camera, mount, landmark_map, covariance, correct_centroids, poses):
        self.t, self.uv_px, self.sigma_px = t, uv_px, sigma_px
        self.camera, self.mount, self.landmark_map = camera, mount, landmark_map
        self._covariance, self._correct_centroids = covariance, correct_centroids
        self.poses = poses
        self.fixes = {}  # index in poses -> PsFix

    def rejected(self, reason):
        """The PsFix of a frame that gave no fix, for reason."""
        return PsFix(self.t, reason, n_solutions=len(self.poses),
                     uv_px=dict(zip(self.landmark_map.names, self.uv_px, strict=True)))

    def fix(self, i):
        """The PsFix of pose i as the solution (memoised)."""
        if i not in self.fixes:
            self.fixes[i] = self._make_fix(*self.poses[i])
        return self.fixes[i]

    def _make_fix(self, r_c, C_wc):
        camera, mount, landmark_map = self.camera, self.mount, self.landmark_map
        P = landmark_map.positions_w.tolist()
        centroid_w = landmark_map.centroid_w.tolist()
        d_w, imaged, uv, jac = _projection(camera, r_c, C_wc, P, landmark_map.diameters_m.tolist()
                                           if self._correct_centroids else None)
        dpose = _inverse(_pose_matrix(d_w, jac, C_wc))
        if dpose is None:
            return self.rejected(Reason.NO_CONSISTENT_SOLUTION)
        r_c, C_wc = np.array(r_c), np.array(C_wc)
        if self._correct_centroids:
            # one linear step: the pose of the centroids less their bias is A^-1 (-bias) away (the
            # bias is < 1 px: the step is within 1 mm of a second P3P at 170 m, 3 % of the sigma
            # of 0.1 px, and far closer beyond)
            step = dpose @ -_biases(len(P), imaged, uv, jac).reshape(-1)
            r_c, C_wc = r_c + step[:3], cv2.Rodrigues(step[3:])[0] @ C_wc
        r_b, C_wb = body_pose_from_camera(r_c, C_wc, mount)
        rng = _range(r_c.tolist(), centroid_w)
        if self._covariance is CovarianceMode.TABLE1:
            cov, cov_bias, J = table1_cov(rng), None, None
        else:
            J_body = _body_state_jacobian(C_wb, mount)
            J = J_body @ dpose
            cov, cov_bias = _pixel_cov(J, self.uv_px, self.sigma_px, camera)
            if mount.sd > 0.0:
                J_att = J_body[:, 3:]
                cov_bias = cov_bias + (mount.sd * mount.sd) * (J_att @ J_att.T)
            cov = cov + cov_bias
        cov = 0.5 * (cov + cov.T)
        used = dict(zip(landmark_map.names, self.uv_px, strict=True))
        return PsFix(self.t, Reason.ACCEPTED, r_b, C_wb, cov, rng, None, len(self.poses), used, cov_bias, J)


def _pixel_cov(J, uv_px, sigma_px, camera):
    """The fix's covariance (6, 6) through J = d state / d uv (6, 6): (from the centroids' own
    sigmas (3, 2) px, independent; from the calibration's), the second zero when it has none. A
    focal-length scale error (camera.focal_sd, relative) moves every centroid away from the
    principal point by (uv - c) times it, a principal-point error (principal_point_sd_px) moves
    them all alike: errors common to the three centroids, correlated across them."""
    J_sd = J * np.asarray(sigma_px, dtype=float).reshape(-1)
    cov = J_sd @ J_sd.T
    bias = np.zeros((6, 6))
    if camera.focal_sd > 0.0 or camera.principal_point_sd_px > 0.0:
        G = np.zeros((6, 3))
        G[:, 0] = (np.asarray(uv_px, dtype=float) - (camera.K[0, 2], camera.K[1, 2])).reshape(-1) * camera.focal_sd
        G[0::2, 1] = camera.principal_point_sd_px
        G[1::2, 2] = camera.principal_point_sd_px
        J_c = J @ G
        bias = J_c @ J_c.T
    return cov, bias


def candidates(t, uv_px, sigma_px, camera, mount, landmark_map, covariance=CovarianceMode.PIXEL,
               limits=PoseLimits(), correct_centroids=True):
    """The prior-free part of :func:`solve` (same parameters): a :class:`Candidates`."""
    uv_px = np.asarray(uv_px, dtype=float).reshape(3, 2)
    sigma_px = np.asarray(sigma_px, dtype=float).reshape(3, 2)
    if not np.isfinite(uv_px).all():
        raise ValueError("uv_px: must be finite")
    C_bc, P, up_w = mount.C_bc.tolist(), landmark_map.positions_w.tolist(), landmark_map.up_w.tolist()
    poses = [s for s in _p3p(camera.normalised_from_px(uv_px), landmark_map.positions_w)
             if _physical(*s, C_bc, P, up_w, limits)]
    return Candidates(t, uv_px, sigma_px, camera, mount, landmark_map, covariance, correct_centroids, poses)


def select(cands, prior=None, limits=PoseLimits()):
    """The PsFix of a :class:`Candidates`: the one pose inside the prior's gate (any pose without
    a prior), nearest first, or the reason there is none (none: no consistent solution; two
    that are not the same solution: ambiguous)."""
    poses = cands.poses
    centroid_w = cands.landmark_map.centroid_w.tolist()
    kept = poses if not poses or prior is None else _consistent(poses, prior, cands.mount, centroid_w, limits)
    if not kept:
        return cands.rejected(Reason.NO_CONSISTENT_SOLUTION)
    best = kept[0]
    rng = _range(best[0], centroid_w)
    if any(not _same(best, c, rng, limits) for c in kept[1:]):
        return cands.rejected(Reason.AMBIGUOUS_SOLUTION)
    return cands.fix(next(i for i, pose in enumerate(poses) if pose is best))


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
