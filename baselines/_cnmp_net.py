"""The deterministic CNMP network (Seker et al. 2019, "Conditional Neural Movement Primitives").

- Encoder: an MLP maps each observation point ``(t, [c], y_t)`` (time, optional condition inputs
  ``c`` such as task parameters, value) to a representation ``r_i``.
- Aggregation: the representations of a sample's observations are averaged (masked, so that
  samples of one batch may hold different numbers of observations). The representation is a
  deterministic function of the observations: there is no latent to sample, so one observation
  set gives one predicted trajectory (what RC-NMP's paper IV.A contrasts with).
- Decoder: an MLP maps ``(r, t, [c])`` to the mean and standard deviation (softplus plus a floor)
  of ``y_t``.
- Loss: Gaussian negative log-likelihood of the target points, optionally weighted per sample
  (ACNMP's advantage weighting needs per-sample weights).

Training batches are drawn vectorized (:func:`sample_batch`), with an explicit
``torch.Generator``; :func:`build_cnmp` constructs the network without touching the global torch
random state. Times are normalized to ``[0, 1]``.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from rcnmp_opt.core.optimizer import check_torch_optimizer_state

__all__ = [
    "CNMPBatch",
    "CNMPNet",
    "build_cnmp",
    "gaussian_nll",
    "init_weights",
    "load_optimizer_state",
    "module_state",
    "optimizer_state",
    "sample_batch",
    "train_steps",
]


def _mlp(sizes: Sequence[int], final_activation: bool) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if final_activation or i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class CNMPBatch(NamedTuple):
    """A mini-batch of B samples: an observation set and a target set per sample.

    Attributes:
        obs_x: shape (B, N, 1 + c): observation times (column 0) and condition inputs.
        obs_y: shape (B, N, d): observation values.
        obs_mask: shape (B, N): 1.0 for the observations in use (at least one per sample).
        target_x: shape (B, M, 1 + c): target times and condition inputs.
        target_y: shape (B, M, d): target values.
        traj_index: shape (B,), int64: the trajectory each sample was drawn from.
    """

    obs_x: torch.Tensor
    obs_y: torch.Tensor
    obs_mask: torch.Tensor
    target_x: torch.Tensor
    target_y: torch.Tensor
    traj_index: torch.Tensor


class CNMPNet(nn.Module):
    """Conditional Neural Movement Primitive with a deterministic representation.

    Args:
        dim: task-space dimensions ``d`` of ``y_t``.
        cond_dim: extra condition inputs per point (0: time only).
        encoder: hidden sizes of the encoder; the last one is the representation size.
        decoder: hidden sizes of the decoder (before the output layer of size ``2 d``).
        min_std: floor added to the predicted standard deviation, in the units of ``y``.

    >>> import torch
    >>> g = torch.Generator().manual_seed(0)
    >>> net = build_cnmp(1, encoder=(8, 8), decoder=(8,), generator=g)
    >>> mean, std = net(torch.zeros(2, 3, 1), torch.zeros(2, 3, 1), torch.ones(2, 3),
    ...                 torch.rand(2, 5, 1, generator=g))
    >>> mean.shape, bool((std >= net.min_std).all())
    (torch.Size([2, 5, 1]), True)
    """

    def __init__(
        self,
        dim: int,
        cond_dim: int = 0,
        encoder: Sequence[int] = (128, 128, 128),
        decoder: Sequence[int] = (128, 128),
        min_std: float = 0.01,
    ) -> None:
        super().__init__()
        if dim < 1 or cond_dim < 0:
            raise ValueError(f"need dim >= 1 and cond_dim >= 0, got dim={dim}, cond_dim={cond_dim}")
        if len(encoder) < 1 or len(decoder) < 1 or min(*encoder, *decoder) < 1:
            raise ValueError(
                f"encoder and decoder need at least one positive layer size, got {encoder}, "
                f"{decoder}"
            )
        if not min_std > 0:
            raise ValueError(f"min_std must be positive, got {min_std}")
        self.dim, self.cond_dim, self.min_std = int(dim), int(cond_dim), float(min_std)
        self.rep_size = int(encoder[-1])
        x_dim = 1 + self.cond_dim
        # Seker et al. 2019: the encoder's last layer is linear (the representation).
        self.encoder = _mlp([x_dim + self.dim, *encoder], final_activation=False)
        self.decoder = nn.Sequential(
            _mlp([self.rep_size + x_dim, *decoder], final_activation=True),
            nn.Linear(decoder[-1], 2 * self.dim),
        )

    def represent(
        self, obs_x: torch.Tensor, obs_y: torch.Tensor, obs_mask: torch.Tensor
    ) -> torch.Tensor:
        """The representation, shape (B, rep_size): masked mean of the encoded observations."""
        h = self.encoder(torch.cat([obs_x, obs_y], dim=-1))  # (B, N, R)
        w = obs_mask.to(h.dtype).unsqueeze(-1)
        return (h * w).sum(dim=1) / w.sum(dim=1).clamp_min(1.0)

    def decode(self, rep: torch.Tensor, query_x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and std, each shape (B, M, d), at query points ``query_x`` (B, M, 1 + c)."""
        rep = rep.unsqueeze(1).expand(-1, query_x.shape[1], -1)
        out = self.decoder(torch.cat([rep, query_x], dim=-1))
        mean, raw_std = out.split(self.dim, dim=-1)
        return mean, F.softplus(raw_std) + self.min_std

    def forward(
        self,
        obs_x: torch.Tensor,
        obs_y: torch.Tensor,
        obs_mask: torch.Tensor,
        query_x: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and std, each (B, M, d), given observations (B, N, ...), queries (B, M, 1 + c)."""
        return self.decode(self.represent(obs_x, obs_y, obs_mask), query_x)


def init_weights(module: nn.Module, generator: torch.Generator) -> None:
    """PyTorch's default ``nn.Linear`` initialisation, drawn from ``generator`` only."""
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, nn.Linear):
                nn.init.kaiming_uniform_(m.weight, a=math.sqrt(5), generator=generator)
                bound = 1.0 / math.sqrt(m.in_features)
                nn.init.uniform_(m.bias, -bound, bound, generator=generator)


