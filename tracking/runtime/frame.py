"""The unit of data between a camera and the tracker: one aligned RGB-D frame with its timestamp, and its crops.

Crops are square windows sized in metres at the object, resampled to the network's resolution by
synth_data.sensor.resample (``bilinear`` or ``area``, as the model card names).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from synth_data.sensor.intrinsics import Intrinsics
from synth_data.sensor.resample import CROP_SCHEMES, LEGACY_SCHEME, resample_crop

__all__ = ["CROP_SCHEMES", "LEGACY_SCHEME", "Frame", "crop_frame", "resample_crop"]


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


def crop_frame(frame: Frame, window: tuple[float, float, float], out_px: int,
               scheme: str = LEGACY_SCHEME) -> tuple[np.ndarray, np.ndarray]:
    """The square window (x0, y0, side) of a frame resampled to out_px by ``scheme`` (default ``bilinear``: RGB
    bilinear, depth nearest, as the models trained before the schemes had names expect)."""
    return resample_crop(frame.rgb, frame.depth, window, out_px, scheme)
