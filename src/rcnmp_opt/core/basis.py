"""The trajectory basis shared by the parameterized methods (REPS, DREPS, CMA-ES, PPO).

A parameter vector holds, per task-space dimension, the weights of ``n_basis`` normalized
Gaussian radial basis functions over normalized time; the trajectory is the initial trajectory
plus the weighted sum. All parameterized optimizers search this same space.
"""

from __future__ import annotations

import numpy as np

__all__ = ["RBFBasis"]


class RBFBasis:
    """Normalized Gaussian RBFs over normalized time ``t in [0, 1]``.

    Args:
        horizon: number of time points ``T``.
        n_basis: basis functions per dimension (>= 2).
        width: standard deviation of each Gaussian in normalized time; default: half the
            spacing between centres, so that neighbours overlap smoothly.

    Attributes:
        matrix: array, shape (T, n_basis): basis values, each row summing to 1.

    Parameter layout: ``params`` has shape ``(d * n_basis,)``; entries
    ``[j * n_basis:(j + 1) * n_basis]`` are the weights of dimension ``j``.

    >>> basis = RBFBasis(horizon=200, n_basis=10)
    >>> basis.trajectory(np.zeros(20), np.zeros((200, 2))).shape
    (200, 2)
    """

    def __init__(self, horizon: int, n_basis: int, width: float | None = None) -> None:
        if horizon < 2:
            raise ValueError(f"horizon must be at least 2, got {horizon}")
        if n_basis < 2:
            raise ValueError(f"n_basis must be at least 2, got {n_basis}")
        self.horizon, self.n_basis = int(horizon), int(n_basis)
        self.width = 0.5 / (n_basis - 1) if width is None else float(width)
        if not self.width > 0:
            raise ValueError(f"width must be positive, got {width}")
        t = np.linspace(0.0, 1.0, self.horizon)[:, None]
        centres = np.linspace(0.0, 1.0, self.n_basis)[None, :]
        phi = np.exp(-0.5 * ((t - centres) / self.width) ** 2)
        self.matrix = phi / phi.sum(axis=1, keepdims=True)

    def n_params(self, dim: int) -> int:
        """Length of a parameter vector for ``dim`` task-space dimensions."""
        return self.n_basis * dim

    def offsets(self, params: np.ndarray, dim: int) -> np.ndarray:
        """Offsets, shape (..., T, dim), from params of shape (..., dim * n_basis)."""
        params = np.asarray(params, dtype=np.float64)
        if params.shape[-1] != self.n_params(dim):
            raise ValueError(
                f"params must have last dimension {self.n_params(dim)} "
                f"(= {dim} dims x {self.n_basis} basis functions), got shape {params.shape}"
            )
        w = params.reshape(*params.shape[:-1], dim, self.n_basis)
        return np.einsum("tk,...dk->...td", self.matrix, w)

    def trajectory(self, params: np.ndarray, initial: np.ndarray) -> np.ndarray:
        """``initial`` (T, d) plus the offsets of ``params`` (..., d * n_basis)."""
        initial = np.asarray(initial, dtype=np.float64)
        if initial.shape[0] != self.horizon or initial.ndim != 2:
            raise ValueError(
                f"initial must have shape ({self.horizon}, d), got shape {initial.shape}"
            )
        return initial + self.offsets(params, initial.shape[1])

    def fit(self, trajectory: np.ndarray, initial: np.ndarray) -> np.ndarray:
        """Least-squares params whose trajectory is closest to ``trajectory`` (T, d)."""
        delta = np.asarray(trajectory, np.float64) - np.asarray(initial, np.float64)
        w, *_ = np.linalg.lstsq(self.matrix, delta, rcond=None)  # (n_basis, d)
        return w.T.reshape(-1)
