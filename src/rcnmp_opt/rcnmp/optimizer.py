"""``RCNMPOptimizer``: the RC-NMP method (paper section III) as an ask/tell optimizer.

One generation, as the code runs it (``docs/method.md`` has the equations and the RC-NMP+
changes):

``ask`` (:meth:`RCNMPOptimizer._propose`)
    1. sample latents (:data:`~rcnmp_opt.rcnmp.strategies.LATENT_SAMPLERS`);
    2. decode them at the best reward so far (the condition 1.0);
    3. crossover: pairs of latents blended in time, child A|B and its mirror B|A;
    4. mutate: smoothed Gaussian noise in task space on every candidate;
    5. clip to the action box (done by the base class).

    Beside the model's candidates: a local search around the rank-weighted mean of the elite's
    trajectories (``population.refine_search``; :mod:`rcnmp_opt.rcnmp.refine`), and
    blends of the best with rollouts that reached a sub-goal it misses (tasks that report
    ``info["subgoals"]``; ``population.subgoal_blends``); before a first success, on a task that
    reports ``success`` and once a generation's rewards have collapsed, fresh wide draws around
    the initial trajectories (``population.restart_draws``, ``restart_spread``); as an option,
    mutations of the best in one stretch of time (``population.local_mutations``, 0 by default).

``tell`` (:meth:`RCNMPOptimizer._update`), once the generation is complete
    6. buffer: the scored trajectories enter the replay buffer under its retention policy;
    7. adapt: the mutation's step size learns from the generation's success;
    8. train: the model is fitted (warm-started) to the buffer.

The first generation is the initial trajectories and noisy variants of them; the model is
trained for the first time after it is told. Rewards reach the network as conditions in
``[0, 1]`` with the best 1.0 (:data:`~rcnmp_opt.rcnmp.strategies.REWARD_CONDITIONS`), so the
network never sees the task's reward scale.
"""

from __future__ import annotations

import math
import warnings
from types import SimpleNamespace
from typing import Any

import numpy as np
import torch

from rcnmp_opt.core.optimizer import (
    BaseOptimizer,
    Evaluation,
    Proposal,
    check_torch_optimizer_state,
)
from rcnmp_opt.core.threads import blas_threads, torch_threads
from rcnmp_opt.core.torch_safety import avoid_llvm_clash
from rcnmp_opt.rcnmp.config import RCNMPConfig
from rcnmp_opt.rcnmp.gradients import loss_and_grad
from rcnmp_opt.rcnmp.model import RCNMP, init_weights, sample_batch
from rcnmp_opt.rcnmp.numpy_step import NumpyStep
from rcnmp_opt.rcnmp.operators import crossover_latents, draw_cuts, smooth_noise
from rcnmp_opt.rcnmp.refine import REFINEMENTS
from rcnmp_opt.rcnmp.replay import ReplayBuffer
from rcnmp_opt.rcnmp.strategies import (
    LATENT_SAMPLERS,
    NOISE_SHAPES,
    REWARD_CONDITIONS,
    STEP_SIZES,
    Normalizer,
    box_extent,
    floored_unit,
    unit_scale,
)

__all__ = [
    "BLEND_ORIGIN",
    "DRIFT_ORIGIN",
    "LOCAL_ORIGIN",
    "REFINE_ORIGIN",
    "RCNMPConfig",
    "RCNMPOptimizer",
]

REFINE_ORIGIN = "best+mutation"
"""The origin of the refinement candidates (``population.refine_fraction``)."""
DRIFT_ORIGIN = "best+drift"
"""The origin of the candidates carrying the best on along its last move (``drift_candidates``)."""
DRIFT_STEPS = (0.125, 8.0)
"""The range of the drift's multiplier of the best's last move (halved or doubled a generation)."""
BLEND_ORIGIN = "best+subgoal"
"""The origin of the blends of the best with a rollout reaching a sub-goal it misses."""
SUBGOAL_PARTNERS = 5
"""Rollouts kept per sub-goal as blend partners: the best-rewarded that reached it."""
BLEND_WIDTH = 0.05
"""The time scale of a blend's sigmoid, a share of the horizon."""
LOCAL_ORIGIN = "best+local"
"""The origin of the best mutated in one stretch of time (``population.local_mutations``)."""
LOCAL_GAIN = 2.0
"""A local mutation's noise at its window's centre, as a multiple of the mutation's scale."""
RESTART_ORIGIN = "init+restart"
"""The origin of the candidates drawn afresh as the first population's variants
(``population.restart_draws``)."""
SHIFTED_ORIGIN = "shifted"
"""The origin of the decoded samples shifted along the best's last move (``momentum_share``)."""

FLUSH_EVERY: int | None = 50
"""Adam steps between two :func:`flush_tiny_moments` calls of a training (None: never, which
``benchmarks/bench_optimizer.py --reference subnormal`` times)."""

TINY_MOMENT = 1e-30
"""Adam moments smaller than this in magnitude are set to zero (:func:`flush_tiny_moments`)."""


def flush_tiny_moments(adam: torch.optim.Optimizer, below: float = TINY_MOMENT) -> int:
    """Set the Adam moments smaller than ``below`` in magnitude to exactly zero; the number set.

    A weight whose gradient is zero (a ReLU that no sample activates) keeps a first moment that
    shrinks by ``beta1`` each step and after several hundred steps is a subnormal float, which
    CPUs compute with many times slower: after five generations of the bottle defaults 43 % of
    the first moments were subnormal and Adam's step took four to six times as long as on normal
    floats (``docs/benchmarks.md``). Such a moment moves its weight by less than
    ``lr * below / eps`` (3e-25 at the defaults), under the float32 resolution of any weight
    larger than 1e-17. At ``beta1 = 0.9`` a moment needs about 175 steps to fall from 1e-30 to a
    subnormal, so a flush every :data:`FLUSH_EVERY` steps keeps them all normal. Local to this
    optimizer, unlike ``torch.set_flush_denormal`` (a process-wide flag with no getter)."""
    flushed = 0
    with torch.no_grad():
        for state in adam.state.values():
            for key in ("exp_avg", "exp_avg_sq"):
                moment = state.get(key)
                if moment is None:
                    continue
                tiny = moment.abs() < below
                tiny &= moment != 0
                flushed += int(tiny.sum())
                moment.masked_fill_(tiny, 0.0)
    return flushed


