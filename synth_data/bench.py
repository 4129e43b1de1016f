"""Renderer benchmark: training pairs per second with worker processes, and a full-frame render in ms.

    python -m synth_data.bench [--repeats 3] [--workers 2] [--out runs/bench/render.json]

Pairs per second: ``synth_data.training.dataset.generate`` makes a data set of ``--shards-per-worker`` shards
of ``--shard-size`` pairs per worker into a temporary folder. Process start-up (spawning workers, importing
open3d, loading the compiled kernels, building the ray-casting structures and the pools) happens before each
worker's first shard is written, so the steady rate counts the pairs of the remaining shards over the time
from the moment every worker has written one shard to the last shard (the shard files' modification times).
The workers start up at different times, and while only one of them is producing, the window counts one core's
rate: short shares understate the rate badly, so a worker's share must be long against that skew (hence the
defaults). The raw rate (all pairs over generate()'s wall time, start-up included) is reported too. Cost per
pair in one process: making, stacking and writing 200 pairs with no workers and OpenCV on one thread, as in
the workers (independent of how the cores scale). Full frame: the object at 0.5 m in front of a textured
background plane, 640 x 480, all threads, median of ``--frames`` renders after a warm-up. Each figure is the
median of ``--repeats`` runs. The results and the configuration go to ``--out`` (JSON, written atomically).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from qgait.errors import run_cli  # the rest is imported where used, after the arguments are parsed

SHARED_MESHES = Path(__file__).resolve().parents[1].parent / "shared" / "meshes"
BUNNY = SHARED_MESHES / "stanford_bunny" / "stanford-bunny.obj"
TARGETS = {"cube_pairs_per_s": 500.0, "bunny_pairs_per_s": 250.0, "full_frame_ms": 15.0}
"""The issue's targets on a 2-core machine: at least the pair rates, at most the frame time."""


@dataclass(frozen=True)
class BenchConfig:
    """What the benchmark runs: pair counts, crop size, workers, repeats and frames."""

    crop_px: int = 128
    workers: int = 2
    shard_size: int = 100
    shards_per_worker: int = 8  # 800 pairs a worker: see the module docstring on start-up skew
    repeats: int = 3
    frames: int = 20
    seed: int = 0


def _generate_once(model, cfg: BenchConfig, seed: int) -> dict:
    """One generate() run into a fresh temporary folder: total seconds, and the steady pairs per second
    measured from the shard files' modification times once every worker has finished its first shard."""
    from synth_data.training.dataset import DatasetSpec, generate
    from synth_data.training.pairs import PairConfig

    n_shards = cfg.workers * cfg.shards_per_worker
    spec = DatasetSpec(n_pairs=n_shards * cfg.shard_size, seed=seed, shard_size=cfg.shard_size,
                       cfg=PairConfig(crop_px=cfg.crop_px))
    with tempfile.TemporaryDirectory(prefix="qgait-bench-") as tmp:
        out = Path(tmp) / "pairs"
        t0 = time.perf_counter()
        generate(model, out, spec, workers=cfg.workers, progress=False)
        total = time.perf_counter() - t0
        done = sorted(p.stat().st_mtime_ns for p in out.glob("shard_*.npz"))
    ready = done[cfg.workers - 1]  # by then each worker has started up and written a shard
    steady_pairs = (n_shards - cfg.workers) * cfg.shard_size
    return {"total_s": total, "raw_pairs_per_s": spec.n_pairs / total,
            "pairs_per_s": steady_pairs / max((done[-1] - ready) * 1e-9, 1e-9)}


def pair_rate(model, cfg: BenchConfig) -> dict:
    """Pairs per second of generate() for a model: steady (start-up excluded) and raw, medians of repeats."""
    import numpy as np

    runs = [_generate_once(model, cfg, cfg.seed + r) for r in range(cfg.repeats)]
    return {"pairs_per_s": float(np.median([r["pairs_per_s"] for r in runs])),
            "raw_pairs_per_s": float(np.median([r["raw_pairs_per_s"] for r in runs])), "runs": runs}


def pair_cost(model, cfg: BenchConfig, n_pairs: int = 200) -> dict:
    """Milliseconds per pair in this one process (no workers), split into making the pair, stacking and
    writing a shard as ``generate`` does; median of ``cfg.repeats`` runs after 20 warm-up pairs. OpenCV runs
    on one thread, as in generate()'s workers. The multi-worker rate above also depends on how well the
    cores scale; this does not."""
    import cv2

    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        return _pair_cost(model, cfg, n_pairs)
    finally:
        cv2.setNumThreads(threads)


