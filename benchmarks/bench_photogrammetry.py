"""Photogrammetry benchmark and layout study: detection + pose per 1280 x 720 frame.

Timing (default): frames rendered by ``sitl.camera_model`` along the default approach (default
camera, mount and landmarks from ``companion/data``), then ``pose.process_frame`` timed with
``time.perf_counter`` (GC off):

* acquisition: no prior, full-frame search, pixel covariance;
* tracking: prior 3 m / 0.3 deg off with sigma 5 m / 0.5 deg, windows only;
* tracking with Table 1 covariance (no pixel Jacobian);

and the renderer itself (``Renderer.render``), plain and with the SITL camera stream's effects
(1.5 DN read noise, 0.6 px blur). Prints median and p99 wall ms per frame, the median CPU
ms of the thread (what the other processes on a shared machine do not add by taking the CPU
away, though they still slow its caches) and the load average (run it a few times); asserts
nothing.

``--study`` instead flies the 5 deg glide from 1000 m (``sitl.trajectory.landing_approach``,
the paper's profile with its flare and turbulence attitudes) and prints, per range bin: the
apparent landmark size and spacing in pixels, the horizontal distance to P3P's danger
cylinder, the fraction of frames rejected per
reason, and the empirical sigma of position and attitude next to the pixel covariance's and
Table 1's. Frames carry read noise (2 DN, seeded).

``--textured`` times detection on textured frames (``tests/textured.py``: grass and soil at
several scales, some of it inside the green and red landmarks' colour boxes, a runway, eight
look-alikes of the landmarks' colours, a same-size red twin in every other frame; 1.5 DN noise,
0.6 px blur) at 1280 x 720 (the default camera) and 640 x 480 (the same 40 deg HFOV), along the
approach from 1100 m to 150 m: full-frame acquisition (no prior) and tracking (prior 3 m /
0.3 deg off, sigma 5 m / 0.5 deg: the windows), detection only and with the pose; prints the
medians and p90 and the outcomes (fixes, refusals, wrong picks: a detection more than 4 px from
its landmark's true image).

``--jpeg`` measures the detection centroid error and the fix error versus JPEG quality along
the approach (:func:`jpeg_study`).

``--solve`` times the per-frame pose solve of the service's tracking path (what
``Session._fuse_detection`` runs at 10 Hz): ``pose.solve`` with a prior on three given centroids
(true area centroids along the approach plus 0.1 px noise, sigma 0.5 px; the prior 3 m / 0.3 deg
off with sigma 5 m / 0.5 deg), then ``PsFix.to_pose_fix``, and prints the per-call medians and
p99 (GC off). With ``--baseline REV`` the same timing also runs in child processes with
``companion`` taken from git revision REV (``git archive``), alternating with the working tree's
(``--rounds``), and prints both and the ratio baseline / current. Run from the repo root::

    python benchmarks/bench_photogrammetry.py [--study | --jpeg | --textured | --solve [--baseline REV]]
        [--frames N] [--step-s S] [--calls N]
"""

import argparse
import collections
import gc
import io
import json
import math
import os
import pathlib
import subprocess
import sys
import tarfile
import tempfile
import time

import cv2
import numpy as np

from companion import config, earth, frames
from companion.photogrammetry import pose
from companion.photogrammetry.camera import camera_pose_from_body
from companion.photogrammetry.landmarks import disc_ellipse
from sitl.camera_model import JPEG_CHROMA, Effects, Renderer, landmark_patches
from sitl import trajectory

ROOT = pathlib.Path(__file__).resolve().parents[1]
LLA0 = np.array([math.radians(55.0), math.radians(37.0), 150.0])
STREAM_EFFECTS = Effects(noise_sd=1.5, blur_sd_px=0.6)  # what the SITL camera stream renders


def approach():
    """The default approach (the paper's profile, turbulence on): (Motion, t_touchdown s)."""
    if hasattr(trajectory, "landing_approach"):
        return trajectory.landing_approach(LLA0, trajectory.PROFILES["paper"])
    return trajectory.glide_approach(LLA0), 100.0


def setup():
    cam = config.load_calibration(isolated=False)
    lm = config.load_landmarks()
    mount = config.load_mount()
    patches = landmark_patches(lm.positions_w, [x.diameter_m for x in lm.landmarks],
                               ("red", "green", "blue"))
    return cam, lm, mount, patches, Renderer.for_camera(cam)


