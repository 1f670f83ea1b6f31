"""Drive any optimizer on any episodic environment for a rollout budget, with results on disk.

:func:`optimize` runs the ask/tell loop: ask a generation, evaluate every candidate (one
``reset`` + one ``step`` each, in the main process, through the environment's batched ``score``
when it has one, in parallel through a ``concurrent.futures`` executor or a process pool, or on
Ray actors with ``backend="ray"``), tell the rewards, record one history row. With ``out`` it
writes a run folder (:mod:`rcnmp_opt.running.rundir` lists its files), and ``resume=True``
continues a killed run from its checkpoint so that the final history (``wall_time`` aside) and
``best.npy`` equal those of an uninterrupted run.

Every rollout of a run resets the environment with the same seed (``reset_seed="run"``, the
default): the task an optimizer optimizes must stay fixed, and ViaPoints draws its via points at
``reset``. ``reset_seed="candidate"`` instead derives a seed from the run seed and the candidate
id (each candidate a fresh draw of a stochastic task, such as UR10 placement noise); both are
deterministic, so history never depends on the number of workers.

The library never prints: progress goes to callbacks (see :class:`Callback`). An optimizer may
install callbacks of its own (:meth:`~rcnmp_opt.core.optimizer.BaseOptimizer.run_callbacks`):
RC-NMP logs its conditional fidelity in the history's ``fidelity`` column that way.

Run folders are safe to share and to damage:

- one writer at a time: a run holds its folder's lock (:func:`~rcnmp_opt.running.rundir.lock_run`)
  for its whole life, so a second run or resume on the folder raises
  :class:`~rcnmp_opt.running.rundir.RunLockedError` at once, naming the PID that holds it (and
  never touches the live run's files); a lock left by a killed process never blocks;
- ``resume=True`` continues from the checkpoint, and refuses
  (:class:`~rcnmp_opt.running.rundir.ResumeError`, saying what the folder holds and what to do)
  a folder whose run files have no usable checkpoint (missing, a dangling symbolic link, a
  device or directory in its place, unreadable, corrupted), except the files a run writes before
  its first checkpoint (config and at most one history row), which are made again; a budget
  below what the run has spent is refused, a larger one extends the run (said in ``notes``);
- a rollout fault fails that rollout, on every backend alike (see
  :mod:`rcnmp_opt.running.evaluation`); ``rollout_timeout`` fails a rollout that runs too long
  and replaces its worker.

:func:`handle_sigterm` makes SIGTERM interrupt a run as Ctrl-C does (:class:`Terminated`, a
``KeyboardInterrupt``): the folder stays consistent, as it does after any kill.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import threading
import time
from collections.abc import Iterable, Iterator, Mapping
from concurrent.futures import Executor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, NamedTuple, Protocol

import gymnasium as gym
import numpy as np

from rcnmp_opt.core.checkpoint import CheckpointError, package_version
from rcnmp_opt.core.optimizer import BaseOptimizer, Candidate
from rcnmp_opt.running import rundir
from rcnmp_opt.running.evaluation import (
    EnvSpec,
    EvaluationError,
    Evaluator,
    Outcome,
    PopulationBackend,
    WorkerCrashError,
    candidate_seed,
    check_rollout_timeout,
)
from rcnmp_opt.running.rundir import ResumeError, RunFolderError, RunLockedError, read_history

__all__ = [
    "HISTORY_FIELDS",
    "Callback",
    "CandidateFailure",
    "EvaluationError",
    "GenerationEvent",
    "PopulationBackend",
    "ResumeError",
    "RunFolderError",
    "RunLockedError",
    "RunResult",
    "RunStart",
    "Terminated",
    "WorkerCrashError",
    "candidate_seed",
    "handle_sigterm",
    "optimize",
    "read_history",
]

HISTORY_FIELDS: dict[str, str] = {
    "generation": "runner generation, 0-based",
    "evaluations": "rollouts told so far (cumulative, this run)",
    "best_reward": "best reward so far (null while every rollout failed)",
    "mean_reward": "mean reward of this generation's rollouts that did not fail (or null)",
    "success_rate": "share of this generation's rollouts with info['success'] (failed: 0)",
    "wall_time": "seconds since the run started (resumed runs continue the count)",
    "optimizer_time": "seconds of it spent in the optimizer's ask and tell (training included)",
    "generation_best": "best reward of this generation (or null)",
    "best_origin": "origin of the candidate with this generation's best reward (or null): which "
    "part of the optimizer proposed it (RC-NMP: 'sample+mutation', 'crossover+mutation', "
    "'best+mutation' for the local search, ...)",
    "first_success": "rollouts told when the first success was told (null before)",
    "failed": "rollouts of this generation that raised or gave a non-finite reward",
    "failed_ids": "candidate ids of those rollouts",
    "step_size": "the optimizer's step size for the next generation, in its own units (RC-NMP: "
    "the mutation's; CMA-ES: pycma's sigma; REPS, DREPS: the Gaussian's root mean variance; "
    "else null)",
    "fidelity": "RC-NMP only (else null): rcnmp_opt.rcnmp.diagnostics.conditional_fidelity "
    "after this generation's tell, one dict per reward quantile (0.25, 0.5, 0.75, 1.0)",
}
"""The columns of ``history.jsonl``, in order, with their meaning."""

ResetSeed = Literal["run", "candidate"]
Backend = Literal["process", "ray"]


class CandidateFailure(NamedTuple):
    """A rollout that produced no reward: it raised, gave NaN/inf, or its worker died."""

    generation: int
    candidate_id: int
    error: str


@dataclass(frozen=True)
class RunStart:
    """What :meth:`Callback.on_start` receives."""

    config: dict[str, Any]
    """The run's ``config.json`` content."""
    budget: int
    evaluations: int
    """Rollouts already done (non-zero when resumed)."""
    generation: int
    """Generations already done."""
    history: list[dict[str, Any]]
    notes: list[str]
    """What resuming found and did (a torn history line dropped, ...)."""


