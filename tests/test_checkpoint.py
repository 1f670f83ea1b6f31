"""Checkpoint files: round trips, and refusal of truncated, corrupted, edited or unsafe files."""

from __future__ import annotations

import hashlib
import io
import json
import pickle
import struct
from pathlib import Path

import numpy as np
import pytest
import torch

from rcnmp_opt import CheckpointError, RCNMPOptimizer
from rcnmp_opt.baselines import CMAES
from rcnmp_opt.core import checkpoint

TINY = dict(
    encoder_layers=(8,),
    decoder_layers=(8,),
    latent_dim=2,
    train_steps=2,
    train_steps_first=2,
    population_size=4,
)


def _trained(path: Path) -> RCNMPOptimizer:
    opt = RCNMPOptimizer(np.zeros((20, 2)), seed=0, **TINY)
    for _ in range(2):
        cands = opt.ask()
        opt.tell(cands, [-float(np.abs(c.trajectory).sum()) for c in cands])
    opt.save(path)
    return opt


def test_state_encoding_round_trips_nested_values() -> None:
    state = {
        "a": [1, 2.5, None, "x", True],
        "b": {"arr": np.arange(6.0).reshape(2, 3)},
        "t": torch.ones(3, dtype=torch.uint8),
        "inf": -float("inf"),
    }
    doc, tensors = checkpoint.encode(state)
    back = checkpoint.decode(doc, tensors)
    np.testing.assert_array_equal(back["b"]["arr"], state["b"]["arr"])
    assert back["a"] == state["a"] and back["inf"] == -float("inf")
    assert torch.equal(back["t"], state["t"])
    with pytest.raises(TypeError, match="cannot save"):
        checkpoint.encode({"f": object()})


def test_truncated_files_are_refused_naming_the_file(tmp_path: Path) -> None:
    path = tmp_path / "opt.pt"
    _trained(path)
    data = path.read_bytes()
    for cut in (0, 10, len(data) // 3, len(data) - 7):
        bad = tmp_path / f"cut{cut}.pt"
        bad.write_bytes(data[:cut])
        with pytest.raises(CheckpointError, match=str(bad)):
            RCNMPOptimizer.load(bad)


def test_bit_flips_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "opt.pt"
    _trained(path)
    data = bytearray(path.read_bytes())
    rng = np.random.default_rng(0)
    for i, pos in enumerate(rng.choice(len(data), size=25, replace=False)):
        flipped = bytearray(data)
        flipped[pos] ^= 1 << int(rng.integers(8))
        bad = tmp_path / f"flip{i}.pt"
        bad.write_bytes(bytes(flipped))
        with pytest.raises(CheckpointError, match=str(bad)):
            RCNMPOptimizer.load(bad)


def _rewrite(path: Path, edit) -> Path:
    state = checkpoint.load(path)
    edit(state)
    out = path.with_name("edited.pt")
    checkpoint.save(state, out)  # a valid checksum: only the contents are wrong
    return out


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda s: s.update(algorithm="cmaes"), "algorithm"),
        (lambda s: s.update(shape=[21, 2]), "shape"),
        (lambda s: s.update(package_version="9.9.0"), "incompatible"),
        (lambda s: s.update(generation="many"), "unusable"),
        (lambda s: s["config"].update(latent_dim=-3), "unusable"),
        (lambda s: s["algo"].pop("model"), "unusable"),
    ],
)
def test_hand_edited_states_are_refused(tmp_path: Path, edit, match: str) -> None:
    path = tmp_path / "opt.pt"
    _trained(path)
    with pytest.raises(CheckpointError, match=match):
        RCNMPOptimizer.load(_rewrite(path, edit))


def _payload(path: Path) -> tuple[bytes, bytes]:
    header, _, payload = path.read_bytes().partition(b"\n")
    return header, payload


def _with_checksum(payload: bytes) -> bytes:
    return b"RCNMPCKPT2 " + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload


def _document(payload: bytes) -> tuple[dict, bytes]:
    (n,) = struct.unpack("<Q", payload[:8])
    return json.loads(payload[8 : 8 + n]), payload[8 + n :]


def _pack(doc: dict, data: bytes) -> bytes:
    raw = json.dumps(doc).encode()
    return struct.pack("<Q", len(raw)) + raw + data


