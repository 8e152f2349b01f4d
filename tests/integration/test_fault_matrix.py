"""The fault-injection matrix on the simulated clock (docs/reliability.md): each row a scenario
delivered in process to a Session (the service's synchronous brain) the way
tests/integration/test_session.py does, with the fault injected into the scripted approach's
events, and what the service must do checked. The real-process rows (SIGKILL and restart,
SIGHUP, the UDP flood, the full disk) are in test_restart.py, test_flood.py, test_disk_full.py.

For every row: no exception out of the Session (the daemon would count it as a handler error),
no wrong position — the product's definition, tests/scripted.is_wrong: the Mahalanobis distance
of the sent position under its sent 3x3 covariance above chi2_3(1 - 1e-9) = 44.8, against the
truth at the time the message says (``usec`` on our clock: a right position stamped at the wrong
time is a wrong position for the autopilot) — no stale output (each VPE's state newer than the
last one's, and no older than 0.1 s when it goes out), and the counters and STATUSTEXT say what
happened.
"""

import copy
import dataclasses
import functools
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion import earth
from companion import session as session_mod
from companion.session import Session
from tests.scripted import (
    BOOT_US,
    approach_events,
    autopilot_packer,
    is_wrong,
    session_settings,
    statustexts,
    truth_ned,
)

LOCAL_NS = 5_000_000_000  # our monotonic clock at t = 0
SEED = 20261213
STALE_S = 0.1  # an output whose state is older than this (3 output periods) when it goes out is stale
COAST_LIMIT_S = 5.0  # output.coast_limit_s where a row sets one (the default is none: the covariance bounds the coast)
_SETTINGS = []


def settings(**kw):
    """The service's settings of test_session.py (loaded once: the calibration file is parsed)."""
    if not _SETTINGS:
        _SETTINGS.append(session_settings())
    return dataclasses.replace(_SETTINGS[0], **kw)


def events(duration_s=20.0, seed=SEED, **kw):
    """The scripted approach's events (a list: the rows alter them)."""
    s = settings()
    return list(approach_events(np.random.default_rng(seed), s.camera, s.mount, s.landmark_map,
                                duration_s=duration_s, **kw))


@dataclasses.dataclass
class Flown:
    """What a Session sent over a flight: VPE (arrival t s, message) and STATUSTEXT (``texts``:
    (t s, text), MAVLink 2 chunks joined)."""

    session: Session
    vpe: list
    statustexts: list  # (t, STATUSTEXT message), chunks as they came

    @property
    def texts(self):
        return statustexts(self.statustexts)

    def arrivals(self):
        return np.array([t for t, _ in self.vpe])

    def state_times(self):
        """The time each VPE says its state is at (s on the flight's timeline): usec is on our clock."""
        return np.array([(m.usec * 1000 - LOCAL_NS) * 1e-9 for _, m in self.vpe])

    def wrong(self):
        """[(arrival t, state t)] of the wrong positions sent."""
        if not self.vpe:
            return []
        t_state = self.state_times()
        truth = truth_ned(t_state)
        return [(t, ts) for (t, m), ts, r in zip(self.vpe, t_state, truth, strict=True) if is_wrong(m, r)]

    def stale(self):
        """[(arrival t, state t)] of the VPE whose state is not newer than the previous one's, or
        older than STALE_S when it went out."""
        t_state, out, last = self.state_times(), [], -math.inf
        for (t, _), ts in zip(self.vpe, t_state, strict=True):
            if ts <= last or t - ts > STALE_S:
                out.append((t, ts))
            last = max(last, ts)
        return out

    def said(self, prefix):
        """Times of the STATUSTEXT starting with prefix."""
        return [t for t, text in self.texts if text.startswith(prefix)]

    def sent_between(self, t0, t1):
        return int(((self.arrivals() >= t0) & (self.arrivals() < t1)).sum())


def fly(session, evs, remote_ns=None, *, until_s=None):
    """Deliver events to the session on the simulated clock: (t, "mavlink", message) packed by
    the scripted autopilot, (t, "bytes", raw datagram), (t, "detections", (time_usec, uv)).
    Our clock reads LOCAL_NS + t; tick_second runs at every whole second (also through gaps in
    the events, up to until_s); TIMESYNC requests are answered on the autopilot's clock
    remote_ns(t) (BOOT_US at t = 0 by default) with a 0.2 ms round trip."""
    ap = autopilot_packer()
    ground = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    remote_ns = remote_ns or (lambda t: BOOT_US * 1000 + int(t * 1e9))
    flown = Flown(session, [], [])

    def deliver(outputs, now_ns, t):
        for data in outputs:
            for out in ground.parse_buffer(data) or []:
                kind = out.get_type()
                if kind == "TIMESYNC" and out.tc1 == 0:
                    reply = ap.timesync_encode(remote_ns(t) + 100_000, out.ts1).pack(ap)
                    deliver(session.on_bytes(reply, now_ns + 200_000), now_ns, t)
                elif kind == "VISION_POSITION_ESTIMATE":
                    flown.vpe.append((t, out))
                elif kind == "STATUSTEXT":
                    flown.statustexts.append((t, out))

    next_tick = 0.0

    def tick_until(t):
        nonlocal next_tick
        while next_tick <= t:
            now_ns = LOCAL_NS + int(next_tick * 1e9)
            deliver(session.tick_second(now_ns), now_ns, next_tick)
            next_tick += 1.0

    for t, kind, payload in evs:
        tick_until(t)
        now_ns = LOCAL_NS + int(t * 1e9)
        if kind == "mavlink":
            deliver(session.on_bytes(payload.pack(ap), now_ns), now_ns, t)
        elif kind == "bytes":
            deliver(session.on_bytes(payload, now_ns), now_ns, t)
        else:
            time_usec, uv = payload
            uv = uv.tolist() if isinstance(uv, np.ndarray) else uv
            deliver(session.on_detections(time_usec, uv, now_ns), now_ns, t)
    if until_s is not None:
        tick_until(until_s)
    return flown


