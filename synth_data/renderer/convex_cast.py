"""Analytic ray casting of convex polyhedra: boxes, prisms, the lettered cube, the Model Q fingertips.

A closed flat-faced mesh all of whose vertices lie on or behind the plane of each of its faces is the
intersection of those planes' half-spaces, so a ray meets it where it enters the last of them (the
slab method generalised to any number of planes): per ray a few multiply-adds per plane, in place of an
Embree traversal and open3d's output tensors, which cost 3-5 times as much for a mesh of a dozen faces
(``python -m synth_data.bench`` reports the renderer's rates). The hit is then given as Embree gives it:
depth along the ray (float32), the triangle (which of the entry plane's triangles holds the point) and
its barycentric coordinates (u, v) of corners 1 and 2, so that shading is unchanged. Sums are in float64,
so a depth is the exact distance rounded to float32 (Embree's, summed in float32, lie within a few
micrometres of it, more at grazing incidence); only rays through an edge itself can fall on the other face
or, on the silhouette, hit in one and miss in the other (tests/test_convex_cast.py).

Meshes with more than ``MAX_PLANES`` planes stay with Embree, whose bounding volume hierarchy wins there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from synth_data.jit import kernel
from synth_data.objects.model import ObjectModel

__all__ = ["MAX_PLANES", "ConvexPolyhedron", "cast_convex", "convex_of"]

MAX_PLANES = 12
"""Planes beyond which a convex mesh is left to Embree: the analytic cost grows with the planes, Embree's hardly
(a box's 6 planes: 17 ns a ray against Embree's 50; a 24-sided cylinder's 26: 60 against 45)."""


@dataclass(frozen=True)
class ConvexPolyhedron:
    """A convex mesh as planes and the triangles lying on each, model frame, metres.

    ``planes`` (P, 4) float64: outward unit normal and offset h (inside: n . x <= h). The triangles on
    plane k are ``tris[plane_start[k]:plane_start[k + 1]]``; ``bary_maps`` (M, 8) float64, in the order
    of ``tris``, give the barycentric coordinates of a point x of a triangle's plane as u = gu . x + cu,
    v = gv . x + cv (gu (3), cu, gv (3), cv)."""

    planes: np.ndarray
    plane_start: np.ndarray
    tris: np.ndarray
    bary_maps: np.ndarray


def convex_of(model: ObjectModel, max_planes: int = MAX_PLANES) -> ConvexPolyhedron | None:
    """The model as a ConvexPolyhedron if it is one: closed (every edge shared by two faces in opposite
    directions, corners at the same position counting as one vertex), no degenerate triangle, every vertex
    on or behind every face's plane, at most ``max_planes`` distinct planes; otherwise None."""
    v, f = np.asarray(model.vertices, float), np.asarray(model.faces, np.int64)
    if len(f) < 4 or len(f) > 8 * max_planes:
        return None
    scale = max(float(np.ptp(v, axis=0).max()), 1e-9)
    tri = v[f]
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    cross = np.cross(e1, e2)
    twice_area = np.linalg.norm(cross, axis=1)
    if np.any(twice_area < 1e-10 * scale * scale):
        return None
    normal = cross / twice_area[:, None]
    offset = np.einsum("md,md->m", normal, tri[:, 0])
    tol = 1e-9 * scale
    # the winding may be outward (every vertex behind every face) or inward (every vertex in front)
    side = v @ normal.T - offset[None, :]  # (N, M): signed distance of vertex i to face j's plane
    if np.all(side <= tol):
        sign = 1.0
    elif np.all(side >= -tol):
        sign = -1.0
    else:
        return None
    plane_of, planes = _group_planes(sign * normal, sign * offset, tol)
    if len(planes) > max_planes:
        return None
    # corners at one position are one vertex, whatever their index (textured meshes split them per face)
    _, same = np.unique(np.round(v / (1e-9 * scale)).astype(np.int64), axis=0, return_inverse=True)
    if not _closed(same.reshape(-1)[f]):
        return None
    order = np.argsort(plane_of, kind="stable")
    plane_start = np.searchsorted(plane_of[order], np.arange(len(planes) + 1)).astype(np.int64)
    nn = np.einsum("md,md->m", cross, cross)[:, None]
    gu = np.cross(e2, cross) / nn  # p - v0 = u e1 + v e2: u = (p - v0) . (e2 x N) / |N|^2
    gv = np.cross(cross, e1) / nn  # v = (p - v0) . (N x e1) / |N|^2
    maps = np.concatenate([gu, -np.einsum("md,md->m", gu, tri[:, 0])[:, None],
                           gv, -np.einsum("md,md->m", gv, tri[:, 0])[:, None]], axis=1)
    return ConvexPolyhedron(planes=np.ascontiguousarray(planes), plane_start=plane_start,
                            tris=order.astype(np.int64), bary_maps=np.ascontiguousarray(maps[order]))


def _closed(faces: np.ndarray) -> bool:
    """Whether every directed edge of the faces appears once and its reverse once (a closed, consistently
    wound surface)."""
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    forward = {(int(a), int(b)) for a, b in directed}
    if len(forward) != len(directed):
        return False
    return all((b, a) in forward for a, b in forward)


def _group_planes(normal: np.ndarray, offset: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Faces gathered by plane: the plane index of each face (M,) and the planes (P, 4) (unit normal, offset),
    faces sharing a plane where their normals agree to 1e-9 and their offsets to ``tol`` (each face joins the
    first face it agrees with)."""
    same = (np.abs(normal[:, None, :] - normal[None, :, :]).max(axis=2) < 1e-9) & \
        (np.abs(offset[:, None] - offset[None, :]) < tol)
    first = same.argmax(axis=1)  # the first face on each face's plane
    leaders, plane_of = np.unique(first, return_inverse=True)
    return plane_of.astype(np.int64), np.concatenate([normal[leaders], offset[leaders, None]], axis=1)


@kernel
def cast_convex(planes, plane_start, tris, bary_maps, rays, n, t_hit, prim, bary):
    """Cast the first ``n`` rays (origin, direction; (>= n, 6) float32, model frame) at a convex polyhedron
    (ConvexPolyhedron's arrays): fills ``t_hit`` (float32, inf where missed), ``prim`` (uint32) and ``bary``
    ((>= n, 2) float32) as open3d's cast_rays does. Returns n, or -1 (and stops) at a ray that starts inside
    the polyhedron, which Embree must cast (it reports the exit, where this would report no hit).

    A ray from outside enters through the planes it starts in front of (gap = h - n . o < 0) and must run
    toward each of them (n . d < 0); it enters at the largest t = gap / (n . d) among them, and hits if that
    point lies behind every other plane (gap - t n . d >= 0). Rays sharing an origin (as a render's do)
    share the gaps, worked out once."""
    n_planes = planes.shape[0]
    gaps = np.empty(n_planes)
    ox = oy = oz = np.nan
    for i in range(n):
        if not (rays[i, 0] == ox and rays[i, 1] == oy and rays[i, 2] == oz):  # a new origin
            ox, oy, oz = rays[i, 0], rays[i, 1], rays[i, 2]
            inside = True
            for k in range(n_planes):
                gaps[k] = planes[k, 3] - (planes[k, 0] * np.float64(ox) + planes[k, 1] * np.float64(oy)
                                          + planes[k, 2] * np.float64(oz))
                if gaps[k] < 0:
                    inside = False
            if inside:
                return -1
        dx, dy, dz = np.float64(rays[i, 3]), np.float64(rays[i, 4]), np.float64(rays[i, 5])
        t_in, entry = 0.0, -1
        for k in range(n_planes):
            if gaps[k] < 0:  # in front of this plane: the ray must enter its half-space
                dn = planes[k, 0] * dx + planes[k, 1] * dy + planes[k, 2] * dz
                if not dn < 0:  # parallel to it or running away: never inside
                    entry = -2
                    break
                t = gaps[k] / dn
                if t > t_in:
                    t_in, entry = t, k
        if entry >= 0:
            for k in range(n_planes):  # the entry point behind every plane the origin is behind
                if gaps[k] >= 0 and gaps[k] - t_in * (planes[k, 0] * dx + planes[k, 1] * dy + planes[k, 2] * dz) < 0:
                    entry = -2
                    break
        if entry < 0:
            t_hit[i] = np.inf
            prim[i] = 0
            bary[i, 0] = 0.0
            bary[i, 1] = 0.0
            continue
        px, py, pz = np.float64(ox) + t_in * dx, np.float64(oy) + t_in * dy, np.float64(oz) + t_in * dz
        best, best_j, bu, bv = -np.inf, plane_start[entry], 0.0, 0.0
        for j in range(plane_start[entry], plane_start[entry + 1]):
            u = bary_maps[j, 0] * px + bary_maps[j, 1] * py + bary_maps[j, 2] * pz + bary_maps[j, 3]
            v = bary_maps[j, 4] * px + bary_maps[j, 5] * py + bary_maps[j, 6] * pz + bary_maps[j, 7]
            inner = min(u, v, 1.0 - u - v)  # >= 0 inside the triangle
            if inner > best:
                best, best_j, bu, bv = inner, j, u, v
        t_hit[i] = np.float32(t_in)
        prim[i] = np.uint32(tris[best_j])
        bary[i, 0] = np.float32(bu)
        bary[i, 1] = np.float32(bv)
    return n
