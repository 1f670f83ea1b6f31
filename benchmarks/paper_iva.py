"""Paper IV.A, stochastic sampling: RC-NMP's prior samples cover the demonstrations' range where
CNMP's deterministic representation gives one curve (paper Fig. 2).

The six demonstrations of the paper's Fig. 2 (:data:`SO`: three bumps up, three down, one start,
one end) are the training set of three models, each trained for ``--train-steps`` mini-batch steps:

- CNMP (:class:`rcnmp_opt.baselines.CNMP`, registry defaults): conditioned on the start point it
  predicts one mean curve with a standard deviation; its 20 "samples" coincide;
- RC-NMP (:class:`rcnmp_opt.RCNMPOptimizer`, defaults) and RC-NMP with its published preset
  (:meth:`~rcnmp_opt.RCNMPConfig.paper`): the demonstrations are told as one generation of equal
  reward, then 20 trajectories are decoded from prior latents ``N(0, I)`` at that reward.

Coverage at time ``t``: the share of the demonstrations' range ``[min_j y_j(t), max_j y_j(t)]``
spanned by the samples (clipped to that range), over the times where the range is at least a
tenth of its largest (near the common start and end it shrinks to nothing). Also measured: the
coverage against the number of samples (mean over ``--draws`` fresh draws) and, per
demonstration, the distance (largest over time) to its nearest sample.

Writes to ``--out`` (default ``benchmarks/results/iva``): ``figure.png`` (the curves over the
demonstrations, CNMP with its ±2 std band), ``coverage.png`` (coverage over time, and against
the number of samples) and ``summary.md``; prints the figures.

    .venv/bin/python benchmarks/paper_iva.py            # 3000 steps, 5 seeds (~4 min)
    .venv/bin/python benchmarks/paper_iva.py --small    # 600 steps, 1 seed (~15 s)
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from _common import command_line, figure, save_png

SO = [(0.65, -0.456), (0.45, -0.478), (0.35, -0.4102), (-0.65, 0.456), (-0.45, 0.478)]
SO += [(-0.35, 0.4102)]
"""``(s, o)`` of the six demonstrations ``y(x) = exp(-x^2 / (2 s^2)) / (sqrt(2 pi) s) + o``,
``x`` in ``[-0.5, 0.5]`` at time ``x + 0.5`` (``docs/reproducing.md``, IV.A)."""
N_SAMPLES = 20
RANGE_FLOOR = 0.1
"""Coverage is measured where the demonstrations' range is at least this share of its largest."""
MODELS = ("CNMP", "RC-NMP", "RC-NMP (paper preset)")


def demonstrations(horizon: int = 200) -> np.ndarray:
    """``y(x) = exp(-x^2 / (2 s^2)) / (sqrt(2 pi) s) + o`` on ``x in [-0.5, 0.5]``, (6, T, 1)."""
    x = np.linspace(-0.5, 0.5, horizon)
    curves = [np.exp(-(x**2) / (2 * s * s)) / (np.sqrt(2 * np.pi) * s) + o for s, o in SO]
    return np.stack(curves)[:, :, None]


def coverage(samples: np.ndarray, demos: np.ndarray) -> np.ndarray:
    """Coverage at each time, shape (T,): share of the demonstrations' range (n_demos, T, 1)
    spanned by ``samples`` (n, T, 1); NaN where the range is under :data:`RANGE_FLOOR`."""
    lo, hi = demos[..., 0].min(0), demos[..., 0].max(0)
    s = np.clip(samples[..., 0], lo, hi)
    width = hi - lo
    with np.errstate(invalid="ignore", divide="ignore"):
        cov = (s.max(0) - s.min(0)) / width
    return np.where(width >= RANGE_FLOOR * width.max(), cov, np.nan)


def band_coverage(mean: np.ndarray, std: np.ndarray, demos: np.ndarray) -> np.ndarray:
    """Coverage (T,) of the demonstrations' range by the band ``mean ± 2 std`` (each (T, 1))."""
    band = np.stack([mean - 2 * std, mean + 2 * std])
    return coverage(band, demos)


def nearest(samples: np.ndarray, demos: np.ndarray) -> np.ndarray:
    """Per demonstration, the largest distance over time to its nearest sample, (n_demos,)."""
    d = np.abs(samples[None, :, :, 0] - demos[:, None, :, 0]).max(axis=2)  # (demos, samples)
    return d.min(axis=1)


# ------------------------------------------------------------------------------- models


