"""Camera model, disc-image geometry, P3P solution choice, covariance and the fix record
(synthetic projections: no renderer, no detector)."""

import math

import cv2
import numpy as np
import pytest

from companion import earth, frames
from companion.photogrammetry import pose
from companion.photogrammetry.camera import (Camera, Mount, body_pose_from_camera,
                                             camera_pose_from_body)
from companion.photogrammetry.landmarks import (NAMED_COLORS, Landmark, LandmarkMap, disc_ellipse,
                                                 disc_ellipses)
from companion.reasons import Reason

CAM = Camera.from_fov(1280, 720, 40.0, dist=(-0.05, 0.01, 0.001, -0.001, 0.0))
MAP = LandmarkMap(tuple(Landmark(n, np.array(p, float), 15.0, NAMED_COLORS[c]) for n, p, c in
                        zip("RGB", ([100, -30, 0], [100, 30, 0], [200, 0, 0]),
                            ("red", "green", "blue"), strict=True)))
MOUNT = Mount((0.0, -2.0, 0.0), np.array([0.5, 0.0, 0.1]))
DEG = math.radians(1.0)


def approach_pose(x_m, rpy_deg=(1.5, -3.5, 0.7), y_m=3.0):
    """Body pose x_m before touchdown on the 5 deg glide: (r_bw_w (3,), C_wb)."""
    r = np.array([-x_m, y_m, -x_m * math.tan(math.radians(5.0))])
    return r, frames.C_nb_from_euler(*np.radians(rpy_deg))


def centres_px(r_b, C_wb, camera=CAM, mount=MOUNT):
    r_c, C_wc = camera_pose_from_body(r_b, C_wb, mount)
    return camera.project((MAP.positions_w - r_c) @ C_wc)


# -- camera ----------------------------------------------------------------------------------------

def test_normalised_round_trip_with_distortion(rng):
    uv = rng.uniform([0, 0], [1279, 719], (200, 2))
    back = CAM.px_from_normalised(CAM.normalised_from_px(uv))
    # undistortPointsIter stops at 1e-10 in normalised units = 2e-7 px at f = 1758 px
    assert np.abs(back - uv).max() < 1e-5


def test_points_behind_the_camera_project_to_nan():
    uv = CAM.project(np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 10.0]]))
    assert np.isnan(uv[0]).all() and np.allclose(uv[1], CAM.K[:2, 2])


def test_mount_axes():
    C = Mount().C_bc
    assert np.allclose(C @ [0, 0, 1], [1, 0, 0])  # optical axis = body x
    assert np.allclose(C @ [1, 0, 0], [0, 1, 0])  # image right = body y
    assert np.allclose(C @ [0, 1, 0], [0, 0, 1])  # image down = body z
    axis = Mount((0.0, -5.0, 0.0)).C_bc @ [0, 0, 1]
    assert math.degrees(math.asin(axis[2])) == pytest.approx(5.0)  # 5 deg below body x


def test_body_camera_pose_round_trip():
    r_b, C_wb = approach_pose(500.0)
    r_c, C_wc = camera_pose_from_body(r_b, C_wb, MOUNT)
    r_b2, C_wb2 = body_pose_from_camera(r_c, C_wc, MOUNT)
    assert np.allclose(r_b2, r_b, atol=1e-9) and np.allclose(C_wb2, C_wb, atol=1e-12)


# -- disc images -----------------------------------------------------------------------------------

