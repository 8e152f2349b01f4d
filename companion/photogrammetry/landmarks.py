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
   change with exposure, so a 3x exposure change keeps the classes (no morphology: it would
   erase a 1.5-px-tall disc). A box that holds more than ``flood_frac`` of the searched pixels
   (grass in the green box, soil in the red one) keeps only its pixels whose chroma stands out
   of the box's own (:func:`_flood_limited`): paint is the most colourful thing of its hue.
3. **Connected components per colour** (``connectedComponentsWithStats`` of the dilated class:
   a far disc's sliver breaks into pieces); components too large for a disc are refused
   (``too_large``) and at most ``max_measured`` per colour are measured, the most colourful
   first.
4. **Sub-pixel centroid** of each candidate in a window around its box (:func:`_measure`):
   weights are each pixel's covered fraction, its colour above a plane fitted to the window's
   ring projected on (paint - ground), so the partly covered edge pixels count by how much of
   them the disc covers (area averaging). The weighted second moments give the blob's axes; the
   centroid's sigma comes from the ring's noise propagated through the centroid formula. A
   blob is refused, by a named rule counted in ``DetectionResult.refused``, when it cannot be
   measured or is not paint on ground: ``degenerate`` (under 3 x 3 px of window, under three
   ring pixels for the plane - the under-determined fit - or weights without mass),
   ``surround`` (its ring is mostly its own colour), ``contrast`` (no colour step),
   ``textured_surround`` (the ring scatters by more than ``max_ring_noise`` of the step: texture
   against texture), ``shape`` (it fills its moment ellipse by less than ``fill_range[0]`` or
   more than ``fill_range[1]``).
5. **Identification**: one candidate per colour.
   *Without a prediction*, by the layout (:func:`_choose_layout`): every triple whose pairs are
   possible for the surveyed distances (:func:`_pair_ok`) is solved by P3P, and a triple is
   the landmarks only if one of its poses (landmarks in front, camera above their plane) makes
   each blob's area, major axis and direction those of the disc it would be
   (:func:`layout_score`). The best triple wins unless another that differs in a landmark
   scores within ``layout_ambiguity`` (that landmark is ``landmark_ambiguous``). With a colour
   missing there is no P3P: the other two must agree in size per metre of diameter.
   *With a* :class:`Prediction` (from the prior pose), candidates must lie in the search
   window and match the expected area; the nearest wins unless a second one is as near, and
   the three picks must pass :func:`layout_score` too; otherwise the layout chooses among the
   windows' candidates, or the frame is refused (never a confident wrong pick).

With a prediction whose windows are small, only the windows are searched (tracking, ~1-3 ms).

The centroid of a perspective image of a disc is not the image of the disc's centre; the bias
is computed from the disc's image conic (:func:`disc_ellipse`) and removed in
:mod:`companion.photogrammetry.pose`, where the pose is known.

Rejection reasons (:class:`~companion.reasons.Reason`, the wire strings in parentheses), per
landmark, and for the frame the first in this order: ``bad_image``, ``out_of_frame``
(predicted outside the frame, or the chosen blob touches the border), ``too_small`` (a blob,
or the prediction, below ``min_area_px`` or thinner than ``min_minor_px``),
``landmark_ambiguous`` (two or more equally good blobs, or none that makes the surveyed
triangle), ``landmark_missing`` (nothing of that colour that passes the blob rules).
Nothing raises on image content: a blob that cannot be measured is refused by a rule.
"""

import dataclasses
import functools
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
    r_cw_w (3,) m and sigma_pos m: the prior's camera position (map frame) and its one-sigma
    per axis, or None: the pose the detector's picks make must lie near it
    (:func:`near_prior`).
    """

    uv_px: np.ndarray
    half_px: np.ndarray
    area_px: np.ndarray
    in_frame: np.ndarray
    area_span: np.ndarray | None = None
    r_cw_w: np.ndarray | None = None
    sigma_pos: float | None = None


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
    windowed: True if only the prediction's windows were searched; refused: name -> {rule:
    count} of the blobs of that landmark's colour its rules refused (:data:`REFUSALS`; blobs
    refused as ``too_large`` in a full-frame search are counted under the first landmark)."""

    reason: Reason
    detections: dict
    per_landmark: dict
    windowed: bool = False
    refused: dict = dataclasses.field(default_factory=dict)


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
    max_measured: int = 24
    flood_frac: float = 0.02
    flood_k: float = 3.0
    max_blob_frac: float = 0.4
    max_ring_noise: float = 0.5
    fill_range: tuple = (0.45, 1.6)
    max_layout_candidates: int = 10
    max_layouts: int = 200
    layout_area_tol: float = 2.0
    layout_major_tol: float = 1.5
    layout_area_tol_prior: float = 2.5
    layout_major_tol_prior: float = 1.8
    layout_angle_deg: float = 12.0
    layout_min_height_m: float = 0.5
    layout_min_upright: float = -0.5
    layout_blur_px: float = 1.2
    layout_prior_sd_px: float = 1.0
    layout_slack: float = 2.0
    layout_size_ratio: float = 4.0
    layout_ambiguity: float = 6.0


_KERNEL3 = np.ones((3, 3), np.uint8)
_EYE3 = np.eye(3)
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
    """A blob that passed :func:`_measure`'s rules: uv (2,) px and sigma (2,) px in the frame;
    area (full-pixel equivalents); axes (2,) px; border; mom (m00, m01, m11) px^2, the weighted
    second moments less a pixel's own extent; fill: area over the moment ellipse's area (1 for
    a uniform ellipse); cnr: contrast over the surround's noise (coverage units)."""

    uv: np.ndarray
    sigma: np.ndarray
    area: float
    axes: np.ndarray
    border: bool
    mom: tuple = (0.0, 0.0, 0.0)
    fill: float = 1.0
    cnr: float = math.inf


