"""A Gymnasium environment you already have, optimized as one open-loop control sequence.

``OpenLoop`` turns a step-based environment (here MuJoCo's ``Reacher-v5``, torques in N m) into
an episodic one whose action is the whole ``(T, action_dim)`` sequence and whose reward is the
episode's return. RC-NMP+ runs twice, with the default noise (absolute) and with the noise as
fractions of the action range (``units="action_range"``), beside CMA-ES.

python examples/open_loop.py [--budget 400] [--horizon 50]
"""

from __future__ import annotations

import argparse

import rcnmp_opt
from rcnmp_opt.baselines import CMAES
from rcnmp_opt.envs import OpenLoop


def optimize(opt, env) -> float:
    while not opt.stop():
        candidates = opt.ask()
        # The same seed every time: one instance (start state and goal) of the task.
        rewards = [rcnmp_opt.rollout(env, c.trajectory, seed=0).reward for c in candidates]
        opt.tell(candidates, rewards)
    return opt.result.best_reward


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--budget", type=int, default=400, help="rollouts per optimizer")
    parser.add_argument("--horizon", type=int, default=50, help="control steps")
    args = parser.parse_args()
    env = OpenLoop("Reacher-v5", horizon=args.horizon)
    optimizers = {
        "RC-NMP+": rcnmp_opt.RCNMPOptimizer.from_env(env, seed=0, max_evaluations=args.budget),
        "RC-NMP+ in action-range units": rcnmp_opt.RCNMPOptimizer.from_env(
            env, seed=0, max_evaluations=args.budget, units="action_range"
        ),
        "CMA-ES": CMAES.from_env(env, seed=0, max_evaluations=args.budget),
    }
    for name, opt in optimizers.items():
        best = optimize(opt, env)
        print(f"{name:30s} best reward {best:.3f} after {opt.result.evaluations}")
    env.close()
