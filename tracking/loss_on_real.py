"""The loss detector on real RealSense depth: precision and recall of "off by more than 2 cm or 20 degrees".

    python -m tracking.loss_on_real --frames ../shared/real_rgbd/visp_cube --detector models/cube \\
        --out runs/loss_real

The frames have no ground truth: each frame's reference pose is the one global registration and ICP fit to its
depth (tracking.runtime.registration, the tracker's re-initialization). Around it, hypotheses are drawn as in the
synthetic calibration (tracking.calibrate_loss): correct ones (a few mm and degrees off), wrong ones (2-7 cm
and/or 20-60 degrees), and wrong ones refined by ICP on the depth near them (which slides them over the table
or pulls them back); each is labelled by its distance to the reference, to the nearest of the shape's
symmetric poses (a cube's 24). The detector (a model folder's ``loss_detector.json``) is run on every
hypothesis with the real object's own surface samples; the detector's recorded mesh need not be this object's
(it is reported). The depth-agreement rule the tracker had before (agreement < 0.2: off) is scored beside it.
Writes ``report.json`` under ``--out`` and prints one line per frame.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from qgait.errors import InputError, run_cli
from qgait.io import write_json
from synth_data.objects.mesh import load_model
from synth_data.sensor.intrinsics import Intrinsics
from tracking.calibrate_loss import CalibrationConfig, rates, rotate_about
from tracking.realfit import read_visp_camera, read_visp_depth
from tracking.runtime.confidence import (
    DETECTOR_NAME,
    detector_from_record,
    is_off_label,
    pose_error,
    pose_features,
    shape_symmetries,
)
from tracking.runtime.icp import ICPConfig, backproject, depth_agreement, facing_points, refine
from tracking.runtime.registration import RegistrationConfig, Workspace, register


def fit_reference(depth: np.ndarray, cam: Intrinsics, pts: np.ndarray, nrm: np.ndarray,
                  seed: int) -> tuple[np.ndarray, float]:
    """Registration (workspace: 10 cm about the nearest depth near the image centre) then ICP: (pose, agreement)."""
    h, w = depth.shape
    patch = depth[h // 2 - 40:h // 2 + 40, w // 2 - 40:w // 2 + 40]
    z = float(np.median(patch[patch > 0]))
    ws = Workspace((0.0, 0.0, z), (0.1, 0.1, 0.1))
    found = register(depth, cam, pts, nrm, ws, RegistrationConfig(), np.random.default_rng(seed))
    T = icp_near(found.T_cam_obj, depth, cam, pts, nrm)
    return T, depth_agreement(facing_points(pts, nrm, T)[0], depth, cam)


def icp_near(T: np.ndarray, depth: np.ndarray, cam: Intrinsics, pts: np.ndarray, nrm: np.ndarray,
             gate_m: float = 0.015) -> np.ndarray:
    """ICP of the depth points within ``gate_m`` of the model's camera-facing samples at T (the tracker's gate)."""
    model_pts, model_nrm = facing_points(pts, nrm, T)
    obs = backproject(depth, cam)
    lo, hi = model_pts.min(0) - 0.03, model_pts.max(0) + 0.03
    obs = obs[np.all((obs > lo) & (obs < hi), axis=1)]
    if len(obs) == 0:
        return T
    near = cKDTree(model_pts).query(obs)[0] < gate_m
    result = refine(obs[near], model_pts, model_nrm, T, ICPConfig(single_thread=True), np.random.default_rng(0))
    return result.T_cam_obj if result.converged else T


def feature_cost(pts: np.ndarray, nrm: np.ndarray, poses: list[np.ndarray], depth: np.ndarray, cam: Intrinsics,
                 det, repeats: int = 100) -> dict[str, float]:
    """Milliseconds per call of what the tracker adds per frame (facing points, features, the verifier) and of
    the depth agreement it already computes, on one frame at the given poses (the ratio is the load-proof
    figure)."""
    def per_call(fn) -> float:
        t0 = time.perf_counter()
        for _ in range(repeats):
            for T in poses:
                fn(T)
        return (time.perf_counter() - t0) / (repeats * len(poses)) * 1e3

    detector = per_call(lambda T: det.p_off(pose_features(facing_points(pts, nrm, T)[0], depth, cam, det.cfg)))
    agreement = per_call(lambda T: depth_agreement(facing_points(pts, nrm, T)[0], depth, cam))
    return {"detector": detector, "depth_agreement": agreement, "ratio": detector / agreement}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tracking.loss_on_real", description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", required=True, help="folder of the ViSP tutorial frames (depth_image_*.bin, "
                                                    "cube_depth.xml, cube.cao)")
    ap.add_argument("--detector", required=True, help="model folder holding loss_detector.json")
    ap.add_argument("--out", required=True)
    ap.add_argument("--per-kind", type=int, default=20, help="hypotheses of each kind per frame")
    args = ap.parse_args(argv)
    frames_dir, det_path = Path(args.frames), Path(args.detector) / DETECTOR_NAME
    if not det_path.is_file():
        raise InputError(f"{det_path}: no loss detector; calibrate one with python -m tracking.calibrate_loss")
    det = detector_from_record(json.loads(det_path.read_text()), str(det_path))
    if det.colour:
        raise InputError(f"{det_path}: this detector reads colour, but these frames' colour is not registered to "
                         "their depth; give a depth-only one (python -m tracking.calibrate_loss without --colour)")
    files = sorted(frames_dir.glob("depth_image_*.bin"))
    if not files:
        raise InputError(f"{frames_dir}: no depth_image_*.bin; give the visp_cube folder")
    model = load_model(str(frames_dir / "cube.cao"))
    pts, nrm = model.surface_samples(2500, seed=0)
    centre = model.bounding_sphere[0]
    syms = shape_symmetries(pts, centre)
    cfg = CalibrationConfig()
    feats, offs, kinds, agrees, refs = [], [], [], [], []
    for i, path in enumerate(files):
        depth = read_visp_depth(path)
        cam = read_visp_camera(frames_dir / "cube_depth.xml", depth.shape[1], depth.shape[0])
        T_ref, agreement = fit_reference(depth, cam, pts, nrm, i)
        refs.append({"frame": path.name, "T_cam_obj": T_ref.tolist(), "agreement": agreement})
        rng = np.random.default_rng([i, 5])
        hyps = []
        for _ in range(args.per_kind):
            tail = 2.5 if rng.random() < 0.2 else 1.0
            turn = np.radians(cfg.noise_deg) * tail * rng.standard_normal(3)
            hyps.append(("correct", rotate_about(T_ref, centre, turn, cfg.noise_m * tail * rng.standard_normal(3))))
        for kind in ("wrong", "wrong_icp"):
            for _ in range(args.per_kind):
                mode = rng.integers(0, 3)
                d = rng.standard_normal(3)
                shift = d / np.linalg.norm(d) * rng.uniform(*cfg.wrong_m) if mode != 1 else \
                    cfg.noise_m * rng.standard_normal(3)
                a = rng.standard_normal(3)
                turn = a / np.linalg.norm(a) * np.radians(rng.uniform(*cfg.wrong_deg)) if mode != 0 else \
                    np.radians(cfg.noise_deg) * rng.standard_normal(3)
                T = rotate_about(T_ref, centre, turn, shift)
                hyps.append((kind, icp_near(T, depth, cam, pts, nrm) if kind == "wrong_icp" else T))
        for kind, T in hyps:
            facing, _ = facing_points(pts, nrm, T)
            t_err, r_err = pose_error(T, T_ref, centre, False, syms)
            feats.append(pose_features(facing, depth, cam, det.cfg))
            offs.append(is_off_label(t_err, r_err, cfg.off_m, cfg.off_deg))
            kinds.append(kind)
            agrees.append(depth_agreement(facing, depth, cam))
        print(f"{path.name}: reference agreement {agreement:.2f}, {len(hyps)} hypotheses", flush=True)
    off, kinds_a = np.array(offs), np.array(kinds)
    cost = feature_cost(pts, nrm, [np.array(r["T_cam_obj"]) for r in refs], depth, cam, det)
    p = np.asarray(det.p_off(np.array(feats)))
    report = {
        "frames": str(frames_dir), "detector": str(det_path), "detector_object": det.record.get("object"),
        "object": "cube.cao", "detector_mesh_matches": det.record.get("mesh_sha256") == model.sha256,
        "threshold": det.threshold, "shape_symmetries": len(syms),
        "detector_rates": rates(p, off, det.threshold),
        "depth_agreement_below_0.2": rates(1.0 - np.array(agrees), off, 0.8 + 1e-12),
        "by_kind": {k: {"n": int((kinds_a == k).sum()), "off": int(off[kinds_a == k].sum()),
                        "flagged": float((p[kinds_a == k] >= det.threshold).mean())} for k in np.unique(kinds_a)},
        "cost_ms": cost,
        "references": refs,
        "command": "python -m tracking.loss_on_real " + " ".join(sys.argv[1:] if argv is None else argv),
    }
    out = Path(args.out)
    write_json(out / "report.json", report)
    for name in ("detector_rates", "depth_agreement_below_0.2"):
        r = report[name]
        print(f"{name}: precision {r['precision']:.3f}, recall {r['recall']:.3f} ({r['n_off']} off), "
              f"false alarms {r['false_alarm']:.3f} ({r['n_correct']} correct)")
    print(f"cost: detector {cost['detector']:.3f} ms per frame, depth agreement {cost['depth_agreement']:.3f} ms "
          f"(ratio {cost['ratio']:.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
