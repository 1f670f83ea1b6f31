"""Ray backend (the ``ray`` extra): a run's rollouts on Ray actors.

Two levels of parallelism use Ray, for work that outgrows one machine:

- :class:`RayEvaluator` evaluates a run's generations on long-lived Ray actors, each holding an
  environment built once from the run's id and keyword arguments. Candidates are dispatched as
  actors free up and their outcomes put back in candidate order, so the history is the same as
  with the process pool or in the main process. ``optimize(env, algo, backend="ray")`` makes one
  for the run; pass your own (``backend=RayEvaluator(...)``) to reuse its actors across runs.
- a sweep's runs as Ray tasks: :func:`rcnmp_opt.running.sweep.run_sweep` with
  ``backend="ray"``.

Ray is imported only when used; without it, :func:`require_ray` raises ``ImportError`` saying
``pip install 'rcnmp-opt[ray]'``. Connect to a cluster with :func:`init_ray` (``address="auto"``
or ``"ray://host:10001"``) before, or let :class:`RayEvaluator` start a local Ray. A local Ray
started by :func:`init_ray` dies with the process that started it, however that process ends
(on Linux, a small watcher process kills what Ray's own fate sharing leaves, such as its
agents after a SIGKILL); actors started for a run are killed when the run ends or fails.

>>> from rcnmp_opt.running.ray_backend import RayEvaluator  # importing never needs ray
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from collections import deque
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from rcnmp_opt.running.evaluation import (
    EnvSpec,
    EvaluationError,
    Outcome,
    check_rollout_timeout,
    evaluate_one,
    make_env,
)

__all__ = [
    "RAY_MISSING",
    "RayEvaluator",
    "init_ray",
    "require_ray",
]

RAY_MISSING = (
    "the Ray backend needs the 'ray' extra, which is not installed: pip install 'rcnmp-opt[ray]'"
)
"""The message of the ``ImportError`` raised when ray is missing."""


def require_ray() -> Any:
    """The ``ray`` module, or ``ImportError`` with the install command when it is missing."""
    try:
        import ray
    except ImportError as exc:
        raise ImportError(RAY_MISSING) from exc
    return ray


def init_ray(address: str | None = None, **init_kwargs: Any) -> bool:
    """Connect to Ray unless already connected; True when this call connected (or started it).

    Args:
        address: a running cluster (``"auto"``, ``"host:6379"``, ``"ray://host:10001"``); None
            starts a local Ray (or joins the one ``RAY_ADDRESS`` names).
        init_kwargs: more arguments of ``ray.init`` (``num_cpus=2``, ``runtime_env=...``).
    """
    ray = require_ray()
    if ray.is_initialized():
        return False
    ray.init(address=address, **init_kwargs)
    _reap_after_exit()
    return True


# A process of its own session (group kills leave it) that watches its stdin, a pipe this
# process holds: at EOF (this process has ended, however), it waits for Ray's own fate sharing,
# then SIGKILLs what is left of the processes it saw descend from the given roots, checking
# each one's start time so that a reused PID is never hit. Ray's dashboard and runtime-env
# agents otherwise outlive a SIGKILLed driver for good (they hang reporting the raylet's death
# to a GCS that died with it).
_REAPER = """
import os, select, signal, sys, time
roots = {int(a) for a in sys.argv[1:]}
def table():
    out = {}
    for name in os.listdir("/proc"):
        if name.isdigit():
            try:
                with open(f"/proc/{name}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            out[int(name)] = (int(fields[1]), fields[19], fields[0])
    return out
seen = {}
while True:
    procs = table()
    family, grew = set(roots), True
    while grew:
        more = {p for p, (ppid, _, _) in procs.items() if ppid in family} - family
        family |= more
        grew = bool(more)
    seen.update({p: procs[p][1] for p in family if p in procs})
    ready, _, _ = select.select([0], [], [], 1.0)
    if ready and not os.read(0, 1):
        break
time.sleep(2.0)
procs = table()
for pid, start in seen.items():
    if pid in procs and procs[pid][1] == start and procs[pid][2] != "Z":
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass
"""

_reapers: list[Any] = []  # their stdin pipes stay open as long as this process lives


def _reap_after_exit() -> None:
    """Linux: when this process has just started a local Ray (its children now include Ray's
    processes), start the reaper above so that they never outlive it."""
    if not sys.platform.startswith("linux"):
        return
    me = os.getpid()
    roots = []
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            with open(f"/proc/{name}/cmdline", "rb") as f:
                cmd = f.read()
        except (OSError, ValueError, IndexError):
            continue
        if ppid == me and b"ray" in cmd:
            roots.append(name)
    if not roots:  # joined a running cluster: its processes are not ours
        return
    try:
        reaper = subprocess.Popen(
            [sys.executable, "-c", _REAPER, *roots],
            stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
    except OSError:  # best effort
        return
    _reapers.append(reaper)


# ---------------------------------------------------------------------------------- actors


class _EnvActor:
    """A Ray actor's state: one environment, rebuilt only when the run (``spec.key``) changes."""

    def __init__(self) -> None:
        self._key: str | None = None
        self._env: Any = None

    def setup(self, spec: EnvSpec) -> str | None:
        """Build the environment of ``spec``; the error message when that failed, else None."""
        if self._key == spec.key:
            return None
        if self._env is not None:
            try:
                self._env.close()
            except Exception:  # closing the previous run's env is best effort
                pass
        self._key, self._env = None, None
        try:
            self._env = make_env(spec)
        except Exception as exc:
            return f"{type(exc).__name__}: {exc}"
        self._key = spec.key
        return None

    def evaluate(self, trajectories: Sequence[np.ndarray], seeds: Sequence[int]) -> list[Outcome]:
        """Rollouts one after the other (see :func:`rcnmp_opt.running.evaluation.evaluate_one`)."""
        return [evaluate_one(self._env, t, s) for t, s in zip(trajectories, seeds, strict=True)]


class RayEvaluator:
    """Evaluates a run's generations on long-lived Ray actors (a :class:`PopulationBackend`).

    Each actor builds the run's environment once and keeps it; candidates go in chunks to
    whichever actor is free (``in_flight`` chunks queued per actor to hide the round trip) and
    outcomes come back in candidate order. A rollout that raises or gives NaN/inf is a failed
    outcome, as everywhere. An actor that dies (a simulator that kills its process) is replaced;
    the candidates it held are evaluated again one at a time, so the one that kills its actor is
    identified and told failed (``"the Ray actor died while evaluating candidate <id>"``), and
    the others count. With ``rollout_timeout``, candidates go one per call, and one still
    running after that many seconds is told failed, its actor killed and replaced (the calls
    queued behind it go to the other actors). :meth:`close` kills the actors; ``optimize(...,
    backend="ray")`` closes the evaluator it made when the run ends, however it ends.

    Args:
        num_actors: actors to start (> 0); None: one per CPU free on the cluster when the first
            generation is evaluated (at least 1).
        address: the cluster to join when Ray is not yet connected (see :func:`init_ray`); a
            Ray started here is shut down by :meth:`close`.
        actor_options: ``ray.remote`` options of each actor (default ``{"num_cpus": 1}``).
        in_flight: chunks queued per actor (>= 1).
        chunk_size: candidates per call (>= 1); None: a generation split into about
            ``2 x in_flight`` chunks per actor (fewer calls, still balanced).
        start_timeout_s: seconds to wait for the actors to start and build their environment
            before raising :class:`EvaluationError` (e.g. when the cluster has no free CPU).
        rollout_timeout: seconds a rollout may take (None: no limit), see above.

    Example (not run here: it starts Ray)::

        from rcnmp_opt.running.ray_backend import RayEvaluator, init_ray
        from rcnmp_opt.running.runner import optimize

        init_ray("auto")                                     # or nothing: a local Ray
        with RayEvaluator(num_actors=16) as ev:              # actors reused by both runs
            for seed in (0, 1):
                optimize("rcnmp/BottlePassingUR10-v0", "cmaes", budget=400, seed=seed,
                         backend=ev)
    """

    def __init__(
        self,
        num_actors: int | None = None,
        *,
        address: str | None = None,
        actor_options: Mapping[str, Any] | None = None,
        in_flight: int = 2,
        chunk_size: int | None = None,
        start_timeout_s: float = 300.0,
        rollout_timeout: float | None = None,
    ) -> None:
        if num_actors is not None and (
            not isinstance(num_actors, (int, np.integer))
            or isinstance(num_actors, bool)
            or num_actors < 1
        ):
            raise ValueError(f"num_actors must be a positive integer or None, got {num_actors!r}")
        if not isinstance(in_flight, int) or in_flight < 1:
            raise ValueError(f"in_flight must be a positive integer, got {in_flight!r}")
        if chunk_size is not None and (not isinstance(chunk_size, int) or chunk_size < 1):
            raise ValueError(f"chunk_size must be a positive integer or None, got {chunk_size!r}")
        if not start_timeout_s > 0:
            raise ValueError(f"start_timeout_s must be positive, got {start_timeout_s!r}")
        self._ray = require_ray()
        self.requested_actors = None if num_actors is None else int(num_actors)
        self.address = address
        self.actor_options = {"num_cpus": 1, **dict(actor_options or {})}
        self.in_flight = in_flight
        self.chunk_size = chunk_size
        self.start_timeout_s = float(start_timeout_s)
        self.rollout_timeout = check_rollout_timeout(rollout_timeout)
        self._actors: list[Any] = []
        self._spec: EnvSpec | None = None
        self._started_ray = False
        self._actor_cls: Any = None

    @property
    def num_actors(self) -> int:
        """Actors running now (0 before the first generation and after :meth:`close`)."""
        return len(self._actors)

    def __enter__(self) -> RayEvaluator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- actors ---------------------------------------------------------------------------------
    def _new_actor(self) -> Any:
        if self._actor_cls is None:
            self._actor_cls = self._ray.remote(**self.actor_options)(_EnvActor)
        return self._actor_cls.remote()

    def _setup(self, actors: Sequence[Any], spec: EnvSpec) -> None:
        ray = self._ray
        refs = [a.setup.remote(spec) for a in actors]
        try:
            errors = ray.get(refs, timeout=self.start_timeout_s)
        except ray.exceptions.GetTimeoutError:
            free = ray.available_resources().get("CPU", 0)
            raise EvaluationError(
                f"{len(actors)} Ray actor(s) did not start and build {spec.make!r} within "
                f"{self.start_timeout_s:g} s (free CPUs on the cluster: {free:g}); ask for fewer "
                "actors or add nodes"
            ) from None
        except ray.exceptions.RayError as exc:
            raise EvaluationError(
                f"a Ray actor failed while building the environment: {exc}"
            ) from exc
        error = next((e for e in errors if e is not None), None)
        if error is not None:  # not a failing rollout: every candidate would fail the same way
            raise EvaluationError(f"a Ray actor could not build the environment: {error}")

    def _ensure(self, spec: EnvSpec) -> None:
        if not self._actors:
            self._started_ray = init_ray(self.address) or self._started_ray
            n = self.requested_actors
            if n is None:
                per_actor = float(self.actor_options.get("num_cpus", 1)) or 1.0
                free = self._ray.available_resources().get("CPU", 0.0)
                n = max(1, int(free // per_actor))
            self._actors = [self._new_actor() for _ in range(n)]
            self._spec = None
        if self._spec is None or self._spec.key != spec.key:
            self._setup(self._actors, spec)
            self._spec = spec

    def _replace(self, slot: int, spec: EnvSpec) -> None:
        """A fresh actor (environment built) in place of the dead one at ``slot``."""
        try:
            self._ray.kill(self._actors[slot])
        except Exception:  # already gone
            pass
        self._actors[slot] = self._new_actor()
        self._setup([self._actors[slot]], spec)

    # -- evaluation -----------------------------------------------------------------------------
    def evaluate(
        self,
        spec: EnvSpec,
        candidate_ids: Sequence[int],
        trajectories: Sequence[np.ndarray],
        seeds: Sequence[int],
    ) -> list[Outcome]:
        """Outcomes of ``trajectories`` (each (T, d)) reset with ``seeds``, in candidate order.

        Raises:
            ValueError: the three sequences differ in length.
            EvaluationError: the actors cannot start or build the environment, or Ray failed
                otherwise than by an actor dying.
        """
        n = len(trajectories)
        if not len(candidate_ids) == len(seeds) == n:
            raise ValueError(
                f"got {len(candidate_ids)} ids, {n} trajectories and {len(seeds)} seeds"
            )
        ray = self._ray
        self._ensure(spec)
        timeout = self.rollout_timeout
        if timeout is not None:
            size = 1  # a deadline per rollout
        else:
            size = self.chunk_size or max(1, n // (2 * self.in_flight * len(self._actors)))
        todo = deque(range(k, min(k + size, n)) for k in range(0, n, size))
        results: list[Outcome | None] = [None] * n
        running: dict[Any, tuple[int, range]] = {}  # ObjectRef -> (actor slot, its candidates)
        queues: dict[int, deque[Any]] = {s: deque() for s in range(len(self._actors))}
        since: dict[int, float] = {}  # slot -> when its first queued call started (as seen here)
        lost: list[int] = []

        def call(slot: int, idx: Sequence[int]) -> Any:
            trajs = [trajectories[i] for i in idx]
            return self._actors[slot].evaluate.remote(trajs, [int(seeds[i]) for i in idx])

        def submit(slot: int) -> None:
            chunk = todo.popleft()
            ref = call(slot, chunk)
            if not queues[slot]:
                since[slot] = time.monotonic()
            running[ref] = (slot, chunk)
            queues[slot].append(ref)

        def refill(slot: int) -> None:
            while todo and len(queues[slot]) < self.in_flight:
                submit(slot)

        def drop(slot: int) -> list[range]:
            """Forget the calls queued on ``slot``; their chunks."""
            chunks = [running.pop(r)[1] for r in queues[slot]]
            queues[slot].clear()
            return chunks

        for _ in range(self.in_flight):
            for slot in range(len(self._actors)):
                if todo:
                    submit(slot)
        while running:
            wait = None
            if timeout is not None:
                first = min(since[s] for s, q in queues.items() if q)
                wait = max(0.0, first + timeout - time.monotonic())
            done, _ = ray.wait(list(running), num_returns=1, timeout=wait)
            now = time.monotonic()
            if not done:  # a rollout past the timeout: fail it, replace its actor
                assert timeout is not None
                for slot in [s for s, q in queues.items() if q and now >= since[s] + timeout]:
                    hung, *rest = drop(slot)
                    for i in hung:
                        results[i] = Outcome(
                            math.nan,
                            False,
                            {},
                            f"the rollout of candidate {candidate_ids[i]} ran past the rollout "
                            f"timeout of {timeout:g} s; its Ray actor was killed and replaced",
                        )
                    todo.extendleft(reversed(rest))
                    self._replace(slot, spec)
                    refill(slot)
                continue
            (ref,) = done
            slot, chunk = running.pop(ref)
            queues[slot].remove(ref)
            since[slot] = now
            try:
                for i, outcome in zip(chunk, ray.get(ref), strict=True):
                    results[i] = outcome
            except ray.exceptions.RayActorError:
                # The actor died: every chunk queued on it is lost; evaluated again below.
                lost += [*chunk, *(i for c in drop(slot) for i in c)]
                self._replace(slot, spec)
            except ray.exceptions.RayError as exc:
                ids = ", ".join(str(candidate_ids[i]) for i in chunk)
                raise EvaluationError(f"evaluating candidates {ids} failed on Ray: {exc}") from exc
            refill(slot)
        for i in sorted(lost):  # one at a time: the candidate that kills its actor is found
            ref = call(0, [i])
            try:
                (results[i],) = ray.get(ref, timeout=timeout)
            except ray.exceptions.GetTimeoutError:
                self._replace(0, spec)
                results[i] = Outcome(
                    math.nan,
                    False,
                    {},
                    f"the rollout of candidate {candidate_ids[i]} ran past the rollout timeout "
                    f"of {timeout:g} s; its Ray actor was killed and replaced",
                )
            except ray.exceptions.RayActorError:
                self._replace(0, spec)
                results[i] = Outcome(
                    math.nan,
                    False,
                    {},
                    f"the Ray actor died while evaluating candidate {candidate_ids[i]}",
                )
        return [r for r in results if r is not None]

    def close(self) -> None:
        """Stop the actors (and the Ray this evaluator started); it can be used again after."""
        for actor in self._actors:
            try:
                self._ray.kill(actor)
            except Exception:  # already gone, or Ray shut down under us
                pass
        self._actors, self._spec = [], None
        if self._started_ray:
            self._ray.shutdown()
            self._started_ray = False
