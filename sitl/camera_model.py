"""The frame a camera would see on approach: textured ground, painted discs, optics, sensor.

Truth side of the simulator: imports only companion.frames / companion.earth (here neither is
needed beyond numpy and OpenCV), never the photogrammetry it tests. Geometry is exact ray
casting onto the flat ground plane ``d = ground_d`` of the map frame w (NED about the touchdown
point):

* every pixel centre is undistorted once (OpenCV's model, ``cv2.undistortPointsIter``; the map
  is cached per camera) into a ray ``C_wc [x, y, 1]``, intersected with the ground, and shaded
  by a band-limited procedural texture (low-saturation olive/brown, sinusoids attenuated by the
  pixel footprint so distant ground does not alias into false colour);
* painted patches (the landmarks R, G, B as discs of their physical diameter; distractors such
  as a red car or a green field as rectangles) are area-averaged: in the patch's image box each
  pixel is supersampled S x S (S <= 8, fewer for big boxes), each sub-ray is cast to the ground,
  and the covered fraction a mixes ``(1 - a) ground + a paint`` - so a disc 1.5 px tall renders
  as the partial pixels a real sensor integrates;
* atmosphere: colours fade towards the haze colour as ``exp(-s / haze_m)`` with slant range s;
* sensor and link (:class:`Effects`): optical blur (Gaussian, sigma px), exposure gain,
  Gaussian read noise (DN), 8-bit quantisation, JPEG compression.
"""

