"""RCNMPConfig: every setting of RC-NMP, grouped, and its presets (as data).

The groups follow one generation (``docs/method.md``): the network (:class:`ModelSettings`),
its training (:class:`TrainingSettings`), how the population is drawn from it
(:class:`PopulationSettings`), the mutation (:class:`MutationSettings`) and the replay buffer
(:class:`ReplaySettings`). Every setting also has a flat name (``mutation_sigma`` is
``mutation.sigma``), so ``RCNMPConfig(mutation_sigma=0.2)``, ``--set mutation_sigma=0.2`` and
``RCNMPOptimizer.from_env(env, mutation_sigma=0.2)`` work.

Presets (:data:`PRESETS`): ``"bottle"`` (the defaults: RC-NMP+ on the bottle-passing settings),
``"via_points"`` (RC-NMP+ on the via-point settings), ``"paper"`` and ``"via_points_paper"``
(the published method, paper section IV, with this package's mini-batched training), and the
published method at the authors' training budget: ``"paper-original"`` /
``"via_points_paper-original"`` (their samples per generation, in mini-batches) and
``"-literal"`` (their single-sample steps). The RC-NMP+ changes and their ablation are
described in ``docs/method.md``; reproducing the paper in ``docs/reproducing.md``.

>>> c = RCNMPConfig()
>>> c.model.latent_dim, RCNMPConfig.preset("via_points").model.latent_dim
(16, 4)
>>> RCNMPConfig.paper().population.latents, c.population.latents
('prior', 'elite')
"""

from __future__ import annotations

from typing import Any, ClassVar, Literal

from rcnmp_opt.core.config import (
    BaseConfig,
    SettingsGroup,
    check_choice,
    check_fraction,
    check_int,
    check_number,
    check_positive_int,
    config,
)
from rcnmp_opt.rcnmp.refine import REFINEMENTS
from rcnmp_opt.rcnmp.strategies import (
    LATENT_SAMPLERS,
    NOISE_SHAPES,
    NORMALIZATIONS,
    REWARD_CONDITIONS,
    STEP_SIZES,
    UNITS,
)

__all__ = [
    "PRESETS",
    "TRAINING_BUDGETS",
    "ModelSettings",
    "MutationSettings",
    "PopulationSettings",
    "RCNMPConfig",
    "ReplaySettings",
    "TrainingSettings",
]


@config
class ModelSettings(SettingsGroup):
    """The Neural Process (paper section III; :class:`~rcnmp_opt.rcnmp.model.RCNMP`)."""

    latent_dim: int = 16
    """Size of the latent z (paper: 16 bottle, 4 via points)."""
    encoder_layers: tuple[int, ...] = (128, 128, 64, 32, 16)
    """Hidden sizes of the shared observation encoder (paper, bottle)."""
    decoder_layers: tuple[int, ...] = (128, 128, 64, 32)
    """Hidden sizes of the decoder (paper, bottle)."""
    std_floor: float = 1e-3
    """Floor on the decoder's standard deviation, in the network's trajectory units."""
    time_features: int = 0
    """Gaussian bumps of time fed to encoder and decoder besides t (0: t alone, the paper)."""
    decoder_basis: int = 32
    """K normalized Gaussian bumps of time the decoder weights (0: decoder of (z, t, r), paper)."""
    reward_features: int = 16
    """Gaussian bumps of the reward condition fed to the decoder besides r (0: r alone, paper)."""

    def __post_init__(self) -> None:
        check_positive_int(self, "latent_dim")
        layers = {}
        for name in ("encoder_layers", "decoder_layers"):
            try:
                layers[name] = tuple(int(x) for x in getattr(self, name))
            except (TypeError, ValueError):
                raise ValueError(f"{name} must be a sequence of positive sizes") from None
            if not layers[name] or min(layers[name]) < 1:
                raise ValueError(f"{name} must be a non-empty sequence of positive sizes")
            object.__setattr__(self, name, layers[name])
        check_number(self, "std_floor", positive=True)
        for name in ("time_features", "reward_features", "decoder_basis"):  # counts of bumps
            check_int(self, name, 0)
            if getattr(self, name) == 1:
                raise ValueError(f"{name} must be 0 or >= 2, got 1")
        if self.decoder_basis and self.time_features:
            raise ValueError("time_features and decoder_basis cannot both be set")


