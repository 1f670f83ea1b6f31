"""Bayesian optimization (Optuna's ``GPSampler``) on the shared RBF basis weights, ask/tell.

Search space. The parameters are the weights of the shared :class:`~rcnmp_opt.core.basis.RBFBasis`
(``n_basis`` per task-space dimension), offsets added to ``initial_trajectories[0]``, as for
REPS and CMA-ES. Each weight of dimension ``j`` is searched in ``[-b_j, b_j]`` with
``b_j = weight_range * range_j``, ``range_j`` the action box's extent ``high - low`` in that
dimension (the smallest over time; ``unbounded_range`` where the box is unbounded). The basis
rows are non-negative and sum to one, so the offsets stay within ``[-b_j, b_j]`` too; the base
class clips the trajectories to the action box.

The model. Optuna's ``GPSampler``: a Gaussian process with a Matern 5/2 kernel with one length
scale per weight (ARD), its hyperparameters fitted by maximum a posteriori on the told rewards
(standardized), and log expected improvement maximized by quasi-random sampling and L-BFGS-B
local searches (from the best point told so far and from the best of ``n_preliminary_samples``
quasi-random points: Optuna's default is 2048; 512 here halves the time of a generation, and in
a small check, BottlePassing2D with 3 seeds and 150 rollouts, both found a success once).
Until ``n_startup_trials`` rollouts have been told, candidates are drawn uniformly in the
weight box (Optuna's ``RandomSampler``); with ``include_initial`` the very first candidate is
the initial trajectory itself (all weights zero).

How a generation is formed. ``ask(n)`` calls Optuna's ``study.ask()`` ``n`` times. Every
candidate asked and not yet learned from is a *running* trial of the study, and ``GPSampler``
then maximizes q-batch log expected improvement (qLogEI) conditioned on the running trials:
their unknown rewards are integrated out with 128 quasi-Monte-Carlo fantasies from the GP's
joint posterior, so the batch is chosen greedily one candidate after the other, each one
improving on the fantasized outcomes of those before it. This covers the candidates of earlier
generations still pending as well.

Tells. The rewards of a generation are handed to the study when the generation is complete
(``_update``), late tells with the rest. A failed rollout is told as Optuna's failed trial: the
GP leaves it out (it does not learn that the region is bad).

Checkpoints hold plain values: every trial of the study in order (its weights, its state and its
reward), the states of the two numpy ``RandomState`` generators the samplers draw from, and the
GP hyperparameters ``GPSampler`` keeps from its last fit (its starting point for the next fit).
``load`` replays the trials into a fresh in-memory study and sets those, so a restored
optimizer asks exactly what the original would have. These are private attributes of Optuna's
samplers: a checkpoint is tied to its Optuna version, and another version refuses it.

Cost. Every ``study.ask()`` refits the GP and optimizes the acquisition function: the cost of a
generation grows with ``population_size`` and with the number of rollouts told (the fit is cubic
in it), so BO suits budgets of hundreds to a few thousand rollouts. torch and the BLAS library
under numpy run on ``num_threads`` threads meanwhile (default 1: the GP's many small matrix
operations run fastest on one; on two busy cores, two BLAS threads made a generation eight
times slower). The state grows with the run (one row of weights per rollout). torch, which
``GPSampler`` uses, is imported at the first ``ask`` that fits a GP, not when this module is
imported.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from typing import Any

import numpy as np
import optuna
from optuna.distributions import BaseDistribution, FloatDistribution
from optuna.trial import TrialState
from threadpoolctl import threadpool_limits

from rcnmp_opt.core.basis import RBFBasis
from rcnmp_opt.core.checkpoint import (
    CheckpointError,
    random_state_from_plain,
    random_state_to_plain,
)
from rcnmp_opt.core.config import BaseConfig, check_int, check_number, config
from rcnmp_opt.core.optimizer import BaseOptimizer, Evaluation, Proposal
from rcnmp_opt.core.threads import torch_threads

__all__ = ["BO", "BOConfig"]


@config
class BOConfig(BaseConfig):
    """Bayesian-optimization settings.

    >>> BOConfig().population_size, BOConfig().n_basis, BOConfig().weight_range
    (10, 5, 0.25)
    """

    population_size: int = 10
    """Candidates per generation: the batch of ``study.ask()`` calls chosen by qLogEI at once."""
    n_basis: int = 5
    """RBF basis functions per task-space dimension (>= 2)."""
    weight_range: float = 0.25
    """Half-width of each weight's search interval, a fraction of its dimension's action range."""
    unbounded_range: float = 1.0
    """The action range (trajectory units) assumed for a dimension whose action box is unbounded."""
    n_startup_trials: int = 10
    """Rollouts told before the GP is used; until then candidates are uniform in the weight box."""
    include_initial: bool = True
    """Make the very first candidate the initial trajectory (all weights zero)."""
    n_preliminary_samples: int = 512
    """Quasi-random points scored by the acquisition function before its local searches."""
    num_threads: int | None = 1
    """Torch and BLAS threads while the GP is fitted and used (None: leave them as they are)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        check_int(self, "n_basis", 2)
        check_number(self, "weight_range", positive=True)
        check_number(self, "unbounded_range", positive=True)
        check_int(self, "n_startup_trials", 1)
        check_int(self, "n_preliminary_samples", 1)
        check_int(self, "num_threads", 1, optional=True)
        if not isinstance(self.include_initial, bool):
            raise ValueError(f"include_initial must be a bool, got {self.include_initial!r}")


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """Optuna's logger at WARNING at least (it logs every study and trial at INFO), then back."""
    level = optuna.logging.get_verbosity()
    optuna.logging.set_verbosity(max(level, optuna.logging.WARNING))
    try:
        yield
    finally:
        optuna.logging.set_verbosity(level)


