"""Replay speed: simulated seconds per wall second of ``companion replay`` on a recorded session.

Records a session the way a user does (``companion run`` with ``recording.dir``, fed in real time
over loopback UDP by the scripted approach of ``tests/scripted.py``: 200 Hz HIGHRES_IMU, 10 Hz
detections), then replays it ``--runs`` times in this process and prints the median: the whole
replay (config and calibration load included) and the calls alone, each as a multiple of real
time, with ``--check``'s verdict. Run from the repo root::

    python benchmarks/bench_replay.py [--seconds 100] [--runs 3] [--session DIR | --sitl VEHICLE]

``--session DIR`` replays a session recorded before instead (``companion-sitl landing --record
DIR``'s, say) and records nothing; ``--sitl copter`` records the copter's SITL landing (the paper
profile: 100 s of approach, the daemon, the emulated ArduCopter and the camera as processes)
and replays that; ``--sitl plane``, the 45 s fixed-wing one.

Prints figures; asserts nothing. (The recording takes ``--seconds`` of wall time.)
"""

import argparse
import logging
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from companion import config  # noqa: E402
from companion.logs import recording, replay  # noqa: E402
from sitl.landing import free_port  # noqa: E402
from tests.scripted import LoopbackAutopilot, approach_events, loopback_config  # noqa: E402


def record(folder, seconds):
    mav_port, det_port = free_port(), free_port()
    cfg = loopback_config(folder, f"udpin:127.0.0.1:{mav_port}", det_port,
                          "service: {state_dir: state, log_interval_s: 10.0, status_socket: status.sock}\n"
                          "recording: {dir: rec}")
    proc = subprocess.Popen([sys.executable, "-m", "companion", "run", "--config", str(cfg)],
                            stderr=subprocess.DEVNULL)
    link = LoopbackAutopilot(mav_port, det_port)
    settings = config.load_service(cfg).settings
    time.sleep(1.0)
    link.fly(approach_events(np.random.default_rng(1), settings.camera, settings.mount, settings.landmark_map,
                             duration_s=seconds))
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=20)
    link.close()
    return recording.session_folder(Path(folder) / "rec")


def record_sitl(folder, vehicle):
    subprocess.run([sys.executable, "-m", "sitl", "landing", "--vehicle", vehicle, "--record", str(folder)],
                   check=True, stdout=subprocess.DEVNULL)
    return recording.session_folder(folder)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=100.0, help="length of the recorded session")
    ap.add_argument("--runs", type=int, default=3)
    source = ap.add_mutually_exclusive_group()
    source.add_argument("--session", type=Path, help="a recorded session (or a recording folder) to replay")
    source.add_argument("--sitl", choices=("plane", "copter"), help="record this vehicle's SITL landing")
    args = ap.parse_args()
    logging.disable(logging.WARNING)  # the replayed session's own warnings (output stopped, ...)
    with tempfile.TemporaryDirectory() as folder:
        if args.session is not None:
            session = recording.session_folder(args.session)
        elif args.sitl is not None:
            print(f"recording the {args.sitl}'s SITL landing (real time)...", flush=True)
            session = record_sitl(Path(folder) / "rec", args.sitl)
        else:
            print(f"recording a {args.seconds:g} s session (real time)...", flush=True)
            session = record(Path(folder), args.seconds)
        whole, setup, span = [], [], None
        for _ in range(args.runs):
            t0 = time.perf_counter()
            header, _, _ = replay.read_core(session)
            replay.session_service(session, header)  # the config and calibration (a child process)
            t1 = time.perf_counter()
            result = replay.replay(session)
            t2 = time.perf_counter()
            span = replay.span_s(result)
            setup.append(t1 - t0)
            whole.append(t2 - t1)
        recorded = replay.nav_messages(replay.recorded_packets(session))
        compared, differing, _ = replay.compare(recorded, replay.nav_messages(result.outputs))
        size_mb = sum(p.stat().st_size for p in session.iterdir() if p.is_file()) / 1e6
        print(f"session: {span:.1f} s, {result.calls} calls, {size_mb:.1f} MB on disk")
        t_whole, t_setup = np.median(whole), np.median(setup)
        print(f"replay, median of {args.runs}: {t_whole:.2f} s = {span / t_whole:.0f}x real time; of it, "
              f"reading and loading the config {t_setup:.2f} s; the calls alone "
              f"{span / (t_whole - t_setup):.0f}x")
        print(f"--check: {compared} navigation outputs compared, {differing} differ")


if __name__ == "__main__":
    main()