# the rules that refuse a blob (DetectionResult.refused counts them per landmark)
REFUSALS = ("degenerate", "surround", "contrast", "textured_surround", "shape", "too_large")


def _measure(bgr, classes, labels, label, bit, box, origin, full_shape, config, only=False):
    """Weighted centroid and moments of one component, or the name of the rule that refuses it
    (one of :data:`REFUSALS`). box: (x, y, w, h) in the array's pixels; origin: (x0, y0) of the
    array in the frame; full_shape: (H, W) of the frame; only: the component is the array's
    only one and classes holds one colour (0 or 1).

    Weights are the covered fraction of each pixel, estimated by projecting its colour minus
    the local background onto (paint - background), which is exact for a linear mix
    ``(1 - a) ground + a paint``; a chroma or saturation weight is not (blue paint on a
    brownish ground first *loses* chroma as it covers a pixel). The paint colour is the median
    of the component's own pixels, the background a plane fitted to the window's outer ring
    (its pixels not of this colour class: ground texture of other colours is ground here).
    Written for few numpy calls (this runs for every candidate of every frame): the window is
    flattened, the plane is one design matrix, the moments are OpenCV's.

    Rules (what makes a painted disc, and what a blob must have to be measured at all):
    ``degenerate`` - a window under 3 x 3, fewer than 3 ring pixels to fit the plane to, or
    weights with no positive mass or non-finite moments (a line, one pixel, a saturated or
    constant frame); ``surround`` - under half of the ring is ground (the blob is part of a
    larger region of its colour); ``contrast`` - paint within ~5 DN of the ground;
    ``textured_surround`` - the ring's own scatter along (paint - ground) above
    ``max_ring_noise`` of the contrast (a blob of texture against texture, not paint against
    ground); ``shape`` - the coverage fills its moment ellipse by less than ``fill_range[0]``
    or more than ``fill_range[1]`` (a ragged texture blob, a ring, an L).
    """
    x, y, w, h = box
    pad = 4
    x0, y0 = max(x - pad, 0), max(y - pad, 0)
    x1, y1 = min(x + w + pad, bgr.shape[1]), min(y + h + pad, bgr.shape[0])
    lab = labels[y0:y1, x0:x1]
    nh, nw = lab.shape
    if nh < 3 or nw < 3:
        return "degenerate"
    sub = bgr[y0:y1, x0:x1].reshape(-1, 3).astype(np.float64)
    is_bg = lab == 0
    cls = classes[y0:y1, x0:x1]
    if only:
        own = cls.view(bool)  # one colour (0/1 classes), one component: every class pixel is its
        mine = None
        same = own
    else:
        mine = lab == label
        same = np.bitwise_and(cls, bit) != 0
        own = mine & same
    B, ring_idx, ring_fit = _window_tables(nh, nw)
    free = ~same.ravel()[ring_idx]
    # background: a plane per channel fitted to the ring (the ground under a wide blob changes
    # colour along it; a single median would bias the centroid by the trend)
    if free.all():  # the usual case: the whole ring is ground, the fit is a fixed matrix
        ri = ring_idx
        coef = ring_fit @ sub[ring_idx]
    else:
        ri = ring_idx[free]  # the ring's pixels that are not of this colour
        if 2 * ri.size < ring_idx.size:
            return "surround"
        if ri.size < 3:
            return "degenerate"
        A, ring_bgr = B[ri], sub[ri]
        solved, coef = cv2.solve(A.T @ A, A.T @ ring_bgr, flags=cv2.DECOMP_LU)
        if not solved:  # the free pixels on one line: least squares (minimum norm), 3+ rows
            coef = cv2.solve(A, ring_bgr, flags=cv2.DECOMP_SVD)[1]
    resid = sub - B @ coef
    own_flat = own.ravel()
    if not own_flat.any():
        return "degenerate"
    # paint - background: the median of the component's own pixels above the plane
    dirn = _median0(resid[own_flat])
    # project on the chromatic part of (paint - bg) only: ground texture and exposure gradients
    # are mostly changes of brightness, along (1, 1, 1), and would bias the centroid
    proj = dirn - float(dirn.sum()) / 3.0
    nn = float(dirn @ proj)
    if not nn >= 25.0:  # paint colour within ~5 DN of the ground's: no contrast to measure
        return "contrast"
    cov = resid @ (proj / nn)
    # the median own pixel of a thin disc is an edge pixel, partly covered: its colour is short
    # of the paint's, and every weight (the area, not the centroid) would be too large by that
    # factor; the 90th percentile of the own pixels' coverage is nearer the paint
    own_cov = np.sort(cov[own_flat])
    top = float(own_cov[min(int(0.9 * own_cov.size), own_cov.size - 1)])
    if top > 1.0:
        cov /= top
        nn *= top * top
    # noise of the coverage estimate from the background ring (MAD), at least 1 DN
    ring_cov = cov[ri]
    scatter = 1.4826 * _median1(np.abs(ring_cov - _median1(ring_cov)))
    if scatter > config.max_ring_noise:
        return "textured_surround"
    noise = max(scatter, 1.0 / math.sqrt(nn))
    gate = cv2.dilate(own.view(np.uint8), _KERNEL_GATE)
    if mine is not None:  # keep other components' pixels out (with one, every pixel is its or free)
        gate &= (is_bg | mine).view(np.uint8)
    wgt = cov.reshape(nh, nw) * gate
    m = cv2.moments(wgt)
    W = m["m00"]
    if not W > 0.0:
        return "degenerate"
    u, v = m["m10"] / W, m["m01"] / W
    m00, m01, m11 = m["mu20"] / W, m["mu11"] / W, m["mu02"] / W
    if not math.isfinite(u + v + m00 + m01 + m11):
        return "degenerate"
    # eigenvalues of the 2 x 2 moment matrix; a pixel's own extent adds 1/12 px^2 to each axis
    half_tr, dif = 0.5 * (m00 + m11), math.hypot(0.5 * (m00 - m11), m01)
    lam0, lam1 = max(half_tr + dif - 1.0 / 12.0, 0.0), max(half_tr - dif - 1.0 / 12.0, 0.0)
    axes = np.array([4.0 * math.sqrt(lam0), 4.0 * math.sqrt(lam1)])
    # a uniform ellipse of full axes a, b covers pi a b / 4; the blur of the optics and the
    # rim's partial pixels spread the moments of a thin one (a lower fill), hence a wide range
    ell = 0.25 * math.pi * float(axes[0]) * max(float(axes[1]), 1.0)
    fill = W / ell if ell > 0.0 else math.inf
    if W >= config.min_area_px and axes[1] >= config.min_minor_px and not (
            config.fill_range[0] <= fill <= config.fill_range[1]):
        return "shape"
    # var of a weighted mean with independent weight noise: noise^2 sum_gate(dx^2) / W^2
    g = cv2.moments(gate)  # gate is 0/1
    sdu2 = g["m20"] - 2.0 * u * g["m10"] + u * u * g["m00"]
    sdv2 = g["m02"] - 2.0 * v * g["m01"] + v * v * g["m00"]
    var_px = config.sigma_floor_px ** 2 + config.extra_sd_px ** 2
    sigma = np.array([math.sqrt(max(noise * noise * sdu2 / (W * W), 0.0) + var_px),
                      math.sqrt(max(noise * noise * sdv2 / (W * W), 0.0) + var_px)])
    ox0, oy0 = origin
    H, Wf = full_shape
    border = (ox0 + x0 <= 0 or oy0 + y0 <= 0 or ox0 + x1 >= Wf or oy0 + y1 >= H)
    return _Candidate(np.array([u + x0 + ox0, v + y0 + oy0]), sigma, W, axes, border,
                      (m00 - 1.0 / 12.0, m01, m11 - 1.0 / 12.0), fill, 1.0 / max(scatter, 1e-3))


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


