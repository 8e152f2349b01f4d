"""Rendered frame -> detection -> pose, and every rejection reason from a frame made for it."""

import dataclasses
import math

import cv2
import numpy as np
import pytest

from companion import config, frames
from companion.photogrammetry import pose
from companion.photogrammetry.camera import camera_pose_from_body
from companion.photogrammetry.landmarks import DetectorConfig, Landmark, LandmarkMap, detect
from companion.reasons import Reason
from sitl.camera_model import Effects, Patch, Renderer, green_field, landmark_patches, red_car

CAM = config.load_calibration(isolated=False)
MAP = config.load_landmarks()
MOUNT = config.load_mount()
PATCHES = landmark_patches(MAP.positions_w, [lm.diameter_m for lm in MAP.landmarks],
                           ("red", "green", "blue"))


@pytest.fixture(scope="module")
def renderer():
    return Renderer.for_camera(CAM)


def body(x_m, rpy_deg=(1.5, -3.0, 0.7), y_m=3.0):
    r = np.array([-x_m, y_m, -x_m * math.tan(math.radians(5.0))])
    return r, frames.C_nb_from_euler(*np.radians(rpy_deg))


def frame(renderer, r_b, C_wb, patches=PATCHES, effects=Effects(), rng=None):
    r_c, C_wc = camera_pose_from_body(r_b, C_wb, MOUNT)
    return renderer.render(r_c, C_wc, patches, effects, rng)


def errors(fix, r_b, C_wb):
    rpy = frames.rpy_from_q(frames.q_from_C(C_wb))
    return np.concatenate([fix.r_bw_w - r_b, frames.wrap_pi(np.subtract(fix.rpy, rpy))])


@pytest.mark.parametrize("x_m, rpy_deg", [(1000.0, (1.5, -3.0, 0.7)), (600.0, (-2.0, -4.0, -1.0)),
                                          (150.0, (2.0, -2.0, 1.0)), (40.0, (0.0, -3.0, 0.0))])
def test_rendered_frame_gives_the_pose_within_its_pixel_sigma(renderer, x_m, rpy_deg):
    """Bound: 4 sigma of the fix's own pixel-noise covariance per axis, plus 2 cm / 0.01 deg for
    what the 8-bit frame and the 8 x 8 supersampling leave (sub-0.05 px, seen as the floor)."""
    r_b, C_wb = body(x_m, rpy_deg)
    fix = pose.process_frame(0.0, frame(renderer, r_b, C_wb), CAM, MOUNT, MAP)
    assert fix.reason is Reason.ACCEPTED, fix.detection.per_landmark
    sd = np.sqrt(np.diag(fix.cov))
    floor = np.array([0.02] * 3 + [math.radians(0.01)] * 3)
    assert np.all(np.abs(errors(fix, r_b, C_wb)) <= 4.0 * sd + floor), errors(fix, r_b, C_wb) / sd
    # the pixel sigma is far below Table 1 (the paper's PS is not ours): at least 5x better
    assert np.all(sd[:3] < np.sqrt(np.diag(pose.table1_cov(fix.range_m)))[:3] / 5.0)


def test_tracking_windows_give_the_same_fix(renderer):
    r_b, C_wb = body(700.0)
    img = frame(renderer, r_b, C_wb)
    prior = pose.Prior(r_b + [3.0, -2.0, 1.0], C_wb, sigma_pos=5.0, sigma_att=math.radians(0.5))
    full = pose.process_frame(0.0, img, CAM, MOUNT, MAP)
    track = pose.process_frame(0.0, img, CAM, MOUNT, MAP, prior)
    assert track.detection.windowed and not full.detection.windowed
    assert track.reason is Reason.ACCEPTED
    assert np.allclose(track.r_bw_w, full.r_bw_w, atol=1e-6)


