"""The Model Q's geometry the scenes draw, read from the hand's parameter file, hand/modelq_params.toml.

The hand's numbers live once, in that file. synth_data imports nothing of the hand package (DESIGN.md's
layering), so it reads the file as data, by path (qgait.params.HAND_PARAMS_FILE, next to the packages in a
checkout and after ``pip install`` alike), and takes from it only what it draws: the finger links' length,
width and thickness (``[finger]``) and where each finger's base stands on the palm (``[[fingers]]``); the
hand's own loader (hand.modelq.description) checks the whole file.

The scenes' fingers are these links: a training pair's fingertip occluders are distal links
(synth_data.scene.clutter.finger_model), and a sequence's four fingers leave the object's surface along a
distal link toward their bases, at the file's radii from the palm centre (synth_data.scene.hand_scene).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from qgait.config import build_dataclass, read_toml
from qgait.errors import InputError
from qgait.params import HAND_PARAMS_FILE

FINGER_ACTUATORS = (1, 1, 3, 4)
"""Actuators of the file's four fingers, in its order: the coupled pair, then fingers 3 and 4 (the order of
synth_data.scene.motion.FINGERS)."""


@dataclass(frozen=True)
class Link:
    """A finger link's shape (m): the distal link's length, and the width and thickness of both links."""

    distal_link_m: float
    link_width_m: float
    link_thickness_m: float


@dataclass(frozen=True)
class _Base:
    """Of one ``[[fingers]]`` entry: its actuator and its base position in the hand frame (m)."""

    actuator: int
    base_xyz_m: tuple[float, float, float]


@dataclass(frozen=True)
class HandGeometry:
    """The links, and each finger's base: its distance from the palm centre (m), in the file's finger order."""

    link: Link
    base_radius_m: tuple[float, float, float, float]
    source: str = ""

    @property
    def palm_half_m(self) -> float:
        """Half the palm's width (m): its farthest finger bases stand at its edge."""
        return max(self.base_radius_m)


def load_hand_geometry(path: str | Path | None = None) -> HandGeometry:
    """The scenes' hand geometry from a Model Q parameter file (default: hand/modelq_params.toml); InputError
    names the file and the missing or mistyped key."""
    path = Path(path) if path is not None else HAND_PARAMS_FILE
    data = read_toml(path)

    def subset(cls, table: dict, section: str):
        keys = cls.__dataclass_fields__
        return build_dataclass(cls, {k: v for k, v in table.items() if k in keys}, source=path, section=section)

    link = subset(Link, data.get("finger", {}), "finger")
    bases = [subset(_Base, f, "fingers") for f in data.get("fingers", [])]
    if tuple(b.actuator for b in bases) != FINGER_ACTUATORS:
        raise InputError(f"{path}: [[fingers]] must be the coupled pair, then fingers 3 and 4 (actuators "
                         f"{list(FINGER_ACTUATORS)}), got actuators {[b.actuator for b in bases]}")
    radii = tuple(math.hypot(b.base_xyz_m[0], b.base_xyz_m[1]) for b in bases)
    return HandGeometry(link=link, base_radius_m=radii, source=str(path))

HAND = load_hand_geometry()
"""The hand of hand/modelq_params.toml, as the scenes draw it."""
