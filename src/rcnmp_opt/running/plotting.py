"""Figures of run folders: learning curves and final populations (matplotlib, Agg backend).

:func:`plot_dir` takes a run folder (written by :func:`rcnmp_opt.running.runner.optimize`) or a
folder of runs (written by ``rcnmp-opt compare``) and writes ``learning_curve.png`` (best reward vs
rollouts; mean with a standard-error band over seeds; for RC-NMP runs a second row with the
conditional fidelity logged per generation; a last row with the step size, where the runs logged
one) and ``population.png`` (the last
generation's executed paths over the scene: bottles with their collision discs, start and goal,
the two S modes in two colours; or the trajectories and the via points).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rcnmp_opt.core.rollout import rollout
from rcnmp_opt.running.results import best_curve, fidelity_curve, mean_curve, step_size_curve
from rcnmp_opt.running.rundir import RunData, find_runs, load_run

__all__ = [
    "LEARNING_CURVE_FILE",
    "POPULATION_PLOT_FILE",
    "draw_bottle_population",
    "draw_trajectory_population",
    "draw_via_point_population",
    "pass_modes",
    "plot_dir",
    "plot_learning_curves",
    "plot_populations",
    "scene_of",
]

LEARNING_CURVE_FILE = "learning_curve.png"
POPULATION_PLOT_FILE = "population.png"

_BOTTLE_RADIUS = 0.03  # m, drawn size of a standing bottle (paper: 3 cm)
_MODE_STYLE = {
    "S": ("tab:blue", "S: bottle 1 on its left"),
    "reverse S": ("tab:orange", "reverse S: bottle 1 on its right"),
    "no crossing": ("tab:gray", "gap not crossed"),
}


def _figure(n_rows: int, n_cols: int, size: tuple[float, float]) -> tuple[Any, np.ndarray]:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(size[0] * n_cols, size[1] * n_rows), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(n_rows, n_cols, squeeze=False)
    return fig, axes


def _short(env_id: str) -> str:
    return env_id.split("/")[-1]


# ------------------------------------------------------------------------------- scenes


def scene_of(run: RunData) -> dict[str, Any] | None:
    """The task a run optimized, rebuilt from its ``config.json``.

    Returns:
        ``{"kind": "bottles", "start" (2,), "goal" (2,), "bottles" (2, 2), "radius", "bounds"
        (2, 2)}`` (metres), ``{"kind": "via", "via_points" (n, 1 + d), "horizon"}``, or None
        when the environment cannot be made here or is of another kind. With a ``best.npy``,
        also ``"best_path"`` (T, d) (its executed path), ``"best_reward"`` and
        ``"best_success"``.
    """
    import gymnasium as gym

    import rcnmp_opt  # noqa: F401  (registers the ids)

    env_cfg = run.config.get("env", {})
    try:
        env = gym.make(env_cfg["id"], **(env_cfg.get("kwargs") or {}))
    except Exception:
        return None
    try:
        best: dict[str, Any] = {}
        if run.best is not None:
            try:
                r = rollout(env, run.best, seed=run.seed)
                best = {"best_path": r.info["executed"], "best_reward": r.reward}
                best["best_success"] = r.success
            except Exception:
                best = {}
        _, info = env.reset(seed=run.seed)
        u: Any = env.unwrapped
        if all(hasattr(u, a) for a in ("start", "goal", "bottles", "radius")):
            bottles = np.asarray(info.get("bottle_positions", u.bottles), dtype=np.float64)
            return {
                "kind": "bottles",
                "start": np.asarray(u.start),
                "goal": np.asarray(u.goal),
                "bottles": bottles,
                "radius": float(u.radius),
                "bounds": np.asarray(getattr(u, "bounds", None)),
                **best,
            }
        if "via_points" in info:
            return {
                "kind": "via",
                "via_points": np.asarray(info["via_points"]),
                "horizon": u.horizon,
                **best,
            }
        return None
    finally:
        env.close()


def pass_modes(paths: np.ndarray, bottles: np.ndarray) -> list[str]:
    """How each planar path (N, T, 2) passes the two bottles (2, 2): ``"S"``, ``"reverse S"``
    or ``"no crossing"`` (both bottles on the same side; NaN paths too).

    The side of bottle ``j`` is the sign of the path's offset, perpendicular to the line through
    the centres, where the path is level with bottle ``j`` along that line. A path that passes
    between the bottles has them on opposite sides; ``"S"`` has bottle 1 on its left.
    """
    b = np.asarray(bottles, dtype=np.float64)
    u = (b[1] - b[0]) / np.linalg.norm(b[1] - b[0])
    normal = np.array([-u[1], u[0]])
    modes = []
    for path in np.asarray(paths, dtype=np.float64):
        if not np.all(np.isfinite(path)):
            modes.append("no crossing")
            continue
        sides = []
        for c in b:
            along = (path - c) @ u
            k = int(np.argmin(np.abs(along)))
            sides.append(np.sign((path[k] - c) @ normal))
        if sides[0] != sides[1] and sides[0] != 0:
            modes.append("S" if sides[0] < 0 else "reverse S")  # bottle 1 left of the path
        else:
            modes.append("no crossing")
    return modes


def draw_bottle_population(
    ax: Any, scene: dict[str, Any], population: dict[str, np.ndarray], title: str = ""
) -> None:
    """Executed paths over the planar scene, coloured by pass mode, the best one in black."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle

    paths = population["executed"]
    rewards = np.where(population["failed"], -np.inf, population["rewards"])
    success = population["success"]
    modes = pass_modes(paths, scene["bottles"])
    crossed = population.get("info_crossed")
    if crossed is not None:  # the environment's own verdict (odd number of gap crossings)
        modes = [m if c else "no crossing" for m, c in zip(modes, crossed, strict=True)]
    for path, mode, ok in zip(paths, modes, success, strict=True):
        if not np.all(np.isfinite(path)):
            continue
        color = _MODE_STYLE[mode][0]
        style = dict(lw=1.8, alpha=0.95, zorder=3) if ok else dict(lw=0.7, alpha=0.4, zorder=2)
        ax.plot(*path.T, color=color, **style)
    handles = []
    for mode, (color, label) in _MODE_STYLE.items():
        n = modes.count(mode)
        if n:
            n_ok = sum(1 for m, ok in zip(modes, success, strict=True) if m == mode and ok)
            extra = f" ({n_ok} successful)" if mode != "no crossing" else ""
            handles.append(Line2D([], [], color=color, lw=1.5, label=f"{label}: {n}{extra}"))
    if np.isfinite(rewards).any():
        best = int(np.argmax(rewards))
        ax.plot(*paths[best].T, color="black", lw=2.2, ls="--", zorder=4)
        handles.append(
            Line2D(
                [],
                [],
                color="black",
                lw=2.2,
                ls="--",
                label=f"best of the generation: reward {rewards[best]:.3f}",
            )
        )
    if "best_path" in scene:
        ax.plot(*np.asarray(scene["best_path"]).T, color="magenta", lw=2.4, zorder=4)
        ok = "successful" if scene["best_success"] else "not successful"
        handles.append(
            Line2D(
                [],
                [],
                color="magenta",
                lw=2.4,
                label=f"best of the run: reward {scene['best_reward']:.3f} ({ok})",
            )
        )
    for i, c in enumerate(scene["bottles"]):
        ax.add_patch(Circle(tuple(c), scene["radius"], color="tab:red", alpha=0.25, lw=0, zorder=1))
        ax.add_patch(
            Circle(tuple(c), min(_BOTTLE_RADIUS, scene["radius"]), color="darkred", zorder=3)
        )
        ax.text(
            c[0] + scene["radius"] + 0.01,
            c[1],
            f"bottle {i + 1}",
            fontsize="x-small",
            va="center",
            zorder=5,
        )
    ax.plot(*scene["start"], "o", color="tab:green", ms=8, zorder=5)
    ax.plot(*scene["goal"], "*", color="tab:purple", ms=13, zorder=5)
    handles += [
        Line2D([], [], ls="", marker="o", color="tab:green", label="start"),
        Line2D([], [], ls="", marker="*", color="tab:purple", ms=10, label="goal"),
        Line2D([], [], ls="", marker="o", color="darkred", ms=6, label="bottle (r = 3 cm)"),
        Line2D(
            [],
            [],
            ls="",
            marker="o",
            color="tab:red",
            alpha=0.35,
            ms=10,
            label=f"collision disc (r = {100 * scene['radius']:.1f} cm)",
        ),
    ]
    bounds = scene.get("bounds")
    if bounds is not None and np.shape(bounds) == (2, 2):
        ax.set_xlim(bounds[0, 0], bounds[1, 0])
        ax.set_ylim(bounds[0, 1], bounds[1, 1])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.25)
    ax.legend(
        handles=handles,
        loc="upper center",
        bbox_to_anchor=(0.5, -0.1),
        ncol=2,
        fontsize="x-small",
        frameon=False,
    )
    n_ok = int(np.sum(success))
    ax.set_title(f"{title}\n{len(paths)} executed paths, {n_ok} successful", fontsize="small")