@dataclass(frozen=True)
class GenerationEvent:
    """One evaluated generation, as :meth:`Callback.on_generation` receives it.

    Attributes:
        row: the history row just written (keys: :data:`HISTORY_FIELDS`).
        candidates: the generation's candidates, in ask order.
        rewards: array, shape (N,): their rewards, NaN where the rollout failed.
        infos: the step infos (``{"error": message}`` where the rollout failed).
        failed: array, shape (N,), bool.
        failures: the failed rollouts with their errors.
        budget: the run's rollout budget.
        optimizer: the optimizer (after ``tell``).

    The fields a callback reaches for most are properties too: ``generation``,
    ``evaluations``, ``best_reward``, ``best_trajectory``, ``first_success``, ``wall_time``.
    """

    row: dict[str, Any]
    candidates: list[Candidate]
    rewards: np.ndarray
    infos: list[dict[str, Any]]
    failed: np.ndarray
    failures: list[CandidateFailure]
    budget: int
    optimizer: BaseOptimizer

    @property
    def generation(self) -> int:
        """The generation just evaluated (0-based)."""
        return int(self.row["generation"])

    @property
    def evaluations(self) -> int:
        """Rollouts told so far, this one included."""
        return int(self.row["evaluations"])

    @property
    def best_reward(self) -> float:
        """The best reward so far (``-inf`` while every rollout failed)."""
        best = self.row["best_reward"]
        return -math.inf if best is None else float(best)

    @property
    def best_trajectory(self) -> np.ndarray | None:
        """The best reference trajectory so far, shape (T, d) (a copy), or None."""
        return self.optimizer.result.best_trajectory

    @property
    def first_success(self) -> int | None:
        """Rollouts told when the first success was told (None before)."""
        return self.row["first_success"]

    @property
    def wall_time(self) -> float:
        """Seconds since the run started."""
        return float(self.row["wall_time"])


class Callback(Protocol):
    """Receives a run's progress. Every method is optional; a plain callable is treated as
    ``on_generation``.

    - ``on_start(run)``: before the first generation (:class:`RunStart`);
    - ``history_columns(optimizer)``: after each generation's tell, before its history row is
      written: a dict of columns to set in the row (values must be JSON-able);
    - ``on_generation(event)``: after the row is written (:class:`GenerationEvent`); returning
      ``False`` (not None) stops the run after that generation, its files written;
    - ``on_end(result)``: when the run ends (:class:`RunResult`).
    """

    def on_start(self, run: RunStart) -> None: ...

    def history_columns(self, optimizer: BaseOptimizer) -> dict[str, Any]: ...

    def on_generation(self, event: GenerationEvent) -> bool | None: ...

    def on_end(self, result: RunResult) -> None: ...


@dataclass
class RunResult:
    """What :func:`optimize` returns.

    Attributes:
        best_trajectory: array, shape (T, d), the best reference trajectory (None if every
            rollout failed).
        history: every history row of the run (resumed runs: all of them).
        stop: why the run ended: ``{"budget": n}``, the optimizer's stop criteria, or
            ``{"callback": True}``.
        notes: what resuming found and did.
    """

    algorithm: str
    env_id: str | None
    seed: int
    budget: int
    evaluations: int
    generations: int
    best_reward: float
    best_trajectory: np.ndarray | None
    first_success: int | None
    history: list[dict[str, Any]]
    failures: list[CandidateFailure]
    stop: dict[str, Any]
    out: Path | None = None
    resumed: bool = False
    notes: list[str] = field(default_factory=list)
    wall_time: float = 0.0

    @property
    def success(self) -> bool:
        """Whether any rollout of the run succeeded."""
        return self.first_success is not None

    @property
    def all_failed(self) -> bool:
        """Whether the run evaluated rollouts and every one of them failed (no reward at all:
        the command line exits non-zero)."""
        return self.evaluations > 0 and self.best_trajectory is None