def train_models(
    demos: np.ndarray, seed: int, steps: int
) -> dict[str, tuple[Callable[[int], np.ndarray], Any]]:
    """The three models trained on ``demos``: name -> (draw n samples (n, T, 1), the model)."""
    from rcnmp_opt import RCNMPConfig, RCNMPOptimizer
    from rcnmp_opt.baselines import CNMP

    cnmp = CNMP(demos, seed=seed, train_steps=steps)
    cnmp.predict()  # trains
    out: dict[str, tuple[Callable[[int], np.ndarray], Any]] = {
        "CNMP": (lambda n: cnmp.sample(n), cnmp)
    }
    for name, config in [
        ("RC-NMP", RCNMPConfig(train_steps_first=steps)),
        ("RC-NMP (paper preset)", RCNMPConfig.paper(train_steps_first=steps)),
    ]:
        opt = RCNMPOptimizer(demos, seed=seed, config=config)
        cands = opt.ask(n=len(demos))
        opt.tell(cands, [0.0] * len(cands))  # one generation of equal reward: trains
        out[name] = (lambda n, o=opt: o.sample(n, variance=1.0), opt)
    return out


# ------------------------------------------------------------------------------- figures


def plot_figure(
    demos: np.ndarray, samples: dict[str, np.ndarray], cnmp: Any, covs: dict[str, float], path: Path
) -> None:
    """The paper's Fig. 2: CNMP's one curve with its band, RC-NMP's samples; demos in colour."""
    t = np.linspace(0, 1, demos.shape[1])
    fig, (axes,) = figure((4.3, 3.9), 1, len(MODELS))
    mean, std = cnmp.predict()
    for ax, name in zip(axes, MODELS, strict=True):
        for j, d in enumerate(demos):
            ax.plot(t, d[:, 0], color=f"C{j}", lw=1.6, alpha=0.9, zorder=3)
        if name == "CNMP":
            ax.fill_between(
                t, mean[:, 0] - 2 * std[:, 0], mean[:, 0] + 2 * std[:, 0], color="gray", alpha=0.3
            )
            ax.plot(t, samples[name][0, :, 0], color="black", lw=2.6, zorder=4)
            text = f"{N_SAMPLES} samples = one curve (black), ±2 std band (gray)"
        else:
            for s in samples[name]:
                ax.plot(t, s[:, 0], color="black", lw=0.8, alpha=0.6, zorder=4)
            text = f"{N_SAMPLES} prior samples (black)"
        ax.set_title(f"{name}: coverage {covs[name]:.0%}\n{text}", fontsize="small")
        ax.set_xlabel("normalized time t")
        ax.grid(alpha=0.25)
    axes[0].set_ylabel("y (demonstrations in colour)")
    fig.suptitle("Paper IV.A: six demonstrations, trajectories generated after training")
    save_png(fig, path)


def plot_coverage(
    t_cov: dict[str, np.ndarray],
    band: np.ndarray,
    n_grid: np.ndarray,
    by_n: dict[str, np.ndarray],
    path: Path,
) -> None:
    """Coverage over time (20 samples) and mean coverage vs number of samples."""
    t = np.linspace(0, 1, len(band))
    fig, ((ax, ax_n),) = figure((5.0, 3.9), 1, 2)
    colors = {"CNMP": "C3", "RC-NMP": "C0", "RC-NMP (paper preset)": "C2"}
    for name in MODELS:
        ax.plot(t, t_cov[name], color=colors[name], lw=2, label=f"{name}, {N_SAMPLES} samples")
        mean, sd = by_n[name].mean(0), by_n[name].std(0)
        ax_n.plot(n_grid, mean, color=colors[name], lw=2, marker=".", label=name)
        ax_n.fill_between(n_grid, mean - sd, mean + sd, color=colors[name], alpha=0.2, lw=0)
    ax.plot(t, band, color=colors["CNMP"], lw=1.2, ls="--", label="CNMP ±2 std band")
    ax.set_xlabel("normalized time t")
    ax.set_ylabel("share of the demonstrations' range covered")
    ax.set_title("coverage over time (where the range is wide)", fontsize="small")
    ax.set_ylim(-0.03, 1.03)
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small", loc="lower center")
    ax_n.set_xscale("log")
    ax_n.set_xticks(n_grid, [str(n) for n in n_grid])
    ax_n.minorticks_off()
    ax_n.set_xlabel("number of samples")
    ax_n.set_ylabel("mean coverage over time")
    ax_n.set_title("coverage vs number of samples (mean ± s.d. over draws)", fontsize="small")
    ax_n.set_ylim(-0.03, 1.03)
    ax_n.grid(alpha=0.3, which="both")
    ax_n.legend(fontsize="small", loc="upper left")
    save_png(fig, path)


# ------------------------------------------------------------------------------- main


