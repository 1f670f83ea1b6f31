"""The runner: files and their schema, parallel evaluation, failures, resume, callbacks."""

from __future__ import annotations

import json
import os
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import rcnmp_opt
from rcnmp_opt.algorithms import (
    UnknownAlgorithmError,
    UnknownSettingError,
    make_optimizer,
    parse_setting,
    parse_settings,
)
from rcnmp_opt.baselines.cmaes import CMAES
from rcnmp_opt.core import checkpoint
from rcnmp_opt.core.optimizer import Proposal
from rcnmp_opt.envs.bottle2d import BottlePassing2DEnv
from rcnmp_opt.rcnmp.diagnostics import conditional_fidelity
from rcnmp_opt.running.rundir import RUN_FORMAT, read_history
from rcnmp_opt.running.runner import (
    HISTORY_FIELDS,
    WorkerCrashError,
    candidate_seed,
    optimize,
)

ENV = "rcnmp/BottlePassing2D-v0"
TINY_RCNMP = dict(
    population_size=20,
    encoder_layers=(16,),
    decoder_layers=(16,),
    train_steps_first=20,
    train_steps=20,
)


def _strip(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in r.items() if k not in ("wall_time", "optimizer_time")} for r in rows]


def _history(folder: Path) -> list[dict[str, Any]]:
    rows, torn = read_history(folder / "history.jsonl")
    assert torn is None
    return rows


# ------------------------------------------------------------------------------ test helpers


class CrashEnv(BottlePassing2DEnv):
    """Kills its process when asked to execute a constant trajectory (a simulator crash)."""

    def _execute(self, trajectory: np.ndarray) -> tuple[float, dict[str, Any]]:
        if np.all(trajectory == trajectory[0]):
            os._exit(3)
        return super()._execute(trajectory)


if "rcnmp_test/Crash-v0" not in gym.registry:
    gym.register("rcnmp_test/Crash-v0", entry_point=f"{__name__}:CrashEnv")
# Workers import this module by name to find the id (tests/ is on their sys.path).
CRASH_ENV = f"{__name__}:rcnmp_test/Crash-v0"


class Sabotaged(CMAES):
    """CMA-ES whose candidate ``bad_id`` carries ``bad_value`` everywhere (NaN: step raises)."""

    bad_id = 3
    bad_value = float("nan")

    def _propose(self, n: int) -> list[Proposal]:
        # A proposal of the optimizer itself: tell refuses a candidate whose trajectory was
        # replaced after ask.
        props = super()._propose(n)
        out = []
        for i, p in enumerate(props):
            if self._next_id + i == self.bad_id:
                p = Proposal(
                    np.full_like(np.asarray(p.trajectory), self.bad_value), p.origin, p.params
                )
            out.append(p)
        return out


# ------------------------------------------------------------------------------ files


def test_run_folder_has_the_documented_files(tmp_path: Path) -> None:
    out = tmp_path / "run"
    res = optimize(ENV, "cmaes", budget=50, seed=0, out=out)
    assert res.evaluations == 50 and res.generations == 3  # 20 + 20 + 10: the last one is cut
    assert res.stop == {"budget": 50}

    rows = _history(out)
    assert [list(r) for r in rows] == [list(HISTORY_FIELDS)] * 3
    assert [r["evaluations"] for r in rows] == [20, 40, 50]
    assert [r["generation"] for r in rows] == [0, 1, 2]
    best = [r["best_reward"] for r in rows]
    assert best == sorted(best) and best[-1] == pytest.approx(res.best_reward)
    assert all(0.0 <= r["success_rate"] <= 1.0 and r["failed"] == 0 for r in rows)

    config = json.loads((out / "config.json").read_text())
    assert config["algorithm"] == "cmaes" and config["seed"] == 0 and config["budget"] == 50
    assert config["env"] == {"id": ENV, "kwargs": {}}
    assert config["settings"]["sigma0"] == 0.1 and "population_size" in config["settings"]
    assert config["package_version"] == checkpoint.package_version()

    best_traj = np.load(out / "best.npy")
    assert best_traj.shape == (200, 2) and np.array_equal(best_traj, res.best_trajectory)
    with np.load(out / "population.npz") as pop:
        assert pop["trajectories"].shape == (10, 200, 2)
        assert pop["executed"].shape == (10, 200, 2) and np.isfinite(pop["executed"]).all()
        assert pop["rewards"].shape == (10,) and int(pop["generation"]) == 2
        assert pop["info_crossed"].dtype == bool and pop["info_length"].shape == (10,)
    state = checkpoint.load(out / "checkpoint.pt")
    assert state["format"] == RUN_FORMAT and state["runner"]["evaluations"] == 50


