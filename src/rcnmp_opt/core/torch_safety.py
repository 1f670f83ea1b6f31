"""Keep torch from crashing in a process that renders offscreen with Mesa (OSMesa, llvmpipe).

PyOpenGL loads Mesa's libOSMesa with its LLVM (``libLLVM-*.so``) into the process's global
symbol scope; MuJoCo does so at import when ``MUJOCO_GL=osmesa``. The torch wheels that
``pip install torch`` resolves by default (CUDA builds) ship triton, whose ``libtriton.so``
carries its own copy of LLVM: loaded after Mesa's, its static constructors bind to Mesa's LLVM
symbols and the process dies with a segmentation fault. torch loads triton when ``torch._dynamo``
is first imported, which constructing a ``torch.optim.Adam`` does.

:func:`avoid_llvm_clash` runs before this package constructs an optimizer: when Mesa's LLVM is
already loaded and triton is not, it makes triton unimportable for this process
(``sys.modules["triton"] = None``), so torch runs without it (eager CPU and CUDA training do not
use triton; only ``torch.compile`` GPU kernels do) instead of crashing. Loaded in the other
order (triton first), the two coexist, and nothing is changed.
"""

from __future__ import annotations

import sys

__all__ = ["avoid_llvm_clash", "mesa_llvm_loaded"]


def mesa_llvm_loaded() -> bool:
    """Whether a shared ``libLLVM`` (Mesa's) is mapped into this process (Linux only)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        with open("/proc/self/maps") as f:
            return any("/libLLVM" in line for line in f)
    except OSError:
        return False


def avoid_llvm_clash() -> bool:
    """Block triton for this process when loading it now would crash (see the module
    docstring); True when it blocked it."""
    if "triton" in sys.modules or "torch._dynamo" in sys.modules:
        return False  # already loaded (and alive): the order is safe
    if not mesa_llvm_loaded():
        return False
    sys.modules["triton"] = None  # type: ignore[assignment]  # import triton -> ImportError
    return True