@pytest.mark.parametrize("x_m", [1000.0, 100.0, 20.0])
def test_disc_ellipse_matches_sampled_disc(rng, x_m):
    """The conic's centre and second moments against the mean and covariance of 200k disc points
    projected one by one (standard error ~ 1/sqrt(200k) = 0.2 % of the semi-axis)."""
    r_b, C_wb = approach_pose(x_m)
    r_c, C_wc = camera_pose_from_body(r_b, C_wb, MOUNT)
    lm = MAP.landmarks[2]
    n = 200_000
    rad = 0.5 * lm.diameter_m * np.sqrt(rng.uniform(size=n))
    th = rng.uniform(0, 2 * np.pi, n)
    p = lm.position_w + np.column_stack([rad * np.cos(th), rad * np.sin(th), np.zeros(n)])
    pc = (p - r_c) @ C_wc
    xy = pc[:, :2] / pc[:, 2:]
    c, M, ctr = disc_ellipse(r_c, C_wc, lm)
    semi = math.sqrt(np.linalg.eigvalsh(M).max()) * 2.0
    assert np.abs(xy.mean(0) - c).max() < 0.01 * semi
    assert np.allclose(np.cov(xy.T), M, atol=0.01 * semi ** 2)
    pc0 = C_wc.T @ (lm.position_w - r_c)
    assert np.allclose(ctr, pc0[:2] / pc0[2])


def test_disc_behind_camera_has_no_ellipse():
    r_b, C_wb = approach_pose(500.0, rpy_deg=(0.0, 0.0, 180.0))
    r_c, C_wc = camera_pose_from_body(r_b, C_wb, MOUNT)
    assert disc_ellipse(r_c, C_wc, MAP.landmarks[0]) is None


def test_centroid_bias_without_distortion_is_conic_centre_offset():
    cam = Camera.from_fov(1280, 720, 40.0)
    r_b, C_wb = approach_pose(30.0)
    r_c, C_wc = camera_pose_from_body(r_b, C_wb, MOUNT)
    c, _, ctr = disc_ellipse(r_c, C_wc, MAP.landmarks[0])
    bias = pose.centroid_bias_px(cam, r_c, C_wc, MAP.landmarks[0])
    assert np.allclose(bias, (c - ctr) * cam.f_px, atol=1e-6)
    assert np.abs(bias).max() > 0.05  # at 30 m the correction matters (it is not a no-op)


def test_circumcircle():
    centre, radius = MAP.circumcircle
    for p in MAP.positions_w[:, :2]:
        assert np.linalg.norm(p - centre) == pytest.approx(radius)


# -- P3P -------------------------------------------------------------------------------------------

@pytest.mark.parametrize("x_m", [1200.0, 800.0, 300.0, 60.0])
@pytest.mark.parametrize("rpy_deg", [(0.0, -3.0, 0.0), (2.0, -4.0, 1.0), (-4.0, -1.0, -3.0)])
def test_p3p_recovers_the_pose_from_exact_projections(x_m, rpy_deg):
    r_b, C_wb = approach_pose(x_m, rpy_deg)
    uv = centres_px(r_b, C_wb)
    fix = pose.solve(0.0, uv, np.full((3, 2), 0.1), CAM, MOUNT, MAP, correct_centroids=False)
    assert fix.reason is Reason.ACCEPTED
    # exact data: only round-off of P3P's quartic and the iterative undistortion remain
    assert np.abs(fix.r_bw_w - r_b).max() < 1e-4 * max(x_m, 100.0)
    assert math.degrees(pose._angle(fix.C_wb, C_wb)) < 1e-5 * max(x_m, 100.0)
    # the inverted look-back solution exists but is outside the envelope
    assert len(pose._p3p(CAM.normalised_from_px(uv), MAP.positions_w)) >= 2
    assert fix.n_solutions == 1


STEEP = Mount((0.0, -60.0, 0.0))


def _two_physical_solutions():
    """A camera 150 m above the circle through the landmarks, looking 60 deg down (body nose
    up 26 deg): P3P returns four poses, three of them physical; one 89 m away is kept."""
    centre, _ = MAP.circumcircle
    r_c = np.array([centre[0], 10.0, -150.0])
    look = np.append(centre, 0.0) - r_c
    pitch = math.radians(60.0) - math.atan2(150.0, math.hypot(*look[:2]))
    C_wb = frames.C_nb_from_euler(0.0, pitch, math.atan2(look[1], look[0]))
    uv = centres_px(r_c, C_wb, mount=STEEP)
    assert CAM.in_image(uv).all()
    sols = [tuple(map(np.array, s)) for s in pose._p3p(CAM.normalised_from_px(uv), MAP.positions_w)]
    phys = [s for s in sols if _physical(*s, STEEP)]
    distinct = [s for s in phys if np.linalg.norm(s[0] - r_c) > 5.0]
    assert len(phys) >= 2 and distinct
    return r_c, C_wb, uv, min(distinct, key=lambda s: np.linalg.norm(s[0] - r_c))


