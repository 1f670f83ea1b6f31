"""Drive any optimizer on any episodic environment for a rollout budget, with results on disk.

:func:`optimize` runs the ask/tell loop of DESIGN section 6: ask a generation, evaluate every
candidate (one ``reset`` + one ``step`` each, in the main process, through the environment's
batched ``score`` when it has one, in parallel through a ``concurrent.futures`` executor or a
process pool, or on Ray actors with ``backend="ray"``), tell the rewards, record one history
row. With ``out`` it writes a run folder::

    out/
      config.json       algorithm, every optimizer setting, env id + kwargs, version, seed, budget
      history.jsonl     one JSON row per generation (see HISTORY_FIELDS), appended whole + fsync
      best.npy          the best reference trajectory so far, (T, d) float64 (atomic)
      population.npz    the last generation: trajectories, executed paths, rewards (atomic)
      checkpoint.pt     optimizer + runner state after the last generation (atomic)

and ``resume=True`` continues a killed run from its checkpoint so that the final history
(``wall_time`` aside) and ``best.npy`` equal those of an uninterrupted run.

Every rollout of a run resets the environment with the same seed (``reset_seed="run"``, the
default): the task an optimizer optimizes must stay fixed, and ViaPoints draws its via points at
``reset``. ``reset_seed="candidate"`` instead derives a seed from the run seed and the candidate
id (each candidate a fresh draw of a stochastic task, such as UR10 placement noise); both are
deterministic, so history never depends on the number of workers.

The library never prints: progress goes to callbacks (see :class:`Callback`).
"""

from __future__ import annotations

import io
import json
import math
import os
import time
from collections.abc import Iterable, Mapping, Sequence
from concurrent.futures import Executor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, NamedTuple, Protocol

import gymnasium as gym
import numpy as np

from rcnmp_opt.core import checkpoint
from rcnmp_opt.core.optimizer import BaseOptimizer, Candidate
from rcnmp_opt.rcnmp.diagnostics import conditional_fidelity
from rcnmp_opt.rcnmp.optimizer import RCNMPOptimizer
from rcnmp_opt.running.evaluation import (
    EnvSpec,
    EvaluationError,
    Evaluator,
    Outcome,
    PopulationBackend,
    WorkerCrashError,
    candidate_seed,
)

__all__ = [
    "BEST_FILE",
    "CHECKPOINT_FILE",
    "CONFIG_FILE",
    "HISTORY_FIELDS",
    "HISTORY_FILE",
    "POPULATION_FILE",
    "RUN_FORMAT",
    "Callback",
    "CandidateFailure",
    "EvaluationError",
    "GenerationEvent",
    "PopulationBackend",
    "RunResult",
    "RunStart",
    "WorkerCrashError",
    "candidate_seed",
    "optimize",
    "read_history",
]

RUN_FORMAT = "rcnmp_opt.run/1"
CONFIG_FILE = "config.json"
HISTORY_FILE = "history.jsonl"
BEST_FILE = "best.npy"
POPULATION_FILE = "population.npz"
CHECKPOINT_FILE = "checkpoint.pt"

