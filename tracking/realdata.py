"""The tracker on real data, scored as on the benchmark: one command for the README's real-data table.

    python -m tracking.realdata --out runs/realdata [--model models/visp_cube] [--compare models/cube] [--trials 20]

Real frames (../shared/real_rgbd/visp_cube: ten RealSense frames of a 4.2 cm cube, no ground truth): the pose is
fitted per frame by global registration and ICP on the real depth (tracking.realfit; the median depth residual is
reported), each frame's fit taken as the symmetric variant nearest frame 0's; the scene being static, ICP started
from frame 0's fit is the other candidate of each later frame, and the fit with the lower residual is kept (the
summary says on how many frames registration's own fit was kept). Then, for the network alone (no ICP,
no Kalman filter) and the full tracker: a track started at frame 0's fitted pose through the ten frames (errors
against each frame's fit), and capture-range trials: ``--trials`` seeded starts per level, frame 0's fit moved by
exactly that translation and rotation (about the object's centre, random directions), tracked through the ten
frames; a trial succeeds when its last pose lies within 10 mm / 10 deg of the last frame's fit. Errors are taken up
to the cube's 24 symmetries (tracking.realfit.symmetric_error).

Renders: each model tracks its own object rendered at several focal lengths (640 x 480, on a textured plane, the
D415 sensor model's noise applied at the full image), moving 1 mm and 1 deg a frame, network alone from the
ground truth; the drift is the largest error over 15 frames. ../shared/bop_samples (LM-O) holds RGB only: an RGB-D
tracker cannot run there, and the table says so. Outputs in OUT: summary.json and table.md (also printed).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

LEVELS = ((0.02, 15.0), (0.03, 25.0), (0.04, 35.0), (0.05, 45.0))
"""Capture-range levels: (translation metres, rotation degrees) of the start's offset from the fitted pose."""
SUCCESS = (0.010, 10.0)
"""A capture trial succeeds when it ends within this translation (metres) and rotation (degrees) of the fit."""
RENDER_FX = (380.0, 615.0, 1066.0, 1400.0)
RENDER_FRAMES = 15
RENDER_DISTANCE_M = 0.5
RENDER_SEEDS = 3
BOP_SAMPLES = Path(__file__).resolve().parents[1].parent / "shared" / "bop_samples"


def offset_about_centre(T, centre, d_t, d_rot):
    """T moved by a camera-frame translation d_t (m) and rotation vector d_rot (rad) about the object's centre."""
    import numpy as np

    from synth_data.vec3 import rotvec_matrix

    R = rotvec_matrix(d_rot)
    c = T[:3, :3] @ centre + T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R @ T[:3, :3]
    out[:3, 3] = c + d_t - out[:3, :3] @ centre
    return out


def tracker_configs() -> dict:
    """The two rows: the network alone (no ICP, filter, colour alignment or loss detector) and the full tracker."""
    from tracking.runtime.tracker import TrackerConfig

    return {"network only": TrackerConfig(use_network=True, use_icp=False, use_kalman=False, use_photometric=False,
                                          use_loss_detector=False),
            "full tracker": TrackerConfig()}


def track_errors(tracker, frames, T_start, references, centre, syms) -> list[tuple[float, float]]:
    """(mm, deg) errors of a track started at T_start on frames[0], one per later frame, against references."""
    from tracking.realfit import symmetric_error

    tracker.init(frames[0], T_start)
    out = []
    for frame, T_ref in zip(frames[1:], references[1:], strict=True):
        est = tracker.update(frame)
        t, r = symmetric_error(est.T_cam_obj, T_ref, centre, syms)
        out.append((t * 1000.0, r))
    return out


def fit_sample(model, sample) -> dict:
    """Per-frame fitted poses (nearest frame 0's among the symmetric variants), residuals and their spread."""
    import numpy as np

    from tracking.realfit import closest_symmetric, depth_residual, fit_pose, symmetric_error, symmetries

    syms = symmetries(model)
    poses, residuals, registered = [], [], 0
    for frame in sample.frames:
        T = fit_pose(model, frame, seed=0)
        res = depth_residual(model, T, frame)
        if poses:  # the scene is static: ICP from frame 0's fit is the other candidate; the better fit is kept
            T = closest_symmetric(T, poses[0], syms)
            T_icp = fit_pose(model, frame, T_start=poses[0])
            res_icp = depth_residual(model, T_icp, frame)
            if not res <= res_icp:  # (a failed registration's residual is NaN)
                T, res = T_icp, res_icp
            else:
                registered += 1
        else:
            registered += 1
        poses.append(T)
        residuals.append(res)
    centre = model.bounding_sphere[0]
    spread = [symmetric_error(T, poses[0], centre, syms) for T in poses[1:]]
    return {"poses": poses, "residual_mm": [r * 1000 for r in residuals], "registered_frames": registered,
            "spread_mm": max(s[0] for s in spread) * 1000, "spread_deg": max(s[1] for s in spread),
            "median_residual_mm": float(np.nanmedian(residuals) * 1000)}