def build_cnmp(
    dim: int,
    cond_dim: int = 0,
    encoder: Sequence[int] = (128, 128, 128),
    decoder: Sequence[int] = (128, 128),
    min_std: float = 0.01,
    *,
    generator: torch.Generator,
) -> CNMPNet:
    """A :class:`CNMPNet` on the CPU, initialised from ``generator`` (global RNG untouched)."""
    with torch.device("meta"):  # no parameter is drawn from the global generator
        net = CNMPNet(dim, cond_dim, encoder, decoder, min_std)
    net = net.to_empty(device="cpu")
    init_weights(net, generator)
    return net


def sample_batch(
    trajectories: torch.Tensor,
    batch_size: int,
    obs_max: int,
    n_targets: int,
    generator: torch.Generator,
    conditions: torch.Tensor | None = None,
) -> CNMPBatch:
    """Draw a training batch, vectorized over samples.

    Each sample picks a trajectory uniformly, ``n`` distinct observation times with
    ``1 <= n <= obs_max`` (uniform), and ``n_targets`` target times (uniform, with replacement).

    Args:
        trajectories: shape (n, T, d); time index ``k`` is normalized time ``k / (T - 1)``.
        batch_size: samples ``B``.
        obs_max: most observations per sample (at most ``T``).
        n_targets: target points per sample ``M``.
        generator: the only source of randomness.
        conditions: shape (n, c), condition inputs of each trajectory, or None.
    """
    n, horizon, _ = trajectories.shape
    if not 1 <= obs_max <= horizon:
        raise ValueError(f"obs_max must be in [1, T] = [1, {horizon}], got {obs_max}")
    if batch_size < 1 or n_targets < 1:
        raise ValueError(
            f"batch_size and n_targets must be positive, got {batch_size}, {n_targets}"
        )
    if conditions is not None and conditions.shape[0] != n:
        raise ValueError(
            f"conditions must have shape ({n}, c), one row per trajectory, got "
            f"{tuple(conditions.shape)}"
        )
    idx = torch.randint(n, (batch_size,), generator=generator)
    n_obs = torch.randint(1, obs_max + 1, (batch_size,), generator=generator)
    # Distinct observation times: the first obs_max entries of a random permutation per sample.
    obs_k = torch.rand(batch_size, horizon, generator=generator).argsort(dim=1)[:, :obs_max]
    tgt_k = torch.randint(horizon, (batch_size, n_targets), generator=generator)
    mask = (torch.arange(obs_max)[None, :] < n_obs[:, None]).to(trajectories.dtype)
    times = torch.linspace(0.0, 1.0, horizon, dtype=trajectories.dtype)
    rows = idx[:, None]
    obs_x, tgt_x = times[obs_k][..., None], times[tgt_k][..., None]
    if conditions is not None:
        c = conditions.to(trajectories.dtype)[idx]  # (B, c)
        obs_x = torch.cat([obs_x, c[:, None, :].expand(-1, obs_max, -1)], dim=-1)
        tgt_x = torch.cat([tgt_x, c[:, None, :].expand(-1, n_targets, -1)], dim=-1)
    return CNMPBatch(obs_x, trajectories[rows, obs_k], mask, tgt_x, trajectories[rows, tgt_k], idx)


