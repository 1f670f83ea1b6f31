"""REPS, DREPS and CMA-ES on the shared RBF basis: weights, determinism, checkpoints, progress."""

from __future__ import annotations

import copy
import doctest
import gc
import math
import threading

import gymnasium as gym
import numpy as np
import pytest

import rcnmp_opt.envs
from rcnmp_opt import CheckpointError
from rcnmp_opt.baselines import _gaussian, cmaes, dreps, reps
from rcnmp_opt.baselines._gaussian import finite_rewards
from rcnmp_opt.baselines.cmaes import CMAES
from rcnmp_opt.baselines.dreps import DREPS, dreps_weights
from rcnmp_opt.baselines.reps import REPS, _reps_dual, _standardize, kl_to_uniform, reps_weights
from rcnmp_opt.core import checkpoint

ALGORITHMS = [REPS, DREPS, CMAES]
TARGET = 0.3  # the smooth objective's optimum: every coordinate of the path offset by 0.3 m


def _smooth_reward(trajectory: np.ndarray) -> float:
    return -float(np.mean((trajectory - TARGET) ** 2))


def _run(opt, generations: int, reward=_smooth_reward):
    for _ in range(generations):
        cands = opt.ask()
        opt.tell(cands, [reward(c.trajectory) for c in cands])
    return opt


def _small(cls, seed: int = 0, **kw):
    return cls(np.zeros((30, 2)), seed=seed, population_size=12, n_basis=4, **kw)


# ---------------------------------------------------------------- REPS weights and dual
@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("epsilon", [0.1, 0.5, 1.0, 2.0])
def test_reps_weights_meet_the_kl_bound(seed: int, epsilon: float) -> None:
    rng = np.random.default_rng(seed)
    n = 50
    rewards = rng.standard_normal(n) * 10.0 ** rng.uniform(-3, 3) + rng.uniform(-100, 100)
    if seed % 2:  # ties and heavy tails
        rewards = np.round(rng.standard_exponential(n) ** 2, 1)
    weights, eta = reps_weights(rewards, epsilon)
    assert weights.shape == (n,) and np.all(weights >= 0)
    assert math.isclose(weights.sum(), 1.0, rel_tol=1e-12)
    assert eta > 0
    n_best = int(np.sum(rewards == rewards.max()))
    if epsilon < math.log(n / n_best) * 0.98:  # the bound can bind
        assert kl_to_uniform(weights) == pytest.approx(epsilon, rel=0.02)
    else:
        assert kl_to_uniform(weights) <= epsilon * 1.02
    # Higher reward, higher weight.
    order = np.argsort(rewards, kind="stable")
    assert np.all(np.diff(weights[order]) >= -1e-15)


def test_reps_update_kl_within_two_percent_of_epsilon() -> None:
    for seed in range(4):
        opt = _run(REPS(np.zeros((30, 2)), seed=seed, n_basis=4, epsilon=0.5), 3)
        assert opt.last_update["kl"] == pytest.approx(0.5, rel=0.02)


def test_reps_dual_is_convex_with_a_positive_minimizer() -> None:
    rng = np.random.default_rng(3)
    rewards = rng.standard_normal(40)
    a, scale = _standardize(rewards)
    _, eta = reps_weights(rewards, 0.5)
    assert 0 < eta < math.inf
    log_etas = np.linspace(-4, 4, 161)
    etas = np.exp(log_etas)
    g = np.array([_reps_dual(np.array([x]), a, 0.5)[0] for x in log_etas])
    # Convex in eta: the slopes between neighbouring grid points increase.
    slopes = np.diff(g) / np.diff(etas)
    assert np.all(np.diff(slopes) >= -1e-9)
    assert etas[np.argmin(g)] * scale == pytest.approx(eta, rel=0.06)
    # The analytic gradient agrees with finite differences.
    for x in (-1.0, 0.0, 1.5):
        grad = _reps_dual(np.array([x]), a, 0.5)[1][0]
        h = 1e-6
        fd = _reps_dual(np.array([x + h]), a, 0.5)[0] - _reps_dual(np.array([x - h]), a, 0.5)[0]
        assert grad == pytest.approx(fd / (2 * h), rel=1e-5, abs=1e-8)


