"""BOP-format tracking sequences: an object held and gaited by a Model Q-like hand before a fixed D415.

    python synth_data/render.py --mesh cube --sequence --frames 600 --out DIR [--seed N --workers W]

The motion is synth_data.scene.motion's, the scene and each frame synth_data.scene.hand_scene's. Output, the BOP
layout (thodan/bop_toolkit docs/bop_datasets_format.md), written with synth_data.bop.scene:
``rgb/NNNNNN.png``, ``depth/NNNNNN.png`` (uint16, ``depth_scale`` mm per unit; 1 mm as the D415's z16
stream), ``scene_camera.json`` (world = camera: cam_R_w2c = I), ``scene_gt.json``, ``scene_gt_info.json``
(bbox_obj, bbox_visib, pixel counts, visib_fract from the renderer's masks), ``camera.json``,
``models/obj_000001.ply`` (mm) with ``models/models_info.json``, and ``sequence_meta.json`` (settings,
seed, mesh sha256 and units, T_cam_hand, events, phases, timestamps at 60 Hz). Image ids are 0 .. n-1.

Frames already written are kept (resume: a frame is done when its two PNGs and its gt-info record in
``.progress/`` exist; the scene JSONs are written, and ``.progress/`` removed, once every frame is there);
a folder made with other settings is refused. Same seed, same bytes, whatever the number of workers.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import shutil
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import trimesh
from tqdm import tqdm

from qgait.errors import InputError
from qgait.io import atomic_write_bytes, atomic_write_text
from synth_data.bop import scene as bop
from synth_data.objects.mesh import ObjectModel
from synth_data.scene import motion
from synth_data.scene.hand_scene import Setup, make_setup, render_frame
from synth_data.scene.motion import SequenceConfig

FORMAT = "qgait-sequence/1"
OBJ_ID = 1
"""The object's BOP id in every sequence (one object per scene)."""


# ---------------------------------------------------------------------------------------------- writing


def models_info(model: ObjectModel) -> bop.ModelInfo:
    """BOP model info (metres) of a model: diameter, bounding box and symmetries.

    The builtin sphere gets a continuous symmetry about its z axis through its centre (BOP's format cannot
    say "every axis"; one axis keeps MSSD affordable); other models none: a ``--symmetric`` mesh's axis is
    not known here (sequence_meta.json records the flag).
    """
    v = model.vertices
    cont = []
    if model.symmetric and model.source == "builtin:sphere":
        cont = [(np.array([0.0, 0.0, 1.0]), np.asarray(model.bounding_sphere[0], float))]
    return bop.ModelInfo(diameter=model.diameter, min_xyz=v.min(axis=0), size_xyz=v.max(axis=0) - v.min(axis=0),
                         symmetries_continuous=cont)


def ply_bytes(model: ObjectModel) -> bytes:
    """The model as a binary PLY in millimetres (with its vertex colours when it has them)."""
    colours = None
    if model.vertex_colours is not None:
        colours = np.clip(np.round(model.vertex_colours * 255), 0, 255).astype(np.uint8)
    mesh = trimesh.Trimesh(model.vertices / bop.MM, model.faces, vertex_colors=colours, process=False)
    return mesh.export(file_type="ply")


def sequence_meta(setup: Setup) -> dict:
    """The JSON-able description of a sequence (written to sequence_meta.json, compared on resume)."""
    m, cfg, tr = setup.model, setup.cfg, setup.track
    return {
        "format": FORMAT,
        "seed": setup.seed,
        "n_frames": cfg.n_frames,
        "fps_hz": cfg.fps_hz,
        "config": cfg.to_dict(),
        "object": {"obj_id": OBJ_ID, "name": m.name, "source": m.source, "sha256": m.sha256, "units": m.units,
                   "scale_m_per_unit": m.scale, "symmetric": m.symmetric, "diameter_m": m.diameter,
                   "bounding_sphere_m": {"centre": setup.track.centre_obj.tolist(), "radius": setup.radius},
                   "ply": f"models/obj_{OBJ_ID:06d}.ply (mm)"},
        "frames": {"world": "camera (cam_R_w2c = I, cam_t_w2c = 0)", "T_cam_hand_m": setup.T_cam_hand.tolist(),
                   "hand": "DESIGN.md hand frame: origin palm centre, z out of the palm, x coupled pair, "
                           "y individually actuated pair"},
        "depth_scale_mm": cfg.depth_scale_mm,
        "hand": {"contact_elevation_deg": np.round(np.degrees(np.arcsin(setup.rest[:, :, 2])), 3).tolist(),
                 "contact_azimuth_deg": np.degrees(np.arctan2(setup.rest[0, :, 1], setup.rest[0, :, 0])).tolist(),
                 "fingers": list(motion.FINGERS), "base_radius_m": setup.base_radius,
                 "palm_half_size_m": setup.palm_half, "object_height_m": tr.height_m},
        "light": {"direction": list(setup.light.direction), "diffuse": setup.light.diffuse,
                  "ambient": setup.light.ambient},
        "sensor_drift": {"white_balance": setup.white_balance.tolist(), "blur_px": setup.blur_px,
                         "gamma": setup.gamma, "gain0": setup.gain0, "gain_period_s": setup.gain_period_s,
                         "gain_phase_rad": setup.gain_phase, "background_texture_seed": setup.wall_texture_seed},
        "events": tr.events,
        "phase": tr.phase,
        "timestamps_s": tr.timestamps_s.tolist(),
    }


