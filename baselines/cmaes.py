"""CMA-ES (Hansen's pycma) on the shared RBF basis weights, behind the ask/tell protocol.

pycma draws its samples from numpy's *global* random state (and seeds it in its constructor).
Every call into pycma therefore runs inside :class:`_PycmaRandomState`, which swaps in pycma's own
copy of that state and swaps the caller's back afterwards: the caller's global state never
changes, and pycma's stream is independent of whatever the caller draws meanwhile.

Checkpoints hold pycma's live state, not a log of calls. :func:`_encode_strategy` walks the
``cma.CMAEvolutionStrategy`` object graph into plain values: ``None``, bools, ints, floats (``inf``
and ``nan`` included) and strings as they are, and everything else as a node tagged ``"t"``: numpy
scalars and arrays with their dtype, shape and memory order (a view, such as ``dC = np.diag(C)``,
as its offset and strides into its base), tuples apart from lists, dicts as ``[key, value]`` pairs
(int and tuple keys survive), objects as their class (module and qualified name) and ``__dict__``,
and an object met again as a reference to its first occurrence (``es.sp0 is es.sp``, ``es.C is
es.sm.C`` and the cycle ``es.logger.es is es`` survive). Callables (options such as ``randn``,
``CMA_eigenmethod``, ``BoundaryHandler``, and pycma's helper functions) are stateless
configuration: only their names are saved.

:func:`_decode_strategy` rebuilds the graph without calling any constructor (``object.__new__``,
or ``dict.__new__`` / ``list.__new__`` for pycma's dict and list subclasses, then the saved
``__dict__``), and only for classes defined in the ``cma`` package and already imported: a state
naming any other class raises :class:`~rcnmp_opt.CheckpointError` before anything is created.
Each callable is taken from a fresh strategy built with the same options, at the same place in
its graph, and must carry the saved name. A value of any other kind (a lock, an open file, an
object of another package) makes ``state_dict`` raise ``TypeError`` naming where it sits. With
pycma's copy of numpy's random state and the buffer below saved too, a restored optimizer asks
exactly the candidates the original would have.

The state is bounded: its arrays have fixed shapes (set by the dimension and population size);
pycma trims its short fitness history (``10 + 30 N / lambda`` entries) and its archive of asked
solutions (``30 lambda`` at most; empty while every asked solution gets told), and keeps one
history that grows with the run: ``fit.histbest`` and ``fit.histmedian``, a float each per five
iterations, which pycma caps at 20,000 entries, for its stagnation criterion (this class never
consults it). A checkpoint is tied to its pycma version (the private attributes differ between
versions); another version refuses it.

Population sizes. ``ask(n)`` samples ``n`` solutions from the current distribution for any ``n``;
for ``n`` under lambda it hands out solutions of one lambda-sized pycma sample, the rest kept for
the next ``ask`` until the update (pycma puts its injected directions, the selective mirrors of
populations under 6, among a sample's first solutions and refuses to update when a sample left
them unused), so one at a time asks what a whole generation asks.
pycma's update is defined for ``population_size`` (lambda) solutions and refuses fewer than mu;
so told evaluations are buffered and passed to pycma in one ``tell`` as soon as at least lambda
have been gathered (more than lambda are all told together: pycma ranks them and recombines the
best mu with its lambda-weights). A smaller generation waits for the next one. pycma also needs an
``ask`` between two ``tell`` calls, so a generation completed by late tells alone waits as well.
The buffer is part of the state.
"""

from __future__ import annotations

import inspect
import math
import re
import sys
import types
from typing import Any, Literal

import cma
import numpy as np

from rcnmp_opt.core.basis import RBFBasis
from rcnmp_opt.core.checkpoint import (
    CheckpointError,
    random_state_from_plain,
    random_state_to_plain,
)
from rcnmp_opt.core.config import BaseConfig, config
from rcnmp_opt.core.optimizer import BaseOptimizer, Evaluation, Proposal

__all__ = ["CMAES", "CMAESConfig"]


