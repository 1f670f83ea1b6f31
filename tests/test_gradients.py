"""The hand-derived training gradients against autograd's: the torch step (``rcnmp/gradients.py``)
and the numpy step (``rcnmp/numpy_step.py``, the default on a CPU)."""

from __future__ import annotations

import copy
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

import rcnmp_opt  # noqa: F401  (registers the environments)
from rcnmp_opt import RCNMPConfig, RCNMPOptimizer
from rcnmp_opt.rcnmp.gradients import loss_and_grad
from rcnmp_opt.rcnmp.model import RCNMP, TrainingBatch, init_weights, sample_batch
from rcnmp_opt.rcnmp.numpy_step import NumpyStep
from rcnmp_opt.rcnmp.optimizer import FlatParameters

T, D = 60, 2
VARIANTS: dict[str, dict[str, Any]] = {
    "rcnmp+ (basis decoder, reward bumps)": dict(decoder_basis=12, reward_features=6),
    "paper (MLP of z, t, r)": dict(),
    "time bumps": dict(time_features=5),
    "one hidden layer": dict(latent_dim=3, encoder_layers=(8,), decoder_layers=(8,)),
}


def _model(kwargs: dict[str, Any]) -> RCNMP:
    sizes = dict(latent_dim=5, encoder_layers=(24, 16, 8), decoder_layers=(24, 16))
    model = RCNMP(dim=D, **{**sizes, **kwargs})
    init_weights(model, torch.Generator().manual_seed(1))
    return model


def _batch(n_obs: int = 5, n_targets: int = 16) -> TrainingBatch:
    g = torch.Generator().manual_seed(2)
    trajs = torch.randn(30, T, D, generator=g).cumsum(1) * 0.1
    rewards = torch.rand(30, generator=g)
    return sample_batch(trajs, rewards, 12, n_obs, n_targets, g)


def _autograd(model: RCNMP, batch: TrainingBatch, beta: float, horizon: int | None):
    model.zero_grad(set_to_none=True)
    g = torch.Generator().manual_seed(7)
    total, nll, kl = model.loss(batch, beta, g, horizon)
    total.backward()
    grads = {k: p.grad.clone() for k, p in model.named_parameters() if p.grad is not None}
    return (total.item(), nll.item(), kl.item()), grads, g


def _fused(model: RCNMP, batch: TrainingBatch, beta: float, horizon: int | None):
    model.zero_grad(set_to_none=True)
    g = torch.Generator().manual_seed(7)
    total, nll, kl = loss_and_grad(model, batch, beta, g, horizon)
    assert not total.requires_grad  # no graph was recorded
    grads = {k: p.grad.clone() for k, p in model.named_parameters() if p.grad is not None}
    return (total.item(), nll.item(), kl.item()), grads, g


def _assert_same_gradients(want: dict[str, torch.Tensor], got: dict[str, torch.Tensor]) -> None:
    assert got.keys() == want.keys()  # every parameter has its gradient
    for name, grad in want.items():
        assert got[name].shape == grad.shape, name
        scale = float(grad.abs().max()) + 1e-12
        err = float((got[name] - grad).abs().max())
        assert err <= 1e-5 * scale, f"{name}: off by {err:.3g} of {scale:.3g}"


@pytest.mark.parametrize("variant", sorted(VARIANTS))
@pytest.mark.parametrize("horizon", [T, None])
def test_loss_and_every_gradient_match_autograd(variant: str, horizon: int | None) -> None:
    model, batch = _model(VARIANTS[variant]), _batch()
    want_loss, want, g_want = _autograd(model, batch, 0.3, horizon)
    got_loss, got, g_got = _fused(model, batch, 0.3, horizon)
    np.testing.assert_allclose(got_loss, want_loss, rtol=1e-5, atol=1e-6)
    _assert_same_gradients(want, got)
    # the same draws: both generators were advanced by the one latent noise draw
    assert torch.equal(torch.rand(4, generator=g_want), torch.rand(4, generator=g_got))


