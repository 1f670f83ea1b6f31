"""torch's triton is kept from loading after Mesa's LLVM (a SIGSEGV with pip's default torch);
`.ci/smoke.py` checks the crash itself with that torch in a venv of its own."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

_CHECK = """
import sys
import rcnmp_opt.core.torch_safety as ts
{setup}
loaded = ts.mesa_llvm_loaded()
from rcnmp_opt import RCNMPOptimizer
import numpy as np
RCNMPOptimizer(np.zeros((20, 1)), seed=0, population_size=4, encoder_layers=(4,),
               decoder_layers=(4,), latent_dim=2)
print(loaded, "triton" in sys.modules and sys.modules["triton"] is None)
"""


def _run(setup: str, **env: str) -> str:
    environ = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    proc = subprocess.run(
        [sys.executable, "-c", _CHECK.format(setup=setup)],
        env={**environ, **env}, capture_output=True, text=True, timeout=120, check=True,
    )  # fmt: skip
    return proc.stdout.split()[-2] + " " + proc.stdout.split()[-1]


def test_triton_is_blocked_only_when_mesa_llvm_is_loaded() -> None:
    osmesa = _run("import mujoco", MUJOCO_GL="osmesa", PYOPENGL_PLATFORM="osmesa")
    if osmesa.startswith("False"):
        pytest.skip("this machine's MuJoCo loads no OSMesa (libosmesa6 missing)")
    assert osmesa == "True True"  # Mesa's LLVM loaded first: triton kept out, no crash
    assert _run("") == "False False"  # no rendering: nothing changed