_STATES = {"running": TrialState.RUNNING, "complete": TrialState.COMPLETE, "fail": TrialState.FAIL}


class BO(BaseOptimizer):
    """Bayesian optimization through Optuna's ``GPSampler`` on the RBF basis weights.

    Rewards are maximized as told. See the module docstring for the search box, how a
    generation is formed, failures and checkpoints.

    Attributes:
        basis: the shared :class:`~rcnmp_opt.core.basis.RBFBasis`.
        weight_bounds: array, shape (d * n_basis,): each weight is searched in ``[-b, b]``.

    >>> import numpy as np
    >>> opt = BO(np.zeros((50, 1)), seed=0, n_basis=3, population_size=4, n_startup_trials=4)
    >>> for _ in range(3):
    ...     cands = opt.ask()
    ...     opt.tell(cands, [-float(np.sum((c.trajectory - 0.2) ** 2)) for c in cands])
    >>> [c.origin for c in opt.ask()[:2]], opt.weight_bounds.tolist()
    (['gp', 'gp'], [0.25, 0.25, 0.25])
    """

    algorithm = "bo"
    config_class = BOConfig
    config: BOConfig

    def __init__(self, initial_trajectories: Any, **kwargs: Any) -> None:
        super().__init__(initial_trajectories, **kwargs)
        self.basis = RBFBasis(self.horizon, self.config.n_basis)
        n_params = self.basis.n_params(self.dim)
        self.weight_bounds = self._weight_bounds()
        self._names = [f"w{i:04d}" for i in range(n_params)]
        self._distributions: dict[str, BaseDistribution] = {
            name: FloatDistribution(-float(b), float(b))
            for name, b in zip(self._names, self.weight_bounds, strict=True)
        }
        self._sampler = self._new_sampler(int(self.rng.integers(0, 2**31 - 1)))
        self._study = self._new_study(self._sampler)
        self._n_trials = 0  # trials of the study; trial number i is candidate id i
        self._n_complete = 0
        self._gp_cache: dict[str, Any] | None = None  # restored, set on the sampler at next ask

    def _weight_bounds(self) -> np.ndarray:
        """Half-widths ``weight_range * range_j`` per weight, shape (d * n_basis,)."""
        extent = np.min(self.high - self.low, axis=0)  # (d,), inf where unbounded
        extent = np.where(np.isfinite(extent), extent, self.config.unbounded_range)
        if not np.all(extent > 0):
            raise ValueError("BO needs an action box of positive extent in every dimension")
        return np.repeat(self.config.weight_range * extent, self.config.n_basis)

    def _new_sampler(self, seed: int) -> optuna.samplers.GPSampler:
        sampler = optuna.samplers.GPSampler(
            seed=seed,
            n_startup_trials=self.config.n_startup_trials,
            warn_independent_sampling=False,
        )
        for name in ("_n_preliminary_samples", "_rng", "_independent_sampler", "_gprs_cache_list"):
            if not hasattr(sampler, name):  # private attributes: another Optuna may lack them
                raise RuntimeError(f"Optuna {optuna.__version__}'s GPSampler has no {name}")
        sampler._n_preliminary_samples = self.config.n_preliminary_samples
        return sampler

    @staticmethod
    def _new_study(sampler: optuna.samplers.BaseSampler) -> optuna.Study:
        with _quiet():
            return optuna.create_study(direction="maximize", sampler=sampler)

    # ------------------------------------------------------------------ hooks
    def _propose(self, n: int) -> list[Proposal]:
        self._install_gp_cache()
        first = self._n_trials
        xs, origins = [], []
        model = self._n_complete >= self.config.n_startup_trials  # else the random sampler
        with _quiet(), self._threads(model):
            if self.config.include_initial and first == 0:
                self._study.enqueue_trial({name: 0.0 for name in self._names})
            for i in range(n):
                trial = self._study.ask(self._distributions)
                if trial.number != first + i or first + i != self._next_id + i:
                    raise RuntimeError(
                        f"BO's study numbered a trial {trial.number}, expected {first + i}: "
                        "the study must hold this optimizer's trials only"
                    )
                self._n_trials += 1
                xs.append(np.array([trial.params[k] for k in self._names], dtype=np.float64))
                init = self.config.include_initial and trial.number == 0
                origins.append("init" if init else "gp" if model else "random")
        trajs = self.basis.trajectory(np.stack(xs), self.initial_trajectories[0])
        return [Proposal(t, o, x) for t, o, x in zip(trajs, origins, xs, strict=True)]

    def _threads(self, model: bool) -> contextlib.AbstractContextManager[Any]:
        """``num_threads`` torch and BLAS threads for a block that fits the GP (torch is
        imported only then)."""
        n = self.config.num_threads
        if not model or n is None:
            return contextlib.nullcontext()
        stack = contextlib.ExitStack()
        stack.enter_context(threadpool_limits(limits=n, user_api="blas"))
        stack.enter_context(torch_threads(n))
        return stack

    def _update(self, batch: list[Evaluation]) -> None:
        n_params = self.basis.n_params(self.dim)
        for e in batch:
            if e.candidate.params is None or e.candidate.params.shape != (n_params,):
                raise ValueError(
                    f"candidate {e.candidate.id} carries no parameter vector of shape "
                    f"({n_params},); BO learns from its own candidates only"
                )
        with _quiet():
            for e in batch:
                if e.failed:
                    self._study.tell(e.candidate.id, state=TrialState.FAIL)
                else:
                    self._study.tell(e.candidate.id, float(e.reward))
                    self._n_complete += 1

    # ------------------------------------------------------------------ GP cache
    def _install_gp_cache(self) -> None:
        """Set restored GP hyperparameters on the sampler (imports torch; only after a load)."""
        if self._gp_cache is None:
            return
        import torch
        from optuna._gp.gp import GPRegressor

        c, p = self._gp_cache, len(self._names)
        gpr = GPRegressor(
            is_categorical=torch.zeros(p, dtype=torch.bool),
            X_train=torch.zeros((1, p), dtype=torch.float64),
            y_train=torch.zeros(1, dtype=torch.float64),
            inverse_squared_lengthscales=torch.from_numpy(
                np.array(c["inverse_squared_lengthscales"], dtype=np.float64)
            ),
            kernel_scale=torch.tensor(float(c["kernel_scale"]), dtype=torch.float64),
            noise_var=torch.tensor(float(c["noise_var"]), dtype=torch.float64),
        )
        self._sampler._gprs_cache_list = [gpr]
        self._gp_cache = None

    def _gp_cache_state(self) -> dict[str, Any] | None:
        if self._gp_cache is not None:
            return dict(self._gp_cache)
        cache = self._sampler._gprs_cache_list
        if cache is None:
            return None
        gpr = cache[0]
        return {
            "inverse_squared_lengthscales": np.array(
                gpr.inverse_squared_lengthscales.detach().cpu().numpy(), dtype=np.float64
            ),
            "kernel_scale": float(gpr.kernel_scale.item()),
            "noise_var": float(gpr.noise_var.item()),
        }

    # ------------------------------------------------------------------ state
    def _algo_state(self) -> dict[str, Any]:
        trials = self._study.get_trials(deepcopy=False)
        params = np.array(
            [[t.params[k] for k in self._names] for t in trials], dtype=np.float64
        ).reshape(len(trials), len(self._names))
        values = np.array(
            [t.value if t.state == TrialState.COMPLETE else math.nan for t in trials],
            dtype=np.float64,
        )
        states = []
        for t in trials:
            name = t.state.name.lower()
            if name not in _STATES:
                raise RuntimeError(f"BO's study holds trial {t.number} in state {t.state.name}")
            states.append(name)
        return {
            "optuna_version": optuna.__version__,
            "params": params,
            "states": states,
            "values": values,
            "sampler_random": random_state_to_plain(self._sampler._rng.rng.get_state()),
            "independent_random": random_state_to_plain(
                self._sampler._independent_sampler._rng.rng.get_state()  # type: ignore[attr-defined]
            ),
            "gp_cache": self._gp_cache_state(),
        }

    def _load_algo_state(self, state: dict[str, Any]) -> None:
        if state.get("optuna_version") != optuna.__version__:
            raise CheckpointError(
                f"BO state was written with Optuna {state.get('optuna_version')!r}; this is "
                f"Optuna {optuna.__version__}, whose samplers may differ"
            )
        p = len(self._names)
        params = np.asarray(state["params"], dtype=np.float64)
        values = np.asarray(state["values"], dtype=np.float64)
        states = state["states"]
        if not isinstance(states, list) or any(s not in _STATES for s in states):
            raise CheckpointError("BO state: trial states must be a list of known state names")
        n = len(states)
        if params.shape != (n, p) or values.shape != (n,):
            raise CheckpointError(
                f"BO state holds {n} trial states, params of shape {params.shape} and values of "
                f"shape {values.shape}; its config needs ({n}, {p}) and ({n},)"
            )
        if n != self._next_id:
            raise CheckpointError(f"BO state holds {n} trials for {self._next_id} candidates")
        if np.any(np.abs(params) > self.weight_bounds) or not np.all(np.isfinite(params)):
            raise CheckpointError("BO state holds weights outside its search box")
        complete = np.array([s == "complete" for s in states], dtype=bool)
        if not np.all(np.isfinite(values[complete])):
            raise CheckpointError("BO state holds a complete trial without a finite reward")
        sampler = self._new_sampler(0)
        sampler._rng.rng.set_state(
            random_state_from_plain(state["sampler_random"], "a BO sampler's numpy random state")
        )
        sampler._independent_sampler._rng.rng.set_state(  # type: ignore[attr-defined]
            random_state_from_plain(
                state["independent_random"], "a BO sampler's numpy random state"
            )
        )
        cache = state["gp_cache"]
        if cache is not None:
            if not isinstance(cache, dict):
                raise CheckpointError("BO state: the GP cache must be a dict or None")
            lengthscales = np.asarray(cache["inverse_squared_lengthscales"], dtype=np.float64)
            scale, noise = float(cache["kernel_scale"]), float(cache["noise_var"])
            if lengthscales.shape != (p,) or not (
                np.all(np.isfinite(lengthscales)) and math.isfinite(scale * noise)
            ):
                raise CheckpointError(f"BO state: a malformed GP cache for {p} weights")
            cache = {
                "inverse_squared_lengthscales": lengthscales,
                "kernel_scale": scale,
                "noise_var": noise,
            }
        study = self._new_study(sampler)
        with _quiet():
            for x, s, v in zip(params, states, values, strict=True):
                study.add_trial(
                    optuna.trial.create_trial(
                        params={k: float(w) for k, w in zip(self._names, x, strict=True)},
                        distributions=self._distributions,
                        state=_STATES[s],
                        value=float(v) if s == "complete" else None,
                    )
                )
        self._sampler, self._study, self._gp_cache = sampler, study, cache
        self._n_trials, self._n_complete = n, int(complete.sum())
