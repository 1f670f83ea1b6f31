"""The RC-NMP network: a Neural Process over trajectories conditioned on reward (paper III).

- Encoder: a shared MLP maps each observation ``(t, r, y_t)`` to a representation; the
  representations of a sample's observations are averaged; two linear heads give the mean and
  log-variance of the latent ``z``.
- Decoder: an MLP maps ``(z, t, r)`` to the mean and standard deviation (softplus plus a floor) of
  ``y_t``. ``z`` may differ per time point, which is how crossover decodes (temporal blending).
- Time features (not in the paper, off by default): ``t`` can be given to both networks together
  with ``time_features`` Gaussian bumps centred evenly on ``[0, 1]``; a ReLU MLP fed the bare
  scalar ``t`` needs many steps to bend its output in time, bumps make that a linear readout.
- Loss: Gaussian negative log-likelihood of the targets plus ``beta * KL(q(z | O, r) || N(0, I))``
  (paper eq. 2).

Times are normalized to ``[0, 1]``; rewards are normalized by the optimizer (see
:mod:`rcnmp_opt.optimizer`). The module is only an ``nn.Module``: sampling of training batches is
in :func:`sample_batch`, and training is driven by the optimizer.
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
    """

    obs_t: torch.Tensor
    obs_y: torch.Tensor
    obs_mask: torch.Tensor
    reward: torch.Tensor
    target_t: torch.Tensor
    target_y: torch.Tensor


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
    ) -> None:
        super().__init__()
        if dim < 1 or latent_dim < 1:
            raise ValueError(f"dim and latent_dim must be positive, got {dim}, {latent_dim}")
        if time_features < 0 or time_features == 1:
            raise ValueError(f"time_features must be 0 or at least 2, got {time_features}")
        if not encoder_layers or not decoder_layers:
            raise ValueError("encoder_layers and decoder_layers need at least one hidden layer")
        self.dim, self.latent_dim, self.std_floor = dim, latent_dim, std_floor
        self.time_features = time_features
        n_t = 1 + time_features
        self.encoder = _mlp([1 + n_t + dim, *encoder_layers])
        self.mean_head = nn.Linear(encoder_layers[-1], latent_dim)
        self.logvar_head = nn.Linear(encoder_layers[-1], latent_dim)
        self.decoder = nn.Sequential(
            _mlp([latent_dim + 1 + n_t, *decoder_layers]), nn.Linear(decoder_layers[-1], 2 * dim)
        )

    def _time(self, t: torch.Tensor) -> torch.Tensor:
        """Time input (..., 1) -> (..., 1 + time_features): ``t`` and its Gaussian bumps."""
        if not self.time_features:
            return t
        # computed here, not stored: a buffer would be left uninitialized by ``to_empty``
        centres = torch.linspace(0.0, 1.0, self.time_features, device=t.device, dtype=t.dtype)
        width = 1.0 / (self.time_features - 1)
        bumps = torch.exp(-0.5 * ((t - centres) / width) ** 2)
        return torch.cat([t, bumps], dim=-1)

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
        self, z: torch.Tensor, t: torch.Tensor, reward: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and std of ``y_t``, each of shape (B, n_t, d).

        Args:
            z: (B, L), one latent per sample, or (B, n_t, L), one per time point (crossover).
            t: (n_t,) times shared by the batch, or (B, n_t, 1).
            reward: (B, 1) normalized reward condition.
        """
        B = z.shape[0]
        if t.ndim == 1:
            t = t[None, :, None].expand(B, -1, -1)
        n_t = t.shape[1]
        if z.ndim == 2:
            z = z[:, None, :].expand(-1, n_t, -1)
        r = reward[:, None, :].expand(-1, n_t, -1)
        out = self.decoder(torch.cat([z, self._time(t), r], dim=-1))
        mean, raw_std = out.split(self.dim, dim=-1)
        return mean, F.softplus(raw_std) + self.std_floor

    def loss(
        self, batch: TrainingBatch, beta: float, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Total loss, mean NLL per target point and mean KL, all scalars (paper eq. 2)."""
        mu, logvar = self.encode(batch.obs_t, batch.obs_y, batch.reward, batch.obs_mask)
        eps = torch.randn(mu.shape, generator=generator, device=mu.device, dtype=mu.dtype)
        z = mu + torch.exp(0.5 * logvar) * eps  # reparameterization
        mean, std = self.decode(z, batch.target_t, batch.reward)
        nll = 0.5 * (((batch.target_y - mean) / std) ** 2) + torch.log(std) + _HALF_LOG_2PI
        nll = nll.sum(-1).mean(-1)  # (B,): per target point, summed over dimensions
        kl = 0.5 * (mu.pow(2) + logvar.exp() - 1.0 - logvar).sum(-1)  # KL(q || N(0, I))
        nll, kl = nll.mean(), kl.mean()
        return nll + beta * kl, nll.detach(), kl.detach()


_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


def init_weights(module: nn.Module, generator: torch.Generator) -> None:
    """(Re)initialize every ``nn.Linear`` of ``module`` with ``generator`` (PyTorch's default
    uniform scheme), so that building a model never touches torch's global random state."""
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, nn.Linear):
                bound = 1.0 / math.sqrt(m.in_features)
                m.weight.copy_(torch.rand(m.weight.shape, generator=generator) * 2 - 1).mul_(bound)
                m.bias.copy_(torch.rand(m.bias.shape, generator=generator) * 2 - 1).mul_(bound)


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
    traj = trajectories[idx]  # (B, T, d)
    obs_idx = torch.randint(T, (batch_size, obs_max), generator=generator)
    n_obs = torch.randint(1, obs_max + 1, (batch_size, 1), generator=generator)
    obs_mask = (torch.arange(obs_max)[None, :] < n_obs).to(trajectories.dtype)
    if n_targets >= T:
        tgt_idx = torch.arange(T).expand(batch_size, T)
    else:
        tgt_idx = torch.randint(T, (batch_size, n_targets), generator=generator)
    rows = torch.arange(batch_size)[:, None]
    return TrainingBatch(
        obs_t=times[obs_idx][..., None],
        obs_y=traj[rows, obs_idx],
        obs_mask=obs_mask,
        reward=rewards[idx][:, None],
        target_t=times[tgt_idx][..., None],
        target_y=traj[rows, tgt_idx],
    )
