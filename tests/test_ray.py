"""The Ray backend: same histories and summaries as the process backend, crashes reported.

Runs on a local Ray with 2 CPUs (started once for the module, shut down after). Skipped when the
``ray`` extra is not installed, except the test of the error that then tells how to install it.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import os
import shutil
import sys
import tempfile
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
from rcnmp_opt.running.ray_backend import RAY_MISSING, RayEvaluator, init_ray, require_ray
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


class CrashAtEnv(BottlePassing2DEnv):
    """Kills its process when it gets to its ``at``-th rollout (batched or not): every time, or
    with ``flag`` only the first time in any process (which creates that file)."""

    def __init__(self, at: int = 25, flag: str | None = None, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self._at, self._flag, self._count = at, flag, 0

    def _tick(self, n: int) -> None:
        before, self._count = self._count, self._count + n
        if not before < self._at <= self._count:
            return
        if self._flag is not None:
            try:
                os.close(os.open(self._flag, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
            except FileExistsError:
                return
        os._exit(3)

    def score(self, references: Any) -> Any:
        self._tick(len(references))
        return super().score(references)

    def _execute(self, trajectory: np.ndarray) -> tuple[float, dict[str, Any]]:
        self._tick(1)
        return super()._execute(trajectory)


if "rcnmp_test/RayCrashAt-v0" not in gym.registry:
    gym.register("rcnmp_test/RayCrashAt-v0", entry_point=f"{__name__}:CrashAtEnv")
CRASH_AT_ENV = f"{__name__}:rcnmp_test/RayCrashAt-v0"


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
    # Ray's session files and the tasks' scratch folders (those of the processes the tests
    # kill included) in a folder of the tests, removed after: TMPDIR as Ray's processes see it.
    temp = tempfile.mkdtemp(prefix="rcnmp-t-", dir="/tmp")  # short: Ray's socket paths
    old_tmp, cached = os.environ.get("TMPDIR"), tempfile.tempdir
    os.environ["TMPDIR"] = temp
    try:
        # A Ray of the tests' own, whatever runs on the machine (init() without an address
        # would join a cluster started by `ray start`, or the one RAY_ADDRESS names).
        assert init_ray(None, num_cpus=2, include_dashboard=False)
    finally:
        _restore("TMPDIR", old_tmp)
        tempfile.tempdir = cached
    try:
        yield ray
    finally:
        ray.shutdown()
        _restore("PYTHONPATH", old)
        shutil.rmtree(temp, ignore_errors=True)


def _restore(name: str, value: str | None) -> None:
    if value is None:
        os.environ.pop(name, None)
    else:
        os.environ[name] = value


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


def test_a_task_removes_the_scratch_folders_that_dead_tasks_left(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from rcnmp_opt.running import rundir, sweep

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    dead, alive, young = (tmp_path / f"rcnmp-ray-{n}" for n in ("dead", "alive", "young"))
    for d in (dead, alive, young):
        (d / "run").mkdir(parents=True)
    for d in (dead, alive):
        os.utime(d, (1e9, 1e9))  # long ago
    with rundir.lock_run(alive), sweep._scratch() as mine:  # a live task holds its lock
        assert mine.parent == tmp_path and mine.is_dir()
        assert not dead.exists() and alive.exists() and young.exists()
    assert not mine.exists()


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


# ------------------------------------------------------------------------------ lost nodes
# A killed raylet cannot be had on a one-node Ray (tests/test_ray_cluster.py kills a real one):
# here a process that kills itself plays the part, and node_lost says its node is gone.


def _pretend_nodes_die(monkeypatch: pytest.MonkeyPatch) -> list[str | None]:
    from rcnmp_opt.running import ray_backend

    asked: list[str | None] = []

    def lost(node: str | None) -> bool:
        asked.append(node)
        return True

    monkeypatch.setattr(ray_backend, "node_lost", lost)
    return asked


@requires_ray
@pytest.mark.parametrize("shared", [True, False], ids=["shared-folder", "shipped-files"])
def test_a_run_lost_with_its_node_is_run_again_from_its_checkpoint(
    tmp_path: Path, local_ray: Any, monkeypatch: pytest.MonkeyPatch, shared: bool
) -> None:
    from rcnmp_opt.running import sweep

    asked = _pretend_nodes_die(monkeypatch)
    if not shared:  # as on a node that cannot see the run folders: files shipped as they go
        monkeypatch.setattr(
            sweep,
            "_write_probes",
            lambda roots, token: {r: (str(tmp_path / "no"), token) for r in roots},
        )
    settings = {"population_size": 10}
    once = {"at": 35, "flag": str(tmp_path / "crashed")}  # in generation 4 of 6, once
    jobs = [
        Job(CRASH_AT_ENV, "cmaes", 1, 60, str(tmp_path / "once"), once, settings),
        Job(CRASH_AT_ENV, "cmaes", 2, 60, str(tmp_path / "always"), {"at": 5}, settings),
        Job(ENV, "cmaes", 3, 60, str(tmp_path / "fine"), settings=settings),
    ]
    retries: list[tuple[str, int, str]] = []
    results = sweep.run_sweep(
        jobs,
        backend="ray",
        max_node_retries=2,
        ship_every_s=0.0,
        on_retry=lambda job, n, msg: retries.append((job.out, n, msg)),
    )
    once_r, always_r, fine_r = results
    assert once_r.ok and once_r.node_retries == 1, once_r.error
    assert fine_r.ok and fine_r.node_retries == 0
    here = optimize(CRASH_AT_ENV, "cmaes", budget=60, seed=1, env_kwargs=once, settings=settings)
    assert _rows(tmp_path / "once") == _strip(here.history)  # the flag exists: no crash here
    assert not always_r.ok and always_r.node_retries == 2
    assert always_r.error is not None and "lost with its Ray node 3 times" in always_r.error
    assert "seed 2" in always_r.error and "max_node_retries=2" in always_r.error
    assert [(Path(o).name, n) for o, n, _ in retries if o == jobs[0].out] == [("once", 1)]
    (msg,) = [m for o, _, m in retries if o == jobs[0].out]
    assert "continuing after 3 generation(s)" in msg  # its last checkpoint came back
    assert asked and all(isinstance(n, str) for n in asked)  # the task said where it ran


@requires_ray
def test_a_task_killed_by_its_own_rollout_on_a_live_node_is_not_retried(
    tmp_path: Path, local_ray: Any
) -> None:
    from rcnmp_opt.running.sweep import run_sweep

    job = Job(
        CRASH_AT_ENV, "cmaes", 1, 60, str(tmp_path / "r"), {"at": 35}, {"population_size": 10}
    )
    (result,) = run_sweep([job], backend="ray", max_node_retries=3)
    assert result.error is not None and result.node_retries == 0
    assert "the Ray worker of run cmaes on" in result.error and "WorkerCrashedError" in result.error
    assert "workers > 1 to find the candidate" in result.error


@requires_ray
def test_an_actor_lost_with_its_node_is_replaced_and_its_candidates_evaluated_again(
    tmp_path: Path, local_ray: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    _pretend_nodes_die(monkeypatch)
    kwargs = {"at": 7, "flag": str(tmp_path / "crashed")}  # one actor's 7th rollout, once
    with RayEvaluator(num_actors=2, chunk_size=2) as ev:
        res = optimize(CRASH_AT_ENV, "cmaes", budget=40, seed=0, env_kwargs=kwargs, backend=ev)
        assert ev.nodes_lost == 1 and ev.num_actors == 2
    assert not res.failures  # evaluated again, not told failed
    here = optimize(CRASH_AT_ENV, "cmaes", budget=40, seed=0, env_kwargs=kwargs)
    assert _strip(res.history) == _strip(here.history)


@requires_ray
def test_a_local_ray_is_its_own_whatever_cluster_runs_and_quiet_unless_asked(
    tmp_path: Path,
) -> None:
    """init_ray(None) (``--backend ray`` without ``--address``) starts a Ray of its own even when
    a cluster started by ``ray start`` runs here and RAY_ADDRESS names it (where a bare
    ``ray.init()`` joins it), runs a sweep there, and prints nothing of Ray's unless asked."""
    import json
    import subprocess

    from test_ray_cluster import Cluster

    cluster = Cluster()
    try:
        cluster.start_head()
        script = tmp_path / "probe.py"
        script.write_text(
            f"""
import json, os, sys
import ray
from rcnmp_opt.running.ray_backend import VERBOSE_ENV, init_ray
from rcnmp_opt.running.sweep import Job, run_sweep

def mark(text):
    for stream in (sys.stdout, sys.stderr):
        print(text, file=stream, flush=True)

out = {{}}
ray.init()  # the trap: RAY_ADDRESS names the running cluster
out["bare"] = ray.get_runtime_context().gcs_address
ray.shutdown()
mark("=== quiet ===")
assert init_ray(None, num_cpus=1, include_dashboard=False)
out["own"] = ray.get_runtime_context().gcs_address
job = Job({ENV!r}, "cmaes", 0, 20, {str(tmp_path / "run")!r})
out["ok"] = [r.ok for r in run_sweep([job], backend="ray")]
ray.shutdown()
mark("=== verbose ===")
os.environ[VERBOSE_ENV] = "1"
assert init_ray(None, num_cpus=1, include_dashboard=False)
ray.shutdown()
mark("=== end ===")
with open({str(tmp_path / "out.json")!r}, "w") as f:
    json.dump(out, f)
"""
        )
        # Its own Ray sessions in the cluster's folder (removed with it).
        env = {**os.environ, "RAY_ADDRESS": cluster.address, "TMPDIR": str(cluster.temp)}
        env.pop("RCNMP_RAY_VERBOSE", None)
        proc = subprocess.run(
            [sys.executable, str(script)], capture_output=True, text=True, env=env, timeout=240
        )
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    finally:
        cluster.stop()
    assert not cluster.left()
    out = json.loads((tmp_path / "out.json").read_text())
    assert out["bare"].endswith(f":{cluster.port}")  # what the issue ran into
    assert out["own"] != out["bare"] and out["ok"] == [True]
    for stream in (proc.stdout, proc.stderr):
        quiet = stream.split("=== quiet ===\n", 1)[1].split("=== verbose ===\n", 1)[0]
        assert quiet == "", quiet
    verbose = proc.stderr.split("=== verbose ===\n", 1)[1].split("=== end ===", 1)[0]
    assert "Started a local Ray instance" in verbose
