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
    data = codec.vision_position_estimate(1_000_000, (10.0, -20.0, -30.0), (0.1, -0.2, 3.0),
                                          mavlink_io.upper_triangle(cov), 258)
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
    vse = ground.parse_buffer(codec.vision_speed_estimate(5, (1.0, 2.0, 3.0), np.eye(3).ravel() * 0.04, 1))[0]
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


# -- the alternative outputs (issue 5, item 8) ------------------------------------------------

def ground():
    """A plain pymavlink parser playing the receiving autopilot."""
    return mavlink.MAVLink(None, srcSystem=255, srcComponent=190)


def parse_one(data):
    (msg,) = ground().parse_buffer(data)
    return msg


def known_cov6():
    """A symmetric 6 x 6 with a distinct small integer in every upper-triangle cell (exact in
    float32): cell (i, j) holds 10 (i + 1) + (j + 1)."""
    cov = np.zeros((6, 6))
    for i in range(6):
        for j in range(i, 6):
            cov[i, j] = cov[j, i] = 10 * (i + 1) + (j + 1)
    return cov


def triangle_index(i, j):
    """MAVLink's row-major upper-right-triangle index of cell (i, j), i <= j, written out
    independently of mavlink_io.upper_triangle (anchors section 1.1)."""
    return 6 * i - i * (i - 1) // 2 + (j - i)


def assert_triangle_layout(values, cov):
    assert len(values) == 21
    for i in range(6):
        for j in range(i, 6):
            assert values[triangle_index(i, j)] == cov[i, j], (i, j)
    assert [values[k] for k in (0, 6, 11, 15, 18, 20)] == [11, 22, 33, 44, 55, 66]


def test_odometry_round_trips_with_both_covariance_layouts():
    codec = mavlink_io.Codec(1)
    pose, twist = known_cov6(), known_cov6() + 100 * np.eye(6)
    data = codec.odometry(1_234_567, (10.0, -20.0, -30.5), (0.5, 0.5, -0.5, 0.5), (12.0, -0.25, 1.5),
                          (0.125, -0.0625, 0.5), pose, twist, 259, quality=87)
    msg = parse_one(data)
    assert data[0] == 0xFD and (msg.get_srcSystem(), msg.get_srcComponent()) == (1, 197)
    assert msg.time_usec == 1_234_567
    assert (msg.frame_id, msg.child_frame_id) == (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD)
    assert (msg.x, msg.y, msg.z) == (10.0, -20.0, -30.5)
    assert list(msg.q) == [0.5, 0.5, -0.5, 0.5]  # scalar first, as MAVLink's w, x, y, z
    assert (msg.vx, msg.vy, msg.vz) == (12.0, -0.25, 1.5)
    assert (msg.rollspeed, msg.pitchspeed, msg.yawspeed) == (0.125, -0.0625, 0.5)
    assert_triangle_layout(msg.pose_covariance, pose)
    for i in range(6):
        for j in range(i, 6):
            assert msg.velocity_covariance[triangle_index(i, j)] == twist[i, j]
    assert msg.reset_counter == 3  # 259 wraps in the u8
    assert msg.estimator_type == mavlink.MAV_ESTIMATOR_TYPE_VIO
    assert msg.quality == 87


def test_odometry_frames_unknowns_and_quality_bounds():
    codec = mavlink_io.Codec(1)
    frd = parse_one(codec.odometry(1, (1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), None, None,
                                   None, 0, quality=150, frame_id=mavlink.MAV_FRAME_LOCAL_FRD))
    assert frd.frame_id == mavlink.MAV_FRAME_LOCAL_FRD == 20
    assert frd.quality == 100  # clamped to the percent range
    # "unknown" is MAVLink's NaN in the first element; unknown rates are NaN
    assert math.isnan(frd.pose_covariance[0]) and list(frd.pose_covariance[1:]) == [0.0] * 20
    assert math.isnan(frd.velocity_covariance[0])
    assert all(math.isnan(v) for v in (frd.rollspeed, frd.pitchspeed, frd.yawspeed))
    failed = parse_one(codec.odometry(1, (0, 0, 0), (1, 0, 0, 0), (0, 0, 0), None, None, None, 0, quality=-7))
    assert failed.quality == -1
    with pytest.raises(ValueError, match="frame_id"):
        codec.odometry(1, (0, 0, 0), (1, 0, 0, 0), (0, 0, 0), None, None, None, 0,
                       frame_id=mavlink.MAV_FRAME_BODY_FRD)
    with pytest.raises(ValueError, match=r"\(6, 6\)"):
        codec.odometry(1, (0, 0, 0), (1, 0, 0, 0), (0, 0, 0), None, np.eye(3), None, 0)
    with pytest.raises(ValueError, match="q_ob"):
        codec.odometry(1, (0, 0, 0), (1, 0, 0), (0, 0, 0), None, None, None, 0)