@config
class TrainingSettings(SettingsGroup):
    """Training of the network on the replay buffer, after every generation."""

    flat_names: ClassVar[dict[str, str]] = {
        "steps_first": "train_steps_first",
        "steps": "train_steps",
        "steps_late": "train_steps_late",
        "late_generation": "train_late_generation",
        "stop_tolerance": "train_stop_tolerance",
        "stop_window": "train_stop_window",
        "stop_measure": "train_stop_measure",
        "elite_share": "train_elite_share",
        "normalization": "normalize_trajectories",
        "normalization_floor": "normalize_floor",
        "gradients": "train_gradients",
    }

    beta: float = 0.05
    """Weight of the KL term of the loss (paper eq. 2: 0.01 bottle, 1 via points)."""
    obs_max: int = 5
    """Most observation points per training sample (paper: 5)."""
    n_targets: int = 32
    """Target points per training sample."""
    batch_size: int = 32
    """Training samples per Adam step (the paper: 1)."""
    learning_rate: float = 3e-3
    """Adam step size (paper: 1e-4 with one sample per step)."""
    steps_first: int = 400
    """Adam steps after the first generation (from scratch)."""
    steps: int = 200
    """Adam steps after every later generation (warm start)."""
    steps_late: int | None = None
    """Adam steps after every generation from ``late_generation`` on (None: ``steps``)."""
    late_generation: int = 5
    """The first generation whose training uses ``steps_late`` (0-based; paper: 5)."""
    stop_tolerance: float | None = 0.05
    """Stop a warm-started training once its loss falls by less than this share (None: never)."""
    stop_window: int = 20
    """Steps per window of the early stop: mean losses of two windows in a row are compared."""
    stop_measure: Literal["relative", "absolute"] = "relative"
    """stop_tolerance as a share of the last window's mean loss, or in loss units (nats a point)."""
    reward_condition: Literal["value", "rank"] = "rank"
    """The network's reward input: the reward mapped onto [0, 1] ("value", paper) or its rank."""
    elite_share: float = 0.5
    """Expected share of each batch drawn from the buffer's elite (0: uniform, the paper)."""
    normalization: Literal["none", "mean", "best"] = "best"
    """Model raw trajectories ("none", paper) or deviations from the buffer's mean or best."""
    normalization_floor: float = 0.01
    """Smallest spread that normalization divides by, in ``units``."""
    gradients: Literal["numpy", "fused", "autograd"] = "numpy"
    """Gradients by hand in numpy (on a GPU: in torch), by hand in torch, or by autograd."""

    def __post_init__(self) -> None:
        check_number(self, "beta")
        for name in ("obs_max", "n_targets", "batch_size"):
            check_positive_int(self, name)
        check_number(self, "learning_rate", positive=True)
        check_int(self, "steps_first", 0)
        check_int(self, "steps", 0)
        check_int(self, "steps_late", 0, optional=True)
        check_int(self, "late_generation", 1)
        check_number(self, "stop_tolerance", optional=True)
        check_positive_int(self, "stop_window")
        check_choice(self, "stop_measure", ("relative", "absolute"))
        check_choice(self, "reward_condition", REWARD_CONDITIONS)
        check_fraction(self, "elite_share")
        check_choice(self, "normalization", NORMALIZATIONS)
        check_number(self, "normalization_floor", positive=True)
        check_choice(self, "gradients", ("numpy", "fused", "autograd"))

    def steps_after(self, generation: int, first: bool = False) -> int:
        """Adam steps of the training after generation ``generation`` (0-based) completes;
        ``first``: the model's first training (from scratch)."""
        if first or generation == 0:
            return self.steps_first
        if self.steps_late is not None and generation >= self.late_generation:
            return self.steps_late
        return self.steps

    def samples_after(self, generation: int) -> int:
        """Training samples (steps x batch) after generation ``generation``."""
        return self.steps_after(generation) * self.batch_size