@config
class CMAESConfig(BaseConfig):
    """CMA-ES settings.

    >>> CMAESConfig().population_size, CMAESConfig().sigma0
    (20, 0.1)
    """

    population_size: int = 20
    """Candidates per generation: pycma's ``popsize`` (lambda)."""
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
    population sizes and for how checkpoints restore pycma exactly.

    Attributes:
        basis: the shared :class:`~rcnmp_opt.core.basis.RBFBasis`.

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
        self._es, self._random = self._new_strategy(self.basis.n_params(self.dim), self._cma_seed)
        self._buffer_x: list[np.ndarray] = []
        self._buffer_f: list[float] = []
        self._queue: list[np.ndarray] = []
        """Solutions pycma sampled and no candidate carries yet (:meth:`_cma_ask`)."""
        self._asked_since_tell = False
        self._worst_f = -math.inf

    def _new_strategy(
        self, n_params: int, seed: int
    ) -> tuple[cma.CMAEvolutionStrategy, _PycmaRandomState]:
        """A fresh pycma strategy for the config, with its random state."""
        random = _PycmaRandomState()
        options = {
            "popsize": self.config.population_size,
            "seed": seed,
            "verbose": -9,
            "verb_disp": 0,
            "verb_log": 0,
        }
        with random:
            es = cma.CMAEvolutionStrategy(np.zeros(n_params), self.config.sigma0, options)
        return es, random

    # ------------------------------------------------------------------ pycma calls
    def _cma_ask(self, n: int) -> list[np.ndarray]:
        """``n`` solutions: those pycma sampled before and no candidate took, then a new sample
        of at least a whole population. pycma puts the directions it injects (its selective
        mirrors, for populations under 6) among the first solutions of a sample and refuses to
        go on if a sample leaves them unused, so ``ask(1)`` at a time takes them from one
        population-sized sample instead of asking pycma for one solution at a time."""
        xs, self._queue = self._queue[:n], self._queue[n:]
        if len(xs) < n:
            with self._random:
                fresh = self._es.ask(max(n - len(xs), self.config.population_size))
            fresh = [np.array(x, dtype=np.float64) for x in fresh]
            xs, self._queue = xs + fresh[: n - len(xs)], fresh[n - len(xs) :]
        self._asked_since_tell = True
        return xs

    def _cma_tell(self, xs: np.ndarray, fs: np.ndarray) -> None:
        with self._random:
            self._es.tell(list(xs), [float(f) for f in fs])
        self._asked_since_tell = False
        self._queue = []  # sampled from the distribution before this update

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

    def current_step_size(self) -> float:
        """pycma's sigma (:attr:`sigma`)."""
        return self.sigma

    @property
    def mean_trajectory(self) -> np.ndarray:
        """The trajectory of the mean weights, shape (T, d)."""
        return self.basis.trajectory(self.mean, self.initial_trajectories[0])

    # ------------------------------------------------------------------ state
    def _algo_state(self) -> dict[str, Any]:
        return {
            "cma_version": cma.__version__,
            "cma_seed": self._cma_seed,
            "es": _encode_strategy(self._es),
            "numpy_random": random_state_to_plain(self._random.state),
            "buffer_x": np.array(self._buffer_x).reshape(-1, self.basis.n_params(self.dim)),
            "buffer_f": np.array(self._buffer_f, dtype=np.float64),
            "queue_x": np.array(self._queue).reshape(-1, self.basis.n_params(self.dim)),
            "asked_since_tell": self._asked_since_tell,
            "worst_f": self._worst_f,
        }

    def _load_algo_state(self, state: dict[str, Any]) -> None:
        if state.get("cma_version") != cma.__version__:
            raise CheckpointError(
                f"CMAES state was written with pycma {state.get('cma_version')!r}; this is pycma "
                f"{cma.__version__}, whose strategy object may differ"
            )
        seed = int(state["cma_seed"])
        basis = RBFBasis(self.horizon, self.config.n_basis)  # the state's config
        n_params = basis.n_params(self.dim)
        fresh, _ = self._new_strategy(n_params, seed)  # the source of the callables named
        es = _decode_strategy(state["es"], fresh)
        if getattr(es, "N", None) != n_params or es.sp.popsize != self.config.population_size:
            raise CheckpointError(
                f"CMAES state holds a strategy of dimension {es.N} and population {es.sp.popsize}; "
                f"its config needs {n_params} and {self.config.population_size}"
            )
        random = _PycmaRandomState()
        with random:
            plain = random_state_from_plain(state["numpy_random"], "pycma's numpy random state")
            np.random.set_state(plain)  # noqa: NPY002
        buffer_x = np.asarray(state["buffer_x"], np.float64).reshape(-1, n_params)
        buffer_f = [float(f) for f in state["buffer_f"]]
        if len(buffer_f) != len(buffer_x):
            raise CheckpointError(
                f"CMAES state buffers {len(buffer_x)} solutions but {len(buffer_f)} values"
            )
        queue = np.asarray(state.get("queue_x", np.empty((0, n_params))), np.float64)
        self.basis, self._cma_seed, self._es, self._random = basis, seed, es, random
        self._buffer_x, self._buffer_f = list(buffer_x), buffer_f
        self._queue = list(queue.reshape(-1, n_params))
        self._asked_since_tell = bool(state["asked_since_tell"])
        self._worst_f = float(state["worst_f"])


