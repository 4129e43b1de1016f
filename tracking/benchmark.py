"""The fixed tracking benchmark: seeded BOP sequences of five objects, and one table of the shipped trackers.

    python -m tracking.benchmark make [--cache DIR] [--frames 600] [--workers 1] [--objects cube duck]
    python -m tracking.benchmark run --models models/ [--cache DIR] [--objects ...] [--out runs/bench]

``make`` writes for each object of BENCHMARK_OBJECTS a seeded sequence (synth_data.bop.sequence: a BOP dataset
whose scene is ``test/000001``) into ``CACHE/<object>/`` (default ``.cache/benchmark`` under the repository root,
git-ignored), skipping the ones already complete, so everyone measures on the same frames; a cached sequence
in the old flat layout is made again. ``run`` runs each object's shipped tracker (``MODELS/<object>/``; an
object without one is skipped with a note) frame by frame from the first ground-truth pose with
tracking.evaluate's run and tracking.offline.scoring's scores, prints one table and writes
``OUT/tracker.json`` (plus ``OUT/<object>/poses.csv`` and ``per_frame.csv``).

Columns: ADD and ADD-S AUC (percent, up to 0.1 m, YCB-Video VOCap), mean rotation (deg) and translation
(mm) errors, the percentage of frames within 2 deg and 2 mm, frames lost after perturbations (mean over
the sequence's perturbations of the frames in the second after each, up to the next one, that are lost
or off by more than 10% of the diameter in ADD, ADD-S for a symmetric object), the tracker's rate (Hz,
frames over the summed time of its update calls), its median and p99 update latency (ms, wall clock), and the
median and p99 CPU time of an update (ms, the process's, all threads: less sensitive than the wall clock to
other programs on a loaded machine, and the cost on one core for a one-thread tracker). The frame the
tracker is started on (its initial pose, the pose log's init row) is not scored. Rates depend on the
machine: the table says which. Progress: a bar per object on a terminal, else a line every PROGRESS_FRAMES frames.
The arguments are parsed before numpy, the renderer or torch are imported.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import shutil
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from qgait.errors import InputError, run_cli
from tracking import evaluate  # light: it imports its own heavy modules where they are used

if TYPE_CHECKING:
    import numpy as np

    from synth_data.objects.model import ObjectModel
    from tracking.evaluate import PoseTracker, TrackerEstimate
    from tracking.offline.scoring import EvalConfig
    from tracking.runtime.frame import Frame

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
DEFAULT_CACHE = REPO / ".cache" / "benchmark"
DEFAULT_OUT = REPO / "runs" / "bench"
DEFAULT_FRAMES = 600
RECOVERY_WINDOW_S = 1.0
"""How long after a perturbation lost frames are counted."""
PROGRESS_FRAMES = 100
"""Frames between two progress lines of a scored object when the output is not a terminal."""

BENCHMARK_OBJECTS: dict[str, dict[str, Any]] = {
    "cube": {"mesh": "cube", "units": None, "size": None, "symmetric": False, "seed": 101},
    "sphere": {"mesh": "sphere", "units": None, "size": None, "symmetric": True, "seed": 102},
    "bunny": {"mesh": str(SHARED / "meshes" / "stanford_bunny" / "stanford-bunny.obj"), "units": "m", "size": None,
              "symmetric": False, "seed": 103},
    "duck": {"mesh": str(SHARED / "meshes" / "lm_duck" / "duck.ply"), "units": "mm", "size": None,
             "symmetric": False, "seed": 104},
    "truck": {"mesh": str(SHARED / "meshes" / "milk_truck" / "CesiumMilkTruck.glb"), "units": None, "size": 0.15,
              "symmetric": False, "seed": 105},
}
"""The benchmark's objects, the ONE place their meshes and load flags live (trackers shipped in
models/<name>/ are trained from the same entries): mesh (builtin name or path), units, size (m, largest
extent), symmetric, and the seed of the object's benchmark sequence."""


def load_benchmark_model(name: str) -> ObjectModel:
    """The ObjectModel of a benchmark object, loaded with the flags of BENCHMARK_OBJECTS (InputError if unknown)."""
    if name not in BENCHMARK_OBJECTS:
        raise InputError(f"unknown benchmark object {name!r}; known: {', '.join(BENCHMARK_OBJECTS)}")
    from synth_data.objects.mesh import load_model

    spec = BENCHMARK_OBJECTS[name]
    return load_model(spec["mesh"], units=spec["units"], size=spec["size"], symmetric=spec["symmetric"])


