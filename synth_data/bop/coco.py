"""A scene's ``scene_gt_coco.json``: its visible-instance masks as COCO annotations (BOP 2022-2024 detection tracks).

As bop_toolkit's scripts/calc_gt_coco.py writes it (definitions read at commit cea62d65; not a dependency):
one file per scene, ``{"info", "licenses", "categories", "images", "annotations"}``; an image per target
image (``test_targets_bop19.json``), ``id`` = its BOP image id and ``file_name`` its rgb path relative to the
scene folder; an annotation per annotated instance whose visible mask (``mask_visib/``) is not empty, numbered
from 1 in scene_gt order, with the amodal box of its full mask (``mask/``; x, y, w, h with w = x_max - x_min + 1,
pycoco_utils.bbox_from_binary_mask), the visible mask as an uncompressed RLE, its area (visible pixels), and
``ignore`` when less than 10 % is visible. The info block carries no creation date, so the same data gives the
same bytes.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from qgait.io import atomic_write_text

IGNORE_BELOW_VISIB = 0.1
"""Instances less visible than this are marked ``ignore`` (calc_gt_coco.py)."""


def mask_rle(mask: np.ndarray) -> dict[str, Any]:
    """COCO uncompressed RLE of a boolean mask: run lengths over the column-major pixels, starting with a run
    of zeros (0 when the first pixel is set); ``size`` [H, W].

    :param mask: (H, W) boolean mask.
    """
    m = np.asarray(mask, dtype=bool)
    flat = m.ravel(order="F")
    counts: list[int] = []
    if flat.size:
        if flat[0]:
            counts.append(0)
        edges = np.flatnonzero(flat[1:] != flat[:-1]) + 1
        counts += np.diff(np.concatenate([[0], edges, [flat.size]])).astype(int).tolist()
    return {"counts": counts, "size": [int(m.shape[0]), int(m.shape[1])]}


def mask_bbox(mask: np.ndarray) -> list[int]:
    """COCO box [x, y, w, h] of a non-empty mask, w = x_max - x_min + 1 (pycoco_utils.bbox_from_binary_mask)."""
    ys, xs = np.nonzero(mask)
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]


def scene_gt_coco(dataset: str, split: str, obj_ids: list[int], images: list[dict[str, Any]]) -> dict[str, Any]:
    """The scene_gt_coco.json content.

    :param dataset: the dataset's name (the categories' supercategory). :param split: the split's name.
    :param obj_ids: the dataset's object ids (one category each).
    :param images: per target image, in order: ``im_id``, ``file_name`` (relative to the scene folder),
        ``width``, ``height`` and ``instances``: per annotation in scene_gt order ``obj_id``, ``visib_fract``,
        ``mask`` and ``mask_visib`` (bool arrays).
    """
    out: dict[str, Any] = {
        "info": {"description": f"{dataset}_{split}", "url": "https://github.com/thodan/bop_toolkit",
                 "version": "0.1.0", "contributor": ""},
        "licenses": [],
        "categories": [{"id": int(o), "name": str(int(o)), "supercategory": dataset} for o in obj_ids],
        "images": [],
        "annotations": [],
    }
    ann_id = 1
    for im in images:
        out["images"].append({"id": int(im["im_id"]), "file_name": im["file_name"], "width": int(im["width"]),
                              "height": int(im["height"]), "license": 1, "coco_url": "", "flickr_url": ""})
        for inst in im["instances"]:
            visib, full = np.asarray(inst["mask_visib"], bool), np.asarray(inst["mask"], bool)
            if not visib.any() or not full.any():
                continue
            out["annotations"].append({
                "id": ann_id, "image_id": int(im["im_id"]), "category_id": int(inst["obj_id"]), "iscrowd": 0,
                "area": int(np.count_nonzero(visib)), "bbox": mask_bbox(full), "segmentation": mask_rle(visib),
                "width": int(visib.shape[1]), "height": int(visib.shape[0]),
                "ignore": bool(inst["visib_fract"] < IGNORE_BELOW_VISIB),
            })
            ann_id += 1
    return out


def write_scene_gt_coco(path: Path | str, content: dict[str, Any]) -> Path:
    """Write scene_gt_coco.json (one line, keys in calc_gt_coco.py's order, as its json.dump), atomically."""
    return atomic_write_text(path, json.dumps(content))
