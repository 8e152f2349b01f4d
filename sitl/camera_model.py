"""The frame a camera would see on approach: textured ground, painted discs, optics, sensor.

Truth side of the simulator: imports only numpy and OpenCV (not companion's photogrammetry,
which it tests). The ground is the plane ``d = ground_d`` of the map frame w (NED about the
touchdown point), so a frame is cheap (~10 ms at 1280 x 720; the SITL camera stream renders the
approach at 30 Hz in real time):

* **Optics, once per camera**: every pixel centre is undistorted (OpenCV's model,
  ``cv2.undistortPointsIter``) to its normalised ray ``[x, y, 1]``, and so is a half-resolution
  grid; both maps are kept.
* **Ground, per frame, on the half-resolution grid**: a ray ``C_wc [x, y, 1]`` meets the ground
  at ``r_cw_w + (h / d_z) C_wc [x, y, 1]`` (h the camera's height above the ground, d_z the
  ray's down component), which is a few whole-grid OpenCV/numpy operations (the grid holds a
  quarter of the pixels: ~5 ms instead of ~50). The shade is a band-limited procedural texture
  (low-saturation olive/brown, five sinusoids attenuated by the footprint of a grid sample,
  ``exp(-(k foot)^2 / 8)`` with ``foot = s / (f sin(grazing))`` times the 2-px grid step, so
  that nothing finer than the grid can sample aliases into false colour) faded towards the haze
  colour as ``exp(-s / haze_m)`` with slant range s; rays that do not meet the ground are sky.
  The grid is interpolated (bilinear) to the full frame: the ground has no detail finer than
  ~4 px, as a real camera's optics would also give, and stays fixed to the ground as the camera
  moves.
* **Painted patches, at full resolution, area-averaged** (the landmarks R, G, B as discs of
  their physical diameter; distractors such as a red car or a green field as rectangles): in
  the patch's image box each pixel's ray is taken from the undistortion map, with the map's
  local derivative for sub-pixel positions (the distortion is smooth: its second-order term
  over half a pixel is ~1e-4 px). A disc's rim is a conic in the ray coordinates and a
  rectangle is four half-planes, so a pixel is decided wholly inside or outside from its centre
  and a bound on the variation over the pixel, and only the pixels the rim crosses are
  supersampled (16 x 16 for a small disc, 8 x 8 or 4 x 4 for a long rim); the covered fraction a mixes
  ``(1 - a) ground + a paint`` (the paint hazed at the pixel's slant range) - so a disc 1.5 px
  tall renders as the partial pixels a real sensor integrates.
* **Sensor and link** (:class:`Effects`): optical blur (Gaussian, sigma px), exposure gain,
  read noise (Gaussian with sd ``noise_sd`` DN: a 256-level quantile table indexed by random
  bytes from ``rng``, exact variance, tails cut at 2.9 sigma - 7x faster than drawing normals),
  8-bit rounding, JPEG compression (4:2:0 or 4:4:4 chroma).

* **A textured world** (:class:`Ground`, optional; the default is the plain olive ground
  above): the waves of the texture, a second material (grass and soil: a band-limited mixing
  field of long waves, ``0.5 + 0.5 tanh(field / softness)``, so a patchwork at several scales
  that fades to the mean far away) and a grey runway strip (edges smoothed over the footprint
  of a grid sample), all on the ground's half-resolution grid.
* **Rolling shutter** (``patch_poses`` of :meth:`Renderer.render`): each patch painted at the
  camera pose of the row it lies on (the caller gives the pose per patch); the ground at the
  frame's pose (its texture's shear does not move a centroid).

Deterministic: the same pose, patches, effects and rng state give the same frame.
"""

import dataclasses
import math
from statistics import NormalDist

import cv2
import numpy as np

SKY_BGR = (215.0, 200.0, 185.0)
HAZE_BGR = (200.0, 195.0, 190.0)
PAINT_BGR = {"red": (30.0, 30.0, 200.0), "green": (40.0, 170.0, 40.0), "blue": (190.0, 70.0, 20.0)}
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-9)