def test_exposure_noise_blur_jpeg_and_distractors(renderer, rng):
    r_b, C_wb = body(500.0)
    extra = [red_car((150.0, 60.0)), green_field((-150.0, -120.0))]
    plain, jpeg = DetectorConfig(), DetectorConfig(extra_sd_px=0.4)
    for eff, cfg in ((Effects(exposure=0.45), plain), (Effects(exposure=1.6), plain),
                     (Effects(noise_sd=3.0, blur_sd_px=0.8, jpeg_quality=85), jpeg)):
        fix = pose.process_frame(0.0, frame(renderer, r_b, C_wb, PATCHES + extra, eff, rng),
                                 CAM, MOUNT, MAP, detector=cfg)
        assert fix.reason is Reason.ACCEPTED, (eff, fix.detection.per_landmark)
        sd = np.sqrt(np.diag(fix.cov))
        # the detector's sigma grows with the noise it sees; JPEG needs extra_sd_px (its
        # chroma subsampling biases colour centroids, which no per-pixel noise shows)
        e = errors(fix, r_b, C_wb)
        assert np.all(np.abs(e) <= 5.0 * sd + np.array([0.05] * 3 + [1e-3] * 3)), (eff, e / sd)


def test_bad_image(renderer):
    r_b, C_wb = body(500.0)
    img = frame(renderer, r_b, C_wb)
    for bad in (img[:, :-1], img[..., 0], img.astype(np.float32), np.zeros_like(img),
                np.full_like(img, 255), None):
        res = detect(bad, CAM, MAP)
        assert res.reason is Reason.BAD_IMAGE and res.detections == {}


def test_landmark_missing_and_the_json_side(renderer):
    r_b, C_wb = body(500.0)
    res = detect(frame(renderer, r_b, C_wb, PATCHES[:2]), CAM, MAP)
    assert res.reason is Reason.LANDMARK_MISSING
    assert set(res.detections) == {"R", "G"} and res.per_landmark["B"] is Reason.LANDMARK_MISSING


def test_landmark_ambiguous(renderer):
    """A second red disc of the same size, 60 m beside the first: with all three colours seen,
    the layout tells them apart (the triangle through the twin fits no camera pose that gives
    the three blobs their sizes and shapes); with B not in view there is no layout, and nothing
    tells the two apart without a prior; with a prior, the one at the predicted place wins."""
    r_b, C_wb = body(500.0)
    twin = Patch((100.0, -90.0), (15.0,), PATCHES[0].bgr)
    img = frame(renderer, r_b, C_wb, PATCHES + [twin])
    res = detect(img, CAM, MAP)
    assert res.reason is Reason.ACCEPTED, res.per_landmark
    r_c, C_wc = camera_pose_from_body(r_b, C_wb, MOUNT)
    true_uv = CAM.project((MAP.positions_w[:1] - r_c) @ C_wc)[0]
    assert np.linalg.norm(res.detections["R"].uv_px - true_uv) < 3.0
    res = detect(frame(renderer, r_b, C_wb, PATCHES[:2] + [twin]), CAM, MAP)
    assert res.per_landmark["R"] is Reason.LANDMARK_AMBIGUOUS
    prior = pose.Prior(r_b, C_wb, sigma_pos=5.0, sigma_att=math.radians(0.3))
    assert pose.process_frame(0.0, img, CAM, MOUNT, MAP, prior).reason is Reason.ACCEPTED


def test_size_consistency_rejects_a_small_red_car(renderer):
    r_b, C_wb = body(300.0)
    img = frame(renderer, r_b, C_wb, PATCHES + [red_car((110.0, -60.0), yaw_deg=90.0)])
    res = detect(img, CAM, MAP)
    assert res.reason is Reason.ACCEPTED
    r_c, C_wc = camera_pose_from_body(r_b, C_wb, MOUNT)
    true_uv = CAM.project((MAP.positions_w[:1] - r_c) @ C_wc)[0]
    assert np.linalg.norm(res.detections["R"].uv_px - true_uv) < 3.0


