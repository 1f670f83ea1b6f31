"""Episodic Relative Entropy Policy Search (Peters, Mülling & Altün 2010) on RBF basis weights.

Each update maximizes the expected reward of a reweighting ``p`` of the samples subject to
``KL(p || q) <= epsilon``, ``q`` uniform over the samples. Its solution is
``p_i ∝ exp(R_i / eta)``, with the temperature ``eta`` minimizing the dual

    g(eta) = eta * epsilon + max R + eta * log mean_i exp((R_i - max R) / eta),

written here in log-sum-exp form. The new Gaussian is the weighted maximum-likelihood fit.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import brentq, minimize

from rcnmp_opt.baselines._gaussian import GaussianSearch, GaussianSearchConfig
from rcnmp_opt.core.config import config

__all__ = ["REPS", "REPSConfig", "kl_to_uniform", "reps_weights"]

_LOG_ETA_BOUNDS = (math.log(1e-8), math.log(1e8))
"""Bounds of log(eta) for rewards divided by their standard deviation."""


@config
class REPSConfig(GaussianSearchConfig):
    """REPS settings (plus those of :class:`GaussianSearchConfig`).

    >>> REPSConfig(epsilon=1.0).replace(population_size=20).population_size
    20
    """

    epsilon: float = 0.5
    """Bound on KL(new sample weights || uniform) per update, in nats (at most log N binds)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_epsilon(self.epsilon)


def _check_epsilon(epsilon: float) -> None:
    if not (
        isinstance(epsilon, (int, float))
        and not isinstance(epsilon, bool)
        and math.isfinite(epsilon)
        and epsilon > 0
    ):
        raise ValueError(f"epsilon must be a positive finite number, got {epsilon!r}")


def kl_to_uniform(weights: np.ndarray) -> float:
    """``KL(w || uniform)`` in nats of normalized weights, shape (N,)."""
    w = np.asarray(weights, np.float64)
    nz = w > 0
    return float(np.sum(w[nz] * np.log(w[nz] * w.size)))


def _check_rewards(rewards: np.ndarray) -> np.ndarray:
    r = np.asarray(rewards, dtype=np.float64)
    if r.ndim != 1 or r.size < 1:
        raise ValueError(f"rewards must have shape (N,) with N >= 1, got shape {r.shape}")
    if not np.all(np.isfinite(r)):
        raise ValueError("rewards must be finite (map failed rollouts to a finite value first)")
    return r


def _standardize(r: np.ndarray) -> tuple[np.ndarray, float]:
    """``(r - max r) / scale`` (all <= 0) and ``scale``; the dual is solved on this scale."""
    scale = float(np.std(r))
    if not scale > 0:
        scale = 1.0
    return (r - r.max()) / scale, scale


def _logsumexp(z: np.ndarray) -> float:
    top = float(z.max())
    return top + math.log(float(np.sum(np.exp(z - top))))


def _tilt(a: np.ndarray, eta: float) -> tuple[np.ndarray, float]:
    """Normalized weights ``p ∝ exp(a / eta)`` and ``log mean exp(a / eta)``."""
    z = a / eta
    lse = _logsumexp(z)
    return np.exp(z - lse), lse - math.log(a.size)


def _reps_dual(log_eta: np.ndarray, a: np.ndarray, epsilon: float) -> tuple[float, np.ndarray]:
    """The REPS dual (Peters et al. 2010, episodic form) and its gradient in ``log eta``.

    With ``a = (R - max R) / scale <= 0`` (the ``max R`` term is a constant, dropped):
    ``g = eta * eps + eta * log mean exp(a / eta)`` and, with ``p ∝ exp(a / eta)``,
    ``dg/deta = eps + log mean exp(a / eta) - E_p[a] / eta`` (``= eps - KL(p || uniform)``).
    """
    eta = math.exp(float(log_eta[0]))
    p, lme = _tilt(a, eta)
    g = eta * (epsilon + lme)
    dg_deta = epsilon + lme - float(p @ a) / eta
    return g, np.array([eta * dg_deta])


