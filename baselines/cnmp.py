"""CNMP (Seker et al. 2019, "Conditional Neural Movement Primitives", RSS) as an optimizer.

A CNMP (:mod:`rcnmp_opt.baselines._cnmp_net`) is trained on the demonstrations
(``initial_trajectories``). Its representation is deterministic: conditioned on the start point
(the observation at ``t = 0``) it predicts one mean trajectory, whatever the number of samples
asked (:meth:`CNMP.sample`; RC-NMP paper IV.A, Fig. 2 left).

As an optimizer (a naive baseline, not in the original paper), each generation:

1. decodes the mean trajectory conditioned on the start point of the first initial trajectory;
2. adds smooth spline noise (:func:`rcnmp_opt.rcnmp.operators.smooth_noise`) to it, once per
   candidate;
3. after the generation is told, adds its ``n_elite`` best (non-failed) trajectories to the
   training set, which holds the demonstrations plus the ``max_added`` best trajectories added so
   far, and retrains for ``retrain_steps`` mini-batch steps.

So the mean drifts toward the average of the demonstrations and the best trajectories found.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from rcnmp_opt.baselines._cnmp_net import (
    build_cnmp,
    load_optimizer_state,
    module_state,
    optimizer_state,
    train_steps,
)
from rcnmp_opt.core.config import BaseConfig, config
from rcnmp_opt.core.optimizer import BaseOptimizer, Evaluation, Proposal
from rcnmp_opt.core.threads import torch_threads
from rcnmp_opt.core.torch_safety import avoid_llvm_clash
from rcnmp_opt.rcnmp.operators import smooth_noise

__all__ = ["CNMP", "CNMPConfig"]


def _check_layers(config: Any, name: str) -> None:
    value = tuple(getattr(config, name))
    if not value or not all(
        isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 1 for v in value
    ):
        raise ValueError(f"{name} must be a non-empty sequence of positive integers, got {value!r}")
    object.__setattr__(config, name, tuple(int(v) for v in value))  # lists from a checkpoint


def _check_int(config: Any, name: str, low: int) -> None:
    value = getattr(config, name)
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")


def _check_float(config: Any, name: str, *, positive: bool) -> None:
    value = getattr(config, name)
    ok = isinstance(value, (int, float, np.floating, np.integer)) and math.isfinite(value)
    if not ok or value < 0 or (positive and value == 0):
        kind = "positive" if positive else "non-negative"
        raise ValueError(f"{name} must be finite and {kind}, got {value!r}")


@config
class CNMPConfig(BaseConfig):
    """Settings of :class:`CNMP` (and the network settings :class:`ACNMP` shares)."""

    encoder_layers: tuple[int, ...] = (128, 128, 128)
    """Encoder hidden sizes; the last is the size of the representation."""
    decoder_layers: tuple[int, ...] = (128, 128)
    """Decoder hidden sizes (an output layer of size ``2 d`` follows)."""
    min_std: float = 0.01
    """Floor of the predicted standard deviation, in trajectory units (metres for the bottles)."""
    obs_max: int = 5
    """Most observation points per training sample (paper: 5); each sample uses 1 to this."""
    n_targets: int = 40
    """Target points per training sample."""
    batch_size: int = 32
    """Training samples per mini-batch step."""
    learning_rate: float = 1e-3
    """Adam learning rate."""
    train_steps: int = 1000
    """Mini-batch steps of the initial training on the demonstrations (at the first ask)."""
    retrain_steps: int = 200
    """Supervised mini-batch steps on the training set after each generation."""
    noise_sigma: float = 0.05
    """Standard deviation of the exploration noise knots, in trajectory units."""
    noise_knots: int = 20
    """Gaussian knots of the exploration noise spread over the horizon."""
    noise_degree: int = 5
    """Spline degree of the exploration noise (5: quintic, as for the bottle task)."""
    n_elite: int = 2
    """Best trajectories of each generation added to the training set (0: never add)."""
    max_added: int = 20
    """Most added trajectories kept (the best by reward); the demonstrations are always kept."""
    num_threads: int | None = 1
    """Torch intra-op threads while training and decoding (None: leave torch's setting)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_layers(self, "encoder_layers")
        _check_layers(self, "decoder_layers")
        _check_float(self, "min_std", positive=True)
        _check_float(self, "learning_rate", positive=True)
        _check_float(self, "noise_sigma", positive=False)
        for name in ("obs_max", "n_targets", "batch_size", "noise_knots", "noise_degree"):
            _check_int(self, name, 1)
        for name in ("train_steps", "retrain_steps", "n_elite", "max_added"):
            _check_int(self, name, 0)
        if self.num_threads is not None:
            _check_int(self, "num_threads", 1)
        if self.noise_degree >= self.noise_knots:
            raise ValueError(
                f"noise_degree must be below noise_knots ({self.noise_knots}), "
                f"got {self.noise_degree}"
            )


class CNMP(BaseOptimizer):
    """CNMP trained on the demonstrations; explores with smooth noise around its mean.

    Args: as :class:`rcnmp_opt.core.optimizer.BaseOptimizer`; settings in :class:`CNMPConfig`. The
    demonstrations (``initial_trajectories``, shape (n, T, d)) are its training set.

    Attributes:
        net: the :class:`~rcnmp_opt.baselines._cnmp_net.CNMPNet`.
        start: array, shape (d,): the start point the candidates are conditioned on (the first
            point of the first initial trajectory).

    >>> import numpy as np
    >>> demos = np.linspace(0, 1, 50)[None, :, None] * np.array([1.0, 2.0])[:, None, None]
    >>> opt = CNMP(demos, seed=0, encoder_layers=(16,), decoder_layers=(16,), train_steps=20,
    ...            retrain_steps=5, population_size=4)
    >>> cands = opt.ask()
    >>> opt.tell(cands, [-float(np.abs(c.trajectory).mean()) for c in cands])
    >>> opt.sample(3).shape
    (3, 50, 1)
    """

    algorithm = "cnmp"
    config_class = CNMPConfig
    config: CNMPConfig

    def __init__(
        self,
        initial_trajectories: Any,
        *,
        seed: int | None = None,
        config: BaseConfig | None = None,
        bounds: tuple[Any, Any] | None = None,
        **overrides: Any,
    ) -> None:
        super().__init__(initial_trajectories, seed=seed, config=config, bounds=bounds, **overrides)
        c = self.config
        if c.obs_max > self.horizon:
            raise ValueError(f"obs_max must be at most T = {self.horizon}, got {c.obs_max}")
        self.net = build_cnmp(
            self.dim,
            0,
            c.encoder_layers,
            c.decoder_layers,
            c.min_std,
            generator=self.torch_rng,
        )
        avoid_llvm_clash()  # Adam imports torch._dynamo (and triton): see core/torch_safety.py
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=c.learning_rate)
        self.start = self.initial_trajectories[0, 0].copy()
        self._added = np.zeros((0, self.horizon, self.dim))
        self._added_rewards = np.zeros(0)
        self._trained = False

    # ------------------------------------------------------------------ model
    def _training_set(self) -> torch.Tensor:
        data = np.concatenate([self.initial_trajectories, self._added], axis=0)
        return torch.as_tensor(data, dtype=torch.float32)

    def _train(self, steps: int) -> float:
        c = self.config
        return train_steps(
            self.net,
            self.optimizer,
            self._training_set(),
            steps,
            batch_size=c.batch_size,
            obs_max=c.obs_max,
            n_targets=c.n_targets,
            generator=self.torch_rng,
        )

    def _ensure_trained(self) -> None:
        if not self._trained:
            self._train(self.config.train_steps)
            self._trained = True

    def _observations(self, obs_t: Any, obs_y: Any) -> tuple[torch.Tensor, torch.Tensor]:
        t = np.asarray(obs_t, dtype=np.float64).reshape(-1)
        y = np.asarray(obs_y, dtype=np.float64)
        if y.ndim == 1 and y.shape == (self.dim,) and t.shape == (1,):
            y = y[None]
        if t.size < 1 or y.shape != (t.size, self.dim):
            raise ValueError(
                f"observations need obs_t of shape (k,) and obs_y of shape (k, {self.dim}) "
                f"with k >= 1, got {t.shape} and {y.shape}"
            )
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(y))):
            raise ValueError("observations contain NaN or inf")
        if np.any(t < 0) or np.any(t > 1):
            raise ValueError(f"obs_t are normalized times and must lie in [0, 1], got {t}")
        return (
            torch.as_tensor(t, dtype=torch.float32).reshape(1, -1, 1),
            torch.as_tensor(y, dtype=torch.float32).reshape(1, -1, self.dim),
        )

    def _predict_tensor(
        self, obs_x: torch.Tensor, obs_y: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and std, each (T, d), given observations (1, k, 1) and (1, k, d)."""
        query = torch.linspace(0.0, 1.0, self.horizon).reshape(1, self.horizon, 1)
        mean, std = self.net(obs_x, obs_y, torch.ones(obs_x.shape[:2]), query)
        return mean[0], std[0]

    def predict(self, obs_t: Any = None, obs_y: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """Predicted mean and std, each shape (T, d), given observation points.

        Args:
            obs_t: normalized observation times in [0, 1], shape (k,); default ``[0.0]``.
            obs_y: the observed values, shape (k, d); default: :attr:`start` (so the default
                prediction is conditioned on the start point alone).
        """
        if obs_t is None and obs_y is None:
            obs_t, obs_y = [0.0], self.start[None]
        elif obs_t is None or obs_y is None:
            raise ValueError("give both obs_t and obs_y, or neither")
        obs_x, obs_y_t = self._observations(obs_t, obs_y)
        with torch_threads(self.config.num_threads):
            self._ensure_trained()
            self.net.eval()
            with torch.no_grad():
                mean, std = self._predict_tensor(obs_x, obs_y_t)
        return mean.double().numpy(), std.double().numpy()

    def sample(self, n: int, condition: Any = None) -> np.ndarray:
        """``n`` trajectories, shape (n, T, d), decoded given the start point ``condition``.

        The representation is deterministic, so the ``n`` trajectories coincide: one curve, the
        predicted mean (RC-NMP paper IV.A). ``n`` exists for parity with stochastic models.

        Args:
            n: number of trajectories.
            condition: the start point ``y(0)``, shape (d,); default: :attr:`start`.
        """
        if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 1:
            raise ValueError(f"n must be a positive integer, got {n!r}")
        y0 = self.start if condition is None else condition
        mean, _ = self.predict([0.0], np.reshape(np.asarray(y0, dtype=np.float64), (1, -1)))
        return np.repeat(mean[None], int(n), axis=0)

    # ------------------------------------------------------------------ hooks
    def _noise(self, n: int) -> np.ndarray:
        c = self.config
        return smooth_noise(
            self.rng,
            n,
            self.horizon,
            self.dim,
            c.noise_sigma,
            n_knots=c.noise_knots,
            degree=c.noise_degree,
        )

    def _propose(self, n: int) -> list[Proposal]:
        mean, _ = self.predict()
        return [Proposal(mean + eps, "sample") for eps in self._noise(n)]

    def _add_elites(self, batch: list[Evaluation]) -> None:
        """Add the generation's best trajectories to the training set (best ``max_added`` kept)."""
        ok = [e for e in batch if not e.failed]  # failed rollouts are never trained on
        k = min(self.config.n_elite, len(ok))
        if k == 0 or self.config.max_added == 0:
            return
        order = np.argsort([-e.reward for e in ok], kind="stable")[:k]
        new = np.stack([np.asarray(ok[i].candidate.trajectory) for i in order])
        trajs = np.concatenate([self._added, new])
        rewards = np.concatenate([self._added_rewards, [ok[i].reward for i in order]])
        keep = np.argsort(-rewards, kind="stable")[: self.config.max_added]
        self._added, self._added_rewards = trajs[keep], rewards[keep]

    def _update(self, batch: list[Evaluation]) -> None:
        with torch_threads(self.config.num_threads):
            self._ensure_trained()
            self._add_elites(batch)
            self._train(self.config.retrain_steps)

    def _algo_state(self) -> dict[str, Any]:
        return {
            "net": module_state(self.net),
            "optimizer": optimizer_state(self.optimizer),
            "added": self._added,
            "added_rewards": self._added_rewards,
            "trained": self._trained,
        }

    def _load_algo_state(self, state: dict[str, Any]) -> None:
        self.net.load_state_dict(state["net"])
        load_optimizer_state(self.optimizer, state["optimizer"])
        self._added = np.asarray(state["added"], np.float64).reshape(-1, self.horizon, self.dim)
        self._added_rewards = np.asarray(state["added_rewards"], np.float64).reshape(-1)
        self._trained = bool(state["trained"])
        self.start = self.initial_trajectories[0, 0].copy()
