"""Recording and replay: `companion run` records a session against the scripted autopilot and
camera over real sockets; `companion replay --check` feeds it through the same core offline and
finds every navigation output identical; a changed output, a cut log and a corrupt one are
told apart."""

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion import config
from companion.logs import recording, replay
from sitl.landing import free_port
from tests.scripted import LoopbackAutopilot, approach_events, loopback_config

FLIGHT_S = 12.0


def companion(*args):
    return subprocess.run([sys.executable, "-m", "companion", *map(str, args)], capture_output=True,
                          text=True, timeout=120)


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("replay")
    mav_port, det_port = free_port(), free_port()
    cfg = loopback_config(tmp, f"udpin:127.0.0.1:{mav_port}", det_port,
                          "output: {rate_hz: 30, frame: ekf_origin}\n"
                          "service: {state_dir: state, log_interval_s: 1.0, status_socket: status.sock}\n"
                          "recording: {dir: rec, max_part_mb: 0.2}")
    proc = subprocess.Popen([sys.executable, "-m", "companion", "run", "--config", str(cfg)],
                            stderr=subprocess.PIPE, text=True)
    link = LoopbackAutopilot(mav_port, det_port)
    settings = config.load_service(cfg).settings
    time.sleep(1.0)
    events = approach_events(np.random.default_rng(11), settings.camera, settings.mount,
                             settings.landmark_map, duration_s=FLIGHT_S)
    link.fly(events, hooks=[(6.0, lambda: link.sock.sendto(b"\xfd\x05garbage", link.mav))])
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=20)
    link.close()
    assert proc.returncode == 0, stderr[-2000:]
    sent = [m for _, m in link.received if m.get_type() == "VISION_POSITION_ESTIMATE"]
    return {"root": tmp / "rec", "stderr": stderr, "vpe_sent": len(sent)}


def test_the_session_is_recorded_in_rotated_parts(session):
    folder = recording.session_folder(session["root"])
    cores = sorted(folder.glob("core-*.jsonl"))
    tlogs = sorted(folder.glob("session-*.tlog"))
    # 12 s of 200 Hz IMU in base64 JSON is ~0.45 MB (a 200-byte line each): the 0.2 MB parts rotate
    assert len(cores) >= 2 and tlogs, (cores, tlogs)
    header = json.loads(cores[0].read_text().splitlines()[0])["h"]
    assert header["format"] == recording.FORMAT and header["reset_counter"] == 0
    assert f"reset_counter 0, recording to {folder}" in session["stderr"]  # said at start-up
    # the config copy loads on its own (replay needs nothing outside the session folder): with
    # the calibration and landmarks the run used (the shipped defaults here), the calibration
    # with the digest that lets replay parse it in its own process
    assert config.load_service(folder / header["config"]).recording is None
    assert header["calibration_sha256"] == recording.file_sha256(folder / "config" / "calibration.yaml")
    assert (folder / "config" / "landmarks.yaml").read_bytes() == config.DEFAULT_LANDMARKS.read_bytes()
    # the tlog is a MAVLink telemetry log pymavlink reads: our VPE among the autopilot's IMU
    from pymavlink import mavutil

    kinds = set()
    for path in tlogs:
        log = mavutil.mavlink_connection(str(path))
        while (msg := log.recv_match()) is not None:
            kinds.add(msg.get_type())
    assert {"HIGHRES_IMU", "HEARTBEAT", "VISION_POSITION_ESTIMATE", "TIMESYNC"} <= kinds
    events = [json.loads(line)["e"] for path in cores for line in path.read_text().splitlines()
              if line.startswith('{"e"')]
    assert any(e["event"] == "fix" and e["reason"] == "accepted" and e["nis"] is not None for e in events)
    assert any(e["event"] == "phase" and e["new"] == "fusing" for e in events)


def test_replay_check_finds_every_navigation_output_identical(session, tmp_path):
    out = tmp_path / "replayed.tlog"
    r = companion("replay", session["root"], "--check", "--out", out)
    assert r.returncode == 0, r.stdout + r.stderr
    compared = int(r.stdout.split("--check: ")[1].split()[0])
    # every VPE the autopilot got (and the VSE beside each) was compared
    assert compared >= 2 * session["vpe_sent"] > 200, r.stdout
    assert " 0 differ" in r.stdout
    packets = replay.read_tlog(out)
    assert len(replay.nav_messages(packets)) == compared


def test_the_prefetching_child_gives_the_replay_that_solving_in_process_gives(session, monkeypatch):
    # the forked child's candidates and fixes are taken for the very inputs only: the replay with
    # it is the replay without it, output for output and event for event, and it did the work
    folder = recording.session_folder(session["root"])
    solved_here = []
    real_solve = replay.pose.solve
    monkeypatch.setattr(replay.pose, "solve", lambda *a, **k: solved_here.append(a[0]) or real_solve(*a, **k))
    with_child = replay.replay(folder)
    solved_with_child = len(solved_here)
    monkeypatch.setattr(replay.multiprocessing, "get_all_start_methods", lambda: [])
    solved_here.clear()
    in_process = replay.replay(folder)
    # without the child every frame is solved here; with it, those before it is ahead (the
    # child takes ~10 ms for this session's frames, the replay ~0.2 s)
    assert len(solved_here) > 50 and solved_with_child < len(solved_here) / 2, solved_with_child
    assert with_child.outputs == in_process.outputs
    assert json.dumps(with_child.events) == json.dumps(in_process.events)  # NaN NIS compare as text


