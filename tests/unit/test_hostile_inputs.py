"""Issue 14's careless and hostile inputs that belong to no other test module: IMU.csv's numbers
(item 19), the landmark checks (item 18), the calibration's duplicate keys (item 15), images
that would decode larger than the camera (item 14)."""

import pytest

from companion import config, ins
from companion.errors import ConfigError, InputFileError


@pytest.mark.parametrize("field", ["-9_8", "1_000.0", "\u0661", "\uff19.8", "0x10", "1e", "--1", ""])
def test_imu_csv_reads_only_decimal_numbers(field):
    # item 19: float() read "-9_8" (a digit separator) as -98, and companion ins integrated it
    with pytest.raises(InputFileError, match=r"line 5, column 7 \(az\)"):
        ins.parse_imu_row(f"0.1,0,0,0,0,0,{field}", 5, "IMU.csv")


def test_imu_csv_still_reads_what_csv_writers_write():
    assert ins.parse_imu_row(" 0.1, 1e-3 ,NaN,inf,-Infinity,.5,5.", 2, "IMU.csv")[:2] == (0.1, 0.001)
    assert ins.parse_imu_row("1,2,3,4,5,6,-9.80665", 2, "IMU.csv") == (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, -9.80665)


LANDMARKS = """\
landmarks:
  R: {position_m: [100.0, -30.0, 0.0], diameter_m: 15.0, color: red}
  G: {position_m: [100.0, 30.0, 0.0], diameter_m: 15.0, color: green}
  B: {position_m: [200.0, 0.0, 0.0], diameter_m: 15.0, color: blue}
"""


@pytest.mark.parametrize("old, new, key", [
    # item 18: nearly collinear at 1e200 m: the cross product overflowed to NaN and NaN < 0.05 is false
    ("[100.0, -30.0, 0.0]", "[1.0e+200, 0.0, 0.0]", "landmarks.R.position_m[0]"),
    ("[200.0, 0.0, 0.0]", "[1.0e+30, 1.0, 0.0]", "landmarks.B.position_m[0]"),
    ("color: green", "color: red", "landmarks.G.color"),
    ("color: blue", "color: {h: [170, 10], s: [0, 255], v: [0, 255]}", "landmarks.B.color"),
    ("diameter_m: 15.0, color: red", "diameter_m: 1.0e+30, color: red", "landmarks.R.diameter_m"),
])
def test_landmark_maps_that_cannot_work_are_refused(tmp_path, old, new, key):
    path = tmp_path / "l.yaml"
    path.write_text(LANDMARKS.replace(old, new))
    with pytest.raises(ConfigError) as exc:
        config.load_landmarks(path)
    assert exc.value.key == key, str(exc.value)


def test_a_nearly_collinear_map_far_out_is_refused_not_overflowed(tmp_path):
    path = tmp_path / "l.yaml"
    path.write_text(LANDMARKS.replace("[100.0, -30.0, 0.0]", "[-99000.0, 0.0, 0.0]")
                    .replace("[100.0, 30.0, 0.0]", "[99000.0, 0.0, 0.0]")
                    .replace("[200.0, 0.0, 0.0]", "[0.0, 1.0, 0.0]"))
    with pytest.raises(ConfigError, match="collinear"):
        config.load_landmarks(path)
    path.write_text(LANDMARKS)
    assert config.load_landmarks(path).names == ("R", "G", "B")


@pytest.mark.parametrize("ext", ["json", "xml", "yaml"])
def test_a_calibration_key_given_twice_is_refused_in_every_format(tmp_path, ext):
    # item 15: the duplicate check read only plain YAML keys; FileStorage keeps the first silently
    p = tmp_path / f"c.{ext}"
    config.write_calibration(p, config.load_calibration(isolated=False))
    text = p.read_text()
    assert config.load_calibration(p, isolated=False).width_px == 1280  # as written: fine
    if ext == "json":
        text = text.replace('"image_width": 1280,', '"image_width": 640, "image_width": 1280,', 1)
    elif ext == "xml":
        text = text.replace("<image_width>1280</image_width>",
                            "<image_width>640</image_width>\n<image_width>1280</image_width>", 1)
    else:
        text = text.replace("image_width: 1280", "\"image_width\": 640\nimage_width: 1280", 1)
    p.write_text(text)
    with pytest.raises(ConfigError, match="given twice") as exc:
        config.load_calibration(p, isolated=False)
    assert exc.value.key == "image_width"


def test_an_xml_calibration_with_entities_is_refused(tmp_path):
    p = tmp_path / "c.xml"
    p.write_text('<?xml version="1.0"?>\n<!DOCTYPE x [<!ENTITY a "aaaa">]>\n<opencv_storage>'
                 "<image_width>&a;</image_width></opencv_storage>\n")
    with pytest.raises(ConfigError, match="ENTITY"):
        config.load_calibration(p, isolated=False)


def test_an_image_declaring_more_pixels_than_the_camera_is_not_decoded(tmp_path, monkeypatch):
    # item 14: a 1.1 MB PNG decoding to 20000 x 20000 took the daemon (a frames-folder frame) to
    # 1.23 GB, the sitl stream decoded before checking
    import cv2
    import numpy as np

    from companion import camera_sources as cs

    small = np.zeros((8, 12, 3), np.uint8)
    for ext in (".png", ".jpg", ".bmp"):
        ok, data = cv2.imencode(ext, small)
        assert cs.declared_size(data.tobytes()) == (12, 8), ext
    ok, png = cv2.imencode(".png", np.zeros((2000, 3000), np.uint8))  # compresses to a few kB
    (tmp_path / "big.png").write_bytes(png.tobytes())
    (tmp_path / "ok.png").write_bytes(cv2.imencode(".png", small)[1].tobytes())
    decoded = []
    real = cv2.imdecode
    monkeypatch.setattr(cv2, "imdecode", lambda *a: decoded.append(1) or real(*a))
    assert cs.read_image(tmp_path / "big.png", (12, 8)) is None and not decoded  # never decoded
    assert cs.read_image(tmp_path / "ok.png", (12, 8)).shape == (8, 12, 3)
    ok, jpeg = cv2.imencode(".jpg", np.zeros((2000, 3000, 3), np.uint8))
    decoded.clear()
    assert cs.decode(12, 8, cs.JPEG, jpeg.tobytes()) is None and not decoded
    assert cs.read_image(tmp_path, (12, 8)) is None  # a folder, not a frame


def test_companion_pose_does_not_decode_an_image_larger_than_the_camera(tmp_path, capsys, monkeypatch):
    # item 14: a 1.1 MB PNG decoding to 20000 x 20000 took companion pose to 2.4 GB
    import json

    import cv2
    import numpy as np

    from companion.__main__ import main

    ok, png = cv2.imencode(".png", np.zeros((4000, 5000), np.uint8))
    (tmp_path / "big.png").write_bytes(png.tobytes())
    monkeypatch.setattr(cv2, "imdecode", lambda *a: pytest.fail("decoded"))
    rc = main(["pose", "--image", str(tmp_path / "big.png"), "--calib", str(config.DEFAULT_CALIBRATION),
               "--landmarks", str(config.DEFAULT_LANDMARKS)])
    out = json.loads(capsys.readouterr().out)
    assert rc == 2 and "5000x4000 px" in out["error"], out
