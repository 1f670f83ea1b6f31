"""Summaries of run folders (read with :func:`rcnmp_opt.running.rundir.load_run`): curves, tables.

>>> from rcnmp_opt.running.results import standard_error
>>> round(standard_error([1.0, 2.0, 3.0]), 4)
0.5774
"""

from __future__ import annotations

import csv
import math
import os
import statistics
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rcnmp_opt.running.rundir import RunData

__all__ = [
    "SUMMARY_FIELDS",
    "OriginGain",
    "SummaryRow",
    "best_curve",
    "fidelity_curve",
    "fidelity_entry",
    "mean_curve",
    "origin_gains",
    "standard_error",
    "step_size_curve",
    "summarize",
    "write_summary_csv",
    "write_summary_md",
]


def standard_error(values: Sequence[float]) -> float:
    """Standard error of the mean (sample standard deviation / sqrt(n)); NaN for n < 2."""
    v = [float(x) for x in values]
    return statistics.stdev(v) / math.sqrt(len(v)) if len(v) >= 2 else math.nan


def best_curve(run: RunData) -> tuple[np.ndarray, np.ndarray]:
    """``(rollouts (G,), best reward so far (G,))`` of a run; NaN while every rollout failed."""
    x = np.array([row["evaluations"] for row in run.history], dtype=np.float64)
    y = np.array(
        [np.nan if row["best_reward"] is None else row["best_reward"] for row in run.history],
        dtype=np.float64,
    )
    return x, y


def fidelity_entry(row: dict[str, Any], quantile: float) -> dict[str, Any] | None:
    """The ``fidelity`` entry of a history row at ``quantile``, or None (no entry, or a row of
    an algorithm that does not log it)."""
    for entry in row.get("fidelity") or ():
        if abs(entry["quantile"] - quantile) < 1e-9:
            return entry
    return None


def fidelity_curve(
    run: RunData, quantile: float = 1.0, key: str = "distance"
) -> tuple[np.ndarray, np.ndarray]:
    """``(rollouts (G,), value (G,))`` of the logged conditional fidelity (history column
    ``fidelity``, RC-NMP runs) at ``quantile``: ``key`` is ``"distance"``, ``"max_distance"``
    or ``"spread"`` (trajectory units). Generations without that entry are left out; a run
    without the column gives empty arrays."""
    x, y = [], []
    for row in run.history:
        entry = fidelity_entry(row, quantile)
        if entry is not None:
            x.append(row["evaluations"])
            y.append(entry[key])
    return np.array(x, dtype=np.float64), np.array(y, dtype=np.float64)


def step_size_curve(run: RunData) -> tuple[np.ndarray, np.ndarray]:
    """``(rollouts (G,), step size (G,))`` of the history column ``step_size``, as a share of
    the run's first logged step size; rows without one, or with 0 (a log scale cannot show
    it), are left out, and a run whose optimizer logs none gives empty arrays."""
    rows = [(r["evaluations"], r["step_size"]) for r in run.history if r.get("step_size")]
    if not rows or rows[0][1] <= 0:
        return np.zeros(0), np.zeros(0)
    x, s = np.array(rows, dtype=np.float64).T
    return x, s / s[0]


