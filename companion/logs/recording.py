"""Recording one ``companion run`` session, for replay and analysis.

A session is a folder ``ROOT/<UTC start>-r<reset_counter>/`` holding:

* ``config/``: the service config as it ran (``companion.yaml``, rewritten to point at the copies
  of its calibration and landmark files beside it, recording off), so that replay rebuilds the
  same settings from the session alone;
* ``core-NNNN.jsonl``: the ordered log of every call into the synchronous Session (which holds
  the navigation core), one JSON object a line: ``{"c": method, "n": now_ns, "a": [args]}``
  (bytes as ``{"b64": ...}``), and after each call the events it produced (``{"e": {...}}``:
  fix results with NIS and reason, phase changes, resets, output starts and stops). The first
  line is the header: format version, start time (unix and monotonic ns), reset counter,
  config path. The Session being deterministic, these calls are all replay needs;
* ``session-NNNN.tlog``: every MAVLink packet in and out, as MAVLink tools read it (a big-endian
  uint64 unix time in us, then the packet), timed on the monotonic clock mapped to the unix time
  of the start (so the replayed tlog has the same times);
* ``frames/`` (optional, every Nth camera frame): JPEG files and ``frames.csv``
  (``time_usec,file``, the time on the autopilot's IMU clock): a folder the camera input reads
  back as a frame source.

Parts rotate at ``max_part_mb``; when the recording root exceeds ``max_total_mb`` the oldest
other sessions are deleted, and if the current one alone exceeds it, recording stops.

Writes never stop the navigation: records go into a bounded queue (``QUEUE_RECORDS``; when it is
full the record is dropped and counted, and the session is marked incomplete) drained by one
writer thread; an OSError (a full disk, an unwritable folder) is logged once, counted, and stops
the recording while the service goes on.
"""

import base64
import datetime
import hashlib
import json
import logging
import os
import pathlib
import queue
import re
import shutil
import struct
import threading
import time

import yaml

from companion import config
from companion.errors import ConfigError

log = logging.getLogger(__name__)

FORMAT = 1
# the name Recorder gives a session folder: what _trim may ever delete, with a header that says so
SESSION_NAME = re.compile(r"\d{8}T\d{6}Z-r\d{3}(-\d+)?")
_HEADER_MAX_BYTES = 65536  # the first line of core-0000.jsonl: a header is ~1 kB
QUEUE_RECORDS = 20000  # ~ 60 s of 200 Hz IMU plus everything else: a slow card is absorbed
_STOP = object()


def _json_arg(value):
    if isinstance(value, bytes | bytearray):
        return {"b64": base64.b64encode(value).decode()}
    return value


def file_sha256(path):
    """The hex SHA-256 of a file's bytes."""
    return hashlib.sha256(pathlib.Path(path).read_bytes()).hexdigest()


def code_sha256():
    """The hex SHA-256 of this build's core: every .py file of the companion package, by relative
    path and content. A replay is bit-identical only on the build that recorded (--check says
    which one that was when they differ)."""
    root = pathlib.Path(__file__).resolve().parents[1]
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        digest.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()


def private_open(path, mode="wb"):
    """open(path, mode) for writing, created 0600 whatever the umask: a session holds the
    flight's positions and what the link said (docs/security.md)."""
    flags = os.O_WRONLY | os.O_CREAT | (os.O_APPEND if "a" in mode else os.O_TRUNC)
    return os.fdopen(os.open(path, flags, 0o600), mode)


def is_session_folder(path):
    """Whether path is a session folder this recorder made: a real folder (not a link) named as
    :data:`SESSION_NAME`, whose ``core-0000.jsonl`` is a regular file starting with a session
    header line (``{"h": {"format": ...}}``). Only those are ever deleted to keep the recording
    root under ``max_total_mb``: ``recording.dir`` may be a folder that holds other things."""
    path = pathlib.Path(path)
    if not SESSION_NAME.fullmatch(path.name) or path.is_symlink() or not path.is_dir():
        return False
    core = path / "core-0000.jsonl"
    try:
        if core.is_symlink() or not core.is_file():
            return False
        with open(core, "rb") as f:
            line = f.readline(_HEADER_MAX_BYTES)
        header = json.loads(line)["h"]
        return isinstance(header, dict) and header.get("format") == FORMAT
    except (OSError, ValueError, KeyError, TypeError, RecursionError):
        return False