def test_an_existing_run_folder_is_not_overwritten(tmp_path: Path) -> None:
    optimize(ENV, "cmaes", budget=20, seed=0, out=tmp_path)
    with pytest.raises(FileExistsError, match="resume"):
        optimize(ENV, "cmaes", budget=20, seed=0, out=tmp_path)


def test_env_kwargs_and_env_objects() -> None:
    res = optimize("rcnmp/ViaPoints-v0", "cmaes", budget=20, seed=1, env_kwargs={"n_points": 2})
    env = gym.make("rcnmp/ViaPoints-v0", n_points=2)
    res2 = optimize(env, CMAES.from_env(env, seed=1), budget=20)  # seed: the optimizer's
    assert _strip(res.history) == _strip(res2.history)
    with pytest.raises(ValueError, match="env_kwargs"):
        optimize(env, "cmaes", budget=20, env_kwargs={"n_points": 2})


# ------------------------------------------------------------------------------ parallel


def test_workers_and_executors_do_not_change_results(tmp_path: Path) -> None:
    one = optimize(ENV, "cmaes", budget=40, seed=2, out=tmp_path / "w1")
    two = optimize(ENV, "cmaes", budget=40, seed=2, out=tmp_path / "w2", workers=2)
    with ThreadPoolExecutor(2) as pool:
        threads = optimize(ENV, "cmaes", budget=40, seed=2, executor=pool)
    assert _strip(_history(tmp_path / "w1")) == _strip(_history(tmp_path / "w2"))
    assert _strip(one.history) == _strip(threads.history)
    assert np.array_equal(two.best_trajectory, one.best_trajectory)
    for key in ("executed", "rewards"):
        with (
            np.load(tmp_path / "w1/population.npz") as a,
            np.load(tmp_path / "w2/population.npz") as b,
        ):
            assert np.array_equal(a[key], b[key])


@pytest.mark.parametrize("workers", [1, 2])
def test_a_rollout_that_raises_is_told_failed_and_reported(workers: int) -> None:
    env = gym.make(ENV)
    events = []
    res = optimize(
        env, Sabotaged.from_env(env, seed=0), budget=40, workers=workers, callbacks=[events.append]
    )
    assert res.evaluations == 40
    assert [(f.generation, f.candidate_id) for f in res.failures] == [(0, 3)]
    assert "ValueError" in res.failures[0].error and "NaN" in res.failures[0].error
    row = res.history[0]
    assert row["failed"] == 1 and row["failed_ids"] == [3]
    assert events[0].failed.tolist() == [i == 3 for i in range(20)]
    assert np.isnan(events[0].rewards[3]) and "error" in events[0].infos[3]
    assert np.isfinite(res.best_reward)


class Labelled(Sabotaged):
    """:class:`Sabotaged` whose every candidate carries its own origin, ``c<id>``."""

    def _propose(self, n: int) -> list[Proposal]:
        first = self._next_id
        return [
            Proposal(p.trajectory, f"c{first + i}", p.params)
            for i, p in enumerate(super()._propose(n))
        ]


