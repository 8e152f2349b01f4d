"""``companion-sitl landing``: the SITL loopback landing, the daemon in the loop.

Starts ``companion run``, the emulated autopilot (:mod:`sitl.autopilot`) and the camera
(:mod:`sitl.camera_stream`: detections over UDP, or rendered images over TCP) as separate
processes on loopback, optionally with MAVProxy between the autopilot and the daemon, flies the
approach (or a segment of it) on one simulated clock, stops the daemon, and prints what the
autopilot received against truth. The same truth feeds the autopilot (trajectory + the scenario's
IMU errors) and the camera (trajectory + pixel noise or rendering): each process rebuilds it from
the same profile, scenario, seed and segment, and each acts on its own faults of the same list.

Exit status: 0 when vision came, no wrong position was sent and the daemon stopped cleanly; 1
otherwise; 2 for bad arguments.
"""

import dataclasses
import functools
import json
import math
import os
import pathlib
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

from companion import config
from companion.cli import write_json
from sitl import scenario as scenarios
from sitl.clock import release_start
from sitl.trajectory import PROFILES, landing_approach

TOUCHDOWN = (math.radians(55.0), math.radians(37.0), 150.0)
DEG_PER_H = math.radians(1.0) / 3600.0
LATE_WARN_S = 0.05  # simulated s behind schedule worth a warning: 10 IMU samples at 200 Hz


@functools.lru_cache(maxsize=2)
def world_of(name, seed, profile):
    """The :class:`sitl.world.World` of ``--world name --seed seed`` on profile (built once)."""
    from sitl.world import make_world

    return make_world(name, seed, profile)


def flight(profile, scenario_name, seed, imu_rate_hz=200.0, start_s=0.0, duration_s=None, world="nominal"):
    """(motion, t_td, truth) of the segment [start_s, start_s + duration_s] of the approach (to
    touchdown without a duration); truth = (t, omega_m, f_m, lla, v, C), t in simulated seconds
    from the segment's start, with the scenario's IMU errors drawn from seed; world "random":
    the trajectory and the IMU (its errors, drawn from its own stream) of the world of seed,
    the scenario unused."""
    if world == "nominal":
        motion, t_td = landing_approach(np.array(TOUCHDOWN), PROFILES[profile])
        imu = scenarios.load_scenario(scenario_name).imu
        rng = np.random.default_rng(seed)
    else:
        w = world_of(world, seed, profile)
        motion, t_td = w.approach()
        imu, rng = w.imu, w.rng("imu")
    end = start_s + segment_end(profile, start_s, duration_s)
    t = np.arange(int(round((end - start_s) * imu_rate_hz)) + 1) / imu_rate_hz
    omega, f = motion.imu_rates(start_s + t)
    omega_m, f_m = imu.sample_rates(omega, f, 1.0 / imu_rate_hz, imu.draw_biases(rng), rng)
    lla, v, _, C = motion.truth(start_s + t)
    return motion, t_td, (t, omega_m, f_m, lla, v, C)


def segment_end(profile, start_s=0.0, duration_s=None, world=None):
    """Simulated end time (s) of the segment: the frames run to it. world: a World (its
    approach; the same touchdown time as the profile's)."""
    _, t_td = (landing_approach(np.array(TOUCHDOWN), PROFILES[profile]) if world is None
               else world.approach())
    if not 0.0 <= start_s < t_td - 1.0:
        raise ValueError(f"start_s must be in [0, {t_td - 1.0:.1f}] s for the {profile} approach, "
                         f"got {start_s}")
    if duration_s is not None and not duration_s >= 1.0:
        raise ValueError(f"duration_s must be >= 1 s, got {duration_s}")
    end = t_td if duration_s is None else min(t_td, start_s + duration_s)
    return end - start_s


