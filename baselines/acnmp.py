"""ACNMP (Akbulut et al. 2020, "ACNMP: Skill Transfer and Task Extrapolation through Learning from
Demonstration and Reinforcement Learning via Representation Sharing", CoRL).

A CNMP (:class:`rcnmp_opt.baselines.cnmp.CNMP`) is trained on the demonstrations, then adapted by
reward. Each generation:

1. The mean trajectory ``mu`` is decoded conditioned on the start point. It is the first
   candidate (origin ``"mean"``) when ``baseline="mean"`` and more than one candidate is asked:
   its rollout gives the advantage baseline. The others (origin ``"sample"``) are
   ``mu + smooth spline noise`` (:func:`rcnmp_opt.rcnmp.operators.smooth_noise`).
2. Once told, each sample ``a_i`` gets the advantage ``A_i = (R_i - b) / std(R)``: ``b`` is the
   reward of the mean rollout (``baseline="mean"``; the latest non-failed one in the batch, else
   the batch average) or the average sample reward (``baseline="average"``); ``std`` is over the
   batch's samples.
3. Adaptation (the reinforcement-learning loss of ACNMP, ``c * A * (a - mu)^2``): the loss
   ``L(mu) = mean_i A_i * |a_i - mu|^2`` is minimized over the trajectories ``mu`` within
   ``trust_region * noise_sigma`` (root mean square over time) of the current mean ``mu0``. It
   is a quadratic in ``mu``, so the minimizer has a closed form: a step along
   ``G = mean_i A_i (a_i - mu0)``, toward samples of positive advantage and away from negative
   ones (see :meth:`ACNMP._adapted_mean`). The network then takes ``adapt_steps`` Adam steps of
   ``adapt_coef * |mu - mu*|^2 / noise_sigma^2`` toward that minimizer ``mu*``.
4. Interleaved with these, evenly spread, ``retrain_steps`` supervised NLL steps on the
   demonstrations plus the best explored trajectories (``n_elite`` per generation, ``max_added``
   kept). The RC-NMP paper describes ACNMP as "trained together with the demonstrated
   trajectories and the newly explored ones"; ``n_elite=0`` keeps the demonstrations alone.

Reconstruction notes (our choices, not the original code's):

- The original conditions on task parameters and extrapolates to new ones; these tasks have one
  context, so the condition is the start point, as for CNMP.
- Why a trust region solved in trajectory space rather than gradient steps of ``A * (a - mu)^2``
  on the weights: that loss is unbounded below whenever ``sum_i A_i < 0`` (usual with the
  mean-rollout baseline, since noise mostly hurts), and weight-space steps followed its descent
  direction badly (measured on a 1-D tracking task: cosine about 0.1 between the mean's move and
  ``G``; the mean did not improve in 15 generations, while this version improved it from -0.094
  to about -0.06 without any supervised steps).
- Failed rollouts are never trained on; adaptation is skipped when fewer than two samples
  succeeded or their rewards are all equal.
"""

from __future__ import annotations

import numpy as np
import torch

from rcnmp_opt.baselines._cnmp_net import train_steps
from rcnmp_opt.baselines.cnmp import CNMP, CNMPConfig, _check_float, _check_int
from rcnmp_opt.core.config import config
from rcnmp_opt.core.optimizer import Evaluation, Proposal
from rcnmp_opt.core.threads import torch_threads

__all__ = ["ACNMP", "ACNMPConfig"]

_BASELINES = ("mean", "average")


@config
class ACNMPConfig(CNMPConfig):
    """Settings of :class:`ACNMP`: the CNMP settings plus the reward adaptation."""

    retrain_steps: int = 100
    """Supervised NLL steps per generation, interleaved with the adaptation steps."""
    adapt_steps: int = 100
    """Adaptation steps (regression toward the trust-region minimizer) per generation."""
    adapt_coef: float = 1.0
    """Weight of the adaptation loss (units of noise_sigma^2) against the NLL; 0: no adaptation."""
    trust_region: float = 1.0
    """Radius (units of noise_sigma, RMS over time) of each generation's adaptation step."""
    baseline: str = "mean"
    """Advantage baseline: the noise-free mean's reward ("mean") or the generation's average."""

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_int(self, "adapt_steps", 0)
        _check_float(self, "adapt_coef", positive=False)
        _check_float(self, "trust_region", positive=True)
        if self.baseline not in _BASELINES:
            raise ValueError(f"baseline must be one of {_BASELINES}, got {self.baseline!r}")


