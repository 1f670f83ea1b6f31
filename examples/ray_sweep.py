"""A sweep as Ray tasks: the same jobs as on one machine, one Ray task per run.

    python examples/ray_sweep.py [--budget 400] [--address auto]

Needs the ``ray`` extra (``pip install 'rcnmp-opt[ray]'``). Without ``--address`` it starts a
local Ray of two CPUs and stops it at the end.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path

from rcnmp_opt.running.ray_backend import init_ray
from rcnmp_opt.running.sweep import Job, run_sweep

if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--budget", type=int, default=400)
    parser.add_argument("--address", help="a running cluster (default: a local Ray)")
    parser.add_argument("--out", default="runs/ray")
    args = parser.parse_args()
    if importlib.util.find_spec("ray") is None:
        sys.exit("this example needs the ray extra: pip install 'rcnmp-opt[ray]'")
    import ray

    started = init_ray(args.address, **({} if args.address else {"num_cpus": 2}))
    try:
        jobs = [
            Job("rcnmp/BottlePassing2D-v0", algo, seed, args.budget, f"{args.out}/{algo}/{seed}")
            for algo in ("cmaes", "reps")
            for seed in (0, 1)
        ]
        for r in run_sweep(jobs, backend="ray"):
            state = f"best reward {r.best_reward:.3f}" if r.ok else f"failed: {r.error}"
            print(f"{r.job.name}: {state} ({Path(r.job.out)})")
    finally:
        if started:
            ray.shutdown()
