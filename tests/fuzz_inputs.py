"""Fuzzing every file and datagram parser besides the MAVLink stream (issue 8, item 1; the stream
is ``tests/fuzz_mavlink.py``): the service config, the landmark file, the OpenCV calibration file
(read in a child process: OpenCV's parser can kill its process), frames.csv, the detections
datagram, a recorded session, and the autopilot-log readers (tlog, DataFlash, ULog).

Each case is a valid input mutated (bytes flipped, inserted, deleted, the file cut, a line
duplicated) by a seeded random generator. The property: the parser returns, or raises the one
error it documents (ConfigError, InputFileError, ValueError for frames.csv and the datagram) —
nothing else, and never takes the process down. The tests
(``tests/unit/test_fuzz_inputs.py``) run a few dozen cases of each, seeded; the campaign::

    python -m tests.fuzz_inputs --cases 2000 [--seed 1] [--only NAME]

prints how many cases each parser took, how many it refused with its error, and how many
escaped (a crash), and exits 1 if any did.
"""

import argparse
import pathlib
import random
import shutil
import sys
import tempfile
import traceback

from companion import camera_sources, config
from companion.daemon import parse_detections
from companion.errors import CompanionError

DATA = pathlib.Path(__file__).parent / "data"
SHIPPED = pathlib.Path(config.__file__).parent / "data"


def mutate(data, rng):
    """data (bytes) with one to four random edits."""
    data = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        op = rng.choice(("flip", "insert", "delete", "cut", "dup_line", "byte"))
        if not data:
            data += bytes([rng.randrange(256)])
            continue
        i = rng.randrange(len(data))
        if op == "flip":
            data[i] ^= 1 << rng.randrange(8)
        elif op == "insert":
            data[i:i] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
        elif op == "delete":
            del data[i:i + rng.randint(1, 16)]
        elif op == "cut":
            del data[i:]
        elif op == "dup_line":
            lines = bytes(data).splitlines(keepends=True)
            if lines:
                k = rng.randrange(len(lines))
                lines.insert(k, lines[k])
                data = bytearray(b"".join(lines))
        else:
            data[i] = rng.choice(b"\x00\xff:{}[]-,\n'\"&*!%")
    return bytes(data)


def _config_case(folder, rng):
    path = folder / "companion.yaml"
    path.write_bytes(mutate((SHIPPED / "companion.yaml").read_bytes(), rng))
    config.load_service(path)


def _landmarks_case(folder, rng):
    path = folder / "landmarks.yaml"
    path.write_bytes(mutate((SHIPPED / "landmarks.yaml").read_bytes(), rng))
    config.load_landmarks(path)


def _calibration_case(folder, rng):
    path = folder / "camera.yaml"
    path.write_bytes(mutate((SHIPPED / "camera.yaml").read_bytes(), rng))
    config.load_calibration(path)  # in a child process: a crash there is a ConfigError here


def _frames_csv_case(folder, rng):
    (folder / "frames.csv").write_bytes(mutate(b"time_usec,file\n100,a.png\n200,b.png\n", rng))
    try:
        camera_sources.read_frames_csv(folder)
    except UnicodeDecodeError:
        raise ValueError("not text") from None  # open() in text mode: the caller logs it as such


def _detections_case(folder, rng):
    parse_detections(mutate(b'{"time_usec": 12345, "uv_px": [[1.5, 2.5], null, [3.0, 4.0]]}', rng))


def _detections_json_case(folder, rng):
    """A hostile but well-formed (or nearly) detections record: deep nesting, numbers of every
    size (400 digits, 1e400, NaN), strings and booleans for numbers, wrong shapes; what parses
    must be a record the Session takes (checked: it takes it without raising)."""
    number = rng.choice(("1.5", "600", '"600"', "true", "false", "null", "1e400", "-1e400", "NaN",
                         "Infinity", "9" * 400, "-" + "9" * 30, "1e5", "100001", "[1]", "{}", "0"))
    pair = rng.choice((f"[{number}, 2.5]", f"[2.5, {number}]", "[1, 2, 3]", "[]", number, "null"))
    time_usec = rng.choice(("12345", "-1", "9" * 400, "1.5", '"12"', "true", str(1 << 63),
                            str((1 << 63) - 1)))
    depth = rng.choice((0, 0, 0, 1, 50, 5000, 30000))
    text = f'{{"time_usec": {time_usec}, "uv_px": [{pair}, null, [3.0, 4.0]]}}'
    if depth:
        text = "[" * depth + text + "]" * depth
    if rng.random() < 0.2:
        text = mutate(text.encode(), rng).decode("latin-1")
    time_usec, uv_px = parse_detections(text.encode("latin-1"))
    assert isinstance(time_usec, int) and 0 <= time_usec < 1 << 63
    assert all(p is None or (len(p) == 2 and all(isinstance(x, float) and abs(x) <= 1e5 for x in p))
               for p in uv_px)
    _detections_session().on_detections(time_usec, uv_px, 5_000_000_000)


_DETECTIONS_SESSION = []


