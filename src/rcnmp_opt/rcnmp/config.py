"""RCNMPConfig: every setting of RC-NMP, and its presets."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from rcnmp_opt.core.optimizer import BaseConfig, check_positive_int

__all__ = ["RCNMPConfig"]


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
    the paper; see :class:`~rcnmp_opt.rcnmp.model.RCNMP`). Off by default: with 16 bumps the fit of
    a generation's 200 steps did not improve measurably, and prior samples covered only 69% of
    the paper's IV.A demonstrations (82% without)."""
    decoder_basis: int = 32
    """0: the paper's decoder of ``(z, t, r)``; ``K >= 2``: the decoder computes from ``(z, r)``
    the weights of ``K`` normalized Gaussian bumps of time (see
    :class:`~rcnmp_opt.rcnmp.model.RCNMP`). With the reward bumps below it is what lets the model
    reproduce the buffer's best trajectories within a generation's training steps
    (``benchmarks/results/ablation``)."""
    reward_features: int = 16
    """Gaussian bumps of the reward condition given to the decoder besides ``r`` (0: ``r``
    alone, the paper; see :class:`~rcnmp_opt.rcnmp.model.RCNMP`)."""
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
