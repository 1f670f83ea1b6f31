"""Baseline optimizers behind the same ask/tell interface as :class:`rcnmp_opt.RCNMPOptimizer`.

==========  =========================================  ==============================
class       reference                                  search space
==========  =========================================  ==============================
``REPS``    Peters, Mülling, Altün 2010                RBF weights (shared basis)
``DREPS``   Colomé, Torras 2017 (a reconstruction)     RBF weights (shared basis)
``ACNMP``   Akbulut et al. 2020                        CNMP output + spline noise
``CNMP``    Seker et al. 2019                          CNMP output + spline noise
``CMAES``   Hansen 2016, through pycma                 RBF weights (shared basis)
``PPO``     Schulman et al. 2017, through SB3          RBF weights (shared basis)
==========  =========================================  ==============================
"""

from __future__ import annotations

from rcnmp_opt.baselines.acnmp import ACNMP
from rcnmp_opt.baselines.acnmp import ACNMPConfig as ACNMPConfig
from rcnmp_opt.baselines.cmaes import CMAES
from rcnmp_opt.baselines.cmaes import CMAESConfig as CMAESConfig
from rcnmp_opt.baselines.cnmp import CNMP
from rcnmp_opt.baselines.cnmp import CNMPConfig as CNMPConfig
from rcnmp_opt.baselines.dreps import DREPS
from rcnmp_opt.baselines.dreps import DREPSConfig as DREPSConfig
from rcnmp_opt.baselines.ppo import PPO
from rcnmp_opt.baselines.ppo import PPOConfig as PPOConfig
from rcnmp_opt.baselines.reps import REPS
from rcnmp_opt.baselines.reps import REPSConfig as REPSConfig

__all__ = ["ACNMP", "CMAES", "CNMP", "DREPS", "PPO", "REPS"]