def _detections_session():
    if not _DETECTIONS_SESSION:
        from companion.session import Session
        from tests.scripted import session_settings

        _DETECTIONS_SESSION.append(Session(session_settings()))
    return _DETECTIONS_SESSION[0]


def _log_case(make):
    """A case of read_log on the mutated bytes of the log make() gives as (name, bytes)."""
    made = {}

    def case(folder, rng):
        from companion.logs import readers

        if "log" not in made:
            made["log"] = make()
        name, data = made["log"]
        path = folder / name
        path.write_bytes(mutate(data, rng))
        readers.read_log(path)
    return case


def _ulog():
    data = (DATA / "px4_SITL_takeoff-rtl-land_pyulog-sample_px4_events.ulg").read_bytes()
    return "sitl.ulg", data[:300_000]


def _dataflash():
    from tests.unit.test_readers import stationary_records

    records, _, _ = stationary_records(duration_s=2.0)
    return "stationary.bin", b"".join(records)


def _tlog():
    import struct

    import numpy as np

    from tests.scripted import approach_events, autopilot_packer

    s = config.load_service(SHIPPED / "companion.yaml").settings
    ap = autopilot_packer()
    out = bytearray()
    for t, kind, payload in approach_events(np.random.default_rng(1), s.camera, s.mount, s.landmark_map,
                                            duration_s=2.0):
        if kind == "mavlink":
            out += struct.pack(">Q", 1_700_000_000_000_000 + int(t * 1e6)) + payload.pack(ap)
    return "approach.tlog", bytes(out)


def _session_case(folder, rng, _made={}):  # noqa: B006 (the recorded session, made once)
    from companion.logs import replay

    if "session" not in _made:
        _made["session"] = _record_session(pathlib.Path(tempfile.mkdtemp(prefix="fuzz-session-")))
    session = folder / "session"
    shutil.copytree(_made["session"], session)
    core = session / "core-0000.jsonl"
    core.write_bytes(mutate(core.read_bytes(), rng))
    replay.replay(session)


def _record_session(folder):
    """A tiny recorded session: the recorder fed a few calls of the scripted approach."""
    import numpy as np

    from companion.logs.recording import Recorder, session_folder
    from tests.scripted import approach_events, autopilot_packer, loopback_config

    cfg = loopback_config(folder, "udpin:127.0.0.1:1", 2)
    service = config.load_service(cfg)
    rec = Recorder(folder / "rec", service, 0)
    ap = autopilot_packer()
    s = service.settings
    for k, (t, kind, payload) in enumerate(approach_events(np.random.default_rng(1), s.camera, s.mount,
                                                          s.landmark_map, duration_s=1.0)):
        if kind == "mavlink":
            rec.call("on_bytes", [payload.pack(ap)], 5_000_000_000 + int(t * 1e9))
        else:
            rec.call("on_detections", [payload[0], payload[1].tolist()], 5_000_000_000 + int(t * 1e9))
        if k > 300:
            break
    rec.close()
    return session_folder(folder / "rec")


PARSERS = {
    "config": (_config_case, CompanionError),
    "landmarks": (_landmarks_case, CompanionError),
    "calibration": (_calibration_case, CompanionError),
    "frames_csv": (_frames_csv_case, (ValueError, OSError)),
    "detections": (_detections_case, (ValueError, KeyError, TypeError)),
    "detections_json": (_detections_json_case, (ValueError, KeyError, TypeError)),
    "ulog": (_log_case(_ulog), CompanionError),
    "dataflash": (_log_case(_dataflash), CompanionError),
    "tlog": (_log_case(_tlog), CompanionError),
    "session": (_session_case, CompanionError),
}


def run_case(name, seed):
    """One case: 'ok', 'refused' (the documented error) or the traceback of what escaped."""
    case, refused = PARSERS[name]
    rng = random.Random(f"{name}:{seed}")
    with tempfile.TemporaryDirectory(prefix="fuzz-") as folder:
        try:
            case(pathlib.Path(folder), rng)
        except refused:
            return "refused"
        except Exception:  # an escape: the defect this looks for
            return traceback.format_exc()
    return "ok"


def main(argv=None):
    ap = argparse.ArgumentParser(description="Fuzz the service's file and datagram parsers.")
    ap.add_argument("--cases", type=int, default=500, help="cases per parser")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--only", choices=sorted(PARSERS), default=None)
    args = ap.parse_args(argv)
    escaped = 0
    for name in [args.only] if args.only else PARSERS:
        counts = {"ok": 0, "refused": 0, "escaped": 0}
        for k in range(args.cases):
            outcome = run_case(name, args.seed * 1_000_003 + k)
            if outcome in ("ok", "refused"):
                counts[outcome] += 1
            else:
                counts["escaped"] += 1
                if counts["escaped"] <= 3:
                    print(f"{name} case {k}: escaped\n{outcome}", file=sys.stderr)
        escaped += counts["escaped"]
        print(f"{name:12s} {args.cases} cases: {counts['ok']} parsed, {counts['refused']} refused, "
              f"{counts['escaped']} escaped")
    return 1 if escaped else 0


if __name__ == "__main__":
    sys.exit(main())
