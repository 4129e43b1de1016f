"""Ground-truth meta information by BOP's rule: which pixels of an annotated object are visible in the depth image.

bop_toolkit (scripts/calc_gt_info.py, calc_gt_masks.py, bop_toolkit_lib/visibility.py, "bop19" mode; definitions
read at commit cea62d65) compares DISTANCE images (the distance from the camera centre, not z): a pixel of
the object's silhouette at its ground-truth pose is visible when the object's rendered distance is at most
``delta`` (15 mm) behind the measured one, or when the depth image has no measurement there. So a finger
closer than 15 mm in front of the surface does not hide it, and a hole in the depth image does not either.

- ``px_count_all``: pixels of the whole silhouette, also the part past the image border;
- ``px_count_valid``: silhouette pixels inside the image with a depth measurement;
- ``px_count_visib``: visible pixels; ``visib_fract`` = px_count_visib / px_count_all (0 when empty);
- ``bbox_obj``: the whole silhouette's box, ``bbox_visib`` the visible pixels', as (x, y, w, h) with
  w = x_max - x_min (bop_toolkit's calc_2d_bbox); both [-1, -1, -1, -1] when nothing is visible.
The masks written beside (``mask/``, ``mask_visib/``) are the silhouette inside the image and the visible pixels.

Units: metres here (bop_toolkit works in mm; delta 15 mm = 0.015 m). The depth image to test against is the
one the scene stores (after uint16 rounding), so the numbers agree with what bop_toolkit computes from the files.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from synth_data.bop.scene import GtInfo

BOP_VISIB_DELTA_M = 0.015
"""bop_toolkit's visibility tolerance (calc_gt_info.py ``delta``: 15 mm), in metres."""


@dataclass
class Visibility:
    """One annotation's BOP gt info and its two masks (bool, image size)."""

    info: GtInfo
    mask: np.ndarray
    mask_visib: np.ndarray


def distance_image(depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Distance (m) from the camera centre of each pixel's 3-D point, from a depth (z) image; 0 stays 0.

    Pixel (x, y) at integer coordinates, as bop_toolkit's depth_im_to_dist_im_fast:
    dist = z * sqrt(1 + ((x - cx) / fx)^2 + ((y - cy) / fy)^2).

    :param depth_m: (H, W) depth in metres, 0 = no measurement. :param K: 3x3 camera matrix (px).
    """
    d = np.asarray(depth_m, dtype=np.float64)
    h, w = d.shape
    xs = (np.arange(w, dtype=np.float64) - K[0, 2]) / K[0, 0]
    ys = (np.arange(h, dtype=np.float64) - K[1, 2]) / K[1, 1]
    return d * np.sqrt(1.0 + xs[None, :] ** 2 + ys[:, None] ** 2)


def visible_mask(dist_test: np.ndarray, dist_model: np.ndarray, delta: float = BOP_VISIB_DELTA_M) -> np.ndarray:
    """BOP's "bop19" visibility of a model's pixels: model present and (model - test <= delta or no test depth).

    :param dist_test: (H, W) distance image of the scene (m, 0 = none). :param dist_model: (H, W) distance
    image of the object alone at its gt pose (m, 0 = not the object). :param delta: tolerance (m).
    """
    diff = dist_model.astype(np.float32) - dist_test.astype(np.float32)
    return (dist_model > 0) & ((diff <= np.float32(delta)) | (dist_test == 0))


def bbox_xywh(mask: np.ndarray, offset: int = 0) -> tuple[int, int, int, int]:
    """BOP box (x, y, w = x_max - x_min, h = y_max - y_min) of a mask's pixels, shifted by -offset; -1s if empty."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return (-1, -1, -1, -1)
    return (int(xs.min()) - offset, int(ys.min()) - offset, int(xs.max() - xs.min()), int(ys.max() - ys.min()))


def gt_visibility(depth_test_m: np.ndarray, depth_model_m: np.ndarray, K: np.ndarray,
                  silhouette_full: np.ndarray | None = None, pad: int = 0,
                  delta: float = BOP_VISIB_DELTA_M) -> Visibility:
    """The BOP gt info and masks of one annotation (see the module docstring).

    :param depth_test_m: (H, W) the scene's depth image as stored (m, 0 = no measurement).
    :param depth_model_m: (H, W) depth of the object rendered alone at its gt pose (m, 0 = not the object).
    :param K: 3x3 camera matrix (px).
    :param silhouette_full: the whole silhouette (bool) on a canvas padded by ``pad`` px on every side, when
        the object reaches past the image border; None: the silhouette is ``depth_model_m > 0``.
    :param pad: the padding of silhouette_full (px). :param delta: visibility tolerance (m).
    """
    dist_test = distance_image(depth_test_m, K)
    dist_model = distance_image(depth_model_m, K)
    mask = dist_model > 0
    visib = visible_mask(dist_test, dist_model, delta)
    full = mask if silhouette_full is None else np.asarray(silhouette_full, dtype=bool)
    px_all = int(np.count_nonzero(full))
    px_visib = int(np.count_nonzero(visib))
    info = GtInfo(
        bbox_obj=bbox_xywh(full, pad if silhouette_full is not None else 0) if px_visib else (-1, -1, -1, -1),
        bbox_visib=bbox_xywh(visib),
        px_count_all=px_all,
        px_count_valid=int(np.count_nonzero(dist_test[mask] > 0)),
        px_count_visib=px_visib,
        visib_fract=px_visib / px_all if px_all else 0.0,
    )
    return Visibility(info, mask, visib)
