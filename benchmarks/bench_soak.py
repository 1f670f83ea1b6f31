"""Memory soak: RC-NMP for 1,000 short generations on a cheap objective.

Prints the process's peak resident memory after 100 and after 1,000 generations; with a bounded
replay buffer and no growing histories the two stay within 10 % of each other (the target in
docs/benchmarks.md).

    .venv/bin/python benchmarks/bench_soak.py [--generations 1000] [--algo rcnmp]
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np

from rcnmp_opt import RCNMPOptimizer
from rcnmp_opt.baselines import CMAES, REPS

T, D = 50, 2
TARGET = 0.2 * np.sin(np.linspace(0, 2 * np.pi, T))[:, None] * np.ones(D)


def _peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def _make(algo: str):
    start = np.zeros((T, D))
    if algo == "rcnmp":
        return RCNMPOptimizer(
            start,
            seed=0,
            population_size=10,
            train_steps=5,
            train_steps_first=5,
            replay_keep_last=10_000,  # keep everything: the capacity bound is what is soaked
            replay_keep_random=None,
            replay_capacity=200,
        )
    return {"cmaes": CMAES, "reps": REPS}[algo](start, seed=0, population_size=10)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--generations", type=int, default=1000)
    parser.add_argument("--algo", choices=["rcnmp", "cmaes", "reps"], default="rcnmp")
    args = parser.parse_args()
    opt = _make(args.algo)
    marks: dict[int, float] = {}
    start = time.perf_counter()
    for g in range(1, args.generations + 1):
        cands = opt.ask()
        opt.tell(cands, [-float(np.abs(c.trajectory - TARGET).mean()) for c in cands])
        if g in (100, args.generations):
            marks[g] = _peak_mib()
    wall = time.perf_counter() - start
    first, last = marks[100], marks[args.generations]
    growth = (last - first) / first
    print(
        f"{args.algo}: {args.generations} generations in {wall:.1f} s; "
        f"best reward {opt.result.best_reward:.4f}"
    )
    print(
        f"peak RSS after 100 generations: {first:.1f} MiB; after {args.generations}: "
        f"{last:.1f} MiB; growth {growth:+.1%} (target within 10 %: "
        f"{'met' if abs(growth) <= 0.10 else 'MISSED'})"
    )
    if hasattr(opt, "buffer"):
        print(
            f"replay buffer size at the end: {len(opt.buffer)} (capacity "
            f"{opt.config.get('replay_capacity')})"
        )


if __name__ == "__main__":
    main()
