"""Pose files: our per-frame pose log, and the BOP Challenge results CSV.

Pose log (CSV, one line per frame, a header line first)::

    frame,timestamp_s,state,score,r00,r01,r02,tx_m,r10,r11,r12,ty_m,r20,r21,r22,tz_m,init_source

``frame`` is the integer frame index (for a BOP scene: the image id), ``timestamp_s`` seconds,
``state`` one of ``tracking``, ``lost``, ``recovered``, ``score`` the tracker's confidence (any real), and
the 12 numbers the top three rows of the 4x4 ``T_cam_obj`` row-major, translation in METRES. A ``lost``
frame may carry ``nan`` pose values (no estimate); other states need a finite proper rotation.
``init_source`` is empty on the tracker's measurements and names, on the row of the frame the tracker was
started on, where its first pose came from (``ground_truth``, ``pose_file``, ``registration``): that row is the
initial pose handed back, not a measurement, and the readers here (tracking.offline.scoring, tracking.evaluate)
leave it out of the scores. A log in the older 16-column layout (no ``init_source``) is read with every row a
measurement. ``PoseLogWriter`` flushes every line, so a live log can be read while it grows.

BOP results CSV (bop_toolkit docs/bop_challenge_2019.md, inout.save_bop_results)::

    scene_id,im_id,obj_id,score,R,t,time

with R the 9 rotation entries row-major and t the translation in MILLIMETRES, each space-separated,
and time the per-image run time in seconds (-1 if unknown), the same on every row of an image.
Converted to/from metres here.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import numpy as np

from qgait.io import atomic_write_text, commit, temporary_beside
from synth_data.bop.scene import MM, BopFormatError, check_rotation

STATES = ("tracking", "lost", "recovered")
"""The tracker states a pose log may hold."""

POSE_LOG_HEADER_V1 = "frame,timestamp_s,state,score,r00,r01,r02,tx_m,r10,r11,r12,ty_m,r20,r21,r22,tz_m"
"""The header of the older pose logs, without ``init_source`` (still read)."""
POSE_LOG_HEADER = POSE_LOG_HEADER_V1 + ",init_source"
BOP_RESULTS_HEADER = "scene_id,im_id,obj_id,score,R,t,time"


class PoseFileError(BopFormatError):
    """A pose log or BOP results file is malformed; the message names the file and the line."""


@dataclass
class PoseRecord:
    """One pose-log line: frame index, timestamp (s), state, score, T_cam_obj 4x4 (m; NaN if none), and
    ``init_source``: where the initial pose came from on the row the tracker started on, "" on measurements."""

    frame: int
    timestamp_s: float
    state: str
    score: float
    T_cam_obj: np.ndarray
    init_source: str = ""

    @property
    def is_init(self) -> bool:
        """Whether this row is the initial pose (handed to the tracker), not a measurement."""
        return bool(self.init_source)


@dataclass
class BopEstimate:
    """One BOP results row: ids, score, T_cam_obj 4x4 (m) and the image's run time (s, -1 unknown)."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    T_cam_obj: np.ndarray
    time_s: float = -1.0


def _fmt(x: float) -> str:
    return repr(float(x))


def pose_log_line(rec: PoseRecord) -> str:
    """The CSV line (no newline) of one pose record."""
    if rec.state not in STATES:
        raise ValueError(f"state must be one of {STATES}, got {rec.state!r}")
    if "," in rec.init_source or rec.init_source.strip() != rec.init_source:
        raise ValueError(f"init_source must be one word, got {rec.init_source!r}")
    T = np.asarray(rec.T_cam_obj, dtype=float)
    vals = ",".join(_fmt(v) for v in T[:3, :4].reshape(-1))
    return f"{int(rec.frame)},{_fmt(rec.timestamp_s)},{rec.state},{_fmt(rec.score)},{vals},{rec.init_source}"