def _components(bgr, classes, colors, origin, full_shape, config, sat=None):
    """Candidates per colour index, the count of sub-threshold blobs per colour, and the
    refusals per colour (rule name -> count).

    Only the bounding box of the classified pixels (plus the dilation and the measurement's
    padding) is labelled: the classes are sparse, and labelling costs per pixel. On a textured
    ground they are not (grass of the green box, soil of the red one): then the components are
    screened before they are measured, from their statistics alone - a box wider than
    ``max_blob_frac`` of the frame's or holding more than ``max_blob_frac`` ** 2 of its pixels
    is ``too_large`` - and at most ``max_measured`` per colour are measured: all of them when
    there are no more, else the most colourful first (sat: the :class:`_Chroma` of the
    array; without it, the largest first)."""
    out = [[] for _ in colors]
    tiny = [0] * len(colors)
    refused = [{} for _ in colors]
    bx, by, bw, bh = cv2.boundingRect(classes)
    if bw == 0:
        return out, tiny, refused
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
        return out, tiny, refused
    H, W = full_shape
    if n == 2:
        order = [1]
    else:
        st = stats[1:]
        sw, sh, sa = st[:, cv2.CC_STAT_WIDTH], st[:, cv2.CC_STAT_HEIGHT], st[:, cv2.CC_STAT_AREA]
        big = ((sw > config.max_blob_frac * W) | (sh > config.max_blob_frac * H)
               | (sa > config.max_blob_frac ** 2 * H * W))
        if big.any():
            # too large to be a disc of the frame, whatever its colour (counted for the first)
            refused[0]["too_large"] = int(np.count_nonzero(big))
        # screening order: paint has more chroma than texture that happens to fall in its
        # colour box (and more than its own partly covered rim): the components' mean
        # chroma, weighted by itself, over their classified pixels
        if sat is not None and n - 1 > config.max_measured:
            lab = labels[classes != 0]
            sv = sat.get()[y0:y1, x0:x1][classes != 0].astype(np.float64)
            key = np.bincount(lab, sv * sv, minlength=n)[1:] / np.maximum(
                np.bincount(lab, sv, minlength=n)[1:], 1.0)
        else:
            key = sa.astype(np.float64)
        key = np.where(big | (sa < 3), -1.0, key)
        ranked = np.argsort(-key, kind="stable")
        order = (ranked[key[ranked] >= 0.0] + 1)[: config.max_measured * len(colors)].tolist()
    taken = [0] * len(colors)
    for label in order:
        x, y, w, h, a = (int(s) for s in stats[label])
        if len(colors) == 1:
            idx = 0  # a component of the dilated mask holds at least one classified pixel
        else:
            sub_cls = classes[y:y + h, x:x + w][labels[y:y + h, x:x + w] == label]
            counts = [int(np.count_nonzero(sub_cls & (1 << k))) for k in range(len(colors))]
            idx = int(np.argmax(counts))
        if taken[idx] >= config.max_measured:
            continue
        taken[idx] += 1
        cand = _measure(bgr, classes, labels, label, 1 << idx, (x, y, w, h), origin,
                        full_shape, config, only=n == 2 and len(colors) == 1)
        if isinstance(cand, str):
            refused[idx][cand] = refused[idx].get(cand, 0) + 1
            continue
        if cand.area < config.min_area_px or cand.axes[1] < config.min_minor_px:
            tiny[idx] += 1
            continue
        out[idx].append(cand)
    return out, tiny, refused