def free_port(kind=socket.SOCK_DGRAM):
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def service_config(folder, mav_port, det_port, scenario_name, camera_source=None, record_dir=None):
    """A companion.yaml for the loopback: the filter told the scenario's IMU (the hand-over's
    residual biases), our touchdown point, the shipped camera, mount and landmarks; the camera as
    the detections stream, or camera_source (e.g. 'sitl:127.0.0.1:PORT'); record_dir: the
    daemon records its session there."""
    sc = scenarios.load_scenario(scenario_name)
    g, a = sc.imu.gyro, sc.imu.accel
    mount = config.load_mount()  # the camera stream flies the shipped mount too
    path = pathlib.Path(folder) / "companion.yaml"
    source = f"source: '{camera_source}', " if camera_source else ""
    path.write_text(
        f"mavlink: {{connection: 'udpin:127.0.0.1:{mav_port}'}}\n"
        f"camera: {{{source}detections: 'udpin:127.0.0.1:{det_port}', "
        f"mount: {{rpy_deg: {list(mount.rpy_deg)!r}, r_cb_b_m: {[float(c) for c in mount.r_cb_b]!r}}}}}\n"
        f"touchdown: {{lat_deg: 55.0, lon_deg: 37.0, h_m: 150.0}}\n"
        f"imu: {{gyro_noise_dph_rthz: {max(g.noise_psd / DEG_PER_H, 1e-3)!r}, "
        f"gyro_bias_dph: {max(math.hypot(g.bias_sd, g.instability_sd) / DEG_PER_H, 0.1)!r}, "
        f"accel_noise_mps2_rthz: {max(a.noise_psd, 1e-5)!r}, "
        f"accel_bias_mps2: {max(math.hypot(a.bias_sd, a.instability_sd), 1e-3)!r}}}\n"
        "output: {rate_hz: 30, frame: ekf_origin}\n"
        "service: {state_dir: state, log_interval_s: 5.0, status_socket: status.sock}\n"
        + (f"recording: {{dir: '{pathlib.Path(record_dir).resolve()}'}}\n" if record_dir else ""))
    return path


def udp_bound(port):
    """Whether some process has bound UDP port on this machine (from /proc/net/udp)."""
    for table in ("/proc/net/udp", "/proc/net/udp6"):
        try:
            lines = pathlib.Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        if any(int(line.split()[1].rsplit(":", 1)[1], 16) == port for line in lines):
            return True
    return False


def mavproxy_command(master_port, out_port, folder):
    """MAVProxy's command line as a router (no console, no map), or None if not installed."""
    venv_bin = str(pathlib.Path(sys.executable).parent)
    exe = shutil.which("mavproxy.py", path=venv_bin) or shutil.which("mavproxy.py")
    if exe is None:
        return None
    return [sys.executable, exe, f"--master=udpin:127.0.0.1:{master_port}",
            f"--out=udpout:127.0.0.1:{out_port}", "--daemon", "--non-interactive",
            f"--state-basedir={folder}", "--logfile", str(pathlib.Path(folder) / "mavproxy.tlog")]


class _Proc:
    """A child process whose stderr (or stdout) lines are collected by a thread."""

    def __init__(self, args, env, cwd=None, stream="stderr"):
        kw = {"stderr": subprocess.PIPE} if stream == "stderr" else {"stdout": subprocess.PIPE,
                                                                     "stderr": subprocess.STDOUT}
        self.proc = subprocess.Popen(args, text=True, env=env, cwd=cwd, **kw)
        self.lines = []
        pipe = self.proc.stderr if stream == "stderr" else self.proc.stdout
        self.reader = threading.Thread(target=lambda: self.lines.extend(pipe), daemon=True)
        self.reader.start()

    def stop(self, timeout=20.0):
        """SIGTERM, then SIGKILL after timeout; returns the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            rc = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            rc = self.proc.wait()
        self.reader.join(timeout=5)
        return rc


@dataclasses.dataclass(frozen=True)
class Ports:
    """The loopback ports: the daemon's MAVLink (UDP), detections (UDP) and camera frames (TCP)."""

    mav: int
    det: int
    cam: int

    @classmethod
    def free(cls):
        return cls(free_port(), free_port(), free_port(socket.SOCK_STREAM))


def start_daemon(cfg, env, timeout_s=20.0):
    """``companion run --config cfg`` as a _Proc, once it logs that it runs (or has exited)."""
    daemon = _Proc([sys.executable, "-m", "companion", "run", "--config", str(cfg)], env)
    deadline = time.time() + timeout_s
    while time.time() < deadline and not any("companion running" in line for line in daemon.lines):
        if daemon.proc.poll() is not None:
            break
        time.sleep(0.05)
    return daemon