def window_stalled(previous: float, mean: float, tolerance: float, measure: str) -> bool:
    """Whether a training window's mean loss ``mean`` fell by less than ``tolerance`` below
    the window before's, ``previous``: a share of ``|previous|`` (``"relative"``) or in loss
    units (``"absolute"``, unchanged when every loss moves by the same constant)."""
    scale = abs(previous) if measure == "relative" else 1.0
    return previous - mean < tolerance * scale


class FlatParameters:
    """The model's parameters as views of one flat tensor, so that Adam steps one tensor.

    Adam's step over the network's 24 weight and bias tensors took 0.44 to 0.57 ms of a 3.2 ms
    training step on the AMD EPYC (torch 2.13.0+cpu), most of it torch's per-tensor bookkeeping,
    not the update (``docs/method.md``, "Gradients by hand"). Every parameter of ``model`` now
    lives in :attr:`flat` (its ``.data`` a view), Adam updates :attr:`flat`, and
    :meth:`gather_grads` copies the parameters' gradients into ``flat.grad`` before each step.
    The update of every number is the same. Checkpoints keep torch's per-parameter Adam state
    (:meth:`adam_state`, :meth:`flat_adam_state`), so a checkpoint written before loads and one
    written now loads in code before.

    The views hold while the model stays where it is: make this after ``model.to(device)``.
    """

    def __init__(self, model: torch.nn.Module) -> None:
        self.params = list(model.parameters())
        with torch.no_grad():
            flat = torch.cat([p.detach().reshape(-1) for p in self.params])
        self.flat = torch.nn.Parameter(flat)
        self.sizes = [p.numel() for p in self.params]
        self._views()

    def _views(self) -> None:
        for p, view in zip(self.params, self.flat.data.split(self.sizes), strict=True):
            p.data = view.view_as(p)

    def __setstate__(self, state: dict[str, Any]) -> None:
        """A deep copy or an unpickled copy: its parameters arrive as tensors of their own (each
        copied apart from :attr:`flat`), so they are made views of the copy's flat tensor again,
        with their values; else the copy's Adam would step a tensor its network does not read."""
        self.__dict__.update(state)
        with torch.no_grad():
            torch.cat([p.detach().reshape(-1) for p in self.params], out=self.flat.data)
        self._views()

    def gather_grads(self) -> None:
        """``flat.grad``: the parameters' gradients, end to end (one copy, into the same tensor
        every step)."""
        grads = [p.grad.reshape(-1) for p in self.params]  # type: ignore[union-attr]
        if self.flat.grad is None:
            self.flat.grad = torch.cat(grads)
        else:
            torch.cat(grads, out=self.flat.grad)

    def grad_arrays(self) -> list[np.ndarray]:
        """Numpy views of ``flat.grad`` (made, as zeros, if missing), one a parameter, in the
        parameters' order and shapes: what :class:`~rcnmp_opt.rcnmp.numpy_step.NumpyStep`
        writes into, so that no gather is needed (CPU only)."""
        if self.flat.grad is None:
            self.flat.grad = torch.zeros_like(self.flat)
        parts = self.flat.grad.split(self.sizes)
        return [g.view_as(p).numpy() for g, p in zip(parts, self.params, strict=True)]

    def adam_state(self, adam: torch.optim.Optimizer) -> dict[str, Any]:
        """Adam's ``state_dict`` as torch writes it for one entry a parameter."""
        full = adam.state_dict()
        entry = full["state"].get(0)
        state: dict[int, dict[str, torch.Tensor]] = {}
        if entry is not None:
            moments = {k: entry[k].split(self.sizes) for k in ("exp_avg", "exp_avg_sq")}
            for i, p in enumerate(self.params):
                state[i] = {"step": entry["step"].clone()}
                state[i].update({k: m[i].view_as(p).clone() for k, m in moments.items()})
        (group,) = full["param_groups"]
        group = {**group, "params": list(range(len(self.params)))}
        return {"state": state, "param_groups": [group]}

    def flat_adam_state(self, state: dict[str, Any]) -> dict[str, Any]:
        """:meth:`adam_state`'s form as the state of Adam on :attr:`flat`; ``ValueError`` where
        it does not fit the parameters (``check_torch_optimizer_state``)."""
        check_torch_optimizer_state(SimpleNamespace(param_groups=[{"params": self.params}]), state)
        entries = {int(k): v for k, v in state["state"].items()}
        (group,) = state["param_groups"]
        flat_group = {**group, "params": [0]}
        if not entries:
            return {"state": {}, "param_groups": [flat_group]}
        if len(entries) != len(self.params):
            raise ValueError(
                f"the torch optimizer state holds {len(entries)} parameters' moments, the "
                f"model has {len(self.params)}"
            )
        ordered = [entries[i] for i in range(len(self.params))]
        steps = {float(e["step"]) for e in ordered}
        if len(steps) != 1:
            raise ValueError(f"the torch optimizer state's parameters took unequal steps: {steps}")
        entry = {"step": ordered[0]["step"]}
        for k in ("exp_avg", "exp_avg_sq"):
            entry[k] = torch.cat([e[k].reshape(-1) for e in ordered])
        return {"state": {0: entry}, "param_groups": [flat_group]}