@dataclasses.dataclass(frozen=True)
class Patch:
    """A painted shape on the ground.

    centre_ne: (2,) north, east m (map frame); size_m: (2,) diameter for a disc, or length
    along yaw and width for a rectangle; bgr: (3,) paint colour 0-255; shape 'disc' or 'rect';
    yaw_deg: rectangle heading from north.
    """

    centre_ne: tuple
    size_m: tuple
    bgr: tuple
    shape: str = "disc"
    yaw_deg: float = 0.0

    def contains(self, n, e):
        """Boolean mask of ground points (arrays, m) inside the patch."""
        dn, de = n - self.centre_ne[0], e - self.centre_ne[1]
        if self.shape == "disc":
            r = 0.5 * self.size_m[0]
            return dn * dn + de * de <= r * r
        c, s = math.cos(math.radians(self.yaw_deg)), math.sin(math.radians(self.yaw_deg))
        along, across = c * dn + s * de, -s * dn + c * de
        return (np.abs(along) <= 0.5 * self.size_m[0]) & (np.abs(across) <= 0.5 * self.size_m[1])

    def outline(self, k=64):
        """(k, 2) north-east points on the boundary, m."""
        t = np.linspace(0.0, 2.0 * np.pi, k, endpoint=False)
        if self.shape == "disc":
            r = 0.5 * self.size_m[0]
            return np.column_stack([self.centre_ne[0] + r * np.cos(t), self.centre_ne[1] + r * np.sin(t)])
        a, b = 0.5 * self.size_m[0], 0.5 * self.size_m[1]
        corners = np.array([[a, b], [a, -b], [-a, -b], [-a, b]])
        c, s = math.cos(math.radians(self.yaw_deg)), math.sin(math.radians(self.yaw_deg))
        rot = np.array([[c, -s], [s, c]])
        return np.asarray(self.centre_ne) + corners @ rot.T


def landmark_patches(positions_w, diameters_m, colors):
    """Patches for landmarks: positions_w (3, 3) m, diameters_m (3,), colors: names in PAINT_BGR
    or (3,) BGR tuples."""
    return [Patch((float(p[0]), float(p[1])), (float(d),),
                  PAINT_BGR[c] if isinstance(c, str) else tuple(c))
            for p, d, c in zip(positions_w, diameters_m, colors, strict=True)]


def red_car(centre_ne, yaw_deg=30.0):
    """A red car, 4.5 x 1.8 m: a distractor for the red landmark."""
    return Patch(tuple(centre_ne), (4.5, 1.8), (35.0, 35.0, 190.0), "rect", yaw_deg)


def green_field(centre_ne, size_m=(60.0, 40.0), yaw_deg=10.0):
    """A saturated green crop patch: a distractor for the green landmark."""
    return Patch(tuple(centre_ne), tuple(size_m), (45.0, 150.0, 60.0), "rect", yaw_deg)


@dataclasses.dataclass(frozen=True)
class Effects:
    """Sensor and link effects. exposure: gain on the linear DN; noise_sd: read noise, DN;
    blur_sd_px: Gaussian optical blur; jpeg_quality: 1-100 or None for none; jpeg_chroma: 420
    (JPEG's usual 2 x 2 chroma subsampling, OpenCV's default) or 444 (full-resolution chroma:
    colour centroids 3-4x closer, docs/photogrammetry.md)."""

    exposure: float = 1.0
    noise_sd: float = 0.0
    blur_sd_px: float = 0.0
    jpeg_quality: int | None = None
    jpeg_chroma: int = 420


# OpenCV's JPEG chroma sampling flag per Effects.jpeg_chroma
JPEG_CHROMA = {420: cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420, 444: cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444}


