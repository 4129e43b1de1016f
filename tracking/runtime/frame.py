"""The unit of data between a camera and the tracker: one aligned RGB-D frame with its timestamp, and its crops."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from synth_data.sensor.intrinsics import Intrinsics


@dataclass
class Frame:
    """One RGB-D frame, depth aligned to colour.

    ``index`` is the source's frame number (a gap means frames were dropped); ``t`` the capture time in
    seconds (the device's hardware clock where it has one); ``rgb`` (H, W, 3) uint8; ``depth`` (H, W)
    float32 metres with 0 where there is no return; ``intrinsics`` those of the colour image.
    """

    index: int
    t: float
    rgb: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics


def crop_frame(frame: Frame, window: tuple[float, float, float], out_px: int) -> tuple[np.ndarray, np.ndarray]:
    """The square window (x0, y0, side) of a frame resampled to out_px: RGB bilinear, depth nearest."""
    x0, y0, side = window
    s = side / out_px
    M = np.array([[s, 0.0, x0 + 0.5 * s - 0.5], [0.0, s, y0 + 0.5 * s - 0.5]])
    flags = cv2.WARP_INVERSE_MAP
    rgb = cv2.warpAffine(frame.rgb, M, (out_px, out_px), flags=cv2.INTER_LINEAR | flags,
                         borderMode=cv2.BORDER_CONSTANT)
    depth = cv2.warpAffine(frame.depth, M, (out_px, out_px), flags=cv2.INTER_NEAREST | flags,
                           borderMode=cv2.BORDER_CONSTANT)
    return rgb, depth
