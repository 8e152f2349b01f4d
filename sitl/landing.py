"""``companion-sitl landing``: the SITL loopback landing, the daemon in the loop.

Starts ``companion run``, the emulated autopilot (:mod:`sitl.autopilot`) and the camera
(:mod:`sitl.camera_stream`, detections mode) as separate processes on loopback UDP, flies the
approach on one simulated clock, stops the daemon, and prints what the autopilot received against
truth. The same truth feeds the autopilot (trajectory + the scenario's IMU errors) and the camera
(trajectory + pixel noise): each process rebuilds it from the same profile, scenario and seed.

Exit status: 0 when vision came, no wrong position was sent and the daemon stopped cleanly; 1
otherwise; 2 for bad arguments.
"""

import json
import math
import os
import pathlib
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

from companion import config
from sitl import scenario as scenarios
from sitl.trajectory import PROFILES, landing_approach

TOUCHDOWN = (math.radians(55.0), math.radians(37.0), 150.0)
DEG_PER_H = math.radians(1.0) / 3600.0


def flight(profile, scenario_name, seed, imu_rate_hz=200.0):
    """(motion, t_td, truth) of the approach; truth = (t, omega_m, f_m, lla, v, C) with the
    scenario's IMU errors drawn from seed."""
    motion, t_td = landing_approach(np.array(TOUCHDOWN), PROFILES[profile])
    sc = scenarios.load_scenario(scenario_name)
    t = np.arange(int(round(t_td * imu_rate_hz)) + 1) / imu_rate_hz
    omega, f = motion.imu_rates(t)
    rng = np.random.default_rng(seed)
    omega_m, f_m = sc.imu.sample_rates(omega, f, 1.0 / imu_rate_hz, sc.imu.draw_biases(rng), rng)
    lla, v, _, C = motion.truth(t)
    return motion, t_td, (t, omega_m, f_m, lla, v, C)


def free_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def service_config(folder, mav_port, det_port, scenario_name):
    """A companion.yaml for the loopback: the filter told the scenario's IMU (the hand-over's
    residual biases), our touchdown point, the shipped camera, mount and landmarks."""
    sc = scenarios.load_scenario(scenario_name)
    g, a = sc.imu.gyro, sc.imu.accel
    mount = config.load_mount()  # the camera stream flies the shipped mount too
    path = pathlib.Path(folder) / "companion.yaml"
    path.write_text(
        f"mavlink: {{connection: 'udpin:127.0.0.1:{mav_port}'}}\n"
        f"camera: {{detections: 'udpin:127.0.0.1:{det_port}', mount: {{rpy_deg: {list(mount.rpy_deg)!r}, "
        f"r_cb_b_m: {[float(c) for c in mount.r_cb_b]!r}}}}}\n"
        f"touchdown: {{lat_deg: 55.0, lon_deg: 37.0, h_m: 150.0}}\n"
        f"imu: {{gyro_noise_dph_rthz: {max(g.noise_psd / DEG_PER_H, 1e-3)!r}, "
        f"gyro_bias_dph: {max(math.hypot(g.bias_sd, g.instability_sd) / DEG_PER_H, 0.1)!r}, "
        f"accel_noise_mps2_rthz: {max(a.noise_psd, 1e-5)!r}, "
        f"accel_bias_mps2: {max(math.hypot(a.bias_sd, a.instability_sd), 1e-3)!r}}}\n"
        "output: {rate_hz: 30, frame: ekf_origin}\n"
        "service: {state_dir: state, log_interval_s: 5.0, status_socket: status.sock}\n")
    return path


