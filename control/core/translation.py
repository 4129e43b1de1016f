"""Translation planning (paper Alg. 2): one greedy single-axis step toward a goal position.

The Model Q translates the object along the hand y axis (antagonistic finger motion) and z axis (squeeze and
regrasp) only; x translation is impossible and is never commanded. Positions are hand-frame metres.
The x component of the error is therefore ignored here: :func:`yz_translation_error` measures the error on the
controllable axes (y, z) and :func:`uncontrollable_offset` reports the part that no action can remove.
"""

from __future__ import annotations

import math

import numpy as np

from hand.modelq.modes import ModeAction

#: hand-frame axes the Model Q can translate along, with their modes
CONTROLLABLE_AXES: tuple[tuple[int, str], ...] = ((1, "trans_y"), (2, "trans_z"))


def yz_translation_error(t: np.ndarray, t_goal: np.ndarray) -> float:
    """Euclidean distance (m) from ``t`` to ``t_goal`` over the controllable axes y and z."""
    d = np.asarray(t_goal, float) - np.asarray(t, float)
    return math.hypot(float(d[1]), float(d[2]))


def uncontrollable_offset(t: np.ndarray, t_goal: np.ndarray) -> float:
    """Signed x offset (m) ``t_goal_x - t_x``, which the Model Q cannot correct."""
    return float(np.asarray(t_goal, float)[0] - np.asarray(t, float)[0])


def translation_step(t: np.ndarray, t_goal: np.ndarray, sigma_T: float, tau_T: float) -> ModeAction | None:
    """Algorithm 2: the next translation action from ``t`` toward ``t_goal`` (3-vectors, m, hand frame).

    Returns None when the controllable error is already within ``tau_T`` (m). Otherwise picks the
    controllable axis (y or z) with the largest absolute error and steps along it by the error, capped at
    ``sigma_T`` (m), so a step never overshoots the goal on that axis.
    """
    if not sigma_T > 0.0:
        raise ValueError(f"sigma_T must be > 0 m, got {sigma_T!r}")
    if yz_translation_error(t, t_goal) <= tau_T:
        return None
    d = np.asarray(t_goal, float) - np.asarray(t, float)
    axis, mode = max(CONTROLLABLE_AXES, key=lambda am: abs(float(d[am[0]])))
    e = float(d[axis])
    return ModeAction(mode, math.copysign(min(abs(e), sigma_T), e))
