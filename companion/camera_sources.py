"""Camera frame sources for the service, and the detector's work on one frame.

A source is named by one string (``camera.source`` in the config):

* ``sitl:HOST:PORT`` — the simulator's frame stream (``companion-sitl camera --images``): we
  connect over TCP (and reconnect); each frame is a 24-byte header
  ``struct "<4sqIHHB3x"``: magic ``CMF1``, capture time on the autopilot's IMU clock (us, int64),
  payload length, width, height, encoding (0: raw BGR8 rows, 1: JPEG), then the payload;
* ``frames:FOLDER`` or an existing folder — image files and ``frames.csv`` with columns
  ``time_usec,file`` (the capture time on the autopilot's IMU clock, as ``companion run``'s own
  recording writes it), each frame handed over when the autopilot's IMU time reaches it;
* anything else — an OpenCV ``VideoCapture`` device, file or stream (``/dev/video0``, ``0``,
  ``rtsp://…``, ``video.mp4``), read by a thread; each frame is stamped at its arrival on our
  monotonic clock minus ``camera.latency_s`` and mapped to the autopilot's clock through
  TIMESYNC (frames before TIMESYNC converges are not used).

:func:`detect_frame` is what runs off the event loop (one worker thread): decode, the
detector in the windows the SINS prediction gives, and the JSON-ready result record
:meth:`companion.session.Session.on_frame_detection` takes.
"""

import csv
import dataclasses
import os
import pathlib
import re
import stat
import struct
import sys
import threading
import time

import cv2
import numpy as np

from companion.photogrammetry.landmarks import detect
from companion.photogrammetry.pose import predict
from companion.reasons import Reason

HEADER = struct.Struct("<4sqIHHB3x")
MAGIC = b"CMF1"
RAW_BGR8, JPEG = 0, 1
MAX_FRAME_BYTES = 4096 * 4096 * 3  # a header announcing more is a broken stream, not a frame
# what OpenCV's FFmpeg and GStreamer back ends open as a network or file URL
URL_SCHEMES = ("rtsp", "rtsps", "rtmp", "rtmps", "http", "https", "udp", "tcp", "rtp", "srt", "file")


@dataclasses.dataclass(frozen=True)
class Source:
    """kind: "sitl", "folder" or "capture"; host, port (sitl); folder (Path); target (capture:
    an int device index or a path/URL string)."""

    kind: str
    host: str | None = None
    port: int | None = None
    folder: pathlib.Path | None = None
    target: object = None


def parse_source(text, base_dir="."):
    """The Source a ``camera.source`` string names (relative folders against base_dir).
    Raises ValueError with what is wrong."""
    if not isinstance(text, str) or not text:
        raise ValueError(f"expected a source string, got {text!r}")
    m = re.fullmatch(r"sitl:(.+):(\d+)", text)
    if m:
        port = int(m.group(2))
        if not 0 < port < 65536:
            raise ValueError(f"port {port} out of range")
        return Source("sitl", host=m.group(1), port=port)
    folder_text = text[len("frames:"):] if text.startswith("frames:") else text
    folder = pathlib.Path(base_dir) / folder_text
    if text.startswith("frames:") or folder.is_dir():
        if not (folder / "frames.csv").is_file():
            raise ValueError(f"{folder} has no frames.csv (columns time_usec,file)")
        return Source("folder", folder=folder.resolve())
    return Source("capture", target=int(text) if text.isdigit() else _capture_target(text, base_dir))