# ---------------------------------------------------------------------- pycma's state as values
_PLAIN = (type(None), bool, int, float, str)
_DTYPES = frozenset(
    ["bool", "int8", "int16", "int32", "int64", "uint8", "float16", "float32", "float64"]
)
"""dtypes of the numpy arrays and scalars a state may hold (those a checkpoint stores exactly)."""
_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_MISSING = object()


def _in_cma(cls: type) -> bool:
    module = getattr(cls, "__module__", None) or ""
    return module == "cma" or module.startswith("cma.")


def _layout(cls: type, where: str) -> type[Any]:
    """The builtin that lays out instances of the pycma class ``cls``: object, dict or list."""
    layout: type[Any] = object
    for c in cls.__mro__:
        if _in_cma(c) or c is object or c.__module__ == "collections.abc":
            if any(s not in ("__dict__", "__weakref__") for s in _slots(c)):
                raise TypeError(f"{where}: {_class_name(cls)} keeps state in __slots__")
            continue
        if c not in (dict, list) or layout is not object:
            raise TypeError(f"{where}: {_class_name(cls)} derives from {_class_name(c)}")
        layout = c
    return layout


def _slots(cls: type) -> tuple[str, ...]:
    slots = cls.__dict__.get("__slots__", ())
    return (slots,) if isinstance(slots, str) else tuple(slots)


def _class_name(cls: type) -> str:
    return f"{cls.__module__}:{cls.__qualname__}"


def _callable_name(f: Any) -> str:
    owner = getattr(f, "__self__", None)
    name = f"{getattr(f, '__module__', None)}:{getattr(f, '__qualname__', type(f).__qualname__)}"
    if owner is None or isinstance(owner, types.ModuleType):
        return name
    return f"{name} of {_class_name(type(owner))}"


class _Encoder:
    def __init__(self) -> None:
        self._ids: dict[int, int] = {}
        self._alive: list[Any] = []  # keeps every numbered object alive, so ids stay unique

    def _number(self, x: Any) -> int:
        self._ids[id(x)] = len(self._ids)
        self._alive.append(x)
        return self._ids[id(x)]

    def __call__(self, x: Any, where: str) -> Any:
        t = type(x)
        if t in _PLAIN:
            return x
        if isinstance(x, np.generic):
            if x.dtype.name not in _DTYPES:
                raise TypeError(f"{where}: cannot save a numpy {x.dtype.name} scalar")
            return {"t": "scalar", "dtype": x.dtype.name, "v": x.item()}
        if id(x) in self._ids:
            return {"t": "ref", "id": self._ids[id(x)]}
        if t is tuple:
            return {"t": "tuple", "v": [self(v, f"{where}[{i}]") for i, v in enumerate(x)]}
        if t is range:  # pycma keeps one for small populations (selective mirrors)
            return {"t": "range", "v": [x.start, x.stop, x.step]}
        if t is np.ndarray:
            return self._array(x, where)
        if t is list:
            return {"t": "list", "id": self._number(x), "v": self._items(x, where)}
        if t is dict:
            return {"t": "dict", "id": self._number(x), "v": self._pairs(x, where)}
        if _in_cma(t):
            return self._object(x, where)
        owner = getattr(x, "__self__", None)
        if isinstance(x, types.MethodType) and _in_cma(type(owner)):
            return {"t": "method", "name": x.__func__.__name__, "self": self(owner, where)}
        if _in_cma(type(owner)):  # a builtin method of a pycma dict or list: bound to the graph
            raise TypeError(f"{where}: cannot save {x!r}, a builtin method of a pycma object")
        if callable(x):
            return {"t": "callable", "name": _callable_name(x)}
        raise TypeError(f"{where}: cannot save a {_class_name(t)} in a CMAES state")

    def _array(self, x: np.ndarray, where: str) -> dict[str, Any]:
        if x.dtype.name not in _DTYPES:
            raise TypeError(f"{where}: cannot save a numpy array of dtype {x.dtype}")
        root = x
        while isinstance(root.base, np.ndarray):
            root = root.base
        layout = {"shape": list(x.shape), "writeable": bool(x.flags.writeable)}
        if root is not x and x.size:  # a view (np.diag(C), a row of a population) stays one
            base = self(root, where)
            offset = x.__array_interface__["data"][0] - root.__array_interface__["data"][0]
            view = {"t": "view", "id": self._number(x), "base": base, "dtype": x.dtype.name}
            return {**view, **layout, "offset": offset, "strides": list(x.strides)}
        # Memory order kept (eigh returns B in Fortran order; BLAS may round differently on
        # the other); the shape apart, as a checkpoint stores a 0-d array as shape (1,).
        order: Literal["C", "F"] = "F" if x.flags.f_contiguous and not x.flags.c_contiguous else "C"
        node = {"t": "array", "id": self._number(x), **layout, "order": order}
        return {**node, "v": x.reshape(-1, order=order).copy()}

    def _items(self, x: list[Any], where: str) -> list[Any]:
        return [self(v, f"{where}[{i}]") for i, v in enumerate(list.__iter__(x))]

    def _pairs(self, x: dict[Any, Any], where: str) -> list[list[Any]]:
        return [[self(k, f"{where} key"), self(v, f"{where}[{k!r}]")] for k, v in dict.items(x)]

    def _object(self, x: Any, where: str) -> dict[str, Any]:
        layout = _layout(type(x), where)
        node: dict[str, Any] = {"t": "object", "class": _class_name(type(x))}
        node["id"] = self._number(x)
        if layout is dict:
            node["items"] = self._pairs(x, where)
        elif layout is list:
            node["items"] = self._items(x, where)
        node["attrs"] = {k: self(v, f"{where}.{k}") for k, v in vars(x).items()}
        return node


