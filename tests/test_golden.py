"""Behaviour kept across refactors: every preset and baseline proposes the recorded candidates.

``tests/golden/candidates.npz`` was recorded by ``tests/golden/record.py`` before the
architecture rework (commit 9d0c94b): the first three generations of each case, fed the task's
own rewards. A refactor that changes what any optimizer proposes fails here. The four RC-NMP
cases were recorded again when the training's gradients became hand-derived
(``rcnmp/gradients.py``): the same gradients to float32 rounding (``tests/test_gradients.py``),
whose last bits moved the candidates after a training by a mean of 0.002 to 0.048 by the third
generation; every other case stayed bit-identical. The two via-point cases were recorded once
more when Adam came to step one flat tensor of all the parameters (``FlatParameters``): the same
update, but a few numbers of some tensor sizes round by one unit in the last place the other way
(moving them by 0.0002 and 0.027 by the third generation; the bottle cases stayed bit-identical).
The four RC-NMP cases were recorded again when the training step came to run in numpy on a CPU
(``rcnmp/numpy_step.py``): the same draws and formulas, other float32 rounding (sums in another
order), which moved them by a mean of 0.0004 to 0.026 by the third generation; every other case
stayed bit-identical.

Bit-identity is asserted on the machine of the recording (``record.machine()``: CPU model and
features, numpy and torch). Elsewhere floats are summed in another order: the numpy methods'
candidates moved by up to 1e-13 between two CPUs, and after a network's training by up to 0.09
(a mean of 0.022). There the test asserts what still holds: every candidate before a training
(and every candidate of a method without a network) within 1e-6, and the mean difference after a
training at most :data:`AFTER_TRAINING` (a different random stream moved ACNMP's by 0.054; a
5 % larger mutation noise moved RC-NMP+'s by 0.004, which only the recording machine detects).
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
SAME_MACHINE = "machine" in GOLDEN.files and str(GOLDEN["machine"]) == record.machine()
NO_NETWORK = {"cmaes", "reps", "dreps"}
TRAINED_FIRST = {"acnmp", "cnmp"}
"""Cases whose first generation already comes from a network trained on the demonstrations."""
AFTER_TRAINING = 0.03
"""The largest mean absolute difference from the recording once a network was trained, on
another machine."""


@pytest.mark.parametrize("name", sorted(record.cases()))
def test_candidates_match_the_recording(name: str) -> None:
    got = record.generations(*record.cases()[name])
    assert len(got) == record.GENERATIONS
    for g, trajs in enumerate(got):
        sub = GOLDEN[f"{name}/{g}/sub"]
        got_sub = trajs[:, :: record.STRIDE]
        assert got_sub.shape == sub.shape, f"{name}, generation {g}"
        if SAME_MACHINE:
            np.testing.assert_array_equal(got_sub, sub, err_msg=f"{name}, gen {g}")
            assert record.digest(trajs) == str(GOLDEN[f"{name}/{g}/sha256"]), f"{name}, gen {g}"
        elif name in NO_NETWORK or (g == 0 and name not in TRAINED_FIRST):
            np.testing.assert_allclose(got_sub, sub, rtol=0, atol=1e-6, err_msg=f"{name}, gen {g}")
        else:
            moved = float(np.abs(got_sub - sub).mean())
            assert moved <= AFTER_TRAINING, f"{name}, gen {g}: moved {moved:.3g} on average"
