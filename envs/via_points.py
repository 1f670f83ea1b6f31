"""ViaPoints: pass a trajectory through randomly drawn via points (paper IV.B).

The task's facts: ``docs/environments.md``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from rcnmp_opt.envs._base import EpisodicTrajectoryEnv
from rcnmp_opt.envs.controller import PDController

__all__ = ["ViaPointsEnv"]


class ViaPointsEnv(EpisodicTrajectoryEnv):
    """Generate a trajectory that passes through ``n_points`` random via points.

    Each ``reset`` draws, with ``self.np_random``, ``n_points`` via points: a time index ``k``
    uniform in ``{0, ..., T-1}`` and a value uniform in ``[0, 1)`` per dimension. Some draws are
    infeasible for smooth trajectories (two points at nearly the same time with very different
    values), as the paper notes; they are not filtered out.

    Args:
        n_points: number of via points (the paper uses 2 to 5), >= 1 (default 3; with
            ``points``, their number, which a given ``n_points`` must equal).
        dim: task-space dimension ``d``, >= 1.
        horizon: number of time points ``T``, >= 2.
        controller: None (default, as in the paper): the trajectory is scored as given; or a
            :class:`~rcnmp_opt.envs.controller.PDController` that executes it from its first to its
            last point, and the executed path is scored.
        success_threshold: an episode succeeds when the mean distance per via point is at most
            this (task units; default 0.01, one hundredth of the value range).
        action_bound: the action box is ``[-action_bound, 1 + action_bound]`` per coordinate
            (default 1.0, i.e. ``[-1, 2]``, wide around the value range ``[0, 1)``).
        points: fixed via points instead of random ones, ``(n_points, 1 + d)`` rows of a time
            index in ``{0, ..., T-1}`` and ``d`` values: the same task whatever the reset
            seed, to rerun one drawn task with other optimizer seeds (the points of
            ``reset(seed=k)`` are its ``info["via_points"]``).
        distance: how far a point is from the trajectory: ``"time"`` (default), from the
            trajectory's value at the point's time index; ``"curve"``, from the nearest point of
            the trajectory's graph, the polyline through ``(t / (T - 1), y_t)``, times scaled
            onto ``[0, 1]`` (a reading of the paper's "distance of each target point to the
            generated trajectory"; never more than the ``"time"`` distance).
        initial: the trajectories an optimizer starts from: ``"zeros"`` (default), the zero
            trajectory; or ``k`` (an integer >= 1), ``k`` random smooth trajectories that span the
            value range, each a monotone cubic (PCHIP) through 6 evenly spaced knots with
            values uniform in ``[0, 1)``, so within ``[0, 1)``: a guess at the first replay
            buffer of the paper's via-point runs, which the paper does not give. They are drawn
            after the via points, so a seed's task is the same either way.
        render_mode: None (no rendering).

    Spaces:
        action: ``Box(-action_bound, 1 + action_bound, shape=(T, d), float64)``.
        observation: the via points flattened, shape ``(n_points * (1 + d),)``: per point the
            time index (as a float in ``[0, T-1]``) then its ``d`` values in ``[0, 1]``.

    Reward: minus the sum over via points of the Euclidean distance between the (executed)
    trajectory at time ``k_i`` and point ``i`` (with ``distance="curve"``: between point ``i``
    and the trajectory's graph). The paper reports ``-reward / n_points``.

    ``reset`` info: ``via_points`` ``(n_points, 1 + d)`` (time index, then values),
    ``initial_trajectory`` zeros ``(T, d)`` (with ``initial=k``: the first of the ``k``) and,
    with ``initial=k`` only, ``initial_trajectories`` ``(k, T, d)``. ``step`` info: ``executed``
    ``(T, d)``, ``errors`` ``(n_points,)``, ``mean_error``, ``success``, ``reward_distance`` (the
    reward's only term), ``clipped``.

    >>> env = ViaPointsEnv(n_points=3)
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape, info["via_points"].shape
    ((6,), (3, 2))
    >>> _, reward, terminated, _, info = env.step(info["initial_trajectory"])
    >>> bool(np.isclose(reward, -info["errors"].sum())), terminated
    (True, True)

    Version history:
        - v0: first version (paper IV.B; no controller, values in [0, 1)); the ``distance``
          and ``points`` options were added later, their defaults the first version's task; so
          was ``initial``, whose default is the first version's start.
    """

    task_family = "via_points"

    def __init__(
        self,
        n_points: int | None = None,
        dim: int = 1,
        horizon: int = 200,
        controller: PDController | None = None,
        success_threshold: float = 0.01,
        action_bound: float = 1.0,
        distance: str = "time",
        points: Any = None,
        initial: str | int = "zeros",
        render_mode: str | None = None,
    ) -> None:
        whole = isinstance(initial, (int, np.integer)) and not isinstance(initial, bool)
        if initial != "zeros" and not (whole and int(initial) >= 1):
            raise ValueError(f"initial must be 'zeros' or an integer >= 1, got {initial!r}")
        fixed = None
        if points is not None:
            fixed = np.array(points, dtype=np.float64)
            if fixed.ndim != 2 or fixed.shape[0] < 1 or fixed.shape[1] != 1 + int(dim):
                raise ValueError(
                    f"points must be (n_points, 1 + dim) = (n, {1 + int(dim)}) rows of a time "
                    f"index and {int(dim)} value(s), got shape {fixed.shape}"
                )
            k = fixed[:, 0]
            if not (np.all(np.isfinite(fixed)) and np.all(k == np.round(k))
                    and np.all((k >= 0) & (k <= horizon - 1))):  # fmt: skip
                raise ValueError(
                    f"points' time indices must be integers in [0, {horizon - 1}] and their "
                    "values finite"
                )
            if n_points is not None and n_points != fixed.shape[0]:
                raise ValueError(
                    f"n_points is {n_points!r} but points holds {fixed.shape[0]} via points"
                )
            n_points = fixed.shape[0]
        if n_points is None:
            n_points = 3
        if int(n_points) != n_points or n_points < 1:
            raise ValueError(f"n_points must be an integer >= 1, got {n_points!r}")
        if not success_threshold >= 0:
            raise ValueError(f"success_threshold must be >= 0, got {success_threshold!r}")
        if not (np.isfinite(action_bound) and action_bound >= 0):
            raise ValueError(f"action_bound must be finite and >= 0, got {action_bound!r}")
        if distance not in ("time", "curve"):
            raise ValueError(f"distance must be 'time' or 'curve', got {distance!r}")
        if controller is not None and not isinstance(controller, PDController):
            raise ValueError(f"controller must be None or a PDController, got {controller!r}")
        super().__init__(
            horizon=horizon,
            dim=dim,
            low=-float(action_bound),
            high=1.0 + float(action_bound),
            render_mode=render_mode,
        )
        self.n_points = int(n_points)
        self.controller = controller
        self.success_threshold = float(success_threshold)
        self.distance = distance
        high = np.tile(np.r_[self.horizon - 1.0, np.ones(self.dim)], self.n_points)
        self.observation_space = spaces.Box(low=np.zeros_like(high), high=high, dtype=np.float64)
        self._via_points = np.zeros((self.n_points, 1 + self.dim))
        self._fixed = fixed
        self.initial = initial if initial == "zeros" else int(initial)

    def _reset_task(self, options: dict[str, Any] | None) -> tuple[np.ndarray, dict[str, Any]]:
        if self._fixed is not None:
            self._via_points = self._fixed.copy()
        else:
            k = self.np_random.integers(0, self.horizon, size=self.n_points)
            values = self.np_random.random((self.n_points, self.dim))
            self._via_points = np.column_stack([k.astype(np.float64), values])
        info: dict[str, Any] = {"via_points": self._via_points.copy()}
        if self.initial == "zeros":
            info["initial_trajectory"] = np.zeros((self.horizon, self.dim))
        else:  # drawn after the via points: the task of a seed does not depend on it
            first = _random_smooth(self.np_random, int(self.initial), self.horizon, self.dim)
            info["initial_trajectories"] = first
            info["initial_trajectory"] = first[0].copy()
        return self._via_points.ravel(), info

    def _execute(self, trajectory: np.ndarray) -> tuple[float, dict[str, Any]]:
        executed = trajectory if self.controller is None else self.controller.execute(trajectory)
        if self.distance == "curve":
            errors = _curve_distances(executed, self._via_points)
        else:
            k = self._via_points[:, 0].astype(np.intp)
            errors = np.linalg.norm(executed[k] - self._via_points[:, 1:], axis=-1)
        reward = -float(errors.sum())
        mean_error = float(errors.mean())
        info = {
            "executed": np.array(executed, dtype=np.float64),
            "errors": errors,
            "mean_error": mean_error,
            "success": bool(mean_error <= self.success_threshold),
            "reward_distance": reward,
        }
        return reward, info


INITIAL_KNOTS = 6
"""Knots of each random smooth first trajectory of ``ViaPointsEnv(initial=k)``."""


def _random_smooth(rng: np.random.Generator, k: int, horizon: int, dim: int) -> np.ndarray:
    """``k`` trajectories (k, T, d), each coordinate a PCHIP curve through
    :data:`INITIAL_KNOTS` evenly spaced knots with values uniform in [0, 1) (a PCHIP curve
    never leaves the range of its knots)."""
    from scipy.interpolate import PchipInterpolator  # here: gym.make must not import scipy

    knots = np.linspace(0.0, horizon - 1.0, INITIAL_KNOTS)
    values = rng.random((INITIAL_KNOTS, k * dim))
    curves = PchipInterpolator(knots, values, axis=0)(np.arange(horizon, dtype=np.float64))
    return np.ascontiguousarray(curves.reshape(horizon, k, dim).transpose(1, 0, 2))


def _curve_distances(trajectory: np.ndarray, via_points: np.ndarray) -> np.ndarray:
    """Distance of each via point ``(k, y)`` to the polyline through ``(t, y_t)``, with times
    ``t`` and ``k`` scaled by ``1 / (T - 1)``: the nearest point of each segment, then the
    nearest segment. (n_points,)."""
    T = trajectory.shape[0]
    nodes = np.column_stack([np.arange(T) / (T - 1), trajectory])  # (T, 1 + d)
    points = np.column_stack([via_points[:, 0] / (T - 1), via_points[:, 1:]])  # (n, 1 + d)
    a, b = nodes[:-1], nodes[1:]  # segments (T - 1, 1 + d)
    ab = b - a
    ap = points[:, None, :] - a[None, :, :]  # (n, T - 1, 1 + d)
    s = np.clip((ap * ab).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)  # times never repeat: > 0
    nearest = a[None] + s[..., None] * ab[None]
    return np.asarray(np.linalg.norm(points[:, None, :] - nearest, axis=-1).min(axis=1))