# texture: (wavelength m, direction deg, amplitude DN, channel weights B, G, R)
_TEXTURE = (
    (97.0, 20.0, 10.0, (1.0, 1.0, 1.0)),
    (41.0, 75.0, 8.0, (0.6, 1.0, 1.1)),
    (17.0, 130.0, 7.0, (1.0, 1.0, 1.0)),
    (7.3, 160.0, 6.0, (0.8, 1.0, 1.0)),
    (3.1, 45.0, 5.0, (1.0, 1.0, 1.0)),
)
_GROUND_BGR = np.array([92.0, 106.0, 114.0])
# a sinusoid whose attenuation exp(-(k foot)^2 / 8) is below 1e-3 is left out: k foot > 7.43
_CUT_K_FOOT = 7.43
# 256 equiprobable values of the standard normal (quantiles at (i + 0.5) / 256), unit variance
_NORMAL_LUT = np.array([NormalDist().inv_cdf((i + 0.5) / 256.0) for i in range(256)])
_NORMAL_LUT = (_NORMAL_LUT / _NORMAL_LUT.std()).astype(np.float32)
_BAND_ROWS = 24  # ground rows per band: ~10 float32 arrays of 24 x 640 stay in a 1 MB cache
_FINISH_ROWS = 32  # frame rows per band of the finishing: two float32 arrays of 32 x 1280 x 3
_SAMPLE_BUDGET = 100_000  # sub-samples per patch: 16 x 16 per rim pixel, fewer if it is long


@dataclasses.dataclass(frozen=True)
class Ground:
    """A textured ground (the default renderer has none of this: the plain olive ground).

    texture: waves (wavelength m, direction deg, amplitude DN, channel weights B, G, R), as
    ``_TEXTURE``; base_bgr: (3,) the first material (e.g. grass); soil_bgr: (3,) the second
    material or None; mix_waves: waves (wavelength m, direction deg, amplitude, phase rad) of the
    field that chooses between them (sum > 0: soil), mix_softness: its tanh scale; runway: None
    or (heading_deg, width_m, from_m, to_m, bgr (3,)): a strip through the map origin along the
    heading, from_m..to_m along it; runway_texture: fraction of the ground texture on the strip.
    """

    texture: tuple = _TEXTURE
    base_bgr: tuple = tuple(float(c) for c in _GROUND_BGR)
    soil_bgr: tuple | None = None
    mix_waves: tuple = ()
    mix_softness: float = 0.3
    runway: tuple | None = None
    runway_texture: float = 0.3


