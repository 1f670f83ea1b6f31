"""Environment throughput: batched Bottle2D scoring, UR10 episodes, and the UR10 scene's bare
physics rate, so that the controller's overhead shows as a ratio.

    .venv/bin/python benchmarks/bench_envs.py [--population 2000] [--episodes 40]

Pin to one core for the UR10 figures as the target is stated: ``taskset -c 0 ...``.
Targets (docs/benchmarks.md): Bottle2D 2,000 rollouts/s or more; UR10 20 episodes/s or more on
one core.
"""

from __future__ import annotations

import argparse
import os
import time

import gymnasium as gym
import mujoco
import numpy as np

import rcnmp_opt  # noqa: F401  (registers the environments)
from rcnmp_opt.rcnmp.operators import smooth_noise


def _best_of(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def bench_bottle2d(population: int, repeats: int) -> float:
    env = gym.make("rcnmp/BottlePassing2D-v0").unwrapped
    _, info = env.reset(seed=0)
    rng = np.random.default_rng(0)
    refs = info["initial_trajectory"] + smooth_noise(rng, population, env.horizon, 2, 0.1)
    seconds = _best_of(lambda: env.score(refs), repeats)
    return population / seconds


def bench_ur10(episodes: int) -> tuple[float, float, int]:
    env = gym.make("rcnmp/BottlePassingUR10-v0").unwrapped
    _, info = env.reset(seed=0)
    rng = np.random.default_rng(0)
    refs = info["initial_trajectory"] + smooth_noise(rng, episodes, env.horizon, 2, 0.1)

    def run() -> None:
        for ref in refs:
            env.reset(seed=0)
            env.step(ref)

    eps = episodes / _best_of(run, 3)
    # The same scene's bare physics: the arm holding its start pose, bottles standing.
    env.reset(seed=0)
    model, data = env.model, env.data
    n = 5000
    steps = n / _best_of(lambda: mujoco.mj_step(model, data, n), 5)
    physics_steps = env.frame_skip * (env.horizon - 1) + round(env.settle_time / env.timestep)
    return eps, steps, physics_steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--population", type=int, default=2000)
    parser.add_argument("--episodes", type=int, default=40)
    args = parser.parse_args()
    cores = len(os.sched_getaffinity(0))
    print(f"cores available to this process: {cores}")
    r2d = bench_bottle2d(args.population, 5)
    print(
        f"Bottle2D batched scoring, population {args.population}: {r2d:,.0f} rollouts/s "
        f"(target 2,000: {'met' if r2d >= 2000 else 'MISSED'})"
    )
    eps, steps, per_episode = bench_ur10(args.episodes)
    print(
        f"UR10 episodes (reset + step of a mutated straight line, {args.episodes} episodes): "
        f"{eps:.1f} episodes/s (target 20: {'met' if eps >= 20 else 'MISSED'})"
    )
    print(
        f"UR10 scene bare mj_step: {steps:,.0f} steps/s; an episode is {per_episode} steps, "
        f"so physics alone allows {steps / per_episode:.1f} episodes/s"
    )
    print(
        f"controller + IK + scoring overhead: episode time / bare physics time = "
        f"{(steps / per_episode) / eps:.2f}x"
    )


if __name__ == "__main__":
    main()
