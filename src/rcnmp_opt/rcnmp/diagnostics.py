"""Conditional fidelity of a trained RC-NMP: does the reward condition steer the decoder?

``docs/method.md`` describes the published method's weak point: decoding at the best reward gave
trajectories far from the buffer's best ones, so the condition barely steered the model. This
module measures that, per reward quantile of the replay buffer:

- ``distance``: mean over decoded samples of the distance to the *nearest* buffer trajectory of
  that reward band, where the distance between two trajectories is their mean pointwise Euclidean
  distance (trajectory units: metres for the bottle tasks);
- ``max_distance``: the same with the largest pointwise distance instead of the mean;
- ``spread``: root mean square pointwise distance of the decoded samples to their own mean (how
  diverse the decoder's output at that condition is).

Samples are decoded with the optimizer's own latent sampling (prior, posterior or elite) at the
condition the buffer's entries of that quantile carry, with a private generator: measuring never
changes the optimizer's random streams, so a logged run is the run it would have been.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from rcnmp_opt.core.threads import torch_threads

if TYPE_CHECKING:
    from rcnmp_opt.rcnmp.optimizer import RCNMPOptimizer

__all__ = ["FidelityLog", "conditional_fidelity"]


class FidelityLog:
    """A run callback (:class:`rcnmp_opt.running.runner.Callback`) that RC-NMP installs: the
    history's ``fidelity`` column gets :func:`conditional_fidelity` after every generation's
    tell, once the model is trained. Measured with a private generator: logging it never
    changes the run."""

    def history_columns(self, optimizer: RCNMPOptimizer) -> dict[str, Any]:
        if not optimizer.is_trained:
            return {}
        rows = conditional_fidelity(optimizer)
        return {"fidelity": [{k: v for k, v in r.items() if k != "generation"} for r in rows]}


def conditional_fidelity(
    opt: RCNMPOptimizer,
    n_samples: int = 20,
    quantiles: Sequence[float] = (0.25, 0.5, 0.75, 1.0),
    *,
    band: float = 0.1,
    seed: int = 0,
) -> list[dict[str, Any]]:
    """Distance between what ``opt``'s model decodes at a reward and the buffer's trajectories
    of that reward, per reward quantile of its buffer.

    Args:
        opt: an optimizer whose model has been trained (at least one completed ``tell``).
        n_samples: trajectories decoded per quantile.
        quantiles: reward quantiles of the buffer in ``[0, 1]`` (1.0: the best entry). The
            condition decoded at is the network's reward input (see
            :meth:`RCNMPOptimizer.normalized_rewards`) at that quantile of the buffer.
        band: half-width, in quantile units, of the reward band an entry must lie in to count as
            "of that reward" (the entry closest to the quantile always counts).
        seed: seed of the private torch generator used for the latents.

    Returns:
        One JSON-able dict per quantile: ``quantile``, ``condition`` (normalized reward decoded
        at), ``reward`` (raw reward at that quantile), ``n_band`` (buffer entries in the band),
        ``distance``, ``max_distance``, ``spread`` (trajectory units, see the module docstring),
        plus ``generation`` and ``buffer_size``.

    Raises:
        RuntimeError: the model has not been trained yet.
        ValueError: ``n_samples < 1``, a quantile outside ``[0, 1]`` or a negative ``band``.
    """
    if not opt.is_trained or len(opt.buffer) == 0:
        raise RuntimeError("conditional_fidelity needs a trained model: tell() a generation first")
    if not isinstance(n_samples, int) or n_samples < 1:
        raise ValueError(f"n_samples must be a positive integer, got {n_samples!r}")
    qs = [float(q) for q in quantiles]
    if not qs or any(not 0.0 <= q <= 1.0 for q in qs):
        raise ValueError(f"quantiles must be non-empty and in [0, 1], got {list(quantiles)}")
    if not band >= 0:
        raise ValueError(f"band must be non-negative, got {band!r}")

    trajs, rewards = opt.buffer.trajectories, opt.buffer.rewards  # (N, T, d), (N,)
    conds = opt.normalized_rewards()  # (N,)
    order = np.argsort(rewards, kind="stable")
    # empirical quantile of each entry: 0 for the worst, 1 for the best
    position = np.empty(len(rewards))
    position[order] = np.linspace(0.0, 1.0, len(rewards)) if len(rewards) > 1 else 1.0
    generator = torch.Generator().manual_seed(seed)
    out = []
    with torch_threads(opt.config.num_threads):
        for q in qs:
            nearest = int(np.argmin(np.abs(position - q)))
            in_band = np.flatnonzero(np.abs(position - q) <= band)
            in_band = np.union1d(in_band, [nearest]).astype(int)
            z = opt.sample_latents(n_samples, generator)
            decoded = opt.decode(z, float(conds[nearest]))  # (n, T, d)
            gaps = np.linalg.norm(decoded[:, None] - trajs[in_band][None], axis=-1)  # (n, b, T)
            mean_gap = gaps.mean(-1)  # (n, b)
            closest = mean_gap.argmin(1)
            rows = np.arange(n_samples)
            spread = np.sqrt(((decoded - decoded.mean(0)) ** 2).sum(-1).mean())
            out.append(
                {
                    "generation": int(opt.generation),
                    "buffer_size": len(rewards),
                    "quantile": q,
                    "condition": float(conds[nearest]),
                    "reward": float(rewards[nearest]),
                    "n_band": len(in_band),
                    "distance": float(mean_gap[rows, closest].mean()),
                    "max_distance": float(gaps[rows, closest].max(-1).mean()),
                    "spread": float(spread),
                }
            )
    return out
