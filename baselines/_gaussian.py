"""Gaussian search over the shared RBF basis weights: the common core of REPS and DREPS.

A :class:`GaussianSearch` keeps a full-covariance Gaussian ``N(mean, cov)`` over the parameter
vector of :class:`rcnmp_opt.core.basis.RBFBasis` (offsets added to ``initial_trajectories[0]``),
samples a generation from it, and lets a subclass turn the told rewards into normalized sample
weights (:meth:`GaussianSearch._weights`). The new Gaussian is the weighted maximum-likelihood fit
of the samples, with a small ridge and a floor on its principal standard deviations.
"""

from __future__ import annotations

import abc
import math
from typing import Any

import numpy as np

from rcnmp_opt.core.basis import RBFBasis
from rcnmp_opt.core.config import BaseConfig, config
from rcnmp_opt.core.optimizer import BaseOptimizer, Evaluation, Proposal

__all__ = [
    "GaussianSearch",
    "GaussianSearchConfig",
    "finite_rewards",
    "weighted_gaussian",
]


@config
class GaussianSearchConfig(BaseConfig):
    """Settings of a Gaussian search over RBF basis weights.

    The weights are offsets of the initial trajectory: the normalized basis rows sum to 1, so a
    weight moves its stretch of trajectory by its value (metres for the bottle tasks). Samples
    of older generations (``reuse_generations > 1``) are treated as drawn from the current
    Gaussian, without importance weights, as is common in episodic REPS with sample reuse.

    >>> GaussianSearchConfig(sigma0=0.05).population_size
    50
    """

    population_size: int = 50
    """Samples per update; 50 as in the DREPS paper's setup (Colomé & Torras 2017)."""
    n_basis: int = 10
    """RBF basis functions per task-space dimension (>= 2)."""
    sigma0: float = 0.1
    """Initial standard deviation of every basis weight, in trajectory units (metres)."""
    reuse_generations: int = 1
    """Generations whose samples enter an update (1: the current one only)."""
    cov_ridge: float = 1e-8
    """Ridge added to the weighted ML covariance's diagonal (m^2), keeping it positive definite."""
    min_std: float = 1e-4
    """Floor on the standard deviation along every principal axis (m): exploration never dies."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not isinstance(self.n_basis, (int, np.integer)) or self.n_basis < 2:
            raise ValueError(f"n_basis must be an integer >= 2, got {self.n_basis!r}")
        for name in ("sigma0", "min_std"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
        if not (math.isfinite(self.cov_ridge) and self.cov_ridge >= 0):
            raise ValueError(f"cov_ridge must be finite and >= 0, got {self.cov_ridge!r}")
        if self.min_std > self.sigma0:
            raise ValueError(f"min_std ({self.min_std}) must not exceed sigma0 ({self.sigma0})")
        if not isinstance(self.reuse_generations, (int, np.integer)) or self.reuse_generations < 1:
            raise ValueError(
                f"reuse_generations must be a positive integer, got {self.reuse_generations!r}"
            )


def finite_rewards(rewards: np.ndarray) -> np.ndarray | None:
    """Rewards with every non-finite entry (a failed rollout, ``-inf``) replaced by a finite
    value below all finite ones: ``min - max(1, max - min)``.

    Args:
        rewards: array, shape (N,).

    Returns:
        array, shape (N,), float64; None when no reward is finite (nothing to learn from).
    """
    r = np.asarray(rewards, dtype=np.float64)
    ok = np.isfinite(r)
    if not ok.any():
        return None
    lo, hi = float(r[ok].min()), float(r[ok].max())
    return np.where(ok, r, lo - max(1.0, hi - lo))


def weighted_gaussian(
    samples: np.ndarray, weights: np.ndarray, ridge: float, min_std: float
) -> tuple[np.ndarray, np.ndarray]:
    """Weighted maximum-likelihood Gaussian of ``samples`` with a ridge and an eigenvalue floor.

    Args:
        samples: array, shape (N, p).
        weights: array, shape (N,), non-negative, summing to 1.
        ridge: added to the covariance diagonal.
        min_std: floor on the standard deviation along every principal axis.

    Returns:
        ``(mean, cov)``: arrays of shape (p,) and (p, p).
    """
    # Weighted ML fit of a Gaussian (Deisenroth, Neumann & Peters 2013, "A Survey on Policy
    # Search for Robotics", episodic REPS); the biased estimate, kept well-posed by the floor.
    mean = weights @ samples
    centred = samples - mean
    cov = (centred * weights[:, None]).T @ centred
    cov = 0.5 * (cov + cov.T) + ridge * np.eye(samples.shape[1])
    vals, vecs = np.linalg.eigh(cov)
    vals = np.maximum(vals, min_std**2)
    cov = (vecs * vals) @ vecs.T
    return mean, 0.5 * (cov + cov.T)


class GaussianSearch(BaseOptimizer):
    """Shared base of parameter-space Gaussian searches (REPS, DREPS) on RBF basis weights.

    Subclasses implement :meth:`_weights` (finite rewards, shape (N,), to normalized weights); the
    base samples, pools the last ``reuse_generations`` generations and refits the Gaussian.

    Attributes:
        basis: the shared :class:`~rcnmp_opt.core.basis.RBFBasis`.
        mean: array, shape (d * n_basis,): mean basis weights (offsets in metres).
        cov: array, shape (d * n_basis, d * n_basis): covariance of the weights (m^2).
        last_update: diagnostics of the latest update (temperature, KL of the weights, ...).

    >>> class Elitist(GaussianSearch):  # all weight on the best sample
    ...     algorithm = "elitist"
    ...     def _weights(self, samples, rewards):
    ...         return np.eye(len(rewards))[np.argmax(rewards)]
    >>> opt = Elitist(np.zeros((20, 2)), seed=0, n_basis=3)
    >>> opt.mean.shape, opt.cov.shape, opt.ask(4)[0].params.shape
    ((6,), (6, 6), (6,))
    """

    config_class = GaussianSearchConfig
    config: GaussianSearchConfig

    def __init__(self, initial_trajectories: Any, **kwargs: Any) -> None:
        super().__init__(initial_trajectories, **kwargs)
        self.basis = RBFBasis(self.horizon, self.config.n_basis)
        n_params = self.basis.n_params(self.dim)
        self.mean = np.zeros(n_params)
        self.cov = self.config.sigma0**2 * np.eye(n_params)
        self.last_update: dict[str, float] = {}
        self._history: list[tuple[np.ndarray, np.ndarray]] = []

    @property
    def mean_trajectory(self) -> np.ndarray:
        """The trajectory of the mean weights, shape (T, d)."""
        return self.basis.trajectory(self.mean, self.initial_trajectories[0])

    def current_step_size(self) -> float:
        """The search Gaussian's root mean variance over its parameters."""
        return float(np.sqrt(np.trace(self.cov) / len(self.cov)))

    def _propose(self, n: int) -> list[Proposal]:
        chol = np.linalg.cholesky(self.cov)
        params = self.mean + self.rng.standard_normal((n, self.mean.size)) @ chol.T
        trajs = self.basis.trajectory(params, self.initial_trajectories[0])
        return [Proposal(t, "sample", x) for t, x in zip(trajs, params, strict=True)]

    def _update(self, batch: list[Evaluation]) -> None:
        params = np.stack([self._params_of(e) for e in batch])
        rewards = np.array([e.reward for e in batch], dtype=np.float64)
        self._history = [*self._history, (params, rewards)][-self.config.reuse_generations :]
        pooled_x = np.concatenate([x for x, _ in self._history])
        pooled_r = finite_rewards(np.concatenate([r for _, r in self._history]))
        if pooled_r is None:  # every rollout failed: nothing to learn from, keep exploring
            self.last_update = {"skipped": 1.0}
            return
        weights = self._weights(pooled_x, pooled_r)
        self.mean, self.cov = weighted_gaussian(
            pooled_x, weights, self.config.cov_ridge, self.config.min_std
        )

    def _params_of(self, e: Evaluation) -> np.ndarray:
        if e.candidate.params is None or e.candidate.params.shape != self.mean.shape:
            raise ValueError(
                f"candidate {e.candidate.id} carries no parameter vector of shape "
                f"{self.mean.shape}; {type(self).__name__} learns from its own samples only"
            )
        return e.candidate.params

    @abc.abstractmethod
    def _weights(self, samples: np.ndarray, rewards: np.ndarray) -> np.ndarray:
        """Normalized weights, shape (N,), of ``samples`` (N, p) with finite ``rewards`` (N,)."""

    def _algo_state(self) -> dict[str, Any]:
        return {
            "mean": self.mean,
            "cov": self.cov,
            "history": [{"params": x, "rewards": r} for x, r in self._history],
            "last_update": dict(self.last_update),
        }

    def _load_algo_state(self, state: dict[str, Any]) -> None:
        self.mean = np.asarray(state["mean"], np.float64)
        self.cov = np.asarray(state["cov"], np.float64)
        self._history = [
            (np.asarray(h["params"], np.float64), np.asarray(h["rewards"], np.float64))
            for h in state["history"]
        ]
        self.last_update = {k: float(v) for k, v in state["last_update"].items()}
