"""CPU RGB-D rendering by ray casting (open3d RaycastingScene, Embree): headless, no GPU, no display.

Each model is put in its own ray-casting scene once per process, in its model frame; a render
transforms the camera rays into each object's frame instead of moving geometry, so a new pose costs
nothing to set up. Rays are cast only inside the cone that each object's bounding sphere subtends,
and a crop window is rendered directly at its own resolution (rays only for its pixels). Flat textured
rectangles (background planes) are not ray cast at all: their depth and texture coordinates are worked
out analytically for the whole pixel grid (synth_data.renderer.plane_cast), and convex polyhedra of a few planes
(boxes, the lettered cube, the fingertips) are intersected analytically ray by ray (synth_data.renderer.convex_cast),
giving Embree's hits (depths within a few micrometres). Models are composited by nearest depth.

Depth is z in the camera frame (OpenCV: x right, y down, z forward), metres, 0 where no surface is
hit. Shading is Lambertian plus ambient under one directional light, on the texture, vertex colour or
plain colour of the hit triangle (sampled through the hit's barycentric coordinates).

The per-ray and per-pixel work (ray building, depth test, shading, compositing, the plane intersection) runs
in compiled kernels (synth_data.renderer.kernels) that repeat the numpy arithmetic of synth_data.renderer.shading and
synth_data.renderer.plane_cast bit for bit; texture samples come from cv2.remap.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from synth_data.objects.model import ObjectModel
from synth_data.renderer import convex_cast
from synth_data.renderer import kernels as render_kernels
from synth_data.renderer.plane_cast import plane_params
from synth_data.renderer.shading import Light, colour_lut, face_shading_terms, sample_texture, shade_hits, to_light
from synth_data.renderer.targets import CastTarget, cast_target
from synth_data.sensor.intrinsics import Intrinsics

__all__ = ["Light", "RenderResult", "cast_target", "crop_window", "render", "render_crop", "sample_texture"]


@dataclass
class RenderResult:
    """A rendered RGB-D image: rgb (H, W, 3) uint8, depth (H, W) float32 metres (0 = no return),
    mask (H, W) uint16 instance ids (0 = nothing), normals (H, W, 3) float32 unit normals, camera frame."""

    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    normals: np.ndarray
    intrinsics: Intrinsics


def _sphere_window(centre_cam: np.ndarray, radius: float, cam: Intrinsics) -> tuple[int, int, int, int] | None:
    """Pixel bounds (x0, x1, y0, y1), end-exclusive, covering a sphere's projection; None if not visible."""
    cx, cy, z = (float(v) for v in centre_cam)
    if z + radius <= 1e-6:
        return None
    if z - radius <= 1e-3:  # the camera is inside or very near the sphere: use the whole image
        return 0, cam.width, 0, cam.height
    # conservative: the projection of the sphere lies within the projection of its bounding box front face
    zn = z - radius
    lo_x, hi_x = min((cx - radius) / zn, (cx - radius) / z), max((cx + radius) / zn, (cx + radius) / z)
    lo_y, hi_y = min((cy - radius) / zn, (cy - radius) / z), max((cy + radius) / zn, (cy + radius) / z)
    x0 = max(math.floor(cam.fx * lo_x + cam.cx) - 1, 0)
    x1 = min(math.ceil(cam.fx * hi_x + cam.cx) + 2, cam.width)
    y0 = max(math.floor(cam.fy * lo_y + cam.cy) - 1, 0)
    y1 = min(math.ceil(cam.fy * hi_y + cam.cy) + 2, cam.height)
    if x0 >= x1 or y0 >= y1:
        return None
    return x0, x1, y0, y1


def _camera_terms(intrinsics: Intrinsics) -> np.ndarray:
    """(fx, fy, cx, cy) float64 of the intrinsics, pixels."""
    return np.array([intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy])


