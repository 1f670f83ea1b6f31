"""A user's own task from the first hour: module ids everywhere, plots of any task,
safe folder names, the examples, and the fidelity panel explained."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rcnmp_opt.cli import main

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.fixture
def user_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A folder holding the user's own task module, as the current directory, with the
    directory not on ``sys.path`` (no ``PYTHONPATH=.``)."""
    shutil.copy(EXAMPLES / "mytasks.py", tmp_path / "mytasks.py")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", str(tmp_path))])
    monkeypatch.delitem(sys.modules, "mytasks", raising=False)
    return tmp_path


def test_every_subcommand_takes_a_module_id_from_the_current_folder(
    user_folder: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    env = "mytasks:ViaArm3-v0"
    argv = ["run", "--env", env, "--algo", "cmaes", "--budget", "40", "-q"]
    assert main([*argv, "--out", "runs/arm"]) == 0
    config = json.loads((user_folder / "runs/arm/config.json").read_text())
    assert config["env"]["id"] == env
    assert main(["plot", "runs/arm", "-q"]) == 0
    assert (user_folder / "runs/arm/population.png").stat().st_size > 20_000  # drawn, not blank
    # render: the id is accepted; this task has no render mode, which is said in one line
    assert (
        main(["render", "--env", env, "--trajectory", "runs/arm/best.npy", "--out", "a.gif"]) == 2
    )
    assert "cannot render offscreen" in capsys.readouterr().err
    cmp = ["compare", "--algos", "cmaes", "--envs", env, "--seeds", "0", "--budget", "20"]
    assert main([*cmp, "--out", "cmp", "-q"]) == 0
    folder = user_folder / "cmp" / "mytasks_ViaArm3-v0" / "cmaes" / "seed0"  # no colon
    assert json.loads((folder / "config.json").read_text())["env"]["id"] == env


def test_a_missing_module_or_unknown_id_is_one_line_with_the_hint(
    user_folder: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    for env, hint in [
        ("nomodule:X-v0", "cannot import module 'nomodule'"),
        ("rcnmp/Nope-v0", "unknown environment 'rcnmp/Nope-v0'"),
    ]:
        for argv in (
            ["run", "--env", env, "--algo", "cmaes", "--budget", "20", "--out", "x"],
            ["compare", "--algos", "cmaes", "--envs", env, "--budget", "20", "--out", "y"],
            ["render", "--env", env, "--trajectory", "t.npy", "--out", "t.gif"],
        ):
            np.save(user_folder / "t.npy", np.zeros((100, 3)))
            assert main(argv) == 2
            err = capsys.readouterr().err
            assert hint in err and len(err.strip().splitlines()) == 1, err
    assert not (user_folder / "x").exists() and not (user_folder / "y").exists()


def test_the_population_plot_of_a_task_without_a_scene_draws_every_dimension(
    user_folder: Path,
) -> None:
    from matplotlib.figure import Figure

    from rcnmp_opt.running.plotting import draw_trajectory_population

    rng = np.random.default_rng(0)
    pop = {
        "trajectories": rng.normal(size=(8, 50, 3)),
        "rewards": rng.normal(size=8),
        "failed": np.zeros(8, dtype=bool),
    }
    ax = Figure().subplots()
    draw_trajectory_population(ax, pop, "mine", best=pop["trajectories"][0])
    strips = ax.child_axes
    assert len(strips) == 3
    assert all(len(s.lines) == 8 + 2 for s in strips)  # the population, its best, the run's
    np.testing.assert_array_equal(strips[2].lines[0].get_ydata(), pop["trajectories"][0, :, 2])


def test_the_fidelity_panel_says_what_it_shows() -> None:
    from matplotlib.figure import Figure

    from rcnmp_opt.running.plotting import _draw_fidelity

    ax = Figure().subplots()
    _draw_fidelity(ax, {}, {})
    assert "does the reward condition steer" in ax.get_title()
    assert "docs/method.md" in ax.get_title() and "distance" in ax.get_ylabel()


@pytest.mark.parametrize(
    "example",
    [
        ["own_env_ask_tell.py", "--budget", "20"],
        ["open_loop.py", "--budget", "20", "--horizon", "10"],
        ["compare_baselines.py", "--budget", "20", "--seeds", "1", "--jobs", "2"],
        ["ray_sweep.py", "--budget", "20"],
    ],
)
def test_the_examples_run(example: list[str], tmp_path: Path) -> None:
    if example[0] == "ray_sweep.py" and importlib_missing("ray"):
        pytest.skip("the ray extra is not installed")
    for name in os.listdir(EXAMPLES):
        if name.endswith(".py"):
            shutil.copy(EXAMPLES / name, tmp_path / name)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.run(
        [sys.executable, *example], cwd=tmp_path, env=env, capture_output=True, text=True,
        timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "best reward" in proc.stdout


def importlib_missing(name: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(name) is None
