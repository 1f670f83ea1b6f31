"""Run folders: the one place that names their files and reads and writes them.

A run folder (written by :func:`rcnmp_opt.running.runner.optimize`)::

    config.json       algorithm, every optimizer setting, env id + kwargs, version, seed, budget
    history.jsonl     one JSON row per generation, appended whole + fsync (a torn last line is
                      what a kill mid-write leaves; readers drop it)
    best.npy          the best reference trajectory so far, (T, d) float64 (atomic)
    population.npz    the last generation: trajectories, executed paths, rewards (atomic)
    checkpoint.pt     optimizer + runner state after the last generation (atomic, written last)
    job.json          only in sweeps: the job that made the run, the code and the machine it
                      ran on (:mod:`rcnmp_opt.running.sweep`)
    .lock             the writer's lock (:func:`lock_run`), held for the run's life

Every write but the history's is atomic (a temporary file renamed over the target), so a
killed run leaves each file old or new, whole. New files get the mode ``0o666`` less the umask.

One writer at a time: :func:`~rcnmp_opt.running.runner.optimize` holds an exclusive
``flock`` on ``.lock`` while it runs; another writer (a fresh run or a resume) is refused at
once with :class:`RunLockedError`, naming the PID that holds it. The kernel releases the lock
when its process ends, however it ends, so a lock left by a killed run never blocks. The file
itself stays (removing it would let two writers lock two different files).
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import stat
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rcnmp_opt.core import checkpoint
from rcnmp_opt.core.optimizer import Candidate

__all__ = [
    "BEST_FILE",
    "CHECKPOINT_FILE",
    "CONFIG_FILE",
    "HISTORY_FILE",
    "JOB_FILE",
    "LOCK_FILE",
    "POPULATION_FILE",
    "RUN_FILES",
    "RUN_FORMAT",
    "ResumeError",
    "RunData",
    "RunFolderError",
    "RunLock",
    "RunLockedError",
    "append_history",
    "describe_files",
    "find_runs",
    "holds_run",
    "is_run_dir",
    "jsonable",
    "load_checkpoint",
    "load_run",
    "lock_run",
    "read_files",
    "read_history",
    "remove_temporaries",
    "save_best",
    "save_checkpoint",
    "save_population",
    "write_config",
    "write_files",
    "write_history",
]

RUN_FORMAT = "rcnmp_opt.run/1"
CONFIG_FILE = "config.json"
HISTORY_FILE = "history.jsonl"
BEST_FILE = "best.npy"
POPULATION_FILE = "population.npz"
CHECKPOINT_FILE = "checkpoint.pt"
JOB_FILE = "job.json"
LOCK_FILE = ".lock"
RUN_FILES = (CONFIG_FILE, HISTORY_FILE, BEST_FILE, POPULATION_FILE, CHECKPOINT_FILE)
"""The files of a run, in the order a copy writes them (the checkpoint last)."""


# ---------------------------------------------------------------------------------- errors


class RunFolderError(ValueError):
    """A run folder that cannot be used as asked; the message says what is there and what to
    do (a ``ValueError``: the command line prints it as one error line, exit 2)."""


class RunLockedError(RunFolderError):
    """Another process is writing the run folder (it holds :data:`LOCK_FILE`).

    Attributes:
        folder: the run folder.
        pid: the PID of the holder, or None when it could not be read.
    """

    def __init__(self, message: str, folder: Path, pid: int | None) -> None:
        super().__init__(message)
        self.folder, self.pid = folder, pid


class ResumeError(RunFolderError):
    """A resume refused: run files without a usable checkpoint, files of another run, or a
    budget below what the run has already spent."""


# ---------------------------------------------------------------------------------- the lock


class RunLock:
    """An exclusive ``flock`` on a run folder's :data:`LOCK_FILE` (see the module docstring);
    :meth:`release` (or the end of the process) lets it go. A context manager."""

    def __init__(self, folder: Path, fd: int) -> None:
        self.folder, self._fd = folder, fd

    @property
    def held(self) -> bool:
        return self._fd >= 0

    def release(self) -> None:
        """Let the lock go (idempotent)."""
        if self._fd >= 0:
            fd, self._fd = self._fd, -1
            os.close(fd)  # closing the only descriptor of the open file releases its flock

    def __enter__(self) -> RunLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def lock_run(folder: str | os.PathLike[str]) -> RunLock:
    """Lock the run folder ``folder`` (which must exist) for this process's writes.

    Raises:
        RunLockedError: another process (or another lock of this one) holds it; names its PID.
        OSError: the lock file cannot be created (a read-only folder, say).
    """
    import fcntl

    folder = Path(folder)
    path = folder / LOCK_FILE
    fd = os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        pid = _lock_holder(path)
        who = f"PID {pid}" if pid is not None else "another process (its PID is not written yet)"
        raise RunLockedError(
            f"{folder} is in use: {who} is writing this run (it holds {path}). Wait for it to "
            "end or stop it, or choose another folder",
            folder,
            pid,
        ) from None
    except BaseException:
        os.close(fd)
        raise
    with contextlib.suppress(OSError):  # the PID, for the message of a refused writer
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return RunLock(folder, fd)


def _lock_holder(path: Path) -> int | None:
    """The PID written in a lock file, read a few times (the holder writes it just after it
    locks)."""
    import time

    for _ in range(20):
        try:
            text = path.read_text().strip()
        except OSError:
            return None
        if text.isdigit():
            return int(text)
        time.sleep(0.005)
    return None


# ---------------------------------------------------------------------------------- values


def jsonable(x: Any) -> Any:
    """``x`` as plain JSON values (tuples as lists, numpy scalars as numbers, others by repr)."""
    return json.loads(json.dumps(x, default=lambda o: o.item() if hasattr(o, "item") else repr(o)))


def finite_or_none(x: float) -> float | None:
    """``x`` for JSON: None when it is not finite."""
    return float(x) if math.isfinite(x) else None


# ---------------------------------------------------------------------------------- writing


def write_config(folder: Path, config: Mapping[str, Any]) -> None:
    checkpoint.atomic_write_bytes(
        folder / CONFIG_FILE, (json.dumps(config, indent=2) + "\n").encode()
    )


def write_history(folder: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    """Replace ``history.jsonl`` with exactly ``rows`` (atomic)."""
    body = b"".join((json.dumps(row) + "\n").encode() for row in rows)
    checkpoint.atomic_write_bytes(folder / HISTORY_FILE, body)


def append_history(folder: Path, row: Mapping[str, Any]) -> None:
    """Append one row as one write of a whole line, then fsync."""
    line = (json.dumps(row) + "\n").encode()
    with open(folder / HISTORY_FILE, "ab") as f:
        f.write(line)
        f.flush()
        os.fsync(f.fileno())


def save_best(folder: Path, trajectory: np.ndarray) -> None:
    buf = io.BytesIO()
    np.save(buf, trajectory, allow_pickle=False)
    checkpoint.atomic_write_bytes(folder / BEST_FILE, buf.getvalue())


def _scalar_infos(infos: Sequence[Mapping[str, Any]], failed: np.ndarray) -> dict[str, np.ndarray]:
    """``info_<key>`` arrays (N,) of the info entries that are numbers or bools in every rollout
    that did not fail (failed rollouts: NaN, or False for bools)."""
    ok = [i for i, f in zip(infos, failed, strict=True) if not f]
    out: dict[str, np.ndarray] = {}
    for key in ok[0] if ok else ():
        values = [i.get(key) for i in ok]
        if all(isinstance(v, (bool, np.bool_)) for v in values):
            out[f"info_{key}"] = np.array(
                [not f and bool(i.get(key)) for i, f in zip(infos, failed, strict=True)],
                dtype=bool,
            )
        elif all(isinstance(v, (int, float, np.integer, np.floating)) for v in values):
            out[f"info_{key}"] = np.array(
                [np.nan if f else float(i[key]) for i, f in zip(infos, failed, strict=True)]
            )
    return out


def save_population(
    folder: Path,
    generation: int,
    candidates: Sequence[Candidate],
    rewards: np.ndarray,
    infos: Sequence[Mapping[str, Any]],
    failed: np.ndarray,
    success: np.ndarray,
) -> None:
    """``population.npz``: the generation's candidates, executed paths and outcomes."""
    trajs = np.stack([np.asarray(c.trajectory) for c in candidates])
    executed = np.full(trajs.shape, np.nan)
    for i, info in enumerate(infos):
        e = info.get("executed")
        if e is not None and np.shape(e) == trajs.shape[1:]:
            executed[i] = e
    arrays: dict[str, Any] = dict(
        _scalar_infos(infos, failed),
        generation=np.int64(generation),
        ids=np.array([c.id for c in candidates], dtype=np.int64),
        origins=np.array([c.origin for c in candidates], dtype=str),
        trajectories=trajs,
        executed=executed,
        rewards=np.asarray(rewards, dtype=np.float64),
        success=np.asarray(success, dtype=bool),
        failed=np.asarray(failed, dtype=bool),
    )
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    checkpoint.atomic_write_bytes(folder / POPULATION_FILE, buf.getvalue())


