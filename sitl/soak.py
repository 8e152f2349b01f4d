"""``companion-sitl soak --minutes N [--json OUT]``: approaches back to back against one daemon.

One ``companion run`` serves every approach, as on a board between flights; each approach is a
new emulated autopilot (its boot clock from zero: to the daemon, a reboot) and camera, at 200 Hz
IMU and 30 Hz camera, images and detections alternating, each with random faults of the matrix
(:data:`FAULTS`, at random times) and, now and then, the daemon killed with SIGKILL mid-approach
and restarted at once by this supervisor (on a board, systemd's ``Restart=on-failure``). A
daemon that dies by itself is restarted too and counted. Figures: approaches flown, faults
injected, wrong positions (the product's definition, from each autopilot's comparison with
truth; must be 0), daemon restarts, the daemon's RSS after the first approach (warm-up) and at the
end, its peak (VmHWM of each daemon process), and its CPU per approach.
"""

import os
import pathlib
import random
import signal
import socket
import sys
import tempfile
import time

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.cli import write_json
from sitl import landing

FAULTS = ("camera-stop@{t}:3", "occlude=G@{t}:3", "spurious=R@{t}:2", "imu-stop@{t}:1.5", "garbage@{t}:3",
          "reboot@{t}:1", "foreign@{t}:5")
# bursts a second (six datagrams each) of the foreign system: the fault is this supervisor's, not
# the emulated autopilot's
FOREIGN_HZ = 10.0
SIGKILL_PROBABILITY = 0.2  # of an approach getting the daemon killed mid-way
FAULT_WINDOW_S = (8.0, 30.0)  # where in the approach a fault starts (simulated s)


def _proc_status_kb(pid, key):
    try:
        for line in pathlib.Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def _cpu_s(pid):
    try:
        fields = pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class _Foreign:
    """The ``foreign@T:D`` fault: from T to T + D s into the approach (wall time since it started),
    another system (42, and a GCS 255) on the daemon's MAVLink port, from its own address: a
    second autopilot's HEARTBEAT, an EKF origin 100 km off, ON_GROUND, a trusted GNSS solution
    and an IMU on its own clock. What the daemon sends to that address is read: a navigation
    output there is counted (``foreign_vpe``; must be 0, like the wrong positions)."""

    def __init__(self, port):
        self.port = port
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.mav = mavlink.MAVLink(None, srcSystem=42, srcComponent=1)
        self.gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.reader = mavlink.MAVLink(None)
        self.reader.robust_parsing = True
        self.sent = self.vpe = 0
        self._next = 0.0

    def step(self, windows, t):
        """Send what is due at approach time t (s) inside one of windows [(t0, t1)]; read replies."""
        self._read()
        if not any(t0 <= t < t1 for t0, t1 in windows) or t < self._next:
            return
        self._next = t + 1.0 / FOREIGN_HZ
        m, tms = self.mav, int(t * 1000)
        for msg in (m.heartbeat_encode(1, 3, 0x81, 10, 4),
                    m.gps_global_origin_encode(560000000, 380000000, 0),
                    m.extended_sys_state_encode(0, mavlink.MAV_LANDED_STATE_ON_GROUND),
                    m.gps_raw_int_encode(tms * 1000, 3, 560000000, 380000000, 100000, 100, 100, 1000, 0, 12),
                    m.highres_imu_encode(tms * 1000 + 777_000_000, 0, 0, -9.8, 0.2, 0, 0, 0, 0, 0, 1000, 0, 0,
                                         20, 0x3F)):
            self._send(msg.pack(m))
        self._send(self.gcs.heartbeat_encode(6, 8, 0, 0, 4).pack(self.gcs))

    def _send(self, data):
        try:
            self.sock.sendto(data, ("127.0.0.1", self.port))
            self.sent += 1
        except OSError:
            pass

    def _read(self):
        while True:
            try:
                data = self.sock.recv(65536)
            except OSError:
                return
            for msg in self.reader.parse_buffer(data) or []:
                self.vpe += msg.get_type() in ("VISION_POSITION_ESTIMATE", "VISION_SPEED_ESTIMATE")

    def close(self):
        self._read()
        self.sock.close()


