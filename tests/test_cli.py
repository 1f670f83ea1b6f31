"""``rcnmp-opt`` end to end with tiny budgets: run, compare, plot, render, resume after SIGKILL."""

from __future__ import annotations

import csv
import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rcnmp_opt.cli import main, parse_seeds
from rcnmp_opt.running.rundir import read_history
from rcnmp_opt.running.runner import HISTORY_FIELDS, optimize

ENV = "rcnmp/BottlePassing2D-v0"
TINY = [
    "--set",
    "population_size=20",
    "--set",
    "encoder_layers=[16]",
    "--set",
    "decoder_layers=[16]",
    "--set",
    "train_steps=20",
    "--set",
    "train_steps_first=20",
]


def _rows(folder: Path) -> list[dict]:
    rows, torn = read_history(folder / "history.jsonl")
    assert torn is None
    return [{k: v for k, v in r.items() if k not in ("wall_time", "optimizer_time")} for r in rows]


def _is_png(path: Path) -> bool:
    return path.is_file() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_help_of_every_command(capsys: pytest.CaptureFixture[str]) -> None:
    for command in ([], ["run"], ["compare"], ["plot"], ["render"]):
        with pytest.raises(SystemExit) as exit_info:
            main([*command, "--help"])
        assert exit_info.value.code == 0
    assert "--trajectory" in capsys.readouterr().out


