"""Which first-population noise scale makes the best variants? (the measurement behind
``first-scale.patch``; docs/method.md, "Four prototypes, not kept").

For each instance (reset seed) of a task family, 20 noisy variants of the initial trajectory at
each of 7 scales, 0.15 times 2 ** (-1.5 .. 1.5) (4 noise knots, as the defaults' first
population), are scored; it prints the best reward per scale and the scales of the 5 best variants
over all 140, then the mean over the instances of their log2 ratio to 0.15 (positive: the best
variants came from wider noise).

    .venv/bin/python benchmarks/results/candidates/prototypes/first_scale_signal.py \\
        rcnmp/ArmViaPoints-v0 100,101,102,200,201,202
"""

from __future__ import annotations

import sys

import gymnasium as gym
import numpy as np

import rcnmp_opt  # noqa: F401  (registers the environments)
from rcnmp_opt import RCNMPOptimizer, rollout

SCALES = 0.15 * 2.0 ** np.linspace(-1.5, 1.5, 7)
PER_SCALE = 20


def _score(env: gym.Env, trajectories: np.ndarray, seed: int) -> np.ndarray:
    task = env.unwrapped
    if hasattr(task, "score"):  # the package's own tasks score a population at once
        return np.asarray(task.score(trajectories)[0])
    return np.array([rollout(env, x, seed=seed).reward for x in trajectories])


def main() -> None:
    env_id, seeds = sys.argv[1], [int(s) for s in sys.argv[2].split(",")]
    ratios = []
    for seed in seeds:
        env = gym.make(env_id)
        opt = RCNMPOptimizer.from_env(env, seed=seed)
        init, knots = opt.initial_trajectories[0], opt.config.mutation.initial_knots
        rewards = np.array(
            [
                _score(env, np.clip(init + opt.noise(PER_SCALE, s, knots), opt.low, opt.high), seed)
                for s in SCALES
            ]
        )  # (scales, variants)
        top = np.argsort(rewards.ravel())[-5:] // PER_SCALE
        ratios.append(np.mean(np.log2(SCALES[top] / 0.15)))
        best = np.round(rewards.max(axis=1), 3).tolist()
        print(f"seed {seed}: best per scale {best}, scales of the 5 best {sorted(top.tolist())}")
    print(f"{env_id}: scales {np.round(SCALES, 3).tolist()}")
    print(f"mean log2(scale / 0.15) of the 5 best variants: {np.mean(ratios):+.2f}")


if __name__ == "__main__":
    main()
