"""Pybullet intersection simulator node and its pure simulation core."""
