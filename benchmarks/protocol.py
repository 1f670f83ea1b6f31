"""The benchmark protocol: every method tuned alike on a tuning split, scored on a test split.

Per task family (:data:`FAMILIES`), a tuning split and a disjoint test split of task instances
(the run seed: the optimizer's seed and every rollout's ``reset`` seed, which draws the task of
the families that draw one). Every method (:data:`SPACES`: RC-NMP+, CMA-ES, BO, REPS, DREPS)
gets the same tuning budget: its defaults plus ``--configs`` configurations drawn from a grid
over its two to three most important settings, scales relative to the task's action range
(``("rel", x)``: ``x`` times the median extent of the action box over its dimensions), each run
on every tuning instance. The configuration with the best mean best reward on the tuning split
is chosen (the defaults on a tie) and written, with the sweep that chose it, to
``benchmarks/tuned/<family>.toml``. Then the defaults and the chosen settings of every method
run on the test split, and only those runs enter the tables.

Writes ``benchmarks/results/protocol/summary.md`` and ``summary.csv`` (per family and method,
defaults and tuned: successes, median rollouts to the first success, mean best reward at the
budget with its standard error, wall time per run and the optimizer's share of it) and a
learning-curve figure per family (``<family>.png``). Every run is a sweep job: a second call
reuses what finished and resumes what was killed (``docs/benchmarks.md``).

    .venv/bin/python benchmarks/protocol.py --jobs 2
    .venv/bin/python benchmarks/protocol.py --jobs 2 --families bottle_passing,via_points
    .venv/bin/python benchmarks/protocol.py --tune-instances 1 --test-instances 2 --configs 1 \\
        --out /tmp/protocol --tuned /tmp/tuned      # a quick look
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import statistics
import sys
import time
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from _common import (
    Job,
    box_extent,
    command_line,
    figure,
    machine_line,
    made_elsewhere,
    plot_band,
    run_jobs,
    save_png,
    standard_error,
    write_csv,
)

from rcnmp_opt.running.results import best_curve
from rcnmp_opt.running.rundir import load_run


@dataclass(frozen=True)
class Family:
    """A family of task instances: one environment, an instance per seed."""

    env: str
    budget: int
    tune: tuple[int, ...]
    """Seeds of the tuning split."""
    test: tuple[int, ...]
    """Seeds of the test split (disjoint from ``tune``)."""
    kwargs: Callable[[int], dict[str, Any]] = field(default=lambda seed: {})
    """Environment keyword arguments of the instance of a seed."""


def _via(seed: int) -> dict[str, Any]:
    return {"n_points": 2 + seed % 4}


TEST = tuple(range(10))
UNSEEN = tuple(range(1000, 1010))
"""The test split of the paper's tasks: RC-NMP+'s defaults were developed on their seeds 0-49."""
FAMILIES: dict[str, Family] = {
    "bottle_passing": Family("rcnmp/BottlePassing2D-v0", 400, (100, 101, 102), UNSEEN),
    "via_points": Family("rcnmp/ViaPoints-v0", 300, (100, 101, 102, 103), UNSEEN, _via),
    "bottle_ur10": Family("rcnmp/BottlePassingUR10-v0", 400, (100, 101), UNSEEN),
    "bottle_slalom": Family("rcnmp/BottleSlalom2D-v0", 400, (100, 101, 102), TEST),
    "arm_via_points": Family("rcnmp/ArmViaPoints-v0", 400, (100, 101, 102), TEST),
    "open_loop_pusher": Family("rcnmp/OpenLoopPusher-v0", 400, (100, 101, 102), TEST),
    "open_loop_pointmaze": Family("rcnmp/OpenLoopPointMaze-v0", 400, (100, 101, 102), TEST),
}
"""Family name -> its environment, budget and splits (seeds 100 and up tune; 0-9 test, and
1000-1009 on the paper's tasks)."""

Rel = tuple[str, float]
SIGMA = [("rel", x) for x in (0.02, 0.05, 0.1, 0.2, 0.4)]
SPACES: dict[str, dict[str, list[Any]]] = {
    "rcnmp": {
        "mutation_sigma": [("rel", x) for x in (0.02, 0.05, 0.1, 0.2)],
        "initial_noise": [("rel", x) for x in (0.05, 0.1, 0.2, 0.4)],
        "population_size": [20, 40],
    },
    "cmaes": {"sigma0": SIGMA, "n_basis": [5, 10, 20], "population_size": [10, 20, 40]},
    "bo": {"weight_range": [0.05, 0.1, 0.25, 0.4], "n_basis": [3, 5, 8]},
    "reps": {"sigma0": SIGMA, "epsilon": [0.25, 0.5, 1.0], "n_basis": [5, 10, 20]},
    "dreps": {"sigma0": SIGMA, "epsilon": [0.25, 0.5, 1.0], "n_basis": [5, 10, 20]},
}
"""Method -> setting -> the values tried (``("rel", x)``: relative to the action range)."""
LABELS = {"rcnmp": "RC-NMP+", "cmaes": "CMA-ES", "bo": "BO", "reps": "REPS", "dreps": "DREPS"}


# ------------------------------------------------------------------------------- settings


def action_range(env_id: str, kwargs: Mapping[str, Any]) -> float:
    """The median extent ``high - low`` of the action box over its dimensions (1 where
    unbounded): what relative scales multiply."""
    import gymnasium as gym

    import rcnmp_opt  # noqa: F401  (registers the rcnmp/... ids)

    env = gym.make(env_id, **dict(kwargs))
    try:
        return box_extent(env.action_space)
    finally:
        env.close()


def resolve(settings: Mapping[str, Any], scale: float) -> dict[str, Any]:
    """Settings with every relative value ``("rel", x)`` made absolute (``x * scale``)."""
    return {
        k: round(v[1] * scale, 6) if isinstance(v, (tuple, list)) and v[0] == "rel" else v
        for k, v in settings.items()
    }


def candidates(method: str, family: str, n: int) -> list[dict[str, Any]]:
    """The ``n`` configurations tried besides the defaults, drawn without replacement from the
    method's grid with a generator seeded by the method and family (the same every call)."""
    names, values = list(SPACES[method]), list(SPACES[method].values())
    grid = [dict(zip(names, v, strict=True)) for v in itertools.product(*values)]
    rng = np.random.default_rng(zlib.crc32(f"{family}/{method}".encode()))
    pick = rng.choice(len(grid), size=min(n, len(grid)), replace=False)
    return [grid[int(i)] for i in sorted(pick)]


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} to TOML")


