"""Checkpoint files that load without running code, and without torch unless they hold tensors.

A state (nested dicts and lists of plain Python values, numpy arrays and torch tensors) is split
into a JSON document and the raw bytes of its arrays. The file is::

    RCNMPCKPT2 <sha256 of the payload, hex>\\n
    <payload: 8-byte little-endian length of the JSON document, the document, the array bytes>

The document lists each array's dtype (plain numbers and bools only), shape, offset and size.
Nothing is unpickled, so a file cannot run code. Loading checks, before allocating anything,
that the file is not larger than ``max_bytes``, that its header is this format's (read first,
without the rest), that the checksum matches (truncation, bit flips and edits made without
rewriting it), and that every array's declared size equals its stored bytes and lies inside
the payload. Writes are atomic: a temporary file in the same folder is flushed, fsynced and
renamed over the target. A checkpoint written by a package version with another
``major.minor`` (before 1.0: another minor) is refused, since the layout of an optimizer's state
may change between them.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import struct
import tempfile
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "FORMAT",
    "MAX_BYTES",
    "CheckpointError",
    "atomic_write_bytes",
    "check_compatible",
    "decode",
    "encode",
    "load",
    "package_version",
    "save",
]

FORMAT = "rcnmp_opt.checkpoint/2"
MAX_BYTES = 4 << 30
"""Largest checkpoint :func:`load` reads by default (4 GiB)."""

_MAGIC = b"RCNMPCKPT2 "
_OLD_MAGIC = b"RCNMPCKPT1 "
_HEADER = len(_MAGIC) + 64 + 1  # magic, hex digest, newline
_DTYPES = frozenset("?bBhHiIlLqQefd")  # numpy type codes of plain numbers and bools


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used: unreadable, corrupted, edited or incompatible."""


def package_version() -> str:
    try:
        return metadata.version("rcnmp-opt")
    except metadata.PackageNotFoundError:  # running from a source tree
        return "0+unknown"


# ---------------------------------------------------------------------------------- encoding


def encode(state: Any) -> tuple[str, list[np.ndarray]]:
    """``state`` as a JSON document plus the arrays it refers to by index (tensors become
    arrays, marked to come back as tensors)."""
    arrays: list[np.ndarray] = []

    def add(a: np.ndarray) -> int:
        if a.dtype.char not in _DTYPES or a.dtype.hasobject:
            raise TypeError(f"cannot save an array of dtype {a.dtype} in a checkpoint")
        arrays.append(np.ascontiguousarray(a))
        return len(arrays) - 1

    def walk(x: Any) -> Any:
        if type(x).__module__.startswith("torch") and type(x).__name__ in ("Tensor", "Parameter"):
            return {"__tensor__": add(x.detach().cpu().numpy().copy())}
        if isinstance(x, np.ndarray):
            return {"__ndarray__": add(x)}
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

    return json.dumps(walk(state)), arrays


def decode(document: str, arrays: list[np.ndarray]) -> Any:
    """The inverse of :func:`encode` (torch is imported only if the state holds tensors)."""

    def walk(x: Any) -> Any:
        if isinstance(x, dict):
            if set(x) == {"__tensor__"}:
                import torch

                return torch.from_numpy(arrays[x["__tensor__"]].copy())
            if set(x) == {"__ndarray__"}:
                return arrays[x["__ndarray__"]].copy()
            return {k: walk(v) for k, v in x.items()}
        if isinstance(x, list):
            return [walk(v) for v in x]
        return x

    return walk(json.loads(document))


# ---------------------------------------------------------------------------------- files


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
    """Write ``state`` to ``path`` atomically (see the module docstring for the layout)."""
    document, arrays = encode(state)
    table, offset = [], 0
    for a in arrays:
        table.append({"dtype": a.dtype.str, "shape": list(a.shape), "offset": offset})
        offset += a.nbytes
    doc = json.dumps({"format": FORMAT, "state": document, "arrays": table}).encode()
    payload = b"".join([struct.pack("<Q", len(doc)), doc, *(a.tobytes() for a in arrays)])
    digest = hashlib.sha256(payload).hexdigest().encode()
    atomic_write_bytes(path, _MAGIC + digest + b"\n" + payload)


def load(path: str | os.PathLike[str], *, max_bytes: int = MAX_BYTES) -> Any:
    """Read a state written by :func:`save`; any problem raises :class:`CheckpointError`."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint {path} does not exist")
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} is not a regular file")
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            header = f.read(_HEADER)
            if header.startswith(_OLD_MAGIC):
                raise CheckpointError(
                    f"checkpoint {path} has the format of an earlier development version "
                    "(torch.save); it cannot be read by this one: start the run again"
                )
            if not header.startswith(_MAGIC) or header[-1:] != b"\n":
                raise CheckpointError(
                    f"checkpoint {path} is not an rcnmp_opt checkpoint (no header)"
                )
            if size > max_bytes:
                raise CheckpointError(
                    f"checkpoint {path} is {size} bytes, more than the {max_bytes} bytes "
                    "load accepts (pass max_bytes to read a larger one)"
                )
            payload = f.read(max_bytes)
    except OSError as exc:
        raise CheckpointError(f"checkpoint {path} cannot be read: {exc}") from None
    if header[len(_MAGIC) : -1] != hashlib.sha256(payload).hexdigest().encode():
        raise CheckpointError(
            f"checkpoint {path} is truncated, corrupted or was edited: its checksum does not "
            "match its contents"
        )
    try:
        return _parse(payload)
    except Exception as exc:
        raise CheckpointError(
            f"checkpoint {path} is malformed: {type(exc).__name__}: {exc}"
        ) from None


def _parse(payload: bytes) -> Any:
    """The state in a payload whose checksum matched; every size is checked before use."""
    if len(payload) < 8:
        raise ValueError("payload too short")
    (n_doc,) = struct.unpack("<Q", payload[:8])
    if n_doc > len(payload) - 8:
        raise ValueError("document length exceeds the payload")
    raw = json.loads(payload[8 : 8 + n_doc])
    if not isinstance(raw, dict) or raw.get("format") != FORMAT:
        raise TypeError(f"not an {FORMAT} payload")
    data = memoryview(payload)[8 + n_doc :]
    arrays = []
    for entry in raw["arrays"]:
        dtype = np.dtype(str(entry["dtype"]))
        if dtype.char not in _DTYPES or dtype.hasobject or dtype.fields is not None:
            raise TypeError(f"array dtype {dtype} is not a plain number type")
        shape = tuple(int(s) for s in entry["shape"])
        offset = int(entry["offset"])
        if any(s < 0 for s in shape) or offset < 0:
            raise ValueError("negative array shape or offset")
        nbytes = math.prod(shape) * dtype.itemsize
        if offset + nbytes > len(data):  # declared size beyond the stored bytes: refuse
            raise ValueError(
                f"array of shape {shape} ({nbytes} bytes) exceeds the stored data "
                f"({len(data) - offset} bytes left at its offset)"
            )
        arrays.append(np.frombuffer(data[offset : offset + nbytes], dtype=dtype).reshape(shape))
    return decode(raw["state"], arrays)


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