def truth_along(motion, t):
    lla, _, _, C_nb = motion.truth(np.atleast_1d(t))
    r = earth.ned_from_lla(lla, LLA0)
    # the map frame is the touchdown NED: rotate the local-level attitude into it
    out = []
    for k in range(len(r)):
        C_wn = earth.C_en(LLA0[0], LLA0[1]).T @ earth.C_en(lla[k, 0], lla[k, 1])
        out.append((r[k], C_wn @ C_nb[k]))
    return out


def timing(n_frames):
    cam, lm, mount, patches, ren = setup()
    motion, t_td = approach()
    ts = np.linspace(0.1, 0.9, 8) * t_td
    imgs = []
    poses = []
    for r_b, C_wb in truth_along(motion, ts):
        r_c, C_wc = camera_pose_from_body(r_b, C_wb, mount)
        poses.append((r_c, C_wc))
        imgs.append((ren.render(r_c, C_wc, patches), r_b, C_wb))
    load0 = os.getloadavg()[0]
    rows = []
    rng = np.random.default_rng(1)
    for name, eff in (("render", Effects()),
                      ("render, stream effects (noise, blur)", STREAM_EFFECTS)):
        times, cpu = [], []
        gc.disable()
        for i in range(max(n_frames // 4, 20)):
            r_c, C_wc = poses[i % len(poses)]
            t0, c0 = time.perf_counter(), time.thread_time()
            ren.render(r_c, C_wc, patches, eff, rng)
            times.append(time.perf_counter() - t0)
            cpu.append(time.thread_time() - c0)
        gc.enable()
        ms = np.array(times) * 1e3
        rows.append((name, np.median(ms), np.percentile(ms, 99), np.median(cpu) * 1e3))
    for name, kw in (("acquisition (full frame, pixel cov)", dict(prior=False, cov="pixel")),
                     ("tracking (windows, pixel cov)", dict(prior=True, cov="pixel")),
                     ("tracking (windows, Table 1 cov)", dict(prior=True, cov="table1")),
                     ("detection only, full frame", dict(prior=False, cov=None)),
                     ("detection only, windows", dict(prior=True, cov=None))):
        times, cpu = [], []
        gc.disable()
        for i in range(n_frames):
            img, r_b, C_wb = imgs[i % len(imgs)]
            prior = pose.Prior(r_b + [3.0, -2.0, 1.0], C_wb @ frames.C_from_rotvec(
                np.radians([0.3, -0.2, 0.1])), 5.0, math.radians(0.5)) if kw["prior"] else None
            t0, c0 = time.perf_counter(), time.thread_time()
            if kw["cov"] is None:
                from companion.photogrammetry.landmarks import detect
                pred = pose.predict(prior, cam, mount, lm) if prior else None
                detect(img, cam, lm, pred)
            else:
                pose.process_frame(0.0, img, cam, mount, lm, prior,
                                         covariance=pose.CovarianceMode(kw["cov"]))
            times.append(time.perf_counter() - t0)
            cpu.append(time.thread_time() - c0)
        gc.enable()
        ms = np.array(times) * 1e3
        rows.append((name, np.median(ms), np.percentile(ms, 99), np.median(cpu) * 1e3))
    print(f"photogrammetry per 1280x720 frame, {n_frames} frames each, renders "
          f"{max(n_frames // 4, 20)} (ms); load average {load0:.2f} -> {os.getloadavg()[0]:.2f} "
          f"on {os.cpu_count()} cores; OpenCV threads {cv2.getNumThreads()}")
    print(f"{'':40s} {'median':>8s} {'p99':>8s} {'CPU median':>11s}")
    for name, med, p99, cpu_med in rows:
        print(f"{name:40s} {med:8.2f} {p99:8.2f} {cpu_med:11.2f}")
    print("targets: acquisition <= 15 ms, tracking <= 1 ms, render <= 15 ms")


def solve_timing(n_calls, n_frames=50):
    """Per-call (median, p99) us of ``pose.solve`` with a prior and of ``PsFix.to_pose_fix``,
    over n_calls calls cycling through n_frames tracking frames along the approach."""
    cam = config.load_calibration(isolated=False)
    lm = config.load_landmarks()
    mount = config.load_mount()
    motion, t_td = approach()
    rng = np.random.default_rng(2)
    frames_in = []
    for r_b, C_wb in truth_along(motion, np.linspace(0.1, 0.9, n_frames) * t_td):
        r_c, C_wc = camera_pose_from_body(r_b, C_wb, mount)
        uv = (cam.project((lm.positions_w - r_c) @ C_wc)
              + pose.centroid_biases_px(cam, r_c, C_wc, lm.positions_w, lm.diameters_m)
              + rng.normal(0.0, 0.1, (3, 2)))
        prior = pose.Prior(r_b + [3.0, -2.0, 1.0], C_wb @ frames.C_from_rotvec(
            np.radians([0.3, -0.2, 0.1])), 5.0, math.radians(0.5))
        frames_in.append((uv, np.full((3, 2), 0.5), prior))
    solve_s, fix_s = [], []
    gc.disable()
    for i in range(n_calls + n_frames):  # the first n_frames calls warm up
        uv, sigma, prior = frames_in[i % n_frames]
        t0 = time.perf_counter()
        ps = pose.solve(0.0, uv, sigma, cam, mount, lm, prior)
        t1 = time.perf_counter()
        ps.to_pose_fix(LLA0)
        t2 = time.perf_counter()
        if i >= n_frames:
            solve_s.append(t1 - t0)
            fix_s.append(t2 - t1)
    gc.enable()
    assert ps.reason == "accepted", ps.reason
    us = [np.array(x) * 1e6 for x in (solve_s, fix_s, np.add(solve_s, fix_s))]
    return {name: (float(np.median(x)), float(np.percentile(x, 99)))
            for name, x in zip(("solve", "to_pose_fix", "both"), us, strict=True)}


def _solve_timing_of(tree, n_calls):
    """:func:`solve_timing` in a child process with ``companion`` from the directory tree."""
    out = subprocess.run([sys.executable, __file__, "--solve", "--json", "--calls", str(n_calls)],
                         env={**os.environ, "PYTHONPATH": str(tree)}, capture_output=True,
                         text=True, check=True).stdout
    result = json.loads(out.splitlines()[-1])
    assert pathlib.Path(result.pop("companion")).is_relative_to(tree), "wrong companion imported"
    return result


def solve_report(n_calls, baseline=None, rounds=3):
    """Print :func:`solve_timing`, with a baseline revision's alongside if one is given."""
    print(f"pose.solve with a prior (tracking), then PsFix.to_pose_fix: {n_calls} calls, "
          f"per-call median / p99 us; load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} "
          "cores")
    if baseline is None:
        rows = {"current": solve_timing(n_calls)}
    else:
        runs = collections.defaultdict(list)
        with tempfile.TemporaryDirectory(prefix="bench_photogrammetry_") as tmp:
            archive = subprocess.run(["git", "archive", baseline, "companion"], cwd=ROOT,
                                     capture_output=True, check=True).stdout
            with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
                tar.extractall(tmp, filter="data")
            for _ in range(rounds):  # alternating: the machine's load drifts
                runs[f"baseline {baseline}"].append(_solve_timing_of(pathlib.Path(tmp), n_calls))
                runs["current"].append(_solve_timing_of(ROOT, n_calls))
        rows = {label: {k: tuple(np.median([r[k] for r in rs], axis=0)) for k in rs[0]}
                for label, rs in runs.items()}
    print(f"{'':24s} {'solve':>15s} {'to_pose_fix':>15s} {'both':>15s}")
    for label, r in rows.items():
        print(f"{label:24s}" + "".join(f" {r[k][0]:7.1f} / {r[k][1]:5.0f}" for k in r))
    if baseline is not None:
        base, cur = rows[f"baseline {baseline}"], rows["current"]
        print(f"{'ratio baseline / current':24s}"
              + "".join(f" {base[k][0] / cur[k][0]:15.2f}" for k in cur))


def study(step_s):
    cam, lm, mount, patches, ren = setup()
    rng = np.random.default_rng(4)
    motion, t_td = approach()
    ts = np.arange(0.0, t_td, step_s)
    centre, radius = lm.circumcircle
    print(f"camera {cam.width_px}x{cam.height_px}, f {cam.f_px:.1f} px "
          f"(HFOV {math.degrees(2 * math.atan(cam.width_px / 2 / cam.K[0, 0])):.1f} deg); "
          f"mount rpy {mount.rpy_deg} deg; discs {lm.landmarks[0].diameter_m} m; "
          f"circumcircle centre {np.round(centre, 1)} m radius {radius:.1f} m")
    bins = collections.defaultdict(list)
    reasons = collections.defaultdict(collections.Counter)
    first = last = None
    geo = []
    for t, (r_b, C_wb) in zip(ts, truth_along(motion, ts), strict=True):
        r_c, C_wc = camera_pose_from_body(r_b, C_wb, mount)
        rng_m = pose.range_to_landmarks(r_c, lm)
        key = int(rng_m // 100) * 100
        sizes = []
        for L in lm.landmarks:
            e = disc_ellipse(r_c, C_wc, L)
            if e is not None:
                ax = 4.0 * np.sqrt(np.linalg.eigvalsh(e[1]))[::-1] * cam.f_px
                sizes.append(ax)
        uv = cam.project((lm.positions_w - r_c) @ C_wc)
        geo.append((key, sizes, uv, float(np.linalg.norm(r_c[:2] - centre) - radius)))
        img = ren.render(r_c, C_wc, patches, Effects(noise_sd=2.0), rng)
        fix = pose.process_frame(float(t), img, cam, mount, lm)
        reasons[key][str(fix.reason)] += 1
        if fix.reason == "accepted":
            rpy_true = frames.rpy_from_q(frames.q_from_C(C_wb))
            err = np.concatenate([fix.r_bw_w - r_b, frames.wrap_pi(np.subtract(fix.rpy, rpy_true))])
            bins[key].append((err, np.sqrt(np.diag(fix.cov))))
            if first is None:
                first = (t, rng_m, -r_b[0])
            last = (t, rng_m, -r_b[0])
    print("\ngeometry per range bin (range = camera to landmarks' centroid)")
    print(f"{'range m':>8s} {'R major x minor px':>20s} {'B major x minor px':>20s} "
          f"{'R-G du px':>10s} {'B-R dv px':>10s} {'to cylinder m':>14s}")
    seen = set()
    for key, sizes, uv, dcyl in geo:
        if key in seen or len(sizes) < 3:
            continue
        seen.add(key)
        print(f"{key:8d} {sizes[0][0]:10.1f} x {sizes[0][1]:5.2f}   {sizes[2][0]:10.1f} x "
              f"{sizes[2][1]:5.2f}   {uv[1, 0] - uv[0, 0]:10.1f} {uv[0, 1] - uv[2, 1]:10.1f} "
              f"{dcyl:14.1f}")
    print("\nper range bin: frames, rejections, empirical sd (north east down m, roll pitch yaw "
          "deg) / mean pixel-cov sd / Table 1 sd")
    for key in sorted(reasons):
        n = sum(reasons[key].values())
        rej = {r: f"{c / n:.0%}" for r, c in reasons[key].items() if r != "accepted"}
        line = f"{key:5d}-{key + 100:<5d} n={n:3d} rejected={rej or '-'}"
        if len(bins[key]) >= 3:
            e = np.array([b[0] for b in bins[key]])
            s = np.array([b[1] for b in bins[key]])
            emp = np.sqrt((e ** 2).mean(0))
            emp[3:] = np.degrees(emp[3:])
            prd = s.mean(0)
            prd[3:] = np.degrees(prd[3:])
            t1 = np.array(pose.table1_sd(key + 50))
            t1 = np.array([t1[0], t1[0], t1[1], *np.degrees(t1[2:])])
            f = " ".join(f"{x:.3g}" for x in emp)
            g = " ".join(f"{x:.3g}" for x in prd)
            h = " ".join(f"{x:.3g}" for x in t1)
            line += f"\n            emp [{f}]\n            pix [{g}]\n            T1  [{h}]"
        print(line)
    if first:
        print(f"\nfirst fix t={first[0]:.1f} s range {first[1]:.0f} m ({first[2]:.0f} m before "
              f"touchdown); last fix t={last[0]:.1f} s range {last[1]:.0f} m "
              f"({last[2]:.1f} m before touchdown)")


# (quality, chroma): None is the raw frame; 420 is JPEG's usual 2 x 2 chroma subsampling (OpenCV's
# default), 444 keeps the chroma at full resolution
JPEG_QUALITIES = (None, (95, 420), (90, 420), (75, 420), (50, 420), (95, 444), (90, 444), (75, 444))
JPEG_BINS = ((200, 400), (400, 600), (600, 800), (800, 1000), (1000, 1200))


def jpeg_study(step_s):
    """Centroid and fix errors versus JPEG quality along the approach (docs/photogrammetry.md).

    Every frame is rendered once with the camera stream's effects (1.5 DN read noise, 0.6 px
    blur), then encoded and decoded at each quality and chroma sampling (OpenCV's JPEG) and put
    through the tracking path (prior 3 m / 0.3 deg off, sigma 5 m / 0.5 deg). The centroid error
    is the detected centroid minus the true area centroid of the disc's image (its centre's
    projection plus ``pose.centroid_bias_px``); the fix error is the body pose's.
    """
    cam, lm, mount, patches, ren = setup()
    rng = np.random.default_rng(5)
    motion, t_td = approach()
    ts = np.arange(0.0, t_td, step_s)
    diam = np.array([L.diameter_m for L in lm.landmarks])
    rows = collections.defaultdict(lambda: collections.defaultdict(list))
    sizes = collections.defaultdict(list)
    for r_b, C_wb in truth_along(motion, ts):
        r_c, C_wc = camera_pose_from_body(r_b, C_wb, mount)
        key = next((b for b in JPEG_BINS if b[0] <= pose.range_to_landmarks(r_c, lm) < b[1]), None)
        if key is None:
            continue
        true_uv = (cam.project((lm.positions_w - r_c) @ C_wc)
                   + pose.centroid_biases_px(cam, r_c, C_wc, lm.positions_w, diam))
        raw = ren.render(r_c, C_wc, patches, STREAM_EFFECTS, rng)
        prior = pose.Prior(r_b + [3.0, -2.0, 1.0], C_wb @ frames.C_from_rotvec(
            np.radians([0.3, -0.2, 0.1])), 5.0, math.radians(0.5))
        rpy_true = frames.rpy_from_q(frames.q_from_C(C_wb))
        for q in JPEG_QUALITIES:
            if q is None:
                img = raw
            else:
                ok, buf = cv2.imencode(".jpg", raw, [cv2.IMWRITE_JPEG_QUALITY, q[0],
                                                     cv2.IMWRITE_JPEG_SAMPLING_FACTOR, JPEG_CHROMA[q[1]]])
                sizes[q].append(buf.size)
                img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
            fix = pose.process_frame(0.0, img, cam, mount, lm, prior)
            cell = rows[key][q]
            if fix.reason != "accepted":
                cell.append(None)
                continue
            det = fix.detection.detections
            cerr = np.array([det[n].uv_px for n in lm.names]) - true_uv
            sig = np.array([det[n].sigma_px for n in lm.names])
            err = np.concatenate([fix.r_bw_w - r_b, frames.wrap_pi(np.subtract(fix.rpy, rpy_true))])
            cell.append((cerr, sig, err))
    print("JPEG quality along the approach: per range bin, frames; centroid error over R, G, B "
          "(mean |bias| u v, sd u v, px); detector sigma (mean, px); fix RMS error (n e d m, "
          "roll pitch yaw deg); rejected")
    for key in JPEG_BINS:
        for q in JPEG_QUALITIES:
            cell = rows[key][q]
            good = [c for c in cell if c is not None]
            if len(good) < 3:
                continue
            ce = np.array([g[0] for g in good])          # (frames, 3, 2)
            bias = np.abs(ce.mean(0)).mean(0)            # per landmark mean, then |.| averaged
            sd = ce.std(0).mean(0)
            sig = np.array([g[1] for g in good]).mean((0, 1))
            fe = np.sqrt((np.array([g[2] for g in good]) ** 2).mean(0))
            fe[3:] = np.degrees(fe[3:])
            name = "raw" if q is None else f"q{q[0]} {q[1]}"
            print(f"{key[0]:5d}-{key[1]:<5d} {name:8s} n={len(cell):3d} centroid bias "
                  f"{bias[0]:.3f} {bias[1]:.3f} sd {sd[0]:.3f} {sd[1]:.3f} | sigma {sig[0]:.3f} "
                  f"{sig[1]:.3f} | fix {' '.join(f'{x:.3g}' for x in fe)} | rejected "
                  f"{len(cell) - len(good)}")
    print("JPEG size per frame, kB (median): "
          + ", ".join(f"q{q[0]} {q[1]} {np.median(sizes[q]) / 1e3:.0f}" for q in JPEG_QUALITIES if q))


def textured_timing(n_frames, repeats=5):
    """The ``--textured`` timing (module docstring)."""
    from companion.photogrammetry.camera import Camera
    from companion.photogrammetry.landmarks import detect

    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))  # tests/ is not installed: the frames' builder
    from tests import textured

    cam0, lm, mount, patches, _ = setup()
    hfov = math.degrees(2.0 * math.atan(0.5 * cam0.width_px / cam0.K[0, 0]))
    cams = {"1280x720": cam0, "640x480": Camera.from_fov(640, 480, hfov, cam0.dist)}
    rng = np.random.default_rng(19)
    ranges = np.linspace(1100.0, 150.0, n_frames)
    print(f"textured frames, {n_frames} per size from 1100 to 150 m, each timed {repeats}x; "
          f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores (ms)")
    print(f"{'':38s} {'median':>8s} {'p90':>8s} {'CPU med':>8s}   outcomes")
    for size, cam in cams.items():
        ren = textured.renderer_for(cam)
        scenes = []
        wrong_list = []
        for i, x_m in enumerate(ranges):
            r_b, rpy = textured.approach_pose(float(x_m), rng)
            C_wb = frames.C_nb_from_euler(*rpy)
            r_c, C_wc = camera_pose_from_body(r_b, C_wb, mount)
            extra = textured.distractors(rng, lm, 8, same_size_twin=i % 2 == 1)
            img = textured.textured_frame(ren, r_c, C_wc, patches + extra, rng)
            prior = pose.Prior(r_b + [3.0, -2.0, 1.0], C_wb @ frames.C_from_rotvec(
                np.radians([0.3, -0.2, 0.1])), 5.0, math.radians(0.5))
            scenes.append((img, prior, cam.project((lm.positions_w - r_c) @ C_wc), float(x_m)))
        for name, with_prior, full in (("acquisition, detection only", False, False),
                                       ("acquisition, detection + pose", False, True),
                                       ("tracking, detection only", True, False),
                                       ("tracking, detection + pose", True, True)):
            times, cpu, outcomes, wrong = [], [], collections.Counter(), 0
            gc.disable()
            for img, prior, true_uv, x_m in scenes:
                p = prior if with_prior else None
                for _ in range(repeats):
                    t0, c0 = time.perf_counter(), time.thread_time()
                    if full:
                        fix = pose.process_frame(0.0, img, cam, mount, lm, p)
                        res = fix.detection
                    else:
                        res = detect(img, cam, lm, pose.predict(p, cam, mount, lm) if p else None)
                    times.append(time.perf_counter() - t0)
                    cpu.append(time.thread_time() - c0)
                outcomes[str(fix.reason if full else res.reason)] += 1
                for k, n in enumerate(lm.names):
                    off = (float(np.linalg.norm(res.detections[n].uv_px - true_uv[k]))
                           if n in res.detections else 0.0)
                    if off > 4.0:
                        wrong += 1
                        wrong_list.append(f"{name} at {x_m:.0f} m: {n} {off:.0f} px off, frame "
                                          f"{fix.reason if full else res.reason}")
            gc.enable()
            ms = np.array(times) * 1e3
            print(f"{size + ' ' + name:38s} {np.median(ms):8.1f} {np.percentile(ms, 90):8.1f} "
                  f"{np.median(cpu) * 1e3:8.1f}   {dict(outcomes)} wrong picks {wrong}")
        for line in dict.fromkeys(wrong_list):
            print(f"  {size} wrong pick: {line}")
    print("targets: acquisition well under 100 ms, tracking under 20 ms")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", action="store_true")
    ap.add_argument("--jpeg", action="store_true", help="centroid and fix errors versus JPEG quality")
    ap.add_argument("--textured", action="store_true",
                    help="detection time and outcomes on textured frames with look-alikes")
    ap.add_argument("--solve", action="store_true", help="per-call time of the tracking pose solve")
    ap.add_argument("--baseline", metavar="REV", help="--solve: also time companion at git REV")
    ap.add_argument("--rounds", type=int, default=3, help="--baseline: alternating runs of each")
    ap.add_argument("--calls", type=int, default=2000, help="--solve: timed calls")
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)  # --solve, one process
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--step-s", type=float, default=0.5, help="study: seconds between frames")
    ap.add_argument("--cv-threads", type=int, default=None,
                    help="cv2.setNumThreads(N) first (default: OpenCV's own, one per core)")
    args = ap.parse_args()
    if args.cv_threads is not None:
        cv2.setNumThreads(args.cv_threads)
    if args.solve and args.json:
        print(json.dumps({**solve_timing(args.calls), "companion": pose.__file__}))
    elif args.solve:
        solve_report(args.calls, args.baseline, args.rounds)
    elif args.study:
        study(args.step_s)
    elif args.jpeg:
        jpeg_study(args.step_s)
    elif args.textured:
        textured_timing(min(args.frames, 40))
    else:
        timing(args.frames)


if __name__ == "__main__":
    main()