def _inline(d: Mapping[str, Any]) -> str:
    return "{ " + ", ".join(f"{k} = {_toml_value(v)}" for k, v in d.items()) + " }"


def write_tuned(path: Path, family: str, f: Family, chosen: dict[str, Any], command: str) -> None:
    """``benchmarks/tuned/<family>.toml``: per method the chosen settings and the sweep."""
    lines = [
        f"# The tuned settings of the {family} family, chosen by benchmarks/protocol.py",
        f"# ({command}) on the tuning split {list(f.tune)}; evaluated on {list(f.test)} only.",
        f'env = "{f.env}"',
        f"budget = {f.budget}",
        f"tune = {list(f.tune)}",
        f"test = {list(f.test)}",
        "",
    ]
    for method, info in chosen.items():
        lines += [f"[{method}]", f"settings = {_inline(info['settings'])}", ""]
        for row in info["sweep"]:
            relative = {
                k: list(v) if isinstance(v, tuple) else v for k, v in row["relative"].items()
            }
            lines += [
                f"[[{method}.sweep]]",
                f"relative = {_inline(relative)}",
                f"settings = {_inline(row['settings'])}",
                f"score = {row['score']!r}",
                "",
            ]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines))


def read_tuned(path: Path) -> dict[str, dict[str, Any]]:
    """method -> the chosen settings of a ``tuned/<family>.toml``."""
    import tomllib

    data = tomllib.loads(path.read_text())
    return {k: dict(v["settings"]) for k, v in data.items() if isinstance(v, dict)}


# ------------------------------------------------------------------------------- jobs


def _job(family: str, f: Family, method: str, settings: dict[str, Any], seed: int, tag: str,
         out: Path) -> Job:  # fmt: skip
    return Job(
        f.env,
        method,
        seed,
        f.budget,
        str(out / "runs" / family / method / tag / f"seed{seed}"),
        env_kwargs=f.kwargs(seed),
        settings=settings,
        label=f"{LABELS[method]} {tag}",
    )


def _tag(settings: Mapping[str, Any]) -> str:
    if not settings:
        return "default"
    return "-".join(f"{k}={v}" for k, v in sorted(settings.items()))


