"""The Session's status, pre-flight verdict and barometer guards, on a short scripted stream
(tests/integration/test_session.py flies the whole approach)."""

import json
import math

import numpy as np
import pytest

from companion import frames, mavlink_io, session
from companion.session import Session
from tests.integration.test_session import LOCAL_NS, fly, settings, settings_xy
from tests.scripted import BOOT_US, autopilot_packer


def flown(rng, seconds=6.0, xy=False, **kw):
    session = Session((settings_xy if xy else settings)(**kw))
    fly(session, rng, duration_s=seconds, baro_hz=10, gnss_lost_s=100.0)
    return session


def pressure(session, hpa, t_s):
    ap = autopilot_packer()
    msg = ap.scaled_pressure_encode(int(BOOT_US / 1000 + t_s * 1000), hpa, 0.0, 2000)
    return session.on_bytes(msg.pack(ap), LOCAL_NS + int(t_s * 1e9))


def test_status_reports_the_state_as_json(rng):
    session = flown(rng)
    st = session.status()
    json.dumps(st, allow_nan=False)  # JSON as it is, no NaN
    assert st["phase"] == "fusing" and st["aligned"] and st["alignment"]["source"] == "autopilot_gnss"
    assert st["autopilot"]["found"] and st["autopilot"]["system_id"] == 1 and st["autopilot"]["trusted"]
    assert st["imu"]["message"] == "HIGHRES_IMU"
    # the scripted stream is exactly 200 Hz on the autopilot's clock: a window holds 200 samples
    assert st["imu"]["rate_hz"] == 200.0
    # the scripted reply is 0.1 ms late on a 0.2 ms round trip: the offset is right to < 1 ms
    assert st["timesync"]["converged"]
    assert abs(st["timesync"]["offset_ns"] - (BOOT_US * 1000 - LOCAL_NS)) < 1e6
    assert st["fixes"]["accepted"] > 30 and st["output"]["blocked"] is None and st["output"]["sent"] > 0
    assert st["messages"]["highres_imu"] == 1201 and st["baro"]["samples"] == 61
    # xyz_att fixes: the camera holds the height while they come, the barometer waits
    assert not st["baro"]["aiding"] and st["baro"]["offset_m"] is not None and st["reset_counter"] == 0


def test_preflight_on_a_healthy_stream_and_on_nothing(rng):
    ready, reasons, warnings = flown(rng).preflight()
    assert (ready, reasons, warnings) == (True, [], [])
    ready, reasons, warnings = Session(settings()).preflight()
    assert not ready and reasons == ["no_autopilot", "no_imu", "timesync_not_converged",
                                     "gnss_or_ekf_not_trusted", "not_aligned", "no_origin"]
    assert warnings == ["no_detections", "no_baro"]


def test_preflight_flags_an_attitude_beyond_the_arming_limit(rng):
    session = flown(rng, seconds=2.0)
    C = frames.C_from_q(np.array(session.ap.q_nb)) @ frames.C_nb_from_euler(math.radians(12.0), 0.0, 0.0)
    session.ap.q_nb = tuple(frames.q_from_C(C))
    att = session.attitude_difference_deg()
    assert abs(att["roll_pitch"] - 12.0) < 0.5 and att["yaw"] < 0.5  # 0.5 deg: 0.1 s of SINS drift
    assert "attitude_mismatch" in session.preflight()[1]


def test_bad_pressures_are_refused_and_counted(rng):
    session = flown(rng, seconds=2.0, xy=True)
    assert session.estimator.sins.h_aid is not None
    h_aid = session.estimator.sins.h_aid
    for hpa in (math.nan, math.inf, 5000.0, 0.0):
        pressure(session, hpa, 2.0)
    assert session.counters["baro_non_finite"] == 2 and session.counters["baro_out_of_range"] == 2
    assert session.estimator.sins.h_aid == h_aid and session.status()["baro"]["refused"] == 4


