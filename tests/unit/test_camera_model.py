"""The renderer (sitl.camera_model): area averaging against the exact disc and rectangle images,
the horizon and haze where the geometry puts them, effects and their determinism."""

import math

import numpy as np
import pytest

from companion import frames
from companion.photogrammetry.camera import Camera, Mount, camera_pose_from_body
from companion.photogrammetry.landmarks import NAMED_COLORS, Landmark, disc_ellipse
from sitl.camera_model import HAZE_BGR, SKY_BGR, Effects, Patch, Renderer

CAM = Camera.from_fov(640, 360, 40.0)
DISC = Patch((100.0, 0.0), (15.0,), (190.0, 70.0, 20.0))


@pytest.fixture(scope="module")
def renderer():
    return Renderer.for_camera(CAM, haze_m=None)


def pose_at(x_m):
    r_b = np.array([-x_m, 2.0, -x_m * math.tan(math.radians(5.0))])
    return camera_pose_from_body(r_b, frames.C_nb_from_euler(0.02, -0.05, 0.01), Mount())


@pytest.mark.parametrize("x_m, camera", [(600.0, CAM), (60.0, CAM),
                                         (300.0, Camera.from_fov(321, 181, 40.0))])  # odd size
def test_disc_is_area_averaged(x_m, camera):
    """Painted-minus-bare frame, projected on (paint - ground), is the covered fraction per
    pixel: its sum is the ellipse's area and its centroid the conic's centre. The rim pixels are
    supersampled 16 x 16 here: 0.2 % of area at 600 m, 0.01 % at 60 m, 0.01 px of centroid; the
    bounds (2 %, 0.05 px) leave room for the 8-bit rounding of the faint edge pixels. The odd
    frame size takes the renderer's other upsampling path."""
    renderer = Renderer.for_camera(camera, haze_m=None)
    r_c, C_wc = pose_at(x_m)
    bare = renderer.render(r_c, C_wc, []).astype(float)
    painted = renderer.render(r_c, C_wc, [DISC]).astype(float)
    frac = (painted - bare).reshape(-1, 3)
    # texture makes the ground colour vary; take the exact per-pixel mix back out
    d = np.asarray(DISC.bgr) - bare.reshape(-1, 3)
    with np.errstate(invalid="ignore", divide="ignore"):
        a = np.where((d * d).sum(1) > 0, (frac * d).sum(1) / (d * d).sum(1), 0.0)
    a = a.reshape(camera.height_px, camera.width_px)
    lm = Landmark("B", np.array([100.0, 0.0, 0.0]), 15.0, NAMED_COLORS["blue"])
    c, M, _ = disc_ellipse(r_c, C_wc, lm)
    area = math.pi * 4.0 * math.sqrt(np.linalg.det(M)) * camera.f_px ** 2
    assert a.max() <= 1.0 + 0.02  # rounding to 8 bits: 0.5 DN over ~150 DN of contrast
    assert a.sum() == pytest.approx(area, rel=0.02)
    vv, uu = np.mgrid[0:camera.height_px, 0:camera.width_px]
    uv = np.array([(a * uu).sum(), (a * vv).sum()]) / a.sum()
    assert np.abs(uv - camera.px_from_normalised(c)[0]).max() < 0.05
    # sub-pixel discs are partial pixels, not a hard-edged blob
    assert ((a > 0.05) & (a < 0.95)).sum() > 0.3 * (a > 0.05).sum() or x_m < 100.0


def test_sky_above_the_horizon_and_determinism(renderer):
    r_c, C_wc = pose_at(300.0)
    img = renderer.render(r_c, C_wc, [DISC])
    assert (img[0, 0] == np.rint([215, 200, 185])).all()  # looking up: sky
    assert np.array_equal(img, renderer.render(r_c, C_wc, [DISC]))


def test_effects(renderer, rng):
    r_c, C_wc = pose_at(300.0)
    base = renderer.render(r_c, C_wc, [DISC]).astype(float)
    dark = renderer.render(r_c, C_wc, [DISC], Effects(exposure=0.5)).astype(float)
    assert np.abs(dark - 0.5 * base).max() <= 1.0  # gain, then rounding
    noisy = renderer.render(r_c, C_wc, [DISC], Effects(noise_sd=3.0), rng=rng).astype(float)
    assert 2.5 < np.std(noisy - base) < 3.5
    blur = renderer.render(r_c, C_wc, [DISC], Effects(blur_sd_px=1.5)).astype(float)
    assert np.abs(np.diff(blur, axis=1)).mean() < np.abs(np.diff(base, axis=1)).mean()
    jpeg = renderer.render(r_c, C_wc, [DISC], Effects(jpeg_quality=60))
    assert jpeg.shape == base.shape and not np.array_equal(jpeg, base.astype(np.uint8))
    with pytest.raises(ValueError, match="rng"):
        renderer.render(r_c, C_wc, [DISC], Effects(noise_sd=1.0))


def test_rectangle_patch_contains():
    car = Patch((0.0, 0.0), (4.5, 1.8), (35.0, 35.0, 190.0), "rect", 90.0)
    # heading 90 deg: the 4.5 m length lies east-west
    assert car.contains(np.array([0.0, 2.0]), np.array([2.0, 0.0])).tolist() == [True, False]


