"""What RC-NMP+ and CMA-ES do after their early progress: step-size and fidelity traces.

The protocol (``benchmarks/protocol.py``) says where RC-NMP+ with its defaults trails the tuned
CMA-ES; this script says why, family by family. It runs both on each family's test split (the
same jobs as the protocol's test runs: RC-NMP+'s defaults and CMA-ES's tuned settings of
``benchmarks/tuned/<family>.toml``, so the best rewards are the protocol's) into
``<out>/runs/`` and reads from their histories:

- the best reward at half the budget and at the budget, and the refinement between (how much
  the second half of the rollouts improved the best);
- each method's step size (the history's ``step_size`` column, in the method's own units: the
  mutation's for RC-NMP+, pycma's sigma for CMA-ES) at half the budget and at the budget, as a
  share of its first generation's, and how often the step size grew from one generation to
  the next in the second half;
- RC-NMP+'s conditional fidelity at the best reward (the distance, in trajectory units, from
  the trajectories the model decodes when asked for the best reward to the best trajectory),
  averaged over the second half.

Writes ``<out>/summary.md`` and ``<out>/traces.png`` (per family: best reward and step size
against rollouts, mean over the instances). Choosing nothing, it may use the test split.

``--set KEY=VALUE`` (repeatable, as ``candidate_defaults.py``'s; ``rel:X`` relative to the
action range) runs RC-NMP+ with those settings instead of its defaults: the test-split figures
of a candidate default already chosen on the tuning split (``summary-<name>.md``,
``traces-<name>.png``; the CMA-ES runs are shared).

``--budget-scale K`` gives every run K times its family's budget (runs under
``<out>/budget-x<K>/``, ``summary-budget-x<K>.md``): at ``K=2`` the table's "half the budget" is
the protocol's budget, so it says whether a method that trails there catches up with more
rollouts (a slower climb) or not (a worse basin).

    .venv/bin/python benchmarks/refinement_traces.py --jobs 2
    .venv/bin/python benchmarks/refinement_traces.py --families bottle_ur10 --instances 3
    .venv/bin/python benchmarks/refinement_traces.py --jobs 2 --set initial_knots=4 \
        --families bottle_passing,bottle_ur10,bottle_slalom,arm_via_points,open_loop_pusher
    .venv/bin/python benchmarks/refinement_traces.py --jobs 2 --families open_loop_pusher \
        --budget-scale 2
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from _common import (
    Job,
    command_line,
    figure,
    machine_line,
    made_elsewhere,
    names_in,
    run_jobs,
    save_png,
)
from _common import standard_error as se_of
from candidate_defaults import parse_settings
from protocol import FAMILIES, _describe, _job, _tag, action_range, read_tuned, resolve

from rcnmp_opt.running.rundir import load_run

METHODS = {"rcnmp": ("RC-NMP+", "default"), "cmaes": ("CMA-ES", "tuned")}
"""method -> (label, which settings): RC-NMP+'s defaults against CMA-ES tuned, as the promise."""


def settings_of(
    family: str, method: str, tuned_dir: Path, candidate: dict[str, Any] | None = None
) -> dict[str, Any]:
    """The settings the protocol's promise table compares: RC-NMP+'s defaults (or the
    ``candidate``'s settings, relative values resolved on the family), CMA-ES's tuned."""
    if METHODS[method][1] == "default":
        if not candidate:
            return {}
        f = FAMILIES[family]
        return resolve(candidate, action_range(f.env, f.kwargs(f.test[0])))
    return read_tuned(tuned_dir / f"{family}.toml").get(method, {})


def _label(method: str, rcnmp_label: str) -> str:
    """``RC-NMP+ (<its settings>)`` or ``CMA-ES (tuned)``, for the table and the figure."""
    kind = rcnmp_label if method == "rcnmp" else METHODS[method][1]
    return f"{METHODS[method][0]} ({kind})"


