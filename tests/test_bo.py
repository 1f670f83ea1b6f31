"""BO (Bayesian optimization through Optuna's GPSampler) beyond the shared ask/tell contract,
which ``test_optimizer_contract.py`` runs for it as for every optimizer."""

from __future__ import annotations

import doctest
import logging
import subprocess
import sys

import gymnasium as gym
import numpy as np
import optuna
import pytest

import rcnmp_opt  # noqa: F401  (registers the environments)
from rcnmp_opt import CheckpointError
from rcnmp_opt.algorithms import make_optimizer, parse_settings
from rcnmp_opt.baselines import BO, BOConfig
from rcnmp_opt.baselines import bo as bo_module

T, D = 40, 2
_TARGET = 0.1 * np.sin(np.linspace(0, np.pi, T))[:, None] * np.array([1.0, -1.0])


def _reward(traj: np.ndarray) -> float:
    return -float(np.abs(traj - _TARGET).mean())


def _small(seed: int = 0, **kw) -> BO:
    settings = dict(n_basis=3, population_size=4, n_startup_trials=4, n_preliminary_samples=128)
    return BO(np.zeros((T, D)), seed=seed, **{**settings, **kw})


def _run(opt: BO, generations: int) -> BO:
    for _ in range(generations):
        cands = opt.ask()
        opt.tell(cands, [_reward(c.trajectory) for c in cands])
    return opt


def test_docstring_examples() -> None:
    assert doctest.testmod(bo_module).failed == 0


@pytest.mark.parametrize(
    ("bad", "match"),
    [
        ({"n_basis": 1}, "n_basis"),
        ({"weight_range": 0.0}, "weight_range"),
        ({"unbounded_range": -1.0}, "unbounded_range"),
        ({"n_startup_trials": 0}, "n_startup_trials"),
        ({"n_preliminary_samples": 0}, "n_preliminary_samples"),
    ],
)
def test_config_validation(bad: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        BOConfig(**bad)


def test_weight_box_is_relative_to_the_action_range() -> None:
    env = gym.make("rcnmp/BottlePassing2D-v0")
    opt = make_optimizer("bo", env, seed=0, settings=parse_settings(["weight_range=0.5"]))
    assert isinstance(opt, BO) and opt.config.weight_range == 0.5
    extent = np.asarray(env.action_space.high - env.action_space.low)[0]
    np.testing.assert_allclose(opt.weight_bounds, np.repeat(0.5 * extent, 5))
    unbounded = BO(np.zeros((T, D)), seed=0, unbounded_range=2.0, weight_range=0.1)
    np.testing.assert_allclose(unbounded.weight_bounds, np.full(2 * 5, 0.2))


def test_generations_start_at_the_initial_trajectory_then_random_then_gp() -> None:
    initial = np.tile(np.linspace(-0.2, 0.2, T)[:, None], (1, D))
    opt = BO(initial, seed=1, n_basis=3, population_size=4, n_startup_trials=4,
             n_preliminary_samples=128)  # fmt: skip
    first = opt.ask()
    assert [c.origin for c in first] == ["init", "random", "random", "random"]
    np.testing.assert_array_equal(first[0].trajectory, initial)
    for c in first:
        assert np.all(np.abs(c.params) <= opt.weight_bounds)
        np.testing.assert_allclose(c.trajectory, opt.basis.trajectory(c.params, initial))
    opt.tell(first, [_reward(c.trajectory) for c in first])
    second = opt.ask()
    assert {c.origin for c in second} == {"gp"}
    params = np.stack([c.params for c in second])
    assert len({p.tobytes() for p in params}) == len(params)  # a batch, not one point 4 times
    assert {c.origin for c in _small(include_initial=False).ask()} == {"random"}


def test_bo_improves_on_its_random_start() -> None:
    opt = _small(population_size=5, n_startup_trials=5)
    cands = opt.ask()
    opt.tell(cands, [_reward(c.trajectory) for c in cands])
    random_best = opt.result.best_reward
    _run(opt, 6)
    assert opt.result.best_reward > random_best


def test_failed_rollouts_are_left_out_of_the_model() -> None:
    opt = _small()
    cands = opt.ask()
    opt.tell(cands, [0.0] * 4, failed=[True, False, True, False])
    states = [t.state for t in opt._study.get_trials(deepcopy=False)]
    assert states.count(optuna.trial.TrialState.FAIL) == 2
    _run(opt, 2)  # two complete trials: still random; then four more: the GP
    assert opt.ask()[0].origin == "gp"


def test_pending_candidates_are_running_trials_of_the_study() -> None:
    opt = _run(_small(), 1)
    early = opt.ask()
    running = optuna.trial.TrialState.RUNNING
    assert sum(t.state == running for t in opt._study.get_trials(deepcopy=False)) == 4
    later = opt.ask()  # chosen knowing that `early` is pending
    opt.tell(later, [_reward(c.trajectory) for c in later])
    opt.tell(early, [_reward(c.trajectory) for c in early])  # late: learned at the next update
    assert sum(t.state == running for t in opt._study.get_trials(deepcopy=False)) == 4
    _run(opt, 1)
    assert all(t.state != running for t in opt._study.get_trials(deepcopy=False))
    assert opt.state_dict()["algo"]["states"].count("complete") == 16


def test_a_state_of_another_optuna_version_is_refused() -> None:
    state = _run(_small(), 2).state_dict()
    state["algo"]["optuna_version"] = "0.0.1"
    with pytest.raises(CheckpointError, match="Optuna"):
        _small().load_state_dict(state)


def test_a_tampered_state_is_refused_and_changes_nothing() -> None:
    opt = _run(_small(), 2)
    for edit in (
        lambda a: a.update(params=a["params"][:-1]),
        lambda a: a.update(states=["running"] * (len(a["states"]) - 1) + ["waiting"]),
        lambda a: a.update(params=a["params"] * 100),
        lambda a: a["sampler_random"].update(key=np.zeros(3, np.int64)),
        lambda a: a.update(gp_cache={**a["gp_cache"], "noise_var": float("nan")}),
    ):
        state = opt.state_dict()
        edit(state["algo"])
        target = _small(seed=9)
        before = [c.trajectory for c in _small(seed=9).ask()]
        with pytest.raises(CheckpointError):
            target.load_state_dict(state)
        np.testing.assert_array_equal([c.trajectory for c in target.ask()], before)


def test_optuna_says_nothing_and_its_verbosity_is_restored(capfd, caplog) -> None:
    level = optuna.logging.get_verbosity()
    with caplog.at_level(logging.INFO):
        _run(_small(), 2)
    assert optuna.logging.get_verbosity() == level
    assert capfd.readouterr().err == ""
    assert not [r for r in caplog.records if r.name.startswith("optuna")]


def test_importing_bo_loads_no_torch() -> None:
    code = (
        "import sys, numpy as np; from rcnmp_opt.baselines import BO; "
        "assert 'torch' not in sys.modules; "
        "opt = BO(np.zeros((20, 1)), seed=0, population_size=4); opt.ask(); "
        "assert 'torch' not in sys.modules  # the startup candidates need no GP"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
