"""A scripted autopilot and camera for service tests: the events of an ArduPlane-like approach.

``approach_events`` yields, in time order, (t_s, "mavlink", message) and (t_s, "detections",
(capture time_usec, uv (3, 2) px)) from the simulator's truth; the test decides how to deliver
them (straight into a Session, or over real sockets to a daemon). The autopilot's clock reads
BOOT_US at t = 0.

Off by default (so that the events above stay as they are): ``baro_hz`` adds SCALED_PRESSURE,
the ISA pressure of the true MSL height; ``accel_bias_mps2`` adds a constant accelerometer bias.
``play_realtime`` paces events in real time for the tests over real sockets, pty or processes.
"""

import json
import math
import socket
import time

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion import earth, frames
from companion.photogrammetry.camera import camera_pose_from_body
from sitl.trajectory import PROFILES, landing_approach

TOUCHDOWN = (math.radians(55.0), math.radians(37.0), 150.0)
UNDULATION = 15.0  # m, ellipsoid above MSL here
BOOT_US = 10_000_000


def autopilot_packer():
    return mavlink.MAVLink(None, srcSystem=1, srcComponent=1)


def isa_pressure_hpa(h_msl_m):
    """ISA static pressure (hPa) at an MSL height (m): the inverse of the pressure altitude."""
    return 1013.25 * (1.0 - h_msl_m / 44330.77) ** (1.0 / 0.190263)


