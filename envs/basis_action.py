"""An action wrapper: RBF weights instead of a whole (T, d) reference trajectory."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from rcnmp_opt.core.basis import RBFBasis

__all__ = ["BasisAction"]


class BasisAction(gym.ActionWrapper, gym.utils.RecordConstructorArgs):
    """Act with ``d * n_basis`` RBF weights added to the episode's initial trajectory.

    The reference trajectory is ``initial + RBFBasis(T, n_basis).offsets(scale * action)``,
    where ``initial`` is the wrapped environment's ``info["initial_trajectory"]`` of the
    latest ``reset`` (the straight line for the bottle task, zeros for via points). This is the
    parameter space the REPS, CMA-ES and PPO baselines search (``docs/architecture.md``).

    Args:
        env: an episodic trajectory environment with a ``(T, d)`` Box action space.
        n_basis: basis functions per dimension (>= 2).
        scale: task units per unit of action (default 0.2, metres for the bottle tasks): a
            weight of ``scale`` shifts the trajectory by about ``scale`` near that basis
            function's centre.

    Spaces:
        action: ``Box(-1, 1, shape=(d * n_basis,), float32)``; weights of dimension ``j`` are
            ``action[j * n_basis:(j + 1) * n_basis]``. Symmetric, normalized and float32 as
            Gymnasium's and Stable-Baselines3's checkers recommend; any float input is used in
            float64. Values outside ``[-1, 1]`` are not clipped here; the resulting trajectory
            is clipped by the wrapped environment (``info["clipped"]``).

    >>> import gymnasium as gym, rcnmp_opt
    >>> env = BasisAction(gym.make("rcnmp/BottlePassing2D-v0"), n_basis=5)
    >>> _ = env.reset(seed=0)
    >>> _, reward, *_ = env.step(np.zeros(10))
    >>> env.action_space.shape, round(reward, 2)
    ((10,), -8.12)
    """

    def __init__(self, env: gym.Env, n_basis: int = 10, scale: float = 0.2) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, n_basis=n_basis, scale=scale)
        gym.ActionWrapper.__init__(self, env)
        inner = env.action_space
        if not isinstance(inner, spaces.Box) or len(inner.shape) != 2:
            raise ValueError(f"env must have a (T, d) Box action space, got {inner!r}")
        if not (np.isfinite(scale) and scale > 0):
            raise ValueError(f"scale must be positive and finite, got {scale!r}")
        self.horizon, self.dim = inner.shape
        self.basis = RBFBasis(self.horizon, n_basis)
        self.scale = float(scale)
        n = self.basis.n_params(self.dim)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(n,), dtype=np.float32)
        self._initial: np.ndarray | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._initial = np.array(info["initial_trajectory"], dtype=np.float64)
        return obs, info

    def action(self, action: Any) -> np.ndarray:
        """The reference trajectory (T, d) for weights of shape (d * n_basis,)."""
        if self._initial is None:
            raise RuntimeError("BasisAction: call reset() before step()")
        w = np.asarray(action, dtype=np.float64)
        if w.shape != self.action_space.shape:
            raise ValueError(
                f"action must have shape {self.action_space.shape} "
                f"(= {self.dim} dims x {self.basis.n_basis} basis functions), got {w.shape}"
            )
        if not np.all(np.isfinite(w)):
            raise ValueError(f"action of shape {w.shape} contains NaN or inf")
        return self.basis.trajectory(self.scale * w, self._initial)
