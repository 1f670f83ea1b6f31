"""BottleSlalom2D: weave through three gates of bottles in the plane (beyond the paper's IV.C).

The task's facts: ``docs/environments.md``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces
from numpy.typing import ArrayLike

from rcnmp_opt.envs._base import EpisodicTrajectoryEnv
from rcnmp_opt.envs.bottle2d import _point, first_of_batch, top_view
from rcnmp_opt.envs.controller import PDController
from rcnmp_opt.envs.geometry import (
    BOTTLE_PENALTY,
    CROSS_PENALTY,
    LENGTH_PENALTY,
    discs_hit,
    gate_crossings,
    path_length,
)

__all__ = ["DEFAULT_GATES", "BottleSlalom2DEnv"]

DEFAULT_GATES: tuple[tuple[tuple[float, float], ...], ...] = (
    ((0.32, -0.25), (0.50, -0.25), (0.68, -0.25)),
    ((0.23, 0.00), (0.41, 0.00), (0.59, 0.00), (0.77, 0.00)),
    ((0.32, 0.25), (0.50, 0.25), (0.68, 0.25)),
)
"""The nominal gates (metres): rows of bottles across the way from start to goal, 18 cm
between neighbouring centres (a 5 cm gap between 6.5 cm collision discs). The outer rows have
their gaps at x = 0.41 and 0.59, the middle row at 0.32, 0.50 and 0.68: the straight path is
blocked by the outer rows' middle bottles, a slalom is not."""


