"""Episodic Gymnasium environments that score whole trajectories (registered as ``rcnmp/...``).

Importing this package registers ``rcnmp/ViaPoints-v0``, ``rcnmp/BottlePassing2D-v0`` and
``rcnmp/BottlePassingUR10-v0`` with string entry points, so nothing heavy (MuJoCo, matplotlib)
is imported until an environment is made. Re-importing (or reloading) registers nothing twice.

>>> import gymnasium as gym
>>> env = gym.make("rcnmp/ViaPoints-v0", n_points=2)
>>> env.action_space.shape
(200, 1)
"""

from __future__ import annotations

import importlib
from typing import Any

import gymnasium as gym

from rcnmp_opt.envs._base import EpisodicTrajectoryEnv
from rcnmp_opt.envs.geometry import (
    bottle_reward,
    bottle_reward_terms,
    discs_hit,
    gap_crossings,
    min_distances,
    path_length,
)

__all__ = [
    "ENV_IDS",
    "BasisAction",
    "BottlePassing2DEnv",
    "BottlePassingUR10Env",
    "EpisodicTrajectoryEnv",
    "ViaPointsEnv",
    "bottle_reward",
    "bottle_reward_terms",
    "discs_hit",
    "gap_crossings",
    "min_distances",
    "path_length",
]

_ENTRY_POINTS = {
    "rcnmp/ViaPoints-v0": "rcnmp_opt.envs.via_points:ViaPointsEnv",
    "rcnmp/BottlePassing2D-v0": "rcnmp_opt.envs.bottle2d:BottlePassing2DEnv",
    "rcnmp/BottlePassingUR10-v0": "rcnmp_opt.envs.ur10:BottlePassingUR10Env",
}
ENV_IDS: tuple[str, ...] = tuple(_ENTRY_POINTS)
"""Every environment id this package registers."""

for _env_id, _entry_point in _ENTRY_POINTS.items():
    if _env_id not in gym.registry:  # re-import or reload: keep the first registration
        # One step is one episode; no TimeLimit wrapper is needed.
        gym.register(id=_env_id, entry_point=_entry_point)

# Public name -> defining module, imported on first access (keeps `import rcnmp_opt` light).
_LAZY = {
    "BasisAction": "rcnmp_opt.envs.basis_action",
    "BottlePassing2DEnv": "rcnmp_opt.envs.bottle2d",
    "BottlePassingUR10Env": "rcnmp_opt.envs.ur10",
    "ViaPointsEnv": "rcnmp_opt.envs.via_points",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
