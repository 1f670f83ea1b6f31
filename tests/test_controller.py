"""The PD controller of paper eq. (3) and the shared RBF basis."""

from __future__ import annotations

import numpy as np
import pytest

from rcnmp_opt.core.basis import RBFBasis
from rcnmp_opt.envs.controller import PDController


def _s_path(sign: float) -> np.ndarray:
    t = np.linspace(0, 1, 200)
    return np.stack([0.5 + sign * 0.1 * np.sin(2 * np.pi * t), -0.4 + 0.8 * t], axis=1)


def test_batched_execution_equals_one_at_a_time() -> None:
    refs = np.stack([_s_path(1.0), _s_path(-1.0), np.linspace([0.5, -0.4], [0.5, 0.4], 200)])
    ctrl = PDController()
    batch = ctrl.execute(refs)
    for ref, out in zip(refs, batch, strict=True):
        np.testing.assert_allclose(ctrl.execute(ref), out, rtol=0, atol=1e-12)


def test_follows_the_reference_and_reaches_the_goal_whatever_it_does() -> None:
    ctrl = PDController()
    out = ctrl.execute(_s_path(1.0))
    assert np.abs(out[:150] - _s_path(1.0)[:150]).max() < 0.03  # tracks with a small lag
    wild = _s_path(1.0)
    wild[-20:] += 0.3  # the reference wanders off near the end
    end = ctrl.execute(wild, start=[0.5, -0.4], goal=[0.5, 0.4])[-1]
    off = np.linalg.norm(wild[-1] - [0.5, 0.4])
    assert np.linalg.norm(end - [0.5, 0.4]) < 0.1 * off  # the goal term takes over


def test_start_is_honoured_and_bad_settings_raise() -> None:
    out = PDController().execute(np.zeros((50, 1)), start=[1.0])
    assert out[0, 0] == 1.0 and abs(out[-1, 0]) < 0.05
    with pytest.raises(ValueError, match="kp"):
        PDController(kp=0.0)
    with pytest.raises(ValueError, match="reference"):
        PDController().execute(np.zeros(5))


def test_rbf_basis_rows_sum_to_one_and_fit_inverts_trajectory() -> None:
    basis = RBFBasis(200, 10)
    np.testing.assert_allclose(basis.matrix.sum(axis=1), 1.0)
    rng = np.random.default_rng(0)
    params = rng.normal(size=20)
    init = np.linspace([0.5, -0.4], [0.5, 0.4], 200)
    traj = basis.trajectory(params, init)
    np.testing.assert_allclose(basis.fit(traj, init), params, atol=1e-8)
    with pytest.raises(ValueError, match="last dimension 20"):
        basis.trajectory(np.zeros(7), init)