def save_checkpoint(folder: Path, state: Mapping[str, Any]) -> None:
    checkpoint.save({"format": RUN_FORMAT, **state}, folder / CHECKPOINT_FILE)


def load_checkpoint(folder: Path) -> dict[str, Any]:
    """The run checkpoint of ``folder``; :class:`~rcnmp_opt.CheckpointError` when unusable."""
    path = folder / CHECKPOINT_FILE
    state = checkpoint.load(path)
    if not isinstance(state, dict) or state.get("format") != RUN_FORMAT:
        raise checkpoint.CheckpointError(f"{path} is not a run checkpoint ({RUN_FORMAT})")
    return state


def remove_temporaries(folder: Path) -> list[str]:
    """Delete the temporary files of writes a crash interrupted; their names."""
    names = []
    for stale in sorted(folder.glob(".*.tmp")):
        stale.unlink()
        names.append(stale.name)
    return names


def read_files(folder: Path) -> dict[str, bytes]:
    """The run's files as bytes, to ship a run between machines."""
    return {n: (folder / n).read_bytes() for n in RUN_FILES if (folder / n).is_file()}


def write_files(folder: Path, files: Mapping[str, bytes]) -> None:
    """Write shipped run files, the checkpoint last (a folder with it is consistent)."""
    folder.mkdir(parents=True, exist_ok=True)
    for name in sorted(files, key=lambda n: n == CHECKPOINT_FILE):
        checkpoint.atomic_write_bytes(folder / name, files[name])


