"""Property-based fuzzing of the MAVLink byte stream through Codec.feed (issue 8, item 1).

hypothesis drives the case generator of ``tests/fuzz_mavlink.py`` (random bytes; valid frames
with bit flips, truncation, wrong CRC, wrong and huge lengths, bad flags, inserted and deleted
bytes; MAVLink 1 frames; replays; random reads), derandomised so CI sees the same examples every
run. The properties are the campaign's (:func:`tests.fuzz_mavlink.check_case`): nothing escapes
feed, every bad segment is counted, the valid frames after it still decode, the parse buffer
stays within one frame. ``python -m tests.fuzz_mavlink --seconds N`` is the long campaign.
"""

import io

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion import mavlink_io
from tests import fuzz_mavlink as fz

# Derandomised (the same examples in every run) and sized to run in a few seconds on CI's shared
# cores; no example database, so a run never depends on an earlier one.
CI = settings(derandomize=True, deadline=None, database=None, max_examples=500,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

kinds = st.integers(0, 8)
steps = st.one_of(
    st.tuples(st.just("valid"), kinds, st.booleans()),
    st.tuples(st.just("mutated"), kinds, st.booleans(), st.sampled_from(fz.MUTATIONS),
              st.integers(0, 1 << 16), st.integers(0, 255)),
    st.tuples(st.just("garbage"), st.binary(min_size=1, max_size=400)),
    st.tuples(st.just("garbage"), st.lists(st.sampled_from([0xFD, 0xFE, 0x00, 0xFF, 0x01]),
                                           min_size=1, max_size=60).map(bytes)),  # marker-dense
    st.tuples(st.just("replay"), st.integers(0, 100)),
)
plans = st.lists(steps, max_size=10)
cuts = st.lists(st.integers(1, 600), min_size=1, max_size=5)


def assert_case_holds(signed, plan, read_sizes):
    stream = fz.Stream(signed)
    chunks, valid, padding, bad = fz.build_case(stream, plan, read_sizes)
    crash, broken, _ = fz.check_case(stream.codec(), chunks, valid, padding, bad)
    assert crash is None, crash
    assert broken == [], (broken, plan, read_sizes)


@CI
@given(data=st.binary(max_size=4000), read_sizes=cuts)
def test_random_bytes_never_raise_and_keep_the_buffer_within_a_frame(data, read_sizes):
    codec = mavlink_io.Codec(1)
    out, k, i = [], 0, 0
    while k < len(data):
        size = read_sizes[i % len(read_sizes)]
        out += codec.feed(data[k:k + size])
        assert len(codec._parser.buf) <= fz.MAX_FRAME
        k, i = k + size, i + 1
    assert codec.received == len(out)
    # whatever random bytes pass the CRC is a known message, never a marker or an unknown id
    assert all(m.get_type() != "BAD_DATA" and not isinstance(m, mavlink.MAVLink_unknown) for m in out)


@CI
@given(plan=plans, read_sizes=cuts)
def test_mutated_streams_are_counted_and_the_valid_frames_still_decode(plan, read_sizes):
    assert_case_holds(False, plan, read_sizes)


@CI
@given(plan=plans, read_sizes=cuts)
def test_mutated_signed_streams_accept_exactly_the_valid_frames(plan, read_sizes):
    assert_case_holds(True, plan, read_sizes)


@settings(CI, max_examples=100)
@given(order=st.lists(st.booleans(), min_size=1, max_size=40), read_sizes=cuts)
def test_two_systems_interleaved_frame_by_frame_all_decode(order, read_sizes):
    a, b = fz.Stream(), fz.Stream()
    b.mav.srcSystem = 2
    frames = [(a if first else b).frame(k) for k, first in enumerate(order)]
    data = b"".join(frames)
    codec = mavlink_io.Codec(1)
    out, k, i = [], 0, 0
    while k < len(data):
        out += codec.feed(data[k:k + read_sizes[i % len(read_sizes)]])
        k, i = k + read_sizes[i % len(read_sizes)], i + 1
    assert [bytes(m.get_msgbuf()) for m in out] == frames
    assert codec.bad_data == 0


@settings(CI, max_examples=100)
@given(split=st.lists(st.booleans(), min_size=1, max_size=200))
def test_two_writers_racing_byte_by_byte_then_a_clean_stream(split):
    # two senders whose bytes got interleaved (a shared serial line): garbage, then clean frames
    a, b = fz.Stream(), fz.Stream()
    left, right = bytearray(a.frame(0) + a.frame(1)), bytearray(b.frame(2) + b.frame(3))
    mixed = bytearray()
    for take_left in split:
        source = left if (take_left and left) or not right else right
        if source:
            mixed.append(source.pop(0))
    mixed += left + right
    clean = [a.frame(k) for k in range(12)]  # 12 x >= 34 bytes: past any false start
    codec = mavlink_io.Codec(1)
    out = codec.feed(bytes(mixed)) + codec.feed(b"".join(clean))
    decoded = [bytes(m.get_msgbuf()) for m in out]
    assert decoded[-len(clean):] == clean


def test_the_property_check_catches_a_lost_frame_an_uncounted_drop_and_a_crash():
    # the harness must be able to fail, or the properties above prove nothing
    stream = fz.Stream()
    chunks, valid, padding, bad = fz.build_case(stream, [("mutated", 0, False, "bad_crc", 1, 0)], [])
    assert fz.check_case(stream.codec(), chunks, valid, padding, bad)[:2] == (None, [])

    class Losing(mavlink_io.Codec):
        def feed(self, data):
            return super().feed(data)[1:]  # loses the first frame of every read

    _, broken, _ = fz.check_case(Losing(1), chunks, valid, padding, bad)
    assert any("did not come out" in b for b in broken)

    class Uncounting(mavlink_io.Codec):
        def feed(self, data):
            out = super().feed(data)
            self.bad_data = 0
            return out

    _, broken, _ = fz.check_case(Uncounting(1), chunks, valid, padding, bad)
    assert any("drops counted" in b for b in broken)

    class Crashing(mavlink_io.Codec):
        def feed(self, data):
            raise IndexError("boom")

    crash, _, _ = fz.check_case(Crashing(1), chunks, valid, padding, bad)
    assert "IndexError: boom" in crash


@pytest.mark.parametrize("kind", fz.MUTATIONS)
def test_every_mutation_changes_the_frame_and_is_counted(kind):
    stream = fz.Stream()
    frame = stream.frame(0, mavlink1=kind == "mavlink1_bitflip")
    for a in range(0, 60, 7):
        mutated = fz.mutate(frame, kind, a, a)
        assert frame not in mutated + b"\xfd" and mutated != frame
    chunks, valid, padding, bad = fz.build_case(stream, [("mutated", 0, False, kind, 5, 3)], [])
    crash, broken, _ = fz.check_case(stream.codec(), chunks, valid, padding, bad)
    assert crash is None and broken == [] and bad == 1


def test_the_campaign_command_reports_its_counts():
    out = io.StringIO()
    totals = fz.campaign(0.3, seed=7, out=out)
    assert totals["cases"] > 10 and totals["bytes"] > 0
    assert totals["crashed"] == 0 and totals["broken"] == 0, out.getvalue()


@pytest.mark.parametrize("seed", range(3))
def test_foreign_senders_change_no_output(seed):
    # issue 14: valid frames of other systems and components (a second autopilot, a GCS,
    # peripherals, ids on the autopilot's own system) claiming an origin, ON_GROUND, a GNSS
    # solution, an IMU: the navigation outputs are those of the flight without them
    assert fz.senders_case(seed) is None