def test_out_of_frame(renderer):
    # yawed 13.5 deg left: G's centre is 1264.6 px, its ~100 px blob cut by the right edge
    r_b, C_wb = body(150.0, (0.0, -3.0, -13.5))
    img = frame(renderer, r_b, C_wb)
    res = detect(img, CAM, MAP)
    assert res.reason is Reason.OUT_OF_FRAME and res.per_landmark["G"] is res.reason
    # yawed 17 deg: G is wholly outside; only the prediction can say so
    r_b, C_wb = body(150.0, (0.0, -3.0, -17.0))
    img = frame(renderer, r_b, C_wb)
    assert detect(img, CAM, MAP).reason is Reason.LANDMARK_MISSING
    prior = pose.Prior(r_b, C_wb, sigma_pos=3.0, sigma_att=math.radians(0.3))
    assert pose.process_frame(0.0, img, CAM, MOUNT, MAP, prior).reason is Reason.OUT_OF_FRAME
    # yawed 11 deg, G is in the frame; a prior 3 deg off (sigma 1.5 deg) predicts it just
    # outside (u 1282 px), but its window reaches in and it is found there
    r_b, C_wb = body(150.0, (0.0, -3.0, -11.0))
    off = pose.Prior(r_b, frames.C_nb_from_euler(0.0, math.radians(-3.0), math.radians(-14.0)),
                     sigma_pos=3.0, sigma_att=math.radians(1.5))
    assert not pose.predict(off, CAM, MOUNT, MAP).in_frame[1]
    fix = pose.process_frame(0.0, frame(renderer, r_b, C_wb), CAM, MOUNT, MAP, off)
    assert fix.reason is Reason.ACCEPTED and np.abs(fix.r_bw_w - r_b).max() < 0.5


def test_too_small(renderer):
    # 2 km out B (15 m, 2.1 km away) is ~12 x 0.7 px: thinner than a usable centroid
    r_b, C_wb = body(2000.0)
    res = detect(frame(renderer, r_b, C_wb), CAM, MAP)
    assert res.reason is Reason.TOO_SMALL, res.per_landmark
    # and with a prior the prediction says so even when the detector sees nothing at all
    prior = pose.Prior(r_b, C_wb, sigma_pos=5.0, sigma_att=math.radians(0.3))
    tiny = LandmarkMap(tuple(Landmark(lm.name, lm.position_w, 0.3, lm.color)
                             for lm in MAP.landmarks))
    img = frame(renderer, r_b, C_wb, [])
    assert pose.process_frame(0.0, img, CAM, MOUNT, tiny, prior).reason is Reason.TOO_SMALL


def test_garbage_frames_never_raise(rng):
    for _ in range(3):
        img = rng.integers(0, 256, (CAM.height_px, CAM.width_px, 3), dtype=np.uint8)
        fix = pose.process_frame(0.0, img, CAM, MOUNT, MAP)
        assert isinstance(fix.reason, Reason)


def test_an_uncertain_prior_height_widens_the_area_gate(renderer):
    """The prior's height 16 m too low at 300 m out (60 % of it): the discs look 2.5x bigger
    than predicted. Claimed to 1 m, that is a mismatch (the area gate, 1/4-4x widened by the
    1 m only, refuses them); claimed to 10 m (1.6 sigma), the gate widens with the sigma (the
    area of a flat disc goes as h / D^3) and the fix comes - the 5-measurement filter's vertical
    channel drifts by as much near the ground."""
    r_b, C_wb = body(300.0)
    img = frame(renderer, r_b, C_wb)
    low = r_b + np.array([0.0, 0.0, 0.6 * -r_b[2]])
    sure = pose.Prior(low, C_wb, sigma_pos=1.0, sigma_att=math.radians(0.5))
    fair = pose.Prior(low, C_wb, sigma_pos=10.0, sigma_att=math.radians(0.5))
    assert pose.process_frame(0.0, img, CAM, MOUNT, MAP, sure).reason is Reason.LANDMARK_MISSING
    fix = pose.process_frame(0.0, img, CAM, MOUNT, MAP, fair)
    assert fix.reason is Reason.ACCEPTED
    assert np.abs(fix.r_bw_w - r_b).max() < 0.5  # the prior only opens the gate


# -- textured ground, look-alikes, degenerate blobs (issue 19, item 1) ----------------------------

