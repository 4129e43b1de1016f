"""Checks of what every CLI shares: output folders, files, hashes, numbers, poses, object sizes.

Each check either returns the value (converted where it says so) or raises :class:`qgait.errors.InputError`
with one line naming the flag, file or value and what to do, so a CLI that calls these before it writes
anything gets the project's promise (one ``error:`` line, exit code 2, nothing half-written) for free:

- :func:`output_folder` / :func:`output_file`: ``--out`` can be made and written (a folder not a file, or a file
  not a folder; not under an unwritable parent such as ``/proc``), probed without creating anything;
- :func:`input_file`: a file that exists, is a file and is not empty;
- :func:`sha256_file` / :func:`check_sha256`: the hash that ties a file to the record that names it (a shard to its
  data set's metadata, weights to their model card, a checkpoint to its record);
- :func:`number`: finite, and within bounds (positive, at least, at most, an integer);
- :func:`rigid_pose`: a 4x4 rigid transform in metres (finite, orthonormal, no reflection, last row 0 0 0 1) at a
  plausible distance from the camera, with a hint when the translation looks like millimetres;
- :func:`object_extent`: the largest extent of an object after its units, within what the renderer and the hand
  can hold, with a hint at the units it looks like.

This module imports no project package but qgait.errors: it knows numbers, paths and arrays, not what they mean.
"""

from __future__ import annotations

import hashlib
import math
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from qgait.errors import InputError

__all__ = ["MAX_POSE_DISTANCE_M", "MIN_POSE_DISTANCE_M", "OBJECT_EXTENT_M", "check_sha256", "input_file", "number",
           "object_extent", "output_file", "output_folder", "rigid_pose", "sha256_file"]

OBJECT_EXTENT_M = (0.002, 1.0)
"""Largest extent (metres) of an object after its units, whatever flags gave them: a hand-held object for the
Model Q is a few centimetres; outside 2 mm - 1 m the flags are wrong (a mesh in mm read as metres is 1000 times too
large, and the renderer's buffers grow with the square of the size)."""

MIN_POSE_DISTANCE_M = 0.05
MAX_POSE_DISTANCE_M = 5.0
"""Distance (metres) from the camera of a pose's origin that a tracker can see: the D415 returns depth from about
0.2 m to a few metres; an origin nearer than 5 cm or farther than 5 m is a wrong pose or wrong units."""

UNIT_NAMES = {1e-3: "millimetres", 1e-2: "centimetres"}


def output_folder(path: str | Path, flag: str = "--out") -> Path:
    """``path`` as an output folder that can be created and written: it is a folder or does not exist yet, and its
    nearest existing parent is a folder this process can create entries in (tested by making and removing an empty
    temporary folder there, so nothing is left behind and ``path`` itself is not created)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(f"{flag} {path} exists and is not a folder; give a folder (new or existing)")
    probe_in = path
    while not probe_in.exists():
        if probe_in.parent == probe_in:
            break
        probe_in = probe_in.parent
    if not probe_in.is_dir():
        raise InputError(f"{flag} {path}: {probe_in} is a file, so the folder cannot be created; choose another "
                         f"{flag}")
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".qgait-probe-", dir=probe_in))
    except OSError as exc:
        what = "cannot be written" if probe_in == path else f"cannot be created (in {probe_in})"
        raise InputError(f"{flag} {path}: the folder {what}: {exc.strerror or exc}; choose a folder you can "
                         "write to") from None
    return path


def output_file(path: str | Path, flag: str = "--out") -> Path:
    """``path`` as an output file that can be written: not a folder, and its folder can be created and written
    (:func:`output_folder`)."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{flag} {path} is a folder; give a file name (e.g. {path / 'result.json'})")
    output_folder(path.parent, flag)
    return path


def input_file(path: str | Path, what: str = "file", hint: str = "") -> Path:
    """``path`` as an existing, non-empty file; ``what`` names it in the message and ``hint`` says what to do."""
    path = Path(path)
    tail = f"; {hint}" if hint else ""
    if not path.exists():
        raise InputError(f"{path}: {what} not found{tail}")
    if not path.is_file():
        raise InputError(f"{path}: is a folder, not a {what}{tail}")
    if path.stat().st_size == 0:
        raise InputError(f"{path}: the {what} is empty{tail}")
    return path