class ACNMP(CNMP):
    """CNMP trained on demonstrations and adapted by reward (advantage-weighted squared error).

    Args: as :class:`rcnmp_opt.core.optimizer.BaseOptimizer`; settings in :class:`ACNMPConfig`.

    >>> import numpy as np
    >>> opt = ACNMP(np.zeros((50, 1)), seed=0, encoder_layers=(16,), decoder_layers=(16,),
    ...             train_steps=10, retrain_steps=5, adapt_steps=5, population_size=4)
    >>> cands = opt.ask()
    >>> [c.origin for c in cands]
    ['mean', 'sample', 'sample', 'sample']
    >>> opt.tell(cands, [-float(np.abs(c.trajectory - 0.1).mean()) for c in cands])
    """

    algorithm = "acnmp"
    config_class = ACNMPConfig
    config: ACNMPConfig

    def _propose(self, n: int) -> list[Proposal]:
        mean, _ = self.predict()
        with_mean = self.config.baseline == "mean" and n > 1
        proposals = [Proposal(mean, "mean")] if with_mean else []
        proposals += [Proposal(mean + eps, "sample") for eps in self._noise(n - len(proposals))]
        return proposals

    def _advantages(self, batch: list[Evaluation]) -> tuple[np.ndarray, np.ndarray] | None:
        """Sample trajectories (m, T, d) and their advantages (m,), or None to skip adapting."""
        ok = [e for e in batch if not e.failed]  # failed rollouts are never trained on
        samples = [e for e in ok if e.candidate.origin != "mean"]
        rewards = np.array([e.reward for e in samples])
        if len(samples) < 2 or np.ptp(rewards) == 0:
            return None
        means = [e.reward for e in ok if e.candidate.origin == "mean"]
        if self.config.baseline == "mean" and means:
            base = means[-1]  # the latest generation's mean rollout
        else:
            base = float(rewards.mean())
        spread = float(rewards.std())
        if not spread > 0:  # rewards equal to within float64 (their squares underflow)
            return None
        adv = (rewards - base) / spread
        return np.stack([np.asarray(e.candidate.trajectory) for e in samples]), adv

    def _adapted_mean(self, actions: np.ndarray, adv: np.ndarray) -> np.ndarray | None:
        """The minimizer, shape (T, d), of ``mean_i A_i |a_i - mu|^2`` over the trajectories
        ``mu`` within ``trust_region * noise_sigma`` (RMS) of the current mean, or None.

        With ``S = mean_i A_i`` and ``G = mean_i A_i (a_i - mu0)`` (half the descent direction at
        the current mean ``mu0``), the loss is ``S |mu - (mu0 + G / S)|^2`` plus a constant: for
        ``S > 0`` its minimizer lies along ``G`` at ``|G| / S``; for ``S <= 0`` it is unbounded
        below and the constrained minimizer is on the boundary, along ``G`` too.
        """
        mu0, _ = self.predict()
        # The step depends on the advantages' scale only through |G| / S, which scaling leaves
        # alone: scaled to at most 1, huge advantages (a baseline far from rewards that hardly
        # spread) cannot overflow |G|.
        adv = adv / np.abs(adv).max()
        g = np.mean(adv[:, None, None] * (actions - mu0[None]), axis=0)
        g_norm = float(np.sqrt(np.mean(g**2)))
        if g_norm == 0:
            return None
        radius = self.config.trust_region * self.config.noise_sigma
        s = float(adv.mean())
        step = radius if s <= 0 else min(radius, g_norm / s)
        return mu0 + step * g / g_norm

    def _adapt_step(self, target: torch.Tensor, y0: torch.Tensor) -> None:
        """One Adam step of ``adapt_coef * |mu - target|^2 / noise_sigma^2`` (mean over time)."""
        self.net.train()
        mu, _ = self._predict_tensor(torch.zeros(1, 1, 1), y0)
        sigma2 = max(self.config.noise_sigma, 1e-6) ** 2
        loss = self.config.adapt_coef * ((mu - target) ** 2).mean() / sigma2
        self.optimizer.zero_grad()
        loss.backward()
        self.optimizer.step()

    def _update(self, batch: list[Evaluation]) -> None:
        with torch_threads(self.config.num_threads):
            self._update_model(batch)

    def _update_model(self, batch: list[Evaluation]) -> None:
        self._ensure_trained()
        c = self.config
        adv = self._advantages(batch)
        target = None if adv is None or c.adapt_coef == 0 else self._adapted_mean(*adv)
        self._add_elites(batch)
        n_adapt = 0 if target is None else c.adapt_steps
        # Interleave the two kinds of step evenly: step k of n sits at (k + 0.5) / n.
        schedule = sorted(
            [((k + 0.5) / n_adapt, "adapt") for k in range(n_adapt)]
            + [((k + 0.5) / c.retrain_steps, "nll") for k in range(c.retrain_steps)]
        )
        y0 = torch.as_tensor(self.start, dtype=torch.float32).reshape(1, 1, self.dim)
        target_t = None if target is None else torch.as_tensor(target, dtype=torch.float32)
        data = self._training_set()
        for _, kind in schedule:
            if kind == "adapt" and target_t is not None:
                self._adapt_step(target_t, y0)
            else:
                train_steps(
                    self.net,
                    self.optimizer,
                    data,
                    1,
                    batch_size=c.batch_size,
                    obs_max=c.obs_max,
                    n_targets=c.n_targets,
                    generator=self.torch_rng,
                )
