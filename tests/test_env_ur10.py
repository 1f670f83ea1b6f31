"""BottlePassingUR10 (docs/environments.md): model, physical outcomes, tracking, rendering."""

from __future__ import annotations

import ctypes.util
import os
import subprocess
import sys
import textwrap

import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import data_equivalence

from rcnmp_opt.envs.controller import PDController
from rcnmp_opt.envs.geometry import min_distances
from rcnmp_opt.envs.ur10 import UNSTABLE_REWARD, BottlePassingUR10Env

T = 200
START, GOAL = np.array([0.5, -0.4]), np.array([0.5, 0.4])
BOTTLES = np.array([[0.5, -0.2], [0.5, 0.0]])
RADIUS = 0.065


def square_s(side: float = 1.0, width: float = 0.1) -> np.ndarray:
    """An S reference (T, 2): up beside bottle 1, across the gap at y = -0.1, up beside bottle
    2 on the other side, to the goal. ``side=-1`` mirrors it (the other mode of the task)."""
    x0 = 0.5
    way = np.array(
        [
            [x0, -0.4],
            [x0 + side * width, -0.32],
            [x0 + side * width, -0.1],
            [x0 - side * width, -0.1],
            [x0 - side * width, 0.1],
            [x0, 0.2],
            [x0, 0.4],
        ]
    )
    knots = np.array([0.0, 0.12, 0.32, 0.45, 0.62, 0.72, 0.9])
    t = np.linspace(0.0, 1.0, T)
    return np.column_stack([np.interp(t, knots, way[:, 0]), np.interp(t, knots, way[:, 1])])


@pytest.fixture(scope="module")
def env() -> BottlePassingUR10Env:
    e = BottlePassingUR10Env()
    yield e
    e.close()


# -- the model --------------------------------------------------------------------------------


