"""``companion replay SESSION [--out OUT.tlog] [--check]``: a recorded session through the same
core, offline.

The recording (:mod:`companion.logs.recording`) holds every call the daemon made into the
synchronous Session, with its arrival time; the Session is deterministic (its output is driven by
the autopilot's IMU time, never by a clock of its own), so feeding the same calls into a fresh
Session built from the recorded config gives the same bytes. ``--check`` compares the decoded
fields of every navigation output the daemon sent (``NAV_OUTPUTS``, from the session's tlog)
with the replayed ones, in order; heartbeats, TIMESYNC and STATUSTEXT are not compared (the
heartbeat tick and TIMESYNC follow the wall clock of the live run: they are replayed, being
recorded calls, but a signed message's signature is not reproducible).

A session whose last core line is cut (the log of a crash) is replayed up to its last whole
record, with a warning naming the file and byte offset (exit status 3 from the command).
"""

import binascii
import dataclasses
import gc
import json
import logging
import math
import multiprocessing
import pathlib
import struct

from companion import config, mavlink_io
from companion.errors import InputFileError, OutputFileError
from companion.logs import recording
from companion.photogrammetry import pose
from companion.reasons import Reason
from companion.session import Session, detections_input, frame_detection_input

log = logging.getLogger(__name__)

NAV_OUTPUTS = ("VISION_POSITION_ESTIMATE", "VISION_SPEED_ESTIMATE", "ODOMETRY", "ATT_POS_MOCAP",
               "GPS_INPUT", "LANDING_TARGET")
# the Session methods a recording may call: a corrupt or hostile log calls nothing else
CALLS = ("on_bytes", "on_detections", "on_frame_detection", "tick_second", "timesync_request")
SESSION_ARGS = frozenset({"unix_offset_ns", "signing_timestamp"})  # what the header may pass the Session
MAX_NESTING = 64  # brackets a core line may open: a record nests a few


@dataclasses.dataclass
class Replay:
    """What a replay produced: outputs [(now_ns, bytes)], events [dict], calls (count), header,
    truncated (None, or "FILE at byte N" where the recording was cut), handler_errors."""

    header: dict
    outputs: list
    events: list
    calls: int = 0
    truncated: str | None = None
    handler_errors: int = 0
    first_ns: int | None = None
    last_ns: int | None = None


def _part_files(folder, stem, suffix):
    files = sorted(pathlib.Path(folder).glob(f"{stem}-[0-9][0-9][0-9][0-9]{suffix}"))
    return files


def read_core(folder):
    """(header, records, truncated) of a session's core-NNNN.jsonl parts. A line that is not
    whole JSON is the end of the usable log if it is the last one (truncated = where), and an
    InputFileError (file, byte offset) anywhere else."""
    files = _part_files(folder, "core", ".jsonl")
    if not files:
        raise InputFileError(folder, "not a recorded session (no core-0000.jsonl)")
    records, truncated = [], None
    for k, path in enumerate(files):
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise InputFileError(path, f"cannot read: {exc.strerror or exc}") from None
        whole = _whole_lines(data)
        if whole is not None:
            records += whole
            continue
        offset = 0
        for line in data.splitlines(keepends=True):
            try:
                if not line.endswith(b"\n"):
                    raise ValueError("the line is cut")
                if line.count(b"[") > MAX_NESTING or line.count(b"{") > MAX_NESTING:
                    raise ValueError("nested deeper than a record")
                record = json.loads(line)
                if not isinstance(record, dict):
                    raise ValueError("not a JSON object")
            except (ValueError, RecursionError) as exc:
                last = k == len(files) - 1 and offset + len(line) == len(data)
                if not last:
                    raise InputFileError(path, f"byte {offset}: corrupt record ({exc})") from None
                truncated = f"{path} at byte {offset}"
                break
            records.append(record)
            offset += len(line)
    if not records:
        raise InputFileError(files[0], "byte 0: empty recording")
    if "h" not in records[0] or not isinstance(records[0]["h"], dict):
        raise InputFileError(files[0], "byte 0: no header record (not a companion recording)")
    header = records[0]["h"]
    if header.get("format") != recording.FORMAT:
        raise InputFileError(files[0], f"byte 0: recording format {header.get('format')!r}, "
                                       f"this companion reads {recording.FORMAT}")
    _check_header(header, files[0], folder)
    return header, records[1:], truncated


