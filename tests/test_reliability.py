"""Reliability and ask/tell misuse: damaged or shared run folders, hung and
faulty rollouts, orphaned workers, checkpoint memory bombs, atomic state loading, file modes.

The slow tests start worker processes (or Ray) and wait for timeouts; ``-m slow`` runs them.
"""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import textwrap
import time
import tracemalloc
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from rcnmp_opt import CheckpointError, RCNMPOptimizer
from rcnmp_opt.baselines import ACNMP, CMAES, CNMP, DREPS, PPO, REPS
from rcnmp_opt.core import checkpoint
from rcnmp_opt.core.optimizer import MAX_ABS_REWARD, Proposal
from rcnmp_opt.envs.bottle2d import BottlePassing2DEnv
from rcnmp_opt.running import rundir
from rcnmp_opt.running.rundir import read_history
from rcnmp_opt.running.runner import optimize

ENV = "rcnmp/BottlePassing2D-v0"
HERE = Path(__file__).parent


def _strip(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in r.items() if k not in ("wall_time", "optimizer_time")} for r in rows]


def _history(folder: Path) -> list[dict[str, Any]]:
    rows, torn = read_history(folder / "history.jsonl")
    assert torn is None
    return rows


# ------------------------------------------------------------------------------ faulty rollouts

HANG, BOMB, EXIT, CRASH = 0.2, 0.3, 0.4, 0.5
"""Constant trajectories at these values make :class:`FaultEnv` hang, return 1e200, call
``sys.exit(3)`` or kill its process."""


class FaultEnv(BottlePassing2DEnv):
    """The bottle task, with a fault for each constant trajectory of :data:`HANG` ... ."""

    def score(self, references: Any) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        refs = np.asarray(references, dtype=np.float64)
        flat = refs.reshape(-1, *refs.shape[-2:])
        faults = [float(r[0, 0]) if np.all(r == r[0, 0]) else None for r in flat]
        for f in faults:
            if f == HANG:
                time.sleep(600)
            elif f == EXIT:
                sys.exit(3)
            elif f == CRASH:
                os._exit(3)
        rewards, infos = super().score(references)
        rewards = np.array(rewards, dtype=np.float64)
        rewards[[f == BOMB for f in faults]] = 1e200
        return rewards, infos


if "rcnmp_test/Fault-v0" not in gym.registry:
    gym.register("rcnmp_test/Fault-v0", entry_point=f"{__name__}:FaultEnv")
# Workers import this module by name to find the id (tests/ is on their sys.path).
FAULT_ENV = f"{__name__}:rcnmp_test/Fault-v0"


class Injected(CMAES):
    """CMA-ES whose candidates ``faults`` (id -> value) are constant trajectories of that value."""

    faults: dict[int, float] = {}  # noqa: RUF012

    def _propose(self, n: int) -> list[Proposal]:
        props = super()._propose(n)
        out = []
        for i, p in enumerate(props):
            value = self.faults.get(self._next_id + i)
            if value is not None:
                p = Proposal(np.full_like(p.trajectory, value), "fault", p.params)
            out.append(p)
        return out


def _injected(faults: dict[int, float], seed: int = 0) -> Injected:
    opt = Injected.from_env(gym.make(FAULT_ENV), seed=seed, population_size=10)
    assert isinstance(opt, Injected)
    opt.faults = dict(faults)
    return opt


def _cmaes_run(out: Path, budget: int = 40, seed: int = 0) -> None:
    optimize(ENV, "cmaes", budget=budget, seed=seed, out=out, settings={"population_size": 20})


# ------------------------------------------------------------------------------ 1. resume


def _break_checkpoint(out: Path, how: str, tmp_path: Path) -> None:
    ck = out / "checkpoint.pt"
    ck.unlink()
    if how == "dangling symlink":
        ck.symlink_to(tmp_path / "nowhere.pt")
    elif how == "symlink to a device":
        ck.symlink_to("/dev/null")
    elif how == "symlink to a directory":
        ck.symlink_to(tmp_path)
    elif how == "directory":
        ck.mkdir()


