"""Simulated worlds behind the HandBackend port: the kinematic world (and the camera's view of its state)."""
