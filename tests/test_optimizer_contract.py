"""The ask/tell contract (docs/architecture.md), once for every optimizer of the package.

Each optimizer gets a tiny configuration and a cheap objective; the tests check determinism,
exact continuation after ``state_dict`` / ``save`` round trips (between generations and with
candidates pending), every documented misuse error, and that no global random state is touched.
"""

from __future__ import annotations

import copy
import random

import numpy as np
import pytest
import torch

from rcnmp_opt import CheckpointError, RCNMPOptimizer
from rcnmp_opt.baselines import ACNMP, BO, CMAES, CNMP, DREPS, PPO, REPS

T, D = 30, 2
_TINY_CNMP = dict(
    encoder_layers=(16,), decoder_layers=(16,), train_steps=10, retrain_steps=3, batch_size=8
)
OPTIMIZERS = {
    "rcnmp": (
        RCNMPOptimizer,
        dict(
            encoder_layers=(16,),
            decoder_layers=(16,),
            latent_dim=3,
            train_steps=3,
            train_steps_first=5,
            batch_size=8,
        ),
    ),
    "reps": (REPS, dict(n_basis=4)),
    "dreps": (DREPS, dict(n_basis=4)),
    "cmaes": (CMAES, dict(n_basis=4)),
    "bo": (BO, dict(n_basis=4, n_startup_trials=8, n_preliminary_samples=128)),
    "cnmp": (CNMP, _TINY_CNMP),
    "acnmp": (ACNMP, {**_TINY_CNMP, "adapt_steps": 3}),
    "ppo": (PPO, dict(n_basis=4, n_steps=8, batch_size=4, n_epochs=1, net_arch=(8,))),
}
NAMES = sorted(OPTIMIZERS)
_TARGET = 0.1 * np.sin(np.linspace(0, np.pi, T))[:, None] * np.array([1.0, -1.0])


def _reward(traj: np.ndarray) -> float:
    return -float(np.abs(traj - _TARGET).mean())


def make(name: str, seed: int | None = 0, **extra):
    cls, cfg = OPTIMIZERS[name]
    return cls(np.zeros((T, D)), seed=seed, population_size=8, **{**cfg, **extra})


def run(opt, generations: int) -> list[np.ndarray]:
    out = []
    for _ in range(generations):
        cands = opt.ask()
        opt.tell(cands, [_reward(c.trajectory) for c in cands])
        out.append(np.stack([c.trajectory for c in cands]))
    return out


def asked(opt) -> np.ndarray:
    return np.stack([c.trajectory for c in opt.ask()])


@pytest.fixture(params=NAMES)
def name(request: pytest.FixtureRequest) -> str:
    return request.param


def test_same_seed_same_candidates_for_three_generations(name: str) -> None:
    a, b = run(make(name, 3), 3), run(make(name, 3), 3)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    c = run(make(name, 4), 3)
    assert not np.array_equal(a[-1], c[-1])


def test_candidates_have_ids_generations_origins_and_the_full_shape(name: str) -> None:
    opt = make(name)
    first = opt.ask()
    opt.tell(first, [_reward(c.trajectory) for c in first])
    second = opt.ask()
    ids = [c.id for c in first + second]
    assert len(set(ids)) == len(ids)
    assert all(c.trajectory.shape == (T, D) and c.trajectory.dtype == np.float64 for c in second)
    assert {c.generation for c in first} == {0} and {c.generation for c in second} == {1}
    assert all(isinstance(c.origin, str) and c.origin for c in second)


@pytest.mark.parametrize("via", ["state_dict", "file"])
def test_restored_optimizer_asks_exactly_what_the_original_would(
    name: str, via: str, tmp_path
) -> None:
    original = make(name, 7)
    run(original, 2)
    if via == "state_dict":
        restored = make(name, 123)  # another seed: everything must come from the state
        restored.load_state_dict(original.state_dict())
    else:
        original.save(tmp_path / "opt.pt")
        restored = type(original).load(tmp_path / "opt.pt")
    np.testing.assert_array_equal(asked(original), asked(restored))
    assert original.result.best_reward == restored.result.best_reward


def test_restore_with_candidates_pending_continues_exactly(name: str, tmp_path) -> None:
    original = make(name, 5)
    run(original, 1)
    cands = original.ask()
    half = len(cands) // 2
    original.tell(cands[:half], [_reward(c.trajectory) for c in cands[:half]])
    original.save(tmp_path / "mid.pt")
    restored = type(original).load(tmp_path / "mid.pt")
    assert [c.id for c in restored.pending] == [c.id for c in cands[half:]]
    for opt in (original, restored):
        rest = opt.pending
        opt.tell([c.id for c in rest], [_reward(c.trajectory) for c in rest])
    np.testing.assert_array_equal(asked(original), asked(restored))