def approach_events(rng, camera, mount, landmark_map, *, duration_s=60.0, gnss_lost_s=5.0,
                    latency_s=0.05, reboot_at_s=None, imu_rate_hz=200, baro_hz=0, baro_noise_m=0.1,
                    accel_bias_mps2=None):
    """Events of the paper-profile approach from 1000 m; see the module docstring.

    baro_hz: SCALED_PRESSURE rate (0: none; must divide imu_rate_hz), its height noise
    baro_noise_m (1 sigma, drawn from rng only when on); accel_bias_mps2: (3,) m/s^2 added to
    every specific-force sample (None: none)."""
    ap = autopilot_packer()
    motion, _ = landing_approach(np.array(TOUCHDOWN), PROFILES["paper"])
    t = np.arange(int(duration_s * imu_rate_hz) + 1) / imu_rate_hz
    omega, f = motion.imu_rates(t)
    omega = omega + rng.normal(0, 1e-4, omega.shape)
    f = f + rng.normal(0, 2e-3, f.shape)
    if accel_bias_mps2 is not None:
        f = f + np.asarray(accel_bias_mps2, dtype=float)
    lla, v, _, C = motion.truth(t)
    origin = earth.lla_from_ned(np.zeros(3), np.array(TOUCHDOWN))
    per_10hz = imu_rate_hz // 10
    pending = []
    for k in range(t.size):
        t_us = BOOT_US + int(round(t[k] * 1e6))
        if reboot_at_s is not None and t[k] >= reboot_at_s:
            t_us -= BOOT_US  # the autopilot rebooted: its clock starts again from zero
        if k % imu_rate_hz == 0:
            yield t[k], "mavlink", ap.heartbeat_encode(1, 3, 0x80 | 1, 10, 4)  # ArduPlane AUTO, armed
            yield t[k], "mavlink", ap.extended_sys_state_encode(0, 4)  # landed_state LANDING
            yield t[k], "mavlink", ap.gps_global_origin_encode(
                int(math.degrees(origin[0]) * 1e7), int(math.degrees(origin[1]) * 1e7),
                int((origin[2] - UNDULATION) * 1000))
        if k % per_10hz == 0:
            lat_e7, lon_e7 = (int(round(math.degrees(a) * 1e7)) for a in lla[k, :2])
            alt_msl_mm = int((lla[k, 2] - UNDULATION) * 1000)
            fix_type = 3 if t[k] < gnss_lost_s else 0
            yield t[k], "mavlink", ap.gps_raw_int_encode(t_us, fix_type, lat_e7, lon_e7, alt_msl_mm, 100, 100,
                                                         1000, 0, 12, alt_ellipsoid=int(lla[k, 2] * 1000))
            yield t[k], "mavlink", ap.global_position_int_encode(t_us // 1000, lat_e7, lon_e7, alt_msl_mm, 0,
                                                                 *(int(round(c * 100)) for c in v[k]), 0)
            q = frames.q_from_C(C[k])
            yield t[k], "mavlink", ap.attitude_quaternion_encode(t_us // 1000, *q, 0, 0, 0)
            r_bw_w = earth.ned_from_lla(lla[k], np.array(TOUCHDOWN))
            C_wb = earth.C_en(TOUCHDOWN[0], TOUCHDOWN[1]).T @ earth.C_en(lla[k, 0], lla[k, 1]) @ C[k]
            r_cw_w, C_wc = camera_pose_from_body(r_bw_w, C_wb, mount)
            uv = camera.project((landmark_map.positions_w - r_cw_w) @ C_wc) + rng.normal(0, 0.3, (3, 2))
            if np.isfinite(uv).all() and camera.in_image(uv, 2.0).all():
                pending.append((t[k] + latency_s, (t_us, uv)))
        if baro_hz and k % (imu_rate_hz // baro_hz) == 0:
            h_msl = lla[k, 2] - UNDULATION + rng.normal(0, baro_noise_m)
            yield t[k], "mavlink", ap.scaled_pressure_encode(t_us // 1000, isa_pressure_hpa(h_msl), 0.0, 2000)
        yield t[k], "mavlink", ap.highres_imu_encode(t_us, *f[k], *omega[k], 0, 0, 0, 1000, 0, 0, 20, 0x3F)
        while pending and pending[0][0] <= t[k]:
            yield t[k], "detections", pending.pop(0)[1]


def truth_ned(t_s):
    """True NED position (m) about the touchdown point at approach time t_s (s)."""
    motion, _ = landing_approach(np.array(TOUCHDOWN), PROFILES["paper"])
    lla, _, _, _ = motion.truth(np.atleast_1d(t_s))
    return earth.ned_from_lla(lla, np.array(TOUCHDOWN))


def is_wrong(msg, r_true):
    """The product's wrong position: Mahalanobis distance of the sent position's error under its
    sent 3 x 3 covariance above chi2_3(1 - 1e-9) = 44.8."""
    c = msg.covariance
    P = np.array([[c[0], c[1], c[2]], [c[1], c[6], c[7]], [c[2], c[7], c[11]]])
    e = np.array([msg.x, msg.y, msg.z]) - r_true
    return float(e @ np.linalg.solve(P, e)) > 44.8


def timesync_reply(ap, msg, start_ns):
    """The scripted autopilot's answer (bytes) to our TIMESYNC request msg, on its clock (BOOT_US at
    start_ns, our monotonic ns), or None when msg is not a request."""
    if msg.get_type() != "TIMESYNC" or msg.tc1 != 0:
        return None
    return ap.timesync_encode(BOOT_US * 1000 + time.monotonic_ns() - start_ns, msg.ts1).pack(ap)


def play_realtime(events, start_ns, *, send, poll, hooks=()):
    """Deliver (t, kind, payload) events at start_ns + t on the monotonic clock: send(kind,
    payload) for each; poll() is called while waiting (it reads and answers); each (t_s, fn) of
    hooks runs once when t_s has passed."""
    hooks = sorted(hooks, key=lambda h: h[0])
    for t, kind, payload in events:
        while time.monotonic_ns() - start_ns < t * 1e9:
            if not poll():
                time.sleep(0.0005)
        send(kind, payload)
        while hooks and hooks[0][0] <= t:
            hooks.pop(0)[1]()


LOOPBACK_CONFIG = """
mavlink: {{connection: "{connection}"}}
camera: {{detections: "udpin:127.0.0.1:{det_port}", mount: {{rpy_deg: [0, -2, 0], r_cb_b_m: [0.5, 0, 0.1]}}}}
touchdown: {{lat_deg: 55.0, lon_deg: 37.0, h_m: 150.0}}
imu: {{gyro_noise_dph_rthz: 10.0, gyro_bias_dph: 5.0, accel_noise_mps2_rthz: 5.0e-4, accel_bias_mps2: 0.02}}
{extra}
"""


def loopback_config(folder, connection, det_port,
                    extra="service: {state_dir: state, status_socket: status.sock}"):
    """A companion.yaml (path) for a daemon against the scripted autopilot: connection (e.g.
    udpin:127.0.0.1:PORT), detections on udpin:127.0.0.1:det_port; extra: more YAML sections
    (the service section by default)."""
    path = folder / "companion.yaml"
    path.write_text(LOOPBACK_CONFIG.format(connection=connection, det_port=det_port, extra=extra))
    return path


class LoopbackAutopilot:
    """The scripted autopilot's and camera's end of loopback UDP: ``send`` delivers events,
    ``poll`` reads what the daemon sends (recorded in ``received`` as (monotonic ns, message))
    and answers its TIMESYNC requests on the autopilot's clock (BOOT_US at ``start_ns``)."""

    def __init__(self, mav_port, det_port):
        self.mav = ("127.0.0.1", mav_port)
        self.det_addr = ("127.0.0.1", det_port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.det = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.ap = autopilot_packer()
        self.ground = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.received = []
        self.start_ns = time.monotonic_ns()

    def poll(self):
        """Read one datagram if there is one; False when there was none."""
        try:
            data = self.sock.recv(65536)
        except BlockingIOError:
            return False
        now = time.monotonic_ns()
        for msg in self.ground.parse_buffer(data) or []:
            self.received.append((now, msg))
            reply = timesync_reply(self.ap, msg, self.start_ns)
            if reply is not None:
                self.sock.sendto(reply, self.mav)
        return True

    def send(self, kind, payload):
        """An approach_events event: a MAVLink message, or (capture time_usec, uv) detections."""
        if kind == "mavlink":
            self.sock.sendto(payload.pack(self.ap), self.mav)
        else:
            record = {"time_usec": payload[0], "uv_px": payload[1].tolist()}
            self.det.sendto(json.dumps(record).encode(), self.det_addr)

    def fly(self, events, hooks=()):
        """Deliver events in real time from now (see play_realtime)."""
        self.start_ns = time.monotonic_ns()
        play_realtime(events, self.start_ns, send=self.send, poll=self.poll, hooks=hooks)

    def close(self):
        self.sock.close()
        self.det.close()


# -- helpers for the fault-injection and resource tests (tests/integration/test_fault*.py,
# test_restart.py, test_flood.py, test_disk_full.py) ------------------------------------------


def start_daemon(cfg, log_path, **popen_kw):
    """``companion run --config cfg`` as a process, its stderr (the log) into the file log_path
    (a file, not a pipe: a killed process's log stays readable and a full pipe never stalls it)."""
    import subprocess
    import sys

    with open(log_path, "ab") as log:
        return subprocess.Popen([sys.executable, "-m", "companion", "run", "--config", str(cfg)],
                                stdout=subprocess.DEVNULL, stderr=log, **popen_kw)


def logged_counters(log_text):
    """The last ``counters: {...}`` line of a daemon's log as a dict ({} if none)."""
    lines = [line for line in log_text.splitlines() if "counters: " in line]
    return json.loads(lines[-1].split("counters: ", 1)[1]) if lines else {}


def statustexts(received):
    """(time, text) of every STATUSTEXT in [(time, message)] (e.g. LoopbackAutopilot.received),
    MAVLink 2 chunks (the same nonzero ``id``) joined in ``chunk_seq`` order, at the first one's
    time."""
    out, chunks = [], {}
    for t, msg in received:
        if msg.get_type() != "STATUSTEXT":
            continue
        text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
        chunk_id = getattr(msg, "id", 0)
        if not chunk_id:
            out.append((t, text))
            continue
        if chunk_id not in chunks:
            chunks[chunk_id] = {}
            out.append((t, chunk_id))
        chunks[chunk_id][msg.chunk_seq] = text
    return [(t, "".join(text for _, text in sorted(chunks[x].items())) if isinstance(x, int) else x)
            for t, x in out]


def vm_rss_kb(pid):
    """VmRSS of a live process (kB), from /proc/PID/status."""
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    raise ValueError(f"no VmRSS for {pid}")


def udp_drops(port):
    """Datagrams the kernel dropped for the UDP socket bound to port (the daemon's own reading)."""
    from companion.daemon import udp_kernel_drops

    return udp_kernel_drops(port)


def fly_while(link, events, step, send=None):
    """Deliver events in real time from now like LoopbackAutopilot.fly, calling step(t) after
    each (t its approach time); stops when step returns a false value or the events end. send(kind,
    payload) replaces link.send (to alter or multiply what goes out). Returns the last t."""
    send = link.send if send is None else send
    link.start_ns = time.monotonic_ns()
    t = 0.0
    for t, kind, payload in events:
        while time.monotonic_ns() - link.start_ns < t * 1e9:
            if not link.poll():
                time.sleep(0.0005)
        send(kind, payload)
        if not step(t):
            break
    return t


def wait_bound(port, timeout_s=20.0):
    """Wait until an IPv4 UDP socket is bound to port (a starting daemon's link is open), so
    that nothing sent to it is lost before it listens. Raises TimeoutError."""
    deadline = time.monotonic() + timeout_s
    while udp_drops(port) is None:
        if time.monotonic() > deadline:
            raise TimeoutError(f"nothing bound UDP port {port} within {timeout_s} s")
        time.sleep(0.02)


def session_settings(**kw):
    """ServiceSettings for a Session in process against approach_events (those of
    tests/integration/test_session.py): the shipped camera, mount and landmarks, the filter told
    the scripted IMU's noise; kw overrides the service's fields."""
    from companion import config
    from companion.eskf import ImuNoise
    from companion.estimator import FilterConfig
    from companion.session import ServiceSettings

    noise = ImuNoise(math.radians(0.15) / 60, 0.03 / 60, math.radians(5.0) / 3600, 0.02)
    return ServiceSettings(TOUCHDOWN, config.load_calibration(isolated=False), config.load_mount(),
                           config.load_landmarks(), FilterConfig(noise, pos_sd=5.0, vel_sd=0.2), **kw)


def console_script(name, module):
    """The console script from the running interpreter's environment (what a user runs), else
    ``python -m module``; as an argv prefix."""
    import shutil
    import sys
    from pathlib import Path

    exe = Path(sys.executable).parent / name
    if exe.exists():
        return [str(exe)]
    found = shutil.which(name)
    return [found] if found else [sys.executable, "-m", module]
