"""ArmViaPoints: a planar n-link arm whose hand passes task-space via points (beyond the paper).

The task's facts: ``docs/environments.md``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from numpy.typing import ArrayLike

from rcnmp_opt.envs._base import EpisodicTrajectoryEnv

__all__ = ["ArmViaPointsEnv", "forward_kinematics"]


def forward_kinematics(angles: ArrayLike, link_lengths: ArrayLike) -> np.ndarray:
    """Hand positions (m) of a planar serial arm based at the origin, shape (..., 2).

    Joint ``i`` turns link ``i`` relative to link ``i - 1`` (joint 0 relative to the x axis), so
    link ``i`` points at the angle ``angles[..., :i + 1].sum()``; all zeros is the arm stretched
    along +x.

    Args:
        angles: joint angles (rad), shape (..., n).
        link_lengths: shape (n,), metres.

    >>> forward_kinematics([0.0, np.pi / 2], [1.0, 0.5]).round(6).tolist()
    [1.0, 0.5]
    """
    q = np.asarray(angles, dtype=np.float64)
    lengths = np.asarray(link_lengths, dtype=np.float64)
    if q.shape[-1:] != lengths.shape:
        raise ValueError(f"angles must have shape (..., {lengths.size}), got {q.shape}")
    phi = np.cumsum(q, axis=-1)
    return np.stack([np.cos(phi) @ lengths, np.sin(phi) @ lengths], axis=-1)


class ArmViaPointsEnv(EpisodicTrajectoryEnv):
    """Move the hand of a planar ``n_links`` arm through via points and to a goal.

    The action is the joint-angle trajectory itself, ``(T, n_links)`` in radians, executed as
    given (no controller; the first posture is free). The hand path is its forward kinematics
    (:func:`forward_kinematics`, arm based at the origin).

    Each ``reset`` draws, with ``self.np_random``, ``n_points + 1`` postures with every joint
    angle uniform in ``[-draw_range, draw_range]`` and maps them to hand positions: the via
    points, at the time indices ``round(i / (n_points + 1) * (T - 1))`` for ``i = 1..n_points``,
    and the goal, at the last time index ``T - 1``. Every draw is feasible: a trajectory through
    the drawn postures (``info["via_postures"]``) passes every point exactly.

    Reward (a sum of two terms, both in ``info``)::

        R = -sum_i |hand(k_i) - p_i| - smoothness_weight * sum_{t, j} (d2 q[t, j])^2
        d2 q[t, j] = q[t + 1, j] - 2 q[t, j] + q[t - 1, j]

    ``reward_distance``: minus the summed hand-to-point distances (m), the goal included;
    ``reward_smoothness``: minus ``smoothness_weight`` (m per rad^2) times ``smoothness``, the
    summed squared second differences of the joint angles per time step (rad^2). ``success``:
    every distance at most ``success_threshold`` (m).

    Args:
        n_links: number of links ``n`` (>= 1).
        link_lengths: shape (n,), metres, > 0; default ``n`` equal links summing to 1 m.
        n_points: via points before the goal (>= 0).
        horizon: number of time points ``T`` (> n_points + 1, so that every time is distinct).
        draw_range: half-width (rad) of the uniform draw of each joint angle of the task's
            postures, in (0, pi] (default pi / 2).
        smoothness_weight: weight of the smoothness penalty (m per rad^2, >= 0; default 1.0).
        success_threshold: the largest distance (m) to each point of a success (default 0.02).
        render_mode: None (no rendering).

    Spaces:
        action: ``Box(-pi, pi, shape=(T, n), float64)``: joint angles, radians.
        observation: the points flattened, shape ``(3 * (n_points + 1),)``: per point its time
            index (a float in ``[0, T-1]``) and its (x, y) in metres; the goal last.

    ``reset`` info: ``via_points`` ``(n_points + 1, 3)`` (time index, x, y; the goal last),
    ``goal`` ``(2,)``, ``via_postures`` ``(n_points + 1, n)`` (radians), ``initial_trajectory``
    the arm at rest: zeros ``(T, n)`` (stretched along +x). ``step`` info: ``executed``, the
    joint trajectory as executed ``(T, n)``; ``hand_path`` ``(T, 2)``; ``errors``
    ``(n_points + 1,)`` (m); ``smoothness``; ``reward_distance``; ``reward_smoothness``;
    ``success``; ``clipped``. :meth:`score` computes the same for a whole population.

    >>> env = ArmViaPointsEnv()
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape, info["via_points"].shape, info["initial_trajectory"].shape
    ((12,), (4, 3), (100, 5))
    >>> _, reward, *_, info = env.step(info["initial_trajectory"])
    >>> bool(np.isclose(reward, -info["errors"].sum())), info["hand_path"][0].tolist()
    (True, [1.0, 0.0])

    Version history:
        - v0: first version (5 links of 0.2 m, 3 via points and a goal, T = 100).
    """

    task_family = "arm_via_points"

    def __init__(
        self,
        n_links: int = 5,
        link_lengths: ArrayLike | None = None,
        n_points: int = 3,
        horizon: int = 100,
        draw_range: float = np.pi / 2,
        smoothness_weight: float = 1.0,
        success_threshold: float = 0.02,
        render_mode: str | None = None,
    ) -> None:
        if int(n_links) != n_links or n_links < 1:
            raise ValueError(f"n_links must be an integer >= 1, got {n_links!r}")
        if int(n_points) != n_points or n_points < 0:
            raise ValueError(f"n_points must be an integer >= 0, got {n_points!r}")
        if int(horizon) != horizon or horizon <= n_points + 1:
            raise ValueError(f"horizon must be an integer > n_points + 1, got {horizon!r}")
        n = int(n_links)
        lengths = np.full(n, 1.0 / n) if link_lengths is None else link_lengths
        self.link_lengths = np.array(lengths, dtype=np.float64)
        """Link lengths (n,), metres."""
        if self.link_lengths.shape != (n,) or not np.all(
            np.isfinite(self.link_lengths) & (self.link_lengths > 0)
        ):
            raise ValueError(f"link_lengths must be {n} positive lengths, got {link_lengths!r}")
        if not (np.isfinite(draw_range) and 0 < draw_range <= np.pi):
            raise ValueError(f"draw_range must lie in (0, pi], got {draw_range!r}")
        if not (np.isfinite(smoothness_weight) and smoothness_weight >= 0):
            raise ValueError(
                f"smoothness_weight must be finite and >= 0, got {smoothness_weight!r}"
            )
        if not (np.isfinite(success_threshold) and success_threshold >= 0):
            raise ValueError(
                f"success_threshold must be finite and >= 0, got {success_threshold!r}"
            )
        super().__init__(horizon=horizon, dim=n, low=-np.pi, high=np.pi, render_mode=render_mode)
        self.n_links, self.n_points = n, int(n_points)
        self.draw_range = float(draw_range)
        self.smoothness_weight = float(smoothness_weight)
        self.success_threshold = float(success_threshold)
        i = np.arange(1, self.n_points + 2)
        self.time_indices = np.rint(i / (self.n_points + 1) * (self.horizon - 1)).astype(np.intp)
        """Time index of each point (n_points + 1,), the goal's ``T - 1`` last."""
        reach = float(self.link_lengths.sum())
        low = np.tile([0.0, -reach, -reach], self.n_points + 1)
        high = np.tile([self.horizon - 1.0, reach, reach], self.n_points + 1)
        self.observation_space = spaces.Box(low=low, high=high, dtype=np.float64)
        self._targets = np.zeros((self.n_points + 1, 2))

    # -- scoring ------------------------------------------------------------------------------

    def score(self, references: ArrayLike) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Score a population of joint trajectories at once (no episode bookkeeping).

        Args:
            references: shape (N, T, n) (or (T, n)), radians; clipped to the action box like
                ``step`` does; NaN or inf raise ``ValueError``.

        Returns:
            rewards, shape (N,), and a dict of arrays with the ``step`` info keys, each with
            leading dimension N.
        """
        q, clipped = self._validate_references(references)
        if q.ndim == 2:
            q, clipped = q[None], clipped[None]
        hand = forward_kinematics(q, self.link_lengths)  # (N, T, 2)
        errors = np.linalg.norm(hand[:, self.time_indices] - self._targets, axis=-1)
        smoothness = np.square(np.diff(q, n=2, axis=-2)).sum(axis=(-2, -1))
        terms = {
            "reward_distance": -errors.sum(axis=-1),
            "reward_smoothness": -self.smoothness_weight * smoothness,
        }
        infos = {
            "executed": q,
            "hand_path": hand,
            "errors": errors,
            "smoothness": smoothness,
            "success": np.all(errors <= self.success_threshold, axis=-1),
            "clipped": clipped,
            **terms,
        }
        return terms["reward_distance"] + terms["reward_smoothness"], infos

    # -- episode hooks ------------------------------------------------------------------------

    def _reset_task(self, options: dict[str, Any] | None) -> tuple[np.ndarray, dict[str, Any]]:
        postures = self.np_random.uniform(
            -self.draw_range, self.draw_range, (self.n_points + 1, self.n_links)
        )
        self._targets = forward_kinematics(postures, self.link_lengths)
        points = np.column_stack([self.time_indices.astype(np.float64), self._targets])
        info = {
            "via_points": points.copy(),
            "goal": self._targets[-1].copy(),
            "via_postures": postures,
            "initial_trajectory": np.zeros((self.horizon, self.n_links)),
        }
        return points.ravel(), info

    def _execute(self, trajectory: np.ndarray) -> tuple[float, dict[str, Any]]:
        rewards, infos = self.score(trajectory[None])
        info: dict[str, Any] = {
            "executed": infos["executed"][0].copy(),
            "hand_path": infos["hand_path"][0].copy(),
            "errors": infos["errors"][0].copy(),
            "smoothness": float(infos["smoothness"][0]),
            "success": bool(infos["success"][0]),
            "reward_distance": float(infos["reward_distance"][0]),
            "reward_smoothness": float(infos["reward_smoothness"][0]),
        }
        return float(rewards[0]), info
