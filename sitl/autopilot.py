"""``companion-sitl autopilot``: an emulated ArduPlane / ArduCopter (or PX4) speaking MAVLink 2 over UDP.

Driven by the simulator's truth and IMU model on the simulated clock (:mod:`sitl.clock`), it sends
what an ArduPilot SITL sends a companion and checks what comes back:

* HEARTBEAT (plane: fixed wing in AUTO flying to a NAV_LAND; copter: quadrotor in LAND), armed;
  EXTENDED_SYS_STATE (LANDING during the approach, ON_GROUND after touchdown), MISSION_CURRENT;
* the IMU as HIGHRES_IMU or as RAW_IMU quantised as ArduPilot fills it (int16 mG and mrad/s), at
  the rate asked for with MAV_CMD_SET_MESSAGE_INTERVAL (answered with a COMMAND_ACK;
  HIGHRES_IMU is refused as unsupported when emulating a build without it);
* ATTITUDE, ATTITUDE_QUATERNION, GLOBAL_POSITION_INT, LOCAL_POSITION_NED, GPS_RAW_INT (the GNSS
  fix lost at ``gnss_lost_s``), GPS_GLOBAL_ORIGIN, SCALED_PRESSURE; TIMESYNC requests and replies;
* the faults of :mod:`sitl.clock` that are the autopilot's: a reboot (boot clock from 0, streams
  back to their defaults, a new EKF origin), the IMU stopping, garbage on the link.

The flown segment is ``[start_s, start_s + duration]`` of the approach; simulated time 0 is its
start (the autopilot's clock reads ``BOOT_US`` there).

**Its local frame.** An autopilot reads a VISION_POSITION_ESTIMATE's x, y, z as NED metres about
its EKF origin in its own arithmetic, and puts its mission's landing point there too:
ArduPilot's Location arithmetic, or PX4's map projection with ``autopilot="px4"`` (which also
says MAV_AUTOPILOT_PX4 in HEARTBEAT, in AUTO.LAND) (:mod:`companion.local_frame`, tested against
independent formulas). LOCAL_POSITION_NED is in that frame; each VPE is read back to a point on
the earth through it before it is compared with truth, so the errors below are what the
autopilot would land with.

It records every message it receives and, at the end, compares the vision positions with truth:
count, rate on the simulated clock, errors of the IMU point in the touchdown frame, wrong
positions (Mahalanobis distance under the sent covariance above chi2_3(1 - 1e-9) = 44.8), vision
attitude more than 10 deg from its own (what ArduPilot's pre-arm check refuses), MAVLink 1 frames,
and every STATUSTEXT and companion TIMESYNC request with its simulated arrival time. A VPE whose
state is after touchdown (the output runs on until the 1 Hz landed state says ON_GROUND) is
scored against the motion the IMU it was sent describes: the last sample repeated, i.e. on at
the touchdown velocity (``vpe_after_touchdown`` counts them).

**The state time of a VPE** (what truth it is compared with): its ``usec`` is on the companion's
clock (the one it answers TIMESYNC with). Our own TIMESYNC requests give pairs (simulated time,
companion clock); with the clock speed K known, companion clock = m0 + t / K, and m0 is the
median over the pairs, so the map is right at any speed. A ``usec`` that maps outside
``USEC_WINDOW_S`` of the VPE's arrival is counted (``vpe_usec_off``: the companion stamped a time
that is not its state's, e.g. through a TIMESYNC offset gone stale) and that VPE is compared at
the time of the last IMU sample sent before it arrived (the state it can at most know).
Truth side: imports only companion.frames, companion.earth and companion.local_frame (pure
geometry with known-answer tests) (and pymavlink, to speak).
"""

import math
import socket
import statistics

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion import earth, frames, local_frame
from sitl.clock import GARBAGE_HZ, BootClock, active