def test_degenerate_blobs_are_refused_not_raised():
    """One row, one column, a 1-px diagonal, a saturated blob, a blob inside a ring of its own
    colour (its window's ring has no ground: the case that made cv2.solve raise "can not solve
    under-determined linear systems"), a flat frame of paint: each is refused by a rule or
    reported, never an exception."""
    H, W = CAM.height_px, CAM.width_px
    red = (30, 30, 200)
    cases = []
    img = np.full((H, W, 3), 100, np.uint8)
    img[300, 200:260] = red
    img[100:160, 700] = red
    cv2.line(img, (900, 500), (960, 560), red, 1)
    cases.append(img)
    img = np.full((H, W, 3), 100, np.uint8)
    cv2.circle(img, (640, 360), 12, (0, 0, 255), -1)  # saturated
    cv2.rectangle(img, (400, 200), (460, 230), red, -1)
    cv2.rectangle(img, (396, 196), (464, 234), red, 1)   # its own colour, 3 px around it
    img[0, :] = red
    img[:, 0] = red
    cases.append(img)
    cases.append(np.full((H, W, 3), red, np.uint8))
    for img in cases:
        for pred in (None, pose.predict(pose.Prior(*body(500.0)), CAM, MOUNT, MAP)):
            res = detect(img, CAM, MAP, pred)
            assert isinstance(res.reason, Reason) and res.reason is not Reason.ACCEPTED
    res = detect(cases[1], CAM, MAP)
    assert sum(res.refused.get("R", {}).values()) >= 1, res.refused


def test_fuzz_never_raises(rng):
    """A seeded sample of tests/fuzz_detect.py's cases (the module runs the long campaign)."""
    from tests import fuzz_detect

    for i in range(60):
        img, pred = fuzz_detect.case(rng, CAM)
        bad = fuzz_detect.check_case(img, pred, CAM, MAP)
        assert bad is None, (i, bad)


@pytest.fixture(scope="module")
def textured_frames():
    """Textured frames (tests/textured.py: grass in the green box, soil near the red one, a
    runway, eight look-alikes, a same-size red twin in half) along the approach, with their
    true centroids and body poses."""
    from tests import textured

    ren = textured.renderer_for(CAM)
    rng = np.random.default_rng(19)
    out = []
    for i, x_m in enumerate((1100.0, 800.0, 500.0, 300.0, 150.0)):
        r_b, rpy = textured.approach_pose(x_m, rng)
        C_wb = frames.C_nb_from_euler(*rpy)
        r_c, C_wc = camera_pose_from_body(r_b, C_wb, MOUNT)
        extra = textured.distractors(rng, MAP, 8, same_size_twin=i % 2 == 1)
        img = textured.textured_frame(ren, r_c, C_wc, PATCHES + extra, rng)
        out.append((img, r_b, C_wb, CAM.project((MAP.positions_w - r_c) @ C_wc)))
    return out


def _right(res, true_uv, tol_px=4.0):
    return all(np.linalg.norm(res.detections[n].uv_px - true_uv[k]) < tol_px
               for k, n in enumerate(MAP.names) if n in res.detections)


def test_textured_acquisition_finds_the_true_triple(textured_frames):
    """Without a prior: the true discs, never a look-alike (a refusal is allowed, a wrong pick
    is not); at least 4 of the 5 frames give a fix."""
    fixed = 0
    for img, r_b, _, true_uv in textured_frames:
        fix = pose.process_frame(0.0, img, CAM, MOUNT, MAP)
        assert _right(fix.detection, true_uv), (fix.detection.per_landmark, true_uv)
        if fix.reason is Reason.ACCEPTED:
            fixed += 1
            assert np.abs(fix.r_bw_w - r_b).max() < 0.02 * np.linalg.norm(r_b) + 1.0
    assert fixed >= 4


def test_textured_tracking(textured_frames):
    """With the prior of the service's tracking (3 m / 0.3 deg off, sigma 5 m / 0.5 deg): the
    windows give the fix, from the true discs."""
    fixed = 0
    for img, r_b, C_wb, true_uv in textured_frames:
        prior = pose.Prior(r_b + [3.0, -2.0, 1.0], C_wb @ frames.C_from_rotvec(
            np.radians([0.3, -0.2, 0.1])), 5.0, math.radians(0.5))
        fix = pose.process_frame(0.0, img, CAM, MOUNT, MAP, prior)
        assert fix.detection.windowed and _right(fix.detection, true_uv)
        fixed += fix.reason is Reason.ACCEPTED
    assert fixed >= 4