def test_replay_check_fails_when_an_output_differs(session, tmp_path):
    # the same session with one recorded VPE changed by 1 mm: --check must see it
    import shutil

    copy = tmp_path / "session"
    shutil.copytree(recording.session_folder(session["root"]), copy)
    path = sorted(copy.glob("session-*.tlog"))[0]
    packets = replay.read_tlog(path)
    codec = mavlink.MAVLink(None, srcSystem=1, srcComponent=197)
    codec.robust_parsing = True
    for k, (stamp, data) in enumerate(packets):
        msgs = codec.parse_buffer(data) or []
        if msgs and msgs[0].get_type() == "VISION_POSITION_ESTIMATE":
            m = msgs[0]
            m.x += 1e-3
            packer = mavlink.MAVLink(None, srcSystem=m.get_srcSystem(), srcComponent=197)
            packets[k] = (stamp, m.pack(packer))
            break
    replay.write_tlog(path, packets)
    r = companion("replay", copy, "--check")
    assert r.returncode == 1, r.stdout + r.stderr
    assert " 1 differ" in r.stdout and "fields differ: x" in r.stdout
    assert "another build" not in r.stdout  # recorded by this very code
    # the same, said to be recorded by another build: --check says why bits may differ
    core = sorted(copy.glob("core-*.jsonl"))[0]
    first, rest = core.read_bytes().split(b"\n", 1)
    header = json.loads(first)
    header["h"]["code_sha256"] = "0" * 64
    core.write_bytes(json.dumps(header).encode() + b"\n" + rest)
    r = companion("replay", copy, "--check")
    assert r.returncode == 1, r.stdout
    assert "recorded by another build of companion (code 000000000000" in r.stdout, r.stdout


def test_a_cut_recording_replays_to_its_last_record_and_a_corrupt_one_is_refused(session, tmp_path):
    import shutil

    cut = tmp_path / "cut"
    shutil.copytree(recording.session_folder(session["root"]), cut)
    last = sorted(cut.glob("core-*.jsonl"))[-1]
    data = last.read_bytes()
    last.write_bytes(data[:len(data) - 7])  # a crash mid-line
    r = companion("replay", cut)
    assert r.returncode == 3, r.stdout + r.stderr
    assert "cut at" in r.stderr and last.name in r.stderr and "Traceback" not in r.stderr

    bad = tmp_path / "bad"
    shutil.copytree(recording.session_folder(session["root"]), bad)
    first = sorted(bad.glob("core-*.jsonl"))[0]
    lines = first.read_bytes().splitlines(keepends=True)
    offset = sum(len(x) for x in lines[:5])
    lines[5] = b"{corrupt\n"
    first.write_bytes(b"".join(lines))
    r = companion("replay", bad)
    assert r.returncode == 2 and f"byte {offset}" in r.stderr and first.name in r.stderr, r.stderr
    assert "Traceback" not in r.stderr

    r = companion("replay", tmp_path / "nothing-here")
    assert r.returncode == 2 and "not a recorded session" in r.stderr


def test_over_max_total_mb_only_our_older_sessions_are_deleted(tmp_path):
    # Given a recording root that is also someone's folder (issue 14 item 3: every folder in it
    # was deleted by name order once the root passed max_total_mb): other folders, one named as
    # a session but without our header, a link to a folder outside, and two real old sessions
    from tests.scripted import loopback_config

    service = config.load_service(loopback_config(tmp_path, "udpin:127.0.0.1:14550", 14551))
    root = tmp_path / "rec"
    root.mkdir()
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "data.bin").write_bytes(bytes(300_000))
    keep = {"0photos": b"x" * 300_000, "20200101T000000Z-r000": b"not a header\n" * 30_000,
            "zzz": b"y" * 300_000}
    for name, data in keep.items():
        (root / name).mkdir()
        (root / name / "core-0000.jsonl").write_bytes(data)
    (root / "20200101T000001Z-r000-2").symlink_to(outside)
    header = json.dumps({"h": {"format": recording.FORMAT}}).encode() + b"\n"
    for name in ("20210101T000000Z-r000", "20210101T000001Z-r001"):
        (root / name).mkdir()
        (root / name / "core-0000.jsonl").write_bytes(header + bytes(300_000))
    rec = recording.Recorder(root, service, 0, max_part_mb=0.05, max_total_mb=0.2)
    for k in range(400):  # ~100 kB: a rotation, then the trim
        rec.call("on_bytes", [b"\xfd" * 200], k)
    rec.close()
    # Then the two sessions are gone, everything else is there as it was
    assert not (root / "20210101T000000Z-r000").exists() and not (root / "20210101T000001Z-r001").exists()
    for name, data in keep.items():
        assert (root / name / "core-0000.jsonl").read_bytes() == data
    assert (outside / "data.bin").stat().st_size == 300_000
    assert (root / "20200101T000001Z-r000-2").is_symlink()
    assert rec.failed is None and rec.folder.exists()
    # and ours is private: the flight's positions are in it
    assert rec.folder.stat().st_mode & 0o777 == 0o700
    assert all(p.stat().st_mode & 0o077 == 0 for p in rec.folder.rglob("*"))