class BottleSlalom2DEnv(EpisodicTrajectoryEnv):
    """Move from ``start`` to ``goal`` through a sequence of gates without knocking bottles down.

    Each gate is a row of bottles; passing a gate means crossing the row between two of its
    collision discs an odd number of times (:func:`~rcnmp_opt.envs.geometry.gate_crossings`).
    The default course has three gates (3, 4 and 3 bottles), 5 cm between neighbouring discs
    (IV.C: 7 cm), and twelve passing modes, a gap per gate (2 x 3 x 2): the six that move one
    gap sideways (9 cm) from gate to gate are about equally short, the six others longer. The
    reference (the action) is executed by the paper's PD controller from ``start`` to ``goal``,
    and the executed path is scored in the style of paper eq. 4, per gate::

        R = -2 * n_bottles_down - 4 * n_gates_missed - 0.15 * length

    ``n_bottles_down`` counts the collision discs the executed path touches (segment-wise);
    ``n_gates_missed`` the gates not passed; ``length`` is in metres. ``success``: every gate
    passed and no bottle down. With the defaults the straight line scores -12.15 (two bottles
    down, the outer gates missed) at every seed; see ``docs/environments.md`` for how often
    random smooth paths succeed.

    Each ``reset`` draws, with ``self.np_random``, a lateral shift of each gate along its row,
    uniform in ``[-gate_jitter, gate_jitter]`` (metres): the task instances of one seed each.

    Args:
        start: start position (x, y), metres.
        goal: goal position (x, y), metres.
        gates: the nominal gates: a sequence of ``n_gates >= 1`` rows, each ``k >= 2`` bottle
            centres (x, y) in order along the row, metres (default :data:`DEFAULT_GATES`).
        radius: collision radius (m): standing bottle plus held bottle plus margin (as in IV.C,
            3 + 3 + 0.5 cm), > 0; neighbouring discs of a gate must not overlap.
        gate_jitter: half-width (m) of each gate's random lateral shift per ``reset``, >= 0
            (default 0.02; 0: one fixed course).
        horizon: number of time points ``T``.
        controller: the executing controller; default ``PDController()`` (paper eq. 3).
        action_margin: the action box is the bounding box of start, goal and every collision
            disc (at any shift), widened by this much (m) on every side (default 0.2).
        render_mode: None or ``"rgb_array"`` (a top view drawn with matplotlib).

    Spaces:
        action: ``Box(lo, hi, shape=(T, 2), float64)`` with the box above per coordinate.
        observation: ``(start, goal, every bottle centre of this episode, gate by gate)``
            flattened, shape ``(4 + 2 * n_bottles,)`` (24 by default), in the same box.

    ``reset`` info: ``initial_trajectory``, the straight line start to goal, ``(T, 2)``;
    ``gates``, the list of this episode's gates, each ``(k, 2)``; ``gate_shifts``
    ``(n_gates,)``. ``step`` info: ``executed`` ``(T, 2)``, ``n_bottles_down``,
    ``gate_crossings`` ``(n_gates,)`` (ints), ``gates_passed`` ``(n_gates,)`` (bools),
    ``subgoals`` ``(n_gates,)`` (bools: each gate passed with none of its bottles down; all
    true exactly when ``success``), ``n_gates_missed``, ``length``, ``success``,
    ``reward_bottles``, ``reward_gates``, ``reward_length``, ``clipped``. :meth:`score` computes
    the same for a whole population.

    >>> env = BottleSlalom2DEnv()
    >>> _, info = env.reset(seed=0)
    >>> _, reward, *_, info = env.step(info["initial_trajectory"])
    >>> round(reward, 2), info["n_bottles_down"], info["gates_passed"].tolist()
    (-12.15, 2, [False, True, False])

    Version history:
        - v0: first version (three gates of 3, 4 and 3 bottles, 5 cm gaps, 2 cm jitter).
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 4}  # noqa: RUF012
    task_family = "bottle_slalom"

    def __init__(
        self,
        start: ArrayLike = (0.5, -0.5),
        goal: ArrayLike = (0.5, 0.5),
        gates: Sequence[ArrayLike] = DEFAULT_GATES,
        radius: float = 0.065,
        gate_jitter: float = 0.02,
        horizon: int = 200,
        controller: PDController | None = None,
        action_margin: float = 0.2,
        render_mode: str | None = None,
    ) -> None:
        self.start, self.goal = _point(start, "start"), _point(goal, "goal")
        if not (np.isfinite(radius) and radius > 0):
            raise ValueError(f"radius must be positive and finite, got {radius!r}")
        self.radius = float(radius)
        if not (np.isfinite(gate_jitter) and gate_jitter >= 0):
            raise ValueError(f"gate_jitter must be finite and >= 0, got {gate_jitter!r}")
        self.gate_jitter = float(gate_jitter)
        self.nominal_gates = self._check_gates(gates)
        """The gates without shifts: a list of (k, 2) arrays, metres."""
        self.n_gates = len(self.nominal_gates)
        self.n_bottles = sum(len(g) for g in self.nominal_gates)
        self._directions = [
            (g[-1] - g[0]) / np.linalg.norm(g[-1] - g[0]) for g in self.nominal_gates
        ]
        if not (np.isfinite(action_margin) and action_margin > 0):
            raise ValueError(f"action_margin must be positive, got {action_margin!r}")
        if controller is None:
            controller = PDController()
        elif not isinstance(controller, PDController):
            raise ValueError(f"controller must be None or a PDController, got {controller!r}")
        self.controller = controller
        reach = self.radius + self.gate_jitter  # a disc's extent around its nominal centre
        discs = np.vstack(self.nominal_gates)
        scene = np.vstack([self.start, self.goal, discs - reach, discs + reach])
        self.bounds = np.stack([scene.min(0) - action_margin, scene.max(0) + action_margin])
        """Action box (2, 2): rows (x, y) minimum and maximum, metres."""
        super().__init__(
            horizon=horizon, dim=2, low=self.bounds[0], high=self.bounds[1], render_mode=render_mode
        )
        n_points = 2 + self.n_bottles
        self.observation_space = spaces.Box(
            low=np.tile(self.bounds[0], n_points),
            high=np.tile(self.bounds[1], n_points),
            dtype=np.float64,
        )
        self.gates: list[np.ndarray] = [g.copy() for g in self.nominal_gates]
        """This episode's gates (shifted at ``reset``), metres."""
        self._shifts = np.zeros(self.n_gates)
        self._last_executed: np.ndarray | None = None

    def _check_gates(self, gates: Sequence[ArrayLike]) -> list[np.ndarray]:
        if isinstance(gates, np.ndarray) and gates.ndim == 3:
            gates = list(gates)
        try:
            out = [np.asarray(g, dtype=np.float64) for g in gates]
        except (TypeError, ValueError) as e:
            raise ValueError(f"gates must be a sequence of (k, 2) arrays, got {gates!r:.80}") from e
        if not out:
            raise ValueError("gates must hold at least one gate")
        for i, g in enumerate(out):
            if g.ndim != 2 or g.shape[1] != 2 or g.shape[0] < 2 or not np.all(np.isfinite(g)):
                raise ValueError(
                    f"gate {i} must be k >= 2 finite (x, y) centres, shape (k, 2), got {g.shape}"
                )
            spacing = np.linalg.norm(np.diff(g, axis=0), axis=1)
            if not np.all(spacing > 2 * self.radius):
                raise ValueError(
                    f"gate {i}: neighbouring collision discs overlap (centre distance "
                    f"{spacing.min():.4g} m <= 2 * radius = {2 * self.radius:.4g} m)"
                )
        return out

    # -- scoring ------------------------------------------------------------------------------

    def score(self, references: ArrayLike) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Execute and score a population of references at once on this episode's course.

        Args:
            references: shape (N, T, 2) (or (T, 2)), metres; clipped to the action box like
                ``step`` does; NaN or inf raise ``ValueError``.

        Returns:
            rewards, shape (N,), and a dict of arrays with the ``step`` info keys, each with
            leading dimension N (``executed`` is (N, T, 2), ``gate_crossings`` (N, n_gates)).
        """
        clipped_refs, clipped = self._validate_references(references)
        if clipped_refs.ndim == 2:
            clipped_refs, clipped = clipped_refs[None], clipped[None]
        executed = self.controller.execute(clipped_refs, start=self.start, goal=self.goal)
        hit = discs_hit(executed, np.vstack(self.gates), self.radius)  # (N, n_bottles)
        n_down = hit.sum(axis=-1)
        crossings = np.stack(
            [gate_crossings(executed, g, self.radius) for g in self.gates], axis=-1
        )
        passed = crossings % 2 == 1
        ends = np.cumsum([len(g) for g in self.gates])[:-1]
        gate_hit = np.stack([h.any(axis=-1) for h in np.split(hit, ends, axis=-1)], axis=-1)
        missed = self.n_gates - passed.sum(axis=-1)
        length = path_length(executed)
        terms = {
            "reward_bottles": -BOTTLE_PENALTY * n_down.astype(np.float64),
            "reward_gates": -CROSS_PENALTY * missed.astype(np.float64),
            "reward_length": -LENGTH_PENALTY * length,
        }
        rewards = terms["reward_bottles"] + terms["reward_gates"] + terms["reward_length"]
        infos = {
            "executed": executed,
            "n_bottles_down": n_down,
            "gate_crossings": crossings,
            "gates_passed": passed,
            "subgoals": passed & ~gate_hit,
            "n_gates_missed": missed,
            "length": length,
            "success": (missed == 0) & (n_down == 0),
            "clipped": clipped,
            **terms,
        }
        return rewards, infos

    # -- episode hooks ------------------------------------------------------------------------

    def _reset_task(self, options: dict[str, Any] | None) -> tuple[np.ndarray, dict[str, Any]]:
        self._last_executed = None
        self._shifts = self.np_random.uniform(-self.gate_jitter, self.gate_jitter, self.n_gates)
        self.gates = [
            g + s * u
            for g, s, u in zip(self.nominal_gates, self._shifts, self._directions, strict=True)
        ]
        observation = np.concatenate([self.start, self.goal, *(g.ravel() for g in self.gates)])
        info = {
            "initial_trajectory": np.linspace(self.start, self.goal, self.horizon),
            "gates": [g.copy() for g in self.gates],
            "gate_shifts": self._shifts.copy(),
        }
        return observation, info

    def _execute(self, trajectory: np.ndarray) -> tuple[float, dict[str, Any]]:
        rewards, infos = self.score(trajectory[None])
        self._last_executed = infos["executed"][0]
        return float(rewards[0]), first_of_batch(infos)

    # -- rendering ----------------------------------------------------------------------------

    def render(self) -> np.ndarray | None:
        """Top view, an (H, W, 3) uint8 image: collision discs (light), bottles, start, goal
        and the last executed path (none before the first step). None without a render mode."""
        if self.render_mode is None:
            return None
        return top_view(np.vstack(self.gates), self.radius, self.start, self.goal, self.bounds,
                        self._last_executed)  # fmt: skip
