"""What the benchmark scripts share: their runs through the package's sweep, tables, figures.

The scripts are run as ``python benchmarks/<script>.py``, so Python puts this folder on the
import path and ``import _common`` finds this file.

Runs: a script describes each run as a :class:`rcnmp_opt.running.sweep.Job` (a :class:`Method`
of its table makes one) and :func:`run_jobs` runs them all through
:func:`rcnmp_opt.running.sweep.run_sweep`, which reuses a finished run whose ``job.json`` shows
the same job and package code, resumes an unfinished one and reruns a stale one.
"""

from __future__ import annotations

import csv
import io
import os
import platform
import shlex
import shutil
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from rcnmp_opt.running.results import mean_curve, standard_error
from rcnmp_opt.running.sweep import (
    Job,
    JobResult,
    cpu_model,
    describe_failures,
    machine_id,
    run_sweep,
)

__all__ = [
    "Job",
    "Method",
    "command_line",
    "figure",
    "machine_line",
    "plot_band",
    "run_jobs",
    "save_png",
    "slug",
    "standard_error",
    "write_csv",
]

# ------------------------------------------------------------------------------- runs


def box_extent(space: Any) -> float:
    """The median extent ``high - low`` of an action box ``(T, d)`` over its dimensions (the
    smallest over time; 1 where unbounded): what relative settings multiply."""
    extent = np.asarray(space.high, np.float64) - np.asarray(space.low, np.float64)
    per_dim = extent.reshape(-1, extent.shape[-1]).min(axis=0)
    return float(np.median(np.where(np.isfinite(per_dim), per_dim, 1.0)))


@dataclass(frozen=True)
class Method:
    """One line of a comparison: an algorithm of the registry, its switches, a preset."""

    label: str
    """Name in tables and legends."""
    algo: str
    """Algorithm name of :data:`rcnmp_opt.algorithms.ALGORITHMS`."""
    settings: Mapping[str, Any] = field(default_factory=dict)
    """Settings changed from the defaults (or from the preset), by flat name."""
    preset: str | None = None
    """A preset of the algorithm's config (``RCNMPConfig.presets``), or None."""

    def job(
        self,
        env: str,
        seed: int,
        budget: int,
        out: Path,
        env_kwargs: Mapping[str, Any] | None = None,
    ) -> Job:
        """This method's run on ``env`` (with ``env_kwargs``), seed ``seed``, into ``out``."""
        return Job(
            env,
            self.algo,
            seed,
            budget,
            str(out),
            env_kwargs=dict(env_kwargs or {}),
            settings=dict(self.settings),
            preset=self.preset,
            label=self.label,
        )


def run_jobs(
    jobs: Sequence[tuple[str, Job]],
    *,
    describe: Callable[[dict[str, Any]], str],
    parallel: int = 1,
    threads: int = 1,
    keep: bool = False,
    fresh_root: Path | None = None,
) -> list[dict[str, Any]]:
    """Run (or reuse) every ``(key, job)`` through the sweep, ``parallel`` at a time; one row
    per job, in job order, with its ``key``, ``label``, ``seed``, ``env_kwargs``,
    ``best_reward``, ``first_success``, ``seconds`` (the run's wall time), ``reused``,
    ``machine`` (the machine that made it, :func:`~rcnmp_opt.running.sweep.machine_id`; None
    when its ``job.json`` predates the record) and ``evaluations``. Prints ``describe(row)`` as
    each run finishes, and for a reused run whether another machine made it.

    ``keep``: reuse a finished run of the same job even if the package's code changed.
    ``fresh_root``: delete this folder first (rerun everything). Raises ``SystemExit`` listing
    the failed runs when any failed.
    """
    if fresh_root is not None and fresh_root.exists():
        shutil.rmtree(fresh_root)
    key_of = {job.out: key for key, job in jobs}
    start = time.perf_counter()

    def row(r: JobResult) -> dict[str, Any]:
        return {
            "key": key_of[r.job.out],
            "label": r.job.label,
            "seed": r.job.seed,
            "env_kwargs": dict(r.job.env_kwargs),
            "best_reward": r.best_reward,
            "first_success": r.first_success,
            "seconds": r.seconds,
            "reused": r.reused,
            "machine": r.machine,
            "evaluations": r.evaluations,
        }

    def report(r: JobResult, done: int, total: int) -> None:
        head = f"[{done}/{total} {time.perf_counter() - start:6.0f} s]"
        if not r.ok:
            print(f"{head} {r.job.name}: FAILED ({r.error})", flush=True)
            return
        tag = f"{r.seconds:.1f} s"
        if r.reused:
            tag = "reused" + {None: ", made on an unrecorded machine", machine_id(): ""}.get(
                r.machine, f", made on another machine: {r.machine}"
            )
        print(f"{head} {describe(row(r))} ({tag})", flush=True)

    results = run_sweep(
        [job for _, job in jobs],
        parallel=parallel,
        existing="refresh",
        check_code=not keep,
        threads=threads,
        on_done=report,
    )
    failed = describe_failures(results)
    if failed:
        raise SystemExit(f"{len(failed)} of {len(results)} runs failed:\n" + "\n".join(failed))
    return [row(r) for r in results]


