"""The BOP dataset format (thodan/bop_toolkit, docs/bop_datasets_format.md): read and write one scene.

A BOP scene folder holds ``scene_camera.json``, ``scene_gt.json``, optionally ``scene_gt_info.json``,
image folders ``rgb/`` (or ``gray/``) and ``depth/`` named ``NNNNNN.png`` by image id, and masks
``mask/`` and ``mask_visib/`` named ``NNNNNN_KKKKKK.png`` (image id, annotation index). Object models
live in ``models/obj_NNNNNN.ply`` with ``models/models_info.json`` (and, for evaluation, ``models_eval/``),
found in the scene folder or, as in the BOP layout ``DATASET/SPLIT/NNNNNN/``, two levels up;
``camera.json`` (``camera_<sensor>.json`` in T-LESS and YCB-V) likewise.

``read_scene`` takes a scene folder, a split folder or a dataset folder holding exactly one scene
(``scene_folder``), so the shared LM-O scene folder, a downloaded dataset's ``DATASET/test/000002`` and a
sequence written by synth_data.bop.sequence read the same way.

Units: the files are in millimetres (translations, model coordinates, ``models_info``); depth images
are uint16 in units of ``depth_scale`` mm. Everything in the dataclasses here is in METRES: the
conversion happens in this module, once, when reading and when writing. Poses are 4x4 float64
``T_cam_obj`` (the BOP ``cam_R_m2c``, ``cam_t_m2c``); ``T_cam_world`` is BOP's ``cam_R_w2c``, ``cam_t_w2c``.

JSON files are written the way bop_toolkit's ``inout.save_json`` writes them: one entry per line, keys
(image or object ids) as strings of ints in numeric order, values with sorted keys. Every write is atomic
(qgait.io.atomic_write).
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from qgait.errors import InputError
from qgait.io import atomic_write, atomic_write_text

MM = 1e-3
"""One millimetre in metres."""

ORTHO_TOL = 0.02
"""Largest |R R^T - I| entry accepted for a rotation read from a file (real LM-O annotations reach 0.0096).
Accepted rotations are kept AS STORED (not projected onto the nearest rotation): bop_toolkit scores the
matrices as stored, and so does tracking.offline.metrics."""

SPLIT_PREFIXES = ("test", "val", "train")
"""Names a BOP split folder starts with (test, test_primesense, val, train_pbr, ...)."""


class BopFormatError(InputError):
    """A BOP file is missing or malformed; the message names the file and the entry (a ValueError)."""


@dataclass
class CameraInfo:
    """One image's camera: K (3x3, px), depth_scale (mm per depth unit), optional T_cam_world (m)."""

    K: np.ndarray
    depth_scale: float = 1.0
    T_cam_world: np.ndarray | None = None


@dataclass
class GtPose:
    """One annotated object instance: its BOP object id and T_cam_obj (4x4, metres)."""

    obj_id: int
    T_cam_obj: np.ndarray


@dataclass
class GtInfo:
    """Meta information of one ground-truth pose (bboxes x, y, w, h in px; pixel counts; visible fraction)."""

    bbox_obj: tuple[int, int, int, int]
    bbox_visib: tuple[int, int, int, int]
    px_count_all: int
    px_count_valid: int
    px_count_visib: int
    visib_fract: float


@dataclass
class ModelInfo:
    """One object model's info in metres: diameter, bbox min corner and size, symmetries.

    ``symmetries_discrete`` are 4x4 transforms (translation in m); ``symmetries_continuous`` are
    (unit axis, offset in m) pairs, as in BOP's models_info.json (which stores mm).
    """

    diameter: float
    min_xyz: np.ndarray
    size_xyz: np.ndarray
    symmetries_discrete: list[np.ndarray] = field(default_factory=list)
    symmetries_continuous: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)

    @property
    def max_xyz(self) -> np.ndarray:
        """The bbox max corner (m)."""
        return self.min_xyz + self.size_xyz

    @property
    def is_symmetric(self) -> bool:
        """Whether the model has any discrete or continuous symmetry."""
        return bool(self.symmetries_discrete or self.symmetries_continuous)


