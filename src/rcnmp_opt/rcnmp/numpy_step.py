"""A training step on the CPU in numpy: :func:`~rcnmp_opt.rcnmp.gradients.loss_and_grad` on
numpy views of the model's weights, with the batch drawn straight from the buffer's arrays.

The hand-derived step in torch (``rcnmp/gradients.py``) is still mostly dispatch: about 140
small tensor operations a step, each costing torch several microseconds on the CPU whatever its
size. The same operations on numpy arrays cost about a microsecond each, and the matrix products
go to the same kind of BLAS. :class:`NumpyStep` therefore

- holds one training's data as arrays: the buffer's trajectories flattened to rows
  ``(N T, d)``, their rewards, the decoder's reward bumps of every entry (computed once a
  training, not once a step), the time inputs and the basis decoder's bumps of the ``T`` grid;
- draws each batch with the torch generator, in :func:`~rcnmp_opt.rcnmp.model.sample_batch`'s
  order and with its calls (the same indices), then gathers the rows it needs by index, without
  copying whole trajectories;
- computes the loss and writes its gradient straight into Adam's flat gradient (numpy views of
  :class:`~rcnmp_opt.rcnmp.optimizer.FlatParameters`' ``flat.grad``), with the weights read
  through numpy views of the parameters, so Adam's updates are seen without a copy.

The formulas are those of ``rcnmp/gradients.py`` (its docstring derives them); the numbers agree
with autograd's to float32 rounding, which ``tests/test_gradients.py`` checks for every decoder
variant. It serves the CPU only; on another device the torch step runs. ``docs/method.md`` ("The
cost of a generation") has the timings.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from rcnmp_opt.rcnmp.gradients import _layers
from rcnmp_opt.rcnmp.model import _HALF_LOG_2PI, RCNMP

__all__ = ["NumpyStep"]

_Layer = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
"""A linear layer as arrays: weight (out, in), bias (out,), and their gradients' views."""


def _forward(layers: list[_Layer], x: np.ndarray, relu_last: bool) -> list[np.ndarray]:
    """The inputs of every layer and the last output: ``[x, h_1, ..., h_n]``."""
    acts = [x]
    for i, (weight, bias, _, _) in enumerate(layers):
        x = x @ weight.T
        x += bias
        if relu_last or i < len(layers) - 1:
            np.maximum(x, 0.0, out=x)
        acts.append(x)
    return acts


def _backward(
    layers: list[_Layer],
    acts: list[np.ndarray],
    grad: np.ndarray,
    relu_last: bool,
    input_grad: bool = True,
) -> np.ndarray:
    """Write every layer's weight and bias gradients from the gradient ``grad`` of the last
    output; return the gradient of the input ``acts[0]`` (``input_grad``; else of the first
    layer's output, left unused)."""
    for i in range(len(layers) - 1, -1, -1):
        weight, _, d_weight, d_bias = layers[i]
        if relu_last or i < len(layers) - 1:  # ReLU: the gradient where the output is positive
            grad = grad * (acts[i + 1] > 0.0)
        np.matmul(grad.T, acts[i], out=d_weight)
        grad.sum(0, out=d_bias)
        if i or input_grad:
            grad = grad @ weight
    return grad