BOOT_US = 10_000_000  # the autopilot's clock at the start of the approach
UNDULATION_M = 15.0  # ellipsoid above MSL at the site
GRAVITY_MSS = 9.80665
WRONG_POSITION = 44.8
# a VPE's state may be at most this old (s) when it arrives, or this far ahead of its arrival:
# 100 ms is 20 IMU samples, far beyond the daemon's ~1 ms from sample to wire (docs/service.md)
USEC_WINDOW_S = (-0.02, 0.1)
TIMESYNC_MAX_RTT_S = 0.01  # wall seconds, as the daemon's own TimeSync
VEHICLES = {"plane": (mavlink.MAV_TYPE_FIXED_WING, 10), "copter": (mavlink.MAV_TYPE_QUADROTOR, 9)}
# (HEARTBEAT autopilot, custom_mode of the landing or None: the vehicle's own) per emulated stack;
# PX4's custom_mode: main mode AUTO (4) << 16 | sub-mode LAND (6) << 24 (px4_custom_mode.h)
AUTOPILOTS = {"ardupilot": (mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, None),
              "px4": (mavlink.MAV_AUTOPILOT_PX4, (4 << 16) | (6 << 24))}
DEFAULT_INTERVALS_S = {"HEARTBEAT": 1.0, "EXTENDED_SYS_STATE": 1.0, "MISSION_CURRENT": 1.0,
                       "ATTITUDE": 0.1, "ATTITUDE_QUATERNION": 0.1, "GLOBAL_POSITION_INT": 0.1,
                       "LOCAL_POSITION_NED": 0.1, "GPS_RAW_INT": 0.2, "SCALED_PRESSURE": 0.1,
                       "GPS_GLOBAL_ORIGIN": 5.0, "TIMESYNC": 1.0}
MISSION_LAND_SEQ = 3  # the mission: home, two waypoints, NAV_LAND (current through the approach)
IMU_TRICKLE_S = 0.5  # the IMU before the companion asks (ArduPilot's SRx_RAW_SENS default, 2 Hz)