def _same_settings(old: dict, new: dict) -> bool:
    """Whether two sequence_meta dicts describe the same sequence (the mesh's path may differ)."""
    strip = [json.loads(json.dumps(d, default=bop_default)) for d in (old, new)]
    for d in strip:
        d.get("object", {}).pop("source", None)
    return strip[0] == strip[1]


def bop_default(value: object) -> object:
    """JSON form of numpy values and paths."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return str(value)


def _progress_path(out: Path, k: int) -> Path:
    return out / ".progress" / f"{k:06d}.json"


def _frame_done(out: Path, k: int, infos: dict[int, dict]) -> bool:
    name = bop.image_name(k)
    return (out / "rgb" / name).is_file() and (out / "depth" / name).is_file() and k in infos


_WORKER: dict = {}


def _init_worker(model: ObjectModel, cfg: SequenceConfig, seed: int, out: str) -> None:
    """Per-process state: the sequence setup (its render caches live in the process)."""
    _WORKER["setup"] = make_setup(model, cfg, seed)
    _WORKER["out"] = Path(out)


def _write_frame(k: int) -> int:
    """Render and write frame k (rgb, depth, then its gt info as the completion mark); returns k."""
    setup, out = _WORKER["setup"], _WORKER["out"]
    f = render_frame(setup, k)
    name = bop.image_name(k)
    bop.write_rgb(out / "rgb" / name, f["rgb"])
    bop.write_depth(out / "depth" / name, f["depth"], setup.cfg.depth_scale_mm)
    info = f["info"]
    record = {"bbox_obj": list(info.bbox_obj), "bbox_visib": list(info.bbox_visib), "px_count_all": info.px_count_all,
              "px_count_valid": info.px_count_valid, "px_count_visib": info.px_count_visib,
              "visib_fract": info.visib_fract}
    atomic_write_text(_progress_path(out, k), json.dumps(record, sort_keys=True))
    return k


def _load_infos(out: Path, n: int) -> dict[int, dict]:
    """Gt info of the frames already made: from a finished scene_gt_info.json and the .progress records."""
    infos: dict[int, dict] = {}
    path = out / "scene_gt_info.json"
    if path.is_file():
        try:
            for k, items in bop.read_scene_gt_info(path).items():
                if k < n and items:
                    infos[k] = vars(items[0]) | {"bbox_obj": list(items[0].bbox_obj),
                                                 "bbox_visib": list(items[0].bbox_visib)}
        except bop.BopFormatError:
            infos = {}
    for p in (out / ".progress").glob("*.json") if (out / ".progress").is_dir() else []:
        try:
            infos[int(p.stem)] = json.loads(p.read_text())
        except (ValueError, OSError):
            p.unlink(missing_ok=True)
    return infos


def _clean_temporaries(out: Path) -> None:
    """Remove temporary files an interrupted run left (qgait.io.atomic_write's hidden .NAME.*.tmp*)."""
    for folder in (out, out / "rgb", out / "depth", out / "models", out / ".progress"):
        if folder.is_dir():
            for p in folder.glob(".*.tmp*"):
                p.unlink(missing_ok=True)


def check_config(cfg: SequenceConfig) -> None:
    """InputError naming the first setting a sequence cannot be made with."""
    if cfg.n_frames < 1:
        raise InputError(f"--frames {cfg.n_frames}: a sequence needs at least 1 frame")
    lo, hi = cfg.perturbation_frames
    checks = [("fps_hz", cfg.fps_hz > 0, "must be positive"),
              ("depth_scale_mm", cfg.depth_scale_mm > 0, "must be positive"),
              ("max_occlusion", 0 < cfg.max_occlusion < 1, "must be between 0 and 1"),
              ("camera_distance_m", cfg.camera_distance_m > cfg.sensor.min_depth_m,
               "must exceed the sensor's minimum range"),
              ("regrasp_frames", cfg.regrasp_frames >= 1, "must be at least 1"),
              ("perturbation_frames", 1 <= lo <= hi, "must be 1 <= lo <= hi")]
    for name, ok, what in checks:
        if not ok:
            raise InputError(f"[sequence] {name} = {getattr(cfg, name)!r} {what}")


def generate_sequence(model: ObjectModel, out: str | Path, cfg: SequenceConfig | None = None, seed: int = 0,
                      workers: int = 1, progress: bool = True) -> dict:
    """Make (or complete) the BOP scene of one sequence in ``out``; returns its sequence_meta.

    Frames already written are kept. InputError when ``out`` holds a sequence made with other settings.
    """
    out = Path(out)
    cfg = cfg or SequenceConfig()
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder; choose another --out")
    check_config(cfg)
    setup = make_setup(model, cfg, seed)
    meta = sequence_meta(setup)
    meta_path = out / "sequence_meta.json"
    if meta_path.exists():
        try:
            old = json.loads(meta_path.read_text())
        except ValueError:
            raise InputError(f"{meta_path}: not valid JSON; delete the folder or choose another --out") from None
        if not _same_settings(old, meta):
            raise InputError(f"{out}: holds a sequence made with other settings (object, seed, frames or config "
                             "differ); use a new --out folder or delete this one")
    elif out.is_dir() and any(out.iterdir()):
        raise InputError(f"{out}: is not empty and has no sequence_meta.json; choose an empty or new --out folder")
    out.mkdir(parents=True, exist_ok=True)
    _clean_temporaries(out)
    atomic_write_text(meta_path, json.dumps(meta, indent=1, sort_keys=True, default=bop_default) + "\n")
    ply = ply_bytes(model)
    ply_path = bop.model_path(out / "models", OBJ_ID)
    if not ply_path.is_file() or ply_path.read_bytes() != ply:
        atomic_write_bytes(ply_path, ply)
    bop.write_models_info(out / "models" / "models_info.json", {OBJ_ID: models_info(model)})
    cam = cfg.intrinsics
    bop.write_camera_json(out / "camera.json", cam.K, cam.width, cam.height, cfg.depth_scale_mm)
    n = cfg.n_frames
    infos = _load_infos(out, n)
    todo = [k for k in range(n) if not _frame_done(out, k, infos)]
    bar = tqdm(total=n, initial=n - len(todo), unit="frame", desc=f"sequence {model.name}", disable=not progress)
    if todo and (workers <= 1 or len(todo) < 8):
        _WORKER.update(setup=setup, out=out)
        for k in todo:
            _write_frame(k)
            bar.update(1)
    elif todo:
        ctx = mp.get_context("spawn")
        with ctx.Pool(workers, initializer=_init_worker, initargs=(model, cfg, seed, str(out))) as pool:
            for _ in pool.imap_unordered(_write_frame, todo, chunksize=4):
                bar.update(1)
    bar.close()
    infos = _load_infos(out, n)
    missing = [k for k in range(n) if not _frame_done(out, k, infos)]
    if missing:
        raise RuntimeError(f"{out}: frames {missing[:5]} were not written")
    write_scene_files(out, setup, infos)
    shutil.rmtree(out / ".progress", ignore_errors=True)
    return meta


def write_scene_files(out: Path, setup: Setup, infos: dict[int, dict]) -> None:
    """scene_camera.json, scene_gt.json and scene_gt_info.json of all frames (ids 0 .. n-1)."""
    cfg = setup.cfg
    n = cfg.n_frames
    K = cfg.intrinsics.K
    bop.write_scene_camera(out / "scene_camera.json",
                           {k: bop.CameraInfo(K, cfg.depth_scale_mm, np.eye(4)) for k in range(n)})
    bop.write_scene_gt(out / "scene_gt.json",
                       {k: [bop.GtPose(OBJ_ID, setup.T_cam_hand @ setup.T_hand_obj[k])] for k in range(n)})
    bop.write_scene_gt_info(out / "scene_gt_info.json", {
        k: [bop.GtInfo(tuple(infos[k]["bbox_obj"]), tuple(infos[k]["bbox_visib"]), int(infos[k]["px_count_all"]),
                       int(infos[k]["px_count_valid"]), int(infos[k]["px_count_visib"]),
                       float(infos[k]["visib_fract"]))] for k in range(n)})


def is_complete(out: str | Path) -> bool:
    """Whether ``out`` holds a finished sequence (meta, scene files, every frame's images)."""
    out = Path(out)
    try:
        meta = json.loads((out / "sequence_meta.json").read_text())
        n = int(meta["n_frames"])
    except (OSError, ValueError, KeyError, TypeError):
        return False
    if (out / ".progress").exists() or not all((out / f).is_file() for f in (
            "scene_camera.json", "scene_gt.json", "scene_gt_info.json", "models/models_info.json")):
        return False
    return all((out / d / bop.image_name(k)).is_file() for d in ("rgb", "depth") for k in range(n))


def sequence_config(args: argparse.Namespace) -> SequenceConfig:
    """SequenceConfig from defaults, then the --config file's [sequence] table, then --frames."""
    cfg = SequenceConfig()
    if getattr(args, "config", None):
        from qgait.config import load_overrides

        cfg = replace(cfg, **load_overrides(args.config, "sequence", {f.name for f in fields(SequenceConfig)}))
    if getattr(args, "frames", None) is not None:
        cfg = replace(cfg, n_frames=int(args.frames))
    return cfg


def sequence_from_args(model: ObjectModel, args: argparse.Namespace) -> dict:
    """Write the sequence the render CLI's flags describe (--out, --frames, --seed, --workers, --config,
    --quiet); returns its sequence_meta."""
    cfg = sequence_config(args)
    meta = generate_sequence(model, args.out, cfg, seed=args.seed, workers=args.workers, progress=not args.quiet)
    if not args.quiet:
        print(f"wrote {cfg.n_frames} frames of {model.name} to {args.out} (BOP scene, obj_id {OBJ_ID})")
    return meta
