"""Ablation of RC-NMP+: each change on and off, beside CMA-ES on the same seeds.

Variants: CMA-ES (``rcnmp_opt.baselines.CMAES``, default settings), the published method
(``RCNMPConfig.paper()`` / ``via_points_paper()``), the default (``bottle()`` / ``via_points()``)
and, per change, the default with that change's fields set back to the published preset's values.

- BottlePassing2D, ``--seeds N`` seeds (optimizer seed ``s``): successes within 400 rollouts,
  median rollouts to the first success (the 1-based index, in the order told, of the first
  candidate whose ``info["success"]`` holds; a run without success counts as more than 400). A
  run stops at its first success (``--full-budget``: spends the 400 and reports the mean best
  reward too).
- ViaPoints, ``--tasks M`` tasks: task ``k`` is ``env.reset(seed=k)`` with ``n_points = 2 + k % 4``;
  error per point (``-best reward / n_points``) after 300 rollouts, mean and standard error.

Every run is a :class:`rcnmp_opt.running.sweep.Job` of the package's sweep
(:func:`rcnmp_opt.running.sweep.run_sweep`, through :func:`rcnmp_opt.optimize`): a variant's
config as every setting by flat name (``RCNMPConfig.flat()``, algorithm ``rcnmp``) or CMA-ES
(``cmaes``, defaults), into ``--out/runs/<variant>/<bottle|via>/seed<k>/`` (git-ignored). A run
that equals an earlier variant's (a change the default does not use on that task) runs once, in
that variant's folder. A finished run of the same job and package code (the sweep's
``job.json``) is reused, an unfinished one resumed: a killed ablation rerun with the same command
redoes only what is missing (``--keep``: reuse runs made by other package code; ``--fresh``:
redo everything). ``--via-rows CSV`` takes the via-point rows from an earlier call's
``runs.csv`` instead of running them, for a change that leaves every via-point config as it was
(the summary names the file).

Writes ``summary.md``, ``summary.csv`` and ``runs.csv`` (one row per run, read back from the run
folders) under ``--out`` and prints the table.

    .venv/bin/python benchmarks/ablation.py --seeds 50 --tasks 40 --jobs 2   # full size
    .venv/bin/python benchmarks/ablation.py --seeds 10 --tasks 8 --jobs 2    # smaller
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import platform
import statistics
from pathlib import Path
from typing import Any

import numpy as np
from _common import Job, command_line, run_jobs, slug, write_csv

from rcnmp_opt import RCNMPConfig

BOTTLE_ENV, VIA_ENV = "rcnmp/BottlePassing2D-v0", "rcnmp/ViaPoints-v0"
BOTTLE_BUDGET, VIA_BUDGET = 400, 300
DEFAULT = "RC-NMP+ (default)"

#: change name -> the config fields it consists of ("off": those fields from the paper preset)
CHANGES: dict[str, tuple[str, ...]] = {
    "smooth wide exploration": (
        "initial_knots",
        "initial_noise",
        "mutation_knots",
        "mutation_degree",
    ),
    "rank condition": ("reward_condition",),
    "elite training share": ("train_elite_share",),
    "elite latents": ("latent_sampling", "elite_latent_scale", "posterior_variance_add"),
    "elite archive": ("replay_keep_elite",),
    "1/5th-rule mutation": (
        "mutation_adaptation",
        "mutation_sigma",
        "mutation_min",
        "mutation_decay",
    ),
    "trajectory normalization": ("normalize_trajectories", "normalize_floor"),
    "basis decoder": ("decoder_basis",),
    "reward features": ("reward_features",),
    "step size 3e-3 and KL weight": ("learning_rate", "beta"),
    "quiet crossover children": ("crossover_mutation",),
    "generations of 20 with early-stopped training": ("population_size", "train_stop_tolerance"),
    "1/5th-rule log-step 2 (via points 1)": ("mutation_adaptation_rate",),
    "elite latents shrinking with the step size": ("elite_latent_adaptation",),
    "elite-scaled noise knots (bottle only)": ("mutation_shape",),
    "local search around the elite's mean (bottle only)": (
        "refine_fraction",
        "refine_search",
        "refine_start",
        "refine_share",
    ),
    "fresh draws on a collapsed generation (bottle only)": (
        "restart_draws",
        "restart_gain",
        "restart_width",
        "restart_tasks",
        "restart_spread",
    ),
}

#: options the defaults leave off, measured switched on
OPTIONS: dict[str, dict[str, Any]] = {
    "rank condition on via points": {"reward_condition": "rank"},
    "time features instead of the basis decoder": {"time_features": 16, "decoder_basis": 0},
}


def _without(improved: RCNMPConfig, paper: RCNMPConfig, fields: tuple[str, ...]) -> RCNMPConfig:
    return improved.replace(**{f: paper.get(f) for f in fields})


def variants() -> dict[str, tuple[RCNMPConfig | None, RCNMPConfig | None]]:
    """Variant name -> (bottle config, via-point config); None configs mean CMA-ES."""
    bottle, via = RCNMPConfig.bottle(), RCNMPConfig.via_points()
    bottle_p, via_p = RCNMPConfig.paper(), RCNMPConfig.via_points_paper()
    out: dict[str, tuple[RCNMPConfig | None, RCNMPConfig | None]] = {
        "CMA-ES": (None, None),
        "RC-NMP (paper)": (bottle_p, via_p),
        "RC-NMP+ (default)": (bottle, via),
    }
    for name, fields in CHANGES.items():
        b_off, v_off = _without(bottle, bottle_p, fields), _without(via, via_p, fields)
        if b_off == bottle and v_off == via:
            continue  # the default does not use this change
        out[f"default without {name}"] = (b_off, v_off)
    for name, on in OPTIONS.items():
        out[f"default with {name}"] = (bottle.replace(**on), via.replace(**on))
    return out


def as_default(configs: dict[str, tuple[RCNMPConfig | None, RCNMPConfig | None]]) -> dict:
    """Variant name -> (bottle config is the default's, via config is the default's): a change
    the default uses on one task only leaves the other task's runs identical to the default's."""
    base = configs[DEFAULT]
    return {
        name: (name != DEFAULT and b == base[0], name != DEFAULT and v == base[1])
        for name, (b, v) in configs.items()
    }


def make_job(
    variant: str, config: RCNMPConfig | None, task: str, seed: int, out: Path, full_budget: bool
) -> Job:
    """The run of ``variant`` (its ``config``; None: CMA-ES) on ``task`` (``"bottle"``: seed
    ``seed``, stopping at the first success unless ``full_budget``; ``"via"``: task ``seed``)."""
    algo, settings = ("cmaes", {}) if config is None else ("rcnmp", config.flat())
    bottle = task == "bottle"
    return Job(
        BOTTLE_ENV if bottle else VIA_ENV,
        algo,
        seed,
        BOTTLE_BUDGET if bottle else VIA_BUDGET,
        str(out / "runs" / slug(variant) / task / f"seed{seed}"),
        env_kwargs={} if bottle else {"n_points": 2 + seed % 4},
        settings=settings,
        stop_at_success=bottle and not full_budget,
        label=variant,
    )


def run_row(variant: str, run: dict[str, Any], full_budget: bool) -> dict[str, Any]:
    """The ``runs.csv`` row of a run (a row of :func:`_common.run_jobs`) of ``variant``."""
    n_points = run["env_kwargs"].get("n_points")
    if n_points is None:  # bottle
        return {
            "variant": variant,
            "task": "bottle",
            "seed": run["seed"],
            "success": run["first_success"] is not None,
            "first_success": run["first_success"],
            "best_reward": run["best_reward"] if full_budget else None,
            "error_per_point": None,
            "seconds": run["seconds"],
        }
    return {
        "variant": variant,
        "task": f"via{n_points}",
        "seed": run["seed"],
        "success": None,
        "first_success": None,
        "best_reward": run["best_reward"],
        "error_per_point": -run["best_reward"] / n_points,
        "seconds": run["seconds"],
    }


def _describe(run: dict[str, Any]) -> str:
    n_points = run["env_kwargs"].get("n_points")
    if n_points is None:
        fs = run["first_success"]
        result = "no success" if fs is None else f"first success after {fs}"
        return f"{run['key']} bottle seed {run['seed']}: {result}"
    error = -run["best_reward"] / n_points
    return f"{run['key']} via{n_points} seed {run['seed']}: error per point {error:.4f}"


def _median_first(rows: list[dict[str, Any]]) -> float:
    firsts = [r["first_success"] if r["success"] else math.inf for r in rows]
    return statistics.median(firsts) if firsts else math.nan


def _paired(rows: list[dict[str, Any]], name: str) -> tuple[float | None, float | None]:
    """Mean and standard error over tasks of (this variant's via error - the default's)."""
    errs = {(r["variant"], r["seed"]): r["error_per_point"] for r in rows if r["task"] != "bottle"}
    diffs = [
        e - errs[(DEFAULT, s)] for (v, s), e in errs.items() if v == name and (DEFAULT, s) in errs
    ]
    if len(diffs) < 2 or name == DEFAULT:
        return None, None
    return float(np.mean(diffs)), float(np.std(diffs, ddof=1) / math.sqrt(len(diffs)))


def summarize(
    rows: list[dict[str, Any]], names: list[str], same: dict[str, tuple[bool, bool]]
) -> list[dict[str, Any]]:
    table = []
    for name in names:
        b = [r for r in rows if r["variant"] == name and r["task"] == "bottle"]
        v = [r for r in rows if r["variant"] == name and r["task"] != "bottle"]
        errs = [r["error_per_point"] for r in v]
        diff, diff_se = _paired(rows, name)
        table.append(
            {
                "variant": name,
                "bottle_successes": sum(bool(r["success"]) for r in b),
                "bottle_runs": len(b),
                "bottle_median_first": _median_first(b),
                "bottle_mean_best": float(np.mean([r["best_reward"] for r in b]))
                if b and all(r["best_reward"] is not None for r in b)
                else None,
                "via_error": float(np.mean(errs)) if errs else None,
                "via_se": float(np.std(errs, ddof=1) / math.sqrt(len(errs)))
                if len(errs) > 1
                else None,
                "via_tasks": len(v),
                "via_minus_default": diff,
                "via_minus_default_se": diff_se,
                "bottle_as_default": same[name][0],
                "via_as_default": same[name][1],
                "seconds_per_run": float(np.mean([r["seconds"] for r in b + v])),
            }
        )
    return table


def earlier_via_rows(
    path: Path, names: list[str], tasks: int, same_as: dict[str, str] | None = None
) -> list[dict[str, Any]]:
    """The via-point rows of ``names`` for tasks ``0 .. tasks-1`` from an earlier call's
    ``runs.csv``, typed as :func:`run_row` makes them; ``SystemExit`` naming what is missing.
    ``same_as`` maps a variant whose via-point config is another's (a change the via-point
    settings do not use) to that variant, whose rows it takes under its own name."""
    same_as = same_as or {}
    try:
        with path.open(newline="") as f:
            found = [r for r in csv.DictReader(f) if r["task"] != "bottle"]
    except (OSError, KeyError) as e:
        raise SystemExit(f"--via-rows {path}: expected an ablation runs.csv ({e})") from e
    rows, missing = [], []
    for name in names:
        source = same_as.get(name, name)
        mine = {int(r["seed"]): r for r in found if r["variant"] == source}
        missing += [f"{name} task {k}" for k in range(tasks) if k not in mine]
        for k in range(tasks):
            if k in mine:
                r = mine[k]
                rows.append({"variant": name, "task": r["task"], "seed": k, "success": None,
                             "first_success": None, "best_reward": float(r["best_reward"]),
                             "error_per_point": float(r["error_per_point"]),
                             "seconds": float(r["seconds"])})  # fmt: skip
    if missing:
        raise SystemExit(f"--via-rows {path} lacks {len(missing)} via-point runs: {missing[:5]}")
    return rows


def markdown(table: list[dict[str, Any]], command: str, via_rows: str | None = None) -> str:
    lines = [
        "# RC-NMP+ ablation",
        "",
        f"Command: `{command}`  ",
        f"Machine: {platform.machine()}, {platform.python_version()}; budgets: bottle "
        f"{BOTTLE_BUDGET} rollouts, via points {VIA_BUDGET} rollouts."
        + (
            f" Via-point rows from an earlier call's `{via_rows}` (not run again)."
            if via_rows
            else ""
        ),
        "",
        "| variant | bottle successes | median rollouts to 1st success | mean best reward "
        "| via error per point (± s.e.) | via minus default, paired (± s.e.) | s per run |",
        "|---|---|---|---|---|---|---|",
    ]
    for t in table:
        med = t["bottle_median_first"]
        med_s = f">{BOTTLE_BUDGET}" if med == math.inf else f"{med:g}"
        via = "" if t["via_error"] is None else f"{t['via_error']:.4f}"
        if t["via_se"] is not None:
            via += f" ± {t['via_se']:.4f}"
        best = "n/a" if t["bottle_mean_best"] is None else f"{t['bottle_mean_best']:.3f}"
        diff = ""
        if t["via_minus_default"] is not None:
            diff = f"{t['via_minus_default']:+.4f} ± {t['via_minus_default_se']:.4f}"
        bottle = f"{t['bottle_successes']}/{t['bottle_runs']} | {med_s} | {best}"
        if t["bottle_as_default"]:
            bottle = "as default | as default | as default"
        via = f"{via} ({t['via_tasks']} tasks) | {diff}"
        if t["via_as_default"]:
            via = "as default | as default"
        lines.append(f"| {t['variant']} | {bottle} | {via} | {t['seconds_per_run']:.1f} |")
    lines += [
        "",
        "Bottle runs stop at their first success (mean best reward: n/a) unless `--full-budget`.",
        "A negative paired difference means the variant has the lower via-point error.",
        "as default: the default does not use this change on that task, so the variant's runs"
        " there are the default's.",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=50, help="BottlePassing2D seeds (N)")
    parser.add_argument("--tasks", type=int, default=40, help="ViaPoints tasks (M)")
    parser.add_argument("--jobs", type=int, default=1, help="worker processes")
    parser.add_argument(
        "--variants", default="", help="comma-separated variant names (default: all)"
    )
    parser.add_argument(
        "--full-budget", action="store_true", help="bottle runs spend 400 rollouts after success"
    )
    parser.add_argument("--fresh", action="store_true", help="rerun every run, reusing none")
    parser.add_argument(
        "--keep",
        action="store_true",
        help="reuse finished runs of the same job even if the package's code changed",
    )
    parser.add_argument(
        "--via-rows",
        help="take the via-point rows from this earlier runs.csv instead of running them",
    )
    parser.add_argument("--out", default="benchmarks/results/ablation")
    args = parser.parse_args(argv)
    all_variants = variants()
    names = [n for n in args.variants.split(",") if n] or list(all_variants)
    unknown = sorted(set(names) - set(all_variants))
    if unknown:
        raise SystemExit(f"unknown variants {unknown}; known: {list(all_variants)}")
    out = Path(args.out)
    via_default = all_variants[DEFAULT][1]
    same_as = {n: DEFAULT for n in names if n != DEFAULT and all_variants[n][1] == via_default}
    earlier = (
        earlier_via_rows(Path(args.via_rows), names, args.tasks, same_as) if args.via_rows else []
    )
    planned = [
        (name, make_job(name, config, task, seed, out, args.full_budget))
        for name in names
        for task, config, n in (
            ("bottle", all_variants[name][0], args.seeds),
            ("via", all_variants[name][1], 0 if args.via_rows else args.tasks),
        )
        for seed in range(n)
    ]
    unique: dict[str, tuple[str, Job]] = {}  # job identity -> its first (variant, job)
    for name, job in planned:
        unique.setdefault(json.dumps(job.identity(), sort_keys=True), (name, job))
    print(f"{len(planned)} runs, {len(unique)} distinct, under {out / 'runs'}", flush=True)
    done = run_jobs(
        list(unique.values()),
        describe=_describe,
        parallel=args.jobs,
        keep=args.keep,
        fresh_root=out / "runs" if args.fresh else None,
    )
    by_identity = dict(zip(unique, done, strict=True))
    rows = [
        run_row(name, by_identity[json.dumps(job.identity(), sort_keys=True)], args.full_budget)
        for name, job in planned
    ]
    rows += earlier
    table = summarize(rows, names, as_default(all_variants))
    out.mkdir(parents=True, exist_ok=True)
    write_csv(rows, out / "runs.csv", nan=None)
    write_csv(table, out / "summary.csv", nan=None)
    command = command_line("ablation.py", argv)
    text = markdown(table, command, args.via_rows)
    (out / "summary.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
