"""Scale figures: a whole UR10 command with 1 and 2 workers, parallel rollouts, RC-NMP's cost.

0. The whole command a user types, ``rcnmp-opt run --env rcnmp/BottlePassingUR10-v0 --algo
   cmaes --budget 400 --seed 0 --workers W`` (start-up, imports and worker start included),
   for ``--workers 1`` and ``--workers 2`` (and ``--backend ray --workers 2`` with the ray
   extra), run alternately ``--command-repeats`` times in one call, each on an idle machine
   (the leftovers of the one before, such as Ray's shutdown, waited for): each wall time, the
   medians and their ratio (target: 2 workers at least 1.5x faster), and a check that every
   history is identical (``wall_time`` aside).
1. ``rcnmp/BottlePassingUR10-v0``, 80 rollouts (2 generations of 40 CMA-ES candidates): the wall
   time in this process, with 1 and 2 process workers and with 2 Ray actors, each already
   started (steady state: the evaluation of 80 candidates, median of ``--repeats``), and the
   end-to-end time of ``optimize`` (pool or actors started inside it). Prints the 1-worker /
   2-worker ratio and Ray's overhead against the pool.
2. RC-NMP on ``rcnmp/BottlePassing2D-v0`` (default settings): per generation, the optimizer's
   time (``ask`` + ``tell``, training included) against the rollout time (the batched ``score``
   the runner uses in one process, and one ``reset`` + ``step`` per candidate), and their ratio.

    .venv/bin/python benchmarks/bench_scale.py [--command-repeats 5] [--repeats 3]
        [--generations 6] [--no-ray] [--only-command]

Every backend gives the same outcomes (checked here); only the time differs. On a shared
machine the parallel wall times depend on the load, printed first and last: measure on an idle
machine. The CPU seconds per rollout (this process + its workers, from ``/proc``) do not depend
on the load: ``2 x serial CPU / pool CPU`` is the speed-up two idle cores would give.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import os
import statistics
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np

import rcnmp_opt  # noqa: F401  (registers the environments)
from rcnmp_opt import RCNMPOptimizer
from rcnmp_opt.core.optimizer import Candidate
from rcnmp_opt.core.rollout import rollout
from rcnmp_opt.running.evaluation import (
    EnvSpec,
    Evaluator,
    Outcome,
    _worker_init,
    process_context,
)
from rcnmp_opt.running.runner import optimize

UR10 = "rcnmp/BottlePassingUR10-v0"
BOTTLE2D = "rcnmp/BottlePassing2D-v0"
CMAES_40 = {"population_size": 40}


def _load() -> str:
    try:
        one, five, _ = os.getloadavg()
    except OSError:
        return "load average unavailable"
    return f"load average {one:.2f} (1 min), {five:.2f} (5 min) on {os.cpu_count()} CPUs"


def _cpu_busy(window: float = 0.5) -> float:
    """The fraction of the machine's CPU time spent busy over ``window`` seconds (/proc/stat)."""

    def sample() -> tuple[int, int]:
        with open("/proc/stat") as f:
            fields = [int(x) for x in f.readline().split()[1:]]
        idle = fields[3] + fields[4]  # idle + iowait
        return sum(fields), idle

    total0, idle0 = sample()
    time.sleep(window)
    total1, idle1 = sample()
    return 1.0 - (idle1 - idle0) / max(total1 - total0, 1)


def _wait_idle(limit: float = 30.0, busy: float = 0.1) -> None:
    """Wait (at most ``limit`` s) until the machine is idle: a command's processes that outlive
    it (Ray's raylet and workers shut down after the driver exits) must not slow the next one."""
    if not os.path.exists("/proc/stat"):
        time.sleep(2.0)
        return
    deadline = time.monotonic() + limit
    while time.monotonic() < deadline and _cpu_busy() > busy:
        pass


