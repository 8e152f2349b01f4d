"""Textured frames for the detector's tests and benchmark: grass and soil at several scales, a
grey runway, and look-alike objects of the landmarks' colours (issue 19, item 1).

The landmarks and the look-alikes are painted by ``sitl.camera_model.Renderer`` (their images
are those of discs and rectangles on the ground under the camera's pose, area-averaged); the
texture is laid under them in image space from two renders that differ only in the patches'
paint (their difference is each pixel's covered fraction c times the paint step):
``frame = A + (ground_textured - ground_plain) (1 - c)``. The texture is seeded noise at
several scales (a low-frequency grass/soil mask, mid and fine detail in brightness and hue),
strong enough that some grass falls inside the green landmark's HSV box and some soil inside
the red one's; nothing about it is tuned to the detector. Seeded: the same rng state gives the
same frame.
"""

import math

import cv2
import numpy as np

from sitl.camera_model import SKY_BGR, Patch, Renderer, red_car

# paint of the look-alikes (BGR)
RED_ROOF = (45.0, 40.0, 175.0)
BLUE_CAR = (175.0, 80.0, 25.0)
GREEN_PATCH = (50.0, 160.0, 55.0)
GRASS_BGR = np.array([52.0, 112.0, 78.0])   # hue ~48 (OpenCV), S ~136: inside the green box
SOIL_BGR = np.array([62.0, 84.0, 118.0])    # hue ~12, S ~120: just outside the red box
RUNWAY_BGR = (112.0, 112.0, 108.0)


def renderer_for(camera):
    """A clear-air renderer (the coverage trick below needs unhazed paint)."""
    return Renderer.for_camera(camera, haze_m=None)


def distractors(rng, landmark_map, n=8, same_size_twin=False, keep_out_m=25.0):
    """Look-alike patches near the landmarks: cars, roofs, small and large discs and fields of
    the landmarks' colours, at random places (not within keep_out_m of a landmark) and yaws.
    With same_size_twin, one disc of the red landmark's own size and paint as well."""
    P = landmark_map.positions_w[:, :2]
    diam = float(landmark_map.diameters_m[0])
    kinds = [
        lambda c, y: red_car(c, y),
        lambda c, y: Patch(c, (9.0, 7.0), RED_ROOF, "rect", y),
        lambda c, y: Patch(c, (4.5, 1.8), BLUE_CAR, "rect", y),
        lambda c, y: Patch(c, (0.4 * diam,), (35.0, 35.0, 195.0)),
        lambda c, y: Patch(c, (2.0 * diam,), (40.0, 165.0, 45.0)),
        lambda c, y: Patch(c, (25.0, 18.0), GREEN_PATCH, "rect", y),
        lambda c, y: Patch(c, (0.5 * diam,), (185.0, 75.0, 25.0)),
        lambda c, y: Patch(c, (1.2 * diam, 1.2 * diam), (35.0, 35.0, 190.0), "rect", y),
    ]
    out = []
    centre = P.mean(0)
    while len(out) < n:
        c = centre + rng.uniform(-260.0, 260.0, 2) * (1.0, 0.8)
        if np.min(np.hypot(*(P - c).T)) < keep_out_m + diam:
            continue
        out.append(kinds[len(out) % len(kinds)]((float(c[0]), float(c[1])), float(rng.uniform(0, 180))))
    if same_size_twin:
        while True:
            c = centre + rng.uniform(-200.0, 200.0, 2)
            if np.min(np.hypot(*(P - c).T)) > 2.0 * diam:
                out.append(Patch((float(c[0]), float(c[1])), (diam,), (30.0, 30.0, 200.0)))
                break
    return out


def _field(rng, shape, cells):
    """Smooth noise (H, W) float32 of unit-ish sd: normals on a cells-wide grid, cubic-upsampled."""
    H, W = shape
    ch = max(2, int(round(cells * H / W)))
    small = rng.standard_normal((ch, cells)).astype(np.float32)
    return cv2.resize(small, (W, H), interpolation=cv2.INTER_CUBIC)


