"""Autopilot logs -> the IMU stream and the autopilot's own solution, in our frames and units.

:func:`read_log` reads one file and returns an :class:`AutopilotLog`: the IMU at its real rate in
body axes FRD (:class:`ImuStream`), the autopilot's navigation solution as time series
(:class:`Solution`: position, velocity v_eb_n, attitude q_nb, each on its own samples), the
flight modes and the GNSS fix where the log has them. Time ``t`` is in seconds from the log's
start (defined per format below) on the autopilot's clock; every array is numpy float64.

Formats, and what is converted (the message/topic names are the autopilot's):

=========  =====================================================================================
DataFlash  ArduPilot ``.bin``, decoded by pymavlink's ``DFReader``. t = TimeUS - the first
           TimeUS read. IMU: ``IMT`` instance 0 if logged (delta angle/velocity over DelaT/DelvT:
           increments), else ``IMU`` instance 0 (GyrX.. rad/s, AccX.. m/s^2, the filtered
           samples: rates). Both are body FRD as logged. Solution: ``POS`` Lat/Lng (deg) and
           Alt (m **above mean sea level**), velocity ``XKF1`` core 0 (EKF3) or ``NKF1`` (EKF2)
           VN/VE/VD m/s, attitude ``ATT`` Roll/Pitch/Yaw (deg, ZYX). Modes ``MODE`` (names from
           the vehicle type in ``MSG``), arming ``ARM``; GNSS ``GPS`` instance 0 Status/NSats.
ULog       PX4 ``.ulg``, decoded by pyulog. t = timestamp - the header's timestamp. IMU:
           ``sensor_combined`` gyro_rad / accelerometer_m_s2 are means over gyro_integral_dt /
           accelerometer_integral_dt (float s in the 2016 layout, uint32 us since): increments,
           each mean held over the whole interval from the previous record (so a dropped record
           is bridged by its successor's mean; without drops this is the logged integral).
           Solution: ``vehicle_global_position`` lat/lon (deg) and alt_ellipsoid (m,
           **ellipsoidal**) where logged, else alt (**MSL**) - PX4 publishes it whenever its
           EKF has a global origin, so a log without it has no global position (a bench log);
           velocity ``vehicle_local_position`` vx/vy/vz (NED) where v_xy_valid and v_z_valid;
           attitude ``vehicle_attitude`` q (FRD -> NED, scalar first: our q_nb).
           Modes ``vehicle_status`` nav_state/arming_state; GNSS ``vehicle_gps_position``.
tlog       MAVLink telemetry log (8-byte big-endian receive time in us, then one MAVLink 1 or 2
           packet). Only the autopilot's messages (first HEARTBEAT whose autopilot is not
           INVALID). IMU: the first of HIGHRES_IMU, RAW_IMU, SCALED_IMU, SCALED_IMU2,
           SCALED_IMU3 present (instance 0), decoded by :func:`companion.mavlink_io.imu_sample`
           as the live path does (mG, mrad/s -> SI): rates. Solution: GLOBAL_POSITION_INT
           (degE7, alt mm **MSL**, cm/s NED), ATTITUDE (rad, ZYX). Modes and arming from
           HEARTBEAT; GNSS GPS_RAW_INT. The messages carry the autopilot's boot time; it is
           put on the receive clock by the smallest (receive - boot) offset, and t = 0 is the
           first record's receive time. HEARTBEAT (no time field) is at its receive time.
ansfl      The real-flight CSV pair of Hurwitz & Klein (``*_xsens-imu1_120hz.csv`` with its
           ``*_gt_rtk_10hz.csv``, or the dataset's ``IMU_<n>.csv`` with ``GTExtended.csv``):
           LOG is the IMU file. t = its ``time`` column; the GT's ``time(millisecond)`` minus
           its first value is on the same axis (the dataset's authors cut both to a common
           start). IMU: Xsens DOT axes x forward, y left, z up (its accelerometer reads +g on
           z, its pitch is the opposite of the drone's), so FRD = (x, -y, -z); Gyr in deg/s
           -> rad/s, Acc m/s^2 with gravity: rates. The residual mounting (about 1 deg, from
           the Xsens's own roll/pitch against the drone's) is not corrected. Solution: latitude/
           longitude (deg), altitude_above_seaLevel (**MSL**), x/y/zSpeed (N, E, D m/s),
           roll/pitch/compass_heading (deg, ZYX, heading as true yaw).
=========  =====================================================================================

Bad files. An empty file, a file of another format, and a record that is wrong in the middle
of the file (bad header, undefined type, failed CRC, a number that does not parse) raise
:class:`~companion.errors.InputFileError` naming the file and the byte offset. A log cut short
(the log of a crash: its last record incomplete, or bytes after the last good record that no
later record follows) is read up to its last good record and :attr:`AutopilotLog.truncated`
says where; the caller warns and exits with its own status.
"""

import bisect
import contextlib
import dataclasses
import io
import math
import os
import re
import struct
import tempfile

import numpy as np

from companion.errors import InputFileError
from companion.strapdown import NavState