@pytest.mark.parametrize(
    "how",
    ["missing", "dangling symlink", "symlink to a device", "symlink to a directory", "directory"],
)
def test_resume_refuses_run_files_without_a_usable_checkpoint(tmp_path: Path, how: str) -> None:
    out = tmp_path / "run"
    _cmaes_run(out)
    _break_checkpoint(out, how, tmp_path)
    config = (out / "config.json").read_bytes()
    with pytest.raises(rundir.ResumeError) as info:
        optimize(ENV, "reps", budget=40, seed=1, out=out, resume=True)
    message = str(info.value)
    assert str(out) in message and "checkpoint.pt" in message
    assert "history.jsonl (2 rows)" in message  # what is there
    assert "another folder" in message  # what to do
    assert len(_history(out)) == 2 and (out / "config.json").read_bytes() == config
    assert isinstance(info.value, ValueError)  # the CLI's one-line error, exit 2


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads a file of mode 000")
def test_resume_refuses_an_unreadable_checkpoint(tmp_path: Path) -> None:
    out = tmp_path / "run"
    _cmaes_run(out)
    (out / "checkpoint.pt").chmod(0)
    with pytest.raises(rundir.ResumeError, match="cannot be read"):
        optimize(ENV, "cmaes", budget=40, seed=0, out=out, resume=True)


def test_resume_refuses_a_corrupted_checkpoint_saying_what_to_do(tmp_path: Path) -> None:
    out = tmp_path / "run"
    _cmaes_run(out)
    (out / "checkpoint.pt").write_bytes(b"RCNMPCKPT2 " + b"0" * 64 + b"\nxx")
    with pytest.raises(rundir.ResumeError, match=r"checksum.*another folder"):
        optimize(ENV, "cmaes", budget=40, seed=0, out=out, resume=True)
    assert len(_history(out)) == 2


def test_resume_restarts_a_run_stopped_before_its_first_checkpoint(tmp_path: Path) -> None:
    full, cut = tmp_path / "full", tmp_path / "cut"
    _cmaes_run(full)
    _cmaes_run(cut)
    # What a kill after generation 0's history row and before its checkpoint leaves.
    rows = _history(cut)
    rundir.write_history(cut, rows[:1])
    (cut / "checkpoint.pt").unlink()
    with pytest.raises(rundir.ResumeError, match="seed"):  # another run's files: refused
        optimize(ENV, "cmaes", budget=40, seed=1, out=cut, resume=True)
    res = optimize(ENV, "cmaes", budget=40, out=cut, resume=True)  # the run's own seed
    assert any("first checkpoint" in n for n in res.notes)
    assert _strip(_history(cut)) == _strip(_history(full))
    # Killed before anything but its config (or an empty history) was written.
    for kept in ("config.json", "history.jsonl"):
        early = tmp_path / f"early-{kept}"
        _cmaes_run(early)
        for name in rundir.RUN_FILES:
            if name != kept:
                (early / name).unlink()
        if kept == "history.jsonl":
            rundir.write_history(early, [])
        res = optimize(ENV, "cmaes", budget=40, seed=0, out=early, resume=True)
        assert _strip(_history(early)) == _strip(_history(full)), kept


def test_resume_with_another_budget_extends_or_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "run"
    _cmaes_run(out, budget=40)
    res = optimize(ENV, "cmaes", budget=60, out=out, resume=True)
    assert res.evaluations == 60
    assert any("budget extended from 40 to 60" in n for n in res.notes)
    assert json.loads((out / "config.json").read_text())["budget"] == 60
    with pytest.raises(rundir.ResumeError, match=r"budget 50.*60 rollouts"):
        optimize(ENV, "cmaes", budget=50, out=out, resume=True)
    assert len(_history(out)) == 3
    assert optimize(ENV, "cmaes", budget=60, out=out, resume=True).evaluations == 60


def test_a_hand_edited_run_checkpoint_is_a_checkpoint_error(tmp_path: Path) -> None:
    out = tmp_path / "run"
    _cmaes_run(out)
    original = checkpoint.load(out / "checkpoint.pt")
    edits = [
        (lambda s: s["runner"].pop("history"), "history"),
        (lambda s: s["config"].update(settings=[1]), "settings"),
        (lambda s: s["runner"].update(evaluations=2**80), "unusable"),
        (lambda s: s["optimizer"].update(generation=-1), "generation"),
    ]
    for edit, match in edits:
        state = checkpoint.decode(*checkpoint.encode(original))
        edit(state)
        checkpoint.save(state, out / "checkpoint.pt")
        with pytest.raises(CheckpointError, match=match):
            optimize(ENV, "cmaes", budget=60, out=out, resume=True)
    assert len(_history(out)) == 2


# ------------------------------------------------------------------------------ 2. lock


