"""The ask/tell protocol shared by every optimizer: base class, configs, checkpoints, rollouts."""