def test_reps_weights_edge_cases() -> None:
    w, eta = reps_weights(np.full(5, 3.0), 0.5)
    np.testing.assert_allclose(w, 0.2)
    assert eta == math.inf
    w, _ = reps_weights(np.array([0.0, 1.0, 1.0]), 5.0)  # unreachable bound: the best share it
    np.testing.assert_allclose(w, [0.0, 0.5, 0.5], atol=1e-6)
    for bad in (np.array([1.0, np.nan]), np.array([[1.0]]), np.array([])):
        with pytest.raises(ValueError):
            reps_weights(bad, 0.5)
    for eps in (0.0, -1.0, math.inf):
        with pytest.raises(ValueError, match="epsilon"):
            reps_weights(np.arange(3.0), eps)


def test_finite_rewards_rank_failures_worst() -> None:
    r = finite_rewards(np.array([-1.0, -math.inf, 2.0]))
    assert r is not None and np.all(np.isfinite(r))
    assert r[1] < r[0] < r[2]
    assert finite_rewards(np.array([-math.inf, -math.inf])) is None


@pytest.mark.parametrize("cls", [REPS, DREPS])
def test_failed_rollouts_never_reach_the_update(cls) -> None:
    opt = _small(cls)
    mean0, cov0 = opt.mean.copy(), opt.cov.copy()
    cands = opt.ask()
    opt.tell(cands, [0.0] * len(cands), failed=[True] * len(cands))  # all failed: no update
    np.testing.assert_array_equal(opt.mean, mean0)
    np.testing.assert_array_equal(opt.cov, cov0)
    cands = opt.ask()
    rewards = [_smooth_reward(c.trajectory) for c in cands]
    failed = [i % 3 == 0 for i in range(len(cands))]
    opt.tell(
        cands, [math.nan if f else r for f, r in zip(failed, rewards, strict=True)], failed=failed
    )
    assert np.all(np.isfinite(opt.mean)) and np.all(np.isfinite(opt.cov))
    assert np.all(np.linalg.eigvalsh(opt.cov) > 0)


# ---------------------------------------------------------------- DREPS
def test_dreps_weights_keep_the_kl_bound_and_reduce_to_reps() -> None:
    for seed in range(5):
        rng = np.random.default_rng(seed)
        x = rng.standard_normal((50, 4))
        rewards = -np.min([np.sum((x - m) ** 2, axis=1) for m in (-1.5, 1.5)], axis=0)
        for attractor in (False, True):
            sol = dreps_weights(rewards, x, np.zeros(4), np.eye(4), 0.5, attractor=attractor)
            assert sol.kl == pytest.approx(0.5, rel=0.02)
            assert sol.nu.shape == (2 + attractor,) and np.all(sol.nu >= 0)
            assert math.isclose(sol.weights.sum(), 1.0, rel_tol=1e-12)
            assert sol.bad_centres.shape == (2, 4)
            assert (sol.good_centre is not None) == attractor
        # Without multipliers DREPS is REPS.
        free = dreps_weights(rewards, x, np.zeros(4), np.eye(4), 0.5, max_multiplier=0.0)
        np.testing.assert_allclose(free.weights, reps_weights(rewards, 0.5)[0], atol=1e-7)


def test_dreps_repulsion_moves_weight_away_from_a_near_bad_cluster() -> None:
    rng = np.random.default_rng(0)
    x = rng.standard_normal((60, 2))
    rewards = -np.abs(x[:, 0])  # flat in y ...
    rewards[x[:, 1] > 0.5] -= 0.2  # ... but bad above y = 0.5: the worst cluster is up there
    sol = dreps_weights(rewards, x, np.zeros(2), np.eye(2), 0.5, n_bad_clusters=1)
    w_reps, _ = reps_weights(rewards, 0.5)
    assert sol.nu[0] > 0
    assert sol.weights @ x[:, 1] < w_reps @ x[:, 1]  # the new mean is pushed down, away from it
    assert sol.constraint_kl[0] >= 2.0 - 1e-6 or sol.nu[0] == pytest.approx(1.0)


