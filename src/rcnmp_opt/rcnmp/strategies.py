"""The variant choices of RC-NMP as small objects, one per variant (``docs/method.md``).

A config names each choice (``training.reward_condition = "rank"``); the optimizer builds the
named object once, in its constructor, from these tables. A new variant is a new entry here,
not another ``if`` in the optimizer:

- :data:`REWARD_CONDITIONS`: how buffer rewards become the network's reward input in [0, 1];
- :class:`Normalizer` (:data:`NORMALIZATIONS`): what the network models (raw trajectories or
  deviations from the buffer's mean or best, in units of their spread);
- :data:`LATENT_SAMPLERS`: where a generation's latents come from;
- :data:`STEP_SIZES`: how the mutation's noise evolves over generations;
- :data:`NOISE_SHAPES`: how the mutation's noise knots are correlated.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

import numpy as np

if TYPE_CHECKING:
    import torch

    from rcnmp_opt.rcnmp.config import MutationSettings, PopulationSettings
    from rcnmp_opt.rcnmp.optimizer import RCNMPOptimizer

__all__ = [
    "LATENT_SAMPLERS",
    "NOISE_SHAPES",
    "NORMALIZATIONS",
    "REWARD_CONDITIONS",
    "STEP_SIZES",
    "EliteLatents",
    "LatentSampler",
    "Normalizer",
    "OneFifthRule",
    "PathLength",
    "PosteriorLatents",
    "PriorLatents",
    "ScheduledStepSize",
    "StepSize",
    "rank_condition",
    "rank_weights",
    "value_condition",
]


# ------------------------------------------------------------------------ reward conditions


def value_condition(rewards: np.ndarray) -> np.ndarray:
    """Rewards (N,) mapped affinely onto [0, 1], worst 0, best 1 (the paper); all ones when
    equal."""
    span = rewards.max() - rewards.min()
    if span <= 0:
        return np.ones_like(rewards)
    return (rewards - rewards.min()) / span


def rank_condition(rewards: np.ndarray) -> np.ndarray:
    """Ranks of the rewards (N,) mapped onto [0, 1], best 1, ties sharing their mean rank: one
    outlier cannot squash the other conditions together (RC-NMP+)."""
    if rewards.max() - rewards.min() <= 0:
        return np.ones_like(rewards)
    ranks = _mean_ranks(rewards)
    return ranks / ranks.max() if ranks.max() > 0 else np.ones_like(rewards)


def _mean_ranks(r: np.ndarray) -> np.ndarray:
    """Ranks 0 (worst) to N-1 of ``r`` (N,), ties given their mean rank."""
    order = np.argsort(r, kind="stable")
    ranks = np.empty(len(r))
    ranks[order] = np.arange(len(r), dtype=float)
    _, inverse, counts = np.unique(r, return_inverse=True, return_counts=True)
    sums = np.bincount(inverse, weights=ranks)
    return sums[inverse] / counts[inverse]


REWARD_CONDITIONS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "value": value_condition,
    "rank": rank_condition,
}
"""``training.reward_condition`` -> rewards (N,) to conditions (N,) in [0, 1]."""


# ------------------------------------------------------------------------ normalization

UNITS = ("trajectory", "action_range")
"""``units``: what the absolute scales are measured in (see :func:`unit_scale`)."""


def unit_scale(units: str, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """The size of one unit of the scales, per task-space dimension, shape (d,): ones for
    ``"trajectory"``; for ``"action_range"`` the extent ``high - low`` of the action box
    (bounds of shape (T, d)), its smallest over time, and 1 where it is unbounded or empty."""
    if units not in UNITS:
        raise ValueError(f"units must be one of {UNITS}, got {units!r}")
    if units == "trajectory":
        return np.ones(low.shape[-1])
    per_dim = box_extent(low, high)
    return np.where(np.isfinite(per_dim) & (per_dim > 0), per_dim, 1.0)


def floored_unit(
    unit: np.ndarray, share: float | None, sigma: float, low: np.ndarray, high: np.ndarray
) -> np.ndarray:
    """``unit`` (d,) raised per bounded dimension until ``sigma`` units are ``share`` of the
    action box's extent there (``mutation_box_min``, ``initial_noise_box_min``); unchanged
    where ``share`` is None or 0, ``sigma`` is 0, or the box is unbounded or empty."""
    if not share or sigma <= 0:
        return unit
    extent = box_extent(low, high)
    bounded = np.isfinite(extent) & (extent > 0)
    need = np.where(bounded, share * np.where(bounded, extent, 0.0) / (sigma * unit), 1.0)
    return unit * np.maximum(need, 1.0)


def box_extent(low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """The action box's extent ``high - low`` per dimension, its smallest over time, shape (d,)
    (inf where unbounded, 0 where empty)."""
    dim = low.shape[-1]
    extent = (np.asarray(high, np.float64) - np.asarray(low, np.float64)).reshape(-1, dim)
    return extent.min(axis=0)


NORMALIZATIONS = ("none", "mean", "best")
"""``training.normalization``: raw trajectories, or deviations from the buffer's per-time mean
or from its best trajectory, divided by their spread per dimension."""


class Normalizer:
    """Maps trajectories between task units and the network's units.

    Refitted to the replay buffer before every training; the latents decoded until the next
    training are mapped back with the same fit. ``mode="none"`` leaves values as they are.
    """

    def __init__(self, mode: str, floor: float | np.ndarray) -> None:
        if mode not in NORMALIZATIONS:
            raise ValueError(f"normalization must be one of {NORMALIZATIONS}, got {mode!r}")
        self.mode, self.floor = mode, floor
        """The smallest spread divided by: a number or one per dimension (d,)."""
        self.mean: np.ndarray | None = None
        """array (T, d): the reference subtracted (per time point)."""
        self.scale: np.ndarray | None = None
        """array (d,): the spread divided by (at least ``floor``)."""

    @property
    def active(self) -> bool:
        return self.mode != "none"

    def fit(self, trajectories: np.ndarray, best_index: int | None) -> None:
        """Fit to a buffer's trajectories (N, T, d) whose best entry is ``best_index``."""
        if self.mode == "best" and best_index is not None:
            self.mean = trajectories[best_index]
        else:
            self.mean = trajectories.mean(axis=0)
        spread = np.sqrt(((trajectories - self.mean) ** 2).mean(axis=(0, 1)))  # (d,)
        self.scale = np.maximum(spread, self.floor)

    def transform(self, trajectories: np.ndarray) -> np.ndarray:
        """Whole trajectories (..., T, d) in the network's units."""
        if not self.active:
            return trajectories
        return (trajectories - self.mean) / self.scale

    def points(self, y: np.ndarray, time_index: np.ndarray) -> torch.Tensor:
        """Values ``y`` (n, d) at ``time_index`` (n,) in the network's units, as float32."""
        import torch

        if self.active:
            assert self.mean is not None
            y = (y - self.mean[time_index]) / self.scale
        return torch.as_tensor(y, dtype=torch.float32)

    def inverse(self, y: torch.Tensor) -> np.ndarray:
        """Network outputs (n, T, d) back in task units, float64."""
        out: np.ndarray = y.double().cpu().numpy()
        if self.active:
            out = out * self.scale + self.mean
        return out