def _dh_flange(q: np.ndarray) -> np.ndarray:
    """Flange pose (4, 4) in the base frame from UR's UR10 DH table (standard convention)."""
    d = [0.1273, 0.0, 0.0, 0.163941, 0.1157, 0.0922]
    a = [0.0, -0.612, -0.5723, 0.0, 0.0, 0.0]
    alpha = [np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0]
    pose = np.eye(4)
    for qi, di, ai, al in zip(q, d, a, alpha, strict=True):
        ct, st, ca, sa = np.cos(qi), np.sin(qi), np.cos(al), np.sin(al)
        pose = pose @ np.array(
            [
                [ct, -st * ca, st * sa, ai * ct],
                [st, ct * ca, -ct * sa, ai * st],
                [0.0, sa, ca, di],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )
    return pose


def test_mjcf_follows_the_ur10_dh_table_and_masses(env: BottlePassingUR10Env) -> None:
    model, data = env.model, mujoco.MjData(env.model)
    base = model.body("base")
    rotation = np.zeros(9)
    mujoco.mju_quat2Mat(rotation, base.quat)
    base_pose = np.eye(4)
    base_pose[:3, :3], base_pose[:3, 3] = rotation.reshape(3, 3), base.pos
    flange = model.site("flange").id
    for q in np.random.default_rng(0).uniform(-np.pi, np.pi, size=(5, 6)):
        data.qpos[:6] = q
        mujoco.mj_kinematics(model, data)
        expected = base_pose @ _dh_flange(q)
        np.testing.assert_allclose(data.site_xpos[flange], expected[:3, 3], atol=1e-12)
        np.testing.assert_allclose(
            data.site_xmat[flange].reshape(3, 3), expected[:3, :3], atol=1e-12
        )
    links = ["shoulder_link", "upper_arm_link", "forearm_link"]
    links += ["wrist_1_link", "wrist_2_link", "wrist_3_link"]
    masses = [model.body(b).mass[0] for b in links]
    np.testing.assert_allclose(masses, [7.1, 12.7, 4.27, 2.0, 2.0, 0.365])


def test_bad_kwargs_raise_precise_errors() -> None:
    with pytest.raises(ValueError, match="frame_skip"):
        BottlePassingUR10Env(frame_skip=0)
    with pytest.raises(ValueError, match="physics timestep"):
        BottlePassingUR10Env(frame_skip=1)  # 50 ms steps
    with pytest.raises(ValueError, match="settle_time"):
        BottlePassingUR10Env(settle_time=-1.0)
    with pytest.raises(ValueError, match="placement_noise"):
        BottlePassingUR10Env(placement_noise=np.nan)
    with pytest.raises(ValueError, match="width"):
        BottlePassingUR10Env(width=0)
    with pytest.raises(ValueError, match="camera_name"):
        BottlePassingUR10Env(camera_name="nowhere")
    with pytest.raises(ValueError, match=r"start .* out of the UR10's reach"):
        BottlePassingUR10Env(start=(2.0, 0.0))
    with pytest.raises(ValueError, match="overlap"):  # checked by the planar task
        BottlePassingUR10Env(bottles=((0.5, 0.0), (0.5, 0.1)))


def test_reset_places_the_bottles_with_np_random_only() -> None:
    a, b = BottlePassingUR10Env(placement_noise=0.004), BottlePassingUR10Env(placement_noise=0.004)
    _, info_a = a.reset(seed=5)
    _, info_b = b.reset(seed=5)
    np.testing.assert_array_equal(info_a["bottle_positions"], info_b["bottle_positions"])
    assert not np.array_equal(info_a["bottle_positions"], BOTTLES)
    _, info_c = a.reset(seed=6)
    assert not np.array_equal(info_a["bottle_positions"], info_c["bottle_positions"])
    # the arm starts at the start pose with the held bottle at the start point
    np.testing.assert_allclose(
        a.data.site_xpos[a.model.site("held_bottle").id, :2], START, atol=1e-6
    )


# -- physical outcomes ------------------------------------------------------------------------


def test_straight_line_knocks_both_bottles_down(env: BottlePassingUR10Env) -> None:
    _, info = env.reset(seed=0)
    _, reward, terminated, _, info = env.step(info["initial_trajectory"])
    assert terminated and not info["unstable"]
    assert info["n_bottles_down"] == 2 and info["n_bottles_touched"] == 2
    assert np.all(info["bottle_shift"] > 0.02)  # pushed along, well past the 2 cm criterion
    assert not info["crossed"] and not info["success"]
    assert reward == pytest.approx(-2 * 2 - 4 - 0.15 * info["length"])
    assert reward == pytest.approx(-8.12, abs=0.01)


@pytest.mark.slow
@pytest.mark.parametrize("side", [1.0, -1.0], ids=["S", "reverse-S"])
def test_s_path_with_3cm_clearance_succeeds(env: BottlePassingUR10Env, side: float) -> None:
    reference = square_s(side)
    planned = PDController().execute(reference, start=START, goal=GOAL)
    assert np.all(min_distances(planned, BOTTLES) - RADIUS >= 0.03)  # the premise
    env.reset(seed=0)
    _, reward, *_, info = env.step(reference)
    assert info["success"] and info["crossed"] and not info["unstable"]
    assert info["n_bottles_down"] == 0 and info["n_bottles_touched"] == 0
    assert np.all(info["bottle_tilt"] < np.radians(1.0)) and np.all(info["bottle_shift"] < 1e-3)
    assert reward == pytest.approx(-0.15 * info["length"])
    assert -0.2 < reward < -0.12


@pytest.mark.slow
def test_held_bottle_tracks_the_planned_path_within_1cm(env: BottlePassingUR10Env) -> None:
    reference = square_s()
    env.reset(seed=0)
    *_, info = env.step(reference)
    np.testing.assert_array_equal(
        info["planned"], PDController().execute(reference, start=START, goal=GOAL)
    )
    error = np.linalg.norm(info["executed"] - info["planned"], axis=-1)
    assert info["tracking_error"] == pytest.approx(error.max())
    assert info["tracking_error"] < 0.01
    np.testing.assert_allclose(info["executed"][-1], GOAL, atol=0.01)


@pytest.mark.slow
def test_light_graze_touches_without_knocking_down(env: BottlePassingUR10Env) -> None:
    # 5.5 cm from the centres: inside the 6.5 cm discs of the planar task (both down there),
    # but physically the bottles (touching at 6 cm) are only brushed and nudged.
    reference = square_s()
    reference[:, 0] = 0.5 + (reference[:, 0] - 0.5) * 0.55
    env.reset(seed=0)
    *_, info = env.step(reference)
    assert np.all(min_distances(info["planned"], BOTTLES) < 0.056)
    assert info["n_bottles_touched"] == 2 and info["n_bottles_down"] == 0
    assert np.all(info["bottle_shift"] < 0.02) and np.all(info["bottle_tilt"] < np.radians(45))
    assert info["success"]


# -- robustness -------------------------------------------------------------------------------


@pytest.mark.slow
def test_wild_reference_neither_crashes_nor_gives_nonfinite_reward(
    env: BottlePassingUR10Env,
) -> None:
    rng = np.random.default_rng(0)
    jagged = np.where(np.arange(T)[:, None] % 2 == 0, 1e6, -1e6) * np.ones((T, 2))
    for reference in (jagged, rng.uniform(-50.0, 50.0, size=(T, 2))):
        env.reset(seed=0)
        _, reward, terminated, _, info = env.step(reference)
        assert terminated and info["clipped"] is True
        assert np.isfinite(reward)
        assert np.all(np.isfinite(info["executed"]))
        assert np.isfinite(info["tracking_error"])


@pytest.mark.slow
def test_unstable_simulation_is_penalized_not_raised() -> None:
    env = BottlePassingUR10Env()
    env.model.jnt_actfrcrange[:] = (-1e12, 1e12)  # unclamped, absurdly stiff joint servos
    env.model.actuator_gainprm[:6, 0] *= 1e6
    env.model.actuator_biasprm[:6, 1] *= 1e6
    env.reset(seed=0)
    _, reward, terminated, _, info = env.step(square_s())
    assert terminated and info["unstable"] and not info["success"]
    assert reward == UNSTABLE_REWARD == info["reward_unstable"]
    assert np.all(np.isfinite(info["executed"]))
    env.close()


@pytest.mark.slow
def test_same_seed_copies_agree_exactly() -> None:
    results = []
    for _ in range(2):
        env = BottlePassingUR10Env(placement_noise=0.004)
        out = [env.reset(seed=3)]
        out.append(env.step(square_s()))
        out.append(env.reset())
        out.append(env.step(out[0][1]["initial_trajectory"]))
        results.append(out)
        env.close()
    assert data_equivalence(results[0], results[1], exact=True)


@pytest.mark.slow
def test_score_matches_step(env: BottlePassingUR10Env) -> None:
    _, info = env.reset(seed=0)
    references = np.stack([info["initial_trajectory"], square_s()])
    rewards, infos = env.score(references)
    for i, reference in enumerate(references):
        env.reset(seed=0)
        _, reward, *_, step_info = env.step(reference)
        assert rewards[i] == reward
        np.testing.assert_array_equal(infos["executed"][i], step_info["executed"])
        assert infos["n_bottles_down"][i] == step_info["n_bottles_down"]


# -- rendering --------------------------------------------------------------------------------

_RENDER_SCRIPT = textwrap.dedent(
    """
    import numpy as np
    from rcnmp_opt.envs.ur10 import BottlePassingUR10Env
    env = BottlePassingUR10Env(render_mode="rgb_array", width=160, height=120)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (120, 160, 3) and frame.dtype == np.uint8, (frame.shape, frame.dtype)
    colours = len(np.unique(frame.reshape(-1, 3), axis=0))
    print("STATS", float(frame.std()), colours)
    env.close()
    """
)


@pytest.mark.slow
def test_rgb_array_frame_with_osmesa_is_not_blank() -> None:
    if ctypes.util.find_library("OSMesa") is None:
        pytest.skip("OSMesa is not installed (apt-get install libosmesa6, or `make sysdeps`)")
    # A fresh process: the OpenGL platform is fixed when PyOpenGL is first imported.
    environ = {**os.environ, "MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa"}
    done = subprocess.run(
        [sys.executable, "-c", _RENDER_SCRIPT],
        env=environ,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    line = next(x for x in done.stdout.splitlines() if x.startswith("STATS"))
    std, colours = float(line.split()[1]), int(line.split()[2])
    assert std > 10.0 and colours > 50


def test_human_mode_without_display_fails_cleanly() -> None:
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        pytest.skip("a display is available; this checks the headless failure")
    env = BottlePassingUR10Env(render_mode="human")
    env.reset(seed=0)
    with pytest.raises(RuntimeError, match="needs a display"):
        env.render()
    env.close()


def test_offscreen_without_gl_backend_or_display_fails_cleanly(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    for name in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY"):
        monkeypatch.delenv(name, raising=False)
    env = BottlePassingUR10Env(render_mode="rgb_array")
    env.reset(seed=0)
    with pytest.raises(RuntimeError, match="MUJOCO_GL=egl"):
        env.render()
    env.close()