def test_dreps_rejects_bad_inputs() -> None:
    x = np.zeros((4, 2))
    with pytest.raises(ValueError, match="samples"):
        dreps_weights(np.arange(4.0), np.zeros((3, 2)), np.zeros(2), np.eye(2), 0.5)
    with pytest.raises(ValueError, match="mean and cov"):
        dreps_weights(np.arange(4.0), x, np.zeros(3), np.eye(2), 0.5)


_MODES = np.array([[-2.0, 0.0], [2.0, 0.0]])


def _two_mode_reward(x: np.ndarray) -> float:
    return -float(np.min(np.sum((x[None] - _MODES) ** 2, axis=1)))


def _updates_to_settle(cls, seed: int, limit: int = 40) -> int:
    """Updates until the mean is within 0.2 of a mode and every principal std below 0.2."""
    # T=2, d=1, two basis functions: the parameter vector is a point in the plane, N(0, I).
    opt = cls(np.zeros((2, 1)), seed=seed, n_basis=2, sigma0=1.0, min_std=1e-3)
    for k in range(1, limit + 1):
        cands = opt.ask()
        opt.tell(cands, [_two_mode_reward(c.params) for c in cands])
        near = np.min(np.linalg.norm(_MODES - opt.mean, axis=1)) < 0.2
        if near and np.sqrt(np.linalg.eigvalsh(opt.cov).max()) < 0.2:
            return k
    return limit + 1


def test_dreps_settles_on_one_mode_sooner_than_reps() -> None:
    # Like the paper's first experiment: a multi-modal 2-D reward, the policy starting at N(0, I)
    # between two optima (here at (-2, 0) and (2, 0)); 50 samples per update, defaults otherwise.
    seeds = range(10)
    n_reps = [_updates_to_settle(REPS, s) for s in seeds]
    n_dreps = [_updates_to_settle(DREPS, s) for s in seeds]
    print(f"\nupdates to settle (10 seeds): REPS {n_reps} mean {np.mean(n_reps):.1f}")
    print(f"                              DREPS {n_dreps} mean {np.mean(n_dreps):.1f}")
    assert np.mean(n_dreps) < np.mean(n_reps)
    assert max(n_dreps) <= 40  # every DREPS run settled


# ---------------------------------------------------------------- CMA-ES specifics
def test_cmaes_leaves_the_global_numpy_random_state_alone(tmp_path) -> None:
    np.random.seed(1234)  # noqa: NPY002
    before = np.random.get_state()  # noqa: NPY002
    opt = _run(_small(CMAES, seed=3), 3)
    opt.save(tmp_path / "cma.pt")
    CMAES.load(tmp_path / "cma.pt").ask()
    after = np.random.get_state()  # noqa: NPY002
    assert before[0] == after[0] and np.array_equal(before[1], after[1]) and before[2:] == after[2:]


def test_cmaes_candidates_do_not_depend_on_the_callers_global_draws() -> None:
    a, b = _small(CMAES, seed=5), _small(CMAES, seed=5)
    for _ in range(2):
        ca = a.ask()
        np.random.standard_normal(7)  # noqa: NPY002  (the caller draws between calls)
        cb = b.ask()
        for x, y in zip(ca, cb, strict=True):
            np.testing.assert_array_equal(x.params, y.params)
        a.tell(ca, [_smooth_reward(c.trajectory) for c in ca])
        b.tell(cb, [_smooth_reward(c.trajectory) for c in cb])