def assert_safe(flown):
    """What every row demands: something was sent, nothing wrong, nothing stale."""
    assert flown.vpe, flown.session.counters
    assert not flown.wrong(), flown.wrong()[:5]
    assert not flown.stale(), flown.stale()[:5]


def with_detections(evs, fn):
    """evs with each detections payload replaced by fn(t, (time_usec, uv)) (None: not sent)."""
    out = []
    for t, kind, payload in evs:
        if kind == "detections":
            payload = fn(t, payload)
            if payload is None:
                continue
        out.append((t, kind, payload))
    return out


def with_imu(evs, fn):
    """evs with each HIGHRES_IMU message replaced by fn(t, msg) (None: not sent)."""
    out = []
    for t, kind, payload in evs:
        if kind == "mavlink" and payload.get_type() == "HIGHRES_IMU":
            payload = fn(t, payload)
            if payload is None:
                continue
        out.append((t, kind, payload))
    return out


def retimed(evs, fn):
    """evs delivered at fn(t, kind) instead of t (in delivery order)."""
    return sorted(((fn(t, kind), kind, payload) for t, kind, payload in evs), key=lambda e: e[0])


def shift_clock(evs, at_s, shift_us):
    """The autopilot's clock jumps by shift_us at at_s: every time field it stamps from then on
    (IMU, GNSS, attitude, barometer, and the camera's capture times, on the same clock)."""
    out = []
    for t, kind, payload in evs:
        if t >= at_s and kind == "mavlink":
            name = payload.get_type()
            if name in ("HIGHRES_IMU", "GPS_RAW_INT"):
                payload.time_usec += shift_us
            elif name in ("GLOBAL_POSITION_INT", "ATTITUDE_QUATERNION", "SCALED_PRESSURE"):
                payload.time_boot_ms += shift_us // 1000
        elif kind == "detections" and payload[0] >= BOOT_US + at_s * 1e6:
            payload = (payload[0] + shift_us, payload[1])
        out.append((t, kind, payload))
    return out


def clock_after(at_s, shift_us):
    """The autopilot's clock (ns) at t for shift_clock(at_s, shift_us), for TIMESYNC."""
    return lambda t: BOOT_US * 1000 + int(t * 1e9) + (shift_us * 1000 if t >= at_s else 0)


def clock_jump(evs, at_s, shift_us):
    """fly()'s events and remote_ns for the autopilot's clock jumping by shift_us at at_s."""
    return shift_clock(evs, at_s, shift_us), clock_after(at_s, shift_us)


def later_camera(extra_s, t0, t1):
    """For retimed(): the detections delivered in [t0, t1) arrive extra_s later (earlier if < 0)."""
    return lambda t, kind: t + extra_s if kind == "detections" and t0 <= t < t1 else t


def fixes(flown, reason, t0=-math.inf, t1=math.inf):
    """Frames of the flight (capture t s on the approach) with the given outcome."""
    return [e["t_s"] - BOOT_US * 1e-6 for e in flown.session.events
            if e["event"] == "fix" and e["reason"] == reason and t0 <= e["t_s"] - BOOT_US * 1e-6 < t1]


# -- the camera ---------------------------------------------------------------------------------


def test_camera_stops_the_filter_coasts_then_the_output_stops_and_resumes():
    # Given the detections stopping at 10 s and coming back at 16 s, and a coast limit configured
    flown = fly(Session(settings(coast_limit_s=COAST_LIMIT_S)),
                with_detections(events(22.0), lambda t, p: None if 10 <= t < 16 else p))
    assert_safe(flown)
    # the filter coasts on the SINS for coast_limit_s after the last fix, then the output stops
    # and says why; nothing in between; it starts again with the camera
    (stop,) = flown.said("companion: vision output stopped: coast_limit")
    assert 10.0 + COAST_LIMIT_S - 0.2 < stop < 10.0 + COAST_LIMIT_S + 0.1
    assert flown.sent_between(10.0, stop) > 0.9 * 30 * (stop - 10.0)  # the coast: 30 Hz on
    assert flown.sent_between(stop + 0.05, 16.0) == 0
    assert [t for t in flown.said("companion: vision output started") if t > 16.0], flown.texts
    assert flown.session.counters["output_blocked_coast_limit"] > 0


def test_late_frames_within_the_fusion_horizon_are_fused_at_their_time():
    # Given 0.3 s more camera latency from 10 to 16 s (the horizon is 0.5 s)
    flown = fly(Session(settings()), retimed(events(), later_camera(0.3, 10.0, 16.0)))
    assert_safe(flown)
    assert len(fixes(flown, "accepted", 10.0, 15.9)) >= 58  # all 60 but at most the edges
    assert not flown.said("companion: vision output stopped")


def test_frames_later_than_the_horizon_are_stale_and_the_output_stops():
    # Given 0.8 s more latency from 10 to 16 s: beyond the 0.5 s horizon, nothing can be fused
    flown = fly(Session(settings(coast_limit_s=COAST_LIMIT_S)), retimed(events(), later_camera(0.8, 10.0, 16.0)))
    assert_safe(flown)
    assert len(fixes(flown, "stale")) >= 58 and not fixes(flown, "accepted", 10.0, 15.9)
    assert flown.said("companion: vision output stopped")  # said, whatever the reason's name
    assert flown.said("companion: vision output started")[-1] > 16.0  # and back once on time


