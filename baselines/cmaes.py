"""CMA-ES (Hansen's pycma) on the shared RBF basis weights, behind the ask/tell protocol.

pycma draws its samples from numpy's *global* random state (and seeds it in its constructor).
Every call into pycma therefore runs inside :class:`_PycmaRandomState`, which swaps in pycma's own
copy of that state and swaps the caller's back afterwards: the caller's global state never
changes, and pycma's stream is independent of whatever the caller draws meanwhile.

Checkpoints replay. pycma's object cannot go into our pickle-free checkpoint, and rebuilding it
from arrays would mean writing dozens of its private attributes. Instead every call made into
pycma is logged (``ask(n)`` as its ``n``; ``tell`` with the solutions and values passed); loading
builds a fresh strategy with the same seed and replays the log, which reproduces its state (and
its random state) exactly, so the restored optimizer asks the very candidates the original would
have. Loading costs one replay of the run (milliseconds per generation).

Population sizes. ``ask(n)`` samples ``n`` solutions from the current distribution for any ``n``.
pycma's update is defined for ``population_size`` (lambda) solutions and refuses fewer than mu;
so told evaluations are buffered and passed to pycma in one ``tell`` as soon as at least lambda
have been gathered (more than lambda are all told together: pycma ranks them and recombines the
best mu with its lambda-weights). A smaller generation waits for the next one. pycma also needs an
``ask`` between two ``tell`` calls, so a generation completed by late tells alone waits as well.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cma
import numpy as np

from rcnmp_opt.base import BaseConfig, BaseOptimizer, Evaluation, Proposal
from rcnmp_opt.basis import RBFBasis

__all__ = ["CMAES", "CMAESConfig"]


@dataclass(frozen=True)
class CMAESConfig(BaseConfig):
    """CMA-ES settings.

    >>> CMAESConfig().population_size, CMAESConfig().sigma0
    (20, 0.1)
    """

    population_size: int = 20
    """pycma's ``popsize`` (lambda); 20 as in the measurements of DESIGN.md section 7."""
    n_basis: int = 10
    """RBF basis functions per task-space dimension (>= 2)."""
    sigma0: float = 0.1
    """Initial step size of the basis weights, in metres (offsets around the initial path)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.population_size < 4:
            raise ValueError(
                f"population_size must be at least 4 for CMA-ES, got {self.population_size}"
            )
        if not isinstance(self.n_basis, (int, np.integer)) or self.n_basis < 2:
            raise ValueError(f"n_basis must be an integer >= 2, got {self.n_basis!r}")
        if not (
            isinstance(self.sigma0, (int, float)) and math.isfinite(self.sigma0) and self.sigma0 > 0
        ):
            raise ValueError(f"sigma0 must be a positive finite number, got {self.sigma0!r}")


class _PycmaRandomState:
    """Context manager: numpy's global random state is pycma's inside, the caller's outside.

    The legacy global-state calls (NPY002) are the point here: pycma uses that state.
    """

    def __init__(self) -> None:
        self.state: Any = None  # None until pycma seeded it

    def __enter__(self) -> _PycmaRandomState:
        self._caller = np.random.get_state()  # noqa: NPY002
        if self.state is not None:
            np.random.set_state(self.state)  # noqa: NPY002
        return self

    def __exit__(self, *exc: object) -> None:
        self.state = np.random.get_state()  # noqa: NPY002
        np.random.set_state(self._caller)  # noqa: NPY002


class CMAES(BaseOptimizer):
    """CMA-ES through pycma on the RBF basis weights around ``initial_trajectories[0]``.

    pycma minimizes, so it is told minus the reward; a failed rollout is told a finite value worse
    than every finite one told so far (``worst + 1 + |worst|``). See the module docstring for
    population sizes and for how checkpoints reproduce pycma exactly.

    Attributes:
        basis: the shared :class:`~rcnmp_opt.basis.RBFBasis`.

    >>> import numpy as np
    >>> opt = CMAES(np.zeros((50, 2)), seed=0)
    >>> for _ in range(5):
    ...     cands = opt.ask()
    ...     opt.tell(cands, [-float(np.sum((c.trajectory - 0.3) ** 2)) for c in cands])
    >>> opt.result.best_reward > -9.0
    True
    """

    algorithm = "cmaes"
    config_class = CMAESConfig
    config: CMAESConfig

    def __init__(self, initial_trajectories: Any, **kwargs: Any) -> None:
        super().__init__(initial_trajectories, **kwargs)
        self.basis = RBFBasis(self.horizon, self.config.n_basis)
        self._cma_seed = int(self.rng.integers(1, 2**31 - 1))
        self._start()

    def _start(self) -> None:
        """A fresh pycma strategy and empty logs (also the starting point of a replay)."""
        self._random = _PycmaRandomState()
        options = {
            "popsize": self.config.population_size,
            "seed": self._cma_seed,
            "verbose": -9,
            "verb_disp": 0,
            "verb_log": 0,
        }
        with self._random:
            self._es = cma.CMAEvolutionStrategy(
                np.zeros(self.basis.n_params(self.dim)), self.config.sigma0, options
            )
        self._log: list[dict[str, Any]] = []
        self._buffer_x: list[np.ndarray] = []
        self._buffer_f: list[float] = []
        self._asked_since_tell = False
        self._worst_f = -math.inf

    # ------------------------------------------------------------------ pycma calls
    def _cma_ask(self, n: int) -> list[np.ndarray]:
        with self._random:
            xs = self._es.ask(n)
        self._log.append({"ask": n})
        self._asked_since_tell = True
        return [np.array(x, dtype=np.float64) for x in xs]

    def _cma_tell(self, xs: np.ndarray, fs: np.ndarray) -> None:
        with self._random:
            self._es.tell(list(xs), [float(f) for f in fs])
        self._log.append({"x": xs, "f": fs})
        self._asked_since_tell = False

    # ------------------------------------------------------------------ hooks
    def _propose(self, n: int) -> list[Proposal]:
        xs = self._cma_ask(n)
        trajs = self.basis.trajectory(np.stack(xs), self.initial_trajectories[0])
        return [Proposal(t, "sample", x) for t, x in zip(trajs, xs, strict=True)]

    def _update(self, batch: list[Evaluation]) -> None:
        n_params = self.basis.n_params(self.dim)
        for e in batch:
            if e.candidate.params is None or e.candidate.params.shape != (n_params,):
                raise ValueError(
                    f"candidate {e.candidate.id} carries no parameter vector of shape "
                    f"({n_params},); CMAES learns from its own samples only"
                )
            self._buffer_x.append(e.candidate.params)
            self._buffer_f.append(-e.reward)  # pycma minimizes; +inf marks a failed rollout
        if len(self._buffer_x) < self.config.population_size or not self._asked_since_tell:
            return
        xs, fs = np.stack(self._buffer_x), np.array(self._buffer_f)
        self._buffer_x, self._buffer_f = [], []
        ok = np.isfinite(fs)
        if ok.any():
            self._worst_f = max(self._worst_f, float(fs[ok].max()))
        # Failures: worse than every finite value told so far, yet finite (pycma ranks them).
        penalty = 0.0 if math.isinf(self._worst_f) else self._worst_f + 1.0 + abs(self._worst_f)
        self._cma_tell(xs, np.where(ok, fs, penalty))

    # ------------------------------------------------------------------ views
    @property
    def mean(self) -> np.ndarray:
        """pycma's mean of the basis weights, shape (d * n_basis,)."""
        return np.array(self._es.mean, dtype=np.float64)

    @property
    def sigma(self) -> float:
        """pycma's current overall step size (metres)."""
        return float(self._es.sigma)

    @property
    def mean_trajectory(self) -> np.ndarray:
        """The trajectory of the mean weights, shape (T, d)."""
        return self.basis.trajectory(self.mean, self.initial_trajectories[0])

    # ------------------------------------------------------------------ state
    def _algo_state(self) -> dict[str, Any]:
        return {
            "cma_seed": self._cma_seed,
            "log": [dict(event) for event in self._log],
            "buffer_x": np.array(self._buffer_x).reshape(-1, self.basis.n_params(self.dim)),
            "buffer_f": np.array(self._buffer_f, dtype=np.float64),
            "asked_since_tell": self._asked_since_tell,
            "worst_f": self._worst_f,
        }

    def _load_algo_state(self, state: dict[str, Any]) -> None:
        self._cma_seed = int(state["cma_seed"])
        self._start()
        for event in state["log"]:  # replay: the same calls give the same strategy
            if "ask" in event:
                self._cma_ask(int(event["ask"]))
            else:
                self._cma_tell(np.asarray(event["x"], np.float64), np.asarray(event["f"]))
        self._buffer_x = list(np.asarray(state["buffer_x"], np.float64))
        self._buffer_f = [float(f) for f in state["buffer_f"]]
        self._asked_since_tell = bool(state["asked_since_tell"])
        self._worst_f = float(state["worst_f"])