def _spy_on_pycma_tells(opt: CMAES) -> list[np.ndarray]:
    """The values each later pycma ``tell`` of ``opt`` receives, in order."""
    told: list[np.ndarray] = []
    tell = opt._cma_tell

    def spy(xs: np.ndarray, fs: np.ndarray) -> None:
        told.append(np.array(fs))
        tell(xs, fs)

    opt._cma_tell = spy  # type: ignore[method-assign]
    return told


def test_cmaes_buffers_generations_smaller_than_the_population() -> None:
    opt = _small(CMAES)  # population 12
    told = _spy_on_pycma_tells(opt)
    cands = opt.ask(7)
    opt.tell(cands, [_smooth_reward(c.trajectory) for c in cands])
    assert opt._es.countiter == 0 and told == []  # 7 < 12: waits
    cands = opt.ask(7)
    rewards = [_smooth_reward(c.trajectory) for c in cands]
    opt.tell(cands, rewards, failed=[i == 0 for i in range(7)])
    assert opt._es.countiter == 1  # 14 told together
    (told_f,) = told
    assert told_f.shape == (14,) and np.all(np.isfinite(told_f))
    assert told_f[7] > np.max(np.delete(told_f, 7))  # the failure ranks worst


@pytest.mark.parametrize("population", [4, 5, 12])
def test_cmaes_asked_one_at_a_time_asks_what_a_whole_generation_asks(population: int) -> None:
    # pycma's selective mirrors (populations under 6) are injected among a sample's first
    # solutions; asking pycma for one at a time left them unused and pycma refused to go on
    def run(n: int) -> np.ndarray:
        opt = CMAES(np.zeros((20, 2)), seed=4, n_basis=3, population_size=population)
        asked = []
        while opt.evaluations < 8 * population:
            cands = opt.ask(n)
            opt.tell(cands, [_smooth_reward(c.trajectory) for c in cands])
            asked += [c.params for c in cands]
        assert opt._es.countiter == 8
        return np.stack(asked)

    np.testing.assert_array_equal(run(1), run(population))


def test_cmaes_round_trip_between_single_asks(tmp_path) -> None:
    opt = CMAES(np.zeros((20, 2)), seed=2, n_basis=3, population_size=5)
    for _ in range(7):  # a generation and two of the next: three solutions wait in the queue
        (c,) = opt.ask(1)
        opt.tell([c], [_smooth_reward(c.trajectory)])
    opt.save(tmp_path / "queue.pt")
    loaded = CMAES.load(tmp_path / "queue.pt")
    assert len(loaded._queue) == 3
    for _ in range(9):
        (mine,), (theirs,) = opt.ask(1), loaded.ask(1)
        np.testing.assert_array_equal(mine.params, theirs.params)
        reward = _smooth_reward(mine.trajectory)
        opt.tell([mine], [reward])
        loaded.tell([theirs], [reward])
    np.testing.assert_array_equal(opt.mean, loaded.mean)


def test_cmaes_late_tells_join_the_next_generation() -> None:
    opt = _small(CMAES)
    told = _spy_on_pycma_tells(opt)
    first, second = opt.ask(), opt.ask()  # asked again before telling: first is told late
    opt.tell(second, [_smooth_reward(c.trajectory) for c in second])
    opt.tell(first, [_smooth_reward(c.trajectory) for c in first])  # late: waits in the base
    assert opt._es.countiter == 1 and [len(f) for f in told] == [12]
    cands = opt.ask()
    opt.tell(cands, [_smooth_reward(c.trajectory) for c in cands])
    assert opt._es.countiter == 2 and [len(f) for f in told] == [12, 24]


