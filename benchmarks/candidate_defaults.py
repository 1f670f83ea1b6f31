"""A candidate default of RC-NMP+ against its current defaults, on the protocol's tuning split.

The protocol (``benchmarks/protocol.py``, ``docs/benchmarks.md``) keeps a test split of task
instances that no choice of settings may see. A new default is chosen here, on the tuning split
of every family (:data:`protocol.FAMILIES`): RC-NMP+ with its defaults and with the candidate
settings (``--set``, repeatable) run on each tuning instance, side by side, and the table says
per family whether the candidate is ahead, level or behind (mean best reward at the budget;
"level" within the larger standard error), how often it wins instance by instance, and what it
costs per generation. The defaults' runs are the protocol's own tuning runs (the same folders
under ``<out>/runs/<family>/rcnmp/default/``), reused when they exist.

    .venv/bin/python benchmarks/candidate_defaults.py --jobs 2 --set train_steps=100
    .venv/bin/python benchmarks/candidate_defaults.py --jobs 2 --set units=action_range \\
        --set mutation_sigma=0.05 --name scale-free
    .venv/bin/python benchmarks/candidate_defaults.py --set initial_noise=rel:0.2   # relative

``rel:X`` is X times the family's action range (:func:`protocol.action_range`). Writes
``<results>/<name>.md`` (default ``benchmarks/results/candidates/``).

With two to four tuning instances a family, a change of 0.01 on the bottle tasks is within the
noise of one candidate run. ``--split screen`` judges the candidate on a screening split
instead: the first ``--instances`` seeds of :data:`SCREEN` of every family (default 6), disjoint
from its tuning and test seeds, so a candidate can be screened on more instances than the
tuning split has without touching the test split. Writes ``<results>/<name>-screen.md``.
``--split both`` pools the tuning and the screening instances (``<name>-both.md``).
``--user-tasks N`` adds the two tasks in a user's units of ``benchmarks/user_tasks.py`` (the
3-link arm in radians, Reacher's open-loop torques), N runs each from seed 200 on, where the
package's families may not say what a user's task does. Each user run's result is kept in
``<out>/runs/user_tasks/`` (a JSON file a run, by task, seed and settings, with the whole config
they resolve to) and reused by a later call of the same package code (with ``--keep``, of any,
but never where the config resolves otherwise now: after a change of a default the defaults' kept
runs are made again), so the defaults' user runs are made once.

    .venv/bin/python benchmarks/candidate_defaults.py --jobs 2 --split screen --instances 6 \
        --set train_stop_tolerance=0.1

Each table also judges the candidate instance by instance (:func:`paired_verdict`): both
settings run on the same instances with the same seeds, so the mean of their differences, with
its own standard error, tells a small consistent change from noise that the unpaired verdict
(two means, each with its spread over instances) calls level.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import statistics
import sys
import time
from collections.abc import Sequence
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import numpy as np
import user_tasks
from _common import (
    Job,
    command_line,
    machine_line,
    made_elsewhere,
    names_in,
    run_jobs,
    standard_error,
)
from protocol import FAMILIES, _describe, _job, _tag, _verdict, action_range, resolve

from rcnmp_opt import RCNMPConfig, RCNMPOptimizer
from rcnmp_opt.running.rundir import jsonable, load_run
from rcnmp_opt.running.sweep import code_version, machine_id, same_config


def parse_settings(items: Sequence[str]) -> dict[str, Any]:
    """``KEY=VALUE`` items as settings: VALUE as JSON, ``rel:X`` as a relative value, else the
    string itself."""
    settings: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"--set expects KEY=VALUE, got {item!r}")
        if text.startswith("rel:"):
            settings[key] = ("rel", float(text[4:]))
            continue
        try:
            settings[key] = json.loads(text)
        except json.JSONDecodeError:
            settings[key] = text
    return settings


def verdict(candidate: Sequence[float], defaults: Sequence[float]) -> str:
    """``ahead``, ``behind`` or ``level`` (the means within the larger standard error), as the
    protocol's tables judge (:func:`protocol._verdict`)."""

    def summary(values: Sequence[float]) -> dict[str, float]:
        return {"best_reward_mean": float(np.mean(values)),
                "best_reward_se": standard_error(list(values))}  # fmt: skip

    return _verdict(summary(candidate), summary(defaults))


