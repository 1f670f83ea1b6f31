"""RC-NMP+ (docs/method.md): each new option changes what it claims, the published presets, and the
conditional-fidelity diagnostic. Tiny networks, fixed seeds."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest
import torch

from rcnmp_opt import RCNMPConfig, RCNMPOptimizer
from rcnmp_opt.rcnmp.diagnostics import conditional_fidelity
from rcnmp_opt.rcnmp.model import RCNMP, sample_batch
from rcnmp_opt.rcnmp.optimizer import LOCAL_ORIGIN, RESTART_ORIGIN
from rcnmp_opt.rcnmp.replay import ReplayBuffer

TINY = dict(encoder_layers=(32, 16), decoder_layers=(32,), latent_dim=4)
T = 30
HALF_RATE = dict(mutation_adaptation_rate=0.5)  # the 1/5th rule's log-steps of these tests
FROM_START = dict(refine_start="now", refine_share="fixed")  # a local search of a fixed share


def _told(seed: int = 0, generations: int = 1, **cfg) -> RCNMPOptimizer:
    """An optimizer after ``generations`` generations on a cheap 1-D objective."""
    target = np.sin(np.linspace(0, 3, T))[:, None]
    base = dict(population_size=12, train_steps=5, train_steps_first=5, **TINY)
    opt = RCNMPOptimizer(np.zeros((T, 1)), seed=seed, **{**base, **cfg})
    for _ in range(generations):
        cands = opt.ask()
        opt.tell(cands, [-float(np.abs(c.trajectory - target).mean()) for c in cands])
    return opt


# ---------------------------------------------------------------------------------- presets
def _subset(config: RCNMPConfig, **expected) -> dict:
    flat = config.flat()
    return {k: flat[k] for k in expected}


def test_paper_preset_is_the_design_table() -> None:
    p = RCNMPConfig.paper()
    published_bottle = dict(
        normalize_trajectories="none",
        reward_condition="value",
        latent_dim=16,
        beta=0.01,
        obs_max=5,
        population_size=40,
        encoder_layers=(128, 128, 64, 32, 16),
        decoder_layers=(128, 128, 64, 32),
        latent_sampling="prior",
        prior_variance_max=10.0,
        mutation_knots=20,
        mutation_degree=5,
        mutation_adaptation="schedule",
        crossover_range=(0.05, 0.75),  # [10, 150) of 200
        replay_keep_last=10,
        replay_keep_best=1,
        replay_keep_random=2,
        replay_keep_elite=0,
        train_elite_share=0.0,
        time_features=0,
        decoder_basis=0,
        reward_features=0,
        learning_rate=1e-3,
        crossover_mutation=1.0,
        initial_knots=None,
        initial_noise=None,
    )
    assert _subset(p, **published_bottle) == published_bottle
    assert [p.mutation_scale(g) for g in (0, 10, 100)] == pytest.approx([0.1, 0.08, 0.01])
    v = RCNMPConfig.via_points_paper()
    published_via = dict(
        latent_dim=4,
        beta=1.0,
        population_size=20,
        encoder_layers=(128, 64, 32, 16, 8, 4),
        decoder_layers=(128, 128),
        latent_sampling="posterior",
        posterior_variance_add=14.0,
        mutation_knots=20,
        mutation_degree=3,
        crossover_range=(0.2, 0.8),  # [40, 160) of 200
        replay_keep_last=15,
        replay_keep_random=None,
        normalize_trajectories="none",
        time_features=0,
        decoder_basis=0,
        reward_features=0,
        crossover_mutation=1.0,
    )
    assert _subset(v, **published_via) == published_via
    assert v.mutation_scale(50) == 0.08
    # the improved presets differ from the published ones only in RC-NMP+ fields
    assert RCNMPConfig.via_points().model.latent_dim == 4
    assert (
        RCNMPConfig().population.latents == "elite" == RCNMPConfig.via_points().population.latents
    )
    # rank conditioning where the ablation found it better: the bottle task, not via points
    assert RCNMPConfig().get("reward_condition") == "rank"
    assert RCNMPConfig.via_points().get("reward_condition") == "value"


def test_new_fields_are_validated() -> None:
    for bad in (
        dict(reward_condition="raw"),
        dict(train_elite_share=1.5),
        dict(elite_count=0),
        dict(time_features=1),
        dict(mutation_adaptation="cma"),
        dict(initial_knots=2),
        dict(initial_noise_spread=0.5),
        dict(initial_noise_spread=float("inf")),
        dict(initial_noise_spread=True),
        dict(replay_keep_elite=-1),
        dict(elite_latent_scale=-0.1),
        dict(refine_fraction=1.5),
        dict(refine_search="trust_region"),
        dict(refine_patience=-1),
        dict(refine_start="later"),
        dict(elite_latent_adaptation="cma"),
        dict(normalize_trajectories="median"),
        dict(decoder_basis=1),
        dict(decoder_basis=-2),
        dict(reward_features=1),
        dict(time_features=8, decoder_basis=16),
        dict(crossover_mutation=-0.5),
        dict(mutation_shape="cma"),
        dict(mutation_shape_weight=1.5),
    ):
        with pytest.raises(ValueError):
            RCNMPConfig(**bad)


def test_paper_preset_still_covers_the_paper_iv_a_demonstrations() -> None:
    # tests/test_rcnmp.py's IV.A coverage test, with the published preset
    x = np.linspace(-0.5, 0.5, 200)
    params = [(0.65, -0.456), (0.45, -0.478), (0.35, -0.4102)]
    params += [(-s, -o) for s, o in params]
    demos = np.stack(
        [np.exp(-(x**2) / (2 * s * s)) / (np.sqrt(2 * np.pi) * s) + o for s, o in params]
    )[:, :, None]
    opt = RCNMPOptimizer(demos, seed=0, config=RCNMPConfig.paper(train_steps_first=3000))
    opt.tell(opt.ask(n=6), [0.0] * 6)
    # 100 samples, not 20: with the paper's KL weight, 20 covered 0.76 of the range on an AMD
    # EPYC and at least 0.8 on the machine this test was written on (float sums in another order)
    mid = np.clip(
        opt.sample(100, variance=1.0)[:, 100, 0], demos[:, 100, 0].min(), demos[:, 100, 0].max()
    )
    assert (mid.max() - mid.min()) / np.ptp(demos[:, 100, 0]) >= 0.8


# ---------------------------------------------------------------------------------- options
def test_rank_condition_spreads_the_rewards_evenly() -> None:
    opt = _told(replay_keep_random=None, reward_condition="rank")
    r = opt.buffer.rewards
    cond = opt.normalized_rewards()
    assert cond.max() == 1.0 and cond.min() == 0.0
    assert np.all(np.argsort(cond, kind="stable") == np.argsort(r, kind="stable"))
    np.testing.assert_allclose(np.sort(cond), np.linspace(0, 1, len(r)))  # no ties here
    value = _told(replay_keep_random=None, reward_condition="value").normalized_rewards()
    assert not np.allclose(np.sort(value), np.linspace(0, 1, len(r)))


def test_elite_training_share_raises_the_elite_share_of_batches() -> None:
    shares = {}
    for share in (0.0, 0.8):
        opt = _told(replay_keep_random=None, train_elite_share=share, elite_count=2)
        elite = opt.elite_indices()
        w = opt.training_weights()
        weights = None if w is None else torch.as_tensor(w, dtype=torch.float32)
        trajs = torch.arange(len(opt.buffer), dtype=torch.float32)[:, None, None].expand(-1, T, 1)
        rewards = torch.as_tensor(opt.normalized_rewards(), dtype=torch.float32)
        g = torch.Generator().manual_seed(0)
        b = sample_batch(trajs, rewards, 4000, 2, 3, g, weights=weights)
        picked = b.target_y[:, 0, 0].long().numpy()
        shares[share] = float(np.isin(picked, elite).mean())
        assert len(elite) == 2 and len(opt.buffer) > 6
    assert shares[0.0] < 0.35  # two of more than six entries, drawn uniformly
    assert shares[0.8] == pytest.approx(0.8, abs=0.03)


def test_elite_latents_lie_near_the_elite_posterior_means() -> None:
    opt = _told(generations=2, replay_keep_random=None, elite_latent_scale=0.1)
    elite = opt.elite_indices()
    g = torch.Generator().manual_seed(1)
    z = opt.sample_latents(200, torch.Generator().manual_seed(2)).numpy()
    mu, _ = opt.encode_entries(np.repeat(elite, 50), g)
    means = mu.numpy()
    nearest = np.linalg.norm(z[:, None] - means[None], axis=-1).min(1)
    prior = np.random.default_rng(0).standard_normal(z.shape) * 3.0  # generation 2's prior
    prior_nearest = np.linalg.norm(prior[:, None] - means[None], axis=-1).min(1)
    assert np.median(nearest) < 0.25 * np.median(prior_nearest)


def test_elite_latents_shrink_with_the_mutation_step_size() -> None:
    def latents(opt: RCNMPOptimizer, ratio: float) -> torch.Tensor:  # at sigma = ratio * first
        opt.step_size.sigma = opt.config.mutation.sigma * ratio
        return opt.sample_latents(50, torch.Generator().manual_seed(2))  # the same draws

    settings = dict(generations=2, replay_keep_random=None, mutation_min=1e-9)
    fixed = _told(elite_latent_adaptation="fixed", **settings)
    follows = _told(**settings)  # the default
    assert follows.elite_scale() == pytest.approx(1.0)  # sigma is still its first value
    mu = latents(follows, 1e-6)  # the picked elites' posterior means
    step = latents(follows, 1.0) - mu
    assert step.abs().mean() > 0.05
    torch.testing.assert_close(latents(follows, 0.1) - mu, 0.1 * step, atol=1e-5, rtol=1e-3)
    assert follows.elite_scale() == pytest.approx(0.1)
    torch.testing.assert_close(latents(fixed, 0.1), latents(fixed, 1.0))  # fixed: unchanged
    assert fixed.elite_scale() == 1.0


def _with_elite(trajs: np.ndarray, **cfg) -> RCNMPOptimizer:
    """An optimizer (T=60, d=2) whose buffer holds ``trajs`` with falling rewards, best first."""
    opt = RCNMPOptimizer(np.zeros((60, 2)), seed=0, population_size=8, **TINY, **cfg)
    opt.buffer.add(trajs, -np.arange(len(trajs), dtype=float))
    return opt


def test_elite_shaped_noise_follows_the_elite_and_ignores_units() -> None:
    from rcnmp_opt.rcnmp.operators import knot_projection
    from rcnmp_opt.rcnmp.strategies import elite_knot_covariance

    t = np.linspace(0, 1, 60)
    elite = np.zeros((5, 60, 2))
    elite[:, :, 0] = np.arange(5)[:, None] * np.sin(np.pi * t)  # the elite differ in x only
    elite[:, :, 1] = 0.3
    opt = _with_elite(elite, mutation_shape="elite", mutation_shape_weight=1.0)
    cov = elite_knot_covariance(opt)
    m = opt.config.mutation
    assert cov is not None and np.trace(cov) == pytest.approx(cov.shape[0])  # mean variance 1
    proj = knot_projection(60, m.knots, m.degree)
    noise = opt.noise(4000, 0.1, shape=opt.noise_shape.factor(opt))
    knots = np.einsum("kt,ntd->nkd", proj, noise)  # the knots the noise was drawn with
    assert np.abs(noise[:, :, 1]).max() < 1e-6  # no noise where the elite agree (0.1 elsewhere)
    np.testing.assert_allclose(knots.reshape(4000, -1).var(0), 0.01 * np.diag(cov), atol=2e-3)
    half = _with_elite(elite, mutation_shape="elite")  # the default weight, 0.5
    y = half.noise(4000, 0.1, shape=half.noise_shape.factor(half))[:, :, 1]
    y_knots = np.einsum("kt,nt->nk", proj, y)  # half the independent variance is left there
    np.testing.assert_allclose(y_knots.var(0), 0.5 * 0.01, rtol=0.1)
    # the same elite in millimetres, with units="action_range" on a box 1000 times as wide
    mm = RCNMPOptimizer(np.zeros((60, 2)), bounds=(-1e3, 1e3), units="action_range", **TINY)
    metres = RCNMPOptimizer(np.zeros((60, 2)), bounds=(-1.0, 1.0), units="action_range", **TINY)
    mm.buffer.add(elite * 1000.0, -np.arange(5.0))
    metres.buffer.add(elite, -np.arange(5.0))
    np.testing.assert_allclose(elite_knot_covariance(mm), elite_knot_covariance(metres), atol=1e-9)
    # isotropic (the paper), or an elite that do not differ: independent knots, same draws
    isotropic = _with_elite(elite, mutation_shape="isotropic")
    for other in (isotropic, _with_elite(np.ones((5, 60, 2)), mutation_shape="elite")):
        assert other.noise_shape.factor(other) is None


def test_elite_diagonal_shape_scales_each_knot_without_mixing_them() -> None:
    elite = np.random.default_rng(0).standard_normal((6, 60, 2)).cumsum(1) * 0.1
    opt = _with_elite(elite, mutation_shape="elite_diagonal", mutation_shape_weight=0.7)
    from rcnmp_opt.rcnmp.strategies import elite_knot_covariance

    factor = opt.noise_shape.factor(opt)
    cov = elite_knot_covariance(opt)
    assert factor is not None and cov is not None
    np.testing.assert_allclose(factor, np.diag(np.sqrt(0.3 + 0.7 * np.diag(cov))))
    full = _with_elite(elite, mutation_shape="elite", mutation_shape_weight=0.7)
    a = full.noise_shape.factor(full)
    np.testing.assert_allclose(a @ a.T, 0.3 * np.eye(len(cov)) + 0.7 * cov, atol=1e-10)


def test_learned_shape_takes_the_better_half_s_steps_at_its_rate() -> None:
    from rcnmp_opt.rcnmp.strategies import knot_values

    opt = _with_elite(np.zeros((2, 60, 2)), mutation_shape="learned", mutation_shape_weight=0.5)
    shape = opt.noise_shape
    assert shape.factor(opt) is None  # nothing learned yet: independent knots
    t = np.linspace(0, 1, 60)
    ref = np.full((60, 2), 0.2)
    steps = np.zeros((8, 60, 2))
    steps[:4, :, 0] = np.arange(1, 5)[:, None] * np.sin(np.pi * t)  # the better half: x only
    steps[4:, :, 1] = 5.0  # the worse half moved y: ignored
    shape.learn(opt, ref + steps, ref)
    k = knot_values(opt, steps[:4])  # (4, K*d)
    w = np.log(4.5) - np.log(np.arange(1, 5))
    scatter = (w[:, None] * k).T @ k
    scatter *= len(scatter) / np.trace(scatter)
    np.testing.assert_allclose(shape.cov, 0.5 * np.eye(len(scatter)) + 0.5 * scatter)
    assert np.trace(shape.cov) == pytest.approx(len(scatter))  # the step size keeps its meaning
    a = shape.factor(opt)
    np.testing.assert_allclose(a @ a.T, shape.cov, atol=1e-12)
    shape.learn(opt, ref + steps, ref)  # a second generation: half again of what is left
    np.testing.assert_allclose(shape.cov, 0.25 * np.eye(len(scatter)) + 0.75 * scatter)


def test_elite_gaussian_latents_follow_the_weighted_elite_mean_and_scatter() -> None:
    from rcnmp_opt.rcnmp.strategies import EliteGaussianLatents

    class Fake:  # five elite encodings along one axis, posterior variance 1e-4
        mu = torch.tensor([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0], [4.0, 0.0]])
        logvar = torch.full((5, 2), float(np.log(1e-4)))

        def standard_normal(self, n: int, g: torch.Generator) -> torch.Tensor:
            return torch.randn((n, 2), generator=g)

        def elite_indices(self) -> np.ndarray:
            return np.arange(5)

        def elite_scale(self) -> float:
            return 1.0

        def encode_entries(self, index: np.ndarray, g: torch.Generator):  # type: ignore[no-untyped-def]
            return self.mu[index], self.logvar[index]

    settings = RCNMPConfig(latent_sampling="elite_gaussian").population
    z = EliteGaussianLatents(settings).sample(Fake(), 20000, torch.Generator().manual_seed(0))
    w = np.log(5.5) - np.log(np.arange(1, 6))
    w /= w.sum()
    mean = w @ np.arange(5.0)  # nearer the best (0) than the plain mean 2
    var = w @ (np.arange(5.0) - mean) ** 2 + 1e-4
    assert z.shape == (20000, 2) and mean < 1.5
    assert z[:, 0].mean().item() == pytest.approx(mean, abs=0.03)
    assert z[:, 0].var().item() == pytest.approx(var, rel=0.05)
    assert z[:, 1].std().item() == pytest.approx(0.01, rel=0.05)  # no scatter: the posterior's
    opt = _told(generations=2, latent_sampling="elite_gaussian")  # in a real run, end to end
    assert all(np.isfinite(c.trajectory).all() for c in opt.ask())


def test_one_fifth_rule_narrows_after_failures_and_widens_after_successes() -> None:
    opt = _told(mutation_adaptation="one_fifth", mutation_sigma=0.1, mutation_min=0.001)
    start, rate = opt.step_size.sigma, opt.config.mutation.adaptation_rate
    cands = opt.ask()
    opt.tell(cands, [-1e6] * len(cands))  # nobody beats the elite
    assert opt.step_size.success_rate == 0.0
    narrowed = opt.step_size.sigma
    assert narrowed == pytest.approx(start * np.exp(-rate * 0.2 / 0.8))
    assert opt.current_mutation_scale() == narrowed
    cands = opt.ask()
    opt.tell(cands, [1e6] * len(cands))  # everybody does
    assert opt.step_size.success_rate == 1.0
    assert opt.step_size.sigma == pytest.approx(min(0.1, narrowed * np.exp(rate)))
    schedule = _told(mutation_adaptation="schedule")
    assert schedule.current_mutation_scale() == schedule.config.mutation_scale(1)


def test_refinement_candidates_mutate_the_best_with_their_own_step_size() -> None:
    opt = _told(
        refine_fraction=0.25, refine_search="one_fifth", mutation_sigma=0.1, mutation_min=0.001,
        **HALF_RATE, **FROM_START,
    )  # fmt: skip
    best = opt.buffer.trajectories[opt.buffer.best_index()].copy()
    cands = opt.ask()
    local = [c for c in cands if c.origin == "best+mutation"]
    assert len(local) == 3 and all(c.origin != "best+mutation" for c in cands[:9])
    dev = np.stack([c.trajectory for c in local]) - best
    assert 0.03 < dev.std() < 0.3  # the best plus noise of about sigma 0.1
    assert len({round(float(d.sum()), 9) for d in dev}) == 3  # three different draws
    # Only the local candidates beat the best: the model's rule narrows, the local one widens
    # (capped at sigma), judged on their own candidates.
    rewards = [1e6 if c.origin == "best+mutation" else -1e6 for c in cands]
    opt.step_size.sigma = opt.refinement.step.sigma = 0.05
    opt.tell(cands, rewards)
    assert opt.step_size.success_rate == 0.0 and opt.refinement.step.success_rate == 1.0
    assert (
        opt.step_size.sigma < 0.05 < opt.refinement.step.sigma == pytest.approx(0.05 * np.exp(0.5))
    )
    clone = RCNMPOptimizer(np.zeros((T, 1)), seed=5, **opt.state_dict()["config"])
    clone.load_state_dict(opt.state_dict())
    assert clone.refinement.step.sigma == opt.refinement.step.sigma
    # By default a credited quarter from the start (3 of 12), around the elite's weighted mean;
    # none with refine_fraction=0 or without mutation.
    default = _told()
    assert sum(c.origin == "best+mutation" for c in default.ask()) == 3
    assert type(default.refinement).__name__ == "RecombinationRefinement"
    assert all(c.origin != "best+mutation" for c in _told(refine_fraction=0.0, **FROM_START).ask())
    unmutated = _told(refine_fraction=0.5, mutation=False, **FROM_START)
    assert all(c.origin != "best+mutation" for c in unmutated.ask())


def test_a_refinement_patience_waits_for_generations_without_a_new_best() -> None:
    opt = _told(refine_fraction=0.25, refine_patience=2, **FROM_START)

    def local(cands: list) -> int:
        return sum(c.origin == "best+mutation" for c in cands)

    for stalled in (0, 1):  # no local search before two generations without a new best
        cands = opt.ask()
        assert opt.stalled == stalled and local(cands) == 0
        opt.tell(cands, [-1e6] * len(cands))
    cands = opt.ask()
    assert opt.stalled == 2 and local(cands) == 3
    clone = RCNMPOptimizer(np.zeros((T, 1)), seed=5, **opt.state_dict()["config"])
    clone.load_state_dict(opt.state_dict())
    assert clone.stalled == 2
    opt.tell(cands, [1e6 if c is cands[0] else -1e6 for c in cands])  # a new best
    assert opt.stalled == 0 and local(opt.ask()) == 0


def test_a_refinement_started_by_success_waits_for_a_rollout_that_reports_one() -> None:
    opt = _told(refine_fraction=0.25, refine_start="success", refine_share="fixed")
    cands = opt.ask()
    assert not opt.succeeded and all(c.origin != "best+mutation" for c in cands)
    infos = [{"success": False} for _ in cands]
    opt.tell(cands, [-1.0] * len(cands), infos, failed=[i == 0 for i in range(len(cands))])
    cands = opt.ask()
    assert not opt.succeeded and all(c.origin != "best+mutation" for c in cands)
    infos = [{"success": np.bool_(i == 3)} for i in range(len(cands))]  # numpy bools count
    opt.tell(cands, [-1.0] * len(cands), infos)
    assert opt.succeeded and sum(c.origin == "best+mutation" for c in opt.ask()) == 3
    clone = RCNMPOptimizer(np.zeros((T, 1)), seed=5, **opt.state_dict()["config"])
    clone.load_state_dict(opt.state_dict())
    assert clone.succeeded


def test_recombination_refinement_mutates_the_rank_weighted_mean_of_the_elite() -> None:
    from rcnmp_opt.rcnmp.strategies import rank_weights

    cfg = dict(refine_fraction=0.5, refine_search="recombine", mutation_sigma=0.1, **FROM_START)
    opt = _told(generations=2, elite_count=4, **cfg)
    elite = opt.elite_indices()
    assert len(elite) == 4
    w = rank_weights(4)
    assert w[0] > w[1] > w[2] > w[3] > 0 and w.sum() == pytest.approx(1.0)
    mean = np.tensordot(w, opt.buffer.trajectories[elite], axes=1)
    best = opt.buffer.trajectories[elite[0]]
    assert np.abs(mean - best).max() > 0.01  # the mean is not the best
    # With the noise switched off the candidates are the mean itself ...
    opt.refinement.step.sigma = 0.0
    local = [c.trajectory for c in opt.ask() if c.origin == "best+mutation"]
    assert len(local) == 6 and all(np.allclose(x, mean, atol=1e-12) for x in local)
    # ... and with it on, the mean plus draws of about the step size.
    opt = _told(generations=2, elite_count=4, **cfg)
    cands = opt.ask()
    dev = np.stack([c.trajectory for c in cands if c.origin == "best+mutation"]) - mean
    assert 0.03 < dev.std() < 0.3 and len({round(float(d.sum()), 9) for d in dev}) == 6
    # Its step size follows its own candidates' successes against the best so far.
    opt.tell(cands, [1e6 if c.origin == "best+mutation" else -1e6 for c in cands])
    assert opt.refinement.step.success_rate == 1.0 and opt.step_size.success_rate == 0.0
    clone = RCNMPOptimizer(np.zeros((T, 1)), seed=5, **opt.state_dict()["config"])
    clone.load_state_dict(opt.state_dict())
    assert clone.refinement.step.sigma == opt.refinement.step.sigma
    with pytest.raises(ValueError, match="refine_search"):
        RCNMPOptimizer(np.zeros((T, 1)), refine_search="recombined")


def test_cma_refinement_searches_offsets_around_the_best_and_restarts_at_the_models() -> None:
    from rcnmp_opt.core.basis import RBFBasis
    from rcnmp_opt.rcnmp.refine import CMA_BASIS

    opt = _told(refine_fraction=0.5, refine_search="cma", mutation_sigma=0.1, **FROM_START)
    best = opt.buffer.trajectories[opt.buffer.best_index()].copy()
    cands = opt.ask()
    local = [c for c in cands if c.origin == "best+mutation"]
    assert len(local) == 6 and opt.refinement.restarts == 1
    # Each is the best plus a radial-basis offset (the CMA-ES's space), of about sigma 0.1.
    basis = RBFBasis(T, CMA_BASIS)
    for c in local:
        offset = c.trajectory - best
        fit = basis.offsets(basis.fit(c.trajectory, best), 1)
        assert np.allclose(fit, offset, atol=1e-9) and 0.01 < np.abs(offset).max() < 1.0
    # The local search's own improvement moves it on without a restart ...
    rewards = [1e6 if c is local[0] else -1e6 for c in cands]
    opt.tell(cands, rewards)
    assert opt.refinement.known == 1e6
    cands = opt.ask()
    assert opt.refinement.restarts == 1
    # ... and a better trajectory of the model's restarts it there, its step size kept.
    model = next(c for c in cands if c.origin != "best+mutation")
    opt.tell(cands, [2e6 if c is model else -1e6 for c in cands])
    sigma = opt.refinement.sigma
    cands = opt.ask()
    assert opt.refinement.restarts == 2 and opt.refinement.sigma == pytest.approx(sigma)
    restart = np.stack([c.trajectory for c in cands if c.origin == "best+mutation"])
    assert np.abs(restart - model.trajectory).max() < np.abs(restart - local[0].trajectory).max()
    # A checkpoint with the local candidates pending continues exactly.
    clone = RCNMPOptimizer(np.zeros((T, 1)), seed=5, **opt.state_dict()["config"])
    clone.load_state_dict(opt.state_dict())
    assert clone.refinement.asked == opt.refinement.asked
    rewards = [-float(np.abs(c.trajectory).mean()) for c in cands]
    opt.tell(cands, rewards)
    clone.tell([c.id for c in cands], rewards)
    for a, b in zip(opt.ask(), clone.ask(), strict=True):
        assert a.origin == b.origin and np.array_equal(a.trajectory, b.trajectory)


def test_cma_refinement_works_in_units_so_a_rescaled_task_gets_the_same_steps() -> None:
    rng = np.random.default_rng(3)
    target = rng.normal(size=(T, 2))

    def run(scale: float) -> np.ndarray:
        opt = RCNMPOptimizer(
            np.zeros((T, 2)), seed=1, bounds=(-3 * scale, 3 * scale), units="action_range",
            population_size=8, train_steps=5, train_steps_first=5, refine_fraction=0.5,
            refine_search="cma", **FROM_START, **TINY,
        )  # fmt: skip
        for _ in range(3):
            cands = opt.ask()
            opt.tell(cands, [-float(((c.trajectory / scale - target) ** 2).sum()) for c in cands])
        return np.stack([c.trajectory for c in opt.ask() if c.origin == "best+mutation"]) / scale

    assert np.allclose(run(1.0), run(1000.0), atol=1e-6)


def test_elite_archive_keeps_the_best_entries_the_paper_buffer_forgets() -> None:
    rng = np.random.default_rng(0)
    plain = ReplayBuffer(3, 1, keep_last=2, keep_best=1, keep_random=1)
    archive = ReplayBuffer(3, 1, keep_last=2, keep_best=1, keep_random=1, keep_top=3)
    for g in range(6):
        rewards = np.array([10.0 - g, -50.0, -60.0]) if g < 3 else np.full(3, -100.0 - g)
        for buf in (plain, archive):
            buf.add_generation(np.zeros((3, 3, 1)), rewards, np.random.default_rng(g))
    top3 = [10.0, 9.0, 8.0]
    assert sorted(archive.rewards, reverse=True)[:3] == top3
    assert sorted(plain.rewards, reverse=True)[:3] != top3  # only the best survives there
    del rng


def test_time_features_feed_gaussian_bumps_of_time() -> None:
    model = RCNMP(dim=1, latent_dim=2, encoder_layers=(8,), decoder_layers=(8,), time_features=5)
    feats = model._time(torch.tensor([[0.0], [0.5], [1.0]]))
    assert feats.shape == (3, 6)
    np.testing.assert_allclose(feats[:, 0], [0.0, 0.5, 1.0])
    assert int(feats[1, 1:].argmax()) == 2 and float(feats[1, 3]) == pytest.approx(1.0)
    assert model.decoder[0][0].in_features == 2 + 1 + 6  # z, r and the time features
    with pytest.raises(ValueError, match="time_features"):
        RCNMP(dim=1, latent_dim=2, encoder_layers=(8,), decoder_layers=(8,), time_features=1)


def test_smooth_initial_exploration_uses_its_own_knots() -> None:
    rough = RCNMPOptimizer(np.zeros((100, 1)), seed=0, initial_knots=None, mutation_knots=20)
    smooth = RCNMPOptimizer(np.zeros((100, 1)), seed=0, initial_knots=6, mutation_knots=20)

    def roughness(opt: RCNMPOptimizer) -> float:
        x = np.stack([c.trajectory for c in opt.ask()[1:]])
        return float(np.mean(np.diff(x, n=2, axis=1) ** 2) / np.mean(x**2))

    assert roughness(smooth) < 0.2 * roughness(rough)


def test_initial_noise_spread_gives_each_variant_its_own_scale() -> None:
    def first_population(**settings: object) -> tuple[np.ndarray, np.ndarray]:
        """The noise scales the first population's variants were drawn at, and how far each
        variant moved from the initial trajectory (its mean absolute deviation)."""
        opt = RCNMPOptimizer(np.zeros((100, 2)), seed=0, population_size=41, **settings)
        seen: list[np.ndarray] = []
        noise = opt.noise

        def spy(n: int, sigma: Any, *args: Any, **kwargs: Any) -> np.ndarray:
            seen.append(np.broadcast_to(sigma, (n,)))
            return noise(n, sigma, *args, **kwargs)

        opt.noise = spy  # type: ignore[method-assign]
        cands = opt.ask()
        assert [c.origin for c in cands] == ["init"] + ["init+mutation"] * 40
        (sigma,) = seen
        return sigma, np.array([np.abs(c.trajectory).mean() for c in cands[1:]])

    sigma, _ = first_population(initial_noise=0.2)
    np.testing.assert_allclose(sigma, 0.2)  # one scale: as before
    sigma, moves = first_population(initial_noise=0.2, initial_noise_spread=4.0)
    np.testing.assert_allclose(np.sort(sigma), 0.2 * 4.0 ** np.linspace(-1, 1, 40))
    assert not np.all(np.diff(sigma) > 0)  # in random order, not smallest first
    # the scales reach the candidates: a variant moves in proportion to its scale
    assert np.corrcoef(np.log(sigma), np.log(moves))[0, 1] > 0.8


def test_absolute_noise_in_a_box_of_another_scale_warns() -> None:
    import warnings

    def warned(**settings: object) -> list[str]:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            RCNMPOptimizer(np.zeros((50, 2)), seed=0, **settings)
        return [str(w.message) for w in caught if issubclass(w.category, UserWarning)]

    absolute = {"mutation_box_min": None}
    (millimetres,) = warned(bounds=(-500.0, 500.0), **absolute)
    assert "0.0001 of the action box's extent" in millimetres
    assert "units='action_range'" in millimetres
    (one_wide_dim,) = warned(bounds=([-500.0, -0.5], [500.0, 0.5]), **absolute)  # one is enough
    assert "0.0001 to 0.1" in one_wide_dim
    assert warned(bounds=(-500.0, 500.0)) == []  # the default floor: 2 % of the box
    (narrow,) = warned(bounds=([-0.02, -1.0], [0.02, 1.0]))  # noise larger than half the box
    assert "0.05 to 2.5" in narrow and "nothing lowers them" in narrow
    assert warned() == []  # unbounded: nothing to compare with
    assert warned(bounds=(-np.pi, np.pi)) == []  # radians in a full turn
    assert warned(bounds=(-500.0, 500.0), units="action_range") == []  # fractions of the box
    assert warned(bounds=(-500.0, 500.0), mutation_sigma=5.0, initial_noise=7.5) == []


def test_drift_candidates_carry_the_best_on_along_its_last_move() -> None:
    opt = _told(generations=1, drift_candidates=3)
    assert opt.drift_from is None  # one generation told: the best has not moved yet
    assert all(c.origin != "best+drift" for c in opt.ask())
    opt = _told(generations=3, drift_candidates=3)
    assert opt.drift_from is not None
    best = opt.buffer.trajectories[opt.buffer.best_index()].copy()
    move = best - opt.drift_from
    assert np.abs(move).max() > 0
    opt.drift_step = 2.0
    cands = opt.ask()
    drift = [c for c in cands if c.origin == "best+drift"]
    assert len(drift) == 3 and len(cands) == 12 and cands[-3:] == drift
    for c, k in zip(drift, [1.0, 2.0, 4.0], strict=True):  # factors of 2 centred on the step
        np.testing.assert_allclose(c.trajectory, best + k * move)
    # The multiplier doubles when a drift candidate beats the best, halves when none does, and
    # the drift's rewards move neither the model's step size nor its success share.
    model_step = opt.step_size.sigma
    rewards = [1e6 if c.origin == "best+drift" else -1e6 for c in cands]
    opt.tell(cands, rewards)
    assert opt.drift_step == 4.0 and opt.step_size.success_rate == 0.0
    assert opt.step_size.sigma < model_step
    np.testing.assert_array_equal(opt.drift_from, best)  # the move it made is the next move
    clone = RCNMPOptimizer(np.zeros((T, 1)), seed=5, **opt.state_dict()["config"])
    clone.load_state_dict(opt.state_dict())
    assert clone.drift_step == 4.0
    np.testing.assert_array_equal(clone.drift_from, opt.drift_from)
    cands = opt.ask()
    opt.tell(cands, [-1e6] * len(cands))
    assert opt.drift_step == 2.0
    # Kept in the action box; refused when negative or not an integer.
    boxed = _told(generations=3, drift_candidates=2, bounds=(-0.5, 0.5))
    boxed.drift_from = boxed.buffer.trajectories[boxed.buffer.best_index()] - 0.3
    far = [c.trajectory for c in boxed.ask() if c.origin == "best+drift"]
    assert len(far) == 2 and np.all(np.abs(np.stack(far)) <= 0.5)
    assert np.isclose(np.stack(far), 0.5).mean() > 0.5  # a move of 0.3, carried on 0.7 and 1.4x
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="drift_candidates"):
            RCNMPConfig(drift_candidates=bad)


def test_momentum_shifts_samples_along_the_best_s_last_move_by_a_two_point_step() -> None:
    opt = _told(generations=3, momentum_share=0.5)
    assert opt.drift_from is not None
    best = opt.buffer.trajectories[opt.buffer.best_index()].copy()
    move = best - opt.drift_from
    state = opt.state_dict()

    def asked(step: float) -> list[Any]:
        clone = RCNMPOptimizer(np.zeros((T, 1)), seed=5, **state["config"])
        clone.load_state_dict(state)
        clone.momentum_step = step
        return clone.ask()

    shifted, still = asked(2.0), asked(0.0)  # the same draws, shifted by 2 moves and by none
    assert [c.origin for c in shifted[:4]] == ["shifted+mutation"] * 3 + ["sample+mutation"]
    for a, b in zip(shifted, still, strict=True):
        k = 2.0 if a.origin.startswith("shifted") else 0.0
        np.testing.assert_allclose(a.trajectory - b.trajectory, k * move, atol=1e-12)
    # Doubled when the best shifted sample beats the best unshifted one, halved when not.
    before = opt.momentum_step
    cands = opt.ask()
    opt.tell(cands, [1.0 if c.origin.startswith("shifted") else 0.0 for c in cands])
    assert opt.momentum_step == 2.0 * before
    cands = opt.ask()
    opt.tell(cands, [0.0 if c.origin.startswith("shifted") else 1.0 for c in cands])
    assert opt.momentum_step == before == opt.state_dict()["algo"]["momentum_step"]
    with pytest.raises(ValueError, match="momentum_share"):
        RCNMPConfig(momentum_share=1.5)


def test_new_state_round_trips_exactly() -> None:
    opt = _told(generations=3, mutation_adaptation="one_fifth", mutation_shape="learned")
    state = opt.state_dict()
    clone = RCNMPOptimizer(np.zeros((T, 1)), seed=5, **state["config"])
    clone.load_state_dict(state)
    assert (
        clone.step_size.sigma == opt.step_size.sigma
        and clone.step_size.success_rate == opt.step_size.success_rate
    )
    assert opt.noise_shape.cov is not None  # learned from generations 1 and 2
    np.testing.assert_array_equal(clone.noise_shape.cov, opt.noise_shape.cov)
    a, b = opt.ask(), clone.ask()
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.trajectory, y.trajectory)


# ---------------------------------------------------------------------------------- diagnostic
def test_fidelity_on_a_single_trajectory_is_within_a_few_centimetres() -> None:
    t = np.linspace(0, 1, 50)
    path = np.stack([0.5 + 0.1 * np.sin(2 * np.pi * t), -0.4 + 0.8 * t], axis=1)  # metres
    opt = RCNMPOptimizer(path, seed=0, train_steps_first=600, **TINY)
    cands = opt.ask(n=1)
    opt.tell(cands, [-1.0])
    before = opt.torch_rng.get_state()
    report = conditional_fidelity(opt, n_samples=10, quantiles=(0.5, 1.0))
    assert torch.equal(opt.torch_rng.get_state(), before)  # measuring changes no random stream
    assert json.loads(json.dumps(report)) == report  # plain JSON-able dicts
    assert [r["quantile"] for r in report] == [0.5, 1.0]
    for r in report:
        assert r["n_band"] == 1 and r["condition"] == 1.0
        assert r["distance"] < 0.03 and r["max_distance"] < 0.08  # within a few cm
        assert 0.0 <= r["spread"] < 0.03


def test_fidelity_misuse_raises() -> None:
    opt = RCNMPOptimizer(np.zeros((T, 1)), seed=0, **TINY)
    with pytest.raises(RuntimeError, match="trained"):
        conditional_fidelity(opt)
    opt = _told()
    with pytest.raises(ValueError, match="quantiles"):
        conditional_fidelity(opt, quantiles=(1.5,))
    with pytest.raises(ValueError, match="n_samples"):
        conditional_fidelity(opt, n_samples=0)


# ------------------------------------------------------------ basis decoder, reward features
def test_basis_decoder_is_bumps_of_time_times_weights_of_z_and_r() -> None:
    model = RCNMP(dim=2, latent_dim=3, encoder_layers=(8,), decoder_layers=(8,), decoder_basis=6)
    assert model.decoder[0][0].in_features == 3 + 1  # z and r: no time input
    t = torch.linspace(0, 1, 40)
    phi = model.basis(t)
    assert phi.shape == (40, 6)
    torch.testing.assert_close(phi.sum(-1), torch.ones(40))
    assert int(phi[0].argmax()) == 0 and int(phi[-1].argmax()) == 5
    z, r = torch.randn(4, 3), torch.rand(4, 1)
    mean, std = model.decode(z, t, r)
    w = model.decoder(torch.cat([z, r], dim=-1)).view(4, 4, 6)  # (B, mean + raw std, K)
    torch.testing.assert_close(mean, torch.einsum("nk,bck->bnc", phi, w[:, :2]))
    assert bool((std > 0).all())
    # a per-time latent equal at every time point decodes as the per-sample one (crossover)
    same, _ = model.decode(z[:, None, :].expand(-1, 40, -1), t, r)
    torch.testing.assert_close(same, mean)
    # and a switch of latent at a time point switches the weights there
    z_time = torch.cat([z[:1, None].expand(-1, 20, -1), z[1:2, None].expand(-1, 20, -1)], 1)
    mixed, _ = model.decode(z_time, t, r[:1])
    a, _ = model.decode(z[:1], t, r[:1])
    b, _ = model.decode(z[1:2], t, r[:1])
    torch.testing.assert_close(mixed[:, :20], a[:, :20])
    torch.testing.assert_close(mixed[:, 20:], b[:, 20:])
    for bad in (dict(decoder_basis=1), dict(reward_features=1), dict(time_features=4)):
        with pytest.raises(ValueError):
            RCNMP(
                dim=1,
                latent_dim=2,
                encoder_layers=(8,),
                decoder_layers=(8,),
                **bad | {"decoder_basis": bad.get("decoder_basis", 6)},
            )


def test_reward_features_feed_gaussian_bumps_of_the_condition() -> None:
    model = RCNMP(dim=1, latent_dim=2, encoder_layers=(8,), decoder_layers=(8,), reward_features=5)
    feats = model._reward(torch.tensor([[0.0], [0.5], [1.0]]))
    assert feats.shape == (3, 6) and int(feats[2, 1:].argmax()) == 4
    assert model.decoder[0][0].in_features == 2 + 6 + 1  # z, r and its bumps, t


def _reconstruction_error(**cfg) -> float:
    """Mean distance between twelve distinct smooth trajectories and what a model trained on
    them for 600 steps decodes for each at its own reward condition and posterior mean."""
    rng = np.random.default_rng(3)
    t = np.linspace(0, 1, 60)
    trajs = np.stack(
        [np.sin(2 * np.pi * (f * t + p))[:, None] * a for f, p, a in rng.uniform(0.3, 1.5, (12, 3))]
    )
    opt = RCNMPOptimizer(trajs, seed=0, train_steps_first=600, **cfg)
    cands = opt.ask(n=12)
    opt.tell(cands, list(np.arange(12.0)))  # twelve distinct rewards
    mu, _ = opt.encode_entries(np.arange(12), torch.Generator().manual_seed(0))
    conds = opt.normalized_rewards()
    rec = np.stack([opt.decode(mu[i : i + 1], float(conds[i]))[0] for i in range(12)])
    return float(np.abs(rec - opt.buffer.trajectories).mean())


def test_basis_decoder_and_reward_features_reproduce_the_buffer_far_better() -> None:
    paper_net = dict(decoder_basis=0, reward_features=0, learning_rate=1e-3, beta=0.01)
    improved, plain = _reconstruction_error(), _reconstruction_error(**paper_net)
    assert improved < 0.4 * plain, (improved, plain)
    only_basis = _reconstruction_error(reward_features=0)
    assert improved < 0.6 * only_basis, (improved, only_basis)  # the reward bumps matter too


def test_crossover_mutation_scales_only_the_childrens_noise() -> None:
    # identical up to the second ask: the first population has no children
    proposals = {}
    for scale in (0.0, 0.5, 1.0):
        opt = _told(
            generations=1, crossover_fraction=0.5, crossover_mutation=scale, refine_fraction=0.0
        )  # the model's candidates only
        proposals[scale] = np.stack([c.trajectory for c in opt.ask()])
    n_cross = 6  # half of the 12, an even number
    samples = {k: v[:-n_cross] for k, v in proposals.items()}
    children = {k: v[-n_cross:] for k, v in proposals.items()}
    np.testing.assert_array_equal(samples[0.0], samples[1.0])  # the samples keep their noise
    assert np.abs(children[1.0] - children[0.0]).max() > 1e-3
    # the same normal draws scaled: the half-noise children lie halfway
    np.testing.assert_allclose(children[0.5], 0.5 * (children[0.0] + children[1.0]), atol=1e-12)


def test_original_training_budget_presets_train_the_notebooks_samples_per_generation() -> None:
    # The authors' notebooks: single-sample Adam steps at 1e-4, 200k a generation on the bottle
    # task and 100k on via points, 50k from generation 5 on.
    facts = {"paper": (200_000, 50_000), "via_points_paper": (100_000, 50_000)}
    for name, (early, late) in facts.items():
        make = getattr(RCNMPConfig, name)
        literal, batched, fast = make(training="literal"), make(training="original"), make()
        for g in range(12):
            want = early if g < 5 else late
            assert literal.training.samples_after(g) == want
            assert abs(batched.training.samples_after(g) - want) < batched.training.batch_size
        assert literal.training.batch_size == 1 and literal.training.learning_rate == 1e-4
        assert batched.training.learning_rate == pytest.approx(1e-4 * 32**0.5)
        # only the training differs from the package's fast preset
        diff = {k for k, v in batched.flat().items() if fast.flat()[k] != v}
        assert diff <= {"batch_size", "learning_rate", "train_steps_first", "train_steps",
                        "train_steps_late", "train_late_generation"}  # fmt: skip
    with pytest.raises(ValueError, match="training must be one of"):
        RCNMPConfig.paper(training="slow")


def test_the_late_training_budget_applies_from_its_generation() -> None:
    opt = _told(train_steps_first=7, train_steps=5, train_steps_late=2, train_late_generation=3,
                generations=5)  # fmt: skip
    assert opt.trained_steps == 7 + 5 + 5 + 2 + 2


def test_training_stops_early_once_the_window_loss_stops_falling() -> None:
    window = RCNMPConfig().training.stop_window
    base = dict(train_steps_first=30, train_steps=200, generations=3)
    eager = _told(train_stop_tolerance=1e9, **base)  # no window falls by that much
    assert eager.last_train_steps == 2 * window  # the first comparison stops it
    assert eager.trained_steps == 30 + 2 * 2 * window  # the first training is never cut
    short = _told(train_stop_tolerance=1e9, train_stop_window=7, **base)
    assert short.last_train_steps == 14  # windows of 7: the first comparison at step 14
    assert _told(train_stop_tolerance=None, **base).trained_steps == 30 + 2 * 200
    with pytest.raises(ValueError, match="train_stop_tolerance"):
        RCNMPConfig(train_stop_tolerance=-0.1)


def test_an_absolute_stop_tolerance_ignores_the_losss_offset_a_relative_one_does_not() -> None:
    from rcnmp_opt.rcnmp.optimizer import window_stalled

    # Two windows 0.05 apart: at a loss of 2 that is 2.5 % (stalled at 5 %), near 0 it is 50 %.
    for offset in (0.0, -1.9, -4.0):
        assert window_stalled(2.0 + offset, 1.95 + offset, 0.1, "absolute")
        assert not window_stalled(2.0 + offset, 1.8 + offset, 0.1, "absolute")
    assert window_stalled(2.0, 1.95, 0.05, "relative")
    assert not window_stalled(0.1, 0.05, 0.05, "relative")  # the same fall, 1.9 nats lower
    base = dict(train_steps_first=30, train_steps=200, generations=3)
    eager = _told(train_stop_tolerance=1e9, train_stop_measure="absolute", **base)
    assert eager.last_train_steps == 2 * RCNMPConfig().training.stop_window
    with pytest.raises(ValueError, match="train_stop_measure"):
        RCNMPConfig(train_stop_measure="share")


def test_the_one_fifth_rule_grows_past_sigma_up_to_mutation_max() -> None:
    opt = _told(mutation_sigma=0.1, mutation_min=0.001, mutation_max=0.4, **HALF_RATE)
    for level, expected in enumerate((0.1 * np.exp(0.5), 0.1 * np.exp(1.0), 0.4), start=1):
        cands = opt.ask()
        opt.tell(cands, [1e6 * level + k for k in range(len(cands))])  # all beat the elite
        assert opt.step_size.sigma == pytest.approx(expected)
    capped = _told(mutation_sigma=0.1, mutation_min=0.001)  # None: never above sigma
    cands = capped.ask()
    capped.tell(cands, [1e6] * len(cands))
    assert capped.step_size.sigma == 0.1
    with pytest.raises(ValueError, match="mutation_max must be at least mutation_sigma"):
        RCNMPConfig(mutation_sigma=0.2, mutation_max=0.1)


def test_the_one_fifth_rules_target_sets_where_the_noise_holds() -> None:
    from rcnmp_opt.rcnmp.strategies import OneFifthRule

    settings = RCNMPConfig(mutation_success_target=0.1, mutation_adaptation_rate=2.0).mutation
    rule = OneFifthRule(settings)
    first = rule.sigma
    rule.adapt(np.array([1.0] + [0.0] * 9), threshold=0.5)  # 1 of 10 succeeds: the target
    assert rule.sigma == pytest.approx(first)
    rule.adapt(np.zeros(10), threshold=0.5)  # none: shrinks by exp(-2 * 0.1 / 0.9)
    assert rule.sigma == pytest.approx(first * np.exp(-2 * 0.1 / 0.9))
    default = OneFifthRule(RCNMPConfig().mutation)
    default.adapt(np.zeros(10), threshold=0.5)  # the 1/5 target: exp(-2 * 0.2 / 0.8)
    assert default.sigma == pytest.approx(RCNMPConfig().mutation.sigma * np.exp(-0.5))
    for bad in (0, 1, 1.5):
        with pytest.raises(ValueError, match="mutation_success_target must be in"):
            RCNMPConfig(mutation_success_target=bad)


class _Scaled:
    """The bottle task with its action in other units: trajectories ``factor`` times larger (a
    task in millimetres instead of metres), handed back to the task divided by ``factor``."""

    def __init__(self, factor: float) -> None:
        import gymnasium as gym

        import rcnmp_opt  # noqa: F401  (registers the environments)

        self.factor = factor
        self.env = gym.make("rcnmp/BottlePassing2D-v0")
        space = self.env.action_space
        self.low, self.high = space.low * factor, space.high * factor
        _, info = self.env.reset(seed=0)
        self.initial = info["initial_trajectory"] * factor

    def reward(self, trajectory: np.ndarray) -> float:
        self.env.reset(seed=0)
        return float(self.env.step(trajectory / self.factor)[1])


def _scaled_run(factor: float, generations: int, **settings) -> tuple[list, list]:
    task = _Scaled(factor)
    opt = RCNMPOptimizer(
        task.initial,
        seed=3,
        bounds=(task.low, task.high),
        population_size=10,
        train_steps=10,
        train_steps_first=10,
        **TINY,
        **settings,
    )
    trajectories, rewards = [], []
    for _ in range(generations):
        cands = opt.ask()
        told = [task.reward(c.trajectory) for c in cands]
        opt.tell(cands, told)
        trajectories.append(np.stack([c.trajectory for c in cands]) / factor)
        rewards.append(told)
    return trajectories, rewards


def test_action_range_units_optimize_the_same_in_any_unit_system() -> None:
    """The same task in two unit systems (x8, exact in binary floating point, and x1000, metres
    to millimetres) gives the same optimization in normalized terms with units="action_range";
    with trajectory units the noise is 8 times too small in the scaled task, and it differs."""
    base, base_rewards = _scaled_run(1.0, 3, units="action_range")
    eight, eight_rewards = _scaled_run(8.0, 3, units="action_range")
    for a, b in zip(base, eight, strict=True):
        np.testing.assert_array_equal(a, b)
    assert base_rewards == eight_rewards
    milli, _ = _scaled_run(1000.0, 1, units="action_range")
    np.testing.assert_allclose(milli[0], base[0], rtol=0, atol=1e-12)
    absolute, _ = _scaled_run(8.0, 1, units="trajectory")
    assert not np.allclose(absolute[0], _scaled_run(1.0, 1, units="trajectory")[0][0])


def test_box_floors_raise_the_noise_of_a_wide_dimension_and_only_there() -> None:
    """mutation_box_min and initial_noise_box_min raise a bounded dimension's scales until the
    noise is that share of its box; a narrow or unbounded dimension keeps the given noise."""
    low, high = np.array([-np.pi, -np.inf]), np.array([np.pi, np.inf])
    opt = RCNMPOptimizer(
        np.zeros((50, 2)),
        seed=0,
        bounds=(low, high),
        population_size=200,
        mutation_box_min=0.02,
        initial_noise_box_min=0.05,
    )
    np.testing.assert_allclose(opt.unit * 0.1, [0.02 * 2 * np.pi, 0.1])  # mutation_sigma 0.1
    np.testing.assert_allclose(opt.initial_unit * 0.15, [0.05 * 2 * np.pi, 0.15])  # initial 0.15
    moves = np.stack([c.trajectory for c in opt.ask()[1:]])  # the first population's variants
    ratio = moves[..., 0].std() / moves[..., 1].std()
    assert ratio == pytest.approx(0.05 * 2 * np.pi / 0.15, rel=0.1)
    narrow = RCNMPOptimizer(np.zeros((50, 2)), seed=0, bounds=(-1.0, 1.0), mutation_box_min=0.02)
    np.testing.assert_array_equal(narrow.unit, [1.0, 1.0])  # 0.1 is more than 2 % of 2 already
    for bad in ("x", -0.1):
        with pytest.raises(ValueError, match="mutation_box_min"):
            RCNMPConfig(mutation_box_min=bad)


def test_box_floors_that_act_optimize_the_same_in_any_unit_system() -> None:
    """Where the floors set the noise (here in both unit systems), the task in units 8 times
    larger gives the same optimization in normalized terms, as the range units do."""
    floors = {"mutation_box_min": 0.2, "initial_noise_box_min": 0.3}
    base, base_rewards = _scaled_run(1.0, 3, **floors)
    eight, eight_rewards = _scaled_run(8.0, 3, **floors)
    for a, b in zip(base, eight, strict=True):
        np.testing.assert_array_equal(a, b)
    assert base_rewards == eight_rewards
    assert not np.allclose(base[0], _scaled_run(1.0, 1)[0][0])  # the floors acted


def test_a_mutation_degree_the_first_knots_cannot_carry_names_the_fix() -> None:
    with pytest.raises(
        ValueError, match=r"\[1, 3\], got 4 \(raise initial_knots, or set it to None"
    ):
        RCNMPConfig(mutation_knots=8, mutation_degree=4)
    assert (
        RCNMPConfig(mutation_knots=8, mutation_degree=4, initial_knots=None).get("initial_knots")
        is None
    )
    assert (
        RCNMPConfig(mutation_knots=8, mutation_degree=4, initial_knots=6).get("mutation_degree")
        == 4
    )


def test_the_path_length_rule_grows_on_selected_draws_that_agree_and_shrinks_when_they_cancel():
    from rcnmp_opt.rcnmp.strategies import PathLength

    settings = RCNMPConfig(
        mutation_adaptation="path_length", mutation_sigma=0.1, mutation_max=10.0, mutation_min=1e-6
    ).mutation
    rng = np.random.default_rng(0)
    n, knots, dim = 20, 5, 2
    rewards = np.arange(n, dtype=float)[::-1]  # the first half is the selected half
    agree, cancel, random = (PathLength(settings) for _ in range(3))
    for g in range(30):
        d = rng.standard_normal((n, knots, dim))
        same = d.copy()
        same[: n // 2] += 1.5  # the selected draws share a direction, generation after generation
        agree.adapt(rewards, 0.0, same)
        flip = d.copy()
        flip[: n // 2] = 0.5 if g % 2 else -0.5  # what one generation selects, the next undoes
        cancel.adapt(rewards, 0.0, flip)
        random.adapt(rng.permutation(rewards), 0.0, d)  # selection blind to the draws
    assert agree.sigma > 20 * 0.1
    assert cancel.sigma < 0.5 * 0.1
    assert 0.03 < random.sigma < 0.3  # a random walk: the step drifts little either way
    assert agree.success_rate == pytest.approx(19 / 20)  # rewards above 0, logged
    capped = PathLength(RCNMPConfig(mutation_adaptation="path_length").mutation)
    for _ in range(5):
        capped.adapt(rewards, 0.0, np.ones((n, knots, dim)))
    assert capped.sigma == RCNMPConfig().mutation.sigma  # mutation_max None: it never grows
    before = capped.path.copy()
    capped.adapt(rewards, 0.0, None)  # no draws (told after a restore): nothing moves
    np.testing.assert_array_equal(capped.path, before)


def test_the_path_length_rule_in_the_optimizer_uses_the_knot_draws_of_its_candidates() -> None:
    opt = _told(generations=2, mutation_adaptation="path_length", mutation_max=0.4)
    assert opt.step_size.path is not None and opt.step_size.path.shape == (5,)  # 5 knots, d=1
    cands = opt.ask()
    held = dict(opt._knot_draws)
    model = [c.id for c in cands if c.origin != "best+mutation"]  # not the local search's
    assert sorted(held) == model and len(model) < len(cands)  # every model candidate's draws kept
    assert all(d.shape == (5, 1) for d in held.values())
    from rcnmp_opt.rcnmp.operators import smooth_noise

    with pytest.raises(ValueError, match="draws must have shape"):
        smooth_noise(
            np.random.default_rng(0), 2, T, 1, 1.0, n_knots=5, degree=3, draws=np.zeros((1, 5, 1))
        )
    sigma = opt.step_size.sigma
    opt.tell(cands, [float(-i) for i in range(len(cands))])
    assert opt._knot_draws == {} and opt.step_size.sigma != sigma
    state = opt.state_dict()
    clone = RCNMPOptimizer(np.zeros((T, 1)), seed=5, **state["config"])
    clone.load_state_dict(state)
    np.testing.assert_array_equal(clone.step_size.path, opt.step_size.path)
    assert clone.step_size.sigma == opt.step_size.sigma
    # The default rule keeps no draws, and drawing them outside changes no noise: same stream.
    assert _told().__dict__["_knot_draws"] is None
    rng_a, rng_b = np.random.default_rng(3), np.random.default_rng(3)
    a = smooth_noise(rng_a, 4, T, 2, 0.1, n_knots=5, degree=3)
    b = smooth_noise(
        rng_b, 4, T, 2, 0.1, n_knots=5, degree=3, draws=rng_b.standard_normal((4, 5, 2))
    )
    np.testing.assert_array_equal(a, b)


def test_the_credited_local_search_share_follows_where_the_generations_best_comes_from() -> None:
    from rcnmp_opt.rcnmp.optimizer import REFINE_ORIGIN

    opt = _told(refine_fraction=0.25, refine_share="credit", refine_start="now")
    assert opt.refine_share == 0.25
    cands = opt.ask()
    local = [c for c in cands if c.origin == REFINE_ORIGIN]
    assert len(local) == 3  # 25 % of 12
    # The model's candidates make the generation's best: the share shrinks by exp(-0.25).
    opt.tell(cands, [0.0 if c.origin == REFINE_ORIGIN else 1.0 for c in cands])
    assert opt.refine_share == pytest.approx(0.25 * np.exp(-0.25))
    for _ in range(12):
        cands = opt.ask()
        assert sum(c.origin == REFINE_ORIGIN for c in cands) >= 1  # one at least, still judged
        opt.tell(cands, [0.0 if c.origin == REFINE_ORIGIN else 1.0 for c in cands])
    assert opt.refine_share == pytest.approx(1 / 12)  # the floor: one candidate of 12
    # The local search makes the best: the share grows back, up to refine_fraction.
    for _ in range(6):
        cands = opt.ask()
        opt.tell(cands, [2.0 if c.origin == REFINE_ORIGIN else 1.0 for c in cands])
    assert opt.refine_share == 0.25
    state = opt.state_dict()
    clone = RCNMPOptimizer(np.zeros((T, 1)), seed=5, **state["config"])
    clone.load_state_dict(state)
    assert clone.refine_share == opt.refine_share
    fixed = _told(generations=3, refine_fraction=0.25, **FROM_START)  # the fixed share never moves
    assert fixed.refine_share == 0.25
    with pytest.raises(ValueError, match="refine_share"):
        RCNMPConfig(refine_share="greedy")


def _subgoal_run(
    blends: int, with_subgoals: bool = True, **settings: Any
) -> tuple[RCNMPOptimizer, list]:
    """One generation told on a cheap 1-D objective with two sub-goals: the best rollout reaches
    the first, the three worst the second, the rest neither. Returns the optimizer and the told
    (candidate, reward, info)."""
    opt = RCNMPOptimizer(
        np.zeros((T, 1)), seed=3, population_size=12, train_steps=5, train_steps_first=5,
        subgoal_blends=blends, **TINY, **settings,
    )  # fmt: skip
    target = np.sin(np.linspace(0, 3, T))[:, None]
    cands = opt.ask()
    rewards = [-float(np.abs(c.trajectory - target).mean()) for c in cands]
    order = np.argsort(rewards)
    hits = {int(order[-1]): [True, False], **{int(i): [False, True] for i in order[:3]}}
    infos = [
        {"subgoals": np.array(hits.get(i, [False, False]))} if with_subgoals else {}
        for i in range(len(cands))
    ]
    opt.tell(cands, rewards, infos)
    return opt, list(zip(cands, rewards, infos, strict=True))


def _blended(a: np.ndarray, b: np.ndarray, x: np.ndarray, rising: bool) -> bool:
    """Whether ``x = a + w(t) (b - a)`` with one weight per time point in [0, 1], rising (or
    falling) over time by more than 0.3."""
    diff = b - a
    on = np.abs(diff[:, 0]) > 1e-6
    if not np.allclose(x[~on], a[~on]):
        return False
    w = (x - a)[on, 0] / diff[on, 0]
    steps = np.diff(w) if rising else -np.diff(w)
    return bool(np.all((w > -1e-9) & (w < 1 + 1e-9)) and np.all(steps > -1e-9)) and bool(
        np.ptp(w) > 0.3
    )


def test_subgoal_blends_join_the_best_to_a_rollout_reaching_a_subgoal_it_misses() -> None:
    opt, told = _subgoal_run(blends=3)
    best = opt.buffer.trajectories[opt.buffer.best_index()]
    assert opt.best_subgoals is not None and opt.best_subgoals.tolist() == [True, False]
    assert opt.subgoal_partners is not None
    partners = [t for _, t in opt.subgoal_partners[1]]
    reaching = [c for c, _, i in told if i["subgoals"][1]]
    assert 1 <= len(partners) == min(5, len(reaching))  # the best few that reached it
    cands = opt.ask()
    blends = [c for c in cands if c.origin == "best+subgoal"]
    assert len(cands) == 12 and cands[-3:] == blends
    for k, c in enumerate(blends):  # best -> partner in time, then its mirror, partner -> best
        assert any(_blended(best, other, c.trajectory, rising=k % 2 == 0) for other in partners)
    # The blends' rewards move neither the model's step size nor its success rate.
    sigma = opt.step_size.sigma
    opt.tell(cands, [1e6 if c.origin == "best+subgoal" else -1e6 for c in cands])
    assert opt.step_size.success_rate == 0.0 and opt.step_size.sigma < sigma


def test_subgoal_blends_change_nothing_without_subgoals_or_once_all_are_reached() -> None:
    plain, _ = _subgoal_run(blends=0, with_subgoals=False)
    opt, _ = _subgoal_run(blends=4, with_subgoals=False)
    assert opt.subgoal_partners is None
    for a, b in zip(plain.ask(), opt.ask(), strict=True):
        assert a.origin == b.origin
        np.testing.assert_array_equal(a.trajectory, b.trajectory)
    reached, _ = _subgoal_run(blends=4)
    reached.best_subgoals = np.array([True, True])
    assert all(c.origin != "best+subgoal" for c in reached.ask())


def test_subgoal_blends_survive_a_checkpoint_and_refuse_a_changing_count() -> None:
    opt, _ = _subgoal_run(blends=2)
    clone = RCNMPOptimizer(np.zeros((T, 1)), seed=9, **opt.state_dict()["config"])
    clone.load_state_dict(opt.state_dict())
    assert clone.best_subgoals is not None and opt.best_subgoals is not None
    assert clone.best_subgoals.tolist() == opt.best_subgoals.tolist()
    assert clone.best_told == opt.best_told
    for a, b in zip(opt.ask(), clone.ask(), strict=True):
        np.testing.assert_array_equal(a.trajectory, b.trajectory)
    cands = opt.ask()
    with pytest.raises(ValueError, match="same number of sub-goals"):
        opt.tell(cands, [0.0] * len(cands), [{"subgoals": np.ones(3, bool)}] * len(cands))
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="subgoal_blends"):
            RCNMPConfig(subgoal_blends=bad)


def test_local_mutations_move_the_best_in_one_stretch_of_time_only() -> None:
    opt, _ = _subgoal_run(blends=0, with_subgoals=False, local_mutations=3, local_width=0.1)
    best = opt.buffer.trajectories[opt.buffer.best_index()]
    cands = opt.ask()
    local = [c for c in cands if c.origin == LOCAL_ORIGIN]
    assert len(cands) == 12 and cands[-3:] == local
    for c in local:  # the window (width 0.1 T) holds the move within 0.45 T of its peak
        moved = np.abs(c.trajectory - best)[:, 0]
        near = np.abs(np.arange(T) - np.argmax(moved)) <= 0.45 * T
        assert moved.max() > 0 and moved[near].sum() >= 0.99 * moved.sum()
    # a mutation of the whole trajectory does not: its noise spreads over the horizon
    spread = opt.noise(50, 1.0)[..., 0]
    shares = [np.abs(x)[np.abs(np.arange(T) - np.argmax(np.abs(x))) <= 0.45 * T].sum()
              / np.abs(x).sum() for x in spread]  # fmt: skip
    assert np.median(shares) < 0.9
    # Their rewards move neither the model's step size nor its success rate.
    sigma = opt.step_size.sigma
    opt.tell(cands, [1e6 if c.origin == LOCAL_ORIGIN else -1e6 for c in cands])
    assert opt.step_size.success_rate == 0.0 and opt.step_size.sigma < sigma
    for bad in ({"local_mutations": -1}, {"local_mutations": 1.5}, {"local_width": 0.0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            RCNMPConfig(**bad)


def test_no_local_mutations_by_default_changes_no_draw() -> None:
    plain, _ = _subgoal_run(blends=0, with_subgoals=False)
    assert plain.config.population.local_mutations == 0
    assert all(c.origin != LOCAL_ORIGIN for c in plain.ask())


def test_local_mutations_can_stop_at_the_first_success() -> None:
    def run(until: str) -> list[list[str]]:
        opt = RCNMPOptimizer(
            np.zeros((T, 1)), seed=4, population_size=12, train_steps=5, train_steps_first=5,
            local_mutations=2, local_until=until, refine_fraction=0.0, **TINY,
        )  # fmt: skip
        origins = []
        for g in range(4):
            cands = opt.ask()
            origins.append([c.origin for c in cands])
            infos = [{"success": g == 1 and k == 0} for k in range(len(cands))]  # one, in gen 1
            opt.tell(cands, [float(-k) for k in range(len(cands))], infos)
        return origins

    for name, origins in (("end", run("end")), ("success", run("success"))):
        counts = [o.count(LOCAL_ORIGIN) for o in origins]
        assert counts == ([0, 2, 2, 2] if name == "end" else [0, 2, 0, 0]), (name, counts)
    with pytest.raises(ValueError, match="local_until"):
        RCNMPConfig(local_until="never")


def _restart_run(
    success_in: int | None,
    reward: Any = None,
    generations: int = 6,
    success_key: bool = True,
    **settings: Any,
) -> tuple[RCNMPOptimizer, list[list[Any]]]:
    """Six generations on a cheap 1-D objective (or ``reward(generation, k)`` of the k-th
    candidate); one rollout succeeds in generation ``success_in`` (None: never); without
    ``success_key`` the infos carry no ``success`` (a task with no goal). The draws' width and
    gates are the option's first ones unless ``settings`` name them (as wide as the first
    population, on every task, on a plateau of 1 %, no spread gate). Returns the optimizer and
    each generation's candidates."""
    first = dict(restart_width=1.0, restart_tasks="all", restart_gain=0.01, restart_spread=None)
    opt = RCNMPOptimizer(
        np.zeros((T, 1)), seed=5, population_size=12, train_steps=5, train_steps_first=5,
        refine_fraction=0.0, **TINY, **{**first, **settings},
    )  # fmt: skip
    target = np.sin(np.linspace(0, 3, T))[:, None]
    told = []
    for g in range(generations):
        cands = opt.ask()
        told.append(cands)
        rewards = [
            -float(np.abs(c.trajectory - target).mean()) if reward is None else reward(g, k)
            for k, c in enumerate(cands)
        ]
        infos = [{"success": g == success_in and k == 0} for k in range(12)]
        opt.tell(cands, rewards, infos if success_key else [{"steps": T}] * 12)
    return opt, told


