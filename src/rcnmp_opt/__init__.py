"""rcnmp_opt: reward-conditioned trajectory optimization with an ask/tell loop.

Importing the package registers the ``rcnmp/...`` Gymnasium environments and nothing heavier:
the public names below are imported on first use, so ``import rcnmp_opt`` (and an environment
made from it) loads neither torch nor scipy.

Layout (``docs/architecture.md``):

- :mod:`rcnmp_opt.core`: the ask/tell protocol every optimizer follows, configs, checkpoints,
  rollouts, the shared RBF trajectory basis;
- :mod:`rcnmp_opt.rcnmp`: the RC-NMP method (model, operators, replay buffer, optimizer);
- :mod:`rcnmp_opt.baselines`: REPS, DREPS, ACNMP, CNMP, CMA-ES, PPO;
- :mod:`rcnmp_opt.envs`: the episodic environments;
- :mod:`rcnmp_opt.running`: runs, sweeps, run folders, results and figures;
- :mod:`rcnmp_opt.cli`: the ``rcnmp-opt`` command.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import rcnmp_opt.envs as envs  # registers the environments (light: no torch)
from rcnmp_opt.core.lazy import lazy_names

if TYPE_CHECKING:
    from rcnmp_opt.core.checkpoint import CheckpointError
    from rcnmp_opt.core.optimizer import BaseOptimizer, Candidate, OptimizeResult
    from rcnmp_opt.core.rollout import RolloutResult, rollout
    from rcnmp_opt.rcnmp.config import RCNMPConfig
    from rcnmp_opt.rcnmp.optimizer import RCNMPOptimizer
    from rcnmp_opt.running.runner import RunResult, optimize

__all__ = [
    "BaseOptimizer",
    "Candidate",
    "CheckpointError",
    "OptimizeResult",
    "RCNMPConfig",
    "RCNMPOptimizer",
    "RolloutResult",
    "RunResult",
    "envs",
    "optimize",
    "rollout",
]

__version__ = "0.1.0.dev0"

# Public name -> defining module, imported on first access.
_LAZY = {
    "BaseOptimizer": "rcnmp_opt.core.optimizer",
    "Candidate": "rcnmp_opt.core.optimizer",
    "OptimizeResult": "rcnmp_opt.core.optimizer",
    "CheckpointError": "rcnmp_opt.core.checkpoint",
    "RolloutResult": "rcnmp_opt.core.rollout",
    "rollout": "rcnmp_opt.core.rollout",
    "RCNMPConfig": "rcnmp_opt.rcnmp.config",
    "RCNMPOptimizer": "rcnmp_opt.rcnmp.optimizer",
    "RunResult": "rcnmp_opt.running.runner",
    "optimize": "rcnmp_opt.running.runner",
}


__getattr__, __dir__ = lazy_names(globals(), _LAZY)
