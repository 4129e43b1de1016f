"""Scoring pose estimates of one object on one BOP scene: per-frame errors, their summary, the per-frame table.

Errors are tracking.offline.metrics' (bop_toolkit's pose_error definitions) on the poses AS STORED: the ground
truth as scene_gt.json holds it (synth_data.bop.scene does not project its rotations), the estimates as their
file holds them.

Model points (``EvalConfig.points``), the convention of the table a number is compared with:
- ``"vertices"`` (default, BOP): ADD, ADD-S, MSSD and MSPD over the vertices of the model bop_toolkit evaluates
  with, ``models_eval/obj_NNNNNN.ply`` when the dataset has one, else ``models/`` (eval_calc_errors.py's
  ``model_type="eval"``);
- ``"file"`` (YCB-Video): ADD and ADD-S over the points of ``points_file``, a text file of x y z per line in
  ``points_units`` (the YCB-Video toolbox's ``models/<object>/points.xyz`` is in metres); MSSD/MSPD still over
  the vertices;
- ``"surface"``: ADD and ADD-S over ``n_surface_points`` points sampled by area on the model's surface (seeded):
  comparable with neither table, named so in the summary.
Symmetries come from models_info.json. A frame with no estimate (or a ``lost`` frame with no pose) counts as a
failure with infinite error.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from synth_data.bop import scene as bop
from synth_data.bop.scene import BopFormatError, BopScene
from tracking.offline import metrics
from tracking.offline.poselog import PoseRecord, read_bop_results, read_pose_log, sniff_pose_file

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

POINT_SETS = ("vertices", "file", "surface")
"""The model point sets ADD and ADD-S can run over (see the module docstring)."""

UNITS_M = {"m": 1.0, "cm": 0.01, "mm": 0.001}


class EvalInputError(BopFormatError):
    """A bad input to the evaluator (file, id, option); the message says which and what to do."""


@dataclass
class EvalConfig:
    """Evaluator settings (SI units); loadable from TOML (same keys), overridden by CLI flags."""

    obj_id: int | None = None  # object to score; None: the scene's only object
    scene_id: int | None = None  # BOP results rows to use; None: the file's only scene or the folder's number
    fps: float = 60.0  # frame rate: timestamp of image id i is i / fps (s)
    auc_max_m: float = 0.1  # end of the ADD / ADD-S accuracy curve (m), as the YCB-Video toolbox
    within_deg: float = 2.0  # "within" bounds: rotation (deg) ...
    within_m: float = 0.002  # ... and translation (m)
    points: str = "vertices"  # ADD / ADD-S points: "vertices" (BOP), "file" (YCB-Video), "surface"
    points_file: str | None = None  # x y z per line (points = "file")
    points_units: str = "m"  # units of points_file: m, cm or mm
    n_surface_points: int = 2000  # surface samples (points = "surface")
    max_sym_disc_step: float = metrics.BOP_MAX_SYM_DISC_STEP
    seed: int = 0  # seeds the surface sampling


def load_config(path: Path | str) -> EvalConfig:
    """EvalConfig from a TOML file; EvalInputError on unknown keys or bad TOML."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise EvalInputError(f"{path}: cannot read config: {e}") from None
    names = {f.name for f in dataclasses.fields(EvalConfig)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise EvalInputError(f"{path}: unknown config keys {unknown}; known: {sorted(names)}")
    return EvalConfig(**data)


def check_config(cfg: EvalConfig) -> None:
    """EvalInputError naming the first setting that cannot be used."""
    if cfg.points not in POINT_SETS:
        raise EvalInputError(f"points = {cfg.points!r}: choose one of {', '.join(POINT_SETS)}")
    if cfg.points == "file" and not cfg.points_file:
        raise EvalInputError("points = 'file' needs points_file (--points-file FILE)")
    if cfg.points_units not in UNITS_M:
        raise EvalInputError(f"points_units = {cfg.points_units!r}: choose one of {', '.join(UNITS_M)}")
    if cfg.points == "surface" and cfg.n_surface_points < 1:
        raise EvalInputError(f"n_surface_points = {cfg.n_surface_points} must be at least 1")
    if cfg.fps <= 0:
        raise EvalInputError(f"fps = {cfg.fps} must be positive")


def image_size(path: Path) -> tuple[int, int]:
    """An image file's (width, height) in pixels from its header (EvalInputError when it cannot be read)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return im.size
    except (OSError, UnidentifiedImageError, ValueError) as e:
        raise EvalInputError(f"{path}: cannot read the image ({type(e).__name__}); export the scene again") from None


def check_image_sizes(scene: BopScene, im_ids: list[int]) -> None:
    """EvalInputError naming the first frame whose colour image is missing, whose size is not the scene's
    (camera.json's width and height, else the first frame's), or whose depth image is not the colour image's
    size (depth must be aligned to colour, as tracking.run's cameras require)."""
    expected = (scene.width, scene.height) if scene.width and scene.height else None
    for im_id in im_ids:
        rgb_path = scene.rgb_path(im_id)
        if rgb_path is None:
            raise EvalInputError(f"{scene.path / 'rgb' / bop.image_name(im_id)}: image {im_id} not found "
                                 "(a tracker run needs every annotated frame's image)")
        size = image_size(rgb_path)
        if expected is None:
            expected = size
        where = f"{rgb_path.parent.name}/{rgb_path.name}"
        if size != expected:
            raise EvalInputError(f"{rgb_path}: the image is {size[0]}x{size[1]} but the scene's frames are "
                                 f"{expected[0]}x{expected[1]}; every frame of a scene must have one size")
        depth_path = scene.depth_path(im_id)
        if depth_path is not None and image_size(depth_path) != size:
            w, h = image_size(depth_path)
            raise EvalInputError(f"{depth_path}: depth is {w}x{h} but the colour image {where} is "
                                 f"{size[0]}x{size[1]}; depth must be aligned to colour: export the scene again")


@dataclass
class ObjectPoints:
    """An object's evaluation geometry (m): the points ADD/ADD-S run over, the vertices MSSD/MSPD run over,
    where they came from, its diameter and symmetry transforms."""

    obj_id: int
    path: Path  # the PLY whose vertices are used
    points: np.ndarray  # (N, 3) for ADD / ADD-S
    points_name: str  # which point set, in words, for the summary
    vertices: np.ndarray  # (M, 3) for MSSD / MSPD
    diameter: float
    syms: list[np.ndarray]
    symmetric: bool


def read_points_file(path: Path | str, units: str) -> np.ndarray:
    """Points (N, 3) in metres from a text file of x y z per line (the YCB-Video toolbox's points.xyz)."""
    path = Path(path)
    if not path.is_file():
        raise EvalInputError(f"{path}: points file not found")
    try:
        pts = np.loadtxt(path, dtype=float, ndmin=2)
    except ValueError as e:
        raise EvalInputError(f"{path}: not a text file of x y z per line: {e}") from None
    if pts.shape[1] < 3 or len(pts) == 0 or not np.all(np.isfinite(pts[:, :3])):
        raise EvalInputError(f"{path}: expected finite x y z on every line, got shape {pts.shape}")
    return pts[:, :3] * UNITS_M[units]


def load_object_points(scene: BopScene, obj_id: int, cfg: EvalConfig) -> ObjectPoints:
    """obj_id's evaluation geometry by cfg.points (see the module docstring); its units checked."""
    path = scene.eval_model_path(obj_id)
    verts, faces = bop.load_model_vertices(path)
    info = (scene.models_info or {}).get(obj_id)
    bop.check_model_units(path, verts, info)
    where = path.parent.name
    if cfg.points == "vertices":
        pts, name = verts, f"vertices of {where}/{path.name} ({len(verts)}; BOP)"
    elif cfg.points == "file":
        pts = read_points_file(cfg.points_file, cfg.points_units)
        name = f"points of {cfg.points_file} ({len(pts)}, {cfg.points_units}; YCB-Video convention)"
    elif faces is not None:
        import trimesh

        mesh = trimesh.Trimesh(vertices=verts, faces=faces, process=False)
        pts, _ = trimesh.sample.sample_surface(mesh, cfg.n_surface_points, seed=cfg.seed)
        name = f"{cfg.n_surface_points} surface samples of {where}/{path.name} (seed {cfg.seed}; neither BOP nor YCB-V)"
    else:
        pts, name = verts, f"vertices of {where}/{path.name} ({len(verts)}; a point cloud, no surface to sample)"
    if info is not None:
        diameter = info.diameter
        syms = metrics.symmetry_transforms(info.symmetries_discrete, info.symmetries_continuous, cfg.max_sym_disc_step)
    else:
        diameter = float(np.linalg.norm(verts.max(axis=0) - verts.min(axis=0)))  # upper bound: bbox diagonal
        syms = [np.eye(4)]
    return ObjectPoints(obj_id, path, np.asarray(pts, float), name, verts, diameter, syms, len(syms) > 1)


def frames_of_object(scene: BopScene, obj_id: int) -> list[int]:
    """Image ids (sorted) whose ground truth includes obj_id."""
    return [i for i in scene.im_ids if any(g.obj_id == obj_id for g in scene.gt[i])]


def first_gt_pose(scene: BopScene, im_id: int, obj_id: int) -> np.ndarray | None:
    """T_cam_obj (m, as stored) of the first annotated instance of obj_id in an image, or None."""
    for g in scene.gt.get(im_id, []):
        if g.obj_id == obj_id:
            return g.T_cam_obj
    return None


def choose_obj_id(scene: BopScene, obj_id: int | None) -> int:
    """The object to score: obj_id if annotated, else the scene's only object; EvalInputError otherwise."""
    ids = scene.obj_ids
    if obj_id is None:
        if len(ids) != 1:
            raise EvalInputError(
                f"{scene.path / 'scene_gt.json'}: the scene annotates objects {ids}; choose one with --obj-id"
            )
        return ids[0]
    if obj_id not in ids:
        raise EvalInputError(f"{scene.path / 'scene_gt.json'}: obj_id {obj_id} is not annotated (objects: {ids})")
    return obj_id


Estimates = dict[int, tuple[np.ndarray, str, float]]
"""Per image id: (T_cam_obj 4x4 m or NaN, state, score); state INIT marks the initial pose a tracker was given
(a pose log's init row), which is not scored."""

INIT = "init"
"""The state of an Estimates entry that is the tracker's initial pose, not a measurement."""


def estimates_of(records: list[PoseRecord]) -> Estimates:
    """Estimates from pose-log records; the initial pose's row (PoseRecord.is_init) gets state INIT."""
    return {r.frame: (r.T_cam_obj, INIT if r.is_init else r.state, r.score) for r in records}


def load_estimates(path: Path, scene: BopScene, obj_id: int, scene_id: int | None) -> tuple[Estimates, str]:
    """Estimates for obj_id from a pose log or BOP CSV (the highest-scoring row per image), and the kind."""
    kind = sniff_pose_file(path)
    if kind == "poselog":
        return estimates_of(read_pose_log(path)), kind
    rows = read_bop_results(path)
    scene_ids = sorted({r.scene_id for r in rows})
    if scene_id is None and len(scene_ids) > 1:
        if scene.scene_id is not None and scene.scene_id in scene_ids:
            scene_id = scene.scene_id
        else:
            raise EvalInputError(f"{path}: rows for scenes {scene_ids}; choose one with --scene-id")
    out: Estimates = {}
    for r in rows:
        if r.obj_id != obj_id or (scene_id is not None and r.scene_id != scene_id):
            continue
        if r.im_id not in out or r.score > out[r.im_id][2]:
            out[r.im_id] = (r.T_cam_obj, "tracking", r.score)
    if not out:
        raise EvalInputError(f"{path}: no rows for obj_id {obj_id}" + (f" in scene {scene_id}" if scene_id else ""))
    return out, kind


COLUMNS = (
    "frame",
    "timestamp_s",
    "state",
    "rot_err_deg",
    "trans_err_mm",
    "add_mm",
    "adds_mm",
    "mssd_mm",
    "mspd_px",
    "est_x_mm",
    "est_y_mm",
    "est_z_mm",
    "gt_x_mm",
    "gt_y_mm",
    "gt_z_mm",
)


def score_estimates(
    scene: BopScene, obj_id: int, model: ObjectPoints, estimates: Estimates, cfg: EvalConfig
) -> dict[str, np.ndarray]:
    """Per-frame errors (SI: m, deg, px) of estimates against the ground truth, in image-id order; a frame whose
    estimate is the tracker's initial pose (state INIT) is left out of the table (it measured nothing)."""
    im_ids = [i for i in frames_of_object(scene, obj_id) if estimates.get(i, (None, ""))[1] != INIT]
    n = len(im_ids)
    out: dict[str, Any] = {
        k: np.full(n, np.inf) for k in ("rot_err_deg", "trans_err_m", "add_m", "adds_m", "mssd_m", "mspd_px")
    }
    out["frame"] = np.array(im_ids, dtype=int)
    out["timestamp_s"] = np.array(im_ids, dtype=float) / cfg.fps
    out["state"] = np.array(["missing"] * n, dtype=object)
    out["T_est"] = np.full((n, 4, 4), np.nan)
    out["T_gt"] = np.zeros((n, 4, 4))
    for k, im_id in enumerate(im_ids):
        T_gt = first_gt_pose(scene, im_id, obj_id)
        out["T_gt"][k] = T_gt
        if im_id not in estimates:
            continue
        T, state, _ = estimates[im_id]
        out["state"][k] = state
        if not np.all(np.isfinite(T)):
            continue
        out["T_est"][k] = T
        out["rot_err_deg"][k] = metrics.re(T[:3, :3], T_gt[:3, :3])
        out["trans_err_m"][k] = metrics.te(T[:3, 3], T_gt[:3, 3])
        out["add_m"][k] = metrics.add(T, T_gt, model.points)
        out["adds_m"][k] = metrics.adi(T, T_gt, model.points)
        out["mssd_m"][k] = metrics.mssd(T, T_gt, model.vertices, model.syms)
        out["mspd_px"][k] = metrics.mspd(T, T_gt, scene.cameras[im_id].K, model.vertices, model.syms)
    return out


def _stat(x: np.ndarray, f: Any) -> float | None:
    x = x[np.isfinite(x)]
    return float(f(x)) if x.size else None


def summarize(pf: dict[str, np.ndarray], model: ObjectPoints, image_width: int, cfg: EvalConfig) -> dict[str, Any]:
    """All metrics of a per-frame error table (distances reported in mm, AUC in percent)."""
    lost = pf["state"] == "lost"
    est = np.isfinite(pf["add_m"])
    add_or_adds = pf["adds_m"] if model.symmetric else pf["add_m"]
    m: dict[str, Any] = {
        "n_frames": int(len(pf["frame"])),
        "n_estimated": int(est.sum()),
        "n_missing": int(np.sum(pf["state"] == "missing")),
        "n_lost": int(lost.sum()),
        "lost_fraction": float(lost.mean()) if lost.size else 0.0,
        "add_auc": metrics.vocap_auc(pf["add_m"], cfg.auc_max_m),
        "adds_auc": metrics.vocap_auc(pf["adds_m"], cfg.auc_max_m),
        "add_or_adds_auc": metrics.vocap_auc(add_or_adds, cfg.auc_max_m),
        "add_0.1d": float(np.mean(pf["add_m"] < 0.1 * model.diameter)),
        "adds_0.1d": float(np.mean(pf["adds_m"] < 0.1 * model.diameter)),
        f"within_{cfg.within_deg:g}deg_{cfg.within_m * 1000:g}mm": metrics.fraction_within(
            pf["rot_err_deg"], pf["trans_err_m"], cfg.within_deg, cfg.within_m
        ),
        "mssd_recall": metrics.mssd_recall(pf["mssd_m"], model.diameter),
        "mspd_recall": metrics.mspd_recall(pf["mspd_px"], image_width),
    }
    m["mssd_mspd_mean_recall"] = (m["mssd_recall"] + m["mspd_recall"]) / 2.0
    for key, name, scale, unit in (
        ("add_m", "add", 1000, "mm"),
        ("adds_m", "adds", 1000, "mm"),
        ("rot_err_deg", "rot_err", 1, "deg"),
        ("trans_err_m", "trans_err", 1000, "mm"),
        ("mssd_m", "mssd", 1000, "mm"),
        ("mspd_px", "mspd", 1, "px"),
    ):
        for stat, f in (("mean", np.mean), ("median", np.median), ("max", np.max)):
            v = _stat(pf[key], f)
            m[f"{name}_{stat}_{unit}"] = None if v is None else v * scale
    return m


def per_frame_csv(pf: dict[str, np.ndarray]) -> str:
    """The per-frame table as CSV text (errors in mm / deg / px, every digit a float64 holds; inf = no estimate)."""
    lines = [",".join(COLUMNS)]
    for k in range(len(pf["frame"])):
        e, g = pf["T_est"][k, :3, 3] * 1000, pf["T_gt"][k, :3, 3] * 1000
        vals = [
            pf["rot_err_deg"][k],
            pf["trans_err_m"][k] * 1000,
            pf["add_m"][k] * 1000,
            pf["adds_m"][k] * 1000,
            pf["mssd_m"][k] * 1000,
            pf["mspd_px"][k],
            *e,
            *g,
        ]
        lines.append(
            f"{pf['frame'][k]},{pf['timestamp_s'][k]:.6f},{pf['state'][k]}," + ",".join(repr(float(v)) for v in vals)
        )
    return "\n".join(lines) + "\n"


def summary_table(m: dict[str, Any]) -> str:
    """A printable two-column table of the summary metrics."""
    rows = [(k, "-" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))) for k, v in m.items()]
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{w}}  {v:>10}" for k, v in rows)