def session_config(service, folder):
    """Write ``folder/config/companion.yaml`` (and copies of the files it names) for replay:
    the run's config with the calibration and landmark files it used copied beside it (the
    shipped defaults too: another install may ship others), recording off, and the signing key
    file (if any) named by its absolute path. Returns (the path, the SHA-256 of the calibration
    copy: bytes OpenCV parsed when the service started)."""
    cfg_dir = pathlib.Path(folder) / "config"
    cfg_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
    data = config.read_yaml(service.path)  # capped, no aliases: as load_service read it
    camera = data.get("camera") or {}
    defaults = {"calibration": config.DEFAULT_CALIBRATION, "landmarks": config.DEFAULT_LANDMARKS}
    for key, default in defaults.items():
        name = camera.get(key)
        source = default if name is None else (service.path.parent / name).resolve()
        shutil.copyfile(source, cfg_dir / f"{key}{source.suffix}")
        os.chmod(cfg_dir / f"{key}{source.suffix}", 0o600)
        camera[key] = f"{key}{source.suffix}"
    calibration_sha256 = file_sha256(cfg_dir / camera["calibration"])
    data["camera"] = camera
    mav = data.get("mavlink") or {}
    if mav.get("signing_key") is not None:
        # a secret is not copied into a log: the replay reads it where the run did
        mav["signing_key"] = str((service.path.parent / mav["signing_key"]).resolve())
    data.pop("recording", None)
    # replay opens neither; they only have to be valid (a deep session folder must not make the
    # socket path too long)
    data["service"] = {**(data.get("service") or {}), "state_dir": "state", "status_socket": "status.sock"}
    path = cfg_dir / "companion.yaml"
    with private_open(path, "w") as f:
        f.write(yaml.dump(data, Dumper=_PlainDumper, sort_keys=False))
    return path, calibration_sha256


class _PlainDumper(yaml.SafeDumper):
    """safe_dump without anchors: read_yaml refuses them (a value used twice is written twice)."""

    def ignore_aliases(self, data):
        return True


