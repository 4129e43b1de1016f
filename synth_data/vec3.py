"""Small 3-vector and rotation helpers for per-pose geometry, where numpy's and scipy's general routines cost
more in call overhead than the arithmetic (a few to tens of microseconds each, many times per training pair).
Plain Python floats inside; float64 numpy arrays out."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["cross3", "norm3", "random_rotation", "rotvec_matrix"]


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The cross product a x b of two 3-vectors (float64 (3,)), bit for bit what np.cross gives."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def norm3(v: np.ndarray) -> float:
    """The Euclidean length of a 3-vector."""
    x, y, z = float(v[0]), float(v[1]), float(v[2])
    return math.sqrt(x * x + y * y + z * z)


def rotvec_matrix(rotvec: np.ndarray) -> np.ndarray:
    """The rotation matrix (3, 3) float64 of a rotation vector (axis times angle, radians), by Rodrigues'
    formula R = I + sin(a)/a K + (1 - cos(a))/a^2 K^2 (K the cross-product matrix of the vector; Taylor
    series of both factors below 1e-4 rad). Agrees with scipy's Rotation.from_rotvec to about 1e-15."""
    x, y, z = float(rotvec[0]), float(rotvec[1]), float(rotvec[2])
    a2 = x * x + y * y + z * z
    if a2 < 1e-8:
        s, c = 1.0 - a2 / 6.0, 0.5 - a2 / 24.0
    else:
        a = math.sqrt(a2)
        s, c = math.sin(a) / a, (1.0 - math.cos(a)) / a2
    xy, xz, yz = c * x * y, c * x * z, c * y * z
    return np.array([[1.0 - c * (y * y + z * z), xy - s * z, xz + s * y],
                     [xy + s * z, 1.0 - c * (x * x + z * z), yz - s * x],
                     [xz - s * y, yz + s * x, 1.0 - c * (x * x + y * y)]])


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A rotation matrix (3, 3) float64 uniform on SO(3): the unit quaternion (x, y, z, w) of four standard
    normal draws, as scipy's Rotation.random(random_state=rng) draws it (the same draws give the same
    rotation, to about 1e-15)."""
    x, y, z, w = (float(v) for v in rng.standard_normal(4))
    n = 1.0 / math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x * n, y * n, z * n, w * n
    return np.array([[1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w)],
                     [2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w)],
                     [2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)]])
