"""The optimizer protocol shared by RC-NMP and every baseline.

An optimizer proposes whole trajectories with :meth:`BaseOptimizer.ask` and learns from their
episodic rewards with :meth:`BaseOptimizer.tell` (rewards are maximized). The bookkeeping that
every algorithm needs (candidate ids, validation, failed evaluations, best-so-far, stop criteria,
random generators, checkpoints) lives here once; an algorithm implements three hooks:

- ``_propose(n) -> list[Proposal]``: the trajectories of the next generation;
- ``_update(batch)``: learn from a completed generation (a list of :class:`Evaluation`);
- ``_algo_state()`` / ``_load_algo_state(state)``: the algorithm's own state.

A generation is *completed* when every candidate of the latest ``ask`` has been told; ``tell`` then
calls ``_update``. Asking again before that starts a new generation; candidates of older
generations told late are kept and handed to the next ``_update`` with the rest, as training
data like any other (each algorithm documents how it weighs them).
"""

from __future__ import annotations

import abc
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple

import numpy as np

from rcnmp_opt.core import checkpoint
from rcnmp_opt.core.config import BaseConfig

__all__ = [
    "MAX_ABS_REWARD",
    "BaseOptimizer",
    "Candidate",
    "Evaluation",
    "OptimizeResult",
    "Proposal",
    "as_trajectories",
]


MAX_ABS_REWARD = 1e100
"""Largest reward magnitude ``tell`` accepts: beyond it, squares and spreads of rewards
overflow float64 inside the updates."""


@dataclass(frozen=True)
class Candidate:
    """One trajectory proposed by an optimizer.

    Attributes:
        id: unique within the optimizer's life (checkpoints included).
        trajectory: array, shape (T, d), float64: the reference trajectory to execute.
        generation: the generation that proposed it (0 is the initial population).
        origin: how it was made: ``"init"``, ``"sample"``, ``"crossover"``, ``"mutation"``, ...
        params: array, shape (n_params,), or None: the parameter vector of parameterized methods.
    """

    id: int
    trajectory: np.ndarray
    generation: int
    origin: str
    params: np.ndarray | None = None


class Proposal(NamedTuple):
    """What an algorithm's ``_propose`` returns per candidate."""

    trajectory: np.ndarray
    origin: str
    params: np.ndarray | None = None


@dataclass(frozen=True)
class Evaluation:
    """A told candidate: its reward (``-inf`` when failed) and the info the caller passed."""

    candidate: Candidate
    reward: float
    failed: bool = False
    info: dict[str, Any] | None = None


class OptimizeResult(NamedTuple):
    """Best trajectory found so far and the effort spent."""

    best_trajectory: np.ndarray | None
    best_reward: float
    evaluations: int
    generations: int


def as_trajectories(trajectories: Any, name: str = "initial_trajectories") -> np.ndarray:
    """``(T, d)`` or ``(n, T, d)`` as a float64 array of shape ``(n, T, d)``."""
    arr = np.asarray(trajectories, dtype=np.float64)
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[0] < 1 or arr.shape[1] < 2 or arr.shape[2] < 1:
        raise ValueError(
            f"{name} must have shape (T, d) or (n, T, d) with T >= 2, d >= 1; "
            f"got shape {np.shape(trajectories)}"
        )
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf")
    return arr


