"""Finding the landmarks R, G, B in a BGR frame: colour classes, components, sub-pixel centroids.

The landmarks are flat painted discs on the ground (map frame w, NED about the touchdown point).
Seen from a glide slope a disc is a flat ellipse: 10 m at 1 km and 5 deg is ~18 x 1.5 px with the
default camera, so every step is written for blobs of a few pixels.

Pipeline (:func:`detect`)
-------------------------
1. **Image check**: 8-bit, 3 channels, the calibrated size, not black, not blown out
   (else ``bad_image``).
2. **Colour classes**: one HSV conversion; per landmark ``cv2.inRange`` on its hue/saturation/
   value box (hue boxes with lo > hi wrap through 0, as red needs). Hue and saturation do not
   change with exposure, so a 3x exposure change keeps the classes. The classes are packed as
   bits into one label image (no morphology: it would erase a 1.5-px-tall disc).
3. **One connected-components pass** over the packed image (``connectedComponentsWithStats``).
4. **Sub-pixel centroid** of each candidate in a window around its box: weights are the pixel
   chroma (max - min of B, G, R) above the local background for pixels of the right hue, so the
   partly covered edge pixels count by how much of them the disc covers (area averaging). The
   weighted second moments give the blob's axes; the centroid's sigma comes from the background
   noise propagated through the centroid formula.
5. **Identification**: one candidate per colour. With a :class:`Prediction` (from the prior
   pose) candidates must lie in the search window and match the expected apparent area; the
   nearest wins unless a second one is as good (``landmark_ambiguous``). Without one, the three
   discs must look alike for their size: the combination with the most consistent apparent
   size per metre of diameter wins, unless the runner-up is within a factor 1.5.

With a prediction whose windows are small, only the windows are searched (tracking, ~1 ms).

The centroid of a perspective image of a disc is not the image of the disc's centre; the bias
is computed from the disc's image conic (:func:`disc_ellipse`) and removed in
:mod:`companion.photogrammetry.pose`, where the pose is known.

Rejection reasons (:class:`~companion.reasons.Reason`, the wire strings in parentheses), per
landmark, and for the frame the first in this order: ``bad_image``, ``out_of_frame``
(predicted outside the frame, or the chosen blob touches the border), ``too_small`` (a blob,
or the prediction, below ``min_area_px`` or thinner than ``min_minor_px``),
``landmark_ambiguous`` (two or more equally good blobs), ``landmark_missing`` (nothing of
that colour).
"""

import dataclasses
import functools
import itertools
import math

import cv2
import numpy as np

from companion.reasons import Reason


# -- map ------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True, slots=True)
class ColorRange:
    """An HSV box in OpenCV units (H 0-179, S and V 0-255); ``h[0] > h[1]`` wraps through 0."""

    h: tuple
    s: tuple = (90, 255)
    v: tuple = (40, 255)

    def hue_contains(self, hue, margin=0):
        """Boolean mask of hue values (any shape, OpenCV units) inside the hue box +- margin."""
        lo, hi = self.h[0] - margin, self.h[1] + margin
        if self.h[0] <= self.h[1]:
            return (hue >= lo) & (hue <= hi)
        return (hue >= lo % 180) | (hue <= hi)


NAMED_COLORS = {
    "red": ColorRange((170, 8)),
    "green": ColorRange((40, 85)),
    "blue": ColorRange((100, 130)),
}


@dataclasses.dataclass(frozen=True, slots=True, eq=False)
class Landmark:
    """A flat disc on the ground. position_w (3,) m in the map frame; diameter_m > 0."""

    name: str
    position_w: np.ndarray
    diameter_m: float
    color: ColorRange