class NumpyStep:
    """One training's data and the model's weights as numpy arrays; each call is one step's
    batch, loss and gradient.

    Args:
        model: the network, on the CPU; its parameters are read through views, so this sees
            every update Adam makes to them.
        grads: numpy views of each parameter's gradient, in ``model.parameters()`` order (the
            parts of Adam's flat gradient); every call overwrites them.
        trajectories: (N, T, d) the training trajectories (normalized, as trained on).
        rewards: (N,) their normalized rewards.
        weights: (N,) torch tensor of sampling weights, or None for uniform (as ``sample_batch``).
        batch_size, obs_max, n_targets: as :func:`~rcnmp_opt.rcnmp.model.sample_batch`.
    """

    def __init__(
        self,
        model: RCNMP,
        grads: Sequence[np.ndarray],
        trajectories: np.ndarray,
        rewards: np.ndarray,
        weights: torch.Tensor | None,
        batch_size: int,
        obs_max: int,
        n_targets: int,
    ) -> None:
        params = list(model.parameters())
        if len(grads) != len(params) or any(p.device.type != "cpu" for p in params):
            raise ValueError("NumpyStep needs a model on the CPU and one gradient a parameter")
        views = {id(p): (p.detach().numpy(), g) for p, g in zip(params, grads, strict=True)}

        def arrays(layer: nn.Linear) -> _Layer:
            (w, dw), (b, db) = views[id(layer.weight)], views[id(layer.bias)]
            return w, b, dw, db

        encoder, decoder = _layers(model)
        self.encoder = [arrays(x) for x in encoder]
        self.decoder = [arrays(x) for x in decoder]
        self.heads = [arrays(model.mean_head), arrays(model.logvar_head)]
        self.latent_dim = model.latent_dim
        self.std_floor = np.float32(model.std_floor)
        n, horizon, self.dim = trajectories.shape
        self.n, self.horizon = n, horizon
        self.rows = np.ascontiguousarray(trajectories, dtype=np.float32).reshape(n * horizon, -1)
        self.rewards = np.asarray(rewards, dtype=np.float32)
        self.weights = weights
        self.batch_size, self.obs_max, self.n_targets = batch_size, obs_max, n_targets
        with torch.no_grad():
            grid = torch.linspace(0.0, 1.0, horizon)  # sample_batch's times
            self.time_inputs = model._time(grid[:, None]).numpy()  # (T, 1 + time_features)
            self.reward_inputs = model._reward(torch.as_tensor(self.rewards)[:, None]).numpy()
            self.basis = (
                model.grid_basis(horizon, torch.device("cpu"), torch.float32).numpy()
                if model.decoder_basis
                else None
            )

    def _draw(
        self, generator: torch.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``sample_batch``'s draws, in its order: entries (B,), observation times (B, obs_max),
        observation counts (B,), target times (B, n_targets)."""
        B, k = self.batch_size, self.obs_max
        if self.weights is None:
            idx = torch.randint(self.n, (B,), generator=generator)
        else:
            idx = torch.multinomial(self.weights, B, replacement=True, generator=generator)
        obs = torch.randint(self.horizon, (B, k), generator=generator)
        count = torch.randint(1, k + 1, (B, 1), generator=generator)
        if self.n_targets >= self.horizon:
            targets = np.broadcast_to(np.arange(self.horizon), (B, self.horizon))
        else:
            targets = torch.randint(self.horizon, (B, self.n_targets), generator=generator).numpy()
        return idx.numpy(), obs.numpy(), count.numpy()[:, 0], targets

    def __call__(self, generator: torch.Generator, beta: float) -> tuple[float, float, float]:
        """Draw a batch, write the gradient of its total loss; (total, mean NLL a target point,
        mean KL), as :meth:`RCNMP.loss`."""
        idx, obs, count, targets = self._draw(generator)
        B, L, d, T = self.batch_size, self.latent_dim, self.dim, self.horizon
        # encoder, on the observations in use, packed sample by sample (each has one or more)
        times = obs[np.arange(self.obs_max)[None, :] < count[:, None]]
        owner = np.repeat(idx, count)
        x = np.concatenate(
            [
                self.time_inputs[times],
                self.rewards[owner][:, None],
                self.rows[owner * T + times],
            ],
            axis=1,
        )
        enc = _forward(self.encoder, x, relu_last=True)
        share = (1.0 / count).astype(np.float32)[:, None]  # each observation's weight in its mean
        starts = np.cumsum(count) - count
        pooled = np.add.reduceat(enc[-1], starts, axis=0) * share
        heads = [_forward([head], pooled, relu_last=False) for head in self.heads]
        mu, logvar = (acts[-1] for acts in heads)
        eps = torch.randn((B, L), generator=generator).numpy()
        std_z = np.exp(0.5 * logvar)
        z = mu + std_z * eps
        # decoder: the basis decoder's weights once a sample, or the MLP at every target point
        reward = self.reward_inputs[idx]
        n_t = targets.shape[1]
        if self.basis is not None:
            phi = self.basis[targets]  # (B, n_t, K)
            dec = _forward(self.decoder, np.concatenate([z, reward], axis=1), relu_last=False)
            out = phi @ dec[-1].reshape(B, 2 * d, -1).transpose(0, 2, 1)  # (B, n_t, 2d)
        else:
            inputs = np.concatenate(
                [
                    np.repeat(z, n_t, axis=0),
                    self.time_inputs[targets.reshape(-1)],
                    np.repeat(reward, n_t, axis=0),
                ],
                axis=1,
            )
            dec = _forward(self.decoder, inputs, relu_last=False)
            out = dec[-1].reshape(B, n_t, 2 * d)
        y = self.rows[(idx * T)[:, None] + targets]  # (B, n_t, d)
        mean, raw_std = out[..., :d], out[..., d:]
        softplus = np.logaddexp(np.float32(0.0), raw_std)
        std = softplus + self.std_floor
        inv_std = 1.0 / std
        err = (y - mean) * inv_std
        err2 = err * err
        per_point = np.float32(1.0 / (B * n_t))
        nll = float((0.5 * err2 + np.log(std)).sum() * per_point) + _HALF_LOG_2PI * d
        var_z = std_z * std_z
        kl = float(0.5 * (mu * mu + var_z - 1.0 - logvar).sum() / B)
        # backward; sigmoid(a) = exp(a - softplus(a)), which cannot overflow
        d_mean = err * inv_std * -per_point
        d_raw = (1.0 - err2) * inv_std * np.exp(raw_std - softplus) * per_point
        d_out = np.concatenate([d_mean, d_raw], axis=-1)
        if self.basis is not None:
            d_dec = (d_out.transpose(0, 2, 1) @ phi).reshape(B, -1)  # (B, 2d K)
            d_z = _backward(self.decoder, dec, d_dec, relu_last=False)[:, :L]
        else:
            d_in = _backward(self.decoder, dec, d_out.reshape(B * n_t, -1), relu_last=False)
            d_z = d_in[:, :L].reshape(B, n_t, L).sum(1)
        d_mu = d_z + np.float32(beta / B) * mu
        d_logvar = d_z * eps * (0.5 * std_z) + np.float32(0.5 * beta / B) * (var_z - 1.0)
        d_pooled = sum(
            _backward([head], acts, grad, relu_last=False)
            for head, acts, grad in zip(self.heads, heads, (d_mu, d_logvar), strict=True)
        )
        _backward(self.encoder, enc, np.repeat(d_pooled * share, count, axis=0), True, False)
        return nll + beta * kl, nll, kl