def mean_curve(
    curves: Sequence[tuple[np.ndarray, np.ndarray]],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Several best-so-far curves on one rollout grid: ``(grid, mean, standard error, count)``.

    Each curve holds its value until its next point and its last value after it ends (the best
    so far does not change once a run stops); before its first point it has none. The standard
    error is NaN where fewer than two curves have a value.
    """
    grid = np.unique(np.concatenate([x for x, _ in curves])) if curves else np.zeros(0)
    values = np.full((len(curves), grid.size), np.nan)
    for i, (x, y) in enumerate(curves):
        idx = np.searchsorted(x, grid, side="right") - 1
        values[i, idx >= 0] = y[idx[idx >= 0]]
    count = np.sum(~np.isnan(values), axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        total = np.nansum(values, axis=0)
        mean = np.where(count > 0, total / np.maximum(count, 1), np.nan)
        sq = np.nansum((values - mean) ** 2, axis=0)
        se = np.where(
            count >= 2, np.sqrt(sq / np.maximum(count - 1, 1) / np.maximum(count, 1)), np.nan
        )
    return grid, mean, se, count


SUMMARY_FIELDS = (
    "env",
    "algorithm",
    "runs",
    "successes",
    "median_rollouts_to_success",
    "best_reward_mean",
    "best_reward_se",
    "rollouts_mean",
)
"""Columns of ``summary.csv``."""


@dataclass(frozen=True)
class SummaryRow:
    """One environment x algorithm over seeds.

    ``median_rollouts_to_success`` is over the runs that succeeded (None if none did);
    ``best_reward_mean`` and ``best_reward_se`` are over the final best rewards of the runs
    (``se`` NaN for a single run).
    """

    env: str
    algorithm: str
    runs: int
    successes: int
    median_rollouts_to_success: float | None
    best_reward_mean: float
    best_reward_se: float
    rollouts_mean: float


def summarize(runs: Iterable[RunData]) -> list[SummaryRow]:
    """One :class:`SummaryRow` per (env, algorithm), in first-seen order."""
    groups: dict[tuple[str, str], list[RunData]] = {}
    for run in runs:
        groups.setdefault((run.env_id, run.algorithm), []).append(run)
    out = []
    for (env, algo), members in groups.items():
        to_success = [r.first_success for r in members if r.first_success is not None]
        best = [r.best_reward for r in members]
        out.append(
            SummaryRow(
                env=env,
                algorithm=algo,
                runs=len(members),
                successes=len(to_success),
                median_rollouts_to_success=(
                    float(statistics.median(to_success)) if to_success else None
                ),
                best_reward_mean=float(np.mean(best)),
                best_reward_se=standard_error(best),
                rollouts_mean=float(np.mean([r.evaluations for r in members])),
            )
        )
    return out


@dataclass(frozen=True)
class OriginGain:
    """What one origin of candidates (an optimizer's part) gave one environment x algorithm.

    ``new_bests`` counts the generations whose best candidate came from ``origin`` and raised
    the run's best, in the first and the second half of each run's rollouts; ``gain_share`` is
    that origin's share of the summed raises in each half, over the runs (NaN in a half
    without any raise). The first generation has no best before it, so it counts in neither.
    """

    env: str
    algorithm: str
    origin: str
    new_bests: tuple[int, int]
    gain_share: tuple[float, float]


def origin_gains(runs: Iterable[RunData]) -> list[OriginGain]:
    """Which origin made each raise of the run's best (history column ``best_origin``), per
    (env, algorithm), in first-seen order, origins by their summed share; runs logged before
    the column, or whose optimizer labels every candidate alike, give nothing to compare."""
    groups: dict[tuple[str, str], dict[str, np.ndarray]] = {}
    for run in runs:
        if not run.history or "best_origin" not in run.history[-1]:
            continue
        per_origin = groups.setdefault((run.env_id, run.algorithm), {})
        half = run.evaluations / 2
        before = None
        for row in run.history:
            best = row["best_reward"]
            if best is not None and before is not None and best > before:
                origin = row.get("best_origin") or "unknown"
                tally = per_origin.setdefault(origin, np.zeros((2, 2)))  # [count, gain] x half
                h = int(row["evaluations"] > half)
                tally[h] += (1.0, best - before)
            if best is not None:
                before = best
    out = []
    for (env, algo), per_origin in groups.items():
        if len(per_origin) < 2:
            continue
        total = np.sum(list(per_origin.values()), axis=0)[:, 1]
        with np.errstate(invalid="ignore", divide="ignore"):
            shares = {
                o: np.where(total > 0, t[:, 1] / total, np.nan) for o, t in per_origin.items()
            }
        for origin in sorted(per_origin, key=lambda o: -np.nansum(shares[o])):
            count = per_origin[origin][:, 0]
            out.append(
                OriginGain(
                    env=env,
                    algorithm=algo,
                    origin=origin,
                    new_bests=(int(count[0]), int(count[1])),
                    gain_share=(float(shares[origin][0]), float(shares[origin][1])),
                )
            )
    return out


def _csv_value(v: Any) -> Any:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return ""
    return v


def write_summary_csv(rows: Sequence[SummaryRow], path: str | os.PathLike[str]) -> None:
    """``summary.csv``: :data:`SUMMARY_FIELDS` columns, empty cells for missing values."""
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(SUMMARY_FIELDS)
        for r in rows:
            writer.writerow([_csv_value(getattr(r, k)) for k in SUMMARY_FIELDS])


def write_summary_md(
    rows: Sequence[SummaryRow],
    path: str | os.PathLike[str],
    origins: Sequence[OriginGain] = (),
) -> None:
    """``summary.md``: a Markdown table, one row per environment x algorithm, and a second one,
    one row per origin, of :func:`origin_gains` where ``origins`` holds any."""
    lines = [
        "| env | algorithm | runs | successes | median rollouts to first success "
        "| final best reward (mean ± s.e.) | rollouts used (mean) |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        median = (
            "—" if r.median_rollouts_to_success is None else f"{r.median_rollouts_to_success:g}"
        )
        se = "" if math.isnan(r.best_reward_se) else f" ± {r.best_reward_se:.3f}"
        lines.append(
            f"| {r.env} | {r.algorithm} | {r.runs} | {r.successes} | {median} "
            f"| {r.best_reward_mean:.3f}{se} | {r.rollouts_mean:g} |"
        )
    if origins:
        lines += [
            "",
            "Which part of the optimizer made each new best (history column `best_origin`), in "
            "the first / second half of the rollouts:",
            "",
            "| env | algorithm | origin | new bests | share of the gain |",
            "|---|---|---|---:|---:|",
        ]

        def share(x: float) -> str:
            return "—" if math.isnan(x) else f"{x:.2f}"

        lines += [
            f"| {o.env} | {o.algorithm} | {o.origin} | {o.new_bests[0]} / {o.new_bests[1]} "
            f"| {share(o.gain_share[0])} / {share(o.gain_share[1])} |"
            for o in origins
        ]
    Path(path).write_text("\n".join(lines) + "\n")