class PoseLogWriter:
    """Writes a pose log line by line, flushing each line.

    With atomic=True (the default) lines go to a temporary file beside path that close() renames onto
    path (and that an exception inside a ``with`` block deletes); with atomic=False they go to path
    directly, for a live log that others read while it grows.
    """

    def __init__(self, path: Path | str, atomic: bool = True) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = temporary_beside(self.path) if atomic else self.path
        self._f: TextIO | None = open(self._tmp, "w", encoding="utf-8")  # noqa: SIM115 -- closed by close()
        self._f.write(POSE_LOG_HEADER + "\n")
        self._f.flush()

    def write(self, frame: int, timestamp_s: float, state: str, score: float, T_cam_obj: np.ndarray,
              init_source: str = "") -> None:
        """Append one frame's pose (T_cam_obj 4x4 in m) and flush; ``init_source`` marks the initial pose's row."""
        if self._f is None:
            raise ValueError(f"{self.path}: pose log already closed")
        self._f.write(pose_log_line(PoseRecord(frame, timestamp_s, state, score, T_cam_obj, init_source)) + "\n")
        self._f.flush()

    def close(self) -> Path:
        """Close the file (and, if atomic, move it onto its final path)."""
        if self._f is not None:
            self._f.close()
            self._f = None
            if self._tmp != self.path:
                commit(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        """Close and delete an atomic log's temporary file (the final path is left untouched)."""
        if self._f is not None:
            self._f.close()
            self._f = None
            if self._tmp != self.path and self._tmp.exists():
                self._tmp.unlink()

    def __enter__(self) -> PoseLogWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_pose_log(path: Path | str, records: list[PoseRecord]) -> Path:
    """Write a whole pose log atomically."""
    lines = [POSE_LOG_HEADER] + [pose_log_line(r) for r in records]
    return atomic_write_text(path, "\n".join(lines) + "\n")


def _pose_from(path: Path, where: str, R: np.ndarray, t_m: np.ndarray, allow_nan: bool) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t_m
    if allow_nan and not np.all(np.isfinite(T)):
        return np.full((4, 4), np.nan)
    if not np.all(np.isfinite(T)):
        raise PoseFileError(f"{path}: {where}: pose has NaN or infinite values")
    reason = check_rotation(R)
    if reason:
        raise PoseFileError(f"{path}: {where}: {reason}")
    return T


def _lines(path: Path) -> list[str]:
    if not path.is_file():
        raise PoseFileError(f"{path}: file not found")
    try:
        return path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise PoseFileError(f"{path}: cannot read: {e}") from None


def read_pose_log(path: Path | str) -> list[PoseRecord]:
    """Read a pose log (see the module docstring); PoseFileError naming the line on bad input."""
    path = Path(path)
    lines = _lines(path)
    header = lines[0].strip() if lines else ""
    if header not in (POSE_LOG_HEADER, POSE_LOG_HEADER_V1):
        raise PoseFileError(f"{path}: line 1: expected the pose-log header '{POSE_LOG_HEADER}'")
    columns = header.count(",") + 1
    out = []
    for n, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        parts = line.split(",")
        where = f"line {n}"
        if len(parts) != columns:
            raise PoseFileError(f"{path}: {where}: expected {columns} comma-separated values, got {len(parts)}")
        init_source = parts[16].strip() if columns == 17 else ""
        state = parts[2].strip()
        if state not in STATES:
            raise PoseFileError(f"{path}: {where}: state must be one of {', '.join(STATES)}, got {state!r}")
        try:
            frame, ts, score = int(parts[0]), float(parts[1]), float(parts[3])
            M = np.array([float(v) for v in parts[4:16]]).reshape(3, 4)
        except ValueError:
            raise PoseFileError(f"{path}: {where}: not a number in {line!r}") from None
        T = _pose_from(path, f"{where} (frame {frame})", M[:, :3], M[:, 3], allow_nan=state == "lost")
        out.append(PoseRecord(frame, ts, state, score, T, init_source))
    return out


def write_bop_results(path: Path | str, estimates: list[BopEstimate]) -> Path:
    """Write a BOP results CSV (R row-major, t in mm), atomically.

    ValueError, and nothing written, when two estimates of one image (scene_id, im_id) carry different run
    times: the time is the image's, and bop_toolkit's check_bop_results rejects such a file.
    """
    times: dict[tuple[int, int], float] = {}
    for e in estimates:
        key = (int(e.scene_id), int(e.im_id))
        if key in times and float(e.time_s) != times[key]:
            raise ValueError(f"{path}: scene {key[0]} image {key[1]} has two run times, {times[key]!r} s and "
                             f"{float(e.time_s)!r} s; a BOP results file gives one time per image")
        times.setdefault(key, float(e.time_s))
    lines = [BOP_RESULTS_HEADER]
    for e in estimates:
        T = np.asarray(e.T_cam_obj, dtype=float)
        R = " ".join(_fmt(v) for v in T[:3, :3].reshape(-1))
        t = " ".join(_fmt(v / MM) for v in T[:3, 3])
        lines.append(f"{int(e.scene_id)},{int(e.im_id)},{int(e.obj_id)},{_fmt(e.score)},{R},{t},{_fmt(e.time_s)}")
    return atomic_write_text(path, "\n".join(lines) + "\n")


def read_bop_results(path: Path | str) -> list[BopEstimate]:
    """Read a BOP results CSV (header optional, t mm -> m); PoseFileError naming the line on bad input."""
    path = Path(path)
    out = []
    for n, line in enumerate(_lines(path), start=1):
        if not line.strip() or (n == 1 and line.strip().replace(" ", "") == BOP_RESULTS_HEADER):
            continue
        parts = line.split(",")
        where = f"line {n}"
        if len(parts) != 7:
            raise PoseFileError(
                f"{path}: {where}: expected 7 comma-separated fields ({BOP_RESULTS_HEADER}), got {len(parts)}"
            )
        try:
            ids = [int(p) for p in parts[:3]]
            score, time_s = float(parts[3]), float(parts[6])
            R = np.array([float(v) for v in parts[4].split()])
            t = np.array([float(v) for v in parts[5].split()])
        except ValueError:
            raise PoseFileError(f"{path}: {where}: not a number in {line!r}") from None
        if R.size != 9 or t.size != 3:
            raise PoseFileError(f"{path}: {where}: R needs 9 and t 3 space-separated values, got {R.size} and {t.size}")
        T = _pose_from(
            path,
            f"{where} (scene {ids[0]} image {ids[1]} obj {ids[2]})",
            R.reshape(3, 3),
            t * MM,
            allow_nan=False,
        )
        out.append(BopEstimate(ids[0], ids[1], ids[2], score, T, time_s))
    return out


def sniff_pose_file(path: Path | str) -> str:
    """'poselog' or 'bop' from a pose file's first non-empty line; PoseFileError if it is neither."""
    path = Path(path)
    lines = [ln for ln in _lines(path) if ln.strip()]
    if not lines:
        raise PoseFileError(f"{path}: file is empty")
    first = lines[0].strip()
    if first in (POSE_LOG_HEADER, POSE_LOG_HEADER_V1):
        return "poselog"
    if first.replace(" ", "") == BOP_RESULTS_HEADER:
        return "bop"
    parts = first.split(",")
    if len(parts) == 7 and len(parts[4].split()) == 9 and len(parts[5].split()) == 3:
        return "bop"  # a headerless BOP file, as bop_toolkit accepts
    raise PoseFileError(
        f"{path}: line 1: neither a pose log ('{POSE_LOG_HEADER[:30]}...') nor BOP results ('{BOP_RESULTS_HEADER}')"
    )