FORMATS = {".bin": "DataFlash", ".ulg": "ULog", ".tlog": "tlog", ".csv": "ansfl"}


@dataclasses.dataclass(frozen=True, slots=True)
class ImuStream:
    """The IMU as logged, at its real rate, body axes FRD.

    t: (n,) s. gyro_b, accel_b: (n, 3). With ``increments`` False they are omega_ib_b (rad/s)
    and f_ib_b (m/s^2) sampled at t; with ``increments`` True, delta-theta (rad) and delta-v
    (m/s) over (t[k-1], t[k]] (row 0 over its own logged interval ending at t[0]).
    source: the message or topic they came from.
    """

    t: np.ndarray
    gyro_b: np.ndarray
    accel_b: np.ndarray
    increments: bool
    source: str


@dataclasses.dataclass(frozen=True, slots=True)
class Track:
    """One quantity of the autopilot's solution: t (n,) s increasing, values (n, k), source."""

    t: np.ndarray
    values: np.ndarray
    source: str

    def covers(self, t):
        return len(self.t) > 0 and self.t[0] <= t <= self.t[-1]

    def at(self, t):
        """Linear interpolation at time t (s), inside the track: (k,)."""
        i = min(max(bisect.bisect_right(self.t, t) - 1, 0), len(self.t) - 2)
        if i < 0:
            return self.values[0].copy()
        t0, t1 = self.t[i], self.t[i + 1]
        w = 0.0 if t1 == t0 else (t - t0) / (t1 - t0)
        return (1.0 - w) * self.values[i] + w * self.values[i + 1]


@dataclasses.dataclass(frozen=True, slots=True)
class Solution:
    """The autopilot's own solution; a quantity the log does not have (validly) is None.

    position: Track of (lat rad, lon rad, h m); height: 'ellipsoidal' or 'msl' (what h is);
    velocity: Track of v_eb_n (3,) m/s; attitude: Track of q_nb (4,), scalar first.
    """

    position: Track | None
    height: str
    velocity: Track | None
    attitude: Track | None

    def q_nb_at(self, t):
        """Attitude at t (s): the normalised linear interpolation of the two neighbours (4,)."""
        q = self.attitude.at(t)
        return q / np.linalg.norm(q)

    def nav_state(self, t):
        """The solution at t (s) as a :class:`~companion.strapdown.NavState` (all three needed)."""
        lat, lon, h = self.position.at(t)
        return NavState(float(t), float(lat), float(lon), float(h), self.velocity.at(t),
                        self.q_nb_at(t))


@dataclasses.dataclass(frozen=True, slots=True)
class ModeChange:
    """From t (s) the autopilot is in ``mode`` (its own name for it), armed or not."""

    t: float
    mode: str
    armed: bool


@dataclasses.dataclass(frozen=True, slots=True)
class Truncation:
    """The log was read up to byte ``offset`` of ``size``; ``problem`` says what follows."""

    offset: int
    size: int
    problem: str


@dataclasses.dataclass(frozen=True, slots=True)
class AutopilotLog:
    """What :func:`read_log` returns. gps: Track of (fix type, satellites) or None; notes:
    sentences about what was converted, chosen or dropped (for the report). info: what the log
    says of itself (``hardware``, ``firmware``, ``vehicle``, ``sitl``: True, False or None when
    it cannot tell, ``reference``: what the solution is). messages: the autopilot's text messages
    ((t s, severity name, text)). extra: the records of the autopilot's vision fusion and of its
    IMU's health, by message or topic name: dict of column arrays, ``t`` among them
    (:mod:`companion.logs.autopilot_vision` reads them)."""

    path: str
    format: str
    imu: ImuStream
    solution: Solution
    modes: tuple
    gps: Track | None
    notes: tuple
    truncated: Truncation | None
    info: dict = dataclasses.field(default_factory=dict)
    messages: tuple = ()
    extra: dict = dataclasses.field(default_factory=dict)


# syslog severities (MAVLink MAV_SEVERITY, ULog's log level '0'..'7')
SEVERITIES = ("emergency", "alert", "critical", "error", "warning", "notice", "info", "debug")
# DataFlash records kept in AutopilotLog.extra (vision received, EKF3 innovations and test
# ratios, events such as the source-set changes, vibration); the ULog topics likewise
DF_EXTRA = ("VISP", "VISV", "VISO", "XKF3", "XKF4", "XKFS", "EV", "VIBE")
_FIRMWARE = re.compile(r"(Ardu\w+|APM:\w+) V")  # ArduPilot's first text: "ArduCopter V4.5.1 (...)"
ULOG_EXTRA = ("vehicle_visual_odometry", "estimator_innovation_test_ratios", "estimator_innovations",
              "estimator_status_flags", "estimator_status", "vehicle_imu_status", "ekf2_innovations")


def _columns(rows, t):
    """[dict] records -> dict of arrays of their numeric fields, with t (n,) s."""
    out = {"t": np.asarray(t, dtype=float)}
    for key in rows[0] if rows else ():
        try:
            out[key] = np.array([r.get(key) for r in rows], dtype=float)
        except (TypeError, ValueError):
            continue
    return out


