"""MAVLink 2 signing (issue 8, item 4): the key file, and Codec against pymavlink's own signing.

The peers are plain pymavlink MAVLink objects with ``signing.secret_key`` set, as MAVProxy's
``signing setup`` leaves them; every clock is a fixed number, so the tests are exact.
"""

import hashlib
import os

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion import mavlink_io
from companion.errors import ConfigError

NOW = 1_700_000_000.0  # 2023-11-14 UTC, the fixed wall clock of these tests
KEY = hashlib.sha256(b"landing-passphrase").digest()
OTHER_KEY = hashlib.sha256(b"someone-else").digest()


def clock():
    return NOW


def signed_peer(key=KEY, system=1, component=1, unix_s=NOW, link_id=0):
    """A pymavlink packer signing as MAVProxy does (the autopilot by default)."""
    peer = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
    peer.signing.secret_key = key
    peer.signing.sign_outgoing = True
    peer.signing.link_id = link_id
    peer.signing.timestamp = mavlink_io.signing_timestamp_from_unix(unix_s)
    return peer


def verifying_peer(key=KEY, unix_s=NOW):
    """A pymavlink parser that checks signatures and accepts nothing unsigned (the autopilot)."""
    peer = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    peer.robust_parsing = True
    peer.signing.secret_key = key
    peer.signing.timestamp = mavlink_io.signing_timestamp_from_unix(unix_s)
    return peer


def imu(peer, t):
    return peer.raw_imu_encode(t, 0, 0, -1000, 0, 0, 0, 0, 0, 0).pack(peer)


def codec(**kw):
    return mavlink_io.Codec(1, signing_key=KEY, clock=clock, **kw)


def timestamp_of(frame):
    return int.from_bytes(frame[-12:-6], "little")


# -- the key file --------------------------------------------------------------------------------

def key_file(tmp_path, content, mode=0o600):
    path = tmp_path / "signing.key"
    path.write_bytes(content if isinstance(content, bytes) else content.encode("utf-8"))
    os.chmod(path, mode)
    return path


def test_a_key_file_of_64_hex_digits_is_the_secret(tmp_path):
    secret = bytes(range(1, 33))
    assert mavlink_io.load_signing_key(key_file(tmp_path, secret.hex() + "\n")) == secret
    assert mavlink_io.load_signing_key(key_file(tmp_path, "  " + secret.hex().upper() + "  \r\n")) == secret


def test_a_passphrase_is_hashed_as_mavproxy_and_mission_planner_do(tmp_path):
    # SHA-256("hello world"), the published test vector
    expected = bytes.fromhex("b94d27b9934d3e08a52e52d7da7dabfac484efe37a5380ee9088f7ace2efcde9")
    assert mavlink_io.load_signing_key(key_file(tmp_path, "hello world\n")) == expected
    # MAVProxy: sha256(passphrase.encode("ascii")); Mission Planner: SHA256(UTF8(passphrase))
    assert mavlink_io.load_signing_key(key_file(tmp_path, "landing-passphrase")) == KEY
    assert mavlink_io.load_signing_key(key_file(tmp_path, "Посадка-2026")) == \
        hashlib.sha256("Посадка-2026".encode("utf-8")).digest()


@pytest.mark.parametrize("content, mode, problem", [
    ("landing-passphrase", 0o644, "open to other users"),
    ("landing-passphrase", 0o602, "open to other users"),
    ("", 0o600, "empty"),
    ("\n  \n", 0o600, "empty"),
    ("first\nsecond\n", 0o600, "2 lines"),
    ("ab" * 31 + "a", 0o600, "63 hex characters"),
    ("0x" + "ab" * 32, 0o600, "66 hex characters"),
    ("abc", 0o600, "3 hex characters"),  # all hex: a truncated key, not a passphrase
    ("00" * 32, 0o600, "all zeros"),
    (b"\xff\xfe key", 0o600, "not UTF-8"),
    ("x" * 5000, 0o600, "larger than 4096 bytes"),
])
def test_bad_key_files_are_refused_naming_the_file(tmp_path, content, mode, problem):
    path = key_file(tmp_path, content, mode)
    with pytest.raises(ConfigError, match=problem) as err:
        mavlink_io.load_signing_key(path)
    assert str(path) in str(err.value)


def test_group_readable_key_files_are_accepted(tmp_path):
    # root:companion 0640 is how the service user reads a key it cannot change
    assert mavlink_io.load_signing_key(key_file(tmp_path, "landing-passphrase", 0o640)) == KEY


def test_a_missing_key_file_is_a_config_error(tmp_path):
    path = tmp_path / "absent.key"
    with pytest.raises(ConfigError, match="cannot be read") as err:
        mavlink_io.load_signing_key(path)
    assert str(path) in str(err.value)