# ------------------------------------------------------------------------ latent sampling


class LatentSampler(Protocol):
    """Draws a generation's latents (decoded at the best reward so far)."""

    def sample(self, opt: RCNMPOptimizer, n: int, generator: torch.Generator) -> torch.Tensor:
        """``n`` latents, shape (n, latent_dim), on the optimizer's device."""
        ...


@dataclass
class PriorLatents:
    """``z ~ N(0, v I)`` with ``v = min(generation + 1, prior_variance_max)`` (paper, bottle)."""

    settings: PopulationSettings

    def sample(self, opt: RCNMPOptimizer, n: int, generator: torch.Generator) -> torch.Tensor:
        eps = opt.standard_normal(n, generator)
        var = min(opt.generation + 1.0, self.settings.prior_variance_max)
        return eps * var**0.5


@dataclass
class PosteriorLatents:
    """Around the encoding of the best trajectory: ``z ~ N(mu, var + posterior_variance_add)``
    (paper, via points), observed at ``obs_max`` random time points."""

    settings: PopulationSettings

    def sample(self, opt: RCNMPOptimizer, n: int, generator: torch.Generator) -> torch.Tensor:
        eps = opt.standard_normal(n, generator)
        best = opt.buffer.best_index()
        assert best is not None
        mu, logvar = opt.encode_entries(np.array([best]), generator)  # its condition is 1.0
        return mu + (logvar.exp() + self.settings.posterior_variance_add).sqrt() * eps


