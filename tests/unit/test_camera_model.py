"""The renderer (sitl.camera_model): area averaging against the exact disc image, effects."""

import math

import numpy as np
import pytest

from companion import frames
from companion.photogrammetry.camera import Camera, Mount, camera_pose_from_body
from companion.photogrammetry.landmarks import NAMED_COLORS, Landmark, disc_ellipse
from sitl.camera_model import Effects, Patch, Renderer

CAM = Camera.from_fov(640, 360, 40.0)
DISC = Patch((100.0, 0.0), (15.0,), (190.0, 70.0, 20.0))


@pytest.fixture(scope="module")
def renderer():
    return Renderer.for_camera(CAM, haze_m=None)


def pose_at(x_m):
    r_b = np.array([-x_m, 2.0, -x_m * math.tan(math.radians(5.0))])
    return camera_pose_from_body(r_b, frames.C_nb_from_euler(0.02, -0.05, 0.01), Mount())


@pytest.mark.parametrize("x_m", [600.0, 60.0])
def test_disc_is_area_averaged(renderer, x_m):
    """Painted-minus-bare frame, projected on (paint - ground), is the covered fraction per
    pixel: its sum is the ellipse's area and its centroid the conic's centre. 8 x 8 supersampling
    leaves ~1/64 px^2 per edge pixel of area error (<1 % here) and a few 0.01 px of centroid."""
    r_c, C_wc = pose_at(x_m)
    bare = renderer.render(r_c, C_wc, []).astype(float)
    painted = renderer.render(r_c, C_wc, [DISC]).astype(float)
    frac = (painted - bare).reshape(-1, 3)
    # texture makes the ground colour vary; take the exact per-pixel mix back out
    d = np.asarray(DISC.bgr) - bare.reshape(-1, 3)
    with np.errstate(invalid="ignore", divide="ignore"):
        a = np.where((d * d).sum(1) > 0, (frac * d).sum(1) / (d * d).sum(1), 0.0)
    a = a.reshape(CAM.height_px, CAM.width_px)
    lm = Landmark("B", np.array([100.0, 0.0, 0.0]), 15.0, NAMED_COLORS["blue"])
    c, M, _ = disc_ellipse(r_c, C_wc, lm)
    area = math.pi * 4.0 * math.sqrt(np.linalg.det(M)) * CAM.f_px ** 2
    assert a.max() <= 1.0 + 0.02  # rounding to 8 bits: 0.5 DN over ~150 DN of contrast
    assert a.sum() == pytest.approx(area, rel=0.02)
    vv, uu = np.mgrid[0:CAM.height_px, 0:CAM.width_px]
    uv = np.array([(a * uu).sum(), (a * vv).sum()]) / a.sum()
    assert np.abs(uv - CAM.px_from_normalised(c)[0]).max() < 0.05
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