def trace(history: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """One run's figures from its history rows (see the module's docstring)."""
    evals = np.array([r["evaluations"] for r in history], float)
    best = np.array([np.nan if r["best_reward"] is None else r["best_reward"] for r in history])
    step = np.array([np.nan if r.get("step_size") is None else r["step_size"] for r in history])
    half = int(np.searchsorted(evals, evals[-1] / 2))  # the first row at half the budget
    late = slice(half, len(history))
    fid = [
        f["distance"]
        for r in history[late]
        for f in (r.get("fidelity") or ())
        if f["quantile"] == 1.0
    ]
    grew = np.diff(step[half:]) > 0
    return {
        "evaluations": evals,
        "best": best,
        "step": step / step[0],
        "best_half": float(best[half]),
        "best_end": float(best[-1]),
        "refined": float(best[-1] - best[half]),
        "step_half": float(step[half] / step[0]),
        "step_end": float(step[-1] / step[0]),
        "grew": float(grew.mean()) if grew.size else float("nan"),
        "fidelity": float(np.mean(fid)) if fid else float("nan"),
    }


def _fmt(values: Sequence[float], digits: str = ".3g") -> str:
    v = [x for x in values if np.isfinite(x)]
    if not v:
        return "—"
    return f"{np.mean(v):{digits}} ± {se_of(v):.2g}"


def summary_lines(
    traces: dict[str, dict[str, list[dict[str, Any]]]], rcnmp_label: str = "default"
) -> list[str]:
    """The table: one row per family and method (RC-NMP+'s settings named ``rcnmp_label``)."""
    lines = [
        "| family | method | best at half the budget | best at the budget | refinement in the "
        "second half | step size at half / at the end (share of the first) | generations the "
        "step grew, second half | fidelity at the best, second half |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for family, by_method in traces.items():
        for method, runs in by_method.items():
            label = _label(method, rcnmp_label)
            half = float(np.median([r["step_half"] for r in runs]))
            end = float(np.median([r["step_end"] for r in runs]))
            fid = _fmt([r["fidelity"] for r in runs]) if method == "rcnmp" else ""
            lines.append(
                f"| {family} | {label} | {_fmt([r['best_half'] for r in runs], '.4g')} | "
                f"{_fmt([r['best_end'] for r in runs], '.4g')} | "
                f"{_fmt([r['refined'] for r in runs])} | {half:.3g} / {end:.3g} (median) | "
                f"{np.nanmean([r['grew'] for r in runs]):.0%} | {fid} |"
            )
    return lines


def plot(
    traces: dict[str, dict[str, list[dict[str, Any]]]], path: Path, rcnmp_label: str = "default"
) -> Path:
    """Per family: the mean best reward and the mean step size (share of the first) against
    rollouts, RC-NMP+ and CMA-ES."""
    fig, axes = figure((4.6, 2.6), len(traces), 2)
    colors = {"rcnmp": "tab:blue", "cmaes": "tab:orange"}
    for (family, by_method), (ax_best, ax_step) in zip(traces.items(), axes, strict=True):
        low = []
        for method, runs in by_method.items():
            label = _label(method, rcnmp_label)
            grid = runs[0]["evaluations"]
            n = min(len(r["evaluations"]) for r in runs)
            for ax, key in ((ax_best, "best"), (ax_step, "step")):
                mean = np.nanmean(np.array([r[key][:n] for r in runs]), axis=0)
                ax.plot(grid[:n], mean, color=colors[method], label=label)
                if key == "best":  # the refinement is what to see: the axis from a quarter on
                    low.append(np.nanmin(mean[grid[:n] >= grid[n - 1] / 4]))
        top = ax_best.get_ylim()[1]
        if low and np.isfinite(min(low)) and min(low) < top:
            ax_best.set_ylim(min(low) - 0.05 * (top - min(low)), top)
        ax_best.set(title=f"{family}: best reward (from a quarter on)", xlabel="rollouts")
        ax_step.set(title=f"{family}: step size / first", xlabel="rollouts", yscale="log")
        ax_best.legend(fontsize=7)
    return save_png(fig, path)


def plan(
    families: Sequence[str],
    tuned_dir: Path,
    candidate: dict[str, Any],
    instances: int | None,
    out: Path,
    budget_scale: int = 1,
) -> list[tuple[str, Job]]:
    """``(family|method, job)`` for each family, method and test instance (the first
    ``instances``); with a ``budget_scale`` other than 1, runs of that many times the family's
    budget under ``out/budget-x<K>/`` (the protocol's budget's runs stay apart)."""
    if budget_scale < 1:
        raise SystemExit(f"--budget-scale must be a positive integer, got {budget_scale}")
    if budget_scale != 1:
        out = out / f"budget-x{budget_scale}"
    jobs = []
    for family in families:
        f = FAMILIES[family]
        f = dataclasses.replace(f, budget=f.budget * budget_scale)
        for method in METHODS:
            s = settings_of(family, method, tuned_dir, candidate)
            for seed in f.test[:instances]:
                jobs.append((f"{family}|{method}", _job(family, f, method, s, seed, _tag(s), out)))
    return jobs


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--families", default=",".join(FAMILIES), help="families (default all)")
    p.add_argument("--instances", type=int, help="only the first N test instances a family")
    p.add_argument("--jobs", type=int, default=1, help="runs in parallel")
    p.add_argument("--keep", action="store_true", help="reuse runs made by other package code")
    p.add_argument("--out", default="benchmarks/results/traces")
    p.add_argument("--tuned", default="benchmarks/tuned")
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="RC-NMP+ settings"
    )
    p.add_argument("--budget-scale", type=int, default=1, help="runs of K times the budget")
    args = p.parse_args(argv)
    candidate = parse_settings(args.set)
    families = names_in(args.families, FAMILIES, "families")
    if args.instances is not None and args.instances < 1:
        raise SystemExit(f"--instances must be a positive count, got {args.instances}")
    scaled = args.budget_scale != 1
    jobs = plan(families, Path(args.tuned), candidate, args.instances, Path(args.out),
                args.budget_scale)  # fmt: skip
    print(f"{len(jobs)} runs on the test split of {len(families)} families", flush=True)
    start = time.perf_counter()
    rows = run_jobs(jobs, describe=_describe, parallel=args.jobs, keep=args.keep)
    wall = time.perf_counter() - start
    traces: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for key, job in jobs:
        family, method = key.split("|")
        history = load_run(job.out, population=False).history
        if any("step_size" not in r for r in history):
            raise SystemExit(f"{job.out}: a history without step sizes (made before they were "
                             "logged); run again without --keep")  # fmt: skip
        traces.setdefault(family, {}).setdefault(method, []).append(trace(history))
    name = "-".join(
        [a.replace("=", "-") for a in args.set] + [f"budget-x{args.budget_scale}"] * scaled
    )
    label = ", ".join(args.set) if args.set else "default"
    elsewhere = made_elsewhere(rows)  # reused runs another machine made, if any
    lines = [
        f"# Refinement traces: RC-NMP+ ({label}) and CMA-ES (tuned) on the test split"
        + (f", {args.budget_scale} times the budget" if scaled else ""),
        "",
        f"`{command_line('refinement_traces.py', argv)}`: {len(rows)} runs, "
        f"{sum(not r['reused'] for r in rows)} run now, {wall / 60:.1f} min. {machine_line()}."
        + (f" {elsewhere}" if elsewhere else ""),
        "",
        "Mean ± standard error over the instances. Refinement: best reward at the budget minus "
        "at half of it. Step size in each method's own units, as a share of its first "
        "generation's (median over the instances). Fidelity: distance from RC-NMP+'s decoded "
        "trajectories for the best reward to the best trajectory, trajectory units.",
        "",
        *summary_lines(traces, label),
        "",
    ]
    where = Path(args.out)
    where.mkdir(parents=True, exist_ok=True)
    suffix = f"-{name}" if name else ""
    (where / f"summary{suffix}.md").write_text("\n".join(lines))
    plot(traces, where / f"traces{suffix}.png", label)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
