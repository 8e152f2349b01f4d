"""The randomised test world (sitl.world): a seed is one world, its parameters stay inside the
ranges the module states, the daemon is given what a user would configure and nothing of the
simulator's truth, and the rendered frame has its textured ground, runway and distractors."""

import math

import numpy as np
import pytest
import yaml

from companion import config
from sitl.camera_model import Effects, Patch, Renderer
from sitl.trajectory import PROFILES, landing_approach
from sitl.world import REAL_BOARD, TOUCHDOWN, draw_world, make_world, nominal_world

SEEDS = range(40)


@pytest.fixture(scope="module")
def worlds():
    return [draw_world(s) for s in SEEDS]


def test_a_seed_is_one_world():
    a, b, c = draw_world(7), draw_world(7), draw_world(8)
    assert a.summary() == b.summary()
    assert a.summary() != c.summary()
    assert [p.bgr for p in a.distractors] == [p.bgr for p in b.distractors]
    assert np.array_equal(a.frame_times(10.0, 20.0)[1], b.frame_times(10.0, 20.0)[1])
    assert np.array_equal(a.rng("imu").normal(size=5), b.rng("imu").normal(size=5))
    assert not np.array_equal(a.rng("imu").normal(size=5), a.rng("noise").normal(size=5))
    assert draw_world(7, "paper").profile == "paper"
    with pytest.raises(ValueError, match="seed"):
        draw_world(-1)
    with pytest.raises(ValueError, match="world"):
        make_world("moon", 1)


def test_parameters_within_the_stated_ranges(worlds):
    K0 = config.load_calibration(isolated=False).K
    d0 = config.load_calibration(isolated=False).dist
    for w in worlds:
        focal = w.K_true[0, 0] / K0[0, 0] - 1.0
        assert 0.01 - 1e-12 <= abs(focal) <= 0.02 + 1e-12
        assert abs(w.K_true[1, 1] / w.K_true[0, 0] - 1.0) <= 0.002 + 1e-12
        assert np.abs(w.K_true[:2, 2] - K0[:2, 2]).max() <= 6.0
        assert abs(w.dist_true[0] - d0[0]) <= 0.03 and abs(w.dist_true[1] - d0[1]) <= 0.02
        assert np.abs(w.dist_true[2:4]).max() <= 5e-4
        e = w.effects
        assert 50 <= e.jpeg_quality <= 95 and e.jpeg_chroma in (420, 444)
        assert 0.3 <= e.blur_sd_px <= 1.2 and 1.0 <= e.noise_sd <= 4.0 and 0.65 <= e.exposure <= 1.3
        assert 1e-3 <= w.jitter_sd_s <= 4e-3 and abs(w.time_offset_s) <= 0.010
        assert w.readout_s == 0.0 or 0.010 <= w.readout_s <= 0.030
        for axis in ("roll", "pitch"):
            (amp, f, _), = w.oscillation[axis]
            assert 0.5 <= f <= 2.0
            assert math.degrees(amp) <= (3.0 if axis == "roll" else 1.5) + 1e-9
            assert math.degrees(amp) * 2.0 * math.pi * f <= 15.0 + 1e-9
        assert 5.0 <= w.gnss_lost_s <= 15.0 and 0.0 <= w.heading_deg < 360.0
        assert math.hypot(*w.wind_ne_mps) <= 2.0
        assert -4.0 <= w.mount_nominal_rpy_deg[1] <= -1.0
        assert sorted(lm.color for lm in w.landmarks) == ["blue", "green", "red"]
        assert all(8.0 <= lm.diameter_m <= 16.0 for lm in w.landmarks)
        assert 3 <= len(w.distractors) <= 6  # (one left out only if no clear place was found)
        for p in w.distractors:  # clear of every landmark
            for lm in w.landmarks:
                gap = math.hypot(p.centre_ne[0] - lm.position_w[0], p.centre_ne[1] - lm.position_w[1])
                assert gap > 0.5 * lm.diameter_m + 0.5 * max(p.size_m) + 15.0
        assert w.imu is REAL_BOARD
    # the draws do spread over their ranges
    assert {w.profile for w in worlds} == set(PROFILES)
    assert {w.readout_s > 0.0 for w in worlds} == {True, False}
    assert max(w.effects.jpeg_quality for w in worlds) - min(w.effects.jpeg_quality for w in worlds) > 25
    # the real board: 0.1 deg/s and 0.05 m/s^2 turn-on biases, datasheet noise
    assert REAL_BOARD.gyro.bias_sd == pytest.approx(math.radians(0.1))
    assert REAL_BOARD.accel.bias_sd == pytest.approx(0.05)
    assert REAL_BOARD.gyro.noise_psd == pytest.approx(math.radians(2.8e-3))


