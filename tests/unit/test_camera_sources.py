"""Camera sources: the source strings, the sitl frame stream's framing, frames.csv, and the
detector's record for the Session."""

import struct

import cv2
import numpy as np
import pytest

from companion import camera_sources as cs
from companion import config
from companion.photogrammetry.camera import camera_pose_from_body
from companion.photogrammetry.pose import Prior
from sitl.camera_model import Renderer, landmark_patches


def test_source_strings(tmp_path):
    assert cs.parse_source("sitl:127.0.0.1:5600") == cs.Source("sitl", host="127.0.0.1", port=5600)
    assert cs.parse_source("/dev/null").target == "/dev/null"  # a device that exists (no camera here)
    assert cs.parse_source("0") == cs.Source("capture", target=0)  # a device index, as OpenCV takes it
    assert cs.parse_source("rtsp://10.0.0.2/live").kind == "capture"
    (tmp_path / "frames.csv").write_text("time_usec,file\n")
    assert cs.parse_source(str(tmp_path)) == cs.Source("folder", folder=tmp_path.resolve())
    assert cs.parse_source("frames:" + tmp_path.name, tmp_path.parent).kind == "folder"
    with pytest.raises(ValueError, match="frames.csv"):
        cs.parse_source("frames:" + str(tmp_path / "nothing"))
    with pytest.raises(ValueError, match="port"):
        cs.parse_source("sitl:localhost:70000")


def frame(time_usec, payload, width=4, height=2, encoding=cs.RAW_BGR8):
    return cs.HEADER.pack(cs.MAGIC, time_usec, len(payload), width, height, encoding) + payload


def test_the_stream_parser_reassembles_frames_split_anywhere():
    raw = bytes(range(24))  # 4 x 2 BGR
    stream = frame(10, raw) + frame(-5, raw) + frame(2**40, raw)
    parser = cs.StreamParser()
    got = []
    for k in range(0, len(stream), 7):  # 7-byte reads: headers and payloads split across them
        got += parser.feed(stream[k:k + 7])
    assert [f[0] for f in got] == [10, -5, 2**40]
    image = cs.decode(*got[0][1:])
    assert image.shape == (2, 4, 3) and image.tobytes() == raw
    assert cs.decode(4, 2, cs.RAW_BGR8, raw[:-1]) is None  # a short payload is not an image


def test_a_broken_stream_is_an_error_not_a_frame():
    with pytest.raises(ValueError, match="magic"):
        cs.StreamParser().feed(b"XXXX" + bytes(20))
    with pytest.raises(ValueError, match="length"):
        cs.StreamParser().feed(cs.HEADER.pack(cs.MAGIC, 0, cs.MAX_FRAME_BYTES + 1, 1, 1, 0))
    with pytest.raises(ValueError, match="encoding"):
        cs.StreamParser().feed(cs.HEADER.pack(cs.MAGIC, 0, 3, 1, 1, 7))
    assert cs.HEADER.size == 24 and struct.calcsize("<4sqIHHB3x") == 24


def test_frames_csv(tmp_path):
    (tmp_path / "frames.csv").write_text("time_usec,file\n300,c.png\n100,a.png\n")
    assert cs.read_frames_csv(tmp_path) == [(100, tmp_path / "a.png"), (300, tmp_path / "c.png")]
    (tmp_path / "frames.csv").write_text("time_usec,file\n100,a.png\nsoon,b.png\n")
    with pytest.raises(ValueError, match="line 3"):
        cs.read_frames_csv(tmp_path)
    (tmp_path / "frames.csv").write_text("t,file\n")
    with pytest.raises(ValueError, match="line 1"):
        cs.read_frames_csv(tmp_path)