class Renderer:
    """Renders frames of one camera (fixed K, distortion, size).

    Parameters
    ----------
    K : ndarray (3, 3)
        Camera matrix, px.
    dist : ndarray (n,)
        OpenCV distortion coefficients.
    width_px, height_px : int
    ground_d : float
        Down coordinate of the flat ground in the map frame, m.
    haze_m : float or None
        Distance over which contrast falls by e (None: clear air).
    ground : Ground or None
        A textured ground (None: the plain one, exactly as before :class:`Ground` existed).
    """

    def __init__(self, K, dist, width_px, height_px, *, ground_d=0.0, haze_m=8000.0, ground=None):
        self.K = np.asarray(K, dtype=float)
        self.dist = np.asarray(dist, dtype=float)
        self.width_px, self.height_px = int(width_px), int(height_px)
        self.ground_d = float(ground_d)
        self.haze_m = haze_m
        self.ground = ground
        self.f_px = 0.5 * (self.K[0, 0] + self.K[1, 1])
        H, W = self.height_px, self.width_px
        # full-resolution rays, for the patches: x, y (H, W) of [x, y, 1]
        vv, uu = np.mgrid[0:H, 0:W].astype(np.float64)
        xy = self._undistort(np.column_stack([uu.ravel(), vv.ravel()]))
        self._x = xy[:, 0].reshape(H, W).astype(np.float32)
        self._y = xy[:, 1].reshape(H, W).astype(np.float32)
        # the half-resolution grid of the ground: the positions cv2.resize interpolates from
        h2, w2 = (H + 1) // 2, (W + 1) // 2
        gu = (np.arange(w2) + 0.5) * W / w2 - 0.5
        gv = (np.arange(h2) + 0.5) * H / h2 - 0.5
        gvv, guu = np.meshgrid(gv, gu, indexing="ij")
        gxy = self._undistort(np.column_stack([guu.ravel(), gvv.ravel()]))
        self._gx = gxy[:, 0].reshape(h2, w2).astype(np.float32)
        self._gy = gxy[:, 1].reshape(h2, w2).astype(np.float32)
        self._gnorm = np.sqrt(1.0 + self._gx.astype(np.float64) ** 2
                              + self._gy.astype(np.float64) ** 2).astype(np.float32)
        self._grid_step_px = 0.5 * (W / w2 + H / h2)

    @classmethod
    def for_camera(cls, camera, **kw):
        """Build from any object with K, dist, width_px, height_px (e.g. photogrammetry.Camera)."""
        return cls(camera.K, camera.dist, camera.width_px, camera.height_px, **kw)

    def _undistort(self, uv):
        """Normalised coordinates [x, y] (n, 2) of raw pixels uv (n, 2)."""
        xy = cv2.undistortPointsIter(np.ascontiguousarray(uv, dtype=np.float64).reshape(-1, 1, 2),
                                     self.K, self.dist, None, None, _UNDISTORT_CRITERIA)
        return xy.reshape(-1, 2)

    def render(self, r_cw_w, C_wc, patches, effects=Effects(), rng=None, patch_poses=None):
        """One BGR frame.

        Parameters
        ----------
        r_cw_w : ndarray (3,)
            Camera optical centre in the map frame, m.
        C_wc : ndarray (3, 3)
            Camera-to-map DCM (camera axes x right, y down, z forward).
        patches : sequence of Patch
            Landmarks and distractors; later patches paint over earlier ones.
        effects : Effects
        rng : numpy Generator or None
            Needed only if effects.noise_sd > 0.
        patch_poses : sequence of (r_cw_w (3,), C_wc (3, 3)) or None
            The camera pose each patch is painted at (a rolling shutter: the pose when its
            rows were exposed); None: all at the frame's pose.

        Returns
        -------
        ndarray (height_px, width_px, 3) uint8
        """
        if effects.noise_sd > 0.0 and rng is None:
            raise ValueError("rng: required when effects.noise_sd > 0")
        r_cw_w = np.asarray(r_cw_w, dtype=float)
        C_wc = np.asarray(C_wc, dtype=float)
        ground = self._ground(r_cw_w, C_wc)
        if patch_poses is None:
            poses = [(r_cw_w, C_wc)] * len(patches)
        else:
            poses = [(np.asarray(r, dtype=float), np.asarray(C, dtype=float)) for r, C in patch_poses]
            if len(poses) != len(patches):
                raise ValueError(f"patch_poses: expected {len(patches)} poses, got {len(poses)}")
        boxes = [(p, b, pose) for p, pose in zip(patches, poses, strict=True)
                 if (b := self._patch_box(p, *pose)) is not None]
        sigma = float(effects.blur_sd_px)
        # blur is linear: blur(ground + paint) = blur(ground) + blur(paint - ground), the first
        # on the ground's half-resolution grid (rms 0.2 DN from blurring the full frame), the
        # second only in the patches' box, padded by the kernel's radius
        source = ground if sigma <= 0.0 else cv2.GaussianBlur(ground, (0, 0), sigma / self._grid_step_px)
        delta = None
        if boxes:
            pad = int(math.ceil(4.0 * sigma)) + 1 if sigma > 0.0 else 0
            u0 = max(min(b[0] for _, b, _ in boxes) - pad, 0)
            v0 = max(min(b[1] for _, b, _ in boxes) - pad, 0)
            u1 = min(max(b[2] for _, b, _ in boxes) + pad, self.width_px)
            v1 = min(max(b[3] for _, b, _ in boxes) + pad, self.height_px)
            bare = self._upsampled(ground, u0, v0, u1, v1)
            painted = bare.copy()
            for patch, box, (r_p, C_p) in boxes:
                self._paint(painted, patch, r_p, C_p, box, (u0, v0))
            painted -= bare
            delta = (u0, v0, u1, v1, painted if sigma <= 0.0 else cv2.GaussianBlur(painted, (0, 0), sigma))
        # the full frame in bands of rows that stay in the cache (the frame's float32 passes are
        # bound by memory): upsampled ground, plus the patches, times the gain, plus the noise,
        # rounded (half to even, as np.rint) and saturated to 8 bits
        H, W = self.height_px, self.width_px
        out = np.empty((H, W, 3), np.uint8)
        gain = float(effects.exposure)
        if effects.noise_sd > 0.0:
            n = H * W * 3
            raw = rng.bit_generator.random_raw(-(-n // 8)).view(np.uint8)[:n].reshape(H, W, 3)
            lut = _NORMAL_LUT * np.float32(effects.noise_sd)
        h2, w2 = source.shape[:2]
        whole = (None if (H, W) == (2 * h2, 2 * w2)
                 else cv2.resize(source, (W, H), interpolation=cv2.INTER_LINEAR))  # odd sizes
        for r0 in range(0, H, _FINISH_ROWS):
            r1 = min(r0 + _FINISH_ROWS, H)
            if whole is None:
                # rows r0:r1 of the 2x upsampling from the grid rows they interpolate (r0 even):
                # the same values as cv2.resize of the whole grid
                s0, s1 = max(r0 // 2 - 1, 0), min((r1 + 1) // 2 + 1, h2)
                up = cv2.resize(source[s0:s1], (W, 2 * (s1 - s0)), interpolation=cv2.INTER_LINEAR)
                band = up[r0 - 2 * s0:r1 - 2 * s0]
            else:
                band = whole[r0:r1].copy()
            if delta is not None and r0 < delta[3] and r1 > delta[1]:
                u0, v0, u1, v1, d = delta
                a, b = max(r0, v0), min(r1, v1)
                band[a - r0:b - r0, u0:u1] += d[a - v0:b - v0]
            if effects.noise_sd > 0.0:
                cv2.addWeighted(band, gain, cv2.LUT(raw[r0:r1], lut), 1.0, 0.0, dst=out[r0:r1],
                                dtype=cv2.CV_8U)
            else:
                cv2.convertScaleAbs(band, dst=out[r0:r1], alpha=gain)  # band >= 0: |x| = x
        if effects.jpeg_quality is not None:
            ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(effects.jpeg_quality),
                                                 cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
                                                 JPEG_CHROMA[effects.jpeg_chroma]])
            out = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        return out

    def _ground(self, r_cw_w, C_wc):
        """Ground and sky on the half-resolution grid: (h2, w2, 3) float32 BGR."""
        h2, w2 = self._gx.shape
        planes = [np.full((h2, w2), c, np.float32) for c in SKY_BGR]
        height = self.ground_d - float(r_cw_w[2])
        if not height > 0.0:
            return cv2.merge(planes)  # at or below the ground: no ray meets it going down
        (c00, c01, c02), (c10, c11, c12), (c20, c21, c22) = C_wc.tolist()
        d_z = cv2.addWeighted(self._gx, c20, self._gy, c21, c22)
        valid = d_z > 1e-9
        rows = np.flatnonzero(valid.any(axis=1))
        if rows.size == 0:
            return cv2.merge(planes)
        # only the rows that see the ground, in bands that stay in the cache (~3x faster than
        # whole-grid operations, which are bound by memory)
        for j0 in range(int(rows[0]), int(rows[-1]) + 1, _BAND_ROWS):
            j1 = min(j0 + _BAND_ROWS, int(rows[-1]) + 1)
            self._ground_band(planes, j0, j1, d_z[j0:j1], valid[j0:j1], height, r_cw_w, C_wc)
        return cv2.merge(planes)

    def _ground_band(self, planes, j0, j1, d_z, valid, height, r_cw_w, C_wc):
        """Rows j0:j1 of the ground into planes (3 of (h2, w2) float32), where valid."""
        (c00, c01, c02), (c10, c11, c12), _ = C_wc.tolist()
        gx, gy, norm = self._gx[j0:j1], self._gy[j0:j1], self._gnorm[j0:j1]
        d_z = np.maximum(d_z, np.float32(1e-9))
        lam = cv2.divide(height, d_z)  # ray scale to the ground: hit = r + lam [x, y, 1]_w
        dn = cv2.multiply(cv2.addWeighted(gx, c00, gy, c01, c02), lam)
        de = cv2.multiply(cv2.addWeighted(gx, c10, gy, c11, c12), lam)
        slant = cv2.multiply(lam, norm)
        # footprint of a grid sample: s / f across, stretched by 1 / sin(grazing angle) along
        graze = np.maximum(cv2.divide(d_z, norm), np.float32(0.02))
        foot = cv2.divide(slant, graze, scale=self._grid_step_px / self.f_px)
        foot2 = cv2.multiply(foot, foot)
        foot_min = float(foot.min())
        # texture per channel: the sum of the waves, plus the departures of blue and red from
        # the (1, 1, 1) channel weights
        if self.ground is not None:
            shade = self._textured(dn, de, foot, foot2, r_cw_w)
            self._finish_band(planes, j0, j1, shade, slant, valid)
            return
        shade = [np.zeros_like(foot) for _ in range(3)]
        for lam_w, ang, amp, wgt in _TEXTURE:
            k = 2.0 * math.pi / lam_w
            if foot_min * k >= _CUT_K_FOOT:
                continue
            ca, sa = math.cos(math.radians(ang)), math.sin(math.radians(ang))
            phase0 = math.fmod(k * (ca * float(r_cw_w[0]) + sa * float(r_cw_w[1])), 2.0 * math.pi)
            wave = np.sin(cv2.addWeighted(dn, k * ca, de, k * sa, phase0))
            # band limiting: a sinusoid averaged over the footprint fades as exp(-(k foot)^2/8)
            wave *= np.exp(foot2 * np.float32(-0.125 * k * k))
            shade[1] += np.float32(amp) * wave
            for c in (0, 2):
                if wgt[c] != 1.0:
                    shade[c] += np.float32(amp * (wgt[c] - 1.0)) * wave
        shade[0] += shade[1]
        shade[2] += shade[1]
        t = None if self.haze_m is None else np.exp(slant * np.float32(-1.0 / self.haze_m))
        for c in range(3):
            ch = shade[c]
            if t is None:
                ch += np.float32(_GROUND_BGR[c])
            else:  # haze + t (ground - haze)
                ch += np.float32(_GROUND_BGR[c] - HAZE_BGR[c])
                ch *= t
                ch += np.float32(HAZE_BGR[c])
            np.copyto(planes[c][j0:j1], ch, where=valid)

    @staticmethod
    def _waves(dn, de, foot2, foot_range, r_cw_w, waves):
        """Sum of band-limited sinusoids amp sin(k (c n + s e) + phase) over ground points
        (dn, de relative to the camera), each faded by exp(-(k foot)^2 / 8) (left out where it
        is above 0.999 over the whole band); float32 like dn. foot_range: (min, max) footprint."""
        out = np.zeros_like(dn)
        for lam_w, ang, amp, phase in waves:
            k = 2.0 * math.pi / lam_w
            if foot_range[0] * k >= _CUT_K_FOOT:
                continue
            ca, sa = math.cos(math.radians(ang)), math.sin(math.radians(ang))
            phase0 = math.fmod(k * (ca * float(r_cw_w[0]) + sa * float(r_cw_w[1])) + phase, 2.0 * math.pi)
            wave = np.sin(cv2.addWeighted(dn, k * ca, de, k * sa, phase0))
            if 0.125 * (k * foot_range[1]) ** 2 > 1e-3:
                wave *= np.exp(foot2 * np.float32(-0.125 * k * k))
            if amp != 1.0:
                wave *= np.float32(amp)
            out += wave
        return out

    def _textured(self, dn, de, foot, foot2, r_cw_w):
        """The textured ground's colour (three float32 planes, before haze) at ground points
        dn, de (m, relative to the camera) with sample footprint foot (m)."""
        g = self.ground
        foot_range = (float(foot.min()), float(foot.max()))
        shade = [np.zeros_like(foot) for _ in range(3)]
        for lam_w, ang, amp, wgt in g.texture:
            wave = self._waves(dn, de, foot2, foot_range, r_cw_w, ((lam_w, ang, 1.0, 0.0),))
            for c in range(3):
                cv2.scaleAdd(wave, float(amp * wgt[c]), shade[c], dst=shade[c])
        base = [np.full_like(foot, np.float32(g.base_bgr[c])) for c in range(3)]
        if g.soil_bgr is not None and g.mix_waves:
            field = self._waves(dn, de, foot2, foot_range, r_cw_w, g.mix_waves)
            a = np.tanh(field * np.float32(1.0 / g.mix_softness)) * np.float32(0.5) + np.float32(0.5)
            for c in range(3):
                base[c] += a * np.float32(g.soil_bgr[c] - g.base_bgr[c])
        for c in range(3):
            shade[c] += base[c]
        if g.runway is not None:
            heading_deg, width_m, from_m, to_m, bgr = g.runway
            ch, sh = math.cos(math.radians(heading_deg)), math.sin(math.radians(heading_deg))
            n0, e0 = float(r_cw_w[0]), float(r_cw_w[1])
            along = cv2.addWeighted(dn, ch, de, sh, ch * n0 + sh * e0)
            across = np.abs(cv2.addWeighted(dn, -sh, de, ch, -sh * n0 + ch * e0))
            inv = cv2.divide(1.0, np.maximum(foot, np.float32(0.05)))
            m = np.clip((np.float32(0.5 * width_m) - across) * inv + np.float32(0.5), 0.0, 1.0)
            m *= np.clip((along - np.float32(from_m)) * inv + np.float32(0.5), 0.0, 1.0)
            m *= np.clip((np.float32(to_m) - along) * inv + np.float32(0.5), 0.0, 1.0)
            for c in range(3):
                # the strip: its grey with a fraction of the ground's texture on it
                strip = (shade[c] - base[c]) * np.float32(g.runway_texture) + np.float32(bgr[c])
                shade[c] += m * (strip - shade[c])
        return shade

    def _finish_band(self, planes, j0, j1, shade, slant, valid):
        """Haze on the band's colour planes (in place) and into planes where valid."""
        t = None if self.haze_m is None else np.exp(slant * np.float32(-1.0 / self.haze_m))
        for c in range(3):
            ch = shade[c]
            if t is not None:  # haze + t (ground - haze)
                ch -= np.float32(HAZE_BGR[c])
                ch *= t
                ch += np.float32(HAZE_BGR[c])
            np.copyto(planes[c][j0:j1], np.maximum(ch, np.float32(0.0)), where=valid)

    def _upsampled(self, ground, u0, v0, u1, v1):
        """The box [u0, u1) x [v0, v1) of the full-frame bilinear upsampling of ground (the
        values cv2.resize gives there), (v1 - v0, u1 - u0, 3) float32."""
        h2, w2 = ground.shape[:2]
        sx, sy = w2 / self.width_px, h2 / self.height_px
        M = np.array([[sx, 0.0, (u0 + 0.5) * sx - 0.5], [0.0, sy, (v0 + 0.5) * sy - 0.5]])
        return cv2.warpAffine(ground, M, (u1 - u0, v1 - v0), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REPLICATE)

    def _patch_box(self, patch, r_cw_w, C_wc):
        """The pixel box (u0, v0, u1, v1) the patch can cover, or None if nothing of it shows
        (it is off the frame, behind the camera, or the camera is at or below the ground)."""
        if not self.ground_d - float(r_cw_w[2]) > 0.0:
            return None
        pts = patch.outline()
        p_w = np.column_stack([pts, np.full(len(pts), self.ground_d)])
        r_c = (p_w - r_cw_w) @ C_wc
        if (r_c[:, 2] <= 0.0).any():
            return None  # (partly) behind the camera: not needed on approach
        uv, _ = cv2.projectPoints(r_c.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.K, self.dist)
        uv = uv.reshape(-1, 2)
        if not np.isfinite(uv).all():
            # the distortion polynomial overflows far outside the field (a big patch beside and
            # below the camera): the whole frame, each pixel decided from its own ray
            return 0, 0, self.width_px, self.height_px
        u0, v0 = np.floor(uv.min(0)).astype(int) - 1
        u1, v1 = np.ceil(uv.max(0)).astype(int) + 2
        u0, v0 = max(int(u0), 0), max(int(v0), 0)
        u1, v1 = min(int(u1), self.width_px), min(int(v1), self.height_px)
        if u1 <= u0 or v1 <= v0:
            return None
        return u0, v0, u1, v1

    def _paint(self, img, patch, r_cw_w, C_wc, box, origin=(0, 0)):
        """Area-averaged paint of one patch into img (float32, BGR), in place: box (u0, v0, u1,
        v1) from _patch_box, in frame pixels; origin: the frame pixel of img[0, 0]."""
        u0, v0, u1, v1 = box
        height = self.ground_d - float(r_cw_w[2])
        # rays of the box's pixel centres and their derivatives along u and v (central
        # differences of the map, one-sided at the image edge)
        e0, e1 = max(v0 - 1, 0), min(v1 + 1, self.height_px)
        f0, f1 = max(u0 - 1, 0), min(u1 + 1, self.width_px)
        xs = self._x[e0:e1, f0:f1].astype(np.float64)
        ys = self._y[e0:e1, f0:f1].astype(np.float64)
        inner = (slice(v0 - e0, v1 - e0), slice(u0 - f0, u1 - f0))
        x_v, x_u = (g[inner] for g in np.gradient(xs))
        y_v, y_u = (g[inner] for g in np.gradient(ys))
        x, y = xs[inner], ys[inner]
        # the patch as linear forms L_i(p) of the ray p = [x, y, 1]: the ground hit is
        # r + (h / d_z) C_wc p, so (hit - centre) d_z is linear in p
        C = C_wc
        rel_n = float(r_cw_w[0]) - patch.centre_ne[0]
        rel_e = float(r_cw_w[1]) - patch.centre_ne[1]
        l_n = rel_n * C[2] + height * C[0]  # (n - n0) d_z
        l_e = rel_e * C[2] + height * C[1]  # (e - e0) d_z
        if patch.shape == "disc":
            forms = [l_n, l_e, 0.5 * patch.size_m[0] * C[2]]  # inside: L0^2 + L1^2 - L2^2 <= 0
        else:
            c, s = math.cos(math.radians(patch.yaw_deg)), math.sin(math.radians(patch.yaw_deg))
            along, across = c * l_n + s * l_e, -s * l_n + c * l_e
            ha, hb = 0.5 * patch.size_m[0] * C[2], 0.5 * patch.size_m[1] * C[2]
            forms = [along - ha, -along - ha, across - hb, -across - hb]  # inside: all <= 0
        alpha = [f[0] * x + f[1] * y + f[2] for f in forms]           # at the pixel centres
        beta = [(f[0] * x_u + f[1] * y_u, f[0] * x_v + f[1] * y_v) for f in forms]  # per px
        spread = [0.5 * (np.abs(bu) + np.abs(bv)) for bu, bv in beta]  # max |beta . o|
        if patch.shape == "disc":
            q0 = alpha[0] ** 2 + alpha[1] ** 2 - alpha[2] ** 2
            var = sum(2.0 * np.abs(a) * b + b * b for a, b in zip(alpha, spread, strict=True))
            inside, outside = q0 + var < 0.0, q0 - var > 0.0
        else:
            inside = np.logical_and.reduce([a + b < 0.0 for a, b in zip(alpha, spread, strict=True)])
            outside = np.logical_or.reduce([a - b > 0.0 for a, b in zip(alpha, spread, strict=True)])
        cover = inside.astype(np.float64)
        rim = ~(inside | outside)
        n_rim = int(np.count_nonzero(rim))
        if n_rim:
            S = 16 if n_rim * 256 <= _SAMPLE_BUDGET else (8 if n_rim * 64 <= _SAMPLE_BUDGET else 4)
            off = (np.arange(S) + 0.5) / S - 0.5
            ou, ov = (o.ravel() for o in np.meshgrid(off, off))
            vals = [a[rim][:, None] + bu[rim][:, None] * ou + bv[rim][:, None] * ov
                    for a, (bu, bv) in zip(alpha, beta, strict=True)]
            if patch.shape == "disc":
                hit = vals[0] ** 2 + vals[1] ** 2 - vals[2] ** 2 <= 0.0
            else:
                hit = np.logical_and.reduce([v <= 0.0 for v in vals])
            cover[rim] = hit.mean(axis=1)
        if not cover.any():
            return
        paint = np.broadcast_to(np.asarray(patch.bgr, dtype=float), cover.shape + (3,))
        if self.haze_m is not None:
            d_z = np.maximum(C[2, 0] * x + C[2, 1] * y + C[2, 2], 1e-12)  # covered: d_z > 0
            slant = height * np.sqrt(1.0 + x * x + y * y) / d_z
            t = np.exp(-slant / self.haze_m)[..., None]
            paint = t * paint + (1.0 - t) * np.asarray(HAZE_BGR)
        block = img[v0 - origin[1]:v1 - origin[1], u0 - origin[0]:u1 - origin[0]]
        block += (cover[..., None] * (paint - block)).astype(np.float32)