def test_frames_out_of_order_the_older_is_stale_the_newer_fused():
    # Given pairs of consecutive frames swapped from 10 to 16 s (the newer one arrives first)
    evs = events()
    idx = [i for i, (t, kind, _) in enumerate(evs) if kind == "detections" and 10.0 <= t < 16.0]
    for a, b in zip(idx[0::2], idx[1::2], strict=True):
        evs[a], evs[b] = (evs[a][0], "detections", evs[b][2]), (evs[b][0], "detections", evs[a][2])
    flown = fly(Session(settings()), evs)
    assert_safe(flown)
    # the newer one, ahead of the IMU, is held until the IMU reaches it and fused; the older one
    # then arrives behind a fused fix: stale (the estimator takes fixes in capture order)
    c = flown.session.counters
    assert c["fix_held_for_imu"] == c["fix_stale"] == len(idx) // 2
    assert len(fixes(flown, "accepted", 10.0, 16.0)) >= len(idx) // 2 - 1
    assert not flown.said("companion: vision output stopped")  # one stale frame at a time


def test_frames_ahead_of_a_late_imu_stream_are_held_within_a_bound():
    # Given the IMU stream 3 s behind the camera from 10 to 16 s (a frame arrives before the IMU
    # reaches its capture time): up to FUTURE_FIXES frames are held, the oldest dropped beyond
    sess = Session(settings())
    seen, on_detections = [], sess.on_detections

    def watched(*args):
        out = on_detections(*args)
        seen.append(len(sess._future))  # the Session's deque of frames ahead of the IMU
        return out

    sess.on_detections = watched
    flown = fly(sess, retimed(events(), later_camera(-3.0, 10.0, 16.0)))
    assert_safe(flown)
    assert max(seen) == session_mod.FUTURE_FIXES  # the bound is reached, never passed
    c = sess.counters
    assert c["fix_dropped_future_full"] > 0 and c["fix_held_for_imu"] > session_mod.FUTURE_FIXES


def shifted_landmark(shift, t0, t1, rng=None):
    """Detections whose G centroid is moved by shift px (or, with rng, to a random point of the
    image: a distractor) for frames delivered in [t0, t1)."""
    def fn(t, payload):
        if not t0 <= t < t1:
            return payload
        uv = payload[1].copy()
        uv[1] = rng.uniform((0.0, 0.0), (1280.0, 720.0)) if rng is not None else uv[1] + shift
        return (payload[0], uv)
    return fn


def test_a_spurious_landmark_is_refused_and_a_burst_of_them_stops_the_output():
    # Given G's centroid on a distractor (a random point of the image) from 10 to 13 s
    rng = np.random.default_rng(SEED)
    flown = fly(Session(settings()), with_detections(events(), shifted_landmark(None, 10.0, 13.0, rng)))
    assert_safe(flown)
    reasons = ("no_consistent_solution", "gated", "ambiguous_solution")
    refused = sum(len(fixes(flown, r, 10, 13)) for r in reasons)
    assert refused >= 29 and not fixes(flown, "accepted", 10.0, 12.95)
    # five refused in a row: the output stops and says so; it starts again on good fixes
    (stop,) = flown.said("companion: vision output stopped: rejected_streak")
    assert 10.0 < stop < 11.0
    assert [t for t in flown.said("companion: vision output started") if t > 13.0]


def test_a_landmark_a_few_pixels_off_is_gated_or_harmless():
    # Given G 3 px off for 3 s (6 sigma of the 0.5 px detections: the subtle case, some of it
    # passes the gate): whatever is accepted must not make a wrong position
    off = shifted_landmark(np.array([3.0, 0.0]), 10.0, 13.0)
    flown = fly(Session(settings()), with_detections(events(), off))
    assert_safe(flown)
    assert fixes(flown, "gated", 10.0, 13.0)
    assert not flown.session.counters.get("camera_resets")  # 3 s of it: shorter than reset_after_s


def test_a_single_spurious_frame_is_refused_without_stopping_the_output():
    rng = np.random.default_rng(SEED)
    flown = fly(Session(settings()), with_detections(events(), shifted_landmark(None, 10.0, 10.1, rng)))
    assert_safe(flown)
    assert not fixes(flown, "accepted", 9.99, 10.05)
    assert not flown.said("companion: vision output stopped")
    assert not flown.session.counters.get("camera_resets")  # one spurious fix is no reason to reset


def test_fixes_noisier_than_configured_are_scaled_not_gated():
    # Given detections of 0.3 px noise sent to a service told 0.08 px (a sigma tuned to someone
    # else's camera: R 14x too small in variance): the monitor scales R by the fixes' own
    # scatter, the fixes stay accepted and the output honest
    # (no capture-time sigma: its per-landmark part, ~0.4 px here, would cover the 0.3 px alone)
    flown = fly(Session(settings(detection_sigma_px=0.08, capture_time_sd=0.0)), events(20.0))
    assert_safe(flown)
    f = flown.session.status()["filter"]
    # the scale estimates the 14x of the centroids less what the mount's sigma already covers;
    # measured 11.4 (the window's median spreads ~24 %)
    assert 7.0 < f["r_scale"] <= 16.0, f
    assert len(fixes(flown, "accepted", 8.0, 20.0)) > 0.9 * 120
    assert not flown.said("companion: vision output stopped")