def test_run_writes_the_run_folder_and_a_summary(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    argv = ["run", "--env", ENV, "--algo", "rcnmp", "--budget", "40", "--seed", "0"]
    assert main([*argv, "--out", str(out), *TINY, "--quiet", "--plot"]) == 0
    assert capsys.readouterr().out == ""  # --quiet: nothing
    for name in ("config.json", "history.jsonl", "best.npy", "population.npz", "checkpoint.pt"):
        assert (out / name).is_file(), name
    rows = _rows(out)
    assert len(rows) == 2 and set(rows[0]) == set(HISTORY_FIELDS) - {"wall_time", "optimizer_time"}
    config = json.loads((out / "config.json").read_text())
    assert config["algorithm"] == "rcnmp" and config["settings"]["model"]["encoder_layers"] == [16]
    assert _is_png(out / "learning_curve.png") and _is_png(out / "population.png")

    assert main([*argv, "--out", str(out), *TINY, "--resume"]) == 0  # already complete
    printed = capsys.readouterr().out
    assert "best reward:" in printed and "rollouts used: 40 of 40" in printed
    assert f"output folder: {out}" in printed and "success:" in printed


def test_unknown_setting_and_algorithm_are_rejected(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["run", "--env", ENV, "--budget", "20", "--out", str(tmp_path / "x")]
    assert main([*argv, "--algo", "cmaes", "--set", "sigma=0.3"]) == 2
    err = capsys.readouterr().err
    assert "'sigma'" in err and "sigma0" in err
    assert main([*argv, "--algo", "cmaez"]) == 2
    assert "'cmaez'" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_workers_1_and_2_give_the_same_history(tmp_path: Path) -> None:
    argv = ["run", "--env", ENV, "--algo", "cmaes", "--budget", "40", "--seed", "4", "-q"]
    assert main([*argv, "--out", str(tmp_path / "w1"), "--workers", "1"]) == 0
    assert main([*argv, "--out", str(tmp_path / "w2"), "--workers", "2"]) == 0
    assert _rows(tmp_path / "w1") == _rows(tmp_path / "w2")


def test_compare_writes_summaries_and_figures(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = tmp_path / "cmp.toml"
    config.write_text(
        "algos = ['rcnmp', 'cmaes']\n"
        "[settings.rcnmp]\n"
        "population_size = 20\nencoder_layers = [16]\ndecoder_layers = [16]\n"
        "train_steps = 20\ntrain_steps_first = 20\n"
    )
    out = tmp_path / "cmp"
    argv = ["compare", "--envs", ENV, "--seeds", "0,1", "--budget", "40", "--out", str(out)]
    assert main([*argv, "--config", str(config)]) == 0
    for algo in ("rcnmp", "cmaes"):
        for seed in (0, 1):
            assert len(_rows(out / "BottlePassing2D-v0" / algo / f"seed{seed}")) == 2
    with open(out / "summary.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["env"], r["algorithm"], r["runs"]) for r in rows] == [
        (ENV, "rcnmp", "2"),
        (ENV, "cmaes", "2"),
    ]
    assert all(float(r["best_reward_se"]) >= 0 and float(r["rollouts_mean"]) == 40 for r in rows)
    md = (out / "summary.md").read_text()
    assert "median rollouts to first success" in md and md.count("| rcnmp/") == 2
    assert _is_png(out / "learning_curve.png") and _is_png(out / "population.png")
    assert "summary.md" in capsys.readouterr().out

    # Existing runs are not overwritten without --resume.
    assert main([*argv, "--config", str(config)]) == 2
    assert "--resume" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("text", "named"),
    [
        ("algos = ['cmaes']\nbudgett = 3\n", "'budgett'"),
        ("algos = ['cmaes']\n[settings.cmaes]\nsigma = 0.3\n", "'sigma'"),
        ("algos = ['cmaes']\n[settings.cmaez]\nsigma0 = 0.3\n", "'cmaez'"),
    ],
)
def test_compare_config_with_an_unknown_key_is_rejected(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, named: str
) -> None:
    config = tmp_path / "bad.toml"
    config.write_text(text)
    argv = ["compare", "--envs", ENV, "--budget", "20", "--out", str(tmp_path / "o")]
    assert main([*argv, "--config", str(config)]) == 2
    assert named in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_plot_a_run_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    optimize("rcnmp/ViaPoints-v0", "cmaes", budget=40, seed=0, out=tmp_path)
    assert main(["plot", str(tmp_path)]) == 0
    assert _is_png(tmp_path / "learning_curve.png") and _is_png(tmp_path / "population.png")
    assert "learning_curve.png" in capsys.readouterr().out
    assert main(["plot", str(tmp_path / "missing")]) == 2


def test_parse_seeds() -> None:
    assert parse_seeds("0-4") == [0, 1, 2, 3, 4]
    assert parse_seeds("0,1,2") == [0, 1, 2] and parse_seeds([3, 5]) == [3, 5]
    for bad in ("4-0", "a", "1,1", ""):
        with pytest.raises(ValueError):
            parse_seeds(bad)


def test_render_a_gif_of_the_ur10(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import imageio.v3 as iio

    traj = tmp_path / "line.npy"
    np.save(traj, np.linspace((0.5, -0.4), (0.5, 0.4), 200))
    gif = tmp_path / "ur10.gif"
    argv = ["render", "--env", "rcnmp/BottlePassingUR10-v0", "--trajectory", str(traj)]
    size = json.dumps({"width": 64, "height": 48})
    assert main([*argv, "--out", str(gif), "--frames", "4", "--env-kwargs", size]) == 0
    frames = iio.imread(gif)
    assert frames.shape == (4, 48, 64, 3)
    assert "4 frame(s)" in capsys.readouterr().out
    if not any(importlib.util.find_spec(m) for m in ("imageio_ffmpeg", "av")):
        assert main([*argv, "--out", str(tmp_path / "x.mp4")]) == 2
        assert "ffmpeg" in capsys.readouterr().err


def test_a_killed_run_resumes_to_the_uninterrupted_result(tmp_path: Path) -> None:
    settings = dict(
        population_size=20,
        encoder_layers=(16,),
        decoder_layers=(16,),
        train_steps=100,
        train_steps_first=100,
    )
    sets = [x for k, v in settings.items() for x in ("--set", f"{k}={json.dumps(v)}")]
    killed = tmp_path / "killed"
    cmd = [sys.executable, "-m", "rcnmp_opt.cli", "run", "--env", ENV, "--algo", "rcnmp"]
    cmd += ["--budget", "120", "--seed", "5", "--out", str(killed), "-q", *sets]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    history = killed / "history.jsonl"
    deadline = time.monotonic() + 60
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if history.is_file() and history.read_bytes().count(b"\n") >= 2:
                os.kill(proc.pid, signal.SIGKILL)
                break
            time.sleep(0.01)
    finally:
        proc.kill()
        _, err = proc.communicate()
    assert proc.returncode == -signal.SIGKILL, err.decode()
    assert history.read_bytes().count(b"\n") < 6  # killed mid-run

    full = tmp_path / "full"
    optimize(ENV, "rcnmp", budget=120, seed=5, out=full, settings=settings)
    argv = ["run", "--env", ENV, "--algo", "rcnmp", "--budget", "120", "--seed", "5", "-q"]
    assert main([*argv, "--out", str(killed), *sets, "--resume"]) == 0
    assert _rows(killed) == _rows(full)
    assert np.array_equal(np.load(killed / "best.npy"), np.load(full / "best.npy"))
