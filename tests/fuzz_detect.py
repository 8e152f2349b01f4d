"""Fuzzing the landmark detector (issue 19, item 1): no exception out of ``landmarks.detect`` on
any image, with or without a prediction.

One case (:func:`case`) is a frame of the calibrated size drawn from a seeded rng: a background
(constant, noise, gradient, a textured ground, all one landmark colour, black, white, or one
saturated channel), then up to 40 shapes in the landmarks' colours or random ones - filled and
outlined circles and ellipses, rectangles, lines, single rows and columns, single pixels,
polylines - at any size and place (across the border too), then optionally blur, noise and
JPEG; and a prediction half of the time (windows anywhere: inside, across the border, outside,
NaN, degenerate sizes). The properties checked (:func:`check_case`): nothing raises; the result
is a ``DetectionResult`` whose reasons are ``Reason`` members; every detection's centroid,
sigma, area and axes are finite, its sigma positive.

The unit test runs a seeded few hundred; the longer campaign is this module::

    python -m tests.fuzz_detect --seconds 60 [--seed 1]

It prints the cases tried, per outcome, and exits 1 on any failure (with its seed and index).
"""

import argparse
import sys
import time
import traceback

import cv2
import numpy as np

from companion import config
from companion.photogrammetry.landmarks import DetectionResult, Prediction, detect
from companion.reasons import Reason

PAINT = ((30, 30, 200), (40, 170, 40), (190, 70, 20), (0, 0, 255), (0, 255, 0), (255, 0, 0))
BACKGROUNDS = ("constant", "noise", "gradient", "texture", "paint", "black", "white", "channel")


def _colour(rng):
    if rng.random() < 0.7:
        c = np.array(PAINT[rng.integers(len(PAINT))], float) + rng.normal(0, 10, 3)
    else:
        c = rng.uniform(0, 255, 3)
    return tuple(int(x) for x in np.clip(c, 0, 255))


