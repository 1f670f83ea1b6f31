"""The published method at the authors' training budget: does it reproduce the paper's numbers?

The paper presets (``RCNMPConfig.paper()``, ``via_points_paper()``) train about thirty times
fewer samples per generation than the authors' notebooks. This script runs the published method
with the notebooks' number of samples per generation (preset ``paper-original`` /
``via_points_paper-original``: mini-batches of 32 at step size 1e-4 x sqrt(32); ``docs/method.md``)
beside the package's fast preset, on the paper's experiments:

- IV.C, ``rcnmp/BottlePassing2D-v0``, ``--seeds`` seeds (default 20), 400 rollouts: runs
  succeeding within 400 rollouts (the paper: 48 of 50 within 10 generations of 40), median
  rollouts to the first success, final best reward;
- IV.B, ``rcnmp/ViaPoints-v0`` with 2 and 3 points, ``--tasks`` tasks each (default 10), 300
  rollouts, with and without crossover: error per point after 300 rollouts and after 100 (the
  paper: crossover speeds up the early phase; "perfect trajectories" for few points).

``--variants a,b`` adds one-at-a-time changes on top of the original-budget preset (see
:data:`VARIANTS`) to find what a gap depends on: on the first ``--variant-seeds`` IV.C seeds and
the first ``--variant-tasks`` two-point IV.B tasks; ``--variants-only`` runs only them and the
original-budget preset on the same seeds and tasks (their reference). Every run is a sweep job
(reused when finished, resumed when killed: ``docs/benchmarks.md``). Writes ``summary.md``,
``summary.csv``, ``ivc_curve.png`` (where IV.C runs) and ``ivb_curve.png`` under ``--out``; run
folders under ``<out>/runs/`` (git-ignored).

    .venv/bin/python benchmarks/paper_original_budget.py --jobs 2           # 20 seeds, 2 x 10 tasks
    .venv/bin/python benchmarks/paper_original_budget.py --seeds 4 --tasks 2 --jobs 2
    .venv/bin/python benchmarks/paper_original_budget.py --jobs 2 --variants lr-1e-4,all-targets \
        --variant-seeds 0 --variant-tasks 4
    .venv/bin/python benchmarks/paper_original_budget.py --jobs 2 --reseed 1,2,5,8 --reseeds 2
    .venv/bin/python benchmarks/paper_original_budget.py --jobs 2 --variants random-first \
        --variant-seeds 0 --variant-tasks 10 --variants-only \
        --out benchmarks/results/original_budget/random_first
    .venv/bin/python benchmarks/paper_original_budget.py --jobs 2 --variants literal \
        --variant-seeds 0 --variant-tasks 4     # single-sample steps: 43 min a run, 2 tasks

``--reseed`` runs two-point tasks again with the task fixed and other optimizer seeds.
"""

from __future__ import annotations

import argparse
import functools
import math
import statistics
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from _common import (
    Method,
    command_line,
    figure,
    machine_line,
    names_in,
    plot_band,
    run_jobs,
    save_png,
    standard_error,
    write_csv,
)

from rcnmp_opt import RCNMPConfig
from rcnmp_opt.running.results import best_curve
from rcnmp_opt.running.rundir import load_run

BOTTLE, VIA = "rcnmp/BottlePassing2D-v0", "rcnmp/ViaPoints-v0"
BOTTLE_BUDGET, VIA_BUDGET, EARLY = 400, 300, 100