def _pair_cost(model, cfg: BenchConfig, n_pairs: int) -> dict:
    """pair_cost with OpenCV's threads already set."""
    import numpy as np

    from synth_data.training.dataset import PAIR_SHARD_LEVEL, PAIR_SHARD_STORED
    from synth_data.training.pairs import PairConfig, PairMaker, stack_pairs
    from synth_data.training.shards import write_npz

    maker = PairMaker(model, PairConfig(crop_px=cfg.crop_px), cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    for _ in range(20):
        maker.make(rng)
    runs = []
    with tempfile.TemporaryDirectory(prefix="qgait-bench-") as tmp:
        for r in range(cfg.repeats):
            t0 = time.perf_counter()
            pairs = [maker.make(rng) for _ in range(n_pairs)]
            t1 = time.perf_counter()
            stacked = stack_pairs(pairs)
            t2 = time.perf_counter()
            write_npz(Path(tmp) / f"shard_{r}.npz", stacked, level=PAIR_SHARD_LEVEL, stored=PAIR_SHARD_STORED)
            t3 = time.perf_counter()
            runs.append({"make_ms": (t1 - t0) / n_pairs * 1e3, "stack_ms": (t2 - t1) / n_pairs * 1e3,
                         "write_ms": (t3 - t2) / n_pairs * 1e3, "total_ms": (t3 - t0) / n_pairs * 1e3})
    best = sorted(runs, key=lambda x: x["total_ms"])[len(runs) // 2]
    return {**best, "pairs": n_pairs, "runs": runs}


def frame_time(model, cfg: BenchConfig) -> dict:
    """Milliseconds for a 640 x 480 render of the model at 0.5 m before a textured plane (median)."""
    import numpy as np

    from synth_data.renderer.raycast import render
    from synth_data.scene import clutter
    from synth_data.sensor.intrinsics import D415_640x480

    rng = np.random.default_rng(cfg.seed)
    plane = clutter.textured_plane(clutter.random_texture(rng))
    centre, radius = model.bounding_sphere
    T = np.eye(4)
    T[:3, 3] = np.array([0.0, 0.0, 0.5]) - centre
    T_plane = clutter.background_pose(0.5 + radius, rng)
    models, poses = [model, plane], [T, T_plane]
    for _ in range(3):
        render(models, poses, D415_640x480)
    medians = []
    for _ in range(cfg.repeats):
        times = []
        for _ in range(cfg.frames):
            t0 = time.perf_counter()
            render(models, poses, D415_640x480)
            times.append(time.perf_counter() - t0)
        medians.append(1000.0 * float(np.median(times)))
    return {"ms": float(np.median(medians)), "runs_ms": medians}


def build_parser() -> argparse.ArgumentParser:
    """The benchmark's flags (defaults from BenchConfig)."""
    d = BenchConfig()
    p = argparse.ArgumentParser(prog="python -m synth_data.bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=d.repeats)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--workers", type=int, default=d.workers)
    p.add_argument("--shard-size", type=int, default=d.shard_size, help="pairs per shard")
    p.add_argument("--shards-per-worker", type=int, default=d.shards_per_worker)
    p.add_argument("--frames", type=int, default=d.frames, help="full-frame renders per repeat")
    p.add_argument("--crop", type=int, default=d.crop_px)
    p.add_argument("--out", type=Path, default=Path("runs/bench/render.json"))
    p.add_argument("--skip-bunny", action="store_true", help="only the cube (no shared meshes needed)")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark, print a table, write the JSON; returns the exit code."""
    from qgait.errors import InputError

    args = build_parser().parse_args(argv)
    cfg = BenchConfig(crop_px=args.crop, workers=args.workers, shard_size=args.shard_size,
                      shards_per_worker=args.shards_per_worker, repeats=args.repeats, frames=args.frames,
                      seed=args.seed)
    if min(cfg.repeats, cfg.workers, cfg.frames, cfg.shard_size) < 1 or cfg.shards_per_worker < 2:
        raise InputError("need --repeats, --workers, --frames, --shard-size >= 1, --shards-per-worker >= 2")
    from qgait.io import write_json
    from synth_data.objects.mesh import load_model
    from synth_data.training.shards import DEFLATE

    objects = {"cube": load_model("cube")}
    if not args.skip_bunny:
        if not BUNNY.is_file():
            raise InputError(f"{BUNNY}: the Stanford bunny is not there; place shared/ beside the clone "
                             "or pass --skip-bunny")
        objects["bunny"] = load_model(BUNNY)
    results: dict = {}
    rows = []
    for name, model in objects.items():
        pairs = pair_rate(model, cfg)
        cost = pair_cost(model, cfg)
        frame = frame_time(model, cfg)
        results[name] = {"faces": len(model.faces), "pairs": pairs, "pair_cost_one_process": cost,
                         "full_frame": frame}
        rows.append((name, len(model.faces), pairs["pairs_per_s"], pairs["raw_pairs_per_s"], cost["total_ms"],
                     frame["ms"]))
    print(f"{'object':8} {'faces':>7} {'pairs/s':>9}{'':14} {'raw pairs/s':>12} {'ms/pair 1 proc':>15} "
          f"{'640x480 ms':>11}")
    for name, faces, rate, raw, cost_ms, ms in rows:
        target = TARGETS.get(f"{name}_pairs_per_s")
        mark = "" if target is None else (" ok" if rate >= target else f" (target {target:.0f})")
        frame_mark = " ok" if ms <= TARGETS["full_frame_ms"] else f" (target {TARGETS['full_frame_ms']:.0f})"
        print(f"{name:8} {faces:7d} {rate:9.1f}{mark:14} {raw:12.1f} {cost_ms:15.2f} {ms:11.1f}{frame_mark}")
    print(f"pairs/s: {cfg.workers} workers, {cfg.crop_px}x{cfg.crop_px} crops, "
          f"{cfg.shards_per_worker} shards of {cfg.shard_size} per worker, timed from each worker's first "
          "shard to the last (start-up excluded); raw includes start-up.\n"
          f"Full-frame target: <= {TARGETS['full_frame_ms']:.0f} ms. Median of {cfg.repeats} runs.")
    record = {
        "config": asdict(cfg), "targets": TARGETS, "results": results, "shard_deflate": DEFLATE,
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": sys.version.split()[0],
                    "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None},
        "method": "pairs/s: synth_data.training.dataset.generate with N shards per worker; steady rate = pairs of "
                  "all but the first shard per worker / (last shard written - the workers-th shard written), "
                  "from the shard files' mtimes, which leaves out process start-up; raw = all pairs / "
                  "wall time of generate(). pair_cost_one_process: ms per pair made, stacked and written in "
                  "this process alone, OpenCV on one thread (median of repeats of 200 pairs). Full frame: "
                  "median render() time, object at 0.5 m + textured plane, 640x480",
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out, record)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