class Terminated(KeyboardInterrupt):
    """A run stopped by a signal (SIGTERM, under :func:`handle_sigterm`), handled as Ctrl-C
    is: cleanup runs, the run folder stays consistent, ``--resume`` continues it.

    Attributes:
        signum: the signal's number.
        exit_code: the conventional exit status, ``128 + signum`` (143 for SIGTERM).
    """

    def __init__(self, signum: int) -> None:
        super().__init__(f"terminated by {signal.Signals(signum).name}")
        self.signum = int(signum)
        self.exit_code = 128 + self.signum


@contextlib.contextmanager
def handle_sigterm() -> Iterator[None]:
    """Within the block, SIGTERM raises :class:`Terminated` in the main thread (as SIGINT raises
    ``KeyboardInterrupt``); the previous handler is restored after. Does nothing outside the
    main thread (where Python cannot set signal handlers).

    >>> from rcnmp_opt.running.runner import handle_sigterm
    >>> with handle_sigterm():
    ...     pass
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def raise_terminated(signum: int, frame: Any) -> None:
        raise Terminated(signum)

    previous = signal.signal(signal.SIGTERM, raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


# ---------------------------------------------------------------------------------- helpers


def _resolve_env(
    env: Any, env_kwargs: Mapping[str, Any] | None
) -> tuple[Any, str | None, dict[str, Any], bool]:
    """(env object, id, kwargs, whether we made it)."""
    if isinstance(env, str):
        import rcnmp_opt  # noqa: F401  (registers the rcnmp/... ids)

        kwargs = dict(env_kwargs or {})
        return gym.make(env, **kwargs), env, kwargs, True
    if env_kwargs:
        raise ValueError("env_kwargs apply to an environment id only; got an environment object")
    spec = getattr(env, "spec", None)
    env_id = None if spec is None else spec.id
    kwargs = {} if spec is None else dict(spec.kwargs or {})
    return env, env_id, kwargs, False


def _callbacks(callbacks: Iterable[Any]) -> list[Any]:
    out = []
    for cb in callbacks:
        hooks = ("on_generation", "on_start", "on_end", "history_columns")
        if not (callable(cb) or any(hasattr(cb, h) for h in hooks)):
            raise TypeError(f"a callback must be callable or have on_generation, got {cb!r}")
        out.append(cb)
    return out


def _call(cbs: list[Any], method: str, arg: Any) -> list[Any]:
    results = []
    for cb in cbs:
        fn = getattr(cb, method, None)
        if fn is None and method == "on_generation" and callable(cb):
            fn = cb
        if fn is not None:
            results.append(fn(arg))
    return results


def _draw_seed() -> int:
    return int(np.random.SeedSequence().generate_state(1)[0] >> 1)  # OS entropy, 31 bits


def _check_same_run(old: dict[str, Any], new: dict[str, Any], where: Path) -> None:
    for key in ("algorithm", "env", "seed", "reset_seed"):
        if old.get(key) != new.get(key):
            raise ResumeError(
                f"cannot resume {where}: its {key} is {old.get(key)!r}, this run's is "
                f"{new.get(key)!r} (resume it with its own, or choose another folder)"
            )
    a, b = _flat(old.get("settings", {})), _flat(new.get("settings", {}))
    differ = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    if differ:
        k = differ[0]
        raise ResumeError(
            f"cannot resume {where}: setting {k!r} is {a.get(k)!r} there, {b.get(k)!r} here"
            + (f" (also differ: {', '.join(differ[1:])})" if differ[1:] else "")
        )


def _flat(settings: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested settings as ``{"group.field": value}``."""
    out: dict[str, Any] = {}
    for k, v in settings.items():
        if isinstance(v, Mapping):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


def _check_int(value: Any, name: str, *, optional: bool = False) -> None:
    if optional and value is None:
        return
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
        raise ValueError(
            f"{name} must be a positive integer{' or None' if optional else ''}, got {value!r}"
        )


# ---------------------------------------------------------------------------------- optimize