def _pm(values: Sequence[float]) -> str:
    if len(values) < 2:
        return f"{values[0]:.1%}"
    se = statistics.stdev(values) / math.sqrt(len(values))
    return f"{np.mean(values):.1%} ± {se:.1%}"


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    size = p.add_mutually_exclusive_group()
    size.add_argument("--full", action="store_true", help="3000 steps, 5 seeds, 20 draws")
    size.add_argument("--small", action="store_true", help="600 steps, 1 seed, 5 draws")
    p.add_argument("--train-steps", type=int, help="training steps of each model")
    p.add_argument("--seeds", type=int, help="training seeds (the figures show seed 0)")
    p.add_argument("--draws", type=int, help="draws per number of samples")
    p.add_argument("--out", help="output folder (default benchmarks/results/iva)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    args = p.parse_args(argv)
    steps = args.train_steps or (600 if args.small else 3000)
    seeds = args.seeds or (1 if args.small else 5)
    draws = args.draws or (5 if args.small else 20)
    out = Path(args.out or ("runs/paper/iva-small" if args.small else "benchmarks/results/iva"))
    if min(steps, seeds, draws) < 1:
        raise SystemExit("--train-steps, --seeds and --draws must be positive")
    torch.set_num_threads(args.threads)
    command = command_line()
    print(command)
    start = time.perf_counter()

    demos = demonstrations()
    n_grid = np.array([1, 2, 3, 5, 10, 20, 50])
    per_seed: dict[str, list[float]] = {m: [] for m in MODELS}
    mid: dict[str, list[float]] = {m: [] for m in MODELS}
    near: dict[str, list[np.ndarray]] = {m: [] for m in MODELS}
    band_seed: list[float] = []
    for seed in range(seeds):
        models = train_models(demos, seed, steps)
        samples = {m: draw(N_SAMPLES) for m, (draw, _) in models.items()}
        t_cov = {m: coverage(s, demos) for m, s in samples.items()}
        for m in MODELS:
            per_seed[m].append(float(np.nanmean(t_cov[m])))
            mid[m].append(float(t_cov[m][demos.shape[1] // 2]))
            near[m].append(nearest(samples[m], demos))
        cnmp = models["CNMP"][1]
        band = band_coverage(*cnmp.predict(), demos)
        band_seed.append(float(np.nanmean(band)))
        print(
            f"seed {seed}: mean coverage "
            + ", ".join(f"{m} {per_seed[m][-1]:.1%}" for m in MODELS)
            + f"; CNMP ±2 std band {band_seed[-1]:.1%}",
            flush=True,
        )
        if seed == 0:
            by_n = {
                m: np.array(
                    [
                        [np.nanmean(coverage(draw(int(n)), demos)) for n in n_grid]
                        for _ in range(draws)
                    ]
                )
                for m, (draw, _) in models.items()
            }
            out.mkdir(parents=True, exist_ok=True)
            covs = {m: per_seed[m][0] for m in MODELS}
            plot_figure(demos, samples, cnmp, covs, out / "figure.png")
            plot_coverage(t_cov, band, n_grid, by_n, out / "coverage.png")
    wall = time.perf_counter() - start

    lines = [
        "# Paper IV.A: stochastic sampling, coverage of the six demonstrations",
        "",
        f"Command: `{command}`  ",
        f"{steps} training steps per model, {seeds} training seed(s), {N_SAMPLES} samples; "
        f"coverage = share of the demonstrations' range spanned by the samples, mean over the "
        f"times where the range is at least {RANGE_FLOOR:.0%} of its largest (mean ± s.e. over "
        f"seeds). Machine: {platform.machine()}, {os.cpu_count()} CPUs; wall time "
        f"{wall / 60:.1f} min.",
        "",
        "| model | mean coverage | coverage at t = 0.5 | distance of each demonstration to its "
        "nearest sample (largest over time; mean over seeds) |",
        "|---|---:|---:|---|",
    ]
    for m in MODELS:
        d = np.mean(near[m], axis=0)
        lines.append(
            f"| {m} | {_pm(per_seed[m])} | {_pm(mid[m])} | {', '.join(f'{x:.2f}' for x in d)} |"
        )
    lines += [
        "",
        f"CNMP's ±2 std band (not a trajectory) spans {_pm(band_seed)} of the range. Seed 0, "
        "mean coverage against the number of samples: "
        + "; ".join(
            f"{m}: "
            + ", ".join(f"{n} {c:.0%}" for n, c in zip(n_grid, by_n[m].mean(0), strict=True))
            for m in MODELS
        )
        + ".",
    ]
    md = "\n".join(lines) + "\n"
    (out / "summary.md").write_text(md)
    print()
    print(md)
    for name in ("figure.png", "coverage.png", "summary.md"):
        print(f"wrote {out / name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