def _describe(row: dict[str, Any]) -> str:
    fs = row["first_success"]
    done = "" if fs is None else f", first success after {fs}"
    return f"{row['key']} seed {row['seed']}: best {row['best_reward']:.4g}{done}"


def tuning_plan(
    family: str, methods: Sequence[str], n_configs: int, out: Path
) -> tuple[dict[str, list[tuple[dict[str, Any], dict[str, Any]]]], list[tuple[str, Job]]]:
    """Per method its configurations (relative, absolute settings; the defaults first), and
    every tuning run: each configuration on each instance of the tuning split."""
    f = FAMILIES[family]
    scale = action_range(f.env, f.kwargs(f.tune[0]))
    plan: dict[str, list[tuple[dict[str, Any], dict[str, Any]]]] = {}
    jobs: list[tuple[str, Job]] = []
    for method in methods:
        drawn = candidates(method, family, n_configs)
        plan[method] = [({}, {})] + [(c, resolve(c, scale)) for c in drawn]
        for _, settings in plan[method]:
            tag = _tag(settings)
            for seed in f.tune:
                job = _job(family, f, method, settings, seed, tag, out)
                jobs.append((f"{family}/{method}/{tag}", job))
    return plan, jobs


def tune(family: str, methods: Sequence[str], args: argparse.Namespace, command: str) -> None:
    """Run the tuning sweep of ``family`` and write its ``tuned/<family>.toml``."""
    f = FAMILIES[family]
    plan, jobs = tuning_plan(family, methods, args.configs, Path(args.out))
    print(f"\n{family}: tuning, {len(jobs)} runs", flush=True)
    rows = run_jobs(jobs, describe=_describe, parallel=args.jobs, keep=args.keep)
    by_key: dict[str, list[float]] = {}
    for row in rows:
        by_key.setdefault(row["key"], []).append(row["best_reward"])
    chosen = {}
    for method, configs in plan.items():
        sweep = []
        for rel, settings in configs:
            score = float(np.mean(by_key[f"{family}/{method}/{_tag(settings)}"]))
            sweep.append({"relative": rel, "settings": settings, "score": score})
        best = max(sweep, key=lambda r: (r["score"], not r["settings"]))  # defaults on a tie
        chosen[method] = {"settings": best["settings"], "sweep": sweep}
    path = Path(args.tuned) / f"{family}.toml"
    write_tuned(path, family, f, {**kept_methods(path, f, chosen), **chosen}, command)


def kept_methods(path: Path, f: Family, chosen: Mapping[str, Any]) -> dict[str, Any]:
    """The sections of other methods in an existing ``tuned/<family>.toml`` of the same
    environment, budget and tuning split: a call tuning some methods keeps the others'."""
    import tomllib

    if not path.is_file():
        return {}
    data = tomllib.loads(path.read_text())
    here = (f.env, f.budget, list(f.tune))
    if (data.get("env"), data.get("budget"), data.get("tune")) != here:
        return {}
    return {k: v for k, v in data.items() if isinstance(v, dict) and k not in chosen}


def evaluate(family: str, methods: Sequence[str], args: argparse.Namespace) -> list[dict[str, Any]]:
    """Run the defaults and the tuned settings of every method on the test split; one row per
    (method, kind, instance), kind ``default`` or ``tuned`` (the same runs when tuning kept the
    defaults)."""
    f = FAMILIES[family]
    tuned = read_tuned(Path(args.tuned) / f"{family}.toml")
    out = Path(args.out)
    kinds = {method: {"default": {}, "tuned": tuned.get(method, {})} for method in methods}
    jobs: dict[str, tuple[str, Job]] = {}  # by run folder: each distinct run once
    for method, by_kind in kinds.items():
        for settings in by_kind.values():
            tag = _tag(settings)
            for seed in f.test:
                job = _job(family, f, method, settings, seed, tag, out)
                jobs.setdefault(job.out, (f"{method}/{tag}", job))
    print(f"\n{family}: test split, {len(jobs)} runs", flush=True)
    done = run_jobs(list(jobs.values()), describe=_describe, parallel=args.jobs, keep=args.keep)
    by_out = {job.out: row for row, (_, job) in zip(done, jobs.values(), strict=True)}
    rows = []
    for method, by_kind in kinds.items():
        for kind, settings in by_kind.items():
            for seed in f.test:
                job = _job(family, f, method, settings, seed, _tag(settings), out)
                run = load_run(job.out, population=False)
                row = {**by_out[job.out], "key": f"{method}|{kind}", "out": job.out}
                row["optimizer_time"] = float(run.history[-1].get("optimizer_time") or 0.0)
                row["generations"] = len(run.history)
                row["first_generation_success"] = float(run.history[0].get("success_rate") or 0.0)
                rows.append(row)
    return rows


