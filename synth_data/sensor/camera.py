"""The camera parameter file: the D415's colour intrinsics and its fixed, calibrated pose ``T_cam_hand``.

``load_camera(path=None)`` reads synth_data/sensor/d415_camera.toml (or another file of the same tables): its
``[intrinsics]`` (pixels) and its ``[placement]``, where the camera stands relative to the hand: ``distance_m``
from the palm centre, ``elevation_deg`` above the palm plane, ``azimuth_deg`` from the hand x axis about z,
looking at the point ``target_height_m`` above the palm with the image's up along the hand's z. The sequences'
scene, the simulated camera and the demo take the camera from here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from qgait.config import build_dataclass, read_toml
from synth_data.sensor.intrinsics import CAMERA_FILE, Intrinsics, load_intrinsics


@dataclass(frozen=True)
class Placement:
    """Where the fixed camera stands relative to the hand frame (metres, degrees)."""

    distance_m: float
    elevation_deg: float
    azimuth_deg: float
    target_height_m: float


def look_at_T_cam_hand(placement: Placement) -> np.ndarray:
    """T_cam_hand (4x4, m) of a camera ``distance_m`` from the palm centre at the given elevation and azimuth,
    looking at the point ``target_height_m`` above the palm, image up = hand z up (OpenCV camera frame)."""
    el, az = np.radians(placement.elevation_deg), np.radians(placement.azimuth_deg)
    eye = placement.distance_m * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    z = np.array([0.0, 0.0, placement.target_height_m]) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T_hand_cam = np.eye(4)
    T_hand_cam[:3, :3] = np.stack([x, y, z], axis=1)
    T_hand_cam[:3, 3] = eye
    return np.linalg.inv(T_hand_cam)


@dataclass(frozen=True)
class Camera:
    """The camera of a parameter file: intrinsics, placement and the pose it gives, T_cam_hand (4x4, m)."""

    intrinsics: Intrinsics
    placement: Placement
    source: str = ""
    T_cam_hand: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        T = look_at_T_cam_hand(self.placement)
        T.setflags(write=False)
        object.__setattr__(self, "T_cam_hand", T)


def load_camera(path: str | Path | None = None) -> Camera:
    """The camera of a parameter file (default: synth_data/sensor/d415_camera.toml); InputError names a missing,
    unknown or mistyped key with its file and table."""
    path = Path(path) if path is not None else CAMERA_FILE
    placement = build_dataclass(Placement, read_toml(path).get("placement", {}), source=path, section="placement")
    return Camera(intrinsics=load_intrinsics(path), placement=placement, source=str(path))