def test_gradients_match_with_one_observation_and_every_target() -> None:
    model = _model(VARIANTS["rcnmp+ (basis decoder, reward bumps)"])
    batch = _batch(n_obs=1, n_targets=T)  # one observation a sample; every time point a target
    _, want, _ = _autograd(model, batch, 1.0, T)
    _, got, _ = _fused(model, batch, 1.0, T)
    _assert_same_gradients(want, got)


def test_a_sample_without_observations_is_encoded_as_autograd_encodes_it() -> None:
    model = _model(VARIANTS["paper (MLP of z, t, r)"])
    batch = _batch()
    mask = batch.obs_mask.clone()
    mask[3] = 0.0  # model.encode averages no observation to zero: the prior's input
    batch = batch._replace(obs_mask=mask)
    want_loss, want, _ = _autograd(model, batch, 0.5, None)
    got_loss, got, _ = _fused(model, batch, 0.5, None)
    np.testing.assert_allclose(got_loss, want_loss, rtol=1e-5)
    _assert_same_gradients(want, got)


def test_a_wrong_gradient_would_be_caught() -> None:
    """The comparison is sharp enough to see one layer's gradient off by 0.1 %."""
    model, batch = _model(VARIANTS["paper (MLP of z, t, r)"]), _batch()
    _, want, _ = _autograd(model, batch, 0.3, None)
    _, got, _ = _fused(model, batch, 0.3, None)
    got["encoder.2.weight"] = got["encoder.2.weight"] * 1.001
    with pytest.raises(AssertionError, match=r"encoder\.2\.weight"):
        _assert_same_gradients(want, got)


def _run(gradients: str, generations: int = 3) -> tuple[RCNMPOptimizer, list[np.ndarray]]:
    env = gym.make("rcnmp/BottlePassing2D-v0")
    opt = RCNMPOptimizer.from_env(
        env, seed=0, population_size=8, train_steps_first=60, train_steps=30,
        train_gradients=gradients,
    )  # fmt: skip
    proposed = []
    for _ in range(generations):
        cands = opt.ask()
        trajs = np.stack([c.trajectory for c in cands])
        rewards, info = env.unwrapped.score(trajs)
        opt.tell(cands, rewards.tolist(), [{"success": bool(s)} for s in info["success"]])
        proposed.append(trajs)
    env.close()
    return opt, proposed


@pytest.mark.parametrize("by_hand", ["numpy", "fused"])
def test_an_optimizer_trains_the_same_network_either_way(by_hand: str) -> None:
    fused, fused_trajs = _run(by_hand)
    auto, auto_trajs = _run("autograd")
    assert fused.config.training.gradients == by_hand
    assert fused.trained_steps == auto.trained_steps > 0
    np.testing.assert_array_equal(fused_trajs[0], auto_trajs[0])  # before any training
    # rounding apart, the same weights: Adam's division by a gradient's running size moves a
    # weight whose gradient is near zero by its full step either way, so a few weights differ by
    # more; on average every layer's agree to a hundredth of their size
    for name, p in fused.model.state_dict().items():
        q = auto.model.state_dict()[name]
        assert float((p - q).abs().mean()) < 0.01 * float(q.abs().mean()), name
    np.testing.assert_allclose(fused.last_loss["nll"], auto.last_loss["nll"], rtol=1e-3)
    for a, b in zip(fused_trajs[1:], auto_trajs[1:], strict=True):
        assert float(np.abs(a - b).mean()) < 1e-3


def test_the_default_is_numpy_and_a_bad_choice_names_the_choices() -> None:
    assert RCNMPConfig().training.gradients == "numpy"
    assert RCNMPConfig.preset("paper").training.gradients == "numpy"
    with pytest.raises(ValueError, match="autograd"):
        RCNMPConfig(train_gradients="numeric")


