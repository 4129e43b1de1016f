"""Pinhole camera intrinsics (OpenCV convention: x right, y down, z forward; pixel centres at integers)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """A pinhole camera: focal lengths and principal point in pixels, image size in pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def K(self) -> np.ndarray:
        """The 3x3 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int) -> Intrinsics:
        """Intrinsics from a 3x3 camera matrix (skew must be zero) and an image size in pixels."""
        K = np.asarray(K, dtype=float).reshape(3, 3)
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height))

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Pixel coordinates (N, 2) of camera-frame points (N, 3) in metres; z must be positive."""
        p = np.asarray(points_cam, dtype=float)
        return np.stack([self.fx * p[:, 0] / p[:, 2] + self.cx, self.fy * p[:, 1] / p[:, 2] + self.cy], axis=1)

    def crop(self, x0: float, y0: float, size_px: float, out_px: int) -> Intrinsics:
        """Intrinsics of a square window [x0, x0+size) x [y0, y0+size) resampled to out_px x out_px pixels."""
        s = out_px / size_px
        return Intrinsics(self.fx * s, self.fy * s, (self.cx - x0 + 0.5) * s - 0.5, (self.cy - y0 + 0.5) * s - 0.5,
                          out_px, out_px)


D415_640x480 = Intrinsics(fx=615.0, fy=615.0, cx=319.5, cy=239.5, width=640, height=480)
"""Typical colour-stream intrinsics of a RealSense D415 at 640x480 (69 x 42 degree field of view)."""