class _Chroma:
    """The chroma (H, W) uint8 of an HSV array (H, W, 3), ``S V / 255`` (max - min of B, G, R),
    made on first use (a plain frame never needs it: its classes are not flooded)."""

    __slots__ = ("_hsv", "_value")

    def __init__(self, hsv):
        self._hsv, self._value = hsv, None

    def get(self):
        if self._value is None:
            self._value = cv2.multiply(cv2.extractChannel(self._hsv, 1),
                                       cv2.extractChannel(self._hsv, 2), scale=1.0 / 255.0)
        return self._value


def _flood_limited(hsv, sat, color, config, allow_px=0.0):
    """One colour's classes (H, W) uint8 0/1 of an HSV array; sat: its :class:`_Chroma`.

    When more than ``flood_frac`` of the pixels (beyond allow_px: what the landmark itself may
    cover, 3 x a tracking window's predicted area) fall in the colour's box, the box holds
    texture (grass in the green one, soil in the red one), and a disc on it would join it into
    one ragged region: then only the pixels whose chroma stands out of the box's own (above
    their median by ``flood_k`` robust sd, 1.4826 MAD) are kept. Paint is the most colourful
    thing of its hue in a scene (chroma, not saturation: a dark pixel of grass is as saturated
    as paint); the disc's partly covered rim, left out here, is still weighed by
    :func:`_measure` (its gate is the dilated component)."""
    mask = _in_range(hsv, color)
    n = cv2.countNonZero(mask)
    if n > config.flood_frac * mask.size + allow_px:
        chroma = sat.get()
        hist = cv2.calcHist([chroma], [0], mask, [256], [0, 256]).ravel()
        med = int(np.searchsorted(np.cumsum(hist), 0.5 * n))
        dev = np.abs(np.arange(256) - med)
        order = np.argsort(dev, kind="stable")
        mad = float(dev[order][np.searchsorted(np.cumsum(hist[order]), 0.5 * n)])
        s_min = int(math.ceil(med + config.flood_k * 1.4826 * max(mad, 1.0)))
        mask = cv2.bitwise_and(mask, cv2.inRange(chroma, s_min, 255))
    return cv2.bitwise_and(mask, 1)


