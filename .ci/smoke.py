"""Smoke test with the torch that ``pip install rcnmp-opt`` resolves (run by .ci/run in a venv of
its own): render offscreen, optimize, render again, each scenario in a fresh process.

A CUDA build of torch ships triton, which crashed (SIGSEGV) when loaded after Mesa's OSMesa
(``rcnmp_opt.core.torch_safety``); every scenario must exit 0.

    python .ci/smoke.py            # all scenarios, each in its own process
"""

from __future__ import annotations

import os
import subprocess
import sys

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])


def ur10() -> None:
    import gymnasium as gym
    import numpy as np

    import rcnmp_opt

    env = gym.make("rcnmp/BottlePassingUR10-v0", render_mode="rgb_array")
    _, info = env.reset(seed=0)
    env.step(info["initial_trajectory"])
    assert np.asarray(env.render()).ndim == 3
    opt = rcnmp_opt.RCNMPOptimizer.from_env(env, seed=0, train_steps_first=20, train_steps=20)
    for _ in range(2):
        cands = opt.ask()
        opt.tell(cands, [rcnmp_opt.rollout(env, c.trajectory, seed=0).reward for c in cands])
    env.reset(seed=0)
    env.step(opt.result.best_trajectory)
    assert np.asarray(env.render()).ndim == 3
    env.close()


def reacher() -> None:
    import gymnasium as gym
    import numpy as np

    from rcnmp_opt import RCNMPOptimizer
    from rcnmp_opt.baselines import CNMP, PPO

    env = gym.make("Reacher-v5", render_mode="rgb_array")
    env.reset(seed=0)
    assert np.asarray(env.render()).ndim == 3
    for cls in (RCNMPOptimizer, CNMP, PPO):
        opt = cls(np.zeros((50, 2)), seed=0)
        cands = opt.ask()
        opt.tell(cands, [0.0] * len(cands))
    env.reset(seed=0)
    assert np.asarray(env.render()).ndim == 3
    env.close()


SCENARIOS = {"ur10": ur10, "reacher": reacher}

if __name__ == "__main__":
    if len(sys.argv) > 1:
        SCENARIOS[sys.argv[1]]()
        sys.exit(0)
    import torch

    print(f"torch {torch.__version__}, MUJOCO_GL={os.environ['MUJOCO_GL']}")
    failed = 0
    for name in SCENARIOS:
        code = subprocess.run([sys.executable, __file__, name], timeout=600).returncode
        print(f"{name}: {'ok' if code == 0 else f'FAILED (exit {code})'}")
        failed += code != 0
    sys.exit(1 if failed else 0)
