"""control.run's goals: a cube face toward the camera, R P Y angles, a sequence of them, a final translation.

``parse_goals`` reads ``--goal`` (``B``, ``F,A,B``, ``0:90:0``, mixed) or ``--goal-rpy-deg``; ``goal_poses`` turns
them into hand-frame ``T_hand_obj`` goals at the start position, the last one translated (mm along y, z);
``face_rotation`` is the rotation that shows a lettered face to the camera, its letter upright. Bad goals raise
qgait.errors.InputError with the flag and what to write instead.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from qgait.errors import InputError


def face_rotation(letter: str, model, T_cam_hand: np.ndarray) -> np.ndarray:
    """R_hand_obj (3x3) that turns the cube's face ``letter`` toward the camera (outward normal along the
    camera's -z) with its letter upright in the image (its 'up' along the camera's -y), from the model's letter
    table (``model.info["letters"]``: normal and up in the object frame)."""
    letters = (getattr(model, "info", None) or {}).get("letters")
    if not letters:
        raise InputError(f"--goal {letter}: the object {model.name!r} has no lettered faces; face goals need the "
                         "builtin cube (--object cube), else give --goal-rpy-deg R P Y")
    if letter not in letters:
        raise InputError(f"--goal {letter}: no face {letter!r} on {model.name}; its faces are "
                         f"{', '.join(sorted(letters))}")
    n, up = np.array(letters[letter]["normal"], float), np.array(letters[letter]["up"], float)
    B_obj = np.stack([n, up, np.cross(n, up)], axis=1)
    n_cam, up_cam = np.array([0.0, 0.0, -1.0]), np.array([0.0, -1.0, 0.0])
    B_cam = np.stack([n_cam, up_cam, np.cross(n_cam, up_cam)], axis=1)
    R_cam_obj = B_cam @ B_obj.T
    return np.asarray(T_cam_hand, float)[:3, :3].T @ R_cam_obj


def parse_goals(text: str | None, rpy: list[float] | None) -> list[tuple[str, object]]:
    """The rotation goals of the flags: ('face', letter) or ('rpy', (r, p, y) deg), in order."""
    if text is not None and rpy is not None:
        raise InputError("give either --goal or --goal-rpy-deg, not both")
    if rpy is not None:
        return [("rpy", tuple(float(v) for v in rpy))]
    if text is None:
        return []
    goals: list[tuple[str, object]] = []
    for item in (s.strip() for s in text.split(",")):
        if not item:
            raise InputError(f"--goal {text!r}: an empty item; write faces like F,A,B or angles like 0:90:0")
        if ":" in item:
            try:
                vals = tuple(float(v) for v in item.split(":"))
            except ValueError:
                vals = ()
            if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
                raise InputError(f"--goal {item!r}: an orientation is three numbers R:P:Y in degrees")
            goals.append(("rpy", vals))
        else:
            goals.append(("face", item.upper()))
    return goals


def goal_poses(goals: list[tuple[str, object]], model, T_cam_hand: np.ndarray, T0: np.ndarray,
               translate_mm: tuple[float, float]) -> list[tuple[str, np.ndarray]]:
    """(label, T_hand_obj) for each goal: its rotation at the start position; the last one also translated by
    ``translate_mm`` (y, z); a translation alone keeps the start rotation."""
    if not goals:
        goals = [("start", None)]
    out = []
    for kind, value in goals:
        T = np.eye(4)
        if kind == "face":
            T[:3, :3], label = face_rotation(value, model, T_cam_hand), f"face {value}"
        elif kind == "rpy":
            T[:3, :3] = Rotation.from_euler("xyz", value, degrees=True).as_matrix()
            label = "rpy " + " ".join(f"{v:g}" for v in value)
        else:
            T[:3, :3], label = T0[:3, :3], "start orientation"
        T[:3, 3] = T0[:3, 3]
        out.append((label, T))
    dy, dz = translate_mm
    if dy or dz:
        out[-1][1][:3, 3] += np.array([0.0, dy, dz]) * 1e-3
        out[-1] = (out[-1][0] + f", then y {dy:+g} mm z {dz:+g} mm", out[-1][1])
    return out