def test_baro_aiding_stops_when_the_pressure_stops(rng):
    session = flown(rng, seconds=2.0, xy=True)
    assert session.estimator.sins.h_aid is not None
    ap = autopilot_packer()
    for k in range(1, 301):  # 1.5 s of IMU alone
        t_us = BOOT_US + 2_000_000 + k * 5000
        session.on_bytes(ap.highres_imu_encode(t_us, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 1000, 0, 0, 20, 0x3F)
                         .pack(ap), LOCAL_NS + (t_us - BOOT_US) * 1000)  # our clock moves with it
    assert session.estimator.sins.h_aid is None and session.counters["baro_stale"] == 1
    assert not session.status()["baro"]["aiding"]
    pressure(session, 990.0, 3.6)  # it comes back: aiding again, with the offset kept
    assert session.estimator.sins.h_aid is not None and session.status()["baro"]["aiding"]
    assert session.counters["baro_stale"] == 1  # once per episode, not per sample


def test_with_height_fixes_the_barometer_waits_for_them_to_end(rng):
    session = flown(rng, seconds=3.0)
    # aligned once the IMU rate is measured (the first tick_seconds): a few fixes by 3 s
    assert session.estimator.sins.h_aid is None and session.counters["fix_accepted"] > 3
    offset = session.status()["baro"]["offset_m"]  # referred at the last accepted fix
    ap = autopilot_packer()
    for k in range(1, 241):  # 1.2 s of IMU and barometer, no fixes
        t_us = BOOT_US + 3_000_000 + k * 5000
        session.on_bytes(ap.highres_imu_encode(t_us, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 1000, 0, 0, 20, 0x3F)
                         .pack(ap), LOCAL_NS + (t_us - BOOT_US) * 1000)  # our clock moves with it
        if k % 20 == 0:
            pressure(session, 995.0, 3.0 + k * 0.005)
    st = session.status()["baro"]
    assert st["aiding"] and st["offset_m"] == offset and session.counters.get("baro_stale", 0) == 0
    assert session.estimator.sins.h_aid == mavlink_io.pressure_altitude_m(995.0) + offset


def test_imu_rate_is_measured_on_the_autopilot_clock():
    session = Session(settings())
    ap = autopilot_packer()
    session.on_bytes(ap.heartbeat_encode(1, 3, 0x80 | 1, 10, 4).pack(ap), LOCAL_NS)
    t_us = BOOT_US
    for second in range(3):
        session.tick_second(LOCAL_NS)
        for _ in range(50 if second < 2 else 0):  # 50 Hz, then nothing
            t_us += 20_000
            session.on_bytes(ap.highres_imu_encode(t_us, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 1000, 0, 0, 20, 0x3F)
                             .pack(ap), LOCAL_NS)
        if second == 1:
            session.tick_second(LOCAL_NS)
            assert session.imu_rate_hz == 50.0
    session.tick_second(LOCAL_NS)
    assert session.imu_rate_hz == 0.0


def test_arduplane_auto_at_a_nav_land_item_starts_the_approach():
    # ArduPlane in AUTO, in the air (landed_state IN_AIR, not LANDING): only the current mission
    # item says it is landing. MISSION_CURRENT -> MISSION_REQUEST_INT -> MISSION_ITEM_INT
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    session = Session(settings())
    ap, ground = autopilot_packer(), mavlink.MAVLink(None)

    def feed(msg, t_s):
        out = session.on_bytes(msg.pack(ap), LOCAL_NS + int(t_s * 1e9))
        return [m for data in out for m in ground.parse_buffer(data) or []]

    feed(ap.heartbeat_encode(1, 3, 0x80 | 1, 10, 4), 0.0)  # ArduPlane AUTO, armed
    feed(ap.extended_sys_state_encode(0, 2), 0.0)  # IN_AIR
    asked = feed(ap.mission_current_encode(2), 0.1)
    assert [(m.get_type(), m.seq, m.target_system) for m in asked] == [("MISSION_REQUEST_INT", 2, 1)]
    waypoint = ap.mission_item_int_encode(255, 197, 2, 6, mavlink.MAV_CMD_NAV_WAYPOINT, 1, 1,
                                          0, 0, 0, 0, 0, 0, 100.0, 0)
    feed(waypoint, 0.2)
    assert session.phases.phase.value == "idle"  # a waypoint: not landing
    assert feed(ap.mission_current_encode(2), 0.3) == []  # the same item: not asked again
    feed(ap.mission_current_encode(3), 0.4)
    land = ap.mission_item_int_encode(255, 197, 3, 6, mavlink.MAV_CMD_NAV_LAND, 1, 1,
                                      0, 0, 0, 0, 0, 0, 0.0, 0)
    said = feed(land, 0.5)
    assert session.phases.phase.value == "approach"
    text = "".join(m.text for m in said if m.get_type() == "STATUSTEXT")  # MAVLink 2 chunks joined
    assert "idle -> approach: ArduPlane AUTO at a NAV_LAND item" in text, text


