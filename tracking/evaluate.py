"""Offline pose-accuracy evaluation of one object on one BOP scene.

    python -m tracking.evaluate --scene DIR (--poses FILE | --model models/<obj>) --out DIR [--obj-id N]

``--poses`` scores given estimates: a BOP results CSV or our pose log (tracking.offline.poselog), told apart by
content. ``--model`` runs ``tracking.runtime.tracker.Tracker`` frame by frame from the first ground-truth pose
(``run_tracker_on_scene``), logs its poses to OUT/poses.csv and scores them. Outputs in OUT:
``per_frame.csv`` (errors per frame), ``summary.json`` (all metrics, the configuration, the inputs'
paths) and ``plots/{errors_over_time,accuracy_curves,trajectory}.png``; a table is printed.

Model points: ADD and ADD-S use ``n_surface_points`` points sampled uniformly by area on the surface of
the scene's ``models/obj_NNNNNN.ply`` (mm -> m, trimesh, seeded), so a coarse CAD mesh counts its faces
fairly; MSSD and MSPD use the mesh vertices, as BOP does (the max distance is reached at a vertex).
A point-cloud PLY (no faces) uses its vertices for all. Symmetries come from models_info.json.
Frames are the scene's images annotated with the object; a frame with no estimate (or a ``lost`` frame
with no pose) counts as a failure with infinite error. A bad input gives one message and exit code 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from qgait.io import atomic_write_text, write_json
from synth_data.bop import scene as bop
from synth_data.bop.scene import BopFormatError, BopScene
from synth_data.sensor.intrinsics import Intrinsics
from tracking.offline import metrics, plots
from tracking.offline.poselog import PoseLogWriter, PoseRecord, read_bop_results, read_pose_log, sniff_pose_file
from tracking.runtime.frame import Frame

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib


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
    n_surface_points: int = 2000  # surface samples for ADD / ADD-S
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


# ------------------------------------------------------------------------------------------ tracker run


class PoseEstimate(Protocol):
    """What a tracker returns per frame."""

    T_cam_obj: np.ndarray  # 4x4 (m)
    state: str  # "tracking", "lost" or "recovered"


class PoseTracker(Protocol):
    """A frame-by-frame 6D pose tracker, started from a known pose."""

    def init(self, frame: Frame, T_cam_obj: np.ndarray) -> None: ...

    def update(self, frame: Frame) -> PoseEstimate: ...


def scene_frames(scene: BopScene, im_ids: list[int], fps: float) -> Iterator[Frame]:
    """The scene's frames (RGB, depth if present) in im_ids order; EvalInputError for a missing image."""
    for im_id in im_ids:
        rgb_path = scene.rgb_path(im_id)
        if rgb_path is None:
            raise EvalInputError(
                f"{scene.path / 'rgb' / bop.image_name(im_id)}: image {im_id} not found "
                "(a tracker run needs every frame's image)"
            )
        cam = scene.cameras[im_id]
        rgb = bop.read_rgb(rgb_path)
        h, w = rgb.shape[:2]
        depth_path = scene.depth_path(im_id)
        depth = bop.read_depth(depth_path, cam.depth_scale) if depth_path else np.zeros((h, w), np.float32)
        yield Frame(index=im_id, t=im_id / fps, rgb=rgb, depth=depth, intrinsics=Intrinsics.from_K(cam.K, w, h))


def first_gt_pose(scene: BopScene, im_id: int, obj_id: int) -> np.ndarray | None:
    """T_cam_obj (m) of the first annotated instance of obj_id in an image, or None."""
    for g in scene.gt.get(im_id, []):
        if g.obj_id == obj_id:
            return g.T_cam_obj
    return None


def run_tracker_on_scene(
    tracker: PoseTracker, scene: BopScene, obj_id: int, log_path: Path | str, fps: float = 60.0
) -> list[PoseRecord]:
    """Run tracker over the frames annotated with obj_id, started at the first ground-truth pose.

    The first frame is init()'s and is logged at the ground-truth pose with state "tracking"; each
    later frame's update() is logged. Returns the records and writes them to log_path (pose log).
    """
    im_ids = frames_of_object(scene, obj_id)
    records = []
    with PoseLogWriter(log_path) as log:
        for k, frame in enumerate(scene_frames(scene, im_ids, fps)):
            if k == 0:
                T, state, score = first_gt_pose(scene, frame.index, obj_id), "tracking", 1.0
                tracker.init(frame, T)
            else:
                est = tracker.update(frame)
                T, state = np.asarray(est.T_cam_obj, dtype=float), str(est.state)
                score = float(getattr(est, "score", 1.0))
            log.write(frame.index, frame.t, state, score, T)
            records.append(PoseRecord(frame.index, frame.t, state, score, T))
    return records


