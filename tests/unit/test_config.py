"""companion.config: landmark map, mount, prior (YAML) and the OpenCV calibration (FileStorage)."""

import hashlib
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from companion import config
from companion.errors import ConfigError
from companion.photogrammetry.camera import Camera

GOOD_MAP = """\
landmarks:
  R: {position_m: [100.0, -30.0, 0.0], diameter_m: 15.0, color: red}
  G: {position_m: [100.0, 30.0, 0.0], diameter_m: 15.0, color: green}
  B: {position_m: [200.0, 0.0, 0.0], diameter_m: 15.0, color: {h: [100, 130], s: [90, 255], v: [40, 255]}}
"""


def write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_defaults_load():
    lm = config.load_landmarks()
    assert lm.names == ("R", "G", "B") and lm.positions_w.shape == (3, 3)
    m = config.load_mount()
    assert m.rpy_deg == (0.0, -2.0, 0.0) and np.allclose(m.r_cb_b, [0.5, 0.0, 0.1])
    cam = config.load_calibration(isolated=False)
    assert (cam.width_px, cam.height_px) == (1280, 720)
    # 40 deg horizontal field of view
    assert math.degrees(2 * math.atan(640 / cam.K[0, 0])) == pytest.approx(40.0)


def test_landmarks_good_and_hsv(tmp_path):
    lm = config.load_landmarks(write(tmp_path, "l.yaml", GOOD_MAP))
    assert lm.landmarks[2].color.h == (100, 130)


@pytest.mark.parametrize("old, new, key", [
    ("  B: {position_m: [200.0, 0.0, 0.0], diameter_m: 15.0, color: {h: [100, 130], s: [90, 255], "
     "v: [40, 255]}}\n", "", "landmarks.B"),
    ("diameter_m: 15.0, color: red", "diameter_m: 0.0, color: red", "landmarks.R.diameter_m"),
    ("color: green", "color: purple", "landmarks.G.color"),
    ("h: [100, 130]", "h: [100, 190]", "landmarks.B.color.h"),
    ("s: [90, 255]", "s: [200, 90]", "landmarks.B.color.s"),
    ("[100.0, 30.0, 0.0]", "[100.0, 30.0]", "landmarks.G.position_m"),
    ("[100.0, 30.0, 0.0]", "[100.0, -20.0, 0.0]", "landmarks.G"),  # overlaps R
    ("[200.0, 0.0, 0.0]", "[100.0, 90.0, 0.0]", "landmarks"),  # collinear
    ("diameter_m: 15.0, color: red", "diameter_m: 15.0, colour: red", "landmarks.R.colour"),
    ("diameter_m: 15.0, color: red", "diameter_m: '15', color: red", "landmarks.R.diameter_m"),
])
def test_landmarks_refused_with_the_key(tmp_path, old, new, key):
    assert old in GOOD_MAP
    with pytest.raises(ConfigError) as exc:
        config.load_landmarks(write(tmp_path, "l.yaml", GOOD_MAP.replace(old, new)))
    assert exc.value.key == key and "l.yaml" in str(exc.value)


def test_landmarks_whole_file_problems(tmp_path):
    for text in ("landmarks: [1, 2\n", "- 1\n", ""):
        with pytest.raises(ConfigError) as exc:
            config.load_landmarks(write(tmp_path, "l.yaml", text))
        assert exc.value.key is None
    with pytest.raises(ConfigError) as exc:
        config.load_landmarks(write(tmp_path, "l.yaml", GOOD_MAP + "  R: {}\n"))
    assert exc.value.key == "landmarks.R" and "twice" in str(exc.value)
    with pytest.raises(ConfigError):
        config.load_landmarks(tmp_path / "absent.yaml")


def test_mount(tmp_path):
    assert config.load_mount(write(tmp_path, "m.yaml", "rpy_deg: [0, -5, 0]\n")).rpy_deg == (0, -5, 0)
    for text, key in (("rpy_deg: [0, -5]\n", "rpy_deg"), ("rpy_deg: [0, 95, 0]\n", "rpy_deg[1]"),
                      ("r_cb_b_m: [0, 0, .inf]\n", "r_cb_b_m[2]"), ("tilt: 3\n", "tilt")):
        with pytest.raises(ConfigError) as exc:
            config.load_mount(write(tmp_path, "m.yaml", text))
        assert exc.value.key == key


