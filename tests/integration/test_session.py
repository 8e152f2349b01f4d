"""The service's brain on a scripted approach: an ArduPlane-like message stream and camera
detections in, VISION_POSITION_ESTIMATE out, checked against truth. No sockets: the bytes are
real MAVLink 2 produced and parsed by pymavlink."""

import dataclasses
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion import config
from companion.eskf import ImuNoise
from companion.estimator import FilterConfig
from companion.session import ServiceSettings, Session
from companion.vision import FixForm
from companion import earth
from tests.scripted import (BOOT_US, TOUCHDOWN, UNDULATION, approach_events, autopilot_packer, is_wrong,
                            truth_ned)

LOCAL_NS = 5_000_000_000  # our monotonic clock at t = 0


def settings(**kw):
    noise = ImuNoise(math.radians(0.15) / 60, 0.03 / 60, math.radians(5.0) / 3600, 0.02)
    return ServiceSettings(TOUCHDOWN, config.load_calibration(isolated=False), config.load_mount(),
                           config.load_landmarks(), FilterConfig(noise, pos_sd=5.0, vel_sd=0.2), **kw)


def fly(session, rng, camera=None, record=None, local_ns=LOCAL_NS, **kw):
    """Deliver the scripted approach; returns the VPE messages sent and the truth at their times.
    camera(t, uv_px list): the detections the session gets (None: not sent); record: a list
    that gets every output's bytes; local_ns: our clock at the approach's t = 0."""
    ap, ground = autopilot_packer(), mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    s = session.settings
    sent, truth = [], []
    reboot_at_s = kw.get("reboot_at_s")

    def deliver(outputs, now_ns, t):
        if record is not None:
            record.extend(outputs)
        for data in outputs:
            for out in ground.parse_buffer(data) or []:
                if out.get_type() == "TIMESYNC" and out.tc1 == 0:  # our request: the autopilot answers
                    # on its clock, which a reboot starts again from zero (as its IMU's)
                    rebooted = reboot_at_s is not None and t >= reboot_at_s
                    remote_ns = (0 if rebooted else BOOT_US * 1000) + int(t * 1e9) + 100_000
                    session.on_bytes(ap.timesync_encode(remote_ns, out.ts1).pack(ap), now_ns + 200_000)
                elif out.get_type() == "VISION_POSITION_ESTIMATE":
                    sent.append(out)
                    truth.append(truth_ned(t)[0])

    last_second = -1.0
    for t, kind, payload in approach_events(rng, s.camera, s.mount, s.landmark_map, **kw):
        now_ns = local_ns + int(t * 1e9)
        if kind == "mavlink":
            deliver(session.on_bytes(payload.pack(ap), now_ns), now_ns, t)
        else:
            time_usec, uv_px = payload
            uv_px = uv_px.tolist() if camera is None else camera(t, uv_px.tolist())
            if uv_px is not None:
                deliver(session.on_detections(time_usec, uv_px, now_ns), now_ns, t)
        if t - last_second >= 1.0:
            last_second = t
            deliver(session.tick_second(now_ns), now_ns, t)
    return sent, np.array(truth)