def _background(rng, H, W, kind):
    if kind == "constant":
        return np.full((H, W, 3), rng.integers(0, 256, 3), np.uint8)
    if kind == "noise":
        return rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    if kind == "gradient":
        g = np.linspace(0, 255, W)[None, :, None] * rng.uniform(0, 1, 3) + rng.uniform(0, 60, 3)
        return np.clip(np.broadcast_to(g, (H, W, 3)), 0, 255).astype(np.uint8)
    if kind == "texture":
        small = rng.normal(100, 40, (max(H // 16, 2), max(W // 16, 2), 3)).astype(np.float32)
        big = cv2.resize(small, (W, H), interpolation=cv2.INTER_CUBIC)
        return np.clip(big + rng.normal(0, 8, (H, W, 3)), 0, 255).astype(np.uint8)
    if kind == "paint":
        return np.full((H, W, 3), PAINT[rng.integers(3)], np.uint8)
    if kind == "black":
        return np.zeros((H, W, 3), np.uint8)
    if kind == "white":
        return np.full((H, W, 3), 255, np.uint8)
    img = np.full((H, W, 3), rng.integers(0, 60), np.uint8)
    img[..., rng.integers(3)] = 255
    return img


def _shape(rng, img):
    H, W = img.shape[:2]
    c = _colour(rng)
    scale = 10.0 ** rng.uniform(-0.5, 2.7)
    u, v = int(rng.uniform(-0.1, 1.1) * W), int(rng.uniform(-0.1, 1.1) * H)
    kind = rng.integers(8)
    thick = -1 if rng.random() < 0.6 else int(rng.integers(1, 4))
    if kind == 0:
        cv2.circle(img, (u, v), max(int(scale), 0), c, thick)
    elif kind == 1:
        axes = (max(int(scale), 0), max(int(scale * rng.uniform(0.02, 1)), 0))
        cv2.ellipse(img, (u, v), axes, float(rng.uniform(0, 180)), 0, 360, c, thick,
                    cv2.LINE_AA if rng.random() < 0.5 else cv2.LINE_8)
    elif kind == 2:
        cv2.rectangle(img, (u, v), (u + int(scale), v + int(scale * rng.uniform(0.05, 1))), c, thick)
    elif kind == 3:
        cv2.line(img, (u, v), (u + int(rng.normal(0, scale)), v + int(rng.normal(0, scale))), c,
                 int(rng.integers(1, 3)))
    elif kind == 4:  # one row
        v = int(np.clip(v, 0, H - 1))
        img[v, max(u, 0):max(u + int(scale), 0)] = c
    elif kind == 5:  # one column
        u = int(np.clip(u, 0, W - 1))
        img[max(v, 0):max(v + int(scale), 0), u] = c
    elif kind == 6:  # single pixels
        for _ in range(int(rng.integers(1, 30))):
            img[rng.integers(H), rng.integers(W)] = c
    else:
        pts = np.stack([rng.uniform(-0.1, 1.1, 6) * W, rng.uniform(-0.1, 1.1, 6) * H], 1)
        cv2.fillPoly(img, [pts.astype(np.int32)], c)


def _prediction(rng, H, W):
    uv = np.stack([rng.uniform(-0.3, 1.3, 3) * W, rng.uniform(-0.3, 1.3, 3) * H], 1)
    half = 10.0 ** rng.uniform(-1, 3, (3, 2))
    area = 10.0 ** rng.uniform(-2, 4, 3)
    if rng.random() < 0.2:
        uv[rng.integers(3)] = np.nan
    if rng.random() < 0.1:
        half[rng.integers(3)] = rng.choice([0.0, np.inf, np.nan])
    if rng.random() < 0.1:
        area[rng.integers(3)] = rng.choice([0.0, np.inf, np.nan])
    span = None if rng.random() < 0.5 else 10.0 ** rng.uniform(0, 3, 3)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    return Prediction(uv, half, area, inside, span)


def case(rng, camera):
    """(image (H, W, 3) uint8, Prediction or None) of one fuzz case."""
    H, W = camera.height_px, camera.width_px
    img = _background(rng, H, W, BACKGROUNDS[rng.integers(len(BACKGROUNDS))])
    img = np.ascontiguousarray(img)
    for _ in range(int(rng.integers(0, 40))):
        _shape(rng, img)
    if rng.random() < 0.3:
        img = cv2.GaussianBlur(img, (0, 0), float(rng.uniform(0.3, 3)))
    if rng.random() < 0.3:
        img = np.clip(img + rng.normal(0, rng.uniform(1, 30), img.shape), 0, 255).astype(np.uint8)
    if rng.random() < 0.2:
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(5, 100))])
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return img, (_prediction(rng, H, W) if rng.random() < 0.5 else None)


def check_case(img, prediction, camera, landmark_map):
    """None if the properties hold, else a description of the failure."""
    try:
        res = detect(img, camera, landmark_map, prediction)
    except Exception:  # the property under test: nothing escapes
        return "raised: " + traceback.format_exc()
    if not isinstance(res, DetectionResult) or not isinstance(res.reason, Reason):
        return f"not a DetectionResult: {res!r}"
    if not all(isinstance(r, Reason) for r in res.per_landmark.values()):
        return f"per_landmark not Reasons: {res.per_landmark}"
    for d in res.detections.values():
        vals = np.concatenate([d.uv_px, np.ravel(d.sigma_px), [d.area_px], d.axes_px])
        if not np.isfinite(vals).all() or not (np.ravel(d.sigma_px) > 0).all():
            return f"non-finite detection {d}"
    return None


def campaign(seconds, seed):
    """Run cases for `seconds`: (cases, outcomes Counter, failures [(index, text)])."""
    camera = config.load_calibration(isolated=False)
    landmark_map = config.load_landmarks()
    rng = np.random.default_rng(seed)
    t_end = time.monotonic() + seconds
    outcomes, failures, n = {}, [], 0
    while time.monotonic() < t_end:
        img, pred = case(rng, camera)
        bad = check_case(img, pred, camera, landmark_map)
        n += 1
        if bad is not None:
            failures.append((n - 1, bad))
        else:
            r = str(detect(img, camera, landmark_map, pred).reason)
            outcomes[r] = outcomes.get(r, 0) + 1
    return n, outcomes, failures


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    n, outcomes, failures = campaign(args.seconds, args.seed)
    print(f"{n} cases (seed {args.seed}), {len(failures)} failures; outcomes {outcomes}")
    for i, text in failures[:5]:
        print(f"case {i}: {text}")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