def _objects(names: list[str] | None) -> list[str]:
    names = names or list(BENCHMARK_OBJECTS)
    unknown = [n for n in names if n not in BENCHMARK_OBJECTS]
    if unknown:
        raise InputError(f"--objects {' '.join(unknown)}: unknown; known: {', '.join(BENCHMARK_OBJECTS)}")
    return names


def _complete_with(dataset: Path, frames: int, seed: int) -> bool:
    """Whether dataset holds a finished sequence of ``frames`` frames made from ``seed``."""
    from synth_data.bop.sequence import is_complete, layout

    if not is_complete(dataset):
        return False
    meta = json.loads((layout(dataset).scene_dir / "sequence_meta.json").read_text())
    return meta.get("n_frames") == frames and meta.get("seed") == seed


def make(cache: Path = DEFAULT_CACHE, frames: int = DEFAULT_FRAMES, workers: int = 1,
         objects: list[str] | None = None, progress: bool = True) -> dict[str, str]:
    """Write the benchmark sequences into cache/<object>/; returns per object 'made' or 'complete'."""
    from synth_data.bop.sequence import generate_sequence
    from synth_data.scene.motion import SequenceConfig

    if frames < 1:
        raise InputError(f"--frames {frames} must be at least 1")
    from qgait import validate

    validate.output_folder(cache, "--cache")
    status = {}
    for name in _objects(objects):
        seed = BENCHMARK_OBJECTS[name]["seed"]
        scene = cache / name
        if _complete_with(scene, frames, seed):
            status[name] = "complete"
            print(f"{name}: complete ({scene}), skipped")
            continue
        if (scene / "sequence_meta.json").is_file():  # the flat layout of format 1, in the project's own cache
            shutil.rmtree(scene)
            print(f"{name}: {scene} held a sequence in the old flat layout; making it again as a BOP dataset")
        t0 = time.perf_counter()
        generate_sequence(load_benchmark_model(name), scene, SequenceConfig(n_frames=frames), seed=seed,
                          workers=workers, progress=progress)
        status[name] = "made"
        print(f"{name}: wrote {frames} frames to {scene} in {time.perf_counter() - t0:.0f} s")
    return status


def camera_frame(frame: Any) -> Frame:
    """The tracker's Frame (tracking.runtime.frame: index, t, rgb, depth, intrinsics) of an evaluator's scene frame
    (index, timestamp_s, rgb, depth_m, K); a frame that already is one is returned as it is."""
    import numpy as np

    from synth_data.sensor.intrinsics import Intrinsics
    from tracking.runtime.frame import Frame

    if hasattr(frame, "intrinsics"):
        return frame  # type: ignore[return-value]
    h, w = frame.rgb.shape[:2]
    depth = frame.depth_m if frame.depth_m is not None else np.zeros((h, w), np.float32)
    return Frame(index=frame.index, t=frame.timestamp_s, rgb=frame.rgb, depth=depth,
                 intrinsics=Intrinsics.from_K(frame.K, w, h))


class TimedTracker:
    """A PoseTracker that hands the wrapped tracker camera frames (tracking.runtime.frame.Frame) and records the wall
    time (s) of each of its update() calls; ``progress`` (qgait.progress) counts the frames."""

    def __init__(self, tracker: PoseTracker, progress: Any = None):
        self.tracker, self.progress = tracker, progress
        self.update_s: list[float] = []
        self.update_cpu_s: list[float] = []  # the process's CPU time of each update() call (s): all its threads
        self.stages: dict[str, list[float]] = {}  # the tracker's own per-stage times (s), where it reports them

    def init(self, frame: Frame, T_cam_obj: np.ndarray, source: str = "ground_truth") -> None:
        """Start the wrapped tracker (not timed)."""
        self.tracker.init(camera_frame(frame), T_cam_obj, source=source)
        if self.progress is not None:
            self.progress.update(1)

    def update(self, frame: Frame) -> TrackerEstimate:
        """The wrapped tracker's estimate for one frame, timed."""
        frame = camera_frame(frame)
        t0, c0 = time.perf_counter(), time.process_time()
        est = self.tracker.update(frame)
        self.update_s.append(time.perf_counter() - t0)
        self.update_cpu_s.append(time.process_time() - c0)
        for stage, seconds in (getattr(est, "timings", None) or {}).items():
            self.stages.setdefault(stage, []).append(seconds)
        if self.progress is not None:
            self.progress.update(1)
        return est