def test_restart_draws_come_before_the_first_success_from_their_generation_on() -> None:
    for success_in, want in ((None, [0, 0, 3, 3, 3, 3]), (3, [0, 0, 3, 3, 0, 0])):
        _, generations = _restart_run(
            success_in, restart_draws=3, restart_after=2, restart_gain=None
        )
        counts = [[c.origin for c in cands].count(RESTART_ORIGIN) for cands in generations]
        assert counts == want, (success_in, counts)
        assert all(len(cands) == 12 for cands in generations)
    # drawn as the first population's variants: around the initial trajectory, at its spread
    _, generations = _restart_run(None, restart_draws=6, restart_after=1, restart_gain=None)
    first = np.stack([c.trajectory for c in generations[0] if c.origin == "init+mutation"])
    fresh = np.stack(
        [c.trajectory for g in generations[1:] for c in g if c.origin == RESTART_ORIGIN]
    )
    assert len(fresh) == 30
    ratio = float(np.std(fresh) / np.std(first))
    assert 0.7 < ratio < 1.4, ratio
    assert abs(float(fresh.mean())) < 0.5 * float(np.std(fresh))  # centred on zeros, not the best
    # restart_width widens the fresh draws only: the first population keeps its spread
    _, wide = _restart_run(None, restart_draws=6, restart_after=1, restart_gain=None,
                           restart_width=3.0)  # fmt: skip
    first_wide = np.stack([c.trajectory for c in wide[0] if c.origin == "init+mutation"])
    np.testing.assert_array_equal(first_wide, first)
    fresh_wide = np.stack([c.trajectory for g in wide[1:] for c in g if c.origin == RESTART_ORIGIN])
    ratio = float(np.std(fresh_wide) / np.std(fresh))
    assert 2.4 < ratio < 3.6, ratio


