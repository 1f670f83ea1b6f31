"""Every command the README shows runs (with tiny budgets): its Python loop and its rcnmp-opt
command lines, in the order a reader would type them. `make demo` and `make test` run in CI."""

from __future__ import annotations

import importlib.util
import re
import shlex
import shutil
from pathlib import Path

import pytest

from rcnmp_opt.cli import main

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
BLOCKS = re.findall(r"```(\w*)\n(.*?)```", README, flags=re.S)


def _commands() -> list[str]:
    out = []
    for lang, body in BLOCKS:
        if lang != "bash":
            continue
        for line in body.replace("\\\n", " ").splitlines():
            line = line.split("  #")[0].strip()
            if line and not line.startswith("#"):
                out.append(line)
    return out


def _tiny(command: str) -> list[str]:
    argv = shlex.split(command)
    for i, arg in enumerate(argv[:-1]):
        if arg == "--budget":
            argv[i + 1] = "20"
        elif arg == "--seeds":
            argv[i + 1] = "0"
    if "--address" in argv:  # a cluster of our own: the local Ray the command starts
        k = argv.index("--address")
        del argv[k : k + 2]
    return argv


def test_the_readme_shows_the_two_commands_ci_runs() -> None:
    commands = _commands()
    assert commands[:2] == ["make demo", "make test"]
    assert "make test" in (ROOT / ".ci/run").read_text()
    assert "make demo" in (ROOT / ".ci/run").read_text()


def test_the_readme_python_snippets_run() -> None:
    loop, *others = [body for lang, body in BLOCKS if lang == "python"]
    assert "seed=0" in loop.split("rollout(")[1]  # the loop seeds its rollouts
    namespace: dict = {}
    exec(compile(loop.replace("max_evaluations=400", "max_evaluations=40"), "README", "exec"),
         namespace)  # fmt: skip
    for code in others:  # in the reader's session: what the loop imported is there
        exec(compile(code, "README", "exec"), namespace)
    assert others, "the callback snippet"


@pytest.mark.slow
def test_every_readme_command_line_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    shutil.copytree(ROOT / "examples", tmp_path / "examples")
    monkeypatch.chdir(tmp_path)
    ran = 0
    for command in _commands():
        if command.startswith("make "):
            continue
        folder = tmp_path
        if command.startswith("cd "):
            where, _, command = command[3:].partition(" && ")
            folder = tmp_path / where
        argv = _tiny(command)
        assert argv[0] == "rcnmp-opt", command
        if "ray" in argv and importlib.util.find_spec("ray") is None:
            continue
        monkeypatch.chdir(folder)
        assert main([*argv[1:], "-q"]) == 0, command
        ran += 1
    assert ran >= 6
    assert (tmp_path / "ur10.gif").stat().st_size > 0
    assert (tmp_path / "runs/cmp/summary.md").is_file()
    assert (tmp_path / "examples/runs/arm/best.npy").is_file()


@pytest.mark.parametrize(
    "name", ["README.md", *sorted(p.name for p in (ROOT / "docs").glob("*.md"))]
)
def test_markdown_keeps_its_headings_and_tables_on_their_own_lines(name: str) -> None:
    """A rewrap of prose must not pull a heading or a table row into a paragraph (it once did:
    the README's paper table and its "Reliability" heading ended inside a bullet)."""
    path = ROOT / name if name == "README.md" else ROOT / "docs" / name
    text = re.sub(r"```.*?```", "", path.read_text(), flags=re.S)  # code may hold anything
    lines = text.splitlines()
    for i, line in enumerate(lines):
        assert not re.search(r"\S\s+#{2,6} [A-Z]", line), f"{name}:{i + 1}: heading in a line"
        assert "|---" not in line or line.lstrip().startswith("|"), f"{name}:{i + 1}: table rule"
        if line.startswith("#") and i + 1 < len(lines):
            assert lines[i + 1] == "", f"{name}:{i + 1}: a heading is followed by a blank line"
