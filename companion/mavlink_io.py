"""MAVLink at the edge: decode the autopilot's messages into core records, encode our outputs.

The live path's only pymavlink importer. MAVLink 2 only (the covariance and ``reset_counter`` of
the vision messages are MAVLink 2 extensions). Sources: the MAVLink common message set; what
ArduPilot actually sends is from ``GCS_MAVLINK::send_raw_imu()`` / ``send_highres_imu()`` in
ArduPilot's ``libraries/GCS_MAVLink/GCS_Common.cpp``; how the outputs are read, from ArduPilot's
``AP_GPS_MAV.cpp`` and ``AC_PrecLand_MAVLink.cpp`` and PX4's ``mavlink_receiver.cpp``
(``../shared/design/mavlink-anchors.md`` sections 1 and 4-5).

IMU messages, in order of preference (all body axes FRD, as both stacks send them):

=============  ==========================  ============================================
message        units on the wire           resolution it costs
=============  ==========================  ============================================
HIGHRES_IMU    float32 m/s^2, rad/s, us     float32: ~1e-6 relative
RAW_IMU        int16 mG, mrad/s, us         1 mG = 9.8 mm/s^2, 1 mrad/s = 0.057 deg/s
SCALED_IMU(n)  int16 mG, mrad/s, ms         as RAW_IMU, and 1 ms of time (warned)
=============  ==========================  ============================================

RAW_IMU's "raw" fields are, from ArduPilot, accel * 1000 / GRAVITY_MSS and gyro * 1000: already
scaled, not ADC counts; they are instantaneous samples at the stream rate, so the core takes them
as sampled rates, not increments.

Outputs (every encoder takes SI values with their frames in the names; the MAVLink scaling -
degE7, cdeg, the 21-element upper-right triangles - happens only here):

======================  ==================================================================
VISION_POSITION_EST.    position of the IMU point, roll/pitch/yaw, 6x6 pose covariance
VISION_SPEED_ESTIMATE   NED velocity, 3x3 covariance
ODOMETRY                LOCAL_NED or LOCAL_FRD pose, BODY_FRD twist, both 6x6 covariances,
                        estimator VIO, quality
ATT_POS_MOCAP           NED position, attitude quaternion, 6x6 pose covariance
GPS_INPUT               our absolute solution as a GNSS receiver (degE7, MSL, GPS week time)
LANDING_TARGET          the touchdown point: LOCAL_NED (PX4) or BODY_FRD (ArduPilot) position,
                        and the angles and distance seen from the IMU point
======================  ==================================================================

MAVLink 2 signing (optional, :func:`load_signing_key` and ``Codec(..., signing_key=...)``):
everything we encode is signed; every message received unsigned, wrongly signed or with a
timestamp the stream rules refuse is dropped and counted, **from any system** - the Session
takes the first HEARTBEAT of an autopilot from any system id as *the* autopilot, so letting
other systems in unsigned would let a spoofer in. Incoming signatures are checked here, not by
pymavlink's ``check_signature``, because that one records a stream's timestamp before it checks
the signature: one forged frame with the timestamp 2^48 - 1 would block the autopilot's stream
for good. The rules are the MAVLink C library's (``mavlink_signature_check``): signature first,
then the timestamp strictly newer than the last of its (link id, system, component) stream, a
new stream at most one minute behind our own timestamp. See ``docs/security.md``.
"""

import dataclasses
import hashlib
import hmac
import logging
import math
import operator
import os
import re
import stat
import struct
import time
import typing

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # a superset of common

from companion.errors import ConfigError
from companion.reasons import Reason

log = logging.getLogger(__name__)

GRAVITY_MSS = 9.80665  # ArduPilot's GRAVITY_MSS, the mG scale of RAW_IMU / SCALED_IMU
COMPONENT_ID = mavlink.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY  # 197
_HIGHRES_ACCEL_GYRO = 0x3F  # fields_updated bits 0-5: x/y/z acc, x/y/z gyro
IMU_MESSAGES = ("HIGHRES_IMU", "RAW_IMU", "SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3")

STATUSTEXT_LEN = 50  # characters a STATUSTEXT carries
SIGNING_KEY_LEN = 32  # bytes of the MAVLink 2 secret key
SIGNING_EPOCH_UNIX_S = 1_420_070_400  # 2015-01-01T00:00:00Z, the signing timestamp's origin
SIGNING_TIMESTAMP_MAX = (1 << 48) - 1  # 48 bits of 10 us
NEW_STREAM_WINDOW = 6_000_000  # a new stream may be one minute (in 10 us) behind our timestamp
MAX_SIGNING_STREAMS = 64  # (link id, system, component) streams remembered; a 65th is refused
_SIGNATURE_LEN = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN  # 13: link id, 6-byte timestamp, 6-byte hash
_KEY_FILE_MAX_BYTES = 4096
COUNTERS = ("bad_data", "received", "unknown_dropped", "unsigned_dropped", "bad_signature_dropped",
            "replay_dropped", "signed_unverified")  # Codec's counters, as Codec.counters() names them

GPS_EPOCH_UNIX_S = 315_964_800  # 1980-01-06T00:00:00Z, the start of GPS week 0
GPS_LEAP_SECONDS = 18  # GPS - UTC since 2017-01-01 (IERS Bulletin C; no new leap second since)
_GPS_WEEK_MS = 604_800_000


# -- signing key -------------------------------------------------------------------------------

