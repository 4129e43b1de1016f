"""Run the tracker on a camera and print the rate, latency and tracking state live.

    python -m tracking.run --camera sim --scene .cache/benchmark/cube --object cube
    python -m tracking.run --camera sim --scene .cache/benchmark/cube --model models/cube
    python -m tracking.run --camera playback rec.db3 --model models/cube --init registration
    python -m tracking.run --camera realsense --model models/cube --init pose.txt --record rec.db3

The first pose comes from the scene's ground truth (``--init gt``, sim only), a pose file (a 4x4 matrix
in metres, whitespace-separated, or our pose log: its first row), or global registration in the
depth image (``--init registration``); the tracker's filter starts with the initial uncertainty of that
source (tracking.runtime.kalman.KalmanConfig.init_std), and the pose log's first row is marked as the init pose
(its ``init_source``). Outputs in ``--out`` (default runs/track/<time>): the pose log,
``stream_summary.json`` (rate, latency, stages, states) and ``run_config.json``.

``--object NAME`` finds the model folder (tracking.runtime.resolve: models/NAME, a builtin, a mesh file);
``--model DIR`` overrides it. The live line is redrawn on a terminal; elsewhere (a log file, a pipe) one line is
printed every LOG_EVERY_FRAMES frames. The arguments are parsed before numpy, torch or the renderer load.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING

from qgait.errors import InputError, Interrupted, run_cli
from qgait.progress import on_terminal
from tracking.runtime.resolve import tracker_inputs

if TYPE_CHECKING:
    import numpy as np

    from tracking.runtime.tracker import Tracker

LOG_EVERY_FRAMES = 60
"""Frames between two status lines when the output is not a terminal (one second of a 60 Hz camera)."""


def build_parser() -> argparse.ArgumentParser:
    """The CLI's arguments."""
    p = argparse.ArgumentParser(prog="python -m tracking.run", description=__doc__.split("\n\n")[0])
    p.add_argument("--camera", nargs="+", required=True, metavar="KIND",
                   help="sim | realsense | playback FILE")
    p.add_argument("--scene", type=Path, help="BOP scene folder (--camera sim)")
    p.add_argument("--object", help="model name (models/NAME, e.g. bunny), builtin or mesh file; see "
                   "tracking.runtime.resolve")
    p.add_argument("--model", type=Path, help="model folder, e.g. models/cube (overrides --object)")
    p.add_argument("--mesh", help="mesh file, if not the one stored in the model folder")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default="cpu",
                   help="where the network runs (default cpu; auto: CUDA when torch sees one)")
    p.add_argument("--init", default=None, help="gt | registration | FILE (default: gt for sim, else registration)")
    p.add_argument("--serial", help="RealSense serial number (--camera realsense)")
    p.add_argument("--record", type=Path, help="also record the camera stream to this .db3 (realsense)")
    p.add_argument("--realtime", action="store_true", help="play scenes/recordings at their own rate")
    p.add_argument("--frames", type=int, help="stop after this many frames")
    p.add_argument("--no-icp", action="store_true", help="network only (ablation)")
    p.add_argument("--no-kalman", action="store_true", help="no Kalman filter (ablation)")
    p.add_argument("--no-photometric", action="store_true",
                   help="no colour alignment of a textured symmetric object's rotation (ablation)")
    p.add_argument("--out", type=Path, help="output folder (default runs/track/<time>)")
    p.add_argument("--viz", action="store_true",
                   help="3D view in rerun (needs rerun-sdk): OUT/track.rrd, live too when a display is available")
    p.add_argument("--quiet", action="store_true", help="no live line")
    return p


def parse_pose_text(text: str, where: str) -> np.ndarray:
    """A 4x4 pose T_cam_obj (metres) from 16 numbers separated by blanks or commas (a text matrix), checked by
    qgait.validate.rigid_pose; InputError naming ``where`` when it is anything else."""
    import numpy as np

    from qgait import validate

    try:
        values = [float(x) for x in text.replace(",", " ").split()]
    except ValueError:
        values = []
    if len(values) != 16:
        raise InputError(f"{where}: expected 16 numbers (a 4x4 T_cam_obj in metres) or a pose log")
    return validate.rigid_pose(np.array(values).reshape(4, 4), where)