IVC: dict[str, Method] = {
    "fast": Method("paper preset (package budget)", "rcnmp", preset="paper"),
    "original": Method("paper preset, original budget", "rcnmp", preset="paper-original"),
}
IVB: dict[str, Method] = {
    "fast": Method("paper preset (package budget)", "rcnmp", preset="via_points_paper"),
    "original": Method(
        "paper preset, original budget", "rcnmp", preset="via_points_paper-original"
    ),
    "original-no-crossover": Method(
        "original budget, w/o crossover",
        "rcnmp",
        {"crossover": False},
        preset="via_points_paper-original",
    ),
}
VARIANTS: dict[str, dict[str, Any]] = {
    "lr-1e-4": {"learning_rate": 1e-4},
    "batch-128": {"batch_size": 128, "learning_rate": 1e-4 * 128**0.5},
    "all-targets": {"n_targets": 200},
    "keep-all-new": {"replay_keep_random": None},
    "posterior-var-1": {"posterior_variance_add": 1.0},
    "posterior-var-0": {"posterior_variance_add": 0.0},
    "curve-distance": {"env": {"distance": "curve"}},
    "literal": {"training": "literal", "tasks": 2},
    "random-first": {"env": {"initial": 10}, "points": (2, 3, 4, 5)},
    "random-first-no-crossover": {
        "env": {"initial": 10},
        "crossover": False,
        "points": (2, 3, 4, 5),
    },
    "random-first-no-crossover-10": {
        "env": {"initial": 10},
        "crossover": False,
        "population_size": 10,
        "points": (2, 3, 4, 5),
        "budget": 150,
    },
}
"""One-at-a-time changes to the original-budget preset (``--variants``), by name: settings,
under ``"env"`` the task's keyword arguments (``curve-distance``: the via-point reward read as
the distance to the trajectory's graph, ``docs/environments.md``; ``random-first``: the run starts
from 10 random smooth trajectories spanning the value range instead of the zero trajectory,
``ViaPoints(initial=10)``, a guess at the notebooks' first buffer; ``random-first-no-crossover``
the same without crossover, its 20 candidates a generation all sampled;
``random-first-no-crossover-10`` without crossover and without the crossover children, 10
sampled candidates a generation, the paper's ablation read literally, for 15 generations as the
runs with crossover), or under ``"training"`` the
preset's training budget (``literal``: the notebooks' single-sample Adam steps at 1e-4, the same
samples per generation as ``original``); ``"tasks"`` caps the variant's IV.B tasks below
``--variant-tasks`` (``literal``: 2, since a run takes 43 minutes on the 2-core CPU); ``"points"``
the numbers of via points it runs (default two only); ``"budget"`` its rollouts (default 300)."""

POPULATION = RCNMPConfig.via_points_paper().population_size
"""Candidates per generation of the via-point preset (10 sampled + 10 crossover, as the
notebooks); a variant may set its own ``population_size``."""


def _variant(name: str) -> tuple[dict[str, Any], dict[str, Any], str]:
    """A variant's settings, environment keyword arguments and training budget."""
    v = dict(VARIANTS[name])
    plan = ("env", "training", "tasks", "points", "budget")
    settings = {k: x for k, x in v.items() if k not in plan}
    return settings, dict(v.get("env", {})), str(v.get("training", "original"))


def _variant_tasks(name: str, args: argparse.Namespace) -> int:
    """How many two-point IV.B tasks the variant runs."""
    cap = int(VARIANTS[name].get("tasks", args.variant_tasks))
    return min(args.tasks, args.variant_tasks, cap)


