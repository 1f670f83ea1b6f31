"""The episodic trajectory environment contract of every ``rcnmp/...`` task (docs/environments.md).

One episode is one trajectory: :meth:`EpisodicTrajectoryEnv.step` takes the whole reference
trajectory, shape ``(T, d)`` (``T`` positions evenly spaced in normalized time ``t in [0, 1]``,
``d`` task-space coordinates, metres for the bottle tasks), executes it and ends the episode.

A subclass sets ``observation_space`` in its ``__init__`` (after calling this ``__init__``) and
implements two hooks:

- ``_reset_task(options) -> (observation, info)``: draw or rebuild the task with
  ``self.np_random`` only; ``info`` must hold ``"initial_trajectory"``, shape ``(T, d)``.
- ``_execute(trajectory) -> (reward, info)``: execute a validated, clipped reference of shape
  ``(T, d)`` and score it; ``info`` holds ``executed`` ``(T, d)``, ``success`` (left out only
  where the task has no goal to reach, as the open-loop Pusher) and every reward term by name.
  The base class adds ``clipped``.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import ArrayLike

__all__ = ["EpisodicTrajectoryEnv"]


class EpisodicTrajectoryEnv(gym.Env[np.ndarray, np.ndarray]):
    """Base class: one ``step(trajectory)`` per episode, then ``reset`` again.

    Args:
        horizon: number of time points ``T`` (>= 2).
        dim: task-space dimension ``d`` (>= 1).
        low: lower bound of the action box, broadcastable to ``(T, d)`` (task units).
        high: upper bound of the action box, broadcastable to ``(T, d)``; ``high > low``.
        render_mode: one of ``metadata["render_modes"]`` or None.

    Attributes:
        horizon, dim: ``T`` and ``d``.
        action_space: ``Box(low, high, shape=(T, d), dtype=float64)``: the reference trajectory.
        observation_space: set by the subclass: the task context, constant within an episode.

    Episode protocol: ``reset`` -> ``step`` (``terminated=True``, ``truncated=False``) ->
    ``reset`` ... A ``step`` before the first ``reset`` or after the episode ended raises
    ``RuntimeError``. A bad action (wrong shape, NaN, inf) raises ``ValueError`` and leaves the
    episode open; finite values outside the box are clipped and ``info["clipped"]`` is True.

    >>> import numpy as np
    >>> class Line(EpisodicTrajectoryEnv):
    ...     def __init__(self):
    ...         super().__init__(horizon=5, dim=1, low=-1.0, high=1.0)
    ...         self.observation_space = spaces.Box(0.0, 1.0, shape=(1,), dtype=np.float64)
    ...     def _reset_task(self, options):
    ...         return np.zeros(1), {"initial_trajectory": np.zeros((5, 1))}
    ...     def _execute(self, trajectory):
    ...         return -float(np.abs(trajectory).sum()), {"executed": trajectory.copy()}
    >>> env = Line()
    >>> _ = env.reset(seed=0)
    >>> _, reward, terminated, truncated, info = env.step(np.full((5, 1), 2.0))
    >>> reward, terminated, truncated, info["clipped"]
    (-5.0, True, False, True)
    """

    # Not a ClassVar: gym.Env declares ``metadata`` an instance attribute.
    metadata: dict[str, Any] = {"render_modes": [], "render_fps": 4}  # noqa: RUF012
    task_family: ClassVar[str | None] = None
    """The family of tasks this environment belongs to (``"via_points"``, ``"bottle_passing"``),
    or None: optimizers may keep settings per family (``config.family_presets``)."""

    def __init__(
        self,
        *,
        horizon: int,
        dim: int,
        low: ArrayLike,
        high: ArrayLike,
        render_mode: str | None = None,
    ) -> None:
        if int(horizon) != horizon or horizon < 2:
            raise ValueError(f"horizon must be an integer >= 2, got {horizon!r}")
        if int(dim) != dim or dim < 1:
            raise ValueError(f"dim must be an integer >= 1, got {dim!r}")
        self.horizon, self.dim = int(horizon), int(dim)
        shape = (self.horizon, self.dim)
        try:
            lo = np.broadcast_to(np.asarray(low, dtype=np.float64), shape)
            hi = np.broadcast_to(np.asarray(high, dtype=np.float64), shape)
        except ValueError as e:
            raise ValueError(f"low and high must broadcast to the action shape {shape}") from e
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi > lo)):
            raise ValueError("action bounds must be finite with high > low everywhere")
        self.action_space: spaces.Box = spaces.Box(low=lo.copy(), high=hi.copy(), dtype=np.float64)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be one of {self.metadata['render_modes']} or None, "
                f"got {render_mode!r}"
            )
        self.render_mode = render_mode
        self._observation = np.zeros(0)
        self._episode_open = False

    # -- hooks for subclasses -------------------------------------------------------------------

    def _reset_task(self, options: dict[str, Any] | None) -> tuple[np.ndarray, dict[str, Any]]:
        """Set up the task; return the observation and an info holding ``initial_trajectory``."""
        raise NotImplementedError

    def _execute(self, trajectory: np.ndarray) -> tuple[float, dict[str, Any]]:
        """Execute and score a valid reference, shape (T, d); return the reward and the info."""
        raise NotImplementedError

    # -- the Gymnasium API ----------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode; ``info["initial_trajectory"]`` is the default demonstration (T, d)."""
        super().reset(seed=seed)
        observation, info = self._reset_task(options)
        initial = np.asarray(info.get("initial_trajectory"), dtype=np.float64)
        if initial.shape != self.action_space.shape:
            raise RuntimeError(
                f"{type(self).__name__}._reset_task must return info['initial_trajectory'] of "
                f"shape {self.action_space.shape}, got {initial.shape}"
            )
        info["initial_trajectory"] = initial.copy()
        self._observation = np.array(observation, dtype=np.float64)
        self._episode_open = True
        return self._observation.copy(), info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Execute the whole reference trajectory ``action`` (T, d); the episode then ends."""
        if not self._episode_open:
            raise RuntimeError(
                f"{type(self).__name__}: the episode has ended (one step executes a whole "
                "trajectory) or was never started; call reset() before step()"
            )
        trajectory, clipped = self._validate_action(action)
        self._episode_open = False
        reward, info = self._execute(trajectory)
        info["clipped"] = clipped
        return self._observation.copy(), float(reward), True, False, info

    def _validate_action(self, action: ArrayLike) -> tuple[np.ndarray, bool]:
        """Check shape and finiteness, clip to the box.

        Returns:
            the clipped float64 copy, shape (T, d), and whether any value was clipped.

        Raises:
            ValueError: wrong shape, NaN or inf (the message names the expected shape).
        """
        expected: tuple[int, ...] = self.action_space.shape
        try:
            trajectory = np.array(action, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise ValueError(
                f"action must be a float array of shape {expected} (T, d), got {action!r:.80}"
            ) from e
        if trajectory.shape != expected:
            raise ValueError(
                f"action must have shape {expected} (T={expected[0]} time points x "
                f"d={expected[1]} coordinates), got shape {trajectory.shape}"
            )
        if not np.all(np.isfinite(trajectory)):
            raise ValueError(
                f"action of shape {expected} contains NaN or inf at "
                f"{int(np.count_nonzero(~np.isfinite(trajectory)))} entries"
            )
        clipped = np.clip(trajectory, self.action_space.low, self.action_space.high)
        return clipped, bool(np.any(clipped != trajectory))

    def _validate_references(self, references: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """The batched ``_validate_action`` of a ``score``: references (N, T, d) or (T, d).

        Returns:
            the clipped float64 references (the shape given) and, per reference, whether any
            value was clipped.

        Raises:
            ValueError: wrong shape, NaN or inf.
        """
        refs = np.asarray(references, dtype=np.float64)
        shape = self.action_space.shape
        if refs.shape[-2:] != shape or refs.ndim not in (2, 3):
            raise ValueError(
                f"references must have shape (N, {shape[0]}, {shape[1]}), got {refs.shape}"
            )
        if not np.all(np.isfinite(refs)):
            raise ValueError(f"references of shape {refs.shape} contain NaN or inf")
        clipped_refs = np.clip(refs, self.action_space.low, self.action_space.high)
        return clipped_refs, np.any(clipped_refs != refs, axis=(-2, -1))