def fly_children(folder, ports, *, vehicle, profile, scenario, seed, env, speed=1.0, imu="highres",
                 gnss_lost_s=5.0, camera="detections", frame_rate_hz=10.0, encoding="jpeg", faults=(),
                 start_s=0.0, duration_s=None, ap_port=None, during=None, world="nominal"):
    """Fly one approach (or segment): the emulated autopilot (to ap_port, default the daemon's)
    and camera start, build their truth, and are released together on one simulated clock;
    during() is called every 0.1 s while they fly. Returns (autopilot exit code, camera exit code,
    autopilot report, camera report); a report is None when its process wrote none."""
    work = pathlib.Path(tempfile.mkdtemp(prefix="approach-", dir=folder))
    start_file = work / "start"
    common = ["--profile", profile, "--scenario", scenario, "--seed", str(seed), "--speed", str(speed),
              "--start-file", str(start_file), "--start-s", repr(float(start_s)), "--world", world]
    if duration_s is not None:
        common += ["--duration-s", repr(float(duration_s))]
    for f in faults:
        common += ["--fault", str(f)]
    ap_report, cam_report = work / "autopilot.json", work / "camera.json"
    if camera == "images":
        cam_args = ["--images", f"127.0.0.1:{ports.cam}", "--frame-rate-hz", str(frame_rate_hz),
                    "--encoding", encoding]
    else:
        cam_args = ["--detections", f"127.0.0.1:{ports.det}", "--frame-rate-hz", str(frame_rate_hz)]
    # the renderer stands in for a separate camera: on a shared machine it yields to the
    # autopilot's clock and the daemon
    nice = ["nice", "-n", "10"] if camera == "images" and shutil.which("nice") else []
    cam = subprocess.Popen([*nice, sys.executable, "-m", "sitl", "camera", *cam_args, "--report",
                            str(cam_report), *common], env=env)
    autopilot = subprocess.Popen([sys.executable, "-m", "sitl", "autopilot", "--companion",
                                  f"127.0.0.1:{ap_port or ports.mav}", "--vehicle", vehicle, "--imu", imu,
                                  "--gnss-lost-s", str(gnss_lost_s), "--report", str(ap_report), *common],
                                 env=env)
    release_start(start_file, ("camera", "autopilot"),
                  alive=lambda: autopilot.poll() is None and cam.poll() is None)
    while autopilot.poll() is None or cam.poll() is None:
        if during is not None:
            during()
        time.sleep(0.1)
    return autopilot.wait(), cam.wait(), _read_report(ap_report), _read_report(cam_report)


