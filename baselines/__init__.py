"""Baseline optimizers behind the same ask/tell interface as :class:`rcnmp_opt.RCNMPOptimizer`."""
