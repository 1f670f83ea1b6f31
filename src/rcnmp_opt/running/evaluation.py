"""Evaluating a generation of candidates for :mod:`rcnmp_opt.running.runner` (private).

In the main process (through the environment's batched ``score`` when it has one, else one
``reset`` + ``step`` per candidate), in a :class:`RolloutPool` of worker processes, through a
caller's ``concurrent.futures`` executor whose workers build their environment once, or through
a :class:`PopulationBackend` (the Ray actors of :mod:`rcnmp_opt.running.ray_backend`).

A rollout fault is a failed outcome of that rollout, never an exception, and the same on every
backend: a rollout that raises (``SystemExit`` included: ``sys.exit`` inside ``step``), one that
gives a NaN, infinite or larger than ``MAX_ABS_REWARD`` (1e100) reward, one whose worker process
dies (twice: a worker that dies is replaced and the candidate tried once more, so that a
spurious death costs nothing), and one that runs past the rollout timeout (its worker is killed
and replaced). ``KeyboardInterrupt`` is never caught.

Timeouts. With ``rollout_timeout`` the rollouts run in worker processes, one worker when
``workers`` is 1: a Python process cannot interrupt its own call into a simulator (a C call that
hangs holds it for good), so a rollout that must be stoppable runs where it can be killed.
A caller's executor cannot kill its workers, so it takes no timeout.

Worker processes (:class:`RolloutPool`) ignore SIGINT (Ctrl-C is the parent's to handle: the
parent's ``KeyboardInterrupt`` closes the pool, killing busy workers at once) and die with the
parent however it ends: each watches a pipe that only the parent holds open, and on Linux has the
kernel kill it when the process that forked it (the forkserver) dies. The forkserver and
multiprocessing's resource tracker exit by themselves once the workers are gone.
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import math
import multiprocessing
import multiprocessing.connection
import os
import signal
import sys
import threading
import time
import weakref
from collections import deque
from collections.abc import Sequence
from concurrent.futures import BrokenExecutor, Executor, Future
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np

from rcnmp_opt.core.optimizer import MAX_ABS_REWARD, Candidate
from rcnmp_opt.core.rollout import rollout

__all__ = [
    "EnvSpec",
    "EvaluationError",
    "Evaluator",
    "Outcome",
    "PopulationBackend",
    "RolloutPool",
    "WorkerCrashError",
    "candidate_seed",
    "check_rollout_timeout",
    "die_with_parent",
    "evaluate_one",
    "make_env",
    "process_context",
]


class EvaluationError(RuntimeError):
    """Evaluation could not go on (not a failing rollout, which is told ``failed=True``)."""


class WorkerCrashError(EvaluationError):
    """A worker process of a caller's executor died; names the candidates it took with it."""

    def __init__(self, message: str, candidate_ids: Sequence[int]) -> None:
        super().__init__(message)
        self.candidate_ids = list(candidate_ids)


class Outcome(NamedTuple):
    """One rollout's result (``error`` set when it failed)."""

    reward: float
    success: bool
    info: dict[str, Any]
    error: str | None
    setup_failed: bool = False  # the worker could not build its environment


@dataclass(frozen=True)
class EnvSpec:
    """How a worker builds its environment: ``gym.make(make, **kwargs)`` where ``make`` is an id
    or the ``EnvSpec`` of an environment object; ``key`` tells runs apart in a reused worker."""

    key: str
    make: Any
    kwargs: dict[str, Any]


@runtime_checkable
class PopulationBackend(Protocol):
    """Evaluates a generation somewhere else (e.g. a
    :class:`rcnmp_opt.running.ray_backend.RayEvaluator`).

    ``evaluate`` returns one :class:`Outcome` per candidate, in candidate order, so that the
    history does not depend on the backend; a rollout that raises or gives NaN/inf, and one whose
    worker dies, come back as failed outcomes (the latter naming the candidate). It raises
    :class:`EvaluationError` only when evaluation cannot go on (e.g. no worker can build the
    environment).
    """

    def evaluate(
        self,
        spec: EnvSpec,
        candidate_ids: Sequence[int],
        trajectories: Sequence[np.ndarray],
        seeds: Sequence[int],
    ) -> list[Outcome]:
        """Outcomes of ``trajectories`` (each (T, d)) reset with ``seeds``, in their order."""
        ...

    def close(self) -> None:
        """Release the workers (idempotent)."""
        ...