def _jobs(
    args: argparse.Namespace, variants: Sequence[str]
) -> tuple[list[tuple[str, Any]], list[tuple[str, Any]]]:
    out = Path(args.out) / "runs"
    only = args.variants_only
    ivc_methods = {"original": IVC["original"]} if only else IVC
    ivc_seeds = min(args.seeds, args.variant_seeds) if only else args.seeds
    ivc = [
        (key, m.job(BOTTLE, s, BOTTLE_BUDGET, out / "ivc" / key / f"seed{s}"))
        for key, m in ivc_methods.items()
        for s in range(ivc_seeds)
    ]
    for name in variants:
        settings, env, training = _variant(name)
        m = Method(f"original budget, {name}", "rcnmp", settings, preset=f"paper-{training}")
        ivc += [
            (
                f"original+{name}",
                m.job(BOTTLE, s, BOTTLE_BUDGET, out / "ivc" / name / f"seed{s}", env or None),
            )
            for s in range(min(args.seeds, args.variant_seeds))
        ]
    ivb_methods = {"original": IVB["original"]} if only else IVB
    ivb_points = (2,) if only else (2, 3)
    ivb_tasks = max((_variant_tasks(v, args) for v in variants), default=0) if only else args.tasks
    ivb = [
        (
            key,
            m.job(VIA, k, VIA_BUDGET, out / "ivb" / key / f"n{n}" / f"task{k}", {"n_points": n}),
        )
        for key, m in ivb_methods.items()
        for n in ivb_points
        for k in range(ivb_tasks)
    ]
    for name in variants:  # two points (by default): where the paper reports "perfect trajectories"
        settings, env, training = _variant(name)
        points = tuple(VARIANTS[name].get("points", (2,)))
        m = Method(
            f"original budget, {name}", "rcnmp", settings, preset=f"via_points_paper-{training}"
        )
        ivb += [
            (
                f"original+{name}",
                m.job(
                    VIA,
                    k,
                    int(VARIANTS[name].get("budget", VIA_BUDGET)),
                    out / "ivb" / name / f"n{n}" / f"task{k}",
                    {"n_points": n, **env},
                ),
            )
            for n in points
            for k in range(_variant_tasks(name, args))
        ]
    return ivc, ivb


def _reseeded(args: argparse.Namespace) -> list[tuple[str, Any]]:
    """The original-budget preset on two-point tasks ``--reseed`` again, the task fixed (its
    drawn via points) and the optimizer seeded ``k + 1000 j``, ``j = 1 .. --reseeds``: is a
    stuck task stuck whatever the run's luck?"""
    import gymnasium as gym

    import rcnmp_opt  # noqa: F401  (registers the rcnmp/... ids)

    out = Path(args.out) / "runs" / "ivb" / "original-reseeded" / "n2"
    m = IVB["original"]
    jobs = []
    for k in (int(x) for x in args.reseed.split(",") if x):
        env = gym.make(VIA, n_points=2)
        points = env.reset(seed=k)[1]["via_points"].tolist()
        env.close()
        for j in range(1, args.reseeds + 1):
            seed = k + 1000 * j
            folder = out / f"task{k}" / f"seed{seed}"
            jobs.append((f"reseeded{k}", m.job(VIA, seed, VIA_BUDGET, folder,
                                               {"n_points": 2, "points": points})))  # fmt: skip
    return jobs


def reseed_lines(ivb: list[dict[str, Any]], again: list[dict[str, Any]]) -> list[str]:
    """The markdown table of the reseeded runs beside each task's own run."""
    if not again:
        return []
    lines = [
        "",
        "IV.B, the original budget on a two-point task again, the task fixed and the optimizer "
        "seeded otherwise (`--reseed`): error per point after 300 rollouts.",
        "",
        "| task | its own run (seed k) | other seeds (k + 1000 j) | solved (at most 0.01) |",
        "|---:|---:|---|---:|",
    ]
    for key in dict.fromkeys(r["key"] for r in again):
        k = int(key.removeprefix("reseeded"))
        own = [r for r in ivb if r["key"] == "original" and r["seed"] == k
               and r["env_kwargs"]["n_points"] == 2]  # fmt: skip
        errors = [-r["best_reward"] / 2 for r in again if r["key"] == key]
        first = f"{-own[0]['best_reward'] / 2:.4f}" if own else "—"
        solved = sum(e <= 0.01 for e in errors) + sum(-r["best_reward"] / 2 <= 0.01 for r in own)
        lines.append(
            f"| {k} | {first} | {', '.join(f'{e:.4f}' for e in errors)} | "
            f"{solved}/{len(errors) + len(own)} |"
        )
    return lines