def _integer(value, lo, hi):
    return not isinstance(value, bool) and isinstance(value, int) and lo <= value <= hi


def _check_header(header, path, folder):
    """InputFileError (the file, the field) unless the header's fields are what Recorder writes:
    reset_counter 0-255, config a relative path inside the session folder, session_args only the
    Session's recorded keyword arguments (integers), the unix and monotonic times integers."""
    def bad(field, why):
        raise InputFileError(path, f"byte 0: header {field} {why}")

    if not _integer(header.get("reset_counter"), 0, 255):
        bad("reset_counter", f"must be an integer 0-255, got {str(header.get('reset_counter'))[:40]!r}")
    cfg = header.get("config")
    if (not isinstance(cfg, str) or not cfg or pathlib.PurePath(cfg).is_absolute()
            or ".." in pathlib.PurePath(cfg).parts):
        bad("config", f"must be a path inside the session folder, got {str(cfg)[:80]!r}")
    args = header.get("session_args", {})
    if not isinstance(args, dict) or not set(args) <= SESSION_ARGS or not all(
            _integer(v, -(1 << 63), 1 << 63) for v in args.values()):
        bad("session_args", f"must map {', '.join(sorted(SESSION_ARGS))} to integers, got {str(args)[:80]!r}")
    for field in ("unix_ns", "monotonic_ns"):
        if field in header and not _integer(header[field], -(1 << 63), 1 << 63):
            bad(field, "must be an integer")
    for field in ("calibration_sha256", "code_sha256"):
        if header.get(field) is not None and not isinstance(header[field], str):
            bad(field, "must be a hex digest")


def _whole_lines(data):
    """The records of a part whose every line is a whole JSON object, parsed in one call (a JSON
    line holds no raw newline: joined by commas they are one array); None otherwise, for the
    line-by-line reading to say where it breaks."""
    if not data.endswith(b"\n"):
        return None
    try:
        records = json.loads(b"[" + data[:-1].replace(b"\n", b",") + b"]")
    except (ValueError, RecursionError):  # RecursionError: 100 000 nested [ (the reader says where)
        return None
    return records if all(isinstance(r, dict) for r in records) else None


CALL_ERRORS = (KeyError, TypeError, ValueError, binascii.Error)  # what call_time_args raises


def call_time_args(record):
    """(now_ns, args) of a core call record as the replay makes the call; one of CALL_ERRORS when
    the record's time is not an integer (Infinity, 1e400, "5": JSON reads them so) or an
    argument is not JSON data or {"b64": bytes}. (``companion analyze`` checks the records with
    it before it replays.)"""
    now_ns = record["n"]
    if not _integer(now_ns, -(1 << 63), 1 << 63):  # Infinity, 1e400, "5"
        raise ValueError(f"n {str(now_ns)[:40]} is not an integer time")
    return now_ns, [_arg(a) for a in record.get("a", ())]


def _arg(value):
    if isinstance(value, dict) and len(value) == 1 and "b64" in value:
        return binascii.a2b_base64(value["b64"])  # base64.b64decode without its wrapper
    return value


def session_service(folder, header):
    """The config the session ran with (its copy in the session folder). Its calibration is parsed
    in this process when it has the digest the recording gave it (the bytes the live service
    parsed), else in a child (see config.load_calibration)."""
    return config.load_service(pathlib.Path(folder) / header["config"],
                               parsed_sha256=header.get("calibration_sha256"))