def optimize(
    env: Any,
    optimizer: BaseOptimizer | str,
    *,
    budget: int,
    seed: int | None = None,
    callbacks: Iterable[Any] = (),
    out: str | os.PathLike[str] | None = None,
    executor: Executor | None = None,
    workers: int | None = None,
    backend: Backend | PopulationBackend = "process",
    resume: bool = False,
    env_kwargs: Mapping[str, Any] | None = None,
    settings: Mapping[str, Any] | None = None,
    preset: str | None = None,
    reset_seed: ResetSeed = "run",
    rollout_timeout: float | None = None,
) -> RunResult:
    """Run ``optimizer`` on ``env`` until ``budget`` rollouts are told or it stops itself.

    Args:
        env: a registered id (made with ``gym.make(env, **env_kwargs)`` and closed at the end)
            or an environment object with a ``(T, d)`` action space.
        optimizer: a :class:`~rcnmp_opt.core.optimizer.BaseOptimizer`, or an algorithm name of
            :mod:`rcnmp_opt.algorithms` made with ``from_env(env, seed=seed, **settings)``.
        budget: most rollouts to spend (> 0); the last generation is cut to fit.
        seed: the run seed: the optimizer's seed (when made here) and the ``reset`` seed of the
            rollouts. None: the optimizer's seed, or a fresh one drawn from OS entropy (written
            to ``config.json``).
        callbacks: see :class:`Callback`.
        out: the run folder (None: nothing written). A folder that already holds a run is
            refused unless ``resume``; one another process is writing is refused always. The run
            holds the folder's lock until it returns.
        executor: evaluate candidates through this ``concurrent.futures.Executor`` (it builds an
            environment per worker thread or process from the env's id and kwargs).
        workers: with ``backend="process"`` and no executor, N > 1 evaluates through a process
            pool of N workers, each building its environment once (None: 1, in this process).
            With ``backend="ray"``, the number of Ray actors (None: one per free CPU of the
            cluster). Results keep candidate order: history depends on neither N nor backend.
        backend: ``"process"`` (this process, a process pool or ``executor``), ``"ray"`` (a
            :class:`~rcnmp_opt.running.ray_backend.RayEvaluator` of ``workers`` actors for this
            run, joining the connected Ray or starting a local one; needs the ``ray`` extra),
            or a :class:`PopulationBackend` object such as a ``RayEvaluator`` you made (reused
            across runs; you close it). ``backend="ray"`` builds each actor's environment from
            the id, as ``workers`` does.
        resume: continue the run in ``out`` from its checkpoint (a fresh run if the folder holds
            no run files; the files a run writes before its first checkpoint are made again);
            without ``seed`` and ``settings``, the run's own; with them, they must match. A
            larger ``budget`` extends the run; one below the rollouts it has spent is refused.
        env_kwargs: keyword arguments of ``gym.make`` (with an id only).
        settings: config overrides when ``optimizer`` is a name.
        preset: a preset of the algorithm's config when ``optimizer`` is a name.
        reset_seed: ``"run"`` (every rollout resets with the run seed: one fixed task) or
            ``"candidate"`` (a seed per candidate from :func:`candidate_seed`).
        rollout_timeout: seconds a rollout may take (None: no limit); a rollout past it is told
            failed (its error says so) and its worker process killed and replaced. Rollouts then
            run in worker processes, one when ``workers`` is 1 (a process cannot interrupt its
            own hung call into a simulator), or on the Ray actors; not with ``executor``, nor
            with a backend object (give the timeout to ``RayEvaluator(rollout_timeout=...)``).

    Returns:
        a :class:`RunResult`; rollouts that failed (raised, exited, gave a reward that is not
        finite or beyond 1e100, killed their worker, ran past ``rollout_timeout``) are told
        ``failed=True`` and listed in ``failures``; ``all_failed`` says whether every one did.

    Raises:
        FileExistsError: ``out`` holds a run and ``resume`` is False.
        RunLockedError: another process is writing ``out`` (a ``ValueError``; names its PID).
        ResumeError: ``resume`` refused: run files without a usable checkpoint, another
            algorithm, env, seed or settings, or a budget below what was spent (a
            ``ValueError``; says what the folder holds and what to do).
        CheckpointError: the checkpoint was edited into a state that cannot be used.
        ValueError: bad arguments.
        EvaluationError: the evaluation itself broke (a caller's executor lost a worker:
            :class:`WorkerCrashError`; Ray actors that cannot start or build the environment).
        ImportError: ``backend="ray"`` without the ``ray`` extra.

    >>> from rcnmp_opt.running.runner import optimize
    >>> res = optimize("rcnmp/BottlePassing2D-v0", "cmaes", budget=40, seed=0)
    >>> res.evaluations, len(res.history), sorted(res.history[0])[:3]
    (40, 2, ['best_reward', 'evaluations', 'failed'])
    """
    if not isinstance(budget, (int, np.integer)) or isinstance(budget, bool) or budget < 1:
        raise ValueError(f"budget must be a positive integer (rollouts), got {budget!r}")
    _check_int(workers, "workers", optional=True)
    timeout = check_rollout_timeout(rollout_timeout)
    remote: PopulationBackend | None = None
    if isinstance(backend, str):
        if backend not in ("process", "ray"):
            raise ValueError(
                f"backend must be 'process', 'ray' or a backend object, got {backend!r}"
            )
    elif isinstance(backend, PopulationBackend):
        remote = backend
        if workers is not None:
            raise ValueError("workers do not apply to a backend object (it has its own workers)")
        if timeout is not None:
            raise ValueError(
                "rollout_timeout does not apply to a backend object: give it to the backend "
                "(RayEvaluator(rollout_timeout=...))"
            )
    else:
        raise TypeError(f"backend must be 'process', 'ray' or a PopulationBackend, got {backend!r}")
    if executor is not None and (backend != "process" or (workers or 1) > 1):
        raise ValueError("pass either an executor, workers > 1 or a backend other than 'process'")
    if executor is not None and timeout is not None:
        raise ValueError(
            "rollout_timeout cannot stop a rollout in a caller's executor (its workers cannot "
            "be killed): use workers or backend='ray' instead"
        )
    if reset_seed not in ("run", "candidate"):
        raise ValueError(f"reset_seed must be 'run' or 'candidate', got {reset_seed!r}")
    if (settings or preset) and not isinstance(optimizer, str):
        raise ValueError("settings and preset apply when the optimizer is given by name")
    cbs = _callbacks(callbacks)
    owns_remote = backend == "ray"
    if owns_remote:  # before any file is written: ImportError without the extra
        from rcnmp_opt.running.ray_backend import RayEvaluator

        # starts nothing until the first generation
        remote = RayEvaluator(num_actors=workers, rollout_timeout=timeout)
    out_dir = None if out is None else Path(out)
    n_workers = 1 if remote is not None else int(workers or 1)
    parallel = executor is not None or n_workers > 1 or remote is not None or timeout is not None
    evaluator: Evaluator | None = None
    env_obj, owns_env = None, False
    lock: rundir.RunLock | None = None
    try:
        prior = _Prior()
        if out_dir is not None:
            if out_dir.is_dir():  # at once: before reading anything of the folder
                lock = rundir.lock_run(out_dir)
            prior = _prior_run(out_dir, resume, int(budget))
        if parallel and isinstance(env, str):  # workers start now, while this process works
            if isinstance(optimizer, str) and remote is None:  # import it while they start
                from rcnmp_opt.algorithms import prefetch_algorithm

                prefetch_algorithm(optimizer)
            early = EnvSpec(_run_key(), env, dict(env_kwargs or {}))
            evaluator = Evaluator(
                None, early, executor, n_workers, remote, owns_remote, rollout_timeout=timeout
            )
            evaluator.start()
        env_obj, env_id, kwargs, owns_env = _resolve_env(env, env_kwargs)
        if evaluator is None:
            spec: EnvSpec | None = None
            if parallel:
                if env_id is None:
                    raise ValueError(
                        "parallel evaluation and rollout_timeout build one environment per worker "
                        "from an id: pass an environment id (or one made with gym.make)"
                    )
                # an object is rebuilt from its spec, entry point included
                spec = EnvSpec(_run_key(), env_obj.spec, {})
            evaluator = Evaluator(
                env_obj, spec, executor, n_workers, remote, owns_remote, rollout_timeout=timeout
            )
            evaluator.start()
        if seed is None and prior.seed is not None:
            seed = prior.seed
        if seed is None and isinstance(optimizer, BaseOptimizer) and optimizer.seed is not None:
            seed = int(optimizer.seed)
        if seed is None:
            seed = _draw_seed()
        seed = int(seed)
        if isinstance(optimizer, str):
            from rcnmp_opt.algorithms import make_optimizer

            if prior.config is not None and not settings and not preset:  # the run's own
                settings = prior.config.get("overrides") or {}
                preset = prior.config.get("preset")
            opt = make_optimizer(optimizer, env_obj, seed=seed, settings=settings, preset=preset)
        elif isinstance(optimizer, BaseOptimizer):
            opt = optimizer
        else:
            raise TypeError(
                f"optimizer must be a BaseOptimizer or an algorithm name, got {optimizer!r}"
            )
        config = {
            "format": rundir.RUN_FORMAT,
            "algorithm": opt.algorithm,
            "settings": rundir.jsonable(opt.config.to_dict()),
            "overrides": rundir.jsonable(dict(settings or {})),
            "preset": preset,
            "env": {"id": env_id, "kwargs": rundir.jsonable(kwargs)},
            "package_version": package_version(),
            "seed": seed,
            "optimizer_seed": opt.seed,
            "budget": int(budget),
            "reset_seed": reset_seed,
        }
        run = _Run(opt, config, int(budget), out_dir)
        notes: list[str] = []
        if prior.config is not None:
            assert out_dir is not None
            _check_same_run(prior.config, config, out_dir)
        if prior.state is not None:
            assert out_dir is not None
            notes = run.restore(prior.state)
            old = prior.config["budget"] if prior.config is not None else None
            if isinstance(old, int) and old != budget:
                change = "extended" if budget > old else "reduced"
                notes.append(f"budget {change} from {old} to {budget} rollouts")
            rundir.write_config(out_dir, config)
        elif out_dir is not None:
            out_dir.mkdir(parents=True, exist_ok=True)
            if lock is None:
                lock = rundir.lock_run(out_dir)
                if rundir.holds_run(out_dir):  # made by another writer since we looked
                    raise FileExistsError(
                        f"{out_dir} already holds a run (another writer just made it); resume "
                        "it or choose another folder"
                    )
            if prior.restart:
                notes = [
                    "no checkpoint: the run had stopped before its first checkpoint; started "
                    f"it again from the beginning (the folder held {prior.files})"
                ]
                for name in rundir.remove_temporaries(out_dir):
                    notes.append(f"removed {name}, a file write interrupted by the crash")
            rundir.write_config(out_dir, config)  # the config first: see _restartable
            rundir.write_history(out_dir, [])
        cbs = [*opt.run_callbacks(), *cbs]
        _call(cbs, "on_start", run.start_info(notes))
        stop = run.loop(evaluator, cbs, reset_seed)
        result = run.result(stop, notes, resumed=prior.state is not None)
        _call(cbs, "on_end", result)
        return result
    finally:
        try:
            if evaluator is not None:
                evaluator.close()
            elif remote is not None and owns_remote:
                remote.close()
            if owns_env and env_obj is not None:
                env_obj.close()
        finally:
            if lock is not None:
                lock.release()


