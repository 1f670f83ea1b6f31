"""The learned baselines: CNMP, ACNMP (CNMP networks) and PPO (Stable-Baselines3)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import rcnmp_opt
from rcnmp_opt.baselines._cnmp_net import build_cnmp, gaussian_nll, sample_batch, train_steps
from rcnmp_opt.baselines.acnmp import ACNMP, ACNMPConfig
from rcnmp_opt.baselines.cnmp import CNMP, CNMPConfig
from rcnmp_opt.baselines.ppo import PPO, PPOConfig


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    # On the two shared CPU cores, intra-op threading makes these tiny networks ~5x slower.
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


_TINY_NET = dict(
    encoder_layers=(16, 16),
    decoder_layers=(16,),
    train_steps=30,
    retrain_steps=5,
    batch_size=8,
    n_targets=10,
)
ALGOS = {
    "cnmp": (CNMP, _TINY_NET),
    "acnmp": (ACNMP, {**_TINY_NET, "adapt_steps": 5}),
    "ppo": (PPO, dict(n_basis=5, n_steps=8, batch_size=4, n_epochs=2, net_arch=(8,))),
}

T, D = 30, 2
_TARGET = 0.1 * np.sin(np.linspace(0, np.pi, T))[:, None] * np.array([1.0, -1.0])


def _reward(traj: np.ndarray) -> float:
    return -float(np.abs(traj - _TARGET).mean())


def _make(name: str, seed: int = 0, **extra):
    cls, cfg = ALGOS[name]
    return cls(np.zeros((T, D)), seed=seed, population_size=6, **{**cfg, **extra})


def _generations(opt, n: int) -> list[np.ndarray]:
    """Ask and tell ``n`` generations; the asked trajectories, one (pop, T, d) array each."""
    out = []
    for _ in range(n):
        cands = opt.ask()
        opt.tell(cands, [_reward(c.trajectory) for c in cands])
        out.append(np.stack([c.trajectory for c in cands]))
    return out


def _rng_states() -> tuple:
    return torch.random.get_rng_state().clone(), np.random.get_state()  # noqa: NPY002


def _same_rng_states(a: tuple, b: tuple) -> bool:
    (ta, na), (tb, nb) = a, b
    return bool(torch.equal(ta, tb)) and all(
        np.array_equal(x, y) if isinstance(x, np.ndarray) else x == y
        for x, y in zip(na, nb, strict=True)
    )


# ---------------------------------------------------------------------- protocol
@pytest.mark.parametrize("name", ALGOS)
def test_failed_rollouts_are_not_trained_on(name):
    opt = _make(name)
    cands = opt.ask()
    opt.tell(cands, [float("nan")] * len(cands), failed=[True] * len(cands))
    if name == "ppo":
        assert len(opt._rollout["rewards"]) == 0 and not opt._asked
    else:
        assert len(opt._added) == 0
    _generations(opt, 1)
    assert opt.generation == 2 and opt.evaluations == 12


def test_configs_reject_bad_settings():
    with pytest.raises(ValueError, match="encoder_layers"):
        CNMPConfig(encoder_layers=())
    with pytest.raises(ValueError, match="noise_degree"):
        CNMPConfig(noise_knots=5, noise_degree=5)
    with pytest.raises(ValueError, match="baseline"):
        ACNMPConfig(baseline="median")
    with pytest.raises(ValueError, match="trust_region"):
        ACNMPConfig(trust_region=0.0)
    with pytest.raises(ValueError, match="divide n_steps"):
        PPOConfig(n_steps=40, batch_size=16)
    with pytest.raises(ValueError, match="observation"):
        PPOConfig(observation=(float("nan"),))
    with pytest.raises(ValueError, match="obs_max"):
        CNMP(np.zeros((3, 1)), obs_max=5)
    assert CNMPConfig(encoder_layers=[8, 4]).encoder_layers == (8, 4)  # lists from JSON


# ---------------------------------------------------------------------- the CNMP network
def test_sample_batch_shapes_masks_and_conditions():
    g = torch.Generator().manual_seed(0)
    trajs = torch.arange(3 * 20, dtype=torch.float32).reshape(3, 20, 1)
    cond = torch.tensor([[1.0], [2.0], [3.0]])
    b = sample_batch(trajs, 64, 4, 7, g, conditions=cond)
    assert b.obs_x.shape == (64, 4, 2) and b.target_x.shape == (64, 7, 2)
    assert b.obs_y.shape == (64, 4, 1) and b.target_y.shape == (64, 7, 1)
    n_obs = b.obs_mask.sum(1)
    assert n_obs.min() >= 1 and n_obs.max() <= 4 and len(set(n_obs.tolist())) == 4
    # values match the times and trajectories they claim; observation times are distinct
    k = torch.round(b.obs_x[..., 0] * 19).long()
    assert torch.equal(b.obs_y[..., 0], (b.traj_index[:, None] * 20 + k).float())
    assert all(len(set(row.tolist())) == 4 for row in k)
    assert torch.equal(b.obs_x[:, 0, 1], cond[b.traj_index, 0])


def test_nll_weights_and_net_building_use_no_global_state():
    before = _rng_states()
    net_a = build_cnmp(2, 1, (8,), (8,), generator=torch.Generator().manual_seed(5))
    net_b = build_cnmp(2, 1, (8,), (8,), generator=torch.Generator().manual_seed(5))
    assert _same_rng_states(before, _rng_states())
    for pa, pb in zip(net_a.parameters(), net_b.parameters(), strict=True):
        assert torch.equal(pa, pb)
    mean, std, target = torch.zeros(3, 4, 2), torch.ones(3, 4, 2), torch.ones(3, 4, 2)
    full = gaussian_nll(mean, std, target)
    assert gaussian_nll(mean, std, target, torch.zeros(3)) == 0
    assert torch.isclose(gaussian_nll(mean, std, target, torch.tensor([3.0, 0.0, 0.0])), full)
    # a zero weight on one trajectory: the fit ignores it
    g = torch.Generator().manual_seed(0)
    net = build_cnmp(1, 0, (16,), (16,), generator=g)
    trajs = torch.stack([torch.zeros(20, 1), torch.ones(20, 1)])
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    kw = dict(batch_size=16, obs_max=1, n_targets=5, generator=g)
    train_steps(net, opt, trajs, 300, weights=torch.tensor([1.0, 0.0]), **kw)
    with torch.no_grad():
        m, _ = net(torch.zeros(1, 1, 1), torch.ones(1, 1, 1), torch.ones(1, 1), trajs[:1, :, :1])
    assert m.abs().max() < 0.2  # fitted to the zero trajectory even when observing y = 1


# ---------------------------------------------------------------------- paper IV.A
def _iva_demonstrations() -> np.ndarray:
    """The six demonstrations of RC-NMP paper IV.A, shape (6, 200, 1)."""
    x = np.linspace(-0.5, 0.5, 200)
    so = [(0.65, -0.456), (0.45, -0.478), (0.35, -0.4102)]
    so += [(-s, -o) for s, o in so]
    return np.stack([np.exp(-(x**2) / (2 * s**2)) / (np.sqrt(2 * np.pi) * s) + o for s, o in so])[
        ..., None
    ]


def test_cnmp_gives_one_curve_given_the_start():
    demos = _iva_demonstrations()
    opt = CNMP(
        demos,
        seed=0,
        encoder_layers=(64, 64),
        decoder_layers=(64, 64),
        train_steps=1500,
        learning_rate=3e-3,
    )
    samples = opt.sample(20, condition=demos[0, 0])
    assert samples.shape == (20, 200, 1)
    assert np.abs(samples[:, None] - samples[None]).max() < 1e-9  # one curve (paper Fig. 2)
    mean, std = opt.predict()
    # ... inside the demonstrations' range, near their average, with a wide band where they part
    assert np.all(mean <= demos.max(0) + 0.1) and np.all(mean >= demos.min(0) - 0.1)
    assert np.abs(mean - demos.mean(0)).max() < 0.25
    assert std[100, 0] > 1.5 * std[0, 0]
    # It has learned the demonstrations: a second observation picks one out.
    for demo in demos:
        m, _ = opt.predict([0.0, 0.5], demo[[0, 100]])
        assert np.abs(m - demo).max() < 0.12


# ---------------------------------------------------------------------- improvement
_T1 = 50
_SINE = 0.15 * np.sin(2 * np.pi * np.linspace(0, 1, _T1))[:, None]


def _sine_reward(traj: np.ndarray) -> float:
    return -float(np.abs(traj - _SINE).mean())


def test_acnmp_adaptation_improves_its_mean():
    # Adaptation alone (no supervised steps, no explored trajectories kept).
    opt = ACNMP(
        np.zeros((_T1, 1)),
        seed=0,
        population_size=20,
        encoder_layers=(32, 32),
        decoder_layers=(32, 32),
        train_steps=200,
        learning_rate=3e-3,
        retrain_steps=0,
        n_elite=0,
        adapt_steps=50,
    )
    means = []
    for _ in range(12):
        cands = opt.ask()
        assert cands[0].origin == "mean"
        rewards = [_sine_reward(c.trajectory) for c in cands]
        opt.tell(cands, rewards)
        means.append(rewards[0])
    assert means[0] < -0.09 and max(means[-3:]) > means[0] + 0.02


def test_acnmp_adapted_mean_ignores_the_advantages_scale_even_where_it_would_overflow():
    opt = ACNMP(np.zeros((_T1, 2)), seed=0, **_TINY_NET)
    rng = np.random.default_rng(0)
    actions = rng.normal(0.0, 0.1, (7, _T1, 2))
    adv = rng.normal(0.0, 1.0, 7)
    target = opt._adapted_mean(actions, adv)
    assert target is not None and np.isfinite(target).all()
    # A baseline far from rewards that hardly spread gives advantages near 1e157: squaring them
    # overflowed float64, and the step is the same for any positive scale.
    for scale in (1e-3, 1e157):
        np.testing.assert_allclose(opt._adapted_mean(actions, scale * adv), target, atol=1e-12)


def test_ppo_improves():
    opt = PPO(
        np.zeros((_T1, 1)),
        seed=0,
        population_size=20,
        n_steps=20,
        batch_size=10,
        learning_rate=1e-3,
        net_arch=(16,),
    )
    averages = []
    for _ in range(10):
        cands = opt.ask()
        rewards = [_sine_reward(c.trajectory) for c in cands]
        opt.tell(cands, rewards)
        averages.append(np.mean(rewards))
    assert opt.model._n_updates == 10 * opt.config.n_epochs
    assert averages[-1] > averages[0] + 0.02


@pytest.mark.parametrize("name", ["acnmp", "ppo"])
def test_bottle_passing_improves_on_the_straight_line(name):
    env = gym.make("rcnmp/BottlePassing2D-v0")
    if name == "ppo":
        opt = PPO.from_env(env, seed=0)
        assert len(opt.config.observation) == env.observation_space.shape[0]
    else:
        opt = ACNMP.from_env(
            env,
            seed=0,
            encoder_layers=(32, 32),
            decoder_layers=(32, 32),
            train_steps=200,
            retrain_steps=50,
            adapt_steps=50,
        )
    straight = rcnmp_opt.rollout(env, opt.initial_trajectories[0]).reward
    while opt.evaluations < 400:
        cands = opt.ask()
        opt.tell(cands, [rcnmp_opt.rollout(env, c.trajectory).reward for c in cands])
    assert opt.result.best_reward > straight + 1.0
