"""The refinement share of RC-NMP+ (``population.refine_fraction``): a local search.

A generation's refinement candidates search around the best trajectory so far, independently of
the model; ``population.refine_search`` names how (:data:`REFINEMENTS`):

- :class:`OneFifthRefinement` (``"one_fifth"``): the best plus smoothed noise with its own 1/5th
  success rule, a success being a candidate better than the best so far (a (1+lambda) evolution
  strategy of isotropic steps).
- :class:`RecombinationRefinement` (``"recombine"``): the rank-weighted mean of the buffer's elite
  trajectories plus smoothed noise with its own 1/5th rule, after the weighted recombination of
  CMA-ES: averaging the selected trajectories cancels much of the noise each carries.
- :class:`CMARefinement` (``"cma"``): the package's CMA-ES (pycma on radial-basis weights,
  :class:`~rcnmp_opt.baselines.cmaes.CMAES`) around the best, in ``units`` per dimension, so its
  covariance learns which directions and which dimensions pay. Whenever the model's candidates
  find a trajectory better than any the local search has seen, the local search restarts there,
  keeping its step size; the local search's own improvements move its mean as CMA-ES does.

Both are told only their own candidates; the model learns from every candidate through the replay
buffer.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, Protocol, cast

import numpy as np

from rcnmp_opt.rcnmp.strategies import OneFifthRule, rank_weights

if TYPE_CHECKING:
    from rcnmp_opt.baselines.cmaes import CMAES
    from rcnmp_opt.core.optimizer import Evaluation
    from rcnmp_opt.rcnmp.optimizer import RCNMPOptimizer

__all__ = [
    "CMA_BASIS",
    "REFINEMENTS",
    "CMARefinement",
    "OneFifthRefinement",
    "RecombinationRefinement",
    "Refinement",
]

CMA_BASIS = 10
"""Radial basis functions per dimension of :class:`CMARefinement` (as the CMA-ES baseline's)."""


class Refinement(Protocol):
    """Proposes and learns from the refinement candidates of a generation."""

    def propose(self, opt: RCNMPOptimizer, n: int, ids: Sequence[int]) -> np.ndarray:
        """``n`` trajectories (n, T, d) in trajectory units; ``ids`` are the candidate ids they
        will be asked under."""
        ...

    def learn(self, opt: RCNMPOptimizer, evaluations: list[Evaluation], best: float) -> None:
        """Learn from the told refinement candidates; ``best`` is the buffer's best reward
        before the generation."""
        ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


class OneFifthRefinement:
    """The best so far plus smoothed noise whose step size follows the 1/5th rule, a success being
    a candidate better than the best so far."""

    def __init__(self, opt: RCNMPOptimizer) -> None:
        self.step = OneFifthRule(opt.config.mutation)
        """The step size (in ``units``)."""

    def center(self, opt: RCNMPOptimizer) -> np.ndarray:
        """The trajectory (T, d) the noise is added to: the buffer's best."""
        best: np.ndarray = opt.buffer.trajectories[opt.buffer.best_index()]
        return best

    def propose(self, opt: RCNMPOptimizer, n: int, ids: Sequence[int]) -> np.ndarray:
        del ids
        noise: np.ndarray = opt.noise(n, self.step.scale(opt.generation))
        return self.center(opt) + noise

    def learn(self, opt: RCNMPOptimizer, evaluations: list[Evaluation], best: float) -> None:
        del opt
        self.step.adapt(np.array([e.reward for e in evaluations]), best)

    def state_dict(self) -> dict[str, Any]:
        return {f"refine_{k}": v for k, v in self.step.state_dict().items()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        prefix = "refine_"
        self.step.load_state_dict(
            {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}
        )


class RecombinationRefinement(OneFifthRefinement):
    """The rank-weighted mean of the elite's trajectories (weights ``log(k + 1/2) - log(rank)``,
    best first, as CMA-ES weighs its selected points) plus smoothed noise whose step size follows
    the 1/5th rule, a success being a candidate better than the best so far."""

    def center(self, opt: RCNMPOptimizer) -> np.ndarray:
        """The rank-weighted mean (T, d) of the buffer's elite trajectories."""
        elite = opt.elite_indices()
        return np.tensordot(rank_weights(len(elite)), opt.buffer.trajectories[elite], axes=1)


class CMARefinement:
    """CMA-ES on radial-basis offsets around the best trajectory, restarted (step size kept) at
    every better trajectory the model finds.

    The local CMA-ES works in ``units`` (trajectories divided by :attr:`RCNMPOptimizer.unit`, per
    dimension), with ``mutation.sigma`` as its first step size and the generation's refinement
    share as its population.
    """

    def __init__(self, opt: RCNMPOptimizer) -> None:
        self.local: CMAES | None = None
        """The running CMA-ES (None before the first refinement)."""
        self.known = -math.inf
        """The best reward the local search has seen: its start's or its own candidates'."""
        self.restarts = 0
        """Times the local search (re)started at a trajectory the model found."""
        self.asked: dict[int, int] = {}
        """Candidate id -> the local search's id of the same trajectory, while pending."""
        self._sigma0 = opt.config.mutation.sigma

    def propose(self, opt: RCNMPOptimizer, n: int, ids: Sequence[int]) -> np.ndarray:
        best = opt.buffer.best_index()
        assert best is not None
        reward = float(opt.buffer.rewards[best])
        if self.local is None or reward > self.known:
            self._restart(opt, opt.buffer.trajectories[best], reward, n)
        assert self.local is not None
        cands = self.local.ask(n)
        self.asked.update(zip(ids, (c.id for c in cands), strict=True))
        return np.stack([c.trajectory for c in cands]) * opt.unit

    def _restart(self, opt: RCNMPOptimizer, start: np.ndarray, reward: float, n: int) -> None:
        from rcnmp_opt.baselines.cmaes import CMAES

        sigma = self._sigma0 if self.local is None else self.local.sigma
        self.local = CMAES(
            start / opt.unit,
            seed=int(opt.rng.integers(2**31 - 1)),
            bounds=(opt.low / opt.unit, opt.high / opt.unit),
            population_size=max(n, 4),
            n_basis=CMA_BASIS,
            sigma0=max(sigma, 1e-12),
        )
        self.known = reward
        self.asked = {}
        self.restarts += 1

    def learn(self, opt: RCNMPOptimizer, evaluations: list[Evaluation], best: float) -> None:
        del opt, best
        mine = [e for e in evaluations if e.candidate.id in self.asked]
        if not mine or self.local is None:
            return
        ids = [self.asked.pop(e.candidate.id) for e in mine]
        failed = [e.failed for e in mine]
        rewards = [0.0 if f else e.reward for e, f in zip(mine, failed, strict=True)]
        self.local.tell(ids, rewards, failed=failed)
        finite = [r for r, f in zip(rewards, failed, strict=True) if not f]
        if finite:
            self.known = max(self.known, max(finite))

    @property
    def sigma(self) -> float | None:
        """The local CMA-ES's step size (in ``units``), None before it starts."""
        return None if self.local is None else self.local.sigma

    def state_dict(self) -> dict[str, Any]:
        return {
            "refine_local": None if self.local is None else self.local.state_dict(),
            "refine_known": self.known,
            "refine_restarts": self.restarts,
            "refine_asked": np.array(sorted(self.asked.items()), dtype=np.int64).reshape(-1, 2),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        from rcnmp_opt.baselines.cmaes import CMAES

        local = state.get("refine_local")
        self.local = None if local is None else cast(CMAES, CMAES._restored(local))
        self.known = float(state.get("refine_known", -math.inf))
        self.restarts = int(state.get("refine_restarts", 0))
        pairs = np.asarray(state.get("refine_asked", np.empty((0, 2))), dtype=np.int64)
        self.asked = {int(a): int(b) for a, b in pairs.reshape(-1, 2)}


REFINEMENTS: dict[str, Callable[[RCNMPOptimizer], Refinement]] = {
    "one_fifth": OneFifthRefinement,
    "cma": CMARefinement,
    "recombine": RecombinationRefinement,
}
"""``population.refine_search`` -> the refinement's class (built from the optimizer)."""
