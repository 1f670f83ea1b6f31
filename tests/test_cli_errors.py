"""Bad command-line input is one ``rcnmp-opt <command>: error:`` line and exit 2, never a
traceback; a run whose every rollout failed, or a full disk, exits non-zero with one line."""

from __future__ import annotations

import errno
import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from rcnmp_opt.cli import main
from rcnmp_opt.envs.bottle2d import BottlePassing2DEnv
from rcnmp_opt.running import rundir

ENV = "rcnmp/BottlePassing2D-v0"
RUN = ["run", "--env", ENV, "--algo", "cmaes", "--budget", "20"]


def _one_error_line(capsys: pytest.CaptureFixture[str], *needles: str) -> str:
    err = capsys.readouterr().err.strip()
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("rcnmp-opt "), err
    for needle in needles:
        assert needle in err, err
    return err


@pytest.mark.parametrize(
    ("argv", "needles"),
    [
        ([*RUN, "--env-kwargs", '{"radus": 0.1}'], ["takes no argument 'radus'", "radius"]),
        ([*RUN, "--seed", "-1"], ["--seed must be a non-negative integer"]),
        ([*RUN, "--set", "population_size=abc"], ["population_size must be an integer"]),
        ([*RUN, "--set", "sigma0=[1, 2]"], ["sigma0 must be a number"]),
        (
            [
                "run",
                "--env",
                ENV,
                "--algo",
                "rcnmp",
                "--budget",
                "20",
                "--set",
                "learning_rate=1e400",
            ],
            ["learning_rate must be a positive finite number"],
        ),
        ([*RUN, "--set", "no_such=1"], ["unknown setting 'no_such'"]),
        (
            [
                "compare",
                "--algos",
                "cmaes",
                "--envs",
                ENV,
                "--seeds",
                "0-99999999999",
                "--budget",
                "20",
            ],
            ["at most 100000"],
        ),
        ([*RUN, "--verbose"], ["--verbose applies to --backend ray"]),
        (
            [
                *["compare", "--algos", "cmaes", "--envs", ENV, "--budget", "20"],
                "--max-node-retries",
                "2",
            ],
            ["--max-node-retries takes a non-negative integer, with --backend ray"],
        ),
    ],
)
def test_bad_input_is_one_error_line(
    argv: list[str], needles: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main([*argv, "--out", str(tmp_path / "out"), "-q"]) == 2
    _one_error_line(capsys, *needles)
    assert not (tmp_path / "out").exists()


def test_unknown_env_kwargs_in_a_compare_config_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    toml = tmp_path / "sweep.toml"
    toml.write_text(
        'algos = ["cmaes"]\nenvs = ["rcnmp/ViaPoints-v0"]\nbudget = 20\n'
        '[env_kwargs."rcnmp/ViaPoints-v0"]\nnpoints = 3\n'
    )
    assert main(["compare", "--config", str(toml), "--out", str(tmp_path / "c"), "-q"]) == 2
    _one_error_line(capsys, "takes no argument 'npoints'", "n_points", str(toml))


class _AlwaysFails(BottlePassing2DEnv):
    def _execute(self, trajectory):  # type: ignore[no-untyped-def]
        raise RuntimeError("the simulator is down")

    score = _execute  # the batched path fails the same way


def test_a_run_in_which_every_rollout_failed_exits_non_zero(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    gym.register("rcnmp_test/AlwaysFails-v0", entry_point=_AlwaysFails)
    try:
        argv = ["run", "--env", "rcnmp_test/AlwaysFails-v0", "--algo", "cmaes", "--budget", "20"]
        assert main([*argv, "--out", str(tmp_path / "f"), "-q"]) == 1
    finally:
        del gym.registry["rcnmp_test/AlwaysFails-v0"]
    _one_error_line(capsys, "every rollout failed", "the simulator is down")


def test_a_full_disk_is_one_line_and_the_folder_resumes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "r"
    calls = {"n": 0}
    append = rundir.append_history

    def full_after_two(folder: Path, row: dict) -> None:
        calls["n"] += 1
        if calls["n"] == 3:
            raise OSError(errno.ENOSPC, "No space left on device", str(folder / "history.jsonl"))
        append(folder, row)

    monkeypatch.setattr(rundir, "append_history", full_after_two)
    argv = ["run", "--env", ENV, "--algo", "cmaes", "--budget", "100", "--seed", "3"]
    assert main([*argv, "--out", str(out), "-q"]) == 1
    _one_error_line(capsys, "the disk is full")
    monkeypatch.setattr(rundir, "append_history", append)
    assert main([*argv, "--out", str(out), "-q", "--resume"]) == 0
    assert main([*argv, "--out", str(tmp_path / "full"), "-q"]) == 0
    rows = [json.loads(line) for line in (out / "history.jsonl").read_text().splitlines()]
    full = [json.loads(line) for line in (tmp_path / "full/history.jsonl").read_text().splitlines()]
    timing = {"wall_time": 0, "optimizer_time": 0}
    assert [{**r, **timing} for r in rows] == [{**r, **timing} for r in full]
    assert np.array_equal(np.load(out / "best.npy"), np.load(tmp_path / "full/best.npy"))


_HANG_MODULE = """
import time
import gymnasium as gym
from rcnmp_opt.envs.bottle2d import BottlePassing2DEnv

class Hang(BottlePassing2DEnv):
    def _execute(self, trajectory):
        time.sleep(600)

    score = _execute

gym.register("Hang-v0", entry_point=Hang)
"""


def _hang_folder(tmp_path: Path) -> Path:
    (tmp_path / "hangmod.py").write_text(_HANG_MODULE)
    return tmp_path


@pytest.mark.slow
def test_rollout_timeout_fails_hung_rollouts_and_sigterm_exits_143(tmp_path: Path) -> None:
    import os
    import signal
    import subprocess
    import sys
    import time

    folder = _hang_folder(tmp_path)
    run = [sys.executable, "-m", "rcnmp_opt.cli", "run", "--env", "hangmod:Hang-v0", "--algo"]
    run += ["cmaes", "--set", "population_size=4", "--budget", "4", "-q"]
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    start = time.monotonic()
    done = subprocess.run(
        [*run, "--out", "t", "--rollout-timeout", "0.5"], cwd=folder, env=env,
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 1 and time.monotonic() - start < 60, done.stderr
    assert "every rollout failed" in done.stderr and "timeout" in done.stderr
    proc = subprocess.Popen(
        [*run, "--out", "s"], cwd=folder, env=env, stderr=subprocess.PIPE, text=True
    )
    deadline = time.monotonic() + 60
    while not (folder / "s" / "config.json").exists():
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.1)
    time.sleep(1.0)  # in the hung rollout
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=15) == 143
    err = proc.stderr.read().strip() if proc.stderr else ""
    assert err.splitlines() == ["rcnmp-opt: terminated (continue a run folder with --resume)"]


def test_compare_lists_the_runs_started_again_after_a_lost_node_in_its_summary(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """What the sweep reports about node losses (see tests/test_ray.py) reaches summary.md and
    the terminal; a run that gave up after its retries is a failed run (exit 1)."""
    from dataclasses import replace

    from rcnmp_opt.running import sweep

    real = sweep.run_sweep

    def lossy(jobs, **kwargs):  # type: ignore[no-untyped-def]
        results = real(jobs, **{k: v for k, v in kwargs.items() if k not in ("on_retry",)})
        kwargs["on_retry"](jobs[0], 1, f"run {jobs[0].name} was lost with its Ray node")
        return [
            replace(results[0], node_retries=1),
            replace(results[1], error="lost with its Ray node 4 times", node_retries=3),
        ]

    monkeypatch.setattr(sweep, "run_sweep", lossy)
    out = tmp_path / "cmp"
    argv = ["compare", "--algos", "cmaes", "--envs", ENV, "--seeds", "0-1", "--budget", "20"]
    assert main([*argv, "--out", str(out)]) == 1
    summary = (out / "summary.md").read_text()
    assert "Runs that failed (1 of 2)" in summary and "lost with its Ray node 4 times" in summary
    assert "Runs started again after losing their Ray node (1):" in summary
    assert "seed 0: 1 time(s)" in summary
    captured = capsys.readouterr()
    assert "was lost with its Ray node" in captured.out + captured.err