def test_prior(tmp_path):
    text = "x_m: -500\ny_m: 2\nz_m: -44\nroll_deg: 1\npitch_deg: -3\nyaw_deg: 0\n"
    p = config.load_prior(write(tmp_path, "p.yaml", text))
    assert p.sigma_pos == 30.0 and p.sigma_att == pytest.approx(math.radians(5.0))
    with pytest.raises(ConfigError) as exc:
        config.load_prior(write(tmp_path, "p.yaml", text.replace("z_m: -44\n", "")))
    assert exc.value.key == "z_m"
    with pytest.raises(ConfigError) as exc:
        config.load_prior(write(tmp_path, "p.yaml", text + "sigma_pos_m: -1\n"))
    assert exc.value.key == "sigma_pos_m"


# -- calibration -----------------------------------------------------------------------------------

def opencv_written(tmp_path, **override):
    """A calibration file written by cv2.FileStorage itself, as OpenCV's tools write it."""
    path = tmp_path / "cam.yaml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    vals = {"image_width": 1280, "image_height": 720,
            "camera_matrix": np.array([[1000.0, 0, 640], [0, 1001.0, 360], [0, 0, 1]]),
            "distortion_coefficients": np.array([[-0.1, 0.02, 0.001, 0.0, 0.0]])}
    vals.update(override)
    for k, v in vals.items():
        if v is not None:
            fs.write(k, v)
    fs.release()
    return path


def test_calibration_written_by_filestorage_loads_both_ways(tmp_path):
    path = opencv_written(tmp_path)
    for isolated in (True, False):
        cam = config.load_calibration(path, isolated=isolated)
        assert cam.K[1, 1] == 1001.0 and cam.dist[0] == -0.1 and cam.height_px == 720
    # and our writer round-trips
    config.write_calibration(tmp_path / "b.yaml", cam)
    back = config.load_calibration(tmp_path / "b.yaml", isolated=False)
    assert np.array_equal(back.K, cam.K) and np.array_equal(back.dist, cam.dist)


def test_calibration_with_the_digest_of_parsed_bytes_is_parsed_in_process(tmp_path, monkeypatch):
    path = opencv_written(tmp_path)
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    children = []
    real_run = config.subprocess.run
    monkeypatch.setattr(config.subprocess, "run", lambda *a, **k: children.append(a) or real_run(*a, **k))
    assert config.load_calibration(path, parsed_sha256=digest).K[1, 1] == 1001.0
    assert children == []
    # one byte changed: not the bytes parsed before, so the child reads it
    path.write_bytes(path.read_bytes().replace(b"1001.", b"1002."))
    assert config.load_calibration(path, parsed_sha256=digest).K[1, 1] == 1002.0
    assert len(children) == 1


@pytest.mark.parametrize("override, key", [
    ({"camera_matrix": None}, "camera_matrix"),
    ({"distortion_coefficients": np.zeros((1, 3))}, "distortion_coefficients"),
    ({"camera_matrix": np.eye(2)}, "camera_matrix"),
    ({"camera_matrix": np.array([[-5.0, 0, 640], [0, 1000, 360], [0, 0, 1]])}, "camera_matrix"),
    ({"camera_matrix": np.array([[1000.0, 0, 2000], [0, 1000, 360], [0, 0, 1]])}, "camera_matrix"),
    ({"image_width": 12.5}, "image_width"),
    ({"image_height": "tall"}, "image_height"),
    ({"image_width": np.eye(3)}, "image_width"),
])
def test_calibration_refused_with_the_key(tmp_path, override, key):
    with pytest.raises(ConfigError) as exc:
        config.load_calibration(opencv_written(tmp_path, **override), isolated=False)
    assert exc.value.key == key and "cam.yaml" in str(exc.value)


