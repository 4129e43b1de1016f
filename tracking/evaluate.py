"""Offline pose-accuracy evaluation of one object on one BOP scene: the command line, and the tracker run.

    python -m tracking.evaluate --scene DIR (--poses FILE | --model models/<obj>) --out DIR [--obj-id N]
        [--points vertices|file|surface] [--points-file FILE --points-units m]

``--scene`` is a BOP scene folder, or a dataset (or split) folder holding one scene: a sequence written by
``synth_data/render.py --sequence``, ../shared/bop_samples/lmo_000002, or a downloaded dataset's
``DATASET/test/NNNNNN``. ``--poses`` scores given estimates: a BOP results CSV or our pose log
(tracking.offline.poselog), told apart by content. ``--model`` runs ``tracking.runtime.tracker.Tracker`` frame by
frame from the first ground-truth pose (``run_tracker_on_scene``), logs its poses to OUT/poses.csv and scores them.
The scoring (errors as bop_toolkit defines them, over the point set ``--points`` names) is
tracking.offline.scoring's. Outputs in OUT: ``per_frame.csv`` (errors per frame), ``summary.json`` (all metrics,
the configuration, the inputs' paths, the point set) and ``plots/{errors_over_time,accuracy_curves,trajectory}.png``;
a table is printed. A bad input gives one ``error:`` line and exit code 2. ``--object NAME`` runs the model folder
that name resolves to (tracking.runtime.resolve, e.g. ``--object duck``). The arguments are parsed before numpy,
scipy and matplotlib are imported.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

if TYPE_CHECKING:  # imported where used, so that --help and argument errors answer at once
    import numpy as np

    from synth_data.bop.scene import BopScene
    from tracking.offline.poselog import PoseRecord
    from tracking.offline.scoring import EvalConfig
    from tracking.runtime.frame import Frame

# ------------------------------------------------------------------------------------------ tracker run


class TrackerEstimate(Protocol):
    """What a tracker's update() returns per frame (tracking.runtime.tracker.PoseEstimate is one)."""

    T_cam_obj: np.ndarray  # 4x4 (m)
    state: str  # "tracking", "lost" or "recovered"


class PoseTracker(Protocol):
    """A frame-by-frame 6D pose tracker, started from a known pose; ``source`` says where that pose came from
    (tracking.runtime.kalman.INIT_SOURCES), here always the ground truth."""

    def init(self, frame: Frame, T_cam_obj: np.ndarray, source: str = "ground_truth") -> object: ...

    def update(self, frame: Frame) -> TrackerEstimate: ...


def scene_frames(scene: BopScene, im_ids: list[int], fps: float) -> Iterator[Frame]:
    """The scene's frames (RGB, depth if present) in im_ids order; EvalInputError for a missing image or a depth
    image of another size than its colour image."""
    import numpy as np

    from synth_data.bop import scene as bop
    from synth_data.sensor.intrinsics import Intrinsics
    from tracking.offline.scoring import EvalInputError
    from tracking.runtime.frame import Frame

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
        if depth.shape != (h, w):
            raise EvalInputError(f"{depth_path}: depth is {depth.shape[1]}x{depth.shape[0]} but the colour image "
                                 f"{rgb_path.parent.name}/{rgb_path.name} is {w}x{h}; depth must be aligned to colour")
        yield Frame(index=im_id, t=im_id / fps, rgb=rgb, depth=depth, intrinsics=Intrinsics.from_K(cam.K, w, h))


def run_tracker_on_scene(
    tracker: PoseTracker, scene: BopScene, obj_id: int, log_path: Path | str, fps: float = 60.0
) -> list[PoseRecord]:
    """Run tracker over the frames annotated with obj_id, started at the first ground-truth pose.

    The first frame is init()'s (source ground_truth) and is logged at the ground-truth pose with state
    "tracking" and init_source "ground_truth" (the pose log's init row, which scoring leaves out); each later
    frame's update() is logged. Returns the records and writes them to log_path (pose log).
    """
    import numpy as np

    from tracking.offline.poselog import PoseLogWriter, PoseRecord
    from tracking.offline.scoring import first_gt_pose, frames_of_object

    im_ids = frames_of_object(scene, obj_id)
    records = []
    with PoseLogWriter(log_path) as log:
        for k, frame in enumerate(scene_frames(scene, im_ids, fps)):
            init_source = ""
            if k == 0:
                T, state, score = first_gt_pose(scene, frame.index, obj_id), "tracking", 1.0
                init_source = "ground_truth"
                tracker.init(frame, T, source=init_source)
            else:
                est = tracker.update(frame)
                T, state = np.asarray(est.T_cam_obj, dtype=float), str(est.state)
                score = float(getattr(est, "score", 1.0))
            log.write(frame.index, frame.t, state, score, T, init_source)
            records.append(PoseRecord(frame.index, frame.t, state, score, T, init_source))
    return records


def make_tracker(model_dir: Path) -> PoseTracker:
    """tracking.runtime.tracker.Tracker.from_model_dir(model_dir), imported lazily; EvalInputError if unavailable."""
    from tracking.offline.scoring import EvalInputError

    if not model_dir.is_dir():
        raise EvalInputError(f"{model_dir}: model folder not found (expected models/<object>/)")
    try:
        from tracking.runtime.tracker import Tracker  # noqa: PLC0415 -- the tracker is optional here
    except ImportError as e:
        raise EvalInputError(
            f"tracking.runtime.tracker.Tracker is not available ({e}); score saved poses with --poses FILE instead"
        ) from None
    return Tracker.from_model_dir(model_dir)


