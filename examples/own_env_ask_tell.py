"""Your own task, your own loop: RC-NMP and CMA-ES on the arm of ``mytasks.py`` with ask/tell.

python examples/own_env_ask_tell.py [--budget 400]
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import mytasks  # noqa: F401  (registers ViaArm3-v0)

import rcnmp_opt
from rcnmp_opt.baselines import CMAES


def optimize(opt, env) -> float:
    while not opt.stop():
        candidates = opt.ask()
        # Seed every rollout the same way: a task drawn at reset must stay one task.
        rewards = [rcnmp_opt.rollout(env, c.trajectory, seed=0).reward for c in candidates]
        opt.tell(candidates, rewards)
    return opt.result.best_reward


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--budget", type=int, default=400, help="rollouts per optimizer")
    budget = parser.parse_args().budget
    env = gym.make("ViaArm3-v0")
    for opt in (
        rcnmp_opt.RCNMPOptimizer.from_env(env, seed=0, max_evaluations=budget),
        CMAES.from_env(env, seed=0, max_evaluations=budget),
    ):
        best = optimize(opt, env)
        print(f"{type(opt).__name__:15s} best reward {best:.3f} after {opt.result.evaluations}")
