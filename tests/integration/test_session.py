"""The service's brain on a scripted approach: an ArduPlane-like message stream and camera
detections in, VISION_POSITION_ESTIMATE out, checked against truth. No sockets: the bytes are
real MAVLink 2 produced and parsed by pymavlink."""

import math

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion import config
from companion.eskf import ImuNoise
from companion.estimator import FilterConfig
from companion.session import ServiceSettings, Session
from tests.scripted import BOOT_US, TOUCHDOWN, approach_events, autopilot_packer, is_wrong, truth_ned

LOCAL_NS = 5_000_000_000  # our monotonic clock at t = 0


def settings(**kw):
    noise = ImuNoise(math.radians(0.15) / 60, 0.03 / 60, math.radians(5.0) / 3600, 0.02)
    return ServiceSettings(TOUCHDOWN, config.load_calibration(isolated=False), config.load_mount(),
                           config.load_landmarks(), FilterConfig(noise, pos_sd=5.0, vel_sd=0.2), **kw)


def fly(session, rng, **kw):
    """Deliver the scripted approach; returns the VPE messages sent and the truth at their times."""
    ap, ground = autopilot_packer(), mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    s = session.settings
    sent, truth = [], []

    def deliver(outputs, now_ns, t):
        for data in outputs:
            for out in ground.parse_buffer(data) or []:
                if out.get_type() == "TIMESYNC" and out.tc1 == 0:  # our request: the autopilot answers
                    remote_ns = BOOT_US * 1000 + int(t * 1e9) + 100_000
                    session.on_bytes(ap.timesync_encode(remote_ns, out.ts1).pack(ap), now_ns + 200_000)
                elif out.get_type() == "VISION_POSITION_ESTIMATE":
                    sent.append(out)
                    truth.append(truth_ned(t)[0])

    last_second = last_output = -1.0
    for t, kind, payload in approach_events(rng, s.camera, s.mount, s.landmark_map, **kw):
        now_ns = LOCAL_NS + int(t * 1e9)
        if kind == "mavlink":
            deliver(session.on_bytes(payload.pack(ap), now_ns), now_ns, t)
        else:
            deliver(session.on_detections(*payload, now_ns), now_ns, t)
        if t - last_second >= 1.0:
            last_second = t
            deliver(session.tick_second(now_ns), now_ns, t)
        if t - last_output >= 1.0 / 30:
            last_output = t
            deliver(session.tick_output(now_ns), now_ns, t)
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


def test_nothing_is_sent_before_the_filter_is_believable(rng):
    session = Session(settings(min_fixes=10**6))
    sent, _ = fly(session, rng, duration_s=10.0)
    assert sent == [] and session.phases.phase.value == "approach"
    assert session.counters["output_blocked_not_fusing"] > 0 and session.counters["fix_accepted"] > 50


def test_an_autopilot_reboot_resets_the_filter_and_bumps_the_counter(rng):
    session = Session(settings())
    sent, _ = fly(session, rng, duration_s=30.0, reboot_at_s=20.0)
    assert session.counters["resets"] == 1 and session.reset_counter == 1
    assert {m.reset_counter for m in sent} == {0}  # the GNSS was lost: no re-alignment, no output after
