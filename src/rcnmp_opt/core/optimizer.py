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

``tell`` accepts only what ``ask`` gave: the :class:`Candidate` objects of this optimizer (each
carries its ``owner``, a token of the optimizer that proposed it, kept in checkpoints) with the
trajectory they were proposed with, or their ids; one real number per candidate as its reward;
``failed`` marks as bools. Anything else raises, naming the reward or candidate and what was
expected. ``load_state_dict`` checks a whole state on a fresh optimizer before it changes
anything: a state that cannot be used raises :class:`~rcnmp_opt.core.checkpoint.CheckpointError`
and leaves the optimizer as it was.
"""

from __future__ import annotations

import abc
import copy
import math
import os
import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, NamedTuple

import numpy as np

from rcnmp_opt.core import checkpoint
from rcnmp_opt.core.config import BaseConfig

__all__ = [
    "MAX_ABS_REWARD",
    "PENDING_GENERATIONS_WARNING",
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

PENDING_GENERATIONS_WARNING = 100
"""``ask`` warns (once per optimizer) when the pending candidates span this many generations:
candidates asked and never told, each ``ask`` before a ``tell`` starting a new generation."""


@dataclass(frozen=True)
class Candidate:
    """One trajectory proposed by an optimizer.

    Attributes:
        id: unique within the optimizer's life (checkpoints included).
        trajectory: array, shape (T, d), float64: the reference trajectory to execute.
        generation: the generation that proposed it (0 is the initial population).
        origin: how it was made: ``"init"``, ``"sample"``, ``"crossover"``, ``"mutation"``, ...
        params: array, shape (n_params,), or None: the parameter vector of parameterized methods.
        owner: the token of the optimizer that proposed it (``tell`` refuses another's).
    """

    id: int
    trajectory: np.ndarray
    generation: int
    origin: str
    params: np.ndarray | None = None
    owner: int | None = field(default=None, repr=False, compare=False)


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


def _sequence(x: Any, name: str, expected: str) -> list[Any]:
    """``x`` as a list, refusing what iterates but is not a sequence of items (a string, a
    dict, a set) and arrays that are not one-dimensional."""
    if isinstance(x, (str, bytes)):
        raise TypeError(f"{name} must be {expected}, got the string {x!r:.60}")
    if isinstance(x, Candidate):
        raise TypeError(f"{name} must be {expected}, got a single Candidate: pass a list")
    if isinstance(x, (Mapping, set, frozenset)):
        raise TypeError(f"{name} must be {expected} (in order), got a {type(x).__name__}")
    ndim = getattr(x, "ndim", None)
    if ndim is not None and ndim != 1:
        raise ValueError(
            f"{name} has shape {tuple(np.shape(x))}; expected {expected}, shape (n,) (flatten "
            "it with .ravel() if it holds one value per candidate)"
        )
    try:
        return list(x)
    except TypeError:
        kind = "a single number" if isinstance(x, (int, float, np.number)) else "a"
        raise TypeError(
            f"{name} must be {expected}, got {kind} {type(x).__name__} {x!r:.60}; wrap it in a list"
        ) from None


def _reward(r: Any, i: int, cid: int, failed: bool) -> float:
    """Reward ``i`` (of candidate ``cid``) as a float; a failed rollout's may be anything."""
    where = f"reward {i} (candidate {cid})"
    if failed:
        try:
            return float(r)
        except (TypeError, ValueError):
            return math.nan
    if isinstance(r, (str, bytes)):
        raise TypeError(
            f"{where} is the string {r!r:.60}; expected a number (convert it with float())"
        )
    if r is None:
        raise TypeError(
            f"{where} is None; expected a number (mark a rollout that gave no reward with "
            "failed=True)"
        )
    if isinstance(r, (bool, np.bool_)):
        raise TypeError(f"{where} is the bool {r}; expected a number")
    shape = np.shape(r) if isinstance(r, (list, tuple)) else getattr(r, "shape", ())
    if tuple(shape) != ():
        raise ValueError(f"{where} has shape {tuple(shape)}; expected a number")
    try:
        return float(r)
    except (TypeError, ValueError):
        raise TypeError(f"{where} is a {type(r).__name__} ({r!r:.60}); expected a number") from None


def _flag(f: Any, i: int, cid: int | None) -> bool:
    """``failed[i]`` as a bool: True, False (numpy's too), 1 or 0."""
    if isinstance(f, (bool, np.bool_)):
        return bool(f)
    if isinstance(f, (int, np.integer)) and f in (0, 1):
        return bool(f)
    raise TypeError(f"failed[{i}] (candidate {cid}) is {f!r:.60}; expected True or False")


def _new_token() -> int:
    """An optimizer's token: OS entropy, so that no random stream of the package moves."""
    return int.from_bytes(os.urandom(8), "little") >> 1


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
        if self.horizon < self.dim:
            warnings.warn(
                f"initial_trajectories has (T, d) = ({self.horizon}, {self.dim}): fewer time "
                f"points than dimensions. Trajectories are (T, d), time first; transpose it if "
                f"you meant T={self.dim} points of d={self.horizon} coordinates",
                UserWarning,
                stacklevel=3,
            )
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
        self._owner = _new_token()
        self._warned_pending = False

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
        trajectory from ``info["initial_trajectory"]`` of ``env.reset(seed=seed)``, or several
        from ``info["initial_trajectories"]`` ``(n, T, d)`` where the environment gives them.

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
        key = "initial_trajectories" if "initial_trajectories" in info else "initial_trajectory"
        initial = info.get(key)
        if initial is None:
            initial = np.zeros(shape)
        initial = as_trajectories(initial, f'info["{key}"]')
        if initial.shape[1:] != tuple(shape):
            raise ValueError(
                f'info["{key}"] has trajectories of shape {initial.shape[1:]}, expected '
                f"{tuple(shape)}"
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
        """The next generation's candidates: ``n`` of them (default ``population_size``), at
        most what is left of ``max_evaluations`` once the told and pending candidates are
        counted. Nothing left: an empty list, and nothing changes (no new generation)."""
        if n is not None and (
            not isinstance(n, (int, np.integer)) or isinstance(n, (bool, np.bool_)) or n < 1
        ):
            raise ValueError(f"n must be a positive integer or None, got {n!r}")
        n = int(n) if n is not None else self.config.population_size
        cap = self.config.max_evaluations
        if cap is not None:
            n = min(n, cap - self.evaluations - len(self._pending))
            if n <= 0:
                return []
        if self._open:
            # Asked again before the generation was told: what was told of it waits for the
            # next update, and the rest become late tells.
            self.generation += 1
        self._open = True
        proposals = self._propose(n)
        candidates = []
        for p in proposals:
            traj = np.clip(np.asarray(p.trajectory, np.float64), self.low, self.high)
            params = None if p.params is None else np.asarray(p.params, np.float64).copy()
            traj.setflags(write=False)
            cand = Candidate(self._next_id, traj, self.generation, p.origin, params, self._owner)
            self._next_id += 1
            self._pending[cand.id] = cand
            candidates.append(cand)
        self._warn_if_many_pending()
        return candidates

    def _warn_if_many_pending(self) -> None:
        if self._warned_pending or not self._pending:
            return
        oldest = next(iter(self._pending.values()))  # ids ascend in insertion order
        span = self.generation - oldest.generation + 1
        if span >= PENDING_GENERATIONS_WARNING:
            self._warned_pending = True
            warnings.warn(
                f"candidates of {span} generations are pending ({len(self._pending)} asked and "
                f"never told, the oldest id {oldest.id} of generation {oldest.generation}): each "
                "ask() before the previous generation is told starts a new one. Tell every "
                "candidate (failed=True for a rollout without a reward)",
                UserWarning,
                stacklevel=3,
            )

    def tell(
        self,
        candidates: Iterable[Candidate | int],
        rewards: Iterable[float],
        infos: Sequence[dict[str, Any] | None] | None = None,
        *,
        failed: Iterable[bool] | None = None,
    ) -> None:
        """Report rewards (higher is better) for asked candidates (objects or ids).

        Args:
            candidates: the :class:`Candidate` objects ``ask`` returned (this optimizer's, with
                their trajectories as proposed), or their ids.
            rewards: one real number per candidate (a list, or an array of shape (n,)).
            infos: one dict (or None) per candidate, kept with its evaluation.
            failed: one bool per candidate, True for a rollout that produced no reward.

        ``failed`` marks rollouts that produced no reward (a crashed simulator, say): they count
        toward the budget, rank worst and are never trained on. Their reward may be anything,
        NaN included. Without the mark, a NaN or inf reward, or one of magnitude above
        ``MAX_ABS_REWARD`` (1e100), raises ``ValueError``. Nothing changes when ``tell`` raises.

        Raises:
            TypeError: a candidate, reward or flag of the wrong type (a string, None, ...).
            ValueError: lengths that differ, a reward array that is not one-dimensional, a
                candidate of another optimizer or with a replaced trajectory, a bad reward.
            KeyError: a candidate id never asked or already told.
        """
        items = _sequence(candidates, "candidates", "the Candidate objects ask() returned (or ids)")
        ids = [self._candidate_id(c) for c in items]
        values = _sequence(rewards, "rewards", "one number per candidate")
        if len(ids) != len(values):
            raise ValueError(f"got {len(ids)} candidates but {len(values)} rewards")
        failed_mask = (
            [False] * len(ids)
            if failed is None
            else [
                _flag(f, i, ids[i] if i < len(ids) else None)
                for i, f in enumerate(_sequence(failed, "failed", "one bool per candidate"))
            ]
        )
        if len(failed_mask) != len(ids):
            raise ValueError(f"got {len(ids)} candidates but {len(failed_mask)} failed flags")
        info_list = None if infos is None else _sequence(infos, "infos", "one dict per candidate")
        if info_list is not None and len(info_list) != len(ids):
            raise ValueError(f"got {len(ids)} candidates but {len(info_list)} infos")
        if len(set(ids)) != len(ids):
            raise ValueError("the same candidate id appears more than once in one tell")
        values = [
            _reward(r, i, cid, f)
            for i, (r, cid, f) in enumerate(zip(values, ids, failed_mask, strict=True))
        ]
        for i, (item, cid, r, f) in enumerate(zip(items, ids, values, failed_mask, strict=True)):
            if cid not in self._pending:
                state = "already told" if 0 <= cid < self._next_id else "never asked"
                raise KeyError(f"candidate id {cid} was {state}")
            if isinstance(item, Candidate):
                self._check_candidate(item)
            if info_list is not None and not (
                info_list[i] is None or isinstance(info_list[i], Mapping)
            ):
                raise TypeError(
                    f"infos[{i}] (candidate {cid}) is a {type(info_list[i]).__name__}; expected a "
                    "dict or None"
                )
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
        for i, (cid, r, f) in enumerate(zip(ids, values, failed_mask, strict=True)):
            cand = self._pending.pop(cid)
            reward = -math.inf if f else r
            info = None if info_list is None else info_list[i]
            self._told.append(Evaluation(cand, reward, f, info))
            self.evaluations += 1
            if reward > self._best_reward:
                self._best_reward = reward
                self._best_trajectory = np.array(cand.trajectory)
        if self._open and not any(c.generation == self.generation for c in self._pending.values()):
            self._complete_generation()

    def _candidate_id(self, c: Any) -> int:
        if isinstance(c, Candidate):
            if c.owner != self._owner:
                raise ValueError(
                    f"candidate {c.id} was proposed by another optimizer (or built by hand): tell "
                    "each optimizer the candidates its own ask() returned, or their ids"
                )
            return int(c.id)
        if isinstance(c, (int, np.integer)) and not isinstance(c, (bool, np.bool_)):
            return int(c)
        raise TypeError(f"candidates must be Candidate objects or int ids, got {c!r:.80}")

    def _check_candidate(self, c: Candidate) -> None:
        """``c`` is the pending candidate of its id, trajectory and parameters included."""
        asked = self._pending[c.id]
        if c is asked:
            return
        same = c.trajectory is asked.trajectory or (
            np.shape(c.trajectory) == asked.trajectory.shape
            and np.array_equal(c.trajectory, asked.trajectory)
        )
        if not same:
            raise ValueError(
                f"candidate {c.id} carries a trajectory that is not the one ask() proposed (was "
                "it replaced, e.g. with dataclasses.replace?): evaluate the trajectory as asked, "
                "or propose your own trajectories as the initial ones"
            )
        if (c.params is None) != (asked.params is None) or (
            c.params is not None
            and asked.params is not None
            and not np.array_equal(c.params, asked.params)
        ):
            raise ValueError(
                f"candidate {c.id} carries params that are not the ones ask() proposed"
            )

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

    def current_step_size(self) -> float | None:
        """The search's step size for the next generation, in the algorithm's own units (the
        history's ``step_size`` column); None where the algorithm has none."""
        return None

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
        """Everything needed to continue exactly: plain Python values, numpy arrays, tensors.

        A snapshot: the algorithm's part is copied (network weights and optimizer moments
        included), so the optimizer going on leaves it as it was."""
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
            "algo": copy.deepcopy(self._algo_state()),
            "owner": self._owner,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned, all of it or nothing.

        The state is checked and applied to a fresh optimizer of this class built from the
        state's own config (so that everything the config sets up, such as RC-NMP's replay
        buffer and model, agrees with it), whose attributes then replace this one's: objects
        such as ``model`` are new ones afterwards (attributes a caller added are kept).

        Raises:
            CheckpointError: another algorithm or trajectory shape, or a state that cannot be
                used (a missing entry, a value of the wrong type or shape, a model whose weights
                do not fit its config); the optimizer is left as it was.
        """
        checkpoint.check_compatible(state, self.algorithm, (self.horizon, self.dim))
        if "algo" in state:  # the caller keeps its state: the optimizer holds copies
            state = {**state, "algo": copy.deepcopy(state["algo"])}
        fresh = type(self)._restored(state)
        extra = {k: v for k, v in vars(self).items() if k not in vars(fresh)}  # a caller's own
        vars(self).clear()
        vars(self).update(vars(fresh))
        vars(self).update(extra)

    @classmethod
    def _restored(cls, state: dict[str, Any], where: Any = None) -> BaseOptimizer:
        """A new optimizer of this class made from ``state`` (see :meth:`load_state_dict`), using
        the state's arrays and tensors as they are (callers pass a state of their own)."""
        try:
            settings = state["config"]
            if not isinstance(settings, Mapping):
                raise TypeError(f"config is a {type(settings).__name__}, not a dict")
            config = cls.config_class.from_overrides(None, **settings)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # warned about when the state's was made
                fresh = cls(
                    state["initial_trajectories"],
                    seed=_seed(state["seed"]),
                    bounds=tuple(state["bounds"]),
                    config=config,
                )
            fresh._apply_state(state)
        except checkpoint.CheckpointError:
            raise
        except Exception as exc:  # an edited file that still carries a valid digest
            what = "state" if where is None else f"checkpoint {where}"
            raise checkpoint.CheckpointError(
                f"{what} holds an unusable {cls.algorithm} state: {type(exc).__name__}: "
                f"{str(exc)[:500]}"
            ) from None
        return fresh

    def _apply_state(self, state: dict[str, Any]) -> None:
        """Check ``state`` against this freshly made optimizer and set it (any error raises)."""
        shape = (self.horizon, self.dim)
        if state.get("shape") != list(shape):
            raise ValueError(f"shape is {state.get('shape')!r:.40}, its trajectories are {shape}")
        initial = as_trajectories(state["initial_trajectories"], "initial_trajectories")
        generation = _count(state["generation"], "generation")
        evaluations = _count(state["evaluations"], "evaluations")
        next_id = _count(state["next_id"], "next_id")
        is_open = state["open"]
        if not isinstance(is_open, bool):
            raise TypeError(f"open must be a bool, got {is_open!r:.40}")
        owner = state.get("owner", self._owner)
        if not isinstance(owner, int) or isinstance(owner, bool):
            raise TypeError(f"owner must be an int, got {owner!r:.40}")
        pending = [
            _candidate_from_state(s, shape, next_id, generation, owner)
            for s in _list(state["pending"], "pending")
        ]
        told = []
        for s in _list(state["told"], "told"):
            cand = _candidate_from_state(s, shape, next_id, generation, owner)
            if not isinstance(s["failed"], bool):
                raise TypeError(f"told candidate {cand.id}: failed must be a bool")
            reward = _real(s["reward"], f"told candidate {cand.id}: reward")
            if not s["failed"] and not math.isfinite(reward):
                raise ValueError(f"told candidate {cand.id} has reward {reward} without failing")
            told.append(Evaluation(cand, -math.inf if s["failed"] else reward, s["failed"]))
        ids = [c.id for c in pending] + [e.candidate.id for e in told]
        if len(set(ids)) != len(ids):
            raise ValueError("a candidate id appears twice among the pending and told ones")
        if evaluations + len(pending) != next_id:
            raise ValueError(
                f"{evaluations} evaluations and {len(pending)} pending candidates do not add up "
                f"to the {next_id} asked"
            )
        best_reward = _real(state["best_reward"], "best_reward")
        if math.isnan(best_reward):
            raise ValueError("best_reward is NaN")
        best = state["best_trajectory"]
        best = None if best is None else _trajectory(best, shape, "best_trajectory")
        rng = np.random.default_rng()
        rng.bit_generator.state = state["rng"]
        torch_state = state["torch_rng"]
        torch_rng = None
        if torch_state is not None:
            import torch

            torch_rng = torch.Generator()
            torch_rng.set_state(torch.as_tensor(np.asarray(torch_state), dtype=torch.uint8))
        algo = state["algo"]
        if not isinstance(algo, dict):
            raise TypeError(f"algo is a {type(algo).__name__}, not a dict")
        self.initial_trajectories = initial
        self.generation, self.evaluations, self._next_id = generation, evaluations, next_id
        self._open, self._owner = is_open, owner
        self._pending = {c.id: c for c in pending}
        self._told = told
        self._best_reward, self._best_trajectory = best_reward, best
        self.rng, self._torch_rng = rng, torch_rng
        self._load_algo_state(algo)

    def save(self, path: str | Any) -> None:
        """Write :meth:`state_dict` to ``path`` atomically; the file holds no pickled code."""
        checkpoint.save(self.state_dict(), path)

    @classmethod
    def load(cls, path: str | Any) -> BaseOptimizer:
        """An optimizer restored from a file written by :meth:`save`; any problem with the file
        raises :class:`~rcnmp_opt.core.checkpoint.CheckpointError`."""
        state = checkpoint.load(path)
        checkpoint.check_compatible(state, cls.algorithm, None, path=path)
        return cls._restored(state, where=path)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(T={self.horizon}, d={self.dim}, generation={self.generation}, "
            f"evaluations={self.evaluations}, best_reward={self._best_reward:.4g})"
        )


def check_torch_optimizer_state(optimizer: Any, state: Mapping[str, Any]) -> None:
    """Refuse the ``state_dict`` of a torch optimizer (``{"state": {index: {name: tensor}},
    "param_groups": [...]}``, indices as ints or strings) whose per-parameter tensors do not
    have their parameter's shape (torch's own ``load_state_dict`` takes them, and the next step
    fails); ``ValueError`` names the parameter and both shapes."""
    params = [p for group in optimizer.param_groups for p in group["params"]]
    entries = state["state"]
    if not isinstance(entries, Mapping):
        raise TypeError("the torch optimizer state is not a dict")
    for key, entry in entries.items():
        k = int(key)
        if not 0 <= k < len(params):
            raise ValueError(f"the torch optimizer state names parameter {k} of {len(params)}")
        if not isinstance(entry, Mapping):
            raise TypeError(f"the torch optimizer state of parameter {k} is not a dict")
        for name, value in entry.items():
            shape = tuple(getattr(value, "shape", ()))
            if name != "step" and shape != tuple(params[k].shape):
                raise ValueError(
                    f"the torch optimizer's {name!r} of parameter {k} has shape {shape}, the "
                    f"parameter {tuple(params[k].shape)}"
                )


def _candidate_state(c: Candidate) -> dict[str, Any]:
    return {
        "id": c.id,
        "trajectory": np.asarray(c.trajectory),
        "generation": c.generation,
        "origin": c.origin,
        "params": c.params,
    }


def _candidate_from_state(
    s: Any, shape: tuple[int, int], next_id: int, generation: int, owner: int
) -> Candidate:
    if not isinstance(s, dict):
        raise TypeError(f"a saved candidate is a {type(s).__name__}, not a dict")
    cid = _count(s["id"], "a candidate id")
    if cid >= next_id:
        raise ValueError(f"candidate id {cid} was never asked ({next_id} asked)")
    traj = _trajectory(s["trajectory"], shape, f"candidate {cid}'s trajectory")
    traj.setflags(write=False)
    gen = _count(s["generation"], f"candidate {cid}'s generation")
    if gen > generation:
        raise ValueError(f"candidate {cid} is of generation {gen}, after {generation}")
    if not isinstance(s["origin"], str):
        raise TypeError(f"candidate {cid}'s origin must be a string")
    params = s["params"]
    if params is not None:
        params = np.array(params, dtype=np.float64)
        if params.ndim != 1 or not np.all(np.isfinite(params)):
            raise ValueError(f"candidate {cid}'s params must be a finite vector")
    return Candidate(cid, traj, gen, s["origin"], params, owner)


def _count(v: Any, name: str) -> int:
    """A non-negative int of a state (numpy's included), below 2**63."""
    if not isinstance(v, (int, np.integer)) or isinstance(v, (bool, np.bool_)):
        raise TypeError(f"{name} must be an integer, got {v!r:.40}")
    if not 0 <= v < 2**63:
        raise ValueError(f"{name} must lie in [0, 2**63), got {v}")
    return int(v)


def _seed(v: Any) -> int | None:
    return None if v is None else _count(v, "seed")


def _real(v: Any, name: str) -> float:
    if not isinstance(v, (int, float, np.integer, np.floating)) or isinstance(v, (bool, np.bool_)):
        raise TypeError(f"{name} must be a number, got {v!r:.40}")
    return float(v)


def _list(v: Any, name: str) -> list[Any]:
    if not isinstance(v, list):
        raise TypeError(f"{name} must be a list, got a {type(v).__name__}")
    return v


def _trajectory(v: Any, shape: tuple[int, int], name: str) -> np.ndarray:
    arr = np.array(v, dtype=np.float64)
    if arr.shape != shape or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} has shape {arr.shape}, expected a finite {shape}")
    return arr