@dataclasses.dataclass(frozen=True, slots=True, eq=False)
class LandmarkMap:
    """The three landmarks, in the order R, G, B (see :mod:`companion.config` for the file)."""

    landmarks: tuple
    # built once (every frame asks for them several times); read-only
    _positions_w: np.ndarray = dataclasses.field(init=False, repr=False)
    _diameters_m: np.ndarray = dataclasses.field(init=False, repr=False)
    _centroid_w: np.ndarray = dataclasses.field(init=False, repr=False)
    _up_w: np.ndarray = dataclasses.field(init=False, repr=False)
    _names: tuple = dataclasses.field(init=False, repr=False)

    def __post_init__(self):
        P = np.array([lm.position_w for lm in self.landmarks], dtype=float).reshape(-1, 3)
        D = np.array([lm.diameter_m for lm in self.landmarks], dtype=float)
        centroid = P.sum(0) / len(P)
        up = np.full(3, np.nan)
        if len(P) >= 3:
            normal = np.cross(P[1] - P[0], P[2] - P[0])
            norm = math.sqrt(float(normal @ normal))
            if norm > 0.0:
                up = (-normal if normal[2] > 0.0 else normal) / norm  # up: negative down
        for name, value in (("_positions_w", P), ("_diameters_m", D), ("_centroid_w", centroid),
                            ("_up_w", up)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "_names", tuple(lm.name for lm in self.landmarks))

    @property
    def names(self):
        """The landmarks' names, in the map's order."""
        return self._names

    @property
    def positions_w(self):
        """(3, 3) m, one row per landmark, map frame (read-only)."""
        return self._positions_w

    @property
    def diameters_m(self):
        """(3,) m, one per landmark (read-only)."""
        return self._diameters_m

    @property
    def centroid_w(self):
        """(3,) m, the mean of the landmarks' positions, map frame (read-only)."""
        return self._centroid_w

    @property
    def up_w(self):
        """(3,) unit normal of the plane through the first three landmarks, pointing up
        (negative down), map frame (read-only); NaN if they are collinear or fewer (then no
        camera is above the plane)."""
        return self._up_w

    @property
    def circumcircle(self):
        """Horizontal circle through the three landmarks: (centre north-east (2,) m, radius m).

        The vertical cylinder on it is P3P's danger cylinder: a camera on it sees a degenerate
        configuration (solutions merge, the Jacobian is singular)."""
        p = self.positions_w[:, :2]
        a, b, c = p
        d = 2.0 * (a[0] * (b[1] - c[1]) + b[0] * (c[1] - a[1]) + c[0] * (a[1] - b[1]))
        sq = (p ** 2).sum(1)
        ux = (sq[0] * (b[1] - c[1]) + sq[1] * (c[1] - a[1]) + sq[2] * (a[1] - b[1])) / d
        uy = (sq[0] * (c[0] - b[0]) + sq[1] * (a[0] - c[0]) + sq[2] * (b[0] - a[0])) / d
        centre = np.array([ux, uy])
        return centre, float(np.linalg.norm(a - centre))


# -- geometry of a disc's image ---------------------------------------------------------------------

def disc_ellipse(r_cw_w, C_wc, landmark):
    """The image of a horizontal disc in undistorted normalised coordinates.

    r_cw_w: (3,) camera position, m, map frame; C_wc: (3, 3) camera-to-map DCM.
    Returns (centroid (2,), second moments (2, 2), centre (2,)): the area centroid of the
    image ellipse, its second-moment matrix (a uniform ellipse of semi-axes a, b has
    eigenvalues a^2/4, b^2/4), and the projection of the disc's centre; or None when the disc
    does not image to an ellipse (it crosses the camera's plane or lies behind it).
    One landmark of :func:`disc_ellipses`.
    """
    c, M, ctr, ok = disc_ellipses(r_cw_w, C_wc, np.asarray(landmark.position_w, dtype=float)[None],
                                  np.array([landmark.diameter_m], dtype=float))
    return (c[0], M[0], ctr[0]) if ok[0] else None


def disc_ellipses(r_cw_w, C_wc, positions_w, diameters_m):
    """The images of n horizontal discs (the per-frame path needs all three at once).

    r_cw_w: (3,) camera position, m, map frame; C_wc: (3, 3) camera-to-map DCM;
    positions_w: (n, 3) disc centres, m, map frame; diameters_m: (n,) m.
    Returns (centroid (n, 2), second moments (n, 2, 2), centre (n, 2), ok (n,) bool), in
    undistorted normalised coordinates; rows where ok is False (the disc crosses the camera's
    plane or lies behind it) hold NaN. The arrays of :func:`disc_ellipse_tuples`.
    """
    rows = disc_ellipse_tuples(np.asarray(r_cw_w, dtype=float).tolist(),
                               np.asarray(C_wc, dtype=float).tolist(),
                               np.asarray(positions_w, dtype=float).reshape(-1, 3).tolist(),
                               np.ravel(diameters_m).tolist())
    n = len(rows)
    c, M, ctr = np.full((n, 2), np.nan), np.full((n, 2, 2), np.nan), np.full((n, 2), np.nan)
    ok = np.zeros(n, bool)
    for i, row in enumerate(rows):
        if row is not None:
            ok[i] = True
            c[i], (m00, m01, m11), ctr[i] = row
            M[i] = ((m00, m01), (m01, m11))
    return c, M, ctr, ok