@config
class PopulationSettings(SettingsGroup):
    """How a generation's candidates are drawn from the model: latents and crossover."""

    flat_names: ClassVar[dict[str, str]] = {
        "latents": "latent_sampling",
        "elite_scale": "elite_latent_scale",
        "elite_adaptation": "elite_latent_adaptation",
        "drift": "drift_candidates",
        "momentum": "momentum_share",
    }

    latents: Literal["prior", "posterior", "elite", "elite_gaussian"] = "elite"
    """Latent sampling: prior N(0, v I) (paper), the best's posterior, elites', their Gaussian."""
    elite_scale: float = 1.0
    """Noise around an elite's posterior mean (or the elite Gaussian's spread), in its std units."""
    elite_adaptation: Literal["fixed", "step_size"] = "step_size"
    """elite_scale times the mutation's step size over its first (shrinks with it), or as set."""
    prior_variance_max: float = 10.0
    """Prior variance v = min(generation + 1, prior_variance_max) (paper: 10)."""
    posterior_variance_add: float = 14.0
    """Variance added to the best's posterior when sampling around it (paper, via points: 14)."""
    crossover: bool = True
    """Make part of the population by latent crossover (ablation switch, paper Fig. 4)."""
    crossover_fraction: float = 0.5
    """Share of the population made by crossover, rounded down to an even count (paper: 0.5)."""
    crossover_range: tuple[float, float] = (0.05, 0.75)
    """Cut time drawn uniformly in this range of normalized time (paper: [10, 150) of 200)."""
    refine_fraction: float = 0.25
    """Share of a local search around the elite beside the model (cap when credited; 0: none)."""
    refine_search: Literal["one_fifth", "recombine", "cma"] = "recombine"
    """The local search: the best (or the elite's weighted mean) plus noise, or CMA-ES on RBFs."""
    refine_patience: int | None = None
    """Run the local search only after this many generations without a new best (None: always)."""
    refine_start: Literal["now", "success"] = "now"
    """Run the local search from the start, or once a told rollout's info reported success."""
    refine_share: Literal["fixed", "credit"] = "credit"
    """The local search's share: refine_fraction, or moved by how often it makes the best."""
    drift: int = 0
    """Candidates a generation that carry the best on along its last move (0: none)."""
    momentum: float = 0.0
    """Share of the decoded samples shifted along the best's last move, two-point adapted."""
    subgoal_blends: int = 4
    """Candidates a generation blending the best with rollouts reaching a sub-goal it misses."""
    local_mutations: int = 0
    """Candidates a generation that mutate the best in one stretch of time only (0: none)."""
    local_width: float = 0.1
    """The time scale of a local mutation's window, a share of the horizon (> 0)."""
    local_until: Literal["end", "success"] = "end"
    """Local mutations in every generation, or only until a told rollout reported success."""
    restart_draws: int = 4
    """Candidates a generation drawn afresh as the first population's, until a success (0: none)."""
    restart_after: int = 3
    """The first generation (0-based) with restart_draws; also the span restart_gain looks over."""
    restart_gain: float | None = None
    """Draw only while the best gained at most this share of its lead over generation 0's mean."""
    restart_width: float = 2.7
    """The restart draws' noise, a multiple of the first population's (1: its own spread)."""
    restart_tasks: Literal["all", "success"] = "success"
    """Restart draws on every task, or only once a told info carried a ``success`` key."""
    restart_spread: float | None = 0.2
    """Draw only while a generation's best - mean fell to this share of the first's (None: off)."""

    def __post_init__(self) -> None:
        check_choice(self, "latents", LATENT_SAMPLERS)
        check_int(self, "drift", 0)
        check_int(self, "subgoal_blends", 0)
        check_int(self, "local_mutations", 0)
        check_number(self, "local_width", positive=True)
        check_choice(self, "local_until", ("end", "success"))
        check_int(self, "restart_draws", 0)
        check_int(self, "restart_after", 1)
        check_number(self, "restart_gain", optional=True)
        check_number(self, "restart_width", positive=True)
        check_choice(self, "restart_tasks", ("all", "success"))
        check_number(self, "restart_spread", positive=True, optional=True)
        check_fraction(self, "momentum")
        check_number(self, "elite_scale")
        check_choice(self, "elite_adaptation", ("fixed", "step_size"))
        check_number(self, "prior_variance_max", positive=True)
        check_number(self, "posterior_variance_add")
        if not isinstance(self.crossover, bool):
            raise ValueError(f"crossover must be True or False, got {self.crossover!r}")
        check_fraction(self, "crossover_fraction")
        check_fraction(self, "refine_fraction")
        check_choice(self, "refine_search", REFINEMENTS)
        check_int(self, "refine_patience", 0, optional=True)
        check_choice(self, "refine_start", ("now", "success"))
        check_choice(self, "refine_share", ("fixed", "credit"))
        try:
            lo, hi = (float(x) for x in self.crossover_range)
        except (TypeError, ValueError):
            raise ValueError(
                f"crossover_range must be a pair (low, high), got {self.crossover_range!r}"
            ) from None
        if not 0.0 < lo < hi < 1.0:
            raise ValueError(f"crossover_range must satisfy 0 < low < high < 1, got {(lo, hi)}")
        object.__setattr__(self, "crossover_range", (lo, hi))