def test_scripted_approach_sends_believable_vision(rng):
    session = Session(settings(output_frame="ekf_origin"))
    sent, truth = fly(session, rng)
    assert session.phases.phase.value == "fusing"
    assert session.timesync.converged
    assert len(sent) > 0.8 * 30 * 50  # ~30 Hz once fusing (fusing starts within seconds)
    assert not any(is_wrong(m, r) for m, r in zip(sent, truth, strict=True))
    # usec is on our clock (the TIMESYNC-mapped IMU time), not the autopilot's
    assert abs(sent[-1].usec - (LOCAL_NS // 1000 + 60_000_000)) < 100_000
    assert session.counters.get("fix_accepted", 0) > 400


def test_the_output_follows_the_imu_clock_and_the_same_calls_give_the_same_bytes():
    # the output instants are a 30 Hz grid on the autopilot's IMU time: 30 per second of
    # fusing whatever our clock does, and two sessions fed the same calls send the same bytes
    # (what a replay of a recording relies on), the second with every HIGHRES_IMU decoded into
    # a pymavlink message instead of through Codec.highres_imu's direct path
    outputs, counters = [], []
    for generic in (False, True):
        session = Session(settings())
        if generic:
            session.codec.highres_imu = lambda data: None
        outputs.append([])
        sent, _ = fly(session, np.random.default_rng(3), duration_s=30.0, record=outputs[-1])
        counters.append(session.counters)
    assert outputs[0] == outputs[1] and len(outputs[0]) > 1000
    assert counters[0] == counters[1] and counters[0]["rx_highres_imu"] > 5000
    stamps = np.array([m.usec for m in sent]) * 1e-6
    late = stamps[stamps > stamps[0] + 2.0]  # past the start-up of TIMESYNC
    rate_hz = (len(late) - 1) / (late[-1] - late[0])
    assert abs(rate_hz - 30.0) < 0.3, rate_hz  # 200 Hz IMU: instants land within 5 ms of the grid


def test_the_output_stopping_is_said_with_its_reason():
    # the landmarks leave the view at 25 s: the filter coasts for coast_limit_s (5 s, configured),
    # then the output stops and a STATUSTEXT says why; nothing goes out after that
    session = Session(settings(coast_limit_s=5.0))
    texts = []
    sent, _ = fly(session, np.random.default_rng(5), duration_s=35.0,
                  camera=lambda t, uv: uv if t < 25.0 else None,
                  record=texts)
    statustexts = [m.text for data in texts for m in mavlink.MAVLink(None).parse_buffer(data) or []
                   if m.get_type() == "STATUSTEXT"]
    assert "companion: vision output started" in statustexts
    stopped = [t for t in statustexts if t.startswith("companion: vision output stopped")]
    assert stopped == ["companion: vision output stopped: coast_limit"], statustexts
    last_fix_usec = LOCAL_NS // 1000 + 25_000_000
    assert sent[-1].usec < last_fix_usec + 5_100_000  # the coast limit, plus one IMU-clock instant
    events = [e for e in session.events if e["event"] == "output"]
    assert [e["state"] for e in events] == ["started", "coasting", "stopped"] and events[2]["why"] == "coast_limit"


def test_a_missing_landmark_is_counted_and_not_fused(rng):
    session = Session(settings())
    fly(session, rng, duration_s=15.0, camera=lambda t, uv: [uv[0], None, uv[2]] if t > 10.0 else uv)
    assert session.counters["fix_landmark_missing"] >= 45  # 10 Hz for the last 5 s
    fixes = [e for e in session.events if e["event"] == "fix"]
    assert all(e["reason"] == "landmark_missing" for e in fixes if e["t_s"] > BOOT_US * 1e-6 + 10.1)


def test_camera_mode_sends_each_accepted_fix_alone(rng):
    session = Session(settings(output_mode="camera"))
    sent, truth = fly(session, rng, duration_s=30.0)
    accepted = session.counters["fix_accepted"]
    # one VPE per accepted fix once the output is believable (min_fixes and the phase first)
    assert 0.8 * accepted < len(sent) <= accepted
    assert session.counters.get("tx_vision_position_estimate") == len(sent)
    # stamped at capture: 10 Hz fixes, 100 ms apart on our clock
    gaps_s = np.diff([m.usec for m in sent[-20:]]) * 1e-6
    assert np.allclose(gaps_s, 0.1, atol=2e-3), gaps_s


def test_nothing_is_sent_before_the_filter_is_believable(rng):
    session = Session(settings(min_fixes=10**6))
    sent, _ = fly(session, rng, duration_s=10.0)
    assert sent == [] and session.phases.phase.value == "approach"
    assert session.counters["output_blocked_not_fusing"] > 0 and session.counters["fix_accepted"] > 50


def test_an_autopilot_reboot_resets_the_filter_and_bumps_the_counter(rng):
    session = Session(settings())
    sent, truth = fly(session, rng, duration_s=30.0, reboot_at_s=20.0)
    assert session.counters["resets"] == 1 and session.reset_counter == 1
    # the GNSS was lost at 5 s: the camera starts the SINS again, and what follows carries the
    # new counter (the autopilot resets or re-anchors on it); the old counter never comes back
    counters = [m.reset_counter for m in sent]
    assert counters[0] == 0 and counters[-1] == 1 and counters == sorted(counters)
    assert session.counters["aligned_camera"] == 1
    assert not any(is_wrong(m, r) for m, r in zip(sent, truth, strict=True))


def height_errors(session, rng, skip_s=0.0, **kw):
    """Deliver only the autopilot's messages (no camera: nothing corrects the height) from skip_s
    on; returns (t s, SINS ellipsoidal height minus truth m) once a second."""
    ap = autopilot_packer()
    s = session.settings
    out, last, last_tick = [], -1.0, -1.0
    motion = None
    for t, kind, payload in approach_events(rng, s.camera, s.mount, s.landmark_map, **kw):
        if kind != "mavlink" or t < skip_s:
            continue
        session.on_bytes(payload.pack(ap), LOCAL_NS + int(t * 1e9))
        if t - last_tick >= 1.0:  # the daemon's once-a-second tick (it measures the IMU rate)
            last_tick = t
            session.tick_second(LOCAL_NS + int(t * 1e9))
        if t - last >= 1.0 and session.estimator is not None:
            last = t
            if motion is None:
                from sitl.trajectory import PROFILES, landing_approach
                motion, _ = landing_approach(np.array(TOUCHDOWN), PROFILES["paper"])
            out.append((t, session.estimator.nav().h - motion.truth(np.array([t]))[0][0, 2]))
    return np.array(out)


def settings_xy(**kw):
    """settings() with the paper's 5-row fixes (no height): the barometer aids from alignment."""
    base = settings(**kw)
    return dataclasses.replace(base, filter=dataclasses.replace(base.filter, fix_form=FixForm.XY_ATT))


def test_barometric_aiding_bounds_the_vertical_channel():
    # Given a 0.03 m/s^2 accelerometer bias (mostly along down on this shallow glide) and no
    # camera fixes: the free vertical channel drifts by about bias * t^2 / 2 = 24 m in 40 s.
    bias = (0.0, 0.0, 0.03)
    free = Session(settings_xy(baro_aiding=False))
    errors_free = height_errors(free, np.random.default_rng(7), duration_s=40.0, baro_hz=10,
                                accel_bias_mps2=bias)
    aided = Session(settings_xy())
    errors_aided = height_errors(aided, np.random.default_rng(7), duration_s=40.0, baro_hz=10,
                                 accel_bias_mps2=bias)
    assert abs(errors_free[-1, 1]) > 15.0, errors_free[-1]
    # With SCALED_PRESSURE at 10 Hz (0.1 m noise): the loop's steady-state error to a constant
    # bias is bias * tau^2 = 0.75 m (tau = 5 s), plus the offset taken from one 0.1 m sample.
    late = errors_aided[errors_aided[:, 0] > 10.0, 1]
    assert np.abs(late).max() < 1.5, late
    assert aided.counters["baro_samples"] == 401 and aided.status()["baro"]["aiding"]
    assert "baro_samples" in free.counters and free.status()["baro"]["offset_m"] is None


def test_with_height_fixes_the_barometer_takes_over_when_they_end():
    # Given fixes with height until 20 s, then none (the landmarks out of view), and a
    # 0.05 m/s^2 accelerometer bias the filter has only partly estimated by then.
    def flown(baro_aiding):
        session = Session(settings(baro_aiding=baro_aiding))
        fly(session, np.random.default_rng(4), duration_s=20.0, baro_hz=10, accel_bias_mps2=(0, 0, 0.05))
        assert not session.status()["baro"]["aiding"]  # the camera holds the height while it sees
        errors = height_errors(session, np.random.default_rng(4), duration_s=50.0, baro_hz=10,
                               accel_bias_mps2=(0, 0, 0.05), skip_s=20.0)
        return session, errors

    aided, errors_aided = flown(True)
    free, errors_free = flown(False)
    assert aided.status()["baro"]["aiding"]
    # 30 s of coast: the free channel drifts on the residual bias (3.3 m here); the aided one
    # stays within the loop's steady state to that residual (residual * tau^2, ~0.2 m) plus the
    # height error at the last fix (0.1 m here): 1 m leaves room for another seed
    assert np.abs(errors_aided[:, 1]).max() < 1.0, errors_aided
    assert np.abs(errors_free[-1, 1]) > 2.0, errors_free[-1]


def test_the_imu_stopping_stops_the_output_and_is_said(rng):
    session = Session(settings())
    sent, _ = fly(session, rng, duration_s=20.0)
    assert sent and session.status()["output"]["blocked"] is None
    # the IMU stream ends at 20 s; our once-a-second tick, 1 s later, sees it
    out = session.tick_second(LOCAL_NS + 21_000_000_000)
    texts = [m.text for data in out for m in mavlink.MAVLink(None).parse_buffer(data) or []
             if m.get_type() == "STATUSTEXT"]
    assert texts == ["companion: IMU messages stopped", "companion: vision output stopped: imu_stopped"]
    assert session.counters["imu_stopped"] == 1
    # said once: the next tick adds nothing
    again = session.tick_second(LOCAL_NS + 22_000_000_000)
    assert not any(m.get_type() == "STATUSTEXT" for data in again
                   for m in mavlink.MAVLink(None).parse_buffer(data) or [])


def test_every_alternative_output_carries_the_same_solution(rng):
    # all six messages at each output instant; each one's position checked against truth in its
    # own units and frame (the decoding and layout are mavlink_io's tests)
    from companion.session import OUTPUT_MESSAGES

    session = Session(settings(messages=OUTPUT_MESSAGES))
    outputs = []
    sent, truth = fly(session, rng, duration_s=25.0, record=outputs)
    msgs = [m for data in outputs for m in mavlink.MAVLink(None).parse_buffer(data) or []]
    by_type = {}
    for m in msgs:
        by_type.setdefault(m.get_type(), []).append(m)
    assert {k: len(by_type[k]) for k in OUTPUT_MESSAGES} == {k: len(sent) for k in OUTPUT_MESSAGES}
    vpe, odo, mocap = sent[-1], by_type["ODOMETRY"][-1], by_type["ATT_POS_MOCAP"][-1]
    assert (odo.x, odo.y, odo.z) == (vpe.x, vpe.y, vpe.z) == (mocap.x, mocap.y, mocap.z)
    assert odo.frame_id == mavlink.MAV_FRAME_LOCAL_NED
    assert odo.estimator_type == mavlink.MAV_ESTIMATOR_TYPE_VIO
    assert odo.pose_covariance[0] == vpe.covariance[0]
    gps = by_type["GPS_INPUT"][-1]
    # GPS_INPUT is absolute: the IMU point's lat/lon and MSL height, against truth (2 m covers
    # the filter's error here, ~0.5 m, with margin; 1e-7 deg is 1.1 cm)
    true_lla = earth.lla_from_ned(truth[-1], np.array(TOUCHDOWN))
    north_m = math.radians(gps.lat * 1e-7 - math.degrees(true_lla[0])) * 6.37e6
    assert abs(north_m) < 2.0 and gps.fix_type == 3 and gps.satellites_visible >= 6
    assert abs(gps.alt - (true_lla[2] - UNDULATION)) < 2.0  # MSL: the autopilot's undulation applied
    # LANDING_TARGET: the touchdown point from us (ArduPilot: body FRD), as far as we are from it
    lt = by_type["LANDING_TARGET"][-1]
    assert lt.frame == mavlink.MAV_FRAME_BODY_FRD and lt.position_valid == 1
    assert abs(lt.distance - np.linalg.norm(truth[-1])) < 2.0


def test_without_a_trusted_gnss_the_camera_starts_the_sins(rng):
    # GNSS never trusted (no 3D fix at all): two unique fixes 0.5-2 s apart start the SINS,
    # the filter converges on the fixes that follow, and what is sent is never wrong
    session = Session(settings())
    outputs = []
    sent, truth = fly(session, rng, duration_s=30.0, gnss_lost_s=-1.0, record=outputs)
    st = session.status()
    assert st["alignment"]["source"] == "camera" and session.counters["aligned_camera"] == 1
    texts = [m.text for data in outputs for m in mavlink.MAVLink(None).parse_buffer(data) or []
             if m.get_type() == "STATUSTEXT"]
    assert "companion: SINS aligned from camera fixes" in texts
    assert len(sent) > 30 * 15, len(sent)  # fusing within seconds of the first fixes
    assert not any(is_wrong(m, r) for m, r in zip(sent, truth, strict=True))


def test_the_filter_recovers_after_an_imu_gap(rng, monkeypatch):
    # 0.3 s of IMU messages lost at 8 s (a USB hiccup, a congested link): the SINS coasts over
    # the gap and the filter grows P by what the coast misses, so the fixes after it are taken
    # again; before gap_rate_sd/gap_accel_sd every fix after such a gap was gated
    original = approach_events

    def with_gap(*args, **kw):
        for event in original(*args, **kw):
            if not (event[1] == "mavlink" and event[2].get_type() == "HIGHRES_IMU" and 8.0 <= event[0] < 8.3):
                yield event

    monkeypatch.setitem(globals(), "approach_events", with_gap)
    session = Session(settings())
    sent, truth = fly(session, rng, duration_s=16.0)
    c = session.counters
    assert c["imu_imu_gap"] == 1
    # the 3 frames of the gap and the first after it may be refused (held, stale or gated); the
    # ~75 after it are taken
    assert c["fix_accepted"] >= 135 and c.get("fix_gated", 0) <= 4, c
    assert not any(is_wrong(m, r) for m, r in zip(sent, truth, strict=True))


def test_highres_imu_pressure_is_the_barometer_without_scaled_pressure(monkeypatch):
    # an autopilot that streams no SCALED_PRESSURE but fills HIGHRES_IMU.abs_pressure (bit 9 of
    # fields_updated): the same aiding as the SCALED_PRESSURE test above, from that field
    from tests.scripted import isa_pressure_hpa

    original = approach_events

    def with_pressure(*args, **kw):
        for t, kind, payload in original(*args, **kw):
            if kind == "mavlink" and payload.get_type() == "HIGHRES_IMU":
                h_msl = TOUCHDOWN[2] - truth_ned(t)[0][2] - UNDULATION
                payload.abs_pressure = isa_pressure_hpa(h_msl)
                payload.fields_updated |= 0x200
            yield t, kind, payload

    monkeypatch.setitem(globals(), "approach_events", with_pressure)
    aided = Session(settings_xy())
    errors = height_errors(aided, np.random.default_rng(7), duration_s=30.0, accel_bias_mps2=(0.0, 0.0, 0.03))
    assert "rx_scaled_pressure" not in aided.counters and aided.counters["baro_samples"] > 5000
    late = errors[errors[:, 0] > 10.0, 1]
    # the loop's steady state to the bias, 0.75 m (see above); this pressure is noiseless
    assert np.abs(late).max() < 1.5, late


def test_go_around_is_asked_once_when_vision_stops_below_decision_height():
    # the camera ends at 25 s (above 1000 m the whole approach is "below" this decision height):
    # the stop after the coast limit asks for MAV_CMD_DO_GO_AROUND once, and says so
    session = Session(settings(go_around=True, decision_height_m=1000.0, coast_limit_s=5.0))
    outputs = []
    fly(session, np.random.default_rng(5), duration_s=35.0, camera=lambda t, uv: uv if t < 25.0 else None,
        record=outputs)
    msgs = [m for data in outputs for m in mavlink.MAVLink(None).parse_buffer(data) or []]
    commands = [m for m in msgs if m.get_type() == "COMMAND_LONG" and m.command == 191]
    assert len(commands) == 1 and commands[0].target_system == 1
    text = "".join(m.text for m in msgs if m.get_type() == "STATUSTEXT" and m.id != 0)
    assert "vision output stopped: coast_limit" in text and "go-around requested" in text


def test_after_a_barometer_held_coast_the_fixes_are_taken_again(rng):
    # the camera drops out for 3 s with SCALED_PRESSURE at 10 Hz: the barometer's loop holds the
    # vertical channel meanwhile (outside the error model); when the fixes come back they must be
    # taken. Before the estimator set the vertical errors to the loop's while it ran, P blamed the
    # fixes' height innovations on the accelerometer bias and every fix was gated 5 s later.
    session = Session(settings())
    sent, truth = fly(session, rng, duration_s=20.0, baro_hz=10,
                      camera=lambda t, uv: None if 8.0 < t < 11.0 else uv)
    assert session.counters.get("fix_gated", 0) == 0 and session.counters["fix_accepted"] >= 140
    assert session.status()["output"]["blocked"] is None  # still sending at the end
    assert not any(is_wrong(m, r) for m, r in zip(sent, truth, strict=True))
    # and once the fixes are back the vertical channel is the filter's again: its velocity error
    # correlated with the height and shrinking (every fix is late, fused through a checkpoint:
    # a checkpoint that carried the loop's target brought the loop back at every restore, held
    # the vertical velocity at the loop's 0.5 m/s uncorrelated, and let it drift 14 m/s unseen in
    # the SITL landing)
    P = session.estimator.P
    assert session.estimator.sins.h_aid is None and P[2, 5] != 0.0
    assert math.sqrt(P[5, 5]) < 0.5 * session.settings.filter.aided_vd_sd, math.sqrt(P[5, 5])


def test_a_new_boot_after_a_landing_is_a_new_flight():
    # a landing to ON_GROUND, then the autopilot reboots (its clock from zero) still armed and in
    # a landing mode: the phases start again from idle, the filter too, and vision flows again
    from tests.scripted import autopilot_packer as packer

    session = Session(settings())
    fly(session, np.random.default_rng(8), duration_s=12.0)
    ap = packer()
    session.on_bytes(ap.extended_sys_state_encode(0, 1).pack(ap), LOCAL_NS + 12_100_000_000)  # ON_GROUND
    assert session.phases.phase.value == "landed"
    sent, truth = fly(session, np.random.default_rng(9), duration_s=12.0, reboot_at_s=0.0,
                      local_ns=LOCAL_NS + 13_000_000_000)
    assert session.counters["resets"] == 1 and session.phases.phase.value == "fusing"
    assert sum(m.reset_counter == 1 for m in sent) > 30 * 3  # fusing again after the camera alignment
    assert not any(is_wrong(m, r) for m, r in zip(sent, truth, strict=True))


@pytest.mark.parametrize("set_origin", [True, False])
def test_an_autopilot_without_an_origin_gets_the_touchdown_point_when_configured(monkeypatch, set_origin):
    original = approach_events

    def no_origin(*args, **kw):
        for event in original(*args, **kw):
            if not (event[1] == "mavlink" and event[2].get_type() == "GPS_GLOBAL_ORIGIN"):
                yield event

    monkeypatch.setitem(globals(), "approach_events", no_origin)
    session = Session(settings(set_origin=set_origin))
    outputs = []
    sent, _ = fly(session, np.random.default_rng(2), duration_s=12.0, record=outputs)
    msgs = [m for data in outputs for m in mavlink.MAVLink(None).parse_buffer(data) or []]
    requests = [m for m in msgs if m.get_type() == "SET_GPS_GLOBAL_ORIGIN"]
    assert sent == [] and session.output_blocked() == "no_origin"  # nothing without a frame
    if not set_origin:
        assert requests == []
        return
    # from 5 s after the first HEARTBEAT, every 5 s: at 5 and 10 s; the touchdown point, MSL
    assert len(requests) == 2 and requests[0].target_system == 1
    r = requests[0]
    assert (r.latitude, r.longitude) == (550000000, 370000000)
    assert r.altitude == round((TOUCHDOWN[2] - UNDULATION) * 1000)  # GPS_RAW_INT's undulation


def test_only_the_autopilots_replies_to_our_requests_set_the_clock_offset():
    # a router carries TIMESYNC of other nodes: mavros or MAVSDK answering our requests on their
    # own clocks, and the autopilot answering their requests (their ts1). Neither is an offset of
    # the autopilot's clock from ours.
    session = Session(settings())
    ap, other = autopilot_packer(), mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    session.on_bytes(ap.heartbeat_encode(1, 3, 0x80 | 1, 10, 4).pack(ap), LOCAL_NS)
    offset_ns = BOOT_US * 1000 - LOCAL_NS  # the autopilot's clock minus ours
    for k in range(8):
        now = LOCAL_NS + (k + 1) * 200_000_000
        (request,) = session.timesync_request(now)
        ts1 = mavlink.MAVLink(None).parse_char(request).ts1
        assert ts1 == now
        # another node answers first, 1 s off; the autopilot answers another node's request
        session.on_bytes(other.timesync_encode(now + offset_ns + 10**9, ts1).pack(other), now + 100_000)
        session.on_bytes(ap.timesync_encode(now + offset_ns, now - 3_000_000).pack(ap), now + 100_000)
        session.on_bytes(ap.timesync_encode(now + offset_ns + 100_000, ts1).pack(ap), now + 200_000)
    ts = session.timesync
    assert ts.converged and ts.resets == 0 and ts.refused_rtt == 0
    assert ts.offset_ns == offset_ns  # symmetric 0.1 ms legs: exact
    c = session.counters
    assert c["timesync_reply_foreign"] == 8 and c["timesync_reply_not_ours"] == 8
    # a second reply to a request already answered (a duplicate through two router paths) is
    # not a new sample
    session.on_bytes(ap.timesync_encode(now + offset_ns + 100_000, ts1).pack(ap), now + 200_000)
    assert c["timesync_reply_not_ours"] == 9
