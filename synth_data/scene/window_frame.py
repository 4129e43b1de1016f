"""Frame k of the hand scene for a wall-clock loop: only the image window that can change is rendered and noised.

    bank = make_static_bank(setup)              # once: the static layer and its noisy renditions
    f = render_window_frame(setup, k, bank)    # a few ms: f["rgb"], f["depth"] full size, f["window"]

hand_scene.render_frame renders and noises the whole 640 x 480 image every frame (~75 ms of CPU here). Most of it
never changes: the palm plate, hand body, table and wall (the static layer, hand_scene.static_layer) stand still,
and the palm rotary only moves the coupled pair's bases, which are part of the fingers. This renders, frame by
frame, only the window that can change: the projected bounding spheres of the object and of every finger link
drawn (with a margin that covers the sensor's blur and depth-edge reach), composited on the static layer's crop
by nearest depth, the same fingers lowered past the same occlusion limit as render_frame, and puts the D415 model
(synth_data.sensor.d415, ``fast_noise`` draws) on that window alone, with frame k's exposure gain. The object and
fingers are where frame k's Setup fields put them, exactly as render_frame puts them (the same ray casts, the
window's own intrinsics: depths agree to float32 rounding of the pixel rays).

Outside the window the frame is one of ``size`` noisy renditions of the static layer made once with the same
sensor model (``StaticBank``), picked per frame by the frame's own random generator: a standard real-time
approximation, the static background's sensor noise repeating among a few fields rather than drawn anew. Its
exposure follows frame k's slow drift through one 256-level table: the model's colour is (x g)^gamma before the
read noise, so a gain g_k instead of the bank's g_0 scales it by (g_k / g_0)^gamma, which the table applies to
the noisy level (the read noise is then scaled by the same factor, at most ~5 % with the default 5 % drift).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

from synth_data.bop import scene as bop
from synth_data.jit import kernel
from synth_data.renderer.raycast import RenderResult, render
from synth_data.scene.hand_scene import Setup, finger_links, lower_worst_finger, static_layer
from synth_data.sensor.d415 import noisy_depth, noisy_rgb
from synth_data.sensor.intrinsics import Intrinsics

BANK_SIZE = 8
"""Noisy renditions of the static layer kept by default."""
MARGIN_PX = 3
"""Pixels added around the changing content's bounds beyond the blur's and the depth edges' reach."""

Bounds = tuple[int, int, int, int]  # x0, x1, y0, y1: pixel columns x0..x1-1, rows y0..y1-1


def sphere_bounds(centre_cam: np.ndarray, radius: float, cam: Intrinsics) -> Bounds | None:
    """Pixel bounds (end-exclusive, not clipped to the image) covering a sphere's projection (centre (3,) camera
    frame, radius, metres); None when it lies behind the camera, the whole image when the camera is inside it."""
    x, y, z = (float(v) for v in centre_cam)
    if z + radius <= 1e-6:
        return None
    if z - radius <= 1e-3:
        return 0, cam.width, 0, cam.height
    zn = z - radius  # the projection lies within that of the bounding box's front face
    lo_x, hi_x = min((x - radius) / zn, (x - radius) / z), max((x + radius) / zn, (x + radius) / z)
    lo_y, hi_y = min((y - radius) / zn, (y - radius) / z), max((y + radius) / zn, (y + radius) / z)
    return (math.floor(cam.fx * lo_x + cam.cx) - 1, math.ceil(cam.fx * hi_x + cam.cx) + 2,
            math.floor(cam.fy * lo_y + cam.cy) - 1, math.ceil(cam.fy * hi_y + cam.cy) + 2)


def window_intrinsics(cam: Intrinsics, b: Bounds) -> Intrinsics:
    """The intrinsics of the pixel window ``b`` of ``cam``'s image (same rays, its own size)."""
    x0, x1, y0, y1 = b
    return Intrinsics(cam.fx, cam.fy, cam.cx - x0, cam.cy - y0, x1 - x0, y1 - y0)


def _union(a: Bounds | None, b: Bounds | None) -> Bounds | None:
    if a is None or b is None:
        return a if b is None else b
    return min(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), max(a[3], b[3])