def real_rows(model_dir: Path, sample, fit: dict, trials: int, seed: int, progress) -> dict:
    """Track and capture-range figures of one model on a real sample, for each tracker configuration."""
    import numpy as np

    from synth_data.training.pairs import sample_perturbation
    from tracking.realfit import symmetric_error, symmetries
    from tracking.runtime.tracker import Tracker

    rows = {}
    for name, cfg in tracker_configs().items():
        tracker = Tracker(model_dir, sample.intrinsics, cfg)
        model = tracker.model
        centre, syms = model.bounding_sphere[0], symmetries(model)
        errs = track_errors(tracker, sample.frames, fit["poses"][0], fit["poses"], centre, syms)
        row = {"track_max_mm": max(e[0] for e in errs), "track_max_deg": max(e[1] for e in errs),
               "track_last_mm": errs[-1][0], "track_last_deg": errs[-1][1], "capture": {}}
        for level, (dt, dr) in enumerate(LEVELS):
            ok = 0
            for trial in range(trials):
                rng = np.random.default_rng([seed, level, trial])
                u_t, u_r = (v / np.linalg.norm(v) for v in sample_perturbation(rng, 1.0, 1.0))
                T0 = offset_about_centre(fit["poses"][0], centre, dt * u_t, np.radians(dr) * u_r)
                tracker.init(sample.frames[0], T0)
                for frame in sample.frames[1:]:
                    est = tracker.update(frame)
                t, r = symmetric_error(est.T_cam_obj, fit["poses"][-1], centre, syms)
                ok += (t <= SUCCESS[0]) and (r <= SUCCESS[1])
            key = f"{dt * 100:.0f} cm / {dr:.0f} deg"
            row["capture"][key] = 100.0 * ok / trials
            progress(f"  {model_dir.name} {name}: capture {key}: {row['capture'][key]:.0f} %")
        progress(f"  {model_dir.name} {name}: track worst {row['track_max_mm']:.1f} mm / "
                 f"{row['track_max_deg']:.1f} deg")
        rows[name] = row
    return rows


def render_sequence(model, fx: float, seed: int):
    """Frames (list of Frame) and ground-truth poses of ``model`` moving 1 mm and 1 deg a frame 0.5 m from a
    640 x 480 camera of focal ``fx``, on a textured plane, D415 noise applied to the full image."""
    import numpy as np

    from synth_data.renderer.raycast import Light, render
    from synth_data.scene import clutter
    from synth_data.sensor.d415 import D415Model, noisy_depth, noisy_rgb
    from synth_data.sensor.intrinsics import Intrinsics
    from synth_data.vec3 import random_rotation
    from tracking.runtime.frame import Frame

    rng = np.random.default_rng([seed, int(fx)])
    cam = Intrinsics(fx, fx, 319.5, 239.5, 640, 480)
    centre = model.bounding_sphere[0]
    plane = clutter.textured_plane(clutter.random_texture(rng), name="bg", repeats=4.0)
    plane_pose = clutter.background_pose(RENDER_DISTANCE_M + model.diameter, rng)
    T = np.eye(4)
    T[:3, :3] = random_rotation(rng)
    T[:3, 3] = np.array([0.0, 0.0, RENDER_DISTANCE_M]) - T[:3, :3] @ centre
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    step_t = np.array([0.001, 0.0, 0.0])
    frames, poses = [], []
    for k in range(RENDER_FRAMES):
        res = render([model, plane], [T, plane_pose], cam, light=Light(), nthreads=1)
        sensor = D415Model()
        frames.append(Frame(k, k / 30.0, noisy_rgb(res.rgb, rng, sensor), noisy_depth(res.depth, res.normals, cam, rng,
                                                                                       sensor), cam))
        poses.append(T.copy())
        T = offset_about_centre(T, centre, step_t, np.radians(1.0) * axis)
    return frames, poses


def render_rows(model_dirs: list[Path], progress) -> dict:
    """Network-only drift (largest error over the frames, worst of the seeds) per model and focal length."""
    from tracking.realfit import symmetries
    from tracking.runtime.tracker import Tracker

    cfg = tracker_configs()["network only"]
    out = {}
    for model_dir in model_dirs:
        tracker = Tracker(model_dir, None, cfg)
        model = tracker.model
        centre, syms = model.bounding_sphere[0], symmetries(model)
        out[str(model_dir)] = {}
        for fx in RENDER_FX:
            worst = [0.0, 0.0]
            for seed in range(RENDER_SEEDS):
                frames, poses = render_sequence(model, fx, seed)
                tracker.intrinsics = frames[0].intrinsics
                errs = track_errors(tracker, frames, poses[0], poses, centre, syms)
                worst = [max(worst[0], max(e[0] for e in errs)), max(worst[1], max(e[1] for e in errs))]
            out[str(model_dir)][f"{fx:.0f}"] = {"drift_mm": worst[0], "drift_deg": worst[1],
                                                "crop_scheme": tracker.tm.crop_scheme}
            progress(f"  renders {model_dir.name} fx {fx:.0f}: {worst[0]:.1f} mm / {worst[1]:.1f} deg")
    return out