def test_the_detector_record_of_a_rendered_frame_and_of_a_bad_one():
    cam = config.load_calibration(isolated=False)
    lm, mount = config.load_landmarks(), config.load_mount()
    patches = landmark_patches(lm.positions_w, [x.diameter_m for x in lm.landmarks], ("red", "green", "blue"))
    # 300 m out on a 5 deg glide, level, heading north along the landmark line
    r_bw_w = np.array([-300.0, 0.0, -300.0 * np.tan(np.radians(5.0))])
    C_wb = np.eye(3)
    r_cw_w, C_wc = camera_pose_from_body(r_bw_w, C_wb, mount)
    image = Renderer.for_camera(cam).render(r_cw_w, C_wc, patches)
    ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 90])
    decoded = cs.decode(image.shape[1], image.shape[0], cs.JPEG, jpeg.tobytes())
    record = cs.detect_frame(decoded, Prior(r_bw_w, C_wb, sigma_pos=5.0, sigma_att=0.02), cam, mount, lm)
    assert record["reason"] == "accepted", record
    expected = cam.project((lm.positions_w - r_cw_w) @ C_wc)
    # the JPEG'd detections within 1 px of the projected centres at 300 m (the perspective
    # centroid offset is a fraction of a pixel here; the detector's sigma is its own claim)
    assert np.abs(np.array(record["uv_px"]) - expected).max() < 1.0
    assert all(len(s) == 2 and min(s) > 0 for s in record["sigma_px"])
    assert cs.detect_frame(None, None, cam, mount, lm) == {"reason": "bad_image", "uv_px": None,
                                                            "sigma_px": None}


# -- issue 14 item 6: a source that cannot give frames is said, at check-config or at run time ----

@pytest.mark.parametrize("text, match", [
    ("frmaes:x", "unknown source kind 'frmaes:'"),
    ("rstp://10.0.0.2/live", "unknown URL scheme 'rstp'"),
    ("/nonexistent/frames", "No such file"),
    ("missing.mp4", "No such file"),
])
def test_a_source_that_cannot_exist_is_refused(tmp_path, text, match):
    with pytest.raises(ValueError, match=match):
        cs.parse_source(text, tmp_path)


def test_sources_that_may_work_are_taken(tmp_path):
    (tmp_path / "video.mp4").write_bytes(b"")
    assert cs.parse_source("video.mp4", tmp_path).target == "video.mp4"
    assert cs.parse_source("/dev/null").target == "/dev/null"  # a character device
    assert cs.parse_source("rtsp://10.0.0.2/live").kind == "capture"
    assert cs.parse_source("videotestsrc ! videoconvert ! appsink").kind == "capture"


def test_check_config_refuses_a_missing_device_index(tmp_path, monkeypatch):
    import os
    import sys

    from companion.errors import ConfigError

    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.setattr(os.path, "exists", lambda p: p != "/dev/video7")
    path = tmp_path / "c.yaml"
    path.write_text('mavlink: {connection: "udpin:127.0.0.1:14550"}\n'
                    "touchdown: {lat_deg: 55.0, lon_deg: 37.0, h_m: 150.0}\ncamera: {source: '7'}\n")
    with pytest.raises(ConfigError, match="/dev/video7") as exc:
        config.load_service(path)
    assert exc.value.key == "camera.source"


def test_a_source_that_does_not_open_is_said_counted_and_makes_check_not_ready(tmp_path, caplog):
    # a regular file OpenCV cannot open (issue 14: CaptureReader.error was never read: `companion
    # run` said nothing)
    import asyncio

    from companion import daemon
    from sitl.landing import free_port
    from tests.scripted import loopback_config

    (tmp_path / "notes.avi").write_text("not a video\n")
    cfg = loopback_config(tmp_path, f"udpin:127.0.0.1:{free_port()}", free_port())
    cfg.write_text(cfg.read_text().replace("camera: {", "camera: {source: notes.avi, "))
    ready, reasons, _, status = asyncio.run(daemon.check(config.load_service(cfg), 1.5))
    assert not ready and "camera_source_error" in reasons
    assert "cannot open 'notes.avi'" in status["daemon"]["camera_error"]
    assert status["daemon"]["counters"]["camera_source_errors"] == 1
    assert caplog.text.count("cannot open 'notes.avi'") == 1
