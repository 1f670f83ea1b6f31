"""Sweeps: many independent runs, each a :class:`Job`, here or on a Ray cluster.

``rcnmp-opt compare`` and every script of ``benchmarks/`` describe their runs as jobs and hand
them to :func:`run_sweep`, which runs each through :func:`rcnmp_opt.optimize` into the job's
run folder, ``parallel`` at a time in worker processes (the package's one start method,
:func:`~rcnmp_opt.running.evaluation.process_context`) or as Ray tasks, and returns one
:class:`JobResult` per job, in job order. A run that raises is reported in its result
(``error``) and the others go on.

What happens to a folder that already holds a run is the sweep's ``existing`` policy:

- ``"refuse"``: raise :class:`FileExistsError` before anything runs;
- ``"resume"``: continue it from its checkpoint (a finished run is left as it is); a run made
  with other settings is an error of that job;
- ``"refresh"``: reuse it when it was made by the same job (algorithm, preset, settings, env,
  seed, budget) and the same package code (a hash of the source that results depend on,
  :func:`code_version`; with ``check_code=False``, the same resolved settings instead,
  :func:`resolved_settings`); resume it when that run is unfinished; delete and rerun it
  otherwise.

Each run folder gets a ``job.json``: the job, the code version, and whether the run finished.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import json
import secrets
import shutil
import tempfile
import traceback
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import BrokenExecutor, Future, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field, replace
from functools import lru_cache
from pathlib import Path
from typing import Any, Literal

from rcnmp_opt.running import rundir

__all__ = [
    "Existing",
    "Job",
    "JobResult",
    "code_version",
    "describe_failures",
    "resolved_settings",
    "run_job",
    "run_sweep",
]

Existing = Literal["refuse", "resume", "refresh"]
_PROBE = ".rcnmp_ray_probe"  # written by the driver into a sweep folder: "can a task see it?"


@dataclass(frozen=True)
class Job:
    """One run of a sweep: the arguments of :func:`rcnmp_opt.optimize` and where it writes.

    Attributes:
        env: a registered environment id (``"module:Env-v0"`` ids import their module).
        algo: an algorithm name of :data:`rcnmp_opt.algorithms.ALGORITHMS`.
        seed: the run seed (the optimizer's seed and every rollout's ``reset`` seed).
        budget: rollouts.
        out: the run folder.
        env_kwargs: keyword arguments of ``gym.make``.
        settings: settings of the algorithm (flat names), on top of ``preset``.
        preset: a preset of the algorithm's config, or None.
        workers: rollout worker processes inside the run (None: the run's own process).
        reset_seed: ``"run"`` or ``"candidate"`` (see :func:`rcnmp_opt.optimize`).
        stop_at_success: end the run at the generation of its first success.
        label: a name for tables and messages (not part of what the run is).
    """

    env: str
    algo: str
    seed: int
    budget: int
    out: str
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    settings: Mapping[str, Any] = field(default_factory=dict)
    preset: str | None = None
    workers: int | None = None
    reset_seed: str = "run"
    stop_at_success: bool = False
    label: str = ""

    @property
    def name(self) -> str:
        """``label (or algo) on env, seed k`` (for messages)."""
        return f"{self.label or self.algo} on {self.env}, seed {self.seed}"

    def identity(self) -> dict[str, Any]:
        """What the run's results depend on (not where it is written or how many workers)."""
        d = rundir.jsonable(asdict(self))
        for key in ("out", "label", "workers"):
            d.pop(key)
        return d


@dataclass(frozen=True)
class JobResult:
    """One job's outcome (read back from its run folder)."""

    job: Job
    reused: bool = False
    """The folder already held this finished run: nothing ran."""
    error: str | None = None
    """Why the run failed (None: it ran to its end)."""
    evaluations: int = 0
    best_reward: float = float("-inf")
    first_success: int | None = None
    seconds: float = 0.0
    """The run's own wall time (all its sessions)."""
    failed_rollouts: int = 0

    @property
    def ok(self) -> bool:
        return self.error is None


_NOT_RESULTS = ("cli.py", "demo.py", "plotting.py", "results.py", "sweep.py")
"""Modules whose code does not change what a run computes (the package's own names)."""


@lru_cache(maxsize=1)
def code_version() -> str:
    """A hash of the package's source that a run's results depend on besides its job: the
    optimizers, environments (and their assets), baselines and the runner, not the command line,
    the figures or the summaries."""
    roots = {  # envs/ and baselines/ may lie apart from the package (an editable install)
        Path(str(importlib.import_module(name).__file__)).resolve().parent
        for name in ("rcnmp_opt", "rcnmp_opt.envs", "rcnmp_opt.baselines")
    }
    files = sorted(
        {
            f
            for r in roots
            for f in r.rglob("*")
            if f.suffix in (".py", ".xml") and f.is_file() and f.name not in _NOT_RESULTS
        }
    )
    h = hashlib.sha256()
    for f in files:
        h.update(f.name.encode() + b"\0" + f.read_bytes())
    return h.hexdigest()[:16]


def resolved_settings(job: Job) -> dict[str, Any]:
    """Every setting the job's optimizer gets (preset, family preset and defaults resolved),
    as ``config.json`` holds them: a finished run whose settings differ is stale even when the
    package code is not compared."""
    import gymnasium as gym

    import rcnmp_opt  # noqa: F401  (registers the rcnmp/... ids)
    from rcnmp_opt.algorithms import make_optimizer

    env = gym.make(job.env, **dict(job.env_kwargs))
    try:
        opt = make_optimizer(job.algo, env, seed=job.seed, settings=job.settings, preset=job.preset)
        return dict(rundir.jsonable(opt.config.to_dict()))
    finally:
        env.close()


# ---------------------------------------------------------------------------------- one job


def _read_job(out: Path) -> dict[str, Any] | None:
    try:
        data = json.loads((out / rundir.JOB_FILE).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _write_job(out: Path, job: Job, finished: bool) -> None:
    meta = {"job": job.identity(), "code": code_version(), "finished": finished}
    out.mkdir(parents=True, exist_ok=True)
    (out / rundir.JOB_FILE).write_text(json.dumps(meta, indent=2) + "\n")


def _stop_at_success(event: Any) -> bool | None:
    return False if event.row["first_success"] is not None else None


def _result(job: Job, out: Path, reused: bool) -> JobResult:
    run = rundir.load_run(out, population=False)
    rows = run.history
    return JobResult(
        job,
        reused=reused,
        evaluations=run.evaluations,
        best_reward=run.best_reward,
        first_success=run.first_success,
        seconds=run.wall_time,
        failed_rollouts=sum(int(r.get("failed", 0)) for r in rows),
    )


def run_job(
    job: Job,
    existing: Existing = "refresh",
    check_code: bool = True,
    out: Path | None = None,
    callbacks: Sequence[Any] = (),
) -> JobResult:
    """Run (or reuse) one job into ``out`` (default: its own folder) under the ``existing``
    policy (see the module docstring), with ``callbacks`` (see :func:`rcnmp_opt.optimize`);
    errors come back in the result, never raised."""
    from rcnmp_opt.running.runner import optimize

    folder = Path(job.out) if out is None else out
    try:
        resume = False
        if rundir.holds_run(folder):
            if existing == "refuse":
                raise FileExistsError(f"{folder} already holds a run")
            meta = _read_job(folder)
            same = meta is not None and meta.get("job") == job.identity()
            if same and check_code:
                same = meta is not None and meta.get("code") == code_version()
            elif same:  # the code may differ: then the resolved settings must not
                config = json.loads((folder / rundir.CONFIG_FILE).read_text())
                same = config.get("settings") == resolved_settings(job)
            if same and meta is not None and meta.get("finished"):
                return _result(job, folder, reused=True)
            if existing == "refresh" and not same:
                with rundir.lock_run(folder):  # never delete a run another process is writing
                    shutil.rmtree(folder)
            else:
                resume = True
        _write_job(folder, job, finished=False)
        optimize(
            job.env,
            job.algo,
            budget=job.budget,
            seed=job.seed,
            out=folder,
            workers=job.workers,
            resume=resume,
            env_kwargs=dict(job.env_kwargs),
            settings=dict(job.settings),
            preset=job.preset,
            reset_seed=job.reset_seed,  # type: ignore[arg-type]
            callbacks=[*callbacks, *([_stop_at_success] if job.stop_at_success else [])],
        )
        _write_job(folder, job, finished=True)
        return _result(job, folder, reused=False)
    except Exception as exc:
        return JobResult(job, error=_describe(exc))


def _describe(exc: BaseException) -> str:
    text = f"{type(exc).__name__}: {exc}"
    if not isinstance(exc, (ValueError, FileExistsError, OSError)):  # an unexpected one: where
        frame = traceback.extract_tb(exc.__traceback__)[-1:]
        if frame:
            text += f" (at {Path(frame[0].filename).name}:{frame[0].lineno})"
    return text


def _set_threads(threads: int | None) -> None:
    if threads is not None:
        import torch

        torch.set_num_threads(threads)


def _init_worker(threads: int | None) -> None:
    """A sweep pool's worker: dies with the sweep (a killed sweep leaves no job running)."""
    from rcnmp_opt.running.evaluation import die_with_parent

    die_with_parent()
    _set_threads(threads)


# ---------------------------------------------------------------------------------- sweeps


def run_sweep(
    jobs: Sequence[Job],
    *,
    parallel: int = 1,
    backend: Literal["process", "ray"] = "process",
    existing: Existing = "refresh",
    check_code: bool = True,
    threads: int | None = None,
    on_done: Callable[[JobResult, int, int], None] | None = None,
    callbacks: Callable[[Job], Sequence[Any]] | None = None,
) -> list[JobResult]:
    """Run every job; one result per job, in job order.

    Args:
        jobs: the runs; their ``out`` folders must differ.
        parallel: runs at a time in worker processes (1: one after the other, here).
        backend: ``"process"`` (here) or ``"ray"`` (a Ray task per run; Ray must be connected,
            see :func:`rcnmp_opt.running.ray_backend.init_ray`; ``parallel`` does not apply).
        existing: what to do with a folder that already holds a run (module docstring).
        check_code: with ``existing="refresh"``, reuse only runs of the same package code.
        threads: torch threads of each worker process (None: leave torch's setting).
        on_done: called with each result, the number done and the total, as runs finish.
        callbacks: the run callbacks of a job (a progress bar, say), for runs in this process
            (``parallel=1``) only.

    Raises:
        FileExistsError: ``existing="refuse"`` and a folder holds a run (nothing has run).
        ValueError: two jobs share a folder, or bad arguments.
    """
    jobs = list(jobs)
    outs = [str(Path(j.out).resolve()) for j in jobs]
    if len(set(outs)) != len(outs):
        raise ValueError("two jobs of the sweep write the same run folder")
    if existing not in ("refuse", "resume", "refresh"):
        raise ValueError(f"existing must be 'refuse', 'resume' or 'refresh', got {existing!r}")
    if not isinstance(parallel, int) or parallel < 1:
        raise ValueError(f"parallel must be a positive integer, got {parallel!r}")
    if existing == "refuse":
        taken = [j.out for j in jobs if rundir.holds_run(Path(j.out))]
        if taken:
            raise FileExistsError(
                f"{len(taken)} run folder(s) already hold a run (first: {taken[0]})"
            )
    results: list[JobResult | None] = [None] * len(jobs)
    done = 0

    def finish(k: int, result: JobResult) -> None:
        nonlocal done
        results[k] = result
        done += 1
        if on_done is not None:
            on_done(result, done, len(jobs))

    if backend == "ray":
        _sweep_on_ray(jobs, existing, check_code, finish)
    elif backend != "process":
        raise ValueError(f"backend must be 'process' or 'ray', got {backend!r}")
    elif parallel == 1:
        _set_threads(threads)
        for k, job in enumerate(jobs):
            cbs = callbacks(job) if callbacks is not None else ()
            finish(k, run_job(job, existing, check_code, callbacks=cbs))
    else:
        _sweep_in_pool(jobs, parallel, existing, check_code, threads, finish)
    return [r for r in results if r is not None]


def _sweep_in_pool(
    jobs: Sequence[Job],
    parallel: int,
    existing: Existing,
    check_code: bool,
    threads: int | None,
    finish: Callable[[int, JobResult], None],
) -> None:
    """The jobs in a pool of worker processes. A worker that dies takes its runs down with it:
    they are run once more in a fresh pool (resuming from their checkpoints), then reported."""
    from rcnmp_opt.running.evaluation import process_context

    todo = list(range(len(jobs)))
    tries = dict.fromkeys(todo, 0)
    while todo:
        pool = ProcessPoolExecutor(
            min(parallel, len(todo)),
            mp_context=process_context(),
            initializer=_init_worker,
            initargs=(threads,),
        )
        broken: list[int] = []
        try:
            futures: dict[Future[JobResult], int] = {
                pool.submit(run_job, jobs[k], existing, check_code): k for k in todo
            }
            pending = set(futures)
            while pending:
                finished, pending = wait(pending, return_when="FIRST_COMPLETED")
                for fut in finished:
                    k = futures[fut]
                    try:
                        finish(k, fut.result())
                    except BrokenExecutor:
                        broken.append(k)
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
        todo = []
        for k in sorted(broken):
            tries[k] += 1
            if tries[k] > 1:
                finish(k, JobResult(jobs[k], error="its worker process died, twice"))
            else:
                todo.append(k)


# ---------------------------------------------------------------------------------- Ray


def _ray_task(
    job: Job, existing: Existing, check_code: bool, probe: tuple[str, str], shipped: Any
) -> tuple[JobResult, dict[str, bytes] | None]:
    """A Ray task: the job into its folder when this node sees it (the probe file reads
    back), else into a scratch folder whose files are returned to the driver."""
    path, token = probe
    try:
        direct = Path(path).read_text() == token
    except OSError:
        direct = False
    if direct:
        return run_job(job, existing, check_code), None
    with tempfile.TemporaryDirectory(prefix="rcnmp-ray-") as scratch:
        out = Path(scratch) / "run"
        if shipped:
            rundir.write_files(out, shipped)
        result = run_job(job, existing, check_code, out=out)
        files = rundir.read_files(out)
        with contextlib.suppress(OSError):
            files[rundir.JOB_FILE] = (out / rundir.JOB_FILE).read_bytes()
        return result, files


def _sweep_on_ray(
    jobs: Sequence[Job],
    existing: Existing,
    check_code: bool,
    finish: Callable[[int, JobResult], None],
) -> None:
    """Every job a Ray task reserving ``workers`` CPUs; the run folders end up on this machine
    as if run here (a task on another node works in a scratch folder and ships it back)."""
    from rcnmp_opt.running.ray_backend import require_ray

    ray = require_ray()
    if not ray.is_initialized():
        raise RuntimeError(
            "Ray is not connected: call rcnmp_opt.running.ray_backend.init_ray() first"
        )
    jobs = [replace(j, out=str(Path(j.out).resolve())) for j in jobs]  # the tasks' cwd differ
    roots = {Path(j.out).parent for j in jobs}
    token = secrets.token_hex(16)
    probes = {}
    for root in roots:
        root.mkdir(parents=True, exist_ok=True)
        probes[root] = (str(root / _PROBE), token)
        Path(probes[root][0]).write_text(token)
    task = ray.remote(max_retries=0)(_ray_task)  # a crashed run is reported, not rerun
    pending: dict[Any, int] = {}
    try:
        for k, job in enumerate(jobs):
            out = Path(job.out)
            shipped = None
            if rundir.holds_run(out):
                shipped = rundir.read_files(out)
                with contextlib.suppress(OSError):
                    shipped[rundir.JOB_FILE] = (out / rundir.JOB_FILE).read_bytes()
            cpus = max(1, job.workers or 1)
            ref = task.options(num_cpus=cpus).remote(
                job, existing, check_code, probes[out.parent], shipped
            )
            pending[ref] = k
        while pending:
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            k = pending.pop(ref)
            try:
                result, files = ray.get(ref)
            except ray.exceptions.RayError as exc:
                finish(
                    k,
                    JobResult(
                        jobs[k],
                        error=f"the Ray worker of run {jobs[k].name} died "
                        f"({type(exc).__name__}); a rollout that kills its process? Run it with "
                        "workers > 1 to find the candidate",
                    ),
                )
                continue
            if files:
                rundir.write_files(Path(jobs[k].out), files)
            finish(k, result)
    finally:
        for ref in pending:
            with contextlib.suppress(Exception):
                ray.cancel(ref, force=True)
        for path, _ in probes.values():
            Path(path).unlink(missing_ok=True)


def describe_failures(results: Iterable[JobResult]) -> list[str]:
    """One line per failed job: its name and error."""
    return [f"{r.job.name}: {r.error}" for r in results if not r.ok]
