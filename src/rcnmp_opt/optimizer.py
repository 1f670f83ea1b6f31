"""``RCNMPOptimizer``: the RC-NMP method of the paper (section III) as an ask/tell optimizer.

One generation (DESIGN section 3):

1. train (warm-started) the :class:`~rcnmp_opt.model.RCNMP` on the replay buffer;
2. sample latents and decode trajectories conditioned on the best reward seen so far;
3. crossover: pairs of latents blended in time (child A|B and its mirror B|A);
4. mutation: smoothed Gaussian noise in task space on every child;
5. the caller executes and scores them (``tell``);
6. the scored trajectories enter the replay buffer under its retention policy.

Rewards are normalized for the network: the buffer's rewards are mapped onto ``[0, 1]`` (worst
kept reward to 0, best to 1) each generation, affinely (the paper) or by rank, so the condition
"best reward so far" is always 1.0 and the network never sees the raw scale of the task's reward.

Presets: :meth:`RCNMPConfig.paper` and :meth:`RCNMPConfig.via_points_paper` are the published
method (DESIGN section 3); the defaults (:meth:`RCNMPConfig.bottle`) and
:meth:`RCNMPConfig.via_points` add the RC-NMP+ changes of issue 8, each a field of its own that
``benchmarks/ablation.py`` switches on and off:

- ``reward_condition="rank"`` (bottle only): condition on the reward's rank in the buffer;
- ``train_elite_share``: a share of every training batch drawn from the buffer's elite;
- ``latent_sampling="elite"``: latents drawn around the encoder posteriors of the elite;
- ``mutation_adaptation="one_fifth"``: mutation noise adapted to the generation's success rate;
- ``replay_keep_elite``: the buffer's best entries are never dropped (an elite archive);
- ``initial_knots`` / ``initial_noise``: smoother, wider exploration in the first population.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch

from rcnmp_opt.base import BaseConfig, BaseOptimizer, Evaluation, Proposal, check_positive_int
from rcnmp_opt.model import RCNMP, init_weights, sample_batch
from rcnmp_opt.operators import crossover_latents, draw_cuts, smooth_noise
from rcnmp_opt.replay import ReplayBuffer

__all__ = ["RCNMPConfig", "RCNMPOptimizer"]


@dataclass(frozen=True)
class RCNMPConfig(BaseConfig):
    """Every setting of RC-NMP. Defaults: RC-NMP+ on the paper's bottle-passing settings
    (DESIGN section 3 plus the changes listed in the module docstring); :meth:`paper` is the
    published method unchanged.

    >>> RCNMPConfig().latent_dim, RCNMPConfig.via_points().latent_dim
    (16, 4)
    >>> RCNMPConfig.paper().latent_sampling, RCNMPConfig().latent_sampling
    ('prior', 'elite')
    """

    population_size: int = 40
    """Candidates per generation: sampled ones plus crossover children (paper: 20 + 20)."""
    crossover_fraction: float = 0.5
    """Share of the population made by crossover (rounded down to an even number)."""

    # --- model -----------------------------------------------------------------------------
    latent_dim: int = 16
    """Size of the latent ``z``."""
    encoder_layers: tuple[int, ...] = (128, 128, 64, 32, 16)
    """Hidden sizes of the shared observation encoder."""
    decoder_layers: tuple[int, ...] = (128, 128, 64, 32)
    """Hidden sizes of the decoder."""
    std_floor: float = 1e-3
    """Floor on the decoder's standard deviation (trajectory units)."""
    time_features: int = 0
    """Gaussian bumps of time given to the encoder and decoder besides ``t`` (0: ``t`` alone,
    the paper; see :class:`~rcnmp_opt.model.RCNMP`). Off by default: with 16 bumps the fit of
    a generation's 200 steps did not improve measurably, and prior samples covered only 69% of
    the paper's IV.A demonstrations (82% without)."""
    decoder_basis: int = 32
    """0: the paper's decoder of ``(z, t, r)``; ``K >= 2``: the decoder computes from ``(z, r)``
    the weights of ``K`` normalized Gaussian bumps of time (see :class:`~rcnmp_opt.model.RCNMP`).
    With the reward bumps below it is what lets the model reproduce the buffer's best
    trajectories within a generation's training steps (``benchmarks/results/ablation``)."""
    reward_features: int = 16
    """Gaussian bumps of the reward condition given to the decoder besides ``r`` (0: ``r``
    alone, the paper; see :class:`~rcnmp_opt.model.RCNMP`)."""
    beta: float = 0.05
    """Weight of the KL term of the loss (paper eq. 2; the published bottle setting is 0.01).
    With the basis decoder 0.01 let the posteriors drift so far from ``N(0, I)`` that twenty
    prior samples covered 36-64% of the paper's IV.A demonstrations; 0.05 covers 99%."""

    # --- training ------------------------------------------------------------------------------
    obs_max: int = 5
    """Most observation points per training sample (at least one)."""
    n_targets: int = 32
    """Target points per training sample (the horizon or more: every time point)."""
    batch_size: int = 32
    """Training samples per step."""
    learning_rate: float = 3e-3
    """Adam step size. The original used 1e-4 with one sample per step; mini-batches allow more
    (the published presets use 1e-3; the basis decoder trains stably at 3e-3)."""
    train_steps_first: int = 400
    """Training steps after the first generation (from scratch)."""
    train_steps: int = 200
    """Training steps after every later generation (warm start)."""
    normalize_trajectories: Literal["none", "mean", "best"] = "best"
    """What the network models: raw trajectories (``"none"``), or deviations from the buffer's
    per-time mean (``"mean"``) or from its best trajectory (``"best"``), divided by their spread."""
    normalize_floor: float = 0.01
    """Smallest spread used by that normalization (trajectory units)."""
    num_threads: int | None = 1
    """Torch intra-op threads while training and decoding (restored afterwards); None leaves
    torch's setting alone. These networks are small: on 2 shared cores one thread was 3x faster
    than two under load (``benchmarks/bench_optimizer.py``)."""
    device: str = "cpu"
    """Torch device: ``"cpu"``, ``"cuda"`` or ``"auto"`` (CUDA when available)."""

    reward_condition: Literal["value", "rank"] = "rank"
    """The network's reward input for each buffer entry: ``"value"``, the reward mapped affinely
    onto [0, 1] (paper; :meth:`via_points`); ``"rank"``, its rank in the buffer mapped onto
    [0, 1] (ties share the mean rank; the best is 1). Ranks keep the conditions evenly spread
    where one outlier would squash every other reward near 1 (on the bottle task the straight
    line scores -8.1, a clean pass about -0.2): conditioned by value, the bottle model decodes
    about 5 cm from the best trajectories instead of 0.6 cm. Via-point rewards have no such
    outliers, and there rank conditioning raised the error (README, RC-NMP+ ablation)."""
    elite_count: int = 5
    """Size of the buffer's elite: the entries whose reward is at least the ``elite_count``-th
    best (ties included). Used by ``train_elite_share``, ``latent_sampling="elite"``,
    ``mutation_adaptation="one_fifth"``."""
    train_elite_share: float = 0.5
    """Expected share of each training batch drawn from the elite (0: every entry equally
    likely, the paper). Spends the model's few training steps where the condition 1.0 is."""

    # --- population ---------------------------------------------------------------------------
    latent_sampling: Literal["prior", "posterior", "elite"] = "elite"
    """``"prior"``: ``z ~ N(0, v I)`` (paper, bottle); ``"posterior"``: around the encoding of the
    best trajectory, ``z ~ N(mu, var + posterior_variance_add)`` (paper, via points);
    ``"elite"``: each latent around the posterior of an elite entry drawn at random,
    ``z ~ N(mu_i, (elite_latent_scale * std_i)^2)``, so decoding reproduces (and crossover
    recombines) the best trajectories instead of averaging the prior's wide region."""
    elite_latent_scale: float = 1.0
    """Latent noise around an elite posterior, in units of its standard deviation."""
    prior_variance_max: float = 10.0
    """Prior sampling variance ``v = min(generation + 1, prior_variance_max)`` (paper: 10)."""
    posterior_variance_add: float = 14.0
    """Variance added to the posterior's when sampling around it (via-point setting: 14)."""
    crossover: bool = True
    """Ablation switch: without it every candidate is a decoded sample (paper Fig. 4)."""
    crossover_range: tuple[float, float] = (0.05, 0.75)
    """Cut time drawn uniformly in this range of normalized time (paper: [10, 150) of 200)."""
    mutation: bool = True
    """Ablation switch: without it candidates are decoded as they are (paper Fig. 4)."""
    crossover_mutation: float = 1.0
    """Mutation noise of crossover children relative to that of decoded samples (1.0: the
    same, the paper; 0: children are the recombined parents as decoded)."""
    mutation_sigma: float = 0.1
    """Standard deviation of the mutation's noise knots at generation 0 (trajectory units)."""
    mutation_decay: float = 0.002
    """Linear decay of the noise per generation: ``max(min, sigma - decay * generation)``."""
    mutation_min: float = 0.01
    """Smallest mutation noise."""
    mutation_adaptation: Literal["schedule", "one_fifth"] = "one_fifth"
    """``"schedule"``: the noise follows :meth:`mutation_scale` (paper); ``"one_fifth"``:
    Rechenberg's 1/5th success rule on the generation's candidates, ``sigma *= exp(
    mutation_adaptation_rate * (p - 0.2) / 0.8)`` with ``p`` the share that beat the elite's
    worst reward, kept in ``[mutation_min, mutation_sigma]``."""
    mutation_adaptation_rate: float = 0.5
    """Log-step of the 1/5th rule when every candidate succeeds (``-rate / 4`` when none does)."""
    mutation_knots: int = 8
    """Noise knots spread over the horizon (paper: 20)."""
    mutation_degree: int = 3
    """Spline degree of the noise (paper: 5 for the bottle task, 3 for via points)."""
    initial_noise: float | None = 0.15
    """Noise of the first population's variants of the initial trajectories (None: the
    generation-0 mutation noise)."""
    initial_knots: int | None = 6
    """Noise knots of the first population (None: ``mutation_knots``). Fewer knots give smoother,
    larger detours: with 6 knots 3% of the straight line's variants pass the bottles, with 20
    almost none (sigma 0.15)."""

    # --- replay buffer -------------------------------------------------------------------------
    replay_keep_last: int = 10
    """Entries of the buffer kept each generation (the most recent ones)."""
    replay_keep_best: int = 1
    """Best new trajectories added each generation."""
    replay_keep_random: int | None = 2
    """Other new trajectories added at random each generation (None: all of them)."""
    replay_keep_elite: int = 5
    """The buffer's ``replay_keep_elite`` best entries are never dropped (0: only the best, the
    paper), so the elite is not forgotten after ``replay_keep_last`` generations."""
    replay_capacity: int = 1000
    """Hard bound on the buffer size."""

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("latent_dim", "obs_max", "n_targets", "batch_size", "mutation_knots"):
            check_positive_int(self, name)
        for name in (
            "train_steps",
            "train_steps_first",
            "replay_keep_last",
            "replay_keep_best",
            "replay_keep_elite",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
        if self.replay_keep_random is not None and self.replay_keep_random < 0:
            raise ValueError(
                f"replay_keep_random must be >= 0 or None, got {self.replay_keep_random}"
            )
        check_positive_int(self, "replay_capacity")
        check_positive_int(self, "elite_count")
        for name in ("time_features", "reward_features", "decoder_basis"):  # counts of bumps
            if getattr(self, name) != 0:
                check_positive_int(self, name)
                if getattr(self, name) < 2:
                    raise ValueError(f"{name} must be 0 or >= 2, got {getattr(self, name)}")
        if self.decoder_basis and self.time_features:
            raise ValueError("time_features and decoder_basis cannot both be set")
        if self.initial_knots is not None:
            check_positive_int(self, "initial_knots")
            if not 1 <= self.mutation_degree < self.initial_knots:
                raise ValueError("mutation_degree must be in [1, initial_knots - 1]")
        if not 0.0 <= self.train_elite_share <= 1.0:
            raise ValueError(f"train_elite_share must be in [0, 1], got {self.train_elite_share}")
        if self.reward_condition not in ("value", "rank"):
            raise ValueError(
                f"reward_condition must be 'value' or 'rank', got {self.reward_condition!r}"
            )
        if self.mutation_adaptation not in ("schedule", "one_fifth"):
            raise ValueError(
                "mutation_adaptation must be 'schedule' or 'one_fifth', "
                f"got {self.mutation_adaptation!r}"
            )
        if self.normalize_trajectories not in ("none", "mean", "best"):
            raise ValueError(
                "normalize_trajectories must be 'none', 'mean' or 'best', "
                f"got {self.normalize_trajectories!r}"
            )
        object.__setattr__(self, "encoder_layers", tuple(int(x) for x in self.encoder_layers))
        object.__setattr__(self, "decoder_layers", tuple(int(x) for x in self.decoder_layers))
        object.__setattr__(self, "crossover_range", tuple(float(x) for x in self.crossover_range))
        if (
            not self.encoder_layers
            or not self.decoder_layers
            or min(self.encoder_layers + self.decoder_layers) < 1
        ):
            raise ValueError("encoder_layers and decoder_layers must be non-empty positive sizes")
        lo, hi = self.crossover_range
        if len(self.crossover_range) != 2 or not 0.0 < lo < hi < 1.0:
            raise ValueError(f"crossover_range must satisfy 0 < low < high < 1, got {(lo, hi)}")
        if not 0.0 <= self.crossover_fraction <= 1.0:
            raise ValueError(f"crossover_fraction must be in [0, 1], got {self.crossover_fraction}")
        for name in (
            "beta",
            "mutation_sigma",
            "mutation_decay",
            "mutation_min",
            "elite_latent_scale",
            "mutation_adaptation_rate",
            "crossover_mutation",
        ):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be non-negative, got {getattr(self, name)!r}")
        for name in ("learning_rate", "std_floor", "prior_variance_max"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)!r}")
        if self.posterior_variance_add < 0:
            raise ValueError("posterior_variance_add must be non-negative")
        if self.initial_noise is not None and not self.initial_noise >= 0:
            raise ValueError(f"initial_noise must be non-negative, got {self.initial_noise!r}")
        if self.latent_sampling not in ("prior", "posterior", "elite"):
            raise ValueError(
                "latent_sampling must be 'prior', 'posterior' or 'elite', "
                f"got {self.latent_sampling!r}"
            )
        if not 1 <= self.mutation_degree < self.mutation_knots:
            raise ValueError("mutation_degree must be in [1, mutation_knots - 1]")
        if self.num_threads is not None:
            check_positive_int(self, "num_threads")
        if self.device not in ("cpu", "cuda", "auto") and not self.device.startswith("cuda:"):
            raise ValueError(f"device must be 'cpu', 'cuda[:N]' or 'auto', got {self.device!r}")

    @classmethod
    def bottle(cls, **overrides: Any) -> RCNMPConfig:
        """RC-NMP+ on the bottle-passing task (the defaults)."""
        return cls.from_overrides(None, **overrides)

    @classmethod
    def paper(cls, **overrides: Any) -> RCNMPConfig:
        """The published method with the bottle-passing settings (DESIGN section 3, bottle
        column): raw trajectories, value conditioning, prior latents ``N(0, min(g + 1, 10) I)``,
        20-knot quintic mutation decaying from 0.1, replay of the last 10 + best + 2 random.
        Mini-batched training (``learning_rate``, ``train_steps``) is this package's documented
        replacement for the original's single-sample steps."""
        return cls.from_overrides(None, **{**_PAPER, **overrides})

    @classmethod
    def via_points(cls, **overrides: Any) -> RCNMPConfig:
        """RC-NMP+ on the via-point task: :meth:`via_points_paper` with the RC-NMP+ changes
        except rank conditioning (it raised the error here); the mutation starts wider (0.2)
        and the 1/5th rule narrows it as the fit gets precise; the network models deviations
        from the best trajectory, which it then reproduces almost exactly, and crossover
        children get a fifth of the samples' mutation noise so that recombining two
        reproduced elites is not drowned by it (a via point's error depends on the trajectory
        at its time only, so a child keeps each parent's points on its side of the cut)."""
        preset: dict[str, Any] = dict(
            _VIA_POINTS,
            normalize_trajectories="best",
            reward_condition="value",
            train_elite_share=0.5,
            latent_sampling="elite",
            replay_keep_elite=5,
            mutation_adaptation="one_fifth",
            mutation_sigma=0.2,
            mutation_min=0.002,
            crossover_mutation=0.2,
            initial_noise=0.3,
            initial_knots=8,
        )
        return cls.from_overrides(None, **{**preset, **overrides})

    @classmethod
    def via_points_paper(cls, **overrides: Any) -> RCNMPConfig:
        """The published method with the via-point settings (DESIGN section 3, via-points
        column)."""
        return cls.from_overrides(None, **{**_PAPER, **_VIA_POINTS, **overrides})

    def mutation_scale(self, generation: int) -> float:
        """The mutation's noise at ``generation`` (bottle setting: decays linearly to a floor)."""
        return max(self.mutation_min, self.mutation_sigma - self.mutation_decay * generation)