def test_restart_draws_can_be_kept_to_tasks_that_report_success() -> None:
    def counts(**settings: Any) -> tuple[RCNMPOptimizer, list[int]]:
        opt, generations = _restart_run(
            None, restart_draws=3, restart_after=2, restart_gain=None, **settings
        )
        return opt, [[c.origin for c in g].count(RESTART_ORIGIN) for g in generations]

    # a task with no success key: drawn with restart_tasks="all", never with "success"
    assert counts(success_key=False)[1] == [0, 0, 3, 3, 3, 3]
    opt, drawn = counts(success_key=False, restart_tasks="success")
    assert drawn == [0] * 6 and not opt.reports_success
    # a task that reports success (never reached here) gets them either way
    opt, drawn = counts(restart_tasks="success")
    assert drawn == [0, 0, 3, 3, 3, 3] and opt.reports_success and not opt.succeeded
    # the flag survives a checkpoint
    state = opt.state_dict()
    fresh = RCNMPOptimizer(np.zeros((T, 1)), seed=5, population_size=12, **TINY)
    fresh.load_state_dict(state)
    assert fresh.reports_success
    with pytest.raises(ValueError, match="restart_tasks"):
        RCNMPConfig(restart_tasks="goal")


def test_restart_draws_can_wait_for_the_rewards_of_a_generation_to_collapse() -> None:
    def counts(reward: Any, **settings: Any) -> list[int]:
        _, generations = _restart_run(
            None, reward, restart_draws=3, restart_after=2, restart_gain=None, **settings
        )
        return [[c.origin for c in g].count(RESTART_ORIGIN) for g in generations]

    # best - mean halves every generation: 5.5, 2.75, 1.375, 0.69 (1/8 of the first's), ...
    halving = lambda g, k: -k * 0.5**g  # noqa: E731
    assert counts(halving) == [0, 0, 3, 3, 3, 3]
    assert counts(halving, restart_spread=0.2) == [0, 0, 0, 0, 3, 3]
    # a spread that stays as wide never opens the gate
    assert counts(lambda g, k: -float(k), restart_spread=0.2) == [0] * 6
    # the fresh draws' own rewards are left out of the spread: ranked worst by far, they would
    # widen it and close the gate again in the next generation (the draws come last, k 9 to 11)
    worst = lambda g, k: -1e6 if g >= 4 and k >= 9 else -k * 0.5**g  # noqa: E731
    assert counts(worst, restart_spread=0.2) == [0, 0, 0, 0, 3, 3]
    with pytest.raises(ValueError, match="restart_spread"):
        RCNMPConfig(restart_spread=0.0)