class BaseOptimizer(abc.ABC):
    """Ask/tell optimizer of whole trajectories (rewards are maximized).

    Subclasses set ``algorithm`` and ``config_class`` and implement the hooks listed in the module
    docstring. Everything random goes through ``self.rng`` (numpy) and ``self.torch_rng``.
    """

    algorithm: ClassVar[str] = "base"
    config_class: ClassVar[type[BaseConfig]] = BaseConfig

    def __init__(
        self,
        initial_trajectories: Any,
        *,
        seed: int | None = None,
        config: BaseConfig | None = None,
        preset: str | None = None,
        bounds: tuple[Any, Any] | None = None,
        **overrides: Any,
    ) -> None:
        if preset is not None:
            if config is not None:
                raise ValueError("pass either config or preset, not both")
            config = self.config_class.preset(preset)
        self.config = self.config_class.from_overrides(config, **overrides)
        self.initial_trajectories = as_trajectories(initial_trajectories)
        self.horizon, self.dim = self.initial_trajectories.shape[1:]
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self._torch_seed = (
            int(np.random.SeedSequence(seed).generate_state(1)[0]) if seed is None else seed
        )
        self._torch_rng: Any = None  # made on first use: optimizers without torch never import it
        self.low, self.high = self._check_bounds(bounds)
        self.generation = 0
        self.evaluations = 0
        self._next_id = 0
        self._pending: dict[int, Candidate] = {}
        self._told: list[Evaluation] = []  # told since the last update, late ones included
        self._open = False  # the latest ask's generation is not fully told yet
        self._best_reward = -math.inf
        self._best_trajectory: np.ndarray | None = None

    @property
    def torch_rng(self) -> Any:
        """The optimizer's own ``torch.Generator`` (seeded with ``seed``)."""
        if self._torch_rng is None:
            import torch

            self._torch_rng = torch.Generator().manual_seed(self._torch_seed)
        return self._torch_rng

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_env(
        cls, env: Any, seed: int | None = None, *, preset: str | None = None, **overrides: Any
    ) -> BaseOptimizer:
        """An optimizer for ``env``: ``T``, ``d`` and bounds from its action space, the initial
        trajectory from ``info["initial_trajectory"]`` of ``env.reset(seed=seed)``.

        ``preset`` names a preset of the config class (``config.presets``); without one (and
        without ``config=``), the preset the config class keeps for the environment's declared
        ``task_family`` (``config.family_presets``) is used, if any; else the defaults."""
        space: Any = getattr(env, "action_space", None)
        shape = getattr(space, "shape", None)
        if shape is None or len(shape) != 2:
            raise ValueError(
                f"from_env needs an action space of shape (T, d), got {shape!r}; "
                "for a parameter-vector action space use the unwrapped trajectory environment"
            )
        _, info = env.reset(seed=seed)
        initial = info.get("initial_trajectory")
        if initial is None:
            initial = np.zeros(shape)
        initial = as_trajectories(initial, 'info["initial_trajectory"]')
        if initial.shape[1:] != tuple(shape):
            raise ValueError(
                f'info["initial_trajectory"] has shape {initial.shape[1:]}, expected {tuple(shape)}'
            )
        bounds = (np.asarray(space.low, np.float64), np.asarray(space.high, np.float64))
        if preset is None and "config" not in overrides:
            family = getattr(getattr(env, "unwrapped", env), "task_family", None)
            preset = cls.config_class.family_presets.get(family) if family else None
        return cls(initial, seed=seed, preset=preset, bounds=bounds, **overrides)

    def _check_bounds(self, bounds: tuple[Any, Any] | None) -> tuple[np.ndarray, np.ndarray]:
        shape = (self.horizon, self.dim)
        if bounds is None:
            return np.full(shape, -np.inf), np.full(shape, np.inf)
        low, high = (np.broadcast_to(np.asarray(b, float), shape).copy() for b in bounds)
        if np.any(low > high):
            raise ValueError("bounds: low must not exceed high")
        return low, high

    # ------------------------------------------------------------------ ask / tell
    def ask(self, n: int | None = None) -> list[Candidate]:
        """The next generation's candidates (``n`` of them, default ``population_size``)."""
        if n is not None and (not isinstance(n, (int, np.integer)) or n < 1):
            raise ValueError(f"n must be a positive integer or None, got {n!r}")
        if self._open:
            # Asked again before the generation was told: what was told of it waits for the
            # next update, and the rest become late tells.
            self.generation += 1
        self._open = True
        proposals = self._propose(int(n) if n is not None else self.config.population_size)
        candidates = []
        for p in proposals:
            traj = np.clip(np.asarray(p.trajectory, np.float64), self.low, self.high)
            params = None if p.params is None else np.asarray(p.params, np.float64).copy()
            traj.setflags(write=False)
            cand = Candidate(self._next_id, traj, self.generation, p.origin, params)
            self._next_id += 1
            self._pending[cand.id] = cand
            candidates.append(cand)
        return candidates

    def tell(
        self,
        candidates: Iterable[Candidate | int],
        rewards: Iterable[float],
        infos: Sequence[dict[str, Any] | None] | None = None,
        *,
        failed: Iterable[bool] | None = None,
    ) -> None:
        """Report rewards (higher is better) for asked candidates (objects or ids).

        ``failed`` marks rollouts that produced no reward (a crashed simulator, say): they count
        toward the budget, rank worst and are never trained on. Their reward may be anything,
        NaN included. Without the mark, a NaN or inf reward, or one of magnitude above
        ``MAX_ABS_REWARD`` (1e100), raises ``ValueError``.
        """
        ids = [c.id if isinstance(c, Candidate) else c for c in candidates]
        rewards = [float(r) for r in rewards]
        if len(ids) != len(rewards):
            raise ValueError(f"got {len(ids)} candidates but {len(rewards)} rewards")
        failed_mask = [False] * len(ids) if failed is None else [bool(f) for f in failed]
        if len(failed_mask) != len(ids):
            raise ValueError(f"got {len(ids)} candidates but {len(failed_mask)} failed flags")
        if infos is not None and len(infos) != len(ids):
            raise ValueError(f"got {len(ids)} candidates but {len(infos)} infos")
        if len(set(ids)) != len(ids):
            raise ValueError("the same candidate id appears more than once in one tell")
        for i, (cid, r, f) in enumerate(zip(ids, rewards, failed_mask, strict=True)):
            if not isinstance(cid, (int, np.integer)) or isinstance(cid, bool):
                raise TypeError(f"candidates must be Candidate objects or int ids, got {cid!r}")
            if cid not in self._pending:
                state = "already told" if 0 <= cid < self._next_id else "never asked"
                raise KeyError(f"candidate id {cid} was {state}")
            if not f and math.isfinite(r) and abs(r) > MAX_ABS_REWARD:
                raise ValueError(
                    f"reward {i} (candidate {cid}) is {r:g}; rewards must lie within "
                    f"+-{MAX_ABS_REWARD:g} (rescale them: every optimizer here is invariant to a "
                    "positive scale of the reward up to its own normalization)"
                )
            if not f and not math.isfinite(r):
                raise ValueError(
                    f"reward {i} (candidate {cid}) is {r}; "
                    "pass failed=[...] marking it if the rollout failed"
                )
        for i, (cid, r, f) in enumerate(zip(ids, rewards, failed_mask, strict=True)):
            cand = self._pending.pop(cid)
            reward = -math.inf if f else r
            info = None if infos is None else infos[i]
            self._told.append(Evaluation(cand, reward, f, info))
            self.evaluations += 1
            if reward > self._best_reward:
                self._best_reward = reward
                self._best_trajectory = np.array(cand.trajectory)
        if self._open and not any(c.generation == self.generation for c in self._pending.values()):
            self._complete_generation()

    def _complete_generation(self) -> None:
        """The latest generation is fully told: learn from it (and from late tells)."""
        batch, self._told = self._told, []
        self._open = False
        self._update(batch)
        self.generation += 1

    # ------------------------------------------------------------------ results
    def stop(self) -> dict[str, Any]:
        """The stop criteria that fired, by name (empty while running)."""
        c, out = self.config, {}
        if c.max_evaluations is not None and self.evaluations >= c.max_evaluations:
            out["max_evaluations"] = c.max_evaluations
        if c.max_generations is not None and self.generation >= c.max_generations:
            out["max_generations"] = c.max_generations
        if c.target_reward is not None and self._best_reward >= c.target_reward:
            out["target_reward"] = c.target_reward
        return out

    @property
    def result(self) -> OptimizeResult:
        best = None if self._best_trajectory is None else self._best_trajectory.copy()
        return OptimizeResult(best, self._best_reward, self.evaluations, self.generation)

    @property
    def pending(self) -> list[Candidate]:
        """Candidates asked but not yet told, oldest first."""
        return list(self._pending.values())

    def run_callbacks(self) -> list[Any]:
        """Callbacks :func:`~rcnmp_opt.optimize` installs for runs of this optimizer (before
        the caller's): diagnostics an algorithm logs in the history. None by default."""
        return []

    # ------------------------------------------------------------------ hooks
    @abc.abstractmethod
    def _propose(self, n: int) -> list[Proposal]:
        """``n`` proposals for generation ``self.generation``."""

    @abc.abstractmethod
    def _update(self, batch: list[Evaluation]) -> None:
        """Learn from the evaluations of a completed generation (and late ones)."""

    def _algo_state(self) -> dict[str, Any]:
        return {}

    def _load_algo_state(self, state: dict[str, Any]) -> None:
        del state

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue exactly: plain Python values, numpy arrays, tensors."""
        return {
            "format": checkpoint.FORMAT,
            "package_version": checkpoint.package_version(),
            "algorithm": self.algorithm,
            "config": self.config.to_dict(),
            "shape": [self.horizon, self.dim],
            "seed": self.seed,
            "initial_trajectories": self.initial_trajectories,
            "bounds": [self.low, self.high],
            "generation": self.generation,
            "evaluations": self.evaluations,
            "next_id": self._next_id,
            "open": self._open,
            "pending": [_candidate_state(c) for c in self._pending.values()],
            "told": [
                {**_candidate_state(e.candidate), "reward": e.reward, "failed": e.failed}
                for e in self._told
            ],
            "best_reward": self._best_reward,
            "best_trajectory": self._best_trajectory,
            "rng": self.rng.bit_generator.state,
            "torch_rng": None if self._torch_rng is None else self._torch_rng.get_state(),
            "algo": self._algo_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned; refuses another algorithm or shape."""
        checkpoint.check_compatible(state, self.algorithm, (self.horizon, self.dim))
        self.config = self.config_class.from_overrides(None, **state["config"])
        self.seed = state["seed"]
        self.initial_trajectories = np.asarray(state["initial_trajectories"], np.float64)
        self.low, self.high = (np.asarray(b, np.float64) for b in state["bounds"])
        self.generation = int(state["generation"])
        self.evaluations = int(state["evaluations"])
        self._next_id = int(state["next_id"])
        self._open = bool(state["open"])
        self._pending = {}
        for s in state["pending"]:
            cand = _candidate_from_state(s)
            self._pending[cand.id] = cand
        self._told = [
            Evaluation(_candidate_from_state(s), float(s["reward"]), bool(s["failed"]))
            for s in state["told"]
        ]
        self._best_reward = float(state["best_reward"])
        best = state["best_trajectory"]
        self._best_trajectory = None if best is None else np.asarray(best, np.float64)
        self.rng = np.random.default_rng()
        self.rng.bit_generator.state = state["rng"]
        if state["torch_rng"] is not None:
            import torch

            self.torch_rng.set_state(torch.as_tensor(state["torch_rng"], dtype=torch.uint8))
        else:
            self._torch_rng = None
        self._load_algo_state(state["algo"])

    def save(self, path: str | Any) -> None:
        """Write :meth:`state_dict` to ``path`` atomically; the file holds no pickled code."""
        checkpoint.save(self.state_dict(), path)

    @classmethod
    def load(cls, path: str | Any) -> BaseOptimizer:
        """An optimizer restored from a file written by :meth:`save`."""
        state = checkpoint.load(path)
        checkpoint.check_compatible(state, cls.algorithm, None, path=path)
        try:
            opt = cls(
                state["initial_trajectories"],
                seed=state["seed"],
                bounds=tuple(state["bounds"]),
                **state["config"],
            )
            opt.load_state_dict(state)
        except checkpoint.CheckpointError:
            raise
        except Exception as exc:  # an edited file that still carries a valid digest
            raise checkpoint.CheckpointError(
                f"checkpoint {path} holds an unusable {cls.algorithm} state: "
                f"{type(exc).__name__}: {exc}"
            ) from None
        return opt

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(T={self.horizon}, d={self.dim}, generation={self.generation}, "
            f"evaluations={self.evaluations}, best_reward={self._best_reward:.4g})"
        )


def _candidate_state(c: Candidate) -> dict[str, Any]:
    return {
        "id": c.id,
        "trajectory": np.asarray(c.trajectory),
        "generation": c.generation,
        "origin": c.origin,
        "params": c.params,
    }


def _candidate_from_state(s: dict[str, Any]) -> Candidate:
    traj = np.array(s["trajectory"], dtype=np.float64)
    traj.setflags(write=False)
    params = None if s["params"] is None else np.asarray(s["params"], np.float64)
    return Candidate(int(s["id"]), traj, int(s["generation"]), str(s["origin"]), params)