def test_malformed_calibration_text(tmp_path):
    good = opencv_written(tmp_path).read_text()
    cases = [
        (good.replace("rows: 3", "rows: 4", 1), "camera_matrix"),  # data count mismatch
        (good.replace("dt: d", "dt: q", 1), "camera_matrix"),  # bad element type
        (good + "image_width: 640\n", "image_width"),  # FileStorage keeps the first silently
        ("%YAML:1.0\n---\n[[[[{{{", None),  # FileStorage raises SystemError
        ("camera_matrix: 5\n", None),  # PyYAML-style file: no %YAML:1.0 header
        ("\x00\x01binary", None),
    ]
    for text, key in cases:
        p = write(tmp_path, "bad.yaml", text)
        with pytest.raises(ConfigError) as exc:
            config.load_calibration(p, isolated=False)
        assert exc.value.key == key, (text[:40], str(exc.value))
    # a crash of the parser in the child is a ConfigError, not a dead process
    p = write(tmp_path, "bad.yaml", good)
    orig = config._CHILD
    try:
        config._CHILD = "import os\nos.abort()\n"
        with pytest.raises(ConfigError, match="crashed"):
            config.load_calibration(p)
    finally:
        config._CHILD = orig


def test_calibration_too_large_or_missing(tmp_path):
    big = write(tmp_path, "big.yaml", "%YAML:1.0\n" + "#" * (2 << 20))
    with pytest.raises(ConfigError, match="too large"):
        config.load_calibration(big, isolated=False)
    with pytest.raises(ConfigError, match="cannot read"):
        config.load_calibration(tmp_path / "absent.yaml", isolated=False)


def test_camera_type_is_ours():
    assert isinstance(config.load_calibration(isolated=False), Camera)


SERVICE = """\
mavlink: {connection: "udpin:127.0.0.1:14550"}
touchdown: {lat_deg: 55.0, lon_deg: 37.0, h_m: 150.0}
"""


def test_service_new_keys_defaults_and_relative_paths(tmp_path):
    s = config.load_service(write(tmp_path, "c.yaml", SERVICE))
    assert s.status_socket == Path(config.DEFAULT_STATUS_SOCKET) and s.settings.baro_aiding
    s = config.load_service(write(tmp_path, "c.yaml", SERVICE + "service: {status_socket: run/s.sock}\n"
                                  "filter: {baro_aiding: false}\n"))
    assert s.status_socket == (tmp_path / "run" / "s.sock").resolve() and not s.settings.baro_aiding
    s = config.load_service(write(tmp_path, "c.yaml", SERVICE.replace("udpin:127.0.0.1:14550",
                                                                      "/dev/ttyAMA0,921600")))
    assert (s.connection.kind, s.connection.device, s.connection.baud) == ("serial", "/dev/ttyAMA0", 921600)


@pytest.mark.parametrize("extra, key", [
    ("service: {status_socket: 5}\n", "service.status_socket"),
    ("service: {status_socket: ''}\n", "service.status_socket"),
    (f"service: {{status_socket: /{'x' * 120}.sock}}\n", "service.status_socket"),
    ("filter: {baro_aiding: 1}\n", "filter.baro_aiding"),
    ("service: {status_sock: a}\n", "service.status_sock"),
    ("output: {messages: [VISION_POSITION_ESTIMATE, GPS_RAW_INT]}\n", "output.messages"),
    ("output: {messages: []}\n", "output.messages"),
    ("output: {mode: raw}\n", "output.mode"),
    ("output: {decision_height_m: -1}\n", "output.decision_height_m"),
    ("camera: {source: 'frames:no-such-folder'}\n", "camera.source"),
    ("camera: {source: 'sitl:localhost:0'}\n", "camera.source"),
    ("camera: {latency_s: -0.1}\n", "camera.latency_s"),
    ("recording: {dir: 3}\n", "recording.dir"),
    ("recording: {dir: rec, max_part_mb: 0}\n", "recording.max_part_mb"),
    ("recording: {dir: rec, frames_every: 2.5}\n", "recording.frames_every"),
    ("recording: {folder: rec}\n", "recording.folder"),
])
def test_service_new_keys_refused_with_the_key(tmp_path, extra, key):
    with pytest.raises(ConfigError) as exc:
        config.load_service(write(tmp_path, "c.yaml", SERVICE + extra))
    assert exc.value.key == key and "c.yaml" in str(exc.value)