@dataclass
class EliteLatents:
    """Each latent around the posterior of an elite entry drawn at random,
    ``z ~ N(mu_i, (s * std_i)^2)`` with ``s`` :meth:`RCNMPOptimizer.elite_scale` (RC-NMP+):
    decoding reproduces, and crossover recombines, the best trajectories instead of averaging
    the prior's wide region."""

    settings: PopulationSettings

    def sample(self, opt: RCNMPOptimizer, n: int, generator: torch.Generator) -> torch.Tensor:
        import torch

        eps = opt.standard_normal(n, generator)
        elite = opt.elite_indices()
        pick = torch.randint(len(elite), (n,), generator=generator).numpy()
        mu, logvar = opt.encode_entries(elite[pick], generator)
        return mu + opt.elite_scale() * torch.exp(0.5 * logvar) * eps


def rank_weights(k: int) -> np.ndarray:
    """CMA-ES's recombination weights of ``k`` ranked points, best first, summing to 1."""
    w = math.log(k + 0.5) - np.log(np.arange(1, k + 1))
    return w / w.sum()


@dataclass
class EliteGaussianLatents:
    """One Gaussian fitted to the elite's encodings (an RC-NMP+ option, after CMA-ES's
    recombination): its mean the rank-weighted mean of the elite's posterior means (weights
    ``log(k + 1/2) - log(rank)``, best first), its covariance their weighted scatter plus their
    weighted posterior variance, times ``s ** 2`` (:meth:`RCNMPOptimizer.elite_scale`). The
    samples spread along the directions in which the elite differ, around a point nearer the
    best."""

    settings: PopulationSettings

    def sample(self, opt: RCNMPOptimizer, n: int, generator: torch.Generator) -> torch.Tensor:
        import torch

        eps = opt.standard_normal(n, generator)
        elite = opt.elite_indices()
        mu, logvar = opt.encode_entries(elite, generator)  # (k, L), best first
        w = torch.as_tensor(rank_weights(len(elite)), dtype=mu.dtype, device=mu.device)
        mean = w @ mu
        dev = mu - mean
        cov = (w[:, None] * dev).T @ dev + torch.diag(w @ logvar.exp())
        chol = torch.linalg.cholesky(cov)  # positive definite: the variance term is > 0
        return mean + opt.elite_scale() * eps @ chol.T


LATENT_SAMPLERS: dict[str, Callable[[PopulationSettings], LatentSampler]] = {
    "prior": PriorLatents,
    "posterior": PosteriorLatents,
    "elite": EliteLatents,
    "elite_gaussian": EliteGaussianLatents,
}
"""``population.latents`` -> the sampler's class (built from the population settings)."""


# ------------------------------------------------------------------------ mutation step size


class StepSize(Protocol):
    """The mutation's noise over generations."""

    def scale(self, generation: int) -> float:
        """The noise of the generation being proposed (in ``units``)."""
        ...

    def adapt(self, rewards: np.ndarray, threshold: float, draws: np.ndarray | None = None) -> None:
        """Learn from a told generation: its rewards (N,), failed ones ``-inf``, against the
        elite's worst reward in the buffer the generation was proposed from; ``draws``: each
        candidate's standard-normal knot draws (N, n_knots, d), where the rule keeps them
        (``wants_draws``) and every candidate has them, else None."""
        ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


