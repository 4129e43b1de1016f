"""Compiled (numba) kernels of the D415 sensor model (synth_data.sensor.d415): one pass per image instead of a
dozen numpy passes, with the same float32 / float64 arithmetic in the same order, so the same random draws
give the same noisy images to the bit.

The random draws themselves stay in numpy (and in the same order), so the generator's stream is unchanged;
normal draws come as indices into a table of values (sensor.normal_draws), which the kernels look up.
"""

from __future__ import annotations

import numpy as np

from synth_data.jit import kernel

__all__ = ["depth_edge_mask", "depth_noise", "rgb_noise", "rgb_noise_float", "to_tenths_mm"]


@kernel
def _differs(a, b, jump):
    """Whether two neighbouring depths (float32 metres, 0 = none) straddle an edge: a jump over ``jump`` or
    one return missing."""
    return abs(a - b) > jump or (a > 0) != (b > 0)


@kernel
def depth_edge_mask(depth, jump, out):
    """out (H, W) uint8 = 1 at valid pixels next to a depth jump over ``jump`` (float32 metres) or to a missing
    return (sensor.depth_edges)."""
    h, w = depth.shape
    for r in range(h):
        for c in range(w):
            d = depth[r, c]
            e = False
            if d > 0:
                e = ((r > 0 and _differs(d, depth[r - 1, c], jump))
                     or (r + 1 < h and _differs(d, depth[r + 1, c], jump))
                     or (c > 0 and _differs(d, depth[r, c - 1], jump))
                     or (c + 1 < w and _differs(d, depth[r, c + 1], jump)))
            out[r, c] = 1 if e else 0


@kernel
def _uniform(r, scale):
    """A uniform draw in (0, 1) (float64) of a float draw r (``scale`` 0: r itself) or of an integer draw r
    (the centre of its level, (r + 1/2) * scale)."""
    if scale == 0:
        return np.float64(r)
    return (np.float64(r) + 0.5) * scale


@kernel
def depth_noise(depth, normals, cam, white, white_table, smooth, edges, r_edge, r_graze, r_scale, holes, params, out):
    """The D415 depth image (``out`` (H, W) float32 metres, 0 = no return) of a clean one (sensor.noisy_depth).

    Per pixel: z + sigma(z) (sqrt(1 - cf) white + sqrt(cf) smooth) in float64 (the white draw being
    white_table[white[r, c]], see sensor.normal_draws), sigma(z) = z^2 subpixel /
    (f baseline) in float32; dropped (0) where there is no return, out of range, at an edge (``edges`` != 0)
    when r_edge < edge_dropout, at grazing incidence when r_graze < p_graze, in a hole (``holes`` != 0);
    rounded to the depth unit. ``cam`` (float32): fx, fy, cx, cy of the image (pixels), for the incidence
    angle of each pixel's ray (x, y, 1), x = (column - cx) / fx, y = (row - cy) / fy. ``params`` (float64):
    subpixel_rms (as float32), f * baseline (as float32), sqrt(1 - cf), sqrt(cf), min depth (as float32),
    max depth (as float32), edge_dropout, cos(grazing start), cos(grazing start) - cos(grazing full) (at
    least 1e-6), depth unit (metres). The dropout uniforms ``r_edge``, ``r_graze`` are float draws in [0, 1)
    (``r_scale`` 0) or integer draws r standing for (r + 1/2) * r_scale (uint16 with r_scale 2^-16: 65,536
    equally likely levels).
    """
    h, w = depth.shape
    subpx, fb = np.float32(params[0]), np.float32(params[1])
    kw, ks = params[2], params[3]
    lo, hi = np.float32(params[4]), np.float32(params[5])
    p_edge, c0, span, unit = params[6], params[7], params[8], params[9]
    fx, fy, cx, cy = cam[0], cam[1], cam[2], cam[3]
    one = np.float32(1.0)
    xcol = np.empty(w, np.float32)  # each column's x, worked out once
    for c in range(w):
        xcol[c] = (np.float32(c) - cx) / fx
    for r in range(h):
        y = (np.float32(r) - cy) / fy
        yy1 = y * y + one
        for c in range(w):
            z = depth[r, c]
            valid = z > 0
            drop = (not valid) or z < lo or z > hi or holes[r, c] != 0
            if not drop and edges[r, c] != 0 and _uniform(r_edge[r, c], r_scale) < p_edge:
                drop = True
            if not drop:  # (valid here) grazing incidence: |cos| of the angle between ray and normal
                x = xcol[c]
                dot = (normals[r, c, 0] * x + normals[r, c, 1] * y) + normals[r, c, 2]
                cosang = abs(dot * (one / np.sqrt(x * x + yy1)))
                p = (c0 - np.float64(cosang)) / span
                p = 0.0 if p < 0.0 else (1.0 if p > 1.0 else p)
                drop = _uniform(r_graze[r, c], r_scale) < p
            if drop:
                v = 0.0
            else:
                sigma = ((z * z) * subpx) / fb
                noise = kw * np.float64(white_table[white[r, c]]) + ks * np.float64(smooth[r, c])
                v = np.float64(z) + np.float64(sigma) * noise
                v = np.rint(v / unit) * unit
                if v < 0:
                    v = 0.0
            out[r, c] = np.float32(v)


@kernel
def _level(v, noise, sigma):
    """An 8-bit level from a float32 value v in [0, 1] plus read noise: clip(v * 255 + noise * sigma + 0.5),
    truncated (branch-free, so that the loops vectorize)."""
    x = v * np.float32(255.0) + noise * sigma
    x = x + np.float32(0.5)
    return np.uint8(min(max(x, np.float32(0.0)), np.float32(255.0)))


@kernel
def rgb_noise(img, lut, noise, table, sigma, out):
    """The 8-bit colour image ``out`` (H, W, 3) of ``img`` (H, W, 3) uint8 through ``lut`` (256, 3) float32 plus
    read noise table[noise] * ``sigma`` (float32; ``noise`` (H, W, 3) indices, see sensor.normal_draws), as
    sensor.noisy_rgb without blur."""
    src, nz, dst = img.reshape(-1), noise.reshape(-1), out.reshape(-1)
    for i in range(src.shape[0]):
        dst[i] = _level(lut[src[i], i % 3], table[nz[i]], sigma)


@kernel
def rgb_noise_float(img, noise, table, sigma, out):
    """rgb_noise of an image already through the table (and blurred): ``img`` (H, W, 3) float32 in [0, 1]."""
    src, nz, dst = img.reshape(-1), noise.reshape(-1), out.reshape(-1)
    for i in range(src.shape[0]):
        dst[i] = _level(src[i], table[nz[i]], sigma)


@kernel
def to_tenths_mm(depth, out):
    """uint16 tenths of a millimetre ``out`` of depth (float32 metres): clip(round(d * 10000), 0, 65535) in
    float32, as pairs.stack_pairs stores depth."""
    src = depth.reshape(-1)
    dst = out.reshape(-1)
    for i in range(src.shape[0]):
        v = np.rint(src[i] * np.float32(10000.0))
        dst[i] = 0 if not v > 0 else (65535 if v > 65535 else np.uint16(v))