def network_inference_ms(model_dir: Path, repeats: int = 300, threads: int = 1) -> dict[str, float]:
    """Median and p99 time (ms) of the bare network forward pass on one pair of crops (``threads`` torch
    threads, after a warm-up): what the issue's 3 ms inference target is about, without cropping,
    rendering or encoding."""
    import numpy as np
    import torch

    from tracking.runtime.model_card import load_tracker_model

    tm = load_tracker_model(model_dir)
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        gen = torch.Generator().manual_seed(0)
        x = [torch.randn(1, 4, tm.cfg.crop_px, tm.cfg.crop_px, generator=gen) for _ in range(2)]
        times = []
        with torch.inference_mode():
            for k in range(repeats + 30):
                t0 = time.perf_counter()
                tm.net(*x)
                if k >= 30:
                    times.append(time.perf_counter() - t0)
    finally:
        torch.set_num_threads(previous)
    return {"median": float(np.median(times) * 1e3), "p99": float(np.percentile(times, 99) * 1e3),
            "threads": threads, "repeats": repeats}


def perturbation_starts(scene_dir: Path) -> list[int]:
    """First frames of the perturbation events in the scene's sequence_meta.json ([] if it has none); scene_dir
    may be the sequence's dataset folder."""
    from synth_data.bop import scene as bop

    path = bop.scene_folder(scene_dir) / "sequence_meta.json"
    if not path.is_file():
        return []
    events = json.loads(path.read_text()).get("events", [])
    return sorted(int(e["frames"][0]) for e in events if e.get("kind") == "perturbation")


def frames_lost_after(frames: np.ndarray, failed: np.ndarray, starts: list[int], window: int) -> list[int]:
    """Per perturbation starting at frame s: how many frames in [s, s + window), cut at the next start,
    are failed (bool per frame, image ids in ``frames``)."""
    import numpy as np

    out = []
    for j, s in enumerate(starts):
        end = min(s + window, starts[j + 1] if j + 1 < len(starts) else s + window)
        out.append(int(np.count_nonzero(failed & (frames >= s) & (frames < end))))
    return out


def score_scene(scene_dir: Path, tracker: PoseTracker, out_dir: Path, cfg: EvalConfig | None = None) -> dict:
    """Run a tracker over a benchmark scene and score it; returns the table row (and writes poses.csv and
    per_frame.csv to out_dir)."""
    import numpy as np

    from qgait.io import atomic_write_text
    from qgait.progress import progress
    from synth_data.bop import scene as bop
    from tracking.offline import scoring
    from tracking.offline.scoring import EvalConfig

    cfg = cfg or EvalConfig()
    scene = bop.read_scene(scene_dir)
    obj_id = scoring.choose_obj_id(scene, cfg.obj_id)
    model = scoring.load_object_points(scene, obj_id, cfg)
    bar = progress(total=len(scoring.frames_of_object(scene, obj_id)), desc=f"{out_dir.name} tracking",
                   unit="frame", every=PROGRESS_FRAMES, leave=False)
    timed = TimedTracker(tracker, bar)
    out_dir.mkdir(parents=True, exist_ok=True)
    try:
        records = evaluate.run_tracker_on_scene(timed, scene, obj_id, out_dir / "poses.csv", cfg.fps)
    finally:
        bar.close()
    estimates = scoring.estimates_of(records)
    pf = scoring.score_estimates(scene, obj_id, model, estimates, cfg)
    m = scoring.summarize(pf, model, scene.width or 640, cfg)
    atomic_write_text(out_dir / "per_frame.csv", scoring.per_frame_csv(pf))
    err = pf["adds_m"] if model.symmetric else pf["add_m"]
    failed = (pf["state"] == "lost") | ~(err <= 0.1 * model.diameter)
    lost = frames_lost_after(pf["frame"], failed, perturbation_starts(scene_dir), int(RECOVERY_WINDOW_S * cfg.fps))
    times, cpu = np.asarray(timed.update_s), np.asarray(timed.update_cpu_s)
    within = f"within_{cfg.within_deg:g}deg_{cfg.within_m * 1000:g}mm"
    return {
        "frames": m["n_frames"],
        "add_auc": m["add_auc"],
        "adds_auc": m["adds_auc"],
        "rot_err_mean_deg": m["rot_err_mean_deg"],
        "trans_err_mean_mm": m["trans_err_mean_mm"],
        "within_2deg_2mm_pct": 100.0 * m[within],
        "n_lost": m["n_lost"],
        "perturbations": len(lost),
        "lost_after_perturbation_frames": lost,
        "lost_after_perturbation_mean": float(np.mean(lost)) if lost else 0.0,
        "rate_hz": float(len(times) / times.sum()) if times.size and times.sum() > 0 else None,
        "p99_latency_ms": float(np.percentile(times, 99) * 1000) if times.size else None,
        "median_latency_ms": float(np.median(times) * 1000) if times.size else None,
        "cpu_median_ms": float(np.median(cpu) * 1000) if cpu.size else None,
        "cpu_p99_ms": float(np.percentile(cpu, 99) * 1000) if cpu.size else None,
        "stage_ms_mean": {k: float(np.mean(v) * 1000) for k, v in timed.stages.items()},
        "symmetric": model.symmetric,
        "add_points": model.points_name,
        "summary": m,
    }


