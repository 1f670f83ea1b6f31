"""The task-space PD controller that executes reference trajectories (paper eq. 3).

``u = Kp * e - Kd * de/dt`` with ``e = lambda2 * (tau - x) + lambda1 * (g - x)``: early on the
robot follows the reference ``tau``; towards the end the goal term takes over so that the goal is
reached whatever the reference does. The original blend: ``w = t ** 20`` on normalized time,
``e = (1 - w) * (tau - x) + 3 * w * (g - x)``, ``Kp = 3``, ``Kd = 1``, 200 steps over 10 s, the
velocity command ``u`` integrated each step.

The derivative is the change of the error over one control step. Taken per second instead, the
velocity loop with ``Kd = 1`` is singular: ``de/dt = dtau/dt - u`` puts ``u`` on both sides of
eq. (3) with weight 1, and the discretized loop diverges.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["PDController"]


@dataclass(frozen=True)
class PDController:
    """Vectorized PD tracking of reference trajectories.

    >>> ref = np.linspace([0.5, -0.4], [0.5, 0.4], 200)
    >>> out = PDController().execute(ref)
    >>> out.shape, bool(np.allclose(out[-1], [0.5, 0.4], atol=1e-2))
    ((200, 2), True)
    """

    kp: float = 3.0
    """Proportional gain (1/s)."""
    kd: float = 1.0
    """Derivative gain (dimensionless: multiplies de/dt)."""
    duration: float = 10.0
    """Execution time of the whole trajectory (s); the step is ``duration / (T - 1)``."""
    blend_power: float = 20.0
    """``w = t ** blend_power``: how late the goal term takes over (paper: 20)."""
    goal_gain: float = 3.0
    """Weight of the goal error once blended in (paper: 3)."""

    def __post_init__(self) -> None:
        for name in ("kp", "duration", "blend_power", "goal_gain"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)!r}")
        if not self.kd >= 0:
            raise ValueError(f"kd must be non-negative, got {self.kd!r}")

    def execute(
        self,
        reference: np.ndarray,
        start: np.ndarray | None = None,
        goal: np.ndarray | None = None,
    ) -> np.ndarray:
        """Executed positions, shape (..., T, d), for references of shape (..., T, d).

        Args:
            reference: the reference trajectories ``tau``.
            start: initial positions, broadcastable to (..., d); default ``reference[..., 0, :]``.
            goal: goal positions, broadcastable to (..., d); default ``reference[..., -1, :]``.
        """
        tau = np.asarray(reference, dtype=np.float64)
        if tau.ndim < 2 or tau.shape[-2] < 2:
            raise ValueError(f"reference must have shape (..., T, d) with T >= 2, got {tau.shape}")
        T = tau.shape[-2]
        x = tau[..., 0, :] if start is None else np.broadcast_to(start, tau[..., 0, :].shape)
        g = tau[..., -1, :] if goal is None else np.broadcast_to(goal, tau[..., 0, :].shape)
        x = np.array(x, dtype=np.float64)
        dt = self.duration / (T - 1)
        w = np.linspace(0.0, 1.0, T) ** self.blend_power
        out = np.empty_like(tau)
        out[..., 0, :] = x
        e_prev = None
        for k in range(T - 1):
            e = (1.0 - w[k]) * (tau[..., k, :] - x) + self.goal_gain * w[k] * (g - x)
            de = 0.0 if e_prev is None else e - e_prev
            u = self.kp * e - self.kd * de  # paper eq. (3), de taken per control step

            x = x + u * dt
            out[..., k + 1, :] = x
            e_prev = e
        return out