def _foreign_windows(faults):
    """The foreign@T:D faults of a list: (the windows [(T, T + D)], the rest for the autopilot)."""
    windows, rest = [], []
    for f in faults:
        if f.startswith("foreign@"):
            t0, d = f[len("foreign@"):].split(":")
            windows.append((float(t0), float(t0) + float(d)))
        else:
            rest.append(f)
    return windows, rest


class _Supervisor:
    """The daemon and its restarts; the CPU and peak memory of every process it started."""

    def __init__(self, cfg, env):
        self.cfg, self.env = cfg, env
        self.restarts = self.crashes = 0
        self.cpu_s = 0.0
        self.peak_kb = 0
        self.daemon = None
        self.start()

    def start(self):
        self.daemon = landing.start_daemon(self.cfg, self.env)
        if self.daemon.proc.poll() is not None:
            raise RuntimeError("the daemon did not start:\n" + "".join(self.daemon.lines[-15:]))

    def _account(self):
        pid = self.daemon.proc.pid
        self.peak_kb = max(self.peak_kb, _proc_status_kb(pid, "VmHWM") or 0)
        return _cpu_s(pid)

    def rss_kb(self):
        return _proc_status_kb(self.daemon.proc.pid, "VmRSS")

    def cpu_now(self):
        """CPU seconds of every daemon so far."""
        return self.cpu_s + (_cpu_s(self.daemon.proc.pid) or 0.0)

    def kill_and_restart(self):
        self.cpu_s += self._account() or 0.0
        self.daemon.proc.send_signal(signal.SIGKILL)
        self.daemon.proc.wait()
        self.restarts += 1
        self.start()

    def watch(self):
        """Called while an approach flies: a daemon that died by itself is restarted."""
        if self.daemon.proc.poll() is not None:
            self.crashes += 1
            self.restarts += 1
            self.start()
        else:
            self._account()

    def stop(self):
        self.cpu_s += self._account() or 0.0
        return self.daemon.stop()


