"""Property-based tests: arbitrary trajectories into every environment and arbitrary reward
sequences into every optimizer. Nothing may crash or hang; every refusal is a documented error;
no environment returns a non-finite reward."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from test_optimizer_contract import NAMES, D, T, make

import rcnmp_opt  # noqa: F401  (registers the environments)
from rcnmp_opt.core.optimizer import MAX_ABS_REWARD

FAST = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])

_finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False, width=64)


def _trajectories(horizon: int, dim: int) -> st.SearchStrategy[np.ndarray]:
    arbitrary = hnp.arrays(np.float64, (horizon, dim), elements=_finite)
    constant = _finite.map(lambda v: np.full((horizon, dim), v))
    jagged = st.tuples(_finite, _finite).map(
        lambda ab: np.where(np.arange(horizon)[:, None] % 2 == 0, ab[0], ab[1]) * np.ones(dim)
    )
    return st.one_of(arbitrary, constant, jagged)


@pytest.mark.parametrize(
    ("env_id", "kwargs"),
    [
        ("rcnmp/ViaPoints-v0", {"n_points": 3, "dim": 1}),
        ("rcnmp/ViaPoints-v0", {"n_points": 5, "dim": 2}),
        ("rcnmp/BottlePassing2D-v0", {}),
        ("rcnmp/ArmViaPoints-v0", {}),
        ("rcnmp/ArmViaPoints-v0", {"n_links": 2, "n_points": 0, "horizon": 30}),
        ("rcnmp/BottleSlalom2D-v0", {}),
        ("rcnmp/OpenLoopPusher-v0", {}),
        ("rcnmp/OpenLoopPointMaze-v0", {}),
    ],
)
@FAST
@given(data=st.data())
def test_environments_score_any_finite_trajectory(env_id: str, kwargs: dict, data) -> None:
    env = gym.make(env_id, **kwargs)
    _, info = env.reset(seed=data.draw(st.integers(0, 2**16)))
    traj = data.draw(_trajectories(*info["initial_trajectory"].shape))
    _, reward, terminated, _, info = env.step(traj)
    assert math.isfinite(reward) and terminated
    assert np.all(np.isfinite(info["executed"]))


@pytest.mark.slow
@settings(max_examples=6, deadline=None)
@given(data=st.data())
def test_ur10_scores_any_finite_trajectory(data) -> None:
    env = gym.make("rcnmp/BottlePassingUR10-v0")
    env.reset(seed=0)
    _, reward, _, _, info = env.step(data.draw(_trajectories(200, 2)))
    assert math.isfinite(reward)
    assert isinstance(info["unstable"], bool)


_reward = st.one_of(
    _finite,
    st.sampled_from([1e300, -1e300, 1e-300, 0.0, -0.0]),
    st.floats(allow_nan=True, allow_infinity=True),
)


def _acceptable(r: float) -> bool:
    return math.isfinite(r) and abs(r) <= MAX_ABS_REWARD


@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(rewards=st.lists(st.lists(_reward, min_size=0, max_size=10), min_size=2, max_size=3))
def test_optimizers_take_any_reward_sequence_or_refuse_it_as_documented(
    name: str, rewards: list[list[float]]
) -> None:
    opt = make(name)
    for told in rewards:
        cands = opt.ask()
        try:
            opt.tell(cands, told)
        except ValueError as err:  # documented: wrong length, or a non-finite unmarked reward
            wrong_length = len(told) != len(cands)
            assert wrong_length or not all(_acceptable(r) for r in told), err
            failed = [not _acceptable(r) for r in told[: len(cands)]]
            fill = [0.0] * (len(cands) - len(failed))
            opt.tell(cands, [*told[: len(cands)], *fill], failed=failed + [False] * len(fill))
        assert opt.pending == []
    assert opt.evaluations == 8 * len(rewards)
    assert math.isfinite(opt.result.best_reward) or opt.result.best_reward == -math.inf
    assert all(np.all(np.isfinite(c.trajectory)) for c in opt.ask())
    best = opt.result.best_trajectory
    assert best is None or best.shape == (T, D)