def paired_verdict(candidate: Sequence[float], defaults: Sequence[float]) -> str:
    """``ahead``, ``behind`` or ``level`` on the differences instance by instance: level when
    their mean is within its standard error (or there is only one instance)."""
    diff = np.asarray(candidate, float) - np.asarray(defaults, float)
    if len(diff) < 2:
        return "level"
    mean, se = float(diff.mean()), standard_error(list(diff))
    return "level" if abs(mean) <= se else ("ahead" if mean > 0 else "behind")


def pooled_z(differences: Sequence[Sequence[float]]) -> float:
    """Stouffer's z of paired differences (candidate - defaults) over families: each family's
    t statistic (mean over its standard error) as a one-sided p with n - 1 degrees of freedom,
    that p as a standard normal quantile, their sum over the square root of their count.

    A change that changes nothing gives a draw of N(0, 1), however small each family's sample;
    a small loss in most families, each within its noise, gives a clearly negative z. Families
    of one instance are left out; all differences zero count as z = 0."""
    from scipy import stats

    zs = []
    for d in differences:
        d = np.asarray(d, float)
        if len(d) < 2:
            continue
        mean, se = float(d.mean()), standard_error(list(d))
        t = 0.0 if mean == 0 else (mean / se if se > 0 else math.copysign(math.inf, mean))
        p = float(np.clip(stats.t.cdf(t, len(d) - 1), 1e-12, 1 - 1e-12))
        zs.append(float(stats.norm.ppf(p)))
    return float(sum(zs) / math.sqrt(len(zs))) if zs else 0.0


def chance_of_some_behind(sizes: Sequence[int]) -> float:
    """The probability that a change that changes nothing is paired behind (:func:`
    paired_verdict`) on at least one of families of these instance counts, by chance alone:
    each family's t statistic below -1, with n - 1 degrees of freedom, independently."""
    from scipy import stats

    level = [1 - float(stats.t.cdf(-1, n - 1)) for n in sizes if n >= 2]
    return 1 - math.prod(level)


SCREEN = tuple(range(200, 220))
"""Seeds of the screening split (``--split screen``): no family tunes or tests on them."""


def split_seeds(family: str, split: str, instances: int) -> tuple[int, ...]:
    """The family's instances a candidate is judged on: its tuning split, the first
    ``instances`` screening seeds, or both (never a test seed)."""
    f = FAMILIES[family]
    if split == "tune":
        return f.tune
    if split == "both":
        return (*f.tune, *split_seeds(family, "screen", instances))
    if not 1 <= instances <= len(SCREEN):
        raise SystemExit(f"--instances must be between 1 and {len(SCREEN)}, got {instances}")
    seeds = SCREEN[:instances]
    assert not set(seeds) & (set(f.tune) | set(f.test)), family
    return seeds


def plan(
    families: Sequence[str],
    relative: dict[str, Any],
    out: Path,
    split: str = "tune",
    instances: int = 6,
) -> tuple[dict[str, dict[str, Any]], list[tuple[str, Job]]]:
    """Per family the candidate's absolute settings, and every run: the defaults and the
    candidate on each instance of the family's tuning (or screening) split, never its test
    split."""
    jobs, chosen = [], {}
    for family in families:
        f = FAMILIES[family]
        settings = resolve(relative, action_range(f.env, f.kwargs(f.tune[0])))
        chosen[family] = settings
        for kind, s in (("default", {}), ("candidate", settings)):
            for seed in split_seeds(family, split, instances):
                jobs.append((f"{family}|{kind}", _job(family, f, "rcnmp", s, seed, _tag(s), out)))
    return chosen, jobs


