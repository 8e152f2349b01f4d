"""The emulated autopilot answers TIMESYNC as ArduPilot does: with its clock at the request's
arrival, not at the sample it is at (a late emulator's replies were offsets tens of ms off)."""

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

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