@dataclass
class ScheduledStepSize:
    """The paper's schedule: ``max(sigma_min, sigma - decay * generation)``."""

    settings: MutationSettings

    def scale(self, generation: int) -> float:
        return self.settings.scheduled(generation)

    def adapt(self, rewards: np.ndarray, threshold: float, draws: np.ndarray | None = None) -> None:
        del rewards, threshold, draws

    def state_dict(self) -> dict[str, Any]:
        return {"mutation_sigma": self.settings.sigma, "success_rate": None}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        del state


class _AdaptedStepSize:
    """What the adapted step sizes share: the current noise, kept in ``[sigma_min,
    sigma_max]`` (``sigma_max`` None: ``sigma``), and the share of the last told generation
    that beat the elite."""

    def __init__(self, settings: MutationSettings) -> None:
        self.settings = settings
        self.sigma = settings.sigma
        """The current noise."""
        self.success_rate: float | None = None
        """Share of the last told generation that beat the elite."""

    def scale(self, generation: int) -> float:
        del generation
        return self.sigma

    def _set(self, sigma: float) -> None:
        s = self.settings
        top = s.sigma if s.sigma_max is None else s.sigma_max
        self.sigma = float(np.clip(sigma, s.sigma_min, top))

    def state_dict(self) -> dict[str, Any]:
        return {"mutation_sigma": self.sigma, "success_rate": self.success_rate}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.sigma = float(state.get("mutation_sigma", self.settings.sigma))
        rate = state.get("success_rate")
        self.success_rate = None if rate is None else float(rate)


class OneFifthRule(_AdaptedStepSize):
    """Rechenberg's 1/5th success rule (RC-NMP+): a candidate succeeds when it beats the elite's
    worst reward; ``sigma *= exp(adaptation_rate * (p - q) / (1 - q))`` with ``p`` the share that
    succeeded and ``q`` the ``success_target`` (1/5), kept in ``[sigma_min, sigma_max]``
    (``sigma_max`` None: ``sigma``)."""

    def adapt(self, rewards: np.ndarray, threshold: float, draws: np.ndarray | None = None) -> None:
        del draws
        s = self.settings
        self.success_rate = float(np.mean(rewards > threshold))
        q = s.success_target
        self._set(self.sigma * np.exp(s.adaptation_rate * (self.success_rate - q) / (1 - q)))


class PathLength(_AdaptedStepSize):
    """Cumulative step-size adaptation, the path-length control of CMA-ES (Hansen, "The CMA
    Evolution Strategy: A Tutorial", 2016, eqs. 43-44), on the mutation's knot draws.

    Each told generation, the standard-normal knot draws (before the knots' shape and the step
    size scale them) of the better half of the model's candidates, weighted by rank, move an
    evolution path ``p``; the noise grows when successive selected draws point the same way
    (``|p|`` longer than a random walk's) and shrinks when they cancel:
    ``sigma *= exp((c / d) * (|p| / E|N(0, I)| - 1))``, kept in ``[sigma_min, sigma_max]``
    (``sigma_max`` None: ``sigma``). ``c`` and ``d`` follow the tutorial's defaults for the
    draws' dimension ``n_knots * d`` and the selection's effective size. A generation without
    draws (its candidates told after a checkpoint restore) leaves the noise as it was; the
    success share is logged, not used."""

    wants_draws: ClassVar[bool] = True
    """The optimizer keeps each mutated candidate's knot draws for :meth:`adapt`."""

    def __init__(self, settings: MutationSettings) -> None:
        super().__init__(settings)
        self.path: np.ndarray | None = None
        """The evolution path, shape (n_knots * d,)."""

    def adapt(self, rewards: np.ndarray, threshold: float, draws: np.ndarray | None = None) -> None:
        self.success_rate = float(np.mean(rewards > threshold))
        if draws is None or len(draws) < 2:
            return
        draws = np.asarray(draws, np.float64).reshape(len(draws), -1)
        n = draws.shape[1]
        mu = len(draws) // 2
        order = np.argsort(-np.asarray(rewards, np.float64), kind="stable")[:mu]
        w = rank_weights(mu)
        mu_eff = 1.0 / float(np.sum(w**2))
        c = (mu_eff + 2.0) / (n + mu_eff + 5.0)
        d = 1.0 + 2.0 * max(0.0, math.sqrt((mu_eff - 1.0) / (n + 1.0)) - 1.0) + c
        if self.path is None or self.path.shape != (n,):
            self.path = np.zeros(n)
        step = w @ draws[order]
        self.path = (1.0 - c) * self.path + math.sqrt(c * (2.0 - c) * mu_eff) * step
        chi = math.sqrt(n) * (1.0 - 1.0 / (4.0 * n) + 1.0 / (21.0 * n * n))
        grow = (c / d) * (float(np.linalg.norm(self.path)) / chi - 1.0)
        self._set(self.sigma * math.exp(grow))

    def state_dict(self) -> dict[str, Any]:
        path = None if self.path is None else self.path.tolist()
        return {**super().state_dict(), "path": path}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        path = state.get("path")
        self.path = None if path is None else np.asarray(path, np.float64)