@dataclass
class BopScene:
    """A BOP scene: per image id its camera, ground truth and gt info; models info; where files are."""

    path: Path
    cameras: dict[int, CameraInfo]
    gt: dict[int, list[GtPose]]
    gt_info: dict[int, list[GtInfo]] | None = None
    models_info: dict[int, ModelInfo] | None = None
    models_dir: Path | None = None
    width: int | None = None
    height: int | None = None

    @property
    def im_ids(self) -> list[int]:
        """Image ids, sorted."""
        return sorted(self.cameras)

    @property
    def obj_ids(self) -> list[int]:
        """Object ids annotated anywhere in the scene, sorted."""
        return sorted({g.obj_id for gts in self.gt.values() for g in gts})

    def rgb_path(self, im_id: int) -> Path | None:
        """The colour (or gray) image of an image id, or None when the scene has none for it."""
        return _find_image(self.path, ("rgb", "gray"), im_id, (".png", ".jpg", ".tif"))

    def depth_path(self, im_id: int) -> Path | None:
        """The depth image of an image id, or None when the scene has none for it."""
        return _find_image(self.path, ("depth",), im_id, (".png", ".tif"))

    def mask_path(self, im_id: int, gt_id: int, visible: bool = False) -> Path:
        """The mask (``mask_visib`` if visible) of annotation gt_id of an image (it may not exist)."""
        return self.path / ("mask_visib" if visible else "mask") / mask_name(im_id, gt_id)

    @property
    def scene_id(self) -> int | None:
        """The scene id: the folder's name when it is a number (BOP's NNNNNN), else None."""
        name = self.path.name
        return int(name) if name.isdigit() else None

    @property
    def eval_models_dir(self) -> Path | None:
        """The folder of the models bop_toolkit evaluates with: ``models_eval/`` beside models/, else models/."""
        if self.models_dir is not None and (self.models_dir.parent / "models_eval").is_dir():
            return self.models_dir.parent / "models_eval"
        return self.models_dir

    def eval_model_path(self, obj_id: int) -> Path:
        """The PLY model (mm) of an object id that bop_toolkit evaluates with (models_eval/, else models/)."""
        if self.eval_models_dir is None:
            raise BopFormatError(f"{self.path}: no models/ folder (looked in the scene and two levels up)")
        path = model_path(self.eval_models_dir, obj_id)
        if not path.is_file():
            return self.model_path(obj_id)
        return path

    def model_path(self, obj_id: int) -> Path:
        """The PLY model (mm) of an object id; BopFormatError when there is none."""
        if self.models_dir is None:
            raise BopFormatError(f"{self.path}: no models/ folder (looked in the scene and two levels up)")
        path = model_path(self.models_dir, obj_id)
        if not path.is_file():
            raise BopFormatError(f"{path}: model of obj_id {obj_id} not found")
        return path


def model_path(models_dir: Path | str, obj_id: int) -> Path:
    """Path of an object's model in a BOP models folder: models/obj_NNNNNN.ply (mm)."""
    return Path(models_dir) / f"obj_{int(obj_id):06d}.ply"


def mask_name(im_id: int, gt_id: int) -> str:
    """BOP mask file name of annotation gt_id (its index in scene_gt.json) of an image: NNNNNN_KKKKKK.png."""
    return f"{int(im_id):06d}_{int(gt_id):06d}.png"


def find_models_dir(scene_dir: Path | str) -> Path | None:
    """The models folder of a scene: models (or T-LESS's models_cad) in the scene, its parent or grandparent."""
    scene_dir = Path(scene_dir)
    for folder in (scene_dir, scene_dir.parent, scene_dir.parent.parent):
        for name in ("models", "models_cad"):
            if (folder / name).is_dir():
                return folder / name
    return None


def find_camera_json(scene_dir: Path | str) -> Path | None:
    """The dataset's camera file of a scene: camera.json in the scene, its parent or grandparent, else the
    camera_<sensor>.json whose sensor ends the split's name (T-LESS test_primesense), else the only one."""
    scene_dir = Path(scene_dir)
    for folder in (scene_dir, scene_dir.parent, scene_dir.parent.parent):
        if (folder / "camera.json").is_file():
            return folder / "camera.json"
    root = scene_dir.parent.parent
    sensors = sorted(root.glob("camera_*.json")) if root.is_dir() else []
    for cand in sensors:
        if scene_dir.parent.name.endswith("_" + cand.stem[len("camera_"):]):
            return cand
    return sensors[0] if len(sensors) == 1 else None


def _is_scene(folder: Path) -> bool:
    return (folder / "scene_camera.json").is_file() or (folder / "scene_gt.json").is_file()


def _scenes_in(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_dir() and p.name.isdigit() and _is_scene(p))


