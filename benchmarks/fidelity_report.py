"""Conditional fidelity of RC-NMP runs after their first success, per generation.

Reads the ``fidelity`` column that :func:`rcnmp_opt.running.runner.optimize` logs for RC-NMP runs
(one entry per reward quantile, measured by :func:`rcnmp_opt.rcnmp.diagnostics.conditional_fidelity`
after each generation's tell) from every run folder under ``--runs`` (default: the IV.C runs of the
default configuration on BottlePassing2D, 50 seeds x 400 rollouts) and reports, for the
generations from the one whose rollouts held the run's first success on (the model measured has
been trained on a buffer holding that success):

- per generation: the seeds counted, the mean and largest distance at the best reward (q = 1),
  the mean spread of the decoded samples there, and the mean distance at the median (q = 0.5);
- overall: the mean over all those (seed, generation) pairs, and over the strictly later
  generations only.

Writes ``summary.md``, ``summary.csv`` and ``fidelity.png`` under ``--out`` and prints the table.
Distances are in trajectory units (metres here; the report prints centimetres).

``--variants a,b --seeds N`` first runs the named variants of ``benchmarks/ablation.py`` (their
bottle configs, every setting by flat name) on BottlePassing2D for N seeds and 400 rollouts
each, as jobs of the package's sweep (:func:`rcnmp_opt.running.sweep.run_sweep`), into
``--out/runs/<variant>/seed<k>`` (a finished run of the same job and package code, per the
sweep's ``job.json``, is reused; ``--keep``: whatever the code), and then reports each variant's
fidelity after the first success in ``--out/variants.md``.

    .venv/bin/python benchmarks/fidelity_report.py
    .venv/bin/python benchmarks/fidelity_report.py --runs runs/my_compare --out /tmp/fid
    .venv/bin/python benchmarks/fidelity_report.py --seeds 10 --jobs 2 --out \
        benchmarks/results/fidelity/variants --variants "RC-NMP+ (default),default without \
        basis decoder,default without reward features,default without trajectory normalization"
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path
from typing import Any

import numpy as np
from _common import Job, command_line, figure, run_jobs, slug
from ablation import BOTTLE_BUDGET, BOTTLE_ENV, variants

from rcnmp_opt.running.results import fidelity_entry
from rcnmp_opt.running.rundir import find_runs, load_run

TARGET_CM = 2.0


def collect(root: Path) -> list[dict[str, Any]]:
    """One record per (run, generation at or after its first success)."""
    records = []
    for path in find_runs(root):
        run = load_run(path)
        first = next((r for r in run.history if r.get("first_success") is not None), None)
        if first is None:
            continue
        g0 = first["generation"]
        for row in run.history:
            best, mid = fidelity_entry(row, 1.0), fidelity_entry(row, 0.5)
            if row["generation"] < g0 or best is None:
                continue
            records.append(
                {
                    "run": str(path.relative_to(root)),
                    "seed": run.seed,
                    "generation": row["generation"],
                    "after_first": row["generation"] - g0,
                    "distance_cm": 100 * best["distance"],
                    "max_distance_cm": 100 * best["max_distance"],
                    "spread_cm": 100 * best["spread"],
                    "median_distance_cm": None if mid is None else 100 * mid["distance"],
                }
            )
    return records


def per_generation(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for g in sorted({r["generation"] for r in records}):
        rs = [r for r in records if r["generation"] == g]
        d = np.array([r["distance_cm"] for r in rs])
        mids = [r["median_distance_cm"] for r in rs if r["median_distance_cm"] is not None]
        out.append(
            {
                "generation": g,
                "seeds": len(rs),
                "mean_distance_cm": float(d.mean()),
                "max_distance_cm": float(d.max()),
                "mean_spread_cm": float(np.mean([r["spread_cm"] for r in rs])),
                "mean_median_distance_cm": float(np.mean(mids)) if mids else None,
            }
        )
    return out


def plot(records: list[dict[str, Any]], table: list[dict[str, Any]], path: Path) -> None:
    fig, axes = figure((7.0, 4.2), dpi=110)
    ax = axes[0, 0]
    for run in sorted({r["run"] for r in records}):
        rs = [r for r in records if r["run"] == run]
        ax.plot(
            [r["generation"] for r in rs],
            [r["distance_cm"] for r in rs],
            color="tab:blue",
            lw=0.6,
            alpha=0.25,
        )
    g = [t["generation"] for t in table]
    ax.plot(
        g,
        [t["mean_distance_cm"] for t in table],
        "o-",
        color="tab:blue",
        lw=2,
        label="at the best reward: mean over seeds (thin: each seed)",
    )
    ax.plot(
        g,
        [t["mean_median_distance_cm"] for t in table],
        "s:",
        color="tab:orange",
        label="at the median reward: mean over seeds",
    )
    ax.axhline(TARGET_CM, color="tab:red", ls="--", lw=1, label=f"target {TARGET_CM:g} cm")
    ax.set_xlabel("generation (each seed counted from its first success on)")
    ax.set_ylabel("decoded vs nearest buffer trajectory (cm)")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    ax.set_title("RC-NMP conditional fidelity after the first success", fontsize="medium")
    fig.savefig(path)


def run_variants(
    names: list[str], seeds: int, jobs: int, out: Path, keep: bool
) -> list[tuple[str, Path]]:
    """Run the ablation's bottle configs of ``names`` for ``seeds`` seeds (reusing finished
    runs); return (variant, runs folder) pairs."""
    known = variants()
    configs = {n: c for n in names if n in known and (c := known[n][0]) is not None}
    unknown = [n for n in names if n not in configs]
    if unknown:
        raise SystemExit(f"unknown or non-RC-NMP variants {unknown}; known: {list(known)}")
    work = [
        (
            n,
            Job(
                BOTTLE_ENV,
                "rcnmp",
                s,
                BOTTLE_BUDGET,
                str(out / "runs" / slug(n) / f"seed{s}"),
                settings=configs[n].flat(),
                label=n,
            ),
        )
        for n in names
        for s in range(seeds)
    ]
    run_jobs(work, describe=_describe, parallel=jobs, keep=keep)
    return [(n, out / "runs" / slug(n)) for n in names]


def _describe(run: dict[str, Any]) -> str:
    fs = run["first_success"]
    return f"{run['key']} seed {run['seed']}: " + (
        "no success" if fs is None else f"first success after {fs}"
    )


def variants_table(pairs: list[tuple[str, Path]], command: str) -> str:
    lines = [
        "# Conditional fidelity after the first success, per ablation variant",
        "",
        f"Command: `{command}`",
        "",
        "BottlePassing2D, 400 rollouts per seed; distance at the best reward, mean over the",
        "(seed, generation) pairs from each seed's first success on.",
        "",
        "| variant | seeds with a success | mean distance at best (cm) | within 2 cm "
        "| mean distance at median (cm) |",
        "|---|---|---|---|---|",
    ]
    for name, root in pairs:
        recs = collect(root)
        n_runs = len(find_runs(root))
        if not recs:
            lines.append(f"| {name} | 0/{n_runs} | | | |")
            continue
        d = np.array([r["distance_cm"] for r in recs])
        mids = [r["median_distance_cm"] for r in recs if r["median_distance_cm"] is not None]
        lines.append(
            f"| {name} | {len({r['run'] for r in recs})}/{n_runs} | {d.mean():.2f} "
            f"| {np.mean(d <= TARGET_CM):.0%} | {np.mean(mids):.2f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", default="benchmarks/results/ivc_2d/runs/rcnmp")
    p.add_argument("--out", default="benchmarks/results/fidelity")
    p.add_argument("--variants", default="", help="ablation variants to run and compare")
    p.add_argument("--seeds", type=int, default=10, help="seeds per variant (with --variants)")
    p.add_argument("--jobs", type=int, default=1, help="runs in parallel (with --variants)")
    p.add_argument(
        "--keep",
        action="store_true",
        help="with --variants: reuse finished runs of the same job even if the code changed",
    )
    args = p.parse_args(argv)
    root, out = Path(args.runs), Path(args.out)
    command = command_line("fidelity_report.py", argv)
    if args.variants:
        names = [n.strip() for n in args.variants.split(",") if n.strip()]
        out.mkdir(parents=True, exist_ok=True)
        pairs = run_variants(names, args.seeds, args.jobs, out, args.keep)
        text = variants_table(pairs, command)
        (out / "variants.md").write_text(text)
        print(text)
        return 0
    records = collect(root)
    if not records:
        raise SystemExit(f"no RC-NMP run with a success and a fidelity log under {root}")
    table = per_generation(records)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "summary.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(table[0]))
        w.writeheader()
        w.writerows(table)
    plot(records, table, out / "fidelity.png")
    all_d = np.array([r["distance_cm"] for r in records])
    later = np.array([r["distance_cm"] for r in records if r["after_first"] > 0])
    n_runs = len({r["run"] for r in records})
    lines = [
        "# Conditional fidelity after the first success",
        "",
        f"Command: `{command}` (runs: `{root}`, {n_runs} runs with a success)",
        "",
        "Distance: mean over 20 decoded samples at the best reward of the mean pointwise",
        "distance to the nearest buffer trajectory of the top reward band",
        "(`rcnmp_opt.rcnmp.diagnostics.conditional_fidelity`), measured after each "
        "generation's tell.",
        "",
        f"- mean over every generation from the first success on: **{all_d.mean():.2f} cm** "
        f"({len(all_d)} seed-generations; largest {all_d.max():.2f} cm; "
        f"{np.mean(all_d <= TARGET_CM):.0%} within {TARGET_CM:g} cm)",
        f"- strictly after it: {later.mean():.2f} cm ({len(later)} seed-generations)"
        if later.size
        else "- strictly after it: no generations",
        "",
        "| generation | seeds | mean distance at best (cm) | largest (cm) "
        "| spread at best (cm) | mean distance at median (cm) |",
        "|---|---|---|---|---|---|",
    ]
    for t in table:
        mid = t["mean_median_distance_cm"]
        lines.append(
            f"| {t['generation']} | {t['seeds']} | {t['mean_distance_cm']:.2f} "
            f"| {t['max_distance_cm']:.2f} | {t['mean_spread_cm']:.2f} "
            f"| {'' if mid is None else f'{mid:.2f}'} |"
        )
    text = "\n".join(lines) + "\n"
    (out / "summary.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
