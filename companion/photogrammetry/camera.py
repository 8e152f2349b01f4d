"""Pinhole camera with OpenCV's distortion model, and the camera-to-body mount.

Frames (package docstring): c is the camera frame, x right, y down, z forward (optical axis);
b is the body (IMU) frame FRD; w is the landmark map, NED about the touchdown point.

Projection (OpenCV's model, *Camera Calibration and 3D Reconstruction* in the OpenCV 4
documentation): a point ``r_c = [X, Y, Z]`` with Z > 0 goes to normalised coordinates
``x = X/Z, y = Y/Z``, is distorted by the radial/tangential (k1 k2 p1 p2 [k3 [k4 k5 k6]])
polynomial, and lands on pixels ``[u, v] = K [x_d, y_d, 1]``. Pixel (0, 0) is the centre of the
top-left pixel. Undistortion is :func:`cv2.undistortPointsIter` (iterative, to 1e-10).

Mount: ``rpy_deg = (0, 0, 0)`` puts the optical axis along body x, image right along body y and
image down along body z; the angles rotate the camera, as ZYX Euler angles of a "camera FRD"
frame relative to the body, so ``rpy_deg = (0, -5, 0)`` tilts it 5 deg down. Hence
``C_bc = C_nb_from_euler(rpy) @ C_FRD_c`` with the fixed axis permutation ``C_FRD_c``.
"""

import dataclasses
import math

import cv2
import numpy as np

from companion import frames

# columns: the camera's x (right), y (down), z (forward) axes in a forward-right-down frame
C_FRD_C = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])

_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
_ZERO3 = np.zeros(3)
_ZERO3.setflags(write=False)


@dataclasses.dataclass(frozen=True, slots=True, eq=False)
class Camera:
    """Intrinsics of one calibrated camera.

    Attributes
    ----------
    K : ndarray (3, 3)
        Camera matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``, px.
    dist : ndarray (n,)
        OpenCV distortion coefficients (n in 4, 5, 8; zeros for none).
    width_px, height_px : int
        Image size the calibration is valid for.
    focal_sd : float
        One-sigma relative error of the focal length (fx and fy together, a scale), e.g. 0.005.
    principal_point_sd_px : float
        One-sigma error of cx and cy (each, independent), px.
    """

    K: np.ndarray
    dist: np.ndarray
    width_px: int
    height_px: int
    focal_sd: float = 0.0
    principal_point_sd_px: float = 0.0

    @classmethod
    def from_fov(cls, width_px, height_px, hfov_deg, dist=(0.0, 0.0, 0.0, 0.0, 0.0)):
        """Square pixels, principal point at the image centre, horizontal field of view hfov_deg."""
        f = 0.5 * width_px / math.tan(math.radians(hfov_deg) / 2.0)
        K = np.array([[f, 0.0, (width_px - 1) / 2.0], [0.0, f, (height_px - 1) / 2.0],
                      [0.0, 0.0, 1.0]])
        return cls(K, np.asarray(dist, dtype=float), int(width_px), int(height_px))

    @property
    def f_px(self):
        """Mean focal length, px."""
        return 0.5 * (self.K[0, 0] + self.K[1, 1])

    def project(self, r_c):
        """Pixels of points in the camera frame.

        r_c: (n, 3) m (or any unit), camera frame; points with Z <= 0 give NaN.
        Returns (n, 2) px, distorted (raw image) coordinates.
        """
        r_c = np.atleast_2d(np.asarray(r_c, dtype=float))
        out = np.full((r_c.shape[0], 2), np.nan)
        ok = r_c[:, 2] > 0.0
        if ok.any():
            uv, _ = cv2.projectPoints(r_c[ok].reshape(-1, 1, 3), _ZERO3, _ZERO3, self.K,
                                      self.dist)
            out[ok] = uv.reshape(-1, 2)
        return out

    def normalised_from_px(self, uv_px):
        """Undistorted normalised coordinates ``[X/Z, Y/Z]`` of raw pixels. (n, 2) px -> (n, 2)."""
        uv = np.ascontiguousarray(uv_px, dtype=float).reshape(-1, 1, 2)
        xy = cv2.undistortPointsIter(uv, self.K, self.dist, None, None, _UNDISTORT_CRITERIA)
        return xy.reshape(-1, 2)

    def px_from_normalised(self, xy):
        """Raw (distorted) pixels of normalised coordinates. (n, 2) -> (n, 2) px."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        pts = np.empty((len(xy), 1, 3))
        pts[:, 0, :2] = xy
        pts[:, 0, 2] = 1.0
        uv, _ = cv2.projectPoints(pts, _ZERO3, _ZERO3, self.K, self.dist)
        return uv.reshape(-1, 2)

    def in_image(self, uv_px, margin_px=0.0):
        """True where the pixel (n, 2) lies inside the image by at least margin_px. -> (n,) bool."""
        uv = np.atleast_2d(uv_px)
        # NaN compares False (no warning): a point that does not project is not in the image
        return ((uv[:, 0] >= margin_px - 0.5) & (uv[:, 0] <= self.width_px - 0.5 - margin_px)
                & (uv[:, 1] >= margin_px - 0.5) & (uv[:, 1] <= self.height_px - 0.5 - margin_px))


@dataclasses.dataclass(frozen=True, slots=True, eq=False)
class Mount:
    """Where the camera sits on the body.

    Attributes
    ----------
    rpy_deg : tuple of 3 float
        Camera orientation relative to the body (see the module docstring), deg.
    r_cb_b : ndarray (3,)
        Camera optical centre relative to the IMU, body axes, m.
    sd : float
        One-sigma error of the camera's alignment to the body about each axis, rad.
    """

    rpy_deg: tuple = (0.0, 0.0, 0.0)
    r_cb_b: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    sd: float = 0.0
    # built once (the per-frame pose chain asks for them a dozen times); read-only
    _C_bc: np.ndarray = dataclasses.field(init=False, repr=False)
    _r_cb_c: np.ndarray = dataclasses.field(init=False, repr=False)

    def __post_init__(self):
        C = frames.C_nb_from_euler(*(math.radians(float(a)) for a in self.rpy_deg)) @ C_FRD_C
        r = C.T @ np.asarray(self.r_cb_b, dtype=float)
        for name, value in (("_C_bc", C), ("_r_cb_c", r)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    @property
    def C_bc(self):
        """DCM (3, 3) taking camera-frame vectors to the body frame (read-only, shared)."""
        return self._C_bc

    @property
    def r_cb_c(self):
        """(3,) m, r_cb_b in camera axes (read-only): the body is at ``r_cw_w - C_wc r_cb_c``."""
        return self._r_cb_c


def camera_pose_from_body(r_bw_w, C_wb, mount):
    """Camera pose from the body pose: (r_cw_w (3,) m, C_wc (3, 3)).

    r_bw_w: (3,) IMU point in the map frame, m; C_wb: (3, 3) body-to-map DCM; mount: Mount.
    """
    return r_bw_w + C_wb @ mount.r_cb_b, C_wb @ mount.C_bc


def body_pose_from_camera(r_cw_w, C_wc, mount):
    """Inverse of :func:`camera_pose_from_body`: (r_bw_w (3,) m, C_wb (3, 3))."""
    C_wb = C_wc @ mount.C_bc.T
    return r_cw_w - C_wb @ mount.r_cb_b, C_wb
