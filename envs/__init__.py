"""Episodic Gymnasium environments that score whole trajectories (registered as ``rcnmp/...``)."""
