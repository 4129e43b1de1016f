"""Contact sheets: PNG grids a person can look at to check rendered data."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from qgait.io import atomic_write_bytes


def colour_depth(depth: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """Depth (metres, 0 = none) as an RGB uint8 image (turbo colour map, black where no return)."""
    valid = depth > 0
    if lo is None or hi is None:
        vals = depth[valid]
        lo, hi = (float(vals.min()), float(vals.max())) if vals.size else (0.0, 1.0)
    norm = np.clip((depth - lo) / max(hi - lo, 1e-6), 0, 1)
    img = cv2.applyColorMap((norm * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1].copy()
    img[~valid] = 0
    return img


def pair_sheet(pairs: list[dict[str, np.ndarray]], tile_px: int = 128) -> np.ndarray:
    """A grid, one pair per row: observed RGB, observed depth, rendered RGB, rendered depth (RGB uint8).

    Depth of both sides of a row shares one colour scale so they can be compared."""
    rows = []
    for p in pairs:
        both = np.concatenate([p["obs_depth"][p["obs_depth"] > 0], p["ren_depth"][p["ren_depth"] > 0]])
        lo, hi = (float(np.percentile(both, 1)), float(np.percentile(both, 99))) if both.size else (0.0, 1.0)
        tiles = [p["obs_rgb"], colour_depth(p["obs_depth"], lo, hi), p["ren_rgb"], colour_depth(p["ren_depth"], lo, hi)]
        tiles = [cv2.resize(t, (tile_px, tile_px), interpolation=cv2.INTER_NEAREST) for t in tiles]
        rows.append(np.concatenate([np.pad(t, ((1, 1), (1, 1), (0, 0)), constant_values=255) for t in tiles], 1))
    sheet = np.concatenate(rows, 0)
    header = np.full((22, sheet.shape[1], 3), 255, np.uint8)
    for k, label in enumerate(["observed RGB", "observed depth", "rendered RGB (pose A)", "rendered depth"]):
        cv2.putText(header, label, (k * (tile_px + 2) + 3, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1,
                    cv2.LINE_AA)
    return np.concatenate([header, sheet], 0)


def write_png(path: str | Path, rgb: np.ndarray) -> None:
    """Write an RGB uint8 image as PNG via a temporary name and a rename."""
    ok, png = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise OSError(f"{path}: could not encode PNG")
    atomic_write_bytes(path, png.tobytes())