# ------------------------------------------------------------------------------------------ the evaluation


def evaluate(
    scene_dir: Path, out_dir: Path, cfg: EvalConfig, poses: Path | None = None, model_dir: Path | None = None
) -> dict[str, Any]:
    """Score poses (file, or a tracker run from model_dir) on a scene; write outputs; return the summary."""
    from qgait import validate
    from qgait.io import atomic_write_text, write_json
    from synth_data.bop import scene as bop
    from tracking.offline import plots
    from tracking.offline.scoring import (
        EvalInputError,
        check_config,
        check_image_sizes,
        choose_obj_id,
        estimates_of,
        frames_of_object,
        load_estimates,
        load_object_points,
        per_frame_csv,
        score_estimates,
        summarize,
    )

    validate.output_folder(out_dir)
    check_config(cfg)
    scene = bop.read_scene(scene_dir)
    obj_id = choose_obj_id(scene, cfg.obj_id)
    model = load_object_points(scene, obj_id, cfg)
    if poses is not None:
        estimates, kind = load_estimates(poses, scene, obj_id, cfg.scene_id)
    else:
        if not model_dir.is_dir():
            raise EvalInputError(f"{model_dir}: model folder not found (expected models/<object>/)")
        check_image_sizes(scene, frames_of_object(scene, obj_id))
        tracker = make_tracker(model_dir)
        card = getattr(getattr(tracker, "tm", None), "card", None)
        if card is not None:
            from tracking.runtime.model_card import check_scene_object

            check_scene_object(card, model_dir, scene_dir)
        poses, kind = out_dir / "poses.csv", "poselog (tracker run)"
        records = run_tracker_on_scene(tracker, scene, obj_id, poses, cfg.fps)
        estimates = estimates_of(records)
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
            "scene": scene.path.resolve(),
            "poses": poses.resolve(),
            "poses_format": kind,
            "model_ply": model.path.resolve(),
            "model_dir": model_dir and model_dir.resolve(),
            "image_width_px": width,
            "symmetric": model.symmetric,
            "n_symmetries": len(model.syms),
            "diameter_mm": model.diameter * 1000,
            "add_points": model.points_name,
            "mssd_mspd_points": f"vertices of {model.path.parent.name}/{model.path.name} ({len(model.vertices)})",
        },
        "definitions": "bop_toolkit pose_error (add, adi, mssd, mspd, re, te) on the poses as stored; "
                       "read at bop_toolkit commit cea62d65, not a dependency",
        "units": "distances mm, angles deg, projections px, AUC percent, recalls and fractions 0..1",
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out_dir / "per_frame.csv", per_frame_csv(pf))
    lost = pf["state"] != "tracking"
    lost &= pf["state"] != "recovered"
    title = f"{scene.path.name} obj {obj_id}"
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
    ap.add_argument("--scene", type=Path, required=True,
                    help="BOP scene folder, or a dataset folder holding one scene (e.g. a --sequence output)")
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--poses", type=Path, help="BOP results CSV or pose log to score")
    src.add_argument("--model", type=Path, help="tracker model folder (models/<object>) to run and score")
    src.add_argument("--object", help="the model folder this name resolves to (models/NAME, e.g. duck), to run and "
                     "score")
    ap.add_argument("--out", type=Path, required=True, help="output folder")
    ap.add_argument("--obj-id", type=int, help="object id to score (default: the scene's only object)")
    ap.add_argument("--scene-id", type=int, help="scene id of the BOP results rows to use")
    ap.add_argument("--fps", type=float, help="frame rate for timestamps (default 60)")
    ap.add_argument("--points",  # checked with the rest of the configuration (scoring.check_config)
                    help="ADD/ADD-S points: vertices (BOP, default), file (YCB-Video points.xyz), surface samples")
    ap.add_argument("--points-file", help="x y z per line, for --points file")
    ap.add_argument("--points-units", choices=["m", "cm", "mm"], help="units of --points-file (default m)")
    ap.add_argument("--config", type=Path, help="TOML file with EvalConfig keys")
    args = ap.parse_args(argv)
    from qgait.errors import InputError, one_line
    from tracking.offline.scoring import EvalConfig, load_config, summary_table

    if args.object is not None:
        from tracking.runtime.resolve import tracker_inputs

        try:
            args.model = tracker_inputs(args.object, None)[0]
        except InputError as e:
            print(f"error: {one_line(e)}", file=sys.stderr)
            return 2
    try:
        cfg = load_config(args.config) if args.config else EvalConfig()
        for key in ("obj_id", "scene_id", "fps", "points", "points_file", "points_units"):
            if getattr(args, key) is not None:
                setattr(cfg, key, getattr(args, key))
        if args.points_file is not None and args.points is None:
            cfg.points = "file"
        summary = evaluate(args.scene, args.out, cfg, poses=args.poses, model_dir=args.model)
    except InputError as e:
        print(f"error: {one_line(e)}", file=sys.stderr)
        return 2
    print(summary_table(summary["metrics"]))
    print(f"wrote {args.out}/per_frame.csv, summary.json, plots/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
