"""Reading ViSP's ``.cao`` CAD format into triangles (vertices in the file's units, faces fan-triangulated).

The format (ViSP's vpMbTracker::loadCAOModel, version ``V1``): ``#`` starts a comment; after the ``V1`` header
come counted sections in a fixed order: 3D points (``x y z``), 3D lines (``i j`` point indices), faces from
lines (``n l1 .. ln``), faces from points (``n p1 .. pn``), cylinders (``i j radius``) and circles
(``radius centre p1 p2``). Extra ``key=value`` tokens after a record (``name=...``, ``useLod=...``) are
ignored. Faces are planar convex polygons, so a fan from the first corner triangulates them; their corner
order is kept (ViSP lists corners counter-clockwise seen from outside, as the sample cube does). Cylinders
and circles have no polygon form here and are refused, and so are ``load(...)`` includes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from qgait.errors import InputError


class _Tokens:
    """The numeric records of a .cao file, one list of tokens per non-empty line, comments removed."""

    def __init__(self, path: Path, text: str):
        self.path = path
        self.lines: list[tuple[int, list[str]]] = []
        for number, raw in enumerate(text.splitlines(), start=1):
            body = raw.split("#", 1)[0].strip()
            if body:
                self.lines.append((number, body.split()))
        self.pos = 0

    def next(self, what: str) -> tuple[int, list[str]]:
        """The next record (line number, tokens) or InputError naming what was expected."""
        if self.pos >= len(self.lines):
            raise InputError(f"{self.path}: the file ends where {what} was expected; "
                             "check that it is a complete ViSP .cao model")
        record = self.lines[self.pos]
        self.pos += 1
        return record

    def count(self, what: str) -> int:
        """A section's record count (a non-negative integer on its own line)."""
        number, tokens = self.next(f"the number of {what}")
        try:
            value = int(tokens[0])
        except ValueError:
            raise InputError(f"{self.path}:{number}: expected the number of {what}, found {tokens[0]!r}") from None
        if value < 0:
            raise InputError(f"{self.path}:{number}: the number of {what} is negative ({value})")
        return value


def _numbers(path: Path, number: int, tokens: list[str], n: int, kind: type, what: str) -> list:
    """The first ``n`` tokens as numbers of ``kind`` (extra key=value tokens ignored)."""
    values = [t for t in tokens if "=" not in t]
    if len(values) < n:
        raise InputError(f"{path}:{number}: {what} needs {n} numbers, found {len(values)}")
    try:
        return [kind(t) for t in values[:n]]
    except ValueError:
        raise InputError(f"{path}:{number}: {what} has a value that is not a number: {' '.join(tokens)}") from None


def _chain_lines(path: Path, number: int, line_ids: list[int], lines: list[tuple[int, int]]) -> list[int]:
    """The corner loop of a face given as line indices (consecutive lines share a corner)."""
    segs = []
    for lid in line_ids:
        if not 0 <= lid < len(lines):
            raise InputError(f"{path}:{number}: face uses line {lid}, but the file has {len(lines)} lines")
        segs.append(lines[lid])
    loop = list(segs[0])
    remaining = segs[1:]
    while remaining:
        tail = loop[-1]
        for k, (a, b) in enumerate(remaining):
            if a == tail or b == tail:
                loop.append(b if a == tail else a)
                remaining.pop(k)
                break
        else:
            raise InputError(f"{path}:{number}: the face's lines do not form a closed loop")
    if loop[-1] == loop[0]:
        loop.pop()
    return loop


def _fan(path: Path, number: int, corners: list[int], n_points: int) -> list[tuple[int, int, int]]:
    """Fan triangles of one polygon face (corner indices checked against the point count)."""
    for c in corners:
        if not 0 <= c < n_points:
            raise InputError(f"{path}:{number}: face uses point {c}, but the file has {n_points} points")
    if len(corners) < 3:
        raise InputError(f"{path}:{number}: a face needs at least 3 corners, found {len(corners)}")
    return [(corners[0], corners[k], corners[k + 1]) for k in range(1, len(corners) - 1)]


def read_cao(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (N, 3) float64 in the file's units and triangles (M, 3) int32 of a ViSP .cao file.

    Raises InputError for an unreadable file, a wrong header, a truncated section, an index out of range,
    a file with no faces, or cylinders/circles/includes (no triangle form here).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise InputError(f"{path}: cannot read the .cao file ({exc})") from None
    if any(line.lstrip().startswith("load(") for line in text.splitlines()):
        raise InputError(f"{path}: .cao includes (load(...)) are not supported; merge the included "
                         "file into this one")
    tok = _Tokens(path, text)
    number, header = tok.next("the V1 header")
    if header[0].upper() not in ("V1", "V2"):
        raise InputError(f"{path}:{number}: expected the header 'V1', found {header[0]!r}; "
                         "is this a ViSP .cao file?")
    n_points = tok.count("3D points")
    points = []
    for _ in range(n_points):
        number, tokens = tok.next("a 3D point")
        points.append(_numbers(path, number, tokens, 3, float, "a 3D point"))
    n_lines = tok.count("3D lines")
    lines = []
    for _ in range(n_lines):
        number, tokens = tok.next("a 3D line")
        a, b = _numbers(path, number, tokens, 2, int, "a 3D line")
        for p in (a, b):
            if not 0 <= p < n_points:
                raise InputError(f"{path}:{number}: line uses point {p}, but the file has {n_points} points")
        lines.append((a, b))
    triangles: list[tuple[int, int, int]] = []
    for _ in range(tok.count("faces from lines")):
        number, tokens = tok.next("a face from lines")
        (n,) = _numbers(path, number, tokens, 1, int, "a face from lines")
        ids = _numbers(path, number, tokens, 1 + n, int, "a face from lines")[1:]
        triangles += _fan(path, number, _chain_lines(path, number, ids, lines), n_points)
    for _ in range(tok.count("faces from points")):
        number, tokens = tok.next("a face from points")
        (n,) = _numbers(path, number, tokens, 1, int, "a face from points")
        corners = _numbers(path, number, tokens, 1 + n, int, "a face from points")[1:]
        triangles += _fan(path, number, corners, n_points)
    for what in ("cylinders", "circles"):
        if tok.pos < len(tok.lines):
            number, tokens = tok.lines[tok.pos]
            if tokens[0].lstrip("-").isdigit() and int(tokens[0]) > 0:
                raise InputError(f"{path}:{number}: the model has {tokens[0]} {what}, which have no triangle "
                                 "form here; give a model made of polygon faces")
            tok.pos += 1
    if not triangles:
        raise InputError(f"{path}: the model has no faces (only points or lines); give a model with faces")
    return np.asarray(points, dtype=np.float64).reshape(-1, 3), np.asarray(triangles, dtype=np.int32)
