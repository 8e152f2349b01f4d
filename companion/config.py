"""Settings files -> frozen values, validated; every problem is a ConfigError naming file and key.

Sections (the service config of a later issue adds its own below, reusing the same helpers):

* **landmark map** (``landmarks.yaml``)::

      landmarks:
        R: {position_m: [n, e, d], diameter_m: 15.0, color: red}
        G: {position_m: [n, e, d], diameter_m: 15.0, color: green}
        B: {position_m: [n, e, d], diameter_m: 15.0, color: {h: [100, 130], s: [90, 255], v: [40, 255]}}

  positions in the touchdown frame (NED metres about the touchdown point); ``color`` is
  ``red``/``green``/``blue`` or an HSV box in OpenCV units (H 0-179, S and V 0-255; h lo > hi
  wraps through 0). Three distinct, non-collinear, non-overlapping discs of diameter > 0.
* **camera mount** (``mount.yaml``, or the same keys inline in the service config):
  ``rpy_deg: [r, p, y]`` (all zeros: optical axis along body x, image right along body y,
  image down along body z; ``[0, -5, 0]`` is tilted 5 deg down) and ``r_cb_b_m: [x, y, z]``,
  the camera relative to the IMU in body axes, m.
* **camera calibration**: the file OpenCV's calibration tools write (``camera_matrix``,
  ``distortion_coefficients``, ``image_width``, ``image_height``), read with
  ``cv2.FileStorage`` - never PyYAML, which cannot read ``!!opencv-matrix``. FileStorage
  raises ``SystemError`` or ``cv2.error`` on malformed text, keeps the first of two equal keys
  silently, and its parser is C++ fed with user files, so the text is pre-checked (size,
  encoding, format header, duplicate top-level keys) and parsed in a child process
  (``isolated=True``, the default): a crash there is a ConfigError, not a dead service.
* **pose prior** (``companion pose --prior``): ``x_m, y_m, z_m`` (touchdown NED),
  ``roll_deg, pitch_deg, yaw_deg`` and optional ``sigma_pos_m`` (default 30), ``sigma_att_deg``
  (default 5).

Default files ship in ``companion/data/`` (:data:`DATA_DIR`).
"""

import dataclasses
import hashlib
import json
import math
import os
import re
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import yaml

from companion import frames
from companion.errors import ConfigError
from companion.photogrammetry.camera import Camera, Mount
from companion.photogrammetry.landmarks import NAMED_COLORS, ColorRange, Landmark, LandmarkMap
from companion.photogrammetry.pose import Prior

DATA_DIR = Path(__file__).resolve().parent / "data"
DEFAULT_LANDMARKS = DATA_DIR / "landmarks.yaml"
DEFAULT_MOUNT = DATA_DIR / "mount.yaml"
DEFAULT_CALIBRATION = DATA_DIR / "camera.yaml"


# -- shared helpers -------------------------------------------------------------------------------

def type_name(value):
    return "null" if value is None else type(value).__name__


# The physical range of every number of the service config, by its dotted key: (lowest, highest,
# unit). number() checks every key it reads against this table, so a new key is bounded by adding
# one line here (or reading it with _bounded). A number outside is refused at check-config, named
# with its range, instead of raising at every IMU sample (1e200 m of position sigma limit, a 1e-9 s
# log interval); test_config checks that every numeric key of _SERVICE_SECTIONS has one.
RANGES = {
    "mavlink.imu_rate_hz": (10.0, 2000.0, "Hz"),
    "camera.latency_s": (0.0, 2.0, "s"),
    "camera.detection_sigma_px": (0.01, 100.0, "px"),
    "camera.focal_sd": (0.0, 0.2, ""),
    "camera.principal_point_sd_px": (0.0, 100.0, "px"),
    "camera.time_sd_ms": (0.0, 1000.0, "ms"),
    "camera.mount.sd_deg": (0.0, 10.0, "deg"),
    "touchdown.lat_deg": (-89.999, 89.999, "deg"),
    "touchdown.lon_deg": (-180.0, 180.0, "deg"),
    "touchdown.h_m": (-1000.0, 10000.0, "m (ellipsoidal)"),
    "imu.gyro_noise_dph_rthz": (1e-4, 1e4, "deg/h/rtHz"),
    "imu.gyro_bias_dph": (1e-3, 1e5, "deg/h"),
    "imu.accel_noise_mps2_rthz": (1e-7, 1.0, "m/s^2/rtHz"),
    "imu.accel_bias_mps2": (1e-6, 10.0, "m/s^2"),
    "filter.fusion_horizon_s": (0.0, 5.0, "s"),
    "filter.gate_probability": (0.5, 1.0 - 1e-12, ""),
    "filter.r_scale_max": (1.0, 1e4, ""),
    "filter.reset_after_s": (0.1, 600.0, "s"),
    "filter.reset_fixes": (3, 1000, ""),
    "output.rate_hz": (0.5, 200.0, "Hz"),
    "output.pos_sd_limit_m": (0.01, 10000.0, "m"),
    "output.pos_sd_floor_m": (0.0, 100.0, "m"),
    "output.min_fixes": (1, 10000, ""),
    "output.max_rejected_streak": (1, 10000, ""),
    "output.coast_limit_s": (0.01, 3600.0, "s"),
    "output.decision_height_m": (0.0, 10000.0, "m"),
    "service.log_interval_s": (0.5, 86400.0, "s"),
    "recording.max_part_mb": (0.01, 1e6, "MB"),
    "recording.max_total_mb": (0.01, 1e8, "MB"),
    "recording.frames_every": (0, 100000, ""),
}