def test_a_second_writer_is_refused_while_a_run_is_live(tmp_path: Path) -> None:
    out = tmp_path / "run"
    refused: list[str] = []

    def intrude(event: Any) -> None:
        if event.row["generation"] != 0:
            return
        stale = out / ".checkpoint.pt.live.tmp"  # a temporary file of the live run
        stale.write_bytes(b"half")
        for resume in (True, False):
            with pytest.raises(rundir.RunLockedError) as info:
                optimize(ENV, "cmaes", budget=60, seed=0, out=out, resume=resume)
            refused.append(str(info.value))
        assert stale.exists(), "the refused resume removed the live run's temporary file"
        stale.unlink()

    optimize(ENV, "cmaes", budget=40, seed=0, out=out, callbacks=[intrude])
    assert len(refused) == 2
    assert all(f"PID {os.getpid()}" in m and str(out) in m for m in refused)
    assert len(_history(out)) == 2  # the live run was not disturbed
    assert optimize(ENV, "cmaes", budget=60, out=out, resume=True).evaluations == 60


def test_a_lock_left_by_a_killed_process_never_blocks(tmp_path: Path) -> None:
    out = tmp_path / "run"
    _cmaes_run(out)
    code = (
        "import sys, time; from pathlib import Path; from rcnmp_opt.running import rundir; "
        "lock = rundir.lock_run(Path(sys.argv[1])); print('locked', flush=True); time.sleep(60)"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code, str(out)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "locked"
        with pytest.raises(rundir.RunLockedError, match=f"PID {proc.pid}"):
            optimize(ENV, "cmaes", budget=60, out=out, resume=True)
    finally:
        proc.kill()
        proc.wait()
    assert optimize(ENV, "cmaes", budget=60, out=out, resume=True).evaluations == 60


# ------------------------------------------------------------------------------ 5. faults


def test_rollout_faults_are_failed_rollouts_in_process() -> None:
    res = optimize(gym.make(FAULT_ENV), _injected({3: BOMB, 5: EXIT}), budget=20)
    assert res.evaluations == 20
    assert [f.candidate_id for f in res.failures] == [3, 5]
    assert f"{MAX_ABS_REWARD:g}" in res.failures[0].error
    assert "SystemExit" in res.failures[1].error
    assert res.history[0]["failed_ids"] == [3, 5]


@pytest.mark.slow
def test_rollout_faults_give_the_same_history_with_workers() -> None:
    faults = {3: BOMB, 5: EXIT, 12: BOMB}
    one = optimize(gym.make(FAULT_ENV), _injected(faults), budget=30)
    two = optimize(gym.make(FAULT_ENV), _injected(faults), budget=30, workers=2)
    assert _strip(one.history) == _strip(two.history)
    assert [f.candidate_id for f in two.failures] == [3, 5, 12]
    assert [f.error for f in one.failures] == [f.error for f in two.failures]
    assert "SystemExit" in two.failures[1].error


# ------------------------------------------------------------------------------ 3. timeouts


@pytest.mark.slow
@pytest.mark.parametrize("workers", [1, 2])
def test_a_rollout_past_the_timeout_is_failed_and_its_worker_replaced(workers: int) -> None:
    t0 = time.monotonic()
    res = optimize(
        gym.make(FAULT_ENV),
        _injected({3: HANG, 14: HANG}),
        budget=20,
        workers=workers,
        rollout_timeout=1.0,
    )
    assert time.monotonic() - t0 < 30
    assert res.evaluations == 20
    assert [f.candidate_id for f in res.failures] == [3, 14]
    assert all("1 s" in f.error and "timeout" in f.error for f in res.failures)
    assert res.history[1]["failed_ids"] == [14] and np.isfinite(res.best_reward)


def test_a_pool_started_in_the_background_starts_its_workers_off_the_callers_thread(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import threading

    from rcnmp_opt.running import evaluation

    made: list[str] = []

    class Recorder:
        def __init__(self, *args: Any) -> None:
            made.append(threading.current_thread().name)

    monkeypatch.setattr(evaluation, "_Worker", Recorder)
    spec = evaluation.EnvSpec("key", ENV, {})
    pool = evaluation.RolloutPool(spec, 2)
    pool.start(background=True)
    pool.start(background=True)  # one starter thread, not two
    pool._join_starter()
    assert made == ["rcnmp-pool-start"] * 2
    pool._workers = []  # the recorders are not processes
    pool.close()

    def broken(*args: Any) -> None:
        raise OSError("no more processes")

    monkeypatch.setattr(evaluation, "_Worker", broken)
    pool = evaluation.RolloutPool(spec, 2)
    pool.start(background=True)
    with pytest.raises(evaluation.EvaluationError, match="could not be started: no more processes"):
        pool.evaluate([0], [np.zeros((4, 2))], [0])
    pool.close()
    failing = evaluation.RolloutPool(spec, 2)
    failing.start(background=True)
    failing.close()  # closing a pool whose start failed raises nothing


def test_rollout_timeout_is_checked() -> None:
    for bad in (0, -1.0, float("nan"), "1"):
        with pytest.raises(ValueError, match="rollout_timeout"):
            optimize(ENV, "cmaes", budget=20, rollout_timeout=bad)  # type: ignore[arg-type]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(1) as pool, pytest.raises(ValueError, match="executor"):
        optimize(ENV, "cmaes", budget=20, executor=pool, rollout_timeout=1.0)


# ------------------------------------------------------------------------------ 3, 4: signals

_RUN_WITH_WORKERS = textwrap.dedent(
    """
    import sys
    import gymnasium as gym
    sys.path.insert(0, {tests!r})
    import test_reliability as t
    from rcnmp_opt.running.runner import optimize
    if __name__ == "__main__":
        opt = t._injected({{i: t.HANG for i in range(100)}})
        try:
            optimize(gym.make(t.FAULT_ENV), opt, budget=100, out={out!r}, {backend})
        except KeyboardInterrupt:
            print("interrupted", file=sys.stderr)
            sys.exit(130)
    """
)


def _session(sid: int) -> list[int]:
    """Live (not zombie) processes of session ``sid``."""
    out = []
    for p in Path("/proc").iterdir():
        if not p.name.isdigit():
            continue
        try:
            fields = (p / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[3]) == sid and fields[0] != "Z":  # fields: state, ppid, pgrp, session
            out.append(int(p.name))
    return out


def _sigint_as_from_a_terminal() -> None:
    """In the child before exec: SIGINT's default action, whatever this process inherited (a
    shell starts background jobs, and so a CI script's whole tree, with SIGINT ignored)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start_hung_run(tmp_path: Path, backend: str = "workers=2") -> subprocess.Popen[bytes]:
    """A run whose rollouts all hang, in a session of its own, once its workers are busy."""
    script = tmp_path / "run.py"
    out = str(tmp_path / "run")
    script.write_text(_RUN_WITH_WORKERS.format(tests=str(HERE), out=out, backend=backend))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(HERE), *sys.path])}
    proc = subprocess.Popen(
        [sys.executable, str(script)], stderr=subprocess.PIPE, start_new_session=True, env=env,
        preexec_fn=_sigint_as_from_a_terminal,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    # main, forkserver, 2 workers (and a resource tracker); on Ray many more
    while len(_session(proc.pid)) < (4 if backend == "workers=2" else 8):
        assert proc.poll() is None and time.monotonic() < deadline, "the workers never started"
        time.sleep(0.1)
    time.sleep(1.0 if backend == "workers=2" else 15.0)  # the workers are in hung rollouts
    return proc


def _wait_gone(sid: int, timeout: float = 10.0) -> list[int]:
    deadline = time.monotonic() + timeout
    while _session(sid) and time.monotonic() < deadline:
        time.sleep(0.1)
    return _session(sid)


def _reap(proc: subprocess.Popen[bytes]) -> None:
    """SIGKILL whatever is left of the session ``proc`` leads."""
    for pid in _session(proc.pid):
        os.kill(pid, signal.SIGKILL)


def _assert_dies_with_its_session(proc: subprocess.Popen[bytes], sig: int) -> None:
    """Send ``sig`` to ``proc``: it and every process of its session are gone within 10 s."""
    try:
        os.kill(proc.pid, sig)
        proc.wait(timeout=10)
        assert _wait_gone(proc.pid) == []
    finally:
        _reap(proc)


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_workers_die_with_their_parent(tmp_path: Path, sig: int) -> None:
    _assert_dies_with_its_session(_start_hung_run(tmp_path), sig)


_SWEEP = textwrap.dedent(
    """
    from rcnmp_opt.running.sweep import Job, run_sweep
    if __name__ == "__main__":
        jobs = [Job("rcnmp/BottlePassing2D-v0", "cmaes", s, 10**7, {out!r} + f"/seed{{s}}",
                    settings={{"population_size": 4}}) for s in range(2)]
        run_sweep(jobs, parallel=2)
    """
)


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_sweep_workers_die_with_a_sweep_killed_without_clean_up(tmp_path: Path, sig: int) -> None:
    # The workers' parent is the forkserver, which outlived such a sweep: they kept their runs
    # going, and their run folders locked, with nobody to report to.
    script = tmp_path / "sweep.py"
    script.write_text(_SWEEP.format(out=str(tmp_path / "runs")))
    proc = subprocess.Popen([sys.executable, str(script)], start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while not all((tmp_path / "runs" / f"seed{s}" / "history.jsonl").exists() for s in (0, 1)):
            assert proc.poll() is None and time.monotonic() < deadline, "the jobs never started"
            time.sleep(0.1)
    except BaseException:
        _reap(proc)
        raise
    _assert_dies_with_its_session(proc, sig)


@pytest.mark.slow
@pytest.mark.parametrize("target", ["group", "parent"])
def test_sigint_with_workers_stops_promptly_with_one_message(tmp_path: Path, target: str) -> None:
    proc = _start_hung_run(tmp_path)
    try:
        t0 = time.monotonic()
        if target == "group":  # as Ctrl-C does
            os.killpg(proc.pid, signal.SIGINT)
        else:  # kill -INT <pid>
            os.kill(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=10)
        assert time.monotonic() - t0 < 5
        assert proc.returncode == 130
        assert err.decode().strip() == "interrupted", err.decode()
        assert _wait_gone(proc.pid) == []
    finally:
        _reap(proc)


def test_sigterm_can_be_handled_like_sigint() -> None:
    from rcnmp_opt.running.runner import Terminated, handle_sigterm

    before = signal.getsignal(signal.SIGTERM)  # SIG_DFL, or what an earlier test (Ray) set
    with pytest.raises(Terminated) as info, handle_sigterm():
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)
    assert isinstance(info.value, KeyboardInterrupt) and info.value.exit_code == 143
    assert signal.getsignal(signal.SIGTERM) is before  # restored


def test_a_run_in_which_every_rollout_failed_says_so() -> None:
    res = optimize(gym.make(FAULT_ENV), _injected({i: BOMB for i in range(20)}), budget=20)
    assert res.all_failed and res.best_trajectory is None
    assert not optimize(ENV, "cmaes", budget=20, seed=0).all_failed


# ------------------------------------------------------------------------------ Ray


@pytest.fixture(scope="module")
def local_ray() -> Iterator[Any]:
    ray = pytest.importorskip("ray")
    env = {"env_vars": {"PYTHONPATH": os.pathsep.join([str(HERE), *sys.path])}}
    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=2, include_dashboard=False, runtime_env=env, log_to_driver=False)
    yield ray
    if started:
        ray.shutdown()


def _alive_actors(ray: Any) -> int:
    from ray._private import state  # the GCS's actor table (ray.util.state needs the dashboard)

    return sum(a.get("State") in ("ALIVE", "PENDING_CREATION") for a in state.actors().values())


@pytest.mark.slow
def test_ray_faults_and_timeouts_give_the_process_history(local_ray: Any) -> None:
    faults = {3: BOMB, 5: EXIT, 8: HANG}
    one = optimize(gym.make(FAULT_ENV), _injected(faults), budget=20, rollout_timeout=2.0)
    ray = optimize(
        gym.make(FAULT_ENV), _injected(faults), budget=20, backend="ray", workers=2,
        rollout_timeout=2.0,
    )  # fmt: skip
    assert _strip(one.history) == _strip(ray.history)
    assert [f.candidate_id for f in ray.failures] == [3, 5, 8]
    assert "timeout" in ray.failures[2].error
    assert _alive_actors(local_ray) == 0


@pytest.mark.slow
def test_a_local_ray_dies_with_its_sigkilled_driver(tmp_path: Path) -> None:
    pytest.importorskip("ray")
    proc = _start_hung_run(tmp_path, backend='backend="ray", workers=2')
    try:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        assert _wait_gone(proc.pid, timeout=30) == []  # Ray's agents included
    finally:
        _reap(proc)


@pytest.mark.slow
def test_ray_actors_are_killed_when_the_run_fails(local_ray: Any) -> None:
    def fail(event: Any) -> None:
        raise RuntimeError("a callback broke")

    with pytest.raises(RuntimeError, match="callback broke"):
        optimize(ENV, "cmaes", budget=40, seed=0, backend="ray", workers=2, callbacks=[fail])
    deadline = time.monotonic() + 20
    while _alive_actors(local_ray) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert _alive_actors(local_ray) == 0


# ------------------------------------------------------------------------------ 6. bombs


def _with_checksum(payload: bytes) -> bytes:
    import hashlib

    return b"RCNMPCKPT2 " + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload


def _file(tmp_path: Path, state_doc: str, arrays: list[dict[str, Any]], data: bytes) -> Path:
    import struct

    doc = json.dumps({"format": checkpoint.FORMAT, "state": state_doc, "arrays": arrays}).encode()
    path = tmp_path / "bomb.pt"
    path.write_bytes(_with_checksum(struct.pack("<Q", len(doc)) + doc + data))
    return path


def _peak_mib(fn: Any) -> float:
    tracemalloc.start()
    try:
        fn()
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    return peak / 2**20


def test_an_array_referenced_many_times_is_refused_before_copying(tmp_path: Path) -> None:
    one = np.zeros(1 << 20)  # 8 MiB stored once, referenced 64 times: 512 MiB if copied
    refs = json.dumps({"a": [{"__ndarray__": 0}] * 64})
    path = _file(tmp_path, refs, [{"dtype": "<f8", "shape": [1 << 20], "offset": 0}], one.tobytes())

    def load() -> None:
        with pytest.raises(CheckpointError, match="more than once"):
            checkpoint.load(path)

    assert _peak_mib(load) < 64


def test_overlapping_arrays_and_unknown_references_are_refused(tmp_path: Path) -> None:
    data = np.zeros(4).tobytes()
    two = [{"dtype": "<f8", "shape": [4], "offset": 0}, {"dtype": "<f8", "shape": [4], "offset": 0}]
    doc = json.dumps([{"__ndarray__": 0}, {"__ndarray__": 1}])
    with pytest.raises(CheckpointError, match="offset"):
        checkpoint.load(_file(tmp_path, doc, two, data))
    with pytest.raises(CheckpointError, match="no array 5"):
        checkpoint.load(_file(tmp_path, json.dumps({"__ndarray__": 5}), two[:1], data))
    with pytest.raises(CheckpointError, match="dimensions"):
        shape = [1] * 40
        checkpoint.load(_file(tmp_path, "0", [{"dtype": "<f8", "shape": shape, "offset": 0}], data))


def test_a_huge_or_deeply_nested_document_is_refused(tmp_path: Path) -> None:
    big = json.dumps([0] * 100_000)
    path = _file(tmp_path, big, [], b"")
    with pytest.raises(CheckpointError, match="document"):
        checkpoint.load(path, max_document_bytes=10_000)
    assert checkpoint.load(path) == [0] * 100_000
    deep = "[" * 100_000 + "]" * 100_000
    with pytest.raises(CheckpointError, match="nest"):
        checkpoint.load(_file(tmp_path, deep, [], b""))


def test_many_tiny_arrays_are_refused_before_allocating(tmp_path: Path) -> None:
    n = 200_000
    arrays = [{"dtype": "<f8", "shape": [0], "offset": 0}] * n
    doc = json.dumps([{"__ndarray__": i} for i in range(n)])
    path = _file(tmp_path, doc, arrays, b"")
    with pytest.raises(CheckpointError, match="arrays"):
        checkpoint.load(path, max_arrays=100_000)


def test_a_cmaes_view_larger_than_its_base_is_refused(tmp_path: Path) -> None:
    opt = CMAES(np.zeros((20, 2)), seed=0, n_basis=3)
    cands = opt.ask()
    opt.tell(cands, [float(i) for i in range(len(cands))])
    state = opt.state_dict()

    def views(node: Any) -> Iterator[dict[str, Any]]:
        if isinstance(node, dict):
            if node.get("t") == "view":
                yield node
            for v in node.values():
                yield from views(v)
        elif isinstance(node, list):
            for v in node:
                yield from views(v)

    view = next(views(state["algo"]["es"]))
    view.update(shape=[1 << 27], strides=[0])  # one stored float64 seen as 2**27 elements
    path = tmp_path / "cmaes.pt"
    checkpoint.save(state, path)

    def load() -> None:
        with pytest.raises(CheckpointError, match="view"):
            CMAES.load(path)

    assert _peak_mib(load) < 64


# ------------------------------------------------------------------------------ 7. load states

_TINY_CNMP = dict(
    encoder_layers=(8,), decoder_layers=(8,), train_steps=3, retrain_steps=2, batch_size=4
)
_TINY_RCNMP = dict(
    encoder_layers=(8,),
    decoder_layers=(8,),
    latent_dim=2,
    train_steps=2,
    train_steps_first=2,
    batch_size=4,
)
OPTIMIZERS: dict[str, tuple[type, dict[str, Any]]] = {
    "rcnmp": (RCNMPOptimizer, _TINY_RCNMP),
    "reps": (REPS, dict(n_basis=3)),
    "dreps": (DREPS, dict(n_basis=3)),
    "cmaes": (CMAES, dict(n_basis=3)),
    "cnmp": (CNMP, _TINY_CNMP),
    "acnmp": (ACNMP, {**_TINY_CNMP, "adapt_steps": 2}),
    "ppo": (PPO, dict(n_basis=3, n_steps=8, batch_size=4, n_epochs=1, net_arch=(8,))),
}


def _make(name: str, seed: int = 0, **extra: Any) -> Any:
    cls, cfg = OPTIMIZERS[name]
    return cls(np.zeros((20, 2)), seed=seed, population_size=8, **{**cfg, **extra})


def _run(opt: Any, generations: int = 2) -> Any:
    for _ in range(generations):
        cands = opt.ask()
        opt.tell(cands, [-float(np.abs(c.trajectory - 0.1).mean()) for c in cands])
    return opt


def _fingerprint(opt: Any) -> tuple[str, list[bytes]]:
    doc, arrays = checkpoint.encode(opt.state_dict())
    return doc, [a.tobytes() for a in arrays]


def _edits(name: str) -> list[tuple[str, Any]]:
    def drop_algo_key(s: dict[str, Any]) -> None:
        s["algo"].pop(sorted(s["algo"])[-1])

    def bad_generation(s: dict[str, Any]) -> None:
        s["generation"] = 10**30

    def bad_rng(s: dict[str, Any]) -> None:
        s["rng"]["state"]["state"] = -1

    def bad_pending(s: dict[str, Any]) -> None:
        s["told"][0]["trajectory"] = np.zeros((3, 3))

    def bad_seed(s: dict[str, Any]) -> None:
        s["seed"] = 1.5

    return [
        ("algo key", drop_algo_key),
        ("generation", bad_generation),
        ("rng", bad_rng),
        ("told trajectory", bad_pending),
        ("seed", bad_seed),
    ]


@pytest.mark.parametrize("name", sorted(OPTIMIZERS))
def test_a_bad_state_is_a_checkpoint_error_and_changes_nothing(name: str) -> None:
    source = _run(_make(name, seed=1))
    source.ask(3)  # candidates pending and told
    pending = source.pending
    source.tell(pending[:1], [0.0])
    for label, edit in _edits(name):
        target = _run(_make(name, seed=2), 1)
        before = _fingerprint(target)
        state = checkpoint.decode(*checkpoint.encode(source.state_dict()))  # a deep copy
        edit(state)
        with pytest.raises(CheckpointError):
            target.load_state_dict(state)
        assert _fingerprint(target) == before, f"{name}: the {label} edit changed the optimizer"
        _run(target, 1)  # and it still works


def test_an_rcnmp_state_with_other_model_shapes_changes_nothing() -> None:
    source = _run(_make("rcnmp", seed=1))
    target = _make("rcnmp", seed=2, latent_dim=3)
    before = _fingerprint(target)
    state = source.state_dict()
    state["config"] = target.state_dict()["config"]  # a config that disagrees with the model
    with pytest.raises(CheckpointError, match="model"):
        target.load_state_dict(state)
    assert _fingerprint(target) == before and target.generation == 0 and target.seed == 2


def test_an_rcnmp_state_applies_its_whole_config() -> None:
    small = _run(_make("rcnmp", seed=1, replay_capacity=3))
    big = _make("rcnmp", seed=2, replay_capacity=1000)
    big.load_state_dict(small.state_dict())
    assert big.config.replay.capacity == big.buffer.capacity == 3
    np.testing.assert_array_equal(big.ask()[0].trajectory, small.ask()[0].trajectory)
    state = small.state_dict()
    state["config"]["replay"]["capacity"] = 2  # the buffer holds 3: more than its capacity
    with pytest.raises(CheckpointError, match="capacity"):
        _make("rcnmp").load_state_dict(state)


def test_a_torch_optimizer_state_of_other_shapes_is_refused() -> None:
    source = _run(_make("cnmp", seed=1))
    state = source.state_dict()
    first = sorted(state["algo"]["optimizer"]["state"])[0]
    entry = state["algo"]["optimizer"]["state"][first]
    entry["exp_avg"] = entry["exp_avg"].reshape(-1).repeat(2)  # twice the parameter's size
    target = _make("cnmp", seed=2)
    with pytest.raises(CheckpointError, match="shape"):
        target.load_state_dict(state)


# ------------------------------------------------------------------------------ 8, 11: misuse


def test_candidates_of_another_optimizer_are_refused() -> None:
    a, b = _make("reps", seed=0), _make("reps", seed=1)
    a.ask()
    cands = b.ask()
    with pytest.raises(ValueError, match="another optimizer"):
        a.tell(cands, [0.0] * len(cands))
    assert a.evaluations == 0 and len(a.pending) == 8


def test_a_candidate_with_a_replaced_trajectory_is_refused() -> None:
    import dataclasses

    opt = _make("reps")
    cands = opt.ask()
    bad = dataclasses.replace(cands[0], trajectory=np.zeros((20, 2)) + 0.5)
    with pytest.raises(ValueError, match="trajectory"):
        opt.tell([bad], [0.0])
    opt.tell(cands[:1], [0.0])  # the original is fine
    restored = _make("reps")
    restored.load_state_dict(opt.state_dict())
    restored.tell(cands[1:2], [0.0])  # equal values after a restore: still the same candidate


def test_rewards_and_failed_flags_of_the_wrong_type_are_refused() -> None:
    opt = _make("reps")
    cands = opt.ask()
    with pytest.raises(TypeError, match=r"reward 0 \(candidate 0\).*string '1.5'"):
        opt.tell(cands[:1], ["1.5"])
    with pytest.raises(TypeError, match=r"rewards.*string"):
        opt.tell(cands[:3], "1.5")
    with pytest.raises(TypeError, match=r"failed.*string 'yes'"):
        opt.tell(cands[:3], [0.0] * 3, failed="yes")
    with pytest.raises(TypeError, match=r"failed\[1\] \(candidate 1\)"):
        opt.tell(cands[:2], [0.0] * 2, failed=[False, "no"])
    with pytest.raises(TypeError, match=r"reward 2 \(candidate 2\) is None"):
        opt.tell(cands[:3], [0.0, 1.0, None])
    with pytest.raises(ValueError, match=r"shape \(8, 1\).*one number per candidate"):
        opt.tell(cands, np.zeros((8, 1)))
    with pytest.raises(TypeError, match=r"a single number"):
        opt.tell(cands[:1], 1.5)
    assert opt.evaluations == 0
    opt.tell(cands, np.arange(8.0), failed=np.zeros(8, bool))  # arrays of the right shape work


# ------------------------------------------------------------------------------ 17.6, 7, 9


def test_ask_proposes_at_most_what_is_left_of_max_evaluations() -> None:
    opt = _make("reps", max_evaluations=15)
    first = opt.ask()
    assert len(first) == 8
    second = opt.ask()  # counting the 8 pending
    assert len(second) == 7
    assert opt.ask() == [] and opt.ask(3) == []  # nothing left: an empty list
    opt.tell(first + second, [0.0] * 15)
    assert opt.evaluations == 15 and opt.stop() == {"max_evaluations": 15}


def test_fewer_time_points_than_dimensions_warns_of_the_convention() -> None:
    with pytest.warns(UserWarning, match=r"\(T, d\) = \(2, 50\)"):
        REPS(np.zeros((2, 50)), seed=0, n_basis=2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        REPS(np.zeros((50, 2)), seed=0, n_basis=2)


def test_many_pending_generations_warn_once() -> None:
    opt = _make("reps")
    with pytest.warns(UserWarning, match="generations are pending") as record:
        for _ in range(300):
            opt.ask(1)
    assert len([w for w in record if "pending" in str(w.message)]) == 1


# ------------------------------------------------------------------------------ 17.10 device


def test_an_unavailable_device_is_a_value_error_at_construction() -> None:
    import torch

    if torch.cuda.is_available():
        pytest.skip("this torch has CUDA")
    with pytest.raises(ValueError, match=r"device 'cuda'.*this torch"):
        _make("rcnmp", device="cuda")


# ------------------------------------------------------------------------------ 16.11 umask


@pytest.mark.parametrize("umask", [0o022, 0o077])
def test_run_files_respect_the_umask(tmp_path: Path, umask: int) -> None:
    old = os.umask(umask)
    try:
        out = tmp_path / "run"
        optimize(ENV, "cmaes", budget=20, seed=0, out=out)
        checkpoint.atomic_write_bytes(tmp_path / "x.bin", b"x")
    finally:
        os.umask(old)
    for path in [*(out / n for n in rundir.RUN_FILES), tmp_path / "x.bin"]:
        assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask, path.name