STEP_SIZES: dict[str, Callable[[MutationSettings], StepSize]] = {
    "schedule": ScheduledStepSize,
    "one_fifth": OneFifthRule,
    "path_length": PathLength,
}
"""``mutation.adaptation`` -> the step-size rule's class (built from the mutation settings)."""


# ------------------------------------------------------------------------ mutation shape


class NoiseShape(Protocol):
    """How the mutation's noise knots are correlated (``mutation.shape``)."""

    def factor(self, opt: RCNMPOptimizer) -> np.ndarray | None:
        """The knots' factor ``A``, shape (K*d, K*d), for the generation being proposed (None:
        independent knots); see :func:`~rcnmp_opt.rcnmp.operators.smooth_noise`."""
        ...

    def learn(self, opt: RCNMPOptimizer, trajectories: np.ndarray, reference: np.ndarray) -> None:
        """Learn from a told generation: its model candidates (n, T, d), best first, and the
        best trajectory (T, d) of the buffer they were proposed from."""
        ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


def knot_values(opt: RCNMPOptimizer, trajectories: np.ndarray) -> np.ndarray:
    """Trajectories (n, T, d), in ``units``, as least-squares values of the mutation's knots,
    flattened knot-major, shape (n, K*d) (:func:`~rcnmp_opt.rcnmp.operators.knot_projection`)."""
    from rcnmp_opt.rcnmp.operators import knot_projection

    m = opt.config.mutation
    proj = knot_projection(opt.horizon, m.knots, m.degree)  # (K, T)
    values = np.einsum("kt,ntd->nkd", proj, np.asarray(trajectories) / opt.unit)
    return values.reshape(len(values), -1)


def _unit_trace(scatter: np.ndarray) -> np.ndarray | None:
    """``scatter`` scaled to trace ``len(scatter)`` (a mean variance of 1); None when it is
    (numerically) zero."""
    trace = float(np.trace(scatter))
    if not np.isfinite(trace) or trace <= 1e-12 * len(scatter):
        return None
    return scatter * (len(scatter) / trace)


def _square_root(cov: np.ndarray) -> np.ndarray:
    """A factor ``A`` with ``A @ A.T == cov`` for a positive semi-definite ``cov`` (from its
    eigendecomposition: it needs no positive pivot, unlike a Cholesky factor)."""
    values, vectors = np.linalg.eigh(cov)
    return vectors * np.sqrt(np.clip(values, 0.0, None))


