"""MAVLink at the edge: every message round-trips through pymavlink with the right units and layout."""

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion import mavlink_io
from companion.reasons import Reason


def autopilot():
    """A pymavlink packer playing the autopilot (system 1, component 1)."""
    return mavlink.MAVLink(None, srcSystem=1, srcComponent=1)


def decode(data):
    codec = mavlink_io.Codec(1)
    messages = codec.feed(data)
    return messages, codec


def test_raw_imu_is_scaled_as_ardupilot_fills_it():
    ap = autopilot()
    # ArduPilot: accel * 1000 / GRAVITY_MSS (mG), gyro * 1000 (mrad/s), time in us since boot
    data = ap.raw_imu_encode(123_456_789, 12, -34, -1000, 5, -6, 700, 0, 0, 0).pack(ap)
    (msg,), _ = decode(data)
    s = mavlink_io.imu_sample(msg)
    assert s.time_usec == 123_456_789 and s.source == "RAW_IMU"
    np.testing.assert_allclose(s.f_ib_b, np.array([12, -34, -1000]) * 9.80665e-3, rtol=1e-15)
    np.testing.assert_allclose(s.omega_ib_b, [5e-3, -6e-3, 0.7], rtol=1e-15)


def test_scaled_imu_time_is_in_milliseconds():
    ap = autopilot()
    (msg,), _ = decode(ap.scaled_imu2_encode(4321, 0, 0, -1000, 1, 2, 3, 0, 0, 0).pack(ap))
    s = mavlink_io.imu_sample(msg)
    assert s.time_usec == 4_321_000 and s.imu_id == 1
    np.testing.assert_allclose(s.omega_ib_b, [1e-3, 2e-3, 3e-3])


def test_highres_imu_needs_all_six_fields_and_finite_values():
    ap = autopilot()
    full = ap.highres_imu_encode(10, 0.1, 0.2, -9.8, 0.01, 0.02, 0.03, 0, 0, 0, 1013, 0, 0, 20, 0x3F).pack(ap)
    partial = ap.highres_imu_encode(20, 0.1, 0.2, -9.8, 0, 0, 0, 0, 0, 0, 1013, 0, 0, 20, 0x07).pack(ap)
    nan = ap.highres_imu_encode(30, math.nan, 0.2, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 20, 0x3F).pack(ap)
    messages, _ = decode(full + partial + nan)
    s = mavlink_io.imu_sample(messages[0])
    np.testing.assert_allclose(s.f_ib_b, [0.1, 0.2, -9.8], rtol=1e-7)  # float32 on the wire
    assert mavlink_io.imu_sample(messages[1]) is Reason.INCOMPLETE_SAMPLE
    assert mavlink_io.imu_sample(messages[2]) is Reason.NON_FINITE
    with pytest.raises(ValueError, match="not an IMU message"):
        mavlink_io.imu_sample(ap.heartbeat_encode(1, 3, 0, 0, 4))


def test_vision_position_estimate_layout_round_trips():
    codec = mavlink_io.Codec(1)
    cov = np.diag([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    cov[0, 3] = cov[3, 0] = 0.5
    data = codec.vision_position_estimate(1_000_000, (10.0, -20.0, -30.0), (0.1, -0.2, 3.0), cov, 258)
    ground = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    msg = ground.parse_buffer(data)[0]
    assert data[0] == 0xFD  # MAVLink 2: the covariance and reset_counter are extensions
    assert (msg.get_srcSystem(), msg.get_srcComponent()) == (1, 197)
    assert (msg.usec, msg.x, msg.y, msg.z) == (1_000_000, 10.0, -20.0, -30.0)
    assert msg.reset_counter == 2  # 258 wraps in the u8
    # PX4 reads the diagonal at 0, 6, 11, 15, 18, 20
    assert [msg.covariance[i] for i in (0, 6, 11, 15, 18, 20)] == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    assert msg.covariance[3] == 0.5
    np.testing.assert_array_equal(mavlink_io.covariance_from_upper_triangle(msg.covariance), cov)


def test_vision_speed_estimate_and_heartbeat():
    codec = mavlink_io.Codec(7)
    ground = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    vse = ground.parse_buffer(codec.vision_speed_estimate(5, (1.0, 2.0, 3.0), np.eye(3) * 0.04, 1))[0]
    assert (vse.x, vse.y, vse.z) == (1.0, 2.0, 3.0)
    np.testing.assert_allclose(vse.covariance, [0.04, 0, 0, 0, 0.04, 0, 0, 0, 0.04], rtol=1e-6)
    hb = ground.parse_buffer(codec.heartbeat())[0]
    assert (hb.type, hb.autopilot, hb.get_srcSystem(), hb.get_srcComponent()) == (18, 8, 7, 197)


def test_garbage_and_split_packets():
    ap = autopilot()
    packet = ap.raw_imu_encode(1, 0, 0, -1000, 0, 0, 0, 0, 0, 0).pack(ap)
    corrupt = bytearray(packet)
    corrupt[-1] ^= 0xFF  # bad CRC
    codec = mavlink_io.Codec(1)
    assert codec.feed(b"\x00\x01garbage" + bytes(corrupt)) == []
    assert codec.bad_data >= 1
    assert codec.feed(packet[:7]) == []  # half a packet waits for the rest
    (msg,) = codec.feed(packet[7:])
    assert msg.get_type() == "RAW_IMU" and codec.received == 1


@pytest.mark.parametrize("text, expected", [
    ("udpin:0.0.0.0:14550", mavlink_io.Endpoint("udpin", "0.0.0.0", 14550)),
    ("udpout:192.168.1.10:14555", mavlink_io.Endpoint("udpout", "192.168.1.10", 14555)),
    ("tcp:localhost:5760", mavlink_io.Endpoint("tcp", "localhost", 5760)),
    ("tcp:[::1]:5760", mavlink_io.Endpoint("tcp", "::1", 5760)),
    ("/dev/ttyAMA0,921600", mavlink_io.Endpoint("serial", device="/dev/ttyAMA0", baud=921600)),
])
def test_connection_strings(text, expected):
    assert mavlink_io.parse_connection(text) == expected


@pytest.mark.parametrize("text", ["udp:1.2.3.4:5", "udpin:0.0.0.0", "tcp:host:0", "tcp:host:99999",
                                  "/dev/ttyS0", "/dev/ttyS0,fast", ""])
def test_bad_connection_strings_are_refused(text):
    with pytest.raises(ValueError, match="connection"):
        mavlink_io.parse_connection(text)


def test_pressure_altitude():
    assert mavlink_io.pressure_altitude_m(1013.25) == 0.0
    assert mavlink_io.pressure_altitude_m(898.75) == pytest.approx(1000.0, abs=1.0)  # ISA table


def test_termios_speeds():
    import termios

    assert mavlink_io.termios_speed(921600) == termios.B921600
    assert mavlink_io.termios_speed(57600) == termios.B57600
    assert mavlink_io.termios_speed(123456) is None


@pytest.mark.parametrize("text", ["udpin:0.0.0.0:14550", "udpout:[::1]:14550", "tcp:10.0.0.2:5760",
                                  "/dev/ttyAMA0,921600"])
def test_endpoints_print_as_their_connection_string(text):
    assert str(mavlink_io.parse_connection(text)) == text