@config
class MutationSettings(SettingsGroup):
    """Smoothed Gaussian noise in task space (paper III): knots of noise through a spline."""

    flat_names: ClassVar[dict[str, str]] = {
        "enabled": "mutation",
        "sigma": "mutation_sigma",
        "decay": "mutation_decay",
        "sigma_min": "mutation_min",
        "sigma_max": "mutation_max",
        "adaptation": "mutation_adaptation",
        "adaptation_rate": "mutation_adaptation_rate",
        "success_target": "mutation_success_target",
        "shape": "mutation_shape",
        "shape_weight": "mutation_shape_weight",
        "knots": "mutation_knots",
        "degree": "mutation_degree",
        "crossover_scale": "crossover_mutation",
        "initial_sigma": "initial_noise",
        "initial_spread": "initial_noise_spread",
        "box_min": "mutation_box_min",
        "initial_box_min": "initial_noise_box_min",
    }

    enabled: bool = True
    """Mutate every candidate (ablation switch, paper Fig. 4)."""
    sigma: float = 0.1
    """Noise knots' standard deviation at generation 0, in ``units`` (paper: 0.1)."""
    decay: float = 0.002
    """Linear decay of sigma per generation under the schedule (paper, bottle: 0.002)."""
    sigma_min: float = 0.01
    """Smallest noise (paper, bottle: 0.01)."""
    sigma_max: float | None = None
    """Largest noise the adapted step may grow to (None: sigma, so it only shrinks)."""
    adaptation: Literal["schedule", "one_fifth", "path_length"] = "one_fifth"
    """Noise follows the paper's schedule, Rechenberg's 1/5th rule, or CMA-ES's path length."""
    adaptation_rate: float = 2.0
    """Log-step of the 1/5th rule when every candidate succeeds (minus a quarter: none does)."""
    success_target: float = 0.2
    """Success share at which the 1/5th rule holds the noise (1/5); below it the noise shrinks."""
    shape: Literal["isotropic", "elite", "elite_diagonal", "learned"] = "elite_diagonal"
    """Knots independent (paper), correlated as the elite differ (or only scaled so), or learned."""
    shape_weight: float = 0.5
    """The elite's share in the knots' covariance, or each generation's share in the learned."""
    knots: int = 5
    """Noise knots spread over the horizon (paper: 20)."""
    degree: int = 3
    """Spline degree of the noise (paper: 5 bottle, 3 via points)."""
    crossover_scale: float = 1.0
    """Noise of crossover children relative to decoded samples' (paper: 1)."""
    initial_sigma: float | None = 0.15
    """Noise of the first population's variants of the initial trajectory (None: sigma)."""
    initial_knots: int | None = 4
    """Noise knots of the first population (None: knots)."""
    initial_spread: float = 1.0
    """First population's noise from initial_sigma / this to initial_sigma * this (1: one scale)."""
    box_min: float | None = 0.02
    """Scales of a bounded dimension grow until sigma is this share of its box (None: as given)."""
    initial_box_min: float | None = 0.05
    """The first population's noise, at least this share of each bounded box extent (None: none)."""

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ValueError(f"mutation must be True or False, got {self.enabled!r}")
        for name in ("sigma", "decay", "sigma_min", "adaptation_rate", "crossover_scale"):
            check_number(self, name)
        check_number(self, "initial_sigma", optional=True)
        check_number(self, "initial_spread")
        check_number(self, "box_min", optional=True)
        check_number(self, "initial_box_min", optional=True)
        if self.initial_spread < 1:
            spread = self.initial_spread
            raise ValueError(f"initial_noise_spread must be at least 1, got {spread!r}")
        check_number(self, "sigma_max", optional=True)
        if self.sigma_max is not None and self.sigma_max < self.sigma:
            raise ValueError(
                f"mutation_max must be at least mutation_sigma ({self.sigma}), got {self.sigma_max}"
            )
        check_choice(self, "adaptation", STEP_SIZES)
        if not (isinstance(self.success_target, (int, float)) and 0 < self.success_target < 1):
            raise ValueError(
                f"mutation_success_target must be in (0, 1), got {self.success_target!r}"
            )
        check_choice(self, "shape", NOISE_SHAPES)
        check_fraction(self, "shape_weight")
        check_positive_int(self, "knots")
        if not 1 <= self.degree < self.knots:
            raise ValueError(
                f"mutation_degree must be in [1, mutation_knots - 1], got {self.degree}"
            )
        if self.initial_knots is not None:
            check_positive_int(self, "initial_knots")
            if not 1 <= self.degree < self.initial_knots:
                raise ValueError(
                    f"mutation_degree must be in [1, initial_knots - 1] = [1, "
                    f"{self.initial_knots - 1}], got {self.degree} (raise initial_knots, or set "
                    "it to None for the mutation's knots)"
                )

    def scheduled(self, generation: int) -> float:
        """The paper's schedule: ``max(sigma_min, sigma - decay * generation)``."""
        return max(self.sigma_min, self.sigma - self.decay * generation)