# ------------------------------------------------------------------------------- tables


def table(family: str, rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for key in dict.fromkeys(r["key"] for r in rows):
        method, kind = key.split("|")
        sel = [r for r in rows if r["key"] == key]
        best = [r["best_reward"] for r in sel]
        firsts = [r["first_success"] for r in sel if r["first_success"] is not None]
        wall = float(np.mean([r["seconds"] for r in sel]))
        opt = float(np.mean([r["optimizer_time"] for r in sel]))
        per_generation = float(
            np.mean([r["optimizer_time"] / max(r["generations"], 1) for r in sel])
        )
        out.append(
            {
                "family": family,
                "method": method,
                "settings": kind,
                "runs": len(sel),
                "successes": len(firsts),
                "median_first_success": statistics.median(firsts) if firsts else None,
                "best_reward_mean": float(np.mean(best)),
                "best_reward_se": standard_error(best),
                "seconds_per_run": wall,
                "optimizer_share": opt / wall if wall > 0 else math.nan,
                "optimizer_s_per_generation": per_generation,
                "first_generation_success": float(
                    np.mean([r["first_generation_success"] for r in sel])
                ),
            }
        )
    return out


def markdown(
    tables: dict[str, list[dict[str, Any]]],
    command: str,
    wall: float,
    run_time: float,
    results: Mapping[str, Sequence[Mapping[str, Any]]] | None = None,
) -> str:
    runs = {r["out"]: r for rows in (results or {}).values() for r in rows if "out" in r}
    elsewhere = made_elsewhere(runs.values())  # each run once (defaults may equal tuned)
    lines = [
        "# The benchmark protocol: test split, defaults and tuned settings",
        "",
        f"Command: `{command}`  ",
        f"{machine_line()}; this call {wall / 60:.1f} min (runs finished by earlier calls are "
        f"reused, not timed again); the test-split runs took {run_time / 60:.1f} min of run time "
        "in all. Each method's settings were chosen on "
        "a tuning split of other task instances (`benchmarks/tuned/<family>.toml`); these runs "
        "are on the test split only. Successes: runs with a success within the budget; median "
        "rollouts to the first success over those; best reward at the budget, mean ± s.e. over "
        "the instances; first generation passing: the share of the first generation's "
        "rollouts with a success, averaged over the instances; optimizer share: the run's time "
        "in ask and tell." + (f" {elsewhere}" if elsewhere else ""),
    ]
    lines += [
        "",
        "## Headline: tuned against tuned",
        "",
        "Each cell: best reward at the budget, mean ± s.e. over the test instances (the best of "
        "the row in bold) · runs with a success · median rollouts to the first success. "
        "RC-NMP+ vs CMA-ES: level when the means differ by at most the larger standard error.",
        "",
        *headline(tables, "tuned"),
        "",
        "## Headline: defaults against defaults",
        "",
        *headline(tables, "default"),
        "",
        "## RC-NMP+ with its defaults against CMA-ES",
        "",
        "Paired: RC-NMP+'s best reward minus CMA-ES's, instance by instance (mean ± s.e.), and "
        "the instances RC-NMP+ won; the verdicts are the unpaired ones above.",
        "",
        *promise(tables, results),
    ]
    for family, rows in tables.items():
        f = FAMILIES[family]
        lines += [
            "",
            f"## {family}: `{f.env}`, {f.budget} rollouts, {len(f.test)} test instances",
            "",
            "| method | settings | successes | median rollouts to first success "
            "| first generation passing | best reward (mean ± s.e.) | s per run | optimizer share "
            "| optimizer s per generation |",
            "|---|---|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for t in rows:
            med = "—" if t["median_first_success"] is None else f"{t['median_first_success']:g}"
            se = "" if math.isnan(t["best_reward_se"]) else f" ± {t['best_reward_se']:.4g}"
            lines.append(
                f"| {LABELS[t['method']]} | {t['settings']} | {t['successes']}/{t['runs']} "
                f"| {med} | {t['first_generation_success']:.1%} "
                f"| {t['best_reward_mean']:.4g}{se} | {t['seconds_per_run']:.1f} "
                f"| {t['optimizer_share']:.0%} | {t['optimizer_s_per_generation']:.3g} |"
            )
    return "\n".join(lines) + "\n"


def _verdict(a: Mapping[str, Any], b: Mapping[str, Any]) -> str:
    """``a`` against ``b`` on the mean best reward: level when the difference is within the
    larger of their standard errors, else ahead or behind."""
    diff = a["best_reward_mean"] - b["best_reward_mean"]
    noise = max(a["best_reward_se"], b["best_reward_se"], 0.0)
    return "level" if abs(diff) <= noise else ("ahead" if diff > 0 else "behind")


def _cell(t: Mapping[str, Any], bold: bool) -> str:
    mean = f"**{t['best_reward_mean']:.3g}**" if bold else f"{t['best_reward_mean']:.3g}"
    se = "" if math.isnan(t["best_reward_se"]) else f" ± {t['best_reward_se']:.2g}"
    med = "—" if t["median_first_success"] is None else f"{t['median_first_success']:g}"
    return f"{mean}{se} · {t['successes']}/{t['runs']} · {med}"


def headline(tables: Mapping[str, list[dict[str, Any]]], kind: str) -> list[str]:
    """One row per family, one column per method (settings ``kind``): mean best reward ± s.e.
    (the best in bold) · successes · median rollouts to the first success; and RC-NMP+'s
    standing against CMA-ES of the same kind."""
    methods = [m for m in LABELS if any(t["method"] == m for rows in tables.values() for t in rows)]
    lines = [
        "| family (budget) | " + " | ".join(LABELS[m] for m in methods) + " | RC-NMP+ vs CMA-ES |",
        "|---" * (len(methods) + 2) + "|",
    ]
    for family, rows in tables.items():
        by = {t["method"]: t for t in rows if t["settings"] == kind}
        best = max(t["best_reward_mean"] for t in by.values())
        cells = [
            _cell(by[m], by[m]["best_reward_mean"] == best) if m in by else "" for m in methods
        ]
        vs = _verdict(by["rcnmp"], by["cmaes"]) if {"rcnmp", "cmaes"} <= set(by) else ""
        lines.append(
            f"| {family} ({FAMILIES[family].budget}) | " + " | ".join(cells) + f" | {vs} |"
        )
    return lines


def paired(rows: Sequence[Mapping[str, Any]], key: str, other: str) -> dict[str, Any] | None:
    """The runs of ``key`` against those of ``other`` on the same test instances (seeds): the
    mean difference of their best rewards instance by instance, its standard error, the
    instances ``key`` won and their count; None without a shared instance."""
    a = {r["seed"]: r["best_reward"] for r in rows if r["key"] == key}
    b = {r["seed"]: r["best_reward"] for r in rows if r["key"] == other}
    diff = [a[seed] - b[seed] for seed in a if seed in b]
    if not diff:
        return None
    return {"mean": float(np.mean(diff)), "se": standard_error(diff),
            "won": sum(d > 0 for d in diff), "n": len(diff)}  # fmt: skip


def _paired_cell(p: Mapping[str, Any] | None) -> str:
    if p is None:
        return "—"
    se = "" if math.isnan(p["se"]) else f" ± {p['se']:.2g}"
    return f"{p['mean']:+.3g}{se}, {p['won']}/{p['n']} won"


def promise(
    tables: Mapping[str, list[dict[str, Any]]],
    results: Mapping[str, Sequence[Mapping[str, Any]]] | None = None,
) -> list[str]:
    """RC-NMP+ with its defaults against CMA-ES tuned and with its defaults, per family; with
    the per-instance ``results``, also the paired differences (:func:`paired`), which tell a
    consistent difference from the spread between instances that the verdicts' standard errors
    include (the verdicts stay unpaired, as the protocol defines them)."""
    head = (
        "| family | successes (RC-NMP+ / CMA-ES tuned) | median first success | best reward: vs "
        "CMA-ES tuned | vs CMA-ES defaults | RC-NMP+ s per run, optimizer share, per generation |"
    )
    rule = "|---|---|---|---|---|---|"
    if results is not None:
        head += " paired, RC-NMP+ - CMA-ES tuned | paired, RC-NMP+ - CMA-ES defaults |"
        rule += "---|---|"
    lines = [head, rule]
    for family, rows in tables.items():
        by = {(t["method"], t["settings"]): t for t in rows}
        r, c, d = (
            by.get(("rcnmp", "default")),
            by.get(("cmaes", "tuned")),
            by.get(("cmaes", "default")),
        )
        if r is None or c is None or d is None:
            continue
        med = [x["median_first_success"] for x in (r, c)]
        lines.append(
            f"| {family} | {r['successes']}/{r['runs']} / {c['successes']}/{c['runs']} "
            f"| {' / '.join('—' if m is None else f'{m:g}' for m in med)} "
            f"| {_verdict(r, c)} | {_verdict(r, d)} "
            f"| {r['seconds_per_run']:.1f} s, {r['optimizer_share']:.0%}, "
            f"{r['optimizer_s_per_generation']:.2f} s |"
        )
        if results is not None:
            runs = results.get(family, [])
            lines[-1] += "".join(
                f" {_paired_cell(paired(runs, 'rcnmp|default', other))} |"
                for other in ("cmaes|tuned", "cmaes|default")
            )
    return lines


def plot(family: str, rows: list[dict[str, Any]], path: Path) -> None:
    fig, axes = figure((6.4, 4.2))
    ax = axes[0, 0]
    methods = list(dict.fromkeys(r["key"].split("|")[0] for r in rows))
    for key in dict.fromkeys(r["key"] for r in rows):
        method, kind = key.split("|")
        curves = [best_curve(load_run(r["out"], population=False)) for r in rows if r["key"] == key]
        color = f"C{methods.index(method)}"
        style = {"ls": "-" if kind == "tuned" else ":", "lw": 1.8 if kind == "tuned" else 1.2}
        plot_band(ax, curves, f"{LABELS[method]} ({kind})", color, **style)
    ax.set_xlabel("rollouts")
    ax.set_ylabel("best reward so far")
    ax.set_title(f"{family}: test split, mean ± s.e. (solid: tuned, dotted: defaults)",
                 fontsize="medium")  # fmt: skip
    ax.grid(alpha=0.3)
    ax.legend(fontsize="x-small", loc="lower right", ncol=2)
    save_png(fig, path)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--families", default=",".join(FAMILIES), help="families (default all)")
    p.add_argument("--methods", default=",".join(SPACES), help="methods (default all)")
    p.add_argument("--configs", type=int, default=4, help="configurations besides the defaults")
    p.add_argument("--tune-instances", type=int, help="use only the first N tuning instances")
    p.add_argument("--test-instances", type=int, help="use only the first N test instances")
    p.add_argument("--jobs", type=int, default=1, help="runs in parallel")
    p.add_argument("--keep", action="store_true", help="reuse runs made by other package code")
    p.add_argument("--skip-tuning", action="store_true", help="use the committed tuned files")
    p.add_argument("--out", default="benchmarks/results/protocol")
    p.add_argument("--tuned", default="benchmarks/tuned")
    args = p.parse_args(argv)
    families = [x for x in args.families.split(",") if x]
    methods = [x for x in args.methods.split(",") if x]
    unknown = [x for x in families if x not in FAMILIES] + [x for x in methods if x not in SPACES]
    if unknown:
        raise SystemExit(f"unknown families or methods: {unknown}")
    for name in families:  # the splits of a smaller call are prefixes of the full ones
        f = FAMILIES[name]
        FAMILIES[name] = Family(f.env, f.budget, f.tune[: args.tune_instances],
                                f.test[: args.test_instances], f.kwargs)  # fmt: skip
        assert not set(FAMILIES[name].tune) & set(FAMILIES[name].test)
    command = command_line("protocol.py", argv)
    start = time.perf_counter()
    if not args.skip_tuning:
        for name in families:
            tune(name, methods, args, command)
    results = {name: evaluate(name, methods, args) for name in families}
    tables = {name: table(name, rows) for name, rows in results.items()}
    wall = time.perf_counter() - start
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_csv([row for rows in tables.values() for row in rows], out / "summary.csv")
    runs = {r["out"]: r["seconds"] for rows in results.values() for r in rows}  # each run once
    text = markdown(tables, command, wall, sum(runs.values()), results)
    (out / "summary.md").write_text(text)
    for name, rows in results.items():
        plot(name, rows, out / f"{name}.png")
    print()
    print(text, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
