"""Task-specific behaviour of the environments, the planar geometry and BasisAction."""

from __future__ import annotations

import importlib
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest

import rcnmp_opt
from rcnmp_opt.envs import BasisAction, BottlePassing2DEnv, ViaPointsEnv
from rcnmp_opt.envs.controller import PDController
from rcnmp_opt.envs.geometry import (
    bottle_reward,
    discs_hit,
    gap_crossings,
    min_distances,
    path_length,
)

BOTTLES = np.array([[0.5, -0.2], [0.5, 0.0]])
RADIUS = 0.065


def polyline(points: list[tuple[float, float]], horizon: int = 200) -> np.ndarray:
    """``horizon`` samples, evenly spaced in arc length, along the polyline through ``points``."""
    p = np.asarray(points, dtype=np.float64)
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))]
    u = np.linspace(0.0, s[-1], horizon)
    return np.column_stack([np.interp(u, s, p[:, 0]), np.interp(u, s, p[:, 1])])


# Left of the lower bottle, through the middle of the gap, right of the upper one: the
# executed path keeps 3.5 cm from both collision discs.
S_PATH = polyline([(0.5, -0.4), (0.35, -0.3), (0.35, -0.1), (0.65, -0.1), (0.65, 0.1), (0.5, 0.4)])
ONE_SIDE = polyline([(0.5, -0.4), (0.35, -0.25), (0.35, 0.05), (0.5, 0.4)])


def mirror(path: np.ndarray) -> np.ndarray:
    return np.column_stack([1.0 - path[:, 0], path[:, 1]])


def run(env: gym.Env, reference: np.ndarray) -> tuple[float, dict]:
    env.reset(seed=0)
    _, reward, _, _, info = env.step(reference)
    return reward, info


# -- registration ---------------------------------------------------------------------------------