@config
class ReplaySettings(SettingsGroup):
    """What the replay buffer keeps each generation (paper III; :class:`ReplayBuffer`)."""

    flat_names: ClassVar[dict[str, str]] = {
        "keep_last": "replay_keep_last",
        "keep_best": "replay_keep_best",
        "keep_random": "replay_keep_random",
        "keep_elite": "replay_keep_elite",
        "capacity": "replay_capacity",
    }

    keep_last: int = 10
    """Most recent entries kept each generation (paper: 10 bottle, 15 via points)."""
    keep_best: int = 1
    """Best new trajectories added each generation (paper: 1)."""
    keep_random: int | None = 2
    """Other new trajectories added at random (None: all of them; paper: 2 bottle)."""
    keep_elite: int = 5
    """Best entries never dropped, an elite archive (0: only the best, the paper)."""
    capacity: int = 1000
    """Hard bound on the buffer's size."""

    def __post_init__(self) -> None:
        for name in ("keep_last", "keep_best", "keep_elite"):
            check_int(self, name, 0)
        check_int(self, "keep_random", 0, optional=True)
        check_positive_int(self, "capacity")


@config
class RCNMPConfig(BaseConfig):
    """Every setting of RC-NMP. Defaults: RC-NMP+ on the paper's bottle-passing settings;
    :meth:`paper` is the published method. Flat names work everywhere a setting is named:
    ``RCNMPConfig(mutation_sigma=0.2)``.

    With ``units="action_range"``, ``mutation_sigma``, ``mutation_min``, ``mutation_max``,
    ``mutation_decay``, ``initial_noise`` and ``normalize_floor`` are fractions of each
    dimension's action-box extent ``high - low`` (its smallest over time; 1 where unbounded)
    instead of trajectory units, so the same settings suit a task in metres and one in
    millimetres (``docs/method.md``)."""

    population_size: int = 20
    """Candidates per generation: decoded samples plus crossover children (paper: 20 + 20)."""
    elite_count: int = 5
    """Size of the buffer's elite: entries at least the elite_count-th best reward."""
    num_threads: int | None = 1
    """Torch intra-op threads while training and decoding (None: leave torch's setting)."""
    device: str = "cpu"
    """Torch device: "cpu", "cuda[:N]" or "auto" (CUDA when available)."""
    units: Literal["trajectory", "action_range"] = "trajectory"
    """Unit of the noise scales and floors: the task's ("trajectory") or the action range's."""
    model: ModelSettings = ModelSettings()
    """The network."""
    training: TrainingSettings = TrainingSettings()
    """Its training on the replay buffer."""
    population: PopulationSettings = PopulationSettings()
    """Latent sampling and crossover."""
    mutation: MutationSettings = MutationSettings()
    """Noise on every candidate."""
    replay: ReplaySettings = ReplaySettings()
    """The replay buffer."""

    def __post_init__(self) -> None:
        super().__post_init__()
        check_positive_int(self, "elite_count")
        check_int(self, "num_threads", 1, optional=True)
        check_choice(self, "units", UNITS)
        if not isinstance(self.device, str) or (
            self.device not in ("cpu", "cuda", "auto") and not self.device.startswith("cuda:")
        ):
            raise ValueError(f"device must be 'cpu', 'cuda[:N]' or 'auto', got {self.device!r}")
        for name, group in _GROUPS.items():
            if not isinstance(getattr(self, name), group):
                raise TypeError(f"{name} must be a {group.__name__}, got {getattr(self, name)!r}")

    @classmethod
    def bottle(cls, **overrides: Any) -> RCNMPConfig:
        """RC-NMP+ on the bottle-passing task (the defaults)."""
        return cls.preset("bottle", **overrides)

    @classmethod
    def paper(cls, training: str = "fast", **overrides: Any) -> RCNMPConfig:
        """The published method with the bottle-passing settings (paper IV.C); ``training``:
        this package's mini-batched budget (``"fast"``), the authors' samples per generation in
        mini-batches (``"original"``) or their single-sample steps (``"literal"``)."""
        return cls.preset(_training_preset("paper", training), **overrides)

    @classmethod
    def via_points(cls, **overrides: Any) -> RCNMPConfig:
        """RC-NMP+ on the via-point task."""
        return cls.preset("via_points", **overrides)

    @classmethod
    def via_points_paper(cls, training: str = "fast", **overrides: Any) -> RCNMPConfig:
        """The published method with the via-point settings (paper IV.B); ``training`` as for
        :meth:`paper`."""
        return cls.preset(_training_preset("via_points_paper", training), **overrides)

    def mutation_scale(self, generation: int) -> float:
        """The scheduled mutation noise at ``generation`` (paper, bottle)."""
        return self.mutation.scheduled(generation)