def replay(folder, progress=None, on_call=None):
    """Replay the session in folder; progress: a callable(records done) or None; on_call: a
    callable(session, record) or None, called after each replayed call (record: its core line
    as a dict, with "c", "n" and "a") while ``session.events`` still holds the events that call
    produced (for the analysis: the Session's state, sampled as it goes)."""
    folder = recording.session_folder(folder)
    header, records, truncated = read_core(folder)
    service = session_service(folder, header)
    # the records are read once and kept to the end: out of the collector's sight, its full
    # collections do not walk them (one took 0.04-0.1 s of a 1.1 s replay)
    gc.freeze()
    prefetch = _Prefetch(records, service.settings)
    session = Session(service.settings, reset_counter=int(header["reset_counter"]),
                      **header.get("session_args", {}), solve=prefetch.solve)
    try:
        return _replay_calls(folder, header, records, truncated, session, progress, on_call)
    finally:
        prefetch.close()
        gc.unfreeze()


def _replay_calls(folder, header, records, truncated, session, progress, on_call):
    result = Replay(header, [], [], truncated=truncated)
    calls = {name: getattr(session, name) for name in CALLS}
    outputs, events = result.outputs, result.events
    count, first_ns, now_ns = 0, None, None
    for i, record in enumerate(records):
        if progress is not None and i % 1000 == 0:
            progress(i)
        if "e" in record:
            continue  # the live run's events: replay makes its own
        name = record.get("c")
        call = calls.get(name) if isinstance(name, str) else None
        if call is None:
            raise InputFileError(folder, f"record {i + 1}: unknown call {name!r}")
        try:
            now_ns, args = call_time_args(record)
        except CALL_ERRORS as exc:
            raise InputFileError(folder, f"record {i + 1}: a malformed call ({type(exc).__name__}: "
                                         f"{exc})") from None
        count += 1
        if first_ns is None:
            first_ns = now_ns
        try:
            sent = call(*args, now_ns)
        except Exception:  # the live daemon logged and counted it the same way (handler_errors)
            result.handler_errors += 1
            log.exception("replayed %s failed", name)
            sent = ()
        if sent:
            outputs += [(now_ns, data) for data in sent]
        if on_call is not None:
            on_call(session, record)
        if session.events:
            events += session.events
            session.events = []
    result.calls, result.first_ns, result.last_ns = count, first_ns, now_ns
    if progress is not None:
        progress(len(records))
    return result


class _Prefetch:
    """The photogrammetry's prior-free work (pose.candidates, the fix of every candidate and its
    PoseFix) on the recorded frames, done ahead by a forked child process on the other core while
    this one replays the calls: ``solve`` is pose.solve with that work taken from the child when it
    has done it for these very inputs (the same functions on the same inputs: the same PsFix, to
    the bit; tested), and done here when it has not (not yet, or where fork is not available)."""

    BATCH = 20  # frames a message: about 2 s of a 10 Hz camera

    def __init__(self, records, settings):
        self._ready, self._conn, self._child = {}, None, None
        frames = any(r.get("c") in ("on_detections", "on_frame_detection") for r in records)
        if not frames or "fork" not in multiprocessing.get_all_start_methods():
            return
        context = multiprocessing.get_context("fork")  # at once: a spawned child imports for ~0.5 s
        self._conn, child_end = context.Pipe(duplex=False)
        self._child = context.Process(target=_prefetch_frames, args=(child_end, records, settings),
                                      daemon=True)
        self._child.start()
        child_end.close()

    def solve(self, t, uv_px, sigma_px, camera, mount, landmark_map, prior=None):
        while self._conn is not None and self._conn.poll():
            try:
                self._ready.update(self._conn.recv())
            except (EOFError, OSError):
                self._conn = None  # the child is done (or gone): whatever it sent is here
        done = self._ready.pop((t, uv_px.tobytes(), sigma_px.tobytes()), None)
        if done is None:
            return pose.solve(t, uv_px, sigma_px, camera, mount, landmark_map, prior=prior)
        cands = pose.Candidates(t, uv_px, sigma_px, camera, mount, landmark_map, pose.CovarianceMode.PIXEL,
                                True, done[0])
        cands.fixes = done[1]
        return pose.select(cands, prior)

    def close(self):
        if self._child is not None:
            self._child.terminate()
            self._child.join()
            self._conn = self._child = None