class _Prior(NamedTuple):
    """What a run folder held for a resume: a checkpoint (its state, config and seed), or the
    files of a run stopped before its first checkpoint (``restart``; its config, if written),
    and the files in words."""

    state: dict[str, Any] | None = None
    config: dict[str, Any] | None = None
    seed: int | None = None
    files: str = ""
    restart: bool = False


def _prior_run(out: Path, resume: bool, budget: int) -> _Prior:
    """Check what ``out`` holds against ``resume`` and ``budget`` (under the folder's lock)."""
    if not rundir.holds_run(out):
        return _Prior()
    files = rundir.describe_files(out)
    if not resume:
        raise FileExistsError(
            f"{out} already holds a run ({files}); resume it (resume=True, or --resume) or "
            "choose another folder"
        )
    advice = (
        "A run cannot continue without its checkpoint: move the folder away (or delete it) to "
        "start a new run there, or choose another folder"
    )
    path = out / rundir.CHECKPOINT_FILE
    if path.exists() or path.is_symlink():
        try:
            state = rundir.load_checkpoint(out)
        except CheckpointError as exc:
            raise ResumeError(f"cannot resume {out}: {exc}. It holds {files}. {advice}") from None
        runner = _runner_state(state, path)
        spent = runner["evaluations"]
        if budget < spent:
            raise ResumeError(
                f"cannot resume {out} with budget {budget}: it has already spent {spent} "
                f"rollouts (its budget was {state['config'].get('budget')}); give a budget of "
                f"at least {spent}"
            )
        return _Prior(state, state["config"], runner["seed"], files)
    restart = _restartable(out)
    if restart is None:
        raise ResumeError(
            f"cannot resume {out}: it holds run files ({files}) but no "
            f"{rundir.CHECKPOINT_FILE}. {advice}"
        )
    config = restart or None
    return _Prior(None, config, None if config is None else config["seed"], files, restart=True)