def make_tracker(model_dir: Path) -> PoseTracker:
    """tracking.runtime.tracker.Tracker.from_model_dir(model_dir), imported lazily; EvalInputError if unavailable."""
    if not model_dir.is_dir():
        raise EvalInputError(f"{model_dir}: model folder not found (expected models/<object>/)")
    try:
        from tracking.runtime.tracker import Tracker  # noqa: PLC0415 -- the tracker is optional here
    except ImportError as e:
        raise EvalInputError(
            f"tracking.runtime.tracker.Tracker is not available ({e}); score saved poses with --poses FILE instead"
        ) from None
    return Tracker.from_model_dir(model_dir)


# ------------------------------------------------------------------------------------------ scoring


@dataclass
class ObjectModel:
    """An object's evaluation points (m) and symmetries."""

    obj_id: int
    path: Path
    surface_pts: np.ndarray
    vertices: np.ndarray
    diameter: float
    syms: list[np.ndarray]
    symmetric: bool


def load_object_model(scene: BopScene, obj_id: int, cfg: EvalConfig) -> ObjectModel:
    """Load obj_id's PLY from the scene's models folder, check its units, sample its surface."""
    import trimesh

    path = scene.model_path(obj_id)
    verts, faces = bop.load_model_vertices(path)
    info = (scene.models_info or {}).get(obj_id)
    bop.check_model_units(path, verts, info)
    if faces is not None:
        mesh = trimesh.Trimesh(vertices=verts, faces=faces, process=False)
        pts, _ = trimesh.sample.sample_surface(mesh, cfg.n_surface_points, seed=cfg.seed)
    else:
        pts = verts
    if info is not None:
        diameter = info.diameter
        syms = metrics.symmetry_transforms(info.symmetries_discrete, info.symmetries_continuous, cfg.max_sym_disc_step)
    else:
        diameter = float(np.linalg.norm(verts.max(axis=0) - verts.min(axis=0)))  # upper bound: bbox diagonal
        syms = [np.eye(4)]
    return ObjectModel(obj_id, path, np.asarray(pts, float), verts, diameter, syms, len(syms) > 1)


def frames_of_object(scene: BopScene, obj_id: int) -> list[int]:
    """Image ids (sorted) whose ground truth includes obj_id."""
    return [i for i in scene.im_ids if any(g.obj_id == obj_id for g in scene.gt[i])]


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
"""Per image id: (T_cam_obj 4x4 m or NaN, state, score)."""


def load_estimates(path: Path, scene: BopScene, obj_id: int, scene_id: int | None) -> tuple[Estimates, str]:
    """Estimates for obj_id from a pose log or BOP CSV (the highest-scoring row per image), and the kind."""
    kind = sniff_pose_file(path)
    if kind == "poselog":
        return {r.frame: (r.T_cam_obj, r.state, r.score) for r in read_pose_log(path)}, kind
    rows = read_bop_results(path)
    scene_ids = sorted({r.scene_id for r in rows})
    if scene_id is None and len(scene_ids) > 1:
        tail = scene.path.resolve().name
        num = tail[len(tail.rstrip("0123456789")) :]
        if num and int(num) in scene_ids:
            scene_id = int(num)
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
    scene: BopScene, obj_id: int, model: ObjectModel, estimates: Estimates, cfg: EvalConfig
) -> dict[str, np.ndarray]:
    """Per-frame errors (SI: m, deg, px) of estimates against the ground truth, in image-id order."""
    im_ids = frames_of_object(scene, obj_id)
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
        out["rot_err_deg"][k] = metrics.rotation_error_deg(T, T_gt)
        out["trans_err_m"][k] = metrics.translation_error(T, T_gt)
        out["add_m"][k] = metrics.add(T, T_gt, model.surface_pts)
        out["adds_m"][k] = metrics.adi(T, T_gt, model.surface_pts)
        out["mssd_m"][k] = metrics.mssd(T, T_gt, model.vertices, model.syms)
        out["mspd_px"][k] = metrics.mspd(T, T_gt, scene.cameras[im_id].K, model.vertices, model.syms)
    return out


def _stat(x: np.ndarray, f: Any) -> float | None:
    x = x[np.isfinite(x)]
    return float(f(x)) if x.size else None


def summarize(pf: dict[str, np.ndarray], model: ObjectModel, image_width: int, cfg: EvalConfig) -> dict[str, Any]:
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
    """The per-frame table as CSV text (errors in mm / deg / px; inf = no estimate)."""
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
            f"{pf['frame'][k]},{pf['timestamp_s'][k]:.6f},{pf['state'][k]}," + ",".join(f"{v:.6g}" for v in vals)
        )
    return "\n".join(lines) + "\n"


