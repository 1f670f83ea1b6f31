"""The sweep module: jobs, reuse by job and code, resume, parallel runs, errors per job."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from rcnmp_opt.running import rundir
from rcnmp_opt.running.runner import optimize
from rcnmp_opt.running.sweep import Job, code_version, machine_id, run_sweep

ENV = "rcnmp/BottlePassing2D-v0"


def _rows(folder: Path) -> list[dict]:
    rows, _ = rundir.read_history(folder / rundir.HISTORY_FILE)
    return [{k: v for k, v in r.items() if k not in ("wall_time", "optimizer_time")} for r in rows]


def _jobs(root: Path, budget: int = 40) -> list[Job]:
    return [
        Job(ENV, algo, seed, budget, str(root / algo / f"seed{seed}"), label=algo.upper())
        for algo in ("cmaes", "reps")
        for seed in (0, 1)
    ]


def test_a_sweep_runs_every_job_as_optimize_would_in_parallel_or_not(tmp_path: Path) -> None:
    seen: list[tuple[str, int, int]] = []
    here = run_sweep(_jobs(tmp_path / "a"), on_done=lambda r, k, n: seen.append((r.job.algo, k, n)))
    pool = run_sweep(_jobs(tmp_path / "b"), parallel=2)
    assert [r.job for r in here] == _jobs(tmp_path / "a")  # job order, whatever finished first
    assert all(r.ok and not r.reused and r.evaluations == 40 for r in here + pool)
    assert [k for _, k, _ in seen] == [1, 2, 3, 4] and {n for *_, n in seen} == {4}
    for a, b in zip(here, pool, strict=True):
        direct = optimize(ENV, a.job.algo, budget=40, seed=a.job.seed)
        assert _rows(Path(a.job.out)) == _rows(Path(b.job.out))
        assert _rows(Path(a.job.out)) == [
            {k: v for k, v in r.items() if k not in ("wall_time", "optimizer_time")}
            for r in direct.history
        ]
        assert a.best_reward == b.best_reward == direct.best_reward
    meta = json.loads((Path(here[0].job.out) / rundir.JOB_FILE).read_text())
    assert meta == {
        "job": here[0].job.identity(),
        "code": code_version(),
        "machine": machine_id(),
        "finished": True,
    }
    assert all(r.machine == machine_id() for r in here + pool)


def test_a_reused_run_says_which_machine_made_it(tmp_path: Path) -> None:
    job = _jobs(tmp_path)[0]
    first = run_sweep([job])[0]
    meta_path = Path(job.out) / rundir.JOB_FILE
    meta = json.loads(meta_path.read_text())
    assert first.machine == meta["machine"] == machine_id()
    # made elsewhere: still the same job and code, so reused, and the result names that machine
    meta_path.write_text(json.dumps({**meta, "machine": "another CPU [avx512f] numpy 1 torch 2"}))
    again = run_sweep([job])[0]
    assert again.reused and again.best_reward == first.best_reward
    assert again.machine == "another CPU [avx512f] numpy 1 torch 2"
    # recorded before job.json named its machine
    meta_path.write_text(json.dumps({k: v for k, v in meta.items() if k != "machine"}))
    old = run_sweep([job])[0]
    assert old.reused and old.machine is None
    # a rerun (another setting) records this machine again
    changed = Job(**{**job.__dict__, "settings": {"sigma0": 0.3}})
    assert run_sweep([changed])[0].machine == machine_id()
    assert json.loads(meta_path.read_text())["machine"] == machine_id()


def test_the_machine_id_names_the_cpu_its_vector_units_and_the_numeric_libraries() -> None:
    import numpy as np
    import torch

    text = machine_id()
    assert f"numpy {np.__version__}" in text and f"torch {torch.__version__}" in text
    model, _, rest = text.partition(" [")
    assert model and "]" in rest  # a model name, then the vector features in brackets


def test_refresh_reuses_same_jobs_resumes_unfinished_ones_and_reruns_stale_ones(
    tmp_path: Path,
) -> None:
    jobs = _jobs(tmp_path)
    first = run_sweep(jobs)
    again = run_sweep(jobs)
    assert all(r.reused for r in again) and [r.best_reward for r in again] == [
        r.best_reward for r in first
    ]
    # a stale run (another setting) is deleted and rerun; its label alone is not a change
    changed = [jobs[0].__class__(**{**jobs[0].__dict__, "settings": {"sigma0": 0.3}})]
    relabelled = [jobs[1].__class__(**{**jobs[1].__dict__, "label": "other"})]
    out = run_sweep(changed + relabelled)
    assert not out[0].reused and out[1].reused
    assert json.loads((Path(jobs[0].out) / "config.json").read_text())["settings"]["sigma0"] == 0.3
    # another code version: rerun unless check_code=False
    meta_path = Path(jobs[2].out) / rundir.JOB_FILE
    meta = json.loads(meta_path.read_text())
    meta_path.write_text(json.dumps({**meta, "code": "0000"}))
    assert run_sweep([jobs[2]], check_code=False)[0].reused
    assert not run_sweep([jobs[2]])[0].reused
    # without the code check, a run whose resolved settings differ (a changed default) is stale
    config_path = Path(jobs[2].out) / rundir.CONFIG_FILE
    config = json.loads(config_path.read_text())
    config["settings"]["sigma0"] = 0.05
    config_path.write_text(json.dumps(config))
    assert not run_sweep([jobs[2]], check_code=False)[0].reused
    # an unfinished run (killed: no "finished") is resumed, not restarted
    cm = jobs[1]  # CMA-ES, 20 a generation: 40 then 60 rollouts is the 60-rollout run
    meta = json.loads((Path(cm.out) / rundir.JOB_FILE).read_text())
    (Path(cm.out) / rundir.JOB_FILE).write_text(json.dumps({**meta, "finished": False}))
    longer = cm.__class__(**{**cm.__dict__, "budget": 60})
    res = run_sweep([longer], existing="resume")[0]
    assert res.ok and res.evaluations == 60 and not res.reused
    direct = optimize(ENV, "cmaes", budget=60, seed=1)
    assert _rows(Path(cm.out)) == [
        {k: v for k, v in r.items() if k not in ("wall_time", "optimizer_time")}
        for r in direct.history
    ]


def test_refuse_raises_before_anything_runs_and_errors_stay_with_their_job(
    tmp_path: Path,
) -> None:
    jobs = _jobs(tmp_path)
    run_sweep(jobs[:1])
    with pytest.raises(FileExistsError, match="already hold a run"):
        run_sweep(jobs, existing="refuse")
    assert not Path(jobs[1].out).exists()
    bad = Job(ENV, "cmaes", 0, 40, str(tmp_path / "bad"), settings={"no_such_setting": 1})
    results = run_sweep([bad, jobs[1]])
    assert not results[0].ok and "no_such_setting" in results[0].error
    assert results[1].ok and results[1].evaluations == 40
    with pytest.raises(ValueError, match="same run folder"):
        run_sweep([jobs[1], jobs[1]])


def test_a_job_can_stop_at_its_first_success_and_name_a_preset(tmp_path: Path) -> None:
    job = Job(ENV, "cmaes", 0, 400, str(tmp_path / "s"), stop_at_success=True)
    res = run_sweep([job])[0]
    assert res.first_success is not None and res.evaluations < 400
    assert res.evaluations == -(-res.first_success // 20) * 20  # the generation of the success
    assert run_sweep([job])[0].reused  # a run stopped at its success is finished
    tiny = dict(train_steps_first=5, train_steps=5, encoder_layers=[8], decoder_layers=[8])
    paper = Job(ENV, "rcnmp", 0, 40, str(tmp_path / "p"), preset="paper", settings=tiny)
    run_sweep([paper])
    config = json.loads((tmp_path / "p" / "config.json").read_text())
    assert config["preset"] == "paper" and config["settings"]["population"]["latents"] == "prior"


def test_a_setting_added_since_a_run_was_made_counts_as_the_same_at_its_default() -> None:
    from rcnmp_opt.running.sweep import resolved_settings, same_settings

    job = Job(ENV, "rcnmp", 0, 40, "unused")
    now = resolved_settings(job)
    old = json.loads(json.dumps(now))
    del old["units"], old["mutation"]["sigma_max"]  # fields the config gained later
    assert same_settings(old, job)
    assert not same_settings({**old, "gone": 1}, job)  # a setting the config no longer has
    assert not same_settings({**old, "elite_count": 6}, job)
    assert not same_settings({**old, "mutation": {**old["mutation"], "sigma": 0.2}}, job)
    assert not same_settings(None, job)
    # the job sets the added field away from its default: the old run is stale
    scaled = Job(ENV, "rcnmp", 0, 40, "unused", settings={"units": "action_range"})
    assert not same_settings(old, scaled)
    mutated = Job(ENV, "rcnmp", 0, 40, "unused", settings={"mutation_max": 0.5})
    assert not same_settings(old, mutated)


def test_a_job_naming_a_setting_added_since_its_run_was_made_is_the_same_at_its_default() -> None:
    from rcnmp_opt.rcnmp.config import RCNMPConfig
    from rcnmp_opt.running.sweep import same_job

    flat = rundir.jsonable(RCNMPConfig.paper().flat())  # every setting, as the ablation names them
    job = Job(ENV, "rcnmp", 0, 40, "unused", settings=flat)
    old = json.loads(json.dumps(job.identity()))
    del old["settings"]["units"], old["settings"]["mutation_max"]
    assert same_job(job.identity(), job) and same_job(old, job)
    changed = Job(ENV, "rcnmp", 0, 40, "unused", settings={**flat, "units": "action_range"})
    assert not same_job(old, changed)  # the added setting away from its default
    assert not same_job({**old, "seed": 1}, job)
    assert not same_job({**old, "settings": {**old["settings"], "gone": 1}}, job)
    assert not same_job({**old, "settings": {**old["settings"], "beta": 0.5}}, job)
    assert not same_job(None, job)


def test_a_setting_whose_default_changed_after_it_was_added_matches_its_old_behaviour() -> None:
    from rcnmp_opt.rcnmp.config import RCNMPConfig
    from rcnmp_opt.running.sweep import resolved_settings, same_job, same_settings

    # train_stop_tolerance was added as None (no early stop), then the default became a number:
    # a run recorded without it trained every step, so only a job asking for None is that run.
    assert RCNMPConfig().training.stop_tolerance is not None
    assert RCNMPConfig.before_added["train_stop_tolerance"] is None
    off = Job(ENV, "rcnmp", 0, 40, "unused", settings={"train_stop_tolerance": None})
    old = json.loads(json.dumps(resolved_settings(off)))
    del old["training"]["stop_tolerance"]
    assert same_settings(old, off)
    assert not same_settings(old, Job(ENV, "rcnmp", 0, 40, "unused"))  # today's default
    flat = rundir.jsonable(RCNMPConfig(train_stop_tolerance=None).flat())
    job = Job(ENV, "rcnmp", 0, 40, "unused", settings=flat)
    recorded = json.loads(json.dumps(job.identity()))
    del recorded["settings"]["train_stop_tolerance"]
    assert same_job(recorded, job)
    now = Job(ENV, "rcnmp", 0, 40, "unused", settings={**flat, "train_stop_tolerance": 0.02})
    assert not same_job(recorded, now)
    # So was the elite latents' adaptation (added "fixed", then "step_size").
    fixed = Job(ENV, "rcnmp", 0, 40, "unused", settings={"elite_latent_adaptation": "fixed"})
    old = json.loads(json.dumps(resolved_settings(fixed)))
    del old["population"]["elite_adaptation"]
    assert same_settings(old, fixed)
    assert not same_settings(old, Job(ENV, "rcnmp", 0, 40, "unused"))
    # And the noise floors in a wide box (added None, then 0.02 and 0.05): a config recorded
    # without them ran without floors. A setting added at its old behaviour (restart_width=1.0)
    # still matches today's config.
    from rcnmp_opt.running.sweep import same_config

    today = json.loads(json.dumps(rundir.jsonable(RCNMPConfig().to_dict())))
    assert same_config(today, today, RCNMPConfig)
    for group, key, matches in (("mutation", "box_min", False),
                                ("mutation", "initial_box_min", False),
                                ("population", "restart_width", True)):  # fmt: skip
        recorded = json.loads(json.dumps(today))
        del recorded[group][key]
        assert same_config(recorded, today, RCNMPConfig) is matches, key
    assert not same_config(None, today, RCNMPConfig)


def test_an_unfinished_run_lacking_a_setting_is_run_again_not_resumed(tmp_path: Path) -> None:
    job = _jobs(tmp_path)[0]  # CMA-ES
    first = run_sweep([job])[0]
    meta_path, config_path = Path(job.out) / rundir.JOB_FILE, Path(job.out) / rundir.CONFIG_FILE
    config = json.loads(config_path.read_text())
    del config["settings"]["sigma0"]  # as if the field were added after the run was made
    config_path.write_text(json.dumps(config))
    assert run_sweep([job], check_code=False)[0].reused  # finished: the default stands in
    meta = json.loads(meta_path.read_text())
    meta_path.write_text(json.dumps({**meta, "finished": False}))
    again = run_sweep([job], check_code=False)[0]  # unfinished: resuming needs exact settings
    assert again.ok and not again.reused and again.best_reward == first.best_reward
    assert "sigma0" in json.loads(config_path.read_text())["settings"]
