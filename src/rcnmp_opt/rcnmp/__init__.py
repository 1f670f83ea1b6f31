"""The RC-NMP method (paper section III): model, operators, replay buffer, the optimizer."""