def test_history_names_the_origin_of_each_generations_best_that_did_not_fail() -> None:
    env = gym.make(ENV)
    opt = Labelled.from_env(env, seed=0)
    opt.bad_id = 3
    events = []
    res = optimize(env, opt, budget=40, callbacks=[events.append])
    for row, event in zip(res.history, events, strict=True):
        rewards = np.where(event.failed, -np.inf, event.rewards)  # a failed one's reward is NaN
        assert row["best_origin"] == event.candidates[int(np.argmax(rewards))].origin
    assert events[0].failed[3] and res.history[0]["best_origin"] != "c3"
    assert len({r["best_origin"] for r in res.history}) == 2  # each generation's own


def test_origin_gains_credit_each_raise_of_the_best_to_its_origin_per_half(
    tmp_path: Path,
) -> None:
    from rcnmp_opt.running.results import origin_gains, write_summary_md
    from rcnmp_opt.running.rundir import RunData

    def run(algo: str, rows: list[tuple[int, float | None, str | None]]) -> RunData:
        history = [{"evaluations": e, "best_reward": b, "best_origin": o} for e, b, o in rows]
        return RunData(tmp_path, {"algorithm": algo, "env": {"id": ENV}}, history, None, None)

    a = run("rcnmp", [(10, -5.0, "s"), (20, -4.0, "x"), (30, -4.0, "s"), (40, -1.0, "b")])
    b = run("rcnmp", [(10, None, None), (20, -3.0, "s"), (30, -2.0, "s"), (40, -2.0, "x")])
    one = run("cmaes", [(10, -5.0, "cma"), (20, -1.0, "cma")])
    old = [{"evaluations": 10, "best_reward": -9.0}, {"evaluations": 20, "best_reward": -1.0}]
    before = RunData(tmp_path, a.config, old, None, None)  # logged before the column
    got = {(g.algorithm, g.origin): g for g in origin_gains([a, b, one, before])}
    assert set(got) == {("rcnmp", "b"), ("rcnmp", "s"), ("rcnmp", "x")}  # one origin: nothing
    # first halves: x raised a by 1; b's first best (-3) had none before it, so no raise
    assert got["rcnmp", "x"].new_bests == (1, 0) and got["rcnmp", "x"].gain_share[0] == 1.0
    # second halves: b by 3 in a, s by 1 in b
    assert got["rcnmp", "b"].gain_share == (0.0, 0.75) and got["rcnmp", "s"].new_bests == (0, 1)
    assert got["rcnmp", "s"].gain_share == (0.0, 0.25)
    assert [g.origin for g in origin_gains([a, b])] == ["x", "b", "s"]  # by summed share

    write_summary_md([], tmp_path / "summary.md", origin_gains([a, b]))
    assert (
        "| rcnmp/BottlePassing2D-v0 | rcnmp | b | 0 / 1 | 0.00 / 0.75 |"
        in (tmp_path / "summary.md").read_text()
    )


def test_a_worker_that_dies_is_reported_with_its_candidate() -> None:
    env = gym.make(CRASH_ENV)
    opt = Sabotaged.from_env(env, seed=0)
    opt.bad_id, opt.bad_value = 5, 0.5  # a constant trajectory kills CrashEnv's process
    res = optimize(env, opt, budget=40, workers=2)
    assert res.evaluations == 40
    assert [f.candidate_id for f in res.failures] == [5]
    assert "died" in res.failures[0].error and "candidate 5" in res.failures[0].error
    assert res.history[0]["failed_ids"] == [5] and res.history[1]["failed"] == 0

    opt = Sabotaged.from_env(env, seed=0)
    opt.bad_id, opt.bad_value = 5, 0.5
    with ProcessPoolExecutor(2) as pool, pytest.raises(WorkerCrashError) as info:
        optimize(env, opt, budget=40, executor=pool)
    assert 5 in info.value.candidate_ids and "5" in str(info.value)


# ------------------------------------------------------------------------------ resume


