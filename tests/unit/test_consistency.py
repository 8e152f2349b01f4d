"""The fix consistency monitor (companion.consistency) and the fix noise terms (vision.capture_time_cov,
the calibration's part of a P3P fix's covariance)."""

import dataclasses
import math

import numpy as np

from companion import frames, vision
from companion.consistency import FixMonitor, MonitorConfig
from companion.photogrammetry import pose
from companion.photogrammetry.camera import Camera, Mount, camera_pose_from_body
from companion.photogrammetry.landmarks import NAMED_COLORS, Landmark, LandmarkMap

R6 = np.diag([1.0, 1.0, 4.0, 1e-6, 1e-6, 4e-6])


def feed(monitor, rng, noise_scale_pos, n=200, dt=0.1):
    """Fixes of a filter at rest (true state zero): residuals of noise noise_scale_pos times the
    stated R on the position rows (attitude rows as stated), none applied."""
    scale = np.sqrt(np.array([noise_scale_pos] * 3 + [1.0] * 3))
    L = np.linalg.cholesky(R6)
    for k in range(n):
        z = scale * (L @ rng.standard_normal(6))
        monitor.on_fix(k * dt, z, z, R6, float(z @ np.linalg.solve(R6, z)), False)


def test_fixes_as_noisy_as_stated_leave_the_scale_at_one(rng):
    m = FixMonitor(MonitorConfig(), 6)
    feed(m, rng, 1.0)
    assert m.scales == (1.0, 1.0)  # the median's spread (~24 %) is far from ENGAGE (2)


def test_the_scale_follows_the_fixes_noise_per_row_group_within_its_bound(rng):
    m = FixMonitor(MonitorConfig(), 6)
    feed(m, rng, 9.0)
    # the position rows are 9x noisier than said: the scale is 9 (the window's median of 30 steps
    # of 3 rows spreads ~24 %: 2 sigma allowed); the attitude rows stay at 1
    assert abs(m.scales[0] - 9.0) < 0.5 * 9.0, m.scales
    assert m.scales[1] == 1.0
    capped = FixMonitor(MonitorConfig(r_scale_max=4.0), 6)
    feed(capped, rng, 100.0)
    assert capped.scales[0] == 4.0


def test_the_sequential_test_refuses_a_run_of_subtle_faults_and_passes_one_noisy_fix():
    m = FixMonitor(MonitorConfig(), 6)
    z = np.zeros(6)
    for k in range(5):  # fixes of NIS 12 each: under the single gate of 22.5 (six rows)
        # 12, 24, 36, 48 within chi2_0.999 of 6, 12, 18, 24 rows (22.5, 32.9, 42.3, 51.2); 60 of 30 not (59.7)
        assert m.sequence_passes(12.0) == (k < 4)
        m.on_fix(0.1 * k, z, z, R6, 12.0, True)
    quiet = FixMonitor(MonitorConfig(), 6)
    for k in range(4):
        quiet.on_fix(0.1 * k, z, z, R6, 5.0, True)
    assert quiet.sequence_passes(20.0)  # one noisy fix among agreeing ones


def test_the_run_of_refused_fixes_gives_the_sins_offset_and_its_velocity_error(rng):
    m = FixMonitor(MonitorConfig(), 6)
    offset, slope = np.array([20.0, -5.0, 1.0, 0.01, 0.0, -0.02]), np.array([2.0, 1.0, 0.0, 0.0, 0.0, 0.0])
    L = np.linalg.cholesky(R6)
    for k in range(30):
        t = 10.0 + 0.1 * k
        z = offset + slope * (t - 10.0) + 0.1 * (L @ rng.standard_normal(6))
        m.on_fix(t, z, z, R6, 1e3, False)
    assert m.consistent_run == 29  # the fixes agree with each other while the filter refuses them
    value, est_slope = m.line(13.5)
    # 30 points of 0.1 m noise over 2.9 s: the slope to ~0.05 m/s, the value to ~0.1 m
    assert np.allclose(est_slope[:3], slope[:3], atol=0.1)
    assert np.allclose(value[:3], offset[:3] + slope[:3] * 3.5, atol=0.3)
    m.on_fix(13.0, offset + 50.0, offset + 50.0, R6, 1e3, False)  # a jump: the run ends
    assert m.consistent_run == 0


def test_capture_time_cov_is_the_pose_change_over_the_time_error():
    # a body turning at omega_nb_b (deg/s class) and moving at v: the pose dt later, differenced
    v = np.array([10.0, -2.0, 0.5])
    omega_b = np.radians([9.0, -3.0, 2.0])
    rpy0 = np.radians([5.0, -3.0, 40.0])
    dt = 1e-4
    C0 = frames.C_nb_from_euler(*rpy0)
    C1 = C0 @ frames.C_from_rotvec(omega_b * dt)
    d_rpy = (np.array(frames.rpy_from_q(frames.q_from_C(C1))) - rpy0) / dt
    cov = vision.capture_time_cov(v, omega_b, rpy0, 0.005)
    d = np.concatenate([v, d_rpy]) * 0.005
    assert np.allclose(cov, np.outer(d, d), rtol=1e-3, atol=1e-14)


def test_the_calibration_adds_its_correlated_part_to_a_fix():
    # a focal length 1 % off scales every centroid about the principal point: the fix's range
    # sigma from it is ~1 % of the range, common to every fix, and reported as cov_bias
    camera = Camera.from_fov(1280, 720, 40.0)
    lm = LandmarkMap(tuple(Landmark(n, np.array(p, float), 15.0, NAMED_COLORS[c]) for n, p, c in
                           zip("RGB", ([100, -30, 0], [100, 30, 0], [200, 0, 0]), ("red", "green", "blue"),
                               strict=True)))
    mount = Mount((0.0, -2.0, 0.0), np.array([0.5, 0.0, 0.1]))
    r_bw_w = np.array([-400.0, 3.0, -400.0 * math.tan(math.radians(5.0))])
    C_wb = frames.C_nb_from_euler(*np.radians([1.5, -3.5, 0.7]))
    r_cw_w, C_wc = camera_pose_from_body(r_bw_w, C_wb, mount)
    uv = camera.project((lm.positions_w - r_cw_w) @ C_wc)
    sigma = np.full((3, 2), 0.5)
    plain = pose.solve(0.0, uv, sigma, camera, mount, lm, correct_centroids=False)
    fix = pose.solve(0.0, uv, sigma, dataclasses.replace(camera, focal_sd=0.01), mount, lm,
                     correct_centroids=False)
    assert not plain.cov_bias.any()  # no calibration or mount sigma: nothing common to the fixes
    assert np.allclose(fix.cov - fix.cov_bias, plain.cov, rtol=1e-9, atol=1e-12)
    # the line of sight is mostly north here: 1 % of the range to the landmarks' centroid, within 30 %
    sd_n = math.sqrt(fix.cov_bias[0, 0])
    assert 0.7 * 0.01 * fix.range_m < sd_n < 1.3 * 0.01 * fix.range_m, (sd_n, fix.range_m)
    tilted = pose.solve(0.0, uv, sigma, camera, dataclasses.replace(mount, sd=math.radians(0.2)), lm,
                        correct_centroids=False)
    # the mount's sigma is the body attitude's (roll and pitch here, near level)
    assert math.isclose(math.sqrt(tilted.cov_bias[4, 4]), math.radians(0.2), rel_tol=0.05)
