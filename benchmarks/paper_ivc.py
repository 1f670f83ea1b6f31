"""Paper IV.C, bottle passing: successes, rollouts to first success, learning curves (Fig. 6).

BottlePassing2D (``rcnmp/BottlePassing2D-v0``): RC-NMP, its published preset
(:meth:`~rcnmp_opt.RCNMPConfig.paper`), DREPS, REPS, CMA-ES and PPO, registry defaults, on seeds
``0 .. seeds-1`` (the optimizer's seed and every rollout's ``reset`` seed), each for the same
rollout budget (400: RC-NMP's 10 generations of 40). ``--long-budget N`` adds DREPS and REPS
runs of N rollouts (their default 50 rollouts per update, as in the paper's DREPS/REPS curves,
which reach their maximum after about 50 updates: N = 2500). BottlePassingUR10
(``rcnmp/BottlePassingUR10-v0``): RC-NMP, CMA-ES and DREPS on ``--ur10-seeds`` seeds.

Writes, per environment, under ``--out`` (default ``benchmarks/results``) in ``ivc_2d/`` and
``ivc_ur10/``:

- ``summary.csv`` / ``summary.md``: per method, runs, successes within 400 rollouts (and within
  the run's budget), median rollouts to the first success (over the runs that succeeded), best
  reward after 400 rollouts and at the end (mean ± standard error), seconds per run;
- ``learning_curve.png``: best reward so far vs rollouts (mean ± s.e. over seeds) and the share
  of seeds that have succeeded (paper Fig. 6 style);
- ``population.png``: each method's final population on its first seed, over the scene;
- ``best_paths.png``: each method's best executed path of every seed, coloured by pass mode
  (S or reverse S: both modes of the task);
- ``runs/<method>/seed<k>/``: run folders (git-ignored), one
  :class:`rcnmp_opt.running.sweep.Job` each, reused when finished by the same job and package
  code (the sweep's ``job.json``; see ``paper_ivb.py``).

    .venv/bin/python benchmarks/paper_ivc.py --full    # 50 seeds 2D (~21 min), 10 UR10 (~5 min)
    .venv/bin/python benchmarks/paper_ivc.py --small   # 4 seeds 2D, 2 UR10, 200 rollouts (~2 min)
    .venv/bin/python benchmarks/paper_ivc.py --full --long-budget 2500 --ur10-seeds 0

``--small`` writes to ``runs/paper`` unless ``--out`` is given. The runs go through the
package's sweep (:func:`rcnmp_opt.running.sweep.run_sweep`), the tables and figures through the
helpers of ``_common.py`` beside this file, as in ``paper_ivb.py``.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from _common import (
    Job,
    Method,
    command_line,
    figure,
    machine_line,
    plot_band,
    run_jobs,
    save_png,
    standard_error,
    write_csv,
)

ENV_2D, ENV_UR10 = "rcnmp/BottlePassing2D-v0", "rcnmp/BottlePassingUR10-v0"
WINDOW = 400
"""Rollouts within which successes are counted (the paper: RC-NMP's 10 generations)."""

METHODS: dict[str, Method] = {
    "rcnmp": Method("RC-NMP", "rcnmp"),
    "rcnmp-paper": Method("RC-NMP (paper preset)", "rcnmp", preset="paper"),
    "dreps": Method("DREPS", "dreps"),
    "reps": Method("REPS", "reps"),
    "cmaes": Method("CMA-ES", "cmaes"),
    "ppo": Method("PPO", "ppo"),
    "dreps-long": Method("DREPS (long run)", "dreps"),
    "reps-long": Method("REPS (long run)", "reps"),
}
"""Method key -> definition; ``*-long`` runs get ``--long-budget`` rollouts."""

DEFAULT_2D = "rcnmp,rcnmp-paper,dreps,reps,cmaes,ppo"
DEFAULT_UR10 = "rcnmp,cmaes,dreps"


# ------------------------------------------------------------------------------- results


def _best_at(run: Any, rollouts: int) -> float:
    """Best reward after ``rollouts`` rollouts (the last history row at or before them)."""
    rows = [r for r in run.history if r["evaluations"] <= rollouts and r["best_reward"] is not None]
    return float(rows[-1]["best_reward"]) if rows else -math.inf


def summary_rows(
    jobs: Sequence[tuple[str, Job]], keys: Sequence[str], window: int
) -> list[dict[str, Any]]:
    """One row per method over its seeds."""
    from rcnmp_opt.running.rundir import load_run

    out = []
    for key in keys:
        runs = [load_run(j.out) for k, j in jobs if k == key]
        if not runs:
            continue
        firsts = [r.first_success for r in runs if r.first_success is not None]
        at_window = [_best_at(r, window) for r in runs]
        final = [r.best_reward for r in runs]
        out.append(
            {
                "method": key,
                "label": METHODS[key].label,
                "env": runs[0].env_id,
                "runs": len(runs),
                "budget": int(runs[0].config["budget"]),
                f"successes_within_{window}": sum(f <= window for f in firsts),
                "successes_within_budget": len(firsts),
                "median_rollouts_to_success": float(statistics.median(firsts)) if firsts else "",
                f"best_reward_at_{window}_mean": float(np.mean(at_window)),
                f"best_reward_at_{window}_se": standard_error(at_window),
                "final_best_reward_mean": float(np.mean(final)),
                "final_best_reward_se": standard_error(final),
                "seconds_mean": float(np.mean([r.history[-1]["wall_time"] for r in runs])),
            }
        )
    return out


def _pm(mean: float, se: float) -> str:
    return f"{mean:.3f}" + ("" if math.isnan(se) else f" ± {se:.3f}")


def markdown(table: Sequence[dict[str, Any]], window: int, title: str, footer: str) -> str:
    """``summary.md``: one row per method (with columns for the whole budget when a method ran
    longer than ``window`` rollouts)."""
    longer = any(r["budget"] > window for r in table)
    head = f"| method | runs | rollouts per run | successes within {window} "
    head += "| successes within the budget " if longer else ""
    head += "| median rollouts to first success "
    head += f"| best reward at {window} (mean ± s.e.) " if longer else ""
    head += "| final best reward (mean ± s.e.) | s per run |"
    n_cols = head.count("|") - 1
    lines = [f"# {title}", "", footer, "", head, "|---|" + "---:|" * (n_cols - 1)]
    for r in table:
        med = r["median_rollouts_to_success"]
        cells = [r["label"], str(r["runs"]), str(r["budget"]), str(r[f"successes_within_{window}"])]
        if longer:
            cells.append(str(r["successes_within_budget"]))
        cells.append("—" if med == "" else f"{med:g}")
        if longer:
            cells.append(_pm(r[f"best_reward_at_{window}_mean"], r[f"best_reward_at_{window}_se"]))
        cells += [_pm(r["final_best_reward_mean"], r["final_best_reward_se"])]
        cells.append(f"{r['seconds_mean']:.1f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------- figures


def plot_curves(
    jobs: Sequence[tuple[str, Job]], keys: Sequence[str], window: int, title: str, path: Path
) -> None:
    """Best reward so far and the share of seeds with a success, vs rollouts."""
    from rcnmp_opt.running.results import best_curve
    from rcnmp_opt.running.rundir import load_run

    fig, axes = figure((5.4, 4.2), 1, 2)
    ax, ax_s = axes[0]
    longest = max(j.budget for k, j in jobs if k in keys)
    for key in keys:
        runs = [load_run(j.out) for k, j in jobs if k == key]
        if not runs:
            continue
        color = f"C{list(METHODS).index(key)}"  # one colour per method, whichever are drawn
        label = f"{METHODS[key].label} ({len(runs)} seeds)"
        style = {"lw": 2.4} if key == "rcnmp" else {"lw": 1.5}
        if key.endswith("-long"):
            style["ls"] = "--"
        plot_band(ax, [best_curve(r) for r in runs], label, color, **style)
        grid = np.arange(0, max(j.budget for k, j in jobs if k == key) + 1)
        firsts = np.array([math.inf if r.first_success is None else r.first_success for r in runs])
        share = (firsts[None, :] <= grid[:, None]).mean(axis=1)
        ax_s.plot(grid, share, color=color, label=label, **style)
    for a in (ax, ax_s):
        a.set_xlim(0, longest)
        a.set_xlabel("rollouts")
        a.grid(alpha=0.3)
        if longest > window:
            a.axvline(window, color="black", lw=0.8, ls=":")
    ax.set_ylabel("best reward so far (higher is better)")
    ax.set_title("best reward: mean ± s.e. over seeds", fontsize="medium")
    ax_s.set_ylim(-0.02, 1.02)
    ax_s.set_ylabel("share of seeds with a success so far")
    ax_s.set_title("success (passed between the bottles, none down)", fontsize="medium")
    ncol = min(4, len(ax.get_legend_handles_labels()[0]))
    fig.legend(
        *ax.get_legend_handles_labels(), loc="outside lower center", ncol=ncol, frameon=False
    )
    fig.suptitle(title, fontsize="medium")
    save_png(fig, path)


def plot_population(jobs: Sequence[tuple[str, Job]], keys: Sequence[str], path: Path) -> None:
    """Each method's final population on its lowest seed, over the scene."""
    from rcnmp_opt.running.plotting import draw_bottle_population, scene_of
    from rcnmp_opt.running.rundir import load_run

    chosen = []
    for key in keys:
        mine = [j for k, j in jobs if k == key]
        if mine:
            chosen.append((key, min(mine, key=lambda j: j.seed)))
    n_cols = min(3, len(chosen))
    n_rows = math.ceil(len(chosen) / n_cols)
    fig, axes = figure((4.8, 6.2), n_rows, n_cols, dpi=80)
    for ax in axes.flat[len(chosen) :]:
        ax.set_axis_off()
    for ax, (key, job) in zip(axes.flat, chosen, strict=False):
        run = load_run(job.out)
        scene = scene_of(run)
        if run.population is None or scene is None:
            ax.set_axis_off()
            continue
        gen = int(run.population["generation"])
        draw_bottle_population(
            ax, scene, run.population, f"{METHODS[key].label} · seed {job.seed} · generation {gen}"
        )
    save_png(fig, path)


def plot_best_paths(jobs: Sequence[tuple[str, Job]], keys: Sequence[str], path: Path) -> None:
    """Each method's best executed path of every seed, coloured by pass mode."""
    import gymnasium as gym
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle

    import rcnmp_opt
    from rcnmp_opt.running.plotting import pass_modes
    from rcnmp_opt.running.rundir import load_run

    keys = [k for k in keys if any(key == k for key, _ in jobs)]
    n_cols = min(3, len(keys))
    n_rows = math.ceil(len(keys) / n_cols)
    fig, axes = figure((3.6, 4.4), n_rows, n_cols)
    for ax in axes.flat[len(keys) :]:
        ax.set_axis_off()
    colors = {"S": "tab:blue", "reverse S": "tab:orange", "no crossing": "tab:gray"}
    env = gym.make(jobs[0][1].env, **jobs[0][1].env_kwargs)
    u: Any = env.unwrapped
    try:
        for ax, key in zip(axes.flat, keys, strict=False):
            paths, ok = [], []
            for job in (j for k, j in jobs if k == key):
                run = load_run(job.out)
                if run.best is None:
                    continue
                r = rcnmp_opt.rollout(env, run.best, seed=job.seed)
                paths.append(np.asarray(r.info["executed"]))
                ok.append(bool(r.success))
            modes = pass_modes(np.array(paths), u.bottles) if paths else []
            for p, m, s in zip(paths, modes, ok, strict=True):
                ax.plot(*p.T, color=colors[m], lw=1.4 if s else 0.7, alpha=0.8 if s else 0.5)
            for c in u.bottles:
                ax.add_patch(Circle(tuple(c), u.radius, color="tab:red", alpha=0.25, lw=0))
                ax.add_patch(Circle(tuple(c), 0.03, color="darkred"))
            ax.plot(*u.start, "o", color="tab:green", ms=7)
            ax.plot(*u.goal, "*", color="tab:purple", ms=11)
            counts = {
                m: sum(1 for x, s in zip(modes, ok, strict=True) if x == m and s) for m in colors
            }
            other = f", other {counts['no crossing']}" if counts["no crossing"] else ""
            ax.set_title(
                f"{METHODS[key].label}: {sum(ok)}/{len(ok)} successful\n"
                f"S {counts['S']}, reverse S {counts['reverse S']}{other}",
                fontsize="small",
            )
            ax.set_aspect("equal")
            ax.set_xlim(u.bounds[0, 0], u.bounds[1, 0])
            ax.set_ylim(u.bounds[0, 1], u.bounds[1, 1])
            ax.grid(alpha=0.25)
            ax.set_xlabel("x (m)", fontsize="small")
    finally:
        env.close()
    labels = {"S": "S", "reverse S": "reverse S", "no crossing": "other (loops)"}
    handles = [Line2D([], [], color=c, lw=1.5, label=labels[m]) for m, c in colors.items()]
    handles.append(Line2D([], [], color="black", lw=0.7, alpha=0.5, label="thin: not successful"))
    fig.legend(handles=handles, loc="outside lower center", ncol=4, fontsize="small", frameon=False)
    fig.suptitle("best executed path of every seed, by pass mode", fontsize="medium")
    save_png(fig, path)


# ------------------------------------------------------------------------------- main


def experiment(
    env_id: str,
    keys: Sequence[str],
    seeds: int,
    budget: int,
    long_budget: int,
    out: Path,
    args: argparse.Namespace,
    command: str,
) -> list[dict[str, Any]]:
    """Run ``keys`` on ``env_id`` for ``seeds`` seeds; write the summaries and figures."""
    jobs = [
        (
            key,
            METHODS[key].job(
                env_id,
                s,
                long_budget if key.endswith("-long") else budget,
                out / "runs" / key / f"seed{s}",
            ),
        )
        for key in keys
        for s in range(seeds)
    ]
    short = env_id.split("/")[-1]
    print(f"\n{short}: {len(jobs)} runs ({len(keys)} methods x {seeds} seeds)", flush=True)

    def describe(row: dict[str, Any]) -> str:
        fs = row["first_success"]
        first = "no success" if fs is None else f"first success after {fs}"
        return (
            f"{short} {row['key']:12s} seed {row['seed']}: best {row['best_reward']:.3f}, {first}"
        )

    start = time.perf_counter()
    rows = run_jobs(
        jobs,
        describe=describe,
        parallel=args.jobs,
        threads=args.threads,
        keep=args.keep,
        fresh_root=out / "runs" if args.fresh else None,
    )
    wall = time.perf_counter() - start
    window = min(WINDOW, budget)
    out.mkdir(parents=True, exist_ok=True)
    table = summary_rows(jobs, keys, window)
    write_csv(table, out / "summary.csv")
    reused = sum(r["reused"] for r in rows)
    footer = (
        f"Command: `{command}`  \n{seeds} seeds (optimizer and reset seed), registry defaults. "
        f"{machine_line()}; wall time {wall / 60:.1f} min ({reused} runs reused; the "
        f"runs' own time adds up to {sum(r['seconds'] for r in rows) / 60:.1f} min)."
    )
    md = markdown(table, window, f"Paper IV.C: {short}", footer)
    (out / "summary.md").write_text(md)
    plot_curves(jobs, keys, window, f"{short}: {seeds} seeds", out / "learning_curve.png")
    plot_population(jobs, [k for k in keys if not k.endswith("-long")], out / "population.png")
    plot_best_paths(jobs, keys, out / "best_paths.png")
    print()
    print(md)
    by = {r["method"]: r for r in table}
    if "rcnmp" in by and "cmaes" in by:
        rc, cm = by["rcnmp"], by["cmaes"]
        print(
            f"RC-NMP: {rc[f'successes_within_{window}']}/{rc['runs']} within {window} rollouts, "
            f"median {rc['median_rollouts_to_success']} to first success; CMA-ES median "
            f"{cm['median_rollouts_to_success']}"
        )
    for name in ("summary.csv", "summary.md", "learning_curve.png", "population.png"):
        print(f"wrote {out / name}")
    print(f"wrote {out / 'best_paths.png'}")
    return table


def _keys(text: str) -> list[str]:
    keys = [k.strip() for k in text.split(",") if k.strip()]
    unknown = [k for k in keys if k not in METHODS]
    if unknown:
        raise SystemExit(f"unknown method {unknown[0]!r}; known: {', '.join(METHODS)}")
    return keys


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    size = p.add_mutually_exclusive_group()
    size.add_argument("--full", action="store_true", help="50 seeds 2D, 10 UR10 (default)")
    size.add_argument("--small", action="store_true", help="4 seeds 2D, 2 UR10, 200 rollouts")
    p.add_argument("--seeds", type=int, help="BottlePassing2D seeds (overrides the size)")
    p.add_argument("--ur10-seeds", type=int, help="BottlePassingUR10 seeds (0: skip UR10)")
    p.add_argument("--budget", type=int, help="rollouts per run (default 400; --small 200)")
    p.add_argument(
        "--long-budget",
        type=int,
        default=0,
        help="also run DREPS and REPS for this many rollouts (paper: 50 updates of 50 = 2500)",
    )
    p.add_argument("--methods", default=DEFAULT_2D, help=f"2D methods (default {DEFAULT_2D})")
    p.add_argument(
        "--ur10-methods", default=DEFAULT_UR10, help=f"UR10 methods (default {DEFAULT_UR10})"
    )
    p.add_argument("--out", help="output root (default benchmarks/results; --small runs/paper)")
    p.add_argument("--jobs", type=int, default=1, help="runs in parallel (default 1)")
    p.add_argument("--threads", type=int, default=1, help="torch threads per run (default 1)")
    p.add_argument("--fresh", action="store_true", help="rerun every run, reusing none")
    p.add_argument(
        "--keep",
        action="store_true",
        help="reuse finished runs of the same job even if the package's code changed",
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    seeds = args.seeds if args.seeds is not None else (4 if args.small else 50)
    ur10_seeds = args.ur10_seeds if args.ur10_seeds is not None else (2 if args.small else 10)
    budget = args.budget or (200 if args.small else WINDOW)
    root = Path(args.out or ("runs/paper" if args.small else "benchmarks/results"))
    keys_2d, keys_ur10 = _keys(args.methods), _keys(args.ur10_methods)
    if args.long_budget:
        keys_2d += [k for k in ("dreps-long", "reps-long") if k not in keys_2d]
    if any(k.endswith("-long") for k in keys_2d + keys_ur10) and not args.long_budget:
        raise SystemExit("the *-long methods need --long-budget N (e.g. 2500)")
    if seeds < 0 or ur10_seeds < 0 or budget < 1 or args.jobs < 1 or args.long_budget < 0:
        raise SystemExit("--seeds, --ur10-seeds and --long-budget must be >= 0, --budget >= 1")
    command = command_line()
    print(command)
    if seeds:
        experiment(ENV_2D, keys_2d, seeds, budget, args.long_budget, root / "ivc_2d", args, command)
    if ur10_seeds:
        experiment(ENV_UR10, keys_ur10, ur10_seeds, budget, 0, root / "ivc_ur10", args, command)
    return 0


if __name__ == "__main__":
    sys.exit(main())