def test_fresh_interpreter_make_with_module_prefix_and_no_heavy_imports() -> None:
    code = (
        "import sys, gymnasium as gym\n"
        "env = gym.make('rcnmp_opt:rcnmp/ViaPoints-v0')\n"
        "env.reset(seed=0)\n"
        "heavy = [m for m in ('mujoco', 'matplotlib', 'rcnmp_opt.envs.ur10') if m in sys.modules]\n"
        "assert not heavy, heavy\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


def test_reimport_does_not_register_twice() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # gymnasium warns when an id is overridden
        importlib.reload(rcnmp_opt.envs)
    assert gym.spec("rcnmp/BottlePassing2D-v0").entry_point == (
        "rcnmp_opt.envs.bottle2d:BottlePassing2DEnv"
    )
    assert "BasisAction" in rcnmp_opt.envs.__all__
    assert "EpisodicTrajectoryEnv" in rcnmp_opt.envs.__all__


# -- geometry -------------------------------------------------------------------------------------


def test_discs_hit_checks_segments_not_only_samples() -> None:
    step_over = np.array([[0.4, -0.2], [0.6, -0.2]])  # both samples far outside disc 0
    assert (min_distances(step_over[[0]], BOTTLES) > RADIUS).all()
    assert (min_distances(step_over[[1]], BOTTLES) > RADIUS).all()
    np.testing.assert_array_equal(discs_hit(step_over, BOTTLES, RADIUS), [True, False])


def test_discs_hit_is_vectorized_and_matches_per_path() -> None:
    rng = np.random.default_rng(0)
    paths = rng.uniform(0.3, 0.7, (4, 3, 5, 2)) - [0.0, 0.3]
    batched = discs_hit(paths, BOTTLES, RADIUS)
    assert batched.shape == (4, 3, 2) and batched.dtype == bool
    for idx in np.ndindex(4, 3):
        np.testing.assert_array_equal(batched[idx], discs_hit(paths[idx], BOTTLES, RADIUS))


def test_gap_crossings_counts_only_the_gap() -> None:
    across_gap = np.array([[0.4, -0.1], [0.6, -0.1]])
    through_disc = np.array([[0.4, -0.2], [0.6, -0.2]])
    beyond = np.array([[0.4, 0.3], [0.6, 0.3]])
    back_and_forth = np.array([[0.4, -0.1], [0.6, -0.1], [0.4, -0.1]])
    paths = np.stack([across_gap, through_disc, beyond])
    np.testing.assert_array_equal(gap_crossings(paths, BOTTLES, RADIUS), [1, 0, 0])
    assert int(gap_crossings(back_and_forth, BOTTLES, RADIUS)) == 2


def test_gap_crossing_at_a_sample_point_counts_once() -> None:
    via_vertex = np.array([[0.4, -0.1], [0.5, -0.1], [0.6, -0.1]])
    touch = np.array([[0.4, -0.1], [0.5, -0.1], [0.4, -0.1]])
    assert int(gap_crossings(via_vertex, BOTTLES, RADIUS)) == 1
    assert int(gap_crossings(touch, BOTTLES, RADIUS)) % 2 == 0


def test_geometry_rejects_bad_inputs() -> None:
    with pytest.raises(ValueError, match="radius"):
        discs_hit(S_PATH, BOTTLES, 0.0)
    with pytest.raises(ValueError, match="overlap"):
        gap_crossings(S_PATH, BOTTLES, 0.11)
    with pytest.raises(ValueError, match=r"\(2, 2\)"):
        gap_crossings(S_PATH, np.zeros((3, 2)), RADIUS)
    with pytest.raises(ValueError, match=r"\(\.\.\., T, 2\)"):
        path_length(np.zeros((5, 3)))


def test_path_length_and_reward_formula() -> None:
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    assert path_length(square) == pytest.approx(2.0)
    np.testing.assert_allclose(bottle_reward([2, 0], [False, True], [0.8, 1.0]), [-8.12, -0.15])


# -- BottlePassing2D ------------------------------------------------------------------------------


def test_straight_line_scores_minus_8_12() -> None:
    env = gym.make("rcnmp/BottlePassing2D-v0")
    _, info = env.reset(seed=0)
    _, reward, *_, info = env.step(info["initial_trajectory"])
    assert round(reward, 2) == -8.12
    assert info["n_bottles_down"] == 2 and info["crossed"] is False and info["crossings"] == 0
    assert info["length"] == pytest.approx(0.8, abs=0.01)
    assert info["success"] is False


@pytest.mark.parametrize("path", [S_PATH, mirror(S_PATH)], ids=["S", "reverse-S"])
def test_s_paths_with_clearance_succeed(path: np.ndarray) -> None:
    env = BottlePassing2DEnv()
    reward, info = run(env, path)
    assert (min_distances(info["executed"], BOTTLES) >= RADIUS + 0.03).all()  # as constructed
    assert info["success"] is True and info["crossings"] == 1 and info["n_bottles_down"] == 0
    assert reward == pytest.approx(-0.15 * info["length"])
    assert -0.2 < reward < -0.12


def test_path_around_both_bottles_on_one_side_does_not_cross() -> None:
    for path in (ONE_SIDE, mirror(ONE_SIDE)):
        reward, info = run(BottlePassing2DEnv(), path)
        assert info["n_bottles_down"] == 0 and info["crossed"] is False
        assert info["success"] is False
        assert reward == pytest.approx(-4.0 - 0.15 * info["length"])


def test_reward_terms_sum_to_the_reward() -> None:
    env = BottlePassing2DEnv()
    rng = np.random.default_rng(1)
    for path in (S_PATH, ONE_SIDE, np.linspace(env.start, env.goal, 200)):
        noisy = path + 0.02 * rng.standard_normal(path.shape).cumsum(0) / 5
        reward, info = run(env, noisy)
        terms = info["reward_bottles"] + info["reward_cross"] + info["reward_length"]
        assert reward == pytest.approx(terms, abs=1e-12)
        assert info["reward_bottles"] == -2.0 * info["n_bottles_down"]


def test_non_default_geometry_is_honoured() -> None:
    # The default scene turned onto the x axis by (x, y) -> (y, 0.6 - x), smaller discs,
    # shorter horizon.
    env = gym.make(
        "rcnmp/BottlePassing2D-v0",
        start=(-0.4, 0.1),
        goal=(0.4, 0.1),
        bottles=((-0.2, 0.1), (0.0, 0.1)),
        radius=0.05,
        horizon=100,
    )
    obs, info = env.reset(seed=0)
    np.testing.assert_array_equal(obs, [-0.4, 0.1, 0.4, 0.1, -0.2, 0.1, 0.0, 0.1])
    assert env.action_space.shape == (100, 2)
    line = info["initial_trajectory"]
    np.testing.assert_allclose(line[[0, -1]], [[-0.4, 0.1], [0.4, 0.1]])
    *_, info = env.step(line)
    assert info["n_bottles_down"] == 2 and info["crossed"] is False
    s_rotated = np.column_stack([S_PATH[::2, 1], 0.6 - S_PATH[::2, 0]])
    env.reset(seed=0)
    *_, info = env.step(s_rotated)
    assert info["success"] is True and info["crossings"] == 1
    # Bottles moved off the line: the straight line now knocks nothing down.
    env = BottlePassing2DEnv(bottles=((0.7, -0.2), (0.7, 0.0)))
    _, info = run(env, np.linspace(env.start, env.goal, 200))
    assert info["n_bottles_down"] == 0 and info["crossed"] is False


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"radius": 0.0}, "radius"),
        ({"radius": -0.1}, "radius"),
        ({"bottles": ((0.5, -0.2),)}, r"shape \(2, 2\)"),
        ({"bottles": ((0.5, -0.2), (0.5, -0.15))}, "overlap"),
        ({"start": (0.5, -0.4, 0.0)}, "start"),
        ({"goal": (np.nan, 0.4)}, "goal"),
        ({"horizon": 1}, "horizon"),
        ({"action_margin": 0.0}, "action_margin"),
        ({"controller": "pd"}, "controller"),
    ],
)
def test_bottle_bad_kwargs_raise(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        BottlePassing2DEnv(**kwargs)


def test_batched_score_equals_per_episode_step() -> None:
    env = BottlePassing2DEnv()
    rng = np.random.default_rng(2)
    base = np.stack([S_PATH, mirror(S_PATH), ONE_SIDE, np.linspace(env.start, env.goal, 200)])
    refs = np.concatenate([base, base + 0.05 * rng.standard_normal((4, 200, 2)).cumsum(1) / 8])
    refs[-1, 50] = 5.0  # out of the box: clipped
    rewards, infos = env.score(refs)
    assert rewards.shape == (8,) and infos["executed"].shape == (8, 200, 2)
    for n, ref in enumerate(refs):
        reward, info = run(env, ref)
        assert rewards[n] == reward
        for key, value in info.items():
            np.testing.assert_array_equal(infos[key][n], value, err_msg=key)
    assert infos["clipped"].tolist() == [False] * 7 + [True]


def test_controller_is_used() -> None:
    slow = BottlePassing2DEnv(controller=PDController(kp=1.0))
    _, info_slow = run(slow, S_PATH)
    _, info_default = run(BottlePassing2DEnv(), S_PATH)
    assert not np.allclose(info_slow["executed"], info_default["executed"])
    np.testing.assert_allclose(info_default["executed"][0], [0.5, -0.4])


def test_rgb_array_render() -> None:
    env = gym.make("rcnmp/BottlePassing2D-v0", render_mode="rgb_array")
    env.reset(seed=0)
    before = env.render()
    env.step(S_PATH)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert frame.shape == before.shape and (frame != before).any()  # the path is drawn
    env.close()
    assert BottlePassing2DEnv().render() is None
    with pytest.raises(ValueError, match="render_mode"):
        BottlePassing2DEnv(render_mode="human")


# -- ViaPoints ------------------------------------------------------------------------------------


@pytest.mark.parametrize("n_points", [2, 3, 4, 5])
@pytest.mark.parametrize("dim", [1, 2])
def test_via_points_reward_matches_hand_computation(n_points: int, dim: int) -> None:
    env = gym.make("rcnmp/ViaPoints-v0", n_points=n_points, dim=dim, horizon=50)
    rng = np.random.default_rng(n_points + 10 * dim)
    for seed in range(3):
        obs, info = env.reset(seed=seed)
        via = info["via_points"]
        assert via.shape == (n_points, 1 + dim)
        np.testing.assert_array_equal(obs, via.ravel())
        k = via[:, 0]
        assert np.all((k >= 0) & (k <= 49) & (k == np.round(k)))
        assert np.all((via[:, 1:] >= 0) & (via[:, 1:] < 1))
        np.testing.assert_array_equal(info["initial_trajectory"], np.zeros((50, dim)))
        traj = rng.uniform(0.0, 1.0, (50, dim))
        _, reward, *_, step_info = env.step(traj)
        by_hand = [
            np.sqrt(sum((traj[int(p[0]), j] - p[1 + j]) ** 2 for j in range(dim))) for p in via
        ]
        assert reward == pytest.approx(-sum(by_hand), rel=1e-12)
        np.testing.assert_allclose(step_info["errors"], by_hand, rtol=1e-12)
        assert step_info["mean_error"] == pytest.approx(np.mean(by_hand))
        assert step_info["success"] is False


def test_via_points_success_when_passing_through_points() -> None:
    env = ViaPointsEnv(n_points=3, dim=2)
    _, info = env.reset(seed=4)
    traj = np.zeros((200, 2))
    via = info["via_points"]
    traj[via[:, 0].astype(int)] = via[:, 1:]
    assert len(set(via[:, 0])) == 3  # distinct times: every point can be met exactly
    _, reward, *_, info = env.step(traj)
    assert reward == 0.0 and info["success"] is True


def test_via_points_draws_depend_on_seed_only() -> None:
    a, b = ViaPointsEnv(), ViaPointsEnv()
    np.testing.assert_array_equal(
        a.reset(seed=5)[1]["via_points"], b.reset(seed=5)[1]["via_points"]
    )
    assert not np.array_equal(a.reset(seed=6)[0], b.reset(seed=7)[0])


def test_via_points_with_controller_scores_executed_path() -> None:
    env = ViaPointsEnv(controller=PDController())
    env.reset(seed=0)
    traj = np.linspace(0.0, 1.0, 200)[:, None] ** 2
    _, reward, *_, info = env.step(traj)
    assert not np.allclose(info["executed"], traj)
    via = env.reset(seed=0)[1]["via_points"]
    expected = -np.abs(info["executed"][via[:, 0].astype(int), 0] - via[:, 1]).sum()
    assert reward == pytest.approx(expected)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"n_points": 0}, "n_points"),
        ({"dim": 0}, "dim"),
        ({"horizon": 1}, "horizon"),
        ({"success_threshold": -1.0}, "success_threshold"),
        ({"action_bound": np.inf}, "action_bound"),
        ({"distance": "nearest"}, "distance"),
        ({"points": [[1.0, 0.5, 0.5]]}, "points must be"),
        ({"points": [[1.5, 0.5]]}, "time indices"),
        ({"points": [[200.0, 0.5]]}, "time indices"),
        ({"n_points": 3, "points": [[1.0, 0.5]]}, "n_points is 3 but points holds 1"),
        ({"initial": 0}, "initial must be"),
        ({"initial": "random"}, "initial must be"),
        ({"initial": True}, "initial must be"),
    ],
)
def test_via_points_bad_kwargs_raise(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ViaPointsEnv(**kwargs)


def test_via_points_fixed_points_give_the_drawn_task_whatever_the_seed() -> None:
    drawn = ViaPointsEnv(n_points=2).reset(seed=5)[1]["via_points"]
    env = ViaPointsEnv(points=drawn.tolist())
    assert env.n_points == 2
    for seed in (0, 5, 99):
        _, info = env.reset(seed=seed)
        np.testing.assert_array_equal(info["via_points"], drawn)
    traj = np.full((200, 1), 0.5)
    other = ViaPointsEnv(n_points=2)
    other.reset(seed=5)
    assert env.step(traj)[1] == other.step(traj)[1]


def test_via_points_random_first_trajectories_span_the_range_and_keep_the_task() -> None:
    plain = ViaPointsEnv(n_points=3, dim=2)
    env = ViaPointsEnv(n_points=3, dim=2, initial=12)
    _, zero = plain.reset(seed=4)
    _, info = env.reset(seed=4)
    np.testing.assert_array_equal(info["via_points"], zero["via_points"])  # the same task
    assert "initial_trajectories" not in zero
    first = info["initial_trajectories"]
    assert first.shape == (12, 200, 2)
    np.testing.assert_array_equal(info["initial_trajectory"], first[0])
    assert first.min() >= 0.0 and first.max() < 1.0  # PCHIP stays within its knots' range
    assert first.max() - first.min() > 0.8  # they span the value range
    assert np.abs(np.diff(first, 2, axis=1)).max() < 0.01  # smooth: small second differences
    assert not np.allclose(first, env.reset(seed=5)[1]["initial_trajectories"])
    np.testing.assert_array_equal(first, env.reset(seed=4)[1]["initial_trajectories"])
    opt = rcnmp_opt.RCNMPOptimizer.from_env(env, seed=4)
    np.testing.assert_array_equal(opt.initial_trajectories, first)  # from_env starts from all
    assert [c.origin for c in opt.ask()][:12] == ["init"] * 12


def test_from_env_names_initial_trajectories_of_the_wrong_shape() -> None:
    class Env:
        action_space = gym.spaces.Box(-1.0, 1.0, (10, 2))

        def reset(self, seed: int | None = None) -> tuple[np.ndarray, dict]:
            return np.zeros(1), {"initial_trajectories": np.zeros((3, 9, 2))}

    with pytest.raises(ValueError, match=r'info\["initial_trajectories"\] has trajectories of '
                       r"shape \(9, 2\), expected \(10, 2\)"):  # fmt: skip
        rcnmp_opt.RCNMPOptimizer.from_env(Env())


def test_via_points_curve_distance_is_the_distance_to_the_graph() -> None:
    env = ViaPointsEnv(n_points=2, dim=1, horizon=11, distance="curve")
    env.reset(seed=0)
    env._via_points = np.array([[2.0, 0.5], [8.0, 0.0]])
    step = np.where(np.arange(11) >= 5, 1.0, 0.0)[:, None]  # 0 up to t=4, 1 from t=5
    _, reward, _, _, info = env.step(step)
    # times scaled onto [0, 1]: the graph is flat at 0 up to t=0.4, jumps to 1 by t=0.5, flat
    # after; each point is nearest to the jump segment, not to the flat parts (0.5 and 1 away)
    jump = np.array([[0.4, 0.0], [0.5, 1.0]])
    for i, p in enumerate([(0.2, 0.5), (0.8, 0.0)]):
        a, b = jump
        s = np.clip(np.dot(np.subtract(p, a), b - a) / np.dot(b - a, b - a), 0, 1)
        to_jump = np.linalg.norm(np.subtract(p, a + s * (b - a)))
        flat = 0.5 if i == 0 else 1.0
        assert info["errors"][i] == pytest.approx(min(flat, to_jump))
    assert reward == pytest.approx(-info["errors"].sum())
    # never more than the time reading, on random trajectories and tasks
    rng = np.random.default_rng(0)
    timed = ViaPointsEnv(n_points=3, dim=2, horizon=50)
    curve = ViaPointsEnv(n_points=3, dim=2, horizon=50, distance="curve")
    for seed in range(5):
        timed.reset(seed=seed)
        curve.reset(seed=seed)
        traj = rng.random((50, 2))
        e_time = timed.step(traj)[4]["errors"]
        e_curve = curve.step(traj)[4]["errors"]
        assert np.all(e_curve <= e_time + 1e-12) and np.any(e_curve < e_time)


# -- BasisAction ----------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", ["rcnmp/ViaPoints-v0", "rcnmp/BottlePassing2D-v0"])
def test_basis_action_zero_weights_give_initial_trajectory_reward(env_id: str) -> None:
    plain = gym.make(env_id, horizon=120)
    _, info = plain.reset(seed=3)
    _, expected, *_ = plain.step(info["initial_trajectory"])
    env = BasisAction(gym.make(env_id, horizon=120), n_basis=7)
    d = info["initial_trajectory"].shape[1]
    assert env.action_space.shape == (7 * d,)
    assert env.action_space.dtype == np.float32
    env.reset(seed=3)
    _, reward, terminated, _, info = env.step(np.zeros(7 * d))
    assert reward == expected and terminated


def test_basis_action_maps_weights_onto_the_initial_trajectory() -> None:
    env = BasisAction(BottlePassing2DEnv(), n_basis=5, scale=0.1)
    _, info = env.reset(seed=0)
    w = np.linspace(-1.0, 1.0, 10)
    ref = env.action(w)
    np.testing.assert_allclose(ref, info["initial_trajectory"] + env.basis.offsets(0.1 * w, 2))
    assert ref.shape == (200, 2)
    with pytest.raises(ValueError, match=r"\(10,\)"):
        env.step(np.zeros(9))
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(np.full(10, np.nan))


def test_basis_action_requires_reset_and_a_2d_box() -> None:
    env = BasisAction(BottlePassing2DEnv(), n_basis=4)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(8))
    with pytest.raises(ValueError, match=r"\(T, d\)"):
        BasisAction(gym.make("Pendulum-v1"))
    with pytest.raises(ValueError, match="scale"):
        BasisAction(BottlePassing2DEnv(), scale=0.0)