def read_pose_file(path: Path) -> np.ndarray:
    """A 4x4 pose (metres) from a text matrix or the first row of a pose log (InputError when malformed, not
    rigid, or implausibly far: a translation in millimetres is caught here)."""
    import numpy as np

    from qgait import validate

    if not path.is_file():
        raise InputError(f"--init {path}: pose file not found")
    try:
        text = path.read_text().strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"--init {path}: cannot read the pose file ({type(exc).__name__}); give a text file of "
                         "16 numbers or a pose log") from None
    if text.startswith("frame,"):
        from tracking.offline.poselog import read_pose_log

        records = read_pose_log(path)
        if not records:
            raise InputError(f"--init {path}: the pose log has no rows; give a log with at least one pose")
        if not np.all(np.isfinite(records[0].T_cam_obj)):
            raise InputError(f"--init {path}: the log's first row (frame {records[0].frame}, {records[0].state}) "
                             "has no pose; give a pose file or --init registration")
        return validate.rigid_pose(records[0].T_cam_obj, f"--init {path} (first row)")
    return parse_pose_text(text, f"--init {path}")


def open_camera(args: argparse.Namespace):
    """The frame source the --camera flags describe, and the ground-truth first pose when there is one."""
    from tracking.cameras.realsense import PlaybackCamera, RealSenseCamera
    from tracking.cameras.scene import SceneCamera

    kind = args.camera[0]
    if kind == "sim":
        if args.scene is None:
            raise InputError("--camera sim needs --scene DIR (a BOP scene, e.g. made by "
                             "python -m tracking.benchmark make)")
        from synth_data.bop.scene import read_scene
        from tracking.offline.scoring import check_image_sizes

        scene = read_scene(args.scene)
        check_image_sizes(scene, scene.im_ids)  # every frame's images, from their headers, before anything is written
        first = scene.im_ids[0]
        gt = [g.T_cam_obj for g in scene.gt.get(first, [])]
        return SceneCamera(args.scene, realtime=args.realtime), (gt[0] if gt else None)
    if kind == "playback":
        if len(args.camera) != 2:
            raise InputError("--camera playback needs a recording: --camera playback FILE.db3")
        return PlaybackCamera(args.camera[1], realtime=args.realtime), None
    if kind == "realsense":
        return RealSenseCamera(serial=args.serial, record_to=args.record), None
    raise InputError(f"--camera {kind!r}: use sim, realsense or playback FILE")


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit code."""
    args = build_parser().parse_args(argv)
    if args.frames is not None and args.frames < 1:
        raise InputError(f"--frames {args.frames}: give at least 1 frame (or leave it out for all)")
    model_dir, mesh = tracker_inputs(args.object, args.model)
    import numpy as np

    from qgait import validate
    from qgait.io import write_json
    from tracking.runtime.stream import PoseStream
    from tracking.runtime.tracker import Tracker, TrackerConfig

    out = validate.output_folder(args.out or Path("runs/track") / time.strftime("%Y%m%d-%H%M%S"))
    cfg = TrackerConfig(use_icp=not args.no_icp, use_kalman=not args.no_kalman,
                        use_photometric=not args.no_photometric, device=args.device)
    if args.init not in (None, "gt", "registration"):
        read_pose_file(Path(args.init))  # a bad pose file is named before the model and the camera are loaded
    tracker = Tracker(model_dir, cfg=cfg, mesh=args.mesh or mesh)
    if args.camera[0] == "sim" and args.scene is not None:
        from tracking.runtime.model_card import check_scene_object

        check_scene_object(tracker.tm.card, model_dir, args.scene)
    source, gt_pose = open_camera(args)
    init = args.init or ("gt" if gt_pose is not None else "registration")
    if init == "gt":
        if gt_pose is None:
            raise InputError("--init gt needs a scene with ground truth (--camera sim)")
        first_pose = gt_pose
    elif init == "registration":
        first_pose = None
    else:
        first_pose = read_pose_file(Path(init))
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "run_config.json", {"argv": sys.argv[1:] if argv is None else argv, "init": init,
                                         "tracker": asdict(cfg), "model_card": tracker.tm.card})
    viz = _rerun_logger(tracker, out / "track.rrd") if args.viz else None
    last_print = [0.0]
    t0 = time.perf_counter()
    live = on_terminal(sys.stdout)

    def show(est) -> None:
        now = time.monotonic()
        if viz:
            viz(est)
        due = now - last_print[0] > 0.5 if live else stream.stats.frames % LOG_EVERY_FRAMES == 0
        if not args.quiet and due:
            last_print[0] = now
            lat = np.asarray(stream.stats.latencies[-120:]) * 1000
            rate = stream.stats.frames / max(time.perf_counter() - t0, 1e-9)
            print(f"{chr(13) if live else ''}frame {est.frame_index:6d}  {rate:6.1f} Hz  latency "
                  f"{np.median(lat) if lat.size else 0:5.1f} ms (p99 {np.percentile(lat, 99) if lat.size else 0:5.1f})"
                  f"  {est.state:9s} score {est.score:4.2f}", end="" if live else "\n", flush=True)

    failure: list[InputError] = []
    frames = _noting_input_errors(source.frames(), failure)
    if args.frames is not None:
        frames = _take(frames, args.frames)
    init_source = {"gt": "ground_truth", "registration": "registration"}.get(init, "pose_file")
    stream = PoseStream(frames, tracker, first_pose=first_pose, log_path=out / "poses.csv", on_estimate=show,
                        init_source=init_source)
    interrupted = False
    try:
        stats = stream.run()
    except KeyboardInterrupt:  # the stream's own finally closed the pose log; the summary says how far it got
        stats, interrupted = stream.stats, True
    finally:
        source.close()
    stats.wall_s = time.perf_counter() - t0
    summary = {**stats.summary(), "interrupted": interrupted}
    write_json(out / "stream_summary.json", summary)
    print(f"{chr(10) if live else ''}{summary['frames']} frames, {summary['rate_hz']:.1f} Hz, latency median "
          f"{summary['latency_ms_median'] or 0:.1f} ms p99 {summary['latency_ms_p99'] or 0:.1f} ms, states "
          f"{summary['states']}; wrote {out}")
    if interrupted:
        raise Interrupted(f"stopped after {summary['frames']} frames; the pose log and stream_summary.json of "
                          f"those frames are in {out}")
    if failure:
        raise InputError(f"{failure[0]} (the stream stopped after {summary['frames']} frames; their poses are in "
                         f"{out / 'poses.csv'})")
    if stats.error:
        print(f"error: the stream stopped: {stats.error}", file=sys.stderr)
        return 1
    return 0


def _noting_input_errors(frames, failure: list):
    """The frames of a source; an InputError it raises (a bad image, a truncated recording) is noted in
    ``failure`` before it ends the stream, so the CLI can report it as the user's input (exit code 2)."""
    try:
        yield from frames
    except InputError as exc:
        failure.append(exc)
        raise


def _take(frames, n: int):
    """The first n frames of an iterator."""
    for k, f in enumerate(frames):
        if k >= n:
            return
        yield f


def _rerun_logger(tracker: Tracker, recording: Path):
    """A callback logging each estimate to rerun: saved to ``recording`` (.rrd, open it with ``rerun FILE``),
    and shown live when a display is available; InputError when rerun-sdk is not installed."""
    try:
        import rerun as rr
    except ImportError:
        raise InputError("--viz needs rerun-sdk: pip install 'qgait[viz]'") from None
    import os

    rr.init("qgait-tracker", spawn=bool(os.environ.get("DISPLAY")))
    rr.save(str(recording))
    pts, _ = tracker.model.surface_samples(1500, seed=1)

    def log(est) -> None:
        T = est.T_cam_obj
        rr.set_time("t", duration=float(est.t))
        rr.log("camera/object", rr.Points3D(pts @ T[:3, :3].T + T[:3, 3]))
        rr.log("camera/object_origin", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        rr.log("state", rr.TextLog(f"{est.state} score {est.score:.2f}"))

    return log


if __name__ == "__main__":
    sys.exit(run_cli(main))


