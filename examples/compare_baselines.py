"""Compare RC-NMP with the baselines on your own task: a sweep of runs, then a summary table.

    python examples/compare_baselines.py [--budget 400] [--seeds 3] [--jobs 2] [--out runs/cmp]

Each run writes its folder under ``--out``; a second call reuses the finished runs. A script
that runs workers (``--jobs`` > 1) must keep its work under ``if __name__ == "__main__":``:
worker processes import this file again.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from rcnmp_opt.running.results import summarize
from rcnmp_opt.running.rundir import load_run
from rcnmp_opt.running.sweep import Job, run_sweep

ALGORITHMS = ("rcnmp", "cmaes", "reps")

if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--budget", type=int, default=400)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", default="runs/cmp")
    args = parser.parse_args()
    jobs = [
        Job("mytasks:ViaArm3-v0", algo, seed, args.budget, str(Path(args.out) / algo / str(seed)))
        for algo in ALGORITHMS
        for seed in range(args.seeds)
    ]
    results = run_sweep(jobs, parallel=args.jobs)
    for r in results:
        if not r.ok:
            print(f"{r.job.name} failed: {r.error}")
    print("algorithm  runs  best reward (mean ± s.e.)")
    for row in summarize([load_run(r.job.out) for r in results if r.ok]):
        mean, se = row.best_reward_mean, row.best_reward_se
        print(f"{row.algorithm:9s} {row.runs:5d}  {mean:.3f} ± {se:.3f}")