class Recorder:
    """Records one session under ``root``. ``call``, ``events``, ``packet_in``, ``packet_out`` and
    ``frame`` are cheap and never raise; the files are written by a thread. Counters:
    ``records``, ``dropped``, ``errors``; ``failed`` once an OSError stopped it.
    session_args: the Session's keyword arguments besides the settings and reset counter
    (unix_offset_ns, signing_timestamp), kept in the header for replay."""

    def __init__(self, root, service, reset_counter, *, max_part_mb=64.0, max_total_mb=2048.0,
                 frames_every=0, session_args=None, clock_ns=time.monotonic_ns):
        self.root = pathlib.Path(root)
        self.max_part_bytes = int(max_part_mb * 1e6)
        self.max_total_bytes = int(max_total_mb * 1e6)
        self.frames_every = int(frames_every)
        self.records = self.dropped = self.errors = 0
        self.failed = None
        self.folder = None
        self._frame_count = 0
        self._queue = queue.Queue(maxsize=QUEUE_RECORDS)
        self._mono0 = clock_ns()
        self._unix0_ns = time.time_ns()
        stamp = datetime.datetime.fromtimestamp(self._unix0_ns * 1e-9, datetime.UTC)
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            folder = self.root / f"{stamp:%Y%m%dT%H%M%SZ}-r{reset_counter:03d}"
            n = 1
            while folder.exists():
                n += 1
                folder = self.root / f"{stamp:%Y%m%dT%H%M%SZ}-r{reset_counter:03d}-{n}"
            folder.mkdir(mode=0o700)
            config_path, calibration_sha256 = session_config(service, folder)
        except (OSError, yaml.YAMLError, ConfigError) as exc:
            self._fail(f"cannot start the recording in {self.root}: {exc}")
            return
        self.folder = folder
        self._parts = {"core": _Part(folder, "core", ".jsonl"), "tlog": _Part(folder, "session", ".tlog")}
        header = {"format": FORMAT, "unix_ns": self._unix0_ns, "monotonic_ns": self._mono0,
                  "reset_counter": reset_counter, "session_args": dict(session_args or {}),
                  "config": str(config_path.relative_to(folder)),
                  "calibration_sha256": calibration_sha256,
                  "code_sha256": code_sha256(),
                  "source_config": str(service.path)}
        self._put("core", (json.dumps({"h": header}) + "\n").encode())
        self._thread = threading.Thread(target=self._write, name="recorder", daemon=True)
        self._thread.start()
        log.info("recording the session in %s", folder)

    # -- the live side: cheap, never raises --------------------------------------------------------

    def call(self, name, args, now_ns):
        if self.failed is None:
            line = json.dumps({"c": name, "n": now_ns, "a": [_json_arg(a) for a in args]})
            self._put("core", (line + "\n").encode())

    def events(self, events):
        if self.failed is None:
            for event in events:
                self._put("core", (json.dumps({"e": event}) + "\n").encode())

    def packet_in(self, data, now_ns):
        """Bytes from the link: split into packets (by MAVLink framing, garbage skipped) by the
        writer thread."""
        if self.failed is None:
            self._put("tlog_in", (self._unix_us(now_ns), bytes(data)))

    def packet_out(self, data, now_ns):
        if self.failed is None:
            self._put("tlog", struct.pack(">Q", self._unix_us(now_ns)) + data)

    def frame_due(self):
        """Whether to keep this camera frame (every ``frames_every``-th; call once per frame)."""
        if self.failed is not None or self.frames_every <= 0:
            return False
        self._frame_count += 1
        return (self._frame_count - 1) % self.frames_every == 0

    def frame(self, time_usec, jpeg_bytes):
        """A kept camera frame (JPEG bytes) into frames/."""
        if self.failed is None:
            self._put("frame", (int(time_usec), bytes(jpeg_bytes)))

    def close(self, timeout_s=5.0):
        """Flush and close (waits up to timeout_s for the writer)."""
        if self.folder is None:
            return
        try:
            self._queue.put(_STOP, timeout=timeout_s)
        except queue.Full:
            pass
        self._thread.join(timeout_s)

    def status(self):
        return {"folder": None if self.folder is None else str(self.folder), "records": self.records,
                "dropped": self.dropped, "errors": self.errors, "failed": self.failed}

    def _unix_us(self, now_ns):
        return (self._unix0_ns + now_ns - self._mono0) // 1000

    def _put(self, stream, item):
        try:
            self._queue.put_nowait((stream, item))
        except queue.Full:
            self.dropped += 1

    def _fail(self, why):
        if self.failed is None:
            self.failed = why
            self.errors += 1
            log.error("recording stopped (navigation goes on): %s", why)

    # -- the writer thread -------------------------------------------------------------------------

    def _write(self):
        framer = Framer()
        frames_csv = None
        while True:
            item = self._queue.get()
            if item is _STOP:
                break
            if self.failed is not None:
                continue
            stream, payload = item
            try:
                if stream == "tlog_in":
                    stamp = struct.pack(">Q", payload[0])
                    for packet in framer.packets(payload[1]):
                        self._parts["tlog"].write(stamp + packet)
                elif stream == "frame":
                    if frames_csv is None:
                        (self.folder / "frames").mkdir(mode=0o700, exist_ok=True)
                        frames_csv = private_open(self.folder / "frames" / "frames.csv", "a")
                        frames_csv.write("time_usec,file\n")
                    name = f"{payload[0]}.jpg"
                    with private_open(self.folder / "frames" / name) as f:
                        f.write(payload[1])
                    frames_csv.write(f"{payload[0]},{name}\n")
                    frames_csv.flush()
                else:
                    self._parts[stream].write(payload)
                self.records += 1
                self._rotate(stream if stream != "tlog_in" else "tlog")
            except OSError as exc:
                self._fail(f"{exc}")
        for closing in [*self._parts.values(), frames_csv]:
            try:
                if closing is not None:
                    closing.close()
            except OSError as exc:  # the buffered rest on a full disk: already failed and counted
                self._fail(f"{exc}")

    def _rotate(self, stream):
        part = self._parts[stream]
        if part.size < self.max_part_bytes:
            return
        part.next()
        self._trim()

    def _trim(self):
        """Delete the oldest other sessions while the root is over max_total_bytes: only session
        folders (:func:`is_session_folder`); nothing else in the root is ours to delete or count."""
        sessions = sorted(p for p in self.root.iterdir() if p != self.folder and is_session_folder(p))
        total = _size(self.folder) + sum(_size(p) for p in sessions)
        while total > self.max_total_bytes and sessions:
            oldest = sessions.pop(0)
            total -= _size(oldest)
            shutil.rmtree(oldest, ignore_errors=True)
            log.info("recording: deleted the oldest session %s (over max_total_mb)", oldest.name)
        if total > self.max_total_bytes:
            self._fail(f"this session alone exceeds max_total_mb ({self.max_total_bytes / 1e6:g} MB)")


