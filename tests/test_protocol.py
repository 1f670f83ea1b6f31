"""The benchmark protocol keeps its splits apart: no test instance is ever tuned on."""

from __future__ import annotations

import importlib
import json
import math
from pathlib import Path

import numpy as np
import pytest
import tomllib

ROOT = Path(__file__).resolve().parents[1]


def benchmark_script(name: str):  # type: ignore[no-untyped-def]
    """The module of ``benchmarks/<name>.py`` (the scripts import ``_common`` beside them)."""
    mp = pytest.MonkeyPatch()
    mp.syspath_prepend(str(ROOT / "benchmarks"))
    try:
        return importlib.import_module(name)
    finally:
        mp.undo()


@pytest.fixture(scope="module")
def protocol():  # type: ignore[no-untyped-def]
    return benchmark_script("protocol")


def test_tuning_runs_use_only_tuning_instances(protocol, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    for name, family in protocol.FAMILIES.items():
        assert family.tune and family.test
        assert not set(family.tune) & set(family.test), name
        plan, jobs = protocol.tuning_plan(name, list(protocol.SPACES), 2, tmp_path)
        assert {job.seed for _, job in jobs} <= set(family.tune), name
        assert all(job.env_kwargs == family.kwargs(job.seed) for _, job in jobs)
        for method, configs in plan.items():
            assert configs[0] == ({}, {})  # the defaults are always tried
            assert len(configs) == 3, method  # the same budget for every method


def test_relative_scales_follow_the_action_range(protocol) -> None:  # type: ignore[no-untyped-def]
    via = protocol.action_range("rcnmp/ViaPoints-v0", {"n_points": 2})
    arm = protocol.action_range("rcnmp/ArmViaPoints-v0", {})
    assert via == pytest.approx(3.0) and arm == pytest.approx(6.283185, rel=1e-5)
    assert protocol.resolve({"sigma0": ("rel", 0.1), "n_basis": 5}, arm) == {
        "sigma0": pytest.approx(0.628319),
        "n_basis": 5,
    }


def test_committed_tuned_settings_came_from_the_tuning_split(protocol) -> None:  # type: ignore[no-untyped-def]
    files = sorted((ROOT / "benchmarks/tuned").glob("*.toml"))
    for path in files:
        data = tomllib.loads(path.read_text())
        family = protocol.FAMILIES[path.stem]
        assert not set(data["tune"]) & set(data["test"]), path
        assert set(data["tune"]) <= set(family.tune) and set(data["test"]) <= set(family.test)
        for method, entry in data.items():
            if isinstance(entry, dict):
                assert entry["settings"] in [row["settings"] for row in entry["sweep"]], method


def test_tuning_some_methods_keeps_the_others_of_the_same_split(protocol, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    f = protocol.FAMILIES["bottle_passing"]
    path = tmp_path / "bottle_passing.toml"
    row = {"relative": {"sigma0": ("rel", 0.1)}, "settings": {"sigma0": 0.07}, "score": -0.2}
    cma = {"cmaes": {"settings": {"sigma0": 0.07}, "sweep": [row]}}
    protocol.write_tuned(path, "bottle_passing", f, cma, "cmd")
    bo = {"bo": {"settings": {}, "sweep": [{"relative": {}, "settings": {}, "score": -0.3}]}}
    kept = protocol.kept_methods(path, f, bo)
    assert list(kept) == ["cmaes"]
    protocol.write_tuned(path, "bottle_passing", f, {**kept, **bo}, "cmd")
    assert protocol.read_tuned(path) == {"cmaes": {"sigma0": 0.07}, "bo": {}}
    other = protocol.Family(f.env, f.budget, f.tune[:1], f.test, f.kwargs)  # another split
    assert protocol.kept_methods(path, other, bo) == {}


def _row(method: str, kind: str, mean: float, se: float, successes: int = 3) -> dict:  # type: ignore[type-arg]
    return {
        "family": "bottle_passing", "method": method, "settings": kind, "runs": 3,
        "successes": successes, "median_first_success": 20 if successes else None,
        "best_reward_mean": mean, "best_reward_se": se, "seconds_per_run": 8.0,
        "optimizer_share": 0.9, "optimizer_s_per_generation": 0.8,
    }  # fmt: skip


def test_headline_marks_the_best_and_calls_differences_within_the_noise_level(protocol) -> None:  # type: ignore[no-untyped-def]
    rows = [
        _row("rcnmp", "default", -0.30, 0.01),
        _row("rcnmp", "tuned", -0.20, 0.02),
        _row("cmaes", "default", -0.50, 0.05, successes=0),
        _row("cmaes", "tuned", -0.21, 0.01),
    ]
    tuned = protocol.headline({"bottle_passing": rows}, "tuned")
    assert tuned[0].startswith("| family (budget) | RC-NMP+ | CMA-ES |")
    assert tuned[2] == (
        "| bottle_passing (400) | **-0.2** ± 0.02 · 3/3 · 20 | -0.21 ± 0.01 · 3/3 · 20 | level |"
    )
    default = protocol.headline({"bottle_passing": rows}, "default")
    assert default[2].endswith("| -0.5 ± 0.05 · 0/3 · — | ahead |")
    promise = protocol.promise({"bottle_passing": rows})
    assert promise[2] == (
        "| bottle_passing | 3/3 / 3/3 | 20 / 20 | behind | ahead | 8.0 s, 90%, 0.80 s |"
    )


def test_the_promise_pairs_the_runs_instance_by_instance(protocol) -> None:  # type: ignore[no-untyped-def]
    rows = [
        _row("rcnmp", "default", -0.30, 0.01),
        _row("cmaes", "default", -0.50, 0.05),
        _row("cmaes", "tuned", -0.31, 0.10),
    ]

    def runs(key: str, best: list[float]) -> list[dict]:  # type: ignore[type-arg]
        return [{"key": key, "seed": s, "best_reward": b} for s, b in enumerate(best)]

    results = [  # RC-NMP+ a little ahead on every instance; the instances spread widely
        *runs("rcnmp|default", [-0.1, -0.3, -0.5]),
        *runs("cmaes|tuned", [-0.12, -0.31, -0.5 - 0.03]),
        *runs("cmaes|default", [-0.4, -0.5, -0.6]),
        {"key": "cmaes|default", "seed": 9, "best_reward": 0.0},  # no RC-NMP+ run: not paired
    ]
    p = protocol.paired(results, "rcnmp|default", "cmaes|tuned")
    assert p["n"] == 3 and p["won"] == 3
    assert p["mean"] == pytest.approx(0.02)
    assert p["se"] == pytest.approx(np.std([0.02, 0.01, 0.03], ddof=1) / 3**0.5)
    assert protocol.paired(results, "rcnmp|default", "bo|tuned") is None
    promise = protocol.promise({"bottle_passing": rows}, {"bottle_passing": results})
    assert promise[0].endswith("| paired, RC-NMP+ - CMA-ES defaults |")
    assert promise[2].startswith("| bottle_passing | 3/3 / 3/3 | 20 / 20 | level | ahead |")
    assert promise[2].endswith("| +0.02 ± 0.0058, 3/3 won | +0.2 ± 0.058, 3/3 won |")
    assert promise[1].count("|") == promise[0].count("|")


def test_the_tables_report_the_first_generations_passing_share(protocol) -> None:  # type: ignore[no-untyped-def]
    def run(kind: str, seed: int, share: float, first: int | None) -> dict:  # type: ignore[type-arg]
        return {"key": f"rcnmp|{kind}", "seed": seed, "best_reward": -0.2, "first_success": first,
                "seconds": 8.0, "optimizer_time": 4.0, "generations": 20,
                "first_generation_success": share}  # fmt: skip

    runs = [run("default", 0, 0.1, 3), run("default", 1, 0.0, 30), run("tuned", 0, 0.5, 1)]
    rows = protocol.table("bottle_passing", runs)
    assert [r["first_generation_success"] for r in rows] == [pytest.approx(0.05), 0.5]
    assert rows[0]["median_first_success"] == 16.5
    text = protocol.markdown({"bottle_passing": rows}, "protocol.py", 60.0, 60.0)
    default, tuned = text.splitlines()[-2:]
    assert default.startswith("| RC-NMP+ | default | 2/2 | 16.5 | 5.0% | -0.2 ± 0 |")
    assert tuned.startswith("| RC-NMP+ | tuned | 1/1 | 1 | 50.0% | -0.2 |")


def test_a_candidate_default_is_judged_on_the_tuning_split_only(tmp_path: Path) -> None:
    cand = benchmark_script("candidate_defaults")
    items = ["train_steps=100", "initial_noise=rel:0.1", "units=action_range"]
    relative = cand.parse_settings(items)
    assert relative == {"train_steps": 100, "initial_noise": ("rel", 0.1), "units": "action_range"}
    families = list(cand.FAMILIES)
    chosen, jobs = cand.plan(families, relative, tmp_path)
    for name in families:
        f = cand.FAMILIES[name]
        mine = [job for key, job in jobs if key.startswith(f"{name}|")]
        assert sorted(job.seed for job in mine) == sorted(2 * list(f.tune)), name
        assert {job.seed for job in mine}.isdisjoint(f.test)
    assert chosen["via_points"]["initial_noise"] == pytest.approx(0.3)  # 0.1 of the box [-1, 2]
    assert cand.verdict([1.0, 1.2], [0.0, 0.1]) == "ahead"
    assert cand.verdict([0.0, 0.1], [1.0, 1.2]) == "behind"
    assert cand.verdict([0.0, 1.0], [0.1, 1.1]) == "level"
    with pytest.raises(SystemExit, match="KEY=VALUE"):
        cand.parse_settings(["train_steps"])
    # The screening split: more instances, none of them a tuning or test instance.
    _, screen = cand.plan(families, relative, tmp_path, split="screen", instances=6)
    for name in families:
        f = cand.FAMILIES[name]
        seeds = [job.seed for key, job in screen if key.startswith(f"{name}|")]
        assert sorted(seeds) == sorted(2 * list(cand.SCREEN[:6])), name
        assert set(seeds).isdisjoint(set(f.tune) | set(f.test))
    with pytest.raises(SystemExit, match="--instances"):
        cand.split_seeds("via_points", "screen", 0)
    _, both = cand.plan(families, relative, tmp_path, split="both", instances=3)
    for name in families:
        f = cand.FAMILIES[name]
        seeds = [job.seed for key, job in both if key.startswith(f"{name}|")]
        assert sorted(seeds) == sorted(2 * [*f.tune, *cand.SCREEN[:3]]), name
        assert set(seeds).isdisjoint(f.test)
    # Paired: a small loss on every instance is behind, though the unpaired means are level.
    defaults, candidate = [1.0, 2.0, 3.0, 4.0], [0.9, 1.9, 2.95, 3.9]
    assert cand.verdict(candidate, defaults) == "level"
    assert cand.paired_verdict(candidate, defaults) == "behind"
    assert cand.paired_verdict(defaults, candidate) == "ahead"
    assert cand.paired_verdict([0.9, 2.1, 2.9, 4.1], defaults) == "level"
    assert cand.paired_verdict([5.0], [1.0]) == "level"  # one instance: no spread to judge by
    # Pooled over families: small losses each within its noise add up to a clear verdict.
    small_loss = [[-0.2, 0.1, -0.1, 0.0], [-0.3, 0.2, -0.1, -0.05, 0.05]] * 8
    assert all(cand.paired_verdict(d, [0.0] * len(d)) == "level" for d in small_loss)
    assert cand.pooled_z(small_loss) < -2
    assert cand.pooled_z([[-x for x in d] for d in small_loss]) == pytest.approx(
        -cand.pooled_z(small_loss))  # fmt: skip
    from scipy import stats

    t = np.mean(small_loss[0]) / (np.std(small_loss[0], ddof=1) / 2)  # one family: its t as a z
    assert cand.pooled_z(small_loss[:1]) == pytest.approx(stats.norm.ppf(stats.t.cdf(t, 3)))
    assert cand.pooled_z([[0.0, 0.0], [1.0]]) == 0.0  # identical runs; one instance left out
    assert cand.chance_of_some_behind([9]) == pytest.approx(stats.t.cdf(-1, 8))
    assert 0.75 < cand.chance_of_some_behind([9] * 6 + [3, 3]) < 0.85  # the screen's usual split
    # The user tasks: relative values resolved on their own action boxes, seeds off the splits.
    assert cand.user_tasks.action_range("arm") == pytest.approx(2 * math.pi)  # radians
    assert cand.user_tasks.action_range("reacher") == pytest.approx(2.0)  # N m
    assert cand.user_runs(relative, 0, 1) == []
    # A kept user run is matched by the whole config its settings resolve to, defaults included.
    resolved = cand._resolved_config("arm", {"mutation_sigma": 0.3})
    assert resolved["mutation"]["sigma"] == 0.3
    defaults = cand._resolved_config("arm", {})
    assert resolved["mutation"]["box_min"] == defaults["mutation"]["box_min"] is not None
    # A table's file carries the split once, whether or not the name already ends in it.
    assert cand.table_name("steps-150", "both") == "steps-150-both.md"
    assert cand.table_name("steps-150-both", "both") == "steps-150-both.md"
    assert cand.table_name("steps-150", "screen") == "steps-150-screen.md"
    assert cand.table_name("steps-150-both", "tune") == "steps-150-both.md"
    with pytest.raises(SystemExit, match="--user-tasks"):
        cand.user_runs(relative, -1, 1)


def test_user_task_runs_are_kept_and_reused_only_for_the_same_settings_and_code(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cand = benchmark_script("candidate_defaults")
    made: list[tuple[str, str, int, dict]] = []

    def fake_run(item: tuple[str, str, int, dict]) -> dict:
        made.append(item)
        task, kind, seed, settings = item
        best = -float(seed) - 10.0 * len(settings)
        return {"key": f"user:{task}|{kind}", "seed": seed, "best_reward": best, "seconds": 1.0}

    monkeypatch.setattr(cand, "_user_run", fake_run)
    defaults_now = {"mutation_sigma": 0.1}
    monkeypatch.setattr(cand, "_resolved_config", lambda task, s: {**defaults_now, **s})
    cache = tmp_path / "user_tasks"
    first = cand.user_runs({"refine_fraction": 0.25}, 2, 1, cache)
    assert len(made) == 8 and not any(r["reused"] for r in first)  # 2 tasks x 2 kinds x 2 seeds
    assert len(list(cache.glob("*.json"))) == 8
    # Another candidate: only its own runs are made; the defaults' come from the cache.
    made.clear()
    second = cand.user_runs({"refine_fraction": 0.5}, 2, 1, cache)
    assert [i[1] for i in made] == ["candidate"] * 4

    def defaults(rows: list[dict]) -> list[tuple]:
        return [(r["key"], r["seed"], r["best_reward"]) for r in rows if "default" in r["key"]]

    assert defaults(second) == defaults(first)
    assert [r["reused"] for r in second] == ["default" in r["key"] for r in second]
    # Other package code: made again, unless keep.
    made.clear()
    monkeypatch.setattr(cand, "code_version", lambda: "other")
    assert all(r["reused"] for r in cand.user_runs({"refine_fraction": 0.5}, 2, 1, cache, True))
    assert made == []
    cand.user_runs({"refine_fraction": 0.5}, 2, 1, cache)
    assert len(made) == 8
    # A default changed since: the kept runs of both kinds ran other settings, made even with keep.
    made.clear()
    defaults_now["mutation_sigma"] = 0.2
    again = cand.user_runs({"refine_fraction": 0.5}, 2, 1, cache, True)
    assert len(made) == 8 and not any(r["reused"] for r in again)
    made.clear()
    assert all(r["reused"] for r in cand.user_runs({"refine_fraction": 0.5}, 2, 1, cache, True))
    assert made == []
    # A cache file of other settings under the same name (a clash) is not taken for this run.
    item = ("arm", "default", 200, {})
    path = cand._user_cache_file(cache, item)
    path.write_text(json.dumps({"settings": {"x": 1}, "best_reward": 0.0, "seconds": 0.0,
                                "code_version": "other"}))  # fmt: skip
    assert cand._cached_user_run(cache, item, True) is None


def test_the_original_budget_variants_only_plan_runs_the_variants_and_their_reference() -> None:
    ob = benchmark_script("paper_original_budget")
    args = ["--variants", "random-first-no-crossover,lr-1e-4", "--variant-seeds", "0",
            "--variant-tasks", "3", "--variants-only"]  # fmt: skip
    p = ob.parse_args(args)
    ivc, ivb = ob._jobs(p, ["random-first-no-crossover", "lr-1e-4"])
    assert ivc == []  # no IV.C seeds asked for
    by_key: dict[str, list] = {}
    for key, job in ivb:
        by_key.setdefault(key, []).append(job)
    assert set(by_key) == {"original", "original+random-first-no-crossover", "original+lr-1e-4"}
    # the reference: the original-budget preset on the same two-point tasks, nothing else
    assert sorted((j.seed, j.env_kwargs["n_points"]) for j in by_key["original"]) == [
        (0, 2), (1, 2), (2, 2)]  # fmt: skip
    random_first = by_key["original+random-first-no-crossover"]
    assert sorted((j.seed, j.env_kwargs["n_points"]) for j in random_first) == [
        (k, n) for k in range(3) for n in (2, 3, 4, 5)]  # fmt: skip
    assert all(j.env_kwargs["initial"] == 10 for j in random_first)
    assert all(j.settings == {"crossover": False} for j in random_first)
    assert all(j.preset == "via_points_paper-original" for j in random_first)
    assert {j.env_kwargs["n_points"] for j in by_key["original+lr-1e-4"]} == {2}
    # without --variants-only the base runs are all there
    full = ob.parse_args(args[:-1])
    ivc, ivb = ob._jobs(full, ["random-first-no-crossover"])
    assert len(ivc) == 2 * 20 and {k for k, _ in ivb} >= set(ob.IVB)


def test_the_crossover_table_pairs_tasks_by_rollouts_and_by_generations(monkeypatch) -> None:
    ob = benchmark_script("paper_original_budget")
    p = ob.parse_args(["--variants", "random-first-no-crossover-10", "--variant-seeds", "0",
                       "--variant-tasks", "2", "--variants-only"])  # fmt: skip
    _, ivb = ob._jobs(p, ["random-first-no-crossover-10"])
    half = [job for key, job in ivb if key == "original+random-first-no-crossover-10"]
    assert {j.budget for j in half} == {150}  # 15 generations of 10, as many as with crossover
    assert all(j.settings == {"crossover": False, "population_size": 10} for j in half)
    assert ob._population("original+random-first-no-crossover-10") == 10
    assert ob._population("original+random-first") == ob._population("original") == 20
    # Both error curves fall by half a generation: level after the same rollouts, crossover
    # lower after the same generations (it has tried twice as many candidates by then).
    curves = {}
    rows = []
    for key, budget in (
        ("original+random-first", 300),
        ("original+random-first-no-crossover-10", 150),
    ):
        for k in range(3):
            out = f"{key}/{k}"
            x = np.arange(1, budget + 1)
            curves[out] = (x, -2.0 * (1.0 + k) / x)  # two points: error (1 + k) / rollouts
            rows.append({"key": key, "seed": k, "env_kwargs": {"n_points": 2}, "out": out,
                         "evaluations": budget})  # fmt: skip
    monkeypatch.setattr(ob, "load_run", lambda out, population: out)
    monkeypatch.setattr(ob, "best_curve", lambda run: curves[run])
    lines = ob.crossover_lines(rows)
    by_count = {line.split(" | ")[2]: line for line in lines if line.startswith("| random")}
    assert "+0.0000 ± 0.0000 | 0/3" in by_count["40 rollouts"]
    assert "300 rollouts" not in by_count  # beyond the variant's budget
    assert "| 0/3 |" not in by_count["2 generations"] and "| 3/3 |" in by_count["2 generations"]
    assert "15 generations" in by_count


def test_refinement_traces_read_the_second_half_of_a_run(tmp_path: Path) -> None:
    rt = benchmark_script("refinement_traces")
    rows = [
        {"evaluations": 20 * (g + 1), "best_reward": -10.0 + g, "step_size": 0.2 * 0.9**g,
         "fidelity": [{"quantile": 0.5, "distance": 9.0}, {"quantile": 1.0, "distance": g}]}
        for g in range(20)
    ]  # fmt: skip
    rows[15]["step_size"] = rows[14]["step_size"] * 2  # one growth in the second half
    t = rt.trace(rows)
    assert t["best_half"] == -1.0 and t["best_end"] == 9.0  # row 9: 200 of 400 rollouts
    assert t["refined"] == pytest.approx(10.0)
    assert t["step_half"] == pytest.approx(0.9**9) and t["step_end"] == pytest.approx(0.9**19)
    assert t["grew"] == pytest.approx(1 / 10)  # one of the ten steps after row 9
    assert t["fidelity"] == pytest.approx(np.mean(range(9, 20)))  # q = 1 only, rows 9-19
    no_fid = rt.trace([{**r, "fidelity": None} for r in rows])
    assert math.isnan(no_fid["fidelity"])
    # RC-NMP+ with its defaults, CMA-ES with its tuned settings: the promise's comparison
    assert rt.settings_of("bottle_ur10", "rcnmp", ROOT / "benchmarks" / "tuned") == {}
    tuned = rt.read_tuned(ROOT / "benchmarks" / "tuned" / "bottle_ur10.toml")["cmaes"]
    assert rt.settings_of("bottle_ur10", "cmaes", ROOT / "benchmarks" / "tuned") == tuned
    cand = {"initial_knots": 4, "initial_noise": ("rel", 0.1)}  # a candidate: resolved per family
    f = rt.FAMILIES["bottle_ur10"]
    scale = rt.action_range(f.env, f.kwargs(f.test[0]))
    assert rt.settings_of("bottle_ur10", "rcnmp", ROOT / "benchmarks" / "tuned", cand) == {
        "initial_knots": 4, "initial_noise": pytest.approx(0.1 * scale)}  # fmt: skip
    assert rt.settings_of("bottle_ur10", "cmaes", ROOT / "benchmarks" / "tuned", cand) == tuned
    labelled = rt.summary_lines({"bottle_ur10": {"rcnmp": [t]}}, "initial_knots=4")
    assert labelled[2].startswith("| bottle_ur10 | RC-NMP+ (initial_knots=4) |")
    lines = rt.summary_lines({"bottle_ur10": {"rcnmp": [t, t], "cmaes": [no_fid, no_fid]}})
    assert lines[2].startswith("| bottle_ur10 | RC-NMP+ (default) | -1 ± 0 | 9 ± 0 | 10 ± 0 |")
    assert lines[3].endswith("| 10% |  |")  # CMA-ES: no fidelity column
    assert rt.plot({"bottle_ur10": {"rcnmp": [t], "cmaes": [no_fid]}}, tmp_path / "t.png").is_file()
    # twice the budget: the same test instances and settings, in their own folder
    tuned_dir = ROOT / "benchmarks" / "tuned"
    plain = rt.plan(["open_loop_pusher"], tuned_dir, {}, 2, tmp_path)
    double = rt.plan(["open_loop_pusher"], tuned_dir, {}, 2, tmp_path, budget_scale=2)
    assert [j.budget for _, j in plain] == [400] * 4 and [j.budget for _, j in double] == [800] * 4
    assert [(k, j.seed, j.settings) for k, j in plain] == [
        (k, j.seed, j.settings) for k, j in double
    ]
    assert all(j.out.startswith(str(tmp_path / "budget-x2" / "runs")) for _, j in double)
    assert not any("budget-x2" in j.out for _, j in plain)
    with pytest.raises(SystemExit, match="budget-scale"):
        rt.plan(["open_loop_pusher"], tuned_dir, {}, 2, tmp_path, budget_scale=0)


def test_the_ablation_takes_via_rows_from_an_earlier_call_and_names_what_is_missing(
    tmp_path: Path,
) -> None:
    ab = benchmark_script("ablation")
    path = tmp_path / "runs.csv"
    rows: list[dict[str, object]] = []
    for v in (ab.DEFAULT, "CMA-ES"):
        for k in range(3):
            n = 2 + k % 4
            rows.append(dict(variant=v, task=f"via{n}", seed=k, success="", first_success="",
                             best_reward=-0.1 * (k + 1), error_per_point=0.1 * (k + 1) / n,
                             seconds=2.0))  # fmt: skip
    bottle = dict(variant=ab.DEFAULT, task="bottle", seed=0, success="True", first_success="24")
    rows.append({**bottle, "best_reward": "", "error_per_point": "", "seconds": 1.0})
    ab.write_csv(rows, path)
    got = ab.earlier_via_rows(path, [ab.DEFAULT, "CMA-ES"], 3)
    assert [(r["variant"], r["seed"]) for r in got] == [
        (v, k) for v in (ab.DEFAULT, "CMA-ES") for k in range(3)
    ]  # the bottle row is not taken; the via rows typed as run_row makes them
    assert got[1]["error_per_point"] == pytest.approx(0.2 / 3) and got[1]["success"] is None
    with pytest.raises(SystemExit, match=r"lacks 2 via-point runs.*CMA-ES task 3"):
        ab.earlier_via_rows(path, [ab.DEFAULT, "CMA-ES"], 4)
    # a variant whose via-point config is the default's takes the default's rows, renamed
    new = "default without a bottle-only change"
    taken = ab.earlier_via_rows(path, [new], 3, {new: ab.DEFAULT})
    assert [(r["variant"], r["error_per_point"]) for r in taken] == [
        (new, r["error_per_point"]) for r in got[:3]
    ]
    with pytest.raises(SystemExit, match="lacks 3 via-point runs"):
        ab.earlier_via_rows(path, [new], 3)
    with pytest.raises(SystemExit, match=r"expected an ablation runs\.csv"):
        ab.earlier_via_rows(tmp_path / "none.csv", [ab.DEFAULT], 1)
    # a call that runs no via point reads them back into the same table, and says so
    same = {ab.DEFAULT: (False, False), "CMA-ES": (False, False)}
    table = ab.summarize(got, [ab.DEFAULT, "CMA-ES"], same)
    assert table[1]["via_tasks"] == 3 and table[1]["via_minus_default"] == pytest.approx(0.0)
    text = ab.markdown(table, "python benchmarks/ablation.py", str(path))
    assert f"Via-point rows from an earlier call's `{path}` (not run again)." in text


def test_summaries_say_how_many_reused_runs_another_machine_made(capsys, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    common = benchmark_script("_common")
    from rcnmp_opt.running.sweep import machine_id

    here = {"machine": machine_id()}
    assert common.made_elsewhere([here, here]) == ""
    text = common.made_elsewhere([here, {"machine": None}, {"machine": "cpu X"}, {}])
    assert text == (
        "Of these 4 runs, 3 were made on another machine or before runs recorded theirs: "
        "cpu X (1), unrecorded (2)."
    )
    # run_jobs: the rows carry the machine, and a reused run's line says where it was made
    from rcnmp_opt.running.sweep import Job

    job = Job("rcnmp/BottlePassing2D-v0", "cmaes", 0, 40, str(tmp_path / "run"))
    describe = lambda row: f"{row['label']} {row['seed']}"  # noqa: E731
    (row,) = common.run_jobs([("k", job)], describe=describe)
    assert row["machine"] == machine_id() and not row["reused"]
    meta_path = tmp_path / "run" / "job.json"
    meta_path.write_text(json.dumps({**json.loads(meta_path.read_text()), "machine": "cpu X"}))
    capsys.readouterr()
    (row,) = common.run_jobs([("k", job)], describe=describe)
    assert row["reused"] and row["machine"] == "cpu X"
    assert "(reused, made on another machine: cpu X)" in capsys.readouterr().out


def test_the_miss_rate_runs_tuned_settings_on_seeds_no_split_uses() -> None:
    miss = benchmark_script("miss_rate")
    assert miss.parse_seeds("300-302") == (300, 301, 302)
    assert miss.parse_seeds("305,399") == (305, 399)
    for used in ("1005", "99-101", "210", "0-3"):  # test, tuning, screening, test
        with pytest.raises(SystemExit, match="avoid"):
            miss.parse_seeds(used)
    with pytest.raises(SystemExit, match="FIRST-LAST"):
        miss.parse_seeds("three")
    assert not set(miss.PROBE) & {100, 101, 102, 103, 1000, 5, 200, 219}
    # each method's tuned settings as the protocol chose them, and the --set line made absolute
    lines = miss.lines_of("arm_via_points", ["cmaes", "rcnmp"], {"mutation_sigma": ("rel", 0.1)})
    tuned = tomllib.loads((ROOT / "benchmarks/tuned/arm_via_points.toml").read_text())
    assert lines["CMA-ES tuned"] == ("cmaes", tuned["cmaes"]["settings"])
    assert lines["CMA-ES tuned"][1]["n_basis"] == 5
    method, settings = lines["RC-NMP+ defaults, mutation_sigma=('rel', 0.1)"]
    assert method == "rcnmp" and settings == {"mutation_sigma": pytest.approx(0.2 * math.pi)}
    # a run without a first success is a miss, and the passing runs' figures leave it out
    rows = [
        {"seed": 300, "first_success": 10, "best_reward": -0.1},
        {"seed": 301, "first_success": None, "best_reward": -2.1},
        {"seed": 302, "first_success": 30, "best_reward": -0.3},
    ]
    s = miss.summarize(rows)
    assert s["runs"] == 3 and s["missed"] == [301] and s["median_first"] == 20
    assert s["best"][0] == pytest.approx(-2.5 / 3) and s["best_passed"][0] == pytest.approx(-0.2)
    table = miss.markdown("arm_via_points", {"x": s}, "header")
    assert "| x | 3 | 1 (301) | 20 |" in table
