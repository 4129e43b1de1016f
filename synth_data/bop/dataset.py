"""A BOP dataset folder: its layout, its object models and its test targets.

The layout bop_toolkit reads (docs/bop_datasets_format.md; definitions read at commit cea62d65, not a
dependency)::

    DATASET/
      camera.json                   the sensor (fx, fy, cx, cy, width, height, depth_scale)
      models/obj_NNNNNN.ply         object models in mm, with vertex normals (bop_toolkit's Phong renderer reads them)
      models/models_info.json       diameter, bbox and symmetries (mm)
      models_eval/                  the models bop_toolkit's evaluation uses (eval_calc_errors: model_type "eval")
      test_targets_bop19.json       per image and object, the instances at least 10 % visible
      test/NNNNNN/                  scenes (synth_data.bop.scene): rgb/, depth/, mask/, mask_visib/,
                                    scene_camera.json, scene_gt.json, scene_gt_info.json, scene_gt_coco.json

``models_eval`` is the model with its faces subdivided until no edge is longer than ``EVAL_EDGE_FRACTION`` of
the diameter: BOP resamples its evaluation models so that their vertices cover the surface evenly (the
metrics that run over vertices, ADD, ADD-S, MSSD, MSPD, then weigh the surface fairly); a mesh whose edges are
already that short is written unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from qgait.io import atomic_write_bytes, atomic_write_text
from synth_data.bop.scene import MM, GtInfo, GtPose, ModelInfo, bop_json_list_text, model_path, write_models_info

TARGETS_BOP19 = "test_targets_bop19.json"
"""The BOP 2019-2023 test-target list's file name (in the dataset folder)."""

TARGET_MIN_VISIB = 0.1
"""An instance is a BOP19 target when at least this fraction of it is visible (create_test_targets.py)."""

EVAL_EDGE_FRACTION = 0.02
"""Longest edge of a models_eval mesh, as a fraction of the object's diameter."""


@dataclass(frozen=True)
class DatasetLayout:
    """Where the files of one scene of a BOP dataset go: ``root/split/NNNNNN``."""

    root: Path
    split: str = "test"
    scene_id: int = 1

    @property
    def name(self) -> str:
        """The dataset's name: its folder's."""
        return self.root.resolve().name

    @property
    def scene_dir(self) -> Path:
        """The scene folder, root/split/NNNNNN."""
        return self.root / self.split / f"{self.scene_id:06d}"

    @property
    def camera_json(self) -> Path:
        """root/camera.json."""
        return self.root / "camera.json"

    @property
    def models_dir(self) -> Path:
        """root/models."""
        return self.root / "models"

    @property
    def models_eval_dir(self) -> Path:
        """root/models_eval."""
        return self.root / "models_eval"

    @property
    def targets_json(self) -> Path:
        """root/test_targets_bop19.json."""
        return self.root / TARGETS_BOP19


def ply_bytes(vertices_m: np.ndarray, faces: np.ndarray, vertex_colours: np.ndarray | None = None) -> bytes:
    """A triangle mesh as a binary PLY in millimetres with per-vertex normals (and colours, uint8, if given).

    The normals are trimesh's vertex normals of the faces (unit, averaged over the faces at a vertex).

    :param vertices_m: (N, 3) metres. :param faces: (M, 3) vertex indices.
    :param vertex_colours: (N, 3) uint8 or None.
    """
    import trimesh

    mesh = trimesh.Trimesh(np.asarray(vertices_m, float) / MM, np.asarray(faces), vertex_colors=vertex_colours,
                           process=False)
    return mesh.export(file_type="ply", vertex_normal=True)


def eval_mesh(vertices_m: np.ndarray, faces: np.ndarray, diameter_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The models_eval mesh: faces subdivided until every edge is at most EVAL_EDGE_FRACTION x diameter (m)."""
    import trimesh

    v, f = np.asarray(vertices_m, float), np.asarray(faces)
    max_edge = EVAL_EDGE_FRACTION * float(diameter_m)
    edges = np.linalg.norm(v[f[:, [1, 2, 0]]] - v[f], axis=2)
    if edges.max(initial=0.0) <= max_edge:
        return v, f
    v2, f2 = trimesh.remesh.subdivide_to_size(v, f, max_edge=max_edge, max_iter=20)
    return np.asarray(v2, float), np.asarray(f2)


def write_models(layout: DatasetLayout, models: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray | None]],
                 infos: dict[int, ModelInfo]) -> None:
    """models/ and models_eval/ of a dataset: per object id (vertices m, faces, uint8 colours or None) and its info.

    A PLY whose bytes are already there is not rewritten (a resumed dataset keeps its files' times).
    """
    for obj_id, (verts, faces, colours) in models.items():
        ev, ef = eval_mesh(verts, faces, infos[obj_id].diameter)
        for folder, data in ((layout.models_dir, ply_bytes(verts, faces, colours)),
                             (layout.models_eval_dir, ply_bytes(ev, ef))):
            path = model_path(folder, obj_id)
            if not path.is_file() or path.read_bytes() != data:
                atomic_write_bytes(path, data)
    for folder in (layout.models_dir, layout.models_eval_dir):
        write_models_info(folder / "models_info.json", infos)


def image_targets(scene_id: int, gt: dict[int, list[GtPose]], gt_info: dict[int, list[GtInfo]],
                  min_visib: float = TARGET_MIN_VISIB) -> list[dict[str, int]]:
    """BOP19 test targets of a scene: per image and object, the count of its instances at least min_visib visible
    (images and objects with none are left out), in image-id then object-id order."""
    out = []
    for im_id in sorted(gt):
        counts: dict[int, int] = {}
        for g, info in zip(gt[im_id], gt_info[im_id], strict=True):
            if info.visib_fract >= min_visib:
                counts[g.obj_id] = counts.get(g.obj_id, 0) + 1
        out += [{"im_id": int(im_id), "inst_count": n, "obj_id": int(o), "scene_id": int(scene_id)}
                for o, n in sorted(counts.items())]
    return out


def write_targets(path: Path | str, targets: list[dict[str, int]]) -> Path:
    """Write a test_targets_bop19.json (a list, one target per line, as bop_toolkit's save_json), atomically."""
    return atomic_write_text(path, bop_json_list_text(targets))