def reps_weights(rewards: np.ndarray, epsilon: float) -> tuple[np.ndarray, float]:
    """Sample weights of one episodic REPS update and the temperature ``eta``.

    The dual is minimized over ``log eta`` with L-BFGS-B (analytic gradient) on rewards shifted
    by their maximum and divided by their standard deviation.

    Args:
        rewards: array, shape (N,), finite (higher is better).
        epsilon: KL bound in nats (> 0).

    Returns:
        ``(weights, eta)``: weights of shape (N,), non-negative, summing to 1, with
        ``KL(weights || uniform) = epsilon`` when the bound binds; ``eta`` in the units of the
        rewards. When ``epsilon`` is at least the largest reachable KL (``log(N / n_best)``), eta
        ends at its lower bound and the weight is spread over the best samples. When all rewards
        are equal the weights are uniform and eta is ``inf`` (no temperature tilts them).

    >>> w, eta = reps_weights(np.array([0.0, 1.0, 2.0, 3.0]), epsilon=0.2)
    >>> bool(np.all(np.diff(w) > 0)), round(kl_to_uniform(w), 3)
    (True, 0.2)
    """
    r = _check_rewards(rewards)
    _check_epsilon(epsilon)
    if np.all(r == r[0]):
        return np.full(r.size, 1.0 / r.size), math.inf
    a, scale = _standardize(r)
    res = minimize(
        _reps_dual,
        x0=np.array([0.0]),
        args=(a, float(epsilon)),
        jac=True,
        method="L-BFGS-B",
        bounds=[_LOG_ETA_BOUNDS],
        options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 200},
    )
    eta = math.exp(float(res.x[0]))
    return _tilt(a, eta)[0], eta * scale


def _reps_temperature(h: np.ndarray, epsilon: float) -> tuple[np.ndarray, float, float]:
    """The REPS subproblem for finite ``h`` (N,) solved by its optimality condition.

    ``dg/deta = epsilon - KL(p_eta || uniform)`` and that KL decreases with ``eta``, so the
    minimizer is the root of a monotone function of ``log eta``, bracketed and found by Brent's
    method; cheaper than a general minimizer inside another optimization (DREPS).

    Returns:
        ``(weights (N,), eta, g)``: the weights, the temperature in the units of ``h`` (``inf``
        when ``h`` is constant) and the dual's minimum over eta,
        ``g = eta * eps + max h + eta * log mean exp((h - max h) / eta)``.
    """
    top = float(h.max())
    if np.all(h == top):
        return np.full(h.size, 1.0 / h.size), math.inf, top
    a, scale = _standardize(h)

    def excess_kl(log_eta: float) -> float:
        p, lme = _tilt(a, math.exp(log_eta))
        return float(p @ a) / math.exp(log_eta) - lme - epsilon  # KL(p || q) - epsilon

    lo, hi = _LOG_ETA_BOUNDS
    log_eta = lo if excess_kl(lo) <= 0 else brentq(excess_kl, lo, hi, xtol=1e-13, rtol=1e-13)
    eta = math.exp(log_eta)
    weights, lme = _tilt(a, eta)
    return weights, eta * scale, top + eta * scale * (epsilon + lme)


class REPS(GaussianSearch):
    """Episodic REPS on the shared RBF basis weights around ``initial_trajectories[0]``.

    Each completed generation (pooled with the previous ``reuse_generations - 1``) is reweighted
    by :func:`reps_weights` and the Gaussian refitted by weighted maximum likelihood. Failed
    rollouts get a finite reward below every finite one (so they weigh almost nothing).

    >>> import numpy as np
    >>> opt = REPS(np.zeros((50, 2)), seed=0, population_size=20)
    >>> for _ in range(5):
    ...     cands = opt.ask()
    ...     opt.tell(cands, [-float(np.sum((c.trajectory - 0.3) ** 2)) for c in cands])
    >>> round(opt.result.best_reward, 1) > -9.0
    True
    """

    algorithm = "reps"
    config_class = REPSConfig
    config: REPSConfig

    def _weights(self, samples: np.ndarray, rewards: np.ndarray) -> np.ndarray:
        weights, eta = reps_weights(rewards, self.config.epsilon)
        self.last_update = {
            "eta": eta,
            "kl": kl_to_uniform(weights),
            "ess": float(1.0 / np.sum(weights**2)),
        }
        return weights