def elite_knot_covariance(opt: RCNMPOptimizer) -> np.ndarray | None:
    """The elite's spread in the noise knots' space, shape (K*d, K*d), scaled to a mean variance
    of 1 (trace ``K*d``): the scatter of the elite's knot values (:func:`knot_values`) about
    their rank-weighted mean, weighted as :class:`EliteGaussianLatents` weights the elite's
    encodings. None when the elite do not differ (fewer than two, or all equal)."""
    elite = opt.elite_indices()
    if len(elite) < 2:
        return None
    knots = knot_values(opt, opt.buffer.trajectories[elite])  # best first
    w = rank_weights(len(elite))
    dev = knots - w @ knots
    return _unit_trace((w[:, None] * dev).T @ dev)


class _Stateless:
    def learn(self, opt: RCNMPOptimizer, trajectories: np.ndarray, reference: np.ndarray) -> None:
        del opt, trajectories, reference

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        del state


@dataclass
class IsotropicShape(_Stateless):
    """Independent knots of equal spread (the paper)."""

    settings: MutationSettings

    def factor(self, opt: RCNMPOptimizer) -> np.ndarray | None:
        del opt
        return None


@dataclass
class EliteShape(_Stateless):
    """Knots correlated as the elite differ (RC-NMP+): covariance ``(1 - c) I + c C``
    with ``C`` :func:`elite_knot_covariance` and ``c`` the mutation's ``shape_weight``; its
    trace stays ``K*d``, so the step size still sets the mean variance of a knot. The noise
    goes mostly along the directions in which the good trajectories differ, with no state of
    its own. ``diagonal``: only each knot's own variance (``"elite_diagonal"``, the default;
    the full covariance is an option)."""

    settings: MutationSettings
    diagonal: bool = False

    def factor(self, opt: RCNMPOptimizer) -> np.ndarray | None:
        c = self.settings.shape_weight
        cov = elite_knot_covariance(opt) if c > 0 else None
        if cov is None:
            return None
        if self.diagonal:
            return np.diag(np.sqrt((1.0 - c) + c * np.diag(cov)))
        return _square_root((1.0 - c) * np.eye(len(cov)) + c * cov)


class LearnedShape:
    """Knots' covariance learned from the steps that worked, as CMA-ES's rank-mu update learns
    its covariance (RC-NMP+ option): after each generation, ``C = (1 - c) C + c S`` with ``c``
    the mutation's ``shape_weight`` and ``S`` the rank-weighted scatter of the better half's
    steps from the best trajectory they were proposed around (in knot values, scaled to trace
    ``K*d`` like ``C``, which starts as the identity). Part of the optimizer's state."""

    def __init__(self, settings: MutationSettings) -> None:
        self.settings = settings
        self.cov: np.ndarray | None = None
        """The learned covariance (K*d, K*d); None until the first generation is learned."""

    def factor(self, opt: RCNMPOptimizer) -> np.ndarray | None:
        del opt
        return None if self.cov is None else _square_root(self.cov)

    def learn(self, opt: RCNMPOptimizer, trajectories: np.ndarray, reference: np.ndarray) -> None:
        mu = len(trajectories) // 2
        if mu < 2:
            return
        steps = knot_values(opt, trajectories[:mu] - reference)
        w = rank_weights(mu)
        scatter = _unit_trace((w[:, None] * steps).T @ steps)
        if scatter is None:
            return
        cov = np.eye(len(scatter)) if self.cov is None else self.cov
        c = self.settings.shape_weight
        self.cov = (1.0 - c) * cov + c * scatter

    def state_dict(self) -> dict[str, Any]:
        return {"mutation_shape_cov": None if self.cov is None else self.cov.tolist()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        cov = state.get("mutation_shape_cov")
        self.cov = None if cov is None else np.asarray(cov, dtype=np.float64)


NOISE_SHAPES: dict[str, Callable[[MutationSettings], NoiseShape]] = {
    "isotropic": IsotropicShape,
    "elite": EliteShape,
    "elite_diagonal": lambda settings: EliteShape(settings, diagonal=True),
    "learned": LearnedShape,
}
"""``mutation.shape`` -> the knots' correlation's class (built from the mutation settings)."""