_local = threading.local()  # per thread (thread pools) and per process (process pools)


def process_context(preload: Sequence[str] = ()) -> multiprocessing.context.BaseContext:
    """The one way this package starts worker processes (rollout pools and sweeps): forkserver
    where available, as stable-baselines3 does (a forked copy of a process running torch
    threads is not safe), else spawn. Workers fork from a server that has imported the light
    part of the package once (rollouts, environments: no torch), and the modules ``preload``
    (an environment's own, so that every worker need not import it again). The preload takes
    effect when the server starts: the first time this process makes a pool."""
    methods = multiprocessing.get_all_start_methods()
    ctx = multiprocessing.get_context("forkserver" if "forkserver" in methods else "spawn")
    if ctx.get_start_method() == "forkserver":
        ctx.set_forkserver_preload(["rcnmp_opt", "rcnmp_opt.running.evaluation", *preload])
    return ctx


def _entry_module(spec: EnvSpec) -> list[str]:
    """The module of the environment's entry point, when it is a string, else none."""
    try:
        entry = gym.spec(spec.make).entry_point if isinstance(spec.make, str) else spec.make
        entry = getattr(entry, "entry_point", entry)
    except Exception:  # an id of a module not imported yet: the worker will import it
        return []
    return [entry.split(":")[0]] if isinstance(entry, str) and ":" in entry else []


def make_env(spec: EnvSpec) -> Any:
    """A fresh environment built from ``spec`` (in a worker: registers the ``rcnmp/...`` ids)."""
    import rcnmp_opt  # noqa: F401  (registers the rcnmp/... ids in a fresh worker)

    return gym.make(spec.make, **spec.kwargs)


def _worker_env(spec: EnvSpec) -> Any:
    cached = getattr(_local, "env", None)
    if cached is not None and cached[0] == spec.key:
        return cached[1]
    if cached is not None:
        with contextlib.suppress(Exception):
            cached[1].close()
    env = make_env(spec)
    _local.env = (spec.key, env)
    return env


def _worker_init(spec: EnvSpec) -> None:
    """Process-pool initializer: build the worker's environment once. A failure is reported by
    the first evaluation (an initializer that raises would only break the pool)."""
    with contextlib.suppress(Exception):
        _worker_env(spec)


def _worker_evaluate(spec: EnvSpec, trajectory: np.ndarray, reset_seed: int) -> Outcome:
    try:
        env = _worker_env(spec)
    except Exception as exc:
        return Outcome(math.nan, False, {}, f"{type(exc).__name__}: {exc}", setup_failed=True)
    return evaluate_one(env, trajectory, reset_seed)


def evaluate_one(env: Any, trajectory: np.ndarray, reset_seed: int) -> Outcome:
    """One rollout of ``trajectory`` (T, d) on ``env`` reset with ``reset_seed``; a rollout that
    raises (``SystemExit`` included) or gives a reward that is not finite or lies beyond
    ``MAX_ABS_REWARD`` comes back failed (``error`` set), never raised."""
    try:
        r = rollout(env, trajectory, seed=reset_seed)
    except (Exception, SystemExit) as exc:  # a failing rollout is told failed, not raised
        return Outcome(math.nan, False, {}, _describe(exc))
    error = reward_error(r.reward)
    if error is not None:
        return Outcome(math.nan, False, r.info, error)
    return Outcome(r.reward, r.success, r.info, None)


def reward_error(reward: float) -> str | None:
    """Why ``reward`` fails its rollout (not finite, or beyond ``MAX_ABS_REWARD``), or None."""
    if not math.isfinite(reward):
        return f"non-finite reward {reward}"
    if abs(reward) > MAX_ABS_REWARD:
        return (
            f"reward {reward:g} beyond +-{MAX_ABS_REWARD:g} (MAX_ABS_REWARD): rescale the task's "
            "reward"
        )
    return None


