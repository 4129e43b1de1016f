"""The unit of data between a camera and the tracker: one aligned RGB-D frame with its timestamp."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from synth_data.intrinsics import Intrinsics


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
