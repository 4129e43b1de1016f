"""Rotations in plain numpy for per-frame paths: the exponential and logarithm maps of SO(3) and the geodesic
interpolation between two rotations (rad; 3x3 matrices), each a few microseconds where scipy's Rotation costs
hundreds (its array checks dominate for one rotation at a time)."""

from __future__ import annotations

import numpy as np


def exp_so3(w: np.ndarray) -> np.ndarray:
    """The rotation matrix of a rotation vector (rad), Rodrigues' formula."""
    theta = float(np.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]))
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if theta < 1e-8:
        return np.eye(3) + K + 0.5 * (K @ K)
    return np.eye(3) + (np.sin(theta) / theta) * K + ((1.0 - np.cos(theta)) / theta**2) * (K @ K)


def log_so3(R: np.ndarray) -> np.ndarray:
    """The rotation vector (rad) of a rotation matrix (the inverse of exp_so3, angle in [0, pi])."""
    c = min(1.0, max(-1.0, 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)))
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    theta = float(np.arccos(c))
    if theta < 1e-6:
        return 0.5 * v
    if theta < np.pi - 1e-4:
        return (theta / (2.0 * np.sin(theta))) * v
    # near pi: the axis from the symmetric part (sin theta is too small to divide by)
    B = 0.5 * (R + R.T) - c * np.eye(3)
    axis = B[int(np.argmax(np.diag(B)))]
    axis = axis / np.linalg.norm(axis)
    if axis @ v < 0:
        axis = -axis
    return theta * axis


def slerp(R_a: np.ndarray, R_b: np.ndarray, s: float) -> np.ndarray:
    """The rotation a fraction ``s`` in [0, 1] of the way from ``R_a`` to ``R_b`` along the shorter geodesic
    (``R_a exp(s log(R_a^T R_b))``, as quaternion slerp gives it)."""
    R_a, R_b = np.asarray(R_a, float), np.asarray(R_b, float)
    return R_a @ exp_so3(float(s) * log_so3(R_a.T @ R_b))