def read_log(path):
    """Read an autopilot log (format from the extension, else from its first bytes).

    Raises InputFileError (file and byte offset) for a file that cannot be used; a truncated
    log is returned with ``truncated`` set.
    """
    path = os.fspath(path)
    if os.path.isdir(path):
        raise InputFileError(path, "is a folder, not an autopilot log")
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as exc:
        raise InputFileError(path, f"cannot read: {exc.strerror or exc}") from None
    if not data:
        raise _bad(path, 0, "empty file (0 bytes)")
    kind = FORMATS.get(os.path.splitext(path)[1].lower()) or sniff(data)
    if kind is None:
        raise _bad(path, 0, f"not a log format read here (DataFlash .bin, ULog .ulg, tlog, the "
                            f"ansfl CSV pair); it starts with {data[:8]!r}")
    return _READERS[kind](path, data)


def sniff(data):
    """The format of a log from its first bytes, or None."""
    if data.startswith(_ULOG_MAGIC):
        return "ULog"
    if data.startswith(_DF_FMT_HEADER):
        return "DataFlash"
    if len(data) > 8 and data[8] in (_MAV1, _MAV2):
        return "tlog"
    if data.startswith(_ANSFL_IMU_HEADER.encode()):
        return "ansfl"
    return None


def _bad(path, offset, problem):
    return InputFileError(path, f"at byte {offset}: {problem}")


def _no_field(path, what, exc):
    return InputFileError(path, f"the {what} have no field {exc}: a layout this reader does "
                                "not know")


def _end(path, data, offset, problem, step, marker, lead):
    """Where reading stopped before the end: a Truncation when no good record follows (a cut
    or a garbage tail), else InputFileError (corruption inside the file). step(data, pos) is
    the format's next-record offset from a record at pos, or None; a record can only start
    ``lead`` bytes before a match of the regex ``marker`` (searched in C: a tail of megabytes
    of padding is passed over quickly)."""
    for match in marker.finditer(data, offset + 1 + lead):
        pos = match.start() - lead
        nxt = step(data, pos)
        # three whole records in a row: garbage imitates one now and then, not three
        nxt = step(data, nxt) if nxt is not None and nxt < len(data) else None
        if nxt is not None and nxt < len(data) and step(data, nxt) is not None:
            raise _bad(path, offset, f"{problem} (good records follow at byte {pos}: the file is "
                                     "corrupt, not cut)")
    return Truncation(offset, len(data), problem)


