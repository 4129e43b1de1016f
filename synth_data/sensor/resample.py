"""Resampling a square image window to a network crop: the two schemes a tracker model card can name.

Crops are square windows sized in metres at the object (synth_data.renderer.raycast.crop_window), resampled to the
network's resolution by one of two schemes, which the model card names (``CROP_SCHEMES``):

- ``bilinear`` (the scheme of the models trained before it had a name): RGB bilinear and depth nearest at the
  output pixels' centres. Downsampling a window many times the output size, it skips pixels, so the same object
  gives other inputs at other focal lengths (aliasing).
- ``area``: the window is first sampled at ``k`` x the output size, with ``k = ceil(side / out_px)`` (spacing at
  most one image pixel: RGB bilinear, depth nearest), then each k x k block becomes one output pixel: RGB its
  mean (an area average over the output pixel), depth the lower median of the block's valid returns (a depth one
  of its pixels has, never a blend across an edge), or no return when fewer than half of the block's pixels have
  one. Up to the first sampling this is the average over the output pixel's footprint, the same whatever the
  focal length; a window smaller than the output (``k = 1``) is upsampled as ``bilinear`` does.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

CROP_SCHEMES = ("bilinear", "area")
"""Names of the crop resampling schemes (``crop_frame``); a model card without one means ``bilinear``."""
LEGACY_SCHEME = "bilinear"
MIN_VALID_FRACTION = 0.5
"""``area``: a depth block with fewer valid returns than this fraction of its pixels has no return."""


def _warp(image: np.ndarray, x0: float, y0: float, step: float, n: int, interpolation: int) -> np.ndarray:
    """n x n samples of ``image`` spaced ``step`` pixels, the first at (x0 - 0.5 + step / 2, y0 - 0.5 + step / 2)."""
    M = np.array([[step, 0.0, x0 + 0.5 * step - 0.5], [0.0, step, y0 + 0.5 * step - 0.5]])
    return cv2.warpAffine(image, M, (n, n), flags=interpolation | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_CONSTANT)


def block_depth(depth: np.ndarray, k: int) -> np.ndarray:
    """(H/k, W/k) float32: per k x k block the lower median of its valid (> 0) depths, 0 where fewer than
    MIN_VALID_FRACTION of its pixels are valid."""
    h, w = depth.shape[0] // k, depth.shape[1] // k
    blocks = depth[:h * k, :w * k].reshape(h, k, w, k).transpose(0, 2, 1, 3).reshape(h, w, k * k)
    valid = blocks > 0
    n_valid = valid.sum(axis=2)
    ordered = np.sort(np.where(valid, blocks, np.inf), axis=2)
    pick = np.take_along_axis(ordered, np.maximum(n_valid - 1, 0)[..., None] // 2, axis=2)[..., 0]
    keep = n_valid >= MIN_VALID_FRACTION * k * k
    return np.where(keep & np.isfinite(pick), pick, 0.0).astype(np.float32)


def resample_crop(rgb: np.ndarray, depth: np.ndarray, window: tuple[float, float, float], out_px: int,
                  scheme: str = LEGACY_SCHEME) -> tuple[np.ndarray, np.ndarray]:
    """The square window (x0, y0, side; pixels) of an RGB (H, W, 3) uint8 and a depth (H, W) float32 image
    resampled to out_px by ``scheme`` (see the module's docstring)."""
    if scheme not in CROP_SCHEMES:
        raise ValueError(f"crop scheme {scheme!r} is not one of {', '.join(CROP_SCHEMES)}")
    x0, y0, side = window
    s = side / out_px
    if scheme == "bilinear" or s <= 1.0:
        return (_warp(rgb, x0, y0, s, out_px, cv2.INTER_LINEAR), _warp(depth, x0, y0, s, out_px, cv2.INTER_NEAREST))
    k = int(math.ceil(s - 1e-9))
    fine_rgb = _warp(rgb, x0, y0, s / k, k * out_px, cv2.INTER_LINEAR)
    fine_depth = _warp(depth, x0, y0, s / k, k * out_px, cv2.INTER_NEAREST)
    return (cv2.resize(fine_rgb, (out_px, out_px), interpolation=cv2.INTER_AREA), block_depth(fine_depth, k))