def test_scaled_imu_is_taken_when_configured_with_a_warning():
    session = Session(settings(imu_message="SCALED_IMU"))
    ap = autopilot_packer()
    session.on_bytes(ap.heartbeat_encode(1, 3, 0x80 | 1, 10, 4).pack(ap), LOCAL_NS)
    for k in range(1, 601):  # 3 s at 200 Hz, millisecond time; 1 g down in mG
        t_ms = 10_000 + k * 5
        session.on_bytes(ap.scaled_imu_encode(t_ms, 0, 0, -1000, 0, 0, 0, 0, 0, 0).pack(ap),
                         LOCAL_NS + k * 5_000_000)
        if k % 200 == 0:
            session.tick_second(LOCAL_NS + k * 5_000_000)
    st = session.status()
    assert st["imu"]["message"] == "SCALED_IMU" and st["imu"]["samples"] == 600
    assert st["imu"]["rate_hz"] == 200.0  # on the autopilot's clock: whole ms here
    assert session.counters["imu_scaled_imu_warning"] == 1


def test_an_autopilot_reboot_forgets_its_origin_and_solution(rng):
    # the EKF of the new boot may set a new origin: our output (NED about it) waits for it
    session = flown(rng)
    assert session.ap.origin is not None and session.ap.position is not None
    ap = autopilot_packer()
    session.on_bytes(ap.highres_imu_encode(1000, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 1000, 0, 0, 20, 0x3F).pack(ap),
                     LOCAL_NS + 6_100_000_000)  # its clock from zero: a reboot
    assert session.counters["resets"] == 1
    assert session.ap.origin is None and session.ap.position is None and session.ap.system_id == 1
    assert session.output_blocked() == "not_aligned"
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    peer = mavlink.MAVLink(None)
    out = session.tick_second(LOCAL_NS + 6_200_000_000)
    asked = [m for data in out for m in peer.parse_buffer(data) or []
             if m.get_type() == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL]
    # every stream asked for again (its rates are the new boot's defaults), the origin among them
    assert mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN in {int(m.param1) for m in asked}


def test_largest_eigenvalue_in_closed_form_matches_numpy():
    rng = np.random.default_rng(5)
    for k in range(3000):
        A = rng.normal(size=(3, 3)) * 10.0 ** rng.uniform(-3, 3)
        M = [A @ A.T, np.diag(rng.uniform(0.0, 5.0, 3)), np.diag([2.0, 2.0, 2.0 + 1e-12]),
             np.full((3, 3), 1.0)][k % 4]  # general, diagonal, a near-triple root, rank one
        expected = np.linalg.eigvalsh(M).max()
        # the cubic's trigonometric root: measured worst 3e-13 relative over these cases
        assert session.largest_eigenvalue_sym3(M.tolist()) == pytest.approx(expected, rel=1e-11, abs=1e-15)
    assert session.largest_eigenvalue_sym3((4.0 * np.eye(3)).tolist()) == 4.0