def test_the_daemon_gets_the_shipped_defaults_and_the_surveyed_layout(tmp_path):
    w = draw_world(11)
    cfg = w.daemon_config(tmp_path, "udpin:127.0.0.1:14555", camera_source="sitl:127.0.0.1:5600")
    written = yaml.safe_load(cfg.read_text())
    shipped = yaml.safe_load(config.DEFAULT_SERVICE.read_text())
    for section in ("imu", "filter", "output"):  # not the simulator's truth: the shipped belief
        assert written[section] == shipped[section]
    service = config.load_service(cfg)
    s = service.settings
    assert service.camera_source == "sitl:127.0.0.1:5600"
    assert np.allclose(s.landmark_map.positions_w, [lm.position_w for lm in w.landmarks], atol=1e-3)
    assert np.allclose(s.camera.K, w.camera_nominal().K)  # the nominal file, not the true camera
    assert not np.allclose(s.camera.K, w.K_true)
    assert tuple(s.mount.rpy_deg) == pytest.approx(w.mount_nominal_rpy_deg)
    assert s.touchdown_lla == pytest.approx(TOUCHDOWN)


def test_oscillation_adds_to_the_attitude():
    td = np.array(TOUCHDOWN)
    base, _ = landing_approach(td, PROFILES["paper"])
    osc, _ = landing_approach(td, PROFILES["paper"], oscillation={"roll": ((0.05, 1.5, 0.3),)})
    t = np.linspace(0.0, 20.0, 50)
    d = osc.truth(t)[2][:, 0] - base.truth(t)[2][:, 0]
    assert np.allclose(d, 0.05 * np.sin(2.0 * np.pi * 1.5 * t + 0.3), atol=1e-12)
    with pytest.raises(ValueError, match="axes"):
        landing_approach(td, PROFILES["paper"], oscillation={"spin": ()})


def _frame_pose(world, frac):
    motion, t_td = world.approach()
    return motion, frac * t_td


def test_textured_frame_has_ground_runway_and_distractors():
    w = draw_world(3)
    motion, t = _frame_pose(w, 0.3)
    renderer = w.renderer()
    quiet = Effects()
    (r_cw_w, C_wc), = w.camera_poses(motion, [t])
    with_all = w.render(renderer, motion, t, None, effects=quiet)
    bare = w.render(renderer, motion, t, None, patches=[], effects=quiet)
    cam = w.camera_true()
    shown = 0
    for p in w.distractors:
        uv = cam.project((np.array([[p.centre_ne[0], p.centre_ne[1], 0.0]]) - r_cw_w) @ C_wc)[0]
        if not cam.in_image(uv[None], 3.0)[0]:
            continue
        u, v = (int(round(c)) for c in uv)
        diff = np.abs(with_all[v - 1:v + 2, u - 1:u + 2].astype(float) - bare[v - 1:v + 2, u - 1:u + 2]).max()
        assert diff > 20.0, p
        shown += 1
    assert shown >= 1  # this world's frame shows some
    # the ground is grass and soil (green against brown), unlike the plain olive default
    plain = Renderer.for_camera(cam).render(r_cw_w, C_wc, [], quiet)
    rows = slice(int(0.75 * w.height_px), w.height_px)

    def colour_spread(img):
        return (img[rows, :, 1].astype(float) - img[rows, :, 2]).std()

    assert colour_spread(bare) > 2.0 * colour_spread(plain)
    # the runway: grey (low chroma) at a point on its centre line ahead
    n, e = (250.0 * f for f in (math.cos(math.radians(w.heading_deg)), math.sin(math.radians(w.heading_deg))))
    uv = cam.project((np.array([[n, e, 0.0]]) - r_cw_w) @ C_wc)[0]
    if cam.in_image(uv[None], 3.0)[0]:
        px = bare[int(round(uv[1])), int(round(uv[0]))].astype(float)
        assert px.max() - px.min() < 15.0