def test_cmaes_round_trip_with_a_partial_buffer(tmp_path) -> None:
    opt = _run(_small(CMAES, seed=6), 2)
    cands = opt.ask(5)  # fewer than the population: buffered after the tell
    opt.tell(cands, [_smooth_reward(c.trajectory) for c in cands])
    opt.save(tmp_path / "buf.pt")
    loaded = CMAES.load(tmp_path / "buf.pt")
    assert len(loaded._buffer_x) == 5
    for _ in range(2):
        mine, theirs = opt.ask(), loaded.ask()
        for x, y in zip(mine, theirs, strict=True):
            np.testing.assert_array_equal(x.params, y.params)
        rewards = [_smooth_reward(c.trajectory) for c in mine]
        opt.tell(mine, rewards)
        loaded.tell([c.id for c in mine], rewards)
    np.testing.assert_array_equal(opt.mean, loaded.mean)
    assert opt.sigma == loaded.sigma


def _cmaes_run_with_failures(opt: CMAES, generations: int) -> list[np.ndarray]:
    """``generations`` generations, every seventh candidate a failed rollout; the asked params."""
    asked = []
    for _ in range(generations):
        cands = opt.ask()
        failed = [c.id % 7 == 0 for c in cands]
        opt.tell(cands, [_smooth_reward(c.trajectory) for c in cands], failed=failed)
        asked.append(np.stack([c.params for c in cands]))
    return asked


@pytest.mark.parametrize("via", ["state_dict", "file"])
@pytest.mark.parametrize("pending", [False, True])
def test_cmaes_restored_at_generation_25_asks_what_the_original_asks(
    via: str, pending: bool, tmp_path
) -> None:
    def finish_and_run_5(opt: CMAES) -> list[np.ndarray]:
        rest = opt.pending
        opt.tell([c.id for c in rest], [_smooth_reward(c.trajectory) for c in rest])
        return _cmaes_run_with_failures(opt, 5)

    original = _small(CMAES, seed=11)
    _cmaes_run_with_failures(original, 25)
    if pending:  # a generation half told, and a partial buffer in the state
        cands = original.ask()
        original.tell(cands[:5], [_smooth_reward(c.trajectory) for c in cands[:5]])
    state = original.state_dict()  # a snapshot: the original runs on before it is loaded
    original.save(tmp_path / "g25.pt")
    mine = finish_and_run_5(original)  # generations 25 to 29 (26 to 30 with one pending)
    if via == "state_dict":
        restored = _small(CMAES, seed=99)  # another seed: everything must come from the state
        restored.load_state_dict(state)
    else:
        restored = CMAES.load(tmp_path / "g25.pt")
    theirs = finish_and_run_5(restored)
    for x, y in zip(mine, theirs, strict=True):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(original._es.C, restored._es.C)
    assert original.sigma == restored.sigma and original._es.countiter == restored._es.countiter


def test_cmaes_restores_pycmas_object_graph() -> None:
    opt = _small(CMAES, seed=2)
    _run(opt, 6)
    es = _small(CMAES, seed=3)
    es.load_state_dict(opt.state_dict())
    a, b = opt._es, es._es
    assert b is not a and b.sp0 is b.sp and b.logger.es is b  # shared references stay shared
    assert b.C is b.sm.C and np.shares_memory(b.dC, b.C)  # views stay views (dC = diag(C))
    assert b.sm.B.flags.f_contiguous == a.sm.B.flags.f_contiguous
    assert type(b.opts) is type(a.opts) and type(b.sp.weights) is type(a.sp.weights)
    assert list(b.boundary_handler._bounds_dict) == list(a.boundary_handler._bounds_dict)
    assert b.sigma_vec.scaling.shape == a.sigma_vec.scaling.shape  # 0-d arrays stay 0-d
    assert b.opts["randn"] == np.random.randn  # callables: the fresh strategy's
    assert b.countiter == a.countiter and type(b.sigma) is type(a.sigma)


def _state_bytes(state: dict) -> tuple[int, int]:
    """(bytes of the arrays, characters of the JSON document) of a state as a checkpoint."""
    document, arrays = checkpoint.encode(state)
    return sum(a.nbytes for a in arrays), len(document)


