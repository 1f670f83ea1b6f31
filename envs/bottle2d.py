"""BottlePassing2D: pass between two aligned bottles in the plane (paper IV.C).

The task's facts: ``docs/environments.md``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from numpy.typing import ArrayLike

from rcnmp_opt.envs._base import EpisodicTrajectoryEnv
from rcnmp_opt.envs.controller import PDController
from rcnmp_opt.envs.geometry import bottle_reward_terms, discs_hit, gap_crossings, path_length

__all__ = ["BottlePassing2DEnv"]


def _point(value: ArrayLike, name: str) -> np.ndarray:
    p = np.asarray(value, dtype=np.float64)
    if p.shape != (2,) or not np.all(np.isfinite(p)):
        raise ValueError(f"{name} must be a finite (x, y) pair in metres, got {value!r}")
    return p


class BottlePassing2DEnv(EpisodicTrajectoryEnv):
    """Move from ``start`` to ``goal`` passing between two bottles without knocking them down.

    The reference trajectory (the action) is executed by the paper's PD controller started at
    ``start`` with goal ``goal``; the executed path is scored (paper eq. 4)::

        R = -2 * n_bottles_down - 4 * (1 - crossed) - 0.15 * length

    ``n_bottles_down`` counts the collision discs the executed path touches (segment-wise, so a
    fast path cannot jump over a disc); ``crossed`` is an odd number of crossings of the gap
    between the discs on the line joining the centres; ``length`` is in metres. ``success``:
    crossed and no bottle down. With the default geometry the straight line scores -8.12, the
    best paths (an S or a reverse S: the task is bimodal) about -0.13.

    Args:
        start: start position (x, y), metres.
        goal: goal position (x, y), metres.
        bottles: the two bottle centres, shape (2, 2), metres.
        radius: collision radius (m): standing bottle plus held bottle plus margin
            (paper: 3 + 3 + 0.5 cm), > 0; the discs must not overlap.
        horizon: number of time points ``T``.
        controller: the executing controller; default ``PDController()`` (paper eq. 3).
        action_margin: the action box is the bounding box of start, goal and the collision
            discs, widened by this much (m) on every side (default 0.3).
        render_mode: None or ``"rgb_array"`` (a top view drawn with matplotlib).

    Spaces:
        action: ``Box(lo, hi, shape=(T, 2), float64)`` with the box above per coordinate.
        observation: the constant task context ``(start, goal, bottle 1, bottle 2)`` flattened,
            shape (8,), in the same box.

    ``reset`` info: ``initial_trajectory``, the straight line start to goal, ``(T, 2)``.
    ``step`` info: ``executed`` ``(T, 2)``, ``n_bottles_down``, ``crossed``, ``crossings``,
    ``length``, ``success``, ``reward_bottles``, ``reward_cross``, ``reward_length``,
    ``clipped``. :meth:`score` computes the same for a whole population at once.

    >>> env = BottlePassing2DEnv()
    >>> _, info = env.reset(seed=0)
    >>> _, reward, *_, info = env.step(info["initial_trajectory"])
    >>> round(reward, 2), info["n_bottles_down"], info["crossed"]
    (-8.12, 2, False)

    Version history:
        - v0: first version (paper IV.C geometry, PD controller, segment-wise collisions).
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 4}  # noqa: RUF012
    task_family = "bottle_passing"

    def __init__(
        self,
        start: ArrayLike = (0.5, -0.4),
        goal: ArrayLike = (0.5, 0.4),
        bottles: ArrayLike = ((0.5, -0.2), (0.5, 0.0)),
        radius: float = 0.065,
        horizon: int = 200,
        controller: PDController | None = None,
        action_margin: float = 0.3,
        render_mode: str | None = None,
    ) -> None:
        self.start, self.goal = _point(start, "start"), _point(goal, "goal")
        self.bottles = np.asarray(bottles, dtype=np.float64)
        if self.bottles.shape != (2, 2) or not np.all(np.isfinite(self.bottles)):
            raise ValueError(
                f"bottles must be two finite (x, y) centres, shape (2, 2), got {bottles!r}"
            )
        if not (np.isfinite(radius) and radius > 0):
            raise ValueError(f"radius must be positive and finite, got {radius!r}")
        self.radius = float(radius)
        separation = float(np.linalg.norm(self.bottles[1] - self.bottles[0]))
        if not separation > 2 * self.radius:
            raise ValueError(
                f"the collision discs overlap (centre distance {separation:.4g} m <= "
                f"2 * radius = {2 * self.radius:.4g} m): there is no gap to pass"
            )
        if not (np.isfinite(action_margin) and action_margin > 0):
            raise ValueError(f"action_margin must be positive, got {action_margin!r}")
        if controller is None:
            controller = PDController()
        elif not isinstance(controller, PDController):
            raise ValueError(f"controller must be None or a PDController, got {controller!r}")
        self.controller = controller
        scene = np.vstack([self.start, self.goal, self.bottles - radius, self.bottles + radius])
        self.bounds = np.stack([scene.min(0) - action_margin, scene.max(0) + action_margin])
        """Action box (2, 2): rows (x, y) minimum and maximum, metres."""
        super().__init__(
            horizon=horizon, dim=2, low=self.bounds[0], high=self.bounds[1], render_mode=render_mode
        )
        self.observation_space = spaces.Box(
            low=np.tile(self.bounds[0], 4), high=np.tile(self.bounds[1], 4), dtype=np.float64
        )
        self._last_executed: np.ndarray | None = None

    # -- scoring ------------------------------------------------------------------------------

    def score(self, references: ArrayLike) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Execute and score a population of references at once (no episode bookkeeping).

        Args:
            references: shape (N, T, 2) (or (T, 2)), metres; clipped to the action box like
                ``step`` does; NaN or inf raise ``ValueError``.

        Returns:
            rewards, shape (N,), and a dict of arrays with the ``step`` info keys, each with
            leading dimension N (``executed`` is (N, T, 2)).
        """
        clipped_refs, clipped = self._validate_references(references)
        executed = self.controller.execute(clipped_refs, start=self.start, goal=self.goal)
        n_down = discs_hit(executed, self.bottles, self.radius).sum(axis=-1)
        crossings = gap_crossings(executed, self.bottles, self.radius)
        crossed = crossings % 2 == 1
        length = path_length(executed)
        terms = bottle_reward_terms(n_down, crossed, length)
        rewards = terms["reward_bottles"] + terms["reward_cross"] + terms["reward_length"]
        infos = {
            "executed": executed,
            "n_bottles_down": n_down,
            "crossed": crossed,
            "crossings": crossings,
            "length": length,
            "success": crossed & (n_down == 0),
            "clipped": clipped,
            **terms,
        }
        return rewards, infos

    # -- episode hooks ------------------------------------------------------------------------

    def _observation_vector(self) -> np.ndarray:
        return np.concatenate([self.start, self.goal, self.bottles.ravel()])

    def _reset_task(self, options: dict[str, Any] | None) -> tuple[np.ndarray, dict[str, Any]]:
        self._last_executed = None
        line = np.linspace(self.start, self.goal, self.horizon)
        return self._observation_vector(), {"initial_trajectory": line}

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
        return top_view(self.bottles, self.radius, self.start, self.goal, self.bounds,
                        self._last_executed)  # fmt: skip


def first_of_batch(infos: dict[str, np.ndarray]) -> dict[str, Any]:
    """The info of a batch's first rollout, from :meth:`score`'s arrays: numbers as Python
    scalars, arrays as copies."""
    out: dict[str, Any] = {}
    for key, values in infos.items():
        v = np.asarray(values)[0]
        out[key] = v.item() if np.ndim(v) == 0 else np.array(v)
    return out


def top_view(
    bottles: ArrayLike,
    radius: float,
    start: ArrayLike,
    goal: ArrayLike,
    bounds: np.ndarray,
    path: np.ndarray | None,
) -> np.ndarray:
    """A planar scene as an (H, W, 3) uint8 image: collision discs of ``radius`` (light) around
    the bottles (n, 2), start, goal and the executed ``path`` (T, 2) if any."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle

    fig = Figure(figsize=(4, 4), dpi=100)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    bottle_radius = min(0.03, 0.5 * radius)  # drawn size only (paper: 3 cm bottles)
    for c in np.asarray(bottles, dtype=np.float64).reshape(-1, 2):
        ax.add_patch(Circle(tuple(c), radius, color="tab:gray", alpha=0.3, lw=0))
        ax.add_patch(Circle(tuple(c), bottle_radius, color="black"))
    if path is not None:
        ax.plot(*np.asarray(path).T, color="tab:blue", lw=1.5)
    ax.plot(*np.asarray(start), "o", color="tab:green", label="start")
    ax.plot(*np.asarray(goal), "*", color="tab:red", ms=10, label="goal")
    ax.set_xlim(float(bounds[0, 0]), float(bounds[1, 0]))
    ax.set_ylim(float(bounds[0, 1]), float(bounds[1, 1]))
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="upper right", fontsize="small")
    fig.tight_layout()
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()