def test_rolling_shutter_moves_patches_only():
    """The patches at the frame's own pose are the frame without rolling shutter, bit for bit;
    at other poses they move, and the ground does not."""
    w = nominal_world()
    motion, t = _frame_pose(w, 0.5)
    renderer = w.renderer()
    (r_cw_w, C_wc), = w.camera_poses(motion, [t])
    disc = [Patch((100.0, 0.0), (15.0,), (190.0, 70.0, 20.0))]
    a = renderer.render(r_cw_w, C_wc, disc)
    assert np.array_equal(a, renderer.render(r_cw_w, C_wc, disc, patch_poses=[(r_cw_w, C_wc)]))
    (r2, C2), = w.camera_poses(motion, [t + 0.03])
    b = renderer.render(r_cw_w, C_wc, disc, patch_poses=[(r2, C2)])
    assert not np.array_equal(a, b)
    bare = renderer.render(r_cw_w, C_wc, [])
    far = (np.abs(a.astype(int) - bare).max(2) == 0) & (np.abs(b.astype(int) - bare).max(2) == 0)
    assert far.mean() > 0.99  # only around the disc do they differ
    with pytest.raises(ValueError, match="patch_poses"):
        renderer.render(r_cw_w, C_wc, disc, patch_poses=[])


def test_world_camera_stream_uses_the_true_camera_and_the_faults():
    """Detections mode in a world: centroids through the true camera (not the nominal file the
    daemon has), stamped at the world's stamp times; an occluded landmark is null and not painted."""
    from sitl import camera_stream
    from sitl.clock import parse_fault

    w = draw_world(4)
    motion, t_td = w.approach()
    t_cap, t_stamp = w.frame_times(10.0, 0.5 * t_td)
    rows = camera_stream.world_detections(w, motion, t_cap[-3:], t_stamp[-3:], sigma_px=0.0)
    assert [t for t, _ in rows] == pytest.approx(list(t_stamp[-3:]))
    (r_cw_w, C_wc), = w.camera_poses(motion, [t_cap[-1]])
    P = np.array([lm.position_w for lm in w.landmarks])
    true_uv = w.camera_true().project((P - r_cw_w) @ C_wc)
    nominal_uv = w.camera_nominal().project((P - r_cw_w) @ C_wc)
    sent = np.array(rows[-1][1], dtype=float)
    assert np.abs(sent - true_uv).max() < 1.0  # the true projection, plus the disc's centroid offset
    assert np.abs(sent - nominal_uv).max() > 1.0
    occlude = [parse_fault("occlude=G@0")]
    rows = camera_stream.world_detections(w, motion, t_cap[-1:], t_stamp[-1:], faults=occlude)
    assert rows[0][1][1] is None and rows[0][1][0] is not None
    names = [tuple(p.bgr) for p in camera_stream.world_patches(w, 1.0, occlude)]
    assert tuple(w.landmarks[1].paint_bgr) not in names and tuple(w.landmarks[0].paint_bgr) in names


def test_campaign_availability_counts_slots_with_a_recent_vpe():
    from sitl.campaign import availability

    steady = np.arange(0.0, 10.0, 1.0 / 30.0)
    assert availability(steady, 0.0, 10.0) == pytest.approx(1.0)
    gap = steady[(steady < 4.0) | (steady >= 6.0)]
    assert availability(gap, 0.0, 10.0) == pytest.approx(0.82, abs=0.02)  # 2 s out, 0.2 s grace
    assert availability([], 0.0, 10.0) == 0.0
    assert availability(steady, None, 10.0) is None and availability(steady, 5.0, 4.0) is None