def sha256_file(path: str | Path) -> str:
    """SHA-256 hex digest of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def check_sha256(path: str | Path, expected: str | list[str] | tuple[str, ...], record: str | Path,
                 fix: str) -> str:
    """The file's sha256 when it is ``expected`` (or one of them); else InputError naming the file, the ``record``
    that holds the hash, and ``fix`` (what to do)."""
    options = [expected] if isinstance(expected, str) else list(expected)
    got = sha256_file(path)
    if got not in options:
        raise InputError(f"{path}: its sha256 {got[:12]}... is not the {options[0][:12]}... recorded in {record} "
                         f"(truncated, corrupt or from another run); {fix}")
    return got


def number(value: float | int, name: str, *, lo: float | None = None, hi: float | None = None,
           positive: bool = False, integer: bool = False) -> float | int:
    """``value`` when it is a finite number (an integer if ``integer``), positive if ``positive`` and within
    [lo, hi] where given; else InputError naming ``name`` (a flag such as ``--frames`` or a config key)."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise InputError(f"{name} {value!r} must be a number")
    if integer and not float(value).is_integer():
        raise InputError(f"{name} {value!r} must be a whole number")
    if not math.isfinite(float(value)):
        raise InputError(f"{name} {value} must be a finite number")
    if positive and not value > 0:
        raise InputError(f"{name} {value} must be positive")
    if lo is not None and value < lo:
        raise InputError(f"{name} {value} must be at least {lo:g}")
    if hi is not None and value > hi:
        raise InputError(f"{name} {value} must be at most {hi:g}")
    return value


def rigid_pose(T: object, name: str, *, min_distance_m: float = MIN_POSE_DISTANCE_M,
               max_distance_m: float = MAX_POSE_DISTANCE_M) -> np.ndarray:
    """``T`` as a 4x4 float64 rigid transform in metres (``T_cam_obj``: the object in the camera frame), or an
    InputError naming ``name``: not 4x4, NaN or infinite, a last row other than 0 0 0 1, a rotation part that is
    not orthonormal or is a reflection (determinant -1), or an origin outside ``min_distance_m`` - ``max_distance_m``
    from the camera (with a hint when it would fit in millimetres or centimetres)."""
    try:
        T = np.array(T, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{name}: not a matrix of numbers; give a 4x4 T_cam_obj in metres") from None
    if T.shape != (4, 4):
        raise InputError(f"{name}: a pose is a 4x4 matrix, got shape {T.shape}; give 16 numbers (T_cam_obj, metres)")
    if not np.all(np.isfinite(T)):
        raise InputError(f"{name}: the matrix has NaN or infinite values; give a finite pose")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
        raise InputError(f"{name}: the last row is {T[3].tolist()}, not 0 0 0 1; give a homogeneous rigid transform")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4):
        raise InputError(f"{name}: the rotation part is not orthonormal (R R^T != I); give a rigid transform")
    if np.linalg.det(R) < 0:
        raise InputError(f"{name}: the rotation part is a reflection (determinant -1); give a proper rotation")
    d = float(np.linalg.norm(T[:3, 3]))
    if not min_distance_m <= d <= max_distance_m:
        hint = "; give the translation in metres"
        for factor, unit in UNIT_NAMES.items():
            if min_distance_m <= d * factor <= max_distance_m:
                hint = f"; it looks like {unit}: give the translation in metres"
                break
        raise InputError(f"{name}: the object would be {d:.4g} m from the camera, outside "
                         f"{min_distance_m:g} - {max_distance_m:g} m{hint}")
    return T


def object_extent(extent_m: float, source: str, flags: Mapping[str, object] | None = None,
                  bounds: tuple[float, float] = OBJECT_EXTENT_M) -> float:
    """``extent_m`` (an object's largest extent in metres, after its units) when it lies within ``bounds``; else
    an InputError naming ``source``, the extent, the ``flags`` that gave it (e.g. ``{"--units": "m"}``) and the
    units it would fit in."""
    lo, hi = bounds
    if math.isfinite(extent_m) and lo <= extent_m <= hi:
        return extent_m
    given = " ".join(f"{k} {v:g}" if isinstance(v, float) else f"{k} {v}"
                     for k, v in (flags or {}).items() if v is not None)
    hint = ""
    by_units = (flags or {}).get("--size") is None and (flags or {}).get("--scale") is None
    for name, factor in (("--units mm", 1e-3), ("--units cm", 1e-2), ("--units m", 1e3)):
        if by_units and lo <= extent_m * factor <= hi:
            hint = f"; did you mean {name}?"
            break
    with_flags = f" with {given}" if given else ""
    how = f"only {extent_m * 1000:.3g} mm" if extent_m < lo else f"{extent_m:.4g} m"
    raise InputError(f"{source}: the object would be {how} large{with_flags}, outside "
                     f"{lo * 1000:g} mm - {hi:g} m; check the units (--units m|cm|mm) or give --size METRES{hint}")