def scene_folder(path: Path | str) -> Path:
    """The scene folder a path names: a scene folder itself, or a split or dataset folder holding one scene.

    A dataset folder is searched through its split folders (``test*``, ``val*``, ``train*``, each holding
    ``NNNNNN/`` scenes). BopFormatError when there is no scene, or more than one (naming them).
    """
    path = Path(path)
    if not path.is_dir():
        raise BopFormatError(f"{path}: scene folder not found")
    if _is_scene(path):
        return path
    scenes = _scenes_in(path)
    if not scenes:
        for split in sorted(p for p in path.iterdir() if p.is_dir() and p.name.startswith(SPLIT_PREFIXES)):
            scenes += _scenes_in(split)
    if len(scenes) == 1:
        return scenes[0]
    if not scenes:
        raise BopFormatError(f"{path}: no BOP scene here: expected scene_camera.json and scene_gt.json, or scene "
                             "folders DATASET/test/NNNNNN/")
    names = ", ".join(str(p.relative_to(path)) for p in scenes[:5]) + (" ..." if len(scenes) > 5 else "")
    raise BopFormatError(f"{path}: holds {len(scenes)} scenes ({names}); give one scene folder, e.g. {scenes[0]}")


def _find_image(scene_dir: Path, folders: Iterable[str], im_id: int, exts: Iterable[str]) -> Path | None:
    for folder in folders:
        for ext in exts:
            p = scene_dir / folder / f"{int(im_id):06d}{ext}"
            if p.is_file():
                return p
    return None


# ---------------------------------------------------------------------------------------------- reading


def _load_json(path: Path) -> Any:
    if not path.is_file():
        raise BopFormatError(f"{path}: file not found")
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise BopFormatError(f"{path}: malformed JSON at line {e.lineno} column {e.colno}: {e.msg}") from e
    except (OSError, UnicodeDecodeError) as e:
        raise BopFormatError(f"{path}: cannot read: {e}") from e


def _int_keyed(path: Path, content: Any) -> dict[int, Any]:
    if not isinstance(content, dict):
        raise BopFormatError(f"{path}: expected a JSON object keyed by ids, got {type(content).__name__}")
    out = {}
    for k, v in content.items():
        try:
            out[int(k)] = v
        except ValueError:
            raise BopFormatError(f"{path}: key {k!r} is not an integer id") from None
    return out