def _grow_clip(b: Bounds, m: int, cam: Intrinsics) -> Bounds:
    return max(b[0] - m, 0), min(b[1] + m, cam.width), max(b[2] - m, 0), min(b[3] + m, cam.height)


def _slices(b: Bounds) -> tuple[slice, slice]:
    return slice(b[2], b[3]), slice(b[0], b[1])


def frame_sensor(setup: Setup, gain: float):
    """The sensor model of one frame as render_frame applies it: the sequence's gamma and blur, ``gain``, no
    further white balance (it is applied to the clean colour first)."""
    return replace(setup.cfg.sensor, exposure_gain=(gain,) * 2, gamma=(setup.gamma,) * 2, white_balance=0.0,
                   blur_sigma_px=(setup.blur_px,) * 2)


def _balanced(setup: Setup, rgb: np.ndarray) -> np.ndarray:
    """render_frame's white balance, clip(rgb * wb + 0.5) in float32 to uint8, as one table per channel."""
    levels = np.arange(256, dtype=np.float32)[:, None]
    table = np.clip(levels * setup.white_balance.astype(np.float32) + 0.5, 0, 255).astype(np.uint8)
    return cv2.LUT(np.ascontiguousarray(rgb), np.ascontiguousarray(table[None]))


@kernel
def _nearer_into(depth, rgb, normals, inst, l_depth, l_rgb, l_normals, l_ids):
    """Where the layer (l_*) has a surface (depth > 0) nearer than ``depth``, take its pixel (in place)."""
    h, w = depth.shape
    for r in range(h):
        for c in range(w):
            d = l_depth[r, c]
            if d > 0 and d < depth[r, c]:
                depth[r, c] = d
                inst[r, c] = l_ids[r, c]
                for j in range(3):
                    rgb[r, c, j] = l_rgb[r, c, j]
                    normals[r, c, j] = l_normals[r, c, j]


def nearest(layers: list[RenderResult], ids: list[np.ndarray]) -> tuple[np.ndarray, ...]:
    """hand_scene.composite (the nearest of several renders per pixel; the last layer is the base, later layers
    in the list win ties over earlier ones... as there) in one compiled pass per layer: the same rgb, depth (m),
    normals and instance ids."""
    base = layers[-1]
    depth = np.where(base.depth > 0, base.depth, np.inf).astype(np.float32)
    rgb, normals = np.ascontiguousarray(base.rgb).copy(), np.ascontiguousarray(base.normals, np.float32).copy()
    inst = np.where(base.depth > 0, ids[-1], 0).astype(np.int32)
    for layer, lid in zip(layers[-2::-1], ids[-2::-1], strict=True):
        _nearer_into(depth, rgb, normals, inst, np.ascontiguousarray(layer.depth, np.float32),
                     np.ascontiguousarray(layer.rgb), np.ascontiguousarray(layer.normals, np.float32),
                     np.ascontiguousarray(lid, np.int32))
    depth[~np.isfinite(depth)] = 0.0
    return rgb, depth, normals, inst


def noise_pad_px(setup: Setup) -> int:
    """How far (px) the sensor model carries a pixel's content: the blur's 3 sigma and the depth edges' width."""
    return int(math.ceil(3 * setup.blur_px)) + max(1, int(setup.cfg.sensor.edge_width_px)) + 1


@dataclass
class StaticBank:
    """The static layer (clean) and ``len(rgb)`` noisy renditions of it (rgb (B, H, W, 3) uint8 at exposure gain
    ``gain``, depth (B, H, W) float32 m), made with the sequence's sensor model and generator [seed, 4, b]."""

    static: RenderResult
    rgb: np.ndarray
    depth: np.ndarray
    gain: float
    _exposed: dict | None = None

    def exposed_rgb(self, b: int, table: np.ndarray) -> np.ndarray:
        """A new copy of rendition ``b`` through the 8-bit ``table`` (cv2.LUT), the last result per rendition kept
        (the slow exposure drift changes the table only every few frames)."""
        if self._exposed is None:
            self._exposed = {}
        key = table.tobytes()
        hit = self._exposed.get(b)
        if hit is None or hit[0] != key:
            hit = (key, cv2.LUT(self.rgb[b], table))
            self._exposed[b] = hit
        return hit[1].copy()


