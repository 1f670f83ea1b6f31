"""Paper IV.B, via points: error per point of every method after 300 rollouts (paper Fig. 4).

Tasks: ``rcnmp/ViaPoints-v0`` with ``n_points`` in 2, 3, 4, 5 and, per number of points, tasks
``k = 0, ..., tasks - 1``: task ``k`` is ``env.reset(seed=k)`` (the runner resets every rollout with
the run seed, so the optimizer's seed is ``k`` too). Every run is a
:class:`rcnmp_opt.running.sweep.Job` of the sweep (:func:`rcnmp_opt.running.sweep.run_sweep`,
which runs it through :func:`rcnmp_opt.optimize`) for the rollout budget, with the registry's
defaults (RC-NMP on ViaPoints picks the ``via_points`` preset) plus the method's switches:

- ``rcnmp``, ``rcnmp-no-crossover`` (``crossover=false``), ``rcnmp-no-mutation``
  (``mutation=false``): RC-NMP and the paper's two ablations;
- ``rcnmp-paper``: the published method, preset ``via_points_paper``;
- ``acnmp``, ``reps``, ``dreps``, ``cmaes``, ``ppo``: the baselines, defaults.

Error per point = ``-best_reward / n_points`` (the paper's measure: the sum of distances divided
by the number of points). Writes under ``--out`` (default ``benchmarks/results/ivb``):

- ``summary.csv``: one row per method x (all tasks, and each number of points): tasks, error per
  point after the budget (mean, standard error, median), successes (the env's ``success``: mean
  distance per point at most 0.01), seconds per run;
- ``summary.md``: the same as a table, and the command that made it;
- ``fig4_left.png``: error per point vs rollouts over all tasks, mean with a standard-error band,
  every method (paper Fig. 4 left);
- ``fig4_right.png``: RC-NMP per number of points (paper Fig. 4 right);
- ``runs/<method>/n<points>/task<k>/``: the run folders (git-ignored). A finished run of the
  same job (algorithm, preset, settings, env, seed, budget) made by the current package code (a
  hash of its source; both kept in the sweep's ``job.json`` of the folder) is reused, an
  unfinished one resumed, a stale one rerun: rerunning the command after a change of the
  defaults or of an algorithm reruns what changed (``--keep``: compare the job only;
  ``--fresh``: rerun everything).

    .venv/bin/python benchmarks/paper_ivb.py --full     # 4 x 10 tasks, 300 rollouts (~40 min)
    .venv/bin/python benchmarks/paper_ivb.py --small    # 4 x 2 tasks, 100 rollouts (~6 min)
    .venv/bin/python benchmarks/paper_ivb.py --full --methods rcnmp,cmaes --jobs 2

``--small`` writes to ``runs/paper/ivb-small`` unless ``--out`` is given.
"""

from __future__ import annotations

import argparse
import math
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

ENV_ID = "rcnmp/ViaPoints-v0"

METHODS: dict[str, Method] = {
    "rcnmp": Method("RC-NMP", "rcnmp"),
    "rcnmp-no-crossover": Method("RC-NMP w/o crossover", "rcnmp", {"crossover": False}),
    "rcnmp-no-mutation": Method("RC-NMP w/o mutation", "rcnmp", {"mutation": False}),
    "rcnmp-paper": Method("RC-NMP (paper preset)", "rcnmp", preset="via_points_paper"),
    "acnmp": Method("ACNMP", "acnmp"),
    "reps": Method("REPS", "reps"),
    "dreps": Method("DREPS", "dreps"),
    "cmaes": Method("CMA-ES", "cmaes"),
    "ppo": Method("PPO", "ppo"),
}
"""Method key -> definition, in table order."""


# ------------------------------------------------------------------------------- results


def error_curves(job_list: Sequence[Job]) -> list[tuple[np.ndarray, np.ndarray]]:
    """``(rollouts, best error per point so far)`` of each job's run."""
    from rcnmp_opt.running.results import best_curve
    from rcnmp_opt.running.rundir import load_run

    curves = []
    for job in job_list:
        x, y = best_curve(load_run(job.out))
        curves.append((x, -y / job.env_kwargs["n_points"]))
    return curves