def _classes(bgr, colors):
    """Packed class bits (H, W) uint8: bit k set where the pixel is inside colors[k]'s box."""
    hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
    classes = None
    for k, color in enumerate(colors):
        bit = cv2.bitwise_and(_in_range(hsv, color), 1 << k)
        classes = bit if classes is None else cv2.bitwise_or(classes, bit)
    return classes


def _gated_predicted(cands, k, prediction, config):
    """Landmark k's candidates inside its window and of the expected area (within area_ratio,
    widened by the prediction's own area span), as (window distance, candidate), nearest
    first."""
    (u0, v0), (hu, hv) = prediction.uv_px[k].tolist(), prediction.half_px[k].tolist()
    span = 1.0 if prediction.area_span is None else float(prediction.area_span[k])
    lo, hi = config.area_ratio[0] / span, config.area_ratio[1] * span
    area = max(float(prediction.area_px[k]), 1e-9)
    good = []
    if not (hu > 0.0 and hv > 0.0):  # no window (NaN or degenerate): nothing can be inside it
        return good
    for c in cands:
        u, v = c.uv.tolist()
        du, dv = abs(u - u0) / hu, abs(v - v0) / hv
        if du <= 1.0 and dv <= 1.0 and lo <= c.area / area <= hi:
            good.append((math.hypot(du, dv), c))
    good.sort(key=lambda g: g[0])
    return good


def _choose_predicted(good, config):
    """The nearest of :func:`_gated_predicted`'s candidates unless a second one is as near."""
    if not good:
        return None, Reason.LANDMARK_MISSING
    if len(good) > 1 and good[1][0] < config.ambiguity_ratio * good[0][0] + 0.1:
        return None, Reason.LANDMARK_AMBIGUOUS
    return good[0][1], Reason.ACCEPTED


# -- the layout: which three blobs are the surveyed triangle -----------------------------------------

