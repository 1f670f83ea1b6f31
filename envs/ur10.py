"""BottlePassingUR10: the bottle-passing task with a simulated UR10 in MuJoCo (paper IV.C).

The planar task of :mod:`rcnmp_opt.envs.bottle2d` (paper IV.C), executed physically: the PD
controller plans the planar path, a UR10 carrying a bottle at its flange tracks it at a fixed
height with a fixed tool orientation, and what happens to the two standing bottles decides the
reward. The model is ``assets/ur10_bottles.xml`` (the project's own UR10, built from Universal
Robots' published DH and mass parameters; see the comment at its top).
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import warnings
from importlib import resources
from typing import Any, ClassVar

import mujoco
import numpy as np
from gymnasium.envs.mujoco.mujoco_rendering import MujocoRenderer
from numpy.typing import ArrayLike

from rcnmp_opt.envs.bottle2d import BottlePassing2DEnv
from rcnmp_opt.envs.controller import PDController
from rcnmp_opt.envs.geometry import bottle_reward_terms, gap_crossings, path_length

# gymnasium-robotics prints an unrelated notice (about its Adroit environments) to stderr on
# import; keep it out of the output of every process that makes this environment.
with contextlib.redirect_stderr(io.StringIO()):
    from gymnasium_robotics.utils import mujoco_utils

__all__ = [
    "ARM_JOINTS",
    "HELD_BOTTLE_HEIGHT",
    "PUSH_DISTANCE",
    "TIP_ANGLE",
    "UNSTABLE_REWARD",
    "BottlePassingUR10Env",
]

ARM_JOINTS = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
"""The UR10's joints, in the order of ``qpos[:6]`` and of the actuators."""
HELD_BOTTLE_HEIGHT = 0.12
"""Height (m above the table) of the held bottle's centre: its body spans 0.02 to 0.22 m, the
standing bottles' 0 to 0.2 m, and the wrist stays above them."""
TIP_ANGLE = math.radians(45.0)
"""A standing bottle whose axis ends tilted more than this from the vertical is down (rad)."""
PUSH_DISTANCE = 0.02
"""A standing bottle whose base centre ends farther than this from where it stood is down (m)."""
UNSTABLE_REWARD = -10.0
"""Reward of an episode whose simulation went unstable (below the straight line's -8.12)."""

_ASSET = "ur10_bottles.xml"
_BOTTLES = ("bottle_0", "bottle_1")
_BOTTLE_HALF_HEIGHT = 0.1  # m, as in the MJCF
# Tool down (flange z along -z), flange x along the table's x axis: columns are the flange axes.
_TOOL_ROTATION = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
# IK seed: elbow up, wrist 2 at -90 degrees (tool down), arm over the task area.
_HOME_QPOS = np.radians([165.0, -80.0, 125.0, -135.0, -90.0, 75.0])
# UR10 rated joint speeds (rad/s): 120 deg/s for base and shoulder, 180 deg/s for the others.
_MAX_JOINT_SPEED = np.radians([120.0, 120.0, 180.0, 180.0, 180.0, 180.0])
_IK_DAMPING = 1e-2  # damped least squares lambda (m, rad): negligible away from singularities
_GAP_DEAD_BAND = 1e-3  # m; see _crossings