def test_service_outputs_recording_signing_and_camera_source(tmp_path):
    key = tmp_path / "k.key"
    key.write_text("a" * 64 + "\n")
    key.chmod(0o600)
    (tmp_path / "frames").mkdir()
    (tmp_path / "frames" / "frames.csv").write_text("time_usec,file\n")
    s = config.load_service(write(tmp_path, "c.yaml", SERVICE.replace(
        "mavlink: {", "mavlink: {signing_key: k.key, ") + "output: {mode: camera, messages: [ODOMETRY]}\n"
        "camera: {source: frames:frames}\nrecording: {dir: rec, frames_every: 3}\n"))
    assert s.settings.signing_key == bytes.fromhex("a" * 64)
    assert (s.settings.output_mode, s.settings.messages) == ("camera", ("ODOMETRY",))
    assert s.camera_source == "frames:frames"
    assert s.recording == config.Recording((tmp_path / "rec").resolve(), 64.0, 2048.0, 3)
    key.chmod(0o644)  # a secret others can read is refused, naming the config key and the key file
    with pytest.raises(ConfigError) as exc:
        config.load_service(tmp_path / "c.yaml")
    assert exc.value.key == "mavlink.signing_key" and "k.key" in str(exc.value)
    key.unlink()
    with pytest.raises(ConfigError, match="cannot be read") as exc:
        config.load_service(tmp_path / "c.yaml")
    assert exc.value.key == "mavlink.signing_key"


def test_service_serial_baud_must_be_a_standard_speed(tmp_path):
    with pytest.raises(ConfigError) as exc:
        config.load_service(write(tmp_path, "c.yaml", SERVICE.replace("udpin:127.0.0.1:14550",
                                                                      "/dev/ttyAMA0,123456")))
    assert exc.value.key == "mavlink.connection" and "123456 baud" in str(exc.value)


@pytest.fixture
def fast_calibration(monkeypatch):
    """The calibration parsed in this process (the child process costs ~0.3 s a load)."""
    load = config.load_calibration
    monkeypatch.setattr(config, "load_calibration", lambda path, **kw: load(path, isolated=False))


def _service_with(tmp_path, section, key, value):
    import yaml

    data = yaml.safe_load(SERVICE)
    data.setdefault(section, {})[key] = value
    if section == "recording" and key != "dir":
        data["recording"]["dir"] = "rec"
    return write(tmp_path, "c.yaml", yaml.safe_dump(data))


@pytest.mark.parametrize("section, key",
                         [(s, k) for s, keys in config._SERVICE_SECTIONS.items() for k in keys])
@pytest.mark.parametrize("value", [1e300, -1e300])
def test_every_key_of_the_service_config_refuses_an_absurd_number_by_name(tmp_path, fast_calibration, section,
                                                                         key, value):
    # issue 14 item 8: output.pos_sd_limit_m 1e200, imu.gyro_noise_dph_rthz 1e308, touchdown.h_m
    # -1e7 passed check-config, then raised at every IMU sample
    with pytest.raises(ConfigError) as exc:
        config.load_service(_service_with(tmp_path, section, key, value))
    assert exc.value.key.startswith(f"{section}.{key}"), (exc.value.key, str(exc.value))


@pytest.mark.parametrize("section, key, value", [
    ("mavlink", "imu_rate_hz", 1e-300), ("output", "rate_hz", 1e-300), ("service", "log_interval_s", 1e-9),
    ("output", "coast_limit_s", 1e-300), ("output", "pos_sd_limit_m", 1e-300), ("touchdown", "h_m", -1e7),
    ("imu", "accel_noise_mps2_rthz", 1e-300), ("output", "rate_hz", 400.0),
])
def test_tiny_and_out_of_range_numbers_are_refused_with_their_range(tmp_path, fast_calibration, section, key,
                                                                    value):
    with pytest.raises(ConfigError) as exc:
        config.load_service(_service_with(tmp_path, section, key, value))
    assert exc.value.key == f"{section}.{key}" and "within" in str(exc.value), str(exc.value)


def test_the_output_rate_may_not_exceed_the_imu_rate(tmp_path, fast_calibration):
    path = write(tmp_path, "c.yaml", SERVICE.replace("mavlink: {", "mavlink: {imu_rate_hz: 50, ")
                 + "output: {rate_hz: 100}\n")
    with pytest.raises(ConfigError, match="mavlink.imu_rate_hz") as exc:
        config.load_service(path)
    assert exc.value.key == "output.rate_hz"