def disc_ellipse_tuples(r_cw_w, C_wc, positions_w, diameters_m):
    """:func:`disc_ellipses` as floats, for the per-frame scalar code.

    r_cw_w: 3 floats, m; C_wc: 3 rows of 3 floats; positions_w: n rows of 3 floats, m;
    diameters_m: n floats, m. Returns a list of n: None where the disc does not image to an
    ellipse, else ((centroid x, y), (second moments m00, m01, m11), (centre x, y)).

    The disc lies in the plane ``d = const`` through its centre; the plane-to-image homography
    ``H = C_cw [e_1, e_2, p - r_c]`` (the map's north and east axes and the disc's centre, in the
    camera frame) maps the circle's conic Q to ``H^-T Q H^-1`` (Hartley & Zisserman
    sec. 2.2.3), whose centre is the area centroid - not the image of the disc's centre. The
    inverse is written out: ``H^-1 = [e_1, e_2, p - r_c]^-1 C_wc``.
    """
    out = []
    # scalar code: three discs a frame, and numpy's per-call cost would be most of the time
    (c10, c11, c12), (c20, c21, c22), (c30, c31, c32) = C_wc
    rn, re, rd = r_cw_w
    for (pn, pe, pd), diam in zip(positions_w, diameters_m, strict=True):
        out.append(None)
        g1, g2, g3 = pn - rn, pe - re, pd - rd   # centre - camera, map axes
        tz = g1 * c12 + g2 * c22 + g3 * c32   # the centre's camera z, (C_wc^T g)_z
        if g3 == 0.0 or not tz > 0.0:
            continue
        # rows of H^-1 = [e_1, e_2, g]^-1 C_wc: h1 = c1 - (g1/g3) c3, h2 = c2 - (g2/g3) c3,
        # h3 = c3 / g3 (c_i the rows of C_wc); Cq = h1 h1^T + h2 h2^T - rad^2 h3 h3^T
        a1, a2 = g1 / g3, g2 / g3
        h10, h11, h12 = c10 - a1 * c30, c11 - a1 * c31, c12 - a1 * c32
        h20, h21, h22 = c20 - a2 * c30, c21 - a2 * c31, c22 - a2 * c32
        kap = 0.25 * diam * diam / (g3 * g3)
        a00 = h10 * h10 + h20 * h20 - kap * c30 * c30
        a01 = h10 * h11 + h20 * h21 - kap * c30 * c31
        a11 = h11 * h11 + h21 * h21 - kap * c31 * c31
        b0 = h10 * h12 + h20 * h22 - kap * c30 * c32
        b1 = h11 * h12 + h21 * h22 - kap * c31 * c32
        det = a00 * a11 - a01 * a01
        if not det > 0.0:
            continue
        # the conic's sign is free: make A positive definite (flip), then the ellipse is real
        # iff k = x0^T A x0 - c > 0; k is the Schur complement -det(Cq) / det(A), and
        # det(Cq) = det(Q) / det(H)^2 = -rad^2 / g3^2 exactly (H = C_cw [e_1, e_2, g]), so
        # k needs no difference of the nearly equal x0^T A x0 and c of a grazing view
        flip = -1.0 if a00 < 0.0 else 1.0
        k = flip * kap / det
        if not k > 0.0:
            continue
        s = flip * k / (4.0 * det)   # inv(A / k) / 4 = k adj(A) / (4 det)
        tx = g1 * c10 + g2 * c20 + g3 * c30
        ty = g1 * c11 + g2 * c21 + g3 * c31
        out[-1] = (((a01 * b1 - a11 * b0) / det, (a01 * b0 - a00 * b1) / det),
                   (s * a11, -s * a01, s * a00), (tx / tz, ty / tz))
    return out