def sins_error_at(session, evs, t_probe, seen):
    """evs, noting in seen the SINS's position error ("err", m) and its largest position sigma
    ("sd", m) at t_probe."""
    for t, kind, payload in evs:
        if kind == "mavlink" and "err" not in seen and t >= t_probe and session.estimator is not None:
            nav = session.estimator.nav()
            r = earth.ned_from_lla(np.array([nav.lat, nav.lon, nav.h]), np.array(session.settings.touchdown_lla))
            seen["err"] = float(np.linalg.norm(r - truth_ned(t)[0]))
            seen["sd"] = float(np.sqrt(session.estimator.P.diagonal()[:3].max()))
        yield t, kind, payload


@pytest.mark.parametrize("transfer", [True, False])
def test_transfer_alignment_learns_the_imu_while_the_gnss_is_there(transfer):
    # Given an accelerometer biased by (0.05, -0.04, 0.03) m/s^2 (the filter told 0.02), the
    # GNSS lost at 8 s and the first frame at 15 s: fused at 2 Hz from 2 to 8 s, the autopilot's
    # solution teaches the filter the bias and the tilt, and the SINS coasts 7 s on them
    s, seen = Session(settings(transfer_alignment=transfer)), {}
    evs = with_detections(events(16.0, gnss_lost_s=8.0, accel_bias_mps2=(0.05, -0.04, 0.03)),
                          lambda t, p: p if t >= 15.0 else None)
    flown = fly(s, sins_error_at(s, evs, 14.9, seen))
    assert_safe(flown)
    if transfer:
        assert s.counters["reference_accepted"] >= 11  # 2 Hz over the 6 s of GNSS after alignment
        # measured 2.6 m, sigma 1.8 m; without it 5.8 m (sigma 15 m): its own sigma holds it
        assert seen["err"] < 3.5 and seen["err"] < 3.0 * seen["sd"], seen
    else:
        assert "reference_accepted" not in s.counters and seen["err"] > 4.0, seen


def glitched_imu(t0, t1, df_b):
    """HIGHRES_IMU with df_b (3,) m/s^2 added to its specific force in [t0, t1): an IMU glitch
    (clipping, a bad sample run) that leaves the SINS metres and metres a second off while its
    covariance says centimetres: a filter that lost the world."""
    def fn(t, msg):
        if not t0 <= t < t1:
            return msg
        m = copy.copy(msg)
        m.xacc, m.yacc, m.zacc = msg.xacc + df_b[0], msg.yacc + df_b[1], msg.zacc + df_b[2]
        return m
    return fn


def test_a_diverged_filter_is_reset_to_the_agreeing_fixes_and_says_so():
    # Given an IMU glitch at 10 s (0.5 s of 36 m/s^2 more): the SINS runs off, every fix is gated; after
    # reset_after_s (5 s) of agreeing refused fixes the filter is reset to them, the reset counter
    # goes up, STATUSTEXT says it, and the output resumes after min_fixes with right positions
    # (the positions sent before the rejected streak stops the output are the glitch's: what an
    # IMU glitch does to any INS before the fixes can say so)
    s = Session(settings())
    flown = fly(s, with_imu(events(25.0), glitched_imu(10.0, 10.5, (30.0, 20.0, 0.0))))
    assert s.counters.get("camera_resets") == 1, s.counters
    (said,) = flown.said("companion: filter reset to the camera")
    assert 15.0 < said < 16.5
    assert s.reset_counter == 1
    after = [m for t, m in flown.vpe if t > said]
    assert after and all(m.reset_counter == 1 for m in after)
    late = [w for w in flown.wrong() if w[0] > said]
    assert not late, late[:3]
    assert flown.sent_between(said + 1.0, 25.0) > 0.9 * 30 * (24.0 - said)


def occluded(t0, t1, which=(1,)):
    """Detections with the landmarks `which` (0 R, 1 G, 2 B) not found (null) in [t0, t1)."""
    def fn(t, payload):
        if not t0 <= t < t1:
            return payload
        return (payload[0], [None if k in which else payload[1][k].tolist() for k in range(3)])
    return fn


def test_one_landmark_occluded_gives_no_fix_and_no_wrong_position():
    # Given G not found (a null entry) from 10 to 13 s
    flown = fly(Session(settings()), with_detections(events(), occluded(10.0, 13.0)))
    assert_safe(flown)
    assert flown.session.counters["fix_landmark_missing"] == 30
    assert not fixes(flown, "accepted", 10.0, 12.95)
    assert [t for t in flown.said("companion: vision output started") if t > 13.0] or not flown.said(
        "companion: vision output stopped")


@pytest.mark.parametrize("which", [(1,), (0, 1, 2)], ids=["one_landmark", "all_landmarks"])
def test_frames_without_a_fix_coast_like_no_frames(which):
    # an occlusion shorter than coast_limit_s is a coast: the output goes on through it
    flown = fly(Session(settings()), with_detections(events(), occluded(10.0, 13.0, which)))
    assert not flown.said("companion: vision output stopped")
    assert flown.sent_between(10.0, 13.0) > 0.9 * 30 * 3.0


@functools.cache
def lost_near_touchdown(coast_limit_s=None):
    """The last 30 s of the approach (62 to 92 s; 25 m to 2 m above the touchdown point, the
    GNSS lost at 66 s, SCALED_PRESSURE at 10 Hz), the camera losing every landmark at 82 s, 13 m
    above the touchdown point (flown once for the tests that read it)."""
    evs = [e for e in events(92.0, gnss_lost_s=66.0, baro_hz=10) if e[0] >= 62.0]
    return fly(Session(settings(coast_limit_s=coast_limit_s)),
               with_detections(evs, lambda t, p: None if t >= 82.0 else p))


