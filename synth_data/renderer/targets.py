"""What the renderer casts rays against: one model's cached ray-casting scene and shading arrays (CastTarget).

A model's target is built once per process (Embree's scene in the model frame, normals, the analytic
rectangle or convex polyhedron that replaces Embree where the model is one, the kernels' arrays) and kept in a
least-recently-used cache keyed by the model's uid. The renderer (synth_data.renderer.raycast) draws with it;
the shading (synth_data.renderer.shading) reads its arrays.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

from synth_data.objects.model import ObjectModel
from synth_data.renderer import convex_cast
from synth_data.renderer.plane_cast import rectangle_of


class CastTarget:
    """One model's ray-casting scene and the arrays used to shade its hits."""

    def __init__(self, model: ObjectModel):
        self.scene = o3d.t.geometry.RaycastingScene()
        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = o3d.core.Tensor(model.vertices.astype(np.float32))
        mesh.triangle.indices = o3d.core.Tensor(model.faces.astype(np.int32))
        self.scene.add_triangles(mesh)
        self.faces = model.faces
        self.vertex_normals = _vertex_normals(model.vertices, model.faces)
        self.face_colour = model.face_colour
        self.vertex_colours = model.vertex_colours
        self.face_uv = model.face_uv
        self.face_texture = model.face_texture
        self.textures = [np.ascontiguousarray(t, dtype=np.uint8) for t in model.textures]
        self.centre, self.radius = model.bounding_sphere
        self.hull = _hull_vertices(model.vertices)
        self.poly = np.empty((len(self.hull) + 1, 2))  # scratch: the hull's projection (render_kernels.hull_polygon)
        # precomputed for shading: per-corner normals, or per-face normals where the mesh is flat shaded
        # (every corner normal equals its face's normal: boxes with split vertices, planes, the cube)
        tri = model.vertices[model.faces]
        fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-20)
        corner = self.vertex_normals[model.faces]  # (M, 3, 3)
        self.flat = bool(np.all(np.abs(corner - fn[:, None, :].astype(np.float32)) < 1e-5))
        self.face_normals = fn.astype(np.float32)
        self.face_point = np.ascontiguousarray(tri[:, 0])  # a point of each face's plane, model frame
        self.corner_normals = None if self.flat else np.ascontiguousarray(corner)
        self.plain_white = self.vertex_colours is None and bool(np.all(self.face_colour == 1.0))
        self.single_texture = (self.face_texture is not None and len(self.textures) == 1
                               and bool(np.all(self.face_texture == 0)))
        if self.face_uv is not None:  # uv0, uv1 - uv0, uv2 - uv0 per face: one gather per hit
            fuv = self.face_uv.astype(np.float32)
            self.uv_basis = np.ascontiguousarray(np.concatenate([fuv[:, 0], fuv[:, 1] - fuv[:, 0],
                                                                 fuv[:, 2] - fuv[:, 0]], axis=1))
        # a flat rectangle with at most one texture is intersected analytically instead of by Embree
        self.rectangle = rectangle_of(model) if self.flat and (self.face_texture is None
                                                               or self.single_texture) else None
        # a convex polyhedron of few planes is intersected analytically instead of by Embree
        self.convex = convex_cast.convex_of(model) if self.rectangle is None else None
        self.lut_colour: np.ndarray | None = None  # shading.colour_lut's unlit texel colours, once needed
        if self.rectangle is None:  # Embree builds its hierarchy at the first cast: now, not inside a render
            self.scene.cast_rays(o3d.core.Tensor(np.array([[0, 0, 0, 0, 0, 1]], np.float32)), nthreads=1)
        self._kernel_arrays(model)

    def _kernel_arrays(self, model: ObjectModel) -> None:
        """The arrays the shading kernel reads, each of a fixed dtype (tiny placeholders where unused)."""
        f32 = np.float32
        self.colour_mode = 0 if self.plain_white else (1 if self.vertex_colours is not None else 2)
        self.k_face_colour = np.ascontiguousarray(self.face_colour, f32)
        self.k_vertex_colours = np.ascontiguousarray(self.vertex_colours if self.vertex_colours is not None
                                                     else np.zeros((1, 3)), f32)
        self.k_faces = np.ascontiguousarray(self.faces, np.int64)
        self.k_corner_normals = self.corner_normals if self.corner_normals is not None else np.zeros((1, 3, 3), f32)
        self.tex_mode = 0 if self.face_texture is None else (1 if self.single_texture else 2)
        if self.face_texture is not None:  # texture ids beyond the list mean no texture, as in shade_hits
            ft = np.asarray(self.face_texture, np.int64)
            self.k_face_texture = np.where(ft < len(self.textures), ft, -1)
            self.k_uv_basis = self.uv_basis
        else:
            self.k_face_texture = np.zeros(1, np.int64)
            self.k_uv_basis = np.zeros((1, 6), f32)
        sizes = [t.size for t in self.textures]
        self.tex_meta = np.array([[int(np.sum(sizes[:k])), t.shape[0], t.shape[1]] for k, t in enumerate(self.textures)]
                                 or [[0, 1, 1]], np.int64)
        self.tex_data = (np.concatenate([t.reshape(-1) for t in self.textures]) if self.textures
                         else np.zeros(3, np.uint8))


def _hull_vertices(vertices: np.ndarray) -> np.ndarray:
    """The vertices (K, 3) of the convex hull of a mesh's vertices (all of them for flat or degenerate sets)."""
    try:
        from scipy.spatial import ConvexHull

        return np.ascontiguousarray(vertices[ConvexHull(vertices).vertices], dtype=float)
    except Exception:  # flat point sets (planes) have no 3D hull
        return np.ascontiguousarray(vertices, dtype=float)


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (N, 3), unit length (zero for unused vertices)."""
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    vn = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    return (vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-20)).astype(np.float32)


_TARGETS: dict[str, CastTarget] = {}
_MAX_TARGETS = 512
"""Cached models per process: a pair maker's object, finger, background pool and distractor pool fit."""
_MAX_CACHED_FACES = 4_000_000
"""Beyond this many triangles in the cache, the least recently used models are dropped."""


def cast_target(model: ObjectModel) -> CastTarget:
    """The cached ray-casting structures of a model in this process (built on first use)."""
    target = _TARGETS.pop(model.uid, None)
    if target is None:
        target = CastTarget(model)
        faces = sum(len(t.faces) for t in _TARGETS.values()) + len(target.faces)
        while _TARGETS and (len(_TARGETS) >= _MAX_TARGETS or faces > _MAX_CACHED_FACES):
            faces -= len(_TARGETS.pop(next(iter(_TARGETS))).faces)  # least recently used first
    _TARGETS[model.uid] = target  # (re)inserted last = most recently used
    return target