USER_TASKS = ("arm", "reacher")
"""The tasks of ``benchmarks/user_tasks.py`` that ``--user-tasks`` adds."""


def table_name(name: str, split: str) -> str:
    """The file of a candidate's table: ``name`` with the split's suffix (``-screen``,
    ``-both``; none for the tuning split), once, even where ``name`` already ends in it."""
    suffix = {"tune": "", "screen": "-screen", "both": "-both"}[split]
    return f"{name.removesuffix(suffix) if suffix else name}{suffix}.md"


def _user_run(item: tuple[str, str, int, dict[str, Any]]) -> dict[str, Any]:
    task, kind, seed, settings = item
    user_tasks.register_my_tasks()
    best, seconds = user_tasks.run(task, "rcnmp", seed, user_tasks.BUDGET, settings)
    return {"key": f"user:{task}|{kind}", "seed": seed, "best_reward": best, "seconds": seconds}


_RESOLVED: dict[tuple[str, str], dict[str, Any]] = {}


def _resolved_config(task: str, settings: dict[str, Any]) -> dict[str, Any]:
    """Every setting RC-NMP+ gets on a user task with ``settings`` (the defaults resolved), as a
    run's kept result records them: a kept run whose config differs ran other defaults."""
    key = (task, json.dumps(settings, sort_keys=True))
    if key not in _RESOLVED:
        user_tasks.register_my_tasks()
        env = user_tasks.TASKS[task]()
        try:
            budget = user_tasks.BUDGET
            opt = RCNMPOptimizer.from_env(env, seed=0, max_evaluations=budget, **settings)
            _RESOLVED[key] = json.loads(json.dumps(jsonable(opt.config.to_dict())))
        finally:
            env.close()
    return _RESOLVED[key]


def _user_cache_file(cache: Path, item: tuple[str, str, int, dict[str, Any]]) -> Path:
    """Where a user-task run's result is kept: by task, seed and settings (not by kind, so the
    defaults' runs are shared by every candidate)."""
    task, _, seed, settings = item
    digest = hashlib.sha1(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:12]
    return cache / f"{task}-{digest}-seed{seed}-budget{user_tasks.BUDGET}.json"


def _cached_user_run(
    cache: Path | None, item: tuple[str, str, int, dict[str, Any]], keep: bool
) -> dict[str, Any] | None:
    """The kept result of a user-task run, or None: none kept, another run's settings (a hash
    clash), a config that resolves otherwise now (a default changed since the run, which
    ``keep`` does not excuse; a setting added since at its old behaviour matches, as for the
    families' runs), or a run of other package code unless ``keep``."""
    if cache is None:
        return None
    path = _user_cache_file(cache, item)
    try:
        kept = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if kept.get("settings") != json.loads(json.dumps(item[3])):
        return None
    task, kind, seed, settings = item
    if not same_config(kept.get("config"), _resolved_config(task, settings), RCNMPConfig):
        print(f"user:{task}|{kind} seed {seed}: kept run ran other settings (a default changed "
              "since?); made again")  # fmt: skip
        return None
    if not keep and kept.get("code_version") != code_version():
        return None
    return {"key": f"user:{task}|{kind}", "seed": seed, "best_reward": kept["best_reward"],
            "seconds": kept["seconds"], "machine": kept.get("machine")}  # fmt: skip


