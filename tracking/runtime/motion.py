"""Motion plausibility of a track: an object held in a hand does not spin at hundreds of degrees a second.

A track that ICP and the network drag off the object (a finger sweeping through the view during a regrasp, a
face that depth alone cannot pin) can keep a fair depth agreement while its rotation runs away, the Kalman
filter's velocity feeding the next frame's prior. Seen over a short window of output poses, such a track turns
far faster than in-hand motion does: the dry runs' tracks turn at most about 130 deg/s over 5 frames, a
runaway at 240-1800 deg/s. :class:`MotionWindow` keeps the last poses and says how fast the track turns; the
tracker counts a frame whose window turns faster than its bound as bad, and re-initializes from the pose at the
start of the window (:meth:`MotionWindow.oldest`), the last one before the runaway.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from tracking.offline.metrics import re


class MotionWindow:
    """The last ``frames`` output poses (time s, 4x4) of a track and how fast it turns over them."""

    def __init__(self, frames: int) -> None:
        if frames < 2:
            raise ValueError(f"MotionWindow needs at least 2 frames, got {frames}")
        self.poses: deque[tuple[float, np.ndarray]] = deque(maxlen=frames)

    def clear(self) -> None:
        """Forget every pose (after an initialization or a re-initialization)."""
        self.poses.clear()

    def push(self, t: float, T: np.ndarray) -> float:
        """Add the pose at time ``t`` (s); return the track's angular speed (rad/s) from the window's oldest pose
        to this one: 0 until the window is full (a rate over a frame or two after a start is one correction's
        noise, e.g. 3 deg settled in the frame after a re-initialization) or when no time has passed."""
        self.poses.append((float(t), np.array(T, float)))
        t0, T0 = self.poses[0]
        dt = float(t) - t0
        if len(self.poses) < (self.poses.maxlen or 0) or dt <= 0.0:
            return 0.0
        return math.radians(re(T0[:3, :3], np.asarray(T, float)[:3, :3])) / dt

    def oldest(self) -> tuple[float, np.ndarray] | None:
        """The window's oldest (time s, pose), None when empty."""
        return self.poses[0] if self.poses else None
