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
or ``"ray://host:10001"``) before, or let :class:`RayEvaluator` start a local Ray. Without an
address, :func:`init_ray` starts a new local Ray of its own, whatever else runs on the machine
(a cluster started by ``ray start``, ``RAY_ADDRESS``): joining one is always asked for by
address. A local Ray started by :func:`init_ray` dies with the process that started it, however
that process ends (on Linux, a small watcher process kills what Ray's own fate sharing leaves,
such as its agents after a SIGKILL); actors started for a run are killed when the run ends or
fails.

Ray is quiet by default: neither its banners and log lines nor the output of its workers and
raylets reach this process's terminal (the raylets' messages go to the ``rcnmp_opt.ray`` logger
at DEBUG level instead). ``init_ray(verbose=True)``, ``RayEvaluator(verbose=True)`` or the
environment variable ``RCNMP_RAY_VERBOSE=1`` (:data:`VERBOSE_ENV`) let them through.

A node lost with the work it held is told apart from a rollout that kills its own process (see
:func:`node_lost`): an actor lost with its node is replaced and its candidates evaluated again,
and a sweep's run lost with its node is run again on another node (see
:func:`rcnmp_opt.running.sweep.run_sweep`); ``docs/ray.md`` has the details and what it costs.

>>> from rcnmp_opt.running.ray_backend import RayEvaluator  # importing never needs ray
"""

from __future__ import annotations

import logging
import math
import os
import socket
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
    "VERBOSE_ENV",
    "RayEvaluator",
    "init_ray",
    "node_lost",
    "ray_verbose",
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


VERBOSE_ENV = "RCNMP_RAY_VERBOSE"
"""The environment variable that lets Ray's own output through (``1``, ``true``, ``yes``, ``on``;
anything else, or unset: quiet), read when a call does not say (``verbose=None``)."""

_log = logging.getLogger("rcnmp_opt.ray")


def ray_verbose(verbose: bool | None = None) -> bool:
    """``verbose``, or when it is None what :data:`VERBOSE_ENV` says (unset: False)."""
    if verbose is not None:
        return bool(verbose)
    return os.environ.get(VERBOSE_ENV, "").strip().lower() in ("1", "true", "yes", "on")


def init_ray(
    address: str | None = None, *, verbose: bool | None = None, **init_kwargs: Any
) -> bool:
    """Connect to Ray unless already connected; True when this call connected (or started it).

    Args:
        address: a running cluster (``"auto"``, ``"host:6379"``, ``"ray://host:10001"``); None
            starts a new local Ray of this process's own (``ray.init(address="local")``), even
            when a cluster runs on this machine or ``RAY_ADDRESS`` is set: to join one, say so
            (``"auto"`` joins the one ``RAY_ADDRESS`` names, or the one running here).
        verbose: let Ray's banners, log lines and its workers' and raylets' output reach this
            process's terminal (None: :data:`VERBOSE_ENV` decides; default quiet). Applies to
            a connection made here; a Ray already connected is left as it was set up.
        init_kwargs: more arguments of ``ray.init`` (``num_cpus=2``, ``runtime_env=...``); an
            explicit ``log_to_driver`` or ``logging_level`` wins over ``verbose``.
    """
    ray = require_ray()
    if ray.is_initialized():
        return False
    loud = ray_verbose(verbose)
    kwargs: dict[str, Any] = {
        "log_to_driver": loud,
        "logging_level": logging.INFO if loud else logging.ERROR,
        **init_kwargs,
    }
    _route_raylet_messages(quiet=not loud)
    ray.init(address="local" if address is None else address, **kwargs)
    _reap_after_exit()
    return True


_ray_print: Any = None  # Ray's own printer of the messages its raylets publish to drivers


def _route_raylet_messages(quiet: bool) -> None:
    """Quiet: send the messages Ray's raylets publish to every driver ("a worker died", "the
    node ... has been marked dead", the tail of a dead raylet's log) to the ``rcnmp_opt.ray``
    logger (DEBUG) instead of this process's stdout, where ``ray.init(log_to_driver=False)``
    still prints them; verbose: Ray's printer. Best effort: a Ray without that printer is left
    as it is."""
    global _ray_print
    try:
        from ray._private import worker as ray_worker
    except ImportError:  # pragma: no cover - another layout of Ray
        return
    current = getattr(ray_worker, "print_to_stdstream", None)
    if current is None:
        return
    if _ray_print is None:
        _ray_print = current

    def to_logger(data: Any, *args: Any, **kwargs: Any) -> Any:
        if isinstance(data, Mapping) and data.get("pid") == "raylet":
            for line in data.get("lines", ()):
                _log.debug("(raylet) %s", line)
            return None
        return _ray_print(data, *args, **kwargs)

    ray_worker.print_to_stdstream = to_logger if quiet else _ray_print


def node_lost(node_id: str | None) -> bool:
    """Whether the Ray node ``node_id`` is gone: unknown to the cluster, marked dead there, or
    its raylet refuses connections (a killed raylet does at once; the cluster marks its node
    dead only after missed health checks, some seconds later). False when ``node_id`` is None
    or the cluster cannot be asked. Through Ray Client (``ray://``), where this process may not
    reach the nodes, only what the cluster says counts."""
    if not node_id:
        return False
    ray = require_ray()
    try:
        nodes = ray.nodes()
    except Exception:  # the cluster cannot be asked: say nothing is lost
        return False
    info = next((n for n in nodes if n.get("NodeID") == node_id), None)
    if info is None or not info.get("Alive", False):
        return True
    if _through_client():
        return False
    host, port = info.get("NodeManagerAddress"), info.get("NodeManagerPort")
    if not host or not port:
        return False
    try:
        with socket.create_connection((str(host), int(port)), timeout=3.0):
            return False
    except OSError:
        return True


def _through_client() -> bool:
    try:
        from ray.util.client import ray as client
    except ImportError:  # pragma: no cover
        return False
    try:
        return bool(client.is_connected())
    except Exception:  # pragma: no cover
        return False


def node_address(node_id: str | None) -> str:
    """The IP address of the Ray node ``node_id`` (``"?"`` when unknown), for messages."""
    if not node_id:
        return "?"
    try:
        nodes = require_ray().nodes()
    except Exception:
        return "?"
    info = next((n for n in nodes if n.get("NodeID") == node_id), None)
    return str(info.get("NodeManagerAddress", "?")) if info else "?"


def this_node() -> str | None:
    """The id of the Ray node this process runs on (None without Ray or outside it)."""
    try:
        import ray

        return str(ray.get_runtime_context().get_node_id())
    except Exception:
        return None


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

_reapers: list[int] = []  # the write ends of their stdin pipes, open as long as this process lives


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
    # Spawned without a Popen object, which would warn at exit that it is still running: it is
    # meant to. Both pipe ends are close-on-exec; the reaper gets the read end as its stdin.
    read, write = os.pipe()
    to_null = (os.O_WRONLY, 0)
    actions = [
        (os.POSIX_SPAWN_DUP2, read, 0),
        (os.POSIX_SPAWN_OPEN, 1, os.devnull, *to_null),
        (os.POSIX_SPAWN_OPEN, 2, os.devnull, *to_null),
    ]
    argv = [sys.executable, "-c", _REAPER, *roots]
    try:
        os.posix_spawn(sys.executable, argv, os.environ, file_actions=actions, setsid=True)
    except OSError:  # best effort
        os.close(write)
        return
    finally:
        os.close(read)
    _reapers.append(write)


# ---------------------------------------------------------------------------------- actors


class _EnvActor:
    """A Ray actor's state: one environment, rebuilt only when the run (``spec.key``) changes."""

    def __init__(self) -> None:
        self._key: str | None = None
        self._env: Any = None

    def setup(self, spec: EnvSpec) -> tuple[str | None, str | None]:
        """Build the environment of ``spec``: the error message when that failed (else None),
        and the id of the node this actor runs on."""
        node = this_node()
        if self._key == spec.key:
            return None, node
        if self._env is not None:
            try:
                self._env.close()
            except Exception:  # closing the previous run's env is best effort
                pass
        self._key, self._env = None, None
        try:
            self._env = make_env(spec)
        except Exception as exc:
            return f"{type(exc).__name__}: {exc}", node
        self._key = spec.key
        return None, node

    def evaluate(self, trajectories: Sequence[np.ndarray], seeds: Sequence[int]) -> list[Outcome]:
        """Rollouts one after the other (see :func:`rcnmp_opt.running.evaluation.evaluate_one`)."""
        return [evaluate_one(self._env, t, s) for t, s in zip(trajectories, seeds, strict=True)]


def _timed_out(candidate_id: int, timeout: float) -> Outcome:
    return Outcome(
        math.nan,
        False,
        {},
        f"the rollout of candidate {candidate_id} ran past the rollout timeout of {timeout:g} s; "
        "its Ray actor was killed and replaced",
    )


class RayEvaluator:
    """Evaluates a run's generations on long-lived Ray actors (a :class:`PopulationBackend`).

    Each actor builds the run's environment once and keeps it; candidates go in chunks to
    whichever actor is free (``in_flight`` chunks queued per actor to hide the round trip) and
    outcomes come back in candidate order. A rollout that raises or gives NaN/inf is a failed
    outcome, as everywhere.

    An actor that dies is replaced, and what happens to the candidates it held depends on why:

    - its node is gone (the node's raylet was killed, the machine left the cluster; see
      :func:`node_lost`): the candidates are evaluated again on the other actors, as if nothing
      had happened (same outcomes, nothing told failed), while its replacement starts wherever
      the cluster has room; a candidate lost that way more than ``max_node_retries`` times is
      an :class:`EvaluationError`;
    - its node is alive (a simulator that kills its process): the candidates it held are
      evaluated again one at a time, so the one that kills its actor is identified and told
      failed (``"the Ray actor died while evaluating candidate <id>"``), and the others count.

    With ``rollout_timeout``, candidates go one per call, and one still running after that many
    seconds is told failed, its actor killed and replaced (the calls queued behind it go to the
    other actors). :meth:`close` kills the actors; ``optimize(..., backend="ray")`` closes the
    evaluator it made when the run ends, however it ends.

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
        max_node_retries: times a candidate may be lost with its actor's node and evaluated
            again (>= 0).
        verbose: when this evaluator starts or joins Ray, let Ray's own output through (see
            :func:`init_ray`; None: :data:`VERBOSE_ENV` decides).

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
        max_node_retries: int = 3,
        verbose: bool | None = None,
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
        if (
            not isinstance(max_node_retries, int)
            or isinstance(max_node_retries, bool)
            or max_node_retries < 0
        ):
            raise ValueError(
                f"max_node_retries must be a non-negative integer, got {max_node_retries!r}"
            )
        self._ray = require_ray()
        self.requested_actors = None if num_actors is None else int(num_actors)
        self.address = address
        self.actor_options = {"num_cpus": 1, **dict(actor_options or {})}
        self.in_flight = in_flight
        self.chunk_size = chunk_size
        self.start_timeout_s = float(start_timeout_s)
        self.rollout_timeout = check_rollout_timeout(rollout_timeout)
        self.max_node_retries = max_node_retries
        self.verbose = verbose
        self.nodes_lost = 0
        """Actors lost with their node so far (each replaced, its candidates evaluated again)."""
        self._actors: list[Any] = []
        self._nodes: list[str | None] = []  # the node of each actor (None: not known yet)
        self._starting: dict[int, Any] = {}  # slot -> setup call of a replacement not yet ready
        self._restarts = 0  # replacements that died before they were ready, in a row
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

    def _setup(self, slots: Sequence[int], spec: EnvSpec) -> None:
        ray = self._ray
        refs = [self._actors[s].setup.remote(spec) for s in slots]
        try:
            answers = ray.get(refs, timeout=self.start_timeout_s)
        except ray.exceptions.GetTimeoutError:
            free = ray.available_resources().get("CPU", 0)
            raise EvaluationError(
                f"{len(slots)} Ray actor(s) did not start and build {spec.make!r} within "
                f"{self.start_timeout_s:g} s (free CPUs on the cluster: {free:g}); ask for fewer "
                "actors or add nodes"
            ) from None
        except ray.exceptions.RayError as exc:
            raise EvaluationError(
                f"a Ray actor failed while building the environment: {exc}"
            ) from exc
        for slot, (error, node) in zip(slots, answers, strict=True):
            if error is not None:  # not a failing rollout: every candidate would fail the same
                raise EvaluationError(f"a Ray actor could not build the environment: {error}")
            self._nodes[slot] = node

    def _ensure(self, spec: EnvSpec) -> None:
        if not self._actors:
            self._started_ray = init_ray(self.address, verbose=self.verbose) or self._started_ray
            n = self.requested_actors
            if n is None:
                per_actor = float(self.actor_options.get("num_cpus", 1)) or 1.0
                free = self._ray.available_resources().get("CPU", 0.0)
                n = max(1, int(free // per_actor))
            self._actors = [self._new_actor() for _ in range(n)]
            self._nodes = [None] * n
            self._spec = None
        if self._spec is None or self._spec.key != spec.key:
            if self._starting:  # replacements of lost actors still waiting for room: dropped
                for slot in sorted(self._starting, reverse=True):
                    self._kill(self._actors.pop(slot))
                    self._nodes.pop(slot)
                self._starting = {}
                if not self._actors:
                    self._actors, self._nodes = [self._new_actor()], [None]
            self._setup(range(len(self._actors)), spec)
            self._spec = spec

    def _kill(self, actor: Any) -> None:
        try:
            self._ray.kill(actor)
        except Exception:  # already gone, or Ray shut down under us
            pass

    def _replace(self, slot: int, spec: EnvSpec) -> None:
        """A fresh actor (environment built) in place of the dead one at ``slot``."""
        self._kill(self._actors[slot])
        self._actors[slot] = self._new_actor()
        self._nodes[slot] = None
        self._setup([slot], spec)

    def _restart(self, slot: int, spec: EnvSpec) -> None:
        """A fresh actor in place of one lost with its node, without waiting for it to start
        (the cluster may have no room until a node joins): the slot gets work once its
        environment is built (:meth:`_started`)."""
        self._kill(self._actors[slot])
        self._actors[slot] = self._new_actor()
        self._nodes[slot] = None
        self._starting[slot] = self._actors[slot].setup.remote(spec)

    def _started(self, slot: int, spec: EnvSpec) -> None:
        """The replacement at ``slot`` answered its setup call (it is ready, or restarted when
        it was lost with a node again)."""
        ray = self._ray
        ref = self._starting.pop(slot)
        try:
            error, node = ray.get(ref)
        except ray.exceptions.RayActorError as exc:
            self._restarts += 1
            if self._restarts > self.max_node_retries:
                raise EvaluationError(
                    f"the Ray actors that replace those lost with their nodes died before they "
                    f"were ready {self._restarts} times in a row: {exc}"
                ) from exc
            self._restart(slot, spec)
            return
        except ray.exceptions.RayError as exc:
            raise EvaluationError(
                f"a Ray actor failed while building the environment: {exc}"
            ) from exc
        if error is not None:
            raise EvaluationError(f"a Ray actor could not build the environment: {error}")
        self._restarts = 0
        self._nodes[slot] = node

    def _ready_slot(self, spec: EnvSpec) -> int:
        """A slot whose actor is ready, waiting for a replacement to start if none is."""
        while True:
            ready = [s for s in range(len(self._actors)) if s not in self._starting]
            if ready:
                return ready[0]
            self._wait_for_start(spec)

    def _wait_for_start(self, spec: EnvSpec) -> None:
        refs = {ref: slot for slot, ref in self._starting.items()}
        done, _ = self._ray.wait(list(refs), num_returns=1, timeout=self.start_timeout_s)
        if not done:
            free = self._ray.available_resources().get("CPU", 0)
            raise EvaluationError(
                f"no Ray actor could be started in place of those lost with their nodes within "
                f"{self.start_timeout_s:g} s (free CPUs on the cluster: {free:g}); add nodes"
            )
        self._started(refs[done[0]], spec)

    def _lost_with_node(self, slot: int, exc: BaseException) -> bool:
        """Whether the actor at ``slot`` died with its node (not by its own rollout)."""
        unavailable = getattr(self._ray.exceptions, "ActorUnavailableError", ())
        return isinstance(exc, unavailable) or node_lost(self._nodes[slot])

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
            EvaluationError: the actors cannot start or build the environment, a candidate was
                lost with its actor's node more than ``max_node_retries`` times, or Ray failed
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
        crashed: list[int] = []  # held by an actor that died on a live node: one at a time below
        losses = [0] * n  # times each candidate was lost with a node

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
            while slot not in self._starting and todo and len(queues[slot]) < self.in_flight:
                submit(slot)

        def drop(slot: int) -> list[range]:
            """Forget the calls queued on ``slot``; their chunks."""
            chunks = [running.pop(r)[1] for r in queues[slot]]
            queues[slot].clear()
            return chunks

        def lose_node(slot: int, chunks: list[range]) -> None:
            """The actor at ``slot`` went with its node: its chunks are evaluated again."""
            self.nodes_lost += 1
            for i in (i for c in chunks for i in c):
                losses[i] += 1
                if losses[i] > self.max_node_retries:
                    raise EvaluationError(
                        f"candidate {candidate_ids[i]} was lost with the node of its Ray actor "
                        f"{losses[i]} times (max_node_retries={self.max_node_retries})"
                    )
            todo.extendleft(reversed(chunks))
            self._restart(slot, spec)
            for other in queues:
                refill(other)

        for _ in range(self.in_flight):
            for slot in range(len(self._actors)):
                if todo and slot not in self._starting:
                    submit(slot)
        while running or (todo and self._starting):
            setups = {ref: slot for slot, ref in self._starting.items()}
            busy = [s for s, q in queues.items() if q]
            wait = None
            if timeout is not None and busy:
                first = min(since[s] for s in busy)
                wait = max(0.0, first + timeout - time.monotonic())
            elif not running:  # only replacements starting
                wait = self.start_timeout_s
            done, _ = ray.wait([*running, *setups], num_returns=1, timeout=wait)
            now = time.monotonic()
            if not done:
                if not running:
                    free = ray.available_resources().get("CPU", 0)
                    raise EvaluationError(
                        f"no Ray actor could be started in place of those lost with their nodes "
                        f"within {self.start_timeout_s:g} s (free CPUs on the cluster: {free:g}); "
                        "add nodes"
                    )
                assert timeout is not None  # a rollout past the timeout: fail it, replace its actor
                for slot in [s for s in busy if now >= since[s] + timeout]:
                    hung, *rest = drop(slot)
                    for i in hung:
                        results[i] = _timed_out(candidate_ids[i], timeout)
                    todo.extendleft(reversed(rest))
                    self._replace(slot, spec)
                    refill(slot)
                continue
            (ref,) = done
            if ref in setups:
                self._started(setups[ref], spec)
                for slot in queues:
                    refill(slot)
                continue
            slot, chunk = running.pop(ref)
            queues[slot].remove(ref)
            since[slot] = now
            try:
                outcomes = ray.get(ref)
            except ray.exceptions.RayActorError as exc:
                # The actor died: every chunk queued on it is lost.
                chunks = [chunk, *drop(slot)]
                if self._lost_with_node(slot, exc):
                    lose_node(slot, chunks)
                else:  # evaluated again one at a time below, to find the candidate
                    crashed += [i for c in chunks for i in c]
                    self._replace(slot, spec)
            except ray.exceptions.RayError as exc:
                ids = ", ".join(str(candidate_ids[i]) for i in chunk)
                raise EvaluationError(f"evaluating candidates {ids} failed on Ray: {exc}") from exc
            else:
                for i, outcome in zip(chunk, outcomes, strict=True):
                    results[i] = outcome
            refill(slot)
        for i in sorted(crashed):  # one at a time: the candidate that kills its actor is found
            results[i] = self._alone(spec, candidate_ids[i], trajectories[i], int(seeds[i]))
        return [r for r in results if r is not None]

    def _alone(
        self, spec: EnvSpec, candidate_id: int, trajectory: np.ndarray, seed: int
    ) -> Outcome:
        """One candidate on its own actor: its outcome, or a failed one naming it when it kills
        that actor on a live node (or runs past the rollout timeout)."""
        ray = self._ray
        timeout = self.rollout_timeout
        for _ in range(self.max_node_retries + 1):
            slot = self._ready_slot(spec)
            ref = self._actors[slot].evaluate.remote([trajectory], [seed])
            try:
                (outcome,) = ray.get(ref, timeout=timeout)
                return outcome
            except ray.exceptions.GetTimeoutError:
                assert timeout is not None
                self._replace(slot, spec)
                return _timed_out(candidate_id, timeout)
            except ray.exceptions.RayActorError as exc:
                if self._lost_with_node(slot, exc):
                    self.nodes_lost += 1
                    self._restart(slot, spec)
                    continue
                self._replace(slot, spec)
                return Outcome(
                    math.nan,
                    False,
                    {},
                    f"the Ray actor died while evaluating candidate {candidate_id}",
                )
        raise EvaluationError(
            f"candidate {candidate_id} was lost with the node of its Ray actor "
            f"{self.max_node_retries + 1} times (max_node_retries={self.max_node_retries})"
        )

    def close(self) -> None:
        """Stop the actors (and the Ray this evaluator started); it can be used again after."""
        for actor in self._actors:
            self._kill(actor)
        self._actors, self._nodes, self._starting, self._spec = [], [], {}, None
        if self._started_ray:
            self._ray.shutdown()
            self._started_ray = False
