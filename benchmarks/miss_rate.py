"""How often a run never succeeds: each method's tuned settings on many instances no split uses.

Ten test instances cannot tell a miss rate of one run in a hundred from none, and on the bottle
tasks one miss decides a family's mean (``docs/benchmarks.md``, "Misses"). This runs every method
of ``--methods`` with the settings the protocol chose for it on the tuning split
(``benchmarks/tuned/<family>.toml``, the defaults where tuning kept them), and RC-NMP+'s defaults
with ``--set`` changes as a further line, on the probe seeds ``--seeds`` (default 300-399:
neither tuning, screening nor test instances of any family; the bottle tasks' geometry is the same
at every seed, so a seed draws only the runs' randomness there).

Prints one line per run and a table per family: runs, runs that never succeeded (their seeds),
median rollouts to the first success of the passing runs, mean best reward at the budget with its
standard error, over all runs and over the passing ones. Writes ``<family>.md`` under
``--results``. Runs live beside the protocol's (``<out>/runs/<family>/<method>/<tag>/seed<N>``),
so a second call reuses what finished.

    .venv/bin/python benchmarks/miss_rate.py --jobs 2
    .venv/bin/python benchmarks/miss_rate.py --jobs 2 --families bottle_slalom --seeds 300-349 \\
        --set restart_draws=4
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from _common import command_line, machine_line, made_elsewhere, names_in, run_jobs, standard_error
from candidate_defaults import SCREEN, parse_settings
from protocol import FAMILIES, LABELS, _describe, _job, _tag, action_range, read_tuned, resolve

PROBE = tuple(range(300, 400))
"""The default probe seeds: no family tunes, screens or tests on them."""


def parse_seeds(text: str) -> tuple[int, ...]:
    """``"300-399"`` (inclusive) or ``"300,305,310"``; refuses a seed of any split."""
    try:
        if "-" in text:
            lo, hi = (int(t) for t in text.split("-", 1))
            seeds = tuple(range(lo, hi + 1))
        else:
            seeds = tuple(int(t) for t in text.split(","))
    except ValueError:
        raise SystemExit(f"--seeds must be FIRST-LAST or a comma list, got {text!r}") from None
    if not seeds:
        raise SystemExit(f"--seeds names no seed: {text!r}")
    used = set(SCREEN).union(*(set(f.tune) | set(f.test) for f in FAMILIES.values()))
    clash = sorted(set(seeds) & used)
    if clash:
        raise SystemExit(f"--seeds must avoid the tuning, screening and test seeds, got {clash}")
    return seeds


def lines_of(
    family: str, methods: Sequence[str], relative: Mapping[str, Any]
) -> dict[str, tuple[str, dict[str, Any]]]:
    """Line name -> (method, absolute settings): each method tuned, and RC-NMP+ with ``--set``."""
    f = FAMILIES[family]
    tuned = read_tuned(Path("benchmarks/tuned") / f"{family}.toml")
    lines = {f"{LABELS[m]} tuned": (m, dict(tuned.get(m, {}))) for m in methods}
    if relative:
        scale = action_range(f.env, f.kwargs(f.tune[0]))
        changed = ", ".join(f"{k}={v}" for k, v in relative.items())
        lines[f"RC-NMP+ defaults, {changed}"] = ("rcnmp", resolve(relative, scale))
    return lines


def summarize(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Runs, misses (their seeds), median first success and mean best rewards of some runs."""
    passed = [r for r in rows if r["first_success"] is not None]
    best = [r["best_reward"] for r in rows]
    best_passed = [r["best_reward"] for r in passed]
    return {
        "runs": len(rows),
        "missed": [r["seed"] for r in rows if r["first_success"] is None],
        "median_first": statistics.median(r["first_success"] for r in passed) if passed else None,
        "best": (statistics.mean(best), standard_error(best)),
        "best_passed": (statistics.mean(best_passed), standard_error(best_passed))
        if passed
        else None,
    }


def _pm(pair: tuple[float, float] | None) -> str:
    return "—" if pair is None else f"{pair[0]:.4g} ± {pair[1]:.2g}"


def markdown(family: str, table: Mapping[str, dict[str, Any]], header: str) -> str:
    out = [
        f"# Misses on {family}: {FAMILIES[family].env}, budget {FAMILIES[family].budget}",
        "",
        header,
        "",
        "| line | runs | never succeeded | median first success | best, all runs | best, runs that succeeded |",  # noqa: E501
        "|---|---:|---|---:|---|---|",
    ]
    for name, s in table.items():
        seeds = f" ({', '.join(map(str, s['missed']))})" if s["missed"] else ""
        first = "—" if s["median_first"] is None else f"{s['median_first']:g}"
        out.append(
            f"| {name} | {s['runs']} | {len(s['missed'])}{seeds} | {first} | {_pm(s['best'])} | {_pm(s['best_passed'])} |"  # noqa: E501
        )
    return "\n".join(out) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--families", default="bottle_passing", help="families (default bottle_passing)")
    p.add_argument("--methods", default="rcnmp,cmaes", help="methods, tuned (default rcnmp,cmaes)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a further line: RC-NMP+'s defaults with these changes")  # fmt: skip
    p.add_argument("--seeds", default=f"{PROBE[0]}-{PROBE[-1]}", help="probe seeds (300-399)")
    p.add_argument("--jobs", type=int, default=1, help="runs in parallel")
    p.add_argument("--keep", action="store_true", help="reuse runs made by other package code")
    p.add_argument("--out", default="benchmarks/results/protocol", help="the protocol's folder")
    p.add_argument("--results", default="benchmarks/results/miss_rate")
    args = p.parse_args(argv)
    families = names_in(args.families, FAMILIES, "families")
    methods = names_in(args.methods, LABELS, "methods")
    relative = parse_settings(args.set) if args.set else {}
    seeds = parse_seeds(args.seeds)
    out, results = Path(args.out), Path(args.results)
    results.mkdir(parents=True, exist_ok=True)
    for family in families:
        f = FAMILIES[family]
        lines = lines_of(family, methods, relative)
        jobs = {
            name: [(name, _job(family, f, m, s, seed, _tag(s), out)) for seed in seeds]
            for name, (m, s) in lines.items()
        }
        print(f"\n{family}: {sum(map(len, jobs.values()))} runs on seeds {args.seeds}", flush=True)
        start = time.perf_counter()
        flat = [job for name in jobs for job in jobs[name]]
        rows = run_jobs(flat, describe=_describe, parallel=args.jobs, keep=args.keep)
        wall = time.perf_counter() - start
        table = {name: summarize([r for r in rows if r["key"] == name]) for name in jobs}
        settings = "; ".join(f"{name}: {lines[name][1] or 'defaults'}" for name in lines)
        elsewhere = made_elsewhere(rows)
        header = (
            f"`{command_line('miss_rate.py', argv)}`: {len(rows)} runs, "
            f"{sum(not r['reused'] for r in rows)} run now, {wall / 60:.1f} min. {machine_line()}."
            + (f" {elsewhere}" if elsewhere else "")
            + f" Seeds {args.seeds}, which no split uses. Settings: {settings}. Best reward at the"
            " budget, mean ± standard error; median first success over the runs that succeeded."
        )
        text = markdown(family, table, header)
        (results / f"{family}.md").write_text(text)
        print("\n" + text, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
