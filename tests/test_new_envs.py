"""The tasks beyond the paper (docs/environments.md): ArmViaPoints, BottleSlalom2D and OpenLoop.

The episodic contract itself (check_env, make_vec, determinism, bad actions) runs for every
registered id in ``test_env_contract.py``, these ids included; the property tests in
``test_properties.py``. Here: what each task computes.
"""

from __future__ import annotations

import doctest
import importlib
import subprocess
import sys
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

import rcnmp_opt  # noqa: F401  (registers the environments)
from rcnmp_opt.envs import (
    ENV_IDS,
    ArmViaPointsEnv,
    BottleSlalom2DEnv,
    OpenLoop,
    gate_crossings,
)
from rcnmp_opt.envs.arm_via_points import forward_kinematics
from rcnmp_opt.envs.geometry import discs_hit

NEW_IDS = [
    "rcnmp/ArmViaPoints-v0",
    "rcnmp/BottleSlalom2D-v0",
    "rcnmp/OpenLoopPusher-v0",
    "rcnmp/OpenLoopPointMaze-v0",
]


def test_new_ids_are_registered() -> None:
    assert set(NEW_IDS) <= set(ENV_IDS)
    assert all(i in gym.registry for i in NEW_IDS)


@pytest.mark.parametrize("env_id", NEW_IDS)
def test_make_loads_neither_torch_nor_scipy(env_id: str) -> None:
    code = (
        f"import gymnasium as gym, rcnmp_opt; env = gym.make({env_id!r}); "
        "_, info = env.reset(seed=0); env.step(info['initial_trajectory']); "
        "import sys; assert not {'torch', 'scipy'} & set(sys.modules), sorted(sys.modules)"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


@pytest.mark.parametrize(
    "module",
    [
        "rcnmp_opt.envs",
        "rcnmp_opt.envs.arm_via_points",
        "rcnmp_opt.envs.bottle_slalom",
        "rcnmp_opt.envs.open_loop",
        "rcnmp_opt.envs.geometry",
    ],
)
def test_docstring_examples(module: str) -> None:
    assert doctest.testmod(importlib.import_module(module)).failed == 0


# ---------------------------------------------------------------------------- ArmViaPoints


def test_forward_kinematics() -> None:
    lengths = np.array([0.5, 0.3, 0.2])
    np.testing.assert_allclose(forward_kinematics(np.zeros(3), lengths), [1.0, 0.0])
    np.testing.assert_allclose(forward_kinematics([np.pi / 2, 0, 0], lengths), [0, 1], atol=1e-12)
    # folded back: the last two links cancel the first's 0.5 m
    np.testing.assert_allclose(forward_kinematics([0, np.pi, 0], lengths), [0.0, 0.0], atol=1e-12)
    assert forward_kinematics(np.zeros((4, 7, 3)), lengths).shape == (4, 7, 2)
    with pytest.raises(ValueError, match="shape"):
        forward_kinematics(np.zeros(2), lengths)


def _through_postures(env: ArmViaPointsEnv, postures: np.ndarray) -> np.ndarray:
    """A joint trajectory that holds the first drawn posture, then moves linearly between them."""
    knots = np.r_[0, env.time_indices]
    q = np.vstack([postures[:1], postures])
    t = np.arange(env.horizon)
    return np.column_stack([np.interp(t, knots, q[:, j]) for j in range(env.n_links)])


def test_arm_tasks_are_drawn_per_seed_and_always_feasible() -> None:
    env = ArmViaPointsEnv()
    seen = []
    for seed in range(6):
        obs, info = env.reset(seed=seed)
        assert obs in env.observation_space
        points = info["via_points"]
        np.testing.assert_array_equal(points[:, 0], [25, 50, 74, 99])
        np.testing.assert_array_equal(points[-1, 1:], info["goal"])
        np.testing.assert_allclose(
            forward_kinematics(info["via_postures"], env.link_lengths), points[:, 1:]
        )
        _, reward, _, _, out = env.step(_through_postures(env, info["via_postures"]))
        assert out["success"] and out["errors"].max() < 1e-9
        assert reward == pytest.approx(out["reward_distance"] + out["reward_smoothness"])
        assert out["reward_smoothness"] == pytest.approx(-out["smoothness"])  # weight 1
        np.testing.assert_allclose(out["hand_path"][points[:, 0].astype(int)], points[:, 1:])
        seen.append(obs)
    assert not np.array_equal(seen[0], seen[1])
    np.testing.assert_array_equal(env.reset(seed=0)[0], seen[0])


def test_arm_reward_terms_by_hand() -> None:
    env = ArmViaPointsEnv(n_links=3, link_lengths=(0.5, 0.3, 0.2), n_points=2, horizon=30,
                          smoothness_weight=0.5)  # fmt: skip
    _, info = env.reset(seed=4)
    q = np.random.default_rng(0).uniform(-1, 1, (30, 3))
    _, reward, _, _, out = env.step(q)
    hand = forward_kinematics(q, env.link_lengths)
    k = info["via_points"][:, 0].astype(int)
    errors = np.linalg.norm(hand[k] - info["via_points"][:, 1:], axis=1)
    smooth = float(np.sum((q[2:] - 2 * q[1:-1] + q[:-2]) ** 2))
    np.testing.assert_allclose(out["errors"], errors)
    assert out["smoothness"] == pytest.approx(smooth)
    assert reward == pytest.approx(-errors.sum() - 0.5 * smooth)
    np.testing.assert_array_equal(out["executed"], q)
    assert out["success"] is False
    # the arm at rest is smooth: only the distances count
    env.reset(seed=4)
    _, reward, _, _, out = env.step(info["initial_trajectory"])
    assert out["smoothness"] == 0.0 and reward == pytest.approx(-out["errors"].sum())


def test_arm_score_matches_step() -> None:
    env = ArmViaPointsEnv()
    env.reset(seed=1)
    refs = np.random.default_rng(1).uniform(-4, 4, (5, *env.action_space.shape))
    rewards, infos = env.score(refs)
    for i, ref in enumerate(refs):
        env.reset(seed=1)
        _, reward, _, _, out = env.step(ref)
        assert reward == rewards[i]
        assert out["clipped"] == infos["clipped"][i]
        np.testing.assert_array_equal(out["hand_path"], infos["hand_path"][i])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"n_links": 0}, "n_links"),
        ({"n_links": 2, "link_lengths": (1.0, 1.0, 1.0)}, "link_lengths"),
        ({"link_lengths": (0.2, 0.2, 0.2, 0.2, 0.0)}, "link_lengths"),
        ({"n_points": -1}, "n_points"),
        ({"n_points": 3, "horizon": 4}, "horizon"),
        ({"draw_range": 0.0}, "draw_range"),
        ({"draw_range": 4.0}, "draw_range"),
        ({"smoothness_weight": -1.0}, "smoothness_weight"),
        ({"success_threshold": float("nan")}, "success_threshold"),
    ],
)
def test_arm_refuses_bad_parameters(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ArmViaPointsEnv(**kwargs)


# ---------------------------------------------------------------------------- BottleSlalom2D


def test_gate_crossings() -> None:
    gate = np.array([[0.0, 0.0], [0.2, 0.0], [0.4, 0.0]])
    through = [[0.1, -1.0], [0.1, 0.0], [0.1, 1.0], [0.1, 2.0]]
    around = [[-0.5, -1.0], [-0.5, 1.0], [-0.5, 2.0], [-0.5, 3.0]]
    there_and_back = [[0.1, -1.0], [0.1, 1.0], [0.3, 1.0], [0.3, -1.0]]
    counts = gate_crossings(np.array([through, around, there_and_back]), gate, 0.05)
    assert counts.tolist() == [1, 0, 2]
    with pytest.raises(ValueError, match="two discs"):
        gate_crossings(through, gate[:1], 0.05)


def _slalom(env: BottleSlalom2DEnv, gates: list[np.ndarray], gaps: tuple[int, ...]) -> np.ndarray:
    """A reference through the centre of one gap per gate: a piecewise-linear path, smoothed."""
    points = [env.start] + [0.5 * (g[i] + g[i + 1]) for g, i in zip(gates, gaps, strict=True)]
    points.append(env.goal)
    t = np.linspace(0.0, 1.0, env.horizon)
    knots = np.linspace(0.0, 1.0, len(points))
    path = np.column_stack([np.interp(t, knots, np.array(points)[:, j]) for j in range(2)])
    kernel = np.ones(15) / 15  # round the corners a little
    padded = np.pad(path, ((7, 7), (0, 0)), mode="edge")
    return np.column_stack([np.convolve(padded[:, j], kernel, mode="valid") for j in range(2)])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_slalom_straight_line_fails_and_slaloms_succeed_in_several_modes(seed: int) -> None:
    env = BottleSlalom2DEnv()
    obs, info = env.reset(seed=seed)
    assert obs in env.observation_space and obs.shape == (24,)
    assert np.all(np.abs(info["gate_shifts"]) <= 0.02)
    _, reward, _, _, out = env.step(info["initial_trajectory"])
    assert round(reward, 2) == -12.15
    assert out["n_bottles_down"] == 2 and out["gates_passed"].tolist() == [False, True, False]
    assert out["n_gates_missed"] == 2 and out["success"] is False
    assert out["subgoals"].tolist() == [False, True, False]  # the middle gate, passed cleanly
    lengths = []
    for gaps in [(0, 1, 0), (1, 1, 0), (0, 0, 0), (1, 2, 1)]:
        env.reset(seed=seed)
        _, reward, _, _, out = env.step(_slalom(env, info["gates"], gaps))
        assert out["success"], (gaps, out["n_bottles_down"], out["gate_crossings"])
        assert out["subgoals"].all()
        assert reward == pytest.approx(out["reward_length"]) and reward > -0.2
        lengths.append(out["length"])
    assert max(lengths) - min(lengths) < 0.05  # modes of about equal length


def test_slalom_random_smooth_paths_rarely_succeed() -> None:
    from rcnmp_opt.rcnmp.operators import smooth_noise

    rng = np.random.default_rng(0)
    rates = {}
    for env in (BottleSlalom2DEnv(), gym.make("rcnmp/BottlePassing2D-v0").unwrapped):
        successes = 0
        for seed in range(5):
            _, info = env.reset(seed=seed)
            noise = smooth_noise(rng, 1000, env.horizon, 2, 0.15, n_knots=6)
            _, infos = env.score(info["initial_trajectory"] + noise)
            successes += int(infos["success"].sum())
        rates[type(env).__name__] = successes / 5000
    assert 0 < rates["BottleSlalom2DEnv"] < 0.01
    assert rates["BottleSlalom2DEnv"] < rates["BottlePassing2DEnv"] / 5


def test_slalom_score_matches_step_and_jitter() -> None:
    env = BottleSlalom2DEnv()
    _, info = env.reset(seed=5)
    refs = info["initial_trajectory"] + np.random.default_rng(2).normal(0, 0.1, (4, 200, 2))
    rewards, infos = env.score(refs)
    assert infos["gate_crossings"].shape == (4, 3) and infos["executed"].shape == (4, 200, 2)
    for i, ref in enumerate(refs):
        env.reset(seed=5)
        _, reward, _, _, out = env.step(ref)
        assert reward == rewards[i] and out["success"] == infos["success"][i]
        np.testing.assert_array_equal(out["gate_crossings"], infos["gate_crossings"][i])
    fixed = BottleSlalom2DEnv(gate_jitter=0.0)
    assert np.array_equal(fixed.reset(seed=0)[0], fixed.reset(seed=1)[0])
    assert not np.array_equal(env.reset(seed=0)[0], env.reset(seed=1)[0])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"gates": [[(0.0, 0.0), (0.1, 0.0)]]}, "overlap"),
        ({"gates": [[(0.0, 0.0)]]}, "k >= 2"),
        ({"gates": []}, "at least one gate"),
        ({"gate_jitter": -0.01}, "gate_jitter"),
        ({"radius": 0.0}, "radius"),
        ({"start": (0.0, float("nan"))}, "start"),
        ({"action_margin": 0.0}, "action_margin"),
    ],
)
def test_slalom_refuses_bad_parameters(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        BottleSlalom2DEnv(**kwargs)


# ---------------------------------------------------------------------------- OpenLoop


def _manual(env_id: str, seed: int, controls: np.ndarray, **kwargs: Any) -> tuple[float, Any]:
    env = gym.make(env_id, **kwargs)
    env.reset(seed=seed)
    total, obs = 0.0, None
    for u in controls:
        obs, r, terminated, truncated, _ = env.step(u.astype(env.action_space.dtype))
        total += float(r)
        if terminated or truncated:
            break
    env.close()
    return total, obs


def test_open_loop_classic_control_is_the_episode_return() -> None:
    env = OpenLoop("Pendulum-v1", horizon=40)
    assert env.action_space.shape == (40, 1) and env.action_space.dtype == np.float64
    np.testing.assert_array_equal(env.action_space.high, np.full((40, 1), 2.0))
    controls = np.random.default_rng(0).uniform(-2, 2, (40, 1))
    for seed in (None, 5):
        obs, info = env.reset(seed=seed)
        assert info["inner_seed"] == (0 if seed is None else 5)
        inner = gym.make("Pendulum-v1")
        np.testing.assert_array_equal(obs, inner.reset(seed=info["inner_seed"])[0])
        _, reward, terminated, truncated, out = env.step(controls)
        total, final = _manual("Pendulum-v1", info["inner_seed"], controls)
        assert (terminated, truncated) == (True, False)
        assert reward == total == out["reward_return"]
        np.testing.assert_array_equal(out["final_observation"], final)
        assert out["steps"] == 40 and "success" not in out  # Pendulum has no goal to reach
        np.testing.assert_array_equal(out["executed"], controls)


def test_open_loop_reset_without_a_seed_restarts_the_same_instance() -> None:
    env = OpenLoop("Pendulum-v1", horizon=10, reset_seed=3)
    first, _ = env.reset()
    env.step(np.ones((10, 1)))
    again, _ = env.reset()
    np.testing.assert_array_equal(first, again)
    np.testing.assert_array_equal(first, gym.make("Pendulum-v1").reset(seed=3)[0])
    assert not np.array_equal(first, env.reset(seed=4)[0])


def test_open_loop_early_end_leaves_the_remaining_controls_unused() -> None:
    env = OpenLoop(gym.make("Pendulum-v1", max_episode_steps=15), horizon=30)
    env.reset(seed=1)
    controls = np.random.default_rng(3).uniform(-2, 2, (30, 1))
    _, reward, _, _, out = env.step(controls)
    assert out["steps"] == 15 and out["truncated"] and not out["terminated"]
    np.testing.assert_array_equal(out["executed"][:15], controls[:15])
    assert np.all(out["executed"][15:] == 0)
    assert reward == _manual("Pendulum-v1", 1, controls, max_episode_steps=15)[0]


class _Walk(gym.Env[np.ndarray, np.ndarray]):
    """A point on a line pushed by the action; the episode ends at x >= 1 (a success)."""

    def __init__(self, key: str) -> None:
        self.key = key
        self.action_space = spaces.Box(-0.5, 0.5, shape=(1,), dtype=np.float32)
        self.observation_space = spaces.Box(-10.0, 10.0, shape=(1,), dtype=np.float32)
        self.x = 0.0

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple:
        super().reset(seed=seed)
        self.x = float(self.np_random.uniform(-0.1, 0.1))
        return np.array([self.x], np.float32), {}

    def step(self, action: np.ndarray) -> tuple:
        self.x += float(action[0])
        done = self.x >= 1.0
        return np.array([self.x], np.float32), -abs(1.0 - self.x), done, False, {self.key: done}


@pytest.mark.parametrize("key", ["success", "is_success"])
def test_open_loop_reads_the_inner_success_flag_and_stops_at_termination(key: str) -> None:
    env = OpenLoop(_Walk(key), horizon=10)
    _, info = env.reset(seed=0)
    np.testing.assert_array_equal(info["initial_trajectory"], np.zeros((10, 1)))
    _, _, _, _, out = env.step(np.full((10, 1), 0.5))
    assert out["success"] is True and out["terminated"] and out["steps"] in (2, 3)
    assert np.all(out["executed"][out["steps"] :] == 0)
    env.reset(seed=0)
    _, _, _, _, out = env.step(np.full((10, 1), 0.05))
    assert out["success"] is False and out["steps"] == 10


def test_open_loop_pusher_mujoco() -> None:
    env = gym.make("rcnmp/OpenLoopPusher-v0")
    obs, _ = env.reset(seed=2)
    assert obs.shape == (23,) and env.action_space.shape == (100, 7)
    controls = np.random.default_rng(0).uniform(-2, 2, (100, 7))
    _, reward, _, _, out = env.step(controls)
    total, final = _manual("Pusher-v5", 2, controls)
    assert reward == total and out["steps"] == 100 and "success" not in out
    np.testing.assert_array_equal(out["final_observation"], final)
    terms = sum(v for k, v in out.items() if k.startswith("reward_") and k != "reward_return")
    assert terms == pytest.approx(reward)


def test_open_loop_flattens_dict_observations() -> None:
    env = gym.make("rcnmp/OpenLoopPointMaze-v0")
    obs, info = env.reset(seed=1)
    inner = env.unwrapped.env
    assert isinstance(inner.observation_space, spaces.Dict)
    manual = OpenLoop("PointMaze_UMazeDense-v3", horizon=5)
    raw, _ = manual.env.reset(seed=1)
    np.testing.assert_array_equal(obs, spaces.flatten(manual.env.observation_space, raw))
    assert obs.shape == (8,) and obs in env.observation_space
    _, reward, _, _, out = env.step(info["initial_trajectory"])
    assert out["final_observation"].shape == (8,) and isinstance(out["success"], bool)
    assert out["steps"] == 150 and reward > 0  # the dense reward exp(-distance) per step


def test_open_loop_refuses_what_it_cannot_drive() -> None:
    with pytest.raises(ValueError, match="Box"):
        OpenLoop("CartPole-v1", horizon=10)  # a discrete action space
    unbounded = _Walk("success")
    unbounded.action_space = spaces.Box(-np.inf, np.inf, shape=(1,), dtype=np.float32)
    with pytest.raises(ValueError, match="finite"):
        OpenLoop(unbounded, horizon=10)
    with pytest.raises(ValueError, match="env must be"):
        OpenLoop(42, horizon=10)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="env_kwargs"):
        OpenLoop(_Walk("success"), horizon=10, env_kwargs={"g": 1.0})
    with pytest.raises(ValueError, match="reset_seed"):
        OpenLoop("Pendulum-v1", horizon=10, reset_seed=1.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="horizon"):
        OpenLoop("Pendulum-v1", horizon=1)


def test_slalom_subgoals_are_the_gates_passed_without_one_of_their_bottles_down() -> None:
    env = BottleSlalom2DEnv()
    _, info = env.reset(seed=4)
    rng = np.random.default_rng(0)
    line = info["initial_trajectory"]
    wiggle = np.sin(np.linspace(0, np.pi, line.shape[0]))[None, :, None]
    refs = line + rng.normal(0.0, 0.15, (400, 1, 2)) * wiggle  # paths through gaps and bottles
    _, out = env.score(refs)
    sizes = [len(g) for g in env.gates]
    down = np.split(
        discs_hit(out["executed"], np.vstack(env.gates), env.radius), np.cumsum(sizes)[:-1], axis=1
    )
    expected = out["gates_passed"] & ~np.stack([d.any(axis=1) for d in down], axis=1)
    np.testing.assert_array_equal(out["subgoals"], expected)
    np.testing.assert_array_equal(out["subgoals"].all(axis=1), out["success"])
    # the rollouts make every kind: passed cleanly, passed with a bottle of the gate down, missed
    assert (out["subgoals"]).any() and (out["gates_passed"] & ~out["subgoals"]).any()
    assert (~out["gates_passed"]).any()