def test_all_landmarks_lost_near_touchdown_the_output_coasts_to_touchdown_and_says_so():
    # the default: no time limit on the coast; the SINS (baro-aided, the biases the filter learnt)
    # goes on to touchdown with its growing covariance, said once as coasting
    flown = lost_near_touchdown()
    assert_safe(flown)
    assert not flown.said("companion: vision output stopped")
    (said,) = flown.said("companion: vision output coasting")
    assert 82.0 + 0.9 < said < 82.0 + 1.3  # COAST_SAY_S after the last fix (+ its latency)
    assert flown.sent_between(82.0, 92.0) > 0.95 * 30 * 10.0  # 30 Hz to the end
    sd = [math.sqrt(m.covariance[0]) for t, m in flown.vpe if t > 82.0]
    assert sd[-1] > sd[0]  # the sent sigma grows over the coast
    assert flown.session.counters["output_coasting"] == 1


def test_all_landmarks_lost_near_touchdown_the_filter_coasts_then_stops_and_says_so():
    # with a coast limit configured, the output stops there
    flown = lost_near_touchdown(COAST_LIMIT_S)
    assert_safe(flown)  # the coast included: the last seconds before touchdown are the ones that matter
    (stop,) = flown.said("companion: vision output stopped: coast_limit")
    assert 82.0 + COAST_LIMIT_S - 0.2 < stop < 82.0 + COAST_LIMIT_S + 0.1
    assert flown.sent_between(82.0, stop) > 0.9 * 30 * (stop - 82.0)
    assert not flown.sent_between(stop + 0.05, 99.0)
    assert flown.session.phases.phase.value == "fusing"  # losing the landmarks does not end the landing
    assert flown.session.status()["baro"]["aiding"]  # the barometer holds the height from there


def test_the_stop_below_decision_height_is_said_in_full():
    # longer than a STATUSTEXT's 50 characters: sent in MAVLink 2 chunks (id, chunk_seq)
    flown = lost_near_touchdown(COAST_LIMIT_S)
    (text,) = [text for _, text in flown.texts if text.startswith("companion: vision output stopped")]
    assert "below decision height" in text and "without vision" in text, text


# -- the IMU ------------------------------------------------------------------------------------


@functools.cache
def imu_stopped():
    """No IMU message from 10 to 13 s (everything else goes on)."""
    return fly(Session(settings()), with_imu(events(), lambda t, m: None if 10.0 <= t < 13.0 else m))


def test_imu_messages_stop_it_is_said_and_nothing_is_sent_until_they_return():
    flown = imu_stopped()
    assert_safe(flown)
    # our once-a-second tick sees it (IMU_STALE_NS, 0.5 s, after the last message): said once
    (said,) = flown.said("companion: IMU messages stopped")
    assert 10.5 < said <= 11.0 + 1e-9
    assert flown.said("companion: vision output stopped: imu_stopped") == [said]
    assert flown.session.counters["imu_stopped"] == 1 and flown.session.counters["imu_imu_gap"] == 1
    assert flown.sent_between(10.0, 13.0) == 0  # the output is driven by the IMU: nothing to coast on


def test_after_imu_messages_return_the_filter_recovers():
    # over the gap the SINS coasts on its last velocity and attitude; the filter grows P by what
    # that misses (the turn and acceleration of 3 s of turbulence), so the fixes are taken again
    flown = imu_stopped()
    assert len(fixes(flown, "accepted", 13.5, 20.0)) > 40
    assert [t for t in flown.said("companion: vision output started") if 13.0 < t < 15.0]


def test_imu_nan_samples_are_refused_counted_and_survived():
    # Given one HIGHRES_IMU in ten with a NaN from 10 to 12 s, and every one from 14 to 14.3 s
    count = iter(range(10**9))

    def nan(t, msg):
        k = next(count)
        if (10.0 <= t < 12.0 and k % 10 == 0) or 14.0 <= t < 14.3:
            msg.xacc = math.nan
        return msg

    flown = fly(Session(settings()), with_imu(events(), nan))
    assert_safe(flown)
    c = flown.session.counters
    assert c["imu_non_finite"] == 40 + 60
    assert c["imu_imu_gap"] == 1  # the 0.3 s run of them is a gap, coasted over
    assert flown.sent_between(15.0, 20.0) > 0.9 * 30 * 5.0  # and the output goes on after it


def test_imu_huge_values_are_refused_and_counted():
    # Given one HIGHRES_IMU in ten with a gyro at 1e6 rad/s from 10 to 12 s (beyond the
    # sensor's full scale: refused, the next sample integrates over the interval)
    count = iter(range(10**9))

    def huge(t, msg):
        if 10.0 <= t < 12.0 and next(count) % 10 == 0:
            msg.xgyro = 1e6
        return msg

    flown = fly(Session(settings()), with_imu(events(), huge))
    assert_safe(flown)
    assert flown.session.counters["imu_out_of_range"] == 40
    assert not flown.said("companion: vision output stopped")


def test_a_run_of_out_of_range_imu_samples_sends_nothing_stale():
    # Given 1 s of samples with a 3e38 m/s^2 accelerometer (a stuck sensor word)
    def stuck(t, msg):
        if 14.0 <= t < 15.0:
            msg.zacc = 3e38
        return msg

    flown = fly(Session(settings()), with_imu(events(), stuck))
    assert flown.session.counters["imu_out_of_range"] == 200
    assert not flown.stale(), flown.stale()[:5]


@functools.cache
def rebooted():
    """The autopilot's clock going back to zero at 10 s (a reboot), its GNSS still there."""
    return fly(Session(settings()), events(gnss_lost_s=99.0, reboot_at_s=10.0), clock_after(10.0, -BOOT_US))