def draw_via_point_population(
    ax: Any, scene: dict[str, Any], population: dict[str, np.ndarray], title: str = ""
) -> None:
    """Trajectories vs normalized time coloured by reward, the via points as crosses."""
    from matplotlib import colormaps
    from matplotlib.colors import Normalize
    from matplotlib.lines import Line2D

    paths = population["executed"]
    if not np.isfinite(paths).all():
        paths = np.where(np.isfinite(paths), paths, population["trajectories"])
    rewards = np.where(population["failed"], np.nan, population["rewards"])
    t = np.linspace(0.0, 1.0, paths.shape[1])
    finite = rewards[np.isfinite(rewards)]
    norm = Normalize(finite.min(), finite.max()) if finite.size else Normalize(0, 1)
    cmap = colormaps["viridis"]
    for path, r in zip(paths, rewards, strict=True):
        color = cmap(norm(r)) if np.isfinite(r) else "lightgray"
        ax.plot(t, path, color=color, lw=0.8, alpha=0.6)
    handles = []
    if finite.size:
        best = int(np.nanargmax(rewards))
        ax.plot(t, paths[best], color="black", lw=2.0)
        handles.append(
            Line2D(
                [],
                [],
                color="black",
                lw=2,
                label=f"best of the generation: reward {rewards[best]:.3f}",
            )
        )
    vp = scene["via_points"]
    horizon = scene["horizon"]
    for j in range(1, vp.shape[1]):
        ax.plot(
            vp[:, 0] / (horizon - 1), vp[:, j], "X", color="tab:red", ms=10, mec="white", zorder=5
        )
    if "best_path" in scene:
        ax.plot(t, np.asarray(scene["best_path"]), color="magenta", lw=2.2, zorder=4)
        label = f"best of the run: reward {scene['best_reward']:.3f}"
        handles.append(Line2D([], [], color="magenta", lw=2.2, label=label))
    handles.append(Line2D([], [], ls="", marker="X", color="tab:red", ms=9, label="via points"))
    from matplotlib.cm import ScalarMappable

    cbar = ax.figure.colorbar(ScalarMappable(norm, cmap), ax=ax, fraction=0.05, pad=0.02)
    cbar.set_label("reward", fontsize="small")
    ax.set_xlabel("normalized time t")
    ax.set_ylabel("position (task units)")
    ax.grid(alpha=0.25)
    ax.legend(handles=handles, loc="best", fontsize="x-small")
    ax.set_title(f"{title}\n{len(paths)} trajectories", fontsize="small")