def layout_score(cands3, camera, landmark_map, config=None, prior=False):
    """How well three blobs (R, G, B candidates: anything with ``uv`` (2,) px, ``area`` px,
    ``axes`` (2,) px and ``mom`` (m00, m01, m11) px^2) are the landmarks under some camera pose:
    (score, r_cw_w (3,) m, C_wc (3, 3)) of the best P3P pose, or None if no pose explains them.

    For each P3P pose of the three centroids (OpenCV's, undistorted) that has the camera above
    the landmarks' plane and not upside down (the image's down direction at least
    ``layout_min_upright`` along the map's down: -0.5, 120 deg from upright; a nadir camera's
    is horizontal) and every disc imaged as an ellipse in front of it, each disc's image
    ellipse is predicted (:func:`disc_ellipse_tuples`, scaled by the focal length) and compared
    with the blob's: the area (``ln`` of the ratio within ``ln layout_area_tol``; a thin disc
    blurred by up to ``layout_blur_px`` (sigma) is allowed the excess area its diluted colour
    gives the weights, up to 1 / erf(minor / (2 sqrt(2) sigma)): 1.7x at a 2 px minor axis),
    the major axis (within ``ln layout_major_tol``), the minor axis (at most ``layout_major_tol``
    times what the blur can make of the disc's, plus 1 px) and, where both are elongated (axis
    ratio > 2), the major axis's direction (within ``layout_angle_deg`` plus what two pixels at its
    end allow). A pose that passes every disc scores the sum of the
    squared normalised differences (the tolerances as 3 sigma). prior: the blobs were found
    near a prior's prediction (the prior's own gate follows in the pose): the wider
    ``layout_area_tol_prior`` and ``layout_major_tol_prior``; without one the layout is all that
    stands between a look-alike and a fix, and the tolerances are tighter. A wrong correspondence (a car
    for a disc, a disc of another size, a blob of texture) finds a pose for the centroids - P3P
    nearly always does - but not one that gives the blobs their sizes and shapes.
    """
    config = DetectorConfig() if config is None else config
    xy = camera.normalised_from_px(np.array([c.uv for c in cands3], dtype=float))
    try:
        n, rvecs, tvecs = cv2.solveP3P(
            np.ascontiguousarray(landmark_map.positions_w, dtype=np.float64).reshape(3, 1, 3),
            np.ascontiguousarray(xy, dtype=np.float64).reshape(3, 1, 2), _EYE3, None,
            flags=cv2.SOLVEPNP_P3P)
    except cv2.error:
        return None
    P = landmark_map.positions_w.tolist()
    D = landmark_map.diameters_m.tolist()
    un, ue, ud = landmark_map.up_w.tolist()
    an, ae, ad = P[0]
    f = camera.f_px
    f2 = f * f
    area_tol, major_tol = ((config.layout_area_tol_prior, config.layout_major_tol_prior) if prior
                           else (config.layout_area_tol, config.layout_major_tol))
    s_area, s_major = math.log(area_tol) / 3.0, math.log(major_tol) / 3.0
    blur = max(config.layout_blur_px, 1e-3)
    best = None
    for rvec, tvec in zip(rvecs[:n], tvecs[:n], strict=True):
        (a, b, c_), (d, e, f_), (g, h, i) = cv2.Rodrigues(rvec)[0].tolist()  # C_cw
        t0, t1, t2 = tvec.ravel().tolist()
        # the camera at r_c = -C_wc t (OpenCV's pose takes map points into the camera)
        rn, re, rd = -(a * t0 + d * t1 + g * t2), -(b * t0 + e * t1 + h * t2), -(c_ * t0 + f_ * t1 + i * t2)
        if not math.isfinite(rn + re + rd):
            continue
        if not un * (rn - an) + ue * (re - ae) + ud * (rd - ad) > config.layout_min_height_m:
            continue
        if not un * d + ue * e + ud * f_ < -config.layout_min_upright:
            # the image's down (the camera's y axis, C_cw's second row) points up: P3P's
            # upside-down camera beyond the landmarks looking back (no aircraft flies so)
            continue
        C_wc = ((a, d, g), (b, e, h), (c_, f_, i))
        ell = disc_ellipse_tuples((rn, re, rd), C_wc, P, D)
        if any(e is None for e in ell):
            continue  # a landmark behind the camera or not imaged as an ellipse
        score = 0.0
        for c, (_, (p00, p01, p11), _) in zip(cands3, ell, strict=True):
            p00, p01, p11 = p00 * f2, p01 * f2, p11 * f2
            det = p00 * p11 - p01 * p01
            if not det > 0.0:
                score = math.inf
                break
            area_p = 4.0 * math.pi * math.sqrt(det)
            ht, df = 0.5 * (p00 + p11), math.hypot(0.5 * (p00 - p11), p01)
            major_p, minor_p = 4.0 * math.sqrt(ht + df), 4.0 * math.sqrt(max(ht - df, 0.0))
            # the optics' blur dilutes a thin disc's colour: no pixel reaches the paint, the
            # contrast the weights are scaled by is short of it, and the weighted area grows by
            # up to 1 / (the covered fraction at the blurred disc's core), erf(minor / (2 sqrt(2) s))
            ln_a = math.log(max(c.area, 1e-9) / area_p)
            if ln_a > 0.0:
                ln_a = max(ln_a + math.log(math.erf(minor_p / (2.0 * math.sqrt(2.0) * blur))), 0.0)
            e_a = ln_a / s_area
            e_m = math.log(max(float(c.axes[0]), 1e-9) / major_p) / s_major
            # a blob much fatter than the disc's image could be blurred to (a round blob for a
            # thin ellipse: the area and the major axis alone would let it pass)
            fat = float(c.axes[1]) > major_tol * math.sqrt(minor_p * minor_p + 16.0 * blur * blur) + 1.0
            if fat or abs(e_a) > 3.0 or abs(e_m) > 3.0:
                score = math.inf
                break
            score += e_a * e_a + e_m * e_m
            m00, m01, m11 = c.mom
            if major_p > 2.0 * minor_p and c.axes[0] > 2.0 * c.axes[1]:
                d_ang = 0.5 * (math.atan2(2.0 * m01, m00 - m11) - math.atan2(2.0 * p01, p00 - p11))
                d_ang = abs((d_ang + 0.5 * math.pi) % math.pi - 0.5 * math.pi)
                tol = math.radians(config.layout_angle_deg) + math.atan(4.0 / float(c.axes[0]))
                e_t = 3.0 * d_ang / tol
                if e_t > 3.0:
                    score = math.inf
                    break
                score += e_t * e_t
        if score < math.inf and (best is None or score < best[0]):
            best = (score, (rn, re, rd), C_wc)
    return None if best is None else (best[0], np.array(best[1]), np.array(best[2]))


def near_prior(r_cw_w, prediction, camera, landmark_map, config=None):
    """Whether a camera position r_cw_w (3,) m (the P3P pose of the picked blobs) lies within 3
    sigma of the prediction's prior position: per axis ``hypot(sigma_pos, D^2 s / (f L))``, the
    prior's sigma and what ``layout_prior_sd_px`` of centroid error does to a P3P range D over
    the layout's shortest baseline L (1 px at 1 km is ~10 m with the default camera). True when
    the prediction carries no prior position. The windows alone let a look-alike a disc's
    length from its landmark through: at 1 km that moves the pose by hundreds of metres."""
    config = DetectorConfig() if config is None else config
    if prediction.r_cw_w is None or prediction.sigma_pos is None:
        return True
    P = landmark_map.positions_w
    base = min(float(np.linalg.norm(P[a] - P[b])) for a, b in ((0, 1), (0, 2), (1, 2)))
    d = np.asarray(r_cw_w, dtype=float) - np.asarray(prediction.r_cw_w, dtype=float)
    rng = float(np.linalg.norm(landmark_map.centroid_w - np.asarray(r_cw_w, dtype=float)))
    sd = math.hypot(float(prediction.sigma_pos),
                    rng * rng * config.layout_prior_sd_px / (camera.f_px * max(base, 1e-9)))
    return bool(float(np.max(np.abs(d))) <= 3.0 * sd)