def test_att_pos_mocap_round_trips():
    codec = mavlink_io.Codec(3)
    cov = known_cov6()
    msg = parse_one(codec.att_pos_mocap(42, (0.5, -0.5, 0.5, 0.5), (100.0, -200.0, -50.25), cov))
    assert msg.get_type() == "ATT_POS_MOCAP" and msg.get_srcSystem() == 3
    assert msg.time_usec == 42
    assert list(msg.q) == [0.5, -0.5, 0.5, 0.5]
    assert (msg.x, msg.y, msg.z) == (100.0, -200.0, -50.25)
    assert_triangle_layout(msg.covariance, cov)


def test_gps_input_units_and_fields():
    codec = mavlink_io.Codec(1)
    lat, lon = math.radians(47.3977419), math.radians(-122.0840575)
    gps_s = mavlink_io.gps_time_from_unix(1_554_595_200.25)  # 2019-04-07 00:00:00.25 UTC
    msg = parse_one(codec.gps_input(
        9_000_000, lat, lon, 488.5, (12.5, -3.25, 0.75), 0.5, 1.25, 0.125, gps_time_s=gps_s,
        hdop=0.75, vdop=1.5, yaw=math.radians(90.0), satellites_visible=12, gps_id=1))
    assert msg.time_usec == 9_000_000 and msg.gps_id == 1
    assert (msg.lat, msg.lon) == (473977419, -1220840575)  # degE7, rounded
    assert msg.alt == 488.5  # m above MSL, float
    assert (msg.vn, msg.ve, msg.vd) == (12.5, -3.25, 0.75)  # m/s, float
    assert (msg.horiz_accuracy, msg.vert_accuracy, msg.speed_accuracy) == (0.5, 1.25, 0.125)
    assert (msg.hdop, msg.vdop) == (0.75, 1.5)
    assert msg.ignore_flags == 0  # every field filled
    assert (msg.fix_type, msg.satellites_visible) == (3, 12)
    assert msg.yaw == 9000  # cdeg
    # GPS week 2048 began 2019-04-07 00:00:00 GPS, 18 s before midnight UTC
    assert (msg.time_week, msg.time_week_ms) == (2048, 18_250)


def test_gps_input_ignore_flags_for_what_we_do_not_fill():
    codec = mavlink_io.Codec(1)
    msg = parse_one(codec.gps_input(1, 0.1, 0.2, 10.0, None, 2.0, 3.0))
    expected = (mavlink.GPS_INPUT_IGNORE_FLAG_VEL_HORIZ | mavlink.GPS_INPUT_IGNORE_FLAG_VEL_VERT
                | mavlink.GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY | mavlink.GPS_INPUT_IGNORE_FLAG_HDOP
                | mavlink.GPS_INPUT_IGNORE_FLAG_VDOP)
    assert msg.ignore_flags == expected == 0b111110
    assert (msg.hdop, msg.vdop) == (65535.0, 65535.0)  # "unknown: UINT16_MAX"
    assert (msg.time_week, msg.time_week_ms) == (0, 0)  # no GPS time: ArduPilot skips its jitter fit
    assert msg.yaw == 0  # "not available"


@pytest.mark.parametrize("yaw_deg, cdeg", [(0.0, 36000), (90.0, 9000), (-90.0, 27000), (180.0, 18000),
                                           (359.996, 36000), (0.004, 36000), (0.006, 1), (-0.004, 36000)])
def test_gps_input_yaw_is_cdeg_with_north_36000(yaw_deg, cdeg):
    # 0 means "no yaw" in GPS_INPUT, so north is sent as 36000
    codec = mavlink_io.Codec(1)
    msg = parse_one(codec.gps_input(1, 0.0, 0.0, 0.0, None, 1.0, 1.0, yaw=math.radians(yaw_deg)))
    assert msg.yaw == cdeg


def test_gps_input_longitude_wraps_and_latitude_is_checked():
    codec = mavlink_io.Codec(1)
    assert parse_one(codec.gps_input(1, 0.0, math.radians(190.0), 0.0, None, 1.0, 1.0)).lon == -1_700_000_000
    with pytest.raises(ValueError, match="lat"):
        codec.gps_input(1, math.radians(91.0), 0.0, 0.0, None, 1.0, 1.0)
    with pytest.raises(ValueError, match="lon"):
        codec.gps_input(1, 0.0, math.nan, 0.0, None, 1.0, 1.0)