def make_static_bank(setup: Setup, size: int = BANK_SIZE) -> StaticBank:
    """The static layer of ``setup`` and ``size`` noisy renditions of it (see StaticBank)."""
    if size < 1:
        raise ValueError(f"make_static_bank: size must be >= 1, got {size}")
    static, cam = static_layer(setup), setup.cfg.intrinsics
    sensor = frame_sensor(setup, setup.gain0)
    balanced = _balanced(setup, static.rgb)
    rgb = np.empty((size, *static.rgb.shape), np.uint8)
    depth = np.empty((size, *static.depth.shape), np.float32)
    for b in range(size):
        rng = np.random.default_rng([setup.seed, 4, b])
        depth[b] = noisy_depth(static.depth, static.normals, cam, rng, setup.cfg.sensor, fast_noise=True)
        rgb[b] = noisy_rgb(balanced, rng, sensor, fast_noise=True)
    return StaticBank(static, rgb, depth, float(setup.gain0))


def exposure_table(ratio: float, gamma: float) -> np.ndarray:
    """The 8-bit table (256,) uint8 taking a level at exposure gain g to the level at gain ``ratio`` x g under the
    model's gamma: round(level x ratio^gamma), clipped to 255."""
    return np.clip(np.arange(256, dtype=np.float64) * ratio ** gamma + 0.5, 0, 255).astype(np.uint8)


def _crop_layer(layer: RenderResult, src: Bounds, dst: Bounds) -> RenderResult:
    """``layer`` (rendered over the pixel window ``src``) as seen in window ``dst``: zeros where it has nothing."""
    h, w = dst[3] - dst[2], dst[1] - dst[0]
    rgb, depth = np.zeros((h, w, 3), np.uint8), np.zeros((h, w), np.float32)
    mask, normals = np.zeros((h, w), layer.mask.dtype), np.zeros((h, w, 3), np.float32)
    x0, x1, y0, y1 = max(src[0], dst[0]), min(src[1], dst[1]), max(src[2], dst[2]), min(src[3], dst[3])
    if x0 < x1 and y0 < y1:
        s = (slice(y0 - src[2], y1 - src[2]), slice(x0 - src[0], x1 - src[0]))
        d = (slice(y0 - dst[2], y1 - dst[2]), slice(x0 - dst[0], x1 - dst[0]))
        rgb[d], depth[d], mask[d], normals[d] = layer.rgb[s], layer.depth[s], layer.mask[s], layer.normals[s]
    return RenderResult(rgb, depth, mask, normals, layer.intrinsics)


def _link_bounds(links, T_cam_hand: np.ndarray, cam: Intrinsics) -> Bounds | None:
    out = None
    for m, T in links:
        c, r = m.bounding_sphere
        T_cam = T_cam_hand @ T
        out = _union(out, sphere_bounds(T_cam[:3, :3] @ c + T_cam[:3, 3], float(r), cam))
    return out


