"""Calibrate the tracker's loss detector (tracking.runtime.confidence) on synthetic failures of one model.

    python -m tracking.calibrate_loss --model models/cube --out runs/loss_cube [--install]

Frames are hand scenes (synth_data.scene.hand_scene: the object held by four fingers over the palm, table and
wall, through the D415 model), some with a neighbouring box beside the object and some with extra fingers over
it (heavy occlusion). Per frame, pose hypotheses are drawn and labelled by their true error (off = more than
2 cm at the object's centre or 20 degrees; rotation ignored for a symmetric object):

- correct: the truth with tracker-like noise (a few mm, a few degrees), as drawn and after the tracker's own
  measurement step (network + ICP) from there;
- wrong: 2-7 cm and/or 20-60 degrees off, as drawn and after the tracker's measurement step (which may slide it
  over the palm, a finger or the box, or pull it back: then it is labelled correct);
- neighbour locks: started on the neighbouring box and measured three times, so that ICP settles on its face.

With ``--support-seeds N`` each split also has scene seeds (N for train, a third of that for validation and test)
whose frames have the object resting on a large slab, flush with one of its sides that faces away from the
camera, with the hand's fingers lifted clear of it: an object standing free on a table, as in real captures,
whose depth goes on past the object's outline where it meets the table.

Seeds of the three splits differ (train, validation, test). A small verifier (tracking.runtime.confidence) is
fitted on train, its threshold chosen on validation for recall >= 95 % of wrong poses at <= 1 % false alarms on
correct ones, and both rates are reported on test. Features of each scene seed are cached under ``--out`` (a
rerun resumes). ``--install`` writes the detector beside the model's card (``loss_detector.json``), where the
tracker finds it.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from qgait.errors import InputError, run_cli
from qgait.io import atomic_write, write_json
from synth_data.renderer.raycast import render
from synth_data.scene import clutter
from synth_data.scene.hand_scene import make_setup, render_frame
from synth_data.scene.motion import SequenceConfig
from synth_data.sensor.d415 import noisy_depth
from tracking.runtime.confidence import (
    COLOUR_FEATURES,
    DETECTOR_NAME,
    FEATURES,
    FORMAT,
    ConfidenceConfig,
    colour_features,
    fit_verifier,
    is_off_label,
    mlp_forward,
    pose_error,
    pose_features,
    shape_symmetries,
)
from tracking.runtime.frame import Frame
from tracking.runtime.icp import facing_points
from tracking.runtime.tracker import Tracker, TrackerConfig

KINDS = ("correct", "correct_measured", "wrong", "wrong_measured", "neighbour_lock")


@dataclass(frozen=True)
class CalibrationConfig:
    """What the synthetic calibration draws (metres, degrees) and its targets."""

    train_seeds: tuple[int, int] = (1000, 1032)  # [first, end) scene seeds of each split
    val_seeds: tuple[int, int] = (2000, 2012)
    test_seeds: tuple[int, int] = (3000, 3012)
    frames_per_seed: int = 4
    neighbour_prob: float = 0.7
    occluder_prob: float = 0.35
    correct_per_frame: int = 4
    correct_measured_per_frame: int = 6
    wrong_per_frame: int = 4
    wrong_measured_per_frame: int = 6
    locks_per_frame: int = 4
    noise_m: float = 0.002  # per-axis sigma of a correct pose's offset
    noise_deg: float = 2.0  # per-axis sigma of its rotation
    wrong_m: tuple[float, float] = (0.02, 0.07)
    wrong_deg: tuple[float, float] = (20.0, 60.0)
    off_m: float = 0.02
    off_deg: float = 20.0
    target_recall: float = 0.95
    max_false_alarm: float = 0.01
    colour: bool = False  # also the COLOUR_FEATURES (a textured object, colour registered to depth)
    support_seeds: tuple[tuple[int, int], ...] = ((1500, 1500), (2500, 2500), (3500, 3500))  # [first, end) seeds
    # of train, validation and test whose frames have the object resting on a slab (_support); none by default
    hidden: int = 16  # units of the verifier's hidden layer
    l2: float = 1e-3


def rotate_about(T: np.ndarray, centre_obj: np.ndarray, rotvec: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """T turned by a camera-frame rotation vector (rad) about the object's centre, then shifted (m)."""
    R = Rotation.from_rotvec(rotvec).as_matrix()
    c = T[:3, :3] @ centre_obj + T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R @ T[:3, :3]
    out[:3, 3] = c + shift - out[:3, :3] @ centre_obj
    return out


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.standard_normal(3)
    return v / np.linalg.norm(v)