def _encode_strategy(es: cma.CMAEvolutionStrategy) -> dict[str, Any]:
    """pycma's strategy object as plain values (the format is in the module docstring)."""
    return _Encoder()(es, "es")


def _cma_class(name: Any) -> type:
    """The class ``"module:qualname"`` names, if it is a pycma class; nothing runs on the way."""
    module, _, qualname = str(name).partition(":")
    parts = module.split(".")
    names = [*parts, *qualname.split(".")]
    refused = CheckpointError(
        f"CMAES state names the class {name!r}; only classes of the cma package are restored"
    )
    if parts[0] != "cma" or not all(_IDENTIFIER.fullmatch(p) for p in names):
        raise refused
    obj: Any = sys.modules.get(module)  # already imported modules only: importing runs code
    for part in qualname.split("."):
        obj = inspect.getattr_static(obj, part, None)
    if not isinstance(obj, type) or _class_name(obj) != f"{module}:{qualname}":
        raise refused
    return obj


class _Decoder:
    def __init__(self) -> None:
        self._objects: dict[int, Any] = {}

    def _number(self, node: dict[str, Any], x: Any) -> Any:
        self._objects[int(node["id"])] = x
        return x

    def __call__(self, node: Any, fresh: Any, where: str) -> Any:
        if type(node) in _PLAIN:
            return node
        if not isinstance(node, dict):
            raise CheckpointError(f"{where}: malformed CMAES state node {node!r:.60}")
        kind = node.get("t")
        if kind == "scalar":
            if node["dtype"] not in _DTYPES:
                raise CheckpointError(f"{where}: numpy scalars of dtype {node['dtype']!r}")
            return np.dtype(node["dtype"]).type(node["v"])
        if kind == "ref":
            if int(node["id"]) not in self._objects:
                raise CheckpointError(f"{where}: reference to an unknown object {node['id']!r}")
            return self._objects[int(node["id"])]
        if kind == "tuple":
            return tuple(self._items(node["v"], fresh, where))
        if kind == "range":
            values = node["v"]
            if not (isinstance(values, list) and len(values) == 3):
                raise CheckpointError(f"{where}: malformed range {values!r:.60}")
            start, stop, step = (int(v) for v in values)
            if step == 0:
                raise CheckpointError(f"{where}: a range with step 0")
            return range(start, stop, step)
        if kind in ("array", "view"):
            return self._number(node, self._array(node, where))
        if kind == "list":
            x = self._number(node, [])
            x.extend(self._items(node["v"], fresh, where))
            return x
        if kind == "dict":
            d = self._number(node, {})
            self._fill(d, node["v"], fresh, where)
            return d
        if kind == "object":
            return self._object(node, fresh, where)
        if kind == "method":
            owner = self(node["self"], _MISSING, where)
            func = inspect.getattr_static(type(owner), str(node["name"]), None)
            if not _in_cma(type(owner)) or not isinstance(func, types.FunctionType):
                raise CheckpointError(f"{where}: no method {node['name']!r} of a pycma object")
            return types.MethodType(func, owner)
        if kind == "callable":
            bound = _in_cma(type(getattr(fresh, "__self__", None)))  # to the fresh graph
            if (
                fresh is _MISSING
                or not callable(fresh)
                or bound
                or _callable_name(fresh) != node["name"]
            ):
                found = "nothing" if fresh is _MISSING else _callable_name(fresh)
                raise CheckpointError(
                    f"{where}: the state names the callable {node['name']!r}, a fresh pycma "
                    f"strategy has {found} there"
                )
            return fresh
        raise CheckpointError(f"{where}: unknown CMAES state node type {kind!r}")

    def _array(self, node: dict[str, Any], where: str) -> np.ndarray:
        # Shapes are checked against the stored data before anything is made from them: an
        # array has exactly its stored elements, a view no more elements than its base holds.
        if not isinstance(node["shape"], list) or len(node["shape"]) > 32:
            raise CheckpointError(f"{where}: an array shape of more than 32 dimensions")
        shape = tuple(int(n) for n in node["shape"])
        if any(n < 0 for n in shape):
            raise CheckpointError(f"{where}: a negative array dimension in {shape}")
        size = math.prod(shape)
        if node["t"] == "view":
            base = self(node["base"], _MISSING, where)
            if type(base) is not np.ndarray or node["dtype"] not in _DTYPES:
                raise CheckpointError(f"{where}: a view of something other than an array")
            if size * np.dtype(node["dtype"]).itemsize > base.nbytes:
                raise CheckpointError(
                    f"{where}: a view of shape {shape} holds more elements than its base of "
                    f"{base.nbytes} bytes"
                )
            strides = tuple(int(n) for n in node["strides"])
            if len(strides) != len(shape):
                raise CheckpointError(f"{where}: a view of shape {shape} with strides {strides}")
            # numpy checks that the view lies within its base's memory.
            x = np.ndarray(
                shape, node["dtype"], buffer=base, offset=int(node["offset"]), strides=strides
            )
        else:
            v, order = node["v"], node["order"]
            if not isinstance(v, np.ndarray) or v.dtype.name not in _DTYPES or order not in "CF":
                raise CheckpointError(f"{where}: not a numeric numpy array")
            if size != v.size:
                raise CheckpointError(
                    f"{where}: an array of shape {shape} stored with {v.size} elements"
                )
            x = np.array(v.reshape(shape, order=order), order=order)
        if not node["writeable"]:
            x.flags.writeable = False
        return x

    def _items(self, nodes: list[Any], fresh: Any, where: str) -> list[Any]:
        seq = fresh if isinstance(fresh, (list, tuple)) else ()
        return [
            self(v, seq[i] if i < len(seq) else _MISSING, f"{where}[{i}]")
            for i, v in enumerate(nodes)
        ]

    def _fill(self, d: dict[Any, Any], pairs: list[Any], fresh: Any, where: str) -> None:
        for key_node, value_node in pairs:
            key = self(key_node, _MISSING, f"{where} key")
            counterpart = dict.get(fresh, key, _MISSING) if isinstance(fresh, dict) else _MISSING
            dict.__setitem__(d, key, self(value_node, counterpart, f"{where}[{key!r}]"))

    def _object(self, node: dict[str, Any], fresh: Any, where: str) -> Any:
        cls = _cma_class(node["class"])
        layout = _layout(cls, where)
        new: Any = layout.__new__  # object's, dict's or list's: no pycma code runs
        x = self._number(node, new(cls))  # and no __init__: the saved __dict__ is the state
        if type(fresh) is not cls:
            fresh = _MISSING
        if layout is dict:
            self._fill(x, node["items"], fresh, where)
        elif layout is list:
            list.extend(x, self._items(node["items"], fresh, where))
        for name, value in node["attrs"].items():
            counterpart = _MISSING if fresh is _MISSING else vars(fresh).get(name, _MISSING)
            vars(x)[name] = self(value, counterpart, f"{where}.{name}")
        return x


def _decode_strategy(node: Any, fresh: cma.CMAEvolutionStrategy) -> cma.CMAEvolutionStrategy:
    """The strategy :func:`_encode_strategy` saved, callables taken from ``fresh``."""
    try:
        es = _Decoder()(node, fresh, "es")
    except CheckpointError:
        raise
    except (KeyError, TypeError, ValueError, IndexError, AttributeError, RecursionError) as exc:
        raise CheckpointError(f"malformed CMAES state: {type(exc).__name__}: {exc}") from None
    if type(es) is not cma.CMAEvolutionStrategy:
        raise CheckpointError(f"CMAES state holds a {type(es).__name__}, not a strategy")
    return es
