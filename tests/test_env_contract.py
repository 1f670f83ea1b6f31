"""The episodic environment contract (docs/environments.md), checked for every ``rcnmp/...`` id.

Stable-Baselines3's checker emits two advisory warnings for the raw ``(T, d)`` float64 action
box (not normalized to [-1, 1]; not float32) and nothing else: the 2-D action shape itself is
accepted. Under :class:`BasisAction` (a [-1, 1] float32 weight vector) it emits none.
"""

from __future__ import annotations

import importlib
import os
import re
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from gymnasium.utils.env_checker import data_equivalence
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import rcnmp_opt  # noqa: F401  (registers the environments)
from rcnmp_opt.envs import BasisAction

ENV_IDS = sorted(i for i, spec in gym.registry.items() if spec.namespace == "rcnmp")
NO_SUCCESS_IDS = {"rcnmp/OpenLoopPusher-v0"}  # Pusher-v5 has no goal test, so no success

# Advisory messages SB3 prints for any Box action that is not float32 in [-1, 1].
SB3_ADVISORY = ("symmetric and normalized Box action space", "we recommend using np.float32")


def _param(env_id: str) -> object:
    marks = [pytest.mark.slow] if "UR10" in env_id else []
    return pytest.param(env_id, marks=marks, id=env_id)


@pytest.fixture(params=[_param(i) for i in ENV_IDS])
def env_id(request: pytest.FixtureRequest) -> str:
    spec = gym.spec(request.param)
    assert isinstance(spec.entry_point, str)
    module = spec.entry_point.split(":")[0]
    try:
        importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name != module:
            raise
        pytest.skip(f"{module} is not written yet")
    return request.param


def test_registered_ids() -> None:
    assert {
        "rcnmp/ViaPoints-v0",
        "rcnmp/BottlePassing2D-v0",
        "rcnmp/BottlePassingUR10-v0",
    } <= set(ENV_IDS)


def _skip_render_check(env: gym.Env) -> bool:
    """Gymnasium's checker renders every declared mode; ``"human"`` needs a display."""
    return "human" in env.metadata.get("render_modes", []) and not os.environ.get("DISPLAY")


def test_gymnasium_check_env_without_warnings(env_id: str) -> None:
    env = gym.make(env_id)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gym_check_env(env.unwrapped, skip_render_check=_skip_render_check(env))
    env.close()