def _generations(budget: int) -> list[list[Candidate]]:
    """The candidates CMA-ES (population 40) asks on the UR10 in a run of ``budget`` rollouts."""
    gens: list[list[Candidate]] = []
    optimize(
        UR10,
        "cmaes",
        budget=budget,
        seed=0,
        settings=CMAES_40,
        callbacks=[lambda e: gens.append(e.candidates)],
    )
    return gens


def _cpu_seconds(pids: list[int]) -> float:
    """User + system CPU seconds of this process and of ``pids`` (NaN without ``/proc``)."""
    total = time.process_time()
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()  # after "pid (comm)"
        except OSError:
            return math.nan
        total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime
    return total


class _Timing(NamedTuple):
    wall: float
    """median seconds to evaluate every generation"""
    cpu: float
    """median CPU seconds (this process + workers) per rollout"""
    rewards: list[float]


def _time_evaluator(
    evaluate: Callable[[list[Candidate], list[int]], list[Outcome]],
    gens: list[list[Candidate]],
    repeats: int,
    pids: list[int],
) -> _Timing:
    """Time ``repeats`` evaluations of every generation; the rewards are the same each time."""
    n = sum(len(g) for g in gens)
    walls, cpus, rewards = [], [], []
    for _ in range(repeats):
        cpu0, start = _cpu_seconds(pids), time.perf_counter()
        outs = [o for g in gens for o in evaluate(g, [0] * len(g))]
        walls.append(time.perf_counter() - start)
        cpus.append((_cpu_seconds(pids) - cpu0) / n)
        rewards = [o.reward for o in outs]
    return _Timing(statistics.median(walls), statistics.median(cpus), rewards)


