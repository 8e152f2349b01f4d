"""TIMESYNC: the offset is learned from scripted exchanges, delays and reboots are handled."""

import random

import pytest

from companion.timesync import TimeSync

OFFSET = 5_000_000_000_000  # the autopilot's clock runs 5000 s ahead of ours, ns


def exchange(ts, t_local, up_ns, down_ns, offset=OFFSET):
    """Our request at t_local, the remote answers after up_ns, we receive down_ns later."""
    tc1 = t_local + up_ns + offset
    return ts.on_reply(tc1, t_local, t_local + up_ns + down_ns)


def test_answers_requests_only():
    assert TimeSync.answer(0, 123, 999) == (999, 123)
    assert TimeSync.answer(5, 123, 999) is None


def test_offset_is_learned_and_robust_to_one_slow_reply():
    ts = TimeSync()
    assert ts.offset_ns is None and ts.local_from_remote_us(10) is None
    for k in range(4):
        assert exchange(ts, k * 10**8, 300_000, 300_000)
    assert not ts.converged
    exchange(ts, 5 * 10**8, 300_000, 2_000_000)  # an asymmetric reply: 0.85 ms off
    exchange(ts, 6 * 10**8, 300_000, 300_000)
    assert ts.converged and ts.offset_ns == OFFSET  # the median ignores the one bad sample
    assert ts.local_from_remote_us((OFFSET + 10**9) // 1000) == 10**6


def test_long_round_trips_are_refused():
    ts = TimeSync(max_rtt_ns=10_000_000)
    assert not exchange(ts, 0, 6_000_000, 6_000_000)
    assert not ts.on_reply(OFFSET, 10, 5)  # a reply from the future: negative rtt
    assert ts.refused_rtt == 2 and ts.offset_ns is None


def test_a_remote_clock_jump_restarts_the_estimate():
    ts = TimeSync(jump_samples=5)
    for k in range(10):
        exchange(ts, k * 10**8, 200_000, 200_000)
    # the autopilot reboots: its clock starts again near zero
    rebooted = 2_000_000_000 - 10**9
    used = [exchange(ts, (10 + k) * 10**8, 200_000, 200_000, offset=rebooted) for k in range(5)]
    assert used == [False] * 4 + [True] and ts.resets == 1
    assert ts.offset_ns == rebooted and not ts.converged


def test_bad_parameters():
    with pytest.raises(ValueError):
        TimeSync(window=3, min_samples=5)


@pytest.mark.parametrize("rate", [1.0 + 50e-6, 2.0, 0.5])
def test_a_remote_clock_at_another_rate_is_followed(rate):
    # a crystal 50 ppm fast, and a simulator at 2x and 0.5x the wall clock: one request a second
    # (5 a second until settled, as the daemon does), 0.3 ms each way
    ts = TimeSync()
    remote_at = lambda t_local: OFFSET + int(rate * t_local)  # noqa: E731
    t = 10**9
    for k in range(70):
        tc1 = remote_at(t + 300_000)
        assert ts.on_reply(tc1, t, t + 600_000)
        assert ts.settled == (k >= 14)
        t += 10**9 if ts.settled else 2 * 10**8
    assert ts.converged and ts.resets == 0 and ts.skew == pytest.approx(rate - 1.0, abs=1e-9)
    # our time of a remote instant 0.5 s after the last exchange: within 1 us (a constant offset
    # would be (rate - 1) * 0.5 s off at best: 25 us at 50 ppm, 0.5 s at 2x)
    t_local = t + 5 * 10**8
    assert abs(ts.local_from_remote_us(remote_at(t_local) // 1000) - t_local // 1000) <= 1
    assert abs(ts.remote_from_local_us(t_local // 1000) - remote_at(t_local) // 1000) <= 1


def _worst_error_ms(seed, fast_until):
    """40 s of exchanges on a jittery link (each way 0-10 ms, uniform: half the replies are over
    the 10 ms round trip and refused), requested at 5 Hz until ``fast_until`` holds, then at 1 Hz;
    the largest error of our time of a remote instant, at each reply and up to the next, ms."""
    rng = random.Random(seed)
    ts, t, worst = TimeSync(), 10**9, 0.0
    while t < 41 * 10**9:
        up, down = rng.uniform(0, 1e7), rng.uniform(0, 1e7)
        ts.on_reply(int(t + up) + OFFSET, t, int(t + up + down))
        step = 10**9 if fast_until(ts) else 2 * 10**8
        for f in (0.0, 0.5, 1.0) if ts.converged else ():
            t_local = int(t + f * step)
            ours_us = ts.local_from_remote_us((t_local + OFFSET) // 1000)
            worst = max(worst, abs(ours_us - t_local // 1000) / 1e3)
        t += step
    return worst


def test_fast_requests_until_settled_keep_the_map_within_milliseconds_on_a_jittery_link():
    # the daemon's rule: 5 Hz until the window of 15 is full. A path asymmetry is at most 5 ms
    # (a 10 ms round trip), so 15 ms is three such samples' worth of fit error (measured: 11 ms
    # at worst over 200 seeds, 6 ms at the 90th percentile)
    assert max(_worst_error_ms(seed, lambda ts: ts.settled) for seed in range(50)) < 15.0
    # the rule before it, 5 Hz only until converged (5 samples), extrapolated a line through
    # ~1 s of samples over 1 s gaps: 104 ms off at worst over 200 seeds; a VPE's usec that far
    # off is a position at the wrong time to PX4
    assert max(_worst_error_ms(seed, lambda ts: ts.converged) for seed in range(50)) > 30.0
