"""Baseline optimizers behind the same ask/tell interface as :class:`rcnmp_opt.RCNMPOptimizer`.

==========  =========================================  ==============================
class       reference                                  search space
==========  =========================================  ==============================
``REPS``    Peters, Mülling, Altün 2010                RBF weights (shared basis)
``DREPS``   Colomé, Torras 2017 (a reconstruction)     RBF weights (shared basis)
``ACNMP``   Akbulut et al. 2020                        CNMP output + spline noise
``CNMP``    Seker et al. 2019                          CNMP output + spline noise
``CMAES``   Hansen 2016, through pycma                 RBF weights (shared basis)
``BO``      Jones et al. 1998 (GP-EI), through Optuna  RBF weights (shared basis)
``PPO``     Schulman et al. 2017, through SB3          RBF weights (shared basis)
==========  =========================================  ==============================

Each class is imported on first use, so ``from rcnmp_opt.baselines import CMAES`` loads neither
torch nor stable-baselines3, and ``from rcnmp_opt.baselines import BO`` loads Optuna but not
torch (its GP sampler imports torch at the first ``ask`` that fits a GP).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from rcnmp_opt.core.lazy import lazy_names

if TYPE_CHECKING:
    from rcnmp_opt.baselines.acnmp import ACNMP, ACNMPConfig
    from rcnmp_opt.baselines.bo import BO, BOConfig
    from rcnmp_opt.baselines.cmaes import CMAES, CMAESConfig
    from rcnmp_opt.baselines.cnmp import CNMP, CNMPConfig
    from rcnmp_opt.baselines.dreps import DREPS, DREPSConfig
    from rcnmp_opt.baselines.ppo import PPO, PPOConfig
    from rcnmp_opt.baselines.reps import REPS, REPSConfig

__all__ = [
    "ACNMP",
    "BO",
    "CMAES",
    "CNMP",
    "DREPS",
    "PPO",
    "REPS",
    "ACNMPConfig",
    "BOConfig",
    "CMAESConfig",
    "CNMPConfig",
    "DREPSConfig",
    "PPOConfig",
    "REPSConfig",
]

_LAZY = {name: f"rcnmp_opt.baselines.{name.removesuffix('Config').lower()}" for name in __all__}


__getattr__, __dir__ = lazy_names(globals(), _LAZY)