def _restartable(out: Path) -> dict[str, Any] | None:
    """What a run that stopped before its first checkpoint left: its ``config.json`` (``{}``
    when it was not written yet) and at most one history row (the first generation's); None
    when the folder holds more, or files that are not such a run's."""
    try:
        path = out / rundir.HISTORY_FILE
        rows = read_history(path)[0] if path.exists() or path.is_symlink() else []
        path = out / rundir.CONFIG_FILE
        if not (path.exists() or path.is_symlink()):
            # Killed before it wrote its config: nothing of it to lose, if it wrote nothing else.
            others = (rundir.BEST_FILE, rundir.POPULATION_FILE)
            lone = not rows and not any((out / n).exists() for n in others)
            return {} if lone else None
        config = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(config, dict) or config.get("format") != rundir.RUN_FORMAT or len(rows) > 1:
        return None
    seed = config.get("seed")
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        return None
    if not isinstance(config.get("settings"), dict):
        return None
    return config


def _runner_state(state: dict[str, Any], path: Path) -> dict[str, Any]:
    """The runner's part of a run checkpoint, checked; ``CheckpointError`` when unusable."""
    try:
        config, r = state["config"], state["runner"]
        if not isinstance(config, dict) or not isinstance(r, dict):
            raise TypeError("config and runner must be dicts")
        if not isinstance(state.get("optimizer"), dict):
            raise TypeError("no optimizer state")
        if not isinstance(config.get("settings", {}), dict) or not isinstance(
            config.get("overrides") or {}, dict
        ):
            raise TypeError("the config's settings and overrides must be dicts")
        if not isinstance(config.get("preset"), (str, type(None))):
            raise TypeError("the config's preset must be a name or null")
        best = r["best_trajectory"]
        out: dict[str, Any] = {
            "seed": _int(r["seed"], "seed"),
            "generation": _int(r["generation"], "generation"),
            "evaluations": _int(r["evaluations"], "evaluations"),
            "best_reward": float(r["best_reward"]),
            "best_trajectory": None if best is None else np.asarray(best, np.float64),
            "first_success": None
            if r["first_success"] is None
            else _int(r["first_success"], "first_success"),
            "history": [dict(row) for row in r["history"]],
            "failures": [CandidateFailure(int(g), int(c), str(e)) for g, c, e in r["failures"]],
            "wall_time": float(r["wall_time"]),
        }
        if len(out["history"]) != out["generation"]:
            raise ValueError(
                f"{len(out['history'])} history rows for {out['generation']} generations"
            )
        if out["best_trajectory"] is not None and out["best_trajectory"].ndim != 2:
            raise ValueError("best_trajectory is not (T, d)")
    except (KeyError, TypeError, ValueError, OverflowError) as exc:
        raise CheckpointError(
            f"checkpoint {path} holds an unusable run state: {type(exc).__name__}: {exc}"
        ) from None
    return out


