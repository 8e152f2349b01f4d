"""Fuzzing the MAVLink byte stream through ``Codec.feed`` (issue 8, item 1).

One case is a stream of segments - valid frames from the autopilot, each bad segment (a mutated
frame or random garbage) between two valid ones, then 300 bytes of valid padding so that every
false start inside the stream is resolved - cut into reads at random points. The properties
checked on every case (:func:`check_case`):

* no exception leaves ``Codec.feed``;
* nothing comes out whose CRC was not checked (a bad-data marker, an unknown message id);
* the valid frames come out, in order, byte for byte - unless the stream holds a false frame
  that passes the 16-bit CRC (a *collision*, counted: the limit of MAVLink's CRC, not of ours);
  with signing even that is refused, so there the valid frames must come out exactly;
* every bad segment is counted: the drop counters grow by at least the number of bad segments;
* the parse buffer holds at most one frame (280 bytes) after every read.

The tests (``tests/unit/test_fuzz_mavlink.py``) drive these with hypothesis, derandomised; the
longer campaign is this module::

    python -m tests.fuzz_mavlink --seconds 60 [--seed 1] [--signed]

It prints how many cases and bytes were tried, how many crashed (an exception out of feed), how
many broke a property, and the collisions, and exits 1 if any crashed or broke a property.
"""

import argparse
import hashlib
import random
import sys
import time
import traceback

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion import mavlink_io

KEY = hashlib.sha256(b"fuzz-campaign").digest()
CLOCK_UNIX_S = 1_700_000_000.0
MAX_FRAME = 10 + 255 + 2 + 13  # MAVLink 2 header, payload, CRC, signature
PADDING_BYTES = 300  # > MAX_FRAME: a false start near the end is resolved inside the padding
MUTATIONS = ("bitflip", "truncate", "bad_crc", "wrong_length", "huge_length", "incompat_flags",
             "insert_byte", "delete_byte", "mavlink1_bitflip")
DROP_COUNTERS = ("bad_data", "unknown_dropped", "unsigned_dropped", "bad_signature_dropped", "replay_dropped")


class Stream:
    """Valid frames from a scripted autopilot (system 1, component 1), each one distinct."""

    def __init__(self, signed=False):
        self.signed = signed
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        if signed:
            self.mav.signing.secret_key = KEY
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = mavlink_io.signing_timestamp_from_unix(CLOCK_UNIX_S)
        self._n = 0

    def codec(self):
        """The Codec under test, keyed like the stream."""
        return mavlink_io.Codec(1, signing_key=KEY if self.signed else None, clock=lambda: CLOCK_UNIX_S)

    def frame(self, kind, mavlink1=False):
        """The next frame of message kind (an index into the corpus), MAVLink 1 if asked (never
        when signed: MAVLink 1 cannot be signed)."""
        self._n += 1
        n, mav = self._n, self.mav
        corpus = (
            lambda: mav.raw_imu_encode(n, 12, -34, -1000, 5, -6, 700, 0, 0, 0),
            lambda: mav.highres_imu_encode(n, 0.1, 0.2, -9.8, 0.01, 0.02, 0.03, 0, 0, 0, 1013.25, 0, 0, 20,
                                           0x3F),
            lambda: mav.heartbeat_encode(1, 3, 217, n, 4),
            lambda: mav.timesync_encode(0, n * 1000),
            lambda: mav.scaled_imu2_encode(n, 0, 0, -1000, 1, 2, 3, 0, 0, 0),
            lambda: mav.statustext_encode(6, f"message {n}".encode()),
            lambda: mav.extended_sys_state_encode(0, 4),
            lambda: mav.global_position_int_encode(n, 473977419, 85455938, 488000, 20000, 100, -50, 10, 9000),
            lambda: mav.attitude_quaternion_encode(n, 1.0, 0.0, 0.0, 0.0, 0.01, 0.02, 0.03),
        )
        msg = corpus[kind % len(corpus)]()
        if isinstance(msg, mavlink.MAVLink_extended_sys_state_message):
            msg.vtol_state = n % 5  # keep every frame distinct
        data = msg.pack(mav, force_mavlink1=mavlink1 and not self.signed)
        mav.seq = (mav.seq + 1) % 256
        return data