def summary_rows(
    rows: Sequence[dict[str, Any]], keys: Sequence[str], n_points: Sequence[int]
) -> list[dict[str, Any]]:
    """One row per method x (``"all"`` and each number of points); ``rcnmp_lower`` counts the
    tasks on which RC-NMP's error is lower than the method's (paired over tasks; None for
    RC-NMP itself or when RC-NMP did not run)."""
    rc = {(r["n_points"], r["seed"]): r["error"] for r in rows if r["key"] == "rcnmp"}
    out = []
    for key in keys:
        for n in ["all", *n_points]:
            sel = [r for r in rows if r["key"] == key and n in ("all", r["n_points"])]
            if not sel:
                continue
            err = [r["error"] for r in sel]
            out.append(
                {
                    "method": key,
                    "label": METHODS[key].label,
                    "n_points": n,
                    "tasks": len(sel),
                    "error_mean": float(np.mean(err)),
                    "error_se": standard_error(err),
                    "error_median": float(np.median(err)),
                    "successes": sum(r["first_success"] is not None for r in sel),
                    "seconds_mean": float(np.mean([r["seconds"] for r in sel])),
                    "rcnmp_lower": None
                    if key == "rcnmp" or not rc
                    else sum(
                        rc[(r["n_points"], r["seed"])] < r["error"]
                        for r in sel
                        if (r["n_points"], r["seed"]) in rc
                    ),
                }
            )
    return out


def _cell(row: dict[str, Any] | None) -> str:
    if row is None:
        return "—"
    se = "" if math.isnan(row["error_se"]) else f" ± {row['error_se']:.4f}"
    return f"{row['error_mean']:.4f}{se}"


def markdown(
    table: Sequence[dict[str, Any]],
    n_points: Sequence[int],
    budget: int,
    tasks: int,
    command: str,
    wall: float,
    run_seconds: float,
    reused: int,
) -> str:
    """``summary.md``: error per point after the budget, per method and number of points."""
    by = {(r["method"], r["n_points"]): r for r in table}
    keys = list(dict.fromkeys(r["method"] for r in table))
    head = " | ".join(f"{n} points" for n in n_points)
    lines = [
        f"# Paper IV.B: via points, error per point after {budget} rollouts",
        "",
        f"Command: `{command}`  ",
        f"{tasks} tasks per number of points (task k = `env.reset(seed=k)`); mean ± standard "
        f"error over tasks; successes: mean distance per point <= 0.01. "
        f"{machine_line()}; wall time {wall / 60:.1f} min ({reused} of the runs "
        f"reused from an earlier call; the runs' own time adds up to {run_seconds / 60:.1f} min).",
        "",
        f"| method | all tasks | {head} | successes | RC-NMP lower on | s per run |",
        "|---|---:|" + "---:|" * len(n_points) + "---:|---:|---:|",
    ]
    for key in keys:
        row = by[(key, "all")]
        cells = " | ".join(_cell(by.get((key, n))) for n in n_points)
        lower = "" if row["rcnmp_lower"] is None else f"{row['rcnmp_lower']}/{row['tasks']}"
        lines.append(
            f"| {row['label']} | {_cell(row)} | {cells} | {row['successes']}/{row['tasks']} "
            f"| {lower} | {row['seconds_mean']:.1f} |"
        )
    lines += ["", "RC-NMP lower on: tasks on which RC-NMP's error is below the method's."]
    return "\n".join(lines) + "\n"