def test_flat_parameters_are_the_models_and_adam_steps_them_as_it_steps_each() -> None:
    model = _model(VARIANTS["rcnmp+ (basis decoder, reward bumps)"])
    each = _model(VARIANTS["rcnmp+ (basis decoder, reward bumps)"])  # the same weights
    flat = FlatParameters(model)
    with torch.no_grad():
        flat.flat[0] = 5.0  # the parameters are views of the flat tensor
    assert float(next(model.parameters()).detach().reshape(-1)[0]) == 5.0
    with torch.no_grad():
        flat.flat[0] = next(each.parameters()).reshape(-1)[0]
    adam_flat = torch.optim.Adam([flat.flat], lr=3e-3, fused=True)
    adam_each = torch.optim.Adam(each.parameters(), lr=3e-3, fused=True)
    batch = _batch()
    for _ in range(5):
        for m in (model, each):
            loss_and_grad(m, batch, 0.3, torch.Generator().manual_seed(7), T)
        flat.gather_grads()
        adam_flat.step()
        adam_each.step()
    for p, q in zip(model.parameters(), each.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=1e-6)
    # checkpoints keep torch's form, one entry a parameter: what per-parameter Adam writes
    state = flat.adam_state(adam_flat)
    want = adam_each.state_dict()
    assert state["param_groups"] == want["param_groups"]
    assert state["state"].keys() == want["state"].keys()
    for i, entry in want["state"].items():
        for key, value in entry.items():
            torch.testing.assert_close(state["state"][i][key], value, rtol=0, atol=1e-6)
    # and such a state (written before) loads back onto the flat tensor
    fresh = torch.optim.Adam([FlatParameters(_model({})).flat], lr=3e-3, fused=True)
    assert fresh.state_dict()["state"] == {}
    adam_flat.load_state_dict(flat.flat_adam_state(want))
    torch.testing.assert_close(
        adam_flat.state_dict()["state"][0]["exp_avg"],
        torch.cat([e["exp_avg"].reshape(-1) for e in want["state"].values()]),
    )


def test_an_adam_state_that_does_not_fit_is_refused_by_name() -> None:
    model = _model({})
    flat = FlatParameters(model)
    adam = torch.optim.Adam(model.parameters(), lr=1e-3)
    loss_and_grad(model, _batch(), 0.3, None, None)
    adam.step()
    state = copy.deepcopy(adam.state_dict())
    state["state"][2]["exp_avg"] = torch.zeros(3)
    with pytest.raises(ValueError, match="exp_avg"):
        flat.flat_adam_state(state)
    state = copy.deepcopy(adam.state_dict())
    del state["state"][1]
    with pytest.raises(ValueError, match="parameters' moments"):
        flat.flat_adam_state(state)


# ---------------------------------------------------------------- the numpy step
N = 30
"""Buffer entries of the numpy step's tests."""


def _data() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(2)
    trajs = (rng.standard_normal((N, T, D)).cumsum(1) * 0.1).astype(np.float64)
    return trajs, rng.random(N).astype(np.float32)


def _compare(kwargs: dict[str, Any], weights: torch.Tensor | None, obs_max: int, n_targets: int):
    """The autograd loss and gradients of the batch ``sample_batch`` draws, and the numpy
    step's from a generator in the same state."""
    trajs, rewards = _data()
    model = _model(kwargs)
    flat = FlatParameters(model)
    step = NumpyStep(model, flat.grad_arrays(), trajs, rewards, weights, 12, obs_max, n_targets)
    g_auto, g_np = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    batch = sample_batch(
        torch.as_tensor(trajs, dtype=torch.float32), torch.as_tensor(rewards), 12, obs_max,
        n_targets, g_auto, weights=weights,
    )  # fmt: skip
    model.zero_grad(set_to_none=True)
    losses = model.loss(batch, 0.3, g_auto, T)
    losses[0].backward()
    want_loss = [float(x.detach()) for x in losses]
    want = [p.grad.clone() for p in model.parameters()]  # type: ignore[union-attr]
    got_loss = step(g_np, 0.3)
    got = [g.clone() for g in flat.flat.grad.split(flat.sizes)]  # type: ignore[union-attr]
    return model, (want_loss, want, g_auto), (got_loss, got, g_np)