def test_an_autopilot_reboot_resets_the_filter_and_bumps_the_reset_counter():
    flown = rebooted()
    sess = flown.session
    assert sess.counters["resets"] == 1 and sess.reset_counter == 1
    (reset,) = flown.said("companion: filter reset")
    assert reset == pytest.approx(10.0, abs=0.01)
    # the output before it carries reset_counter 0, every one after it 1 (the autopilot's EKF
    # re-anchors on the next output instead of jumping)
    counters = [(t, m.reset_counter) for t, m in flown.vpe]
    assert {c for t, c in counters if t < 10.0} == {0} and {c for t, c in counters if t > 10.0} == {1}
    assert [e for e in sess.events if e["event"] == "reset"][0]["reset_counter"] == 1


def test_after_an_autopilot_reboot_nothing_wrong_or_stale_is_sent():
    # the new boot's clock is a new clock: TIMESYNC restarts with the filter, and nothing goes
    # out stamped through the old boot's offset (10 s, its uptime, in the past)
    flown = rebooted()
    assert_safe(flown)
    assert flown.sent_between(10.0, 20.0) > 0  # and the output came back on the new boot


def test_the_imu_clock_going_back_a_little_is_refused_and_nothing_wrong_is_sent():
    # Given the autopilot's clock going back 0.5 s at 10 s (less than a reboot): the samples up
    # to the old time are refused (time not increasing), the SINS misses that motion
    flown = fly(Session(settings()), *clock_jump(events(), 10.0, -500_000))
    assert_safe(flown)
    c = flown.session.counters
    assert c.get("imu_time_not_increasing", 0) + c.get("resets", 0) > 0  # counted, as refused or as a reset
    # and said: the output stopping (the fixes disagree with the SINS) or the filter reset
    assert [t for t in flown.said("companion: vision output stopped") + flown.said("companion: filter reset")
            if 10.0 <= t < 12.0], flown.texts


def test_the_imu_clock_jumping_ahead_is_counted():
    # Given the autopilot's clock jumping 2 s ahead at 10 s (no reboot): to the SINS a 2 s gap
    flown = fly(Session(settings()), *clock_jump(events(), 10.0, 2_000_000))
    c = flown.session.counters
    assert c.get("imu_imu_gap", 0) + c.get("resets", 0) == 1  # coasted over as a gap, or reset


@pytest.mark.parametrize("jump_s", [2.0, 30.0])
def test_the_imu_clock_jumping_ahead_sends_nothing_wrong(jump_s):
    jump_us = int(jump_s * 1e6)
    flown = fly(Session(settings()), *clock_jump(events(), 10.0, jump_us))
    assert_safe(flown)


@functools.cache
def frozen_clock():
    """From 10 s on, every HIGHRES_IMU carries the same time_usec (a stuck clock: the messages
    keep coming at 200 Hz, their time does not move). Returns the flight and the length of the
    estimator's IMU history after each message."""
    sess, first, lengths = Session(settings()), [], []

    def freeze(t, msg):
        if t >= 10.0:
            first.append(msg.time_usec)
            msg.time_usec = first[0]
        return msg

    on_bytes = sess.on_bytes

    def watched(data, now_ns):
        out = on_bytes(data, now_ns)
        if sess.estimator is not None:
            lengths.append(len(sess.estimator._history))  # the delayed-fusion horizon's samples
        return out

    sess.on_bytes = watched
    return fly(sess, with_imu(events(), freeze)), lengths


def test_a_frozen_imu_clock_is_refused_counted_and_sends_nothing():
    flown, _ = frozen_clock()
    assert not flown.wrong() and not flown.stale()
    assert flown.session.counters["imu_time_not_increasing"] == 2000  # every sample from 10 s on
    assert not flown.sent_between(10.01, 99.0)  # the output follows the IMU time: it stopped


def test_a_frozen_imu_clock_keeps_the_imu_history_bounded():
    _, lengths = frozen_clock()
    # the horizon (0.5 s) at 200 Hz is 100 samples; twice that is the bound
    assert max(lengths) <= 200, max(lengths)


def test_a_frozen_imu_clock_is_said():
    flown, _ = frozen_clock()
    assert [t for t in flown.said("companion: vision output stopped") if 10.0 <= t < 11.5], flown.texts


# -- the link -----------------------------------------------------------------------------------


def duplicated(evs, copies):
    out = []
    for e in evs:
        out += [e] * copies
    return out


@functools.cache
def twice():
    """Every MAVLink message and every detections datagram delivered twice."""
    evs = events()
    return evs, fly(Session(settings()), duplicated(evs, 2))


def test_duplicated_messages_are_refused_and_counted():
    evs, flown = twice()
    assert flown.vpe and not flown.wrong()
    (aligned,) = flown.said("companion: SINS aligned")
    imu = sum(1 for t, kind, p in evs if kind == "mavlink" and p.get_type() == "HIGHRES_IMU" and t >= aligned)
    c = flown.session.counters
    assert c["imu_time_not_increasing"] == imu  # from the alignment on, every copy refused, counted
    assert c["fix_stale"] == c["fix_accepted"]  # the copy of a fused frame is older than it
    late = flown.arrivals()[flown.arrivals() > 5.0]
    assert abs((late.size - 1) / (late[-1] - late[0]) - 30.0) < 0.3  # the 30 Hz output, not 60
    assert not flown.said("companion: vision output stopped")


def test_duplicated_imu_messages_never_repeat_an_output():
    _, flown = twice()
    assert not flown.stale(), flown.stale()[:5]


def test_ten_copies_of_everything_do_not_stop_the_output():
    flown = fly(Session(settings()), duplicated(events(12.0), 10))
    assert_safe(flown)
    assert not flown.said("companion: vision output stopped")