@pytest.mark.parametrize(
    ("algo", "settings"), [("rcnmp", TINY_RCNMP), ("cmaes", {"population_size": 10})]
)
def test_resume_gives_the_uninterrupted_run(tmp_path: Path, algo: str, settings: dict) -> None:
    full, cut = tmp_path / "full", tmp_path / "cut"
    optimize(ENV, algo, budget=80, seed=3, out=full, settings=settings)
    # Interrupted after generation 1 was checkpointed; generation 2's row was appended whole
    # before the kill, and a torn line after it.
    optimize(
        ENV,
        algo,
        budget=80,
        seed=3,
        out=cut,
        settings=settings,
        callbacks=[lambda e: e.row["generation"] < 1],
    )
    rows_full = _history(full)
    with open(cut / "history.jsonl", "ab") as f:
        f.write((json.dumps(rows_full[2]) + "\n").encode() + b'{"generation": 3, "evalua')
    res = optimize(ENV, algo, budget=80, out=cut, settings=settings, resume=True)
    assert res.resumed and any("torn" in n for n in res.notes)
    assert any("after the checkpoint" in n for n in res.notes)
    assert _strip(_history(cut)) == _strip(rows_full)
    assert np.array_equal(np.load(cut / "best.npy"), np.load(full / "best.npy"))
    with np.load(cut / "population.npz") as a, np.load(full / "population.npz") as b:
        assert np.array_equal(a["trajectories"], b["trajectories"])


def test_resume_refuses_another_run(tmp_path: Path) -> None:
    optimize(ENV, "cmaes", budget=20, seed=0, out=tmp_path, settings={"sigma0": 0.2})
    with pytest.raises(ValueError, match="seed"):
        optimize(ENV, "cmaes", budget=40, seed=1, out=tmp_path, resume=True)
    with pytest.raises(ValueError, match="algorithm"):
        optimize(ENV, "reps", budget=40, seed=0, out=tmp_path, resume=True)
    with pytest.raises(ValueError, match=r"'sigma0' is 0\.2 there, 0\.3 here"):
        optimize(ENV, "cmaes", budget=40, out=tmp_path, resume=True, settings={"sigma0": 0.3})
    # Without seed and settings: the run's own; a larger budget extends it.
    res = optimize(ENV, "cmaes", budget=40, out=tmp_path, resume=True)
    assert res.evaluations == 40 and res.seed == 0
    assert json.loads((tmp_path / "config.json").read_text())["settings"]["sigma0"] == 0.2


# ------------------------------------------------------------------------------ callbacks


def test_callbacks_see_every_generation_and_can_stop() -> None:
    class Recorder:
        def __init__(self) -> None:
            self.calls: list[str] = []

        def on_start(self, run: Any) -> None:
            self.calls.append(f"start {run.budget}")

        def on_generation(self, event: Any) -> bool:
            self.calls.append(f"gen {event.row['generation']} {len(event.candidates)}")
            assert event.rewards.shape == (len(event.candidates),) == (len(event.infos),)
            return event.row["generation"] < 1

        def on_end(self, result: Any) -> None:
            self.calls.append(f"end {result.evaluations}")

    rec = Recorder()
    res = optimize(ENV, "cmaes", budget=100, seed=0, callbacks=[rec])
    assert rec.calls == ["start 100", "gen 0 20", "gen 1 20", "end 40"]
    assert res.stop == {"callback": True}


def test_candidate_reset_seeds() -> None:
    assert candidate_seed(0, 5) == candidate_seed(0, 5) != candidate_seed(0, 6)
    a = optimize("rcnmp/ViaPoints-v0", "cmaes", budget=20, seed=0, reset_seed="candidate")
    b = optimize("rcnmp/ViaPoints-v0", "cmaes", budget=20, seed=0, reset_seed="candidate")
    assert _strip(a.history) == _strip(b.history)


# ------------------------------------------------------------------------------ algorithms


