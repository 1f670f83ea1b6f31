"""RC-NMP: the model, the operators, the replay buffer and RCNMPOptimizer's own behaviour.

The protocol shared with the baselines (determinism, state round trips, misuse) is tested once
for every optimizer in ``test_optimizer_contract.py``.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import rcnmp_opt
from rcnmp_opt import RCNMPConfig, RCNMPOptimizer
from rcnmp_opt.baselines import CNMP
from rcnmp_opt.rcnmp.model import RCNMP, init_weights, sample_batch
from rcnmp_opt.rcnmp.operators import (
    crossover_latents,
    draw_cuts,
    mutate,
    smooth_noise,
    spline_matrix,
)
from rcnmp_opt.rcnmp.optimizer import FLUSH_EVERY, flush_tiny_moments
from rcnmp_opt.rcnmp.replay import ReplayBuffer

TINY = dict(encoder_layers=(32, 16), decoder_layers=(32,), latent_dim=4)


# ---------------------------------------------------------------------------------- operators
def test_crossover_child_is_parent_a_before_the_cut_and_parent_b_after() -> None:
    g = torch.Generator().manual_seed(0)
    model = RCNMP(dim=2, latent_dim=4, encoder_layers=(16,), decoder_layers=(16, 16))
    init_weights(model, g)
    T, m = 50, 3
    z_a, z_b = torch.randn(m, 4, generator=g), torch.randn(m, 4, generator=g)
    cuts = draw_cuts(np.random.default_rng(0), m, 5, 45)
    times, cond = torch.linspace(0, 1, T), torch.ones(2 * m, 1)
    with torch.no_grad():
        children, _ = model.decode(crossover_latents(z_a, z_b, cuts, T), times, cond)
        dec_a, _ = model.decode(z_a, times, cond[:m])
        dec_b, _ = model.decode(z_b, times, cond[:m])
    for i, k in enumerate(cuts):
        torch.testing.assert_close(children[i, :k], dec_a[i, :k])
        torch.testing.assert_close(children[i, k:], dec_b[i, k:])
        torch.testing.assert_close(children[m + i, :k], dec_b[i, :k])  # the mirror child
        torch.testing.assert_close(children[m + i, k:], dec_a[i, k:])
    assert not torch.allclose(children[0], dec_a[0])  # the cut really switches parents


def test_cuts_are_drawn_from_the_configured_range() -> None:
    cuts = draw_cuts(np.random.default_rng(1), 2000, 10, 150)
    assert cuts.min() == 10 and cuts.max() == 149
    with pytest.raises(ValueError, match="cut range"):
        draw_cuts(np.random.default_rng(1), 3, 20, 20)


def test_mutation_noise_is_smooth_and_zero_mean() -> None:
    rng = np.random.default_rng(0)
    noise = smooth_noise(rng, 400, 200, 2, 0.1)
    white = rng.standard_normal(noise.shape) * noise.std()
    smooth_d2 = np.mean(np.diff(noise, n=2, axis=1) ** 2)
    white_d2 = np.mean(np.diff(white, n=2, axis=1) ** 2)
    assert smooth_d2 < 1e-3 * white_d2
    assert abs(noise.mean()) < 0.02 * noise.std()
    assert 0.07 < noise.std() < 0.13  # the knots' standard deviation carries over
    moved = mutate(np.random.default_rng(0), np.zeros((400, 200, 2)), 0.1)
    np.testing.assert_allclose(moved, noise)  # mutate adds exactly that noise
    # a factor shapes the same standard normals: the identity changes nothing, a scaling scales
    same = smooth_noise(np.random.default_rng(0), 400, 200, 2, 0.1, shape=np.eye(40))
    np.testing.assert_allclose(same, noise)
    half_y = np.diag(np.tile([1.0, 0.5], 20))  # knot-major: dimension 1 at odd positions
    shaped = smooth_noise(np.random.default_rng(0), 400, 200, 2, 0.1, shape=half_y)
    np.testing.assert_allclose(shaped, noise * [1.0, 0.5])
    with pytest.raises(ValueError, match=r"shape must have shape \(40, 40\)"):
        smooth_noise(rng, 4, 200, 2, 0.1, shape=np.eye(20))


def test_spline_matrix_interpolates_its_knots() -> None:
    m = spline_matrix(96, 20, 5)
    np.testing.assert_allclose(m.sum(axis=1), 1.0, atol=1e-9)  # constants are kept
    with pytest.raises(ValueError, match="degree"):
        spline_matrix(100, 4, 5)


# ---------------------------------------------------------------------------------- model
def test_training_batch_is_sampled_without_python_loops_and_respects_obs_max() -> None:
    g = torch.Generator().manual_seed(0)
    trajs, rewards = torch.randn(7, 40, 2), torch.rand(7)
    b = sample_batch(trajs, rewards, batch_size=256, obs_max=5, n_targets=12, generator=g)
    assert b.obs_y.shape == (256, 5, 2) and b.target_y.shape == (256, 12, 2)
    n_obs = b.obs_mask.sum(1)
    assert n_obs.min() == 1 and n_obs.max() == 5
    # every observation is a real point of the trajectory whose reward it carries
    idx = (b.obs_t[..., 0] * 39).round().long()
    traj_of = [int(torch.nonzero(torch.isclose(rewards, r)).flatten()[0]) for r in b.reward[:, 0]]
    for s in range(0, 256, 37):
        torch.testing.assert_close(b.obs_y[s], trajs[traj_of[s], idx[s]])


def test_loss_is_nll_plus_beta_kl_and_decreases_with_training() -> None:
    g = torch.Generator().manual_seed(0)
    model = RCNMP(dim=1, latent_dim=4, encoder_layers=(32,), decoder_layers=(32, 32))
    init_weights(model, g)
    t = torch.linspace(0, 1, 50)
    trajs = torch.stack([torch.sin(3 * t) * a for a in (0.5, 1.0, 1.5)])[..., None]
    rewards = torch.tensor([0.0, 0.5, 1.0])
    adam = torch.optim.Adam(model.parameters(), lr=3e-3)
    b = sample_batch(trajs, rewards, 32, 5, 50, torch.Generator().manual_seed(1))
    total, nll, kl = model.loss(b, beta=0.5, generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(total.detach(), nll + 0.5 * kl)
    first = float(nll)
    for _ in range(300):
        b = sample_batch(trajs, rewards, 32, 5, 50, g)
        loss, nll, _ = model.loss(b, beta=0.01, generator=g)
        adam.zero_grad()
        loss.backward()
        adam.step()
    assert float(nll) < first - 1.0


def _subnormals(adam: torch.optim.Optimizer) -> int:
    tiny = torch.finfo(torch.float32).tiny  # the smallest normal float32
    return sum(
        int(((v != 0) & (v.abs() < tiny)).sum())
        for state in adam.state.values()
        for key, v in state.items()
        if key.startswith("exp_avg")
    )


def test_tiny_adam_moments_are_zeroed_and_the_rest_left_alone() -> None:
    w = torch.zeros(6, requires_grad=True)
    adam = torch.optim.Adam([w], lr=1e-3, fused=True)
    w.grad = torch.ones(6)
    adam.step()
    m = adam.state[w]["exp_avg"]
    m.copy_(torch.tensor([1e-20, -1e-31, 1e-38, 0.0, 5e-30, -2e-29]))
    v_before = adam.state[w]["exp_avg_sq"].clone()
    assert flush_tiny_moments(adam) == 2  # below 1e-30 and not already zero
    assert m.tolist() == pytest.approx([1e-20, 0.0, 0.0, 0.0, 5e-30, -2e-29], rel=1e-6, abs=0)
    assert torch.equal(adam.state[w]["exp_avg_sq"], v_before)  # none tiny there
    # A weight whose gradient stops: its first moment would shrink into subnormals.
    assert FLUSH_EVERY is not None and FLUSH_EVERY < 175  # sooner than 1e-30 becomes subnormal
    flushed, plain = [torch.zeros(3, requires_grad=True) for _ in range(2)]
    adams = [torch.optim.Adam([p], lr=1e-3, fused=True) for p in (flushed, plain)]
    for step in range(1, 1001):
        for p, a in zip((flushed, plain), adams, strict=True):
            p.grad = torch.full((3,), 1e-3 if step == 1 else 0.0)
            a.step()
        if step % FLUSH_EVERY == 0:
            flush_tiny_moments(adams[0])
    assert _subnormals(adams[1]) > 0  # what the flush prevents
    assert _subnormals(adams[0]) == 0
    assert torch.equal(flushed, plain)  # and no weight moved differently


def test_training_leaves_no_subnormal_adam_moment() -> None:
    env = gym.make("rcnmp/BottlePassing2D-v0")
    opt = RCNMPOptimizer.from_env(env, seed=0, population_size=10, train_steps_first=1200)
    cands = opt.ask()
    rewards, _ = env.unwrapped.score(np.stack([c.trajectory for c in cands]))
    opt.tell(cands, rewards.tolist())
    assert opt.last_train_steps == 1200
    assert _subnormals(opt._adam) == 0


# ---------------------------------------------------------------------------------- replay
def test_replay_keeps_last_best_and_random_and_never_loses_the_best() -> None:
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(4, 1, keep_last=3, keep_best=1, keep_random=2)
    buf.add(np.zeros((1, 4, 1)), np.array([5.0]))  # the demonstration, best so far
    for g in range(10):
        rewards = rng.uniform(-10, 0, size=20)
        buf.add_generation(np.full((20, 4, 1), float(g)), rewards, rng)
        assert len(buf) <= 1 + 3 + 3
        assert buf.rewards.max() == 5.0  # the best ever is kept
    assert set(buf.trajectories[:, 0, 0]) >= {9.0}  # the newest generation is in
    with pytest.raises(ValueError, match="finite"):
        buf.add_generation(np.zeros((1, 4, 1)), np.array([np.nan]), rng)
    bounded = ReplayBuffer(4, 1, keep_last=100, keep_random=None, capacity=30)
    for _ in range(5):
        bounded.add_generation(np.zeros((20, 4, 1)), rng.normal(size=20), rng)
    assert len(bounded) == 30


# ---------------------------------------------------------------------------------- optimizer
def test_config_defaults_presets_and_validation() -> None:
    c = RCNMPConfig()
    assert (c.model.latent_dim, c.training.beta, c.population_size) == (16, 0.05, 20)
    assert c.training.stop_tolerance == 0.05
    assert RCNMPConfig.paper().population_size == 40  # the published 20 + 20, trained fully
    assert RCNMPConfig.paper().training.stop_tolerance is None
    assert RCNMPConfig.via_points().training.stop_tolerance is None
    assert (c.model.decoder_basis, c.model.reward_features, c.training.learning_rate) == (
        32,
        16,
        3e-3,
    )
    assert c.training.obs_max == 5 and c.model.encoder_layers == (128, 128, 64, 32, 16)
    assert c.mutation_scale(0) == 0.1 and c.mutation_scale(100) == 0.01
    v = RCNMPConfig.via_points()
    assert (v.model.latent_dim, v.training.beta, v.population_size) == (4, 1.0, 20)
    assert v.mutation.degree == 3 == v.get("mutation_degree") == v.get("mutation.degree")
    with pytest.raises(TypeError, match="no_such_setting"):
        RCNMPConfig(no_such_setting=1)  # type: ignore[call-arg]
    with pytest.raises(TypeError, match="latent_dimension"):
        RCNMPOptimizer(np.zeros((10, 1)), latent_dimension=3)
    for bad in (
        dict(latent_dim=0),
        dict(crossover_range=(0.5, 0.2)),
        dict(beta=-1.0),
        dict(latent_sampling="wide"),
        dict(mutation_degree=30),
        dict(population_size=0),
    ):
        with pytest.raises(ValueError):
            RCNMPConfig(**bad)


def test_first_ask_is_the_demonstrations_then_noisy_variants() -> None:
    demos = np.stack([np.zeros((30, 2)), np.ones((30, 2))])
    opt = RCNMPOptimizer(demos, seed=0, population_size=6, **TINY)
    cands = opt.ask()
    assert [c.origin for c in cands] == ["init"] * 2 + ["init+mutation"] * 4
    np.testing.assert_array_equal(cands[0].trajectory, demos[0])
    np.testing.assert_array_equal(cands[1].trajectory, demos[1])
    assert all(
        0.0 < np.abs(c.trajectory - demos[i % 2]).max() < 1.0 for i, c in enumerate(cands[2:])
    )
    assert len({c.id for c in cands}) == 6 and all(c.generation == 0 for c in cands)


def test_later_generations_are_samples_and_crossover_children_all_mutated() -> None:
    opt = RCNMPOptimizer(
        np.zeros((30, 1)), seed=0, population_size=10, train_steps=5, train_steps_first=5, **TINY
    )
    cands = opt.ask()
    opt.tell(cands, [-float(np.abs(c.trajectory).sum()) for c in cands])
    origins = [c.origin for c in opt.ask()]
    # A quarter (rounded: 2) is the local search beside the model; of the model's 8, half are
    # crossover children (an even count).
    model = ["sample+mutation"] * 4 + ["crossover+mutation"] * 4
    assert origins == model + ["best+mutation"] * 2
    alone = RCNMPOptimizer(
        np.zeros((30, 1)), seed=0, population_size=10, train_steps=5, train_steps_first=5,
        refine_fraction=0.0, **TINY,
    )  # fmt: skip
    cands = alone.ask()
    alone.tell(cands, [-float(np.abs(c.trajectory).sum()) for c in cands])
    origins = [c.origin for c in alone.ask()]
    assert origins == ["sample+mutation"] * 6 + ["crossover+mutation"] * 4  # 10 * 0.5 -> 4 even
    ablated = RCNMPOptimizer(
        np.zeros((30, 1)),
        seed=0,
        population_size=10,
        crossover=False,
        mutation=False,
        train_steps=5,
        train_steps_first=5,
        **TINY,
    )
    c0 = ablated.ask()
    ablated.tell(c0, [0.0] * 10)
    assert [c.origin for c in ablated.ask()] == ["sample"] * 10


def test_rewards_are_normalized_onto_unit_interval_for_the_network() -> None:
    opt = RCNMPOptimizer(
        np.zeros((20, 1)),
        seed=0,
        population_size=8,
        train_steps=2,
        train_steps_first=2,
        replay_keep_random=None,
        **TINY,
    )
    cands = opt.ask()
    opt.tell(cands, [-1000.0 * i for i in range(8)])
    r = opt.normalized_rewards()
    assert r.max() == 1.0 and r.min() == 0.0
    assert opt.buffer.rewards[np.argmax(r)] == 0.0  # best raw reward <-> condition 1.0


def test_failed_rollouts_count_but_are_never_trained_on() -> None:
    opt = RCNMPOptimizer(
        np.zeros((20, 1)),
        seed=0,
        population_size=6,
        train_steps=2,
        train_steps_first=2,
        replay_keep_random=None,
        **TINY,
    )
    cands = opt.ask()
    opt.tell(
        cands,
        [0.0, -1.0, np.nan, -2.0, np.inf, -3.0],
        failed=[False, False, True, False, True, False],
    )
    assert opt.evaluations == 6 and len(opt.buffer) == 4
    assert np.all(np.isfinite(opt.buffer.rewards))


def test_from_env_reads_shape_bounds_and_initial_trajectory() -> None:
    env = gym.make("rcnmp/BottlePassing2D-v0")
    opt = RCNMPOptimizer.from_env(env, seed=0, **TINY)
    assert (opt.horizon, opt.dim) == (200, 2)
    np.testing.assert_array_equal(opt.low, env.action_space.low)
    cands = opt.ask()
    np.testing.assert_allclose(cands[0].trajectory, np.linspace([0.5, -0.4], [0.5, 0.4], 200))
    assert all(env.action_space.contains(c.trajectory) for c in cands)
    via = RCNMPOptimizer.from_env(gym.make("rcnmp/ViaPoints-v0"), seed=0)
    assert via.config.model.latent_dim == 4  # the preset of the env's task family
    via6 = RCNMPOptimizer.from_env(gym.make("rcnmp/ViaPoints-v0"), latent_dim=6)
    assert via6.config.model.latent_dim == 6 and via6.config.population_size == 20
    explicit = RCNMPOptimizer.from_env(env, seed=0, preset="via_points")
    assert explicit.config == RCNMPConfig.via_points()
    with pytest.raises(ValueError, match="no preset 'wide'"):
        RCNMPOptimizer.from_env(env, preset="wide")


def test_halves_the_error_on_a_smooth_target_within_300_evaluations() -> None:
    T = 100
    t = np.linspace(0, 1, T)
    target = (0.3 * np.sin(2 * np.pi * t) + 0.2 * t)[:, None]
    opt = RCNMPOptimizer(np.zeros((T, 1)), seed=0, max_evaluations=300)
    start_error = float(np.abs(target).mean())
    while not opt.stop():
        cands = opt.ask()
        opt.tell(cands, [-float(np.abs(c.trajectory - target).mean()) for c in cands])
    assert opt.result.evaluations == 300  # 7 generations of 40, the eighth cut to 20
    assert -opt.result.best_reward <= 0.5 * start_error
    assert opt.stop() == {"max_evaluations": 300}


def _six_demonstrations() -> np.ndarray:
    x = np.linspace(-0.5, 0.5, 200)
    params = [
        (0.65, -0.456),
        (0.45, -0.478),
        (0.35, -0.4102),
        (-0.65, 0.456),
        (-0.45, 0.478),
        (-0.35, 0.4102),
    ]
    curves = [np.exp(-(x**2) / (2 * s * s)) / (np.sqrt(2 * np.pi) * s) + o for s, o in params]
    return np.stack(curves)[:, :, None]


def test_paper_iv_a_prior_samples_cover_the_demonstrations_where_cnmp_gives_one_curve() -> None:
    demos = _six_demonstrations()
    opt = RCNMPOptimizer(demos, seed=0, train_steps_first=3000)
    cands = opt.ask(n=6)
    assert [c.origin for c in cands] == ["init"] * 6
    opt.tell(cands, [0.0] * 6)
    samples = opt.sample(20, variance=1.0)
    mid = demos[:, 100, 0]
    lo, hi = mid.min(), mid.max()
    s = np.clip(samples[:, 100, 0], lo, hi)
    coverage = (s.max() - s.min()) / (hi - lo)
    assert coverage >= 0.8, f"prior samples cover {coverage:.0%} of the demonstrations at t=0.5"
    np.testing.assert_allclose(samples[:, 0, 0], demos[0, 0, 0], atol=0.15)  # common start
    # CNMP's deterministic representation gives one curve for the same condition (paper IV.A).
    cnmp = CNMP(demos, seed=0, train_steps=300)
    curves = cnmp.sample(20)
    assert np.abs(curves - curves[0]).max() < 1e-9
    assert np.abs(samples - samples[0]).max(axis=(1, 2)).max() > 0.3


def test_rollout_helper_scores_one_episode() -> None:
    env = gym.make("rcnmp/BottlePassing2D-v0")
    _, info = env.reset(seed=0)
    res = rcnmp_opt.rollout(env, info["initial_trajectory"], seed=0)
    assert round(res.reward, 2) == -8.12 and res.success is False
    assert res.info["n_bottles_down"] == 2
