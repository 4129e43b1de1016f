"""Rotation helpers for the planners: elementary rotations about the hand axes and rotation distances.

All angles are in radians; rotations are 3x3 float64 matrices (``R_hand_obj`` for object orientations).
Elementary rotations ``R_x``/``R_z`` are built from cos/sin directly because the planners call them in tight
vectorized loops; tests check them against ``scipy.spatial.transform.Rotation``. Anything involving
quaternions or Euler extraction goes through scipy's ``Rotation``.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

TWO_PI = 2.0 * math.pi


def wrap_angle(a: float | np.ndarray) -> float | np.ndarray:
    """Wrap an angle (rad, scalar or array) into the half-open interval (-pi, pi]."""
    w = np.mod(-np.asarray(a, dtype=float) + math.pi, TWO_PI)  # in [0, 2pi)
    out = math.pi - w  # in (-pi, pi]
    return float(out) if np.ndim(out) == 0 else out


def R_x(a: float | np.ndarray) -> np.ndarray:
    """Rotation matrix about the hand x axis by angle ``a`` (rad); an array of N angles gives (N, 3, 3)."""
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    out = np.zeros(a.shape + (3, 3))
    out[..., 0, 0] = 1.0
    out[..., 1, 1] = c
    out[..., 1, 2] = -s
    out[..., 2, 1] = s
    out[..., 2, 2] = c
    return out


def R_z(a: float | np.ndarray) -> np.ndarray:
    """Rotation matrix about the hand z axis by angle ``a`` (rad); an array of N angles gives (N, 3, 3)."""
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    out = np.zeros(a.shape + (3, 3))
    out[..., 0, 0] = c
    out[..., 0, 1] = -s
    out[..., 1, 0] = s
    out[..., 1, 1] = c
    out[..., 2, 2] = 1.0
    return out


def R_axis(axis: str, a: float) -> np.ndarray:
    """Rotation matrix about hand axis ``axis`` ('x', 'y' or 'z') by ``a`` (rad)."""
    if axis == "x":
        return R_x(a)
    if axis == "z":
        return R_z(a)
    if axis == "y":
        return Rotation.from_rotvec([0.0, a, 0.0]).as_matrix()
    raise ValueError(f"unknown axis {axis!r}: expected 'x', 'y' or 'z'")


def geodesic_angle(R_a: np.ndarray, R_b: np.ndarray) -> float | np.ndarray:
    """Geodesic distance on SO(3): the angle (rad, in [0, pi]) of the rotation ``R_a^T R_b``.

    Accepts (3, 3) or stacked (N, 3, 3) inputs (broadcast). Computed through scipy's quaternion
    ``magnitude`` rather than ``acos(trace)`` so that it stays accurate to ~1e-15 rad near zero.
    """
    R_rel = np.matmul(np.swapaxes(np.asarray(R_a, float), -1, -2), np.asarray(R_b, float))
    mag = Rotation.from_matrix(R_rel.reshape(-1, 3, 3)).magnitude()
    return float(mag[0]) if R_rel.ndim == 2 else mag.reshape(R_rel.shape[:-2])


def rpy(R: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (rad) of ``R`` with ``R = R_z(yaw) R_y(pitch) R_x(roll)`` (extrinsic x-y-z)."""
    return Rotation.from_matrix(np.asarray(R, float)).as_euler("xyz")


def dist_R(R_a: np.ndarray, R_b: np.ndarray) -> float | np.ndarray:
    """The paper's rotation distance: L2 norm of the wrapped roll-pitch-yaw difference (rad).

    Each of the three angle differences is wrapped into (-pi, pi] before taking the norm. It is not a metric
    on SO(3) (it depends on the Euler chart and misbehaves near pitch = +-pi/2); the planners here use the
    geodesic angle for their guarantees and keep this one for comparison with the paper.
    """
    d = wrap_angle(rpy(R_a) - rpy(R_b))
    return np.linalg.norm(d, axis=-1) if np.ndim(d) > 1 else float(np.linalg.norm(d))


def chord_of_angle(angle: float) -> float:
    """Frobenius distance ``||R_a - R_b||_F`` of rotations ``angle`` (rad) apart: 2 sqrt(2) sin(angle/2)."""
    return 2.0 * math.sqrt(2.0) * math.sin(0.5 * angle)


def angle_of_chord(chord: float | np.ndarray) -> float | np.ndarray:
    """Inverse of :func:`chord_of_angle`: rotation angle (rad) from a Frobenius distance."""
    c = np.clip(np.asarray(chord, float) / (2.0 * math.sqrt(2.0)), 0.0, 1.0)
    out = 2.0 * np.arcsin(c)
    return float(out) if np.ndim(out) == 0 else out


def random_rotations(n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` rotation matrices (n, 3, 3) drawn uniformly (Haar) on SO(3) from ``rng``."""
    return Rotation.random(n, rng=rng).as_matrix()


def small_rotation(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (rad, axis times angle) expressed in the hand frame."""
    return Rotation.from_rotvec(np.asarray(rotvec, float)).as_matrix()


def rotvec_between(R_from: np.ndarray, R_to: np.ndarray) -> np.ndarray:
    """Rotation vector (rad, hand frame) of the extrinsic rotation ``R_to R_from^T`` taking R_from to R_to."""
    return Rotation.from_matrix(np.asarray(R_to, float) @ np.asarray(R_from, float).T).as_rotvec()