COLUMNS = [("frames", "frames", "{:d}"), ("add_auc", "ADD AUC", "{:.1f}"), ("adds_auc", "ADD-S AUC", "{:.1f}"),
           ("rot_err_mean_deg", "rot deg", "{:.2f}"), ("trans_err_mean_mm", "trans mm", "{:.2f}"),
           ("within_2deg_2mm_pct", "<2deg2mm %", "{:.1f}"), ("lost_after_perturbation_mean", "lost/pert", "{:.1f}"),
           ("rate_hz", "Hz", "{:.1f}"), ("median_latency_ms", "med ms", "{:.1f}"),
           ("p99_latency_ms", "p99 ms", "{:.1f}"),
           ("cpu_median_ms", "cpu med", "{:.1f}"), ("cpu_p99_ms", "cpu p99", "{:.1f}")]


def stage_table(rows: dict[str, dict]) -> str:
    """Mean time per stage (ms) of each object's tracker, its median latency, and the bare network forward."""
    stages = sorted({k for row in rows.values() for k in row.get("stage_ms_mean", {}) if k != "total"})
    lines = ["stage means (ms): " + "  ".join(stages) + "  | median latency  | network forward median/p99"]
    for name, row in rows.items():
        st = row.get("stage_ms_mean", {})
        net = row.get("network_inference_ms") or {}
        cells = "  ".join(f"{st[k]:.2f}" if k in st else "-" for k in stages)
        med = row.get("median_latency_ms")
        lines.append(f"{name}: {cells}  | {med:.1f}" if med is not None else f"{name}: {cells}  | -")
        if net:
            lines[-1] += f"  | {net['median']:.2f} / {net['p99']:.2f}"
    return "\n".join(lines)


def table(rows: dict[str, dict], skipped: dict[str, str]) -> str:
    """The benchmark table as text: one line per scored object, then the skipped ones with why."""
    head = ["object"] + [title for _, title, _ in COLUMNS]
    lines = [head]
    for name, row in rows.items():
        lines.append([name] + ["-" if row.get(k) is None else fmt.format(row[k]) for k, _, fmt in COLUMNS])
    widths = [max(len(line[i]) for line in lines) for i in range(len(head))]
    text = "\n".join("  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(line, widths,
                                                                                                strict=True)))
                     for line in lines)
    for name, why in skipped.items():
        text += f"\n{name}: skipped: {why}"
    return text


ABLATION = {"network": {"use_network": True, "use_icp": False, "use_photometric": False, "use_kalman": False},
            "network+ICP": {"use_network": True, "use_icp": True, "use_photometric": False, "use_kalman": False},
            "network+ICP+photometric": {"use_network": True, "use_icp": True, "use_photometric": True,
                                        "use_kalman": False},
            "network+ICP+photometric+Kalman": {"use_network": True, "use_icp": True, "use_photometric": True,
                                               "use_kalman": True},
            "ICP+photometric+Kalman, network on drops": {"use_network": False}}
"""The ablation's tracker variants (TrackerConfig fields). The photometric step acts only on textured
symmetric objects (the sphere): elsewhere its row repeats ICP's. The last leaves the network out but for its
translation on frames whose depth agreement drops (TrackerConfig.rescue_below): the sphere's shipped
configuration, whose network learnt no rotation; for the others the one before it is."""


def make_variant(model_dir: Path, variant: str) -> PoseTracker:
    """A tracker for a model folder with one ablation variant's stages switched on."""
    from tracking.runtime.tracker import Tracker, TrackerConfig

    return Tracker(model_dir, cfg=dataclasses.replace(TrackerConfig(), **ABLATION[variant]))