def load_signing_key(path):
    """The 32-byte MAVLink 2 signing secret from a key file.

    The file is UTF-8 text holding one line (surrounding whitespace and the final newline are
    ignored):

    * exactly 64 hexadecimal digits: the secret itself, e.g. from ``openssl rand -hex 32``;
    * anything else: a passphrase; the secret is SHA-256 of its UTF-8 bytes - the key that
      MAVProxy's ``signing setup PASSPHRASE`` (one word, ASCII) and Mission Planner's
      "Mavlink Signing" dialog (UTF-8) derive from the same passphrase.

    Parameters
    ----------
    path : str or os.PathLike
        The key file.

    Returns
    -------
    bytes
        The 32-byte secret.

    Raises
    ------
    ConfigError
        Naming the file and what is wrong: missing or unreadable, readable or writable by others
        than its owner and group, larger than 4 kB, not UTF-8 text, empty, more than one line,
        all hexadecimal digits but not 64 of them (a truncated key, not a passphrase), or the
        all-zero secret (which SETUP_SIGNING uses to turn signing off).
    """
    try:
        # O_NONBLOCK: a FIFO must not block start-up until a writer comes (it is refused below)
        with open(os.open(path, os.O_RDONLY | os.O_NONBLOCK), "rb") as f:
            mode = os.fstat(f.fileno()).st_mode
            if not stat.S_ISREG(mode):
                raise ConfigError(path, None, "signing key file is not a regular file (a FIFO, a device "
                                              "or a folder)")
            raw = f.read(_KEY_FILE_MAX_BYTES + 1)
    except OSError as exc:
        raise ConfigError(path, None, f"signing key file cannot be read: {exc.strerror or exc}") from None
    if mode & (stat.S_IRWXO):
        raise ConfigError(path, None, f"signing key file is open to other users (mode "
                          f"{stat.S_IMODE(mode):04o}); chmod o-rwx it (0600 or 0640)")
    if len(raw) > _KEY_FILE_MAX_BYTES:
        raise ConfigError(path, None, f"signing key file is larger than {_KEY_FILE_MAX_BYTES} bytes: "
                          "not a key or a passphrase")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(path, None, f"signing key file is not UTF-8 text (byte {exc.start}); "
                          "write the key as 64 hex digits or a passphrase") from None
    lines = [line.strip() for line in text.strip().splitlines()]
    if not lines or not lines[0]:
        raise ConfigError(path, None, "signing key file is empty: expected 64 hex digits or a passphrase")
    if len(lines) > 1:
        raise ConfigError(path, None, f"signing key file has {len(lines)} lines: expected one line, "
                          "64 hex digits or a passphrase")
    line = lines[0]
    if re.fullmatch(r"[0-9A-Fa-f]{64}", line):
        secret = bytes.fromhex(line)
    elif re.fullmatch(r"(0[xX])?[0-9A-Fa-f]+", line):
        raise ConfigError(path, None, f"signing key file holds {len(line)} hex characters: a key is exactly "
                          "64 hex digits (32 bytes), without 0x; a passphrase must not be all hex digits")
    else:
        secret = hashlib.sha256(line.encode("utf-8")).digest()
    if secret == bytes(SIGNING_KEY_LEN):
        raise ConfigError(path, None, "signing key is all zeros, which SETUP_SIGNING uses to turn "
                          "signing off")
    return secret


def signing_timestamp_from_unix(unix_s):
    """The MAVLink 2 signing timestamp (int, 10 us since 2015-01-01 UTC, 48 bits) of a UNIX time
    in seconds; clamped to [0, 2^48 - 1] (a board without a real-time clock may boot in 1970)."""
    ticks = int((float(unix_s) - SIGNING_EPOCH_UNIX_S) * 100_000)
    return min(max(ticks, 0), SIGNING_TIMESTAMP_MAX)


# -- GPS time ----------------------------------------------------------------------------------

def gps_time_from_unix(unix_s, leap_s=GPS_LEAP_SECONDS):
    """GPS time (float s since 1980-01-06T00:00:00 GPS) of a UNIX time (UTC, s): GPS runs
    ``leap_s`` seconds ahead of UTC (18 s since 2017-01-01)."""
    return float(unix_s) - GPS_EPOCH_UNIX_S + leap_s


def gps_week_ms(gps_time_s):
    """(week, ms of week) of a GPS time in seconds, as GPS_INPUT carries them; rounded to the ms."""
    if not math.isfinite(gps_time_s) or gps_time_s < 0:
        raise ValueError(f"gps_time_s must be a finite time after the GPS epoch, got {gps_time_s!r}")
    week, ms = divmod(int(round(gps_time_s * 1000.0)), _GPS_WEEK_MS)
    return week, ms


class ImuSample(typing.NamedTuple):
    """One instantaneous IMU sample as the autopilot sent it, in SI.

    time_usec: the autopilot's IMU clock, us; omega_ib_b (3,) rad/s and f_ib_b (3,) m/s^2 as
    tuples of floats, body axes FRD; source: the message name; imu_id: the IMU instance.
    """

    time_usec: int
    omega_ib_b: tuple
    f_ib_b: tuple
    source: str
    imu_id: int


def imu_sample(msg):
    """An ImuSample from an IMU message, or the Reason it cannot be one.

    HIGHRES_IMU must flag all six accelerometer and gyro fields as updated
    (``incomplete_sample`` otherwise); non-finite values give ``non_finite``.
    """
    kind = msg.get_type()
    if kind == "HIGHRES_IMU":
        return _highres_sample(msg.time_usec, (msg.xgyro, msg.ygyro, msg.zgyro),
                               (msg.xacc, msg.yacc, msg.zacc), msg.fields_updated, getattr(msg, "id", 0))
    if kind == "RAW_IMU":
        sample = ImuSample(int(msg.time_usec), _mrad(msg), _milli_g(msg), kind, int(getattr(msg, "id", 0)))
    elif kind in ("SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3"):
        instance = {"SCALED_IMU": 0, "SCALED_IMU2": 1, "SCALED_IMU3": 2}[kind]
        sample = ImuSample(int(msg.time_boot_ms) * 1000, _mrad(msg), _milli_g(msg), kind, instance)
    else:
        raise ValueError(f"not an IMU message: {kind}")
    return _finite(sample)


