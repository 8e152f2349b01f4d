"""TIMESYNC: the offset is learned from scripted exchanges, delays and reboots are handled."""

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
