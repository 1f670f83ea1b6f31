"""Behaviour kept across refactors: every preset and baseline proposes the recorded candidates.

``tests/golden/candidates.npz`` was recorded by ``tests/golden/record.py`` before the
architecture rework (commit 9d0c94b): the first three generations of each case, fed the task's
own rewards. A refactor that changes what any optimizer proposes fails here.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

_HERE = Path(__file__).parent / "golden"
_spec = importlib.util.spec_from_file_location("golden_record", _HERE / "record.py")
assert _spec is not None and _spec.loader is not None
record = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(record)
GOLDEN = np.load(_HERE / "candidates.npz")


@pytest.mark.parametrize("name", sorted(record.cases()))
def test_candidates_match_the_recording(name: str) -> None:
    got = record.generations(*record.cases()[name])
    assert len(got) == record.GENERATIONS
    for g, trajs in enumerate(got):
        sub = GOLDEN[f"{name}/{g}/sub"]
        assert trajs[:, :: record.STRIDE].shape == sub.shape, f"{name}, generation {g}"
        np.testing.assert_array_equal(trajs[:, :: record.STRIDE], sub, err_msg=f"{name}, gen {g}")
        assert record.digest(trajs) == str(GOLDEN[f"{name}/{g}/sha256"]), f"{name}, gen {g}"