def test_misuse_raises_as_documented(name: str) -> None:
    opt = make(name)
    cands = opt.ask()
    rewards = [_reward(c.trajectory) for c in cands]
    with pytest.raises(ValueError, match="rewards"):
        opt.tell(cands, rewards[:-1])
    with pytest.raises(ValueError, match="failed"):
        opt.tell(cands[:1], [float("nan")])
    with pytest.raises(ValueError, match="failed"):
        opt.tell(cands[:1], [float("inf")])
    with pytest.raises(KeyError, match="never asked"):
        opt.tell([10_000], [0.0])
    opt.tell(cands[:1], rewards[:1])
    with pytest.raises(KeyError, match="already told"):
        opt.tell(cands[:1], rewards[:1])
    with pytest.raises(ValueError, match="more than once"):
        opt.tell([cands[1], cands[1]], rewards[1:3])
    opt.tell(cands[1:2], [float("nan")], failed=[True])  # a failed rollout may have any reward
    assert opt.evaluations == 2
    with pytest.raises(ValueError, match=r"\(T, d\)"):
        type(opt)(np.zeros(5), seed=0)
    with pytest.raises(ValueError, match="NaN"):
        type(opt)(np.full((T, D), np.nan), seed=0)
    with pytest.raises(TypeError, match="no_such_setting"):
        make(name, no_such_setting=1)
    with pytest.raises(ValueError, match="n must be"):
        opt.ask(0)


def test_a_state_of_another_algorithm_is_refused(name: str, tmp_path) -> None:
    other = "reps" if name != "reps" else "cmaes"
    with pytest.raises(CheckpointError, match="algorithm"):
        make(name).load_state_dict(make(other).state_dict())
    make(other).save(tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="algorithm"):
        type(make(name)).load(tmp_path / "other.pt")
    shaped = OPTIMIZERS[name][0](np.zeros((T + 1, D)), seed=0, **OPTIMIZERS[name][1])
    with pytest.raises(CheckpointError, match="shape"):
        shaped.load_state_dict(make(name).state_dict())


def test_no_global_random_state_is_touched(name: str, tmp_path) -> None:
    np.random.seed(11)  # noqa: NPY002  (the global state is what is checked)
    torch.manual_seed(11)
    random.seed(11)
    before = (np.random.get_state()[1].copy(), torch.get_rng_state().clone(), random.getstate())  # noqa: NPY002
    opt = make(name)
    run(opt, 2)
    opt.save(tmp_path / "s.pt")
    type(opt).load(tmp_path / "s.pt").ask()
    np.testing.assert_array_equal(np.random.get_state()[1], before[0])  # noqa: NPY002
    assert torch.equal(torch.get_rng_state(), before[1])
    assert random.getstate() == before[2]


def test_stop_criteria_and_result(name: str) -> None:
    opt = make(name, max_generations=2, max_evaluations=1000, target_reward=10.0)
    assert opt.stop() == {}
    assert opt.result.best_trajectory is None and opt.result.evaluations == 0
    while not opt.stop():
        cands = opt.ask()
        opt.tell(cands, [_reward(c.trajectory) for c in cands])
    assert opt.stop() == {"max_generations": 2}
    res = opt.result
    assert res.generations == 2 and res.evaluations == 16
    assert res.best_trajectory.shape == (T, D)
    assert res.best_reward == pytest.approx(_reward(res.best_trajectory))
    reached = make(name, target_reward=-1.0)
    cands = reached.ask()
    reached.tell(cands, [0.0] * len(cands))
    assert reached.stop() == {"target_reward": -1.0}


def test_late_tells_are_accepted_without_starting_a_generation(name: str) -> None:
    opt = make(name)
    run(opt, 1)
    early = opt.ask()  # generation 1, left untold
    later = opt.ask()  # asking again starts generation 2
    assert {c.generation for c in early} == {1} and {c.generation for c in later} == {2}
    opt.tell(later, [_reward(c.trajectory) for c in later])
    assert opt.generation == 3
    opt.tell(early, [_reward(c.trajectory) for c in early])  # late: kept as training data
    assert opt.generation == 3 and opt.evaluations == 24 and opt.pending == []
    run(opt, 1)
    assert opt.generation == 4 and opt.evaluations == 32


def test_a_state_dict_is_a_snapshot_that_the_optimizer_going_on_leaves_alone(name: str) -> None:
    original = make(name, 5)
    run(original, 2)
    state = original.state_dict()
    frozen = copy.deepcopy(state)
    fork = make(name, 9)
    fork.load_state_dict(state)
    run(original, 2)  # neither the state it gave nor the fork made from it may change
    later, reference = make(name, 1), make(name, 1)
    later.load_state_dict(state)
    reference.load_state_dict(frozen)
    for opt in (later, reference, fork):
        run(opt, 1)
    expected = asked(reference)
    np.testing.assert_array_equal(asked(later), expected)
    np.testing.assert_array_equal(asked(fork), expected)