def _highres_sample(time_usec, omega_ib_b, f_ib_b, fields_updated, imu_id):
    if fields_updated & _HIGHRES_ACCEL_GYRO != _HIGHRES_ACCEL_GYRO:
        return Reason.INCOMPLETE_SAMPLE
    return _finite(ImuSample(int(time_usec), omega_ib_b, f_ib_b, "HIGHRES_IMU", int(imu_id)))


def _finite(sample):
    values = sample.omega_ib_b + sample.f_ib_b
    # a finite sum has no NaN or inf in it (the one test a good sample needs)
    if not math.isfinite(sum(values)) and not all(map(math.isfinite, values)):
        return Reason.NON_FINITE
    return sample


def _mrad(msg):
    return (msg.xgyro * 1e-3, msg.ygyro * 1e-3, msg.zgyro * 1e-3)


def _milli_g(msg):
    scale = GRAVITY_MSS * 1e-3
    return (msg.xacc * scale, msg.yacc * scale, msg.zacc * scale)


def pressure_altitude_m(pressure_hpa):
    """ISA pressure altitude (m) of a static pressure (hPa): a barometric height above the
    1013.25 hPa level, to be referred to the ellipsoid before it aids the SINS."""
    return 44330.77 * (1.0 - (pressure_hpa / 1013.25) ** 0.190263)


# HEARTBEAT types that are never an autopilot, whatever their autopilot field says: ground
# stations, companion computers and the peripherals that send heartbeats of their own
NOT_A_VEHICLE = frozenset(getattr(mavlink, f"MAV_TYPE_{name}") for name in (
    "GCS", "ONBOARD_CONTROLLER", "GIMBAL", "ADSB", "CAMERA", "CHARGING_STATION", "FLARM", "SERVO",
    "ODID", "BATTERY", "PARACHUTE", "LOG", "OSD", "IMU", "GPS", "WINCH")
    if hasattr(mavlink, f"MAV_TYPE_{name}"))


def is_autopilot_heartbeat(msg):
    """Whether a HEARTBEAT says its sender is an autopilot (MAV_AUTOPILOT not INVALID, MAV_TYPE
    a vehicle, not a GCS or a peripheral). The Session takes the first such sender (its system
    and component) as *the* autopilot for good; see docs/security.md, "Whom we believe"."""
    return msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID and msg.type not in NOT_A_VEHICLE


def termios_speed(baud):
    """The termios speed constant of a baud rate (int), or None if the platform has none."""
    import termios

    return getattr(termios, f"B{int(baud)}", None)


_UPPER_6 = np.triu_indices(6)  # row-major: (0, 0), (0, 1) ... (0, 5), (1, 1) ...


def upper_triangle(cov):
    """The 21 elements of a 6 x 6 covariance's upper-right triangle, row-major, as MAVLink's
    pose covariance lays them out (diagonal at 0, 6, 11, 15, 18, 20). cov: (6, 6)."""
    return np.asarray(cov, dtype=float)[_UPPER_6].tolist()


def covariance_from_upper_triangle(values):
    """Inverse of :func:`upper_triangle`: (6, 6) nested lists."""
    cov = [[0.0] * 6 for _ in range(6)]
    k = 0
    for i in range(6):
        for j in range(i, 6):
            cov[i][j] = cov[j][i] = float(values[k])
            k += 1
    return cov


def _covariance21(cov):
    """The 21-element upper triangle of a (6, 6) covariance, or MAVLink's "unknown" (NaN first,
    zeros after) for None."""
    if cov is None:
        return [math.nan] + [0.0] * 20
    if len(cov) != 6 or any(len(row) != 6 for row in cov):
        raise ValueError("a pose or twist covariance must be (6, 6)")
    return upper_triangle(cov)


def _vector3(name, v):
    if v is None or len(v) != 3:
        raise ValueError(f"{name} must be a (3,) vector")
    return tuple(float(c) for c in v)


def _quaternion(name, q):
    if q is None or len(q) != 4:
        raise ValueError(f"{name} must be a (4,) scalar-first quaternion")
    return [float(c) for c in q]


def _crc16(data):
    """MAVLink's CRC-16/MCRF4XX of data (bytes): pymavlink's own, through fastcrc when installed."""
    return mavlink.mcrf4xx(data, 0xFFFF) if mavlink.mcrf4xx is not None else mavlink.x25crc(data).crc


# One whole unsigned MAVLink 2 frame of a message without array or string fields - the IMU,
# position and attitude messages, a datagram each - decoded as pymavlink decodes it, in a third
# of the time (its decode reorders, pads and checks every field in Python, and its constructors
# set each attribute in turn; here the attributes its constructor sets come from a template made
# by that constructor once per type); anything else (MAVLink 1, signed, fragments, arrays, a
# bad CRC) goes through pymavlink's parser, which owns every error path. Tested message for
# message, attribute for attribute, against pymavlink.
_V2_HEADER = 10  # magic, len, incompat, compat, seq, sysid, compid, msgid (3 bytes)
_V2_HEADER_STRUCT = struct.Struct("<BBBBBBBHB")
# the two outputs Codec._unsigned frames: their wire order is their fields' order (uint64, floats,
# uint8; the test compares the bytes with pymavlink's)
_VPE, _VSE = mavlink.MAVLink_vision_position_estimate_message, mavlink.MAVLink_vision_speed_estimate_message
_fast_plans = {}  # msgid -> _FastPlan, or None: pymavlink decodes that message


@dataclasses.dataclass(frozen=True, slots=True)
class _FastPlan:
    cls: type
    unpacker: object  # the payload's struct.Struct
    reorder: object  # wire order -> the constructor's order
    names: tuple  # the fields in the constructor's order
    crc_extra: bytes
    template: dict  # the attributes pymavlink's constructor sets