def bop_rows() -> dict:
    """What the BOP samples in ../shared hold and whether an RGB-D tracker can be scored on them."""
    rows = {}
    if BOP_SAMPLES.is_dir():
        for scene in sorted(p for p in BOP_SAMPLES.iterdir() if p.is_dir()):
            has_depth = (scene / "depth").is_dir()
            n = len(list((scene / "rgb").glob("*.png"))) if (scene / "rgb").is_dir() else 0
            rows[scene.name] = {"frames": n, "depth": has_depth,
                                "scored": has_depth,
                                "why": "" if has_depth else "RGB only: the tracker needs depth (ICP, its input)"}
    return rows


def table(summary: dict) -> str:
    """The README's real-data table (markdown)."""
    fit = summary["fit"]
    lines = [f"Real frames: ../shared/real_rgbd/visp_cube ({summary['frames']} frames; the issue asks 15, only 10 "
             f"exist). Reference: registration + ICP per frame, median depth residual {fit['median_residual_mm']:.2f}"
             f" mm, fits within {fit['spread_mm']:.2f} mm / {fit['spread_deg']:.2f} deg of frame 0's (a static scene; "
             f"registration's own fit kept on {fit['registered_frames']} of {summary['frames']} frames, ICP from "
             "frame 0's fit on the rest).",
             "",
             "| model | tracker | track from the fit, worst over 9 frames | " +
             " | ".join(f"capture {k}" for k in next(iter(summary["real"].values()))["network only"]["capture"]) + " |",
             "|---|---|---|" + "---|" * len(LEVELS)]
    for model, rows in summary["real"].items():
        for name, row in rows.items():
            caps = " | ".join(f"{v:.0f} %" for v in row["capture"].values())
            lines.append(f"| {Path(model).name} | {name} | {row['track_max_mm']:.1f} mm / {row['track_max_deg']:.1f} "
                         f"deg | {caps} |")
    lines += ["", f"Renders (640 x 480, {RENDER_DISTANCE_M} m, 1 mm + 1 deg a frame, D415 noise): network only "
              f"from the ground truth, worst error over {RENDER_FRAMES} frames of {RENDER_SEEDS} sequences:", "",
              "| model (crop scheme) | " + " | ".join(f"fx {fx:.0f}" for fx in RENDER_FX) + " |",
              "|---|" + "---|" * len(RENDER_FX)]
    for model, rows in summary["renders"].items():
        scheme = next(iter(rows.values()))["crop_scheme"]
        lines.append(f"| {Path(model).name} ({scheme}) | " +
                     " | ".join(f"{r['drift_mm']:.1f} mm / {r['drift_deg']:.1f} deg" for r in rows.values()) + " |")
    for name, row in summary["bop"].items():
        lines += ["", f"../shared/bop_samples/{name} ({row['frames']} frames): "
                  + ("scored" if row["scored"] else f"not scored, {row['why']}.")]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit code."""
    p = argparse.ArgumentParser(prog="python -m tracking.realdata", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("runs/realdata"))
    p.add_argument("--model", type=Path, default=Path("models/visp_cube"), help="model of the ViSP cube")
    p.add_argument("--compare", type=Path, nargs="*", default=[Path("models/cube")],
                   help="models also scored on renders of their own object (default models/cube)")
    p.add_argument("--trials", type=int, default=20, help="capture-range starts per level")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    from qgait import validate
    from qgait.errors import InputError
    from qgait.io import atomic_write_text, write_json
    from tracking.realfit import load_visp_cube
    from tracking.runtime.model_card import load_tracker_model

    if args.trials < 1:
        raise InputError(f"--trials {args.trials} must be at least 1")
    validate.output_folder(args.out)
    for folder in [args.model, *args.compare]:
        load_tracker_model(folder)  # a bad folder is said before the work starts

    def progress(line: str) -> None:
        print(line, flush=True)

    sample = load_visp_cube()
    model = load_tracker_model(args.model).model
    progress(f"fitting {len(sample.frames)} real frames of {sample.name}")
    fit = fit_sample(model, sample)
    progress(f"  median depth residual {fit['median_residual_mm']:.2f} mm")
    summary = {"command": "python -m tracking.realdata " + " ".join(sys.argv[1:] if argv is None else argv),
               "frames": len(sample.frames), "levels": LEVELS, "success": SUCCESS,
               "fit": {k: v for k, v in fit.items() if k != "poses"},
               "fitted_poses": [T.tolist() for T in fit["poses"]],
               "real": {str(args.model): real_rows(args.model, sample, fit, args.trials, args.seed, progress)},
               "renders": render_rows([args.model, *args.compare], progress), "bop": bop_rows()}
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "summary.json", summary)
    text = table(summary)
    atomic_write_text(args.out / "table.md", text)
    print(text)
    return 0


if __name__ == "__main__":
    from qgait.errors import run_cli

    sys.exit(run_cli(main))

