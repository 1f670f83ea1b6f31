"""rcnmp_opt: reward-conditioned trajectory optimization with an ask/tell loop.

Importing the package registers the ``rcnmp/...`` Gymnasium environments.
"""

from __future__ import annotations

import rcnmp_opt.envs as envs  # noqa: F401  (registers the environments)
from rcnmp_opt.base import BaseOptimizer, Candidate, OptimizeResult
from rcnmp_opt.checkpoint import CheckpointError
from rcnmp_opt.optimizer import RCNMPConfig, RCNMPOptimizer
from rcnmp_opt.rollout import RolloutResult, rollout
from rcnmp_opt.runner import RunResult, optimize

__all__ = [
    "BaseOptimizer",
    "Candidate",
    "CheckpointError",
    "OptimizeResult",
    "RCNMPConfig",
    "RCNMPOptimizer",
    "RolloutResult",
    "RunResult",
    "optimize",
    "rollout",
]

__version__ = "0.1.0.dev0"