def test_restart_draws_are_not_judged_by_the_step_size_and_are_on_by_default() -> None:
    opt, _ = _restart_run(None, restart_draws=3, restart_after=1, restart_gain=None)
    cands = opt.ask()
    sigma = opt.step_size.sigma
    opt.tell(cands, [1e6 if c.origin == RESTART_ORIGIN else -1e6 for c in cands])
    assert opt.step_size.success_rate == 0.0 and opt.step_size.sigma < sigma
    _, generations = _restart_run(None, restart_draws=0)
    assert all(c.origin != RESTART_ORIGIN for cands in generations for c in cands)
    # on by default since 2026-12-18: 4 a generation, 2.7 times as wide, only on a task that
    # reports success and only while a generation's rewards have collapsed; off in the presets
    p = RCNMPConfig().population
    assert (p.restart_draws, p.restart_gain, p.restart_width) == (4, None, 2.7)
    assert (p.restart_tasks, p.restart_spread) == ("success", 0.2)
    for preset in ("paper", "via_points", "via_points_paper"):
        assert RCNMPConfig.preset(preset).population.restart_draws == 0, preset
    bad_values = (
        {"restart_draws": -1}, {"restart_after": 0}, {"restart_draws": 1.5},
        {"restart_gain": -0.1}, {"restart_gain": "small"}, {"restart_width": 0.0},
    )  # fmt: skip
    for bad in bad_values:
        with pytest.raises(ValueError, match=next(iter(bad))):
            RCNMPConfig(**bad)


