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
  :func:`same_settings`; with either, a setting added to the config since the run was made
  counts as the same when the job leaves it at its default, :func:`same_job`); resume it when
  that run is unfinished; delete and rerun it otherwise.

Each run folder gets a ``job.json``: the job, the code version, the machine that ran it
(:func:`machine_id`; a run that trains a network computes other last bits on another CPU or
torch, so a reused run says where it was made) and whether the run finished.

On Ray (``backend="ray"``), a run lost with its node (the node's raylet killed, the machine gone)
is run again on another node, continuing from the last checkpoint that reached this machine, up
to ``max_node_retries`` times; a run whose task process dies on a live node (a rollout that
kills it) is a failed job, as before. ``docs/ray.md`` says what a lost node costs.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import json
import os
import platform
import secrets
import shutil
import tempfile
import time
import traceback
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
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
    "same_config",
    "same_job",
    "same_settings",
]

Existing = Literal["refuse", "resume", "refresh"]
_PROBE = ".rcnmp_ray_probe"  # written by the driver into a sweep folder: "can a task see it?"
SHIP_ENV = "RCNMP_RAY_SHIP_FILES"
"""An environment variable of a Ray node (set where ``ray start`` runs, ``1``): its tasks work in
a scratch folder and send the run files back, as on a node that cannot see the sweep folder,
even when it can (for a folder whose shared copy is slow or not to be trusted, and for tests)."""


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
    node_retries: int = 0
    """Times the run was started again because its Ray node was lost (``backend="ray"``)."""
    machine: str | None = None
    """The machine that made the run, or last continued it (:func:`machine_id`, from
    ``job.json``; None for a run recorded before ``job.json`` named one)."""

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


_ABSENT = object()


def _same_but_added(old: dict[str, Any], new: dict[str, Any], defaults: Any) -> bool:
    """Whether ``old`` equals ``new`` but for keys ``new`` adds, each at its value in
    ``defaults`` (nested dicts compared alike): settings added to a config since ``old`` was
    written, left at their defaults."""
    if set(old) - set(new):  # a setting the config no longer has
        return False
    for key, value in new.items():
        base = defaults.get(key, _ABSENT) if isinstance(defaults, dict) else _ABSENT
        if key not in old:
            if base is _ABSENT or value != base:
                return False
        elif isinstance(value, dict) and isinstance(old[key], dict):
            if not _same_but_added(old[key], value, base):
                return False
        elif old[key] != value:
            return False
    return True


def _config_class(job: Job) -> Any:
    from rcnmp_opt.algorithms import get_algorithm

    return get_algorithm(job.algo).config_class


def _as_before_added(cls: Any) -> Any:
    """The config class ``cls`` at its defaults but for the settings whose default differs from
    the code before they existed (``before_added``): what a run recorded without them ran."""
    return cls(**cls.before_added)


def same_job(recorded: Any, job: Job) -> bool:
    """Whether a run folder's ``job.json`` job is ``job``: equal, or equal but for settings
    ``job`` names that the recorded one lacks, each at the value that behaves as the code did
    before it existed (a setting added to the config since the run was made, which a job
    listing every setting now names)."""
    now = job.identity()
    if recorded == now:
        return True
    if not isinstance(recorded, dict) or not isinstance(recorded.get("settings"), dict):
        return False
    rest = {k: v for k, v in recorded.items() if k != "settings"}
    if rest != {k: v for k, v in now.items() if k != "settings"}:
        return False
    defaults = rundir.jsonable(_as_before_added(_config_class(job)).flat())
    return _same_but_added(recorded["settings"], now["settings"], defaults)


def same_settings(stored: Any, job: Job) -> bool:
    """Whether a run's ``config.json`` settings are the ones ``job`` resolves to now.

    A setting the stored ones lack was added to the config after the run was made; it matches
    when the job sets it to the value that behaves as the code did before it existed (its
    default, or its ``before_added`` value where the default has since changed), so that an
    upgrade does not make every finished run stale."""
    return same_config(stored, resolved_settings(job), _config_class(job))


def same_config(stored: Any, now: dict[str, Any], config_class: Any) -> bool:
    """Whether a recorded config (``to_dict`` form, as JSON holds it) is the config ``now``:
    equal, or equal but for settings added to ``config_class`` since it was recorded, each at
    the value that behaves as the code did before it existed (:func:`same_settings`)."""
    if not isinstance(stored, dict):
        return False
    defaults = rundir.jsonable(_as_before_added(config_class).to_dict())
    return _same_but_added(stored, now, defaults)