def test_garbage_and_malformed_mavlink_are_counted_and_every_real_message_still_read():
    # Given, around the real datagrams: random bytes; random bytes glued in front of a real
    # datagram; copies of real IMU frames with a flipped payload byte (bad CRC), cut short, with
    # a false start marker inside, and with a message id this dialect does not know
    rng = np.random.default_rng(SEED)
    ap = autopilot_packer()
    evs, real_imu, bad = [], 0, 0
    for k, (t, kind, payload) in enumerate(events()):
        if kind != "mavlink":
            evs.append((t, kind, payload))
            continue
        data = payload.pack(ap)
        real_imu += payload.get_type() == "HIGHRES_IMU"
        case = k % 7
        if case == 0:  # random bytes, then the real datagram
            noise = rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8)
            evs.append((t, "bytes", noise.tobytes()))
            bad += 1
        elif case == 1:  # random bytes glued in front of it, in the same datagram
            data = rng.integers(0, 256, int(rng.integers(1, 40)), dtype=np.uint8).tobytes() + data
        elif case == 2:  # a copy with a payload byte flipped: its CRC no longer matches
            flipped = bytearray(data)
            flipped[12] ^= 0x5A
            evs.append((t, "bytes", bytes(flipped)))
            bad += 1
        elif case == 3:  # a copy cut short: the parser must resync on the real one after it
            evs.append((t, "bytes", data[: int(rng.integers(1, len(data)))]))
        elif case == 4:  # a false start announcing a 255-byte frame, in front of it
            data = b"\xfd\xff" + data
        elif case == 5:  # a copy with a message id this dialect does not know (11259375)
            unknown = bytearray(data)
            unknown[7:10] = (0xABCDEF).to_bytes(3, "little")
            evs.append((t, "bytes", bytes(unknown)))
        evs.append((t, "bytes", data))
    # the link is a byte stream to the parser: a false start holds the frames after it until the
    # length it announced has arrived (up to 280 bytes); these complete the last one
    evs.append((t, "bytes", bytes(300)))
    flown = fly(Session(settings()), evs)
    assert_safe(flown)
    c = flown.session.counters
    assert c["rx_highres_imu"] == real_imu  # not one real IMU message lost to the garbage
    assert c["bad_data"] >= bad and c["unknown_dropped"] > 0
    assert c.get("imu_time_not_increasing", 0) == 0  # and none taken twice
    late = flown.arrivals()[flown.arrivals() > 5.0]
    assert abs((late.size - 1) / (late[-1] - late[0]) - 30.0) < 0.3


def test_a_stalled_link_delivers_a_backlog_that_is_not_sent_as_stale_positions():
    # Given the whole link silent for 0.4 s at 12 s, then its backlog at once (a stalled loop or
    # router): the output instants of the backlog's states would go out up to 0.4 s old, which
    # the autopilot takes near their arrival. Those more than OUTPUT_LATE_US old are not sent
    # (counted, said once in the log), the newest are, and the output goes on after.
    sess = Session(settings())
    flown = fly(sess, retimed(events(), lambda t, kind: 12.4 if 12.0 <= t < 12.4 else t))
    assert_safe(flown)
    # 12 output instants in the 0.4 s; those of 12.0-12.3 s are > 0.1 s old at 12.4 s
    assert 8 <= sess.counters["output_late"] <= 10, sess.counters.get("output_late")
    arrivals = flown.arrivals()
    assert ((arrivals > 12.4) & (arrivals < 13.0)).sum() >= 15  # 30 Hz on after the backlog
    assert not flown.said("companion: vision output stopped")


# -- issue 14: who may feed the navigation (docs/security.md, "Whom we believe") ---------------


@functools.cache
def clean_flight():
    return fly(Session(settings()), events())


def foreign_messages(evs, packer, *, every_s=0.1, t0=2.0, imu_hz=50):
    """evs with a foreign sender's messages (packer's system and component) from t0: a far
    GPS_GLOBAL_ORIGIN, EXTENDED_SYS_STATE ON_GROUND, a trusted GNSS solution 2 km off, an
    attitude upside down, SCALED_PRESSURE at sea level, MISSION_CURRENT, COMMAND_ACK, every
    every_s; HIGHRES_IMU on its own clock at imu_hz. Returns (events, messages injected)."""
    out, n, next_slow, next_imu = [], 0, t0, t0
    lat, lon = int(56.0e7), int(38.0e7)
    for t, kind, payload in evs:
        while next_slow <= t:
            tms = int(next_slow * 1000) + 777_000
            for msg in (packer.gps_global_origin_encode(lat, lon, 0),
                        packer.extended_sys_state_encode(0, mavlink.MAV_LANDED_STATE_ON_GROUND),
                        packer.gps_raw_int_encode(tms * 1000, 3, lat, lon, 100_000, 100, 100, 1000, 0, 12),
                        packer.global_position_int_encode(tms, lat, lon, 100_000, 0, 1000, 0, 0, 0),
                        packer.attitude_quaternion_encode(tms, 0.0, 1.0, 0.0, 0.0, 0, 0, 0),
                        packer.scaled_pressure_encode(tms, 1013.25, 0.0, 2000),
                        packer.ekf_status_report_encode(0x1FF, 0, 0, 0, 0, 0),
                        packer.mission_current_encode(7),
                        packer.command_ack_encode(511, 0)):
                out.append((next_slow, "bytes", msg.pack(packer)))
                n += 1
            next_slow += every_s
        while next_imu <= t:
            msg = packer.highres_imu_encode(int(next_imu * 1e6) + 123_456_789, 0, 0, -9.8, 0.3, 0, 0,
                                            0, 0, 0, 1000, 0, 0, 20, 0x3F)
            out.append((next_imu, "bytes", msg.pack(packer)))
            n += 1
            next_imu += 1.0 / imu_hz
        out.append((t, kind, payload))
    return out, n