def run(*, vehicle="plane", profile=None, scenario="consumer-mems", speed=1.0, seed=1, imu="highres",
        gnss_lost_s=5.0, json_out=None, stream=sys.stdout):
    """Fly one loopback landing; returns (exit status, result dict). Prints the table to stream."""
    profile = profile or ("fixed-wing" if vehicle == "plane" else "paper")
    with tempfile.TemporaryDirectory(prefix="companion-sitl-") as folder:
        mav_port, det_port = free_port(), free_port()
        cfg = service_config(folder, mav_port, det_port, scenario)
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
        daemon = subprocess.Popen([sys.executable, "-m", "companion", "run", "--config", str(cfg)],
                                  stderr=subprocess.PIPE, text=True, env=env)
        log_lines = []
        reader = threading.Thread(target=lambda: log_lines.extend(daemon.stderr), daemon=True)
        reader.start()
        deadline = time.time() + 20.0
        while time.time() < deadline and not any("companion running" in line for line in log_lines):
            if daemon.poll() is not None:
                break
            time.sleep(0.05)
        start = time.time() + 1.0
        common = ["--profile", profile, "--scenario", scenario, "--seed", str(seed), "--speed", str(speed),
                  "--start-at", repr(start)]
        report_path = pathlib.Path(folder) / "autopilot.json"
        camera = subprocess.Popen([sys.executable, "-m", "sitl", "camera", "--detections",
                                   f"127.0.0.1:{det_port}", *common], env=env)
        autopilot = subprocess.Popen([sys.executable, "-m", "sitl", "autopilot", "--companion",
                                      f"127.0.0.1:{mav_port}", "--vehicle", vehicle, "--imu", imu,
                                      "--gnss-lost-s", str(gnss_lost_s), "--report", str(report_path),
                                      *common],
                                     env=env)
        autopilot_rc = autopilot.wait()
        camera.wait()
        daemon_alive = daemon.poll() is None
        if daemon_alive:
            daemon.send_signal(signal.SIGTERM)
        try:
            daemon_rc = daemon.wait(timeout=20)
        except subprocess.TimeoutExpired:
            daemon.kill()
            daemon_rc = daemon.wait()
        reader.join(timeout=5)
        result = json.loads(report_path.read_text()) if report_path.exists() else {}
    counters = {}
    for line in log_lines:
        if "counters: " in line:
            counters = json.loads(line.split("counters: ", 1)[1])
    result["rejected"] = {k[4:]: v for k, v in counters.items()
                          if k.startswith("fix_") and k != "fix_accepted"}
    result["fixes_accepted"] = counters.get("fix_accepted", 0)
    result["daemon_exit_code"] = daemon_rc if daemon_alive else daemon_rc
    result["daemon_alive_at_end"] = daemon_alive
    result["autopilot_exit_code"] = autopilot_rc
    ok = (result.get("vpe_count", 0) > 0 and result.get("wrong_positions", 1) == 0 and daemon_alive
          and daemon_rc == 0 and autopilot_rc == 0)
    print_table(result, vehicle, profile, scenario, speed, stream)
    if not ok:
        tail = "".join(log_lines[-15:])
        print(f"companion-sitl landing: FAILED; the daemon's last log lines:\n{tail}", file=sys.stderr)
    if json_out:
        pathlib.Path(json_out).write_text(json.dumps(result, indent=1) + "\n")
    return (0 if ok else 1), result


def _fmt(value, fmt):
    return "-" if value is None else format(value, fmt)


def print_table(r, vehicle, profile, scenario, speed, stream):
    lines = [f"companion-sitl landing: {vehicle}, {profile} profile, {scenario} IMU, speed {speed:g}x",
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
             f"  fixes accepted / rejected  {r.get('fixes_accepted', 0)} / "
             + (", ".join(f"{k} {v}" for k, v in sorted(r.get("rejected", {}).items())) or "none"),
             f"  daemon exit code           {r.get('daemon_exit_code')}"]
    print("\n".join(lines), file=stream)


def parse_hostport(text):
    m = re.fullmatch(r"(.+):(\d+)", text)
    if not m:
        raise ValueError(f"expected HOST:PORT, got {text!r}")
    return m.group(1), int(m.group(2))
