"""Episodic Gymnasium environments that score whole trajectories (registered as ``rcnmp/...``).

Importing this package registers, with string entry points, the paper's tasks
``rcnmp/ViaPoints-v0``, ``rcnmp/BottlePassing2D-v0`` and ``rcnmp/BottlePassingUR10-v0``, the
tasks beyond the paper ``rcnmp/ArmViaPoints-v0`` and ``rcnmp/BottleSlalom2D-v0``, and two
:class:`OpenLoop` tasks (a step-based environment driven by a whole control sequence):
``rcnmp/OpenLoopPusher-v0`` (Gymnasium's ``Pusher-v5``) and ``rcnmp/OpenLoopPointMaze-v0``
(gymnasium-robotics' ``PointMaze_UMazeDense-v3``). Nothing heavy (MuJoCo, gymnasium-robotics,
matplotlib) is imported until an environment is made. Re-importing (or reloading) registers
nothing twice.

>>> import gymnasium as gym
>>> env = gym.make("rcnmp/ViaPoints-v0", n_points=2)
>>> env.action_space.shape
(200, 1)
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from rcnmp_opt.core.lazy import lazy_names
from rcnmp_opt.envs._base import EpisodicTrajectoryEnv
from rcnmp_opt.envs.geometry import (
    bottle_reward,
    bottle_reward_terms,
    discs_hit,
    gap_crossings,
    gate_crossings,
    min_distances,
    path_length,
)

__all__ = [
    "ENV_IDS",
    "ArmViaPointsEnv",
    "BasisAction",
    "BottlePassing2DEnv",
    "BottlePassingUR10Env",
    "BottleSlalom2DEnv",
    "EpisodicTrajectoryEnv",
    "OpenLoop",
    "ViaPointsEnv",
    "bottle_reward",
    "bottle_reward_terms",
    "discs_hit",
    "gap_crossings",
    "gate_crossings",
    "min_distances",
    "path_length",
]

_ENTRY_POINTS = {
    "rcnmp/ViaPoints-v0": "rcnmp_opt.envs.via_points:ViaPointsEnv",
    "rcnmp/BottlePassing2D-v0": "rcnmp_opt.envs.bottle2d:BottlePassing2DEnv",
    "rcnmp/BottlePassingUR10-v0": "rcnmp_opt.envs.ur10:BottlePassingUR10Env",
    "rcnmp/ArmViaPoints-v0": "rcnmp_opt.envs.arm_via_points:ArmViaPointsEnv",
    "rcnmp/BottleSlalom2D-v0": "rcnmp_opt.envs.bottle_slalom:BottleSlalom2DEnv",
    "rcnmp/OpenLoopPusher-v0": "rcnmp_opt.envs.open_loop:OpenLoop",
    "rcnmp/OpenLoopPointMaze-v0": "rcnmp_opt.envs.open_loop:OpenLoop",
}
_KWARGS: dict[str, dict[str, Any]] = {
    # Pusher-v5's own time limit is 100 steps; 100 controls are the whole inner episode.
    "rcnmp/OpenLoopPusher-v0": {"env": "Pusher-v5", "horizon": 100},
    # A dense-reward point mass in the U maze (time limit 300); 150 steps cross the maze.
    "rcnmp/OpenLoopPointMaze-v0": {"env": "PointMaze_UMazeDense-v3", "horizon": 150},
}
ENV_IDS: tuple[str, ...] = tuple(_ENTRY_POINTS)
"""Every environment id this package registers."""

for _env_id, _entry_point in _ENTRY_POINTS.items():
    if _env_id not in gym.registry:  # re-import or reload: keep the first registration
        # One step is one episode; no TimeLimit wrapper is needed.
        gym.register(id=_env_id, entry_point=_entry_point, kwargs=_KWARGS.get(_env_id, {}))

# Public name -> defining module, imported on first access (keeps `import rcnmp_opt` light).
_LAZY = {
    "ArmViaPointsEnv": "rcnmp_opt.envs.arm_via_points",
    "BasisAction": "rcnmp_opt.envs.basis_action",
    "BottlePassing2DEnv": "rcnmp_opt.envs.bottle2d",
    "BottlePassingUR10Env": "rcnmp_opt.envs.ur10",
    "BottleSlalom2DEnv": "rcnmp_opt.envs.bottle_slalom",
    "OpenLoop": "rcnmp_opt.envs.open_loop",
    "ViaPointsEnv": "rcnmp_opt.envs.via_points",
}


__getattr__, __dir__ = lazy_names(globals(), _LAZY)