HISTORY_FIELDS: dict[str, str] = {
    "generation": "runner generation, 0-based",
    "evaluations": "rollouts told so far (cumulative, this run)",
    "best_reward": "best reward so far (null while every rollout failed)",
    "mean_reward": "mean reward of this generation's rollouts that did not fail (or null)",
    "success_rate": "share of this generation's rollouts with info['success'] (failed: 0)",
    "wall_time": "seconds since the run started (resumed runs continue the count)",
    "generation_best": "best reward of this generation (or null)",
    "first_success": "rollouts told when the first success was told (null before)",
    "failed": "rollouts of this generation that raised or gave a non-finite reward",
    "failed_ids": "candidate ids of those rollouts",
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
    """

    row: dict[str, Any]
    candidates: list[Candidate]
    rewards: np.ndarray
    infos: list[dict[str, Any]]
    failed: np.ndarray
    failures: list[CandidateFailure]
    budget: int
    optimizer: BaseOptimizer


class Callback(Protocol):
    """Receives a run's progress. Every method is optional; a plain callable is treated as
    ``on_generation``. ``on_generation`` returning ``False`` (not None) stops the run after that
    generation (its files are written)."""

    def on_start(self, run: RunStart) -> None: ...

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


# ---------------------------------------------------------------------------------- files


def _json_value(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _jsonable(x: Any) -> Any:
    """``x`` as plain JSON values (tuples as lists, numpy scalars as numbers, others by repr)."""
    return json.loads(json.dumps(x, default=lambda o: o.item() if hasattr(o, "item") else repr(o)))


def _append_line(path: Path, row: dict[str, Any]) -> None:
    line = (json.dumps(row) + "\n").encode()
    with open(path, "ab") as f:  # one write of a whole line, then fsync
        f.write(line)
        f.flush()
        os.fsync(f.fileno())


def read_history(path: str | os.PathLike[str]) -> tuple[list[dict[str, Any]], str | None]:
    """The rows of a ``history.jsonl`` and its torn last line, if any (None otherwise).

    A line is torn when the file does not end with its newline (a run killed mid-write). A bad
    line before the last raises ``ValueError``.
    """
    data = Path(path).read_bytes()
    lines = data.split(b"\n")
    torn = lines.pop().decode(errors="replace") or None  # b"" after a final newline
    rows = []
    for k, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: line {k + 1} is not valid JSON ({exc})") from None
    return rows, torn


def _save_array(path: Path, array: np.ndarray) -> None:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    checkpoint.atomic_write_bytes(path, buf.getvalue())


def _scalar_infos(outcomes: Sequence[Outcome]) -> dict[str, np.ndarray]:
    """``info_<key>`` arrays (N,) of the info entries that are numbers or bools in every rollout
    that did not fail (failed rollouts: NaN, or False for bools)."""
    ok = [o.info for o in outcomes if o.error is None]
    out: dict[str, np.ndarray] = {}
    for key in ok[0] if ok else ():
        values = [i.get(key) for i in ok]
        if all(isinstance(v, (bool, np.bool_)) for v in values):
            out[f"info_{key}"] = np.array(
                [o.error is None and bool(o.info.get(key)) for o in outcomes], dtype=bool
            )
        elif all(isinstance(v, (int, float, np.integer, np.floating)) for v in values):
            out[f"info_{key}"] = np.array(
                [float(o.info[key]) if o.error is None else np.nan for o in outcomes]
            )
    return out


def _save_population(
    path: Path,
    generation: int,
    candidates: Sequence[Candidate],
    outcomes: Sequence[Outcome],
) -> None:
    trajs = np.stack([np.asarray(c.trajectory) for c in candidates])
    executed = np.full(trajs.shape, np.nan)
    for i, o in enumerate(outcomes):
        e = o.info.get("executed")
        if e is not None and np.shape(e) == trajs.shape[1:]:
            executed[i] = e
    arrays: dict[str, Any] = dict(
        _scalar_infos(outcomes),
        generation=np.int64(generation),
        ids=np.array([c.id for c in candidates], dtype=np.int64),
        origins=np.array([c.origin for c in candidates], dtype=str),
        trajectories=trajs,
        executed=executed,
        rewards=np.array([o.reward for o in outcomes], dtype=np.float64),
        success=np.array([o.success for o in outcomes], dtype=bool),
        failed=np.array([o.error is not None for o in outcomes], dtype=bool),
    )
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    checkpoint.atomic_write_bytes(path, buf.getvalue())


# ---------------------------------------------------------------------------------- the loop


def _fidelity(opt: Any) -> list[dict[str, Any]] | None:
    """The conditional-fidelity row of an RC-NMP optimizer with a trained model, else None.
    Measured with a private generator: logging it never changes the run."""
    if not isinstance(opt, RCNMPOptimizer) or not opt.is_trained:
        return None
    rows = conditional_fidelity(opt)
    return [{k: v for k, v in r.items() if k != "generation"} for r in rows]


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
        if not (callable(cb) or hasattr(cb, "on_generation") or hasattr(cb, "on_start")):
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
            raise ValueError(
                f"cannot resume {where}: its {key} is {old.get(key)!r}, this run's is "
                f"{new.get(key)!r}"
            )
    a, b = old.get("settings", {}), new.get("settings", {})
    differ = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    if differ:
        k = differ[0]
        raise ValueError(
            f"cannot resume {where}: setting {k!r} is {a.get(k)!r} there, {b.get(k)!r} here"
            + (f" (also differ: {', '.join(differ[1:])})" if differ[1:] else "")
        )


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
    reset_seed: ResetSeed = "run",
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
            refused unless ``resume``.
        executor: evaluate candidates through this ``concurrent.futures.Executor`` (it builds an
            environment per worker thread or process from the env's id and kwargs).
        workers: with ``backend="process"`` and no executor, N > 1 evaluates through a process
            pool of N workers, each building its environment once (None: 1, in this process).
            With ``backend="ray"``, the number of Ray actors (None: one per free CPU of the
            cluster). Results keep candidate order: history depends on neither N nor backend.
        backend: ``"process"`` (this process, a process pool or ``executor``), ``"ray"`` (a
            :class:`~rcnmp_opt.running.ray_backend.RayEvaluator` of ``workers`` actors for this run,
            joining the connected Ray or starting a local one; needs the ``ray`` extra), or a
            :class:`PopulationBackend` object such as a ``RayEvaluator`` you made (reused
            across runs; you close it). ``backend="ray"`` builds each actor's environment from
            the id, as ``workers`` does.
        resume: continue the run in ``out`` from its checkpoint (a fresh run if it has none);
            without ``settings``, the run's own; with them, they must match.
        env_kwargs: keyword arguments of ``gym.make`` (with an id only).
        settings: config overrides when ``optimizer`` is a name.
        reset_seed: ``"run"`` (every rollout resets with the run seed: one fixed task) or
            ``"candidate"`` (a seed per candidate from :func:`candidate_seed`).

    Returns:
        a :class:`RunResult`; rollouts that raised or gave NaN/inf are told ``failed=True`` and
        listed in ``failures``.

    Raises:
        FileExistsError: ``out`` holds a run and ``resume`` is False.
        ValueError: bad arguments, or ``resume`` with another algorithm, env or seed.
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
    if workers is not None and (
        not isinstance(workers, (int, np.integer)) or isinstance(workers, bool) or workers < 1
    ):
        raise ValueError(f"workers must be a positive integer or None, got {workers!r}")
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
    else:
        raise TypeError(f"backend must be 'process', 'ray' or a PopulationBackend, got {backend!r}")
    if executor is not None and (backend != "process" or (workers or 1) > 1):
        raise ValueError("pass either an executor, workers > 1 or a backend other than 'process'")
    if reset_seed not in ("run", "candidate"):
        raise ValueError(f"reset_seed must be 'run' or 'candidate', got {reset_seed!r}")
    owns_remote = backend == "ray"
    if owns_remote:  # before any file is written: ImportError without the extra
        from rcnmp_opt.running.ray_backend import RayEvaluator

        remote = RayEvaluator(num_actors=workers)  # starts nothing until the first generation
    if settings and not isinstance(optimizer, str):
        raise ValueError("settings apply when the optimizer is given by name")
    cbs = _callbacks(callbacks)
    out_dir = None if out is None else Path(out)
    ckpt_state = None
    if out_dir is not None:
        if resume and (out_dir / CHECKPOINT_FILE).is_file():
            ckpt_state = checkpoint.load(out_dir / CHECKPOINT_FILE)
            if not isinstance(ckpt_state, dict) or ckpt_state.get("format") != RUN_FORMAT:
                raise checkpoint.CheckpointError(
                    f"{out_dir / CHECKPOINT_FILE} is not a run checkpoint ({RUN_FORMAT})"
                )
        elif not resume and any(
            (out_dir / f).exists() for f in (HISTORY_FILE, CHECKPOINT_FILE, CONFIG_FILE)
        ):
            raise FileExistsError(
                f"{out_dir} already holds a run; resume it (resume=True, or --resume) or "
                "choose another folder"
            )

    env_obj, env_id, kwargs, owns_env = _resolve_env(env, env_kwargs)
    evaluator: Evaluator | None = None
    try:
        if seed is None and ckpt_state is not None:
            seed = int(ckpt_state["runner"]["seed"])
        if seed is None and isinstance(optimizer, BaseOptimizer) and optimizer.seed is not None:
            seed = int(optimizer.seed)
        if seed is None:
            seed = _draw_seed()
        seed = int(seed)
        if isinstance(optimizer, str):
            from rcnmp_opt.algorithms import make_optimizer

            if not settings and ckpt_state is not None:  # resume: the run's own settings
                settings = ckpt_state["config"].get("overrides") or {}
            opt = make_optimizer(optimizer, env_obj, seed=seed, settings=settings)
        elif isinstance(optimizer, BaseOptimizer):
            opt = optimizer
        else:
            raise TypeError(
                f"optimizer must be a BaseOptimizer or an algorithm name, got {optimizer!r}"
            )
        config = {
            "format": RUN_FORMAT,
            "algorithm": opt.algorithm,
            "settings": _jsonable(opt.config.to_dict()),
            "overrides": _jsonable(dict(settings or {})),
            "env": {"id": env_id, "kwargs": _jsonable(kwargs)},
            "package_version": checkpoint.package_version(),
            "seed": seed,
            "optimizer_seed": opt.seed,
            "budget": int(budget),
            "reset_seed": reset_seed,
        }
        run = _Run(opt, config, int(budget), out_dir)
        notes: list[str] = []
        if ckpt_state is not None:
            assert out_dir is not None
            _check_same_run(ckpt_state["config"], config, out_dir)
            notes = run.restore(ckpt_state)
        elif out_dir is not None:
            run.start_files()
        if out_dir is not None:
            checkpoint.atomic_write_bytes(
                out_dir / CONFIG_FILE, (json.dumps(config, indent=2) + "\n").encode()
            )
        n_workers = 1 if remote is not None else int(workers or 1)
        spec = None
        if executor is not None or n_workers > 1 or remote is not None:
            if env_id is None:
                raise ValueError(
                    "parallel evaluation builds one environment per worker from an id: pass an "
                    "environment id (or one made with gym.make)"
                )
            key = f"{os.getpid()}-{id(run)}-{time.time_ns()}"
            if isinstance(env, str):
                spec = EnvSpec(key, env, kwargs)
            else:  # rebuilt from its spec, entry point included (an id may need a module import)
                spec = EnvSpec(key, env_obj.spec, {})
        evaluator = Evaluator(env_obj, spec, executor, n_workers, remote, owns_remote)
        _call(cbs, "on_start", run.start_info(notes))
        stop = run.loop(evaluator, cbs, reset_seed)
        result = run.result(stop, notes, resumed=ckpt_state is not None)
        _call(cbs, "on_end", result)
        return result
    finally:
        if evaluator is not None:
            evaluator.close()
        if owns_env:
            env_obj.close()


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
        self._t0 = time.perf_counter()

    # -- files ----------------------------------------------------------------------------------
    def start_files(self) -> None:
        assert self.out is not None
        self.out.mkdir(parents=True, exist_ok=True)
        checkpoint.atomic_write_bytes(self.out / HISTORY_FILE, b"")

    def restore(self, state: dict[str, Any]) -> list[str]:
        """Load a checkpoint; make ``history.jsonl`` hold exactly its rows; say what was done."""
        assert self.out is not None
        r = state["runner"]
        self.opt.load_state_dict(state["optimizer"])
        self.generation = int(r["generation"])
        self.evaluations = int(r["evaluations"])
        self.best_reward = float(r["best_reward"])
        best = r["best_trajectory"]
        self.best_trajectory = None if best is None else np.asarray(best, np.float64)
        self.first_success = None if r["first_success"] is None else int(r["first_success"])
        self.history = [dict(row) for row in r["history"]]
        self.failures = [CandidateFailure(int(g), int(c), str(e)) for g, c, e in r["failures"]]
        self.wall_offset = float(r["wall_time"])
        notes = [f"resumed from the checkpoint after generation {self.generation - 1}"]
        for stale in sorted(self.out.glob(".*.tmp")):  # a write the crash interrupted
            stale.unlink()
            notes.append(f"removed {stale.name}, a file write interrupted by the crash")
        path = self.out / HISTORY_FILE
        rows, torn = read_history(path) if path.is_file() else ([], None)
        if torn is not None:
            notes.append(f"dropped a torn last line of {HISTORY_FILE}: {torn[:60]!r}")
        k = len(self.history)
        if len(rows) > k:
            notes.append(
                f"dropped {len(rows) - k} row(s) of {HISTORY_FILE} written after the checkpoint"
            )
        elif len(rows) < k:
            notes.append(f"restored {k - len(rows)} missing row(s) of {HISTORY_FILE}")
        body = b"".join((json.dumps(row) + "\n").encode() for row in self.history)
        checkpoint.atomic_write_bytes(path, body)
        if self.best_trajectory is not None:
            _save_array(self.out / BEST_FILE, self.best_trajectory)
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
        state = {
            "format": RUN_FORMAT,
            "config": self.config,
            "runner": runner,
            "optimizer": self.opt.state_dict(),
        }
        checkpoint.save(state, self.out / CHECKPOINT_FILE)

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
            candidates = self.opt.ask(n)
            seeds = [
                self.seed if reset_seed == "run" else candidate_seed(self.seed, c.id)
                for c in candidates
            ]
            outcomes = evaluate(candidates, seeds)
            event = self._record(candidates, outcomes)
            if any(r is False for r in _call(cbs, "on_generation", event)):
                return {"callback": True}

    def _record(self, candidates: list[Candidate], outcomes: list[Outcome]) -> GenerationEvent:
        failed = np.array([o.error is not None for o in outcomes], dtype=bool)
        rewards = np.array([o.reward for o in outcomes], dtype=np.float64)
        infos = [o.info if o.error is None else {"error": o.error} for o in outcomes]
        self.opt.tell(candidates, rewards, infos, failed=failed)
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
        row = {
            "generation": self.generation,
            "evaluations": self.evaluations,
            "best_reward": _json_value(self.best_reward),
            "mean_reward": float(ok.mean()) if ok.size else None,
            "success_rate": float(np.mean([o.success for o in outcomes])),
            "wall_time": round(self._elapsed(), 4),
            "generation_best": float(ok.max()) if ok.size else None,
            "first_success": self.first_success,
            "failed": int(failed.sum()),
            "failed_ids": [f.candidate_id for f in failures],
            "fidelity": _fidelity(self.opt),
        }
        self.history.append(row)
        if self.out is not None:
            # Order matters for resume: the row first, the checkpoint last (a row past the
            # checkpoint is dropped and recomputed on resume, identically).
            _append_line(self.out / HISTORY_FILE, row)
            if self.best_trajectory is not None:
                _save_array(self.out / BEST_FILE, self.best_trajectory)
            _save_population(self.out / POPULATION_FILE, self.generation, candidates, outcomes)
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