def _physical(r_c, C_wc, mount=MOUNT, landmark_map=MAP, limits=pose.PoseLimits()):
    """pose._physical of a camera pose given as arrays."""
    return pose._physical(r_c.tolist(), C_wc.tolist(), mount.C_bc.tolist(),
                          landmark_map.positions_w.tolist(), landmark_map.up_w.tolist(), limits)


def test_prior_picks_the_branch_and_no_prior_is_ambiguous():
    r_c, C_wb, uv, other = _two_physical_solutions()
    sig = np.full((3, 2), 0.1)
    mount = STEEP
    no_prior = pose.solve(0.0, uv, sig, CAM, mount, MAP, correct_centroids=False)
    assert no_prior.reason is Reason.AMBIGUOUS_SOLUTION and no_prior.r_bw_w is None
    gap = float(np.linalg.norm(other[0] - r_c))
    # a rough prior: off by a third of the gap between the branches, sigma a quarter of it
    rough = pose.Prior(r_c + np.array([gap / 3.0, 0.0, 0.0]), C_wb, sigma_pos=gap / 4.0,
                       sigma_att=math.radians(10.0))
    fix = pose.solve(0.0, uv, sig, CAM, mount, MAP, rough, correct_centroids=False)
    assert fix.reason is Reason.ACCEPTED
    assert np.linalg.norm(fix.r_bw_w - r_c) < 1e-3 * gap
    # a prior at the other branch picks the other branch
    C_wb_other = other[1] @ mount.C_bc.T
    at_other = pose.Prior(other[0], C_wb_other, sigma_pos=gap / 4.0, sigma_att=math.radians(10.0))
    fix2 = pose.solve(0.0, uv, sig, CAM, mount, MAP, at_other, correct_centroids=False)
    assert fix2.reason is Reason.ACCEPTED and np.linalg.norm(fix2.r_bw_w - other[0]) < 1e-3 * gap
    # a vague prior covers both: ambiguous; a prior far from both: no consistent solution
    vague = pose.Prior(r_c, C_wb, sigma_pos=10.0 * gap, sigma_att=math.radians(90.0))
    assert pose.solve(0.0, uv, sig, CAM, mount, MAP, vague).reason is Reason.AMBIGUOUS_SOLUTION
    far = pose.Prior(r_c + np.array([0.0, 0.0, -20.0 * gap]), C_wb, sigma_pos=gap / 4.0,
                     sigma_att=math.radians(2.0))
    assert pose.solve(0.0, uv, sig, CAM, mount, MAP, far).reason is Reason.NO_CONSISTENT_SOLUTION


def test_mirrored_image_has_no_physical_solution():
    """R and G swapped left-right: the only poses that make that image are below the ground
    or inverted."""
    r_b, C_wb = approach_pose(500.0)
    uv = centres_px(r_b, C_wb)
    uv[:, 0] = 2 * CAM.K[0, 2] - uv[:, 0]
    fix = pose.solve(0.0, uv, np.full((3, 2), 0.1), CAM, MOUNT, MAP)
    assert fix.reason is Reason.NO_CONSISTENT_SOLUTION and fix.n_solutions == 0


def test_physical_checks_each_fire():
    r_b, C_wb = approach_pose(500.0)
    r_c, C_wc = camera_pose_from_body(r_b, C_wb, MOUNT)
    assert _physical(r_c, C_wc)
    below = r_c * np.array([1.0, 1.0, -1.0])
    assert not _physical(below, C_wc)  # camera under the ground
    assert not _physical(r_c, C_wc, limits=pose.PoseLimits(min_height_m=-r_c[2] + 1.0))
    back = C_wc @ np.diag([-1.0, 1.0, -1.0])
    assert not _physical(r_c, back)  # landmarks behind the camera
    # the body rolled over about its x axis: the landmarks stay in front, the roll is 180 deg
    inverted = C_wb @ frames.C_nb_from_euler(math.pi, 0.0, 0.0) @ MOUNT.C_bc
    assert not _physical(r_c, inverted)  # outside the envelope (roll)
    assert _physical(r_c, inverted, limits=pose.PoseLimits(max_roll_deg=180.0))
    nose_down = C_wb @ frames.C_nb_from_euler(0.0, math.radians(-50.0), 0.0) @ MOUNT.C_bc
    assert not _physical(r_c, nose_down)  # outside the envelope (pitch)
    assert _physical(r_c, nose_down, limits=pose.PoseLimits(max_pitch_deg=60.0))