def variant_lines(ivb: list[dict[str, Any]]) -> list[str]:
    """The markdown table of every variant's two-point tasks, task by task, beside the
    original-budget preset's runs of the same tasks."""
    variants = [k for k in dict.fromkeys(r["key"] for r in ivb) if k.startswith("original+")]
    if not variants:
        return []
    two = [r for r in ivb if r["env_kwargs"]["n_points"] == 2]
    tasks = sorted({r["seed"] for r in two if r["key"] in variants})

    def cell(key: str, k: int) -> str:
        runs = [r for r in two if r["key"] == key and r["seed"] == k]
        return f"{-runs[0]['best_reward'] / 2:.4f}" if runs else ""

    lines = [
        "",
        "IV.B, two points, task by task: error per point after 300 rollouts (the original-budget "
        "preset, then each variant on the same tasks).",
        "",
        "| method | " + " | ".join(f"task {k}" for k in tasks) + " |",
        "|---|" + "---:|" * len(tasks),
    ]
    for key in ("original", *variants):
        runs = [r for r in two if r["key"] == key]
        label = runs[0]["label"]
        if max(r["evaluations"] for r in runs) < VIA_BUDGET:  # a variant with a smaller budget
            label += f" (after {max(r['evaluations'] for r in runs)})"
        lines.append(f"| {label} | " + " | ".join(cell(key, k) for k in tasks) + " |")
    return lines


CROSSOVER_PAIRS = (
    ("random-first", "random-first-no-crossover"),
    ("random-first", "random-first-no-crossover-10"),
)
"""(with crossover, without) variant pairs compared task by task where both ran."""
CROSSOVER_ROLLOUTS, CROSSOVER_GENERATIONS = (40, 60, 100, 150, 300), (2, 3, 5, 8, 15)


def _population(key: str) -> int:
    """Candidates per generation of the IV.B runs under ``key``."""
    name = key.removeprefix("original+")
    return POPULATION if name == key else int(VARIANTS[name].get("population_size", POPULATION))


def crossover_lines(ivb: list[dict[str, Any]]) -> list[str]:
    """The markdown table of :data:`CROSSOVER_PAIRS`: error per point with and without
    crossover, paired task by task over every number of points, after the same rollouts and
    after the same generations (the paper's Fig. 4 left does not say which its axis counts)."""
    lines: list[str] = []
    for with_, without in CROSSOVER_PAIRS:
        a, b = f"original+{with_}", f"original+{without}"
        runs = {
            k: {(r["env_kwargs"]["n_points"], r["seed"]): r for r in ivb if r["key"] == k}
            for k in (a, b)
        }
        tasks = sorted(set(runs[a]) & set(runs[b]))
        if not tasks:
            continue
        if not lines:
            lines += [
                "",
                "IV.B, crossover paired task by task over every number of points: error per "
                "point with and without crossover (mean over tasks), their difference (with "
                "minus without, mean ± s.e.; negative: crossover lower) and the tasks where "
                "crossover is lower.",
                "",
                "| without crossover | tasks | after | with | without | with − without "
                "| crossover lower |",
                "|---|---:|---|---:|---:|---:|---:|",
            ]
        pa, pb = _population(a), _population(b)
        label = f"{without} ({pb} a generation, with crossover {pa})"
        for unit, counts in (
            ("rollouts", CROSSOVER_ROLLOUTS),
            ("generations", CROSSOVER_GENERATIONS),
        ):
            for c in counts:
                ra, rb = (c, c) if unit == "rollouts" else (c * pa, c * pb)
                pairs = [(runs[a][t], runs[b][t]) for t in tasks]
                if any(x["evaluations"] < ra or y["evaluations"] < rb for x, y in pairs):
                    continue  # beyond a run's budget
                ea = [_error_at(x, ra) for x, _ in pairs]
                eb = [_error_at(y, rb) for _, y in pairs]
                d = [u - v for u, v in zip(ea, eb, strict=True)]
                lower = sum(u < v for u, v in zip(ea, eb, strict=True))
                se = standard_error(d)
                lines.append(
                    f"| {label} | {len(tasks)} | {c} {unit} | {np.mean(ea):.4f} "
                    f"| {np.mean(eb):.4f} | {np.mean(d):+.4f} ± {se:.4f} | {lower}/{len(tasks)} |"
                )
    return lines