def test_gps_time_known_answers():
    assert mavlink_io.gps_week_ms(mavlink_io.gps_time_from_unix(315_964_800, leap_s=0)) == (0, 0)
    assert mavlink_io.gps_week_ms(mavlink_io.gps_time_from_unix(1_554_595_182)) == (2048, 0)
    # the last millisecond of a week rounds into the next one, not to ms 604 800 000
    assert mavlink_io.gps_week_ms(604_799.9996) == (1, 0)
    with pytest.raises(ValueError, match="gps_time_s"):
        mavlink_io.gps_week_ms(-1.0)


def test_landing_target_local_ned_for_px4():
    codec = mavlink_io.Codec(1)
    msg = parse_one(codec.landing_target(77, (3.0, 4.0, 12.0), (150.0, -20.0, 0.5)))
    assert msg.time_usec == 77
    assert (msg.frame, msg.position_valid, msg.type) == (mavlink.MAV_FRAME_LOCAL_NED, 1,
                                                        mavlink.LANDING_TARGET_TYPE_VISION_FIDUCIAL)
    assert (msg.x, msg.y, msg.z) == (150.0, -20.0, 0.5)  # PX4 reads these as x_abs, y_abs, z_abs
    assert list(msg.q) == [1.0, 0.0, 0.0, 0.0]
    assert msg.distance == 13.0  # |(3, 4, 12)|
    # ArduPilot's line of sight from the angles, (-tan angle_y, tan angle_x, 1) normalised, is
    # the direction we sent (float32 angles: 1e-6)
    los = np.array([-math.tan(msg.angle_y), math.tan(msg.angle_x), 1.0])
    np.testing.assert_allclose(los / np.linalg.norm(los), np.array([3.0, 4.0, 12.0]) / 13.0, atol=1e-6)
    np.testing.assert_allclose([msg.angle_x, msg.angle_y], [math.atan(4 / 12), math.atan(-3 / 12)], rtol=1e-6)