def _training_preset(name: str, training: str) -> str:
    if training not in TRAINING_BUDGETS:
        raise ValueError(f"training must be one of {TRAINING_BUDGETS}, got {training!r}")
    return name if training == "fast" else f"{name}-{training}"


_GROUPS = {
    "model": ModelSettings,
    "training": TrainingSettings,
    "population": PopulationSettings,
    "mutation": MutationSettings,
    "replay": ReplaySettings,
}


_NO_LOCAL_SEARCH: dict[str, Any] = dict(
    refine_fraction=0.0, refine_search="one_fifth", refine_start="now", refine_share="fixed"
)
"""No local search beside the model: RC-NMP+ before it had one (the paper's and the via-point
settings, judged without one). The inert fields keep the values these presets always had, so
their configs, and the runs made from them, stay the same when a local-search default moves."""

_NO_RESTART: dict[str, Any] = dict(
    restart_draws=0, restart_gain=0.01, restart_width=1.0, restart_tasks="all", restart_spread=None
)
"""No fresh draws before a first success (the paper's and the via-point settings, judged without
them); the inert fields keep the values these presets always had, as in ``_NO_LOCAL_SEARCH``."""

_PAPER: dict[str, Any] = dict(
    population_size=40,
    train_stop_tolerance=None,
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
    mutation_adaptation_rate=0.5,  # inert under the schedule and the prior (not in the paper):
    elite_latent_adaptation="fixed",  # RC-NMP+'s values before they changed, for the ablation
    mutation_sigma=0.1,
    mutation_decay=0.002,
    mutation_min=0.01,
    mutation_knots=20,
    mutation_degree=5,
    mutation_shape="isotropic",
    initial_noise=None,
    initial_knots=None,
    mutation_box_min=None,  # absolute scales, as published
    initial_noise_box_min=None,
    replay_keep_last=10,
    replay_keep_best=1,
    replay_keep_random=2,
    replay_keep_elite=0,
    subgoal_blends=0,
    **_NO_LOCAL_SEARCH,
    **_NO_RESTART,
)
"""The published method's settings that RC-NMP+ changes (paper, bottle column)."""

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
"""The published via-point settings that differ from the bottle column."""

