"""CPU RGB-D rendering by ray casting (open3d RaycastingScene, Embree): headless, no GPU, no display.

Each model is put in its own ray-casting scene once per process, in its model frame; a render
transforms the camera rays into each object's frame instead of moving geometry, so a new pose costs
nothing to set up. Rays are cast only inside each object's projected bounding sphere, and a crop
window is rendered directly at its own resolution (rays only for its pixels).

Depth is z in the camera frame (OpenCV: x right, y down, z forward), metres, 0 where no surface is
hit. Shading is Lambertian plus ambient under one directional light, on the texture, vertex colour or
plain colour of the hit triangle (sampled through the hit's barycentric coordinates).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from synth_data.intrinsics import Intrinsics
from synth_data.mesh import ObjectModel


@dataclass(frozen=True)
class Light:
    """A directional light in the camera frame plus ambient; intensities scale the surface colour."""

    direction: tuple[float, float, float] = (0.3, -0.5, 1.0)  # direction the light travels, camera frame
    diffuse: float = 0.75
    ambient: float = 0.35


@dataclass
class RenderResult:
    """A rendered RGB-D image: rgb (H, W, 3) uint8, depth (H, W) float32 metres (0 = no return),
    mask (H, W) uint16 instance ids (0 = nothing), normals (H, W, 3) float32 unit normals, camera frame."""

    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    normals: np.ndarray
    intrinsics: Intrinsics


class _CastTarget:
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
        # precomputed for shading: per-corner normals, or per-face normals where the mesh is flat shaded
        # (every corner normal equals its face's normal: boxes with split vertices, planes, the cube)
        tri = model.vertices[model.faces]
        fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-20)
        corner = self.vertex_normals[model.faces]  # (M, 3, 3)
        self.flat = bool(np.all(np.abs(corner - fn[:, None, :].astype(np.float32)) < 1e-5))
        self.face_normals = fn.astype(np.float32)
        self.face_point = tri[:, 0]  # a point of each face's plane, model frame
        self.corner_normals = None if self.flat else np.ascontiguousarray(corner)
        self.plain_white = self.vertex_colours is None and bool(np.all(self.face_colour == 1.0))
        self.single_texture = (self.face_texture is not None and len(self.textures) == 1
                               and bool(np.all(self.face_texture == 0)))
        if self.face_uv is not None:  # uv0, uv1 - uv0, uv2 - uv0 per face: one gather per hit
            fuv = self.face_uv.astype(np.float32)
            self.uv_basis = np.ascontiguousarray(np.concatenate([fuv[:, 0], fuv[:, 1] - fuv[:, 0],
                                                                 fuv[:, 2] - fuv[:, 0]], axis=1))


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (N, 3), unit length (zero for unused vertices)."""
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    vn = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    return (vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-20)).astype(np.float32)


_TARGETS: dict[str, _CastTarget] = {}


def cast_target(model: ObjectModel) -> _CastTarget:
    """The cached ray-casting structures of a model in this process (built on first use)."""
    target = _TARGETS.pop(model.uid, None)
    if target is None:
        while len(_TARGETS) >= 64:  # least recently used first: the object, used every pair, stays
            _TARGETS.pop(next(iter(_TARGETS)))
        target = _CastTarget(model)
    _TARGETS[model.uid] = target  # (re)inserted last = most recently used
    return target


def sample_texture(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear samples (N, 3) float32 in [0, 1] of a uint8 image (H, W, 3) at texture coordinates uv (N, 2),
    OpenGL convention (v up), wrapping at the borders."""
    h, w = image.shape[:2]
    n = len(uv)
    # cv2.remap wants maps under 32767 in each dimension: lay the N samples out as rows of _REMAP_ROW
    rows = max(1, -(-n // _REMAP_ROW))
    width = _REMAP_ROW if n > _REMAP_ROW else max(n, 1)
    map_x = np.zeros(rows * width, np.float32)
    map_y = np.zeros(rows * width, np.float32)
    map_x[:n] = (uv[:, 0].astype(np.float32) % 1.0) * w - 0.5
    map_y[:n] = ((1.0 - uv[:, 1].astype(np.float32)) % 1.0) * h - 0.5
    out = cv2.remap(image, map_x.reshape(rows, width), map_y.reshape(rows, width), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_WRAP)
    return out.reshape(-1, 3)[:n].astype(np.float32) * (1.0 / 255.0)


_REMAP_ROW = 4096


def _sphere_window(centre_cam: np.ndarray, radius: float, cam: Intrinsics) -> tuple[int, int, int, int] | None:
    """Pixel bounds (x0, x1, y0, y1), end-exclusive, covering a sphere's projection; None if not visible."""
    z = centre_cam[2]
    if z + radius <= 1e-6:
        return None
    if z - radius <= 1e-3:  # the camera is inside or very near the sphere: use the whole image
        return 0, cam.width, 0, cam.height
    # conservative: the projection of the sphere lies within the projection of its bounding box front face
    zn = z - radius
    xs = [(centre_cam[0] - radius) / zn, (centre_cam[0] + radius) / zn, (centre_cam[0] - radius) / z,
          (centre_cam[0] + radius) / z]
    ys = [(centre_cam[1] - radius) / zn, (centre_cam[1] + radius) / zn, (centre_cam[1] - radius) / z,
          (centre_cam[1] + radius) / z]
    x0 = int(np.floor(cam.fx * min(xs) + cam.cx)) - 1
    x1 = int(np.ceil(cam.fx * max(xs) + cam.cx)) + 2
    y0 = int(np.floor(cam.fy * min(ys) + cam.cy)) - 1
    y1 = int(np.ceil(cam.fy * max(ys) + cam.cy)) + 2
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, cam.width), min(y1, cam.height)
    if x0 >= x1 or y0 >= y1:
        return None
    return x0, x1, y0, y1