@dataclasses.dataclass(frozen=True, slots=True, eq=False)
class Prediction:
    """Where the landmarks should appear, from a prior pose (see ``pose.predict``).

    uv_px (3, 2) predicted centroids, raw pixels; half_px (3, 2) search half-widths (u, v);
    area_px (3,) expected blob areas; in_frame (3,) bool: the predicted blob lies inside the
    image (a window that reaches into the image is searched all the same); area_span (3,) or
    None: the factor by which the prior's position sigma can move the area either way (its
    n-sigma: ``area_px / span`` to ``area_px * span``; None: 1). Rows in the map's order.
    """

    uv_px: np.ndarray
    half_px: np.ndarray
    area_px: np.ndarray
    in_frame: np.ndarray
    area_span: np.ndarray | None = None


# -- detections -------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True, slots=True, eq=False)
class Detection:
    """One landmark found in a frame.

    uv_px (2,) sub-pixel centroid, raw image pixels (pixel centres at integers); sigma_px (2,)
    its one-sigma in u and v; area_px the blob's area in full-pixel equivalents; axes_px (2,)
    major and minor axis lengths (full, px) from the second moments; touches_border: the
    blob's window reaches the image edge.
    """

    name: str
    uv_px: np.ndarray
    sigma_px: np.ndarray
    area_px: float
    axes_px: np.ndarray
    touches_border: bool = False


@dataclasses.dataclass(frozen=True, slots=True, eq=False)
class DetectionResult:
    """reason (Reason.ACCEPTED when all three are found); detections: name -> Detection for the
    landmarks found; per_landmark: name -> Reason for each landmark (ACCEPTED if found);
    windowed: True if only the prediction's windows were searched."""

    reason: Reason
    detections: dict
    per_landmark: dict
    windowed: bool = False


@dataclasses.dataclass(frozen=True, slots=True)
class DetectorConfig:
    """Detector thresholds.

    min_area_px: smallest blob (full-pixel equivalents) that gives a usable centroid;
    min_minor_px: thinnest blob (minor axis, px): a sliver under ~1 px spreads its edge over
    rows the colour classes miss, and its centroid along the sliver biases by pixels;
    area_ratio: accepted measured/expected area range when a prediction is given;
    ambiguity_ratio: a runner-up within this factor of the best score makes a colour ambiguous;
    window_max_frac: windows larger than this fraction of the frame mean a full-frame search;
    dark_v, bright_frac: a frame whose median V is below dark_v, or with more than bright_frac
    of its pixels saturated in all channels, is bad_image; sigma_floor_px: centroid sigma floor
    (model error of area averaging and the residual of the perspective correction);
    hue_margin: extra hue around the class box when weighting edge pixels; extra_sd_px: added
    in quadrature to every centroid sigma for what the noise model does not see - set it for
    compressed video (docs/photogrammetry.md, "JPEG": 0.1 px for quality 90 with 4:4:4
    chroma; JPEG's usual 4:2:0 chroma subsampling moves colour centroids by 0.2-0.4 px at
    quality 90 and 1 px at 75).
    """

    min_area_px: float = 2.0
    min_minor_px: float = 0.8
    area_ratio: tuple = (0.25, 4.0)
    ambiguity_ratio: float = 1.5
    window_max_frac: float = 0.25
    dark_v: float = 12.0
    bright_frac: float = 0.5
    sigma_floor_px: float = 0.05
    extra_sd_px: float = 0.0
    hue_margin: int = 8
    max_candidates: int = 6


_KERNEL3 = np.ones((3, 3), np.uint8)
_KERNEL_GATE = np.ones((3, 7), np.uint8)
_REASON_ORDER = (Reason.OUT_OF_FRAME, Reason.TOO_SMALL, Reason.LANDMARK_AMBIGUOUS,
                 Reason.LANDMARK_MISSING)


