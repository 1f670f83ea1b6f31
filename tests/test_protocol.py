"""The benchmark protocol keeps its splits apart: no test instance is ever tuned on."""

from __future__ import annotations

import importlib
from pathlib import Path

import pytest
import tomllib

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def protocol():  # type: ignore[no-untyped-def]
    mp = pytest.MonkeyPatch()
    mp.syspath_prepend(str(ROOT / "benchmarks"))  # the scripts import _common beside them
    try:
        yield importlib.import_module("protocol")
    finally:
        mp.undo()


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


def test_a_candidate_default_is_judged_on_the_tuning_split_only(tmp_path: Path) -> None:
    mp = pytest.MonkeyPatch()
    mp.syspath_prepend(str(ROOT / "benchmarks"))
    try:
        cand = importlib.import_module("candidate_defaults")
    finally:
        mp.undo()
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