def slug(name: str) -> str:
    """``name`` as a folder name: lower case, every character but letters and digits a dash."""
    return "".join(c if c.isalnum() else "-" for c in name.lower()).strip("-")


# ------------------------------------------------------------------------------- text


def names_in(text: str, known: Iterable[str], what: str) -> list[str]:
    """The comma-separated names of ``text``, each one of ``known``, else ``SystemExit`` naming
    the unknown ones (``what``: "families", "variants")."""
    names, choices = [x for x in text.split(",") if x], list(known)
    unknown = [x for x in names if x not in choices]
    if unknown:
        raise SystemExit(f"unknown {what}: {unknown}; known: {', '.join(choices)}")
    return names


def command_line(script: str | None = None, argv: Sequence[str] | None = None) -> str:
    """The command that made a result: ``<python> <argv as run>``, or with ``script``,
    ``python benchmarks/<script> <argv>`` (``argv``: the arguments, default the command's)."""
    if script is None:
        return shlex.join([Path(sys.executable).name, *sys.argv])
    args = sys.argv[1:] if argv is None else argv
    return shlex.join(["python", f"benchmarks/{script}", *args])


def made_elsewhere(rows: Iterable[Mapping[str, Any]]) -> str:
    """A sentence saying how many of ``rows`` (:func:`run_jobs`'s) another machine made, or
    one not recorded (before ``job.json`` named it), and which, as ``Of these 3 runs, 2 were
    made on another machine or before runs recorded theirs: cpu X (1), unrecorded (1).``; ""
    when this machine made all."""
    rows = list(rows)
    counts: dict[str, int] = {}
    for row in rows:
        made = row.get("machine")
        if made != machine_id():
            name = "unrecorded" if made is None else str(made)
            counts[name] = counts.get(name, 0) + 1
    if not counts:
        return ""
    listed = ", ".join(f"{name} ({n})" for name, n in sorted(counts.items()))
    return (
        f"Of these {len(rows)} runs, {sum(counts.values())} were made on another machine or "
        f"before runs recorded theirs: {listed}."
    )


def machine_line() -> str:
    """``Machine: <arch> (<CPU model>), <n> CPUs, Python <version>, torch <version>``: runs
    that train a network give other numbers on another CPU or torch (floating-point sums in
    another order), so a table says which it was made on."""
    try:
        torch = metadata.version("torch")
    except metadata.PackageNotFoundError:
        torch = "none"
    return (
        f"Machine: {platform.machine()} ({cpu_model()}), {os.cpu_count()} CPUs, "
        f"Python {platform.python_version()}, torch {torch}"
    )


def write_csv(table: Sequence[Mapping[str, Any]], path: Path, nan: str | None = "") -> None:
    """``table`` as CSV, the first row's keys as columns; NaN cells as the text ``nan`` (None:
    as ``csv`` writes them, ``nan``)."""
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(table[0]))
        writer.writeheader()
        for row in table:
            if nan is not None:
                row = {k: (nan if v != v else v) for k, v in row.items()}  # v != v: NaN
            writer.writerow(row)


# ------------------------------------------------------------------------------- figures


def figure(
    size: tuple[float, float], n_rows: int = 1, n_cols: int = 1, dpi: int = 100
) -> tuple[Any, np.ndarray]:
    """A figure (Agg canvas, constrained layout) of ``n_rows x n_cols`` panels of ``size``
    inches each, and its axes as an (n_rows, n_cols) array."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(size[0] * n_cols, size[1] * n_rows), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.subplots(n_rows, n_cols, squeeze=False)


def save_png(fig: Any, path: Path, colors: int = 256) -> Path:
    """Save ``fig`` as a PNG quantized to ``colors`` colours (octree: the legend's colours stay
    true), a third of the size or less, so that committed figures stay small."""
    from PIL import Image

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    buf.seek(0)
    with Image.open(buf) as im:
        q = im.convert("RGB").quantize(colors, Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE)
        q.save(path, format="PNG", optimize=True)
    return path


def plot_band(
    ax: Any, curves: Sequence[tuple[np.ndarray, np.ndarray]], label: str, color: str, **kw: Any
) -> None:
    """The mean of ``curves`` with a band of one standard error (on their common grid)."""
    grid, mean, se, _ = mean_curve(curves)
    ax.plot(grid, mean, color=color, label=label, drawstyle="steps-post", **kw)
    ok = np.isfinite(se)
    low = mean - se
    if ax.get_yscale() == "log":  # keep the band's floor positive
        low = np.maximum(low, 0.5 * mean)
    ax.fill_between(grid[ok], low[ok], (mean + se)[ok], color=color, alpha=0.18, lw=0, step="post")