def run(*, vehicle="plane", profile=None, scenario="consumer-mems", speed=1.0, seed=1, imu="highres",
        gnss_lost_s=5.0, json_out=None, stream=sys.stdout, camera="detections", record_dir=None,
        router=None, faults=(), start_s=0.0, duration_s=None, frame_rate_hz=10.0, encoding="jpeg",
        world="nominal"):
    """Fly one loopback landing (or segment); returns (exit status, result dict). Prints the
    table to stream. faults: :class:`sitl.clock.Fault` or their text; gnss_lost_s and the
    faults' times count from the segment's start. world: "nominal" (today's: the daemon told
    the scenario's IMU) or "random" (:mod:`sitl.world` of seed: its trajectory, IMU, GNSS loss,
    camera and layout; the daemon gets the shipped defaults but for what a user configures, the
    scenario and gnss_lost_s unused)."""
    profile = profile or ("fixed-wing" if vehicle == "plane" else "paper")
    faults = [str(f) for f in faults]
    with tempfile.TemporaryDirectory(prefix="companion-sitl-") as folder:
        ports = Ports.free()
        source = f"sitl:127.0.0.1:{ports.cam}" if camera == "images" else None
        if world == "nominal":
            cfg = service_config(folder, ports.mav, ports.det, scenario, camera_source=source,
                                 record_dir=record_dir)
        else:
            w = world_of(world, seed, profile)
            cfg = w.daemon_config(folder, f"udpin:127.0.0.1:{ports.mav}", camera_source=source,
                                  detections=f"udpin:127.0.0.1:{ports.det}", record_dir=record_dir,
                                  log_interval_s=5.0)
            gnss_lost_s = max(w.gnss_lost_s - start_s, 0.0)
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
        wall0 = time.time()
        daemon = start_daemon(cfg, env)
        result = {"vehicle": vehicle, "profile": profile, "scenario": scenario, "speed": speed,
                  "camera_mode": camera, "router": router, "faults": faults, "start_s": start_s,
                  "duration_s": duration_s, "record_dir": str(record_dir) if record_dir else None,
                  "world": world if world == "nominal" else world_of(world, seed, profile).summary()}
        if world != "nominal":
            result["scenario"] = f"{world_of(world, seed, profile).imu_name} (world {world}, seed {seed})"
        if daemon.proc.poll() is not None:  # it did not start: say why, fly nothing
            rc = daemon.stop()
            result.update(daemon_exit_code=rc, daemon_alive_at_end=False, vpe_count=0,
                          daemon_log_tail=daemon.lines[-30:])
            print(f"companion-sitl landing: the daemon exited at start ({rc}):\n"
                  + "".join(daemon.lines[-15:]), file=sys.stderr)
            if json_out:
                write_json(json_out, result)
            return 1, result
        router_proc, ap_port = None, ports.mav
        if router == "mavproxy":
            ap_port = free_port()
            cmd = mavproxy_command(ap_port, ports.mav, folder)
            if cmd is None:
                daemon.stop()
                print("companion-sitl landing: MAVProxy is not installed (pip install -e '.[test]')",
                      file=sys.stderr)
                return 2, result
            router_proc = _Proc(cmd, env, cwd=folder, stream="stdout")
            deadline = time.time() + 20.0
            while time.time() < deadline and not udp_bound(ap_port) and router_proc.proc.poll() is None:
                time.sleep(0.05)
        autopilot_rc, camera_rc, ap_result, cam_result = fly_children(
            folder, ports, vehicle=vehicle, profile=profile, scenario=scenario, seed=seed, env=env,
            speed=speed, imu=imu, gnss_lost_s=gnss_lost_s, camera=camera, frame_rate_hz=frame_rate_hz,
            encoding=encoding, faults=faults, start_s=start_s, duration_s=duration_s, ap_port=ap_port,
            world=world)
        daemon_alive = daemon.proc.poll() is None
        daemon_rc = daemon.stop()
        router_rc = router_proc.stop(timeout=5.0) if router_proc is not None else None
        result.update(ap_result or {})
        result["camera"] = cam_result
    truth = result.pop("vpe_truth", [])
    if record_dir is not None:
        # for companion analyze: the truth of every VPE, at its usec, in its frame
        lines = ["usec,x_m,y_m,z_m"] + [",".join(map(str, row)) for row in truth]
        pathlib.Path(record_dir, "truth.csv").write_text("\n".join(lines) + "\n")
    counters = {}
    for line in daemon.lines:
        if "counters: " in line:
            counters = json.loads(line.split("counters: ", 1)[1])
    result["rejected"] = {k[4:]: v for k, v in counters.items()
                          if k.startswith("fix_") and k != "fix_accepted"}
    result["fixes_accepted"] = counters.get("fix_accepted", 0)
    result["daemon_counters"] = counters
    result["daemon_exit_code"] = daemon_rc
    result["daemon_alive_at_end"] = daemon_alive
    result["daemon_log_tail"] = daemon.lines[-30:]
    result["autopilot_exit_code"] = autopilot_rc
    result["camera_exit_code"] = camera_rc
    result["router_exit_code"] = router_rc
    result["router_log_tail"] = router_proc.lines[-20:] if router_proc is not None else None
    result["wall_s"] = time.time() - wall0
    cam_report = result["camera"] or {}
    result["late_s"] = {"autopilot": result.pop("late_s", None), "camera": cam_report.get("late_s")}
    result["late_at_s"] = {"autopilot": result.pop("late_at_s", None), "camera": cam_report.get("late_at_s")}
    result["late_count"] = {"autopilot": result.pop("late_count", None),
                            "camera": cam_report.get("late_count")}
    ok = (result.get("vpe_count", 0) > 0 and result.get("wrong_positions", 1) == 0 and daemon_alive
          and daemon_rc == 0 and autopilot_rc == 0 and camera_rc == 0)
    print_table(result, stream)
    if not ok:
        tail = "".join(daemon.lines[-15:])
        print(f"companion-sitl landing: FAILED; the daemon's last log lines:\n{tail}", file=sys.stderr)
    if json_out:
        write_json(json_out, result)
    return (0 if ok else 1), result