def test_rectangle_is_area_averaged(renderer):
    """A 30 x 8 m rectangle yawed 25 deg at 200 m: the covered fraction sums to the area of the
    quadrilateral its corners project to (no distortion: the image of a rectangle on a plane is
    a quadrilateral), to 1 %, and lies within 1 px of it."""
    r_c, C_wc = pose_at(200.0)
    rect = Patch((100.0, 5.0), (30.0, 8.0), (45.0, 150.0, 60.0), "rect", 25.0)
    bare = renderer.render(r_c, C_wc, []).astype(float)
    painted = renderer.render(r_c, C_wc, [rect]).astype(float)
    d = np.asarray(rect.bgr) - bare
    a = ((painted - bare) * d).sum(2) / (d * d).sum(2)
    corners = np.column_stack([rect.outline(), np.zeros(4)])
    quad = CAM.project((corners - r_c) @ C_wc)
    x, y = quad[:, 0], quad[:, 1]
    area = 0.5 * abs(x @ np.roll(y, -1) - y @ np.roll(x, -1))
    assert a.sum() == pytest.approx(area, rel=0.01)
    vv, uu = np.nonzero(a > 0.02)
    assert uu.min() >= x.min() - 1.0 and uu.max() <= x.max() + 1.0
    assert vv.min() >= y.min() - 1.0 and vv.max() <= y.max() + 1.0


@pytest.mark.parametrize("roll_deg", [0.0, 7.0])
def test_sky_ground_and_haze_at_the_horizon(roll_deg):
    """A level camera (rolled or not) 1 km up: pixels more than 2 px above the horizon line are
    the sky colour exactly, those more than 2 px below are ground (the ground is sampled on a
    2-px grid and interpolated), and 3-6 px below it the ground is >= 146 km away: haze, to
    exp(-146 / 8) of the 110 DN between ground and haze."""
    ren = Renderer.for_camera(CAM)
    C_wc = frames.C_nb_from_euler(math.radians(roll_deg), 0.0, 0.0) @ Mount().C_bc
    img = ren.render(np.array([0.0, 0.0, -1000.0]), C_wc, []).astype(float)
    vv, uu = np.mgrid[0:CAM.height_px, 0:CAM.width_px]
    cx, cy = CAM.K[0, 2], CAM.K[1, 2]
    r = math.radians(roll_deg)
    below_px = (uu - cx) * math.sin(r) + (vv - cy) * math.cos(r)  # signed distance to the horizon
    sky = np.abs(img - np.array(SKY_BGR)).max(axis=2)
    assert (sky[below_px < -2.0] == 0.0).all()
    assert (sky[below_px > 2.0] > 5.0).all()
    near = (below_px > 3.0) & (below_px < 6.0)
    assert np.abs(img[near] - np.array(HAZE_BGR)).max() <= 1.0


def test_noise_is_seeded_zero_mean_and_as_set(renderer):
    """Read noise from the rng: the same seed gives the same frame, another seed another; over
    the 230k pixels of a frame, its mean is 0 and its sd the one set (+-1 %, the sampling error
    is 0.15 %); it is not the JPEG or blur path (noise alone)."""
    r_c, C_wc = pose_at(300.0)
    base = renderer.render(r_c, C_wc, [DISC]).astype(float)
    eff = Effects(noise_sd=4.0)
    a = renderer.render(r_c, C_wc, [DISC], eff, np.random.default_rng(7))
    b = renderer.render(r_c, C_wc, [DISC], eff, np.random.default_rng(7))
    c = renderer.render(r_c, C_wc, [DISC], eff, np.random.default_rng(8))
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    diff = a.astype(float) - base
    assert abs(diff.mean()) < 0.02
    # the frame's own rounding adds 1/12 DN^2 twice (base and noisy frame)
    assert math.sqrt(diff.var() - 2.0 / 12.0) == pytest.approx(4.0, rel=0.01)


def test_jpeg_chroma_444_keeps_the_disc_colour(renderer):
    """JPEG at quality 90: with 4:4:4 chroma the disc's colour contrast (blue minus red, where
    it is painted: a 3-px-tall ellipse) is kept to ~7 DN; 4:2:0 averages it over 2 x 2 blocks
    and loses ~80 DN (the bound, 3x, leaves room; this is what moves colour centroids,
    docs/photogrammetry.md)."""
    r_c, C_wc = pose_at(300.0)
    raw = renderer.render(r_c, C_wc, [DISC]).astype(float)
    bare = renderer.render(r_c, C_wc, []).astype(float)
    disc = np.abs(raw - bare).max(axis=2) > 20.0
    err = {}
    for chroma in (420, 444):
        img = renderer.render(r_c, C_wc, [DISC], Effects(jpeg_quality=90, jpeg_chroma=chroma))
        chroma_err = (img[..., 0] - img[..., 2].astype(float)) - (raw[..., 0] - raw[..., 2])
        err[chroma] = np.abs(chroma_err[disc]).mean()
    assert err[444] < err[420] / 3.0, err
