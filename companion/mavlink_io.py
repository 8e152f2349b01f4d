"""MAVLink at the edge: decode the autopilot's messages into core records, encode our outputs.

The live path's only pymavlink importer. MAVLink 2 only (the covariance and ``reset_counter`` of
the vision messages are MAVLink 2 extensions). Sources: the MAVLink common message set; what
ArduPilot actually sends is from ``GCS_MAVLINK::send_raw_imu()`` / ``send_highres_imu()`` in
ArduPilot's ``libraries/GCS_MAVLink/GCS_Common.cpp``.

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
"""

import dataclasses
import math

from pymavlink.dialects.v20 import ardupilotmega as mavlink  # a superset of common

from companion.reasons import Reason

GRAVITY_MSS = 9.80665  # ArduPilot's GRAVITY_MSS, the mG scale of RAW_IMU / SCALED_IMU
COMPONENT_ID = mavlink.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY  # 197
_HIGHRES_ACCEL_GYRO = 0x3F  # fields_updated bits 0-5: x/y/z acc, x/y/z gyro
IMU_MESSAGES = ("HIGHRES_IMU", "RAW_IMU", "SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3")


@dataclasses.dataclass(frozen=True, slots=True)
class ImuSample:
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
        if msg.fields_updated & _HIGHRES_ACCEL_GYRO != _HIGHRES_ACCEL_GYRO:
            return Reason.INCOMPLETE_SAMPLE
        sample = ImuSample(int(msg.time_usec), (msg.xgyro, msg.ygyro, msg.zgyro),
                           (msg.xacc, msg.yacc, msg.zacc), kind, int(getattr(msg, "id", 0)))
    elif kind == "RAW_IMU":
        sample = ImuSample(int(msg.time_usec), _mrad(msg), _milli_g(msg), kind, int(getattr(msg, "id", 0)))
    elif kind in ("SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3"):
        instance = {"SCALED_IMU": 0, "SCALED_IMU2": 1, "SCALED_IMU3": 2}[kind]
        sample = ImuSample(int(msg.time_boot_ms) * 1000, _mrad(msg), _milli_g(msg), kind, instance)
    else:
        raise ValueError(f"not an IMU message: {kind}")
    if not all(math.isfinite(v) for v in sample.omega_ib_b + sample.f_ib_b):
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


def termios_speed(baud):
    """The termios speed constant of a baud rate (int), or None if the platform has none."""
    import termios

    return getattr(termios, f"B{int(baud)}", None)


def upper_triangle(cov):
    """The 21 elements of a 6 x 6 covariance's upper-right triangle, row-major, as MAVLink's
    pose covariance lays them out (diagonal at 0, 6, 11, 15, 18, 20). cov: (6, 6)."""
    return [float(cov[i][j]) for i in range(6) for j in range(i, 6)]


def covariance_from_upper_triangle(values):
    """Inverse of :func:`upper_triangle`: (6, 6) nested lists."""
    cov = [[0.0] * 6 for _ in range(6)]
    k = 0
    for i in range(6):
        for j in range(i, 6):
            cov[i][j] = cov[j][i] = float(values[k])
            k += 1
    return cov


class Codec:
    """pymavlink's MAVLink 2 parser and packer for one link, with counters.

    ``feed(data)`` returns the messages decoded from bytes as they arrive (a packet split across
    reads is kept until complete); garbage and bad CRCs are counted in ``bad_data``, never raised.
    source_system: our system id (the autopilot's unless configured).
    """

    def __init__(self, source_system, source_component=COMPONENT_ID):
        self._mav = mavlink.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        self._mav.robust_parsing = True
        self.bad_data = 0
        self.received = 0

    def feed(self, data):
        """Decoded messages (without the bad-data markers) from the bytes data."""
        try:
            messages = self._mav.parse_buffer(data) or []
        except mavlink.MAVError:
            # robust parsing reports bad bytes as BAD_DATA messages; anything else is counted too
            self.bad_data += 1
            return []
        good = []
        for msg in messages:
            if msg.get_type() == "BAD_DATA":
                self.bad_data += 1
            else:
                good.append(msg)
        self.received += len(good)
        return good

    def set_source_system(self, system_id):
        """Send as system_id from now on (the autopilot's, once its HEARTBEAT is known)."""
        self._mav.srcSystem = int(system_id)

    def statustext(self, severity, text):
        """STATUSTEXT bytes (MAV_SEVERITY severity); text cut to the 50 characters it carries."""
        text = text[:50].encode("ascii", "replace")
        return self._mav.statustext_encode(int(severity), text).pack(self._mav)

    def set_message_interval(self, target_system, message_id, interval_us):
        """COMMAND_LONG MAV_CMD_SET_MESSAGE_INTERVAL (511) to the autopilot (component 1)."""
        return self._mav.command_long_encode(
            int(target_system), 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, float(message_id),
            float(interval_us), 0, 0, 0, 0, 0).pack(self._mav)

    def heartbeat(self):
        """Our HEARTBEAT: an onboard controller, not an autopilot."""
        return self._mav.heartbeat_encode(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                          0, 0, mavlink.MAV_STATE_ACTIVE).pack(self._mav)

    def vision_position_estimate(self, usec, r_n, rpy, cov6, reset_counter):
        """VISION_POSITION_ESTIMATE bytes: usec (int, our TIMESYNC clock), r_n (3,) m NED of the IMU
        point, rpy (3,) rad, cov6 (6, 6) of (x, y, z, roll, pitch, yaw), reset_counter (0-255)."""
        return self._mav.vision_position_estimate_encode(
            int(usec), *(float(c) for c in r_n), *(float(a) for a in rpy), upper_triangle(cov6),
            int(reset_counter) & 0xFF).pack(self._mav)

    def vision_speed_estimate(self, usec, v_n, cov3, reset_counter):
        """VISION_SPEED_ESTIMATE bytes: v_n (3,) m/s NED, cov3 (3, 3) row-major."""
        return self._mav.vision_speed_estimate_encode(
            int(usec), *(float(c) for c in v_n), [float(cov3[i][j]) for i in range(3) for j in range(3)],
            int(reset_counter) & 0xFF).pack(self._mav)

    def timesync(self, tc1, ts1):
        """TIMESYNC bytes (ns fields): a request has tc1 = 0."""
        return self._mav.timesync_encode(int(tc1), int(ts1)).pack(self._mav)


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