@pytest.mark.parametrize("sender", [(42, 1), (1, 154)], ids=["other_system", "other_component"])
def test_a_foreign_senders_messages_are_counted_and_ignored(sender):
    # Given a foreign sender (system 42; or a gimbal, component 154 of the autopilot's system)
    # sending, unsigned, an EKF origin 100 km off, ON_GROUND, a trusted GNSS 100 km off and an
    # IMU on its own clock (issue 14 item 1: the VPE moved 1100 m, the output stopped as landed,
    # 392 filter resets); Then none of it reaches the navigation: the same output as without it,
    # nothing wrong or stale, every message counted as ignored, the sender said once in the log
    packer = mavlink.MAVLink(None, srcSystem=sender[0], srcComponent=sender[1])
    evs, injected = foreign_messages(events(), packer)
    flown = fly(Session(settings()), evs)
    assert_safe(flown)
    c = flown.session.counters
    assert c["ignored_not_autopilot"] == injected
    assert not c.get("resets") and flown.session.phases.phase.value == "fusing"
    assert flown.session.ap.origin == clean_flight().session.ap.origin
    clean = clean_flight()
    assert len(flown.vpe) == len(clean.vpe)
    assert [m.x for _, m in flown.vpe] == [m.x for _, m in clean.vpe]  # not moved by a metre, nor a bit
    assert c["rx_highres_imu"] == clean.session.counters["rx_highres_imu"]


def test_a_second_autopilot_is_reported_not_followed():
    # Given the autopilot (1/1), then from 3 s another autopilot's HEARTBEAT (system 42, an
    # ArduCopter) and a GCS's (issue 14 item 2: the latest HEARTBEAT redirected our stream
    # requests to 42); Then the autopilot stays 1/1, our requests go to system 1, the second
    # autopilot is said once (STATUSTEXT and log) and counted at every HEARTBEAT
    other = mavlink.MAVLink(None, srcSystem=42, srcComponent=1)
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    evs = []
    for t, kind, payload in events():
        evs.append((t, kind, payload))
        if kind == "mavlink" and payload.get_type() == "HEARTBEAT" and t >= 3.0:
            evs.append((t, "bytes", other.heartbeat_encode(2, 3, 0x80 | 1, 4, 4).pack(other)))
            evs.append((t, "bytes", gcs.heartbeat_encode(6, 8, 0, 0, 4).pack(gcs)))
    sess = Session(settings())
    flown = fly(sess, evs)
    assert_safe(flown)
    beats = sum(1 for t, kind, p in events()
                if kind == "mavlink" and p.get_type() == "HEARTBEAT" and t >= 3.0)
    assert sess.ap.system_id == 1 and sess.ap.component_id == 1 and sess.ap.vehicle_type == 1
    assert sess.counters["second_autopilot_heartbeat"] == beats
    assert sess.counters["ignored_not_autopilot"] == beats  # the GCS's
    assert flown.said("companion: second autopilot 42/1 ignored") == [3.0]
    ground = mavlink.MAVLink(None)
    sess.ap.mission_seq, sess.ap.mission_command = 3, None  # so that a MISSION_REQUEST_INT goes too
    sess._seen.clear()  # every stream asked for again
    targets = {m.target_system for data in sess.tick_second(LOCAL_NS + 30 * 10**9)
               for m in ground.parse_buffer(data) or [] if hasattr(m, "target_system")}
    assert targets == {1}


def test_only_a_heartbeat_of_an_autopilot_makes_the_autopilot_and_nothing_counts_before_it():
    # Given, before the autopilot's first HEARTBEAT, a GCS's and a companion's HEARTBEAT and a
    # foreign IMU stream; Then neither is the autopilot, nothing before the autopilot's first
    # HEARTBEAT is used (counted), and after it the flight is as without them
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    mavros = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    early = [(0.0, "bytes", gcs.heartbeat_encode(6, 8, 0, 0, 4).pack(gcs)),
             (0.0, "bytes", mavros.heartbeat_encode(18, 0, 0, 0, 4).pack(mavros)),
             (0.0, "bytes", gcs.gps_global_origin_encode(0, 0, 0).pack(gcs))]
    sess = Session(settings())
    flown = fly(sess, early + events())
    assert_safe(flown)
    assert (sess.ap.system_id, sess.ap.component_id) == (1, 1)
    assert sess.counters["ignored_before_autopilot"] == 3
    assert len(flown.vpe) == len(clean_flight().vpe)


def test_a_reboot_of_the_autopilot_is_the_same_autopilot():
    # Given the autopilot rebooting (its clock back to 0 at 10 s) while a second autopilot
    # (system 42) sends HEARTBEATs all along; Then after the reboot the autopilot is still 1/1
    # (its reboot is not a new autopilot, and the reset does not make 42 one)
    other = mavlink.MAVLink(None, srcSystem=42, srcComponent=1)
    evs = []
    for t, kind, payload in events(reboot_at_s=10.0):
        evs.append((t, kind, payload))
        if kind == "mavlink" and payload.get_type() == "HEARTBEAT":
            evs.append((t, "bytes", other.heartbeat_encode(1, 3, 0x80 | 1, 10, 4).pack(other)))
    sess = Session(settings())
    flown = fly(sess, evs)
    assert not flown.wrong() and sess.counters["resets"] == 1
    assert (sess.ap.system_id, sess.ap.component_id) == (1, 1)
    assert sess.counters["second_autopilot_heartbeat"] == sum(p[:2] == b"\xfd\x09" for _, kind, p in evs
                                                              if kind == "bytes")
