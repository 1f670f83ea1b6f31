"""``python -m rcnmp_opt.demo`` (``make demo``): RC-NMP on the planar bottle-passing task.

Runs :class:`~rcnmp_opt.RCNMPOptimizer` with its defaults (RC-NMP+) on
``rcnmp/BottlePassing2D-v0`` for 400 rollouts (seed 0), with a progress bar; prints whether it
succeeded, the best reward and the rollouts used; and writes the run folder and its figures
(``learning_curve.png``, ``population.png``) into ``demo_out/``. About a minute on 2 CPU cores.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from rcnmp_opt.cli import ProgressBar, print_summary
from rcnmp_opt.running.plotting import plot_dir
from rcnmp_opt.running.rundir import RUN_FILES
from rcnmp_opt.running.runner import optimize

__all__ = ["main"]

ENV_ID = "rcnmp/BottlePassing2D-v0"


def main(argv: Sequence[str] | None = None) -> int:
    """Run the demo; returns the exit status (0 whether or not the task was solved)."""
    parser = argparse.ArgumentParser(prog="python -m rcnmp_opt.demo", description=__doc__)
    parser.add_argument("--budget", type=int, default=400, help="rollouts (default 400)")
    parser.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    parser.add_argument("--out", default="demo_out", help="output folder (default demo_out)")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)

    out = Path(args.out)
    for name in RUN_FILES:  # the demo's own files of an earlier demo: start afresh
        (out / name).unlink(missing_ok=True)
    if not args.quiet:
        print(f"RC-NMP on {ENV_ID}: {args.budget} rollouts, seed {args.seed}")
    t0 = time.perf_counter()
    result = optimize(
        ENV_ID,
        "rcnmp",
        budget=args.budget,
        seed=args.seed,
        out=out,
        callbacks=[ProgressBar("RC-NMP", disable=args.quiet)],
    )
    figures = plot_dir(out)
    print_summary(result, quiet=False)
    print(f"wall time:     {time.perf_counter() - t0:.1f} s")
    for path in figures:
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