def ground_texture(rng, shape, strength=1.0):
    """Textured ground (H, W, 3) float32 BGR: a grass/soil mask at low frequency, brightness
    detail at three scales, hue/saturation detail at two."""
    H, W = shape
    mask = _field(rng, shape, 6) + 0.5 * _field(rng, shape, 20)
    mix = cv2.GaussianBlur(1.0 / (1.0 + np.exp(-3.0 * mask)), (0, 0), 1.0)[..., None]
    base = mix * GRASS_BGR + (1.0 - mix) * SOIL_BGR
    lum = 14.0 * _field(rng, shape, 40) + 9.0 * _field(rng, shape, 160) + 5.0 * _field(rng, shape, 500)
    tint = _field(rng, shape, 60)[..., None] * np.array([-6.0, 9.0, -4.0]) \
        + _field(rng, shape, 250)[..., None] * np.array([4.0, -5.0, 7.0])
    return (base + strength * (lum[..., None] + tint)).astype(np.float32)


def _with_step(patches, step):
    out = []
    for p in patches:
        bgr = tuple(b + step if b + step <= 255.0 else b - step for b in p.bgr)
        out.append(Patch(p.centre_ne, p.size_m, bgr, p.shape, p.yaw_deg))
    return out


def textured_frame(renderer, r_cw_w, C_wc, patches, rng, *, strength=1.0, runway=True,
                   noise_sd=1.5, blur_sd_px=0.6, jpeg_quality=None):
    """One BGR frame (H, W, 3) uint8 of patches (landmarks and look-alikes) on a textured
    ground with a runway along north through the map origin.

    renderer: from :func:`renderer_for`; r_cw_w (3,) m, C_wc (3, 3): the camera pose in the map
    frame; patches: sitl Patch list; rng: numpy Generator (texture, noise); strength: texture
    amplitude (0: plain colours); noise_sd DN, blur_sd_px, jpeg_quality (None: raw): the sensor.
    """
    base = [Patch((-400.0, 0.0), (2000.0, 30.0), RUNWAY_BGR, "rect", 0.0)] if runway else []
    plain = renderer.render(r_cw_w, C_wc, base).astype(np.float32)
    a = renderer.render(r_cw_w, C_wc, base + list(patches)).astype(np.float32)
    b = renderer.render(r_cw_w, C_wc, base + _with_step(patches, 40.0)).astype(np.float32)
    cover = np.clip(np.abs(a - b).mean(axis=2) / 40.0, 0.0, 1.0)[..., None]
    H, W = plain.shape[:2]
    tex = ground_texture(rng, (H, W), strength)
    sky = np.all(plain == np.asarray(SKY_BGR, np.float32), axis=2)
    if runway:
        rw = renderer.render(r_cw_w, C_wc, []).astype(np.float32)
        on_runway = np.abs(plain - rw).sum(2) > 3.0
        smooth = np.asarray(RUNWAY_BGR, np.float32) + 0.25 * (tex - tex.mean((0, 1)))
        tex = np.where(on_runway[..., None], smooth, tex)
    ground = np.where(sky[..., None], plain, tex)
    out = a + (ground - plain) * (1.0 - cover)
    if blur_sd_px > 0.0:
        out = cv2.GaussianBlur(out, (0, 0), blur_sd_px)
    if noise_sd > 0.0:
        out = out + rng.standard_normal(out.shape).astype(np.float32) * np.float32(noise_sd)
    img = np.clip(np.rint(out), 0, 255).astype(np.uint8)
    if jpeg_quality is not None:
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality),
                                             cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
                                             cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444])
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return img


def approach_pose(x_m, rng=None, glide_deg=5.0):
    """A body pose on a glide x_m before the map origin: (r_bw_w (3,) m, rpy (3,) rad), with
    a few degrees of random roll/yaw and a few metres of lateral offset if rng is given."""
    roll, pitch, yaw, y = 1.5, -3.0, 0.7, 3.0
    if rng is not None:
        roll, yaw, y = rng.uniform(-4, 4), rng.uniform(-2, 2), rng.uniform(-15, 15)
        pitch = rng.uniform(-5, -1)
    r = np.array([-x_m, y, -x_m * math.tan(math.radians(glide_deg))])
    return r, np.radians([roll, pitch, yaw])