def _floats(path: Path, where: str, value: Any, n: int) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise BopFormatError(f"{path}: {where}: expected {n} numbers, got {value!r}") from None
    if arr.size != n:
        raise BopFormatError(f"{path}: {where}: expected {n} numbers, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise BopFormatError(f"{path}: {where}: contains NaN or infinite values")
    return arr


def check_rotation(R: np.ndarray, tol: float = ORTHO_TOL) -> str | None:
    """None if R (3x3) is a finite proper rotation within tol, else a short reason."""
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        return "rotation has NaN or infinite values"
    dev = float(np.abs(R @ R.T - np.eye(3)).max())
    if dev > tol:
        return f"rotation is not orthonormal (|R R^T - I| = {dev:.3g})"
    if np.linalg.det(R) < 0:
        return "rotation has determinant -1 (a reflection)"
    return None


def _pose(path: Path, where: str, R_val: Any, t_val: Any) -> np.ndarray:
    R = _floats(path, f"{where} rotation", R_val, 9).reshape(3, 3)
    t = _floats(path, f"{where} translation", t_val, 3)
    reason = check_rotation(R)
    if reason:
        raise BopFormatError(f"{path}: {where}: {reason}")
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t * MM
    return T


def _entry(d: Any, key: str, path: Path, where: str) -> Any:
    if not isinstance(d, dict) or key not in d:
        raise BopFormatError(f"{path}: {where}: missing '{key}'")
    return d[key]


def read_scene_camera(path: Path | str) -> dict[int, CameraInfo]:
    """Read scene_camera.json: per image id K, depth_scale and optional T_cam_world (t mm -> m)."""
    path = Path(path)
    cams = {}
    for im_id, c in _int_keyed(path, _load_json(path)).items():
        where = f"image {im_id}"
        K = _floats(path, f"{where} cam_K", _entry(c, "cam_K", path, where), 9).reshape(3, 3)
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise BopFormatError(f"{path}: {where}: cam_K has non-positive focal length")
        scale = float(_floats(path, f"{where} depth_scale", c.get("depth_scale", 1.0), 1)[0])
        if scale <= 0:
            raise BopFormatError(f"{path}: {where}: depth_scale must be positive, got {scale}")
        T_cw = None
        if "cam_R_w2c" in c or "cam_t_w2c" in c:
            T_cw = _pose(path, f"{where} cam_R_w2c/cam_t_w2c", c.get("cam_R_w2c"), c.get("cam_t_w2c"))
        cams[im_id] = CameraInfo(K=K, depth_scale=scale, T_cam_world=T_cw)
    return cams


def read_scene_gt(path: Path | str) -> dict[int, list[GtPose]]:
    """Read scene_gt.json: per image id a list of GtPose (cam_t_m2c mm -> m)."""
    path = Path(path)
    gt = {}
    for im_id, items in _int_keyed(path, _load_json(path)).items():
        if not isinstance(items, list):
            raise BopFormatError(f"{path}: image {im_id}: expected a list of annotations")
        poses = []
        for i, g in enumerate(items):
            where = f"image {im_id} annotation {i}"
            obj_id = _entry(g, "obj_id", path, where)
            if not isinstance(obj_id, int) or isinstance(obj_id, bool):
                raise BopFormatError(f"{path}: {where}: obj_id must be an integer, got {obj_id!r}")
            T = _pose(
                path,
                f"{where} (obj_id {obj_id})",
                _entry(g, "cam_R_m2c", path, where),
                _entry(g, "cam_t_m2c", path, where),
            )
            poses.append(GtPose(obj_id=obj_id, T_cam_obj=T))
        gt[im_id] = poses
    return gt


def _gt_info(path: Path, where: str, g: Any) -> GtInfo:
    def num(key: str, n: int = 1) -> np.ndarray:
        return _floats(path, f"{where} {key}", _entry(g, key, path, where), n)

    return GtInfo(
        bbox_obj=tuple(int(v) for v in num("bbox_obj", 4)),
        bbox_visib=tuple(int(v) for v in num("bbox_visib", 4)),
        px_count_all=int(num("px_count_all")[0]),
        px_count_valid=int(num("px_count_valid")[0]),
        px_count_visib=int(num("px_count_visib")[0]),
        visib_fract=float(num("visib_fract")[0]),
    )


def read_scene_gt_info(path: Path | str) -> dict[int, list[GtInfo]]:
    """Read scene_gt_info.json: per image id a list of GtInfo, in the order of scene_gt.json."""
    path = Path(path)
    info = {}
    for im_id, items in _int_keyed(path, _load_json(path)).items():
        if not isinstance(items, list):
            raise BopFormatError(f"{path}: image {im_id}: expected a list of entries")
        info[im_id] = [_gt_info(path, f"image {im_id} entry {i}", g) for i, g in enumerate(items)]
    return info


def read_models_info(path: Path | str) -> dict[int, ModelInfo]:
    """Read models_info.json: per object id a ModelInfo (mm -> m)."""
    path = Path(path)
    out = {}
    for obj_id, m in _int_keyed(path, _load_json(path)).items():
        where = f"obj_id {obj_id}"
        diam = float(_floats(path, f"{where} diameter", _entry(m, "diameter", path, where), 1)[0])
        mins = [_floats(path, f"{where} min_{a}", _entry(m, f"min_{a}", path, where), 1)[0] for a in "xyz"]
        sizes = [_floats(path, f"{where} size_{a}", _entry(m, f"size_{a}", path, where), 1)[0] for a in "xyz"]
        disc = []
        for j, s in enumerate(m.get("symmetries_discrete", [])):
            S = _floats(path, f"{where} symmetries_discrete[{j}]", s, 16).reshape(4, 4)
            reason = check_rotation(S[:3, :3], tol=1e-2)
            if reason:
                raise BopFormatError(f"{path}: {where} symmetries_discrete[{j}]: {reason}")
            S = S.copy()
            S[:3, 3] *= MM
            disc.append(S)
        cont = []
        for j, s in enumerate(m.get("symmetries_continuous", [])):
            w = f"{where} symmetries_continuous[{j}]"
            axis = _floats(path, f"{w} axis", _entry(s, "axis", path, w), 3)
            if np.linalg.norm(axis) == 0:
                raise BopFormatError(f"{path}: {w}: axis is zero")
            offset = _floats(path, f"{w} offset", _entry(s, "offset", path, w), 3)
            cont.append((axis / np.linalg.norm(axis), offset * MM))
        out[obj_id] = ModelInfo(
            diameter=diam * MM,
            min_xyz=np.array(mins) * MM,
            size_xyz=np.array(sizes) * MM,
            symmetries_discrete=disc,
            symmetries_continuous=cont,
        )
    return out


def read_camera_json(path: Path | str) -> tuple[int, int]:
    """Read a BOP camera.json (the dataset's sensor) and return its image (width, height) in px."""
    path = Path(path)
    c = _load_json(path)
    try:
        return int(c["width"]), int(c["height"])
    except (KeyError, TypeError, ValueError):
        raise BopFormatError(f"{path}: expected integer 'width' and 'height'") from None


def read_scene(scene_dir: Path | str) -> BopScene:
    """Read and validate a BOP scene (a scene folder, or a split or dataset folder holding one: scene_folder);
    BopFormatError on bad input."""
    scene_dir = scene_folder(scene_dir)
    cam_path, gt_path = scene_dir / "scene_camera.json", scene_dir / "scene_gt.json"
    cameras = read_scene_camera(cam_path)
    gt = read_scene_gt(gt_path)
    only_gt, only_cam = sorted(set(gt) - set(cameras)), sorted(set(cameras) - set(gt))
    if only_gt or only_cam:
        raise BopFormatError(
            f"{gt_path}: image ids disagree with {cam_path.name}: "
            + (f"ids {_ids(only_gt)} have poses but no camera" if only_gt else "")
            + ("; " if only_gt and only_cam else "")
            + (f"ids {_ids(only_cam)} have a camera but no poses" if only_cam else "")
        )
    gt_info = None
    info_path = scene_dir / "scene_gt_info.json"
    if info_path.exists():
        gt_info = read_scene_gt_info(info_path)
        for im_id, poses in gt.items():
            if im_id not in gt_info:
                raise BopFormatError(f"{info_path}: image {im_id} is in {gt_path.name} but has no entry here")
            if len(gt_info[im_id]) != len(poses):
                raise BopFormatError(
                    f"{info_path}: image {im_id} has {len(gt_info[im_id])} entries but "
                    f"{gt_path.name} has {len(poses)} annotations"
                )
        extra = sorted(set(gt_info) - set(gt))
        if extra:
            raise BopFormatError(f"{info_path}: image ids {_ids(extra)} are not in {gt_path.name}")
    models_dir = find_models_dir(scene_dir)
    models_info = None
    if models_dir is not None and (models_dir / "models_info.json").exists():
        models_info = read_models_info(models_dir / "models_info.json")
    width = height = None
    cam_json = find_camera_json(scene_dir)
    if cam_json is not None:
        width, height = read_camera_json(cam_json)
    return BopScene(
        path=scene_dir,
        cameras=cameras,
        gt=gt,
        gt_info=gt_info,
        models_info=models_info,
        models_dir=models_dir,
        width=width,
        height=height,
    )


def _ids(ids: list[int]) -> str:
    return ", ".join(map(str, ids[:10])) + (f" (and {len(ids) - 10} more)" if len(ids) > 10 else "")


# ---------------------------------------------------------------------------------------------- writing


def bop_json_text(content: dict[int, Any]) -> str:
    """JSON text laid out as bop_toolkit's save_json: one '  "id": value' line per id in numeric order."""
    lines = [f'  "{int(k)}": {json.dumps(v, sort_keys=True)}' for k, v in sorted(content.items())]
    return "{\n" + ",\n".join(lines) + ("\n" if lines else "") + "}"


def bop_json_list_text(items: list[Any]) -> str:
    """A JSON list laid out as bop_toolkit's save_json writes one: one '  item' line per element, in order."""
    lines = [f"  {json.dumps(v, sort_keys=True)}" for v in items]
    return "[\n" + ",\n".join(lines) + ("\n" if lines else "") + "]"


def _R_t_mm(T: np.ndarray) -> tuple[list[float], list[float]]:
    T = np.asarray(T, dtype=float)
    return T[:3, :3].reshape(-1).tolist(), (T[:3, 3] / MM).tolist()


def write_scene_camera(path: Path | str, cameras: dict[int, CameraInfo]) -> Path:
    """Write scene_camera.json (cam_K row-major, depth_scale, optional cam_R_w2c/cam_t_w2c in mm)."""
    content = {}
    for im_id, c in cameras.items():
        d: dict[str, Any] = {
            "cam_K": np.asarray(c.K, dtype=float).reshape(-1).tolist(),
            "depth_scale": float(c.depth_scale),
        }
        if c.T_cam_world is not None:
            d["cam_R_w2c"], d["cam_t_w2c"] = _R_t_mm(c.T_cam_world)
        content[im_id] = d
    return atomic_write_text(path, bop_json_text(content))


def write_scene_gt(path: Path | str, gt: dict[int, list[GtPose]]) -> Path:
    """Write scene_gt.json (obj_id, cam_R_m2c row-major, cam_t_m2c in mm) from poses in metres."""
    content = {}
    for im_id, poses in gt.items():
        items = []
        for g in poses:
            R, t = _R_t_mm(g.T_cam_obj)
            items.append({"cam_R_m2c": R, "cam_t_m2c": t, "obj_id": int(g.obj_id)})
        content[im_id] = items
    return atomic_write_text(path, bop_json_text(content))


def write_scene_gt_info(path: Path | str, gt_info: dict[int, list[GtInfo]]) -> Path:
    """Write scene_gt_info.json (bbox_obj, bbox_visib, px counts, visib_fract) in scene_gt order."""
    content = {
        im_id: [
            {
                "bbox_obj": [int(v) for v in g.bbox_obj],
                "bbox_visib": [int(v) for v in g.bbox_visib],
                "px_count_all": int(g.px_count_all),
                "px_count_valid": int(g.px_count_valid),
                "px_count_visib": int(g.px_count_visib),
                "visib_fract": float(g.visib_fract),
            }
            for g in infos
        ]
        for im_id, infos in gt_info.items()
    }
    return atomic_write_text(path, bop_json_text(content))


def write_models_info(path: Path | str, models_info: dict[int, ModelInfo]) -> Path:
    """Write models_info.json (diameter, min_*, size_*, symmetries; all converted m -> mm)."""
    content = {}
    for obj_id, m in models_info.items():
        d: dict[str, Any] = {"diameter": float(m.diameter) / MM}
        for i, a in enumerate("xyz"):
            d[f"min_{a}"] = float(m.min_xyz[i]) / MM
            d[f"size_{a}"] = float(m.size_xyz[i]) / MM
        if m.symmetries_discrete:
            syms = []
            for S in m.symmetries_discrete:
                S = np.array(S, dtype=float)
                S[:3, 3] /= MM
                syms.append(S.reshape(-1).tolist())
            d["symmetries_discrete"] = syms
        if m.symmetries_continuous:
            d["symmetries_continuous"] = [
                {"axis": np.asarray(a, float).tolist(), "offset": (np.asarray(o, float) / MM).tolist()}
                for a, o in m.symmetries_continuous
            ]
        content[obj_id] = d
    return atomic_write_text(path, bop_json_text(content))


def write_camera_json(path: Path | str, K: np.ndarray, width: int, height: int, depth_scale: float = 1.0) -> Path:
    """Write a BOP camera.json (fx, fy, cx, cy, width, height, depth_scale)."""
    K = np.asarray(K, dtype=float)
    content = {
        "cx": K[0, 2],
        "cy": K[1, 2],
        "depth_scale": float(depth_scale),
        "fx": K[0, 0],
        "fy": K[1, 1],
        "height": int(height),
        "width": int(width),
    }
    return atomic_write_text(path, json.dumps(content, indent=2, sort_keys=True))


# ---------------------------------------------------------------------------------------------- images


def read_depth(path: Path | str, depth_scale: float) -> np.ndarray:
    """Read a BOP depth PNG (uint16, units of depth_scale mm) as float32 metres; 0 means no measurement."""
    import cv2

    path = Path(path)
    im = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if im is None:
        raise BopFormatError(f"{path}: cannot read depth image")
    if im.ndim != 2 or im.dtype != np.uint16:
        raise BopFormatError(f"{path}: depth image must be single-channel uint16, got {im.dtype} {im.shape}")
    return (im.astype(np.float64) * (depth_scale * MM)).astype(np.float32)


def depth_units(depth_m: np.ndarray, depth_scale: float, path: Path | str = "depth") -> np.ndarray:
    """Depth (metres; NaN, inf and <= 0 mean no measurement) as the uint16 image a BOP depth PNG stores
    (units of depth_scale mm, 0 = none); ValueError naming path when a depth does not fit."""
    d = np.asarray(depth_m, dtype=np.float64)
    units = np.where(np.isfinite(d) & (d > 0), d / (depth_scale * MM), 0.0)
    if units.max(initial=0.0) > 65535.5:
        raise ValueError(
            f"{path}: depth {d[np.isfinite(d)].max():.3f} m does not fit uint16 at depth_scale {depth_scale} mm"
        )
    return np.round(units).astype(np.uint16)


def write_depth(path: Path | str, depth_m: np.ndarray, depth_scale: float) -> Path:
    """Write depth (metres; NaN, inf and <= 0 mean no measurement) as a BOP uint16 PNG in depth_scale mm."""
    return _write_image(path, depth_units(depth_m, depth_scale, path), "depth image")


def _write_image(path: Path | str, im: np.ndarray, what: str) -> Path:
    """Write an image array with OpenCV (format by the suffix) atomically; OSError naming ``what`` if it fails."""
    import cv2

    def _write(p: Path) -> None:
        if not cv2.imwrite(str(p), im):
            raise OSError(f"{path}: cannot write {what}")

    return atomic_write(path, _write)


def read_rgb(path: Path | str) -> np.ndarray:
    """Read a colour image as uint8 RGB (H, W, 3); a gray image is repeated into 3 channels."""
    import cv2

    path = Path(path)
    im = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if im is None:
        raise BopFormatError(f"{path}: cannot read image")
    return cv2.cvtColor(im, cv2.COLOR_BGR2RGB)


def write_rgb(path: Path | str, rgb: np.ndarray) -> Path:
    """Write a uint8 RGB (H, W, 3) image (PNG or JPEG by the suffix), atomically."""
    import cv2

    return _write_image(path, cv2.cvtColor(np.asarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2BGR), "image")


def write_mask(path: Path | str, mask: np.ndarray) -> Path:
    """Write a boolean mask (H, W) as BOP does: an 8-bit PNG, 255 inside, 0 outside, atomically."""
    return _write_image(path, np.where(np.asarray(mask, dtype=bool), 255, 0).astype(np.uint8), "mask")


def read_mask(path: Path | str) -> np.ndarray:
    """Read a BOP mask PNG as a boolean (H, W) array (any non-zero value is inside)."""
    import cv2

    path = Path(path)
    im = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if im is None:
        raise BopFormatError(f"{path}: cannot read mask")
    return (im if im.ndim == 2 else im[..., 0]) > 0


def image_name(im_id: int, ext: str = ".png") -> str:
    """BOP image file name of an image id: NNNNNN.png."""
    return f"{int(im_id):06d}{ext}"


def load_model_vertices(path: Path | str) -> tuple[np.ndarray, np.ndarray | None]:
    """Load a BOP PLY model (mm) with trimesh: vertices (N, 3) in metres and faces (M, 3) or None."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise BopFormatError(f"{path}: model file not found")
    try:
        geom = trimesh.load(str(path), process=False, force="mesh")
    except Exception as e:  # trimesh raises many types on a corrupt file
        raise BopFormatError(f"{path}: cannot load model: {e}") from None
    verts = np.asarray(getattr(geom, "vertices", np.zeros((0, 3))), dtype=float)
    if verts.ndim != 2 or len(verts) == 0 or not np.all(np.isfinite(verts)):
        raise BopFormatError(f"{path}: model has no (finite) vertices")
    faces = getattr(geom, "faces", None)
    faces = np.asarray(faces) if faces is not None and len(faces) else None
    return verts * MM, faces


def check_model_units(path: Path | str, verts_m: np.ndarray, info: ModelInfo | None) -> None:
    """BopFormatError if the model's extent disagrees with models_info, or looks not to be in mm."""
    ext = verts_m.max(axis=0) - verts_m.min(axis=0)
    if info is not None:
        ref = float(np.max(info.size_xyz))
        got = float(np.max(ext))
        if ref > 0 and not (0.9 < got / ref < 1.1):
            raise BopFormatError(
                f"{path}: model extent {got / MM:.4g} (file units) disagrees with "
                f"models_info size {ref / MM:.4g} mm: is the model in mm?"
            )
    largest = float(np.max(ext)) / MM
    if not (1.0 <= largest <= 5000.0):
        raise BopFormatError(
            f"{path}: model is {largest:.4g} units across; BOP models are in mm "
            "(expected 1 to 5000): is it in metres or another unit?"
        )
