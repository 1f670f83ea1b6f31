"""Checkpoint files that load without running code.

A state (nested dicts and lists of plain Python values, numpy arrays and torch tensors) is split
into a JSON document and a flat table of tensors, and written with ``torch.save``. Loading uses
``torch.load(weights_only=True)``, whose unpickler accepts tensors and primitive containers only,
so a file carrying a pickled object is refused before anything in it runs. A header with the
SHA-256 of the payload catches truncation, bit flips and edits made without rewriting it. Writes are
atomic: a temporary file in the same folder is flushed, fsynced and renamed over the target.
A checkpoint written by a package version with another ``major.minor`` (before 1.0: another
minor) is refused, since the layout of an optimizer's state may change between them.
"""

from __future__ import annotations

import hashlib
import io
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

FORMAT = "rcnmp_opt.core.checkpoint/1"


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
            tensors[key] = torch.from_numpy(np.ascontiguousarray(x).reshape(x.shape).copy())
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


_MAGIC = b"RCNMPCKPT1 "


def save(state: Any, path: str | os.PathLike[str]) -> None:
    """Write ``state`` to ``path`` atomically: a header with the payload's SHA-256, then the
    ``torch.save`` payload."""
    document, tensors = encode(state)
    buf = io.BytesIO()
    torch.save({"format": FORMAT, "state": document, "tensors": tensors}, buf)
    payload = buf.getvalue()
    digest = hashlib.sha256(payload).hexdigest().encode()
    atomic_write_bytes(path, _MAGIC + digest + b"\n" + payload)


def load(path: str | os.PathLike[str]) -> Any:
    """Read a state written by :func:`save`; any problem raises :class:`CheckpointError`."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    data = path.read_bytes()
    header, _, payload = data.partition(b"\n")
    if not header.startswith(_MAGIC):
        raise CheckpointError(f"checkpoint {path} is not an rcnmp_opt checkpoint (no header)")
    if header[len(_MAGIC) :] != hashlib.sha256(payload).hexdigest().encode():
        raise CheckpointError(
            f"checkpoint {path} is truncated, corrupted or was edited: its checksum does not "
            "match its contents"
        )
    try:
        raw = torch.load(io.BytesIO(payload), map_location="cpu", weights_only=True)
    except Exception as exc:  # an unsafe payload: refused by the weights-only unpickler
        first = str(exc).splitlines()[0] if str(exc) else ""
        raise CheckpointError(
            f"checkpoint {path} cannot be read safely: {type(exc).__name__}: {first}"
        ) from None
    try:
        if not isinstance(raw, dict) or raw.get("format") != FORMAT:
            raise TypeError(f"not an {FORMAT} payload")
        tensors, document = raw["tensors"], raw["state"]
        if not isinstance(tensors, dict) or not all(
            isinstance(t, torch.Tensor) for t in tensors.values()
        ):
            raise TypeError("tensor table is malformed")
        return decode(document, tensors)
    except Exception as exc:
        raise CheckpointError(
            f"checkpoint {path} is malformed: {type(exc).__name__}: {exc}"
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
    written = str(state.get("package_version", ""))
    if _series(written) != _series(package_version()):
        raise CheckpointError(
            f"{where} was written by rcnmp-opt {written or '(unknown)'}, which is incompatible "
            f"with this rcnmp-opt {package_version()} (another major.minor series)"
        )
    if shape is not None and tuple(state.get("shape", ())) != tuple(shape):
        raise CheckpointError(
            f"{where} holds trajectories of shape {tuple(state.get('shape', ()))}, "
            f"this optimizer uses {tuple(shape)}"
        )


def _series(version: str) -> tuple[str, ...]:
    """``"0.1.0.dev0"`` -> ``("0", "1")``: versions that share a checkpoint layout."""
    return tuple(version.split("+")[0].split(".")[:2])