@functools.lru_cache(maxsize=64)
def _pixel_rays(intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Normalized image coordinates of the pixel centres, xs (W,) and ys (H,) float32: pixel (c, r) has the
    camera-frame ray (xs[c], ys[r], 1). Read-only (cached per intrinsics)."""
    xs = (np.arange(intrinsics.width).astype(np.float32) - np.float32(intrinsics.cx)) / np.float32(intrinsics.fx)
    ys = (np.arange(intrinsics.height).astype(np.float32) - np.float32(intrinsics.cy)) / np.float32(intrinsics.fy)
    xs.setflags(write=False)
    ys.setflags(write=False)
    return xs, ys


def _cone_mask(centre_cam: np.ndarray, radius: float, window: tuple[int, int, int, int], xs: np.ndarray,
               ys: np.ndarray) -> np.ndarray:
    """Which pixels of ``window`` (bool, window-sized) have rays through a sphere (centre (3,) camera frame,
    radius, metres), slightly enlarged so that no ray that could hit it is left out."""
    x0, x1, y0, y1 = window
    c = np.asarray(centre_cam, float)
    r = radius * 1.002 + 1e-6
    k = float(c @ c) - r * r
    if k <= 0:  # the camera is inside the sphere: every ray
        return np.ones((y1 - y0, x1 - x0), bool)
    gx, gy = xs[x0:x1].astype(np.float64)[None, :], ys[y0:y1].astype(np.float64)[:, None]
    dc = gx * c[0] + (gy * c[1] + c[2])  # the ray d meets the sphere iff d . c > 0, (d . c)^2 >= |d|^2 k
    return (dc > 0) & (dc * dc >= (gx * gx + (gy * gy + 1.0)) * k)


@dataclass
class _Frame:
    """The image being composited: flat (H*W, ...) depth (inf = nothing yet), rgb, instance mask, normals."""

    depth: np.ndarray
    rgb: np.ndarray
    mask: np.ndarray
    normals: np.ndarray


@dataclass(frozen=True)
class _View:
    """What the draws of one render share, in the forms the kernels take: the camera's normalized pixel
    coordinates xs (W,), ys (H,) float32 and (fx, fy, cx, cy) float64; the light's direction toward the light
    (float32) and its ambient and diffuse intensities (float32)."""

    intrinsics: Intrinsics
    light: Light
    xs: np.ndarray
    ys: np.ndarray
    cam: np.ndarray
    light_dir: np.ndarray
    ambient: np.float32
    diffuse: np.float32

    @staticmethod
    def of(intrinsics: Intrinsics, light: Light) -> _View:
        xs, ys = _pixel_rays(intrinsics)
        return _View(intrinsics, light, xs, ys, _camera_terms(intrinsics), to_light(light), np.float32(light.ambient),
                     np.float32(light.diffuse))


def _draw_mesh(frame: _Frame, target: CastTarget, T: np.ndarray, inst: int, view: _View, nthreads: int) -> None:
    """Ray cast one model (Embree) where its bounding sphere can be and keep the hits nearer than the frame's."""
    intrinsics, light = view.intrinsics, view.light
    R, t = np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3])
    centre_cam = R @ target.centre + t
    window = _sphere_window(centre_cam, target.radius, intrinsics)
    if window is None:
        return
    xs, ys = view.xs, view.ys
    x0, x1, y0, y1 = window
    # rays whose pixel already holds a surface nearer than this model's bounding sphere cannot hit it
    # nearer: leave them out (exact, whatever the order of the models)
    near = np.float32(centre_cam[2] - target.radius - 1e-6)
    origin_obj = -R.T @ t
    R32, origin32 = R.astype(np.float32), origin_obj.astype(np.float32)
    size = (x1 - x0) * (y1 - y0)
    rays, pix = np.empty((size, 6), np.float32), np.empty(size, np.int64)
    # only rays within a pixel of the projection of the convex hull (or, failing that, the bounding sphere's cone)
    n_poly = render_kernels.hull_polygon(target.hull, R, t, view.cam, target.poly)
    if n_poly > 0:
        n = render_kernels.polygon_rays(target.poly, n_poly, x0, x1, y0, y1, intrinsics.width, frame.depth, near,
                                        xs, ys, R32, origin32, rays, pix)
    else:
        cand = _cone_mask(centre_cam, target.radius, window, xs, ys).view(np.uint8)
        n = render_kernels.gather_rays(cand, x0, y0, intrinsics.width, frame.depth, near, xs, ys, R32, origin32,
                                       rays, pix)
    if n == 0:
        return
    t_hit, prim, bary = _cast(target, rays, n, nthreads)
    R32T = np.ascontiguousarray(R32.T)
    if target.flat:  # one normal and light factor per face, worked out once
        fn_cam, face_shade = face_shading_terms(target, R32T, origin_obj, view.light_dir, view.ambient, view.diffuse)
    else:
        fn_cam, face_shade = _NO_FACES
    pix = pix[:n]
    maps, deferred, factors = _sample_buffers(n) if target.tex_mode == 1 else _NO_DEFERRED
    kept, n_tex = render_kernels.shade_mesh(
        t_hit, prim, bary, pix, intrinsics.width, xs, ys, frame.depth, frame.rgb, frame.mask, frame.normals,
        np.uint16(inst), target.flat, fn_cam, face_shade, target.k_corner_normals, R32T, view.light_dir,
        view.ambient, view.diffuse, target.colour_mode, target.k_face_colour, target.k_vertex_colours,
        target.k_faces, target.tex_mode, target.k_face_texture, target.k_uv_basis, target.tex_data, target.tex_meta,
        maps, deferred, factors)
    if n_tex:
        render_kernels.compose_deferred(_remap(target.textures[0], maps, n_tex), deferred, factors, n_tex, frame.rgb)
    if kept == -1:  # one hit of a smooth model: shaded by numpy (see shade_mesh)
        i = np.flatnonzero(t_hit < frame.depth[pix])
        p = pix[i]
        colour, n_cam = shade_hits(target, prim[i].astype(np.int64), bary[i], R, xs[p % intrinsics.width],
                                   ys[p // intrinsics.width], light, origin_obj)
        frame.depth[p] = t_hit[i]
        frame.rgb[p] = np.clip(colour * 255.0 + 0.5, 0, 255).astype(np.uint8)
        frame.mask[p] = inst
        frame.normals[p] = n_cam


def _cast(target: CastTarget, rays: np.ndarray, n: int, nthreads: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The first ``n`` rays (model frame) cast at a model: depth along the ray t_hit (n,) float32 (inf = miss),
    triangle (n,) uint32 and barycentric (u, v) (n, 2) float32; analytically for a convex polyhedron (unless
    the camera is inside it), else by Embree."""
    convex = target.convex
    if convex is not None:
        t_hit, prim, bary = np.empty(n, np.float32), np.empty(n, np.uint32), np.empty((n, 2), np.float32)
        if convex_cast.cast_convex(convex.planes, convex.plane_start, convex.tris, convex.bary_maps, rays, n, t_hit,
                                   prim, bary) == n:
            return t_hit, prim, bary
    hit = target.scene.cast_rays(o3d.core.Tensor.from_numpy(rays[:n]), nthreads=nthreads)
    return hit["t_hit"].numpy(), hit["primitive_ids"].numpy(), hit["primitive_uvs"].numpy()


_NO_FACES = (np.zeros((1, 3), np.float32), np.zeros(1, np.float32))
"""Placeholders for the per-face normals and light factors of a smooth-shaded model."""
_NO_DEFERRED = (np.zeros((2, 1), np.float32), np.zeros(1, np.int64), np.zeros((1, 4), np.float32))
"""Placeholders for the deferred texture samples of a model without a single texture."""
_REMAP_ROW = 4096
"""Samples per row of the maps given to cv2.remap (which wants maps under 32767 in each dimension)."""


def _sample_buffers(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Buffers for up to ``n`` deferred texture samples: maps (2, m) float32 with m >= n a whole number of
    cv2.remap rows, frame pixels (n,) int64, base colour and light factors (n, 4) float32."""
    m = -(-n // _REMAP_ROW) * _REMAP_ROW
    return np.empty((2, m), np.float32), np.empty(n, np.int64), np.empty((n, 4), np.float32)


def _remap(texture: np.ndarray, maps: np.ndarray, n: int) -> np.ndarray:
    """cv2.remap (bilinear, wrapping) samples (>= n, 3) uint8 of ``texture`` at the first n map coordinates
    (pixels) in ``maps`` (2, m) float32, laid out in rows of _REMAP_ROW."""
    width = min(n, _REMAP_ROW)
    total = -(-n // width) * width
    maps[:, n:total] = 0.0
    mx, my = maps[0, :total].reshape(-1, width), maps[1, :total].reshape(-1, width)
    return cv2.remap(texture, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP).reshape(-1, 3)


def _draw_rectangle(frame: _Frame, target: CastTarget, T: np.ndarray, inst: int, view: _View,
                    deferred_textures: list | None = None) -> None:
    """Intersect a flat rectangle with every pixel's ray analytically and keep the hits nearer than the frame's.

    A textured rectangle's colours are sampled at once, or, given ``deferred_textures``, left there for
    ``_finish_rectangle`` once every model is drawn: then only the pixels it still holds are sampled."""
    xs, ys = view.xs, view.ys
    textured = target.face_texture is not None
    geo, check, uv = plane_params(target.rectangle, T, xs, ys)
    R, t = T[:3, :3], T[:3, 3]
    fn_cam, shade = face_shading_terms(target, np.ascontiguousarray(R.T, np.float32), -R.T @ t, view.light_dir,
                                       view.ambient, view.diffuse)  # the same for both triangles
    if textured:
        texture = target.textures[0]
        colour = _NO_COLOUR
        maps, deferred, _ = _sample_buffers(len(frame.depth))
    else:
        base = np.ones(3, np.float32) if target.plain_white else target.face_colour[0]
        colour = np.clip(base * shade[0] * 255.0 + 0.5, 0, 255).astype(np.uint8)
        texture, (maps, deferred, _) = _NO_TEXTURE, _NO_DEFERRED
    kept = render_kernels.plane_composite(xs, ys, geo, check, uv, textured, texture.shape[0], texture.shape[1], colour,
                                          np.ascontiguousarray(fn_cam[0]), frame.depth, frame.rgb, frame.mask,
                                          frame.normals, np.uint16(inst), maps, deferred)
    if textured and kept:
        pending = (target, shade[0], maps, deferred, kept, inst)
        if deferred_textures is None:
            _finish_rectangle(frame, *pending, only_held=False)
        else:
            deferred_textures.append(pending)


def _finish_rectangle(frame: _Frame, target: CastTarget, shade: np.float32, maps: np.ndarray, deferred: np.ndarray,
                      kept: int, inst: int, only_held: bool = True) -> None:
    """Sample a textured rectangle's colour (cv2.remap through its 8-bit colour table) at its ``kept`` pixels
    ``deferred`` (map coordinates in ``maps``), or, ``only_held``, at those whose instance id is still its own."""
    if only_held:
        kept = render_kernels.keep_held(maps, deferred, kept, frame.mask, np.uint16(inst))
    if kept:
        render_kernels.compose_lut(_remap(target.textures[0], maps, kept), deferred, colour_lut(target, shade)[0],
                                   kept, frame.rgb)


_NO_COLOUR = np.zeros(3, np.uint8)
_NO_TEXTURE = np.zeros((1, 1, 3), np.uint8)


def render(models: ObjectModel | Sequence[ObjectModel], T_cam_objs: np.ndarray | Sequence[np.ndarray],
           intrinsics: Intrinsics, *, light: Light | None = None, instance_ids: Sequence[int] | None = None,
           background: np.ndarray | None = None, nthreads: int = 0) -> RenderResult:
    """Render models at poses ``T_cam_obj`` (4x4, metres) through ``intrinsics`` (full frame or a crop).

    Instance ids default to 1, 2, ... in the order given. ``background`` is an RGB image (H, W, 3)
    uint8 shown where nothing is hit (black by default). ``nthreads`` is passed to Embree (0 = all).
    """
    if isinstance(models, ObjectModel):
        models, T_cam_objs = [models], [T_cam_objs]
    if len(models) != len(T_cam_objs):
        raise ValueError(f"{len(models)} models but {len(T_cam_objs)} poses")
    if instance_ids is not None and len(instance_ids) != len(models):
        raise ValueError(f"{len(models)} models but {len(instance_ids)} instance ids")
    light = light or Light()
    ids = list(instance_ids) if instance_ids is not None else list(range(1, len(models) + 1))
    h, w = intrinsics.height, intrinsics.width
    rgb = np.zeros((h * w, 3), np.uint8) if background is None else \
        np.ascontiguousarray(background, dtype=np.uint8).reshape(h * w, 3).copy()
    frame = _Frame(depth=np.full(h * w, np.inf, np.float32), rgb=rgb, mask=np.zeros(h * w, np.uint16),
                   normals=np.zeros((h * w, 3), np.float32))
    targets = [cast_target(model) for model in models]
    # rectangles first: a background plane then fills whole arrays, and meshes behind it are culled; the
    # nearest surface wins whatever the order (only exactly equal depths could tell the order apart)
    # a textured rectangle's colour is sampled last, only where it is still seen; that needs the instance ids
    # to tell the models apart
    deferred_textures = [] if len(set(ids)) == len(ids) else None
    view = _View.of(intrinsics, light)
    for k in sorted(range(len(targets)), key=lambda k: targets[k].rectangle is None):
        T = np.asarray(T_cam_objs[k], dtype=float)
        if targets[k].rectangle is not None:
            _draw_rectangle(frame, targets[k], T, ids[k], view, deferred_textures)
        else:
            _draw_mesh(frame, targets[k], T, ids[k], view, nthreads)
    for pending in deferred_textures or ():
        _finish_rectangle(frame, *pending)
    depth = frame.depth
    render_kernels.no_return_to_zero(depth)
    return RenderResult(rgb=frame.rgb.reshape(h, w, 3), depth=depth.reshape(h, w), mask=frame.mask.reshape(h, w),
                        normals=frame.normals.reshape(h, w, 3), intrinsics=intrinsics)


def crop_window(T_cam_obj: np.ndarray, centre_obj: np.ndarray, diameter: float, intrinsics: Intrinsics,
                margin: float = 1.1) -> tuple[float, float, float]:
    """The square crop (x0, y0, side), pixels: ``margin`` x the object's diameter (metres) around the
    projection of its centre ``centre_obj`` (model frame, metres), sized at that centre's depth, as
    se(3)-TrackNet crops. ``x0, y0`` index the first pixel's centre in the full image."""
    T = np.asarray(T_cam_obj, float)
    c = T[:3, :3] @ np.asarray(centre_obj, float) + T[:3, 3]
    z = max(float(c[2]), 1e-3)
    u = intrinsics.fx * c[0] / z + intrinsics.cx
    v = intrinsics.fy * c[1] / z + intrinsics.cy
    side = margin * diameter * 0.5 * (intrinsics.fx + intrinsics.fy) / z
    return u - side / 2.0 + 0.5, v - side / 2.0 + 0.5, side


def render_crop(models: ObjectModel | Sequence[ObjectModel], T_cam_objs: np.ndarray | Sequence[np.ndarray],
                intrinsics: Intrinsics, window: tuple[float, float, float], out_px: int,
                **kwargs) -> RenderResult:
    """Render only a square window (x0, y0, side) of the full image, resampled to out_px x out_px pixels."""
    x0, y0, side = window
    return render(models, T_cam_objs, intrinsics.crop(x0, y0, side, out_px), **kwargs)