def _describe(exc: BaseException) -> str:
    if isinstance(exc, SystemExit):
        return f"SystemExit: the rollout called sys.exit({exc.code!r})"
    return f"{type(exc).__name__}: {exc}"


def _item(value: Any) -> Any:
    return value.item() if isinstance(value, np.ndarray) and value.ndim == 0 else value


def _evaluate_batched(env: Any, trajs: np.ndarray, reset_seed: int) -> list[Outcome] | None:
    """All candidates through the environment's ``score``; None when it raised (the caller then
    evaluates one by one, to tell which candidate failed)."""
    try:
        env.reset(seed=reset_seed)
        rewards, infos = env.unwrapped.score(trajs)
    except (Exception, SystemExit):
        return None
    out = []
    for i, r in enumerate(np.asarray(rewards, dtype=np.float64)):
        info = {k: _item(np.asarray(v)[i]) for k, v in infos.items()}
        error = reward_error(float(r))
        if error is None:
            out.append(Outcome(float(r), bool(info.get("success", False)), info, None))
        else:
            out.append(Outcome(math.nan, False, info, error))
    return out


def check_rollout_timeout(value: Any) -> float | None:
    """``value`` as a timeout in seconds (a positive finite number), or None."""
    if value is None:
        return None
    if (
        not isinstance(value, (int, float, np.integer, np.floating))
        or isinstance(value, (bool, np.bool_))
        or not math.isfinite(value)
        or value <= 0
    ):
        raise ValueError(f"rollout_timeout must be a positive number of seconds, got {value!r}")
    return float(value)


# ---------------------------------------------------------------------------------- the pool

_PR_SET_PDEATHSIG = 1


def die_with_parent() -> None:
    """Linux: have the kernel SIGKILL this process when the one that forked it dies."""
    if not sys.platform.startswith("linux"):
        return
    with contextlib.suppress(Exception):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)


def _watch(lifeline: Any) -> None:
    """Exit when the run's process is gone: ``lifeline`` reads a pipe that only it holds open
    for writing, so it becomes readable (at EOF) exactly when that process ends."""

    def watch() -> None:
        with contextlib.suppress(Exception):
            lifeline.poll(None)
        os._exit(1)

    threading.Thread(target=watch, name="rcnmp-lifeline", daemon=True).start()