_MAX_DIMS = 6  # dimensions drawn by draw_trajectory_population


def draw_trajectory_population(
    ax: Any, population: dict[str, np.ndarray], title: str, best: np.ndarray | None = None
) -> None:
    """Any task: each dimension of the generation's trajectories against normalized time, one
    strip per dimension (the first six), coloured by reward, the generation's best in black and
    the run's ``best`` (T, d) in magenta."""
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.lines import Line2D

    trajs = np.asarray(population["trajectories"], dtype=np.float64)  # (N, T, d)
    rewards = np.where(population["failed"], np.nan, population["rewards"])
    finite = rewards[np.isfinite(rewards)]
    norm = Normalize(finite.min(), finite.max()) if finite.size else Normalize(0, 1)
    cmap = colormaps["viridis"]
    t = np.linspace(0.0, 1.0, trajs.shape[1])
    d = min(trajs.shape[2], _MAX_DIMS)
    ax.set_axis_off()
    ax.set_title(
        f"{title}\n{len(trajs)} trajectories"
        + (f" (first {d} of {trajs.shape[2]} dimensions)" if trajs.shape[2] > d else ""),
        fontsize="small",
    )
    top = int(np.nanargmax(rewards)) if finite.size else None
    for j in range(d):
        strip = ax.inset_axes((0.0, 1.0 - (j + 1) / d, 1.0, 1.0 / d - 0.03))
        for traj, r in zip(trajs, rewards, strict=True):
            color = cmap(norm(r)) if np.isfinite(r) else "lightgray"
            strip.plot(t, traj[:, j], color=color, lw=0.7, alpha=0.6)
        if top is not None:
            strip.plot(t, trajs[top, :, j], color="black", lw=1.8)
        if best is not None and np.shape(best) == trajs.shape[1:]:
            strip.plot(t, best[:, j], color="magenta", lw=1.8)
        strip.set_ylabel(f"dim {j}", fontsize="x-small")
        strip.tick_params(labelsize="x-small")
        strip.grid(alpha=0.25)
        if j < d - 1:
            strip.set_xticklabels([])
        else:
            strip.set_xlabel("normalized time t", fontsize="small")
    handles = []
    if top is not None:
        handles.append(
            Line2D(
                [], [], color="black", lw=1.8, label=f"best of the generation: {rewards[top]:.4g}"
            )
        )
    if best is not None:
        handles.append(Line2D([], [], color="magenta", lw=1.8, label="best of the run"))
    if handles:
        ax.legend(handles=handles, loc="upper right", fontsize="x-small", framealpha=0.8)
    cbar = ax.figure.colorbar(ScalarMappable(norm, cmap), ax=ax, fraction=0.05, pad=0.02)
    cbar.set_label("reward", fontsize="small")


