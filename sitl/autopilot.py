"""``companion-sitl autopilot``: an emulated ArduPlane / ArduCopter speaking MAVLink 2 over UDP.

Driven by the simulator's truth and IMU model on the simulated clock (:mod:`sitl.clock`), it sends
what an ArduPilot SITL sends a companion and checks what comes back:

* HEARTBEAT (plane: fixed wing in AUTO flying to a NAV_LAND; copter: quadrotor in LAND), armed;
  EXTENDED_SYS_STATE (LANDING during the approach, ON_GROUND after touchdown), MISSION_CURRENT;
* the IMU as HIGHRES_IMU or as RAW_IMU quantised as ArduPilot fills it (int16 mG and mrad/s), at
  the rate asked for with MAV_CMD_SET_MESSAGE_INTERVAL (answered with a COMMAND_ACK;
  HIGHRES_IMU is refused as unsupported when emulating a build without it);
* ATTITUDE, ATTITUDE_QUATERNION, GLOBAL_POSITION_INT, LOCAL_POSITION_NED, GPS_RAW_INT (the GNSS
  fix lost at ``gnss_lost_s``), GPS_GLOBAL_ORIGIN, SCALED_PRESSURE; TIMESYNC requests and replies.

It records every message it receives and, at the end, compares the vision positions with truth:
count, rate on the simulated clock, errors of the IMU point in the touchdown frame, wrong
positions (Mahalanobis distance under the sent covariance above chi2_3(1 - 1e-9) = 44.8), vision
attitude more than 10 deg from its own (what ArduPilot's pre-arm check refuses), MAVLink 1 frames.
Truth side: imports only companion.frames and companion.earth (and pymavlink, to speak).
"""

import math
import socket

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion import earth, frames

BOOT_US = 10_000_000  # the autopilot's clock at the start of the approach
UNDULATION_M = 15.0  # ellipsoid above MSL at the site
GRAVITY_MSS = 9.80665
WRONG_POSITION = 44.8
VEHICLES = {"plane": (mavlink.MAV_TYPE_FIXED_WING, 10), "copter": (mavlink.MAV_TYPE_QUADROTOR, 9)}
DEFAULT_INTERVALS_S = {"HEARTBEAT": 1.0, "EXTENDED_SYS_STATE": 1.0, "MISSION_CURRENT": 1.0,
                       "ATTITUDE": 0.1, "ATTITUDE_QUATERNION": 0.1, "GLOBAL_POSITION_INT": 0.1,
                       "LOCAL_POSITION_NED": 0.1, "GPS_RAW_INT": 0.2, "SCALED_PRESSURE": 0.1,
                       "GPS_GLOBAL_ORIGIN": 5.0, "TIMESYNC": 1.0}


