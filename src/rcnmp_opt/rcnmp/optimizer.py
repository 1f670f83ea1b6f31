"""``RCNMPOptimizer``: the RC-NMP method of the paper (section III) as an ask/tell optimizer.

One generation (DESIGN section 3):

1. train (warm-started) the :class:`~rcnmp_opt.rcnmp.model.RCNMP` on the replay buffer;
2. sample latents and decode trajectories conditioned on the best reward seen so far;
3. crossover: pairs of latents blended in time (child A|B and its mirror B|A);
4. mutation: smoothed Gaussian noise in task space on every child;
5. the caller executes and scores them (``tell``);
6. the scored trajectories enter the replay buffer under its retention policy.

Rewards are normalized for the network: the buffer's rewards are mapped onto ``[0, 1]`` (worst
kept reward to 0, best to 1) each generation, affinely (the paper) or by rank, so the condition
"best reward so far" is always 1.0 and the network never sees the raw scale of the task's reward.

Presets: :meth:`RCNMPConfig.paper` and :meth:`RCNMPConfig.via_points_paper` are the published
method (DESIGN section 3); the defaults (:meth:`RCNMPConfig.bottle`) and
:meth:`RCNMPConfig.via_points` add the RC-NMP+ changes of issue 8, each a field of its own that
``benchmarks/ablation.py`` switches on and off:

- ``reward_condition="rank"`` (bottle only): condition on the reward's rank in the buffer;
- ``train_elite_share``: a share of every training batch drawn from the buffer's elite;
- ``latent_sampling="elite"``: latents drawn around the encoder posteriors of the elite;
- ``mutation_adaptation="one_fifth"``: mutation noise adapted to the generation's success rate;
- ``replay_keep_elite``: the buffer's best entries are never dropped (an elite archive);
- ``initial_knots`` / ``initial_noise``: smoother, wider exploration in the first population.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import torch

from rcnmp_opt.core.optimizer import BaseOptimizer, Evaluation, Proposal
from rcnmp_opt.rcnmp.config import RCNMPConfig
from rcnmp_opt.rcnmp.model import RCNMP, init_weights, sample_batch
from rcnmp_opt.rcnmp.operators import crossover_latents, draw_cuts, smooth_noise
from rcnmp_opt.rcnmp.replay import ReplayBuffer

__all__ = ["RCNMPConfig", "RCNMPOptimizer"]


@contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run the block with ``n`` torch intra-op threads, then restore the previous setting."""
    if n is None or n == torch.get_num_threads():
        yield
        return
    previous = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _arrays(evaluations: list[Evaluation]) -> tuple[np.ndarray, np.ndarray]:
    trajs = np.stack([e.candidate.trajectory for e in evaluations])
    return trajs, np.array([e.reward for e in evaluations])


def _mean_ranks(r: np.ndarray) -> np.ndarray:
    """Ranks 0 (worst) to N-1 of ``r`` (N,), ties given their mean rank."""
    order = np.argsort(r, kind="stable")
    ranks = np.empty(len(r))
    ranks[order] = np.arange(len(r), dtype=float)
    _, inverse, counts = np.unique(r, return_inverse=True, return_counts=True)
    sums = np.bincount(inverse, weights=ranks)
    return sums[inverse] / counts[inverse]