def _draw_population(ax: Any, run: RunData, title: str) -> None:
    pop = run.population
    if pop is None:
        ax.text(0.5, 0.5, "no population saved", ha="center", transform=ax.transAxes)
        ax.set_title(title, fontsize="small")
        ax.set_axis_off()
        return
    title = f"{title} · generation {int(pop['generation'])}"
    scene = scene_of(run)
    if scene is not None and scene["kind"] == "bottles" and pop["executed"].shape[-1] == 2:
        draw_bottle_population(ax, scene, pop, title)
    elif scene is not None and scene["kind"] == "via":
        draw_via_point_population(ax, scene, pop, title)
    else:  # any other task: the trajectories themselves
        draw_trajectory_population(ax, pop, title, run.best)


# ------------------------------------------------------------------------------- figures


def _groups(runs: Sequence[RunData]) -> dict[str, dict[str, list[RunData]]]:
    out: dict[str, dict[str, list[RunData]]] = {}
    for r in runs:
        out.setdefault(r.env_id, {}).setdefault(r.algorithm, []).append(r)
    return out


def plot_learning_curves(runs: Sequence[RunData], path: str | os.PathLike[str]) -> Path:
    """Best reward so far vs rollouts: one panel per environment, one line per algorithm (the
    mean over seeds with a band of one standard error). A single run also shows each
    generation's mean reward. When runs logged the conditional fidelity (RC-NMP), a second row
    shows it below each panel: at the best reward (solid, mean over seeds) and at the median
    reward (dotted), with the spread of the decoded samples at the best reward (dashed). When
    runs logged a step size (RC-NMP, CMA-ES, REPS, DREPS), a last row shows it as a share of
    its first, on a log scale."""
    groups = _groups(runs)
    has_fidelity = any(fidelity_curve(r)[0].size for r in runs)
    has_steps = any(step_size_curve(r)[0].size for r in runs)
    fig, axes = _figure(1 + has_fidelity + has_steps, len(groups), (6.0, 4.2))
    colors: dict[str, str] = {}
    palette = [f"C{i}" for i in range(10)]
    for ax, (env_id, algos) in zip(axes[0], groups.items(), strict=True):
        n_seeds = set()
        for algo, members in algos.items():
            color = colors.setdefault(algo, palette[len(colors) % len(palette)])
            grid, mean, se, _ = mean_curve([best_curve(r) for r in members])
            n_seeds.add(len(members))
            label = f"{algo} ({len(members)} seed{'s' if len(members) > 1 else ''})"
            ax.plot(grid, mean, color=color, lw=1.8, marker=".", ms=4, label=label)
            if np.isfinite(se).any():
                ax.fill_between(grid, mean - se, mean + se, color=color, alpha=0.2, lw=0)
            if len(members) == 1:
                run = members[0]
                x = [row["evaluations"] for row in run.history]
                y = [
                    np.nan if row["mean_reward"] is None else row["mean_reward"]
                    for row in run.history
                ]
                ax.plot(
                    x,
                    y,
                    "o:",
                    color=color,
                    ms=3,
                    lw=0.8,
                    alpha=0.6,
                    label=f"{algo}: generation mean",
                )
                if run.first_success is not None:
                    ax.axvline(
                        run.first_success,
                        color=color,
                        ls="--",
                        lw=0.8,
                        alpha=0.8,
                        label=f"{algo}: first success ({run.first_success} rollouts)",
                    )
        ax.set_title(_short(env_id), fontsize="medium")
        ax.set_xlim(left=0)
        ax.set_xlabel("rollouts")
        ax.set_ylabel("best reward so far (higher is better)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize="x-small", loc="lower right")
        column = list(groups).index(env_id)
        if has_fidelity:
            _draw_fidelity(axes[1, column], algos, colors)
        if has_steps:
            _draw_step_sizes(axes[-1, column], algos, colors)
    many = any(len(m) > 1 for a in groups.values() for m in a.values())
    fig.suptitle(
        "Learning curves" + (": mean ± standard error over seeds" if many else ""),
        fontsize="medium",
    )
    fig.savefig(path)
    return Path(path)


def _draw_step_sizes(ax: Any, algos: dict[str, list[RunData]], colors: dict[str, str]) -> None:
    """Each algorithm's step size as a share of its first (mean over seeds), log scale."""
    drawn = False
    for algo, members in algos.items():
        curves = [c for c in (step_size_curve(r) for r in members) if c[0].size]
        if curves:
            grid, mean, _, _ = mean_curve(curves)
            ax.plot(grid, mean, color=colors[algo], lw=1.5, drawstyle="steps-post", label=algo)
            drawn = True
    ax.set_xlim(left=0)
    ax.set_xlabel("rollouts")
    ax.set_ylabel("step size / its first")
    ax.set_title(
        "step size for the next generation, in each algorithm's own units, as a share of its first",
        fontsize="x-small",
    )
    ax.grid(alpha=0.3)
    if drawn:
        ax.set_yscale("log")
        ax.legend(fontsize="x-small", loc="lower left")
    else:
        ax.text(0.5, 0.5, "not logged by these algorithms", ha="center", transform=ax.transAxes)


def _draw_fidelity(ax: Any, algos: dict[str, list[RunData]], colors: dict[str, str]) -> None:
    """Conditional fidelity against rollouts, one colour per algorithm that logged it."""
    styles = (
        (1.0, "distance", "-", "at the best reward"),
        (0.5, "distance", ":", "at the median reward"),
        (1.0, "spread", "--", "spread at the best reward"),
    )
    drawn = False
    for algo, members in algos.items():
        for quantile, key, ls, what in styles:
            curves = [fidelity_curve(r, quantile, key) for r in members]
            curves = [c for c in curves if c[0].size]
            if not curves:
                continue
            grid, mean, se, _ = mean_curve(curves)
            ax.plot(grid, mean, ls, color=colors[algo], lw=1.5, label=f"{algo}: {what}")
            if key == "distance" and quantile == 1.0 and np.isfinite(se).any():
                ax.fill_between(grid, mean - se, mean + se, color=colors[algo], alpha=0.2, lw=0)
            drawn = True
    ax.set_xlim(left=0)
    ax.set_xlabel("rollouts")
    ax.set_ylabel("distance to the buffer's trajectories\nof that reward (trajectory units)")
    ax.set_title(
        "RC-NMP conditional fidelity: does the reward condition steer the model?\n"
        "what the model decodes at a reward vs the tried trajectories of that reward\n"
        "(lower: closer; docs/method.md)",
        fontsize="x-small",
    )
    ax.grid(alpha=0.3)
    if drawn:
        ax.set_ylim(bottom=0)
        ax.legend(fontsize="x-small", loc="upper right")
    else:
        ax.text(0.5, 0.5, "not logged by these algorithms", ha="center", transform=ax.transAxes)


def plot_populations(runs: Sequence[RunData], path: str | os.PathLike[str]) -> Path:
    """The final population of each environment x algorithm (its lowest seed): one panel each."""
    groups = _groups(runs)
    n_cols = max(len(a) for a in groups.values())
    fig, axes = _figure(len(groups), n_cols, (5.6, 6.2))
    for row, (env_id, algos) in enumerate(groups.items()):
        for col in range(n_cols):
            ax = axes[row, col]
            if col >= len(algos):
                ax.set_axis_off()
                continue
            algo, members = list(algos.items())[col]
            run = min(members, key=lambda r: (r.seed is None, r.seed))
            _draw_population(ax, run, f"{_short(env_id)} · {algo} · seed {run.seed}")
    fig.suptitle("Final population", fontsize="medium")
    fig.savefig(path)
    return Path(path)


def plot_dir(path: str | os.PathLike[str]) -> list[Path]:
    """Write ``learning_curve.png`` and ``population.png`` into ``path`` (a run folder or a
    folder of runs) and return their paths; ``ValueError`` if it holds no run."""
    root = Path(path)
    runs = [load_run(p) for p in find_runs(root)]
    runs = [r for r in runs if r.history]
    if not runs:
        raise ValueError(
            f"{root} holds no run with history (looked for config.json + history.jsonl)"
        )
    written = [plot_learning_curves(runs, root / LEARNING_CURVE_FILE)]
    if any(r.population is not None for r in runs):
        written.append(plot_populations(runs, root / POPULATION_PLOT_FILE))
    return written