def _pair_ok(ca, cb, L_ab, D_a, D_b, config):
    """Whether two blobs can be two landmarks L_ab m apart (diameters D_a, D_b m): their pixel
    distance is at most the baseline in units of the nearer disc's size (its major axis per
    metre of diameter, ~ f / depth) times ``layout_slack``, and their sizes per metre of
    diameter differ by at most ``layout_size_ratio``."""
    sa, sb = float(ca.axes[0]) / D_a, float(cb.axes[0]) / D_b
    if not (sa > 0.0 and sb > 0.0) or max(sa, sb) > config.layout_size_ratio * min(sa, sb):
        return False
    (ua, va), (ub, vb) = ca.uv.tolist(), cb.uv.tolist()
    return math.hypot(ua - ub, va - vb) <= config.layout_slack * L_ab * max(sa, sb) + 4.0


def _choose_layout(pools, camera, landmark_map, config, prior=False, prediction=None):
    """One candidate per landmark by the layout (:func:`layout_score`). pools: three lists of
    candidates (the ones a colour's rules and, with a prediction, its window kept).

    Returns (picks, reasons): the best-scoring triple unless another triple that differs in a
    landmark also explains the blobs with a score within ``layout_ambiguity`` of the best (then
    every landmark is ``landmark_ambiguous`` and none is picked); no triple explains them:
    ``landmark_ambiguous``
    for every landmark that had a choice, ``landmark_missing`` for one that had a single
    candidate (it cannot be told from the others' failure; a frame of texture blobs alone ends
    here)."""
    P = landmark_map.positions_w
    D = landmark_map.diameters_m.tolist()
    L = [[float(np.linalg.norm(P[a] - P[b])) for b in range(3)] for a in range(3)]
    # the clearest blobs first: paint against ground has a far higher contrast to the
    # surround's scatter than texture against texture
    pools = [sorted(p, key=lambda c: -c.cnr)[: config.max_layout_candidates] for p in pools]
    ok01 = {(i, j) for i, a in enumerate(pools[0]) for j, b in enumerate(pools[1])
            if _pair_ok(a, b, L[0][1], D[0], D[1], config)}
    ok02 = {(i, j) for i, a in enumerate(pools[0]) for j, b in enumerate(pools[2])
            if _pair_ok(a, b, L[0][2], D[0], D[2], config)}
    ok12 = {(i, j) for i, a in enumerate(pools[1]) for j, b in enumerate(pools[2])
            if _pair_ok(a, b, L[1][2], D[1], D[2], config)}
    scored = []
    for i, j in sorted(ok01):
        for k in range(len(pools[2])):
            if (i, k) in ok02 and (j, k) in ok12:
                s = layout_score((pools[0][i], pools[1][j], pools[2][k]), camera, landmark_map, config,
                                 prior)
                if s is not None and prediction is not None and not near_prior(
                        s[1], prediction, camera, landmark_map, config):
                    s = None
                if s is not None:
                    scored.append((s[0], (i, j, k)))
                if len(scored) >= config.max_layouts:
                    break
    picks, reasons = [None] * 3, [Reason.ACCEPTED] * 3
    if not scored:
        for k in range(3):
            reasons[k] = Reason.LANDMARK_AMBIGUOUS if len(pools[k]) > 1 else Reason.LANDMARK_MISSING
        return picks, reasons
    scored.sort(key=lambda s: s[0])
    best_s, best = scored[0]
    rivals = [k for k in range(3) if any(combo[k] != best[k] and s <= best_s + config.layout_ambiguity
                                         for s, combo in scored[1:])]
    if rivals:
        # the triple is not known, so neither is any of its members (a pick shared by the two
        # best triples can still be a look-alike that fits both): none is reported
        return picks, [Reason.LANDMARK_AMBIGUOUS] * 3
    return [pools[k][best[k]] for k in range(3)], reasons


