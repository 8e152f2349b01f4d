"""The emulated autopilot answers TIMESYNC as ArduPilot does: with its clock at the request's
arrival, not at the sample it is at (a late emulator's replies were offsets tens of ms off); it
reads vision in its own local frame (ArduPilot's Location arithmetic, PX4's map projection)."""

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion import earth, local_frame
from sitl.autopilot import BOOT_US, Emulator


class _Link:
    def __init__(self):
        self.sent = []

    def sendto(self, data, peer):
        self.sent.append(data)


def _emulator():
    t = np.array([0.0, 0.005, 0.01])
    truth = (t, np.zeros((3, 3)), np.zeros((3, 3)), np.tile([0.9, 0.5, 100.0], (3, 1)), np.zeros((3, 3)),
             np.tile(np.eye(3), (3, 1, 1)))
    emulator = Emulator(truth, t_td=10.0, touchdown_lla=[0.9, 0.5, 100.0])
    emulator.sock, emulator.peer = _Link(), None
    return emulator


def test_timesync_is_answered_with_the_clock_at_arrival_even_when_late():
    emulator = _emulator()
    emulator.t_now = 0.005  # the sample it is at: 0.295 s behind schedule
    request = mavlink.MAVLink_timesync_message(0, 123_456)
    emulator.handle(request, now=0.3)
    reply = mavlink.MAVLink(None).parse_char(emulator.sock.sent[-1])
    assert reply.get_type() == "TIMESYNC" and reply.ts1 == 123_456
    assert reply.tc1 == (BOOT_US + 300_000) * 1000  # 0.3 s after the start, on its boot clock


# -- its local frame ----------------------------------------------------------------------------------

class _Still:
    """A motion that stays at one point, level, facing north."""

    def __init__(self, lla):
        self.lla = np.asarray(lla, dtype=float)

    def truth(self, t):
        n = np.size(t)
        return np.tile(self.lla, (n, 1)), np.zeros((n, 3)), None, np.tile(np.eye(3), (n, 1, 1))


def _vpe(emulator, r_n, usec=1):
    cov = [0.0] * 21
    for i in (0, 6, 11, 15, 18, 20):
        cov[i] = 0.04
    msg = mavlink.MAVLink_vision_position_estimate_message(usec, *r_n, 0.0, 0.0, 0.0, cov, 0)
    msg.pack(emulator.mav)  # gives it its wire bytes, as a received one has
    return msg


def _scored(autopilot, offset_from_origin_n_e):
    """The report of one VPE at the true point, once in the autopilot's frame and once in the
    tangent plane, at a point offset_from_origin_n_e (m) from the EKF origin, 55 deg N."""
    touchdown = np.array([np.radians(55.0), np.radians(37.0), 150.0])
    t = np.array([0.0, 0.005, 0.01])
    emulator = Emulator((t, np.zeros((3, 3)), np.zeros((3, 3)), np.tile(touchdown, (3, 1)), np.zeros((3, 3)),
                         np.tile(np.eye(3), (3, 1, 1))), t_td=10.0, touchdown_lla=touchdown,
                        autopilot=autopilot)
    emulator.sock, emulator.peer = _Link(), None
    point = earth.lla_from_ned(np.array([*offset_from_origin_n_e, -50.0]), emulator.origin)
    motion = _Still(point)
    reports = {}
    for name, r_n in (("own", emulator.ned_local(point, emulator.origin)),
                      ("tangent", earth.ned_from_lla(point, emulator.origin))):
        emulator.received = [(0.0, _vpe(emulator, r_n))]
        reports[name] = emulator.report(motion)
    return emulator, reports


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_it_reads_vision_in_its_own_local_frame(autopilot):
    emulator, reports = _scored(autopilot, (1500.0, 800.0))
    own, tangent = reports["own"], reports["tangent"]
    assert own["local_frame"] == autopilot
    assert own["pos_err_rms_m"] < 1e-3  # float32 on the wire: ~0.1 mm at 1.7 km
    # the tangent plane's numbers name another point: metres at 1.7 km, and the report says how far
    assert tangent["pos_err_rms_m"] > 0.5
    assert tangent["pos_err_rms_m"] == pytest.approx(own["tangent_plane_offset_max_m"], abs=1e-3)
    r_true = emulator.ned_local(_Still(earth.lla_from_ned(np.array([1500.0, 800.0, -50.0]),
                                                          emulator.origin)).lla, emulator.origin)
    assert np.allclose(own["vpe_truth"][0][1:], r_true, atol=1e-4)  # truth.csv: in its own frame