def _style(ax: Any, budget: int, title: str, legend_outside: bool) -> None:
    from matplotlib.ticker import FuncFormatter, LogLocator

    ax.set_yscale("log")
    ax.yaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    ax.yaxis.set_minor_formatter(FuncFormatter(lambda v, _: ""))
    ax.set_xlim(0, budget)
    ax.set_xlabel("rollouts")
    ax.set_ylabel("error per point, best so far (log scale)")
    ax.set_title(title, fontsize="medium")
    ax.grid(alpha=0.3, which="major")
    ax.grid(alpha=0.1, which="minor")
    if legend_outside:
        ax.legend(fontsize="small", loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    else:
        ax.legend(fontsize="small", loc="best")


_LINE = {
    "rcnmp": dict(lw=2.4),
    "rcnmp-no-crossover": dict(lw=1.6, ls="--"),
    "rcnmp-no-mutation": dict(lw=1.6, ls=":"),
    "rcnmp-paper": dict(lw=1.6, ls="-."),
}


def plot_left(
    jobs: Sequence[tuple[str, Job]], keys: Sequence[str], budget: int, path: Path
) -> None:
    """Fig. 4 left: every method, all tasks pooled."""
    fig, axes = figure((8.4, 4.6))
    ax = axes[0, 0]
    ax.set_yscale("log")
    n_tasks = len({(j.env_kwargs["n_points"], j.seed) for _, j in jobs})
    for key in keys:
        sel = [j for k, j in jobs if k == key]
        color = f"C{list(METHODS).index(key)}"  # one colour per method, whichever are drawn
        plot_band(ax, error_curves(sel), METHODS[key].label, color, **_LINE.get(key, {"lw": 1.4}))
    n_text = ", ".join(str(n) for n in sorted({j.env_kwargs["n_points"] for _, j in jobs}))
    _style(ax, budget, f"Via points ({n_text} points): mean ± s.e. over {n_tasks} tasks", True)
    save_png(fig, path)


def plot_right(
    jobs: Sequence[tuple[str, Job]], n_points: Sequence[int], budget: int, path: Path
) -> None:
    """Fig. 4 right: RC-NMP per number of points."""
    fig, axes = figure((6.0, 4.6))
    ax = axes[0, 0]
    ax.set_yscale("log")
    for i, n in enumerate(n_points):
        sel = [j for k, j in jobs if k == "rcnmp" and j.env_kwargs["n_points"] == n]
        plot_band(ax, error_curves(sel), f"{n} points ({len(sel)} tasks)", f"C{i}", lw=2)
    _style(ax, budget, "RC-NMP per number of via points: mean ± s.e.", False)
    save_png(fig, path)


# ------------------------------------------------------------------------------- main


def _describe(row: dict[str, Any]) -> str:
    n = row["env_kwargs"]["n_points"]
    return (
        f"{row['key']:20s} n={n} task {row['seed']}: error per point {-row['best_reward'] / n:.4f}"
    )


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    size = p.add_mutually_exclusive_group()
    size.add_argument("--full", action="store_true", help="10 tasks per n, 300 rollouts (default)")
    size.add_argument("--small", action="store_true", help="2 tasks per n, 100 rollouts")
    p.add_argument("--tasks", type=int, help="tasks per number of points (overrides the size)")
    p.add_argument("--budget", type=int, help="rollouts per run (overrides the size)")
    p.add_argument("--n-points", default="2,3,4,5", help="numbers of via points (default 2,3,4,5)")
    p.add_argument(
        "--methods",
        default=",".join(METHODS),
        help=f"comma-separated methods (default all: {','.join(METHODS)})",
    )
    p.add_argument("--out", help="output folder (default benchmarks/results/ivb)")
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
    tasks = args.tasks or (2 if args.small else 10)
    budget = args.budget or (100 if args.small else 300)
    out = Path(args.out or ("runs/paper/ivb-small" if args.small else "benchmarks/results/ivb"))
    n_points = [int(n) for n in args.n_points.split(",")]
    keys = [k.strip() for k in args.methods.split(",") if k.strip()]
    unknown = [k for k in keys if k not in METHODS]
    if unknown:
        raise SystemExit(f"unknown method {unknown[0]!r}; known: {', '.join(METHODS)}")
    if tasks < 1 or budget < 1 or args.jobs < 1 or min(n_points) < 1:
        raise SystemExit("--tasks, --budget, --jobs and --n-points must be positive")
    jobs = [
        (
            key,
            METHODS[key].job(
                ENV_ID, k, budget, out / "runs" / key / f"n{n}" / f"task{k}", {"n_points": n}
            ),
        )
        for key in keys
        for n in n_points
        for k in range(tasks)
    ]
    command = command_line()
    print(f"{command}: {len(jobs)} runs ({len(keys)} methods x {len(n_points)} x {tasks} tasks)")
    start = time.perf_counter()
    rows = run_jobs(
        jobs,
        describe=_describe,
        parallel=args.jobs,
        threads=args.threads,
        keep=args.keep,
        fresh_root=out / "runs" if args.fresh else None,
    )
    for row in rows:
        row["n_points"] = row["env_kwargs"]["n_points"]
        row["error"] = -row["best_reward"] / row["n_points"]
    wall = time.perf_counter() - start

    out.mkdir(parents=True, exist_ok=True)
    table = summary_rows(rows, keys, n_points)
    write_csv(table, out / "summary.csv")
    run_seconds = sum(r["seconds"] for r in rows)
    reused = sum(r["reused"] for r in rows)
    md = markdown(table, n_points, budget, tasks, command, wall, run_seconds, reused)
    (out / "summary.md").write_text(md)
    plot_left(jobs, keys, budget, out / "fig4_left.png")
    if "rcnmp" in keys:
        plot_right(jobs, n_points, budget, out / "fig4_right.png")
    print()
    print(md, end="")
    best = min((r for r in table if r["n_points"] == "all"), key=lambda r: r["error_mean"])
    print(f"\nlowest mean error per point: {best['label']} ({best['error_mean']:.4f})")
    two = [r for r in table if r["method"] == "rcnmp" and r["n_points"] == 2]
    if two:
        verdict = "below" if two[0]["error_mean"] < 0.01 else "NOT below"
        print(f"RC-NMP, 2 points: {two[0]['error_mean']:.4f}, {verdict} the 0.01 target")
    for name in ("summary.csv", "summary.md", "fig4_left.png", "fig4_right.png"):
        if (out / name).exists():
            print(f"wrote {out / name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
