"""The object model: a triangle mesh in metres in its own model frame, with its colour and derived data.

Every object the renderer draws is one: meshes loaded from files (synth_data.objects.mesh), the builtin
procedural objects (synth_data.objects.procedural), and the scenes' fingers, distractors and planes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh


@dataclass
class ObjectModel:
    """A triangle mesh in metres in its own model frame, with what the renderer needs to colour it.

    Colour comes, per face, from a texture (``face_texture >= 0``: per-corner UVs into ``textures``,
    OpenGL convention, v up), else from per-vertex colours, else from the plain ``face_colour``.
    """

    name: str
    vertices: np.ndarray  # (N, 3) float64, metres
    faces: np.ndarray  # (M, 3) int32
    face_colour: np.ndarray  # (M, 3) float32 in [0, 1]: plain/base colour per face
    vertex_colours: np.ndarray | None = None  # (N, 3) float32 in [0, 1]
    face_uv: np.ndarray | None = None  # (M, 3, 2) float32 per-corner texture coordinates
    face_texture: np.ndarray | None = None  # (M,) int16, index into textures, -1 for none
    textures: list[np.ndarray] = field(default_factory=list)  # (H, W, 3) uint8 images
    symmetric: bool = False  # geometrically symmetric (ADD-S is the fitting metric)
    source: str = ""  # path or builtin name
    sha256: str = ""  # of the source file (or of the builtin's definition)
    units: str = "m"  # how the source was interpreted
    scale: float = 1.0  # metres per source unit applied at load
    info: dict = field(default_factory=dict)  # extra descriptive data (e.g. the cube's letter table)

    @property
    def extents(self) -> np.ndarray:
        """Axis-aligned extents (3,) in metres."""
        return self.vertices.max(axis=0) - self.vertices.min(axis=0)

    @property
    def diameter(self) -> float:
        """Largest distance between two vertices, metres (as BOP defines an object's diameter)."""
        if "_diameter" not in self.__dict__:
            self.__dict__["_diameter"] = _diameter(self.vertices)
        return self.__dict__["_diameter"]

    @property
    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        """Centre (3,) and radius (metres) of the minimum enclosing sphere of the vertices."""
        if "_bsphere" not in self.__dict__:
            hull = _hull_points(self.vertices)
            try:
                centre, radius = trimesh.nsphere.minimum_nsphere(hull)
            except Exception:  # flat or degenerate point sets: the bounding box's centre
                centre = 0.5 * (hull.min(axis=0) + hull.max(axis=0))
                radius = float(np.linalg.norm(hull - centre, axis=1).max())
            self.__dict__["_bsphere"] = (np.asarray(centre, dtype=float), float(radius))
        return self.__dict__["_bsphere"]

    @property
    def uid(self) -> str:
        """A short identifier of the model's geometry and units (used to cache render structures)."""
        return f"{self.name}:{self.sha256[:12]}:{self.scale:.9g}:{len(self.faces)}"

    def to_trimesh(self) -> trimesh.Trimesh:
        """The geometry as a trimesh (no colour), metres."""
        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    def surface_samples(self, n: int = 2000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """``n`` points (n, 3) metres sampled uniformly by area on the surface, with their face normals (n, 3)."""
        rng = np.random.default_rng(seed)
        tri = self.vertices[self.faces]
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        area = 0.5 * np.linalg.norm(cross, axis=1)
        face = rng.choice(len(self.faces), size=n, p=area / area.sum())
        r1, r2 = rng.random(n), rng.random(n)
        s1 = np.sqrt(r1)
        w = np.stack([1 - s1, s1 * (1 - r2), s1 * r2], axis=1)
        points = np.einsum("nk,nkd->nd", w, tri[face])
        normals = cross[face] / np.maximum(np.linalg.norm(cross[face], axis=1, keepdims=True), 1e-15)
        return points, normals


def _hull_points(vertices: np.ndarray) -> np.ndarray:
    """Vertices of the convex hull (all vertices when the hull cannot be built)."""
    try:
        from scipy.spatial import ConvexHull

        return vertices[ConvexHull(vertices).vertices]
    except Exception:  # degenerate (flat) point sets
        return vertices


def _diameter(vertices: np.ndarray) -> float:
    """Largest pairwise distance of the points, metres, computed over their convex hull."""
    hull = _hull_points(vertices)
    best = 0.0
    for start in range(0, len(hull), 512):
        d = np.linalg.norm(hull[start:start + 512, None, :] - hull[None, :, :], axis=2)
        best = max(best, float(d.max()))
    return best
