"""Running optimizers: the runner, evaluation backends, sweeps, run folders, results, plots."""
