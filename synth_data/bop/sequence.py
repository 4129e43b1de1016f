"""BOP datasets of tracking sequences: an object held and gaited by a Model Q-like hand before a fixed D415.

    python synth_data/render.py --mesh cube --sequence --frames 600 --out DIR [--seed N --workers W]

The motion is synth_data.scene.motion's, the scene and each frame synth_data.scene.hand_scene's. ``DIR`` becomes a
BOP dataset (synth_data.bop.dataset; thodan/bop_toolkit docs/bop_datasets_format.md) holding the sequence as scene
``test/000001``::

    DIR/camera.json, models/{obj_000001.ply, models_info.json}, models_eval/..., test_targets_bop19.json
    DIR/test/000001/rgb/NNNNNN.png, depth/NNNNNN.png     (uint16, depth_scale mm per unit; 1 mm as the D415's z16)
    DIR/test/000001/mask/NNNNNN_000000.png, mask_visib/NNNNNN_000000.png
    DIR/test/000001/scene_camera.json (world = camera: cam_R_w2c = I), scene_gt.json, scene_gt_info.json,
                    scene_gt_coco.json, sequence_meta.json

``scene_gt_info.json`` and the masks follow BOP's visibility rule (synth_data.bop.visibility: the object rendered
alone against the stored depth image, 15 mm tolerance, pixels without depth visible). The model PLY is in mm with
vertex normals. ``sequence_meta.json`` (qgait's own, which BOP readers ignore) holds the settings, seed, mesh
sha256 and units, T_cam_hand, events, phases and timestamps at 60 Hz. Image ids are 0 .. n-1.

Frames already written are kept (resume: a frame is done when its images, its masks and its gt-info record in
``.progress/`` of the scene exist; the scene and dataset JSONs are written, and ``.progress/`` removed, once every
frame is there); a folder made with other settings is refused. Same seed, same bytes, whatever the number of workers.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import shutil
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from qgait.errors import InputError
from qgait.io import atomic_write_text
from synth_data.bop import coco
from synth_data.bop import scene as bop
from synth_data.bop.dataset import DatasetLayout, image_targets, write_models, write_targets
from synth_data.bop.visibility import gt_visibility
from synth_data.objects.mesh import ObjectModel
from synth_data.scene import motion
from synth_data.scene.hand_scene import Setup, make_setup, render_frame, render_object_alone
from synth_data.scene.motion import SequenceConfig

FORMAT = "qgait-sequence/2"
OBJ_ID = 1
"""The object's BOP id in every sequence (one object per scene)."""
SCENE_ID = 1
"""The sequence's BOP scene id: DIR/test/000001."""
SPLIT = "test"
"""The split the sequence's scene is in."""


def layout(out: str | Path, scene_id: int = SCENE_ID) -> DatasetLayout:
    """Where a sequence written to ``out`` keeps its files."""
    return DatasetLayout(Path(out), SPLIT, scene_id)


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


def model_arrays(model: ObjectModel) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The model's vertices (m), faces and uint8 vertex colours (or None), as synth_data.bop.dataset writes them."""
    colours = None
    if model.vertex_colours is not None:
        colours = np.clip(np.round(model.vertex_colours * 255), 0, 255).astype(np.uint8)
    return model.vertices, model.faces, colours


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
        "bop": {"split": SPLIT, "scene_id": SCENE_ID, "visibility": "bop19, delta 15 mm (synth_data.bop.visibility)"},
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


FRAME_FILES = ("rgb", "depth", "mask", "mask_visib")
"""The per-frame image folders of a sequence's scene."""


def _frame_paths(scene: Path, k: int) -> list[Path]:
    name, mask = bop.image_name(k), bop.mask_name(k, 0)
    return [scene / "rgb" / name, scene / "depth" / name, scene / "mask" / mask, scene / "mask_visib" / mask]


def _frame_done(scene: Path, k: int, infos: dict[int, dict]) -> bool:
    return k in infos and all(p.is_file() for p in _frame_paths(scene, k))


_WORKER: dict = {}