def test_restart_draws_wait_for_a_plateau_of_the_best() -> None:
    def count(opt_generations: list[list[Any]]) -> list[int]:
        return [[c.origin for c in cands].count(RESTART_ORIGIN) for cands in opt_generations]

    # rewards 0..11 in the first generation (mean 5.5); afterwards the best is 11 + the gain a
    # generation, so the best's lead over the first mean grows and 3 generations gain 3 * step
    def climbing(step: float) -> Any:
        return lambda g, k: float(k) if g == 0 else 11.0 + step * g - 0.1 * k

    settings = {"restart_draws": 3, "restart_after": 3, "generations": 8}
    # flat from the first generation on: a plateau from the first generation it can be judged
    opt, told = _restart_run(None, reward=climbing(0.0), **settings)
    assert count(told) == [0, 0, 0, 0, 3, 3, 3, 3]
    assert opt.best_trace == [11.0] * 8 and opt.first_mean == pytest.approx(5.5)
    # a steady climb of 1 a generation: 3 gained against 1 % of a lead of 9 or more: no draws
    _, told = _restart_run(None, reward=climbing(1.0), **settings)
    assert count(told) == [0] * 8
    # a slow climb, 0.01 a generation: 0.03 gained, under 1 % of a lead of 5.5 and more: draws
    _, told = _restart_run(None, reward=climbing(0.01), **settings)
    assert count(told) == [0, 0, 0, 0, 3, 3, 3, 3]
    # the share is the option: at 0.1 % the slow climb is a climb
    _, told = _restart_run(None, reward=climbing(0.01), restart_gain=0.001, **settings)
    assert count(told) == [0] * 8
    # the trace and the first mean survive a checkpoint
    clone = RCNMPOptimizer(np.zeros((T, 1)), seed=5, **opt.state_dict()["config"])
    clone.load_state_dict(opt.state_dict())
    assert clone.best_trace == opt.best_trace and clone.first_mean == opt.first_mean