class BottlePassingUR10Env(BottlePassing2DEnv):
    """Pass a bottle held by a simulated UR10 between two standing bottles (paper IV.C).

    Geometry (metres, table frame = MuJoCo world frame, origin on the table top): the task
    points of :class:`~rcnmp_opt.envs.bottle2d.BottlePassing2DEnv` (start, goal, two bottle
    centres, collision radius); the UR10's base at (-0.15, 0). The standing bottles are free
    cylinders of radius 3 cm, height 20 cm and 0.4 kg; the held bottle (same size) hangs from
    the flange, its centre at :data:`HELD_BOTTLE_HEIGHT`, so it sweeps through the standing
    bottles' bodies. ``radius`` (default 6.5 cm: 3 + 3 + 0.5 cm margin) only enters ``crossed``;
    the bottles' physical radius is fixed by the model.

    Execution (10 s, the controller's ``duration``, over ``T - 1`` control steps): the PD
    controller (paper eq. 3) plans the planar path from ``start`` to ``goal``; at each control
    step one damped-least-squares step of differential inverse kinematics (``mj_jacSite`` on a
    reference configuration) moves the joint reference toward the next planned point at the
    fixed height with the tool pointing down, within the UR10's rated joint speeds; the joint
    servos (position and velocity targets, gravity compensated) track it over ``frame_skip``
    physics steps. The arm then holds still for ``settle_time`` so that pushed bottles come to
    rest.

    Reward (paper eq. 4): ``R = -2 * n_bottles_down - 4 * (1 - crossed) - 0.15 * length``.
    ``n_bottles_down`` is physical: a bottle is down when, after settling, its axis is tilted
    more than :data:`TIP_ANGLE` (45 degrees) or its base centre has moved more than
    :data:`PUSH_DISTANCE` (2 cm). The bottles touch at 6 cm between centres, so a path that
    enters the planar task's 6.5 cm discs but only brushes a bottle is not penalized here; a
    push of the held bottle (which reaches to 2 cm above the table) shifts a bottle rather than
    toppling it. ``crossed`` (an odd number of crossings of the gap between the collision discs)
    and ``length`` are computed on the held bottle's actual planar path; crossings are counted
    with a 1 mm dead band about the line through the centres, so the sub-millimetre wobble of
    a path that runs along that line (the straight line) counts no passes. ``success``: crossed
    and no bottle down. An unstable simulation (any MuJoCo warning, such as bad QACC, or a
    non-finite state) ends the episode at once with reward :data:`UNSTABLE_REWARD` (-10),
    ``unstable=True``, both bottles counted down (``bottle_tilt`` and ``bottle_shift`` NaN),
    every other reward term zero and the ``executed`` path held at its last sound point.

    Args:
        start, goal, bottles, radius, horizon, controller, action_margin: as for
            :class:`~rcnmp_opt.envs.bottle2d.BottlePassing2DEnv`; ``start`` and ``goal`` must be
            reachable with the tool down (``ValueError`` otherwise).
        frame_skip: physics steps per control step; the physics timestep is
            ``duration / (T - 1) / frame_skip``. Default None: the count giving a timestep
            closest to 10 ms (5 for T = 200, a 10.05 ms step). Timesteps over 20 ms are refused.
        settle_time: seconds the arm holds at the end before the bottles are judged (>= 0).
        placement_noise: standard deviation (m) of Gaussian noise on each standing bottle's
            position at ``reset``, drawn from ``self.np_random`` (default 0: exact placement;
            the paper's 0.5 cm margin is there for placement error).
        render_mode: None, ``"rgb_array"`` (offscreen, ``MUJOCO_GL=egl`` or ``osmesa``),
            ``"rgb_array_list"`` (the frames of the last execution at ``render_fps``) or
            ``"human"`` (a window, updated during the execution, not paced to real time; it
            needs a display, ``render`` raises ``RuntimeError`` without one).
        width, height: size (pixels) of rendered frames.
        camera_name: a camera of the model: ``"overview"`` (default, from the front-right
            above the table) or ``"top"``.

    Spaces: as the planar task: action ``Box`` of shape ``(T, 2)`` (the reference, metres),
    observation the task context ``(start, goal, bottle 1, bottle 2)``, shape (8,).

    ``reset`` info: ``initial_trajectory`` (the straight line, ``(T, 2)``), ``bottle_positions``
    (where the bottles were placed, ``(2, 2)``). ``step`` info: ``executed`` (the held bottle's
    actual planar path, ``(T, 2)``), ``planned`` (the PD controller's path, ``(T, 2)``),
    ``tracking_error`` (max distance between them, m), ``n_bottles_down``,
    ``n_bottles_touched`` (bottles the arm or the held bottle touched), ``bottles_down`` and
    ``bottles_touched`` (bool, (2,)), ``bottle_tilt`` (rad, (2,)), ``bottle_shift`` (m, (2,)),
    ``crossed``, ``crossings``, ``length``, ``success``, ``reward_bottles``, ``reward_cross``,
    ``reward_length``, ``reward_unstable``, ``unstable``, ``clipped``. :meth:`score` runs
    a population one execution after the other and returns the same keys as arrays.

    Speed: about 40 to 80 episodes per second on one CPU core (resting bottles sleep, so only
    contacts around a disturbance are computed).

    >>> env = BottlePassingUR10Env()
    >>> _, info = env.reset(seed=0)
    >>> _, reward, *_, info = env.step(info["initial_trajectory"])
    >>> info["n_bottles_down"], info["crossed"], info["unstable"]
    (2, False, False)

    Version history:
        - v0: first version (UR10 from UR's DH table, differential IK onto joint servos,
          physical bottle criteria of ``docs/environments.md``).
    """

    metadata: ClassVar[dict[str, Any]] = {
        "render_modes": ["human", "rgb_array", "rgb_array_list"],
        "render_fps": 10,
    }

    def __init__(
        self,
        start: ArrayLike = (0.5, -0.4),
        goal: ArrayLike = (0.5, 0.4),
        bottles: ArrayLike = ((0.5, -0.2), (0.5, 0.0)),
        radius: float = 0.065,
        horizon: int = 200,
        controller: PDController | None = None,
        action_margin: float = 0.3,
        frame_skip: int | None = None,
        settle_time: float = 0.5,
        placement_noise: float = 0.0,
        render_mode: str | None = None,
        width: int = 480,
        height: int = 360,
        camera_name: str = "overview",
    ) -> None:
        super().__init__(
            start=start,
            goal=goal,
            bottles=bottles,
            radius=radius,
            horizon=horizon,
            controller=controller,
            action_margin=action_margin,
            render_mode=render_mode,
        )
        if not (np.isfinite(settle_time) and settle_time >= 0):
            raise ValueError(f"settle_time must be finite and >= 0 (s), got {settle_time!r}")
        if not (np.isfinite(placement_noise) and placement_noise >= 0):
            raise ValueError(
                f"placement_noise must be finite and >= 0 (m), got {placement_noise!r}"
            )
        for name, size in (("width", width), ("height", height)):
            if int(size) != size or size < 1:
                raise ValueError(f"{name} must be a positive integer (pixels), got {size!r}")
        self.control_dt = self.controller.duration / (self.horizon - 1)
        """Time between two points of the trajectory (s)."""
        if frame_skip is None:
            frame_skip = max(1, round(self.control_dt / 0.01))
        if int(frame_skip) != frame_skip or frame_skip < 1:
            raise ValueError(f"frame_skip must be an integer >= 1, got {frame_skip!r}")
        self.frame_skip = int(frame_skip)
        self.timestep = self.control_dt / self.frame_skip
        """Physics timestep (s)."""
        if self.timestep > 0.02:
            raise ValueError(
                f"the physics timestep {self.timestep:.4g} s (duration / (T - 1) / frame_skip) "
                f"exceeds 0.02 s; raise frame_skip to at least "
                f"{math.ceil(self.control_dt / 0.02)}"
            )
        self.settle_time = float(settle_time)
        self.placement_noise = float(placement_noise)
        self.width, self.height = int(width), int(height)

        xml = resources.files("rcnmp_opt.envs").joinpath("assets", _ASSET).read_text()
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.model.opt.timestep = self.timestep
        self.data = mujoco.MjData(self.model)
        self._ik_data = mujoco.MjData(self.model)  # holds the joint reference configuration
        names = mujoco_utils.MujocoModelNames(self.model)
        if camera_name not in names.camera_names:
            raise ValueError(
                f"camera_name must be one of {names.camera_names}, got {camera_name!r}"
            )
        self.camera_name = camera_name
        self._site = names.site_name2id["held_bottle"]
        arm_dofs = [self.model.jnt_dofadr[names.joint_name2id[j]] for j in ARM_JOINTS]
        if arm_dofs != list(range(6)):  # qpos[:6], qvel[:6] and ctrl[:6] are the arm's
            raise RuntimeError("the UR10's joints must come first in the model")
        self._bottle_qpos = [int(self.model.jnt_qposadr[names.joint_name2id[b]]) for b in _BOTTLES]
        self._bottle_body = [names.body_name2id[b] for b in _BOTTLES]
        self._jac = np.zeros((6, self.model.nv))  # translation rows, then rotation rows

        self._q_start = self._solve_ik(self.start, _HOME_QPOS, "start")
        self._solve_ik(self.goal, _HOME_QPOS, "goal")  # reachable too
        self._placed = self.bottles.copy()
        self._frames: list[np.ndarray] = []
        self._gl_checked = False
        self.mujoco_renderer = (
            None
            if render_mode is None
            else MujocoRenderer(
                self.model,
                self.data,
                width=self.width,
                height=self.height,
                camera_name=camera_name,
            )
        )
        self._reset_physics()

    # -- kinematics -------------------------------------------------------------------------

    def _ik_error_jacobian(
        self, q: np.ndarray, target: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Pose error (6,) (position m, rotation rad, world frame) and Jacobian (6, 6) at q."""
        m, d = self.model, self._ik_data
        d.qpos[:6] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_jacSite(m, d, self._jac[:3], self._jac[3:], self._site)
        error = np.empty(6)
        error[:3] = target - d.site_xpos[self._site]
        # Rotation error: vee of the skew part of Rd R^T, i.e. 0.5 * sum_i r_i x rd_i.
        e = _TOOL_ROTATION @ d.site_xmat[self._site].reshape(3, 3).T
        error[3] = 0.5 * (e[2, 1] - e[1, 2])
        error[4] = 0.5 * (e[0, 2] - e[2, 0])
        error[5] = 0.5 * (e[1, 0] - e[0, 1])
        return error, self._jac[:, :6]

    def _ik_step(self, q: np.ndarray, target: np.ndarray) -> np.ndarray:
        """One damped-least-squares step (6,) (rad) from q toward the pose at ``target`` (3,).

        ``dq = (J^T J + lambda^2 I)^-1 J^T e`` for the pose error ``e`` and Jacobian ``J``.
        """
        error, jac = self._ik_error_jacobian(q, target)
        lhs = jac.T @ jac
        lhs.flat[::7] += _IK_DAMPING**2
        dq = np.empty(6)
        mujoco.mju_cholFactor(lhs, 0.0)
        mujoco.mju_cholSolve(dq, lhs, jac.T @ error)
        return dq

    def _solve_ik(self, point: np.ndarray, seed: np.ndarray, name: str) -> np.ndarray:
        """Joint angles (6,) putting the held bottle at ``point`` (x, y) with the tool down."""
        target = np.array([point[0], point[1], HELD_BOTTLE_HEIGHT])
        q = np.array(seed, dtype=np.float64)
        for _ in range(200):
            q = q + self._ik_step(q, target)
        error, _ = self._ik_error_jacobian(q, target)
        if not np.linalg.norm(error) < 1e-6:
            raise ValueError(
                f"{name} {tuple(point)} is out of the UR10's reach with the tool down "
                f"(pose error {np.linalg.norm(error):.3g} after inverse kinematics)"
            )
        return q

    # -- episode hooks ------------------------------------------------------------------------

    def _reset_physics(self) -> None:
        """Arm at the start pose, standing bottles asleep at ``self._placed``, all at rest."""
        m, d = self.model, self.data
        for adr, (x, y) in zip(self._bottle_qpos, self._placed, strict=True):
            # Free joints' qpos0 is their default pose; the bottles start asleep there
            # (sleep="init"), so resting bottles cost no contacts until something touches them.
            m.qpos0[adr : adr + 7] = (x, y, _BOTTLE_HALF_HEIGHT, 1.0, 0.0, 0.0, 0.0)
        mujoco.mj_resetData(m, d)
        d.qpos[:6] = self._q_start
        d.ctrl[:6] = self._q_start
        mujoco.mj_forward(m, d)

    def _reset_task(self, options: dict[str, Any] | None) -> tuple[np.ndarray, dict[str, Any]]:
        observation, info = super()._reset_task(options)
        self._placed = self.bottles.copy()
        if self.placement_noise > 0:
            self._placed += self.placement_noise * self.np_random.standard_normal((2, 2))
        self._reset_physics()
        self._frames = []
        info["bottle_positions"] = self._placed.copy()
        return observation, info

    def _execute(self, trajectory: np.ndarray) -> tuple[float, dict[str, Any]]:
        return self._simulate(trajectory)

    def score(self, references: ArrayLike) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Execute and score references one after the other (no episode bookkeeping).

        Each starts from the state of the last ``reset`` (the bottles where they were placed).

        Args:
            references: shape (N, T, 2) (or (T, 2)), metres; clipped to the action box like
                ``step`` does; NaN or inf raise ``ValueError``.

        Returns:
            rewards, shape (N,), and a dict of arrays with the ``step`` info keys, each with
            leading dimension N.
        """
        refs = np.asarray(references, dtype=np.float64)
        if refs.ndim not in (2, 3):
            raise ValueError(
                f"references must have shape (N, {self.horizon}, 2) or ({self.horizon}, 2), "
                f"got {refs.shape}"
            )
        checked = [self._validate_action(ref) for ref in refs.reshape(-1, *refs.shape[-2:])]
        results = []
        for ref, _ in checked:
            self._reset_physics()
            results.append(self._simulate(ref))
        self._reset_physics()
        rewards = np.array([r for r, _ in results])
        infos = {k: np.array([i[k] for _, i in results]) for k in results[0][1]}
        infos["clipped"] = np.array([clipped for _, clipped in checked])
        return rewards, infos

    # -- the simulation -----------------------------------------------------------------------

    def _simulate(self, reference: np.ndarray) -> tuple[float, dict[str, Any]]:
        """Run one execution of a clipped reference (T, 2) from the reset state; score it."""
        m, d = self.model, self.data
        T, n = self.horizon, self.frame_skip
        planned = self.controller.execute(reference, start=self.start, goal=self.goal)
        targets = np.column_stack([planned, np.full(T, HELD_BOTTLE_HEIGHT)])
        executed = np.empty((T, 2))
        executed[0] = d.site_xpos[self._site, :2]
        touched = np.zeros(len(_BOTTLES), dtype=bool)
        max_step = _MAX_JOINT_SPEED * self.control_dt
        fractions = (np.arange(1, n + 1) / n)[:, None]
        q = self._q_start.copy()
        ctrl_pos, ctrl_vel = d.ctrl[:6], d.ctrl[6:]
        frame_every = self._frame_interval()
        self._frames = []
        self._capture(0, frame_every)
        unstable = False
        for k in range(T - 1):
            dq = self._ik_step(q, targets[k + 1])
            ratio = float(np.max(np.abs(dq) / max_step))
            if ratio > 1.0:  # keep the direction, respect every joint's speed limit
                dq /= ratio
            ctrl_vel[:] = dq / self.control_dt
            for q_target in q + fractions * dq:  # the position target moves linearly
                ctrl_pos[:] = q_target
                mujoco.mj_step(m, d)
                if d.ncon:  # resting bottles sleep: contacts exist only around a disturbance
                    touched |= d.sensordata > 0
            q += dq
            mujoco.mj_kinematics(m, d)  # positions at the end of the last physics step
            executed[k + 1] = d.site_xpos[self._site, :2]
            if d.warning.number.any():  # MuJoCo has reset the data: the run is lost
                executed[k + 1 :] = executed[k]  # keep the last sound position
                unstable = True
                break
            self._capture(k + 1, frame_every)
        else:
            ctrl_pos[:], ctrl_vel[:] = q, 0.0
            for _ in range(round(self.settle_time / self.timestep)):
                mujoco.mj_step(m, d)
                if d.ncon:
                    touched |= d.sensordata > 0
            mujoco.mj_kinematics(m, d)
            unstable = self._is_unstable()
        return self._outcome(planned, executed, touched, unstable)

    def _crossings(self, path: np.ndarray) -> int:
        """Gap crossings of a physical path (T, 2), with a dead band about the gap's line.

        The straight line start to goal runs along the line joining the bottle centres; on the
        arm it wobbles by a fraction of a millimetre there, and every wobble would count as a
        pass. Points closer than ``_GAP_DEAD_BAND`` to the line are moved onto its far side at
        that distance first, so only moves across the whole band count (each crossing point
        moves by at most 2 mm). Paths that cross cleanly count as in the planar task.
        """
        c0, c1 = self.bottles
        normal = np.array([c0[1] - c1[1], c1[0] - c0[0]]) / np.linalg.norm(c1 - c0)
        dist = (path - c0) @ normal  # signed, in the sense of gap_crossings' sides
        band = np.abs(dist) < _GAP_DEAD_BAND
        snapped = path.copy()
        snapped[band] += (-_GAP_DEAD_BAND - dist[band])[:, None] * normal
        return int(gap_crossings(snapped, self.bottles, self.radius))

    def _is_unstable(self) -> bool:
        """Any MuJoCo warning (bad QACC/QPOS/QVEL, full buffers, ...) or a non-finite state.

        MuJoCo resets the data when it finds a bad state, so a warning means the run is lost.
        """
        d = self.data
        return bool(
            d.warning.number.any() or not (np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all())
        )

    def _outcome(
        self, planned: np.ndarray, executed: np.ndarray, touched: np.ndarray, unstable: bool
    ) -> tuple[float, dict[str, Any]]:
        """Judge the bottles and score the executed path."""
        d = self.data
        tilt = np.empty(len(_BOTTLES))
        shift = np.empty(len(_BOTTLES))
        for i, body in enumerate(self._bottle_body):
            axis = d.xmat[body].reshape(3, 3)[:, 2]
            base = d.xpos[body] - _BOTTLE_HALF_HEIGHT * axis
            tilt[i] = math.acos(float(np.clip(axis[2], -1.0, 1.0)))
            shift[i] = float(np.hypot(*(base[:2] - self._placed[i])))
        down = (tilt > TIP_ANGLE) | (shift > PUSH_DISTANCE)
        if unstable:  # the state says nothing (MuJoCo reset it, or it is not finite)
            down[:] = True
            tilt[:] = shift[:] = np.nan
        crossings = self._crossings(executed)
        crossed = crossings % 2 == 1
        length = float(path_length(executed))
        n_down = int(down.sum())
        terms = {k: float(v) for k, v in bottle_reward_terms(n_down, crossed, length).items()}
        if unstable:
            terms = dict.fromkeys(terms, 0.0)
        terms["reward_unstable"] = UNSTABLE_REWARD if unstable else 0.0
        info: dict[str, Any] = {
            "executed": executed,
            "planned": planned,
            "tracking_error": float(np.linalg.norm(executed - planned, axis=-1).max()),
            "n_bottles_down": n_down,
            "n_bottles_touched": int(touched.sum()),
            "bottles_down": down,
            "bottles_touched": touched.copy(),
            "bottle_tilt": tilt,
            "bottle_shift": shift,
            "crossed": bool(crossed),
            "crossings": crossings,
            "length": length,
            "success": bool(crossed and n_down == 0 and not unstable),
            **terms,
            "unstable": unstable,
        }
        self._last_executed = executed
        return float(sum(terms.values())), info

    # -- rendering ----------------------------------------------------------------------------

    def _frame_interval(self) -> int:
        """Control steps between two frames shown or recorded during an execution (0: none)."""
        if self.render_mode not in ("human", "rgb_array_list"):
            return 0
        return max(1, round(1.0 / (self.metadata["render_fps"] * self.control_dt)))

    def _capture(self, k: int, every: int) -> None:
        if every and k % every == 0:
            if self.render_mode == "human":
                self._render("human")
            else:
                frame = self._render("rgb_array")
                assert frame is not None  # rgb_array always returns one
                self._frames.append(frame)

    def _render(self, mode: str) -> np.ndarray | None:
        assert self.mujoco_renderer is not None
        if not self._gl_checked:
            self._check_gl(mode)
            self._gl_checked = True
        return self.mujoco_renderer.render(mode)

    @staticmethod
    def _check_gl(mode: str) -> None:
        """Fail with a clear message where MuJoCo would fail obscurely (or abort) without GL."""
        if mode != "human":
            display = os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
            if not (os.environ.get("MUJOCO_GL") or display):
                raise RuntimeError(
                    "offscreen rendering without a display needs MUJOCO_GL=egl or "
                    "MUJOCO_GL=osmesa in the environment (set before the first render)"
                )
            return
        # Without a display glfw only warns, and MuJoCo then aborts the process when it makes
        # its context.
        import glfw

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ok = glfw.init()
        if not ok:
            raise RuntimeError(
                "render_mode='human' needs a display (glfw could not be initialised); "
                "headless, use render_mode='rgb_array' with MUJOCO_GL=egl or osmesa"
            )

    def render(self) -> np.ndarray | list[np.ndarray] | None:  # type: ignore[override]
        """The scene from ``camera_name``: an (H, W, 3) uint8 frame (``"rgb_array"``), the
        frames of the last execution (``"rgb_array_list"``, then cleared), or a window update
        (``"human"``, returns None). None without a render mode."""
        if self.mujoco_renderer is None:
            return None
        if self.render_mode == "rgb_array_list":
            frames = self._frames or [self._render("rgb_array")]  # type: ignore[list-item]
            self._frames = []
            return frames
        return self._render(str(self.render_mode))

    def close(self) -> None:
        if self.mujoco_renderer is not None:
            self.mujoco_renderer.close()
            self.mujoco_renderer = None
        super().close()