def _box(rng: np.random.Generator) -> tuple[object, np.ndarray]:
    """A plain box of 4-8 cm sides (model, extents)."""
    import trimesh

    extents = rng.uniform(0.04, 0.08, 3)
    return clutter._solid("neighbour_box", trimesh.creation.box(extents=extents), rng.uniform(0.1, 0.9, 3)), extents


def _support(T: np.ndarray, c: np.ndarray, model, rng: np.random.Generator) -> tuple[object, np.ndarray] | None:
    """A 30 x 30 x 1 cm slab flush (0-2 mm gap) with the side of the object (at pose T, centre c, camera frame)
    along one of its model axes that points away from the camera (a table under an object seen from above):
    (slab model, pose), or None when no axis does."""
    import trimesh

    ray = c / np.linalg.norm(c)
    axes = [sign * T[:3, i] for i in range(3) for sign in (1.0, -1.0)]
    away = [d for d in axes if 0.05 < d @ ray < 0.8]
    if not away:
        return None
    d = away[int(rng.integers(len(away)))]
    reach = float(np.max((model.vertices @ T[:3, :3].T + T[:3, 3] - c) @ d))  # the object's extent along d
    slab = clutter._solid("support_slab", trimesh.creation.box(extents=(0.3, 0.3, 0.01)), rng.uniform(0.1, 0.9, 3))
    x = np.cross(d, [0.0, 1.0, 0.0] if abs(d[1]) < 0.9 else [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    Ts = np.eye(4)
    Ts[:3, :3] = np.stack([x, np.cross(d, x), d], 1)
    Ts[:3, 3] = c + d * (reach + rng.uniform(0.0, 0.002) + 0.005)  # the slab's centre: half its 1 cm beyond
    return slab, Ts


def add_clutter(frame: dict, setup, rng: np.random.Generator, cfg: CalibrationConfig,
                support: bool = False) -> tuple[dict, dict]:
    """The frame with, by chance, a neighbouring box beside the object and extra fingers over it, and with
    ``support`` a slab under it (_support), z-buffered into the sensor's depth and colour (the new parts through
    the D415 model); returns it and what was added."""
    cam, model = setup.cfg.intrinsics, setup.model
    T = frame["T_cam_obj"]
    centre_obj, radius = model.bounding_sphere
    c = T[:3, :3] @ centre_obj + T[:3, 3]
    models, poses, added = [], [], {"neighbour": None, "occluders": 0, "support": None}
    if rng.random() < cfg.neighbour_prob:
        box, extents = _box(rng)
        ray = c / np.linalg.norm(c)
        side = _unit(rng)
        side -= ray * (side @ ray)
        side /= np.linalg.norm(side)
        Tb = np.eye(4)
        Tb[:3, :3] = Rotation.from_rotvec(np.radians(15) * _unit(rng)).as_matrix() @ T[:3, :3]
        Tb[:3, 3] = c + side * (radius + extents.max() / 2 + rng.uniform(0.0, 0.015)) + ray * rng.uniform(-0.01, 0.03)
        models.append(box)
        poses.append(Tb)
        added["neighbour"] = (Tb, extents)
    slab = _support(T, c, model, rng) if support else None
    if slab is not None:
        models.append(slab[0])
        poses.append(slab[1])
        added["support"] = slab[1]
    if rng.random() < cfg.occluder_prob:
        for _ in range(int(rng.integers(1, 4))):
            toward = -c / np.linalg.norm(c) + 0.6 * _unit(rng)
            models.append(clutter.finger_model())
            poses.append(clutter.place_finger(c, radius, rng, toward))
            added["occluders"] += 1
    if not models:
        return frame, added
    extra = render(models, poses, cam, light=setup.light, nthreads=1)
    extra_depth = noisy_depth(extra.depth, extra.normals, cam, rng, setup.cfg.sensor)
    clean = frame["clean_depth"]
    front = (extra.mask > 0) & ((extra.depth < clean) | ~np.isfinite(clean) | (clean <= 0))
    out = dict(frame)
    out["depth"] = np.where(front, extra_depth, frame["depth"]).astype(np.float32)
    out["rgb"] = np.where(front[..., None], extra.rgb, frame["rgb"])
    return out, added


def hypotheses(tracker: Tracker, frame: Frame, T_true: np.ndarray, added: dict, rng: np.random.Generator,
               cfg: CalibrationConfig) -> list[tuple[str, np.ndarray]]:
    """(kind, pose) hypotheses of one frame (see the module docstring)."""
    centre = tracker.centre
    out: list[tuple[str, np.ndarray]] = []

    def noisy() -> np.ndarray:
        tail = 2.5 if rng.random() < 0.2 else 1.0
        return rotate_about(T_true, centre, np.radians(cfg.noise_deg) * tail * rng.standard_normal(3),
                            cfg.noise_m * tail * rng.standard_normal(3))

    def wrong() -> np.ndarray:
        mode = rng.integers(0, 3)  # 0: shifted, 1: turned, 2: both
        shift = _unit(rng) * rng.uniform(*cfg.wrong_m) if mode != 1 else cfg.noise_m * rng.standard_normal(3)
        turn = _unit(rng) * np.radians(rng.uniform(*cfg.wrong_deg)) if mode != 0 else \
            np.radians(cfg.noise_deg) * rng.standard_normal(3)
        return rotate_about(T_true, centre, turn, shift)

    def measured(T: np.ndarray, times: int = 1) -> np.ndarray:
        tracker.typical_score = None
        for _ in range(times):
            T = tracker._measure(frame, T, {})[0]
        return T

    out += [("correct", noisy()) for _ in range(cfg.correct_per_frame)]
    out += [("correct_measured", measured(noisy())) for _ in range(cfg.correct_measured_per_frame)]
    out += [("wrong", wrong()) for _ in range(cfg.wrong_per_frame)]
    out += [("wrong_measured", measured(wrong())) for _ in range(cfg.wrong_measured_per_frame)]
    if added["neighbour"] is not None:
        Tb, extents = added["neighbour"]
        c_true = T_true[:3, :3] @ centre + T_true[:3, 3]
        for _ in range(cfg.locks_per_frame):
            start = rotate_about(T_true, centre, np.radians(10) * rng.standard_normal(3),
                                 Tb[:3, 3] - c_true + 0.01 * rng.standard_normal(3))
            out.append(("neighbour_lock", measured(start, 3)))
    return out


def seed_samples(tracker: Tracker, seed: int, cfg: CalibrationConfig, ccfg: ConfidenceConfig,
                 symmetric: bool, symmetries: np.ndarray, support: bool = False) -> dict[str, np.ndarray]:
    """Features, labels, errors and kinds of every hypothesis of one scene seed's frames (``support``: the
    object on a slab)."""
    model = tracker.model
    # on a slab the hand's fingers are lifted clear of the object (max_occlusion 0): an object standing free
    seq = SequenceConfig(n_frames=600, max_occlusion=0.0) if support else SequenceConfig(n_frames=600)
    setup = make_setup(model, seq, seed)
    rng = np.random.default_rng([seed, 77])
    tracker.intrinsics = seq.intrinsics
    feats, labels, t_errs, r_errs, kinds, frames = [], [], [], [], [], []
    for k in np.sort(rng.choice(seq.n_frames, cfg.frames_per_seed, replace=False)):
        raw = render_frame(setup, int(k))
        scene, added = add_clutter(raw, setup, rng, cfg, support)
        frame = Frame(int(k), k / seq.fps_hz, scene["rgb"], scene["depth"], seq.intrinsics)
        T_true = raw["T_cam_obj"]
        for kind, T in hypotheses(tracker, frame, T_true, added, rng, cfg):
            pts, _ = facing_points(tracker.points, tracker.normals, T)
            t_err, r_err = pose_error(T, T_true, tracker.centre, symmetric, symmetries)
            f = pose_features(pts, frame.depth, seq.intrinsics, ccfg)
            if cfg.colour:
                f = np.concatenate([f, colour_features(model, T, frame, seq.intrinsics, tracker.light, ccfg)])
            feats.append(f)
            labels.append(is_off_label(t_err, r_err, cfg.off_m, cfg.off_deg))
            t_errs.append(t_err)
            r_errs.append(r_err)
            kinds.append(KINDS.index(kind))
            frames.append(int(k))
    return {"features": np.array(feats), "off": np.array(labels), "t_err_m": np.array(t_errs),
            "r_err_deg": np.array(r_errs), "kind": np.array(kinds), "frame": np.array(frames)}


def split_samples(tracker: Tracker, seeds: tuple[int, int], cache: Path, cfg: CalibrationConfig,
                  ccfg: ConfidenceConfig, symmetric: bool, symmetries: np.ndarray,
                  name: str, support_seeds: tuple[int, int] = (0, 0)) -> dict[str, np.ndarray]:
    """All samples of a split's seeds and of its ``support_seeds`` (the object on a slab), each seed's read
    from ``cache`` when there (else computed and saved)."""
    parts = []
    todo = [(seed, False) for seed in range(*seeds)] + [(seed, True) for seed in range(*support_seeds)]
    for i, (seed, support) in enumerate(todo):
        path = cache / f"{name}_{'support_' if support else ''}{seed}.npz"
        t0 = time.perf_counter()
        if path.is_file():
            with np.load(path) as z:
                part = {k: z[k] for k in z.files}
            how = "cached"
        else:
            part = seed_samples(tracker, seed, cfg, ccfg, symmetric, symmetries, support)
            atomic_write(path, lambda p, part=part: np.savez(p, **part))  # the temporary's name ends in .npz
            how = f"{time.perf_counter() - t0:.1f} s"
        parts.append(part)
        print(f"{name}: seed {seed}{' (on a slab)' if support else ''} ({i + 1}/{len(todo)}): "
              f"{len(part['off'])} poses, {int(part['off'].sum())} off ({how})", flush=True)
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def rates(p: np.ndarray, off: np.ndarray, threshold: float) -> dict[str, float]:
    """Recall on off poses, false-alarm rate on correct ones, precision, and the counts."""
    flagged = p >= threshold
    n_off, n_ok = int(off.sum()), int((~off).sum())
    tp = int((flagged & off).sum())
    fp = int((flagged & ~off).sum())
    return {"recall": tp / n_off if n_off else float("nan"), "false_alarm": fp / n_ok if n_ok else float("nan"),
            "precision": tp / (tp + fp) if tp + fp else float("nan"), "n_off": n_off, "n_correct": n_ok}


def choose_threshold(p: np.ndarray, off: np.ndarray, cfg: CalibrationConfig) -> float:
    """The threshold on p(off): the lowest one keeping false alarms <= cfg.max_false_alarm (on these poses) and
    the highest keeping recall >= cfg.target_recall bound an interval; its middle (in log-odds) when the two
    meet, else the false-alarm bound (false alarms first: a tracker that drops good tracks is useless)."""
    ok, bad = np.sort(p[~off]), np.sort(p[off])
    n_fa = int(np.floor(cfg.max_false_alarm * len(ok)))  # correct poses allowed at or above the threshold
    lo = float(np.nextafter(ok[len(ok) - 1 - n_fa], 1.0)) if n_fa < len(ok) else 0.0
    n_miss = int(np.floor((1 - cfg.target_recall) * len(bad)))  # off poses allowed below it
    hi = float(bad[n_miss]) if len(bad) else 1.0
    if lo > hi:
        return lo

    def logit(x: float) -> float:
        x = min(max(x, 1e-12), 1 - 1e-12)
        return float(np.log(x / (1 - x)))
    mid = (logit(lo) + logit(hi)) / 2
    return float(1 / (1 + np.exp(-mid)))


def by_kind(p: np.ndarray, s: dict[str, np.ndarray], threshold: float) -> dict[str, dict]:
    """Flag rates per hypothesis kind and label."""
    out = {}
    for i, kind in enumerate(KINDS):
        sel = s["kind"] == i
        for label, name in ((True, "off"), (False, "correct")):
            m = sel & (s["off"] == label)
            if m.any():
                out[f"{kind}/{name}"] = {"n": int(m.sum()), "flagged": float((p[m] >= threshold).mean())}
    return out


def calibrate(model_dir: Path, out: Path, cfg: CalibrationConfig, ccfg: ConfidenceConfig) -> dict:
    """Generate, fit, choose, test; returns the detector record (also written to out/loss_detector.json)."""
    tracker = Tracker(model_dir, cfg=TrackerConfig(use_loss_detector=False))  # (an old one may not load)
    symmetric = bool(tracker.model.symmetric)
    symmetries = shape_symmetries(tracker.points, tracker.centre)
    out.mkdir(parents=True, exist_ok=True)
    splits = {name: split_samples(tracker, seeds, out, cfg, ccfg, symmetric, symmetries, name, support)
              for name, seeds, support in zip(("train", "val", "test"),
                                              (cfg.train_seeds, cfg.val_seeds, cfg.test_seeds), cfg.support_seeds,
                                              strict=True)}
    tr = splits["train"]
    n_off, n_ok = int(tr["off"].sum()), int((~tr["off"]).sum())
    if n_off == 0 or n_ok == 0:
        raise InputError(f"{model_dir}: the training split has {n_off} off and {n_ok} correct poses; "
                         "widen the seeds")
    weight = np.where(tr["off"], 0.5 / n_off, 0.5 / n_ok) * len(tr["off"])  # balanced classes
    mean, scale, params = fit_verifier(tr["features"], tr["off"].astype(float), cfg.hidden, cfg.l2,
                                       sample_weight=weight)

    def prob(s: dict) -> np.ndarray:
        return mlp_forward(params, (s["features"] - mean) / scale)

    threshold = choose_threshold(prob(splits["val"]), splits["val"]["off"], cfg)
    record = {
        "format": FORMAT, "object": tracker.tm.card.get("object"), "mesh_sha256": tracker.model.sha256,
        "features": list(FEATURES + (COLOUR_FEATURES if cfg.colour else ())),
        "mean": mean.tolist(), "scale": scale.tolist(), "w1": params[0].tolist(),
        "b1": params[1].tolist(), "w2": params[2].tolist(), "b2": params[3], "threshold": threshold,
        "config": asdict(ccfg),
        "label": {"off_translation_m": cfg.off_m, "off_rotation_deg": cfg.off_deg, "symmetric": symmetric,
                  "shape_symmetries": len(symmetries),
                  "rotation_of": "the nearest of the poses the shape cannot tell apart (shape_symmetries)",
                  "translation_of": "the object's centre (bounding sphere)"},
        "tracker_samples": tracker.cfg.samples,
        "calibration": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()},
        "train": rates(prob(tr), tr["off"], threshold),
        "validation": rates(prob(splits["val"]), splits["val"]["off"], threshold),
        "test": rates(prob(splits["test"]), splits["test"]["off"], threshold),
        "test_by_kind": by_kind(prob(splits["test"]), splits["test"], threshold),
        "command": "python -m tracking.calibrate_loss " + " ".join(sys.argv[1:]),
    }
    write_json(out / DETECTOR_NAME, record)
    return record


def track_sequence(model_dir: Path, seed: int, n_frames: int) -> dict[str, dict]:
    """Track a hand-scene sequence (seed, first n_frames, no extra clutter) from its true first pose, with and
    without the loss detector: frames declared lost, frames flagged off, frames off by the label's bound."""
    out = {}
    for use in (True, False):
        tracker = Tracker(model_dir, cfg=TrackerConfig(use_loss_detector=use))
        seq = SequenceConfig(n_frames=max(n_frames, 2))
        setup = make_setup(tracker.model, seq, seed)
        syms = shape_symmetries(tracker.points, tracker.centre)
        states, flagged, wrong = [], 0, 0
        for k in range(n_frames):
            raw = render_frame(setup, k)
            frame = Frame(k, k / seq.fps_hz, raw["rgb"], raw["depth"], seq.intrinsics)
            est = tracker.init(frame, raw["T_cam_obj"]) if k == 0 else tracker.update(frame)
            states.append(est.state)
            flagged += "off" in est.flags
            t_err, r_err = pose_error(est.T_cam_obj, raw["T_cam_obj"], tracker.centre, bool(tracker.model.symmetric),
                                      syms)
            wrong += is_off_label(t_err, r_err)
        out["with_detector" if use else "without"] = {
            "frames": n_frames, "lost": states.count("lost"), "recovered": states.count("recovered"),
            "flagged_off": flagged, "off_by_label": wrong}
        print(f"seed {seed}, {'with' if use else 'without'} the detector: {out['with_detector' if use else 'without']}",
              flush=True)
    return out


def calibration_seeds(model_dir: Path) -> list[range]:
    """The scene seeds of every split (support seeds included) the model's installed detector was calibrated on,
    as its record says; the defaults without one."""
    path = model_dir / DETECTOR_NAME
    cal = asdict(CalibrationConfig())
    if path.is_file():
        with contextlib.suppress(OSError, ValueError):  # a malformed record is the tracker's to report
            cal.update(json.loads(path.read_text()).get("calibration", {}))
    pairs = [cal["train_seeds"], cal["val_seeds"], cal["test_seeds"], *cal["support_seeds"]]
    return [range(int(a), int(b)) for a, b in pairs]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tracking.calibrate_loss", description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True, help="model folder (card.json, weights.pt)")
    ap.add_argument("--out", required=True, help="run folder: per-seed feature caches and loss_detector.json")
    ap.add_argument("--install", action="store_true", help="also write loss_detector.json into the model folder")
    ap.add_argument("--colour", action="store_true",
                    help="also compare the object's colours (a textured object; colour registered to depth)")
    ap.add_argument("--seeds-per-split", type=int, default=None,
                    help="scene seeds of train (val and test get half as many); default 32 / 12 / 12")
    ap.add_argument("--support-seeds", type=int, default=0,
                    help="also this many train seeds (a third as many val and test) with the object on a slab")
    ap.add_argument("--track-seed", type=int, default=None,
                    help="instead: track this hand-scene sequence seed with and without the installed detector "
                         "and write track_<seed>.json under --out")
    ap.add_argument("--track-frames", type=int, default=300)
    args = ap.parse_args(argv)
    model_dir = Path(args.model)
    if args.track_seed is not None:
        if any(args.track_seed in r for r in calibration_seeds(model_dir)):
            raise InputError(f"--track-seed {args.track_seed}: a calibration seed; give one outside them")
        write_json(Path(args.out) / f"track_{args.track_seed}.json",
                   track_sequence(model_dir, args.track_seed, args.track_frames))
        return 0
    cfg = CalibrationConfig(colour=args.colour)
    if args.seeds_per_split is not None:
        n = args.seeds_per_split
        if n < 2:
            raise InputError(f"--seeds-per-split {n}: give at least 2")
        cfg = replace(cfg, train_seeds=(1000, 1000 + n), val_seeds=(2000, 2000 + max(1, n // 2)),
                      test_seeds=(3000, 3000 + max(1, n // 2)))
    if args.support_seeds < 0:
        raise InputError(f"--support-seeds {args.support_seeds}: give 0 or more")
    if args.support_seeds:
        n, m = args.support_seeds, -(-args.support_seeds // 3)
        cfg = replace(cfg, support_seeds=((1500, 1500 + n), (2500, 2500 + m), (3500, 3500 + m)))
    record = calibrate(model_dir, Path(args.out), cfg, ConfidenceConfig())
    for split in ("train", "validation", "test"):
        r = record[split]
        print(f"{split}: recall {r['recall']:.3f} ({r['n_off']} off poses), false alarms {r['false_alarm']:.4f} "
              f"({r['n_correct']} correct poses), threshold {record['threshold']:.3f}")
    if args.install:
        write_json(model_dir / DETECTOR_NAME, record)
        print(f"wrote {model_dir / DETECTOR_NAME}")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