def mutate(frame, kind, a, b):
    """frame (bytes) changed by mutation kind with the parameters a, b (non-negative ints).

    The result never holds frame whole, even with the next frame's first byte (a start marker)
    after it: such a stream really carries the original frame, which no parser may refuse (a
    marker inserted after the first byte, or the last byte, 0xFD, cut off). Those fall back to
    one flipped bit in the middle of the frame."""
    f = bytearray(frame)
    signed = f[0] == 0xFD and f[2] & mavlink.MAVLINK_IFLAG_SIGNED
    crc_at = len(f) - 2 - (mavlink.MAVLINK_SIGNATURE_BLOCK_LEN if signed else 0)
    if kind in ("bitflip", "mavlink1_bitflip"):
        f[a % len(f)] ^= 1 << (b % 8)
    elif kind == "truncate":
        f = f[:1 + a % (len(f) - 1)]
    elif kind == "bad_crc":
        crc = int.from_bytes(f[crc_at:crc_at + 2], "little") ^ (1 + a % 0xFFFF)
        f[crc_at:crc_at + 2] = crc.to_bytes(2, "little")
    elif kind == "wrong_length":
        f[1] = (f[1] + 1 + a % 255) % 256
    elif kind == "huge_length":
        f[1] = 255 if f[1] != 255 else 254
    elif kind == "incompat_flags":
        if f[0] == 0xFD:
            f[2] = (f[2] + 1 + a % 255) % 256
        else:
            f[1] ^= 0x80
    elif kind == "insert_byte":  # strictly inside: a byte before or after a frame leaves it valid
        f.insert(1 + a % (len(f) - 1), b % 256)
    elif kind == "delete_byte":
        del f[a % len(f)]
    else:
        raise ValueError(f"unknown mutation {kind!r}")
    f = bytes(f)
    if any(frame in f + bytes([marker]) for marker in (0xFD, 0xFE)):
        f = bytearray(frame)
        f[len(f) // 2] ^= 0x01
        f = bytes(f)
    return f


def build_case(stream, plan, cuts):
    """The bytes of one case and what they hold.

    plan: a list of ("valid", corpus kind, mavlink1) | ("mutated", corpus kind, mavlink1,
    mutation, a, b) | ("garbage", bytes) | ("replay", index of an earlier valid frame); a valid
    frame is put before the first and after every bad segment. cuts: read sizes (cycled).
    Returns (chunks, valid frames in order, padding frames, number of bad segments).
    """
    segments, valid, bad = [], [], 0

    def add_valid(kind=0, mavlink1=False):
        frame = stream.frame(kind, mavlink1)
        segments.append(frame)
        valid.append(frame)

    add_valid()
    for step in plan:
        if step[0] == "valid":
            add_valid(step[1], step[2])
            continue
        if step[0] == "mutated":
            _, kind, mavlink1, mutation, a, b = step
            frame = stream.frame(kind, mavlink1 or mutation == "mavlink1_bitflip")
            segments.append(mutate(frame, mutation, a, b))
        elif step[0] == "garbage":
            if not step[1]:
                continue
            segments.append(bytes(step[1]))
        elif step[0] == "replay":
            if not stream.signed:
                continue  # a repeated frame is valid without signing
            segments.append(valid[step[1] % len(valid)])
        bad += 1
        add_valid()
    padding = []
    while sum(map(len, padding)) < PADDING_BYTES:
        padding.append(stream.frame(2))
    data = b"".join(segments + padding)
    chunks, k, i = [], 0, 0
    while k < len(data):
        size = max(1, cuts[i % len(cuts)]) if cuts else len(data)
        chunks.append(data[k:k + size])
        k += size
        i += 1
    return chunks, valid, padding, bad


def check_case(codec, chunks, valid, padding, bad):
    """Feed the chunks; returns (crash traceback or None, list of broken properties, collision).

    The valid frames must all come out in order; the padding frames may (the last few can still
    wait for bytes behind a false start); anything else that comes out is a collision."""
    out = []
    try:
        for chunk in chunks:
            out += codec.feed(chunk)
            if len(codec._parser.buf) > MAX_FRAME:
                return None, [f"parse buffer holds {len(codec._parser.buf)} bytes"], False
    except Exception:  # noqa: BLE001 - counting what escapes is the point
        return traceback.format_exc(), [], False
    broken = []
    never_checked = (mavlink.MAVLink_bad_data, mavlink.MAVLink_unknown)
    unchecked = [m.get_type() for m in out if isinstance(m, never_checked)]
    if unchecked:
        broken.append(f"feed returned frames whose CRC was never checked: {unchecked[:3]}")
    out = [m for m in out if not isinstance(m, never_checked)]
    decoded = [bytes(m.get_msgbuf()) for m in out]
    valid_set = set(valid)
    ours = valid_set | set(padding)
    collision = any(d not in ours for d in decoded)
    if codec.signing and codec.unsigned_dropped:
        collision = True  # every frame we sent is signed: a false frame passed the CRC
    mine = [d for d in decoded if d in valid_set]
    if codec.signing and any(d not in ours for d in decoded):
        broken.append("a frame that is not one of the valid ones was accepted with signing on")
    if not collision and mine[:len(valid)] != valid:
        lost = len([v for v in valid if v not in set(mine)])
        broken.append(f"{lost} of {len(valid)} valid frames did not come out in order")
    drops = sum(getattr(codec, name) for name in DROP_COUNTERS)
    if not collision and drops < bad:
        broken.append(f"{bad} bad segments but {drops} drops counted")
    if codec.received != len(out) + len(unchecked):
        broken.append(f"received counts {codec.received}, feed returned {len(out)}")
    return None, broken, collision


def random_plan(rng, signed):
    """One random case plan and read sizes, for the campaign."""
    plan = []
    for _ in range(rng.randint(0, 12)):
        r = rng.random()
        if r < 0.25:
            plan.append(("valid", rng.randrange(9), rng.random() < 0.2))
        elif r < 0.75:
            plan.append(("mutated", rng.randrange(9), rng.random() < 0.2, rng.choice(MUTATIONS),
                         rng.getrandbits(16), rng.getrandbits(8)))
        elif r < 0.9:
            size = rng.choice((1, 2, 8, 64, 300, 1000))
            garbage = bytes(rng.getrandbits(8) for _ in range(rng.randint(1, size)))
            if rng.random() < 0.3:  # markers are what the parser locks onto: plant some
                garbage = bytes(rng.choice((0xFD, 0xFE, g)) for g in garbage)
            plan.append(("garbage", garbage))
        else:
            plan.append(("replay", rng.randrange(100)))
    cuts = [rng.choice((1, 3, 17, 64, 255, 1024, 4096)) for _ in range(rng.randint(1, 5))]
    return plan, cuts


def campaign(seconds, seed, signed=False, out=sys.stdout):
    """Run random cases for the given wall-clock seconds; returns the totals (dict)."""
    rng = random.Random(seed)
    totals = {"cases": 0, "bytes": 0, "crashed": 0, "broken": 0, "collisions": 0}
    first_failures = []
    start = time.monotonic()
    while time.monotonic() - start < seconds:
        stream = Stream(signed)
        plan, cuts = random_plan(rng, signed)
        chunks, valid, padding, bad = build_case(stream, plan, cuts)
        crash, broken, collision = check_case(stream.codec(), chunks, valid, padding, bad)
        totals["cases"] += 1
        totals["bytes"] += sum(len(c) for c in chunks)
        totals["crashed"] += crash is not None
        totals["broken"] += bool(broken)
        totals["collisions"] += collision
        if (crash or broken) and len(first_failures) < 5:
            first_failures.append((plan, cuts, crash or broken))
    for plan, cuts, what in first_failures:
        print(f"FAILED case: plan={plan!r} cuts={cuts!r}\n{what}", file=out)
    return totals


# -- sender identities (issue 14): valid frames from systems that are not the autopilot ----------

SENDERS_FLIGHT_S = 12.0  # the scripted approach flown by each case (fusing from ~4 s)
OUTPUTS = ("VISION_POSITION_ESTIMATE", "VISION_SPEED_ESTIMATE")


def foreign_frame(rng, packer, t):
    """One valid, hostile frame from packer's sender at flight time t: a HEARTBEAT claiming an
    autopilot, a GCS or a peripheral, or a message that would move the navigation if believed
    (an origin, ON_GROUND, a trusted GNSS, an attitude, an IMU on its own clock, a pressure,
    a mission item, an ack, a TIMESYNC), its values drawn at random."""
    lat, lon = rng.randint(-900_000_000, 900_000_000), rng.randint(-1_800_000_000, 1_800_000_000)
    tms = rng.randint(0, 2**32 - 1)
    f = rng.choice((0.0, 1e6, -9.8, rng.uniform(-1e3, 1e3), float("nan")))
    choices = (
        lambda: packer.heartbeat_encode(rng.randint(0, 40), rng.choice((3, 12, 0, 8)), 0x81,
                                        rng.randint(0, 30), 4),
        lambda: packer.heartbeat_encode(6, 8, 0, 0, 4),  # a GCS
        lambda: packer.gps_global_origin_encode(lat, lon, rng.randint(-10**6, 10**7)),
        lambda: packer.extended_sys_state_encode(0, rng.choice((1, 2, 3, 4))),
        lambda: packer.gps_raw_int_encode(tms * 1000, 3, lat, lon, 100_000, 100, 100, 1000, 0, 12),
        lambda: packer.global_position_int_encode(tms, lat, lon, 100_000, 0, rng.randint(-30000, 30000),
                                                  0, 0, 0),
        lambda: packer.attitude_quaternion_encode(tms, 0.0, 1.0, 0.0, 0.0, 0, 0, 0),
        lambda: packer.highres_imu_encode(max(0, int(t * 1e6) + rng.randint(-10**9, 10**12)), f, 0, -9.8, f,
                                          0, 0, 0, 0, 0, 1000, 0, 0, 20, 0x3F),
        lambda: packer.raw_imu_encode(int(t * 1e6), 0, 0, -1000, 0, 0, 0, 0, 0, 0),
        lambda: packer.scaled_pressure_encode(tms, rng.uniform(300, 1100), 0.0, 2000),
        lambda: packer.ekf_status_report_encode(0x1FF, 0, 0, 0, 0, 0),
        lambda: packer.mission_current_encode(rng.randint(0, 65535)),
        lambda: packer.command_ack_encode(rng.randint(0, 65535), rng.randint(0, 255)),
        lambda: packer.timesync_encode(rng.randint(0, 2**62), rng.randint(0, 2**62)),
    )
    return rng.choice(choices)().pack(packer)


def _senders_setup():
    """(settings, the scripted approach's events, the clean flight's outputs), built once."""
    if not _SENDERS:
        import numpy as np

        from tests.scripted import approach_events, session_settings

        settings = session_settings()
        events = list(approach_events(np.random.default_rng(7), settings.camera, settings.mount,
                                      settings.landmark_map, duration_s=SENDERS_FLIGHT_S))
        _SENDERS.append((settings, events, fly_session(settings, events, [])[0]))
    return _SENDERS[0]


_SENDERS = []


def fly_session(settings, events, injected):
    """Fly events (tests.scripted.approach_events) with injected [(t, bytes)] datagrams into a
    Session on the simulated clock (ticks at whole seconds, TIMESYNC answered on the autopilot's
    clock). Returns (the navigation outputs' (type, payload bytes) in order, the VPE messages, the
    Session)."""
    import math

    from companion.session import Session
    from tests.scripted import BOOT_US, autopilot_packer

    local_ns = 5_000_000_000
    session, ap = Session(settings), autopilot_packer()
    reader = mavlink.MAVLink(None)
    reader.robust_parsing = True
    nav, vpe = [], []

    def deliver(outputs, now_ns, t):
        for data in outputs:
            for m in reader.parse_buffer(data) or []:
                kind = m.get_type()
                if kind == "TIMESYNC" and m.tc1 == 0:
                    reply = ap.timesync_encode(BOOT_US * 1000 + int(t * 1e9) + 100_000, m.ts1).pack(ap)
                    deliver(session.on_bytes(reply, now_ns + 200_000), now_ns, t)
                elif kind in OUTPUTS:
                    nav.append((kind, bytes(m.get_payload())))  # (the sequence number moves with
                    # our answers to foreign TIMESYNC requests and STATUSTEXTs: not compared)
                    if kind == "VISION_POSITION_ESTIMATE":
                        vpe.append(m)

    merged = sorted([(t, 0, kind, p) for t, kind, p in events] + [(t, 1, "bytes", d) for t, d in injected],
                    key=lambda e: (e[0], e[1]))
    next_tick = 0.0
    for t, _, kind, payload in merged:
        while next_tick <= t:
            now = local_ns + int(next_tick * 1e9)
            deliver(session.tick_second(now), now, next_tick)
            next_tick += 1.0
        now = local_ns + int(t * 1e9)
        if kind == "mavlink":
            deliver(session.on_bytes(payload.pack(ap), now), now, t)
        elif kind == "bytes":
            deliver(session.on_bytes(payload, now), now, t)
        else:
            deliver(session.on_detections(payload[0], payload[1].tolist(), now), now, t)
    assert math.isfinite(next_tick)
    return nav, vpe, session


def senders_case(seed):
    """One case: the scripted approach with 1-4 foreign senders (random system and component
    ids, some on the autopilot's own system; a second autopilot, a GCS, peripherals) sending
    valid hostile frames at random times. Returns None, or what broke: the navigation outputs
    must be byte for byte those of the flight without them (so 0 wrong positions), nothing
    raised, every foreign frame counted."""
    rng = random.Random(f"senders:{seed}")
    settings, events, clean = _senders_setup()
    packers = []
    for _ in range(rng.randint(1, 4)):
        sysid = rng.choice((1, rng.randint(2, 255)))
        compid = rng.choice((0, 2, 154, 190, 191, 197, rng.randint(2, 255)))
        packers.append(mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid))
    injected = []
    for _ in range(rng.randint(50, 400)):
        t = rng.uniform(0.0, SENDERS_FLIGHT_S)
        injected.append((t, foreign_frame(rng, rng.choice(packers), t)))
    try:
        nav, vpe, session = fly_session(settings, events, injected)
    except Exception:  # noqa: BLE001 - the property: nothing escapes
        return traceback.format_exc()
    if nav != clean:
        differ = next((k for k, (a, b) in enumerate(zip(nav, clean)) if a != b), min(len(nav), len(clean)))
        return f"outputs differ from the clean flight's at #{differ} ({len(nav)} vs {len(clean)})"
    c = session.counters
    counted = sum(c.get(k, 0) for k in ("ignored_not_autopilot", "ignored_before_autopilot",
                                         "second_autopilot_heartbeat")) + c.get("rx_timesync", 0)
    if counted < len(injected):
        return f"{len(injected)} foreign frames, {counted} counted"
    return None