def same_stages(a: PoseTracker, b: PoseTracker) -> bool:
    """Whether two trackers run the same stages with the same settings (then one score serves both)."""
    def resolved(t: PoseTracker):
        return dataclasses.replace(t.cfg, use_network=t.use_network)

    return resolved(a) == resolved(b)


def run(models: Path, cache: Path = DEFAULT_CACHE, objects: list[str] | None = None,
        out: Path = DEFAULT_OUT, ablation: bool = False) -> dict:
    """Score every object's shipped tracker on its benchmark sequence; print the table, write out/tracker.json."""
    from qgait.io import write_json
    from synth_data.bop import scene as bop
    from synth_data.bop.sequence import is_complete
    from tracking.offline.scoring import EvalConfig

    rows, skipped, ablation_rows = {}, {}, {}
    if not models.is_dir():
        raise InputError(f"--models {models}: folder not found (expected models/<object>/ folders)")
    from qgait import validate

    validate.output_folder(out)
    for name in _objects(objects):
        scene, model_dir = cache / name, models / name
        if not is_complete(scene):
            skipped[name] = f"no complete benchmark sequence in {scene}; run python -m tracking.benchmark make"
            continue
        if not model_dir.is_dir():
            skipped[name] = f"no shipped model in {model_dir}"
            continue
        try:
            tracker = evaluate.make_tracker(model_dir)
        except (InputError, bop.BopFormatError, OSError) as e:  # an unfinished or broken model folder
            skipped[name] = f"cannot load the tracker: {e}"
            continue
        try:
            rows[name] = score_scene(scene, tracker, out / name)
            rows[name]["network_inference_ms"] = network_inference_ms(model_dir)
            if ablation:
                for variant in ABLATION:
                    variant_tracker = make_variant(model_dir, variant)
                    ablation_rows[f"{name} {variant}"] = rows[name] if same_stages(variant_tracker, tracker) else \
                        score_scene(scene, variant_tracker, out / name / variant.replace("+", "_").replace(", ", "_"))
        except bop.BopFormatError as e:
            raise InputError(str(e)) from None
        print(f"{name}: scored", file=sys.stderr)
    if not rows:
        why = "; ".join(f"{name}: {reason}" for name, reason in skipped.items())
        raise InputError(f"nothing to score, every object was skipped ({why}); nothing written to {out}")
    report = {
        "objects": rows,
        "ablation": ablation_rows,
        "skipped": skipped,
        "cache": str(cache),
        "models": str(models),
        "machine": {"platform": platform.platform(), "processor": platform.processor(), "python": sys.version},
        "eval_config": dataclasses.asdict(EvalConfig()),
        "columns": "AUC percent; errors deg / mm; within percent; lost/pert frames; Hz; latency ms",
    }
    write_json(out / "tracker.json", report)
    print(table(rows, skipped))
    print(stage_table(rows))
    if ablation_rows:
        print("\nablation (same sequences):")
        print(table(ablation_rows, {}))
    print(f"wrote {out / 'tracker.json'}")
    return report


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; returns the exit code (0 ok, 2 bad input)."""
    ap = argparse.ArgumentParser(prog="python -m tracking.benchmark", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    mk = sub.add_parser("make", help="write the benchmark sequences")
    mk.add_argument("--cache", type=Path, default=DEFAULT_CACHE, help="folder of the sequences")
    mk.add_argument("--frames", type=int, default=DEFAULT_FRAMES, help="frames per sequence (60 Hz)")
    mk.add_argument("--workers", type=int, default=1, help="parallel render processes")
    mk.add_argument("--objects", nargs="+", help=f"subset of {', '.join(BENCHMARK_OBJECTS)}")
    mk.add_argument("--quiet", action="store_true", help="no progress bars")
    rn = sub.add_parser("run", help="score the shipped trackers")
    rn.add_argument("--models", type=Path, required=True, help="folder of models/<object>/ trackers")
    rn.add_argument("--cache", type=Path, default=DEFAULT_CACHE, help="folder of the sequences")
    rn.add_argument("--objects", nargs="+", help=f"subset of {', '.join(BENCHMARK_OBJECTS)}")
    rn.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output folder (tracker.json)")
    rn.add_argument("--ablation", action="store_true",
                    help="also score the stages one by one: network only, + ICP, + photometric, + Kalman "
                         "filter, and without the network step (ABLATION)")
    args = ap.parse_args(argv)
    if args.cmd == "make":
        make(args.cache, args.frames, args.workers, args.objects, progress=not args.quiet)
    else:
        run(args.models, args.cache, args.objects, args.out, ablation=args.ablation)
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