def _frame_inputs(records, settings):
    """(t s, uv px, sigma px) of each recorded frame the Session would solve, as it builds them."""
    for record in records:
        try:
            name, args = record.get("c"), record.get("a")
            if name == "on_detections":
                uv, sigma = detections_input(args[1], settings)
            elif name == "on_frame_detection" and Reason(args[1]["reason"]) is Reason.ACCEPTED:
                uv, sigma = frame_detection_input(args[1], settings)
            else:
                continue
            if uv is not None:
                yield args[0] * 1e-6, uv, sigma
        except Exception:  # a malformed record: the replay itself says what is wrong with it
            continue


def _prefetch_frames(conn, records, settings):
    """The child of :class:`_Prefetch`: each frame's candidates and their fixes, in batches."""
    batch = {}
    try:
        for t, uv, sigma in _frame_inputs(records, settings):
            try:
                cands = pose.candidates(t, uv, sigma, settings.camera, settings.mount, settings.landmark_map)
            except ValueError:
                continue
            for i in range(len(cands.poses)):
                if cands.fix(i).reason is Reason.ACCEPTED:
                    cands.fix(i).to_pose_fix(settings.touchdown_lla)  # memoised in the fix
            batch[(t, uv.tobytes(), sigma.tobytes())] = (cands.poses, cands.fixes)
            if len(batch) == _Prefetch.BATCH:
                conn.send(batch)
                batch = {}
        conn.send(batch)
    finally:
        conn.close()


def span_s(result):
    """Seconds of the session the replay covered (on our clock, first to last call)."""
    return 0.0 if not result.first_ns else (result.last_ns - result.first_ns) * 1e-9


def read_tlog(path):
    """[(unix_us, packet bytes)] of a tlog (each record: >Q time, then one MAVLink 1 or 2 packet).
    Stops at a cut record, which it reports as InputFileError only if it is not the last."""
    data = pathlib.Path(path).read_bytes()
    out, i = [], 0
    while i < len(data):
        if len(data) - i < 11:
            break
        (unix_us,) = struct.unpack_from(">Q", data, i)
        magic, length = data[i + 8], data[i + 9]
        if magic == 0xFD:
            n = 12 + length + (13 if data[i + 10] & 0x01 else 0)
        elif magic == 0xFE:
            n = 8 + length
        else:
            raise InputFileError(path, f"byte {i + 8}: not a MAVLink packet (0x{magic:02x})")
        if i + 8 + n > len(data):
            break
        out.append((unix_us, data[i + 8:i + 8 + n]))
        i += 8 + n
    return out


def check_out_path(path, session):
    """OutputFileError unless path can take ``replay --out`` - checked before the replay: its
    folder exists, and it is not inside the session folder (the recorded evidence: a replay must
    never overwrite what it replays)."""
    path, session = pathlib.Path(path), pathlib.Path(session).resolve()
    parent = path.parent.resolve()
    if not parent.is_dir():
        raise OutputFileError(path, f"{path.parent} is not a folder")
    if parent == session or session in parent.parents:
        raise OutputFileError(path, f"inside the session folder {session}: the replay would overwrite the "
                                    "recording it replays; write it elsewhere")
    if path.is_dir():
        raise OutputFileError(path, "is a folder")