# ---------------------------------------------------------------------------------- reading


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


def describe_files(folder: Path) -> str:
    """What a folder holds of a run, in words: ``"config.json (cmaes, seed 0), history.jsonl
    (2 rows), best.npy, checkpoint.pt (a symbolic link to x, which does not exist)"``."""
    parts = []
    for name in RUN_FILES:
        path = folder / name
        if not (path.exists() or path.is_symlink()):
            continue
        note = ""
        if path.is_symlink():
            target = os.readlink(path)
            note = (
                f"a symbolic link to {target}"
                if path.exists()
                else f"a symbolic link to {target}, which does not exist"
            )
        elif not path.is_file():
            note = _kind(path)
        elif name == HISTORY_FILE:
            with contextlib.suppress(OSError, ValueError):
                rows, _ = read_history(path)
                note = f"{len(rows)} row{'s' if len(rows) != 1 else ''}"
        elif name == CONFIG_FILE:
            with contextlib.suppress(OSError, ValueError, AttributeError):
                config = json.loads(path.read_text())
                note = f"{config.get('algorithm')}, seed {config.get('seed')}"
        parts.append(f"{name} ({note})" if note else name)
    return ", ".join(parts) if parts else "no run files"


def _kind(path: Path) -> str:
    try:
        mode = path.stat().st_mode
    except OSError as exc:
        return f"unreadable: {exc.strerror}"
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    return "not a regular file"


def holds_run(folder: Path) -> bool:
    """Whether ``folder`` holds any file of a run."""
    return any((folder / f).exists() or (folder / f).is_symlink() for f in RUN_FILES)


def is_run_dir(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` holds a readable run (``config.json`` and ``history.jsonl``)."""
    p = Path(path)
    return (p / CONFIG_FILE).is_file() and (p / HISTORY_FILE).is_file()


def find_runs(root: str | os.PathLike[str]) -> list[Path]:
    """Every run folder at or below ``root``, sorted by path."""
    root = Path(root)
    if is_run_dir(root):
        return [root]
    return sorted(p.parent for p in root.rglob(CONFIG_FILE) if is_run_dir(p.parent))


@dataclass
class RunData:
    """One run folder's content.

    Attributes:
        path: the folder.
        config: ``config.json``.
        history: the rows of ``history.jsonl`` (a torn last line left out).
        population: the arrays of ``population.npz`` (``trajectories`` (N, T, d), ``executed``
            (N, T, d), ``rewards`` (N,), ``success`` (N,), ``failed`` (N,), ``ids``,
            ``origins``, ``generation``), or None.
        best: ``best.npy``, shape (T, d), or None.
    """

    path: Path
    config: dict[str, Any]
    history: list[dict[str, Any]]
    population: dict[str, np.ndarray] | None
    best: np.ndarray | None

    @property
    def env_id(self) -> str:
        return str(self.config.get("env", {}).get("id"))

    @property
    def algorithm(self) -> str:
        return str(self.config.get("algorithm"))

    @property
    def seed(self) -> int | None:
        return self.config.get("seed")

    @property
    def evaluations(self) -> int:
        return int(self.history[-1]["evaluations"]) if self.history else 0

    @property
    def best_reward(self) -> float:
        value = self.history[-1]["best_reward"] if self.history else None
        return -math.inf if value is None else float(value)

    @property
    def first_success(self) -> int | None:
        return self.history[-1].get("first_success") if self.history else None

    @property
    def wall_time(self) -> float:
        """Seconds the run took (resumed runs: all their sessions)."""
        return float(self.history[-1]["wall_time"]) if self.history else 0.0


def load_run(path: str | os.PathLike[str], *, population: bool = True) -> RunData:
    """Read a run folder; ``ValueError`` if it is not one. ``population=False`` skips the
    largest file."""
    p = Path(path)
    if not is_run_dir(p):
        raise ValueError(f"{p} is not a run folder (no {CONFIG_FILE} and {HISTORY_FILE})")
    config = json.loads((p / CONFIG_FILE).read_text())
    history, _ = read_history(p / HISTORY_FILE)
    pop = None
    if population and (p / POPULATION_FILE).is_file():
        with np.load(p / POPULATION_FILE, allow_pickle=False) as z:
            pop = {k: z[k] for k in z.files}
    best = np.load(p / BEST_FILE, allow_pickle=False) if (p / BEST_FILE).is_file() else None
    return RunData(p, config, history, pop, best)