def test_cmaes_state_size_does_not_grow_with_the_run() -> None:
    opt = _small(CMAES, seed=4)
    _run(opt, 10)
    arrays_10, doc_10 = _state_bytes(opt.state_dict())
    _run(opt, 50)
    arrays_60, doc_60 = _state_bytes(opt.state_dict())
    print(f"\nCMAES state: {arrays_10} + {doc_10} bytes after 10, {arrays_60} + {doc_60} after 60")
    assert arrays_60 == pytest.approx(arrays_10, rel=0.05)
    # pycma's one long history: best and median fitness every 5th iteration (it caps it itself).
    assert doc_60 == pytest.approx(doc_10, rel=0.1)
    assert len(opt._es.fit.histbest) == len(opt._es.fit.histmedian) == 60 // 5


class _Trap:
    """Counts every instance ever made: ``__del__`` runs even for ``object.__new__`` ones."""

    made = 0

    def __new__(cls) -> _Trap:
        _Trap.made += 1
        return super().__new__(cls)

    def __del__(self) -> None:
        _Trap.made += 1


@pytest.mark.parametrize(
    "name",
    [
        f"{_Trap.__module__}:{_Trap.__qualname__}",
        "builtins:object",
        "collections:OrderedDict",
        "cmafake:Thing",
        "cma.evolution_strategy:np.random.RandomState",  # not defined in cma, only imported there
        "cma.evolution_strategy:os.system",
        "cma.evolution_strategy:CMAEvolutionStrategy.__class__",
        "cma.no_such_module:Thing",
        "cma.evolution_strategy:CMAEvolutionStrategy;import os",
    ],
)
@pytest.mark.parametrize("where", ["root", "nested"])
def test_cmaes_state_naming_a_class_outside_cma_is_refused(name: str, where: str, tmp_path) -> None:
    opt = _run(_small(CMAES, seed=1), 2)
    state = copy.deepcopy(opt.state_dict())
    node = state["algo"]["es"]
    (node if where == "root" else node["attrs"]["sm"])["class"] = name
    with pytest.raises(CheckpointError, match="only classes of the cma package"):
        _small(CMAES).load_state_dict(state)
    checkpoint.save(state, tmp_path / "edited.pt")  # a consistent checksum: only the class fails
    with pytest.raises(CheckpointError, match="only classes of the cma package"):
        CMAES.load(tmp_path / "edited.pt")
    gc.collect()
    assert _Trap.made == 0


def test_cmaes_state_that_cannot_be_represented_raises_clearly(tmp_path) -> None:
    opt = _run(_small(CMAES, seed=1), 2)
    opt._es.lock = threading.Lock()  # not pycma's, not plain data
    with pytest.raises(TypeError, match=r"es\.lock.*cannot save"):
        opt.state_dict()
    del opt._es.lock
    opt._es.opts["is_feasible"] = lambda x, f: True  # a callable no fresh strategy has
    opt.save(tmp_path / "lambda.pt")
    with pytest.raises(CheckpointError, match=r"is_feasible.*callable"):
        CMAES.load(tmp_path / "lambda.pt")


def _first_node(node, kind: str):
    """The first node of type ``kind`` in an encoded pycma state, depth first."""
    children = node.values() if isinstance(node, dict) else node if isinstance(node, list) else ()
    if isinstance(node, dict) and node.get("t") == kind:
        return node
    return next((n for c in children if (n := _first_node(c, kind)) is not None), None)


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda es: _first_node(es, "view").update(offset=10**6), "strides"),  # past its base
        (lambda es: es["attrs"].update(mean={"t": "ref", "id": 10**6}), "unknown object"),
        (lambda es: es["attrs"].update(mean={"t": "scalar", "dtype": "object", "v": 1}), "dtype"),
        (lambda es: es["attrs"].update(mean={"t": "array", "v": [1.0]}), "malformed"),
        (lambda es: es["attrs"].update(mean={"t": "pickle"}), "unknown"),
    ],
)
def test_cmaes_malformed_state_is_refused(edit, match: str) -> None:
    state = copy.deepcopy(_run(_small(CMAES, seed=1), 3).state_dict())
    edit(state["algo"]["es"])
    with pytest.raises(CheckpointError, match=match):
        _small(CMAES).load_state_dict(state)