def run(minutes, *, json_out=None, seed=1, duration_s=None, stream=sys.stdout, every_approach=()):
    """Soak for ``minutes`` of wall time (the last approach started before it ends is finished);
    duration_s: fly segments of the approach this long instead of whole approaches;
    every_approach: faults (FAULTS' forms) added to every approach besides the random ones. Returns
    (exit status, totals): 0 when no wrong position was sent and every approach flew."""
    rng = random.Random(seed)
    totals = {"approaches": 0, "faults": 0, "wrong_positions": 0, "restarts": 0, "crashes": 0,
              "foreign_sent": 0, "foreign_vpe": 0,
              "rss_start_mb": None, "rss_end_mb": None, "peak_rss_mb": None, "cpu_pct": None,
              "cpu_s_per_approach": [], "vpe": 0, "failed_approaches": 0}
    with tempfile.TemporaryDirectory(prefix="companion-soak-") as folder:
        ports = landing.Ports.free()
        cfg = landing.service_config(folder, ports.mav, ports.det, "consumer-mems",
                                     camera_source=f"sitl:127.0.0.1:{ports.cam}")
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
        sup = _Supervisor(cfg, env)
        foreign = _Foreign(ports.mav)
        wall0, cpu0 = time.monotonic(), sup.cpu_now()
        end = wall0 + minutes * 60.0
        k = 0
        while time.monotonic() < end or k == 0:
            camera = "images" if k % 2 == 0 else "detections"
            last = FAULT_WINDOW_S[1] if duration_s is None else max(FAULT_WINDOW_S[0], duration_s - 4.0)
            faults = [rng.choice(FAULTS).format(t=round(rng.uniform(FAULT_WINDOW_S[0], last), 1))
                      for _ in range(rng.randint(0, 2))]
            faults += [f.format(t=round(rng.uniform(FAULT_WINDOW_S[0], last), 1)) for f in every_approach]
            kill_at = None
            if rng.random() < SIGKILL_PROBABILITY:
                kill_at = time.monotonic() + rng.uniform(FAULT_WINDOW_S[0], last)  # + the children's start
            killed = []
            windows, ap_faults = _foreign_windows(faults)
            started = time.monotonic()

            def during(kill_at=kill_at, killed=killed, windows=windows, started=started):
                if kill_at is not None and not killed and time.monotonic() >= kill_at:
                    killed.append(True)
                    sup.kill_and_restart()
                sup.watch()
                foreign.step(windows, time.monotonic() - started)

            cpu_before = sup.cpu_now()
            rc_ap, rc_cam, report, _ = landing.fly_children(
                folder, ports, vehicle="plane", profile="fixed-wing", scenario="consumer-mems",
                seed=seed + k, camera=camera, frame_rate_hz=30.0, faults=ap_faults, duration_s=duration_s,
                env=env, during=during)
            report = report or {}
            totals["approaches"] += 1
            totals["faults"] += len(faults) + len(killed)
            totals["wrong_positions"] += report.get("wrong_positions", 0) if report else 1
            totals["vpe"] += report.get("vpe_count", 0)
            if rc_ap != 0 or rc_cam != 0 or not report.get("vpe_count"):
                totals["failed_approaches"] += 1
            totals["cpu_s_per_approach"].append(round(sup.cpu_now() - cpu_before, 2))
            if k == 0:
                totals["rss_start_mb"] = (sup.rss_kb() or 0) / 1024.0
            rss_mb = (sup.rss_kb() or 0) / 1024
            print(f"approach {k + 1}: {camera}, faults {', '.join(faults) or 'none'}"
                  f"{', SIGKILL' if killed else ''}: VPE {report.get('vpe_count', 0)}, "
                  f"wrong {report.get('wrong_positions', '-')}, daemon RSS {rss_mb:.1f} MB",
                  file=stream, flush=True)
            k += 1
        totals["rss_end_mb"] = (sup.rss_kb() or 0) / 1024.0
        foreign.close()
        totals["foreign_sent"], totals["foreign_vpe"] = foreign.sent, foreign.vpe
        wall = time.monotonic() - wall0
        totals["cpu_pct"] = 100.0 * (sup.cpu_now() - cpu0) / wall
        daemon_rc = sup.stop()
        totals["peak_rss_mb"] = sup.peak_kb / 1024.0
        totals["restarts"], totals["crashes"] = sup.restarts, sup.crashes
    per = totals["cpu_s_per_approach"]
    print(f"companion-sitl soak: {wall / 60:.1f} min, {totals['approaches']} approaches, "
          f"{totals['faults']} faults injected, {totals['vpe']} VPE, wrong positions "
          f"{totals['wrong_positions']}, foreign datagrams {totals['foreign_sent']} (navigation outputs "
          f"to the foreign address {totals['foreign_vpe']}), daemon restarts "
          f"{totals['restarts']} ({totals['crashes']} by itself), RSS {totals['rss_start_mb']:.1f} MB after "
          f"warm-up -> {totals['rss_end_mb']:.1f} MB at the end (peak {totals['peak_rss_mb']:.1f} MB), CPU "
          f"{totals['cpu_pct']:.0f} % of one core ({sum(per) / len(per):.1f} s per approach)", file=stream)
    if json_out:
        keys = ("approaches", "faults", "wrong_positions", "restarts", "rss_start_mb", "rss_end_mb",
                "peak_rss_mb", "cpu_pct", "foreign_sent", "foreign_vpe")
        write_json(json_out, {k: totals[k] for k in keys} | {"detail": totals})
    ok = (totals["wrong_positions"] == 0 and totals["failed_approaches"] == 0 and totals["crashes"] == 0
          and totals["foreign_vpe"] == 0 and daemon_rc == 0)
    return (0 if ok else 1), totals
