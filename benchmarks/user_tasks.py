"""RC-NMP+ against CMA-ES on tasks in a user's own units, with each one's defaults.

Tasks the package was not designed on:

- ``arm``: ``ViaArm3-v0`` from ``examples/mytasks.py``, joint angles of a 3-link planar arm in
  radians (action box [-pi, pi], 100 x 3), reward minus the hand's distance (m) to two via points;
- ``reacher``: Gymnasium's ``Reacher-v5`` wrapped by :class:`rcnmp_opt.envs.OpenLoop` as a
  50-step open-loop torque trajectory (N m, box [-1, 1]), reward the episode's return;
- ``pendulum``, ``cheetah``, ``swimmer``, ``mountain_car`` (``--tasks``, not run by default):
  Gymnasium's ``Pendulum-v1`` (100 x 1, N m, box [-2, 2]), ``HalfCheetah-v5`` (100 x 6, box
  [-1, 1]), ``Swimmer-v5`` (100 x 2, box [-1, 1]) and ``MountainCarContinuous-v0`` (200 x 1, box
  [-1, 1]) as open-loop control sequences in the same way, judged on no tuning split at all.

Every run of a task scores its rollouts on one instance, the inner environment reset with seed 0.

Each method runs ``--budget`` rollouts per seed from ``from_env(env, seed=s)`` with the defaults,
and the RC-NMP variants of :data:`VARIANTS` change only what they name (``docs/method.md``,
"Scale-free settings"). Prints one line per run and a table: mean best reward over the seeds
(higher is better), its standard error and seconds per run.

    .venv/bin/python benchmarks/user_tasks.py                       # both tasks, 3 seeds
    .venv/bin/python benchmarks/user_tasks.py --tasks arm --methods cmaes,rcnmp-range --seeds 5
    .venv/bin/python benchmarks/user_tasks.py --tasks pendulum,cheetah,swimmer,mountain_car \
        --methods cmaes,rcnmp --seeds 5
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym
from _common import box_extent, command_line, machine_line, standard_error

from rcnmp_opt import RCNMPOptimizer, rollout
from rcnmp_opt.baselines import CMAES
from rcnmp_opt.envs import OpenLoop

RANGE = {  # noise in fractions of the action range
    "units": "action_range",
    "mutation_sigma": 0.05,
    "initial_noise": 0.075,
    "mutation_min": 0.005,
    "normalize_floor": 0.005,
}
NO_LOCAL = {"refine_fraction": 0.0}  # the defaults before the credited local search (12/2026)
SIX_KNOTS = {**NO_LOCAL, "initial_knots": 6}  # the defaults before the smoother first population
FIXED_LOCAL = {  # a fixed share of the best plus noise from the start
    "refine_fraction": 0.25,
    "refine_search": "one_fifth",
    "refine_start": "now",
    "refine_share": "fixed",
}
BEST_LOCAL = {"refine_search": "one_fifth", "refine_start": "success"}  # before the elite's mean
ISOTROPIC = {**SIX_KNOTS, "mutation_shape": "isotropic"}  # before the elite-scaled knots
EIGHT_KNOTS = {**ISOTROPIC, "mutation_knots": 8, "mutation_adaptation_rate": 1.0}  # before 5, 2
SLOW = {**EIGHT_KNOTS, "mutation_adaptation_rate": 0.5, "elite_latent_adaptation": "fixed"}
VARIANTS: dict[str, dict[str, Any]] = {
    "rcnmp": {},
    "rcnmp-best-local": BEST_LOCAL,  # the defaults before the elite's weighted mean (12/2026)
    "rcnmp-no-local": NO_LOCAL,  # the defaults before the credited local search (12/2026)
    "rcnmp-six-knots": SIX_KNOTS,  # the defaults before 4 first knots (12/2026)
    "rcnmp-isotropic": ISOTROPIC,  # the defaults before the elite-scaled knots (12/2026)
    "rcnmp-eight-knots": EIGHT_KNOTS,  # the defaults before 5 knots and log-step 2 (12/2026)
    "rcnmp-slow": SLOW,  # the defaults before the faster step size (12/2026)
    "rcnmp-previous": {**SLOW, "population_size": 40, "train_stop_tolerance": None},  # before
    "rcnmp-grow": {"mutation_max": 0.4},
    "rcnmp-range": RANGE,
    "rcnmp-refine": FIXED_LOCAL,  # a fixed local share from the start
    "rcnmp-range-refine": {**RANGE, **FIXED_LOCAL},
    "rcnmp-cma": {**FIXED_LOCAL, "refine_search": "cma"},
    "rcnmp-range-cma": {**RANGE, **FIXED_LOCAL, "refine_search": "cma"},
    "rcnmp-shape-elite": {"mutation_shape": "elite"},
    "rcnmp-shape-learned": {"mutation_shape": "learned", "mutation_shape_weight": 0.2},
}


BUDGET = 400
"""Rollouts of a run (``--budget``)."""


def action_range(task: str) -> float:
    """The median extent of the task's action box over its dimensions (as
    ``protocol.action_range``): what relative settings multiply."""
    register_my_tasks()
    env = TASKS[task]()
    try:
        return box_extent(env.action_space)
    finally:
        env.close()


def register_my_tasks() -> None:
    """Register ``ViaArm3-v0`` of ``examples/mytasks.py`` (once)."""
    if "ViaArm3-v0" in gym.registry:
        return
    path = Path(__file__).resolve().parents[1] / "examples" / "mytasks.py"
    spec = importlib.util.spec_from_file_location("mytasks", path)
    assert spec is not None and spec.loader is not None
    spec.loader.exec_module(importlib.util.module_from_spec(spec))  # registers ViaArm3-v0


TASKS: dict[str, Callable[[], gym.Env]] = {
    "arm": lambda: gym.make("ViaArm3-v0"),
    "reacher": lambda: OpenLoop("Reacher-v5", 50),
    "pendulum": lambda: OpenLoop("Pendulum-v1", 100),
    "cheetah": lambda: OpenLoop("HalfCheetah-v5", 100),
    "swimmer": lambda: OpenLoop("Swimmer-v5", 100),
    "mountain_car": lambda: OpenLoop("MountainCarContinuous-v0", 200),
}
"""Task name -> a new environment of it (``--tasks``; the default runs the first two)."""


def run(
    task: str, method: str, seed: int, budget: int, settings: Mapping[str, Any] | None = None
) -> tuple[float, float]:
    """Best reward and seconds of one run (``settings``: RC-NMP+'s, instead of the method's
    :data:`VARIANTS` entry)."""
    env = TASKS[task]()
    start = time.perf_counter()
    if method == "cmaes":
        opt: Any = CMAES.from_env(env, seed=seed, max_evaluations=budget)
    else:
        given = VARIANTS[method] if settings is None else settings
        opt = RCNMPOptimizer.from_env(env, seed=seed, max_evaluations=budget, **given)
    while not opt.stop():
        cands = opt.ask()
        opt.tell(cands, [rollout(env, c.trajectory, seed=0).reward for c in cands])
    env.close()
    return float(opt.result.best_reward), time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default="arm,reacher", help=f"of {', '.join(TASKS)}")
    methods = ",".join(["cmaes", *VARIANTS])
    parser.add_argument("--methods", default=methods, help=f"of {methods}")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--budget", type=int, default=BUDGET, help="rollouts per run")
    args = parser.parse_args()
    tasks, names = args.tasks.split(","), args.methods.split(",")
    for given, known, what in ((tasks, TASKS, "task"), (names, ["cmaes", *VARIANTS], "method")):
        unknown = [x for x in given if x not in known]
        if unknown:
            parser.error(f"unknown {what} {unknown}; expected some of {', '.join(known)}")
    register_my_tasks()
    print(command_line())
    print(machine_line())
    rows = []
    for task in tasks:
        for method in names:
            bests, seconds = [], []
            for seed in range(args.seeds):
                best, sec = run(task, method, seed, args.budget)
                print(f"{task} {method} seed {seed}: best {best:.4f} ({sec:.1f} s)", flush=True)
                bests.append(best)
                seconds.append(sec)
            rows.append((task, method, bests, statistics.mean(seconds)))
    print(f"\n| task | method | mean best of {args.seeds} seeds | s.e. | s / run |")
    print("|---|---|---|---|---|")
    for task, method, bests, sec in rows:
        se = standard_error(bests)
        print(f"| {task} | {method} | {statistics.mean(bests):.3f} | {se:.3f} | {sec:.1f} |")


if __name__ == "__main__":
    main()
