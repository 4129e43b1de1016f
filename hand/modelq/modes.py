"""The mode vocabulary shared by control and the hand: a ``ModeAction`` is one gait primitive.

Modes are defined in the HAND frame (see DESIGN.md): ``rot_x`` is an extrinsic rotation of the object about
the hand x axis (roll, finger pushing), ``rot_z`` about the hand z axis (yaw, palm rotary), ``trans_y`` a
translation along hand y (antagonistic finger motion) and ``trans_z`` along hand z (squeeze and regrasp).
Steps are signed: radians for rotations, metres for translations. The Model Q has no x translation mode.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

ROTATION_MODES: tuple[str, ...] = ("rot_x", "rot_z")
TRANSLATION_MODES: tuple[str, ...] = ("trans_y", "trans_z")
MODES: tuple[str, ...] = ROTATION_MODES + TRANSLATION_MODES

#: hand-frame axis index (0 = x, 1 = y, 2 = z) of each mode
MODE_AXIS: dict[str, int] = {"rot_x": 0, "rot_z": 2, "trans_y": 1, "trans_z": 2}


@dataclass(frozen=True)
class ModeAction:
    """One commanded mode step: ``mode`` in MODES, ``step`` signed (rad for rot_*, m for trans_*)."""

    mode: str
    step: float

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            if self.mode == "trans_x":
                raise ValueError(
                    f"mode {self.mode!r} is impossible: the Model Q cannot translate along x; "
                    f"use one of {MODES}")
            raise ValueError(
                f"unknown mode {self.mode!r}: expected one of {MODES} "
                "(the Model Q cannot translate along x)")
        step = float(self.step)
        if not math.isfinite(step):
            raise ValueError(f"step of mode {self.mode!r} must be finite, got {self.step!r}")
        object.__setattr__(self, "step", step)

    @property
    def is_rotation(self) -> bool:
        """True for rot_x / rot_z (step in rad), False for translations (step in m)."""
        return self.mode in ROTATION_MODES

    @property
    def axis(self) -> int:
        """Hand-frame axis index (0 = x, 1 = y, 2 = z) the mode acts about or along."""
        return MODE_AXIS[self.mode]