PRESETS: dict[str, dict[str, Any]] = {
    "bottle": {},
    "paper": _PAPER,
    "via_points": {
        **_VIA_POINTS,
        "normalize_trajectories": "best",
        "reward_condition": "value",
        "train_elite_share": 0.5,
        "latent_sampling": "elite",
        "replay_keep_elite": 5,
        "mutation_adaptation": "one_fifth",
        "mutation_sigma": 0.2,
        "mutation_min": 0.002,
        "crossover_mutation": 0.2,
        "initial_noise": 0.3,
        "initial_knots": 8,
        "train_stop_tolerance": None,
        "mutation_adaptation_rate": 1.0,  # the log-step these settings were judged with
        "mutation_shape": "isotropic",  # the noise these settings were judged with
        "subgoal_blends": 0,  # judged without (ViaPoints reports no sub-goals either)
        "mutation_box_min": None,  # judged without the box floors (they do not act on it)
        "initial_noise_box_min": None,
        **_NO_LOCAL_SEARCH,
        **_NO_RESTART,
    },
    "via_points_paper": {**_PAPER, **_VIA_POINTS},
}

# The authors' training budget per generation (their notebooks): single-sample Adam steps at
# 1e-4, 200k a generation on the bottle task and 100k on via points, 50k from generation 5 on.
# "literal" is that; "original" is the same number of samples a generation in mini-batches of
# 32, the step size scaled by sqrt(32) (Adam's square-root scaling rule, Malladi et al. 2022).
_BATCH = 32
_ORIGINAL_LR = 1e-4
_ORIGINAL_SAMPLES = {"paper": (200_000, 50_000), "via_points_paper": (100_000, 50_000)}
for _name, (_early, _late) in _ORIGINAL_SAMPLES.items():
    PRESETS[f"{_name}-literal"] = {
        **PRESETS[_name],
        "batch_size": 1,
        "learning_rate": _ORIGINAL_LR,
        "train_steps_first": _early,
        "train_steps": _early,
        "train_steps_late": _late,
        "train_late_generation": 5,
    }
    PRESETS[f"{_name}-original"] = {
        **PRESETS[_name],
        "batch_size": _BATCH,
        "learning_rate": _ORIGINAL_LR * _BATCH**0.5,
        "train_steps_first": _early // _BATCH,
        "train_steps": _early // _BATCH,
        "train_steps_late": _late // _BATCH,
        "train_late_generation": 5,
    }
TRAINING_BUDGETS = ("fast", "original", "literal")
"""``paper(training=...)``: this package's mini-batched budget ("fast", about a second a
generation), the authors' number of samples a generation in mini-batches ("original"), or their
single-sample steps ("literal", hours a run on a CPU)."""
"""Preset name -> flat overrides of the defaults (``docs/method.md`` says why each differs)."""

RCNMPConfig.presets = PRESETS
RCNMPConfig.before_added = {  # settings added off, then made the default
    "train_stop_tolerance": None,
    "elite_latent_adaptation": "fixed",
    "mutation_shape": "isotropic",
    "mutation_box_min": None,
    "initial_noise_box_min": None,
    "restart_tasks": "all",
    "restart_spread": None,
    **_NO_LOCAL_SEARCH,
}
RCNMPConfig.family_presets = {"via_points": "via_points"}