def test_edits_without_a_new_checksum_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "opt.pt"
    _trained(path)
    header, payload = _payload(path)
    doc, data = _document(payload)
    state = json.loads(doc["state"])
    state["best_reward"] = 1e9
    doc["state"] = json.dumps(state)
    (tmp_path / "forged.pt").write_bytes(header + b"\n" + _pack(doc, data))
    with pytest.raises(CheckpointError, match="checksum"):
        RCNMPOptimizer.load(tmp_path / "forged.pt")
    (tmp_path / "bare.pt").write_bytes(payload)  # no header
    with pytest.raises(CheckpointError, match="header"):
        RCNMPOptimizer.load(tmp_path / "bare.pt")


class _Payload:
    def __reduce__(self):
        return (Path.touch, (Path(_Payload.marker),))


def test_a_pickle_payload_never_runs(tmp_path: Path) -> None:
    marker = tmp_path / "payload_ran"
    _Payload.marker = str(marker)
    old = tmp_path / "old.pt"  # the torch.save format of earlier versions, with a pickle inside
    buf = io.BytesIO()
    torch.save({"format": "rcnmp_opt.checkpoint/1", "x": _Payload()}, buf, pickle_protocol=2)
    digest = hashlib.sha256(buf.getvalue()).hexdigest().encode()
    old.write_bytes(b"RCNMPCKPT1 " + digest + b"\n" + buf.getvalue())
    plain = tmp_path / "plain.pkl"
    plain.write_bytes(pickle.dumps(_Payload()))
    with pytest.raises(CheckpointError, match="earlier development version"):
        RCNMPOptimizer.load(old)
    for path in (old, plain):
        with pytest.raises(CheckpointError, match=str(path)):
            RCNMPOptimizer.load(path)
        with pytest.raises(CheckpointError):
            CMAES.load(path)
    assert not marker.exists()


def test_an_array_larger_than_its_stored_bytes_is_refused_before_allocating(
    tmp_path: Path,
) -> None:
    # One stored float64 declared as 2**40 elements (8 TiB): refused from the sizes alone.
    state = checkpoint.encode({"a": np.zeros(1)})
    doc = {
        "format": checkpoint.FORMAT,
        "state": state[0],
        "arrays": [{"dtype": "<f8", "shape": [2**40], "offset": 0}],
    }
    bomb = tmp_path / "bomb.pt"
    bomb.write_bytes(_with_checksum(_pack(doc, np.zeros(1).tobytes())))
    with pytest.raises(CheckpointError, match="exceeds the stored data"):
        checkpoint.load(bomb)
    doc["arrays"] = [{"dtype": "|O", "shape": [1], "offset": 0}]  # no object arrays
    bomb.write_bytes(_with_checksum(_pack(doc, np.zeros(1).tobytes())))
    with pytest.raises(CheckpointError, match="not a plain number type"):
        checkpoint.load(bomb)


def test_the_header_is_checked_first_and_large_files_are_refused(tmp_path: Path) -> None:
    sparse = tmp_path / "sparse.pt"  # 64 GiB of holes: never read
    with open(sparse, "wb") as f:
        f.truncate(64 << 30)
    with pytest.raises(CheckpointError, match="no header"):
        checkpoint.load(sparse)
    path = tmp_path / "opt.pt"
    _trained(path)
    with pytest.raises(CheckpointError, match="more than the 1000 bytes"):
        checkpoint.load(path, max_bytes=1000)
    assert checkpoint.load(path)["algorithm"] == "rcnmp"
    with pytest.raises(CheckpointError, match="not a regular file"):
        checkpoint.load(tmp_path)


def test_a_state_without_tensors_loads_without_torch(tmp_path: Path) -> None:
    import subprocess
    import sys

    path = tmp_path / "cmaes.pt"
    opt = CMAES(np.zeros((20, 2)), seed=0, n_basis=3)
    cands = opt.ask()
    opt.tell(cands, [float(i) for i in range(len(cands))])
    opt.save(path)
    code = (
        "import sys; from rcnmp_opt.baselines import CMAES; "
        f"o = CMAES.load({str(path)!r}); o.tell(o.ask(), [1.0] * 20); "
        "assert 'torch' not in sys.modules, 'torch was imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_missing_file_and_other_algorithm(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="does not exist"):
        RCNMPOptimizer.load(tmp_path / "nope.pt")
    path = tmp_path / "opt.pt"
    _trained(path)
    with pytest.raises(CheckpointError, match="algorithm 'rcnmp'"):
        CMAES.load(path)


def test_atomic_write_replaces_whole_files(tmp_path: Path) -> None:
    target = tmp_path / "f.bin"
    checkpoint.atomic_write_bytes(target, b"old")
    checkpoint.atomic_write_bytes(target, b"new contents")
    assert target.read_bytes() == b"new contents"
    assert [p.name for p in tmp_path.iterdir()] == ["f.bin"]  # no temporary left behind