def test_codec_refuses_a_key_that_is_not_32_bytes():
    with pytest.raises(ValueError, match="32 bytes"):
        mavlink_io.Codec(1, signing_key=KEY[:31])
    with pytest.raises(ValueError, match="link_id"):
        mavlink_io.Codec(1, signing_key=KEY, link_id=256)


# -- receiving -----------------------------------------------------------------------------------

def test_a_signed_autopilot_is_accepted():
    ap, c = signed_peer(), codec()
    messages = c.feed(imu(ap, 1) + imu(ap, 2))
    assert [m.time_usec for m in messages] == [1, 2]
    assert c.counters() == {"bad_data": 0, "received": 2, "unknown_dropped": 0, "unsigned_dropped": 0,
                            "bad_signature_dropped": 0, "replay_dropped": 0, "signed_unverified": 0}


def test_unsigned_messages_are_dropped_and_counted_from_every_system():
    c = codec()
    unsigned_ap = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    spoofed_autopilot = mavlink.MAVLink(None, srcSystem=42, srcComponent=1)
    data = (imu(unsigned_ap, 1) + gcs.heartbeat_encode(6, 8, 0, 0, 4).pack(gcs)
            + spoofed_autopilot.heartbeat_encode(1, 3, 0, 0, 4).pack(spoofed_autopilot)
            + imu(unsigned_ap, 2))
    assert c.feed(data) == []
    assert c.unsigned_dropped == 4 and c.received == 0 and c.bad_data == 0


def test_mavlink1_frames_cannot_be_signed_and_are_dropped():
    ap, c = signed_peer(), codec()
    v1 = ap.heartbeat_encode(1, 3, 0, 0, 4).pack(ap, force_mavlink1=True)
    assert v1[0] == 0xFE
    assert c.feed(v1) == [] and c.unsigned_dropped == 1


def test_a_wrong_key_is_dropped_and_counted():
    c = codec()
    assert c.feed(imu(signed_peer(key=OTHER_KEY), 1)) == []
    assert c.bad_signature_dropped == 1 and c.received == 0


def test_a_corrupted_signature_is_a_bad_signature_and_a_corrupted_payload_bad_data():
    ap, c = signed_peer(), codec()
    frame = bytearray(imu(ap, 1))
    frame[-1] ^= 0x01  # the CRC does not cover the signature: only the signature check sees this
    assert c.feed(bytes(frame)) == [] and c.bad_signature_dropped == 1
    frame = bytearray(imu(ap, 2))
    frame[12] ^= 0x01  # in the payload: the CRC fails first
    assert c.feed(bytes(frame)) == [] and c.bad_data >= 1 and c.bad_signature_dropped == 1
    assert [m.time_usec for m in c.feed(imu(ap, 3))] == [3]  # the link goes on


def test_a_replayed_frame_is_dropped_and_counted():
    ap, c = signed_peer(), codec()
    first, second = imu(ap, 1), imu(ap, 2)
    assert len(c.feed(first + second)) == 2
    assert c.feed(first) == [] and c.feed(second) == []
    assert c.replay_dropped == 2


def test_a_forged_frame_with_the_last_timestamp_does_not_block_the_stream():
    # pymavlink's own check records a stream's timestamp before the signature: one forged frame
    # with timestamp 2^48 - 1 would then refuse every genuine frame after it. Ours checks first.
    ap, c = signed_peer(), codec()
    assert len(c.feed(imu(ap, 1))) == 1
    forged = bytearray(imu(ap, 2))
    forged[-12:-6] = mavlink_io.SIGNING_TIMESTAMP_MAX.to_bytes(6, "little")
    forged[-6:] = bytes(6)
    assert c.feed(bytes(forged)) == [] and c.bad_signature_dropped == 1
    assert [m.time_usec for m in c.feed(imu(ap, 3))] == [3]


def test_a_new_stream_more_than_a_minute_behind_is_refused_until_it_catches_up():
    c = codec()
    late_ap = signed_peer(unix_s=NOW - 61)
    assert c.feed(imu(late_ap, 1)) == [] and c.replay_dropped == 1
    near_ap = signed_peer(system=2, unix_s=NOW - 59)
    assert len(c.feed(imu(near_ap, 1))) == 1
    # the handshake that heals a slow autopilot clock: it verifies our signed HEARTBEAT and, by
    # the MAVLink rule, adopts our newer timestamp for what it sends next
    receiving = verifying_peer(unix_s=NOW - 61)
    (hb,) = receiving.parse_buffer(c.heartbeat())
    assert hb.get_signed()
    late_ap.signing.timestamp = max(late_ap.signing.timestamp, receiving.signing.timestamp)
    assert [m.time_usec for m in c.feed(imu(late_ap, 2))] == [2]