# ---------------------------------------------------------------------------------- one job


def _read_job(out: Path) -> dict[str, Any] | None:
    try:
        data = json.loads((out / rundir.JOB_FILE).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


SIMD_FLAGS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512_bf16", "avx512_vnni", "amx_tile")
"""CPU features that decide which float kernels numpy and torch run (:func:`machine_id`)."""


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``; else what ``platform`` says, else "unknown")."""
    return _cpu_info()[0]


def _cpu_info() -> tuple[str, frozenset[str]]:
    model, flags = "", frozenset[str]()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "model name" and not model:
                    model = value.strip()
                elif key.strip() == "flags":
                    flags = frozenset(value.split())
                    break
    except OSError:
        pass
    return model or platform.processor() or platform.machine() or "unknown", flags


@lru_cache(maxsize=1)
def machine_id() -> str:
    """What decides a run's last bits besides its job and code: ``<CPU model> [<vector
    features>] numpy <version> torch <version>``. Runs that train a network (RC-NMP+, CNMP,
    ACNMP) or step a simulator's contacts compute other numbers where this differs.

    >>> "numpy" in machine_id() and "torch" in machine_id()
    True
    """
    from importlib import metadata

    model, flags = _cpu_info()
    simd = ",".join(flag for flag in SIMD_FLAGS if flag in flags)
    versions = []
    for pkg in ("numpy", "torch"):
        try:
            versions.append(f"{pkg} {metadata.version(pkg)}")
        except metadata.PackageNotFoundError:
            versions.append(f"{pkg} none")
    return f"{model} [{simd}] {' '.join(versions)}"


def _write_job(out: Path, job: Job, finished: bool) -> None:
    meta = {
        "job": job.identity(),
        "code": code_version(),
        "machine": machine_id(),
        "finished": finished,
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / rundir.JOB_FILE).write_text(json.dumps(meta, indent=2) + "\n")


def _stop_at_success(event: Any) -> bool | None:
    return False if event.row["first_success"] is not None else None


def _result(job: Job, out: Path, machine: Any, reused: bool) -> JobResult:
    """The job's result read from its run folder; ``machine``: the one its ``job.json`` names."""
    run = rundir.load_run(out, population=False)
    rows = run.history
    return JobResult(
        job,
        reused=reused,
        machine=machine if isinstance(machine, str) else None,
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
            same = meta is not None and same_job(meta.get("job"), job)
            if same and check_code:
                same = meta is not None and meta.get("code") == code_version()
            elif same:  # the code may differ: then the resolved settings must not
                config = json.loads((folder / rundir.CONFIG_FILE).read_text())
                if meta is not None and meta.get("finished"):
                    same = same_settings(config.get("settings"), job)
                else:  # resuming needs the very settings (a field added since: run it again)
                    same = config.get("settings") == resolved_settings(job)
            if same and meta is not None and meta.get("finished"):
                return _result(job, folder, meta.get("machine"), reused=True)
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
        return _result(job, folder, machine_id(), reused=False)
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


def _init_worker(threads: int | None, lifeline: Any) -> None:
    """A sweep pool's worker: dies with the sweep (a killed sweep leaves no job running and no
    run folder locked). Its parent is the forkserver, which outlives a sweep killed without
    clean-up, so the worker also exits when ``lifeline``, a pipe only the sweep holds open for
    writing, reaches its end."""
    from rcnmp_opt.running.evaluation import _watch, die_with_parent

    die_with_parent()
    _watch(lifeline)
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
    max_node_retries: int = 3,
    ship_every_s: float = 5.0,
    on_retry: Callable[[Job, int, str], None] | None = None,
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
        max_node_retries: with Ray, times a run lost with its node is started again on another
            node (>= 0); after that, the job's result holds an error naming the run and what
            was tried, and the other runs go on.
        ship_every_s: with Ray, seconds between two copies of a run's files that a task on a
            node that cannot see the run folder sends back (after a generation; 0: after every
            one): what a run lost with such a node continues from.
        on_retry: with Ray, called with the job, the retry number (1, 2, ...) and a one-line
            message when a run lost with its node is started again.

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
    if not isinstance(max_node_retries, int) or max_node_retries < 0:
        raise ValueError(
            f"max_node_retries must be a non-negative integer, got {max_node_retries!r}"
        )
    if not ship_every_s >= 0:
        raise ValueError(f"ship_every_s must be >= 0, got {ship_every_s!r}")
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
        _sweep_on_ray(
            jobs, existing, check_code, finish, max_node_retries, float(ship_every_s), on_retry
        )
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
    ctx = process_context()
    while todo:
        lifeline, alive = ctx.Pipe(duplex=False)  # the workers read, only this process writes
        pool = ProcessPoolExecutor(
            min(parallel, len(todo)),
            mp_context=ctx,
            initializer=_init_worker,
            initargs=(threads, lifeline),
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
            lifeline.close()
            alive.close()
        todo = []
        for k in sorted(broken):
            tries[k] += 1
            if tries[k] > 1:
                finish(k, JobResult(jobs[k], error="its worker process died, twice"))
            else:
                todo.append(k)


# ---------------------------------------------------------------------------------- Ray


def _run_files(out: Path) -> dict[str, bytes]:
    """The run files of ``out`` and its ``job.json``, to ship."""
    files = rundir.read_files(out)
    with contextlib.suppress(OSError):
        files[rundir.JOB_FILE] = (out / rundir.JOB_FILE).read_bytes()
    return files


class _RunFiles:
    """A Ray actor of the sweep, on the driver's node: where each job's latest task runs, and
    the latest run files a task on a node without the run folder sent back."""

    def __init__(self) -> None:
        self._where: dict[int, tuple[int, str | None, bool]] = {}
        self._files: dict[int, tuple[int, dict[str, bytes]]] = {}

    def started(self, key: int, attempt: int, node: str | None, direct: bool) -> None:
        self._where[key] = (attempt, node, direct)

    def put(self, key: int, attempt: int, files: dict[str, bytes]) -> None:
        if self._where.get(key, (attempt,))[0] == attempt:
            self._files[key] = (attempt, files)

    def take(
        self, key: int
    ) -> tuple[tuple[int, str | None, bool] | None, tuple[int, dict[str, bytes]] | None]:
        return self._where.get(key), self._files.pop(key, None)


class _Shipper:
    """A run callback of a task on a node without the run folder: after a generation (its
    checkpoint written), at most every ``every_s`` seconds, the run files go to the sweep's
    :class:`_RunFiles` actor, delivered before the run goes on (what a lost run continues
    from)."""

    def __init__(self, sink: Any, key: int, attempt: int, out: Path, every_s: float) -> None:
        self.sink, self.key, self.attempt, self.out, self.every_s = sink, key, attempt, out, every_s
        self._last = time.monotonic()

    def on_generation(self, event: Any) -> None:
        if time.monotonic() - self._last < self.every_s:
            return
        import ray

        with contextlib.suppress(Exception):  # the driver's node is gone: so is the sweep
            ray.get(self.sink.put.remote(self.key, self.attempt, _run_files(self.out)), timeout=60)
        self._last = time.monotonic()


def _wait_for_folder(folder: Path, timeout_s: float = 60.0) -> None:
    """Wait (a while) for the process of a lost node that may still hold ``folder``'s lock to
    be gone; the run then takes the lock itself (or says who holds it)."""
    deadline = time.monotonic() + timeout_s
    while folder.is_dir() and time.monotonic() < deadline:
        try:
            with rundir.lock_run(folder):
                return
        except rundir.RunLockedError:
            time.sleep(0.5)
        except OSError:
            return


def _ray_task(
    job: Job,
    existing: Existing,
    check_code: bool,
    probe: tuple[str, str],
    shipped: Any,
    sink: Any = None,
    key: int = 0,
    attempt: int = 0,
    ship_every_s: float = 5.0,
) -> tuple[JobResult, dict[str, bytes] | None]:
    """A Ray task: the job into its folder when this node sees it (the probe file reads
    back), else into a scratch folder whose files are returned to the driver, and sent to the
    ``sink`` (:class:`_RunFiles`) as the run goes (``ship_every_s``). The task first tells the
    sink where it runs (``key``: the job, ``attempt``: 0, then the retry number)."""
    from rcnmp_opt.running.ray_backend import this_node

    path, token = probe
    try:
        direct = Path(path).read_text() == token
    except OSError:
        direct = False
    if os.environ.get(SHIP_ENV, "").strip() not in ("", "0"):
        direct = False
    if sink is not None:
        import ray

        with contextlib.suppress(Exception):
            ray.get(sink.started.remote(key, attempt, this_node(), direct), timeout=60)
    if direct:
        if attempt:
            _wait_for_folder(Path(job.out))
        return run_job(job, existing, check_code), None
    with _scratch() as scratch:
        out = scratch / "run"
        if shipped:
            rundir.write_files(out, shipped)
        cbs = [] if sink is None else [_Shipper(sink, key, attempt, out, ship_every_s)]
        result = run_job(job, existing, check_code, out=out, callbacks=cbs)
        return result, _run_files(out)


_SCRATCH = "rcnmp-ray-"


@contextlib.contextmanager
def _scratch() -> Iterator[Path]:
    """A task's scratch folder (in the node's temporary folder), locked while the task lives,
    removed after; first the scratch folders of tasks that died there (a rollout that killed
    its process, a raylet killed under it) are removed: unlocked, and older than a minute."""
    base = Path(tempfile.gettempdir())
    for old in base.glob(f"{_SCRATCH}*"):
        try:
            if time.time() - old.stat().st_mtime < 60:
                continue
            with rundir.lock_run(old):  # refused while its task lives
                shutil.rmtree(old, ignore_errors=True)
        except (rundir.RunLockedError, OSError):
            continue
    with tempfile.TemporaryDirectory(prefix=_SCRATCH, ignore_cleanup_errors=True) as folder:
        with rundir.lock_run(folder):
            yield Path(folder)


def _write_probes(roots: Iterable[Path], token: str) -> dict[Path, tuple[str, str]]:
    """A probe file in each sweep folder: a task that reads it back sees the run folders."""
    probes = {}
    for root in roots:
        root.mkdir(parents=True, exist_ok=True)
        probes[root] = (str(root / _PROBE), token)
        Path(probes[root][0]).write_text(token)
    return probes


def _system_failure(ray: Any, exc: BaseException) -> bool:
    """Whether Ray says the task's node (or its result, with that node) was lost, whatever the
    run did."""
    exceptions = ray.exceptions
    kinds = tuple(
        k
        for k in (
            getattr(exceptions, name, None)
            for name in ("NodeDiedError", "LocalRayletDiedError", "ObjectLostError")
        )
        if isinstance(k, type)
    )
    return isinstance(exc, kinds)


def _sweep_on_ray(
    jobs: Sequence[Job],
    existing: Existing,
    check_code: bool,
    finish: Callable[[int, JobResult], None],
    max_node_retries: int = 3,
    ship_every_s: float = 5.0,
    on_retry: Callable[[Job, int, str], None] | None = None,
) -> None:
    """Every job a Ray task reserving ``workers`` CPUs; the run folders end up on this machine
    as if run here (a task on another node works in a scratch folder and ships it back, as it
    goes and at its end). A run lost with its node is submitted again, from what its folder
    holds here, up to ``max_node_retries`` times."""
    from rcnmp_opt.running import ray_backend

    ray = ray_backend.require_ray()
    if not ray.is_initialized():
        raise RuntimeError(
            "Ray is not connected: call rcnmp_opt.running.ray_backend.init_ray() first"
        )
    jobs = [replace(j, out=str(Path(j.out).resolve())) for j in jobs]  # the tasks' cwd differ
    probes = _write_probes({Path(j.out).parent for j in jobs}, secrets.token_hex(16))
    task = ray.remote(max_retries=0)(_ray_task)  # retried here, for node losses only
    sink = _make_sink(ray)
    pending: dict[Any, int] = {}
    tries = [0] * len(jobs)  # node losses of each job
    lost_on: list[list[str]] = [[] for _ in jobs]
    # A retry resumes what the sweep itself started (or a folder the first try already judged).
    again: Existing = "refresh" if existing == "refresh" else "resume"

    def submit(k: int) -> None:
        job = jobs[k]
        out = Path(job.out)
        shipped = _run_files(out) if rundir.holds_run(out) else None
        cpus = max(1, job.workers or 1)
        ref = task.options(num_cpus=cpus).remote(
            job,
            existing if tries[k] == 0 else again,
            check_code,
            probes[out.parent],
            shipped,
            sink,
            k,
            tries[k],
            ship_every_s,
        )
        pending[ref] = k

    try:
        for k in range(len(jobs)):
            submit(k)
        while pending:
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            k = pending.pop(ref)
            try:
                result, files = ray.get(ref)
            except ray.exceptions.RayError as exc:
                where, latest = _take(ray, sink, k)
                node = where[1] if where is not None and where[0] == tries[k] else None
                if not _system_failure(ray, exc) and not (
                    isinstance(exc, ray.exceptions.WorkerCrashedError)
                    and ray_backend.node_lost(node)
                ):
                    error = _task_error(jobs[k], exc)
                    finish(k, JobResult(jobs[k], error=error, node_retries=tries[k]))
                    continue
                # Lost with its node: what reached this machine is what the run continues from.
                if latest is not None and where is not None and not where[2]:
                    rundir.write_files(Path(jobs[k].out), latest[1])
                tries[k] += 1
                lost_on[k].append(ray_backend.node_address(node) if node else "?")
                done_rows = _rows_kept(Path(jobs[k].out))
                if tries[k] > max_node_retries:
                    error = _lost_error(jobs[k], lost_on[k], max_node_retries)
                    finish(k, JobResult(jobs[k], error=error, node_retries=max_node_retries))
                    continue
                if on_retry is not None:
                    on_retry(
                        jobs[k],
                        tries[k],
                        f"run {jobs[k].name} was lost with its Ray node "
                        f"({lost_on[k][-1]}, {type(exc).__name__}); started again "
                        f"({tries[k]} of {max_node_retries}), continuing after "
                        f"{done_rows} generation(s)",
                    )
                submit(k)
                continue
            if files:
                rundir.write_files(Path(jobs[k].out), files)
            if sink is not None:  # the copy it may hold is not needed any more
                with contextlib.suppress(Exception):
                    sink.take.remote(k)
            finish(k, replace(result, node_retries=tries[k]) if tries[k] else result)
    finally:
        for ref in pending:
            with contextlib.suppress(Exception):
                ray.cancel(ref, force=True)
        if sink is not None:
            with contextlib.suppress(Exception):
                ray.kill(sink)
        for path, _ in probes.values():
            Path(path).unlink(missing_ok=True)


def _make_sink(ray: Any) -> Any:
    """The sweep's :class:`_RunFiles` actor, on this process's node (no CPU reserved: a node
    that lives as long as the sweep; a soft affinity would let Ray place it on any node); None
    when it cannot be made (runs lost with a node then restart from what their folder holds
    here)."""
    try:
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        node = ray.get_runtime_context().get_node_id()
        cls = ray.remote(num_cpus=0, max_restarts=0)(_RunFiles)
        return cls.options(
            scheduling_strategy=NodeAffinitySchedulingStrategy(node, soft=False)
        ).remote()
    except Exception:
        return None


def _take(
    ray: Any, sink: Any, key: int
) -> tuple[tuple[int, str | None, bool] | None, tuple[int, dict[str, bytes]] | None]:
    """Where job ``key``'s latest task ran (its try, node, whether it wrote the folder itself)
    and the latest files it sent back (its try, the files); Nones when unknown."""
    if sink is None:
        return None, None
    try:
        where, latest = ray.get(sink.take.remote(key), timeout=60)
    except Exception:
        return None, None
    return where, latest


def _rows_kept(out: Path) -> int:
    """Generations a resume of ``out`` keeps (its history rows; the one past the checkpoint, if
    any, is recomputed)."""
    try:
        rows, _ = rundir.read_history(out / rundir.HISTORY_FILE)
    except OSError:
        return 0
    return len(rows)


def _task_error(job: Job, exc: BaseException) -> str:
    """The error of a job whose Ray task failed otherwise than by losing its node."""
    import ray

    if isinstance(exc, ray.exceptions.WorkerCrashedError):
        return (
            f"the Ray worker of run {job.name} died ({type(exc).__name__}); a rollout that kills "
            "its process? Run it with workers > 1 to find the candidate"
        )
    first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    return f"the Ray task of run {job.name} failed ({type(exc).__name__}: {first})"


def _lost_error(job: Job, nodes: Sequence[str], retries: int) -> str:
    """The error of a job lost with its node once more than it may be retried."""
    return (
        f"run {job.name} was lost with its Ray node {len(nodes)} times (on "
        f"{', '.join(nodes)}): started again {retries} times on another node, each time "
        "continuing from the last checkpoint its run folder here held; gave up "
        f"(max_node_retries={retries}); its folder holds what was done, to resume"
    )


def describe_failures(results: Iterable[JobResult]) -> list[str]:
    """One line per failed job: its name and error."""
    return [f"{r.job.name}: {r.error}" for r in results if not r.ok]
