"""Record the first three generations' candidates of every preset and baseline (golden data).

Run once on the code before a refactor that must not change behaviour (it was run on commit
9d0c94b, before the architecture rework); ``tests/test_golden.py`` then asserts that the code
proposes the same candidates. Run again only when a default changes on purpose (RC-NMP+'s
population of 20 and early-stopped training, later its 5 noise knots and log-step 2, then its
elite-scaled noise knots, then its local search around the elite's weighted mean from the
start: only the ``rcnmp-default`` case changed each time). Each case: an
optimizer made with ``from_env`` on a registered task with a fixed seed, three ask/tell
generations with the task's own rewards.
Stored per case and generation: the SHA-256 of the candidates' float64 bytes (bit-identity) and
every 10th time point of every candidate (to show how far apart they are when the hash differs);
and the recording machine (:func:`machine`): bit-identity holds only on the same CPU and
libraries, since another CPU sums floats in another order and a trained network amplifies that
(re-recorded on 2026-12-17 on an AMD EPYC, where the data of an earlier machine differed by up to
1e-13 for the numpy methods and up to 0.09 after a training).

    .venv/bin/python tests/golden/record.py     # writes tests/golden/candidates.npz
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import rcnmp_opt  # noqa: F401  (registers the rcnmp/... ids)
from rcnmp_opt.running.sweep import machine_id

GENERATIONS = 3
SEED = 3
STRIDE = 10
BOTTLE, VIA = "rcnmp/BottlePassing2D-v0", "rcnmp/ViaPoints-v0"


def cases() -> dict[str, tuple[str, str, dict[str, Any], dict[str, Any]]]:
    """name -> (env id, algorithm, env kwargs, optimizer keyword arguments)."""
    return {
        "rcnmp-default": (BOTTLE, "rcnmp", {}, {"preset": "bottle"}),
        "rcnmp-paper": (BOTTLE, "rcnmp", {}, {"preset": "paper"}),
        "rcnmp-via_points": (VIA, "rcnmp", {"n_points": 3}, {"preset": "via_points"}),
        "rcnmp-via_points_paper": (VIA, "rcnmp", {"n_points": 3}, {"preset": "via_points_paper"}),
        "reps": (BOTTLE, "reps", {}, {}),
        "dreps": (BOTTLE, "dreps", {}, {}),
        "cmaes": (BOTTLE, "cmaes", {}, {}),
        "cnmp": (BOTTLE, "cnmp", {}, {}),
        "acnmp": (BOTTLE, "acnmp", {}, {}),
        "ppo": (BOTTLE, "ppo", {}, {}),
    }


def make(env: Any, algo: str, kwargs: dict[str, Any]) -> Any:
    """The optimizer of one case; the preset is chosen the way the current code offers it."""
    from rcnmp_opt.algorithms import get_algorithm

    cls = get_algorithm(algo)
    kwargs = dict(kwargs)
    preset = kwargs.pop("preset", None)
    if preset is None:
        return cls.from_env(env, seed=SEED, **kwargs)
    try:  # the reworked API: presets chosen explicitly
        return cls.from_env(env, seed=SEED, preset=preset, **kwargs)
    except TypeError:  # the code the data was recorded on: a config object
        from rcnmp_opt import RCNMPConfig

        return cls.from_env(env, seed=SEED, config=getattr(RCNMPConfig, preset)(), **kwargs)


def generations(env_id: str, algo: str, env_kwargs: dict[str, Any], kw: dict[str, Any]):
    """The candidates (n, T, d) of each of the first ``GENERATIONS`` generations."""
    env = gym.make(env_id, **env_kwargs)
    try:
        opt = make(env, algo, kw)
        out = []
        for _ in range(GENERATIONS):
            cands = opt.ask()
            trajs = np.stack([c.trajectory for c in cands])
            rewards = []
            for t in trajs:
                env.reset(seed=SEED)
                rewards.append(env.step(t)[1])
            opt.tell(cands, rewards)
            out.append(trajs)
        return out
    finally:
        env.close()


def machine() -> str:
    """What decides the candidates' last bits: the CPU model and features, numpy and torch
    (:func:`rcnmp_opt.running.sweep.machine_id`, which a sweep's ``job.json`` records too)."""
    return machine_id()


def digest(trajs: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(trajs, dtype=np.float64).tobytes()).hexdigest()


def main() -> int:
    arrays: dict[str, np.ndarray] = {"machine": np.array(machine())}
    for name, case in cases().items():
        for g, trajs in enumerate(generations(*case)):
            arrays[f"{name}/{g}/sha256"] = np.array(digest(trajs))
            arrays[f"{name}/{g}/sub"] = trajs[:, ::STRIDE]
        print(f"{name}: {len(trajs)} candidates x {GENERATIONS} generations", flush=True)
    path = Path(__file__).with_name("candidates.npz")
    np.savez_compressed(path, **arrays)
    print(f"wrote {path} ({path.stat().st_size} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