def _describe(row: dict[str, Any]) -> str:
    n = row["env_kwargs"].get("n_points")
    if n is None:
        fs = row["first_success"]
        return f"IV.C {row['key']:26s} seed {row['seed']}: " + (
            "no success" if fs is None else f"first success after {fs}"
        )
    return f"IV.B {row['key']:26s} n={n} task {row['seed']}: error {-row['best_reward'] / n:.4f}"


@functools.cache
def _error_curve(out: str, n_points: int) -> tuple[np.ndarray, np.ndarray]:
    """A run's best-so-far error per point against rollouts, read from its folder once for the
    tables and the plot."""
    x, y = best_curve(load_run(out, population=False))
    return x, -y / n_points


def _error_of(row: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_error_curve` of an IV.B row."""
    return _error_curve(str(row["out"]), row["env_kwargs"]["n_points"])


def _error_at(row: dict[str, Any], rollouts: int) -> float:
    """An IV.B row's best error per point after ``rollouts`` rollouts."""
    x, e = _error_of(row)
    return float(e[np.searchsorted(x, rollouts, side="right") - 1])


def _pm(values: Sequence[float], digits: int = 4) -> str:
    se = standard_error(values)
    return f"{np.mean(values):.{digits}f}" + ("" if math.isnan(se) else f" ± {se:.{digits}f}")


def summarize(ivc: list[dict[str, Any]], ivb: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (experiment, method[, number of points])."""
    table = []
    for key in dict.fromkeys(r["key"] for r in ivc):
        sel = [r for r in ivc if r["key"] == key]
        firsts = [r["first_success"] for r in sel if r["first_success"] is not None]
        table.append(
            {
                "experiment": "IV.C",
                "method": key,
                "label": sel[0]["label"],
                "n_points": "",
                "runs": len(sel),
                "successes": len(firsts),
                "median_first_success": statistics.median(firsts) if firsts else None,
                "final": float(np.mean([r["best_reward"] for r in sel])),
                "final_se": standard_error([r["best_reward"] for r in sel]),
                "early": None,
                "early_se": None,
                "seconds": float(np.mean([r["seconds"] for r in sel])),
            }
        )
    for key in dict.fromkeys(r["key"] for r in ivb):
        for n in sorted({r["env_kwargs"]["n_points"] for r in ivb if r["key"] == key}):
            sel = [r for r in ivb if r["key"] == key and r["env_kwargs"]["n_points"] == n]
            final = [-r["best_reward"] / n for r in sel]
            early = [_error_at(r, EARLY) for r in sel]
            table.append(
                {
                    "experiment": "IV.B",
                    "method": key,
                    "label": sel[0]["label"],
                    "n_points": n,
                    "runs": len(sel),
                    "successes": sum(e <= 0.01 for e in final),
                    "median_first_success": None,
                    "final": float(np.mean(final)),
                    "final_se": standard_error(final),
                    "early": float(np.mean(early)),
                    "early_se": standard_error(early),
                    "rollouts": max(r["evaluations"] for r in sel),
                    "seconds": float(np.mean([r["seconds"] for r in sel])),
                }
            )
    return table


def markdown(table: list[dict[str, Any]], command: str, wall: float, reused: int) -> str:
    lines = [
        "# The published method at the authors' training budget",
        "",
        f"Command: `{command}`  ",
        f"{machine_line()}; wall time {wall / 60:.1f} min ({reused} runs reused). Original "
        "budget: the notebooks' training samples per generation (200k bottle, 100k via points, "
        "50k from generation 5 on) in mini-batches of 32 at step size 1e-4 x sqrt(32).",
    ]
    ivc = [t for t in table if t["experiment"] == "IV.C"]
    if ivc:  # none with --variants-only and no variant seeds
        lines += [
            "",
            "IV.C, BottlePassing2D, 400 rollouts (the paper: 48 of 50 runs succeed within 10 "
            "generations of 40):",
            "",
            "| method | runs | successes within 400 | median rollouts to first success "
            "| final best reward (mean ± s.e.) | s per run |",
            "|---|---:|---:|---:|---:|---:|",
        ]
    for t in ivc:
        med = "—" if t["median_first_success"] is None else f"{t['median_first_success']:g}"
        final = f"{t['final']:.3f}" + (
            "" if math.isnan(t["final_se"]) else f" ± {t['final_se']:.3f}"
        )
        lines.append(
            f"| {t['label']} | {t['runs']} | {t['successes']} | {med} | {final} "
            f"| {t['seconds']:.0f} |"
        )
    lines += [
        "",
        "IV.B, via points, error per point (mean ± s.e. over tasks; successes: at most 0.01), "
        f"after {EARLY} and {VIA_BUDGET} rollouts (the paper: crossover speeds up the early "
        "phase):",
        "",
        f"| method | points | tasks | after {EARLY} | after {VIA_BUDGET} | successes | s per run |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for t in (t for t in table if t["experiment"] == "IV.B"):
        early = f"{t['early']:.4f}" + (
            "" if math.isnan(t["early_se"]) else f" ± {t['early_se']:.4f}"
        )
        final = f"{t['final']:.4f}" + (
            "" if math.isnan(t["final_se"]) else f" ± {t['final_se']:.4f}"
        )
        if t["rollouts"] < VIA_BUDGET:  # a variant with a smaller budget: its final error
            final = f"({final} after {t['rollouts']})"
        lines.append(
            f"| {t['label']} | {t['n_points']} | {t['runs']} | {early} | {final} "
            f"| {t['successes']}/{t['runs']} | {t['seconds']:.0f} |"
        )
    return "\n".join(lines) + "\n"


def plot(
    ivc: list[dict[str, Any]], ivb: list[dict[str, Any]], out: Path, variants: bool = False
) -> list[str]:
    """Write the learning curves of the runs there are (IV.B's variants with ``variants``,
    else the table has them); return the names written."""
    written = ["ivb_curve.png"]
    if ivc:
        written.insert(0, "ivc_curve.png")
        plot_ivc(ivc, out)
    plot_ivb(ivb, out, variants)
    return written


def plot_ivc(ivc: list[dict[str, Any]], out: Path) -> None:
    fig, axes = figure((6.0, 4.2))
    ax = axes[0, 0]
    for i, key in enumerate(dict.fromkeys(r["key"] for r in ivc)):
        sel = [r for r in ivc if r["key"] == key]
        curves = [best_curve(load_run(r["out"], population=False)) for r in sel]
        plot_band(ax, curves, f"{sel[0]['label']} ({len(sel)} seeds)", f"C{i}", lw=1.8)
    ax.set_xlabel("rollouts")
    ax.set_ylabel("best reward so far")
    ax.set_title("IV.C BottlePassing2D: mean ± s.e.", fontsize="medium")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    save_png(fig, out / "ivc_curve.png")


def plot_ivb(ivb: list[dict[str, Any]], out: Path, variants: bool) -> None:
    """Error per point against rollouts: every method over its tasks; with ``variants``, three
    panels: the two-point tasks of every method, and each method over all its tasks (the
    paper's Fig. 4 left averages 2 to 5 points) against rollouts and against generations."""
    keys = [k for k in dict.fromkeys(r["key"] for r in ivb) if variants or k in IVB]
    panels: list[tuple[int | None, str]] = (  # None: every number of points
        [(2, "rollouts"), (None, "rollouts"), (None, "generations")]
        if variants
        else [(None, "rollouts")]
    )
    fig, axes = figure((6.0, 4.2), n_cols=len(panels))
    for ax, (n, unit) in zip(axes[0], panels, strict=True):
        ax.set_yscale("log")
        for i, key in enumerate(keys):
            sel = [r for r in ivb if r["key"] == key and n in (None, r["env_kwargs"]["n_points"])]
            if variants and n is None and len({r["env_kwargs"]["n_points"] for r in sel}) < 2:
                continue  # the same runs as the two-point panel
            per = _population(key) if unit == "generations" else 1
            curves = [(x / per, e) for x, e in map(_error_of, sel)]
            plot_band(ax, curves, f"{sel[0]['label']} ({len(sel)} tasks)", f"C{i}", lw=1.8)
        points = sorted(
            {r["env_kwargs"]["n_points"] for r in ivb if n in (None, r["env_kwargs"]["n_points"])}
        )
        ax.set_xlabel(unit)
        ax.set_ylabel("error per point, best so far (log)")
        ax.set_title(
            f"IV.B via points, {', '.join(map(str, points))} points: mean ± s.e.", fontsize="medium"
        )
        ax.grid(alpha=0.3)
        ax.legend(fontsize="x-small" if variants else "small", framealpha=0.6)
    save_png(fig, out / "ivb_curve.png")


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The command line's options."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=20, help="IV.C seeds (default 20)")
    p.add_argument("--tasks", type=int, default=10, help="IV.B tasks per number of points")
    p.add_argument("--variants", default="", help=f"one-at-a-time changes: {','.join(VARIANTS)}")
    p.add_argument("--variant-seeds", type=int, default=5, help="IV.C seeds of each variant")
    p.add_argument(
        "--variant-tasks", type=int, default=0, help="IV.B two-point tasks of each variant"
    )
    p.add_argument(
        "--variants-only",
        action="store_true",
        help="run only the variants and the original-budget preset on their seeds and tasks",
    )
    p.add_argument("--reseed", default="", help="two-point tasks to run again with other seeds")
    p.add_argument("--reseeds", type=int, default=2, help="other seeds per --reseed task")
    p.add_argument("--jobs", type=int, default=1, help="runs in parallel")
    p.add_argument("--keep", action="store_true", help="reuse runs made by other package code")
    p.add_argument("--out", default="benchmarks/results/original_budget")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    variants = names_in(args.variants, VARIANTS, "variants")
    ivc_jobs, ivb_jobs = _jobs(args, variants)
    again_jobs = _reseeded(args)
    start = time.perf_counter()
    every = [*ivc_jobs, *ivb_jobs, *again_jobs]
    rows = run_jobs(every, describe=_describe, parallel=args.jobs, keep=args.keep)
    wall = time.perf_counter() - start
    for row, (_, job) in zip(rows, every, strict=True):
        row["out"] = job.out
    n_ivc, n_ivb = len(ivc_jobs), len(ivb_jobs)
    ivc, ivb, again = rows[:n_ivc], rows[n_ivc : n_ivc + n_ivb], rows[n_ivc + n_ivb :]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    table = summarize(ivc, ivb)
    write_csv(table, out / "summary.csv")
    text = markdown(table, command_line("paper_original_budget.py", argv), wall,
                    sum(r["reused"] for r in rows))  # fmt: skip
    extra = variant_lines(ivb) + crossover_lines(ivb) + reseed_lines(ivb, again)
    text += "\n".join(extra) + ("\n" if extra else "")
    (out / "summary.md").write_text(text)
    pngs = plot(ivc, ivb, out, variants=args.variants_only)
    print()
    print(text, end="")
    for name in ("summary.md", "summary.csv", *pngs):
        print(f"wrote {out / name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
