"""Analytic ray casting of flat textured rectangles (background planes): depth and texture coordinates in numpy.

A rectangle (two triangles over four corners, ``clutter.textured_plane``) needs no ray-casting structure:
the depth along each pixel's ray is the ray-plane intersection, and the texture coordinates are an
affine function of the hit point. Computing them for a whole pixel grid by broadcasting a row and a
column costs a few array operations, far less than casting one Embree ray per pixel, and gives the same
hits (depth within float32 rounding, metres). The renderer does this per pixel in a compiled kernel
(render_kernels.plane_composite) from ``plane_params``; ``cast_rectangle`` is the numpy form of the same sums.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from synth_data.objects.model import ObjectModel
from synth_data.vec3 import cross3


@dataclass(frozen=True)
class Rectangle:
    """A parallelogram in its model frame: corner ``origin`` and edges ``e1``, ``e2`` (metres), unit normal
    of its triangles, and texture coordinates uv = uv0 + s duv1 + t duv2 at origin + s e1 + t e2."""

    origin: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    normal: np.ndarray
    uv0: np.ndarray
    duv1: np.ndarray
    duv2: np.ndarray


def rectangle_of(model: ObjectModel) -> Rectangle | None:
    """The model as a Rectangle if it is one: four corners, faces (0, 1, 2) and (0, 2, 3) of a parallelogram,
    one colour, one texture (or none) mapped affinely, no vertex colours; otherwise None."""
    v, f = np.asarray(model.vertices, float), np.asarray(model.faces)
    if v.shape != (4, 3) or f.shape != (2, 3) or not np.array_equal(f, [[0, 1, 2], [0, 2, 3]]):
        return None
    if model.vertex_colours is not None or not np.array_equal(model.face_colour[0], model.face_colour[1]):
        return None
    e1, e2 = v[1] - v[0], v[3] - v[0]
    scale = max(float(np.abs(v).max()), 1e-9)
    if np.abs(v[2] - (v[0] + e1 + e2)).max() > 1e-12 * scale:
        return None
    n = np.cross(e1, e2)
    if np.linalg.norm(n) < 1e-12 * scale * scale:
        return None
    uv0 = duv1 = duv2 = np.zeros(2)
    if model.face_texture is not None:
        if model.face_uv is None or model.face_texture[0] != model.face_texture[1] or model.face_texture[0] < 0:
            return None
        uv = np.asarray(model.face_uv, float)  # (2, 3, 2): corners (0, 1, 2) and (0, 2, 3)
        if np.abs(uv[0, 0] - uv[1, 0]).max() > 1e-6 or np.abs(uv[0, 2] - uv[1, 1]).max() > 1e-6:
            return None
        uv0, duv1, duv2 = uv[0, 0], uv[0, 1] - uv[0, 0], uv[1, 2] - uv[0, 0]
        if np.abs(uv[0, 2] - (uv0 + duv1 + duv2)).max() > 1e-5 * max(1.0, float(np.abs(uv).max())):
            return None
    return Rectangle(origin=v[0], e1=e1, e2=e2, normal=n / np.linalg.norm(n), uv0=uv0, duv1=duv1, duv2=duv2)


@dataclass
class PlaneHits:
    """Where a pixel grid's rays meet a rectangle: ``depth`` (H, W) float32 metres (camera z, inf where
    missed), ``hit`` (H, W) bool (None: every ray hits), texture coordinates ``u``, ``v`` (H, W) float32
    (None when untextured; meaningful where hit)."""

    depth: np.ndarray
    hit: np.ndarray | None
    u: np.ndarray | None
    v: np.ndarray | None


def plane_params(rect: Rectangle, T_cam_obj: np.ndarray, xs: np.ndarray,
                 ys: np.ndarray) -> tuple[np.ndarray, bool, np.ndarray]:
    """What ``render_kernels.plane_composite`` needs to intersect the rays (x, y, 1) of the pixel grid xs (W,) x
    ys (H,) with the rectangle at pose ``T_cam_obj`` (4x4, metres): ``geo`` (12,) float64 (num, n, g1, p0 . g1,
    g2, p0 . g2), whether the edges must be tested (False when every ray of the grid hits), and ``uv`` (2, 4)
    float32 with texture coordinate k = z (x, y, 1) . uv[k, :3] + uv[k, 3] at the hit of depth z."""
    T = np.asarray(T_cam_obj, float)
    R, t = T[:3, :3], T[:3, 3]
    p0, n = R @ rect.origin + t, R @ rect.normal
    E1, E2 = R @ rect.e1, R @ rect.e2
    area = float(cross3(E1, E2) @ n)
    g1, g2 = cross3(E2, n) / area, cross3(n, E1) / area  # s = (q - p0) . g1, t = (q - p0) . g2
    num = float(n @ p0)
    x, y = xs.astype(np.float64), ys.astype(np.float64)
    geo = np.array([num, *n, *g1, p0 @ g1, *g2, p0 @ g2], np.float64)
    uv = np.zeros((2, 4), np.float32)
    for k in range(2):  # uv = uv0 + s duv1 + t duv2, with s and t affine in the hit point depth * (x, y, 1)
        c = g1 * rect.duv1[k] + g2 * rect.duv2[k]
        uv[k, :3], uv[k, 3] = c, rect.uv0[k] - p0 @ c
    return geo, not _covers_grid(num, n, p0, g1, g2, x, y), uv


def cast_rectangle(rect: Rectangle, T_cam_obj: np.ndarray, xs: np.ndarray, ys: np.ndarray,
                   textured: bool) -> PlaneHits:
    """Intersect the rays (x, y, 1) of the pixel grid xs (W,) x ys (H,) (normalized image coordinates) with
    the rectangle at pose ``T_cam_obj`` (4x4, metres), in numpy (the reference of the renderer's kernel).
    Depth is computed in float64, then rounded."""
    geo, check, uvc = plane_params(rect, T_cam_obj, xs, ys)
    x, y = xs.astype(np.float64), ys.astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        depth64 = geo[0] / (x[None, :] * geo[1] + (y[:, None] * geo[2] + geo[3]))  # the ray (x, y, 1) at z = depth
        hit = None
        if check:
            s = depth64 * (x[None, :] * geo[4] + (y[:, None] * geo[5] + geo[6])) - geo[7]
            tt = depth64 * (x[None, :] * geo[8] + (y[:, None] * geo[9] + geo[10])) - geo[11]
            hit = (depth64 > 0) & (s >= 0) & (s <= 1) & (tt >= 0) & (tt <= 1)
    depth = depth64.astype(np.float32)
    if hit is not None:
        depth[~hit] = np.inf
    u = v = None
    if textured:
        u, v = (_affine_in_hit(depth, x, y, uvc[k, 3], uvc[k, :3]) for k in range(2))
    return PlaneHits(depth=depth, hit=hit, u=u, v=v)


def _affine_in_hit(depth: np.ndarray, x: np.ndarray, y: np.ndarray, c0: float, c: np.ndarray) -> np.ndarray:
    """c0 + c . (depth (x, y, 1)) over the grid (float32): an affine function of the hit point."""
    f = np.float32
    with np.errstate(invalid="ignore", over="ignore"):
        lin = x.astype(f)[None, :] * f(c[0]) + (y.astype(f)[:, None] * f(c[1]) + f(c[2]))
        lin *= depth
        lin += f(c0)
        return lin


def _covers_grid(num: float, n: np.ndarray, p0: np.ndarray, g1: np.ndarray, g2: np.ndarray, x: np.ndarray,
                 y: np.ndarray) -> bool:
    """Whether every ray of the grid hits the rectangle: its four corner rays do, in front of the camera and
    clear of the edges (the grid's rays fill a convex cone, whose section by the plane is the convex hull
    of the corners' hits)."""
    cx, cy = np.array([x[0], x[-1], x[0], x[-1]]), np.array([y[0], y[0], y[-1], y[-1]])
    with np.errstate(divide="ignore", invalid="ignore"):
        d = num / (cx * n[0] + cy * n[1] + n[2])
        s = d * (cx * g1[0] + cy * g1[1] + g1[2]) - p0 @ g1
        t = d * (cx * g2[0] + cy * g2[1] + g2[2]) - p0 @ g2
    margin = 1e-9
    return bool(np.all(d > 0) and np.all((s > margin) & (s < 1 - margin) & (t > margin) & (t < 1 - margin)))