_PAPER: dict[str, Any] = dict(
    beta=0.01,
    decoder_basis=0,
    reward_features=0,
    learning_rate=1e-3,
    crossover_mutation=1.0,
    normalize_trajectories="none",
    reward_condition="value",
    train_elite_share=0.0,
    latent_sampling="prior",
    prior_variance_max=10.0,
    time_features=0,
    mutation_adaptation="schedule",
    mutation_sigma=0.1,
    mutation_decay=0.002,
    mutation_min=0.01,
    mutation_knots=20,
    mutation_degree=5,
    initial_noise=None,
    initial_knots=None,
    replay_keep_last=10,
    replay_keep_best=1,
    replay_keep_random=2,
    replay_keep_elite=0,
)
"""Fields of the published method that RC-NMP+ changes (DESIGN section 3, bottle column)."""

_VIA_POINTS: dict[str, Any] = dict(
    population_size=20,
    latent_dim=4,
    encoder_layers=(128, 64, 32, 16, 8, 4),
    decoder_layers=(128, 128),
    beta=1.0,
    crossover_range=(0.2, 0.8),
    mutation_sigma=0.08,
    mutation_decay=0.0,
    mutation_min=0.08,
    mutation_knots=20,
    mutation_degree=3,
    latent_sampling="posterior",
    posterior_variance_add=14.0,
    replay_keep_last=15,
    replay_keep_random=None,
)
"""The via-point column of DESIGN section 3 (the rest as in the bottle column)."""


@contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run the block with ``n`` torch intra-op threads, then restore the previous setting."""
    if n is None or n == torch.get_num_threads():
        yield
        return
    previous = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _arrays(evaluations: list[Evaluation]) -> tuple[np.ndarray, np.ndarray]:
    trajs = np.stack([e.candidate.trajectory for e in evaluations])
    return trajs, np.array([e.reward for e in evaluations])


def _mean_ranks(r: np.ndarray) -> np.ndarray:
    """Ranks 0 (worst) to N-1 of ``r`` (N,), ties given their mean rank."""
    order = np.argsort(r, kind="stable")
    ranks = np.empty(len(r))
    ranks[order] = np.arange(len(r), dtype=float)
    _, inverse, counts = np.unique(r, return_inverse=True, return_counts=True)
    sums = np.bincount(inverse, weights=ranks)
    return sums[inverse] / counts[inverse]


class RCNMPOptimizer(BaseOptimizer):
    """Reward-Conditioned Neural Movement Primitives as an ask/tell optimizer (maximizes reward).

    Args:
        initial_trajectories: one trajectory (T, d) or demonstrations (n, T, d).
        seed: seeds the optimizer's own numpy and torch generators.
        config: an :class:`RCNMPConfig` (default: the paper's bottle settings).
        bounds: ``(low, high)`` broadcastable to (T, d); candidates are clipped to them.
        **overrides: fields of the config to change; unknown names raise ``TypeError``.

    >>> import numpy as np
    >>> target = np.sin(np.linspace(0, 3, 50))[:, None]
    >>> opt = RCNMPOptimizer(np.zeros((50, 1)), seed=0, population_size=10, train_steps=20,
    ...                      train_steps_first=20, encoder_layers=(32,), decoder_layers=(32,),
    ...                      max_generations=3)
    >>> while not opt.stop():
    ...     cands = opt.ask()
    ...     opt.tell(cands, [-np.abs(c.trajectory - target).mean() for c in cands])
    >>> opt.result.generations, opt.result.evaluations
    (3, 30)
    """

    algorithm = "rcnmp"
    config_class = RCNMPConfig
    config: RCNMPConfig

    def __init__(
        self,
        initial_trajectories: Any,
        *,
        seed: int | None = None,
        config: RCNMPConfig | None = None,
        bounds: tuple[Any, Any] | None = None,
        **overrides: Any,
    ) -> None:
        super().__init__(initial_trajectories, seed=seed, config=config, bounds=bounds, **overrides)
        c = self.config
        self.device = torch.device(
            ("cuda" if torch.cuda.is_available() else "cpu") if c.device == "auto" else c.device
        )
        with torch.device("meta"):  # built without touching torch's global random state
            model = RCNMP(
                self.dim,
                c.latent_dim,
                c.encoder_layers,
                c.decoder_layers,
                c.std_floor,
                time_features=c.time_features,
                decoder_basis=c.decoder_basis,
                reward_features=c.reward_features,
            )
        self.model = model.to_empty(device="cpu")
        init_weights(self.model, self.torch_rng)
        self.model.to(self.device)
        # fused: one kernel for all parameters (the per-tensor loop was a fifth of a step on CPU)
        self._adam = torch.optim.Adam(self.model.parameters(), lr=c.learning_rate, fused=True)
        self.buffer = ReplayBuffer(
            self.horizon,
            self.dim,
            keep_last=c.replay_keep_last,
            keep_best=c.replay_keep_best,
            keep_random=c.replay_keep_random,
            capacity=c.replay_capacity,
            keep_top=c.replay_keep_elite,
        )
        self.times = torch.linspace(0.0, 1.0, self.horizon, dtype=torch.float32)
        self.last_loss: dict[str, float] = {}
        self._trained_steps = 0
        self.mutation_sigma = c.mutation_sigma
        """Current mutation noise under ``mutation_adaptation="one_fifth"``."""
        self.success_rate: float | None = None
        """Share of the last generation's candidates that beat the elite (1/5th rule)."""

    @classmethod
    def _env_overrides(cls, env: Any, overrides: dict[str, Any]) -> dict[str, Any]:
        spec = getattr(env, "spec", None)
        if spec is not None and "ViaPoints" in str(spec.id) and "config" not in overrides:
            return {"config": RCNMPConfig.via_points(), **overrides}
        return overrides

    # ------------------------------------------------------------------ ask
    def _propose(self, n: int) -> list[Proposal]:
        with torch_threads(self.config.num_threads):
            return self._propose_generation(n)

    def _propose_generation(self, n: int) -> list[Proposal]:
        c = self.config
        if self.generation == 0 or len(self.buffer) == 0:
            return self._initial_population(n)
        n_cross = int(n * c.crossover_fraction) // 2 * 2 if c.crossover and n >= 2 else 0
        n_sample = n - n_cross
        with torch.no_grad():
            z = self._sample_latents(n_sample + n_cross, self.torch_rng)
            cond = torch.ones(len(z), 1, device=self.device)  # best reward so far, normalized
            mean, _ = self.model.decode(z[:n_sample], self.times.to(self.device), cond[:n_sample])
            trajs = [self._denormalize(mean)]
            origins = ["sample"] * n_sample
            if n_cross:
                m = n_cross // 2
                lo, hi = (max(1, round(f * self.horizon)) for f in c.crossover_range)
                cuts = draw_cuts(self.rng, m, lo, max(hi, lo + 1))
                zc = z[n_sample:]
                z_time = crossover_latents(zc[:m], zc[m:], cuts, self.horizon)  # (2m, T, L)
                child, _ = self.model.decode(z_time, self.times.to(self.device), cond[n_sample:])
                trajs.append(self._denormalize(child))
                origins += ["crossover"] * n_cross
        out = np.concatenate(trajs)
        if c.mutation:
            sigma = np.full(len(out), self.current_mutation_scale())
            sigma[n_sample:] *= c.crossover_mutation
            out = out + self._noise(len(out), sigma)
            origins = [o + "+mutation" for o in origins]
        return [Proposal(t, o) for t, o in zip(out, origins, strict=True)]

    def sample(self, n: int, *, reward: float = 1.0, variance: float | None = None) -> np.ndarray:
        """Decode ``n`` trajectories, shape (n, T, d), from prior latents ``N(0, variance I)``
        conditioned on a normalized ``reward`` (1.0: the best so far; see
        :meth:`normalized_rewards`), without crossover or mutation. ``variance`` defaults to
        the prior variance of the current generation. Needs a trained model (one ``tell``)."""
        if self._trained_steps == 0:
            raise RuntimeError("sample() needs a trained model: tell() a generation first")
        if variance is None:
            variance = min(self.generation + 1.0, self.config.prior_variance_max)
        eps = torch.randn((n, self.config.latent_dim), generator=self.torch_rng)
        with torch.no_grad(), torch_threads(self.config.num_threads):
            z = (eps * float(variance) ** 0.5).to(self.device)
            cond = torch.full((n, 1), float(reward), device=self.device)
            mean, _ = self.model.decode(z, self.times.to(self.device), cond)
        return self._denormalize(mean)

    def _initial_population(self, n: int) -> list[Proposal]:
        init = self.initial_trajectories
        c = self.config
        k = min(n, len(init))
        sigma = c.mutation_scale(0) if c.initial_noise is None else c.initial_noise
        props = [Proposal(init[i], "init") for i in range(k)]
        if n > k:
            base = init[np.arange(n - k) % len(init)]
            noisy = base + self._noise(n - k, sigma, c.initial_knots)
            props += [Proposal(t, "init+mutation") for t in noisy]
        return props

    def current_mutation_scale(self) -> float:
        """The mutation noise of the generation being proposed (trajectory units)."""
        if self.config.mutation_adaptation == "one_fifth":
            return self.mutation_sigma
        return self.config.mutation_scale(self.generation)

    def _noise(self, n: int, sigma: float | np.ndarray, n_knots: int | None = None) -> np.ndarray:
        c = self.config
        return smooth_noise(
            self.rng,
            n,
            self.horizon,
            self.dim,
            sigma,
            n_knots=c.mutation_knots if n_knots is None else n_knots,
            degree=c.mutation_degree,
        )

    def elite_indices(self) -> np.ndarray:
        """Buffer indices of the elite, best first: every entry whose reward is at least the
        ``elite_count``-th best (ties included), shape (k,)."""
        r = self.buffer.rewards
        if len(r) == 0:
            return np.empty(0, dtype=int)
        threshold = np.sort(r)[::-1][min(self.config.elite_count, len(r)) - 1]
        idx = np.flatnonzero(r >= threshold)
        return idx[np.argsort(-r[idx], kind="stable")]

    def _sample_latents(self, n: int, generator: torch.Generator) -> torch.Tensor:
        """``n`` latents (n, L) for decoding at the best reward, drawn with ``generator``."""
        c = self.config
        eps = torch.randn((n, c.latent_dim), generator=generator).to(self.device)
        if c.latent_sampling == "prior":
            var = min(self.generation + 1.0, c.prior_variance_max)  # paper: N(0, min(g+1, 10) I)
            return eps * var**0.5
        if c.latent_sampling == "elite":
            elite = self.elite_indices()
            pick = torch.randint(len(elite), (n,), generator=generator).numpy()
            mu, logvar = self.encode_entries(elite[pick], generator)
            return mu + c.elite_latent_scale * torch.exp(0.5 * logvar) * eps
        best = self.buffer.trajectories[self.buffer.best_index()]
        idx = torch.randint(self.horizon, (c.obs_max,), generator=generator)
        obs_y = self._normalize(best[idx.numpy()], idx.numpy())[None].to(self.device)
        obs_t = self.times[idx][None, :, None].to(self.device)
        with torch.no_grad():
            mu, logvar = self.model.encode(obs_t, obs_y, torch.ones(1, 1, device=self.device))
        return mu + (logvar.exp() + c.posterior_variance_add).sqrt() * eps

    def encode_entries(
        self, index: np.ndarray, generator: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior mean and log-variance, each (n, L), of the buffer entries ``index`` (n,),
        each observed at ``obs_max`` random time points with its own reward condition (as in
        training, paper eq. 2's ``q(z | O, r)``)."""
        index = np.asarray(index, dtype=int)
        T, k = self.horizon, self.config.obs_max
        t_idx = torch.randint(T, (len(index), k), generator=generator).numpy()  # (n, k)
        y = self.buffer.trajectories[index[:, None], t_idx]  # (n, k, d)
        obs_y = self._normalize(y.reshape(-1, self.dim), t_idx.reshape(-1))
        obs_y = obs_y.reshape(len(index), k, self.dim).to(self.device)
        obs_t = self.times[torch.as_tensor(t_idx)][..., None].to(self.device)
        cond = torch.as_tensor(self.normalized_rewards()[index], dtype=torch.float32)
        with torch.no_grad():
            return self.model.encode(obs_t, obs_y, cond[:, None].to(self.device))

    def decode(self, z: torch.Tensor, reward: float = 1.0) -> np.ndarray:
        """Mean trajectories (n, T, d), in trajectory units, decoded from latents ``z`` (n, L)
        at the normalized ``reward`` condition (1.0: the best so far)."""
        with torch.no_grad():
            cond = torch.full((len(z), 1), float(reward), device=self.device)
            mean, _ = self.model.decode(z.to(self.device), self.times.to(self.device), cond)
        return self._denormalize(mean)

    # ------------------------------------------------------------------ tell
    def _update(self, batch: list[Evaluation]) -> None:
        ok = [e for e in batch if not e.failed]  # failed rollouts are never trained on
        self._adapt_mutation(batch)
        if len(self.buffer) == 0:  # the demonstrations always enter the buffer (paper III, I)
            demos = [e for e in ok if e.candidate.origin == "init"]
            if demos:
                self.buffer.add(*_arrays(demos))
            ok = [e for e in ok if e.candidate.origin != "init"]
        if ok:
            self.buffer.add_generation(*_arrays(ok), self.rng)
        if len(self.buffer) == 0:
            return
        c = self.config
        with torch_threads(c.num_threads):
            self._train(c.train_steps_first if self._trained_steps == 0 else c.train_steps)

    def _adapt_mutation(self, batch: list[Evaluation]) -> None:
        """Rechenberg's 1/5th success rule: a candidate succeeds when it beats the elite's worst
        reward in the buffer it was proposed from; more than a fifth succeeding widens the
        noise, fewer narrows it (the generation-0 population, proposed from no buffer, is
        skipped)."""
        c = self.config
        if c.mutation_adaptation != "one_fifth" or len(self.buffer) == 0 or not batch:
            return
        threshold = self.buffer.rewards[self.elite_indices()[-1]]
        rewards = np.array([e.reward for e in batch])  # failed ones are -inf: no success
        self.success_rate = float(np.mean(rewards > threshold))
        step = c.mutation_adaptation_rate * (self.success_rate - 0.2) / 0.8
        self.mutation_sigma = float(
            np.clip(self.mutation_sigma * np.exp(step), c.mutation_min, c.mutation_sigma)
        )

    def normalized_rewards(self) -> np.ndarray:
        """The network's reward condition of each buffer entry, shape (N,), in ``[0, 1]`` with
        the best 1 (all ones if the rewards are equal): the reward mapped affinely
        (``reward_condition="value"``) or its rank (``"rank"``, ties share their mean rank)."""
        r = self.buffer.rewards
        span = r.max() - r.min()
        if span <= 0:
            return np.ones_like(r)
        if self.config.reward_condition == "rank":
            ranks = _mean_ranks(r)
            return ranks / ranks.max() if ranks.max() > 0 else np.ones_like(r)
        return (r - r.min()) / span

    def _fit_normalizer(self) -> None:
        """Per-time mean and per-dimension scale of the buffer: the network models deviations
        from the buffer's mean trajectory in units of their spread (standard NP practice)."""
        trajs = self.buffer.trajectories
        if self.config.normalize_trajectories == "best":
            self._y_mean = trajs[self.buffer.best_index()]  # (T, d)
        else:
            self._y_mean = trajs.mean(axis=0)  # (T, d)
        spread = np.sqrt(((trajs - self._y_mean) ** 2).mean(axis=(0, 1)))  # (d,)
        self._y_scale = np.maximum(spread, self.config.normalize_floor)

    def _normalize(self, y: np.ndarray, time_index: np.ndarray) -> torch.Tensor:
        """Values ``y`` (n, d) at ``time_index`` (n,) in the network's units."""
        if self.config.normalize_trajectories != "none":
            y = (y - self._y_mean[time_index]) / self._y_scale
        return torch.as_tensor(y, dtype=torch.float32)

    def _denormalize(self, y: torch.Tensor) -> np.ndarray:
        out = y.double().cpu().numpy()
        if self.config.normalize_trajectories != "none":
            out = out * self._y_scale + self._y_mean
        return out

    def _train(self, steps: int) -> None:
        c = self.config
        trajs_np = self.buffer.trajectories
        if c.normalize_trajectories != "none":
            self._fit_normalizer()
            trajs_np = (trajs_np - self._y_mean) / self._y_scale
        trajs = torch.as_tensor(trajs_np, dtype=torch.float32)
        rewards = torch.as_tensor(self.normalized_rewards(), dtype=torch.float32)
        weights = self.training_weights()
        w = None if weights is None else torch.as_tensor(weights, dtype=torch.float32)
        self.model.train()
        total = nll = kl = torch.zeros(())
        for _ in range(steps):
            b = sample_batch(
                trajs, rewards, c.batch_size, c.obs_max, c.n_targets, self.torch_rng, weights=w
            )
            b = type(b)(*(x.to(self.device) for x in b))
            total, nll, kl = self.model.loss(b, c.beta, self._device_generator())
            self._adam.zero_grad(set_to_none=True)
            total.backward()
            self._adam.step()
        self.model.eval()
        self._trained_steps += steps
        self.last_loss = {"loss": total.item(), "nll": nll.item(), "kl": kl.item()}

    def training_weights(self) -> np.ndarray | None:
        """Probabilities (N,) of drawing each buffer entry into a training sample: the elite
        share ``train_elite_share`` spread evenly over the elite, the rest over the others;
        None (uniform) when the share is 0 or everyone is elite."""
        c = self.config
        n = len(self.buffer)
        elite = self.elite_indices()
        if c.train_elite_share <= 0 or len(elite) in (0, n):
            return None
        w = np.full(n, (1.0 - c.train_elite_share) / (n - len(elite)))
        w[elite] = c.train_elite_share / len(elite)
        return w

    def _device_generator(self) -> torch.Generator | None:
        return self.torch_rng if self.device.type == "cpu" else None

    # ------------------------------------------------------------------ state
    def _algo_state(self) -> dict[str, Any]:
        adam = self._adam.state_dict()
        return {
            "model": {k: v.detach().cpu() for k, v in self.model.state_dict().items()},
            "adam_state": {str(k): v for k, v in adam["state"].items()},
            "adam_groups": adam["param_groups"],
            "buffer": self.buffer.state_dict(),
            "trained_steps": self._trained_steps,
            "last_loss": self.last_loss,
            "mutation_sigma": self.mutation_sigma,
            "success_rate": self.success_rate,
        }

    def _load_algo_state(self, state: dict[str, Any]) -> None:
        self.model.load_state_dict(state["model"])
        self.model.to(self.device)
        self._adam.load_state_dict(
            {
                "state": {int(k): v for k, v in state["adam_state"].items()},
                "param_groups": state["adam_groups"],
            }
        )
        self.buffer.load_state_dict(state["buffer"])
        if len(self.buffer):
            self._fit_normalizer()  # derived from the buffer the model was last trained on
        self._trained_steps = int(state["trained_steps"])
        self.last_loss = dict(state["last_loss"])
        self.mutation_sigma = float(state.get("mutation_sigma", self.config.mutation_sigma))
        rate = state.get("success_rate")
        self.success_rate = None if rate is None else float(rate)