def test_collinear_landmarks_have_no_plane_and_no_physical_pose():
    line = LandmarkMap(tuple(Landmark(n, np.array(p, float), 15.0, NAMED_COLORS[c]) for n, p, c in
                             zip("RGB", ([100, 0, 0], [150, 0, 0], [200, 0, 0]),
                                 ("red", "green", "blue"), strict=True)))
    assert np.isnan(line.up_w).all()
    assert np.isnan(LandmarkMap(MAP.landmarks[:2]).up_w).all()
    r_b, C_wb = approach_pose(500.0)
    assert not _physical(*camera_pose_from_body(r_b, C_wb, MOUNT), landmark_map=line)


def test_map_and_mount_derived_values():
    assert np.allclose(MAP.centroid_w, MAP.positions_w.mean(0), atol=1e-12)
    normal = np.cross(MAP.positions_w[1] - MAP.positions_w[0], MAP.positions_w[2] - MAP.positions_w[0])
    assert np.allclose(np.abs(MAP.up_w), np.abs(normal) / np.linalg.norm(normal)) and MAP.up_w[2] < 0.0
    assert np.allclose(MOUNT.C_bc @ MOUNT.r_cb_c, MOUNT.r_cb_b, atol=1e-15)
    assert not MAP.up_w.flags.writeable and not MOUNT.r_cb_c.flags.writeable


def test_non_finite_centroids_are_a_caller_bug():
    with pytest.raises(ValueError, match="uv_px"):
        pose.solve(0.0, np.full((3, 2), np.nan), np.ones((3, 2)), CAM, MOUNT, MAP)


# -- covariance ------------------------------------------------------------------------------------

@pytest.mark.parametrize("x_m", [900.0, 150.0])
def test_pixel_covariance_matches_monte_carlo(rng, x_m):
    """Pixel noise 0.2 px through P3P: the first-order covariance against 300 noisy solves. With
    300 samples a sd is known to ~4 % (1/sqrt(2n)); the bound 0.8..1.25 leaves room for that
    and for the P3P non-linearity, and fails for a wrong Jacobian (factor 2 = wrong step)."""
    r_b, C_wb = approach_pose(x_m)
    uv = centres_px(r_b, C_wb)
    sig = np.full((3, 2), 0.2)
    fix = pose.solve(0.0, uv, sig, CAM, MOUNT, MAP, correct_centroids=False)
    errs = []
    for _ in range(300):
        f = pose.solve(0.0, uv + rng.normal(0.0, 0.2, uv.shape), sig, CAM, MOUNT, MAP,
                       correct_centroids=False, covariance=pose.CovarianceMode.TABLE1)
        assert f.reason is Reason.ACCEPTED
        errs.append(np.concatenate([f.r_bw_w - r_b, frames.wrap_pi(np.subtract(f.rpy, fix.rpy))]))
    emp = np.std(errs, axis=0)
    pred = np.sqrt(np.diag(fix.cov))
    assert np.all((emp / pred > 0.8) & (emp / pred < 1.25)), emp / pred
    assert np.allclose(fix.cov, fix.cov.T) and np.linalg.eigvalsh(fix.cov).min() > 0.0


def test_table1_covariance():
    r_b, C_wb = approach_pose(700.0)
    fix = pose.solve(0.0, centres_px(r_b, C_wb), np.full((3, 2), 0.1), CAM, MOUNT, MAP,
                     covariance=pose.CovarianceMode.TABLE1)
    assert np.allclose(fix.cov, pose.table1_cov(fix.range_m))
    sd = pose.table1_sd(1000.0)
    assert sd[:2] == pytest.approx((60.0, 45.0)) and math.degrees(sd[4]) == pytest.approx(2.0)