def bench_ur10(budget: int, repeats: int, use_ray: bool) -> None:
    gens = _generations(budget)
    n = sum(len(g) for g in gens)
    env = gym.make(UR10)
    spec = EnvSpec("bench-ur10", UR10, {})
    results: dict[str, _Timing] = {}

    serial = Evaluator(env, None, None, 1)  # workers=1: the runner's default, no pool
    serial(gens[0][:2], [0, 0])  # warm
    results["workers=1 (in process)"] = _time_evaluator(serial, gens, repeats, [])
    for workers in (1, 2):
        # A pool built as the runner builds its own (one start method, env built once per worker).
        executor = ProcessPoolExecutor(
            workers, mp_context=process_context(), initializer=_worker_init, initargs=(spec,)
        )
        try:
            pool = Evaluator(env, spec, executor, 1)
            pool(gens[0][: 2 * workers], [0] * (2 * workers))  # start the workers
            pids = list(executor._processes)  # private, but the only way to the worker pids
            name = f"pool of {workers} process(es)"
            results[name] = _time_evaluator(pool, gens, repeats, pids)
        finally:
            executor.shutdown()
    ray: Any = None
    if use_ray:
        import ray

        from rcnmp_opt.running.ray_backend import RayEvaluator

        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
        ev = RayEvaluator(num_actors=2)
        remote = Evaluator(env, spec, None, 1, ev, owns_backend=True)
        try:
            start = time.perf_counter()
            remote(gens[0][:4], [0] * 4)
            actor_start = time.perf_counter() - start
            pids = ray.get([a.__ray_call__.remote(lambda _: os.getpid()) for a in ev._actors])
            results["2 Ray actors"] = _time_evaluator(remote, gens, repeats, pids)
        finally:
            remote.close()

    ref = results["workers=1 (in process)"].rewards
    for name, timing in results.items():
        assert timing.rewards == ref, f"{name}: outcomes differ from the serial evaluation"
    print(f"\n[1] {UR10}: {n} rollouts ({len(gens)} generations of CMA-ES, population 40)")
    print(f"    steady state (workers started), median of {repeats}:")
    for name, t in results.items():
        print(
            f"      {name:<22} {t.wall:7.3f} s   {n / t.wall:6.1f} rollouts/s   "
            f"{t.cpu * 1e3:6.2f} ms CPU per rollout (this process + workers)"
        )
    t_here = results["workers=1 (in process)"].wall
    t1 = results["pool of 1 process(es)"].wall
    t2 = results["pool of 2 process(es)"].wall
    print(f"    speed-up pool of 2 vs workers=1 (in process): {t_here / t2:.2f}x  (target >= 1.6x)")
    print(f"    speed-up pool of 2 vs pool of 1:              {t1 / t2:.2f}x")
    cpu_here = results["workers=1 (in process)"].cpu
    cpu2 = results["pool of 2 process(es)"].cpu
    print(
        f"    on 2 idle cores, from CPU time (2 x {cpu_here * 1e3:.2f} / {cpu2 * 1e3:.2f} ms): "
        f"{2 * cpu_here / cpu2:.2f}x vs workers=1 (an upper bound: perfect balance)"
    )
    if use_ray:
        t_ray = results["2 Ray actors"].wall
        cpu_ray = results["2 Ray actors"].cpu
        print(
            f"    Ray (2 actors) vs pool of 2:                  {t_ray / t2:.2f}x the time "
            f"({100 * (t_ray / t2 - 1):+.0f} % overhead)"
        )
        print(
            f"    Ray CPU per rollout vs pool of 2:             {cpu_ray / cpu2:.2f}x "
            f"({1e3 * (cpu_ray - cpu2):+.2f} ms)"
        )
        print(f"    Ray actor start (2 actors, env built):        {actor_start:.2f} s")

    print("    end to end (optimize: pool / actors started inside the run):")
    ends: dict[str, float] = {}
    histories = []
    for name, kw in [
        ("workers=1 (in process)", {}),
        ("2 process workers", {"workers": 2}),
        *([("2 Ray actors", {"backend": "ray", "workers": 2})] if use_ray else []),
    ]:
        start = time.perf_counter()
        res = optimize(UR10, "cmaes", budget=budget, seed=0, settings=CMAES_40, **kw)
        ends[name] = time.perf_counter() - start
        histories.append(
            [
                {k: v for k, v in r.items() if k not in ("wall_time", "optimizer_time")}
                for r in res.history
            ]
        )
        print(f"      {name:<22} {ends[name]:7.3f} s")
    assert all(h == histories[0] for h in histories), "histories differ between backends"
    if use_ray:
        ray.shutdown()


def bench_command(repeats: int, use_ray: bool) -> None:
    """The whole ``rcnmp-opt run`` command, alternating the variants ``repeats`` times."""
    import json
    import shutil
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    base = [sys.executable, "-m", "rcnmp_opt.cli", "run", "--env", UR10, "--algo", "cmaes"]
    base += ["--budget", "400", "--seed", "0", "-q"]
    variants = {"--workers 1": ["--workers", "1"], "--workers 2": ["--workers", "2"]}
    if use_ray:
        variants["--backend ray --workers 2"] = ["--backend", "ray", "--workers", "2"]
    times: dict[str, list[float]] = {name: [] for name in variants}
    histories: dict[str, list[dict[str, Any]]] = {}
    scratch = Path(tempfile.mkdtemp(prefix="bench-scale-"))
    try:
        for k in range(repeats):
            for i, (name, extra) in enumerate(variants.items()):
                out = scratch / f"repeat{k}-variant{i}"  # a fresh folder for every command
                _wait_idle()
                start = time.perf_counter()
                subprocess.run([*base, *extra, "--out", str(out)], check=True)
                times[name].append(time.perf_counter() - start)
                rows = [json.loads(x) for x in (out / "history.jsonl").read_text().splitlines()]
                histories.setdefault(
                    name, [{**r, "wall_time": 0, "optimizer_time": 0} for r in rows]
                )
                assert histories[name] == [{**r, "wall_time": 0, "optimizer_time": 0} for r in rows]
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    same = all(h == histories["--workers 1"] for h in histories.values())
    print(f"\n[0] rcnmp-opt run --env {UR10} --algo cmaes --budget 400 --seed 0 (whole command)")
    print(f"    alternating, {repeats} times each:")
    for name, ts in times.items():
        print(f"      {name:<26} " + "  ".join(f"{t:5.2f}" for t in ts) + f"   median "
              f"{statistics.median(ts):5.2f} s")  # fmt: skip
    w1, w2 = statistics.median(times["--workers 1"]), statistics.median(times["--workers 2"])
    print(f"    --workers 2 vs --workers 1: {w1 / w2:.2f}x faster (target >= 1.5x)")
    fast1, fast2 = min(times["--workers 1"]), min(times["--workers 2"])
    print(  # the fastest of each: the least disturbed by other load on a shared machine
        f"    fastest of each: {fast1:.2f} s / {fast2:.2f} s = {fast1 / fast2:.2f}x"
    )
    if use_ray:
        ray_t = statistics.median(times["--backend ray --workers 2"])
        print(f"    Ray (2 actors) vs --workers 1: {w1 / ray_t:.2f}x")
    print(f"    histories identical across variants: {'yes' if same else 'NO'}")
    assert same, "histories differ between --workers 1, --workers 2 and Ray"


