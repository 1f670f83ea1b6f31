"""The replay buffer of RC-NMP: every kept ``(trajectory, reward)`` pair (paper III, step I).

Retention after each generation (paper III; ``docs/method.md``): the last ``keep_last`` entries
already in the buffer stay, then the generation's best ``keep_best`` and ``keep_random`` others
drawn at random are added (all of them when ``keep_random`` is None); the best entry ever seen is
never dropped,
nor, with ``keep_top = k``, the ``k`` best entries of the buffer (an elite archive: not in the
paper, see the ``replay_keep_elite`` setting). The original settings: bottle task
``keep_last=10, keep_best=1, keep_random=2``; via points
``keep_last=15`` and every new trajectory. ``capacity`` bounds the size whatever the policy.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["ReplayBuffer"]


class ReplayBuffer:
    """Bounded store of trajectories (T, d) and their rewards.

    >>> buf = ReplayBuffer(horizon=5, dim=1, keep_last=2, keep_best=1, keep_random=0)
    >>> rng = np.random.default_rng(0)
    >>> buf.add_generation(np.zeros((3, 5, 1)), np.array([1.0, 3.0, 2.0]), rng)
    >>> buf.rewards.tolist()
    [3.0]
    """

    def __init__(
        self,
        horizon: int,
        dim: int,
        *,
        keep_last: int = 10,
        keep_best: int = 1,
        keep_random: int | None = 2,
        capacity: int = 10_000,
        keep_top: int = 0,
    ) -> None:
        if keep_last < 0 or keep_best < 0 or (keep_random is not None and keep_random < 0):
            raise ValueError("keep_last, keep_best and keep_random must be non-negative")
        if keep_top < 0:
            raise ValueError(f"keep_top must be non-negative, got {keep_top}")
        if capacity < 1:
            raise ValueError(f"capacity must be positive, got {capacity}")
        self.horizon, self.dim = horizon, dim
        self.keep_last, self.keep_best, self.keep_random = keep_last, keep_best, keep_random
        self.capacity = capacity
        self.keep_top = keep_top
        self.trajectories = np.empty((0, horizon, dim))
        self.rewards = np.empty(0)

    def __len__(self) -> int:
        return len(self.rewards)

    def add(self, trajectories: np.ndarray, rewards: np.ndarray) -> None:
        """Append entries unconditionally (the initial demonstrations), within ``capacity``."""
        trajectories, rewards = self._check(trajectories, rewards)
        self._set(
            np.concatenate([self.trajectories, trajectories]),
            np.concatenate([self.rewards, rewards]),
        )

    def add_generation(
        self, trajectories: np.ndarray, rewards: np.ndarray, rng: np.random.Generator
    ) -> None:
        """Apply the retention policy to one generation's finite-reward results."""
        trajectories, rewards = self._check(trajectories, rewards)
        old_best = self.best_index()
        keep_old = np.arange(max(0, len(self) - self.keep_last), len(self))
        if old_best is not None and old_best not in keep_old:
            keep_old = np.concatenate([[old_best], keep_old])
        if self.keep_top and len(self):
            top = np.argsort(-self.rewards, kind="stable")[: self.keep_top]
            keep_old = np.union1d(keep_old, top)  # sorted: the buffer's order is kept
        order = np.argsort(-rewards, kind="stable")
        best, rest = order[: self.keep_best], order[self.keep_best :]
        if self.keep_random is None or self.keep_random >= len(rest):
            chosen = rest
        else:
            chosen = rng.choice(rest, size=self.keep_random, replace=False)
        new = np.sort(np.concatenate([best, chosen]).astype(int))
        self._set(
            np.concatenate([self.trajectories[keep_old], trajectories[new]]),
            np.concatenate([self.rewards[keep_old], rewards[new]]),
        )

    def best_index(self) -> int | None:
        return None if len(self) == 0 else int(np.argmax(self.rewards))

    def _set(self, trajectories: np.ndarray, rewards: np.ndarray) -> None:
        if len(rewards) > self.capacity:
            best = int(np.argmax(rewards))
            keep = np.arange(len(rewards) - self.capacity, len(rewards))
            if best not in keep:
                keep = np.concatenate([[best], keep[1:]])
            trajectories, rewards = trajectories[keep], rewards[keep]
        self.trajectories, self.rewards = trajectories, rewards

    def _check(self, trajectories: np.ndarray, rewards: np.ndarray) -> tuple[np.ndarray, ...]:
        trajectories = np.asarray(trajectories, dtype=np.float64)
        rewards = np.asarray(rewards, dtype=np.float64).reshape(-1)
        if trajectories.shape[1:] != (self.horizon, self.dim) or trajectories.ndim != 3:
            raise ValueError(
                f"trajectories must have shape (n, {self.horizon}, {self.dim}), "
                f"got {trajectories.shape}"
            )
        if len(rewards) != len(trajectories):
            raise ValueError(f"{len(trajectories)} trajectories but {len(rewards)} rewards")
        if not np.all(np.isfinite(rewards)):
            raise ValueError("replay buffer rewards must be finite")
        return trajectories, rewards

    def state_dict(self) -> dict[str, Any]:
        return {"trajectories": self.trajectories.copy(), "rewards": self.rewards.copy()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.trajectories, self.rewards = self._check(state["trajectories"], state["rewards"])