def test_algorithm_registry_and_settings() -> None:
    env = gym.make(ENV)
    opt = make_optimizer("reps", env, seed=0, settings={"n_basis": 5})
    assert opt.algorithm == "reps" and opt.config.n_basis == 5
    with pytest.raises(UnknownAlgorithmError, match=r"'nope'.*rcnmp, reps"):
        make_optimizer("nope", env)
    with pytest.raises(UnknownSettingError, match=r"'sigma'.*valid settings:.*sigma0"):
        make_optimizer("cmaes", env, settings={"sigma": 0.2})
    assert parse_setting("encoder_layers=[32, [1, 2]]") == ("encoder_layers", (32, (1, 2)))
    assert parse_settings(["a=1", "b=true", "c=x y", "d=null"]) == {
        "a": 1,
        "b": True,
        "c": "x y",
        "d": None,
    }
    with pytest.raises(ValueError, match="key=value"):
        parse_setting("novalue")
    with pytest.raises(ValueError, match="twice"):
        parse_settings(["a=1", "a=2"])


# ------------------------------------------------------------------------------ fidelity log
def test_rcnmp_runs_log_the_conditional_fidelity_and_plot_draws_it(tmp_path: Path) -> None:
    from matplotlib.image import imread

    from rcnmp_opt.running.plotting import plot_dir

    out = tmp_path / "rcnmp"
    opt = rcnmp_opt.RCNMPOptimizer.from_env(gym.make(ENV), seed=0, **TINY_RCNMP)
    res = optimize(ENV, opt, budget=60, seed=0, out=out)
    rows = _history(out)
    assert len(rows) == res.generations >= 2
    for row in rows:
        assert [f["quantile"] for f in row["fidelity"]] == [0.25, 0.5, 0.75, 1.0]
        assert all(f["distance"] >= 0 and f["spread"] >= 0 for f in row["fidelity"])
    # the logged figure is the diagnostic of the optimizer as it stands after that tell
    again = conditional_fidelity(opt)
    assert [f["distance"] for f in again] == [f["distance"] for f in rows[-1]["fidelity"]]
    cma = tmp_path / "cmaes"
    optimize(ENV, "cmaes", budget=40, seed=0, out=cma)
    assert all(row["fidelity"] is None for row in _history(cma))

    # the step-size column: each algorithm's own step size for the next generation
    assert rows[-1]["step_size"] == pytest.approx(opt.current_step_size())
    assert all(0 < row["step_size"] <= opt.config.mutation.sigma for row in rows)  # capped
    es = make_optimizer("cmaes", gym.make(ENV), seed=0)
    optimize(ENV, es, budget=40, seed=0, out=tmp_path / "cma2")
    sigmas = [row["step_size"] for row in _history(tmp_path / "cma2")]
    assert sigmas[-1] == pytest.approx(es.sigma) and sigmas[0] != sigmas[-1]
    reps = make_optimizer("reps", gym.make(ENV), seed=0)
    optimize(ENV, reps, budget=40, seed=0, out=tmp_path / "reps")
    last = _history(tmp_path / "reps")[-1]["step_size"]
    assert last == pytest.approx(np.sqrt(np.trace(reps.cov) / len(reps.cov)))

    (tall,) = [p for p in plot_dir(out) if p.name == "learning_curve.png"]
    (short,) = [p for p in plot_dir(cma) if p.name == "learning_curve.png"]
    # rows of panels below the learning curve: the fidelity (RC-NMP only), the step size (both)
    assert imread(tall).shape[0] > 1.4 * imread(short).shape[0]
    from rcnmp_opt.running.results import step_size_curve
    from rcnmp_opt.running.rundir import load_run

    x, share = step_size_curve(load_run(cma, population=False))
    assert share[0] == 1.0 and share[-1] == pytest.approx(sigmas[-1] / sigmas[0])
    assert x.tolist() == [row["evaluations"] for row in _history(cma)]
