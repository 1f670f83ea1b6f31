"""Checkpoint files that load without running code, and without torch unless they hold tensors.

A state (nested dicts and lists of plain Python values, numpy arrays and torch tensors) is split
into a JSON document and the raw bytes of its arrays. The file is::

    RCNMPCKPT2 <sha256 of the payload, hex>\\n
    <payload: 8-byte little-endian length of the JSON document, the document, the array bytes>

The document lists each array's dtype (plain numbers and bools only), shape, offset and size.
Nothing is unpickled, so a file cannot run code. Loading checks, before allocating anything,
that the file is not larger than ``max_bytes``, that its header is this format's (read first,
without the rest), that the checksum matches (truncation, bit flips and edits made without
rewriting it), that the document is at most ``max_document_bytes`` long and lists at most
``max_arrays`` arrays, and that the arrays lie one after the other in the payload, each of
exactly its declared size (so no array is larger than its stored bytes, and none overlaps
another). A document nested too deeply, a reference to an array that does not exist, and an
array referenced more than once (each would be a copy) are refused while decoding. What a load
allocates is therefore bounded by the file: about twice its array bytes (the payload read,
then each array copied out of it once) plus a small multiple of the document (the parsed
values, about 10x its length at worst).

Writes are atomic: a temporary file in the same folder is flushed, fsynced and renamed over
the target. A new file gets the mode ``0o666`` less the umask, as any file the user writes; a
replaced file keeps its mode. A checkpoint written by a package version with another
``major.minor`` (before 1.0: another minor) is refused, since the layout of an optimizer's state
may change between them.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import stat
import struct
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "FORMAT",
    "MAX_ARRAYS",
    "MAX_BYTES",
    "MAX_DOCUMENT_BYTES",
    "CheckpointError",
    "atomic_write_bytes",
    "check_compatible",
    "decode",
    "encode",
    "load",
    "package_version",
    "random_state_from_plain",
    "random_state_to_plain",
    "save",
]

FORMAT = "rcnmp_opt.checkpoint/2"
MAX_BYTES = 4 << 30
"""Largest checkpoint :func:`load` reads by default (4 GiB)."""
MAX_DOCUMENT_BYTES = 64 << 20
"""Longest JSON document :func:`load` parses by default (64 MiB; a run of thousands of
generations holds a few MiB)."""
MAX_ARRAYS = 1 << 20
"""Most arrays a checkpoint may list by default (two per pending candidate, a few hundred
otherwise)."""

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
    """The inverse of :func:`encode` (torch is imported only if the state holds tensors).

    Each array is referenced once (as :func:`encode` writes them): a reference to an array that
    does not exist, or to one already used, raises ``ValueError``, as a document nested too
    deeply does."""
    used = bytearray(len(arrays))

    def array(index: Any) -> np.ndarray:
        if type(index) is not int or not 0 <= index < len(arrays):
            raise ValueError(f"the state refers to no array {index!r} ({len(arrays)} stored)")
        if used[index]:
            raise ValueError(f"the state refers to array {index} more than once")
        used[index] = 1
        return arrays[index].copy()

    def walk(x: Any) -> Any:
        if isinstance(x, dict):
            if len(x) == 1 and "__tensor__" in x:
                import torch

                return torch.from_numpy(array(x["__tensor__"]))
            if len(x) == 1 and "__ndarray__" in x:
                return array(x["__ndarray__"])
            return {k: walk(v) for k, v in x.items()}
        if isinstance(x, list):
            return [walk(v) for v in x]
        return x

    try:
        return walk(json.loads(document))
    except RecursionError:
        raise ValueError("the state is nested too deeply") from None


# ---------------------------------------------------------------------------------- files


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` so that a crash leaves the old file or the new one, whole.

    The temporary file (``.<name>.<random>.tmp`` in the same folder) is created with mode
    ``0o666`` less the umask, or the mode of the file it replaces."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        mode: int | None = stat.S_IMODE(os.stat(path).st_mode)
    except OSError:
        mode = None
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0)
    while True:
        tmp = path.parent / f".{path.name}.{os.urandom(6).hex()}.tmp"
        try:
            fd = os.open(tmp, flags, 0o666)  # the kernel applies the umask
            break
        except FileExistsError:  # pragma: no cover - 48 random bits
            continue
    try:
        with os.fdopen(fd, "wb") as f:
            if mode is not None:
                os.fchmod(f.fileno(), mode)
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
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


def load(
    path: str | os.PathLike[str],
    *,
    max_bytes: int = MAX_BYTES,
    max_document_bytes: int = MAX_DOCUMENT_BYTES,
    max_arrays: int = MAX_ARRAYS,
) -> Any:
    """Read a state written by :func:`save`; any problem raises :class:`CheckpointError`.

    Args:
        path: the file.
        max_bytes: largest file accepted (bytes).
        max_document_bytes: longest JSON document accepted (bytes).
        max_arrays: most arrays accepted.
    """
    path = Path(path)
    try:  # non-blocking: a FIFO put in its place must not hang the open
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint {path} does not exist{_link_note(path)}") from None
    except OSError as exc:
        raise CheckpointError(f"checkpoint {path} cannot be read: {exc}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            os.close(fd)
            raise CheckpointError(
                f"checkpoint {path} is not a regular file: it is {_kind(st.st_mode)}"
                f"{_link_note(path)}"
            )
        with open(fd, "rb") as f:
            size = st.st_size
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
            payload = f.read(max(0, size - len(header)))  # not max_bytes: read() allocates it
    except OSError as exc:
        raise CheckpointError(f"checkpoint {path} cannot be read: {exc}") from None
    if header[len(_MAGIC) : -1] != hashlib.sha256(payload).hexdigest().encode():
        raise CheckpointError(
            f"checkpoint {path} is truncated, corrupted or was edited: its checksum does not "
            "match its contents"
        )
    try:
        return _parse(payload, max_document_bytes, max_arrays)
    except Exception as exc:
        raise CheckpointError(
            f"checkpoint {path} is malformed: {type(exc).__name__}: {exc}"
        ) from None


def _kind(mode: int) -> str:
    """What a file of ``mode`` is, in words."""
    kinds = [
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISFIFO, "a named pipe"),
        (stat.S_ISSOCK, "a socket"),
    ]
    return next((name for test, name in kinds if test(mode)), "not a regular file")


def _link_note(path: Path) -> str:
    """``" (a symbolic link to <target>)"`` when ``path`` is one, else ``""``."""
    try:
        return f" (a symbolic link to {os.readlink(path)})" if path.is_symlink() else ""
    except OSError:
        return ""


def _parse(payload: bytes, max_document_bytes: int, max_arrays: int) -> Any:
    """The state in a payload whose checksum matched; every size is checked before use."""
    if len(payload) < 8:
        raise ValueError("payload too short")
    (n_doc,) = struct.unpack("<Q", payload[:8])
    if n_doc > len(payload) - 8:
        raise ValueError("document length exceeds the payload")
    if n_doc > max_document_bytes:
        raise ValueError(
            f"its document is {n_doc} bytes, more than the {max_document_bytes} bytes load "
            "accepts (pass max_document_bytes to read a larger one)"
        )
    try:
        raw = json.loads(payload[8 : 8 + n_doc])
    except RecursionError:
        raise ValueError("its document is nested too deeply") from None
    if not isinstance(raw, dict) or raw.get("format") != FORMAT:
        raise TypeError(f"not an {FORMAT} payload")
    table, document = raw.get("arrays"), raw.get("state")
    if not isinstance(table, list) or not isinstance(document, str):
        raise TypeError("the document lacks its state or its table of arrays")
    if len(table) > max_arrays:
        raise ValueError(
            f"it lists {len(table)} arrays, more than the {max_arrays} load accepts (pass "
            "max_arrays to read it)"
        )
    data = memoryview(payload)[8 + n_doc :]
    arrays, offset = [], 0
    for k, entry in enumerate(table):
        if not isinstance(entry, dict) or not isinstance(entry.get("shape"), list):
            raise TypeError(f"array {k} has no shape")
        dtype = np.dtype(str(entry["dtype"]))
        if dtype.char not in _DTYPES or dtype.hasobject or dtype.fields is not None:
            raise TypeError(f"array dtype {dtype} is not a plain number type")
        if len(entry["shape"]) > 32:
            raise ValueError(f"array {k} has {len(entry['shape'])} dimensions (at most 32)")
        shape = tuple(int(s) for s in entry["shape"])
        if any(s < 0 for s in shape):
            raise ValueError("negative array shape")
        # Arrays lie one after the other, as save writes them: none overlaps another, and
        # together they are exactly the stored bytes.
        if int(entry["offset"]) != offset:
            raise ValueError(
                f"array {k} starts at offset {entry['offset']}, expected {offset} (arrays are "
                "stored one after the other)"
            )
        nbytes = math.prod(shape) * dtype.itemsize
        if offset + nbytes > len(data):  # declared size beyond the stored bytes: refuse
            raise ValueError(
                f"array of shape {shape} ({nbytes} bytes) exceeds the stored data "
                f"({len(data) - offset} bytes left at its offset)"
            )
        arrays.append(np.frombuffer(data[offset : offset + nbytes], dtype=dtype).reshape(shape))
        offset += nbytes
    if offset != len(data):
        raise ValueError(f"{len(data) - offset} stored bytes belong to no array")
    return decode(document, arrays)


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


def random_state_to_plain(state: Any) -> dict[str, Any] | None:
    """numpy's legacy ``RandomState.get_state()`` tuple as plain values (the key as int64), for
    optimizers whose libraries draw from one (pycma, Optuna); None stays None."""
    if state is None:
        return None
    name, key, pos, has_gauss, cached = state
    return {
        "bit_generator": str(name),
        "key": np.asarray(key, np.int64),
        "pos": int(pos),
        "has_gauss": int(has_gauss),
        "cached_gaussian": float(cached),
    }


def random_state_from_plain(state: Any, what: str) -> tuple[Any, ...]:
    """The inverse of :func:`random_state_to_plain`, checked: :class:`CheckpointError` naming
    ``what`` (whose random state it is) for anything but an MT19937 state."""
    if not isinstance(state, dict):
        raise CheckpointError(f"the state lacks {what}")
    key = np.asarray(state.get("key"))
    if key.shape != (624,) or key.dtype.kind not in "iu" or key.min() < 0 or key.max() >= 2**32:
        raise CheckpointError(f"{what} holds a malformed MT19937 key")
    if state.get("bit_generator") != "MT19937":
        raise CheckpointError(f"{what} names the bit generator {state.get('bit_generator')!r}")
    return (
        "MT19937",
        key.astype(np.uint32),
        int(state["pos"]),
        int(state["has_gauss"]),
        float(state["cached_gaussian"]),
    )