def test_cmaes_state_of_another_pycma_version_is_refused() -> None:
    state = _run(_small(CMAES), 1).state_dict()
    state["algo"]["cma_version"] = "0.0.1"
    with pytest.raises(CheckpointError, match="pycma"):
        _small(CMAES).load_state_dict(state)


# ---------------------------------------------------------------- every algorithm
@pytest.mark.parametrize("cls", ALGORITHMS)
def test_improves_on_a_smooth_objective(cls) -> None:
    opt = cls(np.zeros((30, 2)), seed=0, n_basis=4)  # each algorithm's default population
    start = _smooth_reward(opt.initial_trajectories[0])
    _run(opt, 15)
    assert opt.result.best_reward > 0.15 * start  # within ~40 % of the optimum's distance
    assert _smooth_reward(opt.mean_trajectory) > 0.15 * start
    assert opt.result.evaluations == 15 * opt.config.population_size


@pytest.mark.parametrize("cls", ALGORITHMS)
def test_bottle_passing_improves_within_400_rollouts(cls) -> None:
    env = gym.make("rcnmp/BottlePassing2D-v0")
    opt = cls.from_env(env, seed=0)
    straight = rcnmp_opt.rollout(env, opt.initial_trajectories[0], seed=0).reward
    scorer = env.unwrapped
    while opt.evaluations < 400:
        cands = opt.ask()
        rewards, _ = scorer.score(np.stack([c.trajectory for c in cands]))
        opt.tell(cands, rewards)
    assert opt.result.best_reward > straight + 1.0


@pytest.mark.parametrize(
    ("cls", "bad", "match"),
    [
        (REPS, {"epsilon": 0.0}, "epsilon"),
        (REPS, {"n_basis": 1}, "n_basis"),
        (REPS, {"sigma0": -0.1}, "sigma0"),
        (REPS, {"min_std": 1.0}, "min_std"),
        (REPS, {"reuse_generations": 0}, "reuse_generations"),
        (DREPS, {"bad_fraction": 0.0}, "bad_fraction"),
        (DREPS, {"n_bad_clusters": 0}, "n_bad_clusters"),
        (DREPS, {"repulsion_bound": -1.0}, "repulsion_bound"),
        (DREPS, {"attractor": 1}, "attractor"),
        (CMAES, {"population_size": 3}, "population_size"),
        (CMAES, {"sigma0": 0.0}, "sigma0"),
    ],
)
def test_config_validation(cls, bad, match) -> None:
    with pytest.raises(ValueError, match=match):
        cls(np.zeros((10, 2)), **bad)


def test_sample_reuse_pools_generations() -> None:
    opt = _run(_small(REPS, reuse_generations=3), 4)
    assert len(opt._history) == 3
    assert opt.last_update["kl"] == pytest.approx(0.5, rel=0.02)


@pytest.mark.parametrize("module", [_gaussian, reps, dreps, cmaes])
def test_docstring_examples(module) -> None:
    assert doctest.testmod(module).failed == 0


@pytest.mark.parametrize("population", [4, 5, 6])
def test_cmaes_with_a_small_population_checkpoints_exactly(population: int) -> None:
    # pycma keeps a range object for small populations (selective mirrors)
    opt = CMAES(np.zeros((20, 2)), seed=0, n_basis=3, population_size=population)
    for _ in range(3):
        cands = opt.ask()
        opt.tell(cands, [float(i) for i in range(len(cands))])
    clone = CMAES(np.zeros((20, 2)), seed=0, n_basis=3, population_size=population)
    clone.load_state_dict(opt.state_dict())
    for a, b in zip(opt.ask(), clone.ask(), strict=True):
        np.testing.assert_array_equal(a.trajectory, b.trajectory)