def _choose_unpredicted(cands, camera, landmark_map, config):
    """One candidate per colour without a prediction: by the layout when all three colours
    have candidates. Otherwise (a landmark missing: no P3P, and the frame gives no fix) a colour
    with one candidate reports it (unless two such cannot be those two landmarks by
    :func:`_pair_ok`: both ``landmark_ambiguous``) and one with more is ``landmark_ambiguous``:
    without the layout nothing tells a disc from a look-alike of its colour (a size per metre of
    diameter agreeing with the other landmark's picks a disc of the wrong size as readily)."""
    if all(cands):
        return _choose_layout(cands, camera, landmark_map, config)
    picks, reasons = [None] * 3, [Reason.ACCEPTED] * 3
    for k, c in enumerate(cands):
        if not c:
            reasons[k] = Reason.LANDMARK_MISSING
        elif len(c) == 1:
            picks[k] = c[0]
        else:
            reasons[k] = Reason.LANDMARK_AMBIGUOUS
    both = [k for k in range(3) if picks[k] is not None]
    if len(both) == 2:
        a, b = both
        P, D = landmark_map.positions_w, landmark_map.diameters_m.tolist()
        if not _pair_ok(picks[a], picks[b], float(np.linalg.norm(P[a] - P[b])), D[a], D[b], config):
            # two blobs that cannot be these two landmarks: at least one is a look-alike
            for k in both:
                picks[k], reasons[k] = None, Reason.LANDMARK_AMBIGUOUS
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
    refused = [{} for _ in range(3)]
    if windowed:
        for k in range(3):
            # a window that reaches into the frame is searched even when its centre is outside:
            # an uncertain prior (a drifting height near the ground) can put it there
            (u, v), (hu, hv) = prediction.uv_px[k].tolist(), prediction.half_px[k].tolist()
            if not (math.isfinite(u) and math.isfinite(v) and math.isfinite(hu)
                    and math.isfinite(hv)):
                continue  # the disc does not image (behind the camera)
            x0, x1 = max(int(u - hu), 0), min(int(u + hu) + 2, W)
            y0, y1 = max(int(v - hv), 0), min(int(v + hv) + 2, H)
            if x1 - x0 < 3 or y1 - y0 < 3:
                continue
            crop = image[y0:y1, x0:x1]
            hsv = cv2.cvtColor(crop, cv2.COLOR_BGR2HSV)
            chroma = _Chroma(hsv)
            allow = 3.0 * float(prediction.area_px[k]) if math.isfinite(prediction.area_px[k]) else 0.0
            c, t, r = _components(crop, _flood_limited(hsv, chroma, colors[k], config, allow),
                                  [colors[k]], (x0, y0), full_shape, config, chroma)
            cands[k], tiny[k], refused[k] = c[0], t[0], r[0]
    else:
        # one labelling per colour (on its own classes' box): on a textured ground one colour's
        # texture would otherwise crowd the others' blobs out of the measured ones
        hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
        sat = _Chroma(hsv)
        for k in range(3):
            c, t, r = _components(image, _flood_limited(hsv, sat, colors[k], config), [colors[k]],
                                  (0, 0), full_shape, config, sat)
            cands[k], tiny[k], refused[k] = c[0], t[0], r[0]

    picks, reasons = [None] * 3, [Reason.ACCEPTED] * 3
    if prediction is not None:
        gated = [[] for _ in range(3)]
        for k in range(3):
            if not np.isfinite(prediction.uv_px[k]).all():
                reasons[k] = Reason.OUT_OF_FRAME  # behind the camera
                continue
            gated[k] = _gated_predicted(cands[k], k, prediction, config)
            picks[k], reasons[k] = _choose_predicted(gated[k], config)
        lay = layout_score(picks, camera, landmark_map, config, True) if all(picks) else None
        if all(picks) and (lay is None or not near_prior(lay[1], prediction, camera, landmark_map,
                                                          config)):
            # the nearest blob of each window does not make the surveyed triangle (a look-alike
            # nearer the prediction than its landmark, or the landmark not there at all)
            picks, reasons = [None] * 3, [Reason.LANDMARK_AMBIGUOUS] * 3
        if Reason.LANDMARK_AMBIGUOUS in reasons and all(gated):
            # two look-alikes in a window: the layout decides among the gated ones
            picks, reasons = _choose_layout([[c for _, c in g] for g in gated], camera,
                                            landmark_map, config, True, prediction)
        for k in range(3):
            if picks[k] is not None or reasons[k] is not Reason.LANDMARK_MISSING:
                continue
            if not prediction.in_frame[k]:
                reasons[k] = Reason.OUT_OF_FRAME  # predicted outside and not found inside
            elif tiny[k] or prediction.area_px[k] * (
                    1.0 if prediction.area_span is None else prediction.area_span[k]) < config.min_area_px:
                reasons[k] = Reason.TOO_SMALL
    else:
        picks, reasons = _choose_unpredicted(cands, camera, landmark_map, config)
        for k in range(3):
            if reasons[k] is Reason.LANDMARK_MISSING and tiny[k] and not cands[k]:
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
    return DetectionResult(reason, detections, per, windowed,
                           {names[k]: refused[k] for k in range(3) if refused[k]})
