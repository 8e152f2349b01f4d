"""Processing speed of ``companion ins --log`` on the largest real log: simulated seconds per wall
second, the median of several runs. Prints figures; asserts nothing.

The largest real log with an IMU that can be integrated is the PX4 bench ULog in
``../shared/data/real-logs`` (4.05 MB, 69 s of sensor_combined at 250 Hz; it has no global
position, so it runs from ``--origin``). Three figures:

- the console script end to end (``companion ins --log ...`` as a user runs it: interpreter start,
  imports, reading, the SINS, NAV.csv, the drift table);
- in-process, reading the log (:func:`companion.logs.readers.read_log`);
- in-process, the free-inertial run writing NAV.csv (:func:`companion.ins.run_log_file`);
- in-process, ``companion analyze`` of the same log: its IMU characterisation (still segments,
  Allan deviation, the biases against the autopilot's attitude, vibration) alone, and the whole
  report with its figures (:func:`companion.logs.analyze.analyze`).

    python benchmarks/bench_logs.py [--log LOG] [--origin LAT,LON,H] [--runs 5]
"""

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from companion import ins
from companion.logs import analyze, readers

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "real-logs"
DEFAULT_LOG = SHARED / "px4_real_auav-x21_bench_pyulog-sample.ulg"


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--log", default=str(DEFAULT_LOG))
    parser.add_argument("--origin", default="47.4,8.5,400",
                        help="for a log without a global position (the default log)")
    parser.add_argument("--runs", type=int, default=5)
    args = parser.parse_args()
    if not os.path.exists(args.log):
        sys.exit(f"bench_logs: {args.log} is absent (../shared/data/real-logs is not here)")
    origin = tuple(float(x) for x in args.origin.split(",")) if args.origin else None
    print(f"load average before: {os.getloadavg()[0]:.2f}")
    exe = Path(sys.executable).parent / "companion"
    cli = [str(exe)] if exe.exists() else [sys.executable, "-m", "companion"]
    walls, reads, runs = [], [], []
    with tempfile.TemporaryDirectory() as out:
        nav = os.path.join(out, "nav.csv")
        for _ in range(args.runs):
            start = time.perf_counter()
            log = readers.read_log(args.log)
            t_read = time.perf_counter()
            result = ins.run_log_file(log, nav, float(log.imu.t[0]), origin=origin)
            t_run = time.perf_counter()
            reads.append(t_read - start)
            runs.append(t_run - t_read)
            extra = ["--origin", args.origin] if args.origin else []
            start = time.perf_counter()
            res = subprocess.run([*cli, "ins", "--log", args.log, "--start", str(log.imu.t[0]),
                                  "--out", nav, *extra], capture_output=True, text=True)
            walls.append(time.perf_counter() - start)
            if res.returncode not in (0, 3):
                sys.exit(f"bench_logs: companion ins failed: {res.stderr}")
    simulated = float(result.t[-1] - result.t[0])
    samples = result.summary.rows_integrated
    med = statistics.median
    print(f"{os.path.basename(args.log)}: {os.path.getsize(args.log)} bytes, {log.format}, "
          f"{samples} IMU samples over {simulated:.1f} s; median of {args.runs} runs")
    print(f"console script end to end: {med(walls):.2f} s wall = {simulated / med(walls):.0f}x "
          f"real time (range {min(walls):.2f}-{max(walls):.2f} s)")
    total = med(reads) + med(runs)
    print(f"in-process: read {med(reads):.3f} s + SINS and NAV.csv {med(runs):.3f} s "
          f"({med(runs) / samples * 1e6:.1f} us per sample) = {simulated / total:.0f}x real time")
    stats, reports = [], []
    with tempfile.TemporaryDirectory() as out:
        for _ in range(args.runs):
            start = time.perf_counter()
            analyze.imu_statistics(log)
            stats.append(time.perf_counter() - start)
            start = time.perf_counter()
            report = analyze.analyze(args.log, out, origin=origin)
            reports.append(time.perf_counter() - start)
    print(f"analyze: IMU characterisation {med(stats):.2f} s; the whole report {med(reports):.2f} s "
          f"({len(report.figures)} figures; verdict {report.verdict})")


if __name__ == "__main__":
    main()
