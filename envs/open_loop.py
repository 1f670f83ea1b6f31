"""OpenLoop: any step-based Gymnasium environment as an episodic trajectory task.

The task's facts: ``docs/environments.md``.
"""

from __future__ import annotations

import contextlib
import io
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from rcnmp_opt.envs._base import EpisodicTrajectoryEnv

__all__ = ["UNBOUNDED", "OpenLoop", "make_inner_env"]

UNBOUNDED = 1e30
"""The observation bound that stands for an infinite bound of the inner observation space
(Gymnasium's ``check_env`` warns about infinite Box bounds)."""


def _register_robotics() -> None:
    """Register gymnasium-robotics' environments (its import does), quietly: the package prints
    an unrelated release notice to stderr on import."""
    with contextlib.redirect_stderr(io.StringIO()):
        import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)


def make_inner_env(env_id: str, **kwargs: Any) -> gym.Env:
    """``gym.make(env_id, **kwargs)``; an id Gymnasium does not know yet (``FetchPush-v4``,
    ``PointMaze_UMazeDense-v3``, ...) first imports gymnasium-robotics, which registers it."""
    if env_id not in gym.registry:
        with contextlib.suppress(ImportError):
            _register_robotics()
    return gym.make(env_id, **kwargs)


class OpenLoop(EpisodicTrajectoryEnv):
    """A step-based environment driven by a whole control sequence at once.

    One ``step`` of this environment plays the ``(horizon, action_dim)`` control sequence (the
    action) through one episode of the inner environment, row ``t`` at inner step ``t``, and
    returns the episode's return. If the inner episode terminates or is truncated before the
    last row, the remaining rows are not used (``info["steps"]`` says how many were).

    The inner episode starts from ``inner.reset(seed=reset_seed)`` when ``reset`` is called
    without a seed, and from ``inner.reset(seed=seed)`` with one: a seed fixes one task
    instance (the inner environment's initial state and goal), and every episode of that seed
    starts alike, so that an optimizer compares control sequences on one instance.

    Args:
        env: a registered id (an id Gymnasium does not know is looked up after importing
            gymnasium-robotics; :func:`make_inner_env`) or an environment instance, whose action
            space is a one-dimensional ``Box`` with finite bounds. This environment owns it
            (``close`` closes it).
        horizon: number of control steps ``T`` (>= 2).
        reset_seed: the inner ``reset`` seed of a ``reset`` without one (default 0).
        env_kwargs: keyword arguments of ``gym.make`` when ``env`` is an id.

    Spaces:
        action: ``Box(low, high, shape=(T, action_dim), float64)``: the inner action box per
            time step (values outside are clipped, ``info["clipped"]``; passed to the inner
            environment in its own dtype).
        observation: the inner ``reset`` observation flattened with
            ``gymnasium.spaces.flatten`` (dict observations of gymnasium-robotics included), as
            float64 in the inner space's flattened bounds, an infinite bound replaced by
            ``+-UNBOUNDED`` (1e30); constant within an episode.

    ``reset`` info: ``initial_trajectory``, the middle of the action box per step (zeros for a
    symmetric box), ``(T, action_dim)``; ``inner_seed``, the seed the inner environment was
    reset with. ``step`` info: ``executed``, the controls applied ``(T, action_dim)``, rows
    from ``steps`` on zero (not applied); ``steps``; ``terminated`` and ``truncated`` (the
    inner episode's flags at its last step); ``final_observation`` (flattened, float64);
    ``success``, the inner environment's ``info["success"]`` or ``info["is_success"]`` at its
    last step (absent when it has neither: a task without a goal, such as Pusher, reports no
    success, so a method can tell it from one never reached); ``reward_return`` (the reward's
    only term); the sum over the steps of every scalar ``reward_*`` term the inner environment
    reports; ``clipped``.

    >>> env = OpenLoop("Pendulum-v1", horizon=50)
    >>> obs, info = env.reset()
    >>> env.action_space.shape, obs.shape
    ((50, 1), (3,))
    >>> _, reward, *_, info = env.step(info["initial_trajectory"])
    >>> info["steps"], "success" in info, reward < 0
    (50, False, True)

    Version history:
        - v0: first version; since 2026-12-18 ``success`` is left out where the inner
          environment has none (it was False); rewards and observations are unchanged.
    """

    def __init__(
        self,
        env: str | gym.Env,
        horizon: int,
        reset_seed: int = 0,
        env_kwargs: dict[str, Any] | None = None,
    ) -> None:
        if isinstance(reset_seed, (bool, np.bool_)) or not isinstance(
            reset_seed, (int, np.integer)
        ):
            raise ValueError(f"reset_seed must be an integer, got {reset_seed!r}")
        if isinstance(env, str):
            inner = make_inner_env(env, **(env_kwargs or {}))
        elif isinstance(env, gym.Env):
            if env_kwargs:
                raise ValueError("env_kwargs applies to an environment id, not an instance")
            inner = env
        else:
            raise ValueError(f"env must be an environment id or a gymnasium.Env, got {env!r:.80}")
        box = inner.action_space
        if not isinstance(box, spaces.Box) or len(box.shape) != 1:
            inner.close()
            raise ValueError(
                f"OpenLoop needs an inner action space Box of shape (action_dim,), got {box!r}"
            )
        if not (np.all(np.isfinite(box.low)) and np.all(np.isfinite(box.high))):
            inner.close()
            raise ValueError(f"OpenLoop needs finite action bounds, got {box!r}")
        self.env = inner
        """The inner step-based environment."""
        self.reset_seed = int(reset_seed)
        self._inner_box = box
        low = np.asarray(box.low, dtype=np.float64)
        high = np.asarray(box.high, dtype=np.float64)
        super().__init__(horizon=horizon, dim=box.shape[0], low=low, high=high)
        flat = spaces.flatten_space(inner.observation_space)
        if not isinstance(flat, spaces.Box):
            raise ValueError(f"the inner observation space {inner.observation_space!r} does "
                             "not flatten to a Box")  # fmt: skip
        self.observation_space = spaces.Box(
            low=np.maximum(np.asarray(flat.low, dtype=np.float64), -UNBOUNDED),
            high=np.minimum(np.asarray(flat.high, dtype=np.float64), UNBOUNDED),
            dtype=np.float64,
        )
        self._middle = np.broadcast_to(0.5 * (low + high), (self.horizon, self.dim)).copy()
        self._next_seed = self.reset_seed

    def _flatten(self, observation: Any) -> np.ndarray:
        flat = spaces.flatten(self.env.observation_space, observation)
        return np.asarray(flat, dtype=np.float64)

    # -- the Gymnasium API ----------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset the inner environment with ``seed``, or with ``reset_seed`` when it is None."""
        self._next_seed = self.reset_seed if seed is None else int(seed)
        return super().reset(seed=seed, options=options)

    def close(self) -> None:
        self.env.close()
        super().close()

    # -- episode hooks ------------------------------------------------------------------------

    def _reset_task(self, options: dict[str, Any] | None) -> tuple[np.ndarray, dict[str, Any]]:
        observation, _ = self.env.reset(seed=self._next_seed, options=options)
        info = {"initial_trajectory": self._middle.copy(), "inner_seed": self._next_seed}
        return self._flatten(observation), info

    def _execute(self, trajectory: np.ndarray) -> tuple[float, dict[str, Any]]:
        controls = trajectory.astype(self._inner_box.dtype)
        total, steps = 0.0, 0
        terms: dict[str, float] = {}
        observation: Any = None
        terminated = truncated = False
        inner_info: dict[str, Any] = {}
        for u in controls:
            observation, r, terminated, truncated, inner_info = self.env.step(u)
            total += float(r)
            steps += 1
            for key, value in inner_info.items():
                if key.startswith("reward_") and np.ndim(value) == 0:
                    terms[key] = terms.get(key, 0.0) + float(value)
            if terminated or truncated:
                break
        executed = np.zeros_like(trajectory)
        executed[:steps] = trajectory[:steps]
        info: dict[str, Any] = {
            "executed": executed,
            "steps": steps,
            "terminated": bool(terminated),
            "truncated": bool(truncated),
            "final_observation": self._flatten(observation),
            **terms,
            "reward_return": total,
        }
        for key in ("success", "is_success"):  # a task without a goal reports no success
            if key in inner_info:
                info["success"] = bool(inner_info[key])
                break
        return total, info