class Emulator:
    """One emulated autopilot. truth: (t (n,), omega_m (n, 3), f_m (n, 3), lla (n, 3),
    v (n, 3), C (n, 3, 3)) at the IMU base rate; t_td: touchdown time, s."""

    def __init__(self, truth, t_td, touchdown_lla, *, vehicle="plane", imu="highres", gnss_lost_s=10.0,
                 origin_offset_n_m=-300.0):
        self.t, self.omega, self.f, self.lla, self.v, self.C = truth
        self.t_td = t_td
        self.touchdown = np.asarray(touchdown_lla, dtype=float)
        self.vehicle_type, self.custom_mode = VEHICLES[vehicle]
        self.imu_message = "HIGHRES_IMU" if imu == "highres" else "RAW_IMU"
        self.gnss_lost_s = gnss_lost_s
        # the EKF origin: where the autopilot armed, a little before the runway
        self.origin = earth.lla_from_ned(np.array([origin_offset_n_m, 0.0, 0.0]), self.touchdown)
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.rx = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.rx.robust_parsing = True
        self.intervals = dict(DEFAULT_INTERVALS_S)
        self.intervals[self.imu_message] = 0.5  # a trickle until the companion asks for more
        self.next_due = {name: 0.0 for name in self.intervals}
        self.received = []  # (simulated arrival time, message)
        self.timesync_offsets_ns = []  # companion clock minus ours, from our requests
        self.acks = []
        self.k = 0
        self.t_now = 0.0  # the autopilot's clock is the time of the sample it is at, even when late
        self.sock = None
        self.peer = None

    # -- time on the autopilot's clock -------------------------------------------------------------

    def clock_us(self, t):
        return BOOT_US + int(round(t * 1e6))

    # -- the loop ---------------------------------------------------------------------------------

    def fly(self, clock, sock, peer, linger_s=2.0):
        """Send the approach on the simulated clock, answering and recording as it goes."""
        self.sock, self.peer = sock, peer
        dt = float(self.t[1] - self.t[0])
        n_after = int(linger_s / dt)
        for k in range(self.t.size + n_after):
            t = k * dt
            clock.wait_until(t, poll=lambda: self.receive(clock))
            self.k = min(k, self.t.size - 1)
            self.t_now = t
            for name in self.intervals:
                if t + 1e-9 >= self.next_due[name]:
                    self.next_due[name] = t + self.intervals[name]
                    self.send_named(name, t)
        self.receive(clock)

    def send(self, msg):
        self.sock.sendto(msg.pack(self.mav), self.peer)

    def send_named(self, name, t):
        k, mav = self.k, self.mav
        lla, v, C = self.lla[k], self.v[k], self.C[k]
        landed = t > self.t_td
        boot_ms = self.clock_us(t) // 1000
        if name == "HEARTBEAT":
            self.send(mav.heartbeat_encode(self.vehicle_type, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                           mavlink.MAV_MODE_FLAG_SAFETY_ARMED | 1, self.custom_mode, 4))
        elif name == "EXTENDED_SYS_STATE":
            self.send(mav.extended_sys_state_encode(0, 1 if landed else 4))
        elif name == "MISSION_CURRENT":
            self.send(mav.mission_current_encode(3))
        elif name == "HIGHRES_IMU":
            self.send(mav.highres_imu_encode(self.clock_us(t), *self.f[k], *self.omega[k], 0, 0, 0,
                                             self._pressure_hpa(lla[2]), 0, 0, 20, 0x3F | 0x200))
        elif name == "RAW_IMU":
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
            r = earth.ned_from_lla(lla, self.origin)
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
            self.send(mav.timesync_encode(0, self.clock_us(t) * 1000))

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
                self.next_due.setdefault(name, now)
            self.acks.append((name, result))
            self.send(self.mav.command_ack_encode(msg.command, result))
        elif kind == "TIMESYNC":
            if msg.tc1 == 0:  # the companion asks: answer on our clock
                self.send(self.mav.timesync_encode(self.clock_us(self.t_now) * 1000, msg.ts1))
            else:  # its answer to ours: its clock minus ours
                ours = self.clock_us(self.t_now) * 1000
                if 0 <= ours - msg.ts1 < 20_000_000:
                    self.timesync_offsets_ns.append(msg.tc1 - (msg.ts1 + ours) // 2)

    # -- the verdict ------------------------------------------------------------------------------

    def report(self, motion):
        """The comparison of what came back with truth (a dict; see the module docstring)."""
        vpe = [(t, m) for t, m in self.received if m.get_type() == "VISION_POSITION_ESTIMATE"]
        vse = [m for _, m in self.received if m.get_type() == "VISION_SPEED_ESTIMATE"]
        offset_ns = int(np.median(self.timesync_offsets_ns)) if self.timesync_offsets_ns else None
        out = {"vpe_count": len(vpe), "vse_count": len(vse), "vpe_rate_hz": None, "pos_err_rms_m": None,
               "pos_err_touchdown_m": None, "att_err_rms_deg": None, "first_vpe_range_m": None,
               "wrong_positions": 0, "attitude_beyond_10deg": 0, "mavlink1_frames": 0,
               "statustext": [m.text for _, m in self.received if m.get_type() == "STATUSTEXT"],
               "acks": [[n, r] for n, r in self.acks]}
        if len(vpe) < 2 or offset_ns is None:
            return out
        arrivals = np.array([t for t, _ in vpe])
        out["vpe_rate_hz"] = (len(vpe) - 1) / float(arrivals[-1] - arrivals[0])
        # the state time of each VPE on the simulated clock: its usec is on the companion's clock
        t_state = np.array([((m.usec * 1000 - offset_ns) * 1e-3 - BOOT_US) * 1e-6 for _, m in vpe])
        lla, _, _, C = motion.truth(np.clip(t_state, 0.0, self.t_td))
        errors, att_errors = [], []
        for k, (_, m) in enumerate(vpe):
            lla_sent = earth.lla_from_ned(np.array([m.x, m.y, m.z]), self.origin)
            e = earth.ned_from_lla(lla_sent, self.touchdown) - earth.ned_from_lla(lla[k], self.touchdown)
            c = m.covariance
            P = np.array([[c[0], c[1], c[2]], [c[1], c[6], c[7]], [c[2], c[7], c[11]]])
            if float(e @ np.linalg.solve(P, e)) > WRONG_POSITION:
                out["wrong_positions"] += 1
            C_sent = frames.C_nb_from_euler(m.roll, m.pitch, m.yaw)
            angle = np.linalg.norm(frames.rotvec_from_C(C_sent @ C[k].T))
            if math.degrees(angle) > 10.0:
                out["attitude_beyond_10deg"] += 1
            if m.get_msgbuf()[0] != 0xFD:
                out["mavlink1_frames"] += 1
            errors.append(np.linalg.norm(e))
            att_errors.append(math.degrees(angle))
        errors = np.array(errors)
        out["pos_err_rms_m"] = float(np.sqrt(np.mean(errors**2)))
        out["att_err_rms_deg"] = float(np.sqrt(np.mean(np.square(att_errors))))
        r_td = earth.ecef_from_lla(self.touchdown)
        out["first_vpe_range_m"] = float(np.linalg.norm(earth.ecef_from_lla(lla[0]) - r_td))
        before = np.nonzero((t_state <= self.t_td) & (t_state >= self.t_td - 5.0))[0]
        if before.size:
            out["pos_err_touchdown_m"] = float(errors[before[-1]])
        return out


def open_socket(bind_port=0):
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", bind_port))
    sock.setblocking(False)
    return sock