def test_every_numeric_key_has_a_range():
    # the keys read by number() through _positive / _non_negative / _whole: each in RANGES (keys
    # read with _bounded name their range where they are read)
    import inspect

    source = inspect.getsource(config.load_service)
    for section, keys in config._SERVICE_SECTIONS.items():
        for key in keys:
            if any(f'{h}({section[:3]}, "{key}"' in source or f'{h}({section}, "{key}"' in source
                   for h in ("_positive", "_non_negative", "_whole")):
                assert f"{section}.{key}" in config.RANGES, f"{section}.{key}"


# -- issue 14 items 7, 16: every file we read is a bounded regular file, YAML without aliases -----

ALIAS_BOMB = "a0: &a0 [x, x, x, x, x, x, x, x, x]\n" + "".join(
    f"a{k}: &a{k} [{', '.join([f'*a{k - 1}'] * 9)}]\n" for k in range(1, 12))


@pytest.mark.parametrize("name", ["config", "landmarks", "mount", "prior", "init"])
def test_a_yaml_alias_bomb_is_refused_at_once(tmp_path, name):
    # 12 levels of 9 aliases: ~8 h in the duplicate-key walk before (issue 14 item 7)
    import time

    from companion import ins

    path = write(tmp_path, "bomb.yaml", ALIAS_BOMB)
    load = {"config": config.load_service, "landmarks": config.load_landmarks, "mount": config.load_mount,
            "prior": config.load_prior, "init": lambda p: ins.read_init(p, increments=False)}[name]
    t0 = time.perf_counter()
    with pytest.raises(ConfigError, match="aliases"):
        load(path)
    assert time.perf_counter() - t0 < 5.0  # (a few ms; a loaded machine is slower)


def test_one_anchor_is_refused_naming_its_line(tmp_path):
    with pytest.raises(ConfigError, match=r"line 3, column 6"):
        config.load_service(write(tmp_path, "c.yaml", SERVICE + "imu: &i {gyro_noise_dph_rthz: 10.0}\n"))


@pytest.mark.parametrize("name", ["config", "landmarks", "init", "calibration", "signing_key"])
def test_a_fifo_or_a_device_is_refused_not_waited_on(tmp_path, name):
    # issue 14 item 16: a FIFO hung check-config for ever; /dev/zero as the config: MemoryError
    import os

    from companion import ins, mavlink_io

    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    load = {"config": config.load_service, "landmarks": config.load_landmarks,
            "init": lambda p: ins.read_init(p, increments=False),
            "calibration": lambda p: config.load_calibration(p, isolated=False),
            "signing_key": mavlink_io.load_signing_key}[name]
    for path in (fifo, "/dev/zero"):
        with pytest.raises(ConfigError, match="regular file"):
            load(path)


def test_a_settings_file_over_its_size_cap_is_refused(tmp_path):
    path = write(tmp_path, "c.yaml", SERVICE + "#" * (config.MAX_YAML_BYTES + 1))
    with pytest.raises(ConfigError, match="too large"):
        config.load_service(path)


@pytest.mark.parametrize("line, key", [
    ("h_m: 1.0e+308", "h_m"), ("h_m: -1.0e+7", "h_m"), ("v_ned_mps: [1.0e+300, 0, 0]", "v_ned_mps[0]"),
    ("lon_deg: 1000.0", "lon_deg"), ("rpy_deg: [0, 100.0, 0]", "rpy_deg[1]"),
])
def test_init_yaml_numbers_have_physical_ranges(line, key):
    # issue 14 item 8: h_m 1e308 or v_ned_mps [1e300, 0, 0] gave a NaN NAV.csv with exit 0
    from companion import ins

    good = {"lat_deg": "lat_deg: 55.0", "lon_deg": "lon_deg: 37.0", "h_m": "h_m: 150.0",
            "v_ned_mps": "v_ned_mps: [0, 0, 0]", "rpy_deg": "rpy_deg: [0, 0, 0]"}
    good[line.split(":")[0]] = line
    with pytest.raises(ConfigError) as exc:
        ins.parse_init("\n".join(good.values()), "INIT.yaml", increments=False)
    assert exc.value.key == key and "within" in str(exc.value)
