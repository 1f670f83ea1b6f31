"""The training loss and its gradients, derived by hand: :meth:`RCNMP.loss` without autograd.

A training step on the CPU is mostly overhead, not arithmetic: the networks are small (a
mini-batch of 32 samples, 5 observations each) and autograd records and replays a node for every
one of the forward pass's tensor operations. :func:`loss_and_grad` computes the same loss (paper
eq. 2: the Gaussian negative log-likelihood of the targets plus ``beta`` times the KL term) and
writes its gradient into every parameter's ``.grad``, with the chain rule written out layer by
layer:

- each linear layer ``y = x W^T + b`` passes back ``dx = dy W`` and stores ``dW = dy^T x``,
  ``db = sum(dy)``; a ReLU passes ``dy`` where its output is positive;
- the encoder runs only on the observations a sample uses (its mask), not on the padding, and
  averages them with one ``index_add``;
- the reparameterized latent ``z = mu + exp(logvar / 2) eps`` gives ``dmu = dz`` and
  ``dlogvar = dz eps exp(logvar / 2) / 2``, plus the KL term's own ``beta mu / B`` and
  ``beta (exp(logvar) - 1) / (2 B)``;
- the Gaussian NLL of a target ``y`` with mean ``m`` and std ``s = softplus(a) + floor`` gives
  ``dm = -(y - m) / s^2`` and ``da = (1 - ((y - m) / s)^2) / s * sigmoid(a)``, each over the
  number of target points.

The values agree with autograd's to float32 rounding (``tests/test_gradients.py`` checks every
parameter of every decoder variant against ``RCNMP.loss`` and ``backward``); the random draws are
the same, in the same order. ``training.gradients="autograd"`` keeps the autograd path, which is
what this module is tested against; ``docs/method.md`` ("The cost of a generation") has the
timings.
"""

from __future__ import annotations

from typing import cast

import torch
from torch import nn

from rcnmp_opt.rcnmp.model import _HALF_LOG_2PI, RCNMP, TrainingBatch

__all__ = ["loss_and_grad"]


def _layers(model: RCNMP) -> tuple[list[nn.Linear], list[nn.Linear]]:
    """The encoder's and the decoder's linear layers, in order (``model.py``'s layout: the encoder
    an MLP with a ReLU after every layer, the decoder an MLP and a last linear layer); read from
    the direct children, since walking ``modules()`` twice a step cost 2 % of it."""
    encoder = [m for m in model.encoder if isinstance(m, nn.Linear)]
    mlp, last = cast(nn.Sequential, model.decoder[0]), cast(nn.Linear, model.decoder[1])
    return encoder, [*(m for m in mlp if isinstance(m, nn.Linear)), last]


def _forward(layers: list[nn.Linear], x: torch.Tensor, relu_last: bool) -> list[torch.Tensor]:
    """The inputs of every layer and the last output: ``[x, h_1, ..., h_n]``."""
    acts = [x]
    for i, layer in enumerate(layers):
        x = torch.addmm(layer.bias, x, layer.weight.t())
        if relu_last or i < len(layers) - 1:
            x = x.clamp_min_(0.0)
        acts.append(x)
    return acts


def _backward(
    layers: list[nn.Linear],
    acts: list[torch.Tensor],
    grad: torch.Tensor,
    relu_last: bool,
    input_grad: bool,
) -> torch.Tensor | None:
    """Store every layer's weight and bias gradients from the gradient ``grad`` of the last
    output; the gradient of the input ``acts[0]`` if ``input_grad``."""
    for i in range(len(layers) - 1, -1, -1):
        layer = layers[i]
        if relu_last or i < len(layers) - 1:  # ReLU: the gradient where the output is positive
            grad = torch.ops.aten.threshold_backward(grad, acts[i + 1], 0.0)
        layer.weight.grad = grad.t().mm(acts[i])
        layer.bias.grad = grad.sum(0)
        if i or input_grad:
            grad = grad.mm(layer.weight)
    return grad if input_grad else None