def senders_campaign(cases, seed, out=sys.stdout):
    """Run cases of senders_case; returns the totals (dict)."""
    totals = {"cases": 0, "frames": 0, "broken": 0}
    for k in range(cases):
        what = senders_case(seed * 1_000_003 + k)
        totals["cases"] += 1
        if what is not None:
            totals["broken"] += 1
            if totals["broken"] <= 3:
                print(f"FAILED senders case {seed * 1_000_003 + k}: {what}", file=out)
    return totals


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m tests.fuzz_mavlink", description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="wall-clock budget (default 60)")
    parser.add_argument("--seed", type=int, default=1, help="seed of the case generator (default 1)")
    parser.add_argument("--signed", action="store_true", help="sign the stream and give the codec the key")
    parser.add_argument("--senders", type=int, default=0, metavar="N",
                        help="instead: N flights with foreign senders' valid frames through the Session")
    args = parser.parse_args(argv)
    if args.senders:
        totals = senders_campaign(args.senders, args.seed)
        print(f"fuzz_mavlink senders (seed {args.seed}): {totals['cases']} flights; {totals['broken']} "
              "changed an output or escaped")
        return 1 if totals["broken"] else 0
    totals = campaign(args.seconds, args.seed, args.signed)
    mode = "signed" if args.signed else "unsigned"
    print(f"fuzz_mavlink ({mode}, seed {args.seed}, {args.seconds:g} s): {totals['cases']} cases, "
          f"{totals['bytes']} bytes; {totals['crashed']} crashed, {totals['broken']} broke a property, "
          f"{totals['collisions']} CRC collisions")
    return 1 if totals["crashed"] or totals["broken"] else 0


if __name__ == "__main__":
    sys.exit(main())