# -- the filter's record ---------------------------------------------------------------------------

def test_to_pose_fix():
    lla0 = np.array([math.radians(55.0), math.radians(37.0), 150.0])
    r_b, C_wb = approach_pose(900.0)
    fix = pose.solve(1.5, centres_px(r_b, C_wb), np.full((3, 2), 0.1), CAM, MOUNT, MAP)
    pf = fix.to_pose_fix(lla0)
    assert pf.t == 1.5 and pf.is_finite()
    assert np.allclose(earth.ned_from_lla([pf.lat, pf.lon, pf.h], lla0), fix.r_bw_w, atol=1e-6)
    C_nw = earth.C_en(pf.lat, pf.lon).T @ earth.C_en(lla0[0], lla0[1])
    assert np.allclose(frames.C_from_q(pf.q_nb), C_nw @ fix.C_wb, atol=1e-12)
    # 900 m north of the origin the local level is 0.008 deg away from the map's
    assert 1e-4 < pose._angle(C_nw, np.eye(3)) < 2e-4
    assert np.trace(pf.cov) == pytest.approx(np.trace(fix.cov))
    with pytest.raises(ValueError, match="rejected"):
        pose.PsFix(0.0, Reason.LANDMARK_MISSING).to_pose_fix(lla0)


@pytest.mark.parametrize("x_m", [1000.0, 150.0])
def test_pixel_jacobian_matches_central_differences_of_p3p(x_m):
    """The analytic (implicit-function) Jacobian against re-solving P3P for centroids moved by
    +-0.01 px: agreement to 1e-4 relative of the largest column entry (the central difference's
    error is ~h^2 of the third derivative, far below that at 0.01 px)."""
    r_b, C_wb = approach_pose(x_m)
    uv = centres_px(r_b, C_wb)
    r_c, C_wc = camera_pose_from_body(r_b, C_wb, MOUNT)
    J = pose.pixel_jacobian(CAM, MOUNT, r_c, C_wc, MAP.positions_w)
    h = 0.01
    num = np.zeros((6, 6))
    for j in range(6):
        states = []
        for sign in (1.0, -1.0):
            pert = uv.reshape(-1).copy()
            pert[j] += sign * h
            fix = pose.solve(0.0, pert.reshape(3, 2), np.full((3, 2), 0.1), CAM, MOUNT, MAP,
                             covariance=pose.CovarianceMode.TABLE1, correct_centroids=False)
            states.append(np.concatenate([fix.r_bw_w, fix.rpy]))
        d = states[0] - states[1]
        d[3:] = frames.wrap_pi(d[3:])
        num[:, j] = d / (2.0 * h)
    scale = np.abs(num).max(axis=1, keepdims=True)
    assert np.abs(J - num).max() > 0.0  # two independent computations, not one
    assert np.all(np.abs(J - num) <= 1e-4 * scale), (J - num) / scale


def test_singular_projection_has_no_jacobian():
    """Two landmarks at one point: the pose is not determined by the pixels (rows repeat)."""
    r_b, C_wb = approach_pose(500.0)
    r_c, C_wc = camera_pose_from_body(r_b, C_wb, MOUNT)
    P = MAP.positions_w.copy()
    P[1] = P[0]
    assert pose.pixel_jacobian(CAM, MOUNT, r_c, C_wc, P) is None