def test_the_stream_table_is_bounded():
    c = codec()
    peers = [signed_peer(component=k) for k in range(1, mavlink_io.MAX_SIGNING_STREAMS + 2)]
    accepted = sum(len(c.feed(imu(p, 1))) for p in peers)
    assert accepted == mavlink_io.MAX_SIGNING_STREAMS and c.replay_dropped == 1
    assert len(c.feed(imu(peers[0], 2))) == 1  # known streams go on


def test_without_a_key_signed_messages_are_accepted_and_counted():
    c = mavlink_io.Codec(1)
    assert len(c.feed(imu(signed_peer(), 1))) == 1
    assert c.signed_unverified == 1 and not c.signing and c.signing_timestamp == 0


# -- sending -------------------------------------------------------------------------------------

def test_everything_we_send_verifies_with_the_key_at_the_autopilot():
    c = codec(link_id=7)
    cov6 = [[float(i == j) for j in range(6)] for i in range(6)]
    frames = [c.heartbeat(), c.timesync(0, 5), *c.statustext(6, "hello"),
              c.set_message_interval(1, 27, 5000),
              c.vision_position_estimate(1, (0, 0, 0), (0, 0, 0), mavlink_io.upper_triangle(cov6), 0),
              c.vision_speed_estimate(1, (0, 0, 0), (1, 0, 0, 0, 1, 0, 0, 0, 1), 0),
              c.odometry(1, (0, 0, 0), (1, 0, 0, 0), (0, 0, 0), None, cov6, cov6, 0),
              c.att_pos_mocap(1, (1, 0, 0, 0), (0, 0, 0), cov6),
              c.gps_input(1, 0.5, 0.1, 100.0, (0, 0, 0), 1.0, 2.0),
              c.landing_target(1, (0, 0, 10), (0, 0, 0))]
    ap = verifying_peer()
    messages = ap.parse_buffer(b"".join(frames))
    assert [m.get_type() for m in messages] == ["HEARTBEAT", "TIMESYNC", "STATUSTEXT", "COMMAND_LONG",
                                                "VISION_POSITION_ESTIMATE", "VISION_SPEED_ESTIMATE",
                                                "ODOMETRY", "ATT_POS_MOCAP", "GPS_INPUT", "LANDING_TARGET"]
    assert all(m.get_signed() and m.get_link_id() == 7 for m in messages)
    assert ap.signing.goodsig_count == len(frames) and ap.signing.badsig_count == 0


def test_an_autopilot_with_another_key_refuses_our_output():
    ap = verifying_peer(key=OTHER_KEY)
    (msg,) = ap.parse_buffer(codec().heartbeat())
    assert msg.get_type() == "BAD_DATA" and ap.signing.badsig_count == 1


def test_our_timestamps_start_at_the_clock_and_strictly_increase():
    now = [NOW]
    c = mavlink_io.Codec(1, signing_key=KEY, clock=lambda: now[0])
    first = timestamp_of(c.heartbeat())
    assert first == mavlink_io.signing_timestamp_from_unix(NOW) == (1_700_000_000 - 1_420_070_400) * 100_000
    second = timestamp_of(c.heartbeat())
    now[0] = NOW - 3600.0  # the clock steps back (an NTP correction)
    third = timestamp_of(c.heartbeat())
    now[0] = NOW + 10.0
    fourth = timestamp_of(c.heartbeat())
    assert first < second < third < fourth
    assert fourth == mavlink_io.signing_timestamp_from_unix(NOW + 10.0)  # the clock leads again
    assert c.signing_timestamp == fourth + 1


def test_we_adopt_a_newer_timestamp_and_a_stored_one():
    ahead = signed_peer(unix_s=NOW + 3600)
    c = codec()
    assert len(c.feed(imu(ahead, 1))) == 1
    # the MAVLink rule: our timestamp becomes the newer one we accepted (a different stream, so
    # the same value is fine at the receiver)
    assert timestamp_of(c.heartbeat()) == mavlink_io.signing_timestamp_from_unix(NOW + 3600)
    stored = mavlink_io.signing_timestamp_from_unix(NOW + 7200)
    restarted = codec(signing_timestamp=stored)  # a board without a real-time clock
    assert timestamp_of(restarted.heartbeat()) == stored


def test_a_clock_before_2015_starts_at_zero():
    assert mavlink_io.signing_timestamp_from_unix(0.0) == 0  # 1970 on a board without an RTC
    c = mavlink_io.Codec(1, signing_key=KEY, clock=lambda: 0.0)
    assert timestamp_of(c.heartbeat()) == 0 and timestamp_of(c.heartbeat()) == 1