def write_tlog(path, packets):
    """packets: [(unix_us, bytes)] in time order. Written to a temporary file beside path and
    moved into place; OutputFileError if it cannot be."""
    path = pathlib.Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "wb") as f:
            for unix_us, data in packets:
                f.write(struct.pack(">Q", unix_us) + data)
        tmp.replace(path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise OutputFileError(path, f"cannot write: {exc.strerror or exc}") from None


def nav_messages(packets, component=mavlink_io.COMPONENT_ID):
    """The decoded navigation outputs (NAV_OUTPUTS) among packets [(t, bytes)] sent by our
    component, as [(type, fields dict)] in order."""
    codec = mavlink_io.Codec(255)
    out = []
    for _, data in packets:
        for msg in codec.feed(data):
            if msg.get_type() in NAV_OUTPUTS and msg.get_srcComponent() == component:
                fields = msg.to_dict()
                fields.pop("mavpackettype", None)
                out.append((msg.get_type(), fields))
    return out


def _same(a, b):
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def compare(recorded, replayed):
    """(compared, differing, [first differences as text]) of two nav_messages lists."""
    differing, notes = 0, []
    for k, (rec, rep) in enumerate(zip(recorded, replayed, strict=False)):
        if rec[0] != rep[0] or rec[1].keys() != rep[1].keys() or not all(
                _same(rec[1][f], rep[1][f]) for f in rec[1]):
            differing += 1
            if len(notes) < 5:
                fields = [f for f in rec[1] if f in rep[1] and not _same(rec[1][f], rep[1][f])]
                differ = ', '.join(fields) or 'type'
                notes.append(f"output {k}: {rec[0]} vs {rep[0]}, fields differ: {differ}")
    extra = abs(len(recorded) - len(replayed))
    if extra:
        notes.append(f"{len(recorded)} outputs recorded, {len(replayed)} replayed")
    return max(len(recorded), len(replayed)), differing + extra, notes


def tlog_cut(folder):
    """None when the session's tlog parts are whole, else what is wrong with them as text: none
    there, one empty, or one ending inside a record (a crash, a copy cut short). ``replay
    --check`` then compares what the tlog holds and says it is cut short (exit 3), rather than
    calling every replayed output one that differs."""
    parts = _part_files(folder, "session", ".tlog")
    if not parts:
        return "no session-0000.tlog"
    for path in parts:
        data = path.read_bytes()
        if not data:
            return f"{path.name} is empty"
        i = 0
        while i < len(data):
            if len(data) - i < 11:
                return f"{path.name} cut at byte {i}"
            magic, length = data[i + 8], data[i + 9]
            if magic not in (0xFD, 0xFE):
                return None  # read_tlog says what is wrong
            n = (12 + length + (13 if data[i + 10] & 0x01 else 0)) if magic == 0xFD else 8 + length
            if i + 8 + n > len(data):
                return f"{path.name} cut at byte {i}"
            i += 8 + n
    return None


def recorded_packets(folder):
    """Every packet of the session's tlog parts, in order."""
    packets = []
    for path in _part_files(folder, "session", ".tlog"):
        packets += read_tlog(path)
    return packets


def replayed_tlog_packets(result, folder):
    """The replay as a tlog: the recorded inputs (every on_bytes call, split into packets) and the
    replayed outputs, on the recording's unix time."""
    header = result.header
    unix0_ns, mono0 = int(header["unix_ns"]), int(header["monotonic_ns"])

    def unix_us(now_ns):
        return (unix0_ns + now_ns - mono0) // 1000

    _, records, _ = read_core(folder)
    framer = recording.Framer()
    packets = []
    for record in records:
        if record.get("c") == "on_bytes":
            stamp = unix_us(int(record["n"]))
            packets += [(stamp, p) for p in framer.packets(_arg(record["a"][0]))]
    packets += [(unix_us(now_ns), data) for now_ns, data in result.outputs]
    packets.sort(key=lambda p: p[0])  # stable: a call's inputs before its outputs
    return packets
