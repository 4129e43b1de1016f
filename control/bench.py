"""Planner benchmark (``make bench-planner``): planning time and plan length of the SO(3) planners.

    python -m control.bench [--pairs 10000] [--seed 0] [--plain-subset 1000] [--repeat 3]
                            [--out runs/bench/planner.json]

On ``--pairs`` seeded uniform random (R_s, R_g) pairs it times ``so3_plan`` for: the search (Alg. 1) at
sigma = 1 and 5 deg with rho = 0.2 rad; the same search at 1 deg without the exact prefilter (the plain
vectorized KD-tree loop, timed on the first ``--plain-subset`` pairs only because it is slower); the
analytic planner (least time under the default PlannerCosts); and the analytic planner with a
minimum-total-rotation cost (equal mode speeds, no regrasp or reset costs) as a reference. Every timed call
plans toward a new goal, so the goal-manifold tree is built inside the timing (cold cache); each pair is
timed ``--repeat`` times (cache cleared in between) and the fastest kept, to keep other processes' load on
a shared machine out of the p99. One more row
replans from many starts toward one goal (warm cache, as in ObjectControl). For each row: median and p99
time (ms), mean total rotation |psi| + |theta| + |phi| (rad) and mean predicted execution time (s, always
under the default PlannerCosts) of the plans, and the worst residual (rad). Writes the table with its
configuration as JSON (atomically).
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import scipy

from control.core.rotations import random_rotations
from control.core.so3plan import DEFAULT_COSTS, PlannerCosts, RotationPlan, clear_tree_cache, plan_residual, so3_plan
from qgait import validate
from qgait.errors import InputError
from qgait.io import write_json

RHO = 0.2
MIN_ROTATION_COSTS = PlannerCosts(omega_x=1.0, omega_z=1.0, t_regrasp_z=0.0, t_push_reset_x=0.0)


def _run(name: str, Rs: np.ndarray, Rg: np.ndarray, repeat: int = 1, cold: bool = True, **kw) -> dict:
    """Time so3_plan on each pair (best of ``repeat`` calls per pair); return the row of statistics."""
    times, tot, exe, res = [], [], [], []
    so3_plan(Rs[0], Rg[0], **kw)  # warm-up: builds the candidate grid once per sigma (not per goal)
    for a, b in zip(Rs, Rg, strict=True):
        best = math.inf
        for r in range(repeat):
            if r and cold:
                clear_tree_cache()  # keep every repetition cold: the goal tree is rebuilt each time
            t0 = time.perf_counter()
            p = so3_plan(a, b, **kw)
            best = min(best, time.perf_counter() - t0)
        times.append(best)
        tot.append(p.total_rotation)
        exe.append(RotationPlan(p.psi, p.theta, p.phi, p.method, p.sigma).exec_time)  # default costs
        res.append(plan_residual(p, a, b))
    t = np.array(times) * 1e3
    row = {"name": name, "n": len(Rs), "median_ms": float(np.median(t)), "p99_ms": float(np.percentile(t, 99)),
           "mean_total_rotation_rad": float(np.mean(tot)), "mean_exec_time_s": float(np.mean(exe)),
           "mean_residual_rad": float(np.mean(res)), "max_residual_rad": float(np.max(res))}
    return row


def bench(pairs: int, seed: int, plain_subset: int, repeat: int = 3, progress=print) -> dict:
    """Run the benchmark and return the JSON-able result (rows plus configuration)."""
    rng = np.random.default_rng(seed)
    Rs, Rg = random_rotations(pairs, rng), random_rotations(pairs, rng)
    d1, d5 = math.radians(1.0), math.radians(5.0)
    specs = [
        ("search sigma=1deg rho=0.2", Rs, Rg, {"rho": RHO, "sigma": d1, "method": "search"}),
        ("search sigma=5deg rho=0.2", Rs, Rg, {"rho": RHO, "sigma": d5, "method": "search"}),
        (f"search sigma=1deg rho=0.2, no prefilter (first {plain_subset} pairs)", Rs[:plain_subset],
         Rg[:plain_subset], {"rho": RHO, "sigma": d1, "method": "search", "prefilter": False}),
        ("analytic (least time)", Rs, Rg, {"sigma": d1, "method": "analytic"}),
        ("analytic (least total rotation)", Rs, Rg, {"sigma": d1, "method": "analytic",
                                                     "costs": MIN_ROTATION_COSTS}),
    ]
    rows = []
    for name, a, b, kw in specs:
        progress(f"  timing {name} on {len(a)} pairs ...")
        rows.append(_run(name, a, b, repeat=repeat, **kw))
    # warm cache: many starts toward one goal (what ObjectControl's replanning sees)
    n_warm = min(pairs, 2000)
    progress(f"  timing search sigma=1deg, one goal, warm tree cache, on {n_warm} starts ...")
    warm = _run("search sigma=1deg rho=0.2, one goal (warm cache)", Rs[:n_warm],
                np.repeat(Rg[:1], n_warm, axis=0), repeat=repeat, cold=False, rho=RHO, sigma=d1,
                method="search")
    rows.append(warm)
    # enumeration cost of the step sequence (not included above: RotationPlan.steps is computed on access)
    ts = []
    for a, b in zip(Rs[:1000], Rg[:1000], strict=True):
        p = so3_plan(a, b, sigma=d1, method="analytic")
        t0 = time.perf_counter()
        _ = p.steps
        ts.append(time.perf_counter() - t0)
    return {
        "rows": rows,
        "step_enumeration_sigma_1deg_median_ms": float(np.median(ts) * 1e3),
        "targets": {"search_sigma_1deg_median_ms": 20.0, "analytic_median_ms": 0.1},
        "config": {"pairs": pairs, "seed": seed, "rho": RHO, "plain_subset": plain_subset,
                   "repeat": repeat,
                   "default_costs": asdict(DEFAULT_COSTS), "min_rotation_costs": asdict(MIN_ROTATION_COSTS),
                   "timing": "time.perf_counter per so3_plan call, best of `repeat` calls per pair (each with a "
                             "cold goal-tree cache) so that other processes' load does not enter the p99"},
        "machine": {"platform": platform.platform(), "processor": platform.processor(),
                    "cpu_count": os.cpu_count(), "python": sys.version.split()[0],
                    "numpy": np.__version__, "scipy": scipy.__version__},
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def format_table(result: dict) -> str:
    """The benchmark rows as a fixed-width text table."""
    head = (f"{'planner':<62} {'n':>6} {'median ms':>10} {'p99 ms':>9} {'mean rot rad':>13} "
            f"{'mean exec s':>12} {'mean resid rad':>15}")
    lines = [head, "-" * len(head)]
    for r in result["rows"]:
        lines.append(f"{r['name']:<62} {r['n']:>6} {r['median_ms']:>10.3f} {r['p99_ms']:>9.3f} "
                     f"{r['mean_total_rotation_rad']:>13.4f} {r['mean_exec_time_s']:>12.3f} "
                     f"{r['mean_residual_rad']:>15.2e}")
    lines.append(f"step enumeration at sigma=1deg (RotationPlan.steps, computed on access): median "
                 f"{result['step_enumeration_sigma_1deg_median_ms']:.3f} ms")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m control.bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=10_000, help="number of random (R_s, R_g) pairs")
    ap.add_argument("--seed", type=int, default=0, help="seed of the pairs")
    ap.add_argument("--plain-subset", type=int, default=1000, help="pairs timed for the no-prefilter search")
    ap.add_argument("--repeat", type=int, default=3, help="calls per pair; the fastest is kept")
    ap.add_argument("--out", type=Path, default=Path("runs/bench/planner.json"), help="JSON output file")
    args = ap.parse_args(argv)
    if args.pairs < 1 or args.plain_subset < 1 or args.repeat < 1:
        print(f"error: --pairs ({args.pairs}), --plain-subset ({args.plain_subset}) and --repeat "
              f"({args.repeat}) must be >= 1", file=sys.stderr)
        return 2
    try:
        validate.output_file(args.out)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    print(f"planner benchmark: {args.pairs} seeded random pairs (seed {args.seed}), rho = {RHO} rad")
    result = bench(args.pairs, args.seed, min(args.plain_subset, args.pairs), args.repeat)
    result["total_runtime_s"] = time.perf_counter() - t0
    print(format_table(result))
    write_json(args.out, result)
    print(f"wrote {args.out} ({result['total_runtime_s']:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