def render_window_frame(setup: Setup, k: int, bank: StaticBank) -> dict:
    """Frame k (see the module docstring): the sensor's rgb (uint8) and depth (m) of the whole image, the window
    (x0, x1, y0, y1) rendered anew, the clean depth, instance ids and object mask of that window, and BOP gt info
    (image coordinates; px_count_all counts the object's whole silhouette, also beyond the image border)."""
    cfg, cam = setup.cfg, setup.cfg.intrinsics
    T_cam_obj = setup.T_cam_hand @ setup.T_hand_obj[k]
    centre, radius = setup.model.bounding_sphere
    ob = sphere_bounds(T_cam_obj[:3, :3] @ centre + T_cam_obj[:3, 3], float(radius), cam)
    if ob is not None:
        obj_own = render(setup.model, T_cam_obj, window_intrinsics(cam, ob), light=setup.light, nthreads=1)
        px_all = int(np.count_nonzero(obj_own.mask))
    else:
        px_all = 0
    dirs, reach = setup.contact_dirs[k].copy(), setup.contact_reach[k].copy()
    present, level = np.ones(4, bool), np.zeros(4, int)
    pad = noise_pad_px(setup)
    while True:
        links = finger_links(setup, k, dirs, reach, present)
        win = _union(ob, _link_bounds(links, setup.T_cam_hand, cam))
        win = _grow_clip(win if win is not None else (0, 1, 0, 1), 2 * pad + MARGIN_PX, cam)
        wcam = window_intrinsics(cam, win)
        sy, sx = _slices(win)
        st = bank.static
        static = RenderResult(st.rgb[sy, sx], st.depth[sy, sx], st.mask[sy, sx], st.normals[sy, sx], wcam)
        obj = _crop_layer(obj_own if ob is not None else static, ob or (0, 0, 0, 0), win)
        ids = [10 + 2 * i + j for i in np.nonzero(present)[0] for j in (0, 1)]
        fingers = render([m for m, _ in links], [setup.T_cam_hand @ T for _, T in links], wcam, light=setup.light,
                         instance_ids=ids, nthreads=1)
        rgb, depth, normals, inst = nearest([obj, fingers, static],
                                              [obj.mask.astype(np.int32), fingers.mask.astype(np.int32),
                                               static.mask.astype(np.int32) + 100 * (static.mask > 0)])
        obj_mask = obj.mask > 0
        visib = inst == 1
        if not lower_worst_finger(inst, obj_mask, px_all, cfg.max_occlusion, dirs, level, present):
            break
    rng = np.random.default_rng([setup.seed, 3, k])
    b = int(rng.integers(len(bank.rgb)))
    gain = float(setup.gain(k))
    noisy_d = noisy_depth(depth, normals, wcam, rng, cfg.sensor, fast_noise=True)
    noisy_c = noisy_rgb(_balanced(setup, rgb), rng, frame_sensor(setup, gain), fast_noise=True)
    out_depth = bank.depth[b].copy()
    out_rgb = bank.exposed_rgb(b, exposure_table(gain / bank.gain, setup.gamma))
    # the window's outer ring of ``pad`` px (where it is not the image border) keeps the bank's pixels: there the
    # window's blur and edge tests would see its border, not the image around it
    inner = (win[0] + (pad if win[0] > 0 else 0), win[1] - (pad if win[1] < cam.width else 0),
             win[2] + (pad if win[2] > 0 else 0), win[3] - (pad if win[3] < cam.height else 0))
    iy, ix = _slices(inner)
    ly, lx = slice(inner[2] - win[2], inner[3] - win[2]), slice(inner[0] - win[0], inner[1] - win[0])
    out_depth[iy, ix] = noisy_d[ly, lx]
    out_rgb[iy, ix] = noisy_c[ly, lx]
    px_visib = int(np.count_nonzero(visib))
    if ob is not None and px_visib:
        ys, xs = np.nonzero(obj_own.mask)
        bbox_obj = (int(xs.min()) + ob[0], int(ys.min()) + ob[2], int(xs.max() - xs.min()), int(ys.max() - ys.min()))
    else:
        bbox_obj = (-1, -1, -1, -1)
    ys, xs = np.nonzero(visib)
    bbox_visib = ((int(xs.min()) + win[0], int(ys.min()) + win[2], int(xs.max() - xs.min()),
                   int(ys.max() - ys.min())) if xs.size else (-1, -1, -1, -1))
    info = bop.GtInfo(bbox_obj=bbox_obj, bbox_visib=bbox_visib, px_count_all=px_all,
                      px_count_valid=int(np.count_nonzero(obj_mask & (noisy_d > 0))), px_count_visib=px_visib,
                      visib_fract=px_visib / px_all if px_all else 0.0)
    return {"rgb": out_rgb, "depth": out_depth, "window": win, "inner": inner, "clean_depth": depth, "inst": inst,
            "obj_mask": obj_mask, "info": info, "T_cam_obj": T_cam_obj, "fingers_present": int(present.sum()),
            "fingers_lowered": int(np.count_nonzero(level)), "bank_index": b}