@torch.no_grad()
def loss_and_grad(
    model: RCNMP,
    batch: TrainingBatch,
    beta: float,
    generator: torch.Generator | None = None,
    horizon: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:meth:`RCNMP.loss` (total loss, mean NLL per target point, mean KL; the same arguments and
    the same random draw) with the gradient of the total set as every parameter's ``.grad``."""
    B, n_obs, d = batch.obs_y.shape
    L = model.latent_dim
    # encoder, on the observations in use: row k of the packed batch belongs to sample owner[k]
    rows = batch.obs_mask.reshape(-1).nonzero().squeeze(1)
    owner = torch.div(rows, n_obs, rounding_mode="floor")
    reward_obs = batch.reward[:, None, :].expand(-1, n_obs, -1)
    x = torch.cat([model._time(batch.obs_t), reward_obs, batch.obs_y], dim=-1)
    x = x.reshape(B * n_obs, -1).index_select(0, rows)
    encoder, decoder = _layers(model)
    enc = _forward(encoder, x, relu_last=True)
    count = batch.obs_mask.sum(1).clamp_min(1.0)
    share = count.reciprocal().index_select(0, owner)[:, None]  # each row's weight in its mean
    pooled = torch.zeros(B, enc[-1].shape[1], dtype=x.dtype, device=x.device)
    pooled.index_add_(0, owner, enc[-1] * share)
    heads = (model.mean_head, model.logvar_head)
    mu, logvar = (torch.addmm(h.bias, pooled, h.weight.t()) for h in heads)
    eps = torch.randn(mu.shape, generator=generator, device=mu.device, dtype=mu.dtype)
    std_z = torch.exp(0.5 * logvar)
    z = torch.addcmul(mu, std_z, eps)
    # decoder: the basis decoder's weights once a sample, or the MLP at every target point
    reward = model._reward(batch.reward)
    n_t = batch.target_t.shape[1]
    phi = None
    if model.decoder_basis:
        phi = model.target_basis(batch, horizon)
        dec = _forward(decoder, torch.cat([z, reward], dim=-1), relu_last=False)
        out = torch.bmm(phi, dec[-1].view(B, 2 * d, -1).transpose(1, 2))  # (B, n_t, 2d)
    else:
        inputs = [
            z[:, None, :].expand(-1, n_t, -1),
            model._time(batch.target_t),
            reward[:, None, :].expand(-1, n_t, -1),
        ]
        dec = _forward(decoder, torch.cat(inputs, dim=-1).reshape(B * n_t, -1), relu_last=False)
        out = dec[-1].view(B, n_t, 2 * d)
    mean, raw_std = out[..., :d], out[..., d:]
    std = nn.functional.softplus(raw_std) + model.std_floor
    err = (batch.target_y - mean) / std
    per_point = 1.0 / (B * n_t)
    nll = (0.5 * err.square() + torch.log(std)).sum() * per_point + _HALF_LOG_2PI * d
    var_z = std_z.square()
    kl = 0.5 * (mu.square() + var_z - 1.0 - logvar).sum() / B
    # backward
    d_mean = err / std * -per_point
    d_raw = (1.0 - err.square()) / std * torch.sigmoid(raw_std) * per_point
    d_out = torch.cat([d_mean, d_raw], dim=-1)  # (B, n_t, 2d)
    if phi is not None:
        d_dec = torch.bmm(d_out.transpose(1, 2), phi).reshape(B, -1)  # (B, 2d K)
        d_in = _backward(decoder, dec, d_dec, relu_last=False, input_grad=True)
        assert d_in is not None
        d_z = d_in[:, :L]
    else:
        d_in = _backward(decoder, dec, d_out.reshape(B * n_t, -1), relu_last=False, input_grad=True)
        assert d_in is not None
        d_z = d_in[:, :L].reshape(B, n_t, L).sum(1)
    d_mu = d_z + (beta / B) * mu
    d_logvar = d_z * eps * (0.5 * std_z) + (0.5 * beta / B) * (var_z - 1.0)
    d_pooled = torch.zeros_like(pooled)
    for head, grad in zip(heads, (d_mu, d_logvar), strict=True):
        head.weight.grad = grad.t().mm(pooled)
        head.bias.grad = grad.sum(0)
        d_pooled.addmm_(grad, head.weight)
    _backward(encoder, enc, d_pooled.index_select(0, owner) * share, True, input_grad=False)
    return nll + beta * kl, nll, kl