def test_a_lookalike_in_place_of_a_landmark_is_not_taken(renderer):
    """R painted over by ground (absent) and a red car and a small red disc nearby: no triple
    explains the blobs, so no fix - never a confident wrong one."""
    r_b, C_wb = body(400.0)
    extra = [red_car((105.0, -35.0), yaw_deg=80.0), Patch((90.0, -60.0), (6.0,), PATCHES[0].bgr)]
    res = detect(frame(renderer, r_b, C_wb, PATCHES[1:] + extra), CAM, MAP)
    assert res.reason is not Reason.ACCEPTED and "R" not in res.detections, res.per_landmark


def _blobs_at(r_c, C_wc):
    """The three discs' blobs as the detector would measure them, from their image conics:
    (uv (2,) px, area px, axes (2,) px, mom px^2) records."""
    from types import SimpleNamespace

    from companion.photogrammetry.landmarks import disc_ellipse_tuples

    out = []
    f2 = CAM.f_px ** 2
    for (c, (m00, m01, m11), _) in disc_ellipse_tuples(r_c.tolist(), C_wc.tolist(),
                                                       MAP.positions_w.tolist(), MAP.diameters_m.tolist()):
        mom = (m00 * f2, m01 * f2, m11 * f2)
        ev = np.linalg.eigvalsh([[mom[0], mom[1]], [mom[1], mom[2]]])[::-1]
        out.append(SimpleNamespace(uv=CAM.px_from_normalised(np.array([c]))[0],
                                   area=4.0 * math.pi * math.sqrt(mom[0] * mom[2] - mom[1] ** 2),
                                   axes=4.0 * np.sqrt(ev), mom=mom))
    return out


@pytest.mark.parametrize("x_m", [1000.0, 300.0, 80.0])
def test_layout_score_knows_the_triangle(x_m):
    """The true blobs score near 0 at the true pose; a blob a quarter of its disc's area (a car),
    twice its major axis, or 5 major axes from where the others put it (a look-alike elsewhere)
    makes no pose explain the three. (At 1.5 major axes another pose can fit within the
    tolerances at 1 km: the blobs are slivers; then the true triple's lower score, the
    ambiguity rule or, in tracking, the prior decide.)"""
    import copy

    from companion.photogrammetry.landmarks import layout_score

    r_b, C_wb = body(x_m)
    r_c, C_wc = camera_pose_from_body(r_b, C_wb, MOUNT)
    blobs = _blobs_at(r_c, C_wc)
    score, r_found, _ = layout_score(blobs, CAM, MAP)
    # (the blobs are the area centroids, not the centres: the pose is off by their bias)
    assert score < 0.1 and np.linalg.norm(r_found - r_c) < 0.01 * x_m
    for change in ("area", "major", "place"):
        bad = copy.deepcopy(blobs)
        if change == "area":
            bad[0].area /= 4.0
        elif change == "major":
            bad[0].axes = bad[0].axes * (2.0, 1.0)
        else:
            bad[0].uv = bad[0].uv + np.array([-1.0, 0.2]) * 5.0 * bad[0].axes[0]
        assert layout_score(bad, CAM, MAP) is None, change


def test_picks_far_from_the_prior_are_not_taken():
    """near_prior: a P3P pose within the prior's sigma and the centroid's range error passes; a
    look-alike's pose 200 m along track at 1 km (what a disc's length of centroid shift does
    there) does not, even with the windows around it."""
    from companion.photogrammetry.landmarks import near_prior

    r_b, C_wb = body(1000.0)
    pred = pose.predict(pose.Prior(r_b, C_wb, 5.0, math.radians(0.5)), CAM, MOUNT, MAP)
    assert near_prior(pred.r_cw_w + [20.0, 5.0, -3.0], pred, CAM, MAP)
    assert not near_prior(pred.r_cw_w + [200.0, 0.0, 0.0], pred, CAM, MAP)
    assert near_prior(pred.r_cw_w + [200.0, 0.0, 0.0], dataclasses.replace(pred, r_cw_w=None), CAM, MAP)