def test_it_says_what_it_is_in_its_heartbeat_and_local_position():
    for autopilot, mav_autopilot, mode in (("ardupilot", mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 10),
                                           ("px4", mavlink.MAV_AUTOPILOT_PX4, (4 << 16) | (6 << 24))):
        emulator = _emulator_as(autopilot)
        emulator.send_named("HEARTBEAT", 0.0)
        hb = mavlink.MAVLink(None).parse_char(emulator.sock.sent[-1])
        assert (hb.autopilot, hb.custom_mode) == (mav_autopilot, mode)
        emulator.send_named("LOCAL_POSITION_NED", 0.0)
        lpn = mavlink.MAVLink(None).parse_char(emulator.sock.sent[-1])
        expected = local_frame.ned_from_lla(autopilot, *emulator.lla[0], tuple(emulator.origin))
        assert np.allclose([lpn.x, lpn.y, lpn.z], expected, atol=1e-3)
    with pytest.raises(ValueError, match="autopilot"):
        _emulator_as("inav")


def _emulator_as(autopilot):
    t = np.array([0.0, 0.005, 0.01])
    touchdown = np.array([np.radians(55.0), np.radians(37.0), 150.0])
    lla = earth.lla_from_ned(np.array([2000.0, -300.0, -80.0]), touchdown)
    emulator = Emulator((t, np.zeros((3, 3)), np.zeros((3, 3)), np.tile(lla, (3, 1)), np.zeros((3, 3)),
                         np.tile(np.eye(3), (3, 1, 1))), t_td=10.0,
                        touchdown_lla=[np.radians(55.0), np.radians(37.0), 150.0], autopilot=autopilot)
    emulator.sock, emulator.peer = _Link(), None
    emulator.clock = None
    return emulator


class _Northbound:
    """20 m/s north from the touchdown point's latitude, level (truth at any t; the emulator
    holds it at touchdown itself)."""

    def __init__(self, lla0):
        self.lla0 = np.asarray(lla0, dtype=float)

    def truth(self, t):
        t = np.atleast_1d(np.asarray(t, dtype=float))
        lla = earth.lla_from_ned(np.column_stack([20.0 * t, 0 * t, 0 * t]), self.lla0)
        return lla, np.tile([20.0, 0.0, 0.0], (t.size, 1)), None, np.tile(np.eye(3), (t.size, 1, 1))


def test_vpes_after_touchdown_are_scored_against_the_imu_it_sent():
    """After touchdown the emulator repeats its last IMU sample (no deceleration) while its
    truth stands still: a VPE 0.5 s later that went on at the touchdown velocity is right about
    what it was given - scored against that motion, counted, and not a wrong position."""
    emulator = _emulator_as("ardupilot")
    emulator.t_td = float(emulator.t[-1])  # touchdown at the segment's end
    motion = _Northbound(emulator.lla[0])
    t_state = emulator.t_td + 0.5
    lla_on = earth.lla_from_ned(np.array([20.0 * t_state, 0.0, 0.0]), emulator.lla[0])
    emulator.state_times = lambda vpe: (np.array([t_state]), np.array([False]))
    emulator.received = [(t_state, _vpe(emulator, emulator.ned_local(lla_on, emulator.origin)))]
    report = emulator.report(motion)
    assert report["vpe_after_touchdown"] == 1 and report["wrong_positions"] == 0
    assert report["pos_err_rms_m"] < 1e-3
    # truth.csv keeps the vehicle where it stopped
    r_stopped = emulator.ned_local(motion.truth(emulator.t_td)[0][0], emulator.origin)
    assert np.allclose(report["vpe_truth"][0][1:], r_stopped, atol=1e-3)