def user_runs(
    relative: dict[str, Any], n: int, jobs: int, cache: Path | None = None, keep: bool = False
) -> list[dict[str, Any]]:
    """The defaults and the candidate on each user task, seeds ``SCREEN[:n]``; rows as the
    families' (no per-generation time: ``per_generation`` is NaN). ``cache``: a folder where
    each run's result is kept and reused by a later call (``keep``: even from other package
    code), so the defaults' user runs are made once."""
    if not 0 <= n <= len(SCREEN):
        raise SystemExit(f"--user-tasks must be between 0 and {len(SCREEN)}, got {n}")
    user_tasks.register_my_tasks()
    items = []
    for task in USER_TASKS:
        settings = resolve(relative, user_tasks.action_range(task))
        items += [(task, kind, seed, s) for kind, s in (("default", {}), ("candidate", settings))
                  for seed in SCREEN[:n]]  # fmt: skip
    rows: list[dict[str, Any] | None] = [_cached_user_run(cache, i, keep) for i in items]
    for row in rows:
        if row is not None:
            print(f"{row['key']} seed {row['seed']}: best {row['best_reward']:.4f} (reused)")
    todo = [k for k, row in enumerate(rows) if row is None]
    with ExitStack() as stack:
        run_all: Any = map  # one at a time in this process, or in a pool of ``jobs``
        if jobs > 1 and len(todo) > 1:
            from concurrent.futures import ProcessPoolExecutor

            run_all = stack.enter_context(ProcessPoolExecutor(max_workers=jobs)).map
        for k, row in zip(todo, run_all(_user_run, [items[k] for k in todo]), strict=True):
            print(f"{row['key']} seed {row['seed']}: best {row['best_reward']:.4f} "
                  f"({row['seconds']:.1f} s)", flush=True)  # fmt: skip
            rows[k] = row = {**row, "machine": machine_id()}
            if cache is not None:  # written as each finishes: a killed call loses only the rest
                path = _user_cache_file(cache, items[k])
                path.parent.mkdir(parents=True, exist_ok=True)
                kept = {"settings": items[k][3],
                        "config": _resolved_config(items[k][0], items[k][3]),
                        "best_reward": row["best_reward"],
                        "seconds": row["seconds"], "code_version": code_version(),
                        "machine": machine_id()}  # fmt: skip
                path.write_text(json.dumps(kept, indent=1))
    return [
        {**row, "per_generation": float("nan"), "reused": k not in todo}
        for k, row in enumerate(rows)
        if row is not None
    ]


def _seconds(rows: Sequence[dict[str, Any]]) -> str:
    """The median optimizer seconds a generation, or a dash (user tasks do not record it)."""
    values = [r["per_generation"] for r in rows if not np.isnan(r["per_generation"])]
    return f"{statistics.median(values):.2f}" if values else "—"


