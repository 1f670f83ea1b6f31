"""The Ray backend: same histories and summaries as the process backend, crashes reported.

Runs on a local Ray with 2 CPUs (started once for the module, shut down after). Skipped when the
``ray`` extra is not installed, except the test of the error that then tells how to install it.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from rcnmp_opt.baselines.cmaes import CMAES
from rcnmp_opt.cli import main
from rcnmp_opt.core.optimizer import Proposal
from rcnmp_opt.envs.bottle2d import BottlePassing2DEnv
from rcnmp_opt.running.ray_backend import RAY_MISSING, RayEvaluator, require_ray
from rcnmp_opt.running.rundir import read_history
from rcnmp_opt.running.runner import EvaluationError, optimize
from rcnmp_opt.running.sweep import Job, _ray_task

ENV = "rcnmp/BottlePassing2D-v0"
HAVE_RAY = importlib.util.find_spec("ray") is not None
requires_ray = pytest.mark.skipif(
    not HAVE_RAY, reason="the ray extra is not installed (pip install 'rcnmp-opt[ray]')"
)


def _rows(folder: Path) -> list[dict[str, Any]]:
    rows, torn = read_history(folder / "history.jsonl")
    assert torn is None
    return [{k: v for k, v in r.items() if k not in ("wall_time", "optimizer_time")} for r in rows]


def _strip(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in r.items() if k not in ("wall_time", "optimizer_time")} for r in rows]


class CrashEnv(BottlePassing2DEnv):
    """Kills its process when asked to execute a constant trajectory (a simulator crash)."""

    def _execute(self, trajectory: np.ndarray) -> tuple[float, dict[str, Any]]:
        if np.all(trajectory == trajectory[0]):
            os._exit(3)
        return super()._execute(trajectory)


if "rcnmp_test/RayCrash-v0" not in gym.registry:
    gym.register("rcnmp_test/RayCrash-v0", entry_point=f"{__name__}:CrashEnv")
CRASH_ENV = f"{__name__}:rcnmp_test/RayCrash-v0"  # Ray workers import this module by name


class Sabotaged(CMAES):
    """CMA-ES whose candidate ``bad_id`` carries ``bad_value`` everywhere."""

    bad_id = 5
    bad_value = 0.5  # constant: CrashEnv's process dies; NaN: step raises

    def _propose(self, n: int) -> list[Proposal]:
        # A proposal of the optimizer itself: tell refuses a candidate whose trajectory was
        # replaced after ask.
        props = super()._propose(n)
        out = []
        for i, p in enumerate(props):
            if self._next_id + i == self.bad_id:
                p = Proposal(
                    np.full_like(np.asarray(p.trajectory), self.bad_value), p.origin, p.params
                )
            out.append(p)
        return out


@pytest.fixture(scope="module")
def local_ray() -> Iterator[Any]:
    ray = require_ray()
    tests = str(Path(__file__).parent)  # so that Ray workers can import this module
    old = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (tests, old) if p)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        yield ray
    finally:
        ray.shutdown()
        if old is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = old


# ------------------------------------------------------------------------------ without ray


def test_a_missing_ray_extra_is_a_clear_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now raises ImportError
    with pytest.raises(ImportError, match=r"pip install 'rcnmp-opt\[ray\]'"):
        require_ray()
    with pytest.raises(ImportError, match="ray"):
        optimize(ENV, "cmaes", budget=20, seed=0, backend="ray", out=tmp_path / "lib")
    argv = ["run", "--env", ENV, "--algo", "cmaes", "--budget", "20", "--backend", "ray"]
    assert main([*argv, "--out", str(tmp_path / "cli"), "-q"]) == 2
    assert RAY_MISSING in capsys.readouterr().err
    assert main([*argv[:-2], "--address", "auto", "--out", str(tmp_path / "cli"), "-q"]) == 2
    assert "--address applies to --backend ray" in capsys.readouterr().err
    assert not (tmp_path / "lib").exists() and not (tmp_path / "cli").exists()


def test_a_remote_task_ships_its_run_folder_back(tmp_path: Path) -> None:
    """The task body for a node that cannot see the sweep folder (no Ray needed): it runs in a
    scratch folder and returns the files, a resumed run included."""
    job = Job(ENV, "cmaes", 3, 40, str(tmp_path / "nowhere"), settings={"population_size": 10})
    result, files = _ray_task(job, "resume", False, (str(tmp_path / "no-probe"), "token"), None)
    assert result.ok and files is not None and not (tmp_path / "nowhere").exists()
    assert set(files) >= {"config.json", "history.jsonl", "best.npy", "checkpoint.pt", "job.json"}
    here = optimize(ENV, "cmaes", budget=40, seed=3, settings={"population_size": 10})
    (tmp_path / "shipped").mkdir()
    (tmp_path / "shipped/history.jsonl").write_bytes(files["history.jsonl"])
    assert _rows(tmp_path / "shipped") == _strip(here.history)

    longer = dataclasses.replace(job, budget=60)
    _, files2 = _ray_task(longer, "resume", False, (str(tmp_path / "no-probe"), "token"), files)
    assert files2 is not None
    (tmp_path / "shipped/history.jsonl").write_bytes(files2["history.jsonl"])
    full = optimize(ENV, "cmaes", budget=60, seed=3, settings={"population_size": 10})
    assert len(_rows(tmp_path / "shipped")) == 6
    assert _rows(tmp_path / "shipped")[:4] == _strip(here.history)
    assert _rows(tmp_path / "shipped")[4:] == _strip(full.history)[4:]


# ------------------------------------------------------------------------------ on Ray


@requires_ray
def test_run_with_the_ray_backend_gives_the_process_history(tmp_path: Path, local_ray: Any) -> None:
    argv = ["run", "--env", ENV, "--algo", "cmaes", "--budget", "40", "--seed", "4", "-q"]
    assert main([*argv, "--out", str(tmp_path / "p1")]) == 0
    assert main([*argv, "--out", str(tmp_path / "p2"), "--workers", "2"]) == 0
    assert main([*argv, "--out", str(tmp_path / "ray"), "--backend", "ray", "--workers", "2"]) == 0
    assert local_ray.is_initialized()  # the CLI leaves a Ray it did not start running
    assert _rows(tmp_path / "ray") == _rows(tmp_path / "p1") == _rows(tmp_path / "p2")
    with (
        np.load(tmp_path / "p2/population.npz") as a,
        np.load(tmp_path / "ray/population.npz") as b,
    ):
        for key in ("trajectories", "executed", "rewards"):
            assert np.array_equal(a[key], b[key]), key


@requires_ray
def test_compare_with_ray_tasks_gives_the_process_results(tmp_path: Path, local_ray: Any) -> None:
    argv = ["compare", "--algos", "cmaes,reps", "--envs", ENV, "--seeds", "0,1", "--budget", "40"]
    assert main([*argv, "--out", str(tmp_path / "p"), "-q"]) == 0
    assert main([*argv, "--out", str(tmp_path / "r"), "-q", "--backend", "ray"]) == 0
    for algo in ("cmaes", "reps"):
        for seed in (0, 1):
            run = Path("BottlePassing2D-v0") / algo / f"seed{seed}"
            assert _rows(tmp_path / "r" / run) == _rows(tmp_path / "p" / run), run
            assert np.array_equal(
                np.load(tmp_path / "r" / run / "best.npy"),
                np.load(tmp_path / "p" / run / "best.npy"),
            )
    for name in ("summary.csv", "summary.md"):
        assert (tmp_path / "r" / name).read_text() == (tmp_path / "p" / name).read_text()
    assert not list((tmp_path / "r").glob(".rcnmp_ray_probe"))
    # Finished runs are continued (here: nothing left to do), not overwritten.
    assert main([*argv, "--out", str(tmp_path / "r"), "-q", "--backend", "ray", "--resume"]) == 0
    assert _rows(tmp_path / "r/BottlePassing2D-v0/reps/seed1") == _rows(
        tmp_path / "p/BottlePassing2D-v0/reps/seed1"
    )


@requires_ray
def test_a_crashing_rollout_under_ray_is_reported_with_its_candidate(local_ray: Any) -> None:
    env = gym.make(CRASH_ENV)
    with RayEvaluator(num_actors=2) as ev:
        res = optimize(env, Sabotaged.from_env(env, seed=0), budget=40, backend=ev)
        assert ev.num_actors == 2  # the dead actor was replaced
        raised = Sabotaged.from_env(env, seed=0)
        raised.bad_value = float("nan")  # step raises ValueError in the actor
        res_nan = optimize(env, raised, budget=40, backend=ev)
    assert [f.candidate_id for f in res.failures] == [5]
    assert "died" in res.failures[0].error and "candidate 5" in res.failures[0].error
    assert res.history[0]["failed_ids"] == [5] and res.history[1]["failed"] == 0
    pool = optimize(env, Sabotaged.from_env(env, seed=0), budget=40, workers=2)
    assert _strip(res.history) == _strip(pool.history)
    assert [f.candidate_id for f in res_nan.failures] == [5]
    assert "ValueError" in res_nan.failures[0].error


@requires_ray
def test_actors_that_cannot_start_are_an_error_not_a_hang(local_ray: Any) -> None:
    with (
        RayEvaluator(num_actors=3, actor_options={"num_cpus": 1}, start_timeout_s=2) as ev,
        pytest.raises(EvaluationError, match="did not start"),
    ):
        optimize(ENV, "cmaes", budget=20, seed=0, backend=ev)
    # Registered here only: the actors cannot make it (a worker without the user's module).
    gym.register("rcnmp_test/DriverOnly-v0", entry_point=BottlePassing2DEnv)
    try:
        with pytest.raises(EvaluationError, match="could not build"):
            optimize("rcnmp_test/DriverOnly-v0", "cmaes", budget=20, seed=0, backend="ray")
    finally:
        del gym.registry["rcnmp_test/DriverOnly-v0"]