def check_range(x, path, key, ranges=RANGES):
    """x if key has no range in ranges or x is within it; else ConfigError naming the range."""
    bounds = ranges.get(key)
    if bounds is not None and not bounds[0] <= x <= bounds[1]:
        lo, hi, unit = bounds
        raise ConfigError(path, key, f"must be within {lo:g}-{hi:g}{' ' + unit if unit else ''}, got {x!r}")
    return x


def number(value, path, key):
    """A finite float from a YAML scalar, within the key's RANGES if it has one, or ConfigError
    naming the key."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        hint = ""
        if isinstance(value, str):
            try:
                float(value)
            except ValueError:
                pass
            else:
                # PyYAML implements YAML 1.1, where "1e3" (no decimal point) is text
                hint = " (write exponents with a decimal point, e.g. 1.0e+3, or drop the quotes)"
        raise ConfigError(path, key, f"expected a number, got {type_name(value)} {value!r}{hint}")
    try:
        x = float(value)
    except OverflowError:
        x = math.inf
    if not math.isfinite(x):
        raise ConfigError(path, key, f"must be finite, got {value!r}")
    return check_range(x, path, key)


def vector(value, path, key, names):
    if not isinstance(value, list) or len(value) != len(names):
        raise ConfigError(path, key, f"expected a list of {len(names)} numbers "
                                     f"[{', '.join(names)}], got {type_name(value)} {value!r}")
    return tuple(number(v, path, f"{key}[{i}]") for i, v in enumerate(value))


def _mapping(value, path, key, allowed, required=()):
    if not isinstance(value, dict):
        raise ConfigError(path, key, f"expected a mapping with keys {', '.join(allowed)}, "
                                     f"got {type_name(value)}")
    for k in value:
        if k not in allowed:
            raise ConfigError(path, _join(key, k), f"unknown key; allowed: {', '.join(allowed)}")
    for k in required:
        if k not in value:
            raise ConfigError(path, _join(key, k), "missing")
    return value


def _join(prefix, key):
    return str(key) if not prefix else f"{prefix}.{key}"


def _duplicates(node, path, prefix=""):
    """Raise on a key given twice anywhere in a composed YAML node graph."""
    if isinstance(node, yaml.MappingNode):
        seen = {}
        for k, v in node.value:
            if isinstance(k, yaml.ScalarNode):
                line = k.start_mark.line + 1
                if k.value in seen:
                    raise ConfigError(path, _join(prefix, k.value),
                                      f"given twice (lines {seen[k.value]} and {line})")
                seen[k.value] = line
                _duplicates(v, path, _join(prefix, k.value))
    elif isinstance(node, yaml.SequenceNode):
        for i, v in enumerate(node.value):
            _duplicates(v, path, f"{prefix}[{i}]")


# libyaml's safe loader where PyYAML was built with it (its wheels are): ~10x faster than the
# pure-Python one, the same documents and errors
_YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


MAX_YAML_BYTES = 1 << 20  # a settings file is a few kB; a bigger one is not ours (or a mistake)


def read_regular_file(path, max_bytes):
    """The bytes of path, which must be a regular file of at most max_bytes; else ConfigError.
    A FIFO (which would block check-config until a writer comes), a device (``/dev/zero``: a read
    without end), a folder are refused before anything is read from them."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise ConfigError(path, None, f"cannot read: {exc.strerror or exc}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            kind = ("a FIFO" if stat.S_ISFIFO(st.st_mode) else "a folder" if stat.S_ISDIR(st.st_mode)
                    else "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode) else "a socket")
            raise ConfigError(path, None, f"is {kind}, not a regular file")
        if st.st_size > max_bytes:
            raise ConfigError(path, None, f"too large: {st.st_size} bytes, more than the {max_bytes} a file "
                                          "of this kind may be")
        with os.fdopen(fd, "rb", closefd=True) as f:
            fd = None
            raw = f.read(max_bytes + 1)
    except OSError as exc:
        raise ConfigError(path, None, f"cannot read: {exc.strerror or exc}") from None
    finally:
        if fd is not None:
            os.close(fd)
    if len(raw) > max_bytes:  # it grew while we read
        raise ConfigError(path, None, f"too large: more than the {max_bytes} bytes a file of this kind "
                                      "may be")
    return raw


def refuse_aliases(text, path):
    """ConfigError at the first YAML anchor or alias of text: no settings file needs them, and
    each alias re-walked by a check multiplies its work (a 547-byte file of 9 levels of 9
    aliases took 42 s; 12 levels about 8 h). One pass over the parser's events, linear in the
    text."""
    try:
        for event in yaml.parse(text, Loader=_YAML_LOADER):
            if isinstance(event, yaml.AliasEvent) or getattr(event, "anchor", None) is not None:
                mark = event.start_mark
                raise ConfigError(path, None, f"YAML anchors and aliases (&name, *name) are not accepted "
                                              f"(line {mark.line + 1}, column {mark.column + 1})")
    except yaml.YAMLError:
        return  # the loader reports it, with its position


def read_yaml(path):
    """Load a YAML settings file: a regular file of at most MAX_YAML_BYTES, UTF-8, a mapping,
    no anchors or aliases, no duplicate keys; else ConfigError."""
    raw = read_regular_file(path, MAX_YAML_BYTES)
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ConfigError(path, None, f"cannot read: {exc}") from None
    refuse_aliases(text, path)
    try:
        node = yaml.compose(text, Loader=_YAML_LOADER)
        data = yaml.load(text, Loader=_YAML_LOADER)  # a safe loader: plain data only
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        raise ConfigError(path, None, f"not valid YAML{where}: "
                                      f"{getattr(exc, 'problem', None) or exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(path, None, f"expected a mapping, got {type_name(data)}")
    _duplicates(node, path)
    return data


# -- landmark map ---------------------------------------------------------------------------------

LANDMARK_NAMES = ("R", "G", "B")
_LANDMARK_KEYS = ("position_m", "diameter_m", "color")


def _color(value, path, key):
    if isinstance(value, str):
        if value not in NAMED_COLORS:
            raise ConfigError(path, key, f"unknown colour {value!r}; use one of "
                                         f"{', '.join(NAMED_COLORS)} or {{h: [lo, hi], s: ..., v: ...}}")
        return NAMED_COLORS[value]
    _mapping(value, path, key, ("h", "s", "v"), ("h", "s", "v"))
    out = {}
    for ch, top in (("h", 179), ("s", 255), ("v", 255)):
        pair = value[ch]
        k = _join(key, ch)
        if (not isinstance(pair, list) or len(pair) != 2
                or not all(isinstance(x, int) and not isinstance(x, bool) for x in pair)):
            raise ConfigError(path, k, f"expected [lo, hi] integers, got {pair!r}")
        if not all(0 <= x <= top for x in pair):
            raise ConfigError(path, k, f"values must be within 0..{top}, got {pair!r}")
        if ch != "h" and pair[0] > pair[1]:
            raise ConfigError(path, k, f"lo must not exceed hi (only hue wraps), got {pair!r}")
        out[ch] = tuple(pair)
    return ColorRange(out["h"], out["s"], out["v"])


LANDMARK_RANGE_M = 1e5  # a landmark of the landing site lies within 100 km of its touchdown point
LANDMARK_DIAMETER_MAX_M = 1000.0


def _hue_set(h):
    """The hues (0-179) of a hue box, wrapping through 0 when h[0] > h[1]."""
    return set(range(h[0], h[1] + 1)) if h[0] <= h[1] else set(range(h[0], 180)) | set(range(0, h[1] + 1))


def _colors_overlap(a, b):
    """Whether two HSV boxes share a colour (hue, saturation and value all overlapping)."""
    return (bool(_hue_set(a.h) & _hue_set(b.h)) and a.s[0] <= b.s[1] and b.s[0] <= a.s[1]
            and a.v[0] <= b.v[1] and b.v[0] <= a.v[1])


def parse_landmarks(data, path, prefix="landmarks"):
    """LandmarkMap from the mapping under ``landmarks`` (data is that mapping's value)."""
    _mapping(data, path, prefix, LANDMARK_NAMES, LANDMARK_NAMES)
    lms = []
    for name in LANDMARK_NAMES:
        key = _join(prefix, name)
        entry = _mapping(data[name], path, key, _LANDMARK_KEYS, _LANDMARK_KEYS)
        pos = np.array(vector(entry["position_m"], path, _join(key, "position_m"), "ned"))
        for i, x in enumerate(pos):
            if not abs(x) <= LANDMARK_RANGE_M:
                raise ConfigError(path, _join(key, f"position_m[{i}]"), f"must be within "
                                  f"+-{LANDMARK_RANGE_M:g} m of the touchdown point, got {x!r}")
        diam = number(entry["diameter_m"], path, _join(key, "diameter_m"))
        if not 0.0 < diam <= LANDMARK_DIAMETER_MAX_M:
            raise ConfigError(path, _join(key, "diameter_m"),
                              f"must be > 0 and at most {LANDMARK_DIAMETER_MAX_M:g} m, got {diam!r}")
        lms.append(Landmark(name, pos, diam, _color(entry["color"], path, _join(key, "color"))))
    for a in range(3):
        for b in range(a + 1, 3):
            la, lb = lms[a], lms[b]
            if _colors_overlap(la.color, lb.color):
                raise ConfigError(path, _join(prefix, f"{lb.name}.color"),
                                  f"overlaps {la.name}'s colour: the detector could not tell them apart")
            gap = float(np.linalg.norm(la.position_w - lb.position_w))
            if gap <= 0.5 * (la.diameter_m + lb.diameter_m):
                raise ConfigError(path, _join(prefix, lb.name),
                                  f"overlaps {la.name}: centres {gap:.3g} m apart, discs "
                                  f"{la.diameter_m:g} and {lb.diameter_m:g} m across")
    p = np.array([lm.position_w for lm in lms])
    cross = np.linalg.norm(np.cross(p[1] - p[0], p[2] - p[0]))
    longest = max(np.linalg.norm(p[i] - p[j]) for i, j in ((0, 1), (1, 2), (0, 2)))
    # sine of the smallest possible angle, roughly: below 0.05 (3 deg) P3P has no geometry (written
    # so that a NaN - an overflow of the cross product - fails it too)
    if not cross / longest ** 2 >= 0.05:
        raise ConfigError(path, prefix, "the three landmarks are (nearly) collinear: "
                                        "P3P needs a triangle")
    return LandmarkMap(tuple(lms))


def load_landmarks(path=DEFAULT_LANDMARKS):
    """Read a landmarks.yaml (see the module docstring) into a LandmarkMap."""
    data = read_yaml(path)
    _mapping(data, path, "", ("landmarks",), ("landmarks",))
    return parse_landmarks(data["landmarks"], path)


# -- camera mount ---------------------------------------------------------------------------------

MOUNT_KEYS = ("rpy_deg", "r_cb_b_m", "sd_deg")
MOUNT_SD_DEG = 0.2  # the camera's alignment to the IMU, one sigma per axis, when not given


def parse_mount(data, path, prefix=""):
    """Mount from a mapping with ``rpy_deg`` and ``r_cb_b_m`` (both optional, default zeros) and
    ``sd_deg``, the alignment's one sigma per axis (default MOUNT_SD_DEG)."""
    _mapping(data, path, prefix or None, MOUNT_KEYS)
    rpy = vector(data.get("rpy_deg", [0.0, 0.0, 0.0]), path, _join(prefix, "rpy_deg"),
                  ("roll", "pitch", "yaw"))
    r = vector(data.get("r_cb_b_m", [0.0, 0.0, 0.0]), path, _join(prefix, "r_cb_b_m"), "xyz")
    for i, a in enumerate(rpy[:2]):
        if abs(a) > 90.0:
            raise ConfigError(path, _join(prefix, f"rpy_deg[{i}]"),
                              f"must be within +-90 deg, got {a!r}")
    sd_deg = number(data.get("sd_deg", MOUNT_SD_DEG), path, _join(prefix, "sd_deg"))
    if not 0.0 <= sd_deg <= 10.0:
        raise ConfigError(path, _join(prefix, "sd_deg"), f"must be within 0-10 deg, got {sd_deg!r}")
    return Mount(rpy, np.array(r), math.radians(sd_deg))


def load_mount(path=DEFAULT_MOUNT):
    """Read a mount.yaml into a Mount."""
    return parse_mount(read_yaml(path), path)


# -- camera calibration (cv2.FileStorage) ---------------------------------------------------------

CALIBRATION_KEYS = ("camera_matrix", "distortion_coefficients", "image_width", "image_height")
_MAX_CALIBRATION_BYTES = 1 << 20


def filestorage_keys(path, keys):
    """What cv2.FileStorage finds under each key of a file: a dict key -> {"kind": "missing" |
    "number" | "string" | "matrix" | "bad", ...}, or {"__error__": message}. Never raises.
    Runs in the child process of :func:`load_calibration` (JSON-serialisable result)."""
    import cv2

    out = {}
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        if not fs.isOpened():
            return {"__error__": "OpenCV cannot open it"}
        for key in keys:
            node = fs.getNode(key)
            if node.empty() or node.isNone():
                out[key] = {"kind": "missing"}
            elif node.isInt() or node.isReal():
                out[key] = {"kind": "number", "value": node.real(), "int": bool(node.isInt())}
            elif node.isString():
                out[key] = {"kind": "string", "value": node.string()[:80]}
            elif node.isMap():
                try:
                    m = node.mat()
                except Exception as exc:  # cv2.error, SystemError: OpenCV's own words
                    out[key] = {"kind": "bad", "value": _last_line(exc)}
                    continue
                if m is None:
                    out[key] = {"kind": "bad", "value": "not an opencv-matrix"}
                else:
                    out[key] = {"kind": "matrix", "shape": list(m.shape),
                                "value": [float(x) for x in m.reshape(-1)]}
            else:
                out[key] = {"kind": "bad", "value": "a sequence, not an opencv-matrix or number"}
        fs.release()
    except Exception as exc:  # FileStorage raises SystemError on unparsable text
        return {"__error__": _last_line(exc)}
    return out


def _last_line(exc):
    cause = exc.__cause__ or exc
    lines = str(cause).strip().splitlines() or [type(cause).__name__]
    return lines[-1][:300]


_CHILD = ("import json, sys\n"
          "from companion.config import filestorage_keys\n"
          "print(json.dumps(filestorage_keys(sys.argv[1], sys.argv[2:])))\n")


def _precheck_calibration(path):
    """The file's bytes, once they pass the checks OpenCV's parser is not trusted with."""
    raw = read_regular_file(path, _MAX_CALIBRATION_BYTES)  # not a FIFO or a device; size capped
    if b"\x00" in raw:
        raise ConfigError(path, None, "binary data (NUL bytes); expected an OpenCV YAML, "
                                      "XML or JSON calibration file")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(path, None, f"not UTF-8 text: {exc}") from None
    head = text.lstrip("\ufeff \t\r\n")
    if not (head.startswith("%YAML") or head.startswith("<?xml") or head.startswith("{")):
        raise ConfigError(path, None, "not an OpenCV FileStorage file: expected a '%YAML:1.0' "
                                      "header (or XML / JSON), as cv2.FileStorage writes")
    if head.startswith("%YAML"):
        seen = {}
        for i, line in enumerate(text.splitlines(), 1):
            # a top-level key, plain or quoted (FileStorage keeps the first of two silently)
            m = re.match(r"""(?:"([^"]*)"|'([^']*)'|([A-Za-z_][\w-]*))\s*:""", line)
            if m:
                name = next(g for g in m.groups() if g is not None)
                if name in seen:
                    raise ConfigError(path, name, f"given twice (lines {seen[name]} and {i})")
                seen[name] = i
    elif head.startswith("{"):
        _json_duplicates(text, path)
    else:
        _xml_duplicates(text, path)
    return raw


def _json_duplicates(text, path):
    """ConfigError on a key given twice in any object of a JSON calibration (or invalid JSON)."""
    def pairs(items):
        seen = set()
        for k, _ in items:
            if k in seen:
                raise ConfigError(path, k, "given twice")
            seen.add(k)
        return dict(items)

    try:
        json.loads(text, object_pairs_hook=pairs)
    except (ValueError, RecursionError) as exc:
        raise ConfigError(path, None, f"not valid JSON: {exc}") from None


def _xml_duplicates(text, path):
    """ConfigError on a top-level element given twice in an XML calibration (the children of
    opencv_storage), and on DOCTYPE / ENTITY declarations (entity expansion is not ours to run)."""
    if re.search(r"<!(DOCTYPE|ENTITY)", text, re.IGNORECASE):
        raise ConfigError(path, None, "XML with a DOCTYPE or ENTITY declaration: not a calibration file")
    body = re.sub(r"<!--.*?-->", "", text, flags=re.DOTALL)
    depth, seen = 0, {}
    for m in re.finditer(r"<(/?)([A-Za-z_][\w.-]*)[^>]*?(/?)>", body):
        closing, name, empty = m.groups()
        if closing:
            depth -= 1
            continue
        if depth == 1:
            line = body.count("\n", 0, m.start()) + 1
            if name in seen:
                raise ConfigError(path, name, f"given twice (lines {seen[name]} and {line})")
            seen[name] = line
        if not empty:
            depth += 1


def _read_filestorage(path, keys, isolated):
    if not isolated:
        return filestorage_keys(path, keys)
    try:
        # the child must import this very package, installed or not
        root = str(Path(__file__).resolve().parent.parent)
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
        res = subprocess.run([sys.executable, "-c", _CHILD, str(path), *keys],
                             capture_output=True, text=True, timeout=30, env=env)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise ConfigError(path, None, f"cannot run the OpenCV reader: {exc}") from None
    if res.returncode < 0:
        raise ConfigError(path, None, f"OpenCV crashed reading the file (signal {-res.returncode})")
    try:
        return json.loads(res.stdout.strip().splitlines()[-1])
    except (json.JSONDecodeError, IndexError):
        tail = (res.stderr.strip().splitlines() or ["no output"])[-1]
        raise ConfigError(path, None, f"OpenCV reader failed: {tail}") from None


def load_calibration(path=DEFAULT_CALIBRATION, *, isolated=True, parsed_sha256=None):
    """Read an OpenCV calibration file into a :class:`~companion.photogrammetry.camera.Camera`.

    Parameters
    ----------
    path : str or os.PathLike
    isolated : bool
        Parse in a child process (default), so that a crash of OpenCV's parser is a
        ConfigError; False parses in this process (still pre-checked, ~100x faster).
    parsed_sha256 : str or None
        The hex SHA-256 of bytes OpenCV has parsed before without crashing: a file of exactly
        those bytes is parsed in this process (its parser is deterministic). A replay saves
        the child's ~0.2 s (most of it importing cv2) this way.

    Raises
    ------
    ConfigError
        Unreadable, not a FileStorage file, a key missing, duplicated, mistyped, of the wrong
        shape, non-finite or out of range (focal lengths > 0, principal point inside the
        image, 4/5/8/12/14 distortion coefficients).
    """
    raw = _precheck_calibration(path)
    if parsed_sha256 is not None and hashlib.sha256(raw).hexdigest() == parsed_sha256:
        isolated = False
    got = _read_filestorage(path, CALIBRATION_KEYS, isolated)
    if "__error__" in got:
        raise ConfigError(path, None, f"OpenCV cannot parse it: {got['__error__']}")

    def need(key, kind):
        entry = got.get(key, {"kind": "missing"})
        if entry["kind"] == "missing":
            raise ConfigError(path, key, "missing")
        if entry["kind"] == "bad":
            raise ConfigError(path, key, f"unreadable: {entry['value']}")
        if entry["kind"] != kind:
            what = "an opencv-matrix" if kind == "matrix" else "a number"
            raise ConfigError(path, key, f"expected {what}, got a {entry['kind']}")
        return entry

    size = []
    for key in ("image_width", "image_height"):
        e = need(key, "number")
        v = e["value"]
        if not e["int"] or not 1 <= v <= 100_000:
            raise ConfigError(path, key, f"expected a positive integer (pixels), got {v!r}")
        size.append(int(v))
    e = need("camera_matrix", "matrix")
    if e["shape"] != [3, 3]:
        raise ConfigError(path, "camera_matrix", f"expected 3 x 3, got {e['shape']}")
    K = np.array(e["value"], dtype=float).reshape(3, 3)
    if not np.isfinite(K).all():
        raise ConfigError(path, "camera_matrix", "must be finite")
    if not (K[0, 0] > 0.0 and K[1, 1] > 0.0):
        raise ConfigError(path, "camera_matrix", f"focal lengths must be > 0, got "
                                                 f"fx={K[0, 0]!r}, fy={K[1, 1]!r}")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0.0:
        raise ConfigError(path, "camera_matrix", "expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
    if not (0.0 <= K[0, 2] <= size[0] and 0.0 <= K[1, 2] <= size[1]):
        raise ConfigError(path, "camera_matrix", f"principal point ({K[0, 2]:g}, {K[1, 2]:g}) "
                                                 f"outside the {size[0]} x {size[1]} image")
    e = need("distortion_coefficients", "matrix")
    dist = np.array(e["value"], dtype=float)
    if dist.size not in (4, 5, 8, 12, 14) or 1 not in e["shape"][:2]:
        raise ConfigError(path, "distortion_coefficients",
                          f"expected a vector of 4, 5, 8, 12 or 14 coefficients, got {e['shape']}")
    if not np.isfinite(dist).all():
        raise ConfigError(path, "distortion_coefficients", "must be finite")
    return Camera(K, dist, size[0], size[1])


def write_calibration(path, camera):
    """Write a Camera as an OpenCV calibration file (cv2.FileStorage, YAML)."""
    import cv2

    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    try:
        fs.write("image_width", int(camera.width_px))
        fs.write("image_height", int(camera.height_px))
        fs.write("camera_matrix", np.asarray(camera.K, dtype=float))
        fs.write("distortion_coefficients", np.asarray(camera.dist, dtype=float).reshape(1, -1))
    finally:
        fs.release()


# -- pose prior -----------------------------------------------------------------------------------

PRIOR_KEYS = ("x_m", "y_m", "z_m", "roll_deg", "pitch_deg", "yaw_deg", "sigma_pos_m",
              "sigma_att_deg")


def load_prior(path):
    """Read a PRIOR.yaml (the body pose in the touchdown frame, with optional sigmas)."""
    data = read_yaml(path)
    _mapping(data, path, None, PRIOR_KEYS, PRIOR_KEYS[:6])
    v = {k: number(data[k], path, k) for k in PRIOR_KEYS if k in data}
    for k, default in (("sigma_pos_m", 30.0), ("sigma_att_deg", 5.0)):
        v.setdefault(k, default)
        if not v[k] > 0.0:
            raise ConfigError(path, k, f"must be > 0, got {v[k]!r}")
    C_wb = frames.C_nb_from_euler(*(math.radians(v[k]) for k in ("roll_deg", "pitch_deg",
                                                                  "yaw_deg")))
    return Prior(np.array([v["x_m"], v["y_m"], v["z_m"]]), C_wb, v["sigma_pos_m"],
                 math.radians(v["sigma_att_deg"]))


# -- the service (companion run) ------------------------------------------------------------------

DEFAULT_SERVICE = DATA_DIR / "companion.yaml"
_SERVICE_SECTIONS = {
    "mavlink": ("connection", "system_id", "imu_message", "imu_rate_hz", "signing_key"),
    "camera": ("detections", "source", "latency_s", "calibration", "landmarks", "mount",
               "detection_sigma_px", "focal_sd", "principal_point_sd_px", "time_sd_ms"),
    "touchdown": ("lat_deg", "lon_deg", "h_m"),
    "imu": ("gyro_noise_dph_rthz", "gyro_bias_dph", "accel_noise_mps2_rthz", "accel_bias_mps2"),
    "filter": ("fusion_horizon_s", "gate_probability", "measurements", "baro_aiding", "r_scale_max",
               "reset_after_s", "reset_fixes", "transfer_alignment"),
    "output": ("rate_hz", "mode", "messages", "frame", "shadow", "pos_sd_limit_m", "pos_sd_floor_m",
               "min_fixes", "max_rejected_streak", "coast_limit_s", "decision_height_m", "go_around",
               "set_origin", "local_frame"),
    "service": ("state_dir", "log_interval_s", "status_socket"),
    "recording": ("dir", "max_part_mb", "max_total_mb", "frames_every"),
}
DEFAULT_STATUS_SOCKET = "/run/companion/status.sock"
# the fix noise budget's defaults (docs/photogrammetry.md "Noise budget"): what a real camera adds
# to a centroid beyond its own pixel noise, and a calibration that is good but not perfect
DETECTION_SIGMA_PX = 1.0
FOCAL_SD = 0.01
PRINCIPAL_POINT_SD_PX = 3.0
TIME_SD_MS = 10.0
_UNIX_PATH_MAX = 107  # sun_path is 108 bytes on Linux, with its terminating NUL


@dataclasses.dataclass(frozen=True)
class Service:
    """A loaded service config: the Session's settings and what the daemon itself needs.

    connection, detections: mavlink_io.Endpoint; state_dir: Path (the persisted reset counter);
    log_interval_s: how often the counters are logged; path: the file it came from;
    status_socket: Path of the Unix socket ``companion status`` reads; camera_source: the frame
    source string (None: detections only); camera_latency_s: capture-to-arrival delay of a source
    that does not stamp its frames; recording: None (off) or a Recording.
    """

    settings: object
    connection: object
    detections: object
    state_dir: Path
    log_interval_s: float
    path: Path
    status_socket: Path = Path(DEFAULT_STATUS_SOCKET)
    camera_source: str | None = None
    camera_latency_s: float = 0.05
    recording: object = None


@dataclasses.dataclass(frozen=True)
class Recording:
    """The ``recording`` section: dir (Path), max_part_mb, max_total_mb, frames_every (0: no
    frames kept)."""

    dir: Path
    max_part_mb: float = 64.0
    max_total_mb: float = 2048.0
    frames_every: int = 0


def _positive(section, key, path, default, prefix, integer=False):
    value = number(section.get(key, default), path, f"{prefix}.{key}")
    if not value > 0.0 or (integer and value != int(value)):
        raise ConfigError(path, f"{prefix}.{key}", f"must be a positive {'whole ' if integer else ''}"
                                                   f"number, got {value!r}")
    return int(value) if integer else value


def _non_negative(section, key, path, default, prefix):
    value = number(section.get(key, default), path, f"{prefix}.{key}")
    if value < 0.0:
        raise ConfigError(path, f"{prefix}.{key}", f"must be >= 0, got {value!r}")
    return value


def _whole(section, key, path, default, prefix):
    value = number(section.get(key, default), path, f"{prefix}.{key}")
    if value < 0 or value != int(value):
        raise ConfigError(path, f"{prefix}.{key}", f"must be a whole number >= 0, got {value!r}")
    return int(value)


def _choice(section, key, path, default, prefix, choices):
    value = section.get(key, default)
    if value not in choices:
        raise ConfigError(path, f"{prefix}.{key}", f"must be one of {', '.join(map(str, choices))}, "
                                                   f"got {value!r}")
    return value


def _endpoint(text, path, key):
    from companion import mavlink_io

    if not isinstance(text, str):
        raise ConfigError(path, key, f"expected a connection string, got {type_name(text)}")
    try:
        endpoint = mavlink_io.parse_connection(text)
    except ValueError as exc:
        raise ConfigError(path, key, str(exc)) from None
    if endpoint.kind == "serial" and mavlink_io.termios_speed(endpoint.baud) is None:
        raise ConfigError(path, key, f"{endpoint.baud} baud is not a standard serial speed "
                                     "(e.g. 57600, 115200, 460800, 921600)")
    return endpoint


def _file(section, key, path, prefix, default):
    """A file named relative to the config's folder, or the shipped default."""
    value = section.get(key)
    if value is None:
        return default
    if not isinstance(value, str):
        raise ConfigError(path, f"{prefix}.{key}", f"expected a file name, got {type_name(value)}")
    return (Path(path).parent / value).resolve()


def load_service(path=DEFAULT_SERVICE, *, parsed_sha256=None):
    """Read and validate the service config (``companion.yaml``; the shipped one documents every
    key). Every referenced file is loaded too, so a bad one stops start-up naming it.
    parsed_sha256: passed to :func:`load_calibration` (replay: the digest of the copy the
    recording made of a calibration the live service had parsed)."""
    from companion.consistency import MonitorConfig
    from companion.eskf import ImuNoise
    from companion.estimator import FilterConfig
    from companion.session import ServiceSettings
    from companion.vision import FixForm

    path = Path(path)
    data = read_yaml(path)
    _mapping(data, path, None, tuple(_SERVICE_SECTIONS), ("mavlink", "touchdown"))
    sections = {name: _mapping(data.get(name) or {}, path, name, keys)
                for name, keys in _SERVICE_SECTIONS.items()}
    mav, cam, td = sections["mavlink"], sections["camera"], sections["touchdown"]
    imu, flt, out, svc = sections["imu"], sections["filter"], sections["output"], sections["service"]
    rec = sections["recording"]
    if "connection" not in mav:
        raise ConfigError(path, "mavlink.connection", "missing")
    for k in ("lat_deg", "lon_deg", "h_m"):
        if k not in td:
            raise ConfigError(path, f"touchdown.{k}",
                              "missing (the surveyed touchdown point; h is ellipsoidal)")
    lat = number(td["lat_deg"], path, "touchdown.lat_deg")
    if not -90.0 < lat < 90.0:
        raise ConfigError(path, "touchdown.lat_deg", f"must be strictly between -90 and 90, got {lat!r}")
    touchdown = (math.radians(lat), math.radians(number(td["lon_deg"], path, "touchdown.lon_deg")),
                 number(td["h_m"], path, "touchdown.h_m"))
    deg_h = math.radians(1.0) / 3600.0
    noise = ImuNoise(_positive(imu, "gyro_noise_dph_rthz", path, 30.0, "imu") * deg_h,
                     _positive(imu, "accel_noise_mps2_rthz", path, 2e-3, "imu"),
                     _positive(imu, "gyro_bias_dph", path, 720.0, "imu") * deg_h,
                     _positive(imu, "accel_bias_mps2", path, 0.1, "imu"))
    measurements = _choice(flt, "measurements", path, 6, "filter", (5, 6))
    horizon = number(flt.get("fusion_horizon_s", 0.5), path, "filter.fusion_horizon_s")
    gate = number(flt.get("gate_probability", 0.999), path, "filter.gate_probability")
    r_scale_max = number(flt.get("r_scale_max", 16.0), path, "filter.r_scale_max")
    try:
        filter_config = FilterConfig(noise, fix_form=FixForm.XY_ATT if measurements == 5 else FixForm.XYZ_ATT,
                                     fusion_horizon=horizon, gate_probability=gate,
                                     monitor=MonitorConfig(r_scale_max=r_scale_max))
    except ValueError as exc:
        raise ConfigError(path, "filter", str(exc)) from None
    system_id = mav.get("system_id")
    if system_id is not None and (isinstance(system_id, bool) or not isinstance(system_id, int)
                                  or not 1 <= system_id <= 255):
        raise ConfigError(path, "mavlink.system_id", f"must be null or 1-255, got {system_id!r}")
    shadow = out.get("shadow", False)
    if not isinstance(shadow, bool):
        raise ConfigError(path, "output.shadow", f"expected true or false, got {shadow!r}")
    go_around, set_origin = out.get("go_around", False), out.get("set_origin", False)
    for key, value in (("go_around", go_around), ("set_origin", set_origin)):
        if not isinstance(value, bool):
            raise ConfigError(path, f"output.{key}", f"expected true or false, got {value!r}")
    baro_aiding, transfer = flt.get("baro_aiding", True), flt.get("transfer_alignment", True)
    for key, value in (("baro_aiding", baro_aiding), ("transfer_alignment", transfer)):
        if not isinstance(value, bool):
            raise ConfigError(path, f"filter.{key}", f"expected true or false, got {value!r}")
    from companion.mavlink_io import load_signing_key
    from companion.session import OUTPUT_MESSAGES

    messages = out.get("messages", ["VISION_POSITION_ESTIMATE", "VISION_SPEED_ESTIMATE"])
    if (not isinstance(messages, list) or not messages or len(set(messages)) != len(messages)
            or any(m not in OUTPUT_MESSAGES for m in messages)):
        raise ConfigError(path, "output.messages", f"must be a list of distinct names from "
                                                   f"{', '.join(OUTPUT_MESSAGES)}; got {messages!r}")
    signing_key = None
    if mav.get("signing_key") is not None:
        try:
            signing_key = load_signing_key(_file(mav, "signing_key", path, "mavlink", None))
        except ConfigError as exc:
            raise ConfigError(path, "mavlink.signing_key", str(exc)) from None
    settings = ServiceSettings(
        touchdown,
        dataclasses.replace(
            load_calibration(_file(cam, "calibration", path, "camera", DEFAULT_CALIBRATION),
                             parsed_sha256=parsed_sha256),
            focal_sd=_non_negative(cam, "focal_sd", path, FOCAL_SD, "camera"),
            principal_point_sd_px=_non_negative(cam, "principal_point_sd_px", path, PRINCIPAL_POINT_SD_PX,
                                                "camera")),
        parse_mount(cam.get("mount") or {}, path, "camera.mount"),
        load_landmarks(_file(cam, "landmarks", path, "camera", DEFAULT_LANDMARKS)),
        filter_config,
        imu_message=_choice(mav, "imu_message", path, "auto", "mavlink",
                            ("auto", "HIGHRES_IMU", "RAW_IMU", "SCALED_IMU")),
        imu_rate_hz=_positive(mav, "imu_rate_hz", path, 200.0, "mavlink"),
        output_rate_hz=_positive(out, "rate_hz", path, 30.0, "output"),
        output_frame=_choice(out, "frame", path, "ekf_origin", "output", ("ekf_origin", "touchdown")),
        local_frame=_choice(out, "local_frame", path, "auto", "output",
                            ("auto", "px4", "ardupilot", "tangent")),
        detection_sigma_px=_positive(cam, "detection_sigma_px", path, DETECTION_SIGMA_PX, "camera"),
        capture_time_sd=_non_negative(cam, "time_sd_ms", path, TIME_SD_MS, "camera") * 1e-3,
        reset_after_s=_positive(flt, "reset_after_s", path, 5.0, "filter"),
        reset_fixes=_positive(flt, "reset_fixes", path, 10, "filter", integer=True),
        pos_sd_limit_m=_positive(out, "pos_sd_limit_m", path, 10.0, "output"),
        pos_sd_floor_m=_non_negative(out, "pos_sd_floor_m", path, 0.2, "output"),
        min_fixes=_positive(out, "min_fixes", path, 5, "output", integer=True),
        max_rejected_streak=_positive(out, "max_rejected_streak", path, 5, "output", integer=True),
        coast_limit_s=(None if out.get("coast_limit_s") is None
                       else _positive(out, "coast_limit_s", path, None, "output")),
        system_id=system_id, shadow=shadow, baro_aiding=baro_aiding, transfer_alignment=transfer,
        output_mode=_choice(out, "mode", path, "fused", "output", ("fused", "camera")),
        decision_height_m=_non_negative(out, "decision_height_m", path, 30.0, "output"),
        messages=tuple(messages), signing_key=signing_key, go_around=go_around, set_origin=set_origin)
    if settings.output_rate_hz > settings.imu_rate_hz:  # an output instant is an IMU sample
        raise ConfigError(path, "output.rate_hz", "must not exceed mavlink.imu_rate_hz "
                          f"({settings.imu_rate_hz:g} Hz), got {settings.output_rate_hz:g}")
    detections = _endpoint(cam.get("detections", "udpin:127.0.0.1:14600"), path, "camera.detections")
    if detections.kind != "udpin":
        raise ConfigError(path, "camera.detections", "the detections stream is received on udpin:HOST:PORT")
    state_dir = svc.get("state_dir", "/var/lib/companion")
    if not isinstance(state_dir, str):
        raise ConfigError(path, "service.state_dir", f"expected a folder name, got {type_name(state_dir)}")
    status_socket = svc.get("status_socket", DEFAULT_STATUS_SOCKET)
    if not isinstance(status_socket, str) or not status_socket:
        raise ConfigError(path, "service.status_socket", f"expected a socket path, got {status_socket!r}")
    status_socket = (path.parent / status_socket).resolve()
    if len(str(status_socket).encode()) > _UNIX_PATH_MAX:
        raise ConfigError(path, "service.status_socket",
                          f"{status_socket} is longer than the {_UNIX_PATH_MAX} bytes of a Unix socket path")
    source = cam.get("source")
    if source is not None:
        from companion import camera_sources

        try:
            parsed = camera_sources.parse_source(source, path.parent)
        except ValueError as exc:
            raise ConfigError(path, "camera.source", str(exc)) from None
        if parsed.kind == "capture" and isinstance(parsed.target, int):
            problem = camera_sources.check_device_index(parsed.target)
            if problem is not None:
                raise ConfigError(path, "camera.source", problem)
    recording = None
    if rec.get("dir") is not None:
        if not isinstance(rec["dir"], str):
            raise ConfigError(path, "recording.dir", f"expected a folder name, got {type_name(rec['dir'])}")
        recording = Recording((path.parent / rec["dir"]).resolve(),
                              _positive(rec, "max_part_mb", path, 64.0, "recording"),
                              _positive(rec, "max_total_mb", path, 2048.0, "recording"),
                              _whole(rec, "frames_every", path, 0, "recording"))
    return Service(settings, _endpoint(mav["connection"], path, "mavlink.connection"), detections,
                   (path.parent / state_dir).resolve(),
                   _positive(svc, "log_interval_s", path, 10.0, "service"), path, status_socket,
                   camera_source=source,
                   camera_latency_s=_non_negative(cam, "latency_s", path, 0.05, "camera"),
                   recording=recording)
