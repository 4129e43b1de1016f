"""How an imperfect grasp moves a held object: the one model of an imperfect gaiting hand (pure draws).

A finger gait moves the object by what its fingers do (the kinematics), but not exactly:

- each motion of the object by the fingers has one ``gain`` (achieved / kinematic motion) drawn from
  ``gain_range``; with probability ``slip_prob`` it slips instead: the gain comes from ``slip_gain`` and a jolt
  (``slip_rot`` rad, ``slip_trans`` m, RMS norms) is added;
- it drifts: about the axes the motion does not control (all three for a translation) with per-axis standard
  deviation ``drift_rot_frac`` x |rotation| + ``drift_rot_abs`` (rad), and in position by ``drift_trans`` (m,
  per axis, x included, which no Model Q mode can correct);
- whenever a finger (re)takes the object (a contact switch) the object jumps: a rotation of ``switch_deg``
  degrees (uniform) about a random axis, and a shift of ``switch_trans`` m (RMS norm).

Used by hand.worlds.kinematic (per motion of the object between two actuator targets), by the tests' fake hand
(control.loop.fakes, per mode action, without contact switches) and, for its regrasp jumps, by
synth_data.scene.motion. Every draw comes from the Generator passed in, in a fixed order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class GraspNoise:
    """How imperfectly a grasp moves the object (SI units: rad, m; ``switch_deg`` in degrees); see the module
    docstring."""

    gain_range: tuple[float, float] = (0.8, 1.2)
    drift_rot_frac: float = 0.03
    drift_rot_abs: float = math.radians(0.2)
    drift_trans: float = 0.0002
    slip_prob: float = 0.02
    slip_gain: tuple[float, float] = (0.0, 0.3)
    slip_rot: float = math.radians(2.0)
    slip_trans: float = 0.001
    switch_deg: tuple[float, float] = (0.5, 2.5)
    switch_trans: float = 0.0003

    def __post_init__(self) -> None:
        for name in ("gain_range", "slip_gain", "switch_deg"):
            lo, hi = (float(v) for v in getattr(self, name))
            if not 0.0 <= lo <= hi:
                raise ValueError(f"{type(self).__name__}.{name} must be 0 <= lo <= hi, got {getattr(self, name)!r}")
            object.__setattr__(self, name, (lo, hi))
        if not 0.0 <= self.slip_prob <= 1.0:
            raise ValueError(f"{type(self).__name__}.slip_prob must be in [0, 1], got {self.slip_prob!r}")
        for name in ("drift_rot_frac", "drift_rot_abs", "drift_trans", "slip_rot", "slip_trans", "switch_trans"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"{type(self).__name__}.{name} must be >= 0, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class MotionNoise:
    """One motion's imperfection: its gain, whether it slipped, the drift (hand-frame rotation vector, rad, and
    shift, m) and the slip's jolt (zero unless it slipped)."""

    gain: float
    slip: bool
    drift_rotvec: np.ndarray
    drift_trans: np.ndarray
    jolt_rotvec: np.ndarray
    jolt_trans: np.ndarray


def draw_motion(rng: np.random.Generator, noise: GraspNoise, rotation_rad: float,
                controlled_axis: int | None) -> MotionNoise:
    """The imperfection of one motion that turns the object by ``rotation_rad`` (rad; 0 for a translation)
    about hand axis ``controlled_axis`` (0 x, 1 y, 2 z; None for a translation: drift about every axis)."""
    slip = bool(rng.random() < noise.slip_prob)
    gain = float(rng.uniform(*(noise.slip_gain if slip else noise.gain_range)))
    sd = noise.drift_rot_frac * abs(float(rotation_rad)) + noise.drift_rot_abs
    drift_rv = rng.normal(0.0, sd, 3)
    if controlled_axis is not None:
        drift_rv[controlled_axis] = 0.0
    drift_t = rng.normal(0.0, noise.drift_trans, 3)
    jolt_rv, jolt_t = np.zeros(3), np.zeros(3)
    if slip:
        jolt_rv = rng.normal(0.0, noise.slip_rot / math.sqrt(3.0), 3)
        jolt_t = rng.normal(0.0, noise.slip_trans / math.sqrt(3.0), 3)
    return MotionNoise(gain, slip, drift_rv, drift_t, jolt_rv, jolt_t)


def regrasp_jump(rng: np.random.Generator, deg_range: tuple[float, float]) -> tuple[np.ndarray, float]:
    """A contact switch's rotation jump: a random unit axis (hand frame) and an angle (rad) drawn uniformly
    from ``deg_range`` (degrees)."""
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    return axis, float(np.radians(rng.uniform(*deg_range)))


def draw_switch_jump(rng: np.random.Generator, noise: GraspNoise) -> tuple[np.ndarray, np.ndarray]:
    """The jump when a finger (re)takes the object: a hand-frame rotation vector (rad) and a shift (m)."""
    axis, angle = regrasp_jump(rng, noise.switch_deg)
    return axis * angle, rng.normal(0.0, noise.switch_trans / math.sqrt(3.0), 3)