class RCNMPOptimizer(BaseOptimizer):
    """Reward-Conditioned Neural Movement Primitives as an ask/tell optimizer (maximizes reward).

    Args:
        initial_trajectories: one trajectory (T, d) or demonstrations (n, T, d).
        seed: seeds the optimizer's own numpy and torch generators.
        config: an :class:`RCNMPConfig` (default: RC-NMP+ on the bottle settings).
        preset: a preset name of :data:`~rcnmp_opt.rcnmp.config.PRESETS` instead of ``config``.
        bounds: ``(low, high)`` broadcastable to (T, d); candidates are clipped to them.
        **overrides: settings to change, by flat name (``mutation_sigma=0.2``); unknown names
            raise ``TypeError``.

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
        preset: str | None = None,
        bounds: tuple[Any, Any] | None = None,
        **overrides: Any,
    ) -> None:
        super().__init__(
            initial_trajectories, seed=seed, config=config, preset=preset, bounds=bounds,
            **overrides,
        )  # fmt: skip
        c = self.config
        self.device = _device(c.device)
        m = c.model
        with torch.device("meta"):  # built without touching torch's global random state
            model = RCNMP(
                self.dim,
                m.latent_dim,
                m.encoder_layers,
                m.decoder_layers,
                m.std_floor,
                time_features=m.time_features,
                decoder_basis=m.decoder_basis,
                reward_features=m.reward_features,
            )
        self.model = model.to_empty(device="cpu")
        init_weights(self.model, self.torch_rng)
        self.model.to(self.device)
        avoid_llvm_clash()  # Adam imports torch._dynamo (and triton): see core/torch_safety.py
        # fused: one kernel (the per-tensor loop was a fifth of a step on CPU), on one flat tensor
        self._params = FlatParameters(self.model)
        self._adam = torch.optim.Adam([self._params.flat], lr=c.training.learning_rate, fused=True)
        r = c.replay
        self.buffer = ReplayBuffer(
            self.horizon,
            self.dim,
            keep_last=r.keep_last,
            keep_best=r.keep_best,
            keep_random=r.keep_random,
            capacity=r.capacity,
            keep_top=r.keep_elite,
        )
        self.times = torch.linspace(0.0, 1.0, self.horizon, dtype=torch.float32)
        mut = c.mutation
        self.unit = floored_unit(
            unit_scale(c.units, self.low, self.high), mut.box_min, mut.sigma, self.low, self.high
        )
        """array (d,): one unit of the scales (``units``) in trajectory units, per dimension
        (larger where ``mutation_box_min`` raises the noise of a small one)."""
        first = mut.sigma if mut.initial_sigma is None else mut.initial_sigma
        self.initial_unit = floored_unit(self.unit, mut.initial_box_min, first, self.low, self.high)
        """array (d,): :attr:`unit` for the first population's noise (``initial_noise_box_min``)."""
        _warn_if_noise_misfits_box(c, self.low, self.high, self.unit)
        self.normalizer = Normalizer(
            c.training.normalization, c.training.normalization_floor * self.unit
        )
        self.reward_condition = REWARD_CONDITIONS[c.training.reward_condition]
        self.latent_sampler = LATENT_SAMPLERS[c.population.latents](c.population)
        self.step_size = STEP_SIZES[c.mutation.adaptation](c.mutation)
        self._knot_draws: dict[int, np.ndarray] | None = (
            {} if getattr(self.step_size, "wants_draws", False) else None
        )
        """Candidate id -> its mutation's standard-normal knot draws, until told (for a step
        size that wants them; None otherwise)."""
        self.noise_shape = NOISE_SHAPES[c.mutation.shape](c.mutation)
        """How the mutation's knots are correlated (``mutation.shape``; :data:`NOISE_SHAPES`)."""
        self.refinement = REFINEMENTS[c.population.refine_search](self)
        """The local search of the refinement candidates (``population.refine_fraction``,
        ``population.refine_search``; :mod:`rcnmp_opt.rcnmp.refine`)."""
        self.refine_share = c.population.refine_fraction
        """The local search's share of the next generation (``refine_share="credit"`` moves it
        between one candidate and ``refine_fraction``)."""
        self.stalled = 0
        """Generations told since the buffer's best last improved (``refine_patience``)."""
        self.drift_step = 1.0
        """Multiplier of the best's last move that the drift candidates centre on."""
        self.drift_from: np.ndarray | None = None
        """The best trajectory before the best last improved, (T, d); None before that."""
        self.momentum_step = 1.0
        """Multiplier of the best's last move that ``momentum_share`` shifts samples by."""
        self.subgoal_partners: list[list[tuple[float, np.ndarray]]] | None = None
        """Per sub-goal (an env's ``info["subgoals"]``), the best rollouts reaching it, (reward,
        trajectory), best first; None before any told info had sub-goals."""
        self.best_subgoals: np.ndarray | None = None
        """The sub-goals the best told rollout reached, bools (k,); None before any."""
        self.best_told = -math.inf
        """The best reward of a told rollout with sub-goals."""
        self.succeeded = False
        """Whether a told rollout's info reported ``success`` (``refine_start="success"``)."""
        self.reports_success = False
        """Whether a told info carried a ``success`` key at all (``restart_tasks="success"``)."""
        self.best_trace: list[float] = []
        """The best told reward after each told generation (``restart_gain``)."""
        self.first_mean = -math.inf
        """The mean reward of the first told generation's rollouts that did not fail."""
        self.first_spread = math.nan
        """Best minus mean reward of the first told generation (``restart_spread``)."""
        self.last_spread = math.nan
        """Best minus mean reward of the last told generation, fresh draws left out."""
        self.trained_steps = 0
        """Adam steps taken so far."""
        self.last_train_steps = 0
        """Adam steps of the last training (fewer than configured when it stopped early)."""
        self.last_loss: dict[str, float] = {}
        """Loss, NLL and KL of the last training step."""

    def run_callbacks(self) -> list[Any]:
        """Runs log the model's conditional fidelity in the history's ``fidelity`` column."""
        from rcnmp_opt.rcnmp.diagnostics import FidelityLog

        return [FidelityLog()]

    @property
    def is_trained(self) -> bool:
        """Whether the model has been trained (after the first completed generation)."""
        return self.trained_steps > 0

    # ------------------------------------------------------------------ ask
    def _propose(self, n: int) -> list[Proposal]:
        if self.generation == 0 or len(self.buffer) == 0:
            return self._initial_population(n)
        c = self.config
        p = c.population
        refine = (
            c.mutation.enabled
            and (p.refine_patience is None or self.stalled >= p.refine_patience)
            and (p.refine_start == "now" or self.succeeded)
        )
        n_refine = round(n * self.refine_share) if refine else 0
        if refine and p.refine_share == "credit" and p.refine_fraction > 0 and n > 1:
            n_refine = max(1, n_refine)  # one at least, to keep judging the local search
        n_drift = max(0, min(p.drift, n - n_refine - 1)) if self.drift_from is not None else 0
        missed = self._missed_subgoals()
        n_blend = max(0, min(p.subgoal_blends, n - n_refine - n_drift - 1)) if missed else 0
        local = p.local_until == "end" or not self.succeeded
        n_local = (
            max(0, min(p.local_mutations, n - n_refine - n_drift - n_blend - 1)) if local else 0
        )
        restart = (
            not self.succeeded
            and (p.restart_tasks == "all" or self.reports_success)
            and self.generation >= p.restart_after
            and self._on_plateau()
        )
        n_restart = (
            max(0, min(p.restart_draws, n - n_refine - n_drift - n_blend - n_local - 1))
            if restart
            else 0
        )
        n_model = n - n_refine - n_drift - n_blend - n_local - n_restart
        n_cross = (
            int(n_model * p.crossover_fraction) // 2 * 2 if p.crossover and n_model >= 2 else 0
        )
        n_sample = n_model - n_cross
        with torch_threads(c.num_threads), torch.no_grad():
            z = self.sample_latents(n_model, self.torch_rng)  # 1. latents
            samples = self.decode(z[:n_sample])  # 2. decoded at the best reward
            children = self._crossover(z[n_sample:])  # 3. crossover
        move = self._best_move()
        n_shift = round(n_sample * p.momentum) if move is not None else 0
        if n_shift and move is not None:  # the first samples shifted along the best's last move
            samples[:n_shift] += self.momentum_step * move
        trajs = np.concatenate([samples, children])
        origins = [SHIFTED_ORIGIN] * n_shift + ["sample"] * (n_sample - n_shift)
        origins += ["crossover"] * n_cross
        if c.mutation.enabled:  # 4. mutation
            sigma = np.full(len(trajs), self.current_mutation_scale())
            sigma[n_sample:] *= c.mutation.crossover_scale
            draws = None
            if self._knot_draws is not None:  # kept for the step size (ids as ask() numbers)
                draws = self.rng.standard_normal((len(trajs), c.mutation.knots, self.dim))
                ids = range(self._next_id, self._next_id + n_model)
                self._knot_draws.update(zip(ids, draws, strict=True))
            shape = self.noise_shape.factor(self)
            trajs = trajs + self.noise(len(trajs), sigma, shape=shape, draws=draws)
            origins = [o + "+mutation" for o in origins]
        if n_refine:  # local search around the elite (or the best), beside the model
            first = self._next_id + len(trajs)  # ask() numbers the proposals in order
            ids = range(first, first + n_refine)
            trajs = np.concatenate([trajs, self.refinement.propose(self, n_refine, ids)])
            origins += [REFINE_ORIGIN] * n_refine
        if n_drift > 0 and move is not None:  # the best carried on along its last move
            best = self.buffer.trajectories[self.buffer.best_index()]
            k = self.drift_step * 2.0 ** (np.arange(n_drift) - (n_drift - 1) / 2)
            trajs = np.concatenate([trajs, best + k[:, None, None] * move])
            origins += [DRIFT_ORIGIN] * n_drift
        if n_blend:
            trajs = np.concatenate([trajs, self._subgoal_blends(n_blend, missed)])
            origins += [BLEND_ORIGIN] * n_blend
        if n_local:
            trajs = np.concatenate([trajs, self._local_mutations(n_local)])
            origins += [LOCAL_ORIGIN] * n_local
        if n_restart:  # off a plateau before the first success: the first population's spread
            trajs = np.concatenate([trajs, self._first_variants(n_restart, p.restart_width)])
            origins += [RESTART_ORIGIN] * n_restart
        return [Proposal(t, o) for t, o in zip(trajs, origins, strict=True)]

    def _on_plateau(self) -> bool:
        """Whether the best told reward gained at most ``population.restart_gain`` of its lead
        over the first generation's mean in the last ``restart_after`` generations (always True
        when the gain is None, never before that many generations were told after the first; a
        best or mean that is not finite, all rollouts failed, counts as a plateau), and, with
        ``population.restart_spread``, whether the last told generation's rewards collapsed: its
        best minus its mean (fresh draws left out) at most that share of the first generation's
        (an undefined spread, fewer than two rewards, counts as collapsed)."""
        p = self.config.population
        if p.restart_spread is not None:
            last, first = self.last_spread, self.first_spread
            if math.isfinite(last) and math.isfinite(first) and last > p.restart_spread * first:
                return False
        if p.restart_gain is None:
            return True
        trace, k = self.best_trace, p.restart_after
        if len(trace) <= k:
            return False
        best, before = trace[-1], trace[-1 - k]
        if not (math.isfinite(best) and math.isfinite(before) and math.isfinite(self.first_mean)):
            return True
        return best - before <= p.restart_gain * max(0.0, best - self.first_mean)

    def _local_mutations(self, n: int) -> np.ndarray:
        """``n`` trajectories (n, T, d): the buffer's best plus the mutation's smoothed noise
        (independent knots, at the current scale) times a Gaussian window of time, of width
        ``population.local_width`` of the horizon, centred on a uniformly drawn time and
        :data:`LOCAL_GAIN` high, so that one stretch of the trajectory moves and the rest stays."""
        best = self.buffer.trajectories[self.buffer.best_index()]
        T = self.horizon
        centres = self.rng.uniform(0.0, T, (n, 1))
        width = self.config.population.local_width * T
        window = LOCAL_GAIN * np.exp(-0.5 * ((np.arange(T) - centres) / width) ** 2)
        return best + window[..., None] * self.noise(n, self.current_mutation_scale())

    def _missed_subgoals(self) -> list[int]:
        """The sub-goals the best told rollout misses that some rollout reached."""
        if self.best_subgoals is None or self.subgoal_partners is None:
            return []
        return [
            j for j, hit in enumerate(self.best_subgoals) if not hit and self.subgoal_partners[j]
        ]

    def _subgoal_blends(self, n: int, missed: list[int]) -> np.ndarray:
        """``n`` trajectories (n, T, d), in pairs: the buffer's best blended in time into a
        rollout that reached a sub-goal it misses (one picked at random among ``missed``, its
        partner among the best that reached it), and the mirror blend, each through a sigmoid
        of width :data:`BLEND_WIDTH` of the horizon centred on a random time."""
        assert self.subgoal_partners is not None
        best = self.buffer.trajectories[self.buffer.best_index()]
        T = self.horizon
        out = []
        for _ in range((n + 1) // 2):
            partners = self.subgoal_partners[missed[self.rng.integers(len(missed))]]
            other = partners[self.rng.integers(len(partners))][1]
            cut = self.rng.uniform(0.05, 0.95) * T
            w = 1.0 / (1.0 + np.exp(-(np.arange(T) - cut) / (BLEND_WIDTH * T)))[:, None]
            out += [best * (1.0 - w) + other * w, other * (1.0 - w) + best * w]
        return np.stack(out[:n])

    def _learn_subgoals(self, batch: list[Evaluation]) -> None:
        """Keep, per sub-goal of the told infos (``info["subgoals"]``: bools, one per sub-goal,
        the same number every rollout), the best rollouts that reached it, and the sub-goals of
        the best told rollout."""
        for e in batch:
            if e.failed or not e.info or e.info.get("subgoals") is None:
                continue
            hit = np.asarray(e.info["subgoals"]).astype(bool).ravel()
            if self.subgoal_partners is None:
                self.subgoal_partners = [[] for _ in hit]
            if len(hit) != len(self.subgoal_partners):
                raise ValueError(
                    f"info['subgoals'] must hold the same number of sub-goals every rollout: "
                    f"{len(self.subgoal_partners)} before, {len(hit)} now"
                )
            if e.reward > self.best_told:
                self.best_told, self.best_subgoals = float(e.reward), hit
            for j in np.flatnonzero(hit):
                kept = self.subgoal_partners[j]
                kept.append((float(e.reward), e.candidate.trajectory.copy()))
                kept.sort(key=lambda x: -x[0])
                del kept[SUBGOAL_PARTNERS:]

    def _best_move(self) -> np.ndarray | None:
        """The buffer's best trajectory minus the best before it, (T, d): the move that
        ``drift_candidates`` carry on (``best + k * move``, ``k`` on a ladder of factors of 2
        centred on :attr:`drift_step` in log scale) and ``momentum_share`` shifts samples by
        (:attr:`momentum_step` moves), as the mean of CMA-ES moves along its selection's; None
        before the best has moved."""
        if self.drift_from is None:
            return None
        move: np.ndarray = self.buffer.trajectories[self.buffer.best_index()] - self.drift_from
        return move

    def _initial_population(self, n: int) -> list[Proposal]:
        """The initial trajectories, then noisy variants of them (smoother and wider than later
        mutations under the RC-NMP+ settings; with ``initial_noise_spread``, each variant at its
        own scale)."""
        init = self.initial_trajectories
        k = min(n, len(init))
        props = [Proposal(init[i], "init") for i in range(k)]
        if n > k:
            props += [Proposal(t, "init+mutation") for t in self._first_variants(n - k)]
        return props

    def _first_variants(self, n: int, width: float = 1.0) -> np.ndarray:
        """``n`` noisy variants (n, T, d) of the initial trajectories, in turn, as the first
        population draws them (``initial_noise``, ``initial_knots``, ``initial_noise_spread``),
        their noise ``width`` times as wide (the restart draws' ``restart_width``)."""
        init = self.initial_trajectories
        m = self.config.mutation
        sigma: float | np.ndarray = m.scheduled(0) if m.initial_sigma is None else m.initial_sigma
        sigma = sigma * width
        base = init[np.arange(n) % len(init)]
        if m.initial_spread > 1:  # scales log-evenly over the spread, in random order
            ladder = m.initial_spread ** np.linspace(-1.0, 1.0, n)
            sigma = sigma * self.rng.permutation(ladder)
        return base + self.noise(n, sigma, m.initial_knots) * (self.initial_unit / self.unit)

    def _crossover(self, z: torch.Tensor) -> np.ndarray:
        """Children (2m, T, d) of the latent pairs ``z[:m]``, ``z[m:]``: each decoded with the
        first latent before a random cut time and the second after it, and the mirror child."""
        m = len(z) // 2
        if m == 0:
            return np.empty((0, self.horizon, self.dim))
        lo, hi = (max(1, round(f * self.horizon)) for f in self.config.population.crossover_range)
        cuts = draw_cuts(self.rng, m, lo, max(hi, lo + 1))
        return self.decode(crossover_latents(z[:m], z[m:], cuts, self.horizon))  # (2m, T, L)

    def noise(
        self,
        n: int,
        sigma: float | np.ndarray,
        n_knots: int | None = None,
        shape: np.ndarray | None = None,
        draws: np.ndarray | None = None,
    ) -> np.ndarray:
        """Smoothed noise (n, T, d) of the mutation's spline, ``sigma`` in ``units``, its knots
        correlated by the factor ``shape`` (None: independent), from the standard normals
        ``draws`` (n, knots, d) where given (:func:`smooth_noise`)."""
        m = self.config.mutation
        knots = m.knots if n_knots is None else n_knots
        noise = smooth_noise(
            self.rng, n, self.horizon, self.dim, sigma, n_knots=knots, degree=m.degree,
            shape=shape, draws=draws,
        )  # fmt: skip
        return noise * self.unit

    def current_mutation_scale(self) -> float:
        """The mutation noise of the generation being proposed (in ``units``: trajectory units
        by default, else fractions of each dimension's action range, :attr:`unit`)."""
        return self.step_size.scale(self.generation)

    def current_step_size(self) -> float:
        """The mutation's step size for the next generation (:meth:`current_mutation_scale`)."""
        return float(self.current_mutation_scale())

    def elite_scale(self) -> float:
        """The elite samplers' latent noise, in posterior std units: ``elite_scale``, times the
        mutation's step size over its first one under ``elite_adaptation="step_size"``."""
        p, m = self.config.population, self.config.mutation
        if p.elite_adaptation == "fixed" or m.sigma <= 0:
            return p.elite_scale
        return p.elite_scale * self.current_mutation_scale() / m.sigma

    # ------------------------------------------------------------------ the model
    def standard_normal(self, n: int, generator: torch.Generator) -> torch.Tensor:
        """``n`` standard normal latents (n, L) drawn with ``generator``, on the device."""
        eps = torch.randn((n, self.config.model.latent_dim), generator=generator)
        return eps.to(self.device)

    def sample_latents(self, n: int, generator: torch.Generator) -> torch.Tensor:
        """``n`` latents (n, L) of the configured sampler, drawn with ``generator``."""
        return self.latent_sampler.sample(self, n, generator)

    def decode(self, z: torch.Tensor, reward: float = 1.0) -> np.ndarray:
        """Mean trajectories (n, T, d), in trajectory units, decoded from latents ``z`` (n, L)
        or per-time latents (n, T, L) at the normalized ``reward`` condition (1.0: the best)."""
        with torch.no_grad():
            cond = torch.full((len(z), 1), float(reward), device=self.device)
            phi = None
            if self.model.decoder_basis:  # the bumps of the time grid, computed once
                basis = self.model.grid_basis(self.horizon, self.device, torch.float32)
                phi = basis.expand(len(z), -1, -1)
            times = self.times.to(self.device)
            mean, _ = self.model.decode(z.to(self.device), times, cond, phi)
        return self.normalizer.inverse(mean)

    def encode_entries(
        self, index: np.ndarray, generator: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior mean and log-variance, each (n, L), of the buffer entries ``index`` (n,),
        each observed at ``obs_max`` random time points with its own reward condition (as in
        training, paper eq. 2's ``q(z | O, r)``)."""
        index = np.asarray(index, dtype=int)
        T, k = self.horizon, self.config.training.obs_max
        t_idx = torch.randint(T, (len(index), k), generator=generator).numpy()  # (n, k)
        y = self.buffer.trajectories[index[:, None], t_idx]  # (n, k, d)
        obs_y = self.normalizer.points(y.reshape(-1, self.dim), t_idx.reshape(-1))
        obs_y = obs_y.reshape(len(index), k, self.dim).to(self.device)
        obs_t = self.times[torch.as_tensor(t_idx)][..., None].to(self.device)
        cond = torch.as_tensor(self.normalized_rewards()[index], dtype=torch.float32)
        with torch.no_grad():
            return self.model.encode(obs_t, obs_y, cond[:, None].to(self.device))

    def sample(self, n: int, *, reward: float = 1.0, variance: float | None = None) -> np.ndarray:
        """Decode ``n`` trajectories, shape (n, T, d), from prior latents ``N(0, variance I)``
        conditioned on a normalized ``reward`` (1.0: the best so far; see
        :meth:`normalized_rewards`), without crossover or mutation. ``variance`` defaults to
        the prior variance of the current generation. Needs a trained model (one ``tell``)."""
        if not self.is_trained:
            raise RuntimeError("sample() needs a trained model: tell() a generation first")
        if variance is None:
            variance = min(self.generation + 1.0, self.config.population.prior_variance_max)
        eps = torch.randn((n, self.config.model.latent_dim), generator=self.torch_rng)
        with torch_threads(self.config.num_threads):
            return self.decode(eps * float(variance) ** 0.5, reward)

    # ------------------------------------------------------------------ the buffer
    def normalized_rewards(self) -> np.ndarray:
        """The network's reward condition of each buffer entry, shape (N,), in ``[0, 1]`` with
        the best 1 (see ``training.reward_condition``)."""
        return self.reward_condition(self.buffer.rewards)

    def elite_indices(self) -> np.ndarray:
        """Buffer indices of the elite, best first: every entry whose reward is at least the
        ``elite_count``-th best (ties included), shape (k,)."""
        r = self.buffer.rewards
        if len(r) == 0:
            return np.empty(0, dtype=int)
        threshold = np.sort(r)[::-1][min(self.config.elite_count, len(r)) - 1]
        idx = np.flatnonzero(r >= threshold)
        return idx[np.argsort(-r[idx], kind="stable")]

    def training_weights(self) -> np.ndarray | None:
        """Probabilities (N,) of drawing each buffer entry into a training sample: the elite
        share spread evenly over the elite, the rest over the others; None (uniform) when the
        share is 0 or everyone is elite."""
        share = self.config.training.elite_share
        n = len(self.buffer)
        elite = self.elite_indices()
        if share <= 0 or len(elite) in (0, n):
            return None
        w = np.full(n, (1.0 - share) / (n - len(elite)))
        w[elite] = share / len(elite)
        return w

    # ------------------------------------------------------------------ tell
    def _update(self, batch: list[Evaluation]) -> None:
        # The step sizes are judged against the buffer the generation was proposed from.
        threshold = self.buffer.rewards[self.elite_indices()[-1]] if len(self.buffer) else None
        best = float(self.buffer.rewards.max()) if len(self.buffer) else None
        reference = self.buffer.trajectories[self.buffer.best_index()] if len(self.buffer) else None
        self._store(batch)  # 6. buffer
        self._learn_subgoals(batch)
        improved = best is None or self.buffer.rewards.max() > best
        self.stalled = 0 if improved else self.stalled + 1
        self.succeeded = self.succeeded or any(
            bool(e.info.get("success")) for e in batch if e.info and not e.failed
        )
        self.reports_success = self.reports_success or any(
            "success" in e.info for e in batch if e.info
        )
        if improved and reference is not None:
            self.drift_from = reference
        own = [e.reward for e in batch if not e.failed and e.candidate.origin != RESTART_ORIGIN]
        self.last_spread = float(np.max(own) - np.mean(own)) if len(own) > 1 else math.nan
        if not self.best_trace:  # a told reward that did not fail is finite (tell checks)
            kept = [e.reward for e in batch if not e.failed]
            self.first_mean = float(np.mean(kept)) if kept else -math.inf
            self.first_spread = self.last_spread
        self.best_trace.append(self._best_reward)
        model = [e.reward for e in batch if _from_model(e)]
        local = [e for e in batch if e.candidate.origin == REFINE_ORIGIN]
        drift = [e.reward for e in batch if e.candidate.origin == DRIFT_ORIGIN]
        draws = self._told_draws(batch)
        if threshold is not None and model:  # 7. adapt (failed rollouts are -inf: no success)
            self.step_size.adapt(np.array(model), float(threshold), draws)
        if best is not None and drift:  # the drift's multiplier: doubled when it beat the best
            self.drift_step = _doubled_or_halved(self.drift_step, max(drift) > best)
        shifted = [e.reward for e in batch if e.candidate.origin.startswith(SHIFTED_ORIGIN)]
        unshifted = [e.reward for e in batch if e.candidate.origin.startswith("sample")]
        if shifted and unshifted:  # two-point: doubled when a shifted sample beat the others
            won = max(shifted) > max(unshifted)
            self.momentum_step = _doubled_or_halved(self.momentum_step, won)
        if reference is not None:  # the knots' shape learns from the model's successful steps
            told = [e for e in batch if _from_model(e) and not e.failed]
            told.sort(key=lambda e: -e.reward)
            if told:
                trajs = np.stack([e.candidate.trajectory for e in told])
                self.noise_shape.learn(self, trajs, reference)
        if best is not None and local:
            self.refinement.learn(self, local, best)
            self._credit_local_search(batch)
        if len(self.buffer) == 0:
            return
        t = self.config.training
        first = not self.is_trained
        tolerance = None if first else t.stop_tolerance
        with torch_threads(self.config.num_threads):  # 8. train
            self._train(t.steps_after(self.generation, first=first), tolerance)

    def _store(self, batch: list[Evaluation]) -> None:
        """Add a told generation to the buffer; failed rollouts are never trained on, and the
        initial demonstrations always enter it (paper III)."""
        ok = [e for e in batch if not e.failed]
        if len(self.buffer) == 0:
            demos = [e for e in ok if e.candidate.origin == "init"]
            if demos:
                self.buffer.add(*_arrays(demos))
            ok = [e for e in ok if e.candidate.origin != "init"]
        if ok:
            self.buffer.add_generation(*_arrays(ok), self.rng)

    def _train(self, steps: int, tolerance: float | None = None) -> None:
        """``steps`` Adam steps on the buffer; with a ``tolerance``, stop early once the mean
        loss of a window of ``training.stop_window`` steps is not below the previous window's by
        at least that share of it (``training.stop_measure="relative"``) or that much loss
        (``"absolute"``, nats a point: a Gaussian NLL's offset depends on the data's scale, its
        differences do not); windows, since one mini-batch's loss is noisy."""
        t = self.config.training
        trajs_np = self.buffer.trajectories
        if self.normalizer.active:
            self.normalizer.fit(trajs_np, self.buffer.best_index())
            trajs_np = self.normalizer.transform(trajs_np)
        trajs = torch.as_tensor(trajs_np, dtype=torch.float32)
        rewards = torch.as_tensor(self.normalized_rewards(), dtype=torch.float32)
        weights = self.training_weights()
        w = None if weights is None else torch.as_tensor(weights, dtype=torch.float32)
        noise = self.torch_rng if self.device.type == "cpu" else None
        numpy_step = None
        if t.gradients == "numpy" and self.device.type == "cpu":  # rcnmp/numpy_step.py
            numpy_step = NumpyStep(
                self.model, self._params.grad_arrays(), trajs.numpy(), rewards.numpy(),
                w, t.batch_size, t.obs_max, t.n_targets,
            )  # fmt: skip

        def step() -> tuple[Any, Any, Any]:
            """One step's batch and gradient, on ``flat.grad``; its (total, nll, kl) losses."""
            if numpy_step is not None:
                return numpy_step(self.torch_rng, t.beta)
            b = sample_batch(
                trajs, rewards, t.batch_size, t.obs_max, t.n_targets, self.torch_rng, weights=w
            ).to(self.device)
            if t.gradients != "autograd":  # by hand, in torch
                out = loss_and_grad(self.model, b, t.beta, noise, self.horizon)
            else:
                out = self.model.loss(b, t.beta, noise, self.horizon)
                self.model.zero_grad(set_to_none=True)
                out[0].backward()
            self._params.gather_grads()
            return out[0].detach(), out[1].detach(), out[2].detach()

        self.model.train()
        losses = (0.0, 0.0, 0.0)
        window: Any = 0.0
        previous: float | None = None
        done = 0
        with blas_threads(self.config.num_threads):
            for done in range(1, steps + 1):
                losses = step()
                self._adam.step()
                if FLUSH_EVERY and done % FLUSH_EVERY == 0:
                    flush_tiny_moments(self._adam)
                if tolerance is None:
                    continue
                window = window + losses[0]
                if done % t.stop_window == 0:
                    mean = float(window) / t.stop_window
                    if previous is not None and window_stalled(
                        previous, mean, tolerance, t.stop_measure
                    ):
                        break
                    previous, window = mean, 0.0
        self.model.eval()
        self.trained_steps += done
        self.last_train_steps = done
        self.last_loss = dict(zip(("loss", "nll", "kl"), map(float, losses), strict=True))

    def _credit_local_search(self, batch: list[Evaluation]) -> None:
        """``refine_share="credit"``: the share grows when the generation's best came from the
        local search and shrinks when it came from the model, ``share *= exp(win - share)``,
        so it holds where the local search makes the best as often as its share of the
        candidates, between one candidate and ``refine_fraction``."""
        p = self.config.population
        told = [e for e in batch if not e.failed]
        if p.refine_share != "credit" or not told:
            return
        win = float(max(told, key=lambda e: e.reward).candidate.origin == REFINE_ORIGIN)
        low = 1.0 / self.config.population_size
        share = self.refine_share * math.exp(win - self.refine_share)
        self.refine_share = min(p.refine_fraction, max(low, share))

    def _told_draws(self, batch: list[Evaluation]) -> np.ndarray | None:
        """The knot draws (N, knots, d) of the batch's model candidates, in the batch's order,
        dropped from the store; None unless the step size keeps draws and every one has them
        (a candidate asked before a checkpoint restore has none)."""
        if self._knot_draws is None:
            return None
        held = [self._knot_draws.pop(e.candidate.id, None) for e in batch if _from_model(e)]
        if len(self._knot_draws) > 20 * self.config.population_size:  # never told: forget
            for key in sorted(self._knot_draws)[: len(self._knot_draws) // 2]:
                del self._knot_draws[key]
        if not held or any(d is None for d in held):
            return None
        return np.stack([d for d in held if d is not None])

    # ------------------------------------------------------------------ state
    def _algo_state(self) -> dict[str, Any]:
        adam = self._params.adam_state(self._adam)
        return {
            "model": {k: v.detach().cpu() for k, v in self.model.state_dict().items()},
            "adam_state": {str(k): v for k, v in adam["state"].items()},
            "adam_groups": adam["param_groups"],
            "buffer": self.buffer.state_dict(),
            "trained_steps": self.trained_steps,
            "last_loss": self.last_loss,
            **self.step_size.state_dict(),
            **self.noise_shape.state_dict(),
            **self.refinement.state_dict(),
            "stalled": self.stalled,
            "succeeded": self.succeeded,
            "reports_success": self.reports_success,
            "best_trace": list(self.best_trace),
            "first_mean": None if math.isinf(self.first_mean) else self.first_mean,
            "first_spread": None if math.isnan(self.first_spread) else self.first_spread,
            "last_spread": None if math.isnan(self.last_spread) else self.last_spread,
            "refine_share": self.refine_share,
            "drift_step": self.drift_step,
            "momentum_step": self.momentum_step,
            "drift_from": self.drift_from,
            **self._subgoal_state(),
        }

    def _subgoal_state(self) -> dict[str, Any]:
        if self.subgoal_partners is None:
            return {"subgoal_partners": None}
        shape = (0, self.horizon, self.dim)
        partners = [
            {
                "rewards": [r for r, _ in kept],
                "trajectories": np.stack([t for _, t in kept]) if kept else np.zeros(shape),
            }
            for kept in self.subgoal_partners
        ]
        return {
            "subgoal_partners": partners,
            "best_subgoals": self.best_subgoals,
            "best_told": None if math.isinf(self.best_told) else self.best_told,
        }

    def _load_algo_state(self, state: dict[str, Any]) -> None:
        # Called on a fresh optimizer made from the state's config (BaseOptimizer.load_state_dict):
        # anything that disagrees with that config raises before the state is used.
        try:
            self.model.load_state_dict(state["model"])
        except RuntimeError as exc:
            raise ValueError(f"the model's weights do not fit its config: {exc}") from None
        self.model.to(self.device)
        adam = {
            "state": {int(k): v for k, v in state["adam_state"].items()},
            "param_groups": state["adam_groups"],
        }
        self._adam.load_state_dict(self._params.flat_adam_state(adam))
        held = len(state["buffer"]["rewards"])
        if held > self.buffer.capacity:
            raise ValueError(
                f"the replay buffer holds {held} entries, more than its config's capacity "
                f"{self.buffer.capacity}"
            )
        self.buffer.load_state_dict(state["buffer"])
        if len(self.buffer):  # the fit of the buffer the model was last trained on
            self.normalizer.fit(self.buffer.trajectories, self.buffer.best_index())
        self.trained_steps = int(state["trained_steps"])
        self.last_loss = dict(state["last_loss"])
        self.step_size.load_state_dict(state)
        self.noise_shape.load_state_dict(state)
        self.refinement.load_state_dict(state)
        self.stalled = int(state.get("stalled", 0))
        self.succeeded = bool(state.get("succeeded", False))
        self.reports_success = bool(state.get("reports_success", self.succeeded))
        self.best_trace = [float(b) for b in state.get("best_trace", [])]
        first_mean = state.get("first_mean")
        self.first_mean = -math.inf if first_mean is None else float(first_mean)
        spreads = (state.get("first_spread"), state.get("last_spread"))
        self.first_spread, self.last_spread = (math.nan if v is None else float(v) for v in spreads)
        self.refine_share = float(state.get("refine_share", self.config.population.refine_fraction))
        self.drift_step = float(state.get("drift_step", 1.0))
        self.momentum_step = float(state.get("momentum_step", 1.0))
        drift_from = state.get("drift_from")
        if drift_from is not None:
            drift_from = np.asarray(drift_from, np.float64)
            if drift_from.shape != (self.horizon, self.dim):
                raise ValueError(
                    f"drift_from must have shape {(self.horizon, self.dim)}, got {drift_from.shape}"
                )
        self.drift_from = drift_from
        self._load_subgoals(state)

    def _load_subgoals(self, state: dict[str, Any]) -> None:
        """The sub-goals' partners and the best's sub-goals of a state (none in older states)."""
        saved = state.get("subgoal_partners")
        partners: list[list[tuple[float, np.ndarray]]] | None = None
        if saved is not None:
            partners = []
            for kept in saved:
                rewards = [float(r) for r in kept["rewards"]]
                trajs = np.asarray(kept["trajectories"], np.float64)
                if trajs.shape != (len(rewards), self.horizon, self.dim):
                    raise ValueError(
                        "subgoal_partners' trajectories must have shape "
                        f"{(len(rewards), self.horizon, self.dim)}, got {trajs.shape}"
                    )
                partners.append(list(zip(rewards, trajs, strict=True)))
        best, told = state.get("best_subgoals"), state.get("best_told")
        self.subgoal_partners = partners
        self.best_subgoals = None if best is None else np.asarray(best, bool).ravel()
        self.best_told = -math.inf if told is None else float(told)


def _doubled_or_halved(step: float, won: bool) -> float:
    """A multiplier of the best's last move after a generation: doubled when its candidates won,
    halved when not, kept in :data:`DRIFT_STEPS`."""
    return float(np.clip(step * (2.0 if won else 0.5), *DRIFT_STEPS))


def _from_model(e: Evaluation) -> bool:
    """Whether a told candidate came from the model (not the local search, the drift, the
    sub-goal blends, the local mutations or the restart draws): the candidates the step-size rule
    judges."""
    return e.candidate.origin not in (
        REFINE_ORIGIN, DRIFT_ORIGIN, BLEND_ORIGIN, LOCAL_ORIGIN, RESTART_ORIGIN
    )  # fmt: skip


NOISE_TO_BOX = (0.005, 0.5)
"""The range of the mutation noise over the action box's extent outside which
:func:`_warn_if_noise_misfits_box` warns (the protocol's tasks lie between 0.016 and 0.14)."""


def _warn_if_noise_misfits_box(
    config: RCNMPConfig, low: np.ndarray, high: np.ndarray, unit: np.ndarray
) -> None:
    """Warn when the absolute noise (``units="trajectory"``) is tiny or huge next to a bounded
    dimension of the action box: the defaults were chosen for trajectories about a unit wide,
    so without ``mutation_box_min`` a task in millimetres would be searched at a thousandth of
    that scale, and one in kilometres is searched at a thousand times it."""
    if config.units != "trajectory" or not config.mutation.enabled:
        return
    extent = box_extent(low, high)
    bounded = np.isfinite(extent) & (extent > 0)
    if not bounded.any():
        return
    sigma = config.mutation.sigma
    ratio = sigma * unit[bounded] / extent[bounded]  # unit: 1 but where mutation_box_min acts
    lo, hi = NOISE_TO_BOX
    if lo <= ratio.min() and ratio.max() <= hi:
        return
    share = f"{ratio.min():.2g}" + ("" if ratio.min() == ratio.max() else f" to {ratio.max():.2g}")
    warnings.warn(
        f"the mutation noise ({sigma:g}, in the trajectory's units) is {share} of the action "
        f"box's extent per dimension ({np.round(extent, 4).tolist()}), "
        f"outside [{lo:g}, {hi:g}]: the defaults are absolute, chosen for trajectories about a "
        "unit wide (mutation_box_min raises them in a wide box, nothing lowers them in a narrow "
        "one). Set units='action_range' (the scales become fractions of the box) or "
        "mutation_sigma, initial_noise, mutation_min and normalize_floor in your task's units",
        UserWarning,
        stacklevel=3,
    )


def _device(name: str) -> torch.device:
    """The torch device ``name`` names, or ``ValueError`` when this torch cannot use it."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError as exc:
        raise ValueError(f"device {name!r} is not a torch device: {exc}") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            has = (
                f"CUDA {torch.version.cuda} but sees no GPU"
                if torch.version.cuda
                else "no CUDA support (a CPU-only build)"
            )
            raise ValueError(
                f"device {name!r} is not available: this torch ({torch.__version__}) has {has}; "
                "use device='cpu' (or 'auto': CUDA when available)"
            )
        count = torch.cuda.device_count()
        if device.index is not None and device.index >= count:
            raise ValueError(
                f"device {name!r} is not available: this torch sees {count} CUDA device(s)"
            )
    return device


def _arrays(evaluations: list[Evaluation]) -> tuple[np.ndarray, np.ndarray]:
    trajs = np.stack([e.candidate.trajectory for e in evaluations])
    return trajs, np.array([e.reward for e in evaluations])