def _init_worker(model: ObjectModel, cfg: SequenceConfig, seed: int, out: str) -> None:
    """Per-process state of a pool's worker: the sequence setup (its render caches live in the process); Ctrl-C is
    left to the parent, which stops the pool."""
    from qgait.errors import worker_ignores_interrupt

    worker_ignores_interrupt()
    _WORKER["setup"] = make_setup(model, cfg, seed)
    _WORKER["out"] = Path(out)


def _write_frame(k: int) -> int:
    """Render and write frame k (rgb, depth, masks, then its gt info as the completion mark); returns k.

    The gt info and masks follow BOP's rule (synth_data.bop.visibility) against the depth image as stored.
    """
    setup, out = _WORKER["setup"], _WORKER["out"]
    cfg = setup.cfg
    f = render_frame(setup, k)
    alone, full, pad = render_object_alone(setup.model, f["T_cam_obj"], cfg.intrinsics, setup.light)
    stored = bop.depth_units(f["depth"], cfg.depth_scale_mm).astype(np.float64) * (cfg.depth_scale_mm * bop.MM)
    vis = gt_visibility(stored, alone.depth, cfg.intrinsics.K, full, pad)
    rgb_path, depth_path, mask_path, visib_path = _frame_paths(out, k)
    bop.write_rgb(rgb_path, f["rgb"])
    bop.write_depth(depth_path, f["depth"], cfg.depth_scale_mm)
    bop.write_mask(mask_path, vis.mask)
    bop.write_mask(visib_path, vis.mask_visib)
    info = vis.info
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


def _clean_temporaries(lay: DatasetLayout) -> None:
    """Remove temporary files an interrupted run left (qgait.io.atomic_write's hidden .NAME.*.tmp*)."""
    scene = lay.scene_dir
    folders = [lay.root, lay.models_dir, lay.models_eval_dir, scene, scene / ".progress"]
    for folder in folders + [scene / d for d in FRAME_FILES]:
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
    """Make (or complete) the BOP dataset of one sequence in ``out`` (see the module docstring); returns its
    sequence_meta.

    Frames already written are kept. InputError when ``out`` holds a sequence made with other settings, one in
    the flat layout of format 1 (scene files beside camera.json), or other files.
    """
    out = Path(out)
    cfg = cfg or SequenceConfig()
    lay = layout(out)
    scene = lay.scene_dir
    from qgait.validate import output_folder

    output_folder(out)
    check_config(cfg)
    if (out / "sequence_meta.json").is_file():
        raise InputError(f"{out}: holds a sequence in the old flat layout (sequence_meta.json beside camera.json); "
                         "delete the folder or choose another --out: sequences are now BOP datasets "
                         f"(DIR/{SPLIT}/{SCENE_ID:06d}/)")
    setup = make_setup(model, cfg, seed)
    meta = sequence_meta(setup)
    meta_path = scene / "sequence_meta.json"
    if meta_path.exists():
        try:
            old = json.loads(meta_path.read_text())
        except ValueError:
            raise InputError(f"{meta_path}: not valid JSON; delete the folder or choose another --out") from None
        if not _same_settings(old, meta):
            raise InputError(f"{out}: holds a sequence made with other settings (object, seed, frames or config "
                             "differ); use a new --out folder or delete this one")
    elif out.is_dir() and any(out.iterdir()):
        raise InputError(f"{out}: is not empty and has no {meta_path.relative_to(out)}; choose an empty or new "
                         "--out folder")
    scene.mkdir(parents=True, exist_ok=True)
    _clean_temporaries(lay)
    atomic_write_text(meta_path, json.dumps(meta, indent=1, sort_keys=True, default=bop_default) + "\n")
    write_models(lay, {OBJ_ID: model_arrays(model)}, {OBJ_ID: models_info(model)})
    cam = cfg.intrinsics
    bop.write_camera_json(lay.camera_json, cam.K, cam.width, cam.height, cfg.depth_scale_mm)
    n = cfg.n_frames
    infos = _load_infos(scene, n)
    todo = [k for k in range(n) if not _frame_done(scene, k, infos)]
    bar = tqdm(total=n, initial=n - len(todo), unit="frame", desc=f"sequence {model.name}", disable=not progress)
    if todo and (workers <= 1 or len(todo) < 8):
        _WORKER.update(setup=setup, out=scene)
        for k in todo:
            _write_frame(k)
            bar.update(1)
    elif todo:
        ctx = mp.get_context("spawn")
        with ctx.Pool(workers, initializer=_init_worker, initargs=(model, cfg, seed, str(scene))) as pool:
            for _ in pool.imap_unordered(_write_frame, todo, chunksize=4):
                bar.update(1)
    bar.close()
    infos = _load_infos(scene, n)
    missing = [k for k in range(n) if not _frame_done(scene, k, infos)]
    if missing:
        raise RuntimeError(f"{out}: frames {missing[:5]} were not written")
    write_scene_files(lay, setup, infos)
    shutil.rmtree(scene / ".progress", ignore_errors=True)
    return meta