def _fast_plan(msgid):
    cls = mavlink.mavlink_map.get(msgid)
    if (cls is None or mavlink.MAVLINK_IGNORE_CRC or len(cls.orders) < 2 or any(n != 1 for n in cls.lengths)
            or any(t.startswith("char") for t in cls.fieldtypes)):
        return None
    return _FastPlan(cls, cls.unpacker, operator.itemgetter(*cls.orders), tuple(cls.fieldnames),
                     bytes([cls.crc_extra]), dict(vars(cls(*[0] * len(cls.fieldnames)))))


def _whole_frame(data):
    """(plan, payload padded to its full length) if data (bytes) is exactly one unsigned MAVLink 2
    frame of a plain message whose CRC checks; None for pymavlink's parser (see above)."""
    if len(data) < _V2_HEADER + 2 or data[0] != mavlink.PROTOCOL_MARKER_V2 or data[2] != 0 or (
            len(data) != _V2_HEADER + 2 + data[1]):
        return None
    msgid = data[7] | data[8] << 8 | data[9] << 16
    plan = _fast_plans.get(msgid, False)
    if plan is False:
        plan = _fast_plans[msgid] = _fast_plan(msgid)
    if plan is None or _crc16(data[1:-2] + plan.crc_extra) != data[-2] | data[-1] << 8:
        return None
    size = plan.unpacker.size
    payload = data[_V2_HEADER:-2]
    if len(payload) < size:  # MAVLink 2 trims trailing zero bytes
        payload += bytes(size - len(payload))
    return plan, payload[:size]  # longer: extensions newer than our dialect, ignored as pymavlink does


def _decode_whole_frame(data):
    """The message of data if data is exactly one unsigned MAVLink 2 frame of a plain message
    whose CRC checks; None for pymavlink's parser to handle (see above)."""
    data = bytes(data)
    frame = _whole_frame(data)
    if frame is None:
        return None
    plan, payload = frame
    attributes = dict(plan.template)
    attributes.update(zip(plan.names, plan.reorder(plan.unpacker.unpack(payload)), strict=True))
    buf = bytearray(data)
    header = mavlink.MAVLink_header(plan.cls.id, 0, data[3], data[1], data[4], data[5], data[6])
    attributes.update(_msgbuf=buf, _payload=buf[6:-2], _crc=data[-2] | data[-1] << 8, _header=header)
    msg = object.__new__(plan.cls)
    msg.__dict__ = attributes
    return msg


# HIGHRES_IMU's fields the service reads, by their place on the wire
_HIGHRES_IMU_ID = mavlink.MAVLINK_MSG_ID_HIGHRES_IMU
_HIGHRES_FIELDS = operator.itemgetter(*map(mavlink.MAVLink_highres_imu_message.ordered_fieldnames.index, (
    "time_usec", "xgyro", "ygyro", "zgyro", "xacc", "yacc", "zacc", "fields_updated", "id", "abs_pressure")))


def _signed_flag(msg):
    return bool(msg.get_header().incompat_flags & mavlink.MAVLINK_IFLAG_SIGNED)