def summary_table(m: dict[str, Any]) -> str:
    """A printable two-column table of the summary metrics."""
    rows = [(k, "-" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))) for k, v in m.items()]
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{w}}  {v:>10}" for k, v in rows)


def evaluate(
    scene_dir: Path, out_dir: Path, cfg: EvalConfig, poses: Path | None = None, model_dir: Path | None = None
) -> dict[str, Any]:
    """Score poses (file, or a tracker run from model_dir) on a scene; write outputs; return the summary."""
    if out_dir.exists() and not out_dir.is_dir():
        raise EvalInputError(f"{out_dir}: exists and is not a folder; choose another --out")
    scene = bop.read_scene(scene_dir)
    obj_id = choose_obj_id(scene, cfg.obj_id)
    model = load_object_model(scene, obj_id, cfg)
    if poses is not None:
        estimates, kind = load_estimates(poses, scene, obj_id, cfg.scene_id)
    else:
        if not model_dir.is_dir():
            raise EvalInputError(f"{model_dir}: model folder not found (expected models/<object>/)")
        for im_id in frames_of_object(scene, obj_id):
            if scene.rgb_path(im_id) is None:
                raise EvalInputError(
                    f"{scene.path / 'rgb' / bop.image_name(im_id)}: image {im_id} not found "
                    "(a tracker run needs every annotated frame's image)"
                )
        tracker = make_tracker(model_dir)
        poses, kind = out_dir / "poses.csv", "poselog (tracker run)"
        records = run_tracker_on_scene(tracker, scene, obj_id, poses, cfg.fps)
        estimates = {r.frame: (r.T_cam_obj, r.state, r.score) for r in records}
    pf = score_estimates(scene, obj_id, model, estimates, cfg)
    width = scene.width
    if width is None:
        first = scene.rgb_path(scene.im_ids[0])
        width = bop.read_rgb(first).shape[1] if first else 640
    m = summarize(pf, model, width, cfg)
    summary = {
        "metrics": m,
        "config": dataclasses.asdict(cfg) | {"obj_id": obj_id},
        "inputs": {
            "scene": scene_dir.resolve(),
            "poses": poses.resolve(),
            "poses_format": kind,
            "model_ply": model.path.resolve(),
            "model_dir": model_dir and model_dir.resolve(),
            "image_width_px": width,
            "symmetric": model.symmetric,
            "n_symmetries": len(model.syms),
            "diameter_mm": model.diameter * 1000,
        },
        "units": "distances mm, angles deg, projections px, AUC percent, recalls and fractions 0..1",
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out_dir / "per_frame.csv", per_frame_csv(pf))
    lost = pf["state"] != "tracking"
    lost &= pf["state"] != "recovered"
    title = f"{scene_dir.name} obj {obj_id}"
    plots.plot_errors_over_time(
        out_dir / "plots" / "errors_over_time.png",
        pf["timestamp_s"],
        pf["rot_err_deg"],
        pf["trans_err_m"] * 1000,
        pf["add_m"] * 1000,
        pf["adds_m"] * 1000,
        lost,
        title,
    )
    plots.plot_accuracy_curves(
        out_dir / "plots" / "accuracy_curves.png", pf["add_m"], pf["adds_m"], cfg.auc_max_m, title
    )
    plots.plot_trajectory(out_dir / "plots" / "trajectory.png", pf["timestamp_s"], pf["T_est"], pf["T_gt"], lost, title)
    write_json(out_dir / "summary.json", summary)
    return summary


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; returns the exit code (0 ok, 2 bad input)."""
    ap = argparse.ArgumentParser(prog="python -m tracking.evaluate", description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", type=Path, required=True, help="BOP scene folder")
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--poses", type=Path, help="BOP results CSV or pose log to score")
    src.add_argument("--model", type=Path, help="tracker model folder (models/<object>) to run and score")
    ap.add_argument("--out", type=Path, required=True, help="output folder")
    ap.add_argument("--obj-id", type=int, help="object id to score (default: the scene's only object)")
    ap.add_argument("--scene-id", type=int, help="scene id of the BOP results rows to use")
    ap.add_argument("--fps", type=float, help="frame rate for timestamps (default 60)")
    ap.add_argument("--config", type=Path, help="TOML file with EvalConfig keys")
    args = ap.parse_args(argv)
    try:
        cfg = load_config(args.config) if args.config else EvalConfig()
        for key in ("obj_id", "scene_id", "fps"):
            if getattr(args, key) is not None:
                setattr(cfg, key, getattr(args, key))
        summary = evaluate(args.scene, args.out, cfg, poses=args.poses, model_dir=args.model)
    except BopFormatError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(summary_table(summary["metrics"]))
    print(f"wrote {args.out}/per_frame.csv, summary.json, plots/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
