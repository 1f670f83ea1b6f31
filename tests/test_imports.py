"""Light imports and a one-way module graph (docs/architecture.md)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"rcnmp_opt": ROOT / "src/rcnmp_opt", "rcnmp_opt.envs": ROOT / "envs",
            "rcnmp_opt.baselines": ROOT / "baselines"}  # fmt: skip


def _modules() -> dict[str, Path]:
    out = {}
    for prefix, folder in PACKAGES.items():
        for path in folder.rglob("*.py"):
            rel = path.relative_to(folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            out[".".join([prefix, *parts])] = path
    return out


def _imports(path: Path, module: str, known: set[str]) -> set[str]:
    """Package modules imported anywhere in ``path`` (functions included), outside
    ``if TYPE_CHECKING:`` blocks and docstrings."""
    tree = ast.parse(path.read_text())
    skip = {
        id(n)
        for node in ast.walk(tree)
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)
        for n in ast.walk(node)
    }
    found = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        for name in names:
            while name and name not in known:
                name = name.rpartition(".")[0]
            # a package's own __init__ (a parent of this module) is not an edge
            if name and name != module and not module.startswith(name + "."):
                found.add(name)
    return found


def test_no_module_imports_back_into_a_module_that_imports_it() -> None:
    mods = _modules()
    graph = {m: _imports(p, m, set(mods)) for m, p in mods.items()}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                cycle = [*stack[stack.index(n) :], n]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if n not in state:
                visit(n)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)
    assert "rcnmp_opt.running.runner" not in graph["rcnmp_opt.running.ray_backend"]


@pytest.mark.parametrize(
    "code",
    [
        "import rcnmp_opt.envs",
        "import rcnmp_opt",
        "import gymnasium as gym, rcnmp_opt; gym.make('rcnmp/BottlePassing2D-v0')",
        "import gymnasium as gym, rcnmp_opt; gym.make('rcnmp/BottlePassingUR10-v0')",
        "import gymnasium as gym, rcnmp_opt; gym.make('rcnmp/ViaPoints-v0')",
        "from rcnmp_opt.running.evaluation import evaluate_one",  # what a rollout worker needs
        "import rcnmp_opt.cli, rcnmp_opt.running.runner, rcnmp_opt.running.sweep",
    ],
)
def test_light_imports_load_neither_torch_nor_scipy(code: str) -> None:
    check = "; import sys; assert not {'torch', 'scipy'} & set(sys.modules), sorted(sys.modules)"
    subprocess.run([sys.executable, "-c", code + check], check=True, timeout=120)


def test_a_cmaes_run_never_imports_torch(tmp_path: Path) -> None:
    code = (
        "import sys; from rcnmp_opt import optimize; "
        f"optimize('rcnmp/BottlePassing2D-v0', 'cmaes', budget=40, seed=0, out={str(tmp_path)!r}); "
        "assert 'torch' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_prefetch_imports_the_algorithm_module_in_the_background() -> None:
    code = (
        "import sys; from rcnmp_opt.algorithms import get_algorithm, prefetch_algorithm; "
        "assert 'rcnmp_opt.baselines.cmaes' not in sys.modules; "
        "t = prefetch_algorithm('CMAES'); assert t is not None; t.join(60); "
        "assert 'rcnmp_opt.baselines.cmaes' in sys.modules; "
        "assert prefetch_algorithm('cmaes') is None; "  # imported already
        "assert prefetch_algorithm('no-such-algorithm') is None; "
        "assert get_algorithm('cmaes').__name__ == 'CMAES'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