def test_centroid_bias_with_distortion_matches_a_raster_of_the_disc():
    """The bias against the disc's image rasterised independently: raw pixels on a 1/16 px grid,
    each undistorted (cv2.undistortPointsIter), cast to the ground and tested against the disc.
    Strong distortion (k1 = -0.3) and the disc near the image edge, so that the distortion's
    area change matters: the distorted conic centre alone is 0.47 px off. The raster's own
    error halves with its step (0.013 px at 1/16, 0.005 px at 1/32): bound 0.03 px."""
    cam = Camera.from_fov(1280, 720, 40.0, dist=(-0.3, 0.1, 0.002, -0.002, 0.0))
    r_b, C_wb = approach_pose(150.0, rpy_deg=(0.0, -3.5, 12.0))
    r_c, C_wc = camera_pose_from_body(r_b, C_wb, MOUNT)
    lm = MAP.landmarks[0]
    th = np.linspace(0.0, 2.0 * np.pi, 200)
    rim = lm.position_w + 0.5 * lm.diameter_m * np.column_stack([np.cos(th), np.sin(th), 0 * th])
    rim_px = cam.project((rim - r_c) @ C_wc)
    step = 1.0 / 16.0
    lo, hi = np.floor(rim_px.min(0)) - 1.0, np.ceil(rim_px.max(0)) + 1.0
    U, V = np.meshgrid(np.arange(lo[0], hi[0], step) + step / 2, np.arange(lo[1], hi[1], step) + step / 2)
    uv = np.column_stack([U.ravel(), V.ravel()])
    ray_w = np.column_stack([cam.normalised_from_px(uv), np.ones(len(uv))]) @ C_wc.T
    lam = -r_c[2] / ray_w[:, 2]
    dn = r_c[0] + lam * ray_w[:, 0] - lm.position_w[0]
    de = r_c[1] + lam * ray_w[:, 1] - lm.position_w[1]
    inside = (lam > 0.0) & (dn * dn + de * de <= (0.5 * lm.diameter_m) ** 2)
    raster = uv[inside].mean(0) - cam.project((lm.position_w - r_c) @ C_wc)[0]
    bias = pose.centroid_bias_px(cam, r_c, C_wc, lm)
    assert np.abs(bias - raster).max() < 0.03
    c, _, ctr = disc_ellipse(r_c, C_wc, lm)
    naive = cam.px_from_normalised(c)[0] - cam.px_from_normalised(ctr)[0]
    assert np.abs(naive - raster).max() > 0.3  # the area weighting is what the test checks


# -- the scalar per-frame code against plain numpy references -------------------------------------
# solve's chain is written in float math (numpy's ~1 us a call would be most of its time); these
# references are the same algebra as whole-array numpy. They agree to float rounding: the pose
# Jacobian to 5e-15 relative, the biases to 3e-13 px (pixels of ~1e3), the fix to 2e-15 relative
# (of the range for the position); the bounds leave a factor of ~100-1000 for other platforms'
# BLAS and libm.

def _reference_pose_jacobian(camera, r_c, C_wc, P_w):
    """camera_pose_jacobian as arrays: A = [-G C_cw, G C_cw [d x]], inverted by numpy."""
    d_w = P_w - r_c
    # d uv / d r_c of the landmarks in the camera frame: OpenCV's derivatives of projectPoints
    # with respect to the translation
    _, jac = cv2.projectPoints(np.ascontiguousarray(d_w @ C_wc).reshape(-1, 1, 3), np.zeros(3), np.zeros(3),
                               camera.K, camera.dist)
    G = jac[:, 3:6].reshape(-1, 2, 3)
    GC = G @ C_wc.T
    A = np.concatenate([-GC, GC @ np.array([frames.skew(d) for d in d_w])], axis=2).reshape(6, 6)
    return np.linalg.inv(A)


def _reference_biases_px(camera, r_c, C_wc, P_w, diameters_m):
    """centroid_biases_px as arrays: each disc's 7 samples and centre projected one disc at a time,
    the weights from each sample's own distortion Jacobian."""
    c, M, ctr, ok = disc_ellipses(r_c, C_wc, P_w, diameters_m)
    out = np.zeros((len(P_w), 2))
    disc = np.array([(x, y) for x, y, _ in pose._DISC])
    w_disc = np.array([w for _, _, w in pose._DISC])
    for k in np.flatnonzero(ok):
        L = np.linalg.cholesky(4.0 * M[k])
        pts = np.column_stack([c[k] + disc @ L.T, np.ones(len(disc))])
        uv, jac = cv2.projectPoints(np.vstack([pts, [*ctr[k], 1.0]]).reshape(-1, 1, 3),
                                    np.zeros(3), np.zeros(3), camera.K, camera.dist)
        uv = uv.reshape(-1, 2)
        d = jac[:2 * len(disc), 3:5].reshape(-1, 2, 2)
        w = np.abs(np.linalg.det(d)) * w_disc
        out[k] = w @ uv[:-1] / w.sum() - uv[-1]
    return out


