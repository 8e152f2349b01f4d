"""Issue 14's careless and hostile inputs that belong to no other test module: IMU.csv's numbers
(item 19), the landmark checks (item 18), the calibration's duplicate keys (item 15), images
that would decode larger than the camera (item 14), ``companion analyze`` of a corrupt session
(item 10) or of one whose tlog is missing (item 12)."""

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


# -- companion analyze SESSION (items 10 and 12) ---------------------------------------------------

def _record_tiny_session(folder, duration_s=5.0):
    """A session as ``companion run`` records it, made in this process in ~2 s: the Recorder fed
    the calls of the scripted approach and the Session's outputs, the autopilot answering its
    TIMESYNC requests (5 s: about 30 VISION_POSITION_ESTIMATE sent at the end)."""
    import numpy as np
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from companion.logs.recording import Recorder, session_folder
    from companion.session import Session
    from tests.scripted import BOOT_US, approach_events, autopilot_packer, loopback_config

    t0_ns = 5_000_000_000
    service = config.load_service(loopback_config(folder, "udpin:127.0.0.1:1", 2))
    rec = Recorder(folder / "rec", service, 0, clock_ns=lambda: t0_ns)
    s = service.settings
    session = Session(s, reset_counter=0)
    ap, ground = autopilot_packer(), mavlink.MAVLink(None, srcSystem=255, srcComponent=190)

    def call(name, args, now_ns, t):
        rec.call(name, args, now_ns)
        if name == "on_bytes":
            rec.packet_in(args[0], now_ns)
        out = getattr(session, name)(*args, now_ns) or ()
        rec.events(session.events)
        session.events = []
        for data in out:
            rec.packet_out(data, now_ns)
            for m in ground.parse_buffer(data) or []:
                if m.get_type() == "TIMESYNC" and m.tc1 == 0:  # ours: the autopilot answers
                    reply = ap.timesync_encode(BOOT_US * 1000 + int(t * 1e9) + 100_000, m.ts1).pack(ap)
                    call("on_bytes", [reply], now_ns + 200_000, t)

    last = -1.0
    for t, kind, payload in approach_events(np.random.default_rng(1), s.camera, s.mount, s.landmark_map,
                                            duration_s=duration_s):
        now_ns = t0_ns + int(t * 1e9)
        if kind == "mavlink":
            call("on_bytes", [payload.pack(ap)], now_ns, t)
        else:
            call("on_detections", [payload[0], payload[1].tolist()], now_ns, t)
        if t - last >= 1.0:
            last = t
            call("tick_second", [], now_ns, t)
    rec.close()
    return session_folder(folder / "rec")


@pytest.fixture(scope="module")
def tiny_session(tmp_path_factory):
    return _record_tiny_session(tmp_path_factory.mktemp("tiny"))


def _analyze(capsys, folder, out):
    from companion.__main__ import main

    rc = main(["analyze", str(folder), "--out", str(out)])
    got = capsys.readouterr()
    return rc, got.out, got.err


def _copy(session, tmp_path, core_edit=None):
    import shutil

    copy = tmp_path / "session"
    shutil.copytree(session, copy)
    if core_edit is not None:
        core = copy / "core-0000.jsonl"
        core.write_bytes(core_edit(core.read_bytes()))
    return copy


def _header(edit):
    def core_edit(data):
        import json

        first, rest = data.split(b"\n", 1)
        record = json.loads(first)
        edit(record["h"])
        return json.dumps(record).encode() + b"\n" + rest
    return core_edit


def _first_call(n):
    def core_edit(data):
        lines = data.splitlines(keepends=True)
        k = next(i for i, line in enumerate(lines) if line.startswith(b'{"c"'))
        lines[k] = b'{"c": "tick_second", "n": ' + n + b', "a": []}\n'
        return b"".join(lines)
    return core_edit


@pytest.mark.parametrize("edit, needle", [
    (_header(lambda h: h.pop("reset_counter")), "header reset_counter"),
    (_header(lambda h: h.update(reset_counter="x")), "header reset_counter"),
    (_header(lambda h: h.pop("config")), "header config"),
    (_header(lambda h: h.update(config=5)), "header config"),
    (_header(lambda h: h.update(session_args=[1])), "header session_args"),
    (_header(lambda h: h.update(session_args={"solve": 1})), "header session_args"),
    (_first_call(b"Infinity"), "core record 1 after the header: a malformed call"),
    (_first_call(b"1e400"), "core record 1 after the header: a malformed call"),
    (_first_call(b"true"), "core record 1 after the header: a malformed call"),
    (_first_call(b"[" * 100_000), "corrupt record (nested deeper than a record)"),
    (None, "truth.csv: byte 128: not UTF-8 text"),
], ids=["no_reset_counter", "reset_counter_x", "no_config", "config_5", "session_args_list",
        "session_args_key", "n_infinity", "n_1e400", "n_true", "nested", "binary_truth"])
def test_analyze_of_a_corrupt_session_is_one_line_naming_the_file_exit_2(tiny_session, tmp_path, capsys,
                                                                         edit, needle):
    # item 10: tracebacks (a binary truth.csv: UnicodeDecodeError) and exit 1; the header and
    # record checks are the replay's (replay.read_core, replay.call_time_args)
    copy = _copy(tiny_session, tmp_path, edit)
    if edit is None:
        (copy / "truth.csv").write_bytes(bytes(range(256)) * 4)
    rc, out, err = _analyze(capsys, copy, tmp_path / "out")
    assert rc == 2 and needle in err and "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1 and str(copy) in err, err
    assert not (tmp_path / "out" / "report.md").exists()


@pytest.mark.parametrize("how", ["missing", "empty"])
def test_analyze_of_a_session_whose_tlog_is_lost_says_so_exit_3(tiny_session, tmp_path, capsys, how):
    # item 12: exit 0, "sent: 0 VISION_POSITION_ESTIMATE", though the core log's replay sends them
    import json

    from companion.logs import replay

    sent = [t for t, _ in replay.nav_messages(replay.recorded_packets(tiny_session))]
    assert sent.count("VISION_POSITION_ESTIMATE") > 10  # as recorded, the tlog holds what was sent
    copy = _copy(tiny_session, tmp_path)
    tlog = copy / "session-0000.tlog"
    if how == "missing":
        tlog.unlink()
    else:
        tlog.write_bytes(b"")
    rc, out, err = _analyze(capsys, copy, tmp_path / "out")
    problem = "no session-0000.tlog" if how == "missing" else "session-0000.tlog is empty"
    assert rc == 3 and "the tlog is missing or cut" in err and problem in err, out + err
    assert "Traceback" not in err
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())  # what it could, written
    assert problem in summary["truncated"]["problem"] and summary["events_identical"]
    assert (tmp_path / "out" / "report.md").exists() and (tmp_path / "out" / "nav.png").exists()