def test_landing_target_body_frd_for_ardupilot_and_guards():
    codec = mavlink_io.Codec(1)
    msg = parse_one(codec.landing_target(1, (-2.0, 1.0, 20.0), frame=mavlink.MAV_FRAME_BODY_FRD))
    assert (msg.frame, msg.position_valid) == (mavlink.MAV_FRAME_BODY_FRD, 1)
    # ArduPilot: line of sight = (x, y, z) / distance, which needs distance = |(x, y, z)|
    np.testing.assert_allclose(np.array([msg.x, msg.y, msg.z]) / msg.distance,
                               np.array([-2.0, 1.0, 20.0]) / math.sqrt(405.0), rtol=1e-6)
    level = parse_one(codec.landing_target(1, (5.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
    assert math.isnan(level.angle_x) and math.isnan(level.angle_y)  # not below: no angles
    with pytest.raises(ValueError, match="r_to_n"):
        codec.landing_target(1, (0.0, 0.0, 10.0))  # LOCAL_NED needs the point in local NED
    with pytest.raises(ValueError, match="frame"):
        codec.landing_target(1, (0.0, 0.0, 10.0), frame=mavlink.MAV_FRAME_BODY_NED)


def test_sequence_numbers_count_up_and_wrap():
    codec = mavlink_io.Codec(1)
    seqs = [parse_one(codec.heartbeat()).get_seq() for _ in range(258)]
    assert seqs[:3] == [0, 1, 2] and seqs[255:] == [255, 0, 1]


# -- the parser: what is refused is counted, and what follows still decodes --------------------

def frame_with_unknown_id(msg_id=0xABCDE):
    """A well-formed MAVLink 2 frame with a message id the dialect does not know."""
    payload = b"\x01\x02\x03"
    header = bytes([0xFD, len(payload), 0, 0, 0, 1, 1]) + msg_id.to_bytes(3, "little")
    return header + payload + b"\x00\x00"


def test_unknown_message_ids_are_dropped_and_counted():
    ap = autopilot()
    packet = ap.raw_imu_encode(1, 0, 0, -1000, 0, 0, 0, 0, 0, 0).pack(ap)
    codec = mavlink_io.Codec(1)
    messages = codec.feed(frame_with_unknown_id() + packet)
    assert [m.get_type() for m in messages] == ["RAW_IMU"]
    assert codec.unknown_dropped == 1 and codec.received == 1


def test_a_false_start_does_not_swallow_the_frames_after_it():
    ap = autopilot()
    packets = [ap.raw_imu_encode(i, 0, 0, -1000, 0, 0, 0, 0, 0, 0).pack(ap) for i in range(20)]
    # 0xFD then a length of 200: pymavlink takes the next 212 bytes as one frame
    codec = mavlink_io.Codec(1)
    messages = codec.feed(b"\xfd\xc8\x00\x00\x00\x01\x01\x21\x00\x00" + b"".join(packets))
    assert [m.time_usec for m in messages] == list(range(20))
    assert codec.bad_data >= 1


def test_the_parse_buffer_stays_bounded_when_reads_never_end_on_a_frame():
    ap = autopilot()
    stream = b"".join(ap.raw_imu_encode(i, 0, 0, -1000, 0, 0, 0, 0, 0, 0).pack(ap) for i in range(4000))
    codec = mavlink_io.Codec(1)
    decoded = 0
    for k in range(0, len(stream) - 1, 997):  # the last byte never arrives: a partial frame is always held
        decoded += len(codec.feed(stream[k:min(k + 997, len(stream) - 1)]))
        assert len(codec._parser.buf) < 300  # at most one partial frame (<= 280 bytes)
    assert decoded == 3999


def test_a_long_statustext_goes_in_chunks_a_ground_station_joins():
    codec = mavlink_io.Codec(1)
    text = "companion: vision output stopped: coast_limit at 12 m, below decision height: go-around"
    frames = codec.statustext(6, text) + codec.statustext(6, "short")
    peer = mavlink.MAVLink(None)
    msgs = [m for data in frames for m in peer.parse_buffer(data) or []]
    assert [(m.id, m.chunk_seq) for m in msgs] == [(1, 0), (1, 1), (0, 0)]
    assert "".join(m.text for m in msgs[:2]) == text and msgs[2].text == "short"


def test_command_long_pads_its_params():
    msg = mavlink.MAVLink(None).parse_buffer(mavlink_io.Codec(1).command_long(7, 191, 25.0))[0]
    assert (msg.target_system, msg.target_component, msg.command) == (7, 1, 191)
    assert (msg.param1, msg.param7) == (25.0, 0.0)


def _frame_v2(msgid, payload, seq=7, system=1, component=1):
    """An unsigned MAVLink 2 frame of any payload bytes, with its right CRC."""
    header = bytes([0xFD, len(payload), 0, 0, seq, system, component]) + msgid.to_bytes(3, "little")
    crc = mavlink.x25crc(header[1:] + payload + bytes([mavlink.mavlink_map[msgid].crc_extra])).crc
    return header + payload + crc.to_bytes(2, "little")


def _same_value(a, b):
    return a == b or (isinstance(a, float) and math.isnan(a) and math.isnan(b))


def test_whole_frames_decode_as_pymavlink_decodes_them(rng):
    # every message of the dialect, random payload bytes (NaNs, extremes), whole, with the
    # trailing zeros MAVLink 2 trims, and longer (a newer dialect's extensions): the fast path
    # gives pymavlink's message, attribute for attribute
    reference = mavlink.MAVLink(None)
    fast = 0
    for msgid, cls in sorted(mavlink.mavlink_map.items()):
        for shape in ("whole", "trimmed", "longer"):
            payload = bytes(rng.integers(0, 256, cls.unpacker.size, dtype=np.uint8))
            if shape == "trimmed":
                payload = payload[:max(1, len(payload) // 2)].rstrip(b"\0") or b"\1"
            if shape == "longer" and len(payload) < 250:  # extensions newer than the dialect
                payload += b"\7\7\7"
            data = _frame_v2(msgid, payload)
            ours = mavlink_io._decode_whole_frame(data)
            if ours is None:
                continue
            fast += 1
            theirs = reference.decode(bytearray(data))
            assert ours.get_type() == theirs.get_type()
            assert ours.get_header().__dict__ == theirs.get_header().__dict__
            assert (ours.get_msgbuf(), ours.get_payload(), ours.get_crc()) == (
                theirs.get_msgbuf(), theirs.get_payload(), theirs.get_crc())
            assert ours.get_signed() is theirs.get_signed() is False
            assert type(ours) is type(theirs) and vars(ours).keys() == vars(theirs).keys()
            for name, value in vars(theirs).items():
                if name != "_header":
                    assert _same_value(getattr(ours, name), value), (cls.__name__, name)
    assert fast > 100  # the plain messages (HIGHRES_IMU among them) took the fast path


def test_whole_frames_the_fast_path_leaves_to_pymavlink():
    imu = mavlink.MAVLink_highres_imu_message(1, *[0.5] * 13, 0x1FF, 0)
    data = bytes(imu.pack(mavlink.MAVLink(None, srcSystem=1, srcComponent=1)))
    assert mavlink_io._decode_whole_frame(data).xacc == 0.5
    bad_crc = data[:-1] + bytes([data[-1] ^ 1])
    two_frames = data + data
    signed = data[:2] + b"\x01" + data[3:]
    statustext = bytes(mavlink.MAVLink_statustext_message(6, b"hello").pack(mavlink.MAVLink(None)))
    for frame in (bad_crc, two_frames, data[:-3], signed, statustext, b"\xfe" + data[1:]):
        assert mavlink_io._decode_whole_frame(frame) is None
    # and through the Codec: the bad CRC is bad data, the two frames two messages
    codec = mavlink_io.Codec(255)
    assert codec.feed(bad_crc) == [] and codec.bad_data == 1
    assert [m.get_type() for m in codec.feed(two_frames)] == ["HIGHRES_IMU"] * 2


def test_unsigned_outputs_are_the_bytes_pymavlink_packs(rng):
    # VPE and VSE are framed by Codec itself when unsigned: byte for byte pymavlink's, for any
    # values (NaN, zeros that MAVLink 2 trims, a reset counter of 0) and every sequence number
    codec = mavlink_io.Codec(42)
    reference = mavlink.MAVLink(None, srcSystem=42, srcComponent=mavlink_io.COMPONENT_ID)
    for k in range(300):
        usec = int(rng.integers(0, 2**63))
        r, rpy = rng.normal(size=3) * 100.0, rng.normal(size=3)
        cov = rng.normal(size=(6, 6))
        if k % 5 == 0:
            r[:], cov[:] = 0.0, 0.0  # all zeros after the time: the trimmed payload
        if k % 7 == 0:
            rpy[1] = math.nan
        counter = k % 3
        reference.seq = codec._mav.seq
        assert codec.vision_position_estimate(usec, r, rpy, mavlink_io.upper_triangle(cov), counter) == bytes(
            reference.vision_position_estimate_encode(usec, *r, *rpy, mavlink_io.upper_triangle(cov),
                                                      counter).pack(reference))
        reference.seq = codec._mav.seq
        assert codec.vision_speed_estimate(usec, r, cov[:3, :3].ravel(), counter) == bytes(
            reference.vision_speed_estimate_encode(usec, *r, cov[:3, :3].reshape(9).tolist(),
                                                   counter).pack(reference))
    assert codec._mav.seq == 600 % 256


def test_highres_imu_without_a_message_object_is_what_feed_and_imu_sample_give(rng):
    packer = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    for k in range(200):
        values = rng.normal(size=13).tolist()
        if k % 9 == 0:
            values[k % 6] = math.nan
        fields_updated = [0x3F, 0x23F, 0x1F, 0xFFFF][k % 4]
        msg = mavlink.MAVLink_highres_imu_message(int(rng.integers(0, 2**40)), *values, fields_updated, k % 3)
        data = bytes(msg.pack(packer))
        direct, generic = mavlink_io.Codec(255), mavlink_io.Codec(255)
        got = direct.highres_imu(data)
        (decoded,) = generic.feed(data)
        assert got == (mavlink_io.imu_sample(decoded), decoded.fields_updated, decoded.abs_pressure,
                       decoded.time_usec)
        assert direct.received == generic.received == 1
    imu = bytes(mavlink.MAVLink_highres_imu_message(1, *[0.5] * 13, 0x3F, 0).pack(packer))
    heartbeat = bytes(packer.heartbeat_encode(6, 8, 0, 0, 4).pack(packer))
    signed_codec = mavlink_io.Codec(255, signing_key=bytes(32))
    pending = mavlink_io.Codec(255)
    pending.feed(imu[:5])
    # left to feed: another message, a bad CRC, two frames, a link with a key, bytes pending
    bad_crc = imu[:-1] + bytes([imu[-1] ^ 1])
    for codec, data in ((mavlink_io.Codec(255), heartbeat), (mavlink_io.Codec(255), bad_crc),
                        (mavlink_io.Codec(255), imu + imu), (signed_codec, imu), (pending, imu)):
        assert codec.highres_imu(data) is None and codec.received == 0