def gaussian_nll(
    mean: torch.Tensor,
    std: torch.Tensor,
    target: torch.Tensor,
    weights: torch.Tensor | None = None,
) -> torch.Tensor:
    """Gaussian negative log-likelihood, averaged over targets and dimensions per sample, then
    over the batch (weighted by ``weights``, shape (B,), when given).

    ``mean``, ``std`` and ``target`` have shape (B, M, d).
    """
    nll = torch.log(std) + 0.5 * ((target - mean) / std) ** 2 + 0.5 * math.log(2 * math.pi)
    per_sample = nll.mean(dim=(1, 2))
    if weights is not None:
        per_sample = per_sample * weights
    return per_sample.mean()


def train_steps(
    net: CNMPNet,
    optimizer: torch.optim.Optimizer,
    trajectories: torch.Tensor,
    steps: int,
    *,
    batch_size: int,
    obs_max: int,
    n_targets: int,
    generator: torch.Generator,
    weights: torch.Tensor | None = None,
    conditions: torch.Tensor | None = None,
) -> float:
    """``steps`` mini-batch Adam steps of the NLL loss; returns the last loss (nan if none).

    ``weights`` (shape (n,)) weights the loss of samples drawn from each trajectory.
    """
    loss_value = math.nan
    net.train()
    for _ in range(steps):
        b = sample_batch(trajectories, batch_size, obs_max, n_targets, generator, conditions)
        mean, std = net(b.obs_x, b.obs_y, b.obs_mask, b.target_x)
        w = None if weights is None else weights[b.traj_index]
        loss = gaussian_nll(mean, std, b.target_y, w)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        loss_value = float(loss.detach())
    return loss_value


def module_state(module: nn.Module) -> dict[str, torch.Tensor]:
    """A copy of ``module.state_dict()`` that later training does not change."""
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def optimizer_state(optimizer: torch.optim.Optimizer) -> dict[str, Any]:
    """A copy of ``optimizer.state_dict()`` with string keys (as :mod:`rcnmp_opt.core.checkpoint`
    requires) that later steps do not change."""
    sd = copy.deepcopy(optimizer.state_dict())
    return {
        "state": {str(k): v for k, v in sd["state"].items()},
        "param_groups": sd["param_groups"],
    }


def load_optimizer_state(optimizer: torch.optim.Optimizer, state: dict[str, Any]) -> None:
    """The inverse of :func:`optimizer_state`; ``ValueError`` for tensors of other shapes than
    their parameters (see :func:`~rcnmp_opt.core.optimizer.check_torch_optimizer_state`)."""
    check_torch_optimizer_state(optimizer, state)
    optimizer.load_state_dict(
        {
            "state": {int(k): v for k, v in state["state"].items()},
            "param_groups": state["param_groups"],
        }
    )