def _capture_target(text, base_dir):
    """A VideoCapture source string as far as it can be checked without opening it: a URL of a
    known scheme, a GStreamer pipeline (``... ! appsink``), or a device or video file that exists
    (relative to base_dir). A typo (``frmaes:x``, ``rstp://``, a path that is not there) is a
    ValueError here rather than a camera that never opens, said nowhere."""
    m = re.match(r"([A-Za-z][A-Za-z0-9+.-]*):(//)?", text)
    if " ! " in text:
        return text  # a GStreamer pipeline: only OpenCV can tell
    if m and m.group(2):
        if m.group(1).lower() not in URL_SCHEMES:
            raise ValueError(f"unknown URL scheme {m.group(1)!r} in {text!r} "
                             f"(known: {', '.join(URL_SCHEMES)})")
        return text
    if m and not text.startswith(("/", ".")):
        raise ValueError(f"unknown source kind {m.group(1) + ':'!r} in {text!r}; expected sitl:HOST:PORT, "
                         "frames:FOLDER, a folder with frames.csv, a device (/dev/video0 or its index), "
                         "a video file or a URL")
    path = pathlib.Path(base_dir) / text
    try:
        mode = path.stat().st_mode
    except OSError as exc:
        raise ValueError(f"{path}: {exc.strerror or exc} (not a device, a video file, a folder with "
                         "frames.csv or a URL)") from None
    if not (stat.S_ISCHR(mode) or stat.S_ISREG(mode)):
        raise ValueError(f"{path} is neither a device nor a video file")
    if not os.access(path, os.R_OK):
        raise ValueError(f"{path} cannot be read by this user")
    return text


def check_device_index(index):
    """None, or why a VideoCapture device index cannot be a camera here (Linux: /dev/video<N>)."""
    if sys.platform.startswith("linux") and not os.path.exists(f"/dev/video{index}"):
        return f"device index {index}: there is no /dev/video{index}"
    return None


def read_frames_csv(folder):
    """[(time_usec, Path)] of a frames folder, in time order. Raises ValueError naming the line."""
    path = pathlib.Path(folder) / "frames.csv"
    rows = []
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None or [h.strip() for h in header] != ["time_usec", "file"]:
            raise ValueError(f"{path} line 1: expected the header time_usec,file, got {header!r}")
        for line_no, row in enumerate(reader, start=2):
            if len(row) != 2:
                raise ValueError(f"{path} line {line_no}: expected 2 columns, got {len(row)}")
            try:
                time_usec = int(row[0])
            except ValueError:
                raise ValueError(f"{path} line {line_no}: time_usec {row[0]!r} is not an integer") from None
            rows.append((time_usec, pathlib.Path(folder) / row[1].strip()))
    rows.sort(key=lambda r: r[0])
    return rows


class StreamParser:
    """Incremental parser of the sitl frame stream: feed bytes, get (time_usec, width, height,
    encoding, payload) frames. A bad header raises ValueError (the caller drops the connection)."""

    def __init__(self):
        self._buf = bytearray()

    def feed(self, data):
        self._buf += data
        frames = []
        while len(self._buf) >= HEADER.size:
            magic, time_usec, n, width, height, encoding = HEADER.unpack_from(self._buf)
            if magic != MAGIC:
                raise ValueError(f"bad frame magic {bytes(magic)!r}")
            if n > MAX_FRAME_BYTES or encoding not in (RAW_BGR8, JPEG):
                raise ValueError(f"bad frame header (length {n}, encoding {encoding})")
            if len(self._buf) < HEADER.size + n:
                break
            payload = bytes(self._buf[HEADER.size:HEADER.size + n])
            del self._buf[:HEADER.size + n]
            frames.append((time_usec, width, height, encoding, payload))
        return frames


MAX_IMAGE_FILE_BYTES = 64 << 20  # a frame file; a camera's frame is a few MB at most


def declared_size(data):
    """(width, height) an encoded image's header declares (PNG, JPEG, BMP), read without
    decoding it, or None for another format or a header that says nothing. A 1 MB PNG may declare
    20000 x 20000 pixels - 1.2 GB once decoded: the size is checked before cv2 decodes it."""
    data = bytes(data[:1 << 16]) if not isinstance(data, bytes) else data
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 24 and data[12:16] == b"IHDR":
        return struct.unpack(">II", data[16:24])
    if data[:2] == b"BM" and len(data) >= 26:
        w, h = struct.unpack("<ii", data[18:26])
        return abs(w), abs(h)
    if data[:2] == b"\xff\xd8":
        i = 2
        while i + 9 <= len(data):
            if data[i] != 0xFF:
                return None
            marker = data[i + 1]
            if marker == 0xFF:  # fill byte
                i += 1
                continue
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
                i += 2
                continue
            length = struct.unpack(">H", data[i + 2:i + 4])[0]
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # a start of frame
                h, w = struct.unpack(">HH", data[i + 5:i + 9])
                return w, h
            i += 2 + length
    return None


