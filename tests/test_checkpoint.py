"""Checkpoint files: round trips, and refusal of truncated, corrupted, edited or unsafe files."""

from __future__ import annotations

import hashlib
import io
import json
import pickle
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


def test_edits_without_a_new_checksum_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "opt.pt"
    _trained(path)
    data = path.read_bytes()
    header, _, payload = data.partition(b"\n")
    raw = torch.load(io.BytesIO(payload), weights_only=True)
    doc = json.loads(raw["state"])
    doc["best_reward"] = 1e9
    raw["state"] = json.dumps(doc)
    buf = io.BytesIO()
    torch.save(raw, buf)
    (tmp_path / "forged.pt").write_bytes(header + b"\n" + buf.getvalue())
    with pytest.raises(CheckpointError, match="checksum"):
        RCNMPOptimizer.load(tmp_path / "forged.pt")
    (tmp_path / "bare.pt").write_bytes(buf.getvalue())  # a plain torch file, no header
    with pytest.raises(CheckpointError, match="header"):
        RCNMPOptimizer.load(tmp_path / "bare.pt")


class _Payload:
    def __reduce__(self):
        return (Path.touch, (Path(_Payload.marker),))


def test_a_pickle_payload_never_runs(tmp_path: Path) -> None:
    marker = tmp_path / "payload_ran"
    _Payload.marker = str(marker)
    evil = tmp_path / "evil.pt"  # a correct header: the payload reaches the unpickler
    buf = io.BytesIO()
    payload = {"format": checkpoint.FORMAT, "state": "{}", "tensors": {}, "x": _Payload()}
    torch.save(payload, buf, pickle_protocol=2)
    digest = hashlib.sha256(buf.getvalue()).hexdigest().encode()
    evil.write_bytes(b"RCNMPCKPT1 " + digest + b"\n" + buf.getvalue())
    plain = tmp_path / "plain.pkl"
    plain.write_bytes(pickle.dumps(_Payload()))
    with pytest.raises(CheckpointError, match="cannot be read safely"):
        RCNMPOptimizer.load(evil)
    for path in (evil, plain):
        with pytest.raises(CheckpointError, match=str(path)):
            RCNMPOptimizer.load(path)
        with pytest.raises(CheckpointError):
            CMAES.load(path)
    assert not marker.exists()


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
