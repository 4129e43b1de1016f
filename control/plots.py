"""Plot an ObjectControl action log like the paper's Fig. 8/9 (matplotlib, Agg backend, PNG).

Top: rotation distance to the goal (deg, geodesic) and the step limit sigma_R (deg) over the actions, with the
tolerance tau_R; bottom: translation distance to the goal over y, z (mm) with tau_T. Markers show each
action's mode. ``python -m control.plots --out runs/plots/object_control.png --seed 0`` renders a run of the
fake hand and tracker.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from control.core.object_control import ControlResult, ObjectControlConfig
from qgait.io import save_figure

_MODE_STYLE = {"rot_x": ("o", "tab:red"), "rot_z": ("s", "tab:blue"), "trans_y": ("^", "tab:green"),
               "trans_z": ("v", "tab:purple")}


def plot_action_log(result: ControlResult, config: ObjectControlConfig, path: str | Path,
                    title: str | None = None) -> Path:
    """Render ``result.log`` to a PNG at ``path`` (written atomically) and return the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    log = result.log
    k = np.arange(1, len(log) + 1)
    dR = np.degrees([r.dist_R for r in log])
    sig = np.degrees([r.sigma if r.mode.startswith("rot") else np.nan for r in log])
    dT = np.array([r.dist_T for r in log]) * 1e3
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True, gridspec_kw={"height_ratios": [2, 1]})
    ax1.plot(k, dR, "-", color="0.3", lw=1, label="distance to goal (deg)")
    ax1.plot(k, sig, "--", color="tab:orange", lw=1, label="sigma_R (deg)")
    for mode, (marker, color) in _MODE_STYLE.items():
        sel = np.array([r.mode == mode for r in log], dtype=bool)
        if sel.any():
            ax1.plot(k[sel], dR[sel], marker, ms=4, color=color, ls="none", label=mode)
    ax1.axhline(math.degrees(config.tau_R), color="tab:green", ls=":", lw=1, label="tau_R")
    ax1.set_ylabel("rotation (deg)")
    ax1.legend(fontsize=7, ncol=3, loc="upper right")
    ax1.grid(alpha=0.3)
    ax2.plot(k, dT, "-", color="0.3", lw=1)
    ax2.axhline(config.tau_T * 1e3, color="tab:green", ls=":", lw=1, label="tau_T")
    ax2.set_ylabel("translation y,z (mm)")
    ax2.set_xlabel("action")
    ax2.legend(fontsize=7, loc="upper right")
    ax2.grid(alpha=0.3)
    ax1.set_title(title or f"ObjectControl: {result.status} after {result.n_actions} actions, "
                           f"{result.elapsed_s:.1f} s")
    fig.tight_layout()
    return save_figure(fig, path)


def _demo_run(seed: int, config: ObjectControlConfig) -> ControlResult:
    """One run of ObjectControl against the fake hand and tracker from a seeded random start and goal."""
    from control.core.object_control import ObjectControl
    from control.core.rotations import random_rotations
    from control.loop.fakes import FakeHand, FakeTracker, FakeWorld
    from qgait.clock import SimClock

    rng = np.random.default_rng(seed)
    Rs, Rg = random_rotations(2, rng)
    c = np.asarray(config.T_center)
    T0, Tg = np.eye(4), np.eye(4)
    T0[:3, :3], T0[:3, 3] = Rs, c + rng.uniform(-0.003, 0.003, 3)
    Tg[:3, :3], Tg[:3, 3] = Rg, c + np.r_[0.0, rng.uniform(-0.004, 0.004, 2)]
    clock, world = SimClock(), FakeWorld(T0)
    hand = FakeHand(world, clock, np.random.default_rng([seed, 1]))
    tracker = FakeTracker(world, clock, np.random.default_rng([seed, 2]))
    return ObjectControl(tracker, hand, clock, config).run(Tg)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m control.plots", description="plot a fake ObjectControl run")
    ap.add_argument("--out", type=Path, default=Path("runs/plots/object_control.png"))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    cfg = ObjectControlConfig()
    try:
        path = plot_action_log(_demo_run(args.seed, cfg), cfg, args.out)
    except OSError as e:
        print(f"error: cannot write {args.out}: {e.strerror}; choose a writable --out", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
