"""Surface colour of ray hits for the renderer: texture sampling and Lambertian plus ambient shading.

Colours are float32 RGB in [0, 1] (the renderer rounds them to 8 bits); normals are unit vectors in the
camera frame (OpenCV: x right, y down, z forward), turned toward the camera. A pixel's ray is (x, y, 1)
in normalized image coordinates.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from synth_data.renderer import kernels as render_kernels

if TYPE_CHECKING:  # pragma: no cover
    from synth_data.renderer.targets import CastTarget


@dataclass(frozen=True)
class Light:
    """A directional light in the camera frame plus ambient; intensities scale the surface colour."""

    direction: tuple[float, float, float] = (0.3, -0.5, 1.0)  # direction the light travels, camera frame
    diffuse: float = 0.75
    ambient: float = 0.35


_REMAP_ROW = 4096


def texture_maps(u: np.ndarray, v: np.ndarray, image_shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap pixel maps (float32, same shape as u, v) for texture coordinates u, v (OpenGL, v up, wrapping)."""
    h, w = image_shape[:2]
    maps = []
    with np.errstate(invalid="ignore"):  # inf or nan (rays that missed) stay nan
        for c, size in ((u.astype(np.float32), w), (1.0 - v.astype(np.float32), h)):
            m = c - np.floor(c)  # c - floor(c) is c % 1.0 (bit for bit, for finite c) at a fraction of fmod's cost
            m *= size
            m -= 0.5
            maps.append(m)
    return maps[0], maps[1]


def sample_texture(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear samples (N, 3) float32 in [0, 1] of a uint8 image (H, W, 3) at texture coordinates uv (N, 2),
    OpenGL convention (v up), wrapping at the borders."""
    n = len(uv)
    # cv2.remap wants maps under 32767 in each dimension: lay the N samples out as rows of _REMAP_ROW
    rows = max(1, -(-n // _REMAP_ROW))
    width = _REMAP_ROW if n > _REMAP_ROW else max(n, 1)
    map_x = np.zeros(rows * width, np.float32)
    map_y = np.zeros(rows * width, np.float32)
    map_x[:n], map_y[:n] = texture_maps(uv[:, 0], uv[:, 1], image.shape)
    out = cv2.remap(image, map_x.reshape(rows, width), map_y.reshape(rows, width), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_WRAP)
    return out.reshape(-1, 3)[:n].astype(np.float32) * (1.0 / 255.0)


def to_light(light: Light) -> np.ndarray:
    """Unit vector (3,) float32 from a surface toward the light, camera frame (read-only)."""
    return _to_light(tuple(light.direction))


@functools.lru_cache(maxsize=1024)
def _to_light(direction: tuple[float, float, float]) -> np.ndarray:
    """to_light of a light travelling along ``direction`` (cached: one per light)."""
    d = -np.asarray(direction, np.float32)
    d /= np.linalg.norm(d)
    d.setflags(write=False)
    return d


def face_shading(target: CastTarget, R_cam_obj: np.ndarray, origin_obj: np.ndarray,
                 light: Light) -> tuple[np.ndarray, np.ndarray]:
    """Per face of a flat-shaded model: camera-frame unit normals (M, 3) float32 turned toward the camera
    (whose centre is ``origin_obj`` in the model frame, metres) and light factors (M,) float32
    (ambient + diffuse * max(n . light, 0)), in one compiled pass (render_kernels.face_shading)."""
    return face_shading_terms(target, np.ascontiguousarray(R_cam_obj.T, np.float32), origin_obj, to_light(light),
                              np.float32(light.ambient), np.float32(light.diffuse))


def face_shading_terms(target: CastTarget, R32T: np.ndarray, origin_obj: np.ndarray, light_dir: np.ndarray,
                       ambient: np.float32, diffuse: np.float32) -> tuple[np.ndarray, np.ndarray]:
    """face_shading from the terms as the kernels take them: R32T = R_cam_obj^T (float32, contiguous), the light's
    direction toward the light (float32) and its intensities (float32)."""
    m = len(target.face_normals)
    fn_cam, shade = np.empty((m, 3), np.float32), np.empty(m, np.float32)
    origin = np.ascontiguousarray(origin_obj, np.float64)
    render_kernels.face_shading(target.face_normals, target.face_point, R32T, origin, light_dir, ambient, diffuse,
                                fn_cam, shade)
    return fn_cam, shade


def colour_lut(target: CastTarget, shade: np.float32) -> np.ndarray:
    """8-bit output (1, 256, 3) uint8 of one face (face 0) of a single-texture model for each 8-bit texel
    value, for cv2.LUT: the same float32 arithmetic as ``shade_hits`` applies to a sample."""
    colour = target.lut_colour
    if colour is None:  # the unlit colour of each texel value: the same for every pose and light
        level = np.arange(256, dtype=np.uint8).astype(np.float32) * (1.0 / 255.0)
        colour = np.repeat(level[:, None], 3, axis=1)
        if not target.plain_white:
            colour = target.face_colour[:1] * colour
        target.lut_colour = colour
    out = np.clip(colour * shade * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return out[None]


def shade_hits(target: CastTarget, prim: np.ndarray, bary: np.ndarray, R_cam_obj: np.ndarray, xs: np.ndarray,
               ys: np.ndarray, light: Light, origin_obj: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Colour (N, 3) float32 in [0, 1] and camera-frame unit normals (N, 3) of hits on one model: triangles
    ``prim`` (N,), barycentric coordinates ``bary`` (N, 2), rays (xs, ys, 1) (N,) each.

    ``origin_obj`` is the camera centre in the model frame (needed for flat-shaded models, whose side
    facing the camera is then decided once per face)."""
    u, v = bary[:, :1], bary[:, 1:2]
    if target.flat and origin_obj is not None:
        # one normal per face: rotate, turn toward the camera and light each face once, then gather
        fn_cam, shade = face_shading(target, R_cam_obj, origin_obj, light)
        n_cam = np.take(fn_cam, prim, axis=0)
        shade_px = shade[prim][:, None]
    else:
        R32 = R_cam_obj.T.astype(np.float32)
        light_dir = to_light(light)
        cn = target.corner_normals if target.corner_normals is not None else target.vertex_normals[target.faces]
        c = np.take(cn, prim, axis=0)
        n_obj = c[:, 0] * (1.0 - u - v)  # barycentric interpolation of the corner normals
        n_obj += c[:, 1] * u
        n_obj += c[:, 2] * v
        n_cam = n_obj @ R32  # (a float32 matmul: several times faster than row sums here)
        n_cam /= np.maximum(np.sqrt(np.einsum("nd,nd->n", n_cam, n_cam)), 1e-12)[:, None]
        facing = (n_cam[:, 0] * xs + n_cam[:, 1] * ys + n_cam[:, 2]) > 0
        n_cam[facing] *= -1.0
        lit = n_cam[:, 0] * light_dir[0] + n_cam[:, 1] * light_dir[1] + n_cam[:, 2] * light_dir[2]
        shade_px = light.ambient + light.diffuse * np.clip(lit, 0.0, None)[:, None]
    return _base_colour(target, prim, u, v) * shade_px, n_cam


def _base_colour(target: CastTarget, prim: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Unlit surface colour (N, 3) float32 of hits: plain, vertex or face colour times the texture."""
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
    return colour
