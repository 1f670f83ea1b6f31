"""Crash safety: a CLI run killed with SIGKILL at random moments, the checkpoint write included,
and resumed each time, ends with exactly the history and best trajectory of an uninterrupted run.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from rcnmp_opt.running.rundir import read_history
from rcnmp_opt.running.runner import optimize

ENV = "rcnmp/BottlePassing2D-v0"
CASES = {
    "rcnmp": dict(
        population_size=20,
        encoder_layers=[16],
        decoder_layers=[16],
        train_steps=60,
        train_steps_first=60,
    ),
    "cmaes": dict(population_size=20, n_basis=5),
}
SEED = 3
# Per algorithm: rollout budget, most history lines to wait past the last kill, longest extra
# delay (s). CMA-ES generations take milliseconds, so its run is longer and its kills quicker.
KILLS = {"rcnmp": (160, 2, 0.4), "cmaes": (1000, 8, 0.01)}

# Runs the CLI with the checkpoint write stalled half-way: the temporary file is half written
# when the test kills the process, as a crash during the write would leave it.
_STALLED_WRITE = textwrap.dedent(
    """
    import os, sys, tempfile, time
    from pathlib import Path
    import rcnmp_opt.core.checkpoint as ck
    real = ck.atomic_write_bytes
    def stalled(path, data):
        if Path(path).name == "checkpoint.pt" and Path(path).exists():
            fd, tmp = tempfile.mkstemp(prefix=f".{Path(path).name}.", suffix=".tmp",
                                       dir=Path(path).parent)
            os.write(fd, data[: len(data) // 2]); os.fsync(fd)
            Path(str(path) + ".stalled").touch()
            time.sleep(600)
        real(path, data)
    ck.atomic_write_bytes = stalled
    from rcnmp_opt.cli import main
    sys.exit(main(sys.argv[1:]))
    """
)


def _argv(algo: str, out: Path) -> list[str]:
    sets = [x for k, v in CASES[algo].items() for x in ("--set", f"{k}={json.dumps(v)}")]
    return [
        "run",
        "--env",
        ENV,
        "--algo",
        algo,
        "--budget",
        str(KILLS[algo][0]),
        "--seed",
        str(SEED),
        "--out",
        str(out),
        "-q",
        *sets,
    ]


def _rows(folder: Path) -> list[dict]:
    rows, torn = read_history(folder / "history.jsonl")
    assert torn is None
    return [{k: v for k, v in r.items() if k not in ("wall_time", "optimizer_time")} for r in rows]


def _kill_when(proc: subprocess.Popen, ready, timeout: float = 90.0) -> bool:
    """SIGKILL ``proc`` once ``ready()`` holds; False if it finished first."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            return False
        if ready():
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
            return True
        time.sleep(0.005)
    proc.kill()
    raise AssertionError("the run neither finished nor reached the kill point in time")


@pytest.mark.slow
@pytest.mark.parametrize("algo", sorted(CASES))
def test_random_sigkills_then_resume_equal_the_uninterrupted_run(algo: str, tmp_path: Path):
    full = tmp_path / "full"
    budget, max_extra, max_delay = KILLS[algo]
    optimize(ENV, algo, budget=budget, seed=SEED, out=full, settings=CASES[algo])
    out = tmp_path / "killed"
    history = out / "history.jsonl"
    rng = np.random.default_rng(0)
    cli = [sys.executable, "-m", "rcnmp_opt.cli"]

    # 1. Killed while writing the checkpoint of generation 1 (a half-written temporary file).
    proc = subprocess.Popen(
        [sys.executable, "-c", _STALLED_WRITE, *_argv(algo, out)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    assert _kill_when(proc, lambda: (out / "checkpoint.pt.stalled").exists())
    assert list(out.glob(".checkpoint.pt.*.tmp")), "the kill left no half-written file"

    # 2. Killed at random moments after a random number of new history lines, resuming each time.
    kills = 0
    for _ in range(4):
        before = history.read_bytes().count(b"\n") if history.exists() else 0
        extra = int(rng.integers(1, max_extra + 1))
        delay = float(rng.uniform(0.0, max_delay))
        proc = subprocess.Popen(
            [*cli, *_argv(algo, out), "--resume"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
        )
        start = [None]

        def ready(before=before, extra=extra, delay=delay, start=start) -> bool:
            if history.read_bytes().count(b"\n") < before + extra:
                return False
            start[0] = start[0] or time.monotonic()
            return time.monotonic() - start[0] >= delay

        if not _kill_when(proc, ready):
            break  # the run finished before the kill point
        kills += 1
    assert kills >= 2

    # 3. Resume to the end.
    done = subprocess.run([*cli, *_argv(algo, out), "--resume"], capture_output=True)
    assert done.returncode == 0, done.stderr.decode()
    assert _rows(out) == _rows(full)
    np.testing.assert_array_equal(np.load(out / "best.npy"), np.load(full / "best.npy"))
    assert not list(out.glob(".*.tmp")), "resume leaves no stale temporary files behind"
    assert os.path.getsize(out / "checkpoint.pt") > 0
