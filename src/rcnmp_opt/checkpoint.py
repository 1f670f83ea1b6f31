"""Checkpoint files that load without running code.

A state (nested dicts and lists of plain Python values, numpy arrays and torch tensors) is split
into a JSON document and a flat table of tensors, and written with ``torch.save``. Loading uses
``torch.load(weights_only=True)``, whose unpickler accepts tensors and primitive containers only,
so a file carrying a pickled object is refused before anything in it runs. Writes are atomic: a
temporary file in the same folder is flushed, fsynced and renamed over the target.
"""

from __future__ import annotations

import json
import os
import tempfile
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = [
    "FORMAT",
    "CheckpointError",
    "atomic_write_bytes",
    "check_compatible",
    "decode",
    "encode",
    "load",
    "package_version",
    "save",
]

FORMAT = "rcnmp_opt.checkpoint/1"


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used: unreadable, corrupted, edited or incompatible."""


def package_version() -> str:
    try:
        return metadata.version("rcnmp-opt")
    except metadata.PackageNotFoundError:  # running from a source tree
        return "0+unknown"


def encode(state: Any) -> tuple[str, dict[str, torch.Tensor]]:
    """``state`` as a JSON document plus the tensors it refers to by key."""
    tensors: dict[str, torch.Tensor] = {}

    def walk(x: Any) -> Any:
        if isinstance(x, torch.Tensor):
            key = f"t{len(tensors)}"
            tensors[key] = x.detach().cpu().clone()
            return {"__tensor__": key}
        if isinstance(x, np.ndarray):
            if x.dtype == object:
                raise TypeError("object arrays cannot be saved in a checkpoint")
            key = f"t{len(tensors)}"
            tensors[key] = torch.from_numpy(np.ascontiguousarray(x).copy())
            return {"__ndarray__": key}
        if isinstance(x, dict):
            bad = [k for k in x if not isinstance(k, str)]
            if bad:
                raise TypeError(f"checkpoint dict keys must be strings, got {bad[0]!r}")
            return {k: walk(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [walk(v) for v in x]
        if isinstance(x, (np.bool_, np.integer, np.floating)):
            return x.item()
        if x is None or isinstance(x, (bool, int, float, str)):
            return x
        raise TypeError(f"cannot save a {type(x).__name__} in a checkpoint")

    return json.dumps(walk(state)), tensors


def decode(document: str, tensors: dict[str, torch.Tensor]) -> Any:
    """The inverse of :func:`encode`."""

    def walk(x: Any) -> Any:
        if isinstance(x, dict):
            if set(x) == {"__tensor__"}:
                return tensors[x["__tensor__"]].clone()
            if set(x) == {"__ndarray__"}:
                return tensors[x["__ndarray__"]].numpy().copy()
            return {k: walk(v) for k, v in x.items()}
        if isinstance(x, list):
            return [walk(v) for v in x]
        return x

    return walk(json.loads(document))


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` so that a crash leaves the old file or the new one, whole."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def save(state: Any, path: str | os.PathLike[str]) -> None:
    """Write ``state`` to ``path`` atomically."""
    import io

    document, tensors = encode(state)
    buf = io.BytesIO()
    torch.save({"format": FORMAT, "state": document, "tensors": tensors}, buf)
    atomic_write_bytes(path, buf.getvalue())


def load(path: str | os.PathLike[str]) -> Any:
    """Read a state written by :func:`save`; any problem raises :class:`CheckpointError`."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many kinds on corrupted or unsafe files
        raise CheckpointError(
            f"checkpoint {path} cannot be read safely (truncated, corrupted or not written by "
            f"rcnmp_opt): {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
        ) from None
    if not isinstance(raw, dict) or raw.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {path} is not an {FORMAT} file")
    try:
        tensors = raw["tensors"]
        if not isinstance(tensors, dict) or not all(
            isinstance(t, torch.Tensor) for t in tensors.values()
        ):
            raise TypeError("tensor table is malformed")
        return decode(raw["state"], tensors)
    except Exception as exc:
        raise CheckpointError(
            f"checkpoint {path} is corrupted or was edited: {type(exc).__name__}: {exc}"
        ) from None


def check_compatible(
    state: Any,
    algorithm: str,
    shape: tuple[int, int] | None,
    *,
    path: Any = None,
) -> None:
    """Refuse a state of another algorithm, trajectory shape or package format."""
    where = f"checkpoint {path}" if path is not None else "state"
    if not isinstance(state, dict):
        raise CheckpointError(f"{where} is not a dict")
    if state.get("format") != FORMAT:
        raise CheckpointError(f"{where} has format {state.get('format')!r}, expected {FORMAT!r}")
    if state.get("algorithm") != algorithm:
        raise CheckpointError(
            f"{where} was written by algorithm {state.get('algorithm')!r}, not {algorithm!r}"
        )
    if shape is not None and tuple(state.get("shape", ())) != tuple(shape):
        raise CheckpointError(
            f"{where} holds trajectories of shape {tuple(state.get('shape', ()))}, "
            f"this optimizer uses {tuple(shape)}"
        )