@contextlib.contextmanager
def _quiet(notes, who):
    """pymavlink and pyulog print what they find odd; keep it as notes instead."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
        yield
    text = " ".join(out.getvalue().split())
    if text:
        notes.append(f"{who} said: {text[:300]}")


def _q_from_rpy(rpy):
    """Quaternions q_nb (n, 4) of ZYX Euler angles rpy (n, 3) rad."""
    hr, hp, hy = (0.5 * rpy[:, i] for i in range(3))
    cr, sr, cp, sp, cy, sy = np.cos(hr), np.sin(hr), np.cos(hp), np.sin(hp), np.cos(hy), np.sin(hy)
    return np.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], -1)


def _track(t, values, source):
    """A Track of the samples with strictly increasing time (a repeated time stamp is dropped)."""
    t = np.asarray(t, dtype=float)
    if len(t) < 2:
        return None
    values = np.asarray(values, dtype=float).reshape(len(t), -1)
    keep = np.ones(len(t), dtype=bool)
    if len(t) > 1:
        keep[1:] = t[1:] > np.maximum.accumulate(t)[:-1]
    keep &= np.all(np.isfinite(values), axis=1) & np.isfinite(t)
    return Track(t[keep], values[keep], source) if keep.sum() >= 2 else None


def _means_to_increments(t, gyro, accel, gyro_dt, accel_dt):
    """Interval means (rad/s, m/s^2) -> increments over (t[k-1], t[k]]; row 0 over its own dt."""
    span = np.diff(t, prepend=t[0])
    span_g, span_a = span.copy(), span.copy()
    span_g[0], span_a[0] = gyro_dt[0], accel_dt[0]
    return gyro * span_g[:, None], accel * span_a[:, None]


def _mode_changes(times, modes, armed):
    out = []
    for t, mode, arm in zip(times, modes, armed, strict=True):
        if not out or out[-1].mode != mode or out[-1].armed != arm:
            out.append(ModeChange(float(t), mode, bool(arm)))
    return tuple(out)


def _imu_or_fail(path, t, gyro, accel, increments, source, what):
    if len(t) < 2:
        raise InputFileError(path, f"no IMU in the log ({what})")
    return ImuStream(np.asarray(t, float), np.asarray(gyro, float).reshape(-1, 3),
                     np.asarray(accel, float).reshape(-1, 3), increments, source)


# -- DataFlash ----------------------------------------------------------------------------------

_DF_FMT_HEADER = b"\xa3\x95\x80"
_DF_MARKER = re.compile(b"\xa3\x95")
_DF_FMT_LEN = 89


def _df_step(lengths):
    def step(data, pos):
        if pos + 3 > len(data) or data[pos] != 0xA3 or data[pos + 1] != 0x95:
            return None
        n = lengths.get(data[pos + 2])
        return pos + n if n is not None and pos + n <= len(data) else None
    return step


def _scan_dataflash(path, data):
    """Record framing from the FMT records: (end of the last good record, Truncation or None)."""
    lengths = {0x80: _DF_FMT_LEN}
    size, ofs = len(data), 0
    while ofs < size:
        if size - ofs < 3:
            problem = f"a record header cut after {size - ofs} bytes"
            break
        if data[ofs] != 0xA3 or data[ofs + 1] != 0x95:
            problem = f"no record header (A3 95) but {data[ofs:ofs + 2].hex(' ')}"
            break
        mtype = data[ofs + 2]
        n = lengths.get(mtype)
        if n is None:
            problem = f"record type {mtype} was not defined by an FMT record"
            break
        if ofs + n > size:
            problem = f"a record of {n} bytes cut after {size - ofs}"
            break
        if mtype == 0x80:
            if data[ofs + 4] < 3:
                problem = f"an FMT record with length {data[ofs + 4]}"
                break
            lengths[data[ofs + 3]] = data[ofs + 4]
        ofs += n
    else:
        return ofs, None
    if ofs == 0:
        raise _bad(path, 0, f"not a DataFlash log: {problem}")
    return ofs, _end(path, data, ofs, problem, _df_step(lengths), _DF_MARKER, 0)


def read_dataflash(path, data):
    """An ArduPilot DataFlash log (see the module docstring)."""
    from pymavlink import DFReader, mavutil

    if not data.startswith(_DF_FMT_HEADER):
        raise _bad(path, 0, f"not a DataFlash log: expected an FMT record (a3 95 80), found "
                            f"{data[:3].hex(' ')}")
    good, truncated = _scan_dataflash(path, data)
    notes = []
    with contextlib.ExitStack() as stack:
        name = path
        if good < len(data):
            # DFReader reads a file: give it the whole records only
            tmp = stack.enter_context(tempfile.NamedTemporaryFile(suffix=".bin"))
            tmp.write(data[:good])
            tmp.flush()
            name = tmp.name
        stack.enter_context(_quiet(notes, "DFReader"))
        try:
            reader = DFReader.DFReader_binary(name)
        except Exception as exc:  # pymavlink raises bare Exception (a bad FMT): the file's fault
            raise _bad(path, 0, f"pymavlink cannot read its formats: {exc}") from None
        stack.callback(reader.filehandle.close)
        rows = {k: [] for k in ("IMU", "IMT", "ATT", "POS", "XKF1", "NKF1", "MODE", "GPS", "ARM", "MSG",
                                "VER", "PARM", *DF_EXTRA)}
        mode_names = None
        while True:
            try:
                m = reader.recv_match(type=list(rows))
            except Exception as exc:  # a record its own FMT cannot unpack (found by fuzzing)
                offset = getattr(reader, "offset", 0)
                raise _bad(path, offset, f"pymavlink cannot read a record: {exc}") from None
            if m is None:
                break
            kind = m.get_type()
            if kind not in rows:
                continue
            d = m.to_dict()
            if kind == "PARM":  # only whether the simulator's parameters are there
                if str(d.get("Name", "")).startswith("SIM_") and not rows["PARM"]:
                    rows["PARM"].append(d)
                continue
            if kind in ("MSG", "EV", "VIBE") and "TimeUS" not in d:
                continue
            if kind != "VIBE" and d.get("I", d.get("C", 0)) != 0:
                continue  # instance 0 (IMU, GPS) and EKF core 0 only
            if kind == "MODE" and mode_names is None:
                mode_names = mavutil.mode_mapping_bynumber(reader.mav_type) or {}
            rows[kind].append(d)
    t0 = min((r[0].get("TimeUS", math.inf) for r in rows.values() if r), default=0)

    def col(kind, *names):
        try:
            return np.array([[r[n] for n in names] for r in rows[kind]], dtype=float).reshape(
                len(rows[kind]), len(names))
        except KeyError as exc:
            raise _no_field(path, f"{kind} records", exc) from None

    def times(kind):
        return (col(kind, "TimeUS")[:, 0] - t0) * 1e-6

    if len(rows["IMT"]) >= 2:
        t = times("IMT")
        dtheta, dv = _means_to_increments(
            t, col("IMT", "DelAX", "DelAY", "DelAZ") / col("IMT", "DelaT"),
            col("IMT", "DelVX", "DelVY", "DelVZ") / col("IMT", "DelvT"),
            col("IMT", "DelaT")[:, 0], col("IMT", "DelvT")[:, 0])
        imu = _imu_or_fail(path, t, dtheta, dv, True, "IMT[0]", "")
    else:
        imu = _imu_or_fail(path, times("IMU"), col("IMU", "GyrX", "GyrY", "GyrZ"),
                           col("IMU", "AccX", "AccY", "AccZ"), False, "IMU[0]",
                           "no IMU or IMT records of instance 0")
    pos = _track(times("POS"), np.column_stack([np.radians(col("POS", "Lat", "Lng")),
                                                col("POS", "Alt")]), "POS Lat/Lng/Alt")
    vkind = "XKF1" if rows["XKF1"] else "NKF1"
    vel = _track(times(vkind), col(vkind, "VN", "VE", "VD"), f"{vkind} VN/VE/VD")
    att = _track(times("ATT"), _q_from_rpy(np.radians(col("ATT", "Roll", "Pitch", "Yaw"))),
                 "ATT Roll/Pitch/Yaw")
    # the arming state at each MODE record: the last ARM record before it
    arm_t, arm_state = times("ARM"), col("ARM", "ArmState")[:, 0] != 0
    mode_t = times("MODE")
    armed = [arm_state[i - 1] if (i := bisect.bisect_right(arm_t, t)) else False for t in mode_t]
    names = [mode_names.get(int(n), f"Mode({int(n)})") for n in col("MODE", "ModeNum")[:, 0]]
    gps = _track(times("GPS"), col("GPS", "Status", "NSats"), "GPS Status/NSats") \
        if rows["GPS"] else None
    texts = [str(r.get("Message", "")) for r in rows["MSG"]]
    ver = rows["VER"][0] if rows["VER"] else {}
    info = {"firmware": ver.get("FWS") or next((x for x in texts if re.match(_FIRMWARE, x)), None),
            "hardware": next((x.split(" ")[0] for x in texts if re.match(r"\w+ [0-9A-F]{8,} ", x)), None)
            or (f"board type {ver['BT']}" if "BT" in ver else None),
            "vehicle": f"MAV_TYPE {reader.mav_type}" if getattr(reader, "mav_type", None) else None,
            "sitl": bool(rows["PARM"]) or any("SITL" in x for x in texts),
            "reference": "the autopilot's EKF (POS, XKF1/NKF1, ATT)",
            "t0_boot_us": None if t0 == math.inf else t0}
    messages = tuple(((r["TimeUS"] - t0) * 1e-6, None, str(r.get("Message", ""))) for r in rows["MSG"])
    extra = {k: _columns(rows[k], times(k)) for k in DF_EXTRA if rows[k]}
    return AutopilotLog(path, "DataFlash", imu, Solution(pos, "msl", vel, att),
                        _mode_changes(mode_t, names, armed), gps, tuple(notes), truncated, info,
                        messages, extra)


# -- ULog ---------------------------------------------------------------------------------------

_ULOG_MAGIC = b"ULog\x01\x12\x35"
_ULOG_TYPES = frozenset(b"BFIMPQARDLCSO")
_ULOG_MARKER = re.compile(b"[BFIMPQARDLCSO]")
_ULOG_TOPICS = ["sensor_combined", "vehicle_attitude", "vehicle_global_position",
                "vehicle_local_position", "vehicle_status", "vehicle_gps_position"]
# PX4 vehicle_status.nav_state values that have kept their meaning since 2016
_PX4_NAV_STATES = {0: "MANUAL", 1: "ALTCTL", 2: "POSCTL", 3: "AUTO_MISSION", 4: "AUTO_LOITER",
                   5: "AUTO_RTL", 10: "ACRO", 12: "DESCEND", 13: "TERMINATION", 14: "OFFBOARD",
                   15: "STAB", 17: "AUTO_TAKEOFF", 18: "AUTO_LAND", 19: "AUTO_FOLLOW_TARGET",
                   20: "AUTO_PRECLAND", 21: "ORBIT", 22: "AUTO_VTOL_TAKEOFF"}
_PX4_ARMED = 2  # vehicle_status.arming_state ARMING_STATE_ARMED, in every layout


def _ulog_step(data, pos):
    if pos + 3 > len(data):
        return None
    size = data[pos] | data[pos + 1] << 8
    if data[pos + 2] not in _ULOG_TYPES or not 0 < size <= 10000 or pos + 3 + size > len(data):
        return None
    return pos + 3 + size


def _scan_ulog(path, data):
    """Message framing after the 16-byte header: (end of the last good message, Truncation)."""
    size, ofs = len(data), 16
    subscribed = set()
    while ofs < size:
        if size - ofs < 3:
            problem = f"a message header cut after {size - ofs} bytes"
            break
        n, mtype = data[ofs] | data[ofs + 1] << 8, data[ofs + 2]
        if mtype not in _ULOG_TYPES or n == 0:
            problem = f"no ULog message type but {data[ofs + 2]:#04x} (size {n})"
            break
        if ofs + 3 + n > size:
            problem = f"a message of {n + 3} bytes cut after {size - ofs}"
            break
        if mtype == 0x41 and n >= 3:  # 'A': multi_id u8, msg_id u16, name
            subscribed.add(data[ofs + 4] | data[ofs + 5] << 8)
        elif mtype == 0x44 and (data[ofs + 3] | data[ofs + 4] << 8) not in subscribed:  # 'D'
            problem = f"data for message id {data[ofs + 3] | data[ofs + 4] << 8}, never subscribed"
            break
        ofs += 3 + n
    else:
        return ofs, None
    return ofs, _end(path, data, ofs, problem, _ulog_step, _ULOG_MARKER, 2)


def read_ulog(path, data):
    """A PX4 ULog (see the module docstring)."""
    from pyulog import ULog
    from pyulog.exceptions import ULogException

    if len(data) < 16 or not data.startswith(_ULOG_MAGIC):
        raise _bad(path, 0, f"not a ULog: expected the header {_ULOG_MAGIC!r}, found {data[:7]!r}")
    good, truncated = _scan_ulog(path, data)
    notes = []
    try:
        with _quiet(notes, "pyulog"):
            ulog = ULog(io.BytesIO(data[:good]), _ULOG_TOPICS + list(ULOG_EXTRA))
    except (ULogException, struct.error, ValueError) as exc:
        raise _bad(path, 16, f"pyulog cannot read it: {exc}") from None
    topics = {d.name: d.data for d in ulog.data_list if d.multi_id == 0}
    fields = {name: {f[2]: f[0] for f in fmt.fields} for name, fmt in ulog.message_formats.items()}
    t0 = ulog.start_timestamp

    def col(topic, *names):
        try:
            return np.column_stack([topics[topic][n].astype(float) for n in names])
        except KeyError as exc:
            raise _no_field(path, f"topic {topic}", exc) from None

    def times(topic):
        return (col(topic, "timestamp")[:, 0] - t0) * 1e-6

    if "sensor_combined" not in topics:
        raise InputFileError(path, "no IMU in the log (no sensor_combined topic)")
    # the 2016 layout logs the integration intervals as float seconds, later ones as uint32 us
    scale = 1.0 if fields["sensor_combined"]["gyro_integral_dt"] == "float" else 1e-6
    t = times("sensor_combined")
    dtheta, dv = _means_to_increments(
        t, col("sensor_combined", "gyro_rad[0]", "gyro_rad[1]", "gyro_rad[2]"),
        col("sensor_combined", "accelerometer_m_s2[0]", "accelerometer_m_s2[1]",
            "accelerometer_m_s2[2]"),
        col("sensor_combined", "gyro_integral_dt")[:, 0] * scale,
        col("sensor_combined", "accelerometer_integral_dt")[:, 0] * scale)
    imu = _imu_or_fail(path, t, dtheta, dv, True, "sensor_combined", "")
    dropped = int(np.sum(np.diff(t) > 1.5 * np.median(np.diff(t)))) if len(t) > 2 else 0
    if dropped:
        notes.append(f"sensor_combined: {dropped} intervals longer than 1.5 x the median "
                     "(records not logged); each is bridged by the next record's mean rate")
    if ulog.dropouts:
        notes.append(f"the logger reported {len(ulog.dropouts)} dropouts, "
                     f"{sum(d.duration for d in ulog.dropouts)} ms in all")
    pos, height = None, "msl"
    if "vehicle_global_position" in topics:
        gp = topics["vehicle_global_position"]
        ellipsoidal = "alt_ellipsoid" in gp
        height = "ellipsoidal" if ellipsoidal else "msl"
        alt = col("vehicle_global_position", "alt_ellipsoid" if ellipsoidal else "alt")
        pos = _track(times("vehicle_global_position"),
                     np.column_stack([np.radians(col("vehicle_global_position", "lat", "lon")),
                                      alt]),
                     f"vehicle_global_position lat/lon/{'alt_ellipsoid' if ellipsoidal else 'alt'}")
    if pos is None:
        notes.append("position: no vehicle_global_position (PX4 publishes it once its EKF has a "
                     "global origin)")
    vel = None
    if "vehicle_local_position" in topics:
        tl = times("vehicle_local_position")
        ok = np.all(col("vehicle_local_position", "v_xy_valid", "v_z_valid") != 0, axis=1)
        vel = _track(tl[ok], col("vehicle_local_position", "vx", "vy", "vz")[ok],
                     "vehicle_local_position vx/vy/vz")
        if vel is None:
            notes.append(f"velocity: vehicle_local_position is logged ({len(tl)} records) but its "
                         "velocity is never valid (v_xy_valid and v_z_valid)")
    else:
        notes.append("velocity: no vehicle_local_position")
    att = _track(times("vehicle_attitude"),
                 col("vehicle_attitude", "q[0]", "q[1]", "q[2]", "q[3]"), "vehicle_attitude q") \
        if "vehicle_attitude" in topics else None
    modes = ()
    if "vehicle_status" in topics:
        states = col("vehicle_status", "nav_state", "arming_state")
        modes = _mode_changes(times("vehicle_status"),
                              [_PX4_NAV_STATES.get(int(s), f"nav_state {int(s)}")
                               for s in states[:, 0]], states[:, 1] == _PX4_ARMED)
    gps = None
    if "vehicle_gps_position" in topics:
        gps = _track(times("vehicle_gps_position"),
                     col("vehicle_gps_position", "fix_type", "satellites_used"),
                     "vehicle_gps_position fix_type/satellites_used")
    meta = ulog.msg_info_dict
    hardware = meta.get("ver_hw")
    info = {"hardware": hardware, "firmware": " ".join(str(meta[k]) for k in ("sys_name", "ver_sw")
                                                          if meta.get(k)) or None,
            "vehicle": None, "sitl": None if hardware is None else "SITL" in str(hardware).upper(),
            "reference": "the autopilot's EKF (vehicle_global_position, vehicle_local_position, "
                         "vehicle_attitude)", "t0_boot_us": t0}
    messages = []
    for m in ulog.logged_messages:
        level = int(m.log_level) - ord("0") if isinstance(m.log_level, int) else None
        messages.append(((m.timestamp - t0) * 1e-6,
                         SEVERITIES[level] if level is not None and 0 <= level < 8 else None, m.message))
    extra = {k: {"t": times(k), **{n: v.astype(float) for n, v in topics[k].items()
                                   if np.issubdtype(v.dtype, np.number) or v.dtype == bool}}
             for k in ULOG_EXTRA if k in topics}
    return AutopilotLog(path, "ULog", imu, Solution(pos, height, vel, att), modes, gps,
                        tuple(notes), truncated, info, tuple(messages), extra)


# -- tlog ---------------------------------------------------------------------------------------

_MAV1, _MAV2 = 0xFE, 0xFD
_TLOG_MARKER = re.compile(b"[\xfd\xfe]")
_MAV_AUTOPILOT_INVALID = 8
_MAV_MODE_FLAG_SAFETY_ARMED = 128


def _tlog_record_end(data, pos):
    """End of the tlog record at pos (8-byte time + packet), None if no packet starts there."""
    if pos + 10 > len(data):
        return None
    magic, n = data[pos + 8], data[pos + 9]
    if magic == _MAV1:
        end = pos + 8 + 8 + n
    elif magic == _MAV2:
        end = pos + 8 + 12 + n + (13 if pos + 10 < len(data) and data[pos + 10] & 1 else 0)
    else:
        return None
    return end if end <= len(data) else None


def read_tlog(path, data):
    """A MAVLink telemetry log (see the module docstring)."""
    from pymavlink import mavutil
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from companion import mavlink_io
    from companion.reasons import Reason

    wanted = {mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_ATTITUDE,
              mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mavlink.MAVLINK_MSG_ID_GPS_RAW_INT,
              mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, mavlink.MAVLINK_MSG_ID_RAW_IMU,
              mavlink.MAVLINK_MSG_ID_SCALED_IMU, mavlink.MAVLINK_MSG_ID_SCALED_IMU2,
              mavlink.MAVLINK_MSG_ID_SCALED_IMU3, mavlink.MAVLINK_MSG_ID_STATUSTEXT,
              mavlink.MAVLINK_MSG_ID_VIBRATION}
    mav = mavlink.MAVLink(None)
    size, ofs = len(data), 0
    msgs = []  # (receive time s, message)
    truncated = None
    while ofs < size:
        end = _tlog_record_end(data, ofs)
        if end is None:
            if ofs + 10 <= size and data[ofs + 8] not in (_MAV1, _MAV2):
                problem = f"no MAVLink packet start (fe or fd) but {data[ofs + 8]:#04x}"
            else:
                problem = f"a record cut after {size - ofs} bytes"
            if ofs == 0:
                raise _bad(path, 0, f"not a tlog: {problem}")
            truncated = _end(path, data, ofs, problem, _tlog_record_end, _TLOG_MARKER, 8)
            break
        v2 = data[ofs + 8] == _MAV2
        msgid = (int.from_bytes(data[ofs + 15:ofs + 18], "little") if v2 else data[ofs + 13])
        if msgid in wanted:
            try:
                msg = mav.decode(bytearray(data[ofs + 8:end]))
            except mavlink.MAVError as exc:
                if ofs == 0:
                    raise _bad(path, 0, f"not a tlog: {exc}") from None
                truncated = _end(path, data, ofs, str(exc), _tlog_record_end, _TLOG_MARKER, 8)
                break
            msgs.append((int.from_bytes(data[ofs:ofs + 8], "big") * 1e-6, msg))
        ofs = end
    notes = []
    heartbeats = [m for _, m in msgs if m.get_type() == "HEARTBEAT"
                  and m.autopilot != _MAV_AUTOPILOT_INVALID]
    if heartbeats:
        system = (heartbeats[0].get_srcSystem(), heartbeats[0].get_srcComponent())
        msgs = [(rx, m) for rx, m in msgs if (m.get_srcSystem(), m.get_srcComponent()) == system]
        notes.append(f"the autopilot is system {system[0]}, component {system[1]}")
    if not msgs:
        raise InputFileError(path, "no autopilot messages in the tlog")
    rx0 = int.from_bytes(data[0:8], "big") * 1e-6
    present = {m.get_type() for _, m in msgs}
    source = next((k for k in mavlink_io.IMU_MESSAGES if k in present), None)
    if source is None:
        raise InputFileError(path, "no IMU in the log (no HIGHRES_IMU, RAW_IMU or SCALED_IMU*)")

    def boot_s(m):
        return m.time_usec * 1e-6 if hasattr(m, "time_usec") else m.time_boot_ms * 1e-3

    # boot clock -> receive clock: the smallest (receive - boot), the least delayed message; per
    # message type, as time_usec may be UNIX time where time_boot_ms is boot time
    offsets = {}
    for rx, m in msgs:
        if m.get_type() not in ("HEARTBEAT", "STATUSTEXT"):  # no time field: at their receive time
            kind, lag = m.get_type(), rx - boot_s(m) - rx0
            offsets[kind] = min(offsets.get(kind, lag), lag)
    imu_rows, refused = [], {}
    by_type = {}
    for rx, m in msgs:
        kind = m.get_type()
        if kind == source:
            sample = mavlink_io.imu_sample(m)
            if isinstance(sample, Reason):
                refused[sample] = refused.get(sample, 0) + 1
            elif sample.imu_id == 0:
                imu_rows.append((sample.time_usec * 1e-6 + offsets[kind], *sample.omega_ib_b,
                                 *sample.f_ib_b))
        else:
            by_type.setdefault(kind, []).append((rx, m))
    if refused:
        notes.append(f"{source}: refused " + ", ".join(f"{n} {r}" for r, n in refused.items()))
    imu_rows = np.array(imu_rows, dtype=float).reshape(-1, 7)
    imu = _imu_or_fail(path, imu_rows[:, 0], imu_rows[:, 1:4], imu_rows[:, 4:7], False, source,
                       f"no {source} of instance 0")
    gpi = by_type.get("GLOBAL_POSITION_INT", [])
    t_gpi = [boot_s(m) + offsets[m.get_type()] for _, m in gpi]
    pos = _track(t_gpi, [(math.radians(m.lat * 1e-7), math.radians(m.lon * 1e-7), m.alt * 1e-3)
                         for _, m in gpi], "GLOBAL_POSITION_INT lat/lon/alt")
    vel = _track(t_gpi, [(m.vx * 1e-2, m.vy * 1e-2, m.vz * 1e-2) for _, m in gpi],
                 "GLOBAL_POSITION_INT vx/vy/vz")
    att_msgs = by_type.get("ATTITUDE", [])
    att = _track([boot_s(m) + offsets[m.get_type()] for _, m in att_msgs],
                 _q_from_rpy(np.array([(m.roll, m.pitch, m.yaw) for _, m in att_msgs],
                                      dtype=float).reshape(-1, 3)), "ATTITUDE roll/pitch/yaw")
    beats = by_type.get("HEARTBEAT", [])
    modes = _mode_changes([rx - rx0 for rx, _ in beats],
                          [mavutil.mode_string_v10(m) for _, m in beats],
                          [bool(m.base_mode & _MAV_MODE_FLAG_SAFETY_ARMED) for _, m in beats])
    gps_msgs = by_type.get("GPS_RAW_INT", [])
    gps = _track([boot_s(m) + offsets[m.get_type()] for _, m in gps_msgs],
                 [(m.fix_type, m.satellites_visible) for _, m in gps_msgs],
                 "GPS_RAW_INT fix_type/satellites_visible") if gps_msgs else None
    texts = tuple((rx - rx0, SEVERITIES[m.severity] if 0 <= m.severity < 8 else None, m.text)
                  for rx, m in by_type.get("STATUSTEXT", []))
    beat = heartbeats[0] if heartbeats else None
    info = {"hardware": None, "firmware": next((x for _, _, x in texts if re.match(_FIRMWARE, x)),
                                               None),
            "vehicle": None if beat is None else f"MAV_TYPE {beat.type}, MAV_AUTOPILOT {beat.autopilot}",
            "sitl": None, "reference": "the autopilot's EKF (GLOBAL_POSITION_INT, ATTITUDE)"}
    info["hardware"] = next((x.split(" ")[0] for _, _, x in texts if re.match(r"\w+ [0-9A-F]{8,} ", x)), None)
    vib = by_type.get("VIBRATION", [])
    extra = {}
    if vib:
        extra["VIBRATION"] = {"t": np.array([rx - rx0 for rx, _ in vib]),
                              **{k: np.array([getattr(m, k) for _, m in vib], dtype=float)
                                 for k in ("vibration_x", "vibration_y", "vibration_z", "clipping_0",
                                           "clipping_1", "clipping_2")}}
    return AutopilotLog(path, "tlog", imu, Solution(pos, "msl", vel, att), modes, gps,
                        tuple(notes), truncated, info, texts, extra)


# -- the ansfl CSV pair: companion.logs.ansfl ----------------------------------------------------

_ANSFL_IMU_HEADER = "time,Euler_X,Euler_Y,Euler_Z,Acc_X,Acc_Y,Acc_Z,Gyr_X,Gyr_Y,Gyr_Z"


def read_ansfl(path, data):
    """The ansfl real-flight CSV pair, LOG being its IMU file (:mod:`companion.logs.ansfl`)."""
    from companion.logs import ansfl

    return ansfl.read_ansfl(path, data)


def ansfl_partner(path):
    """The ground-truth file of an ansfl IMU file (:func:`companion.logs.ansfl.ansfl_partner`)."""
    from companion.logs import ansfl

    return ansfl.ansfl_partner(path)


_READERS = {"DataFlash": read_dataflash, "ULog": read_ulog, "tlog": read_tlog, "ansfl": read_ansfl}