class Codec:
    """pymavlink's MAVLink 2 parser and packer for one link, with optional signing and counters.

    ``feed(data)`` returns the messages decoded from bytes as they arrive (a packet split across
    reads is kept until complete) and accepted; nothing is raised for what arrives, everything
    refused is counted:

    ``bad_data``
        garbage bytes, bad CRCs, wrong lengths, bad flags (one count per bad stretch or frame).
        After a bad frame (and a wrongly signed one) the parser resumes at the next start marker
        inside it, so a valid frame that a false start had swallowed is still decoded.
    ``unknown_dropped``
        frames with a message id this dialect does not know: their CRC cannot be checked (its
        seed is per message), so they are not passed on, and parsing resumes inside them too.
    ``unsigned_dropped``, ``bad_signature_dropped``, ``replay_dropped``
        with a signing key only: unsigned frames (MAVLink 1 included), frames whose signature
        does not verify, and signed frames whose timestamp is refused (not newer than the last
        of its (link id, system, component) stream; a new stream more than a minute behind our
        timestamp; a 65th stream) - from every system.
    ``signed_unverified``
        without a key: signed frames accepted unchecked (the autopilot signs: it will drop our
        unsigned messages on a link where it enforces signing).
    ``received``
        messages accepted.

    Parameters
    ----------
    source_system : int
        Our system id (the autopilot's unless configured).
    source_component : int
        Our component id, 197 (MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY) by default.
    signing_key : bytes or None
        The 32-byte secret (:func:`load_signing_key`); None: no signing.
    link_id : int
        The signing link id of this link (0-255), part of our stream's identity at the receiver.
    signing_timestamp : int
        A stored signing timestamp (10 us since 2015) to start from if it is ahead of the clock:
        the MAVLink rule for boards without a real-time clock (:attr:`signing_timestamp`).
    clock : callable
        UNIX time in seconds (``time.time``); read only to stamp signatures.
    """

    def __init__(self, source_system, source_component=COMPONENT_ID, *, signing_key=None, link_id=0,
                 signing_timestamp=0, clock=time.time):
        self._mav = mavlink.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        # a separate parser that never holds the key: pymavlink's own check would record a forged
        # frame's timestamp before it checks the signature (see the module docstring)
        self._parser = mavlink.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        self._parser.robust_parsing = True
        if mavlink.MAVLINK_IGNORE_CRC:
            log.warning("MAV_IGNORE_CRC is set in the environment: pymavlink does not check CRCs")
        self._clock = clock
        self._key = None
        self._streams = {}  # (link id, system, component) -> last accepted signing timestamp
        if signing_key is not None:
            if not isinstance(signing_key, (bytes, bytearray)) or len(signing_key) != SIGNING_KEY_LEN:
                raise ValueError("signing_key must be 32 bytes (see load_signing_key)")
            if not 0 <= int(link_id) <= 255:
                raise ValueError(f"link_id must be 0-255, got {link_id!r}")
            self._key = bytes(signing_key)
            signing = self._mav.signing
            signing.secret_key = self._key
            signing.link_id = int(link_id)
            signing.sign_outgoing = True
            signing.timestamp = max(int(signing_timestamp), signing_timestamp_from_unix(clock()))
        self._statustext_id = 0
        self.highres_sender = None  # (system, component) highres_imu's fast path is for; None: any
        self.bad_data = 0
        self.received = 0
        self.unknown_dropped = 0
        self.unsigned_dropped = 0
        self.bad_signature_dropped = 0
        self.replay_dropped = 0
        self.signed_unverified = 0

    # -- receiving ---------------------------------------------------------------------------

    @property
    def signing(self):
        """True when a key is set: we sign, and accept only correctly signed messages."""
        return self._key is not None

    @property
    def signing_timestamp(self):
        """The next signing timestamp we send with (10 us since 2015; 0 without a key): store it
        now and then and pass it back as ``signing_timestamp`` after a restart."""
        return self._mav.signing.timestamp if self._key is not None else 0

    def counters(self):
        """Every counter by name (str -> int), for the Session's health counters."""
        return {name: getattr(self, name) for name in COUNTERS}

    def feed(self, data):
        """The messages decoded from the bytes data and accepted (a list; never raises)."""
        parser = self._parser
        good = []
        if parser.buf_index == len(parser.buf):  # nothing pending: data may be one whole frame
            msg = _decode_whole_frame(data)
            if msg is not None:  # unsigned (what _accept would say of it)
                if self._key is not None:
                    self.unsigned_dropped += 1
                    return good
                self.received += 1
                return [msg]
        msg = self._parse(data)
        while msg is not None:
            if self._accept(msg):
                good.append(msg)
            # an empty buffer holds no frame: pymavlink would say so in a few microseconds
            msg = self._parse(b"") if parser.buf_index < len(parser.buf) else None
        if parser.buf_index:
            # pymavlink frees its buffer only when it is emptied exactly; a stream whose reads
            # never end on a frame boundary would grow it for ever
            del parser.buf[:parser.buf_index]
            parser.buf_index = 0
        self.received += len(good)
        return good

    def highres_imu(self, data):
        """The message that comes 200 times a second, without a message object: (ImuSample or
        the Reason it is none, fields_updated, abs_pressure hPa, time_usec) if data is exactly one
        HIGHRES_IMU frame that :meth:`feed` would decode and accept (whole, unsigned, no key, CRC
        good, nothing pending) and, when :attr:`highres_sender` (system, component) is set, sent
        by it; counted as received. None otherwise, and data is untouched: feed it."""
        parser = self._parser
        if (self._key is not None or len(data) < _V2_HEADER + 2 or data[7] != _HIGHRES_IMU_ID
                or data[8] or data[9] or parser.buf_index != len(parser.buf)
                or (self.highres_sender is not None and (data[5], data[6]) != self.highres_sender)):
            return None
        frame = _whole_frame(bytes(data))
        if frame is None:
            return None
        plan, payload = frame
        values = _HIGHRES_FIELDS(plan.unpacker.unpack(payload))
        t, gx, gy, gz, ax, ay, az, fields_updated, imu_id, abs_pressure = values
        self.received += 1
        sample = _highres_sample(t, (gx, gy, gz), (ax, ay, az), fields_updated, imu_id)
        return sample, fields_updated, abs_pressure, t

    def _parse(self, data):
        """The next frame (or BAD_DATA marker) out of pymavlink's robust parser, or None."""
        parser = self._parser
        try:
            return parser.parse_char(data)
        except mavlink.MAVError:
            # robust parsing reports bad bytes as BAD_DATA messages; anything else is counted too
            self.bad_data += 1
            return None

    def _resume_inside(self, frame, start=1):
        """Put a refused frame's bytes back in front of the parser from its first start marker at
        or after ``start``, so that a real frame a false start had swallowed is found (the bytes
        before that marker cannot start a frame: they are part of what was counted)."""
        for i in range(start, len(frame)):
            if frame[i] in (mavlink.PROTOCOL_MARKER_V2, mavlink.PROTOCOL_MARKER_V1):
                parser = self._parser
                parser.buf[parser.buf_index:parser.buf_index] = bytes(frame[i:])
                return

    def _accept(self, msg):
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.bad_data += 1
            if msg.reason != "Bad prefix" and len(msg.data) > 1:
                self._resume_inside(msg.data)
            return False
        if isinstance(msg, mavlink.MAVLink_unknown):
            self.unknown_dropped += 1
            self._resume_inside(msg.get_msgbuf())
            return False
        if self._key is None:
            if _signed_flag(msg):
                self.signed_unverified += 1
            return True
        return self._verify(msg)

    def _verify(self, msg):
        """Accept a message only if it is correctly signed with a fresh timestamp (counted)."""
        buf = msg.get_msgbuf()
        if buf[0] != mavlink.PROTOCOL_MARKER_V2 or not _signed_flag(msg):
            self.unsigned_dropped += 1
            return False
        digest = hashlib.sha256(self._key + bytes(buf[:-6])).digest()[:6]
        if not hmac.compare_digest(digest, bytes(buf[-6:])):
            self.bad_signature_dropped += 1
            # a frame cut short borrows the next frame's first bytes; the CRC then passes one
            # time in 256 when the cut is inside it, the signature never: rescan, as after bad data
            self._resume_inside(buf)
            return False
        link_id = buf[-_SIGNATURE_LEN]
        timestamp = int.from_bytes(buf[-12:-6], "little")
        header = msg.get_header()
        stream = (link_id, header.srcSystem, header.srcComponent)
        last = self._streams.get(stream)
        if last is None:
            if len(self._streams) >= MAX_SIGNING_STREAMS or timestamp + NEW_STREAM_WINDOW < self._now():
                self.replay_dropped += 1
                return False
        elif timestamp <= last:
            self.replay_dropped += 1
            return False
        self._streams[stream] = timestamp
        signing = self._mav.signing
        signing.timestamp = max(signing.timestamp, timestamp)  # the MAVLink rule: adopt newer time
        return True

    def _now(self):
        """Our signing timestamp now: the clock's, unless what we sent or accepted is ahead."""
        return max(self._mav.signing.timestamp, signing_timestamp_from_unix(self._clock()))

    # -- sending -----------------------------------------------------------------------------

    def _pack(self, msg):
        """The bytes of msg, signed when a key is set, with the next sequence number."""
        mav = self._mav
        if self._key is not None:
            mav.signing.timestamp = min(self._now(), SIGNING_TIMESTAMP_MAX)
        data = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        return data

    def set_source_system(self, system_id):
        """Send as system_id from now on (the autopilot's, once its HEARTBEAT is known)."""
        self._mav.srcSystem = int(system_id)

    def statustext(self, severity, text):
        """STATUSTEXT bytes (MAV_SEVERITY severity) for a text of up to 50 characters, as a list;
        a longer one goes in 50-character chunks with the MAVLink 2 ``id`` / ``chunk_seq``
        extensions, which ground stations (MAVProxy, Mission Planner, QGroundControl) join."""
        data = text.encode("ascii", "replace")
        if len(data) <= STATUSTEXT_LEN:
            return [self._pack(self._mav.statustext_encode(int(severity), data))]
        self._statustext_id = self._statustext_id % 65535 + 1  # 0 means "not chunked"
        chunks = [data[k:k + STATUSTEXT_LEN] for k in range(0, len(data), STATUSTEXT_LEN)]
        return [self._pack(self._mav.statustext_encode(int(severity), chunk, self._statustext_id, seq))
                for seq, chunk in enumerate(chunks[:256])]

    def command_long(self, target_system, command, *params):
        """COMMAND_LONG ``command`` with up to 7 float params to the autopilot (component 1)."""
        values = [float(p) for p in params] + [0.0] * (7 - len(params))
        return self._pack(self._mav.command_long_encode(int(target_system), 1, int(command), 0, *values))

    def mission_request_int(self, target_system, seq):
        """MISSION_REQUEST_INT for mission item seq (the mission, not fence or rally)."""
        return self._pack(self._mav.mission_request_int_encode(int(target_system), 1, int(seq), 0))

    def set_gps_global_origin(self, target_system, lat, lon, alt_msl, time_usec=0):
        """SET_GPS_GLOBAL_ORIGIN: lat, lon rad (sent in degE7), alt_msl m above mean sea level
        (sent in mm), time_usec our clock (0: unknown)."""
        return self._pack(self._mav.set_gps_global_origin_encode(
            int(target_system), int(round(math.degrees(lat) * 1e7)), int(round(math.degrees(lon) * 1e7)),
            int(round(alt_msl * 1000.0)), int(time_usec)))

    def set_message_interval(self, target_system, message_id, interval_us):
        """COMMAND_LONG MAV_CMD_SET_MESSAGE_INTERVAL (511) to the autopilot (component 1)."""
        return self.command_long(target_system, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, message_id, interval_us)

    def heartbeat(self):
        """Our HEARTBEAT: an onboard controller, not an autopilot."""
        return self._pack(self._mav.heartbeat_encode(
            mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
            mavlink.MAV_STATE_ACTIVE))

    def vision_position_estimate(self, usec, r_n, rpy, cov21, reset_counter):
        """VISION_POSITION_ESTIMATE bytes: usec (int, our TIMESYNC clock), r_n (3,) m NED of the IMU
        point, rpy (3,) rad, cov21 (21,) the upper triangle of the covariance of (x, y, z, roll,
        pitch, yaw), row-major (:func:`upper_triangle` of a 6 x 6), reset_counter (0-255)."""
        fields = (int(usec), *map(float, r_n), *map(float, rpy))
        counter = int(reset_counter) & 0xFF
        if self._key is None:
            return self._unsigned(_VPE, _VPE.unpacker.pack(*fields, *cov21, counter))
        return self._pack(_VPE(*fields, list(map(float, cov21)), counter))

    def vision_speed_estimate(self, usec, v_n, cov9, reset_counter):
        """VISION_SPEED_ESTIMATE bytes: v_n (3,) m/s NED, cov9 (9,) its covariance (3 x 3) row-major."""
        fields = (int(usec), *map(float, v_n))
        counter = int(reset_counter) & 0xFF
        if self._key is None:
            return self._unsigned(_VSE, _VSE.unpacker.pack(*fields, *cov9, counter))
        return self._pack(_VSE(*fields, list(map(float, cov9)), counter))

    def _unsigned(self, cls, payload):
        """The unsigned frame of our message cls with this payload (its wire bytes), as pymavlink's
        pack makes it (MAVLink 2, trailing zeros trimmed, the next sequence number) without its
        message object: the outputs go 30 times a second, and that object is most of their cost."""
        mav = self._mav
        payload = payload.rstrip(b"\0") or payload[:1]
        frame = _V2_HEADER_STRUCT.pack(mavlink.PROTOCOL_MARKER_V2, len(payload), 0, 0, mav.seq, mav.srcSystem,
                                       mav.srcComponent, cls.id & 0xFFFF, cls.id >> 16) + payload
        mav.seq = (mav.seq + 1) % 256
        return frame + _crc16(frame[1:] + bytes([cls.crc_extra])).to_bytes(2, "little")

    def timesync(self, tc1, ts1):
        """TIMESYNC bytes (ns fields): a request has tc1 = 0."""
        return self._pack(self._mav.timesync_encode(int(tc1), int(ts1)))

    def odometry(self, usec, r_bo, q_ob, v_eb_b, omega_nb_b, pose_cov6, twist_cov6, reset_counter,
                 quality=0, frame_id=mavlink.MAV_FRAME_LOCAL_NED):
        """ODOMETRY bytes: the pose in the output frame o, the twist in the body frame.

        Parameters
        ----------
        usec : int
            Our TIMESYNC clock, us.
        r_bo : (3,) m
            The IMU point b in frame o: NED about the autopilot's origin for
            ``frame_id = MAV_FRAME_LOCAL_NED``, or our own FRD-style frame (e.g. the landmark map w,
            not north-aligned) for ``MAV_FRAME_LOCAL_FRD``, which PX4's EKF2 rotates into its own.
        q_ob : (4,)
            Attitude of b in o, scalar-first (MAVLink's w, x, y, z order; q_nb for LOCAL_NED).
        v_eb_b : (3,) m/s
            Velocity resolved in body FRD (``child_frame_id = MAV_FRAME_BODY_FRD``): C_bn @ v_eb_n.
        omega_nb_b : (3,) rad/s or None
            Body rates (roll, pitch, yaw speed); None sends NaN (unknown).
        pose_cov6 : (6, 6) or None
            Covariance of (x, y, z, roll, pitch, yaw) in o; None: unknown (NaN first element).
        twist_cov6 : (6, 6) or None
            Covariance of (vx, vy, vz, roll-, pitch-, yaw-speed) in b, e.g. C_bn P_v C_nb in the
            first 3 x 3 block; None: unknown.
        reset_counter : int
            0-255, wrapped.
        quality : int
            Percent: -1 failed, 0 unknown, 1 worst ... 100 best (clamped); ArduPilot gates on it
            (VISO_QUAL_MIN), PX4 on EKF2_EV_QMIN.
        frame_id : int
            MAV_FRAME_LOCAL_NED (1) or MAV_FRAME_LOCAL_FRD (20).
        """
        if frame_id not in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_FRD):
            raise ValueError(f"frame_id must be MAV_FRAME_LOCAL_NED (1) or MAV_FRAME_LOCAL_FRD (20), "
                             f"got {frame_id!r}")
        rates = (math.nan,) * 3 if omega_nb_b is None else _vector3("omega_nb_b", omega_nb_b)
        return self._pack(self._mav.odometry_encode(
            int(usec), int(frame_id), mavlink.MAV_FRAME_BODY_FRD, *_vector3("r_bo", r_bo),
            _quaternion("q_ob", q_ob), *_vector3("v_eb_b", v_eb_b), *rates, _covariance21(pose_cov6),
            _covariance21(twist_cov6),
            int(reset_counter) & 0xFF, mavlink.MAV_ESTIMATOR_TYPE_VIO, min(max(int(quality), -1), 100)))

    def att_pos_mocap(self, usec, q_nb, r_n, cov6):
        """ATT_POS_MOCAP bytes: q_nb (4,) scalar-first attitude, r_n (3,) m NED of the IMU point,
        cov6 (6, 6) of (x, y, z, roll, pitch, yaw) or None (unknown). ArduPilot takes it as vision;
        PX4 sends it to its mocap odometry, which EKF2 does not read."""
        return self._pack(self._mav.att_pos_mocap_encode(
            int(usec), _quaternion("q_nb", q_nb), *_vector3("r_n", r_n), _covariance21(cov6)))

    def gps_input(self, usec, lat, lon, alt_msl, v_eb_n, pos_h_sd, pos_v_sd, speed_sd=None, *,
                  gps_time_s=None, hdop=None, vdop=None, yaw=None, satellites_visible=0, gps_id=0,
                  fix_type=3):
        """GPS_INPUT bytes: our absolute solution presented as a GNSS receiver.

        Parameters
        ----------
        usec : int
            Our TIMESYNC clock, us (``time_usec``).
        lat, lon : float
            WGS-84 latitude and longitude of the IMU point, rad (sent in degE7, rounded).
        alt_msl : float
            Height above mean sea level, m (the geoid, not the ellipsoid: ArduPilot takes it as
            the GNSS altitude).
        v_eb_n : (3,) m/s or None
            NED velocity (vn, ve, vd); None sets the VEL_HORIZ and VEL_VERT ignore flags.
        pos_h_sd, pos_v_sd : float
            One-sigma horizontal and vertical position accuracy, m.
        speed_sd : float or None
            One-sigma speed accuracy, m/s; None sets SPEED_ACCURACY's ignore flag.
        gps_time_s : float or None
            GPS time, s since 1980-01-06 (:func:`gps_time_from_unix`), sent as week and ms of week;
            None sends week 0, which ArduPilot reads as "no GPS time" (no jitter correction,
            its clock not set from us).
        hdop, vdop : float or None
            Dilutions of precision; None sends UINT16_MAX with the ignore flag (ArduPilot's GPS
            checks such as GPS_HDOP_GOOD then see no HDOP).
        yaw : float or None
            Heading of the body x axis from north, rad (sent in cdeg, 1-36000, north = 36000);
            None sends 0, "not available".
        satellites_visible : int
            What to claim (ArduPilot's EKF GPS checks want at least 6).
        gps_id : int
            The GPS instance (ArduPilot: GPS_TYPE = 14 on that instance).
        fix_type : int
            3 = 3D fix.
        """
        if not (math.isfinite(lat) and abs(lat) <= math.pi / 2):
            raise ValueError(f"lat must be within [-pi/2, pi/2] rad, got {lat!r}")
        if not math.isfinite(lon):
            raise ValueError(f"lon must be finite, got {lon!r}")
        lon_deg = (math.degrees(lon) + 180.0) % 360.0 - 180.0
        ignore = 0
        if v_eb_n is None:
            vn = ve = vd = 0.0
            ignore |= mavlink.GPS_INPUT_IGNORE_FLAG_VEL_HORIZ | mavlink.GPS_INPUT_IGNORE_FLAG_VEL_VERT
        else:
            vn, ve, vd = _vector3("v_eb_n", v_eb_n)
        if speed_sd is None:
            speed_sd = 0.0
            ignore |= mavlink.GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY
        if hdop is None:
            hdop = 65535.0
            ignore |= mavlink.GPS_INPUT_IGNORE_FLAG_HDOP
        if vdop is None:
            vdop = 65535.0
            ignore |= mavlink.GPS_INPUT_IGNORE_FLAG_VDOP
        week, week_ms = (0, 0) if gps_time_s is None else gps_week_ms(gps_time_s)
        if yaw is None:
            yaw_cdeg = 0
        else:
            yaw_cdeg = int(round((math.degrees(yaw) % 360.0) * 100.0)) % 36000 or 36000
        return self._pack(self._mav.gps_input_encode(
            int(usec), int(gps_id), ignore, week_ms, week, int(fix_type), int(round(math.degrees(lat) * 1e7)),
            int(round(lon_deg * 1e7)), float(alt_msl), float(hdop), float(vdop), vn, ve, vd, float(speed_sd),
            float(pos_h_sd), float(pos_v_sd), int(satellites_visible), yaw_cdeg))

    def landing_target(self, usec, r_tb_b, r_to_n=None, q=(1.0, 0.0, 0.0, 0.0),
                       target_type=mavlink.LANDING_TARGET_TYPE_VISION_FIDUCIAL,
                       frame=mavlink.MAV_FRAME_LOCAL_NED):
        """LANDING_TARGET bytes for the touchdown point t, with ``position_valid = 1``.

        Parameters
        ----------
        usec : int
            Our TIMESYNC clock, us (PX4 maps it through TIMESYNC; ArduPilot uses arrival time).
        r_tb_b : (3,) m
            The touchdown point relative to the IMU point, body FRD. Gives ``distance`` = |r_tb_b|
            and the angles a downward camera would see (ArduPilot's PLND_ORIENT = down convention,
            line of sight (-tan angle_y, tan angle_x, 1)): angle_x = atan(y/z), angle_y = atan(-x/z);
            NaN when the point is not below (z <= 0). With ``frame = MAV_FRAME_BODY_FRD`` it is
            also x, y, z (what ArduPilot's precision landing reads).
        r_to_n : (3,) m or None
            The touchdown point in local NED about the autopilot's EKF origin: x, y, z with
            ``frame = MAV_FRAME_LOCAL_NED``, the only frame PX4 takes a position in (as the
            target's absolute local position, not one relative to the vehicle).
        q : (4,)
            Orientation of the touchdown frame in ``frame``, scalar-first (identity: the touchdown
            NED and the origin's NED differ only by the meridian convergence).
        target_type : int
            LANDING_TARGET_TYPE, VISION_FIDUCIAL (2) by default.
        frame : int
            MAV_FRAME_LOCAL_NED (1, PX4) or MAV_FRAME_BODY_FRD (12, ArduPilot).
        """
        x_b, y_b, z_b = _vector3("r_tb_b", r_tb_b)
        if frame == mavlink.MAV_FRAME_LOCAL_NED:
            xyz = _vector3("r_to_n", r_to_n)
        elif frame == mavlink.MAV_FRAME_BODY_FRD:
            xyz = (x_b, y_b, z_b)
        else:
            raise ValueError(f"frame must be MAV_FRAME_LOCAL_NED (1) or MAV_FRAME_BODY_FRD (12), "
                             f"got {frame!r}")
        if z_b > 0:
            angle_x, angle_y = math.atan(y_b / z_b), math.atan(-x_b / z_b)
        else:
            angle_x = angle_y = math.nan
        distance = math.sqrt(x_b * x_b + y_b * y_b + z_b * z_b)
        return self._pack(self._mav.landing_target_encode(
            int(usec), 0, int(frame), angle_x, angle_y, distance, 0.0, 0.0, *xyz, _quaternion("q", q),
            int(target_type), 1))