def _size_ok(data, width, height):
    """Whether an encoded image declares exactly width x height (an unknown format: no)."""
    return declared_size(data) == (width, height)


def decode(width, height, encoding, payload):
    """A stream frame's BGR image (H, W, 3) uint8, or None if it does not decode (or its JPEG
    declares another size than the header's: it is not decoded at all)."""
    if encoding == RAW_BGR8:
        if len(payload) != width * height * 3:
            return None
        return np.frombuffer(payload, dtype=np.uint8).reshape(height, width, 3)
    if not _size_ok(payload, width, height):
        return None
    image = cv2.imdecode(np.frombuffer(payload, dtype=np.uint8), cv2.IMREAD_COLOR)
    if image is None or image.shape[:2] != (height, width):
        return None
    return image


def read_image(path, size=None):
    """A frame file as BGR (H, W, 3) uint8, or None if it cannot be read. size: (width, height)
    the camera gives: a file that is not a regular file, over MAX_IMAGE_FILE_BYTES, or whose
    header declares another size (or a format whose size cannot be read: PNG, JPEG, BMP only)
    is not decoded."""
    if size is None:
        return cv2.imread(str(path), cv2.IMREAD_COLOR)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
        with os.fdopen(fd, "rb") as f:
            st = os.fstat(f.fileno())
            if not stat.S_ISREG(st.st_mode) or st.st_size > MAX_IMAGE_FILE_BYTES:
                return None
            data = f.read(MAX_IMAGE_FILE_BYTES + 1)
    except OSError:
        return None
    if not _size_ok(data, *size):
        return None
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    return image if image is not None and image.shape[:2] == (size[1], size[0]) else None


def detect_frame(image, prior, camera, mount, landmark_map):
    """The detector on one BGR frame (None: it did not decode) in the windows of the prior's
    prediction (a photogrammetry Prior, or None for a full-frame search): the record
    {"reason", "uv_px", "sigma_px"} (three [u, v] / [su, sv] or None each)."""
    if image is None:
        return {"reason": Reason.BAD_IMAGE.value, "uv_px": None, "sigma_px": None}
    prediction = None if prior is None else predict(prior, camera, mount, landmark_map)
    det = detect(image, camera, landmark_map, prediction)
    uv, sigma = [], []
    for name in landmark_map.names:
        d = det.detections.get(name)
        uv.append(None if d is None else [float(x) for x in d.uv_px])
        sigma.append(None if d is None else [float(x) for x in np.broadcast_to(d.sigma_px, (2,))])
    return {"reason": det.reason.value, "uv_px": uv, "sigma_px": sigma}


class CaptureReader:
    """A cv2.VideoCapture read by a thread: ``latest()`` gives the newest (arrival ns, image)
    not yet taken (older ones are dropped and counted in ``dropped``); ``error`` says why the
    capture stopped (it is reopened every ``reopen_s``)."""

    def __init__(self, target, clock_ns=time.monotonic_ns, reopen_s=1.0):
        self.target, self.clock_ns, self.reopen_s = target, clock_ns, reopen_s
        self.dropped = self.frames = 0
        self.error = None
        self._latest = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="camera", daemon=True)
        self._thread.start()

    def latest(self):
        with self._lock:
            item, self._latest = self._latest, None
        return item

    def close(self):
        self._stop.set()
        self._thread.join(timeout=2.0)

    def _run(self):
        while not self._stop.is_set():
            capture = cv2.VideoCapture(self.target)
            if not capture.isOpened():
                self.error = f"cannot open {self.target!r}"
                self._stop.wait(self.reopen_s)
                continue
            self.error = None
            while not self._stop.is_set():
                ok, image = capture.read()
                if not ok:
                    self.error = f"{self.target!r}: no frame (end of stream or device lost)"
                    break
                now_ns = self.clock_ns()
                with self._lock:
                    if self._latest is not None:
                        self.dropped += 1
                    self._latest = (now_ns, image)
                    self.frames += 1
            capture.release()
            self._stop.wait(self.reopen_s)
