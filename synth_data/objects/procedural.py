"""Builtin procedural objects: the 5 cm lettered cube of the paper and a textured sphere.

Both are defined in their own model frame with the origin at the centre, in metres.
"""

from __future__ import annotations

import hashlib

import cv2
import numpy as np

from synth_data.objects.model import ObjectModel

CUBE_SIZE_M = 0.05
"""Edge length of the builtin cube, metres."""
SPHERE_RADIUS_M = 0.03
"""Radius of the builtin sphere, metres."""

CUBE_FACES: dict[str, dict] = {
    # letter: outward normal, the direction that is 'up' for the letter, face colour (RGB 0-255)
    "A": {"normal": (0, 0, 1), "up": (0, 1, 0), "colour": (230, 80, 70)},
    "B": {"normal": (0, 0, -1), "up": (0, 1, 0), "colour": (80, 170, 230)},
    "C": {"normal": (1, 0, 0), "up": (0, 0, 1), "colour": (90, 200, 90)},
    "D": {"normal": (-1, 0, 0), "up": (0, 0, 1), "colour": (240, 200, 60)},
    "E": {"normal": (0, 1, 0), "up": (0, 0, 1), "colour": (190, 110, 220)},
    "F": {"normal": (0, -1, 0), "up": (0, 0, 1), "colour": (240, 150, 60)},
}
"""Which face of the cube carries which letter: outward normal and letter-up direction in the model frame."""

_TILE = 256


def letter_tile(letter: str, colour: tuple[int, int, int], tile: int = _TILE) -> np.ndarray:
    """A square RGB image (tile x tile, uint8) of a dark upright letter on a coloured face with a border."""
    img = np.empty((tile, tile, 3), np.uint8)
    img[:] = colour
    cv2.rectangle(img, (4, 4), (tile - 5, tile - 5), (40, 40, 40), 6)
    font, scale, thick = cv2.FONT_HERSHEY_SIMPLEX, tile / 40.0, max(2, tile // 16)
    (w, h), _ = cv2.getTextSize(letter, font, scale, thick)
    cv2.putText(img, letter, ((tile - w) // 2, (tile + h) // 2), font, scale, (25, 25, 25), thick, cv2.LINE_AA)
    return img


def make_cube(size: float = CUBE_SIZE_M) -> ObjectModel:
    """The paper's cube: edge ``size`` metres, letters A-F on its faces as in CUBE_FACES."""
    h = size / 2.0
    letters = list(CUBE_FACES)
    atlas = np.zeros((2 * _TILE, 3 * _TILE, 3), np.uint8)
    verts, faces, uvs = [], [], []
    for i, letter in enumerate(letters):
        spec = CUBE_FACES[letter]
        n, up = np.array(spec["normal"], float), np.array(spec["up"], float)
        right = np.cross(up, n)
        row, col = divmod(i, 3)
        atlas[row * _TILE:(row + 1) * _TILE, col * _TILE:(col + 1) * _TILE] = letter_tile(letter, spec["colour"])
        # texture coordinates (OpenGL: v up) of the tile's corners
        u0, u1 = col / 3.0, (col + 1) / 3.0
        v1, v0 = 1.0 - row / 2.0, 1.0 - (row + 1) / 2.0
        c = n * h
        corners = [c - right * h - up * h, c + right * h - up * h, c + right * h + up * h, c - right * h + up * h]
        corner_uv = [(u0, v0), (u1, v0), (u1, v1), (u0, v1)]
        base = len(verts)
        verts += corners
        for tri in ((0, 1, 2), (0, 2, 3)):
            faces.append([base + t for t in tri])
            uvs.append([corner_uv[t] for t in tri])
    m = len(faces)
    return ObjectModel(
        name="cube", vertices=np.array(verts), faces=np.array(faces, np.int32),
        face_colour=np.ones((m, 3), np.float32), face_uv=np.array(uvs, np.float32),
        face_texture=np.zeros(m, np.int16), textures=[atlas], symmetric=False, source="builtin:cube",
        sha256=hashlib.sha256(f"cube:{size}:{sorted(CUBE_FACES.items())}".encode()).hexdigest(),
        info={"letters": {k: {"normal": v["normal"], "up": v["up"]} for k, v in CUBE_FACES.items()}},
    )


def sphere_texture(width: int = 512, height: int = 256) -> np.ndarray:
    """An equirectangular texture with a distinct colour per octant, meridians, parallels and marks."""
    lon = (np.arange(width) + 0.5) / width * 2 * np.pi - np.pi
    lat = np.pi / 2 - (np.arange(height) + 0.5) / height * np.pi
    LON, LAT = np.meshgrid(lon, lat)
    octant = (LON > 0).astype(int) + 2 * (np.abs(LON) > np.pi / 2) + 4 * (LAT > 0)
    palette = np.array([[230, 80, 70], [80, 170, 230], [90, 200, 90], [240, 200, 60],
                        [190, 110, 220], [240, 150, 60], [60, 200, 190], [220, 220, 220]], np.uint8)
    img = palette[octant]
    step = np.pi / 6  # meridians and parallels every 30 degrees
    lines = (np.abs((LON / step + 0.5) % 1 - 0.5) < 0.04) | (np.abs((LAT / step + 0.5) % 1 - 0.5) < 0.06)
    img[lines] = (30, 30, 30)
    for k, letter in enumerate("ABCDEFGH"):
        x = int((k % 4 + 0.5) * width / 4)
        y = int(height * (0.3 if k < 4 else 0.7))
        cv2.putText(img, letter, (x - 12, y + 12), cv2.FONT_HERSHEY_SIMPLEX, 1.1, (20, 20, 20), 3, cv2.LINE_AA)
    return np.ascontiguousarray(img)


def make_sphere(radius: float = SPHERE_RADIUS_M, n_lat: int = 48, n_lon: int = 96) -> ObjectModel:
    """A UV sphere of ``radius`` metres, textured so that its rotation is observable."""
    lat = np.linspace(np.pi / 2, -np.pi / 2, n_lat + 1)
    lon = np.linspace(-np.pi, np.pi, n_lon + 1)
    LAT, LON = np.meshgrid(lat, lon, indexing="ij")
    verts = radius * np.stack([np.cos(LAT) * np.cos(LON), np.cos(LAT) * np.sin(LON), np.sin(LAT)], -1).reshape(-1, 3)
    uv = np.stack([(LON + np.pi) / (2 * np.pi), (LAT + np.pi / 2) / np.pi], -1).reshape(-1, 2)
    idx = np.arange((n_lat + 1) * (n_lon + 1)).reshape(n_lat + 1, n_lon + 1)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    tris = np.concatenate([np.stack([a, d, c], -1).reshape(-1, 3), np.stack([a, c, b], -1).reshape(-1, 3)])
    v = verts[tris]
    keep = np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1) > 1e-12  # pole slivers
    tris = tris[keep]
    m = len(tris)
    return ObjectModel(
        name="sphere", vertices=verts, faces=tris.astype(np.int32), face_colour=np.ones((m, 3), np.float32),
        face_uv=uv[tris].astype(np.float32), face_texture=np.zeros(m, np.int16), textures=[sphere_texture()],
        symmetric=True, source="builtin:sphere",
        sha256=hashlib.sha256(f"sphere:{radius}:{n_lat}:{n_lon}".encode()).hexdigest(),
    )


BUILTINS = {"cube": make_cube, "sphere": make_sphere}
"""Builtin object constructors by name."""
