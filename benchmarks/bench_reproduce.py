"""Wall time of ``companion-sitl reproduce --runs 50`` (table mode) and its speed as a multiple of
real time (simulated seconds of all runs together per wall second). Prints figures; asserts
nothing. Target (simulator issue): under 60 s on the 2-core machine.

    python benchmarks/bench_reproduce.py [--scenario mems] [--runs 50] [--workers 2]
"""

import argparse
import os
import tempfile
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # two worker processes on two cores

from sitl import reproduce  # noqa: E402


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--scenario", default="mems")
    parser.add_argument("--runs", type=int, default=50)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--profile", default="paper")
    args = parser.parse_args()
    print(f"load average before: {os.getloadavg()[0]:.2f}")
    with tempfile.TemporaryDirectory() as out:
        start = time.perf_counter()
        report = reproduce.run(args.scenario, args.runs, 1, out, profile=args.profile,
                               workers=args.workers, progress=False)
        wall = time.perf_counter() - start
    simulated = args.runs * report["t_s"][-1]
    print(f"reproduce --scenario {args.scenario} --profile {args.profile} --runs {args.runs} "
          f"--workers {args.workers}: wall {wall:.1f} s (Monte Carlo {report['wall_s']:.1f} s, "
          f"report, figures and compare.md the rest)")
    print(f"speed: {simulated:.0f} simulated s in {wall:.1f} wall s = {simulated / wall:.0f}x real time "
          f"(all runs together); {wall / args.runs * args.workers:.2f} s of one core per run")
    print(f"target: under 60 s -> {'met' if wall < 60.0 else 'NOT met'}")


if __name__ == "__main__":
    main()
