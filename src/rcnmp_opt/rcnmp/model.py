"""The RC-NMP network: a Neural Process over trajectories conditioned on reward (paper III).

- Encoder: a shared MLP maps each observation ``(t, r, y_t)`` to a representation; the
  representations of a sample's observations are averaged; two linear heads give the mean and
  log-variance of the latent ``z``.
- Decoder: an MLP maps ``(z, t, r)`` to the mean and standard deviation (softplus plus a floor) of
  ``y_t``. ``z`` may differ per time point, which is how crossover decodes (temporal blending).
- Time features (not in the paper, off by default): ``t`` can be given to both networks together
  with ``time_features`` Gaussian bumps centred evenly on ``[0, 1]``; a ReLU MLP fed the bare
  scalar ``t`` needs many steps to bend its output in time, bumps make that a linear readout.
- Basis decoder (not in the paper, RC-NMP+ default): with ``decoder_basis = K > 0`` the decoder
  MLP maps ``(z, r)`` to the weights of ``K`` normalized Gaussian bumps of time per output (mean
  and raw std of every dimension), and ``y_t`` is the bumps at ``t`` times those weights. The
  output is linear in fixed smooth functions of time, so a trajectory is reproduced in a few
  hundred steps where the MLP of the bare ``t`` needs thousands (its spectral bias), and one
  decoder pass per sample serves every time point. A per-time ``z`` (crossover) still works:
  the weights are taken at each time point from that point's ``z``.
- Reward features (not in the paper, RC-NMP+ default): the decoder's reward input can be given
  with ``reward_features`` Gaussian bumps of ``r`` besides ``r``. Rank conditions of a buffer
  of N entries lie 1 / (N - 1) apart and the decoder must map neighbouring ones to unrelated
  trajectories; from the bare scalar an MLP learns such a sharp function slowly, from bumps it
  is a linear readout.
- Loss: Gaussian negative log-likelihood of the targets plus ``beta * KL(q(z | O, r) || N(0, I))``
  (paper eq. 2).

Times are normalized to ``[0, 1]``; rewards are normalized by the optimizer (see
:mod:`rcnmp_opt.rcnmp.optimizer`). The module is only an ``nn.Module``: sampling of training batches
is in :func:`sample_batch`, and training is driven by the optimizer.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["RCNMP", "TrainingBatch", "init_weights", "sample_batch"]


def _mlp(sizes: Sequence[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class TrainingBatch(NamedTuple):
    """A mini-batch of B samples (observation and target sets).

    Attributes:
        obs_t: shape (B, n_obs, 1), observation times.
        obs_y: shape (B, n_obs, d), observation values.
        obs_mask: shape (B, n_obs), 1.0 for the observations in use (at least one per sample).
        reward: shape (B, 1), normalized reward of each sample's trajectory.
        target_t: shape (B, n_target, 1), target times.
        target_y: shape (B, n_target, d), target values.
        target_index: shape (B, n_target), the target times' indices in the grid of ``T``
            evenly spaced times on [0, 1] they were drawn from, or None (times off the grid).
    """

    obs_t: torch.Tensor
    obs_y: torch.Tensor
    obs_mask: torch.Tensor
    reward: torch.Tensor
    target_t: torch.Tensor
    target_y: torch.Tensor
    target_index: torch.Tensor | None = None

    def to(self, device: torch.device) -> TrainingBatch:
        """The batch on ``device``."""
        index = self.target_index
        return TrainingBatch(
            self.obs_t.to(device),
            self.obs_y.to(device),
            self.obs_mask.to(device),
            self.reward.to(device),
            self.target_t.to(device),
            self.target_y.to(device),
            None if index is None else index.to(device),
        )


class RCNMP(nn.Module):
    """Reward-conditioned Neural Movement Primitive.

    Args:
        dim: task-space dimensions ``d``.
        latent_dim: size of ``z``.
        encoder_layers: hidden sizes of the shared observation encoder.
        decoder_layers: hidden sizes of the decoder.
        std_floor: lower bound added to the predicted standard deviation (trajectory units).
        time_features: Gaussian bumps of ``t`` added to the networks' time input (0: the bare
            ``t`` only, as in the paper); bump ``k`` is ``exp(-(t - c_k)^2 / (2 w^2))`` with
            centres ``c_k`` evenly on [0, 1] and ``w`` their spacing.
        decoder_basis: 0 (the paper's decoder of ``(z, t, r)``) or the number ``K >= 2`` of
            normalized Gaussian bumps of time (centres evenly on [0, 1], width their spacing,
            summing to one at every ``t``) whose weights the decoder computes from ``(z, r)``.
        reward_features: Gaussian bumps of the reward condition added to the decoder's input
            (0: the bare ``r``, as in the paper), laid out like the time bumps.

    >>> model = RCNMP(dim=2, latent_dim=4, encoder_layers=(16,), decoder_layers=(16,))
    >>> z = torch.zeros(3, 4)
    >>> mean, std = model.decode(z, torch.linspace(0, 1, 50), torch.ones(3, 1))
    >>> tuple(mean.shape), bool((std > 0).all())
    ((3, 50, 2), True)
    """

    def __init__(
        self,
        dim: int,
        latent_dim: int = 16,
        encoder_layers: Sequence[int] = (128, 128, 64, 32, 16),
        decoder_layers: Sequence[int] = (128, 128, 64, 32),
        std_floor: float = 1e-3,
        time_features: int = 0,
        decoder_basis: int = 0,
        reward_features: int = 0,
    ) -> None:
        super().__init__()
        if dim < 1 or latent_dim < 1:
            raise ValueError(f"dim and latent_dim must be positive, got {dim}, {latent_dim}")
        counts = dict(
            time_features=time_features,
            decoder_basis=decoder_basis,
            reward_features=reward_features,
        )
        for name, count in counts.items():  # numbers of bumps
            if count < 0 or count == 1:
                raise ValueError(f"{name} must be 0 or at least 2, got {count}")
        if decoder_basis and time_features:
            raise ValueError("time_features feed the time input, which decoder_basis removes")
        if not encoder_layers or not decoder_layers:
            raise ValueError("encoder_layers and decoder_layers need at least one hidden layer")
        self.dim, self.latent_dim, self.std_floor = dim, latent_dim, std_floor
        self.time_features, self.decoder_basis = time_features, decoder_basis
        self.reward_features = reward_features
        n_t, n_r = 1 + time_features, 1 + reward_features
        self.encoder = _mlp([1 + n_t + dim, *encoder_layers])
        self.mean_head = nn.Linear(encoder_layers[-1], latent_dim)
        self.logvar_head = nn.Linear(encoder_layers[-1], latent_dim)
        dec_in, dec_out = latent_dim + n_r + n_t, 2 * dim
        if decoder_basis:
            dec_in, dec_out = latent_dim + n_r, 2 * dim * decoder_basis
        self.decoder = nn.Sequential(
            _mlp([dec_in, *decoder_layers]), nn.Linear(decoder_layers[-1], dec_out)
        )
        self._grid_bases: dict[tuple[int, str, torch.dtype], torch.Tensor] = {}

    def _time(self, t: torch.Tensor) -> torch.Tensor:
        """Time input (..., 1) -> (..., 1 + time_features): ``t`` and its Gaussian bumps."""
        return _with_bumps(t, self.time_features)

    def _reward(self, r: torch.Tensor) -> torch.Tensor:
        """Decoder's reward input (..., 1) -> (..., 1 + reward_features)."""
        return _with_bumps(r, self.reward_features)

    def basis(self, t: torch.Tensor) -> torch.Tensor:
        """Decoder bumps of times ``t`` (...,) -> (..., decoder_basis), each row summing to 1."""
        phi = _bumps(t[..., None], self.decoder_basis)
        return phi / phi.sum(-1, keepdim=True)

    def grid_basis(self, horizon: int, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
        """:meth:`basis` of ``horizon`` evenly spaced times on [0, 1], shape (horizon, K),
        computed once per horizon, device and dtype (training looks its targets up in it)."""
        key = (horizon, str(device), dtype)
        if key not in self._grid_bases:
            with torch.no_grad():
                grid = torch.linspace(0.0, 1.0, horizon, device=device, dtype=dtype)
                self._grid_bases[key] = self.basis(grid)
        return self._grid_bases[key]

    def target_basis(self, batch: TrainingBatch, horizon: int | None = None) -> torch.Tensor:
        """The basis decoder's bumps of the batch's target times, (B, n_target, K): looked up
        in :meth:`grid_basis` when ``horizon`` and ``batch.target_index`` are given, else
        computed (the same values)."""
        t = batch.target_t
        if horizon is not None and batch.target_index is not None:
            return take_rows(self.grid_basis(horizon, t.device, t.dtype), batch.target_index)
        return self.basis(t[..., 0])

    def encode(
        self,
        obs_t: torch.Tensor,
        obs_y: torch.Tensor,
        reward: torch.Tensor,
        obs_mask: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior ``q(z | O, r)``: mean and log-variance, each of shape (B, L).

        Args:
            obs_t: (B, n, 1) times; obs_y: (B, n, d) values; reward: (B, 1);
            obs_mask: (B, n), which observations count (default: all).
        """
        r = reward[:, None, :].expand(-1, obs_t.shape[1], -1)
        h = self.encoder(torch.cat([self._time(obs_t), r, obs_y], dim=-1))  # (B, n, H)
        if obs_mask is None:
            h = h.mean(dim=1)
        else:
            m = obs_mask[..., None]
            h = (h * m).sum(dim=1) / m.sum(dim=1).clamp_min(1.0)
        return self.mean_head(h), self.logvar_head(h)

    def decode(
        self,
        z: torch.Tensor,
        t: torch.Tensor,
        reward: torch.Tensor,
        phi: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and std of ``y_t``, each of shape (B, n_t, d).

        Args:
            z: (B, L), one latent per sample, or (B, n_t, L), one per time point (crossover).
            t: (n_t,) times shared by the batch, or (B, n_t, 1).
            reward: (B, 1) normalized reward condition.
            phi: (B, n_t, K), the basis decoder's bumps of ``t`` when already known.
        """
        B = z.shape[0]
        if t.ndim == 1:
            t = t[None, :, None].expand(B, -1, -1)
        n_t = t.shape[1]
        if self.decoder_basis:
            return self._decode_basis(z, self.basis(t[..., 0]) if phi is None else phi, reward)
        if z.ndim == 2:
            z = z[:, None, :].expand(-1, n_t, -1)
        r = self._reward(reward)[:, None, :].expand(-1, n_t, -1)
        out = self.decoder(torch.cat([z, self._time(t), r], dim=-1))
        mean, raw_std = out.split(self.dim, dim=-1)
        return mean, F.softplus(raw_std) + self.std_floor

    def _decode_basis(
        self, z: torch.Tensor, phi: torch.Tensor, reward: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        B, n_t, K = phi.shape  # phi: the bumps of the target times
        reward = self._reward(reward)
        if z.ndim == 2:  # one decoder pass per sample, shared by its time points
            w = self.decoder(torch.cat([z, reward], dim=-1)).view(B, 2 * self.dim, K)
            out = torch.bmm(phi, w.transpose(1, 2))  # "bnk,bck->bnc", without einsum's parsing
        else:  # per-time latents: the weights of each time point from its own z
            r = reward[:, None, :].expand(-1, n_t, -1)
            w = self.decoder(torch.cat([z, r], dim=-1)).view(B, n_t, 2 * self.dim, K)
            out = torch.einsum("bnk,bnck->bnc", phi, w)
        mean, raw_std = out.split(self.dim, dim=-1)
        return mean, F.softplus(raw_std) + self.std_floor

    def loss(
        self,
        batch: TrainingBatch,
        beta: float,
        generator: torch.Generator | None = None,
        horizon: int | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Total loss, mean NLL per target point and mean KL, all scalars (paper eq. 2).
        ``horizon``: the grid's length ``T`` of ``batch.target_index`` (the basis decoder then
        looks its bumps up instead of computing them; the values are the same)."""
        mu, logvar = self.encode(batch.obs_t, batch.obs_y, batch.reward, batch.obs_mask)
        eps = torch.randn(mu.shape, generator=generator, device=mu.device, dtype=mu.dtype)
        z = mu + torch.exp(0.5 * logvar) * eps  # reparameterization
        phi = self.target_basis(batch, horizon) if self.decoder_basis else None
        mean, std = self.decode(z, batch.target_t, batch.reward, phi)
        nll = 0.5 * (((batch.target_y - mean) / std) ** 2) + torch.log(std) + _HALF_LOG_2PI
        nll = nll.sum(-1).mean(-1)  # (B,): per target point, summed over dimensions
        kl = 0.5 * (mu.pow(2) + logvar.exp() - 1.0 - logvar).sum(-1)  # KL(q || N(0, I))
        nll, kl = nll.mean(), kl.mean()
        return nll + beta * kl, nll.detach(), kl.detach()


_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


BUMP_FLOOR = 1e-30
"""Bump values below this are exactly zero (:func:`_bumps`)."""


def _bumps(x: torch.Tensor, n: int) -> torch.Tensor:
    """``n >= 2`` Gaussian bumps of ``x`` (..., 1), centres evenly on [0, 1] and width their
    spacing -> (..., n). Computed on the fly, not stored: a buffer would be left uninitialized
    by ``to_empty``.

    Values below :data:`BUMP_FLOOR` are set to zero: 13 to 14 widths from a centre a bump is
    a subnormal float, which the CPU multiplies many times slower (4 % of the 32-bump basis on
    200 time points, and the batched product of the basis decoder took ten times as long with
    them, ``docs/benchmarks.md``). Every row holds a bump of at least 0.88 (the nearest
    centre), so zeroing the tiny ones changes no float32 result the network computes from them."""
    centres = torch.linspace(0.0, 1.0, n, device=x.device, dtype=x.dtype)
    bumps = torch.exp(-0.5 * ((x - centres) * (n - 1)) ** 2)
    return bumps.masked_fill(bumps < BUMP_FLOOR, 0.0)


def _with_bumps(x: torch.Tensor, n: int) -> torch.Tensor:
    """``x`` (..., 1) and its ``n`` bumps (:func:`_bumps`) -> (..., 1 + n); ``x`` alone when
    ``n`` is 0."""
    return torch.cat([x, _bumps(x, n)], dim=-1) if n else x


def init_weights(module: nn.Module, generator: torch.Generator) -> None:
    """(Re)initialize every ``nn.Linear`` of ``module`` with ``generator`` (PyTorch's default
    uniform scheme), so that building a model never touches torch's global random state."""
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, nn.Linear):
                bound = 1.0 / math.sqrt(m.in_features)
                m.weight.copy_(torch.rand(m.weight.shape, generator=generator) * 2 - 1).mul_(bound)
                m.bias.copy_(torch.rand(m.bias.shape, generator=generator) * 2 - 1).mul_(bound)


def take_rows(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``x[index]`` for an integer ``index`` of any shape, by ``index_select`` (the same values;
    PyTorch's advanced indexing took two to five times as long on these small tensors)."""
    return x.index_select(0, index.reshape(-1)).view(*index.shape, *x.shape[1:])


def _along_time(traj: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``traj[b, index[b, j]]`` (B, n, d) of ``traj`` (B, T, d) and ``index`` (B, n)."""
    return traj.gather(1, index[..., None].expand(-1, -1, traj.shape[-1]))


def sample_batch(
    trajectories: torch.Tensor,
    rewards: torch.Tensor,
    batch_size: int,
    obs_max: int,
    n_targets: int,
    generator: torch.Generator,
    weights: torch.Tensor | None = None,
) -> TrainingBatch:
    """Draw a training batch, vectorized over samples (no Python loop).

    Each sample picks a trajectory (with probability proportional to ``weights``, uniform by
    default), between 1 and ``obs_max`` observation points and ``n_targets`` target points, all
    at random time indices.

    Args:
        trajectories: (N, T, d) training trajectories.
        rewards: (N,) their normalized rewards.
        batch_size: samples ``B``.
        obs_max: most observations per sample.
        n_targets: target points per sample (``T`` or more means every time point).
        generator: torch random generator.
        weights: (N,) non-negative sampling weights, or None.
    """
    N, T, _ = trajectories.shape
    if weights is None:
        idx = torch.randint(N, (batch_size,), generator=generator)
    else:
        idx = torch.multinomial(weights, batch_size, replacement=True, generator=generator)
    times = torch.linspace(0.0, 1.0, T, dtype=trajectories.dtype)
    traj = trajectories.index_select(0, idx)  # (B, T, d)
    obs_idx = torch.randint(T, (batch_size, obs_max), generator=generator)
    n_obs = torch.randint(1, obs_max + 1, (batch_size, 1), generator=generator)
    obs_mask = (torch.arange(obs_max)[None, :] < n_obs).to(trajectories.dtype)
    if n_targets >= T:
        tgt_idx = torch.arange(T).expand(batch_size, T)
    else:
        tgt_idx = torch.randint(T, (batch_size, n_targets), generator=generator)
    return TrainingBatch(
        obs_t=take_rows(times, obs_idx)[..., None],
        obs_y=_along_time(traj, obs_idx),
        obs_mask=obs_mask,
        reward=take_rows(rewards, idx)[:, None],
        target_t=take_rows(times, tgt_idx)[..., None],
        target_y=_along_time(traj, tgt_idx),
        target_index=tgt_idx,
    )