import dataclasses
import math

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
    blur_sd_px: Gaussian optical blur; jpeg_quality: 1-100 or None for none."""

    exposure: float = 1.0
    noise_sd: float = 0.0
    blur_sd_px: float = 0.0
    jpeg_quality: int | None = None


# texture: (wavelength m, direction deg, amplitude DN, channel weights B, G, R)
_TEXTURE = (
    (97.0, 20.0, 10.0, (1.0, 1.0, 1.0)),
    (41.0, 75.0, 8.0, (0.6, 1.0, 1.1)),
    (17.0, 130.0, 7.0, (1.0, 1.0, 1.0)),
    (7.3, 160.0, 6.0, (0.8, 1.0, 1.0)),
    (3.1, 45.0, 5.0, (1.0, 1.0, 1.0)),
)
_GROUND_BGR = np.array([92.0, 106.0, 114.0])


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
    """

    def __init__(self, K, dist, width_px, height_px, *, ground_d=0.0, haze_m=8000.0):
        self.K = np.asarray(K, dtype=float)
        self.dist = np.asarray(dist, dtype=float)
        self.width_px, self.height_px = int(width_px), int(height_px)
        self.ground_d = float(ground_d)
        self.haze_m = haze_m
        vv, uu = np.mgrid[0:self.height_px, 0:self.width_px].astype(np.float64)
        self._rays_c = self._rays(np.column_stack([uu.ravel(), vv.ravel()]))
        self.f_px = 0.5 * (self.K[0, 0] + self.K[1, 1])

    @classmethod
    def for_camera(cls, camera, **kw):
        """Build from any object with K, dist, width_px, height_px (e.g. photogrammetry.Camera)."""
        return cls(camera.K, camera.dist, camera.width_px, camera.height_px, **kw)

    def _rays(self, uv):
        """Camera-frame rays [x, y, 1] (n, 3) of raw pixels uv (n, 2)."""
        xy = cv2.undistortPointsIter(np.ascontiguousarray(uv, dtype=np.float64).reshape(-1, 1, 2),
                                     self.K, self.dist, None, None, _UNDISTORT_CRITERIA)
        xy = xy.reshape(-1, 2)
        return np.column_stack([xy, np.ones(len(xy))])

    def _cast(self, rays_c, r_cw_w, C_wc):
        """Ground hits of camera rays: (n_north, e_east, slant range s, valid) arrays."""
        d_w = rays_c @ C_wc.T
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = (self.ground_d - r_cw_w[2]) / d_w[:, 2]
        valid = (d_w[:, 2] > 1e-9) & (lam > 0.0)
        lam = np.where(valid, lam, np.nan)
        n = r_cw_w[0] + lam * d_w[:, 0]
        e = r_cw_w[1] + lam * d_w[:, 1]
        s = lam * np.linalg.norm(d_w, axis=1)
        return n, e, s, valid, d_w

    def _ground(self, n, e, s, d_w):
        """Ground colour (n, 3) BGR float of hits with slant range s and ray directions d_w."""
        # pixel footprint on the ground: s / f across, stretched by 1/sin(grazing angle) along
        graze = np.abs(d_w[:, 2]) / np.linalg.norm(d_w, axis=1)
        foot = s / self.f_px / np.maximum(graze, 0.02)
        col = np.tile(_GROUND_BGR, (len(n), 1))
        for lam, ang, amp, w in _TEXTURE:
            k = 2.0 * np.pi / lam
            a = math.radians(ang)
            phase = k * (math.cos(a) * n + math.sin(a) * e)
            # band limiting: a sinusoid averaged over the footprint fades as exp(-(k foot)^2/8)
            att = np.exp(-0.125 * (k * foot) ** 2)
            col = col + (amp * att * np.sin(phase))[:, None] * np.asarray(w)[None, :]
        return col

    def _haze(self, col, s):
        if self.haze_m is None:
            return col
        t = np.exp(-np.nan_to_num(s, nan=1e9) / self.haze_m)[:, None]
        return t * col + (1.0 - t) * np.asarray(HAZE_BGR)

    def render(self, r_cw_w, C_wc, patches, effects=Effects(), rng=None):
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

        Returns
        -------
        ndarray (height_px, width_px, 3) uint8
        """
        r_cw_w = np.asarray(r_cw_w, dtype=float)
        n, e, s, valid, d_w = self._cast(self._rays_c, r_cw_w, C_wc)
        img = np.tile(np.asarray(SKY_BGR), (len(n), 1))
        if valid.any():
            g = self._ground(n[valid], e[valid], s[valid], d_w[valid])
            img[valid] = self._haze(g, s[valid])
        img = img.reshape(self.height_px, self.width_px, 3)
        for patch in patches:
            self._paint(img, patch, r_cw_w, C_wc)
        if effects.blur_sd_px > 0.0:
            img = cv2.GaussianBlur(img, (0, 0), effects.blur_sd_px)
        img = img * effects.exposure
        if effects.noise_sd > 0.0:
            if rng is None:
                raise ValueError("rng: required when effects.noise_sd > 0")
            img = img + rng.normal(0.0, effects.noise_sd, img.shape)
        out = np.clip(np.rint(img), 0, 255).astype(np.uint8)
        if effects.jpeg_quality is not None:
            ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(effects.jpeg_quality)])
            out = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        return out

    def _paint(self, img, patch, r_cw_w, C_wc):
        """Area-averaged paint of one patch into img (H, W, 3) float, in place."""
        pts = patch.outline()
        p_w = np.column_stack([pts, np.full(len(pts), self.ground_d)])
        r_c = (p_w - r_cw_w) @ C_wc
        if (r_c[:, 2] <= 0.0).any():
            return  # (partly) behind the camera: not needed on approach
        uv, _ = cv2.projectPoints(r_c.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.K, self.dist)
        uv = uv.reshape(-1, 2)
        u0, v0 = np.floor(uv.min(0)).astype(int) - 1
        u1, v1 = np.ceil(uv.max(0)).astype(int) + 2
        u0, v0 = max(u0, 0), max(v0, 0)
        u1, v1 = min(u1, self.width_px), min(v1, self.height_px)
        if u1 <= u0 or v1 <= v0:
            return
        npx = (u1 - u0) * (v1 - v0)
        S = int(max(2, min(8, math.floor(math.sqrt(400_000 / npx)))))
        off = (np.arange(S) + 0.5) / S - 0.5
        vv, uu = np.mgrid[v0:v1, u0:u1]
        su = np.broadcast_to(uu[..., None, None] + off[None, None, None, :],
                             (v1 - v0, u1 - u0, S, S)).ravel()
        sv = np.broadcast_to(vv[..., None, None] + off[None, None, :, None],
                             (v1 - v0, u1 - u0, S, S)).ravel()
        rays = self._rays(np.column_stack([su, sv]))
        n, e, s, valid, _ = self._cast(rays, r_cw_w, C_wc)
        inside = valid & patch.contains(np.nan_to_num(n), np.nan_to_num(e))
        a = inside.reshape(v1 - v0, u1 - u0, S * S).mean(-1)
        if not a.any():
            return
        shape = (v1 - v0, u1 - u0, S * S)
        hits = inside.reshape(shape).sum(-1)
        s_mean = np.where(inside, s, 0.0).reshape(shape).sum(-1) / np.maximum(hits, 1)
        paint = np.tile(np.asarray(patch.bgr, dtype=float), ((v1 - v0) * (u1 - u0), 1))
        paint = self._haze(paint, s_mean.ravel())
        paint = paint.reshape(v1 - v0, u1 - u0, 3)
        block = img[v0:v1, u0:u1]
        img[v0:v1, u0:u1] = (1.0 - a[..., None]) * block + a[..., None] * paint
