"""Score one trajectory on an episodic environment."""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

__all__ = ["RolloutResult", "rollout"]


class RolloutResult(NamedTuple):
    """What one episode gave: the reward, whether the task succeeded, and the step's info."""

    reward: float
    success: bool
    info: dict[str, Any]


def rollout(env: Any, trajectory: np.ndarray, *, seed: int | None = None) -> RolloutResult:
    """Reset ``env`` (with ``seed``), execute ``trajectory`` (shape (T, d)) in one step.

    >>> import gymnasium as gym, rcnmp_opt
    >>> env = gym.make("rcnmp/BottlePassing2D-v0")
    >>> _, info = env.reset(seed=0)
    >>> round(rcnmp_opt.rollout(env, info["initial_trajectory"]).reward, 2)
    -8.12
    """
    env.reset(seed=seed)
    _, reward, _, _, info = env.step(np.asarray(trajectory, dtype=np.float64))
    return RolloutResult(float(reward), bool(info.get("success", False)), dict(info))