class Emulator:
    """One emulated autopilot. truth: (t (n,), omega_m (n, 3), f_m (n, 3), lla (n, 3),
    v (n, 3), C (n, 3, 3)) at the IMU base rate, t in simulated seconds from the segment's start;
    t_td: touchdown time on the approach, s; start_s: the approach time at simulated 0; faults:
    :class:`sitl.clock.Fault` (those of the autopilot are acted on); speed: the clock's speed
    (for the TIMESYNC map); rng: draws the garbage bytes; autopilot: "ardupilot" or "px4", the
    stack it says it is and whose local frame it reads vision in."""

    def __init__(self, truth, t_td, touchdown_lla, *, vehicle="plane", imu="highres", gnss_lost_s=10.0,
                 origin_offset_n_m=-300.0, start_s=0.0, faults=(), speed=1.0, rng=None,
                 autopilot="ardupilot"):
        self.t, self.omega, self.f, self.lla, self.v, self.C = truth
        self.t_td = t_td
        self.start_s = float(start_s)
        self.faults = tuple(faults)
        self.speed = float(speed)
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.boot = BootClock(BOOT_US, self.faults)
        self.touchdown = np.asarray(touchdown_lla, dtype=float)
        self.vehicle_type, self.custom_mode = VEHICLES[vehicle]
        if autopilot not in AUTOPILOTS:
            raise ValueError(f"autopilot must be one of {tuple(AUTOPILOTS)}, got {autopilot!r}")
        self.autopilot = autopilot
        self.mav_autopilot, landing_mode = AUTOPILOTS[autopilot]
        if landing_mode is not None:
            self.custom_mode = landing_mode
        self.local_frame = autopilot  # its local frame's arithmetic (companion.local_frame.FRAMES)
        self.imu_message = "HIGHRES_IMU" if imu == "highres" else "RAW_IMU"
        self.gnss_lost_s = gnss_lost_s
        # the EKF origin: where the autopilot armed, a little before the runway
        self.origin = earth.lla_from_ned(np.array([origin_offset_n_m, 0.0, 0.0]), self.touchdown)
        self.origins = [(-math.inf, self.origin)]  # (simulated time from which it holds, origin)
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.rx = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.rx.robust_parsing = True
        self._default_streams()
        self.received = []  # (simulated arrival time, message)
        self.rx_while_booting = 0
        self._timesync_sent = {}  # our request's ts1 -> simulated send time
        self._timesync_pairs = []  # (simulated mid time, companion clock ns) of our exchanges
        self.timesync_requests = []  # simulated arrival times of the companion's TIMESYNC requests
        self._imu_sent = []  # (simulated send time, sample time) of every IMU message
        self._rebooted = set()
        self._new_origin = False
        self._next_garbage = None
        self.garbage_sent = 0
        self.acks = []
        self.k = 0
        self.t_now = 0.0  # the time of the sample it is at (its messages' stamps), even when late
        self.sock = None
        self.peer = None
        self.clock = None

    def _default_streams(self):
        self.intervals = dict(DEFAULT_INTERVALS_S)
        self.intervals[self.imu_message] = IMU_TRICKLE_S  # a trickle until the companion asks
        self.next_due = {name: 0.0 for name in self.intervals}

    # -- time on the autopilot's clock -------------------------------------------------------------

    def clock_us(self, t):
        return self.boot.us(t)

    @property
    def reaches_touchdown(self):
        return self.start_s + float(self.t[-1]) >= self.t_td - 1e-6

    # -- the loop ---------------------------------------------------------------------------------

    def fly(self, clock, sock, peer, linger_s=2.0):
        """Send the segment on the simulated clock, answering and recording as it goes; after
        touchdown, linger_s more on the ground (a segment that ends in the air just ends)."""
        self.sock, self.peer, self.clock = sock, peer, clock
        dt = float(self.t[1] - self.t[0])
        n_after = int(linger_s / dt) if self.reaches_touchdown else 0
        for k in range(self.t.size + n_after):
            t = k * dt
            clock.wait_until(t, poll=lambda: self.receive(clock))
            self.k = min(k, self.t.size - 1)
            self.t_now = t
            reboot = self.boot.last_reboot(t)
            if reboot is not None and reboot not in self._rebooted:
                self._rebooted.add(reboot)
                self._default_streams()  # set-message-interval requests do not survive a reboot
                self._new_origin = True
            if self.boot.booting(self.faults, t):
                continue
            if self._new_origin:  # EKF3 sets its origin at the first GNSS fix after boot
                self._new_origin = False
                self.origin = self.lla[self.k].copy()
                self.origins.append((clock.now(), self.origin))
            imu_stopped = active(self.faults, "imu-stop", t)
            for name in self.intervals:
                if t + 1e-9 >= self.next_due[name]:
                    self.next_due[name] = t + self.intervals[name]
                    if name == self.imu_message and imu_stopped:
                        continue
                    self.send_named(name, t)
            if active(self.faults, "garbage", t):
                if self._next_garbage is None or t + 1e-9 >= self._next_garbage:
                    self._next_garbage = t + 1.0 / GARBAGE_HZ
                    self.sock.sendto(self.garbage(), self.peer)
                    self.garbage_sent += 1
        self.receive(clock)

    def send(self, msg):
        self.sock.sendto(msg.pack(self.mav), self.peer)

    def send_named(self, name, t):
        k, mav = self.k, self.mav
        lla, v, C = self.lla[k], self.v[k], self.C[k]
        landed = self.start_s + t > self.t_td
        boot_ms = self.clock_us(t) // 1000
        if name == "HEARTBEAT":
            self.send(mav.heartbeat_encode(self.vehicle_type, self.mav_autopilot,
                                           mavlink.MAV_MODE_FLAG_SAFETY_ARMED | 1, self.custom_mode, 4))
        elif name == "EXTENDED_SYS_STATE":
            self.send(mav.extended_sys_state_encode(0, 1 if landed else 4))
        elif name == "MISSION_CURRENT":
            self.send(mav.mission_current_encode(MISSION_LAND_SEQ))
        elif name == "HIGHRES_IMU":
            self._imu_sent.append((self.clock.now(), t))
            self.send(mav.highres_imu_encode(self.clock_us(t), *self.f[k], *self.omega[k], 0, 0, 0,
                                             self._pressure_hpa(lla[2]), 0, 0, 20, 0x3F | 0x200))
        elif name == "RAW_IMU":
            self._imu_sent.append((self.clock.now(), t))
            acc = [int(np.clip(round(a * 1000 / GRAVITY_MSS), -32768, 32767)) for a in self.f[k]]
            gyr = [int(np.clip(round(w * 1000), -32768, 32767)) for w in self.omega[k]]
            self.send(mav.raw_imu_encode(self.clock_us(t), *acc, *gyr, 0, 0, 0, 0, 2000))
        elif name in ("ATTITUDE", "ATTITUDE_QUATERNION"):
            q = frames.q_from_C(C)
            if name == "ATTITUDE":
                self.send(mav.attitude_encode(boot_ms, *frames.rpy_from_q(q), 0, 0, 0))
            else:
                self.send(mav.attitude_quaternion_encode(boot_ms, *q, 0, 0, 0))
        elif name == "GLOBAL_POSITION_INT":
            lat, lon = (int(round(math.degrees(a) * 1e7)) for a in lla[:2])
            rel = int((lla[2] - self.origin[2]) * 1000)
            msl = int((lla[2] - UNDULATION_M) * 1000)
            v_cm = (int(round(c * 100)) for c in v)
            self.send(mav.global_position_int_encode(boot_ms, lat, lon, msl, rel, *v_cm, 0))
        elif name == "LOCAL_POSITION_NED":
            r = self.ned_local(lla, self.origin)
            self.send(mav.local_position_ned_encode(boot_ms, *r, *v))
        elif name == "GPS_RAW_INT":
            fix = 3 if t < self.gnss_lost_s else 0
            lat, lon = (int(round(math.degrees(a) * 1e7)) for a in lla[:2])
            msl = int((lla[2] - UNDULATION_M) * 1000)
            self.send(mav.gps_raw_int_encode(self.clock_us(t), fix, lat, lon, msl, 100, 100,
                                             int(np.hypot(v[0], v[1]) * 100), 0, 12 if fix else 0,
                                             alt_ellipsoid=int(lla[2] * 1000)))
        elif name == "GPS_GLOBAL_ORIGIN":
            o = self.origin
            self.send(mav.gps_global_origin_encode(int(round(math.degrees(o[0]) * 1e7)),
                                                   int(round(math.degrees(o[1]) * 1e7)),
                                                   int((o[2] - UNDULATION_M) * 1000)))
        elif name == "SCALED_PRESSURE":
            self.send(mav.scaled_pressure_encode(boot_ms, self._pressure_hpa(lla[2]), 0.0, 2000))
        elif name == "TIMESYNC":
            ts1 = self.clock_us(t) * 1000
            self._timesync_sent[ts1] = self.clock.now()
            if len(self._timesync_sent) > 64:  # unanswered requests: keep the recent ones
                self._timesync_sent.pop(next(iter(self._timesync_sent)))
            self.send(mav.timesync_encode(0, ts1))

    def garbage(self):
        """One datagram of link garbage: random bytes, a frame with a flipped byte (bad CRC), a
        truncated frame, junk in front of a whole frame, or a MAVLink 1 frame with a bad CRC. The
        frames are ATTITUDE (which the companion does not navigate on), so that a CRC collision
        in a flipped frame could not feed it a wrong sample."""
        rng, k = self.rng, self.k
        rpy = frames.rpy_from_q(frames.q_from_C(self.C[k]))
        frame = self.mav.attitude_encode(self.clock_us(self.t_now) // 1000, *rpy, 0, 0, 0).pack(self.mav)
        kind = int(rng.integers(5))
        if kind == 0:
            return rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes()
        if kind == 1:
            b = bytearray(frame)
            i = int(rng.integers(10, len(b) - 2))
            b[i] ^= 0xFF
            return bytes(b)
        if kind == 2:
            return frame[: int(rng.integers(1, len(frame) - 1))]
        if kind == 3:
            junk = rng.integers(0, 256, int(rng.integers(1, 20)), dtype=np.uint8).tobytes()
            return b"\xfd" + junk + frame
        payload = rng.integers(0, 256, 28, dtype=np.uint8).tobytes()
        return bytes([0xFE, len(payload), 7, 1, 1, 30]) + payload + b"\x00\x00"

    @staticmethod
    def _pressure_hpa(h):
        """ISA static pressure at the MSL height h - undulation."""
        return 1013.25 * (1.0 - (h - UNDULATION_M) / 44330.77) ** (1.0 / 0.190263)

    # -- what comes back --------------------------------------------------------------------------

    def receive(self, clock):
        while True:
            try:
                data = self.sock.recv(65536)
            except BlockingIOError:
                return
            now = clock.now()
            if self.boot.booting(self.faults, self.t_now):
                self.rx_while_booting += 1  # a rebooting autopilot hears nothing
                continue
            for msg in self.rx.parse_buffer(data) or []:
                if msg.get_type() == "BAD_DATA":
                    continue
                self.received.append((now, msg))
                self.handle(msg, now)

    def handle(self, msg, now):
        kind = msg.get_type()
        if kind == "COMMAND_LONG" and msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            known = mavlink.mavlink_map.get(int(msg.param1))
            name = known.msgname if known is not None else None
            result = mavlink.MAV_RESULT_ACCEPTED
            if name is None or (name == "HIGHRES_IMU" and self.imu_message != "HIGHRES_IMU"):
                result = mavlink.MAV_RESULT_UNSUPPORTED
            elif msg.param2 > 0:
                self.intervals[name] = max(msg.param2 * 1e-6, float(self.t[1] - self.t[0]))
                self.next_due.setdefault(name, self.t_now)
            self.acks.append((name, result))
            self.send(self.mav.command_ack_encode(msg.command, result))
        elif kind == "MISSION_REQUEST_INT" and msg.mission_type == 0:
            # the mission flown: waypoints, and NAV_LAND last (the item MISSION_CURRENT reports)
            land = msg.seq == MISSION_LAND_SEQ
            command = mavlink.MAV_CMD_NAV_LAND if land else mavlink.MAV_CMD_NAV_WAYPOINT
            lat, lon = (int(round(math.degrees(a) * 1e7)) for a in self.touchdown[:2])
            self.send(self.mav.mission_item_int_encode(
                msg.get_srcSystem(), msg.get_srcComponent(), msg.seq,
                mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, command, int(land), 1, 0, 0, 0, 0, lat, lon, 0.0,
                0))
        elif kind == "TIMESYNC":
            if msg.tc1 == 0:  # the companion asks: answer with our clock at its arrival, as
                # ArduPilot does (timesync_receive_timestamp_ns), not at the sample we are at
                self.timesync_requests.append(now)
                self.send(self.mav.timesync_encode(self.clock_us(now) * 1000, msg.ts1))
            else:  # its answer to ours: a (simulated time, companion clock) pair
                sent = self._timesync_sent.pop(msg.ts1, None)
                if sent is not None and 0.0 <= (now - sent) / self.speed <= TIMESYNC_MAX_RTT_S:
                    self._timesync_pairs.append((0.5 * (sent + now), msg.tc1))

    # -- the verdict ------------------------------------------------------------------------------

    def sources(self):
        """Messages received by sender, {"SYSID/COMPID": count} (a router shows as its own)."""
        out = {}
        for _, m in self.received:
            key = f"{m.get_srcSystem()}/{m.get_srcComponent()}"
            out[key] = out.get(key, 0) + 1
        return dict(sorted(out.items()))

    def companion_clock_map(self):
        """m0 (ns) of companion clock = m0 + t * 1e9 / speed, or None without an exchange."""
        if not self._timesync_pairs:
            return None
        return statistics.median(tc1 - t_mid * 1e9 / self.speed for t_mid, tc1 in self._timesync_pairs)

    def state_times(self, vpe):
        """(simulated state time of each VPE (n,), mask of those whose usec was off)."""
        m0 = self.companion_clock_map()
        sent = np.array([s for s, _ in self._imu_sent]) if self._imu_sent else np.zeros(0)
        sample = np.array([t for _, t in self._imu_sent]) if self._imu_sent else np.zeros(0)
        t_state, off = [], []
        for arrival, m in vpe:
            t = None if m0 is None else (m.usec * 1000 - m0) * self.speed * 1e-9
            if t is None or not USEC_WINDOW_S[0] <= arrival - t <= USEC_WINDOW_S[1]:
                off.append(True)
                i = int(np.searchsorted(sent, arrival, side="right")) - 1
                t = float(sample[i]) if i >= 0 else arrival
            else:
                off.append(False)
            t_state.append(t)
        return np.array(t_state), np.array(off, dtype=bool)

    def origin_at(self, t):
        return [o for t0, o in self.origins if t0 <= t][-1]

    def ned_local(self, lla, origin):
        """A point (lat, lon rad, h m; (3,)) as NED m in this autopilot's local frame about origin."""
        origin = tuple(map(float, origin))
        return np.array(local_frame.ned_from_lla(self.local_frame, *map(float, lla), origin))

    def lla_local(self, r_n, origin):
        """NED m (3,) in this autopilot's local frame about origin, as the point on the earth it names."""
        origin = tuple(map(float, origin))
        return np.array(local_frame.lla_from_ned(self.local_frame, *map(float, r_n), origin))

    def report(self, motion):
        """The comparison of what came back with truth (a dict; see the module docstring)."""
        vpe = [(t, m) for t, m in self.received if m.get_type() == "VISION_POSITION_ESTIMATE"]
        vse = [m for _, m in self.received if m.get_type() == "VISION_SPEED_ESTIMATE"]
        out = {"vpe_count": len(vpe), "vse_count": len(vse), "vpe_rate_hz": None, "pos_err_rms_m": None,
               "pos_err_touchdown_m": None, "att_err_rms_deg": None, "first_vpe_range_m": None,
               "wrong_positions": 0, "attitude_beyond_10deg": 0, "mavlink1_frames": 0,
               "vpe_usec_off": 0, "vpe_max_gap_s": None, "vpe_after_touchdown": 0,
               "local_frame": self.local_frame,
               "tangent_plane_offset_max_m": None, "tangent_plane_offset_last_m": None,
               "statustext": [{"t_s": round(t, 4), "severity": m.severity, "text": m.text}
                              for t, m in self.received if m.get_type() == "STATUSTEXT"],
               "acks": [[n, r] for n, r in self.acks],
               "start_s": self.start_s, "end_s": self.start_s + float(self.t[-1]),
               "faults": [str(f) for f in self.faults], "reboots_s": sorted(self._rebooted),
               "timesync_pairs": len(self._timesync_pairs),
               "timesync_requests_s": [round(t, 3) for t in self.timesync_requests],
               "garbage_sent": self.garbage_sent,
               "rx_while_booting": self.rx_while_booting,
               "sources": self.sources(),
               "vpe_series": {"t_s": [], "t_state_s": [], "err_m": [], "sd_m": [], "d2": [],
                              "reset_counter": [], "usec_off": []},
               "vpe_truth": []}
        if not vpe:
            return out
        arrivals = np.array([t for t, _ in vpe])
        if len(vpe) >= 2:
            out["vpe_rate_hz"] = (len(vpe) - 1) / float(arrivals[-1] - arrivals[0])
            out["vpe_max_gap_s"] = float(np.diff(arrivals).max())
        t_state, off = self.state_times(vpe)
        out["vpe_usec_off"] = int(off.sum())
        t_end = min(self.t_td, self.start_s + float(self.t[-1])) if not self.reaches_touchdown else self.t_td
        lla, _, _, C = motion.truth(np.clip(self.start_s + t_state, self.start_s, t_end))
        # what the VPEs are scored against: the truth, except after touchdown, where the IMU sent
        # repeats its last sample (it neither decelerates nor stops) while the truth stands still:
        # a companion that goes on at the touchdown velocity follows what it was given, so the
        # VPEs there are scored against that motion (truth.csv keeps the vehicle where it stopped).
        # Their count says how long the output ran on after touchdown (until landed_state
        # ON_GROUND, at 1 Hz)
        lla_scored = lla.copy()
        after = np.nonzero(self.start_s + t_state > self.t_td)[0] if self.reaches_touchdown else []
        out["vpe_after_touchdown"] = int(len(after))
        if len(after):
            lla_td, v_td, _, _ = motion.truth(np.array([self.t_td]))
            for i in after:
                dt = self.start_s + t_state[i] - self.t_td
                lla_scored[i] = earth.lla_from_ned(v_td[0] * dt, lla_td[0])
        errors, att_errors, tangent_offsets = [], [], []
        series = out["vpe_series"]
        for k, (arrival, m) in enumerate(vpe):
            # the point the autopilot takes the VPE for: its numbers through its own local frame
            lla_sent = self.lla_local(np.array([m.x, m.y, m.z]), self.origin_at(arrival))
            e = (earth.ned_from_lla(lla_sent, self.touchdown)
                 - earth.ned_from_lla(lla_scored[k], self.touchdown))
            c = m.covariance
            P = np.array([[c[0], c[1], c[2]], [c[1], c[6], c[7]], [c[2], c[7], c[11]]])
            try:
                d2 = float(e @ np.linalg.solve(P, e))
            except np.linalg.LinAlgError:
                d2 = math.inf
            if not d2 <= WRONG_POSITION:  # a singular or NaN covariance is wrong too
                out["wrong_positions"] += 1
            C_sent = frames.C_nb_from_euler(m.roll, m.pitch, m.yaw)
            angle = np.linalg.norm(frames.rotvec_from_C(C_sent @ C[k].T))
            if math.degrees(angle) > 10.0:
                out["attitude_beyond_10deg"] += 1
            if m.get_msgbuf()[0] != 0xFD:
                out["mavlink1_frames"] += 1
            errors.append(np.linalg.norm(e))
            att_errors.append(math.degrees(angle))
            # the true IMU point in the frame the VPE should be in (this autopilot's local frame about
            # its EKF origin), at its state time; and how far the tangent plane's numbers name from it
            r_true = self.ned_local(lla[k], self.origin_at(arrival))
            out["vpe_truth"].append([int(m.usec), *(round(float(x), 4) for x in r_true)])
            tangent_offsets.append(np.linalg.norm(
                earth.ned_from_lla(self.lla_local(earth.ned_from_lla(lla[k], self.origin_at(arrival)),
                                                  self.origin_at(arrival)), lla[k])))
            sd = math.sqrt(max(np.linalg.eigvalsh(P).max(), 0.0)) if np.isfinite(P).all() else math.nan
            for key, value in (("t_s", arrival), ("t_state_s", t_state[k]), ("err_m", errors[-1]),
                               ("sd_m", sd), ("d2", d2), ("reset_counter", int(m.reset_counter)),
                               ("usec_off", bool(off[k]))):
                series[key].append(round(float(value), 5) if isinstance(value, float) else value)
        errors = np.array(errors)
        out["pos_err_rms_m"] = float(np.sqrt(np.mean(errors**2)))
        out["att_err_rms_deg"] = float(np.sqrt(np.mean(np.square(att_errors))))
        # a VPE on the WGS-84 tangent plane (what companion sent before it wrote the autopilot's
        # frame), read by this autopilot: this far from where it is, worst and last
        out["tangent_plane_offset_max_m"] = float(max(tangent_offsets))
        out["tangent_plane_offset_last_m"] = float(tangent_offsets[-1])
        r_td = earth.ecef_from_lla(self.touchdown)
        out["first_vpe_range_m"] = float(np.linalg.norm(earth.ecef_from_lla(lla[0]) - r_td))
        t_approach = self.start_s + t_state
        before = np.nonzero((t_approach <= self.t_td) & (t_approach >= self.t_td - 5.0))[0]
        if before.size:
            out["pos_err_touchdown_m"] = float(errors[before[-1]])
        return out


def open_socket(bind_port=0):
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", bind_port))
    sock.setblocking(False)
    return sock
