"""``companion-sitl campaign --runs 50 --world random``: the Monte Carlo of landings over the
randomised world (issue 19's "done when" is judged on it), with the time per run. Prints the
campaign's table and the figures against the issue's targets; asserts nothing.

    python benchmarks/bench_campaign.py [--runs 50] [--seed 1] [--workers 2] [--profile P] [--json OUT]

Each run flies one landing in process (sitl/campaign.py): ~25-35 s of one core for a fixed-wing
approach (45 s, 454 frames), ~60-70 s for the paper's (100 s, 1000 frames), most of it rendering
the textured frames (~30 ms each) and the detector (~8 ms median).
"""

import argparse
import os
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # two worker processes on two cores

from sitl import campaign  # noqa: E402


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--runs", type=int, default=50)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--profile", default=None, choices=(None, "paper", "fixed-wing"))
    parser.add_argument("--world", default="random", choices=("random", "nominal"))
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    print(f"load average before: {os.getloadavg()[0]:.2f}")
    start = time.perf_counter()
    out = campaign.run(args.runs, args.seed, world=args.world, profile=args.profile, workers=args.workers,
                       json_out=args.json, stream=sys.stdout)
    wall = time.perf_counter() - start
    flown = [r for r in out["per_run"] if "error" not in r]
    simulated = sum(r["t_td_s"] for r in flown)
    run_wall = [r["wall_s"] for r in flown] or [0.0]
    print(f"\nwall {wall:.1f} s for {args.runs} runs on {args.workers} workers: {wall / args.runs:.1f} s a run, "
          f"one run {min(run_wall):.1f}-{max(run_wall):.1f} s of a core (median {out['run_wall_s_median'] or 0.0:.1f}); "
          f"{simulated:.0f} simulated s, {simulated / wall:.1f}x real time; load average after "
          f"{os.getloadavg()[0]:.2f}; {out['failed_runs']} runs failed")
    targets = (("availability median >= 0.95", (out["availability_median"] or 0.0) >= 0.95),
               ("position RMS median <= 1 m", out["pos_err_rms_m_median"] is not None
                and out["pos_err_rms_m_median"] <= 1.0),
               ("0 wrong positions", out["wrong_positions"] == 0),
               ("no run stopped for good in view", out["stopped_runs"] == 0))
    for what, ok in targets:
        print(f"target {what}: {'met' if ok else 'NOT met'}")


if __name__ == "__main__":
    main()