class RCNMPOptimizer(BaseOptimizer):
    """Reward-Conditioned Neural Movement Primitives as an ask/tell optimizer (maximizes reward).

    Args:
        initial_trajectories: one trajectory (T, d) or demonstrations (n, T, d).
        seed: seeds the optimizer's own numpy and torch generators.
        config: an :class:`RCNMPConfig` (default: the paper's bottle settings).
        bounds: ``(low, high)`` broadcastable to (T, d); candidates are clipped to them.
        **overrides: fields of the config to change; unknown names raise ``TypeError``.

    >>> import numpy as np
    >>> target = np.sin(np.linspace(0, 3, 50))[:, None]
    >>> opt = RCNMPOptimizer(np.zeros((50, 1)), seed=0, population_size=10, train_steps=20,
    ...                      train_steps_first=20, encoder_layers=(32,), decoder_layers=(32,),
    ...                      max_generations=3)
    >>> while not opt.stop():
    ...     cands = opt.ask()
    ...     opt.tell(cands, [-np.abs(c.trajectory - target).mean() for c in cands])
    >>> opt.result.generations, opt.result.evaluations
    (3, 30)
    """

    algorithm = "rcnmp"
    config_class = RCNMPConfig
    config: RCNMPConfig

    def __init__(
        self,
        initial_trajectories: Any,
        *,
        seed: int | None = None,
        config: RCNMPConfig | None = None,
        bounds: tuple[Any, Any] | None = None,
        **overrides: Any,
    ) -> None:
        super().__init__(initial_trajectories, seed=seed, config=config, bounds=bounds, **overrides)
        c = self.config
        self.device = torch.device(
            ("cuda" if torch.cuda.is_available() else "cpu") if c.device == "auto" else c.device
        )
        with torch.device("meta"):  # built without touching torch's global random state
            model = RCNMP(
                self.dim,
                c.latent_dim,
                c.encoder_layers,
                c.decoder_layers,
                c.std_floor,
                time_features=c.time_features,
                decoder_basis=c.decoder_basis,
                reward_features=c.reward_features,
            )
        self.model = model.to_empty(device="cpu")
        init_weights(self.model, self.torch_rng)
        self.model.to(self.device)
        # fused: one kernel for all parameters (the per-tensor loop was a fifth of a step on CPU)
        self._adam = torch.optim.Adam(self.model.parameters(), lr=c.learning_rate, fused=True)
        self.buffer = ReplayBuffer(
            self.horizon,
            self.dim,
            keep_last=c.replay_keep_last,
            keep_best=c.replay_keep_best,
            keep_random=c.replay_keep_random,
            capacity=c.replay_capacity,
            keep_top=c.replay_keep_elite,
        )
        self.times = torch.linspace(0.0, 1.0, self.horizon, dtype=torch.float32)
        self.last_loss: dict[str, float] = {}
        self._trained_steps = 0
        self.mutation_sigma = c.mutation_sigma
        """Current mutation noise under ``mutation_adaptation="one_fifth"``."""
        self.success_rate: float | None = None
        """Share of the last generation's candidates that beat the elite (1/5th rule)."""

    @classmethod
    def _env_overrides(cls, env: Any, overrides: dict[str, Any]) -> dict[str, Any]:
        spec = getattr(env, "spec", None)
        if spec is not None and "ViaPoints" in str(spec.id) and "config" not in overrides:
            return {"config": RCNMPConfig.via_points(), **overrides}
        return overrides

    # ------------------------------------------------------------------ ask
    def _propose(self, n: int) -> list[Proposal]:
        with torch_threads(self.config.num_threads):
            return self._propose_generation(n)

    def _propose_generation(self, n: int) -> list[Proposal]:
        c = self.config
        if self.generation == 0 or len(self.buffer) == 0:
            return self._initial_population(n)
        n_cross = int(n * c.crossover_fraction) // 2 * 2 if c.crossover and n >= 2 else 0
        n_sample = n - n_cross
        with torch.no_grad():
            z = self._sample_latents(n_sample + n_cross, self.torch_rng)
            cond = torch.ones(len(z), 1, device=self.device)  # best reward so far, normalized
            mean, _ = self.model.decode(z[:n_sample], self.times.to(self.device), cond[:n_sample])
            trajs = [self._denormalize(mean)]
            origins = ["sample"] * n_sample
            if n_cross:
                m = n_cross // 2
                lo, hi = (max(1, round(f * self.horizon)) for f in c.crossover_range)
                cuts = draw_cuts(self.rng, m, lo, max(hi, lo + 1))
                zc = z[n_sample:]
                z_time = crossover_latents(zc[:m], zc[m:], cuts, self.horizon)  # (2m, T, L)
                child, _ = self.model.decode(z_time, self.times.to(self.device), cond[n_sample:])
                trajs.append(self._denormalize(child))
                origins += ["crossover"] * n_cross
        out = np.concatenate(trajs)
        if c.mutation:
            sigma = np.full(len(out), self.current_mutation_scale())
            sigma[n_sample:] *= c.crossover_mutation
            out = out + self._noise(len(out), sigma)
            origins = [o + "+mutation" for o in origins]
        return [Proposal(t, o) for t, o in zip(out, origins, strict=True)]

    def sample(self, n: int, *, reward: float = 1.0, variance: float | None = None) -> np.ndarray:
        """Decode ``n`` trajectories, shape (n, T, d), from prior latents ``N(0, variance I)``
        conditioned on a normalized ``reward`` (1.0: the best so far; see
        :meth:`normalized_rewards`), without crossover or mutation. ``variance`` defaults to
        the prior variance of the current generation. Needs a trained model (one ``tell``)."""
        if self._trained_steps == 0:
            raise RuntimeError("sample() needs a trained model: tell() a generation first")
        if variance is None:
            variance = min(self.generation + 1.0, self.config.prior_variance_max)
        eps = torch.randn((n, self.config.latent_dim), generator=self.torch_rng)
        with torch.no_grad(), torch_threads(self.config.num_threads):
            z = (eps * float(variance) ** 0.5).to(self.device)
            cond = torch.full((n, 1), float(reward), device=self.device)
            mean, _ = self.model.decode(z, self.times.to(self.device), cond)
        return self._denormalize(mean)

    def _initial_population(self, n: int) -> list[Proposal]:
        init = self.initial_trajectories
        c = self.config
        k = min(n, len(init))
        sigma = c.mutation_scale(0) if c.initial_noise is None else c.initial_noise
        props = [Proposal(init[i], "init") for i in range(k)]
        if n > k:
            base = init[np.arange(n - k) % len(init)]
            noisy = base + self._noise(n - k, sigma, c.initial_knots)
            props += [Proposal(t, "init+mutation") for t in noisy]
        return props

    def current_mutation_scale(self) -> float:
        """The mutation noise of the generation being proposed (trajectory units)."""
        if self.config.mutation_adaptation == "one_fifth":
            return self.mutation_sigma
        return self.config.mutation_scale(self.generation)

    def _noise(self, n: int, sigma: float | np.ndarray, n_knots: int | None = None) -> np.ndarray:
        c = self.config
        return smooth_noise(
            self.rng,
            n,
            self.horizon,
            self.dim,
            sigma,
            n_knots=c.mutation_knots if n_knots is None else n_knots,
            degree=c.mutation_degree,
        )

    def elite_indices(self) -> np.ndarray:
        """Buffer indices of the elite, best first: every entry whose reward is at least the
        ``elite_count``-th best (ties included), shape (k,)."""
        r = self.buffer.rewards
        if len(r) == 0:
            return np.empty(0, dtype=int)
        threshold = np.sort(r)[::-1][min(self.config.elite_count, len(r)) - 1]
        idx = np.flatnonzero(r >= threshold)
        return idx[np.argsort(-r[idx], kind="stable")]

    def _sample_latents(self, n: int, generator: torch.Generator) -> torch.Tensor:
        """``n`` latents (n, L) for decoding at the best reward, drawn with ``generator``."""
        c = self.config
        eps = torch.randn((n, c.latent_dim), generator=generator).to(self.device)
        if c.latent_sampling == "prior":
            var = min(self.generation + 1.0, c.prior_variance_max)  # paper: N(0, min(g+1, 10) I)
            return eps * var**0.5
        if c.latent_sampling == "elite":
            elite = self.elite_indices()
            pick = torch.randint(len(elite), (n,), generator=generator).numpy()
            mu, logvar = self.encode_entries(elite[pick], generator)
            return mu + c.elite_latent_scale * torch.exp(0.5 * logvar) * eps
        best = self.buffer.trajectories[self.buffer.best_index()]
        idx = torch.randint(self.horizon, (c.obs_max,), generator=generator)
        obs_y = self._normalize(best[idx.numpy()], idx.numpy())[None].to(self.device)
        obs_t = self.times[idx][None, :, None].to(self.device)
        with torch.no_grad():
            mu, logvar = self.model.encode(obs_t, obs_y, torch.ones(1, 1, device=self.device))
        return mu + (logvar.exp() + c.posterior_variance_add).sqrt() * eps

    def encode_entries(
        self, index: np.ndarray, generator: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior mean and log-variance, each (n, L), of the buffer entries ``index`` (n,),
        each observed at ``obs_max`` random time points with its own reward condition (as in
        training, paper eq. 2's ``q(z | O, r)``)."""
        index = np.asarray(index, dtype=int)
        T, k = self.horizon, self.config.obs_max
        t_idx = torch.randint(T, (len(index), k), generator=generator).numpy()  # (n, k)
        y = self.buffer.trajectories[index[:, None], t_idx]  # (n, k, d)
        obs_y = self._normalize(y.reshape(-1, self.dim), t_idx.reshape(-1))
        obs_y = obs_y.reshape(len(index), k, self.dim).to(self.device)
        obs_t = self.times[torch.as_tensor(t_idx)][..., None].to(self.device)
        cond = torch.as_tensor(self.normalized_rewards()[index], dtype=torch.float32)
        with torch.no_grad():
            return self.model.encode(obs_t, obs_y, cond[:, None].to(self.device))

    def decode(self, z: torch.Tensor, reward: float = 1.0) -> np.ndarray:
        """Mean trajectories (n, T, d), in trajectory units, decoded from latents ``z`` (n, L)
        at the normalized ``reward`` condition (1.0: the best so far)."""
        with torch.no_grad():
            cond = torch.full((len(z), 1), float(reward), device=self.device)
            mean, _ = self.model.decode(z.to(self.device), self.times.to(self.device), cond)
        return self._denormalize(mean)

    # ------------------------------------------------------------------ tell
    def _update(self, batch: list[Evaluation]) -> None:
        ok = [e for e in batch if not e.failed]  # failed rollouts are never trained on
        self._adapt_mutation(batch)
        if len(self.buffer) == 0:  # the demonstrations always enter the buffer (paper III, I)
            demos = [e for e in ok if e.candidate.origin == "init"]
            if demos:
                self.buffer.add(*_arrays(demos))
            ok = [e for e in ok if e.candidate.origin != "init"]
        if ok:
            self.buffer.add_generation(*_arrays(ok), self.rng)
        if len(self.buffer) == 0:
            return
        c = self.config
        with torch_threads(c.num_threads):
            self._train(c.train_steps_first if self._trained_steps == 0 else c.train_steps)

    def _adapt_mutation(self, batch: list[Evaluation]) -> None:
        """Rechenberg's 1/5th success rule: a candidate succeeds when it beats the elite's worst
        reward in the buffer it was proposed from; more than a fifth succeeding widens the
        noise, fewer narrows it (the generation-0 population, proposed from no buffer, is
        skipped)."""
        c = self.config
        if c.mutation_adaptation != "one_fifth" or len(self.buffer) == 0 or not batch:
            return
        threshold = self.buffer.rewards[self.elite_indices()[-1]]
        rewards = np.array([e.reward for e in batch])  # failed ones are -inf: no success
        self.success_rate = float(np.mean(rewards > threshold))
        step = c.mutation_adaptation_rate * (self.success_rate - 0.2) / 0.8
        self.mutation_sigma = float(
            np.clip(self.mutation_sigma * np.exp(step), c.mutation_min, c.mutation_sigma)
        )

    def normalized_rewards(self) -> np.ndarray:
        """The network's reward condition of each buffer entry, shape (N,), in ``[0, 1]`` with
        the best 1 (all ones if the rewards are equal): the reward mapped affinely
        (``reward_condition="value"``) or its rank (``"rank"``, ties share their mean rank)."""
        r = self.buffer.rewards
        span = r.max() - r.min()
        if span <= 0:
            return np.ones_like(r)
        if self.config.reward_condition == "rank":
            ranks = _mean_ranks(r)
            return ranks / ranks.max() if ranks.max() > 0 else np.ones_like(r)
        return (r - r.min()) / span

    def _fit_normalizer(self) -> None:
        """Per-time mean and per-dimension scale of the buffer: the network models deviations
        from the buffer's mean trajectory in units of their spread (standard NP practice)."""
        trajs = self.buffer.trajectories
        if self.config.normalize_trajectories == "best":
            self._y_mean = trajs[self.buffer.best_index()]  # (T, d)
        else:
            self._y_mean = trajs.mean(axis=0)  # (T, d)
        spread = np.sqrt(((trajs - self._y_mean) ** 2).mean(axis=(0, 1)))  # (d,)
        self._y_scale = np.maximum(spread, self.config.normalize_floor)

    def _normalize(self, y: np.ndarray, time_index: np.ndarray) -> torch.Tensor:
        """Values ``y`` (n, d) at ``time_index`` (n,) in the network's units."""
        if self.config.normalize_trajectories != "none":
            y = (y - self._y_mean[time_index]) / self._y_scale
        return torch.as_tensor(y, dtype=torch.float32)

    def _denormalize(self, y: torch.Tensor) -> np.ndarray:
        out = y.double().cpu().numpy()
        if self.config.normalize_trajectories != "none":
            out = out * self._y_scale + self._y_mean
        return out

    def _train(self, steps: int) -> None:
        c = self.config
        trajs_np = self.buffer.trajectories
        if c.normalize_trajectories != "none":
            self._fit_normalizer()
            trajs_np = (trajs_np - self._y_mean) / self._y_scale
        trajs = torch.as_tensor(trajs_np, dtype=torch.float32)
        rewards = torch.as_tensor(self.normalized_rewards(), dtype=torch.float32)
        weights = self.training_weights()
        w = None if weights is None else torch.as_tensor(weights, dtype=torch.float32)
        self.model.train()
        total = nll = kl = torch.zeros(())
        for _ in range(steps):
            b = sample_batch(
                trajs, rewards, c.batch_size, c.obs_max, c.n_targets, self.torch_rng, weights=w
            )
            b = type(b)(*(x.to(self.device) for x in b))
            total, nll, kl = self.model.loss(b, c.beta, self._device_generator())
            self._adam.zero_grad(set_to_none=True)
            total.backward()
            self._adam.step()
        self.model.eval()
        self._trained_steps += steps
        self.last_loss = {"loss": total.item(), "nll": nll.item(), "kl": kl.item()}

    def training_weights(self) -> np.ndarray | None:
        """Probabilities (N,) of drawing each buffer entry into a training sample: the elite
        share ``train_elite_share`` spread evenly over the elite, the rest over the others;
        None (uniform) when the share is 0 or everyone is elite."""
        c = self.config
        n = len(self.buffer)
        elite = self.elite_indices()
        if c.train_elite_share <= 0 or len(elite) in (0, n):
            return None
        w = np.full(n, (1.0 - c.train_elite_share) / (n - len(elite)))
        w[elite] = c.train_elite_share / len(elite)
        return w

    def _device_generator(self) -> torch.Generator | None:
        return self.torch_rng if self.device.type == "cpu" else None

    # ------------------------------------------------------------------ state
    def _algo_state(self) -> dict[str, Any]:
        adam = self._adam.state_dict()
        return {
            "model": {k: v.detach().cpu() for k, v in self.model.state_dict().items()},
            "adam_state": {str(k): v for k, v in adam["state"].items()},
            "adam_groups": adam["param_groups"],
            "buffer": self.buffer.state_dict(),
            "trained_steps": self._trained_steps,
            "last_loss": self.last_loss,
            "mutation_sigma": self.mutation_sigma,
            "success_rate": self.success_rate,
        }

    def _load_algo_state(self, state: dict[str, Any]) -> None:
        self.model.load_state_dict(state["model"])
        self.model.to(self.device)
        self._adam.load_state_dict(
            {
                "state": {int(k): v for k, v in state["adam_state"].items()},
                "param_groups": state["adam_groups"],
            }
        )
        self.buffer.load_state_dict(state["buffer"])
        if len(self.buffer):
            self._fit_normalizer()  # derived from the buffer the model was last trained on
        self._trained_steps = int(state["trained_steps"])
        self.last_loss = dict(state["last_loss"])
        self.mutation_sigma = float(state.get("mutation_sigma", self.config.mutation_sigma))
        rate = state.get("success_rate")
        self.success_rate = None if rate is None else float(rate)