def check_image(image, camera, config=DetectorConfig()):
    """None if the frame is usable, else the Reason (bad_image). image: (H, W, 3) uint8 BGR."""
    if (not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3
            or image.shape[2] != 3 or image.shape[:2] != (camera.height_px, camera.width_px)):
        return Reason.BAD_IMAGE
    # a 1/32 nearest-neighbour thumbnail (every 32nd pixel when the size divides: 900 of a
    # 1280 x 720 frame, each a cache miss) and OpenCV's per-channel max/min (numpy's reduction
    # over a 3-long axis alone costs ~0.1 ms)
    thumb = cv2.resize(image, (max(image.shape[1] // 32, 1), max(image.shape[0] // 32, 1)),
                       interpolation=cv2.INTER_NEAREST)
    b, g, r = cv2.split(thumb)
    v = cv2.max(cv2.max(b, g), r).ravel()
    n = v.size
    mid = np.partition(v, [(n - 1) // 2, n // 2])  # the median's order statistics
    if 0.5 * (float(mid[(n - 1) // 2]) + float(mid[n // 2])) < config.dark_v:
        return Reason.BAD_IMAGE
    low = cv2.min(cv2.min(b, g), r)
    if cv2.countNonZero(cv2.compare(low, 250, cv2.CMP_GE)) > config.bright_frac * n:
        return Reason.BAD_IMAGE
    return None


def _median0(a):
    """np.median(a, axis=0) of a 2-D a, by a sort (np.median's overhead is ~10 us a call)."""
    s = np.sort(a, axis=0)
    n = s.shape[0]
    return 0.5 * (s[(n - 1) // 2] + s[n // 2])


def _median1(a):
    """np.median of a 1-D array, as a float."""
    s = np.sort(a)
    n = s.shape[0]
    return 0.5 * (float(s[(n - 1) // 2]) + float(s[n // 2]))


def _in_range(hsv, color):
    s, v = color.s, color.v
    if color.h[0] <= color.h[1]:
        return cv2.inRange(hsv, (color.h[0], s[0], v[0]), (color.h[1], s[1], v[1]))
    return cv2.bitwise_or(cv2.inRange(hsv, (color.h[0], s[0], v[0]), (179, s[1], v[1])),
                          cv2.inRange(hsv, (0, s[0], v[0]), (color.h[1], s[1], v[1])))


@dataclasses.dataclass(slots=True)
class _Candidate:
    uv: np.ndarray
    sigma: np.ndarray
    area: float
    axes: np.ndarray
    border: bool


def _measure(bgr, classes, labels, label, bit, box, origin, full_shape, config, only=False):
    """Weighted centroid and moments of one component. box: (x, y, w, h) in the array's pixels;
    origin: (x0, y0) of the array in the frame; full_shape: (H, W) of the frame; only: the
    component is the array's only one and classes holds one colour (0 or 1).

    Weights are the covered fraction of each pixel, estimated by projecting its colour minus
    the local background onto (paint - background), which is exact for a linear mix
    ``(1 - a) ground + a paint``; a chroma or saturation weight is not (blue paint on a
    brownish ground first *loses* chroma as it covers a pixel). The paint colour is the median
    of the component's own pixels, the background a plane fitted to the window's outer ring.
    Written for few numpy calls (this runs for every candidate of every frame): the window is
    flattened, the plane is one design matrix, the moments are OpenCV's.
    """
    x, y, w, h = box
    pad = 4
    x0, y0 = max(x - pad, 0), max(y - pad, 0)
    x1, y1 = min(x + w + pad, bgr.shape[1]), min(y + h + pad, bgr.shape[0])
    lab = labels[y0:y1, x0:x1]
    nh, nw = lab.shape
    sub = bgr[y0:y1, x0:x1].reshape(-1, 3).astype(np.float64)
    is_bg = lab == 0
    cls = classes[y0:y1, x0:x1]
    if only:
        own = cls.view(bool)  # one colour (0/1 classes), one component: every class pixel is its
        mine = None
    else:
        mine = lab == label
        own = mine & (np.bitwise_and(cls, bit) != 0)
    B, ring_idx, ring_fit = _window_tables(nh, nw)
    free = is_bg.ravel()[ring_idx]
    # background: a plane per channel fitted to the ring (the ground under a wide blob changes
    # colour along it; a single median would bias the centroid by the trend)
    if free.all():  # the usual case: the whole ring is ground, the fit is a fixed matrix
        ri = ring_idx
        coef = ring_fit @ sub[ring_idx]
    else:
        ri = ring_idx[free]  # the free pixels of the window's outer ring
        if ri.size == 0:
            return None
        A, ring_bgr = B[ri], sub[ri]
        solved, coef = cv2.solve(A.T @ A, A.T @ ring_bgr, flags=cv2.DECOMP_LU)
        if not solved:  # the ring's free pixels on one line: least squares (minimum norm)
            coef = cv2.solve(A, ring_bgr, flags=cv2.DECOMP_SVD)[1]
    resid = sub - B @ coef
    # paint - background: the median of the component's own pixels above the plane
    dirn = _median0(resid[own.ravel()])
    # project on the chromatic part of (paint - bg) only: ground texture and exposure gradients
    # are mostly changes of brightness, along (1, 1, 1), and would bias the centroid
    proj = dirn - float(dirn.sum()) / 3.0
    nn = float(dirn @ proj)
    if nn < 25.0:  # paint colour within ~5 DN of the ground's: no contrast to measure
        return None
    cov = resid @ (proj / nn)
    gate = cv2.dilate(own.view(np.uint8), _KERNEL_GATE)
    if mine is not None:  # keep other components' pixels out (with one, every pixel is its or free)
        gate &= (is_bg | mine).view(np.uint8)
    wgt = cov.reshape(nh, nw) * gate
    m = cv2.moments(wgt)
    W = m["m00"]
    if W <= 0.0:
        return None
    u, v = m["m10"] / W, m["m01"] / W
    m00, m01, m11 = m["mu20"] / W, m["mu11"] / W, m["mu02"] / W
    # eigenvalues of the 2 x 2 moment matrix; a pixel's own extent adds 1/12 px^2 to each axis
    half_tr, dif = 0.5 * (m00 + m11), math.hypot(0.5 * (m00 - m11), m01)
    axes = np.array([4.0 * math.sqrt(max(half_tr + dif - 1.0 / 12.0, 0.0)),
                     4.0 * math.sqrt(max(half_tr - dif - 1.0 / 12.0, 0.0))])
    # noise of the coverage estimate from the background ring (MAD), at least 1 DN
    ring_cov = cov[ri]
    noise = max(1.4826 * _median1(np.abs(ring_cov - _median1(ring_cov))), 1.0 / math.sqrt(nn))
    # var of a weighted mean with independent weight noise: noise^2 sum_gate(dx^2) / W^2
    g = cv2.moments(gate)  # gate is 0/1
    sdu2 = g["m20"] - 2.0 * u * g["m10"] + u * u * g["m00"]
    sdv2 = g["m02"] - 2.0 * v * g["m01"] + v * v * g["m00"]
    var_px = config.sigma_floor_px ** 2 + config.extra_sd_px ** 2
    sigma = np.array([math.sqrt(noise * noise * sdu2 / (W * W) + var_px),
                      math.sqrt(noise * noise * sdv2 / (W * W) + var_px)])
    ox0, oy0 = origin
    H, Wf = full_shape
    border = (ox0 + x0 <= 0 or oy0 + y0 <= 0 or ox0 + x1 >= Wf or oy0 + y1 >= H)
    return _Candidate(np.array([u + x0 + ox0, v + y0 + oy0]), sigma, W, axes, border)


@functools.lru_cache(maxsize=256)
def _window_tables(nh, nw):
    """For an nh x nw window (read-only; a tracked blob's window keeps its size from frame to
    frame): the design matrix (nh * nw, 3) of a plane, coordinates centred on the window, the
    flat indices of the window's outer ring of pixels, and the least-squares fit (3, n_ring)
    of a plane to the whole ring, ``(A^T A)^-1 A^T``."""
    B = np.empty((nh, nw, 3))
    B[..., 0] = 1.0
    B[..., 1] = np.arange(nw) - 0.5 * (nw - 1)
    B[..., 2] = (np.arange(nh) - 0.5 * (nh - 1))[:, None]
    B = B.reshape(-1, 3)
    ring = np.ones((nh, nw), bool)
    ring[1:-1, 1:-1] = False
    border = np.flatnonzero(ring)
    A = B[border]
    ring_fit = np.linalg.pinv(A)  # (A^T A)^-1 A^T; pinv also for a 1-row or 1-column window
    for a in (B, border, ring_fit):
        a.setflags(write=False)
    return B, border, ring_fit


def _components(bgr, classes, colors, origin, full_shape, config):
    """Candidates per colour index and the count of sub-threshold blobs per colour.

    Only the bounding box of the classified pixels (plus the dilation and the measurement's
    padding) is labelled: the classes are sparse, and labelling costs per pixel."""
    out = [[] for _ in colors]
    tiny = [0] * len(colors)
    bx, by, bw, bh = cv2.boundingRect(classes)
    if bw == 0:
        return out, tiny
    m = 1 + 4  # the 3 x 3 dilation and _measure's pad
    x0, y0 = max(bx - m, 0), max(by - m, 0)
    x1, y1 = min(bx + bw + m, classes.shape[1]), min(by + bh + m, classes.shape[0])
    bgr, classes = bgr[y0:y1, x0:x1], classes[y0:y1, x0:x1]
    origin = (origin[0] + x0, origin[1] + y0)
    # a 1-px sliver of a far disc breaks into pieces along its length: bridge 1-px gaps by
    # labelling the dilated mask, and measure each group on its own (undilated) pixels
    grown = cv2.dilate(classes, _KERNEL3)
    # 16-bit labels when they cannot overflow: half the cost of 32-bit on a tracking window
    ltype = cv2.CV_16U if grown.size < 65535 else cv2.CV_32S
    n, labels, stats, _ = cv2.connectedComponentsWithStats(grown, connectivity=8, ltype=ltype)
    if n <= 1:
        return out, tiny
    # biggest first; the rest can only add ambiguity, which max_candidates caps
    order = [1] if n == 2 else (
        np.argsort(-stats[1:, cv2.CC_STAT_AREA])[: 4 * config.max_candidates * len(colors)] + 1)
    for label in order:
        x, y, w, h, a = (int(s) for s in stats[label])
        if len(colors) == 1:
            idx = 0  # a component of the dilated mask holds at least one classified pixel
        else:
            sub_cls = classes[y:y + h, x:x + w][labels[y:y + h, x:x + w] == label]
            counts = [int(np.count_nonzero(sub_cls & (1 << k))) for k in range(len(colors))]
            idx = int(np.argmax(counts))
        cand = _measure(bgr, classes, labels, label, 1 << idx, (x, y, w, h), origin,
                        full_shape, config, only=n == 2 and len(colors) == 1)
        if cand is None:
            continue
        if cand.area < config.min_area_px or cand.axes[1] < config.min_minor_px:
            tiny[idx] += 1
            continue
        out[idx].append(cand)
    return out, tiny


def _classes(bgr, colors):
    """Packed class bits (H, W) uint8: bit k set where the pixel is inside colors[k]'s box."""
    hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
    classes = None
    for k, color in enumerate(colors):
        bit = cv2.bitwise_and(_in_range(hsv, color), 1 << k)
        classes = bit if classes is None else cv2.bitwise_or(classes, bit)
    return classes


def _choose_predicted(cands, k, prediction, config):
    """Candidates of landmark k inside its window and of the expected area (within area_ratio,
    widened by the prediction's own area span); nearest wins."""
    (u0, v0), (hu, hv) = prediction.uv_px[k].tolist(), prediction.half_px[k].tolist()
    span = 1.0 if prediction.area_span is None else float(prediction.area_span[k])
    lo, hi = config.area_ratio[0] / span, config.area_ratio[1] * span
    area = max(float(prediction.area_px[k]), 1e-9)
    good = []
    for c in cands:
        u, v = c.uv.tolist()
        du, dv = abs(u - u0) / hu, abs(v - v0) / hv
        if du <= 1.0 and dv <= 1.0 and lo <= c.area / area <= hi:
            good.append((math.hypot(du, dv), c))
    if not good:
        return None, Reason.LANDMARK_MISSING
    good.sort(key=lambda g: g[0])
    if len(good) > 1 and good[1][0] < config.ambiguity_ratio * good[0][0] + 0.1:
        return None, Reason.LANDMARK_AMBIGUOUS
    return good[0][1], Reason.ACCEPTED


def _choose_unpredicted(cands, landmark_map, config):
    """One candidate per colour whose apparent size per metre of diameter agrees best."""
    picks, reasons = [None] * 3, [Reason.ACCEPTED] * 3
    if any(len(c) > config.max_candidates for c in cands):
        for k, c in enumerate(cands):
            if len(c) > config.max_candidates:
                reasons[k] = Reason.LANDMARK_AMBIGUOUS
        return picks, reasons
    pools = [c if c else [None] for c in cands]
    diam = [lm.diameter_m for lm in landmark_map.landmarks]
    scored = []
    for combo in itertools.product(*pools):
        sizes = [math.log(math.sqrt(c.area) / diam[k]) for k, c in enumerate(combo) if c is not None]
        spread = (max(sizes) - min(sizes)) if len(sizes) > 1 else 0.0
        scored.append((spread, combo))
    scored.sort(key=lambda s: s[0])
    best = scored[0]
    for k in range(3):
        if not cands[k]:
            reasons[k] = Reason.LANDMARK_MISSING
            continue
        if len(cands[k]) == 1:
            picks[k] = best[1][k]
            continue
        # another choice for this landmark that is nearly as consistent -> ambiguous
        rivals = [s for s, combo in scored[1:] if combo[k] is not best[1][k]]
        if rivals and rivals[0] <= best[0] + math.log(config.ambiguity_ratio):
            reasons[k] = Reason.LANDMARK_AMBIGUOUS
        else:
            picks[k] = best[1][k]
    return picks, reasons


def detect(image, camera, landmark_map, prediction=None, config=DetectorConfig(), windowed=None):
    """Find the three landmarks in one frame.

    Parameters
    ----------
    image : ndarray (H, W, 3) uint8
        BGR frame of the calibrated size.
    camera : Camera
    landmark_map : LandmarkMap
    prediction : Prediction or None
        Expected positions and sizes from a prior pose; with small windows only they are
        searched (tracking), otherwise the whole frame, with the prediction's checks.
    config : DetectorConfig
    windowed : bool or None
        Search only the prediction's windows: None decides by their size (small windows:
        yes), False always searches the whole frame.

    Returns
    -------
    DetectionResult
        Never raises on image content; a caller bug (a map of other than three) is ValueError.
    """
    if len(landmark_map.landmarks) != 3:
        raise ValueError(f"landmark_map: expected 3 landmarks, got {len(landmark_map.landmarks)}")
    names = landmark_map.names
    bad = check_image(image, camera, config)
    if bad is not None:
        return DetectionResult(bad, {}, {n: bad for n in names})
    colors = [lm.color for lm in landmark_map.landmarks]
    full_shape = image.shape[:2]
    H, W = full_shape
    if prediction is None or windowed is False:
        windowed = False
    else:
        wins = 4.0 * prediction.half_px[:, 0] * prediction.half_px[:, 1]
        windowed = bool((wins <= config.window_max_frac * H * W).all())
    cands = [[] for _ in range(3)]
    tiny = [0] * 3
    if windowed:
        for k in range(3):
            # a window that reaches into the frame is searched even when its centre is outside:
            # an uncertain prior (a drifting height near the ground) can put it there
            (u, v), (hu, hv) = prediction.uv_px[k].tolist(), prediction.half_px[k].tolist()
            if not (math.isfinite(u) and math.isfinite(v)):
                continue  # the disc does not image (behind the camera)
            x0, x1 = max(int(u - hu), 0), min(int(u + hu) + 2, W)
            y0, y1 = max(int(v - hv), 0), min(int(v + hv) + 2, H)
            if x1 - x0 < 3 or y1 - y0 < 3:
                continue
            crop = image[y0:y1, x0:x1]
            c, t = _components(crop, _classes(crop, [colors[k]]), [colors[k]], (x0, y0),
                               full_shape, config)
            cands[k], tiny[k] = c[0], t[0]
    else:
        cands, tiny = _components(image, _classes(image, colors), colors, (0, 0), full_shape,
                                  config)

    picks, reasons = [None] * 3, [Reason.ACCEPTED] * 3
    if prediction is not None:
        for k in range(3):
            if not np.isfinite(prediction.uv_px[k]).all():
                reasons[k] = Reason.OUT_OF_FRAME  # behind the camera
                continue
            picks[k], reasons[k] = _choose_predicted(cands[k], k, prediction, config)
            if picks[k] is not None or reasons[k] is not Reason.LANDMARK_MISSING:
                continue
            if not prediction.in_frame[k]:
                reasons[k] = Reason.OUT_OF_FRAME  # predicted outside and not found inside
            elif tiny[k] or prediction.area_px[k] * (
                    1.0 if prediction.area_span is None else prediction.area_span[k]) < config.min_area_px:
                reasons[k] = Reason.TOO_SMALL
    else:
        picks, reasons = _choose_unpredicted(cands, landmark_map, config)
        for k in range(3):
            if reasons[k] is Reason.LANDMARK_MISSING and tiny[k]:
                reasons[k] = Reason.TOO_SMALL
    for k in range(3):
        if picks[k] is not None and picks[k].border:
            # a clipped blob's centroid is biased towards the inside
            picks[k], reasons[k] = None, Reason.OUT_OF_FRAME
    detections = {names[k]: Detection(names[k], p.uv, p.sigma, p.area, p.axes, p.border)
                  for k, p in enumerate(picks) if p is not None}
    per = dict(zip(names, reasons, strict=True))
    reason = Reason.ACCEPTED
    for r in _REASON_ORDER:
        if r in reasons:
            reason = r
            break
    return DetectionResult(reason, detections, per, windowed)
