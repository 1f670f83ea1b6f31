"""Ablation of RC-NMP+ (issue 8): each change on and off, beside CMA-ES on the same seeds.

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

Writes ``summary.md``, ``summary.csv`` and ``runs.csv`` (one row per run) under ``--out`` and
prints the table. Every finished run is appended to ``runs.jsonl`` at once, keyed by its
variant's settings: a killed ablation rerun with the same command redoes only what is missing
(``--fresh`` redoes everything).

    .venv/bin/python benchmarks/ablation.py --seeds 50 --tasks 40 --jobs 2   # full size
    .venv/bin/python benchmarks/ablation.py --seeds 10 --tasks 8 --jobs 2    # smaller
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import math
import os
import platform
import shlex
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import rcnmp_opt  # noqa: F401  (registers the environments)
from rcnmp_opt import RCNMPConfig, RCNMPOptimizer
from rcnmp_opt.baselines import CMAES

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
}

#: options the defaults leave off, measured switched on
OPTIONS: dict[str, dict[str, Any]] = {
    "rank condition on via points": {"reward_condition": "rank"},
    "time features instead of the basis decoder": {"time_features": 16, "decoder_basis": 0},
}


def _without(improved: RCNMPConfig, paper: RCNMPConfig, fields: tuple[str, ...]) -> RCNMPConfig:
    return improved.replace(**{f: getattr(paper, f) for f in fields})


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


def _optimizer(env: gym.Env, seed: int, config: RCNMPConfig | None) -> Any:
    if config is None:
        return CMAES.from_env(env, seed=seed)
    return RCNMPOptimizer.from_env(env, seed=seed, config=config)


def run_bottle(config: RCNMPConfig | None, seed: int, full_budget: bool = False) -> dict[str, Any]:
    env = gym.make("rcnmp/BottlePassing2D-v0")
    opt = _optimizer(env, seed, config)
    told, first, best = 0, None, -math.inf
    start = time.perf_counter()
    while told < BOTTLE_BUDGET and (full_budget or first is None):
        cands = opt.ask(min(opt.config.population_size, BOTTLE_BUDGET - told))
        rewards, info = env.unwrapped.score(np.stack([c.trajectory for c in cands]))
        opt.tell(cands, rewards.tolist())
        hits = np.flatnonzero(info["success"])
        if first is None and len(hits):
            first = told + int(hits[0]) + 1
        told += len(cands)
        best = max(best, float(rewards.max()))
    return {
        "task": "bottle",
        "seed": seed,
        "success": first is not None,
        "first_success": first,
        "best_reward": best if full_budget else None,
        "error_per_point": None,
        "seconds": time.perf_counter() - start,
    }


def run_via(config: RCNMPConfig | None, task: int) -> dict[str, Any]:
    n_points = 2 + task % 4
    env = gym.make("rcnmp/ViaPoints-v0", n_points=n_points)
    opt = _optimizer(env, task, config)  # from_env resets with seed=task
    told, best = 0, -math.inf
    start = time.perf_counter()
    while told < VIA_BUDGET:
        cands = opt.ask(min(opt.config.population_size, VIA_BUDGET - told))
        rewards = []
        for c in cands:
            env.reset(seed=task)
            rewards.append(float(env.step(c.trajectory)[1]))
        opt.tell(cands, rewards)
        told += len(cands)
        best = max(best, max(rewards))
    return {
        "task": f"via{n_points}",
        "seed": task,
        "success": None,
        "first_success": None,
        "best_reward": best,
        "error_per_point": -best / n_points,
        "seconds": time.perf_counter() - start,
    }


Job = tuple[str, str, "RCNMPConfig | None", int, bool]


def _job(args: Job) -> dict[str, Any]:
    variant, kind, config, seed, full_budget = args
    if kind == "bottle":
        row = run_bottle(config, seed, full_budget)
    else:
        row = run_via(config, seed)
    return {"variant": variant, "key": job_key(args), **row}


def job_key(job: Job) -> str:
    """What a run's result depends on: its task, seed, budget rule and settings (not its name)."""
    _, kind, config, seed, full_budget = job
    settings = "CMA-ES" if config is None else json.dumps(config.to_dict(), sort_keys=True)
    text = f"{kind}|{seed}|{full_budget and kind == 'bottle'}|{settings}"
    return hashlib.sha256(text.encode()).hexdigest()[:16]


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


def markdown(table: list[dict[str, Any]], command: str) -> str:
    lines = [
        "# RC-NMP+ ablation (issue 8)",
        "",
        f"Command: `{command}`  ",
        f"Machine: {platform.machine()}, {platform.python_version()}; budgets: bottle "
        f"{BOTTLE_BUDGET} rollouts, via points {VIA_BUDGET} rollouts.",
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
    parser.add_argument("--out", default="benchmarks/results/ablation")
    args = parser.parse_args(argv)
    all_variants = variants()
    names = [n for n in args.variants.split(",") if n] or list(all_variants)
    unknown = sorted(set(names) - set(all_variants))
    if unknown:
        raise SystemExit(f"unknown variants {unknown}; known: {list(all_variants)}")
    jobs: list[Job] = []
    for name in names:
        b_cfg, v_cfg = all_variants[name]
        jobs += [(name, "bottle", b_cfg, s, args.full_budget) for s in range(args.seeds)]
        jobs += [(name, "via", v_cfg, k, False) for k in range(args.tasks)]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log = out / "runs.jsonl"
    if args.fresh:
        log.unlink(missing_ok=True)
    done: dict[str, dict[str, Any]] = {}
    if log.exists():
        for line in log.read_text().splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:  # a line torn by a kill: that run is redone
                continue
            done[row["key"]] = row
    todo = [j for j in jobs if job_key(j) not in done]
    print(f"{len(jobs)} runs, {len(jobs) - len(todo)} already in {log}", flush=True)
    start = time.perf_counter()
    with open(log, "a") as f:

        def record(row: dict[str, Any], i: int) -> None:
            done[row["key"]] = row
            f.write(json.dumps(row) + "\n")
            f.flush()
            os.fsync(f.fileno())
            elapsed = time.perf_counter() - start
            print(
                f"[{i}/{len(todo)} {elapsed:6.0f} s] {row['variant']} {row['task']} "
                f"seed {row['seed']}: {row['seconds']:.1f} s",
                flush=True,
            )

        if args.jobs > 1:
            with ProcessPoolExecutor(args.jobs) as pool:
                futures = [pool.submit(_job, j) for j in todo]
                for i, fut in enumerate(as_completed(futures), 1):
                    record(fut.result(), i)
        else:
            for i, j in enumerate(todo, 1):
                record(_job(j), i)
    rows = [{**done[job_key(j)], "variant": j[0]} for j in jobs]
    table = summarize(rows, names, as_default(all_variants))
    with open(out / "runs.csv", "w", newline="") as f:
        fields = [k for k in rows[0] if k != "key"]
        writer = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    with open(out / "summary.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(table[0]))
        writer.writeheader()
        writer.writerows(table)
    command = shlex.join(
        ["python", "benchmarks/ablation.py", *(sys.argv[1:] if argv is None else argv)]
    )
    text = markdown(table, command)
    (out / "summary.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