@pytest.mark.parametrize("x_m", [1000.0, 300.0, 60.0])
def test_linearisation_matches_numpy_references(x_m):
    r_b, C_wb = approach_pose(x_m, rpy_deg=(2.0, -4.0, 3.0))
    r_c, C_wc = camera_pose_from_body(r_b, C_wb, MOUNT)
    J = pose.camera_pose_jacobian(CAM, r_c, C_wc, MAP.positions_w)
    J_ref = _reference_pose_jacobian(CAM, r_c, C_wc, MAP.positions_w)
    assert np.abs(J - J_ref).max() <= 1e-12 * np.abs(J_ref).max()
    bias = pose.centroid_biases_px(CAM, r_c, C_wc, MAP.positions_w, MAP.diameters_m)
    bias_ref = _reference_biases_px(CAM, r_c, C_wc, MAP.positions_w, MAP.diameters_m)
    assert np.abs(bias).max() > 1e-4  # not a trivial zero
    assert np.abs(bias - bias_ref).max() <= 1e-10


@pytest.mark.parametrize("x_m", [1000.0, 150.0])
def test_solve_matches_the_numpy_chain(rng, x_m):
    """solve with a prior (the tracking case) against P3P followed by the array references: the
    centroid step, the body pose through the mount, and the pixel covariance with the Euler
    rates' inverse taken by numpy."""
    r_b, C_wb = approach_pose(x_m)
    r_c0, C_wc0 = camera_pose_from_body(r_b, C_wb, MOUNT)
    uv = (centres_px(r_b, C_wb) + rng.normal(0.0, 0.2, (3, 2))
          + pose.centroid_biases_px(CAM, r_c0, C_wc0, MAP.positions_w, MAP.diameters_m))
    sig = rng.uniform(0.2, 0.6, (3, 2))
    prior = pose.Prior(r_b + [2.0, -1.0, 1.0], C_wb, 5.0, math.radians(0.5))
    fix = pose.solve(0.0, uv, sig, CAM, MOUNT, MAP, prior)
    assert fix.reason is Reason.ACCEPTED
    r_c, C_wc = min((tuple(map(np.array, s)) for s in
                     pose._p3p(CAM.normalised_from_px(uv), MAP.positions_w)),
                    key=lambda s: np.linalg.norm(s[0] - r_c0))
    dpose = _reference_pose_jacobian(CAM, r_c, C_wc, MAP.positions_w)
    step = dpose @ -_reference_biases_px(CAM, r_c, C_wc, MAP.positions_w,
                                          MAP.diameters_m).reshape(-1)
    r_c, C_wc = r_c + step[:3], frames.C_from_rotvec(step[3:]) @ C_wc
    r_b_ref, C_wb_ref = body_pose_from_camera(r_c, C_wc, MOUNT)
    assert np.abs(fix.r_bw_w - r_b_ref).max() <= 1e-12 * x_m
    assert np.abs(fix.C_wb - C_wb_ref).max() <= 1e-13
    assert fix.range_m == pytest.approx(pose.range_to_landmarks(r_c, MAP), rel=1e-12)
    _, pitch, yaw = fix.rpy
    T = np.eye(6)
    T[:3, 3:] = frames.skew(C_wb_ref @ MOUNT.r_cb_b)
    T[3:, 3:] = np.linalg.inv(frames.theta_n_from_rpy_jacobian(pitch, yaw))
    J = T @ dpose
    cov_ref = J @ np.diag(sig.reshape(-1) ** 2) @ J.T
    assert np.abs(fix.cov - cov_ref).max() <= 1e-12 * np.abs(cov_ref).max()
    assert np.array_equal(fix.cov, fix.cov.T)