def _read_report(path):
    """A child's JSON report, or None when it wrote none (it failed: its exit code says so)."""
    try:
        return json.loads(pathlib.Path(path).read_text())
    except (OSError, ValueError):
        return None


def _fmt(value, fmt):
    return "-" if value is None else format(value, fmt)


def print_table(r, stream):
    end = r.get("end_s")
    segment = (f"{r['start_s']:g}-{end:.1f} s of the approach" if end is not None else "")
    cam = r.get("camera") or {}
    cam_line = (f"{cam.get('sent', 0)} sent" + (f", {cam.get('rendered', 0)} rendered (median "
                                                f"{_fmt(cam.get('render_ms_median'), '.0f')} ms), "
                                                f"{cam.get('skipped_slow', 0)} skipped as too slow, "
                                                f"{cam.get('dropped', 0)} dropped"
                                                if r.get("camera_mode") == "images" else ""))
    late = r.get("late_s") or {}
    lines = [f"companion-sitl landing: {r['vehicle']}, {r['profile']} profile, {r['scenario']} IMU, "
             f"speed {r['speed']:g}x, camera {r['camera_mode']}"
             + (f", through {r['router']}" if r.get("router") else ""),
             f"  segment                    {segment}; faults: {', '.join(r.get('faults') or []) or 'none'}",
             *_world_lines(r.get("world")),
             "",
             f"  vision messages received   VPE {r.get('vpe_count', 0)}, VSE {r.get('vse_count', 0)}",
             f"  VPE rate (simulated clock) {_fmt(r.get('vpe_rate_hz'), '.1f')} Hz",
             f"  first VPE at range         {_fmt(r.get('first_vpe_range_m'), '.0f')} m",
             f"  position error, RMS        {_fmt(r.get('pos_err_rms_m'), '.2f')} m "
             "(IMU point, touchdown frame)",
             f"  position error, last VPE before touchdown  {_fmt(r.get('pos_err_touchdown_m'), '.2f')} m",
             f"  attitude error, RMS        {_fmt(r.get('att_err_rms_deg'), '.3f')} deg",
             f"  wrong positions            {r.get('wrong_positions', '-')}",
             f"  attitude > 10 deg off      {r.get('attitude_beyond_10deg', '-')}",
             f"  VPE usec not its state's   {r.get('vpe_usec_off', '-')}",
             f"  fixes accepted / rejected  {r.get('fixes_accepted', 0)} / "
             + (", ".join(f"{k} {v}" for k, v in sorted(r.get("rejected", {}).items())) or "none"),
             f"  camera frames              {cam_line}",
             f"  STATUSTEXT received        {len(r.get('statustext', []))}",
             f"  behind schedule, max       autopilot {_fmt(late.get('autopilot'), '.3f')} s, "
             f"camera {_fmt(late.get('camera'), '.3f')} s (simulated; at "
             f"{_fmt((r.get('late_at_s') or {}).get('autopilot'), '.2f')} / "
             f"{_fmt((r.get('late_at_s') or {}).get('camera'), '.2f')} s; waits > 10 ms late "
             f"{(r.get('late_count') or {}).get('autopilot')} / {(r.get('late_count') or {}).get('camera')})",
             f"  daemon exit code           {r.get('daemon_exit_code')}"]
    worst = max([v for v in late.values() if v is not None], default=0.0)
    if worst > LATE_WARN_S:
        lines.append(f"  WARNING: the machine did not keep up at speed {r['speed']:g}x (up to {worst:.3f} "
                     "simulated s late): rates and timing above are not those of the simulated clock")
    print("\n".join(lines), file=stream)


def _world_lines(world):
    """The table's line about a randomised world (none for the nominal one)."""
    if not isinstance(world, dict):
        return []
    return [f"  world                      random seed {world['seed']}: heading {world['heading_deg']:.0f} deg, "
            f"focal {world['focal_error_pct']:+.2f} %, JPEG {world['effects']['jpeg_quality']}, offset "
            f"{world['time_offset_ms']:+.1f} ms, readout {world['readout_ms']:.0f} ms, "
            f"{world['distractors']} distractors"]


def parse_hostport(text):
    m = re.fullmatch(r"(.+):(\d+)", text)
    if not m:
        raise ValueError(f"expected HOST:PORT, got {text!r}")
    return m.group(1), int(m.group(2))