class _Part:
    """A rotating file: folder/<stem>-NNNN<suffix>."""

    def __init__(self, folder, stem, suffix):
        self.folder, self.stem, self.suffix = folder, stem, suffix
        self.index = -1
        self.file = None
        self.size = 0
        self.next()

    def next(self):
        self.close()
        self.index += 1
        self.file = private_open(self.folder / f"{self.stem}-{self.index:04d}{self.suffix}")
        self.size = 0

    def write(self, data):
        self.file.write(data)
        self.size += len(data)

    def close(self):
        file, self.file = self.file, None
        if file is not None:
            file.close()


class Framer:
    """Splits a byte stream into MAVLink 1/2 packets by their framing (the CRC is the reader's
    business); bytes before a start marker are skipped, a partial packet waits for the rest."""

    def __init__(self):
        self._buf = bytearray()

    def packets(self, data):
        buf = self._buf
        buf += data
        out = []
        while True:
            starts = [i for i in (buf.find(0xFD), buf.find(0xFE)) if i >= 0]
            if not starts:
                buf.clear()
                return out
            i = min(starts)
            del buf[:i]
            if len(buf) < 3:
                return out
            if buf[0] == 0xFD:
                n = 12 + buf[1] + (13 if buf[2] & 0x01 else 0)
            else:
                n = 8 + buf[1]
            if len(buf) < n:
                return out
            out.append(bytes(buf[:n]))
            del buf[:n]


def _size(folder):
    """Bytes of the regular files under folder (links not followed)."""
    total = 0
    for f in pathlib.Path(folder).rglob("*"):
        try:
            st = f.lstat()
        except OSError:
            continue
        total += st.st_size if not f.is_symlink() and f.is_file() else 0
    return total


def session_folder(path):
    """The session folder of path: itself if it holds core-0000.jsonl, else the newest session
    folder in it (a recording root). Raises FileNotFoundError."""
    path = pathlib.Path(path)
    if (path / "core-0000.jsonl").is_file():
        return path
    if path.is_dir():
        sessions = sorted(p for p in path.iterdir() if (p / "core-0000.jsonl").is_file())
        if sessions:
            return sessions[-1]
    raise FileNotFoundError(f"{path}: not a recorded session (no core-0000.jsonl) nor a folder of them")