def bench_rcnmp(generations: int) -> None:
    env = gym.make(BOTTLE2D)
    opt = RCNMPOptimizer.from_env(env, seed=0)
    rows = []
    for _ in range(generations):
        t0 = time.perf_counter()
        cands = opt.ask()
        t1 = time.perf_counter()
        trajs = np.stack([c.trajectory for c in cands])
        env.reset(seed=0)
        rewards, _ = env.unwrapped.score(trajs)
        t2 = time.perf_counter()
        one_by_one = [rollout(env, t, seed=0).reward for t in trajs]
        t3 = time.perf_counter()
        assert np.allclose(one_by_one, rewards)
        opt.tell(cands, rewards.tolist())
        t4 = time.perf_counter()
        rows.append((opt.generation, (t1 - t0) + (t4 - t3), t2 - t1, t3 - t2))
    c = opt.config
    print(
        f"\n[2] RC-NMP on {BOTTLE2D}: population {c.population_size}, train_steps "
        f"{c.training.steps} (first {c.training.steps_first}), device {opt.device}"
    )
    print("    generation   ask+tell   batched score   ratio   one-by-one rollouts   ratio")
    for g, t_opt, t_batch, t_each in rows:
        print(
            f"    {g:>10} {t_opt:9.3f} s {t_batch * 1e3:11.2f} ms {t_opt / t_batch:7.0f}x "
            f"{t_each * 1e3:15.2f} ms {t_opt / t_each:7.0f}x"
        )
    later = rows[1:] or rows  # generation 1 trains from scratch (train_steps_first)
    med_opt = statistics.median(r[1] for r in later)
    med_batch = statistics.median(r[2] for r in later)
    med_each = statistics.median(r[3] for r in later)
    print(
        f"    median after the first: optimizer {med_opt:.3f} s per generation = "
        f"{med_opt / med_batch:.0f}x the batched rollouts, {med_opt / med_each:.0f}x one-by-one"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--budget", type=int, default=80, help="UR10 rollouts (default 80)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--generations", type=int, default=6)
    parser.add_argument("--no-ray", action="store_true", help="skip the Ray figures")
    parser.add_argument("--command-repeats", type=int, default=5, help="whole commands, each")
    parser.add_argument("--only-command", action="store_true", help="only [0]")
    args = parser.parse_args()
    use_ray = not args.no_ray and importlib.util.find_spec("ray") is not None
    print(f"machine: {_load()}")
    bench_command(args.command_repeats, use_ray)
    if not args.only_command:
        bench_ur10(args.budget, args.repeats, use_ray)
        bench_rcnmp(args.generations)
    print(f"\nmachine after: {_load()}")


if __name__ == "__main__":
    main()
