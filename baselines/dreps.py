"""Dual REPS (Colomé & Torras 2017, IEEE T-RO 33(4)): REPS that also learns from bad samples.

RECONSTRUCTION. Neither the paper's full text nor its code is available here; this module follows
the published description (REPS whose update must keep at least a KL distance from Gaussians
fitted to clusters of the worst samples, optionally with a cluster of the best samples as an
attractor "to enforce faster convergence to a single optimal solution in multi-modal problems").
The formulation and every assumption below are ours; where they depart from the paper is unknown.

Setting. ``N`` samples ``x_i`` (p,) from the current policy ``pi = N(mu, Sigma)``, finite rewards
``R_i``; ``q`` is uniform over the samples, ``p`` the reweighting solved for, and the new policy
``pi' = N(mu', Sigma')`` its weighted maximum-likelihood fit (as in REPS), so ``mu' = E_p[x]``.
Whitened coordinates: ``z = L^-1 (x - mu)`` with ``Sigma = L L^T``.

Clusters. The ``bad_fraction`` worst samples (failed rollouts rank worst) are split into
``n_bad_clusters`` clusters by deterministic k-means in whitened coordinates; cluster ``j`` gives
``B_j = N(m_j, Sigma)`` (whitened centre ``c_j``). Assumption 1: a cluster gets its mean and the
*sampling* covariance (a few samples have no usable covariance of their own), so that
``KL(N(mu', Sigma) || B_j) = 1/2 |mu' - m_j|^2_Sigma``: a cluster ``sqrt(2 xi)`` standard
deviations away sits exactly at the bound. With ``attractor``, the ``good_fraction`` best samples
are clustered alike and the cluster holding the best sample gives ``G = N(m_g, Sigma)``.

Constraints. Assumption 2: the covariance change of the update is neglected in the repulsion,
which becomes ``1/2 |E_p[z] - c_j|^2 >= xi`` (a first version that kept the spread term,
``E_p[1/2 |z - c_j|^2]``, rewarded mere spreading and was measured to stall convergence).
That set is not convex; Assumption 3: it is linearized at the current mean ``z = 0`` (one step of
the convex-concave procedure; the tangent lies below the convex function, so meeting it meets the
original), giving ``E_p[r_j] >= xi`` with ``r_j(z) = 1/2 |c_j|^2 - c_j . z``. The attraction
keeps the spread: ``E_p[a_g] <= chi`` with ``a_g(z) = 1/2 (|z - c_g|^2 - p)``, which is
``KL(pi' || G)`` without its log-determinant term (it errs towards concentrating). The problem is

    max_p  E_p[R]
    s.t.   KL(p || q) <= epsilon              (REPS, Peters et al. 2010)
           E_p[r_j] >= xi      j = 1..k       (repulsion from bad cluster j)
           E_p[a_g] <= chi                    (attraction, optional)
           sum_i p_i = 1.

Solution. Writing every linear constraint as ``E_p[c_l] >= b_l`` (``c = r_j, b = xi``;
``c = -a_g, b = -chi``), with multipliers ``eta >= 0`` and ``nu_l >= 0``, the Lagrangian is
maximized by the exponential tilting

    p_i ∝ exp((R_i + sum_l nu_l c_l(x_i)) / eta)
        = exp(R_i / eta) * prod_j exp(-(nu_j / eta) c_j . z_i) * G(x_i)^(nu_g / eta)  (up to a
          constant), i.e. weight is moved away from every bad centre and towards the attractor,

and the dual, jointly convex in ``(eta, nu)``, is

    g(eta, nu) = eta * epsilon - nu . b + eta * log mean_i exp(h_i / eta),   h = R + nu . c,
    dg/deta    = epsilon - KL(p || q),     dg/dnu_l = E_p[c_l] - b_l.

It is solved with ``eta`` eliminated: for fixed ``nu`` the ``eta`` problem is the REPS dual of
``h``, whose minimizer is the root of the monotone ``KL(p_eta || q) = epsilon`` (Brent's method);
L-BFGS-B then minimizes over ``nu`` in ``[0, max_multiplier]`` with the envelope gradient. (A
joint L-BFGS-B over ``(log eta, nu)`` was measured to stop at ``eta -> 0`` with the KL bound
violated when the constraints were out of reach.) Rewards are shifted by their maximum and divided
by their standard deviation first, so ``nu`` is in reward standard deviations per nat. With all
``nu = 0`` the weights are those of :func:`~rcnmp_opt.baselines.reps.reps_weights`.
Assumption 4: a constraint out of reach within the KL bound (opposite bad clusters, a distant
attractor) would drive its multiplier to infinity; the cap ``max_multiplier`` makes it a penalty
at that price, the reward keeps its say, and the KL bound still holds.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from scipy.linalg import solve_triangular
from scipy.optimize import minimize

from rcnmp_opt.baselines.reps import (
    REPS,
    REPSConfig,
    _check_epsilon,
    _check_rewards,
    _reps_temperature,
    _standardize,
    kl_to_uniform,
)
from rcnmp_opt.core.config import config

__all__ = ["DREPS", "DREPSConfig", "DREPSWeights", "dreps_weights"]

_KMEANS_ITERATIONS = 25


@config
class DREPSConfig(REPSConfig):
    """DREPS settings (plus those of :class:`~rcnmp_opt.baselines.reps.REPSConfig`).

    >>> DREPSConfig(attractor=True).n_bad_clusters
    2
    """

    n_bad_clusters: int = 2
    """Clusters the worst samples are split into; each one is a repulsive constraint."""
    bad_fraction: float = 0.2
    """Fraction of the (pooled) samples, the worst ones, that form the bad clusters."""
    repulsion_bound: float = 2.0
    """xi: least KL (nats) from every bad cluster's Gaussian, sqrt(2 xi) standard deviations."""
    attractor: bool = False
    """Add the cluster of the best samples holding the best one as an attractive constraint."""
    good_fraction: float = 0.2
    """Fraction of the samples, the best ones, clustered to find the attractor."""
    n_good_clusters: int = 2
    """Clusters the best samples are split into (the attractor is the one with the best)."""
    attraction_bound: float = 0.5
    """``chi``: the new policy must come within this KL (nats) of the attractor's Gaussian."""
    max_multiplier: float = 1.0
    """Cap on a constraint's multiplier nu: one out of reach becomes a penalty at this price."""

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("n_bad_clusters", "n_good_clusters"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        for name in ("bad_fraction", "good_fraction"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0 < value <= 1):
                raise ValueError(f"{name} must be in (0, 1], got {value!r}")
        for name in ("repulsion_bound", "attraction_bound", "max_multiplier"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if not isinstance(self.attractor, bool):
            raise ValueError(f"attractor must be a bool, got {self.attractor!r}")


class DREPSWeights(NamedTuple):
    """The solution of one DREPS update (see the module docstring)."""

    weights: np.ndarray
    """Array, shape (N,): normalized sample weights ``p``."""
    eta: float
    """Temperature, in the units of the rewards (``inf`` when nothing tilts the weights)."""
    nu: np.ndarray
    """Array, shape (m,): multipliers, the ``k`` repulsive ones first, then the attractor's."""
    kl: float
    """``KL(weights || uniform)`` in nats."""
    bad_centres: np.ndarray
    """Array, shape (k, p): the bad clusters' means ``m_j`` in parameter space."""
    good_centre: np.ndarray | None
    """Array, shape (p,): the attractor's mean ``m_g`` (None without attractor)."""
    constraint_kl: np.ndarray
    """Array, shape (m,): the constraint values under the weights, to compare with the bounds:
    ``E_p[r_j]`` (linearized ``KL(pi' || B_j)``, >= ``repulsion_bound`` when met), then
    ``E_p[a_g]`` (``KL(pi' || G)`` less its log-determinant, <= ``attraction_bound``)."""


def _kmeans(z: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic k-means of ``z`` (n, p): farthest-point initialization from ``z[0]``.

    Returns ``(centres (k, p), labels (n,))``; an emptied cluster keeps its previous centre.
    """
    k = min(k, z.shape[0])
    centres = [z[0]]
    for _ in range(1, k):
        d2 = np.min([np.sum((z - c) ** 2, axis=1) for c in centres], axis=0)
        centres.append(z[int(np.argmax(d2))])
    c = np.array(centres)
    labels = np.zeros(z.shape[0], dtype=np.int64)
    for _ in range(_KMEANS_ITERATIONS):
        labels = np.argmin(np.sum((z[:, None, :] - c[None]) ** 2, axis=2), axis=1)
        new = np.array(
            [z[labels == j].mean(axis=0) if np.any(labels == j) else c[j] for j in range(k)]
        )
        if np.array_equal(new, c):
            break
        c = new
    return c, labels


def _dreps_dual(
    nu: np.ndarray, a: np.ndarray, cons: np.ndarray, b: np.ndarray, epsilon: float
) -> tuple[float, np.ndarray]:
    """The DREPS dual minimized over ``eta`` (module docstring), and its gradient in ``nu``.

    For fixed ``nu`` the ``eta`` subproblem is the REPS dual of ``h = a + cons @ nu``; by the
    envelope theorem ``dg/dnu = E_p[cons] - b``.
    """
    weights, _, g = _reps_temperature(a + cons @ nu, epsilon)
    return g - float(nu @ b), weights @ cons - b


def dreps_weights(
    rewards: np.ndarray,
    samples: np.ndarray,
    mean: np.ndarray,
    cov: np.ndarray,
    epsilon: float,
    *,
    n_bad_clusters: int = 2,
    bad_fraction: float = 0.2,
    repulsion_bound: float = 2.0,
    attractor: bool = False,
    good_fraction: float = 0.2,
    n_good_clusters: int = 2,
    attraction_bound: float = 0.5,
    max_multiplier: float = 1.0,
) -> DREPSWeights:
    """Sample weights of one DREPS update (see the module docstring for the derivation).

    Args:
        rewards: array, shape (N,), finite (higher is better).
        samples: array, shape (N, p): the parameter vectors that earned them.
        mean: array, shape (p,): the sampling Gaussian's mean ``mu``.
        cov: array, shape (p, p): its covariance ``Sigma`` (positive definite).
        epsilon: KL bound of the REPS step, nats.
        The keyword arguments are those of :class:`DREPSConfig`.

    >>> rng = np.random.default_rng(0)
    >>> x = rng.standard_normal((50, 2))
    >>> sol = dreps_weights(-np.sum((x - 1.0) ** 2, axis=1), x, np.zeros(2), np.eye(2), 0.5)
    >>> round(sol.kl, 3), sol.nu.shape
    (0.5, (2,))
    """
    r = _check_rewards(rewards)
    x = np.asarray(samples, np.float64)
    n = r.size
    if x.ndim != 2 or x.shape[0] != n:
        raise ValueError(f"samples must have shape ({n}, p), got shape {x.shape}")
    p = x.shape[1]
    mean = np.asarray(mean, np.float64)
    cov = np.asarray(cov, np.float64)
    if mean.shape != (p,) or cov.shape != (p, p):
        raise ValueError(
            f"mean and cov must have shapes ({p},) and ({p}, {p}), got {mean.shape}, {cov.shape}"
        )
    _check_epsilon(epsilon)
    chol = np.linalg.cholesky(cov)
    z = solve_triangular(chol, (x - mean).T, lower=True).T  # whitened samples (N, p)
    order = np.argsort(r, kind="stable")  # worst first

    bad = order[: max(1, math.ceil(bad_fraction * n))]
    bad_z, _ = _kmeans(z[bad], n_bad_clusters)
    # Repulsion (Assumptions 1-3): 1/2 |E_p[z] - c_j|^2 >= xi linearized at z = 0.
    f_bad = 0.5 * np.sum(bad_z**2, axis=1) - z @ bad_z.T
    cons, bounds_b = [f_bad], [np.full(bad_z.shape[0], float(repulsion_bound))]
    good_z = None
    if attractor:
        good = order[::-1][: max(1, math.ceil(good_fraction * n))]  # best first
        centres, labels = _kmeans(z[good], n_good_clusters)
        good_z = centres[labels[0]]
        f_good = 0.5 * (np.sum((z - good_z) ** 2, axis=1) - p)
        cons.append(-f_good[:, None])
        bounds_b.append(np.array([-float(attraction_bound)]))
    c, b = np.concatenate(cons, axis=1), np.concatenate(bounds_b)

    a, scale = _standardize(r)
    m = c.shape[1]
    res = minimize(
        _dreps_dual,
        x0=np.zeros(m),
        args=(a, c, b, float(epsilon)),
        jac=True,
        method="L-BFGS-B",
        bounds=[(0.0, float(max_multiplier))] * m,
        options={"ftol": 1e-13, "gtol": 1e-9, "maxiter": 200},
    )
    nu = np.asarray(res.x, np.float64)
    weights, eta, _ = _reps_temperature(a + c @ nu, float(epsilon))
    sign = np.where(np.arange(m) < bad_z.shape[0], 1.0, -1.0)
    return DREPSWeights(
        weights=weights,
        eta=eta * scale,
        nu=nu,
        kl=kl_to_uniform(weights),
        bad_centres=mean + bad_z @ chol.T,
        good_centre=None if good_z is None else mean + chol @ good_z,
        constraint_kl=sign * (weights @ c),
    )


class DREPS(REPS):
    """Dual REPS on the shared RBF basis weights (a reconstruction: see the module docstring).

    REPS whose reweighting must keep a KL distance ``repulsion_bound`` from Gaussians on clusters
    of the worst samples and, with ``attractor``, come within ``attraction_bound`` of the cluster
    of the best. Failed rollouts rank worst, so they feed the bad clusters.

    >>> import numpy as np
    >>> opt = DREPS(np.zeros((50, 2)), seed=0, population_size=20)
    >>> for _ in range(5):
    ...     cands = opt.ask()
    ...     opt.tell(cands, [-float(np.sum((c.trajectory - 0.3) ** 2)) for c in cands])
    >>> opt.result.best_reward > -9.0
    True
    """

    algorithm = "dreps"
    config_class = DREPSConfig
    config: DREPSConfig

    def _weights(self, samples: np.ndarray, rewards: np.ndarray) -> np.ndarray:
        c = self.config
        sol = dreps_weights(
            rewards,
            samples,
            self.mean,
            self.cov,
            c.epsilon,
            n_bad_clusters=c.n_bad_clusters,
            bad_fraction=c.bad_fraction,
            repulsion_bound=c.repulsion_bound,
            attractor=c.attractor,
            good_fraction=c.good_fraction,
            n_good_clusters=c.n_good_clusters,
            attraction_bound=c.attraction_bound,
            max_multiplier=c.max_multiplier,
        )
        self.last_update = {
            "eta": sol.eta,
            "kl": sol.kl,
            "ess": float(1.0 / np.sum(sol.weights**2)),
            **{f"nu_{i}": float(v) for i, v in enumerate(sol.nu)},
        }
        return sol.weights