@pytest.mark.parametrize("variant", sorted(VARIANTS))
@pytest.mark.parametrize("weighted", [False, True])
def test_the_numpy_step_matches_autograd_on_the_same_draws(variant: str, weighted: bool) -> None:
    weights = torch.linspace(0.1, 1.0, N) if weighted else None
    model, (want_loss, want, g_auto), (got_loss, got, g_np) = _compare(
        VARIANTS[variant], weights, obs_max=5, n_targets=16
    )
    np.testing.assert_allclose(got_loss, want_loss, rtol=1e-5, atol=1e-6)
    for (name, _), w, g in zip(model.named_parameters(), want, got, strict=True):
        scale = float(w.abs().max()) + 1e-12
        err = float((g.reshape(w.shape) - w).abs().max())
        assert err <= 1e-5 * scale, f"{name}: off by {err:.3g} of {scale:.3g}"
    # the same draws in the same order: both generators end in the same state
    assert torch.equal(torch.rand(4, generator=g_auto), torch.rand(4, generator=g_np))


@pytest.mark.parametrize("variant", ["rcnmp+ (basis decoder, reward bumps)", "time bumps"])
def test_the_numpy_step_with_one_observation_and_every_target(variant: str) -> None:
    _, (want_loss, want, _), (got_loss, got, _) = _compare(
        VARIANTS[variant], None, obs_max=1, n_targets=T
    )
    np.testing.assert_allclose(got_loss, want_loss, rtol=1e-5, atol=1e-6)
    for w, g in zip(want, got, strict=True):
        assert float((g.reshape(w.shape) - w).abs().max()) <= 1e-5 * float(w.abs().max())


def test_the_numpy_step_reads_the_weights_live() -> None:
    """The step reads the weights through views: a change to the model changes its gradients
    (a copy taken once would not), and the comparison above sees a 0.1 % error."""
    trajs, rewards = _data()
    model = _model(VARIANTS["paper (MLP of z, t, r)"])
    flat = FlatParameters(model)
    step = NumpyStep(model, flat.grad_arrays(), trajs, rewards, None, 12, 5, 16)
    step(torch.Generator().manual_seed(5), 0.3)
    before = flat.flat.grad.clone()  # type: ignore[union-attr]
    with torch.no_grad():
        model.encoder[2].weight.mul_(1.001)
    step(torch.Generator().manual_seed(5), 0.3)
    after = flat.flat.grad  # type: ignore[union-attr]
    assert not torch.equal(before, after)
    assert float((before - after).abs().max()) > 1e-5 * float(before.abs().max())


def test_the_numpy_step_refuses_a_gradient_list_that_misses_a_parameter() -> None:
    trajs, rewards = _data()
    model = _model({})
    flat = FlatParameters(model)
    with pytest.raises(ValueError, match="one gradient a parameter"):
        NumpyStep(model, flat.grad_arrays()[:-1], trajs, rewards, None, 12, 5, 16)


def _tell(opt: RCNMPOptimizer, env: gym.Env) -> None:
    cands = opt.ask()
    rewards, info = env.unwrapped.score(np.stack([c.trajectory for c in cands]))
    opt.tell(cands, rewards.tolist(), [{"success": bool(s)} for s in info["success"]])


def test_a_deep_copy_of_the_optimizer_trains_its_own_network() -> None:
    """A deep copy would hold the parameters apart from its flat tensor; the copy binds them
    again, so it trains the network it asks with, and the original is untouched."""
    env = gym.make("rcnmp/BottlePassing2D-v0")
    opt = RCNMPOptimizer.from_env(
        env, seed=0, population_size=8, train_steps_first=30, train_steps=20
    )
    _tell(opt, env)
    twin = copy.deepcopy(opt)
    before = {k: v.clone() for k, v in twin.model.state_dict().items()}
    _tell(twin, env)
    moved = [k for k, v in twin.model.state_dict().items() if not torch.equal(v, before[k])]
    assert len(moved) == len(before)  # every weight was trained
    home = twin._params.flat.untyped_storage().data_ptr()
    assert all(p.untyped_storage().data_ptr() == home for p in twin.model.parameters())
    for k, v in opt.model.state_dict().items():
        assert torch.equal(v, before[k]), k  # the original did not move
    env.close()