@dataclasses.dataclass(frozen=True, slots=True)
class Endpoint:
    """A MAVLink connection: kind 'udpin' | 'udpout' | 'tcp' | 'serial'; host and port for the
    network kinds; device and baud for serial."""

    kind: str
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    def __str__(self):
        """The connection string, as written in the config."""
        if self.kind == "serial":
            return f"{self.device},{self.baud}"
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{self.kind}:{host}:{self.port}"


def parse_connection(text):
    """Parse a MAVProxy-style connection string: ``udpin:0.0.0.0:14550``, ``udpout:HOST:PORT``,
    ``tcp:HOST:PORT`` or ``/dev/ttyAMA0,921600``. Raises ValueError naming what is wrong."""
    text = text.strip()
    if text.startswith("/"):
        device, _, baud = text.partition(",")
        if not baud.isdigit() or int(baud) <= 0:
            raise ValueError(f"serial connection {text!r}: expected DEVICE,BAUD, e.g. /dev/ttyAMA0,921600")
        return Endpoint("serial", device=device, baud=int(baud))
    kind, _, rest = text.partition(":")
    if kind not in ("udpin", "udpout", "tcp"):
        raise ValueError(f"connection {text!r}: expected udpin:HOST:PORT, udpout:HOST:PORT, "
                         "tcp:HOST:PORT or DEVICE,BAUD")
    host, _, port = rest.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"connection {text!r}: expected {kind}:HOST:PORT with a port 1-65535")
    return Endpoint(kind, host=host.strip("[]"), port=int(port))