def _shade(target: _CastTarget, prim: np.ndarray, bary: np.ndarray, R_cam_obj: np.ndarray,
           dirs_cam: np.ndarray, light: Light, origin_obj: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Colour (N, 3) float in [0, 1] and camera-frame unit normals (N, 3) of hits on one model.

    ``origin_obj`` is the camera centre in the model frame (needed for flat-shaded models, whose side
    facing the camera is then decided once per face)."""
    u, v = bary[:, :1], bary[:, 1:2]
    R32 = R_cam_obj.T.astype(np.float32)
    to_light = -np.asarray(light.direction, np.float32)
    to_light /= np.linalg.norm(to_light)
    if target.flat and origin_obj is not None:
        # one normal per face: rotate, turn toward the camera and light each face once, then gather
        fn_cam = target.face_normals @ R32
        back = np.einsum("md,md->m", origin_obj[None, :] - target.face_point, target.face_normals) < 0
        fn_cam[back] *= -1.0
        shade = (light.ambient + light.diffuse * np.clip(fn_cam @ to_light, 0.0, None)).astype(np.float32)
        n_cam = np.take(fn_cam, prim, axis=0)
        shade_px = shade[prim][:, None]
    else:
        w0 = 1.0 - u - v
        cn = target.corner_normals if target.corner_normals is not None else target.vertex_normals[target.faces]
        c = np.take(cn, prim, axis=0)
        n_obj = w0 * c[:, 0] + u * c[:, 1] + v * c[:, 2]
        n_cam = _rows_times(n_obj, R32)
        n_cam /= np.maximum(np.linalg.norm(n_cam, axis=1, keepdims=True), 1e-12)
        facing = (n_cam[:, 0] * dirs_cam[:, 0] + n_cam[:, 1] * dirs_cam[:, 1] + n_cam[:, 2] * dirs_cam[:, 2]) > 0
        n_cam[facing] *= -1.0
        lit = n_cam[:, 0] * to_light[0] + n_cam[:, 1] * to_light[1] + n_cam[:, 2] * to_light[2]
        shade_px = light.ambient + light.diffuse * np.clip(lit, 0.0, None)[:, None]
    if target.plain_white:
        colour = None
    elif target.vertex_colours is not None:
        vc = target.vertex_colours
        tri = np.take(target.faces, prim, axis=0)
        w0 = 1.0 - u - v
        colour = (w0 * np.take(vc, tri[:, 0], axis=0) + u * np.take(vc, tri[:, 1], axis=0)
                  + v * np.take(vc, tri[:, 2], axis=0))
    else:
        colour = np.take(target.face_colour, prim, axis=0)
    if target.face_texture is not None:
        if target.single_texture:
            groups = [(0, None)]
        else:
            tex_id = target.face_texture[prim]
            groups = [(k, np.nonzero(tex_id == k)[0]) for k in range(len(target.textures))]
        for k, sel in groups:
            if sel is not None and not len(sel):
                continue
            basis = np.take(target.uv_basis, prim if sel is None else prim[sel], axis=0)
            us, vs = (u, v) if sel is None else (u[sel], v[sel])
            uv = basis[:, 0:2] + us * basis[:, 2:4] + vs * basis[:, 4:6]
            sample = sample_texture(target.textures[k], uv)
            if colour is None:
                colour = np.ones((len(prim), 3), np.float32) if sel is not None else sample
                if sel is None:
                    continue
            if sel is None:
                colour = colour * sample
            else:
                colour[sel] = colour[sel] * sample
    if colour is None:
        colour = np.ones((len(prim), 3), np.float32)
    return colour * shade_px, n_cam


def _rows_times(a: np.ndarray, M: np.ndarray) -> np.ndarray:
    """a @ M for a tall (N, 3) array and a 3 x 3 matrix, as three scaled row sums (numpy's matmul is slow
    for such shapes)."""
    return a[:, 0:1] * M[0] + a[:, 1:2] * M[1] + a[:, 2:3] * M[2]


def _put_rows(dst: np.ndarray, idx: np.ndarray, src: np.ndarray) -> None:
    """dst[idx] = src for C-contiguous (N, k) arrays, one row as one item (much faster than row indexing)."""
    item = np.dtype((np.void, dst.dtype.itemsize * dst.shape[1]))
    dst.view(item).reshape(-1)[idx] = np.ascontiguousarray(src, dtype=dst.dtype).view(item).reshape(-1)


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
    light = light or Light()
    ids = list(instance_ids) if instance_ids is not None else list(range(1, len(models) + 1))
    h, w = intrinsics.height, intrinsics.width
    depth = np.full(h * w, np.inf, np.float32)
    rgb = np.zeros((h * w, 3), np.uint8) if background is None else \
        np.ascontiguousarray(background, dtype=np.uint8).reshape(h * w, 3).copy()
    mask = np.zeros(h * w, np.uint16)
    normals = np.zeros((h * w, 3), np.float32)
    for model, T, inst in zip(models, T_cam_objs, ids, strict=True):
        target = cast_target(model)
        T = np.asarray(T, dtype=float)
        R, t = T[:3, :3], T[:3, 3]
        centre_cam = R @ target.centre + t
        window = _sphere_window(centre_cam, target.radius, intrinsics)
        if window is None:
            continue
        x0, x1, y0, y1 = window
        ww = x1 - x0
        pix = (np.arange(y0, y1)[:, None] * w + np.arange(x0, x1)[None, :]).reshape(-1)
        # rays whose pixel already holds a surface nearer than this model's bounding sphere cannot hit it
        # nearer: leave them out (exact, whatever the order of the models)
        near = np.float32(centre_cam[2] - target.radius - 1e-6)
        todo = np.nonzero(depth[pix] > near)[0] if np.isfinite(depth[pix]).any() else None
        if todo is not None:
            if len(todo) == 0:
                continue
            pix = pix[todo]
            cols, rows = todo % ww + x0, todo // ww + y0
        else:
            cols, rows = np.tile(np.arange(x0, x1), y1 - y0), np.repeat(np.arange(y0, y1), ww)
        dirs_cam = np.empty((len(pix), 3), np.float32)
        dirs_cam[:, 0] = (cols.astype(np.float32) - np.float32(intrinsics.cx)) / np.float32(intrinsics.fx)
        dirs_cam[:, 1] = (rows.astype(np.float32) - np.float32(intrinsics.cy)) / np.float32(intrinsics.fy)
        dirs_cam[:, 2] = 1.0
        rays = np.empty((len(dirs_cam), 6), np.float32)
        origin_obj = -R.T @ t
        rays[:, :3] = origin_obj.astype(np.float32)
        rays[:, 3:] = _rows_times(dirs_cam, R.astype(np.float32))  # R^T d for each row
        hit = target.scene.cast_rays(o3d.core.Tensor(rays), nthreads=nthreads)
        t_hit = hit["t_hit"].numpy()
        closer = np.nonzero(t_hit < depth[pix])[0]
        if len(closer) == 0:
            continue
        prim = hit["primitive_ids"].numpy()[closer].astype(np.int64)
        bary = np.take(hit["primitive_uvs"].numpy(), closer, axis=0)
        colour, n_cam = _shade(target, prim, bary, R, np.take(dirs_cam, closer, axis=0), light, origin_obj)
        idx = pix[closer]
        depth[idx] = t_hit[closer]
        _put_rows(rgb, idx, np.clip(colour * 255.0 + 0.5, 0, 255).astype(np.uint8))
        mask[idx] = inst
        _put_rows(normals, idx, n_cam)
    depth[~np.isfinite(depth)] = 0.0
    depth, mask = depth.reshape(h, w), mask.reshape(h, w)
    rgb8, normals = rgb.reshape(h, w, 3), normals.reshape(h, w, 3)
    return RenderResult(rgb=rgb8, depth=depth, mask=mask, normals=normals, intrinsics=intrinsics)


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