def _pool_worker(conn: Any, lifeline: Any, spec: EnvSpec) -> None:
    """A :class:`RolloutPool` worker: build the environment, then evaluate what the pipe brings
    (``(index, trajectory, seed)``; None to stop), sending back ``(index, Outcome)``."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    die_with_parent()
    _watch(lifeline)
    env, error = None, None
    try:
        env = make_env(spec)
    except (Exception, SystemExit) as exc:
        error = _describe(exc)
    conn.send(("ready", error))
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            break
        if task is None:
            break
        index, trajectory, seed = task
        outcome = evaluate_one(env, trajectory, seed)
        try:
            conn.send((index, outcome))
        except Exception as exc:  # an info that does not pickle
            failed = Outcome(math.nan, False, {}, f"its outcome could not be sent back: {exc}")
            conn.send((index, failed))
    if env is not None:
        with contextlib.suppress(Exception):
            env.close()


class _Worker:
    """One worker process of a :class:`RolloutPool` and the rollouts sent to it, in order."""

    def __init__(self, ctx: Any, spec: EnvSpec, lifeline: Any) -> None:
        self.conn, child = ctx.Pipe(duplex=True)
        self.process = ctx.Process(
            target=_pool_worker, args=(child, lifeline, spec), name="rcnmp-rollout-worker"
        )
        self.process.start()
        child.close()
        self.started = time.monotonic()
        self.ready = False
        self.assigned: deque[int] = deque()  # indices sent, the first one running
        self.since = self.started  # when the first assigned rollout started (as seen here)

    def kill(self) -> None:
        with contextlib.suppress(Exception):
            self.process.kill()
        with contextlib.suppress(Exception):
            self.process.join(5.0)
        with contextlib.suppress(Exception):
            self.conn.close()


_POOLS: weakref.WeakSet[RolloutPool] = weakref.WeakSet()


@atexit.register
def _close_pools() -> None:  # before multiprocessing joins its children at exit
    for pool in list(_POOLS):
        pool.close()


class RolloutPool:
    """Worker processes, each building the environment of ``spec`` once, evaluating rollouts
    one at a time (``depth`` queued per worker) with an optional per-rollout timeout.

    The worker running a rollout, and when it started, are known exactly, so a rollout past
    ``rollout_timeout`` (s) is failed and its worker killed and replaced, and a worker that dies
    names its candidate (tried once more in a fresh worker first). Started from
    :func:`process_context` with the environment's module preloaded.
    """

    START_TIMEOUT = 120.0
    """Seconds a worker may take to start and build its environment."""

    def __init__(
        self,
        spec: EnvSpec,
        workers: int,
        *,
        rollout_timeout: float | None = None,
        depth: int = 2,
    ) -> None:
        self.spec, self.n_workers = spec, int(workers)
        self.rollout_timeout = check_rollout_timeout(rollout_timeout)
        self.depth = 1 if self.rollout_timeout is not None else int(depth)
        self._ctx = process_context(_entry_module(spec))
        self._lifeline_r, self._lifeline_w = self._ctx.Pipe(duplex=False)
        self._workers: list[_Worker] = []
        self._starter: threading.Thread | None = None
        self._start_error: BaseException | None = None
        self._closed = False
        _POOLS.add(self)

    def start(self, *, background: bool = False) -> None:
        """Start the workers now (they build their environments in the background).

        Args:
            background: return at once and start them from a thread: the first start of a
                forkserver imports the preloaded modules before it forks, which the caller
                then spends on its own work instead of waiting (``evaluate`` and ``close``
                wait for the thread; an error starting them is raised by ``evaluate``).
        """
        if background:
            if self._starter is None and len(self._workers) < self.n_workers:
                self._starter = threading.Thread(
                    target=self._start_in_thread, name="rcnmp-pool-start", daemon=True
                )
                self._starter.start()
            return
        self._join_starter()
        while len(self._workers) < self.n_workers:
            self._workers.append(_Worker(self._ctx, self.spec, self._lifeline_r))

    def _start_in_thread(self) -> None:
        try:
            while len(self._workers) < self.n_workers and not self._closed:
                self._workers.append(_Worker(self._ctx, self.spec, self._lifeline_r))
        except BaseException as exc:  # raised by the next evaluate, in the caller's thread
            self._start_error = exc

    def _join_starter(self) -> None:
        starter, self._starter = self._starter, None
        if starter is not None:
            starter.join()
        error, self._start_error = self._start_error, None
        if error is not None:
            raise EvaluationError(f"the rollout workers could not be started: {error}") from error

    def close(self) -> None:
        """Stop the workers: idle ones are asked to exit, busy ones killed (idempotent)."""
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(EvaluationError):  # closing: an error starting them is moot
            self._join_starter()
        workers, self._workers = self._workers, []
        for w in workers:
            if w.assigned or not w.ready:
                w.kill()
            else:
                with contextlib.suppress(Exception):
                    w.conn.send(None)
        for w in workers:
            w.process.join(2.0)
            if w.process.is_alive():
                w.kill()
            with contextlib.suppress(Exception):
                w.conn.close()
        for conn in (self._lifeline_w, self._lifeline_r):
            with contextlib.suppress(Exception):
                conn.close()

    def _replace(self, w: _Worker) -> None:
        w.kill()
        self._workers[self._workers.index(w)] = _Worker(self._ctx, self.spec, self._lifeline_r)

    def evaluate(
        self,
        candidate_ids: Sequence[int],
        trajectories: Sequence[np.ndarray],
        seeds: Sequence[int],
    ) -> list[Outcome]:
        """Outcomes of ``trajectories`` (each (T, d)) reset with ``seeds``, in their order.

        Raises:
            EvaluationError: a worker cannot build the environment, or does not start.
        """
        if self._closed:
            raise EvaluationError("the rollout pool is closed")
        self.start()
        n = len(trajectories)
        results: list[Outcome | None] = [None] * n
        todo: deque[int] = deque(range(n))
        deaths: dict[int, int] = {}
        timeout = self.rollout_timeout
        while True:
            now = time.monotonic()
            for w in self._workers:
                while todo and len(w.assigned) < self.depth:
                    i = todo.popleft()
                    if not w.assigned:
                        w.since = now
                    w.assigned.append(i)
                    with contextlib.suppress(OSError):  # a dead worker: seen below
                        w.conn.send((i, trajectories[i], int(seeds[i])))
            busy = [w for w in self._workers if w.assigned]
            if not busy:
                break
            deadlines = [self._deadline(w) for w in busy]
            limit = [d for d in deadlines if d is not None]
            wait = None if not limit else max(0.0, min(limit) - time.monotonic())
            multiprocessing.connection.wait(
                [w.conn for w in busy] + [w.process.sentinel for w in busy], wait
            )
            now = time.monotonic()
            for w in busy:
                dead = self._drain(w, results, now)
                if dead:
                    if not w.ready:
                        raise EvaluationError(
                            f"a worker process died (exit code {w.process.exitcode}) while "
                            f"building the environment {self.spec.make!r}"
                        )
                    i = w.assigned.popleft()
                    deaths[i] = deaths.get(i, 0) + 1
                    if deaths[i] >= 2:
                        results[i] = Outcome(
                            math.nan,
                            False,
                            {},
                            f"the worker process died while evaluating candidate "
                            f"{candidate_ids[i]} (exit code {w.process.exitcode})",
                        )
                    else:
                        w.assigned.appendleft(i)  # once more, in a fresh worker
                    todo.extendleft(reversed(w.assigned))
                    w.assigned.clear()
                    self._replace(w)
                elif w.assigned and now >= (self._deadline(w) or math.inf):
                    if not w.ready:
                        raise EvaluationError(
                            f"a worker process did not start and build the environment "
                            f"{self.spec.make!r} within {self.START_TIMEOUT:g} s"
                        )
                    i = w.assigned.popleft()
                    results[i] = Outcome(
                        math.nan,
                        False,
                        {},
                        f"the rollout of candidate {candidate_ids[i]} ran past the rollout "
                        f"timeout of {timeout:g} s; its worker process was killed and replaced",
                    )
                    todo.extendleft(reversed(w.assigned))
                    w.assigned.clear()
                    self._replace(w)
        return [r for r in results if r is not None]

    def _deadline(self, w: _Worker) -> float | None:
        if not w.ready:
            return w.started + self.START_TIMEOUT + (self.rollout_timeout or 0.0)
        if self.rollout_timeout is None:
            return None
        return w.since + self.rollout_timeout

    def _drain(self, w: _Worker, results: list[Outcome | None], now: float) -> bool:
        """Read what ``w`` sent; True when it is dead (its pipe at EOF, or it exited)."""
        try:
            while w.conn.poll():
                tag, value = w.conn.recv()
                if tag == "ready":
                    if value is not None:  # not a failing rollout: every one would fail so
                        raise EvaluationError(f"a worker could not build the environment: {value}")
                    w.ready, w.since = True, now
                elif w.assigned and tag == w.assigned[0]:
                    w.assigned.popleft()
                    results[tag] = value
                    w.since = now
        except (EOFError, OSError):
            return True
        return not w.process.is_alive() and bool(w.assigned)


class Evaluator:
    """Evaluates a generation: batched ``score``, one by one, in a :class:`RolloutPool` of
    ``workers`` processes (also for ``workers == 1`` when a ``rollout_timeout`` is set), through a
    caller's executor, or through a :class:`PopulationBackend` (closed with the evaluator when
    ``owns_backend``)."""

    def __init__(
        self,
        env: Any,
        spec: EnvSpec | None,
        executor: Executor | None,
        workers: int,
        backend: PopulationBackend | None = None,
        owns_backend: bool = False,
        *,
        rollout_timeout: float | None = None,
    ) -> None:
        self.env, self.spec = env, spec
        self.executor, self.workers = executor, workers
        self.backend, self.owns_backend = backend, owns_backend
        self.rollout_timeout = check_rollout_timeout(rollout_timeout)
        if self.rollout_timeout is not None and executor is not None:
            raise ValueError(
                "rollout_timeout cannot stop a rollout in a caller's executor (its workers "
                "cannot be killed): use workers or the Ray backend instead"
            )
        self._pool: RolloutPool | None = None
        self.pooled = (
            executor is None
            and backend is None
            and (workers > 1 or self.rollout_timeout is not None)
        )
        self.batched = (
            executor is None
            and backend is None
            and not self.pooled
            and callable(getattr(getattr(env, "unwrapped", env), "score", None))
        )

    def _rollout_pool(self) -> RolloutPool:
        if self._pool is None:
            assert self.spec is not None
            self._pool = RolloutPool(self.spec, self.workers, rollout_timeout=self.rollout_timeout)
        return self._pool

    def start(self) -> None:
        """Start an owned pool's workers now: they build their environments in the background
        while the caller does other work (the first generation then finds them ready)."""
        if self.pooled:
            self._rollout_pool().start(background=True)

    def close(self) -> None:
        """Release the workers: a pool's busy workers are killed at once (idempotent)."""
        try:
            if self._pool is not None:
                self._pool.close()
                self._pool = None
        finally:
            if self.backend is not None and self.owns_backend:
                self.backend.close()

    def __call__(self, candidates: Sequence[Candidate], seeds: Sequence[int]) -> list[Outcome]:
        trajs = [np.asarray(c.trajectory) for c in candidates]
        if self.backend is not None:
            assert self.spec is not None
            outcomes = self.backend.evaluate(self.spec, [c.id for c in candidates], trajs, seeds)
            if len(outcomes) != len(candidates):
                raise EvaluationError(
                    f"the evaluation backend returned {len(outcomes)} outcomes for "
                    f"{len(candidates)} candidates"
                )
            return outcomes
        if self.pooled:
            return self._rollout_pool().evaluate([c.id for c in candidates], trajs, seeds)
        if self.executor is None:
            if self.batched and len(set(seeds)) == 1:
                out = _evaluate_batched(self.env, np.stack(trajs), seeds[0])
                if out is not None:
                    return out
            return [evaluate_one(self.env, t, s) for t, s in zip(trajs, seeds, strict=True)]
        return self._through(self.executor, candidates, trajs, seeds)

    def _through(
        self,
        executor: Executor,
        candidates: Sequence[Candidate],
        trajs: list[np.ndarray],
        seeds: Sequence[int],
    ) -> list[Outcome]:
        """Through a caller's executor (which we cannot rebuild: a dead worker is an error)."""
        spec = self.spec
        assert spec is not None
        futures: list[Future[Outcome]] = [
            executor.submit(_worker_evaluate, spec, t, s) for t, s in zip(trajs, seeds, strict=True)
        ]
        results: list[Outcome] = []
        broken: list[int] = []
        for i, fut in enumerate(futures):
            try:
                results.append(fut.result())
            except BrokenExecutor:
                broken.append(i)
            except Exception as exc:
                raise EvaluationError(
                    f"evaluating candidate {candidates[i].id} failed in the executor: "
                    f"{type(exc).__name__}: {exc}"
                ) from exc
        if broken:
            ids = [candidates[i].id for i in broken]
            raise WorkerCrashError(
                f"a worker process died while evaluating candidate(s) "
                f"{', '.join(map(str, ids))} (the executor is broken)",
                ids,
            )
        setup = next((r for r in results if r.setup_failed), None)
        if setup is not None:  # not a failing rollout: every candidate would fail the same way
            raise EvaluationError(f"a worker could not build the environment: {setup.error}")
        return results


def candidate_seed(run_seed: int, candidate_id: int) -> int:
    """The ``reset`` seed of a candidate under ``reset_seed="candidate"`` (a 32-bit int)."""
    return int(np.random.SeedSequence([int(run_seed), int(candidate_id)]).generate_state(1)[0])
