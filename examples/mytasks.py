"""A task of your own: a 3-link planar arm through two task-space via points.

The action is a joint-angle trajectory ``(T, 3)`` in radians; the reward is minus the distance
(metres) of the hand to each via point at its time, minus a small smoothness penalty. Importing
this module registers it as ``ViaArm3-v0``; the command line names it ``mytasks:ViaArm3-v0``
(run from this folder: the module is imported from the current directory).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

LINKS = np.array([1.0, 0.8, 0.6])  # link lengths, m


class ViaArm3(gym.Env):
    """Joint angles ``(T, 3)`` (rad) of a 3-link planar arm; the hand must pass ``via`` (m) at
    a third and at two thirds of the motion. ``reset`` gives ``initial_trajectory`` (the arm at
    rest, all zeros), as the package's environments do."""

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012

    def __init__(self, horizon: int = 100) -> None:
        self.horizon = horizon
        self.action_space = spaces.Box(-np.pi, np.pi, shape=(horizon, 3), dtype=np.float64)
        self.observation_space = spaces.Box(-3.0, 3.0, shape=(4,), dtype=np.float64)
        self.via = np.array([[0.8, 1.6], [1.6, 0.9]])
        self.times = [horizon // 3, 2 * horizon // 3]

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        return self.via.ravel().copy(), {"initial_trajectory": np.zeros((self.horizon, 3))}

    def step(self, action: np.ndarray):
        q = np.cumsum(np.asarray(action, dtype=np.float64), axis=1)  # absolute link angles
        hand = np.stack([(LINKS * np.cos(q)).sum(1), (LINKS * np.sin(q)).sum(1)], axis=-1)
        distance = np.linalg.norm(hand[self.times] - self.via, axis=1).sum()
        jerk = 0.05 * np.abs(np.diff(action, 2, axis=0)).sum()
        info = {"executed_hand": hand, "distance": distance, "success": bool(distance < 0.05)}
        return self.via.ravel().copy(), float(-distance - jerk), True, False, info


if "ViaArm3-v0" not in gym.registry:
    gym.register("ViaArm3-v0", entry_point=ViaArm3)