def _per_generation(out: str) -> float:
    run = load_run(out, population=False)
    return float(run.history[-1].get("optimizer_time") or 0.0) / max(len(run.history), 1)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", required=True)
    p.add_argument("--name", help="the candidate's name (default: its settings)")
    p.add_argument("--families", default=",".join(FAMILIES), help="families (default all)")
    p.add_argument("--jobs", type=int, default=1, help="runs in parallel")
    p.add_argument("--keep", action="store_true", help="reuse runs made by other package code")
    p.add_argument("--out", default="benchmarks/results/protocol", help="the protocol's folder")
    p.add_argument("--results", default="benchmarks/results/candidates")
    p.add_argument(
        "--split", choices=("tune", "screen", "both"), default="tune", help="instances judged on"
    )
    p.add_argument("--instances", type=int, default=6, help="screening instances a family")
    p.add_argument("--user-tasks", type=int, default=0, help="runs on each user task (default 0)")
    args = p.parse_args(argv)
    families = names_in(args.families, FAMILIES, "families")
    relative = parse_settings(args.set)
    chosen, jobs = plan(families, relative, Path(args.out), args.split, args.instances)
    where = {"tune": "tuning", "screen": "screening", "both": "tuning + screening"}[args.split]
    print(f"{len(jobs)} runs on the {where} split of {len(families)} families", flush=True)
    start = time.perf_counter()
    rows = run_jobs(jobs, describe=_describe, parallel=args.jobs, keep=args.keep)
    for row, (_, job) in zip(rows, jobs, strict=True):
        row["per_generation"] = _per_generation(job.out)
    rows += user_runs(
        relative, args.user_tasks, args.jobs, Path(args.out) / "runs" / "user_tasks", args.keep
    )
    wall = time.perf_counter() - start
    judged = families + [f"user:{t}" for t in USER_TASKS if args.user_tasks]
    name = args.name or "-".join(a.replace("=", "-") for a in args.set)
    screening = f"screening instances (seeds {SCREEN[0]} on; neither tuning nor test instances)"
    instances = {
        "tune": "the protocol's tuning instances only",
        "screen": screening,
        "both": f"the protocol's tuning instances and {args.instances} {screening}",
    }[args.split]
    elsewhere = made_elsewhere(rows)  # reused runs another machine made, if any
    lines = [
        f"# Candidate default `{name}` on the {where} split",
        "",
        f"`{command_line('candidate_defaults.py', argv)}`: {len(rows)} runs, "
        f"{sum(not r['reused'] for r in rows)} run now, {wall / 60:.1f} min. {machine_line()}."
        + (f" {elsewhere}" if elsewhere else ""),
        "",
        "RC-NMP+ with its defaults against the defaults with "
        + ", ".join(f"`{k}={v}`" for k, v in relative.items())
        + f" (relative values resolved per family), on {instances}. "
        "Best reward at the budget, mean ± standard error; wins: instances where the candidate's "
        "best reward is higher; paired: the mean difference instance by instance (candidate - "
        "defaults) ± its standard error, and its verdict; optimizer seconds per generation.",
        "",
        "| family | instances | defaults | candidate | verdict | wins | paired | paired verdict "
        "| s/gen defaults | s/gen candidate |",
        "|---|---:|---|---|---|---:|---|---|---:|---:|",
    ]
    counts = {"ahead": 0, "level": 0, "behind": 0}
    paired_counts = dict(counts)
    differences = []
    for family in judged:
        d = [r for r in rows if r["key"] == f"{family}|default"]
        c = [r for r in rows if r["key"] == f"{family}|candidate"]
        db, cb = [r["best_reward"] for r in d], [r["best_reward"] for r in c]
        v = verdict(cb, db)
        counts[v] += 1
        wins = sum(x > y for x, y in zip(cb, db, strict=True))
        pv = paired_verdict(cb, db)
        paired_counts[pv] += 1
        diff = [x - y for x, y in zip(cb, db, strict=True)]
        differences.append(diff)
        lines.append(
            f"| {family} | {len(d)} | {np.mean(db):.4g} ± {standard_error(db):.2g} | "
            f"{np.mean(cb):.4g} ± {standard_error(cb):.2g} | {v} | {wins}/{len(d)} | "
            f"{np.mean(diff):+.3g} ± {standard_error(diff):.2g} | {pv} | "
            f"{_seconds(d)} | {_seconds(c)} |"
        )
    lines += [
        "",
        f"Ahead on {counts['ahead']}, level on {counts['level']}, behind on {counts['behind']} "
        f"of {len(judged)} families and user tasks; paired: ahead on {paired_counts['ahead']}, "
        f"level on {paired_counts['level']}, behind on {paired_counts['behind']}; pooled paired "
        f"z {pooled_z(differences):+.2f} (Stouffer over the {len(judged)}: a change that changes "
        "nothing draws it from N(0, 1), and is paired behind somewhere with probability "
        f"{chance_of_some_behind([len(d) for d in differences]):.2f}). Settings per family: "
        + "; ".join(f"{k} {v}" for k, v in chosen.items())
        + ".",
        "",
    ]
    text = "\n".join(lines)
    results = Path(args.results)
    results.mkdir(parents=True, exist_ok=True)
    (results / table_name(name, args.split)).write_text(text)
    print()
    print(text, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
