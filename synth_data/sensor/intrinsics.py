"""Pinhole camera intrinsics (OpenCV convention: x right, y down, z forward; pixel centres at integers), and the
D415's own, read from the camera parameter file (synth_data/sensor/d415_camera.toml, its ``[intrinsics]``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from qgait.config import build_dataclass, read_toml

CAMERA_FILE = Path(__file__).resolve().with_name("d415_camera.toml")
"""The camera parameter file (package data): the D415's colour intrinsics and its placement, T_cam_hand."""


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


def load_intrinsics(path: str | Path | None = None) -> Intrinsics:
    """The ``[intrinsics]`` table of a camera parameter file (default: CAMERA_FILE); InputError names a bad key."""
    path = Path(path) if path is not None else CAMERA_FILE
    data = read_toml(path)
    return build_dataclass(Intrinsics, data.get("intrinsics", {}), source=path, section="intrinsics")


D415_640x480 = load_intrinsics()
"""The D415's colour-stream intrinsics at 640x480, as the camera parameter file gives them."""