def _int(v: Any, name: str) -> int:
    if not isinstance(v, int) or isinstance(v, bool) or not 0 <= v < 2**63:
        raise TypeError(f"{name} must be an integer in [0, 2**63), got {v!r:.40}")
    return v


def _run_key() -> str:
    """Tells runs apart in a worker reused across runs."""
    return f"{os.getpid()}-{time.time_ns()}"


class _Run:
    """The runner's state for one run: counters, best so far, history, files."""

    def __init__(
        self, optimizer: BaseOptimizer, config: dict[str, Any], budget: int, out: Path | None
    ) -> None:
        self.opt, self.config, self.budget, self.out = optimizer, config, budget, out
        self.seed: int = config["seed"]
        self.generation = 0
        self.evaluations = 0
        self.best_reward = -math.inf
        self.best_trajectory: np.ndarray | None = None
        self.first_success: int | None = None
        self.history: list[dict[str, Any]] = []
        self.failures: list[CandidateFailure] = []
        self.wall_offset = 0.0
        self.optimizer_time = 0.0
        """Seconds spent in ``ask`` and ``tell`` (resumed runs continue the count)."""
        self._t0 = time.perf_counter()

    # -- files ----------------------------------------------------------------------------------
    def restore(self, state: dict[str, Any]) -> list[str]:
        """Load a checkpoint (all of it or nothing); make ``history.jsonl`` hold exactly its
        rows; say what was done. Called under the folder's lock, so the temporary files it
        removes are a dead writer's."""
        assert self.out is not None
        r = _runner_state(state, self.out / rundir.CHECKPOINT_FILE)
        self.opt.load_state_dict(state["optimizer"])
        self.generation = r["generation"]
        self.evaluations = r["evaluations"]
        self.best_reward = r["best_reward"]
        self.best_trajectory = r["best_trajectory"]
        self.first_success = r["first_success"]
        self.history = r["history"]
        self.failures = r["failures"]
        self.wall_offset = r["wall_time"]
        last = self.history[-1] if self.history else {}
        self.optimizer_time = float(last.get("optimizer_time") or 0.0)
        notes = [f"resumed from the checkpoint after generation {self.generation - 1}"]
        for name in rundir.remove_temporaries(self.out):
            notes.append(f"removed {name}, a file write interrupted by the crash")
        path = self.out / rundir.HISTORY_FILE
        rows, torn = read_history(path) if path.is_file() else ([], None)
        if torn is not None:
            notes.append(f"dropped a torn last line of {rundir.HISTORY_FILE}: {torn[:60]!r}")
        k = len(self.history)
        if len(rows) > k:
            notes.append(
                f"dropped {len(rows) - k} row(s) of {rundir.HISTORY_FILE} written after the "
                "checkpoint"
            )
        elif len(rows) < k:
            notes.append(f"restored {k - len(rows)} missing row(s) of {rundir.HISTORY_FILE}")
        rundir.write_history(self.out, self.history)
        if self.best_trajectory is not None:
            rundir.save_best(self.out, self.best_trajectory)
        return notes

    def _checkpoint(self) -> None:
        assert self.out is not None
        runner = {
            "seed": self.seed,
            "generation": self.generation,
            "evaluations": self.evaluations,
            "best_reward": self.best_reward,
            "best_trajectory": self.best_trajectory,
            "first_success": self.first_success,
            "history": self.history,
            "failures": [list(f) for f in self.failures],
            "wall_time": self._elapsed(),
        }
        state = {"config": self.config, "runner": runner, "optimizer": self.opt.state_dict()}
        rundir.save_checkpoint(self.out, state)

    def _elapsed(self) -> float:
        return self.wall_offset + time.perf_counter() - self._t0

    # -- the loop -------------------------------------------------------------------------------
    def start_info(self, notes: list[str]) -> RunStart:
        return RunStart(
            self.config, self.budget, self.evaluations, self.generation, list(self.history), notes
        )

    def loop(self, evaluate: Evaluator, cbs: list[Any], reset_seed: ResetSeed) -> dict[str, Any]:
        population = getattr(self.opt.config, "population_size", None)
        while True:
            if self.evaluations >= self.budget:
                return {"budget": self.budget}
            fired = self.opt.stop()
            if fired:
                return dict(fired)
            remaining = self.budget - self.evaluations
            n = remaining if population is None else min(int(population), remaining)
            start = time.perf_counter()
            candidates = self.opt.ask(n)
            self.optimizer_time += time.perf_counter() - start
            if not candidates:  # the optimizer's own max_evaluations, counting pending ones
                return dict(self.opt.stop()) or {"max_evaluations": self.opt.config.max_evaluations}
            seeds = [
                self.seed if reset_seed == "run" else candidate_seed(self.seed, c.id)
                for c in candidates
            ]
            outcomes = evaluate(candidates, seeds)
            event = self._record(candidates, outcomes, cbs)
            if any(r is False for r in _call(cbs, "on_generation", event)):
                return {"callback": True}

    def _record(
        self, candidates: list[Candidate], outcomes: list[Outcome], cbs: list[Any]
    ) -> GenerationEvent:
        failed = np.array([o.error is not None for o in outcomes], dtype=bool)
        rewards = np.array([o.reward for o in outcomes], dtype=np.float64)
        infos = [o.info if o.error is None else {"error": o.error} for o in outcomes]
        start = time.perf_counter()
        self.opt.tell(candidates, rewards, infos, failed=failed)
        self.optimizer_time += time.perf_counter() - start
        failures = [
            CandidateFailure(self.generation, c.id, str(o.error))
            for c, o in zip(candidates, outcomes, strict=True)
            if o.error is not None
        ]
        self.failures += failures
        for c, o in zip(candidates, outcomes, strict=True):
            self.evaluations += 1
            if o.error is None and o.reward > self.best_reward:
                self.best_reward = o.reward
                self.best_trajectory = np.array(c.trajectory, dtype=np.float64)
            if o.success and self.first_success is None:
                self.first_success = self.evaluations
        ok = rewards[~failed]
        origin = candidates[int(np.flatnonzero(~failed)[ok.argmax()])].origin if ok.size else None
        step = self.opt.current_step_size()
        row: dict[str, Any] = {
            "generation": self.generation,
            "evaluations": self.evaluations,
            "best_reward": rundir.finite_or_none(self.best_reward),
            "mean_reward": float(ok.mean()) if ok.size else None,
            "success_rate": float(np.mean([o.success for o in outcomes])),
            "wall_time": round(self._elapsed(), 4),
            "optimizer_time": round(self.optimizer_time, 4),
            "generation_best": float(ok.max()) if ok.size else None,
            "best_origin": origin,
            "first_success": self.first_success,
            "failed": int(failed.sum()),
            "failed_ids": [f.candidate_id for f in failures],
            "step_size": None if step is None else rundir.finite_or_none(step),
            "fidelity": None,
        }
        for columns in _call(cbs, "history_columns", self.opt):
            row.update(columns or {})
        self.history.append(row)
        if self.out is not None:
            # Order matters for resume: the row first, the checkpoint last (a row past the
            # checkpoint is dropped and recomputed on resume, identically).
            rundir.append_history(self.out, row)
            if self.best_trajectory is not None:
                rundir.save_best(self.out, self.best_trajectory)
            rundir.save_population(
                self.out,
                self.generation,
                candidates,
                rewards,
                [o.info for o in outcomes],
                failed,
                np.array([o.success for o in outcomes], dtype=bool),
            )
        self.generation += 1
        if self.out is not None:
            self._checkpoint()
        return GenerationEvent(
            row, list(candidates), rewards, infos, failed, failures, self.budget, self.opt
        )

    def result(self, stop: dict[str, Any], notes: list[str], resumed: bool) -> RunResult:
        return RunResult(
            algorithm=self.opt.algorithm,
            env_id=self.config["env"]["id"],
            seed=self.seed,
            budget=self.budget,
            evaluations=self.evaluations,
            generations=self.generation,
            best_reward=self.best_reward,
            best_trajectory=None if self.best_trajectory is None else self.best_trajectory.copy(),
            first_success=self.first_success,
            history=list(self.history),
            failures=list(self.failures),
            stop=stop,
            out=self.out,
            resumed=resumed,
            notes=notes,
            wall_time=self._elapsed(),
        )