def write_scene_files(lay: DatasetLayout, setup: Setup, infos: dict[int, dict]) -> None:
    """scene_camera.json, scene_gt.json, scene_gt_info.json and scene_gt_coco.json of all frames (ids 0 .. n-1),
    and the dataset's test_targets_bop19.json."""
    cfg, scene = setup.cfg, lay.scene_dir
    n = cfg.n_frames
    K = cfg.intrinsics.K
    gt = {k: [bop.GtPose(OBJ_ID, setup.T_cam_hand @ setup.T_hand_obj[k])] for k in range(n)}
    gt_info = {k: [bop.GtInfo(tuple(infos[k]["bbox_obj"]), tuple(infos[k]["bbox_visib"]),
                              int(infos[k]["px_count_all"]), int(infos[k]["px_count_valid"]),
                              int(infos[k]["px_count_visib"]), float(infos[k]["visib_fract"]))] for k in range(n)}
    bop.write_scene_camera(scene / "scene_camera.json",
                           {k: bop.CameraInfo(K, cfg.depth_scale_mm, np.eye(4)) for k in range(n)})
    bop.write_scene_gt(scene / "scene_gt.json", gt)
    bop.write_scene_gt_info(scene / "scene_gt_info.json", gt_info)
    targets = image_targets(lay.scene_id, gt, gt_info)
    target_ims = sorted({t["im_id"] for t in targets})
    images = [{"im_id": k, "file_name": f"rgb/{bop.image_name(k)}", "width": cfg.intrinsics.width,
               "height": cfg.intrinsics.height,
               "instances": [{"obj_id": OBJ_ID, "visib_fract": gt_info[k][0].visib_fract,
                              "mask": bop.read_mask(scene / "mask" / bop.mask_name(k, 0)),
                              "mask_visib": bop.read_mask(scene / "mask_visib" / bop.mask_name(k, 0))}]}
              for k in target_ims]
    coco.write_scene_gt_coco(scene / "scene_gt_coco.json", coco.scene_gt_coco(lay.name, SPLIT, [OBJ_ID], images))
    write_targets(lay.targets_json, targets)


def is_complete(out: str | Path) -> bool:
    """Whether ``out`` holds a finished sequence dataset (meta, dataset and scene files, every frame's images)."""
    lay = layout(out)
    scene = lay.scene_dir
    try:
        meta = json.loads((scene / "sequence_meta.json").read_text())
        n = int(meta["n_frames"])
    except (OSError, ValueError, KeyError, TypeError):
        return False
    files = [lay.camera_json, lay.targets_json, bop.model_path(lay.models_dir, OBJ_ID),
             lay.models_dir / "models_info.json", lay.models_eval_dir / "models_info.json"]
    files += [scene / f for f in ("scene_camera.json", "scene_gt.json", "scene_gt_info.json", "scene_gt_coco.json")]
    if (scene / ".progress").exists() or not all(p.is_file() for p in files):
        return False
    return all(p.is_file() for k in range(n) for p in _frame_paths(scene, k))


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
        print(f"wrote {cfg.n_frames} frames of {model.name} to {args.out} (a BOP dataset: scene "
              f"{layout(args.out).scene_dir}, obj_id {OBJ_ID})")
    return meta
