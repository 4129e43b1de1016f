"""Small 3-vector helpers for per-pose geometry, where numpy's general routines cost more in call overhead
than the arithmetic (a few microseconds each, many times per training pair)."""

from __future__ import annotations

import numpy as np

__all__ = ["cross3"]


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The cross product a x b of two 3-vectors (float64 (3,)), bit for bit what np.cross gives."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])
