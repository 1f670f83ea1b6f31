"""Evaluating a generation of candidates for :mod:`rcnmp_opt.running.runner` (private).

In the main process (through the environment's batched ``score`` when it has one, else one
``reset`` + ``step`` per candidate), through a ``concurrent.futures`` executor whose workers
build their environment once, or through a :class:`PopulationBackend` (the Ray actors of
:mod:`rcnmp_opt.running.ray_backend`). A rollout that raises or gives NaN/inf comes back as a failed
outcome, never as an exception; a worker process that dies is retried so that the candidate
that killed it is identified.
"""

from __future__ import annotations

import contextlib
import math
import multiprocessing
import threading
from collections.abc import Sequence
from concurrent.futures import BrokenExecutor, Executor, Future, ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np

from rcnmp_opt.core.optimizer import Candidate
from rcnmp_opt.core.rollout import rollout

__all__ = [
    "EnvSpec",
    "EvaluationError",
    "Evaluator",
    "Outcome",
    "PopulationBackend",
    "WorkerCrashError",
    "candidate_seed",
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


def _ready() -> None:
    """A no-op task: submitting it starts a worker (whose initializer builds the env)."""


def _worker_evaluate(spec: EnvSpec, trajectory: np.ndarray, reset_seed: int) -> Outcome:
    try:
        env = _worker_env(spec)
    except Exception as exc:
        return Outcome(math.nan, False, {}, f"{type(exc).__name__}: {exc}", setup_failed=True)
    return evaluate_one(env, trajectory, reset_seed)


def evaluate_one(env: Any, trajectory: np.ndarray, reset_seed: int) -> Outcome:
    """One rollout of ``trajectory`` (T, d) on ``env`` reset with ``reset_seed``; a rollout that
    raises or gives a non-finite reward comes back failed (``error`` set), never raised."""
    try:
        r = rollout(env, trajectory, seed=reset_seed)
    except Exception as exc:  # a failing rollout is told failed, not raised
        return Outcome(math.nan, False, {}, f"{type(exc).__name__}: {exc}")
    if not math.isfinite(r.reward):
        return Outcome(math.nan, False, r.info, f"non-finite reward {r.reward}")
    return Outcome(r.reward, r.success, r.info, None)


def _item(value: Any) -> Any:
    return value.item() if isinstance(value, np.ndarray) and value.ndim == 0 else value


def _evaluate_batched(env: Any, trajs: np.ndarray, reset_seed: int) -> list[Outcome] | None:
    """All candidates through the environment's ``score``; None when it raised (the caller then
    evaluates one by one, to tell which candidate failed)."""
    try:
        env.reset(seed=reset_seed)
        rewards, infos = env.unwrapped.score(trajs)
    except Exception:
        return None
    out = []
    for i, r in enumerate(np.asarray(rewards, dtype=np.float64)):
        info = {k: _item(np.asarray(v)[i]) for k, v in infos.items()}
        if math.isfinite(r):
            out.append(Outcome(float(r), bool(info.get("success", False)), info, None))
        else:
            out.append(Outcome(math.nan, False, info, f"non-finite reward {r}"))
    return out


class Evaluator:
    """Evaluates a generation: batched ``score``, one by one, through an executor, or through a
    :class:`PopulationBackend` (closed with the evaluator when ``owns_backend``)."""

    def __init__(
        self,
        env: Any,
        spec: EnvSpec | None,
        executor: Executor | None,
        workers: int,
        backend: PopulationBackend | None = None,
        owns_backend: bool = False,
    ) -> None:
        self.env, self.spec = env, spec
        self.executor, self.workers = executor, workers
        self.backend, self.owns_backend = backend, owns_backend
        self._owned: ProcessPoolExecutor | None = None
        self.batched = (
            executor is None
            and backend is None
            and workers == 1
            and callable(getattr(getattr(env, "unwrapped", env), "score", None))
        )

    def _pool(self) -> ProcessPoolExecutor:
        if self._owned is None:
            assert self.spec is not None
            self._owned = ProcessPoolExecutor(
                self.workers,
                mp_context=process_context(_entry_module(self.spec)),
                initializer=_worker_init,
                initargs=(self.spec,),
            )
        return self._owned

    def start(self) -> None:
        """Start an owned pool's workers now: they build their environments in the background
        while the caller does other work (the first generation then finds them ready)."""
        if self.executor is None and self.backend is None and self.workers > 1:
            pool = self._pool()
            for _ in range(self.workers):  # each submit to a busy pool starts another worker
                pool.submit(_ready)

    def _restart(self) -> None:
        if self._owned is not None:
            self._owned.shutdown(wait=True, cancel_futures=True)
            self._owned = None

    def close(self) -> None:
        if self._owned is not None:
            self._owned.shutdown(wait=False, cancel_futures=True)
            self._owned = None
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
        if self.executor is None and self.workers == 1:
            if self.batched and len(set(seeds)) == 1:
                out = _evaluate_batched(self.env, np.stack(trajs), seeds[0])
                if out is not None:
                    return out
            return [evaluate_one(self.env, t, s) for t, s in zip(trajs, seeds, strict=True)]
        executor = self.executor if self.executor is not None else self._pool()
        return self._through(executor, candidates, trajs, seeds)

    def _through(
        self,
        executor: Executor,
        candidates: Sequence[Candidate],
        trajs: list[np.ndarray],
        seeds: Sequence[int],
    ) -> list[Outcome]:
        spec = self.spec
        assert spec is not None
        futures: list[Future[Outcome]] = [
            executor.submit(_worker_evaluate, spec, t, s) for t, s in zip(trajs, seeds, strict=True)
        ]
        results: list[Outcome | None] = [None] * len(futures)
        broken: list[int] = []
        for i, fut in enumerate(futures):
            try:
                results[i] = fut.result()
            except BrokenExecutor:
                broken.append(i)
            except Exception as exc:
                raise EvaluationError(
                    f"evaluating candidate {candidates[i].id} failed in the executor: "
                    f"{type(exc).__name__}: {exc}"
                ) from exc
        if broken:
            ids = [candidates[i].id for i in broken]
            if self._owned is None:  # the caller's executor: we cannot rebuild it
                raise WorkerCrashError(
                    f"a worker process died while evaluating candidate(s) "
                    f"{', '.join(map(str, ids))} (the executor is broken)",
                    ids,
                )
            # Our pool: evaluate the unfinished candidates again, one at a time, in a fresh pool
            # (a new one after each death), so the candidate that kills its worker is
            # identified and told failed, and the others count.
            self._restart()
            for i in broken:
                try:
                    fut = self._pool().submit(_worker_evaluate, spec, trajs[i], seeds[i])
                    results[i] = fut.result()
                except BrokenExecutor:
                    self._restart()
                    results[i] = Outcome(
                        math.nan,
                        False,
                        {},
                        f"the worker process died while evaluating candidate {candidates[i].id}",
                    )
        out = [r for r in results if r is not None]
        setup = next((r for r in out if r.setup_failed), None)
        if setup is not None:  # not a failing rollout: every candidate would fail the same way
            raise EvaluationError(f"a worker could not build the environment: {setup.error}")
        return out


def candidate_seed(run_seed: int, candidate_id: int) -> int:
    """The ``reset`` seed of a candidate under ``reset_seed="candidate"`` (a 32-bit int)."""
    return int(np.random.SeedSequence([int(run_seed), int(candidate_id)]).generate_state(1)[0])