def _main(capsys, *args):
    """companion's main in this process: (exit status, stdout, stderr)."""
    from companion.__main__ import main

    rc = main([str(a) for a in args])
    out = capsys.readouterr()
    return rc, out.out, out.err


def _copy_with_header(session, tmp_path, name, edit):
    import shutil

    copy = tmp_path / name
    shutil.copytree(recording.session_folder(session["root"]), copy)
    core = sorted(copy.glob("core-*.jsonl"))[0]
    first, rest = core.read_bytes().split(b"\n", 1)
    record = json.loads(first)
    edit(record["h"])
    core.write_bytes(json.dumps(record).encode() + b"\n" + rest)
    return copy


@pytest.mark.parametrize("name, edit, field", [
    ("no_reset_counter", lambda h: h.pop("reset_counter"), "reset_counter"),
    ("reset_counter_x", lambda h: h.update(reset_counter="x"), "reset_counter"),
    ("config_5", lambda h: h.update(config=5), "config"),
    ("no_config", lambda h: h.pop("config"), "config"),
    ("config_outside", lambda h: h.update(config="/etc/passwd"), "config"),
    ("session_args_list", lambda h: h.update(session_args=[1]), "session_args"),
    ("session_args_key", lambda h: h.update(session_args={"solve": 1}), "session_args"),
])
def test_a_corrupt_session_header_is_one_line_and_exit_2(session, tmp_path, capsys, name, edit, field):
    # issue 14 item 10: tracebacks and exit 1
    copy = _copy_with_header(session, tmp_path, name, edit)
    rc, out, err = _main(capsys, "replay", copy)
    assert rc == 2 and f"header {field}" in err and "Traceback" not in err, err


@pytest.mark.parametrize("n", [b"Infinity", b"1e400", b'"5"', b"[" * 100_000])
def test_a_corrupt_record_is_one_line_and_exit_2(session, tmp_path, capsys, n):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(recording.session_folder(session["root"]), copy)
    core = sorted(copy.glob("core-*.jsonl"))[0]
    lines = core.read_bytes().splitlines(keepends=True)
    k = next(i for i, line in enumerate(lines) if line.startswith(b'{"c"'))
    lines[k] = b'{"c": "tick_second", "n": ' + n + b', "a": []}\n'
    core.write_bytes(b"".join(lines))
    rc, out, err = _main(capsys, "replay", copy)
    assert rc == 2 and "Traceback" not in err and ("record" in err or "byte" in err), err


@pytest.mark.parametrize("how", ["missing", "empty", "cut"])
def test_replay_check_of_a_cut_or_missing_tlog_says_cut_short_exit_3(session, tmp_path, capsys, how):
    # issue 14 item 11: "2552 of 2552 differ", exit 1
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(recording.session_folder(session["root"]), copy)
    tlogs = sorted(copy.glob("session-*.tlog"))
    for extra in tlogs[1:]:
        extra.unlink()
    if how == "missing":
        tlogs[0].unlink()
    elif how == "empty":
        tlogs[0].write_bytes(b"")
    else:
        data = tlogs[0].read_bytes()
        tlogs[0].write_bytes(data[:len(data) // 2])
    rc, out, err = _main(capsys, "replay", copy, "--check")
    assert rc == 3 and "cut short" in out and " 0 differ" in out, out + err


def test_replay_out_is_checked_before_the_replay_and_never_into_the_session(session, tmp_path, capsys):
    # issue 14 item 13: a traceback after the whole replay; the recorded tlog silently overwritten
    folder = recording.session_folder(session["root"])
    tlog = folder / "session-0000.tlog"
    before = tlog.read_bytes()
    rc, out, err = _main(capsys, "replay", folder, "--out", tlog)
    assert rc == 2 and "would overwrite the recording" in err and "replay:" not in out, out + err
    assert tlog.read_bytes() == before
    rc, out, err = _main(capsys, "replay", folder, "--out", tmp_path / "no" / "such" / "x.tlog")
    assert rc == 2 and "is not a folder" in err and "calls" not in out, out + err
    rc, out, err = _main(capsys, "replay", folder, "--out", tmp_path / "x.tlog")
    assert rc == 0 and (tmp_path / "x.tlog").stat().st_size > 0, out + err