def test_rgb_array_render_without_warnings(env_id: str) -> None:
    if "rgb_array" not in gym.make(env_id).metadata.get("render_modes", []):
        pytest.skip(f"{env_id} has no rgb_array render mode")
    env = gym.make(env_id, render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env.reset(seed=0)
        frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
    env.close()


def test_sb3_check_env_raw_only_advisory(env_id: str) -> None:
    env = gym.make(env_id).unwrapped
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sb3_check_env(env)
    unexpected = [
        str(w.message) for w in caught if not any(a in str(w.message) for a in SB3_ADVISORY)
    ]
    assert unexpected == []
    env.close()


def test_sb3_and_gymnasium_check_env_under_basis_action(env_id: str) -> None:
    env = BasisAction(gym.make(env_id).unwrapped, n_basis=5)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sb3_check_env(env)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        gym_check_env(env, skip_render_check=_skip_render_check(env))
    # The only complaint is that a wrapper is being checked, which is the point here.
    assert [
        str(w.message) for w in caught if "different from the unwrapped" not in str(w.message)
    ] == []
    env.close()


def test_spaces_follow_the_contract(env_id: str) -> None:
    env = gym.make(env_id)
    obs, info = env.reset(seed=0)
    space = env.action_space
    assert isinstance(space, gym.spaces.Box) and space.dtype == np.float64 and len(space.shape) == 2
    assert info["initial_trajectory"].shape == space.shape
    assert obs in env.observation_space
    _, reward, terminated, truncated, info = env.step(info["initial_trajectory"])
    assert (terminated, truncated) == (True, False)
    assert isinstance(reward, float) and np.isfinite(reward)
    assert info["executed"].shape == space.shape
    assert info["clipped"] is False
    # every task reports success, except one with no goal to reach (success then left out, so
    # that a method can tell "none reached" from "none to reach": restart_tasks="success")
    no_goal = env_id in NO_SUCCESS_IDS
    assert ("success" in info) is not no_goal, env_id
    assert no_goal or isinstance(info["success"], bool)
    env.close()


def test_same_seed_copies_agree_exactly(env_id: str) -> None:
    results = []
    for _ in range(2):
        env = gym.make(env_id)
        env.action_space.seed(7)
        out = [env.reset(seed=3)]
        out.append(env.step(env.action_space.sample()))
        out.append(env.reset())
        out.append(env.step(env.action_space.sample()))
        results.append(out)
        env.close()
    assert data_equivalence(results[0], results[1], exact=True)


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_make_vec(env_id: str, mode: str) -> None:
    envs = gym.make_vec(env_id, num_envs=2, vectorization_mode=mode)
    try:
        obs, infos = envs.reset(seed=0)
        assert obs.shape == (2, *envs.single_observation_space.shape)
        actions = np.asarray(infos["initial_trajectory"])
        assert actions.shape == (2, *envs.single_action_space.shape)
        _, rewards, terminated, truncated, _ = envs.step(actions)
        assert terminated.all() and not truncated.any()
        expected = []
        for seed in (0, 1):  # make_vec seeds the sub-environments seed, seed + 1
            env = gym.make(env_id)
            _, info = env.reset(seed=seed)
            expected.append(env.step(info["initial_trajectory"])[1])
            env.close()
        np.testing.assert_array_equal(rewards, expected)
        envs.step(actions)  # next-step autoreset: the finished episodes restart, no error
    finally:
        envs.close()


def test_second_step_without_reset_raises(env_id: str) -> None:
    env = gym.make(env_id).unwrapped
    with pytest.raises(RuntimeError, match="reset"):
        env.step(env.action_space.sample())  # never reset
    _, info = env.reset(seed=0)
    env.step(info["initial_trajectory"])
    with pytest.raises(RuntimeError, match="reset"):
        env.step(info["initial_trajectory"])
    env.close()


def test_bad_actions_raise_naming_the_shape(env_id: str) -> None:
    env = gym.make(env_id).unwrapped
    _, info = env.reset(seed=0)
    good = info["initial_trajectory"]
    shape = re.escape(str(env.action_space.shape))
    for bad_value in (np.nan, np.inf, -np.inf):
        bad = good.copy()
        bad[3, 0] = bad_value
        with pytest.raises(ValueError, match=rf"{shape}.*NaN or inf"):
            env.step(bad)
    for wrong in (good[:-1], good.T, good.ravel(), good[..., None]):
        with pytest.raises(ValueError, match=rf"must have shape {shape}"):
            env.step(wrong)
    # a rejected action does not use up the episode
    assert env.step(good)[2] is True
    env.close()


def test_out_of_box_values_are_clipped_and_flagged(env_id: str) -> None:
    env = gym.make(env_id).unwrapped
    space = env.action_space
    _, info = env.reset(seed=0)
    inside = info["initial_trajectory"]
    *_, info_inside = env.step(inside)
    assert info_inside["clipped"] is False

    outside = inside.copy()
    outside[10:20] = space.high[10:20] + 5.0
    env.reset(seed=0)
    _, reward_out, *_, info_out = env.step(outside)
    assert info_out["clipped"] is True
    env.reset(seed=0)
    _, reward_clip, *_, info_clip = env.step(np.clip(outside, space.low, space.high))
    assert info_clip["clipped"] is False
    assert reward_out == reward_clip
    np.testing.assert_array_equal(info_out["executed"], info_clip["executed"])
    env.close()
