"""A RealSense D415 sensor model: what a clean rendering becomes when a D415 sees it.

Depth (an active-IR stereo camera):
- axial noise growing with the square of distance, sigma_z = z^2 * subpixel / (f * baseline) (Intel,
  "Tuning depth cameras for best performance", D400 series white paper, RMS error formula), with a
  spatially correlated part (the stereo matcher's window correlates neighbouring pixels);
- dropout at depth discontinuities (the matcher fails across edges) and at grazing angles;
- holes (missing patches where the matcher finds no texture or the IR pattern is lost);
- no return nearer than the minimum range or farther than the maximum;
- 1 mm quantization (z16 stream with depth units 0.001 m).
RGB: exposure (gain) and gamma changes, white-balance jitter, Gaussian blur (focus / motion), and
Gaussian read noise.

Defaults: baseline 55 mm (D415 datasheet), focal length of the 640x480 stream (~615 px), and an
effective sub-pixel disparity error of 0.2 px, which gives 1.5 mm RMS at 0.5 m, inside the 1-2 mm
commonly measured on a D415 at that range (Intel quotes < 2% of distance up to 2 m).
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass

import cv2
import numpy as np
from scipy import special

from synth_data.sensor import kernels as noise_kernels
from synth_data.sensor.intrinsics import D415_640x480, Intrinsics


@dataclass(frozen=True)
class D415Model:
    """Parameters of the D415 sensor model (SI units; pixel sizes are in full-resolution sensor pixels)."""

    baseline_m: float = 0.055
    focal_px: float = D415_640x480.fx  # of the depth, aligned to the colour stream: the camera file's fx
    subpixel_rms: float = 0.2
    correlated_fraction: float = 0.5  # share of the noise variance that is spatially correlated
    correlation_px: float = 6.0  # correlation length of that part
    min_depth_m: float = 0.16  # D415 minimum Z at 640x480
    max_depth_m: float = 3.0
    edge_jump_m: float = 0.01  # neighbouring depth jump that counts as an edge
    edge_width_px: int = 1  # edges are dilated by this
    edge_dropout: float = 0.7  # probability that an edge pixel has no return
    grazing_start_deg: float = 70.0  # incidence angle from which returns start to drop
    grazing_full_deg: float = 85.0  # incidence angle beyond which no return
    holes_mean: float = 1.5  # mean number of holes per frame (Poisson)
    hole_radius_px: tuple[float, float] = (2.0, 9.0)
    depth_unit_m: float = 0.001
    exposure_gain: tuple[float, float] = (0.75, 1.25)
    gamma: tuple[float, float] = (0.85, 1.15)
    white_balance: float = 0.06  # per-channel gain spread
    blur_sigma_px: tuple[float, float] = (0.0, 0.9)
    rgb_noise_sigma: float = 2.5  # in 8-bit levels

    def axial_sigma(self, z: np.ndarray | float) -> np.ndarray | float:
        """RMS depth error (metres) at distance z (metres)."""
        return np.square(z) * self.subpixel_rms / (self.focal_px * self.baseline_m)

    def to_dict(self) -> dict:
        """The parameters as a JSON-able dict (recorded in data set metadata)."""
        return asdict(self)


def standard_normal(rng: np.random.Generator, shape: tuple[int, ...], fast: bool = False) -> np.ndarray:
    """Standard normal draws (float32) of ``shape``: numpy's own (``fast`` False, the stream earlier data was
    made with), or by inverse-transform sampling from a table (``fast``): 16 random bits a draw pick one of
    the 65,536 equally likely quantiles of the normal distribution (``normal_quantiles``), about 5x cheaper
    than the Box-Muller transform in numpy on this machine. The draws are then discrete, 65,536 levels, and
    end at 4.32 sigma (one in 32,768 draws reaches the outermost level): for the sensor's read and depth
    noise, which are rounded to 8-bit levels and to 1 mm, that is no loss."""
    index, table = normal_draws(rng, shape, fast)
    return np.take(table, index)


def normal_draws(rng: np.random.Generator, shape: tuple[int, ...], fast: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """``standard_normal``'s draws as (index, table), the draws being table[index] (index of ``shape``): for the
    kernels, which look the values up themselves rather than read a float array. ``fast``: 16-bit indices
    (uint16) into ``normal_quantiles()``; else numpy's draws (float32, flat) indexed in order."""
    n = int(np.prod(shape))
    if not fast:
        return np.arange(n, dtype=np.int64).reshape(shape), rng.standard_normal(n).astype(np.float32)
    bits = rng.bit_generator.random_raw(-(-n // 4)).view(np.uint16)[:n]  # 64 raw bits give four draws
    return bits.reshape(shape), normal_quantiles()


@functools.cache
def normal_quantiles() -> np.ndarray:
    """The 65,536 quantiles Phi^-1((k + 1/2) / 65536), k = 0..65535, of the standard normal distribution,
    scaled to unit variance (float32, read-only): the table of ``standard_normal(fast=True)``."""
    q = special.ndtri((np.arange(1 << 16) + 0.5) / (1 << 16))
    q /= np.sqrt(np.mean(q * q))
    table = q.astype(np.float32)
    table.setflags(write=False)
    return table


def _smooth_noise(shape: tuple[int, int], length_px: float, rng: np.random.Generator) -> np.ndarray:
    """Zero-mean, unit-variance Gaussian noise (H, W) correlated over about ``length_px`` pixels."""
    h, w = shape
    gh, gw = max(2, int(np.ceil(h / length_px)) + 1), max(2, int(np.ceil(w / length_px)) + 1)
    coarse = rng.standard_normal((gh, gw)).astype(np.float32)
    return cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC) / 0.75


def depth_edges(depth: np.ndarray, jump_m: float) -> np.ndarray:
    """Pixels (bool, H x W) next to a depth discontinuity larger than ``jump_m`` or to a missing return."""
    d = depth.astype(np.float32)
    valid = d > 0
    edge = np.zeros(d.shape, bool)
    down = (np.abs(d[1:] - d[:-1]) > jump_m) | (valid[1:] != valid[:-1])  # between rows r and r + 1
    edge[1:] |= down
    edge[:-1] |= down
    right = (np.abs(d[:, 1:] - d[:, :-1]) > jump_m) | (valid[:, 1:] != valid[:, :-1])  # columns c and c + 1
    edge[:, 1:] |= right
    edge[:, :-1] |= right
    return edge & valid


def incidence_cosine(normals: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """|cos| of the angle between each pixel's viewing ray and its surface normal (H, W) float32."""
    h, w = normals.shape[:2]
    x = (np.arange(w, dtype=np.float32) - intrinsics.cx) / intrinsics.fx
    y = (np.arange(h, dtype=np.float32) - intrinsics.cy) / intrinsics.fy
    inv_len = 1.0 / np.sqrt(x[None, :] * x[None, :] + (y[:, None] * y[:, None] + np.float32(1.0)))
    dot = normals[..., 0] * x[None, :] + normals[..., 1] * y[:, None] + normals[..., 2]
    return np.abs(dot * inv_len)


def noisy_depth(depth: np.ndarray, normals: np.ndarray, intrinsics: Intrinsics, rng: np.random.Generator,
                model: D415Model = D415Model(), fast_noise: bool = False) -> np.ndarray:
    """The D415's depth image (float32 metres, 0 = no return) of a clean rendered depth image.

    ``normals`` are the rendered camera-frame surface normals; ``intrinsics`` those of ``depth``
    (a crop's own intrinsics for a crop: pixel sizes are scaled by its focal length). ``fast_noise``
    draws the white noise through ``standard_normal(fast=True)`` (the table of normal quantiles) and the
    dropout uniforms as 16-bit levels: the same model, other numbers.
    The per-pixel work is one compiled pass (noise_kernels.depth_noise); the random draws are numpy's.
    """
    scale = intrinsics.fx / model.focal_px  # image pixels per sensor pixel
    depth = np.ascontiguousarray(depth, dtype=np.float32)
    h, w = depth.shape
    white, white_table = normal_draws(rng, (h, w), fast_noise)
    smooth = _smooth_noise((h, w), model.correlation_px * scale, rng)
    edges = np.empty((h, w), np.uint8)
    noise_kernels.depth_edge_mask(depth, np.float32(model.edge_jump_m), edges)
    width = max(1, int(round(model.edge_width_px * scale)))
    if width > 1:  # (the kernel only drops valid pixels, as depth_edges(...) & valid would)
        edges = cv2.dilate(edges, np.ones((2 * width - 1,) * 2, np.uint8))
    if fast_noise:  # 16 random bits a draw: 65,536 levels (plenty for a dropout probability), at an eighth of the cost
        bits = rng.bit_generator.random_raw(-(-h * w // 2)).view(np.uint16)
        r_edge, r_graze, r_scale = bits[:h * w].reshape(h, w), bits[h * w:2 * h * w].reshape(h, w), 2.0 ** -16
    else:
        r_edge, r_graze, r_scale = rng.random((h, w)), rng.random((h, w)), 0.0
    holes = np.zeros((h, w), np.uint8)
    n_holes = rng.poisson(model.holes_mean * (h * w) / (640 * 480) / max(scale, 1e-3) ** 2)
    for _ in range(min(int(n_holes), 64)):
        centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        axes = tuple(max(1, int(rng.uniform(*model.hole_radius_px) * scale)) for _ in range(2))
        cv2.ellipse(holes, centre, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
    cf = model.correlated_fraction
    c0, c1 = np.cos(np.radians(model.grazing_start_deg)), np.cos(np.radians(model.grazing_full_deg))
    params = np.array([model.subpixel_rms, model.focal_px * model.baseline_m, np.sqrt(1 - cf), np.sqrt(cf),
                       model.min_depth_m, model.max_depth_m, model.edge_dropout, c0, max(c0 - c1, 1e-6),
                       model.depth_unit_m], np.float64)
    cam = np.array([intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy], np.float32)
    out = np.empty((h, w), np.float32)
    noise_kernels.depth_noise(depth, np.ascontiguousarray(normals, dtype=np.float32), cam, white, white_table, smooth,
                              edges, r_edge, r_graze, r_scale, holes, params, out)
    return out


_LEVELS = np.arange(256, dtype=np.uint8).astype(np.float32) / 255.0
"""The 8-bit levels as float32 in [0, 1] (read-only)."""
_LEVELS.setflags(write=False)


def noisy_rgb(rgb: np.ndarray, rng: np.random.Generator, model: D415Model = D415Model(),
              pixel_scale: float = 1.0, fast_noise: bool = False) -> np.ndarray:
    """The colour image (uint8) after exposure, gamma, white balance, blur and read noise (``fast_noise``:
    read noise through ``standard_normal(fast=True)``)."""
    gain = rng.uniform(*model.exposure_gain) * (1.0 + rng.uniform(-1, 1, 3) * model.white_balance)
    gamma = rng.uniform(*model.gamma)
    # exposure, white balance and gamma act on each 8-bit level of each channel: a 256-entry table each
    lut = np.power(np.clip(_LEVELS[:, None] * gain.astype(np.float32), 0, 1), gamma)  # (256, 3) float32
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        rgb = np.ascontiguousarray(np.broadcast_to(rgb.reshape(*rgb.shape[:2], -1), (*rgb.shape[:2], 3)))
    sigma = rng.uniform(*model.blur_sigma_px) * pixel_scale
    blurred = None
    if sigma > 0.25:
        blurred = cv2.GaussianBlur(cv2.LUT(rgb, np.ascontiguousarray(lut[None])), (0, 0), sigma)
    noise, table = normal_draws(rng, rgb.shape, fast_noise)
    out = np.empty(rgb.shape, np.uint8)
    if blurred is None:
        noise_kernels.rgb_noise(rgb, lut, noise, table, np.float32(model.rgb_noise_sigma), out)
    else:
        noise_kernels.rgb_noise_float(np.ascontiguousarray(blurred), noise, table, np.float32(model.rgb_noise_sigma),
                                      out)
    return out
