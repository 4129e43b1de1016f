"""The safe-modes characterization on the physics twin: how far the object reconfigures when the grasp moves to the
other opposing pair, and the rho that implies (the paper's Sec. on safe mode transitions; ../shared/PAPER.md).

    python -m hand.worlds.characterize --out runs/safe_modes [--trials 9 --seed 0 --object cube]

The paper perturbed the cube by up to +-0.5 rad about each axis, transferred the grasp to the other opposing pair
and recorded how the object reconfigured: roll changed little, yaw most (toward the mechanism's minimum-energy
configuration), every regrasp succeeded, and rho = 0.2 rad was chosen from that. Here each trial is:

1. the experimenter holds the object at its start pose turned by the perturbation ``delta`` about one hand axis
   (through its bounding-box centre);
2. the first opposing pair grasps it with the gait library's closures (the experimenter lets go once it touches),
   and the grasp settles: orientation R0;
3. the grasp is transferred: the other pair grasps, then the first releases (``pair_clear`` / ``finger_clear``),
   each step a gait-library waypoint run by ModelQ on the PhysicsWorld; the grasp settles: orientation R1.

The reconfiguration is the rotation R1 R0^T as a rotation vector in the hand frame, its x, y, z components the
roll, pitch and yaw change (rad). A trial succeeds when the object is not dropped and both fingers of the
receiving pair touch it. Both directions are run: the coupled pair handing to fingers 3+4 (as before a rotary
rewind) and back. The implied rho is the largest reconfiguration (the L2 norm of the roll-pitch-yaw change, the
distance of Alg. 1) over the successful trials: a switch that lands within rho of the target manifold is safe.

Writes ``trials.csv`` (every trial), ``reconfiguration.png``, ``summary.json`` (per-axis statistics, success
count, implied rho beside the paper's) and ``config.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from hand.modelq.executor import ModelQ
from hand.modelq.gaits import CLEAR, FINGER_3, FINGER_4, HOLD, OPEN, PAIR, GaitState, plan_posture
from hand.worlds.mjcf import default_start_pose, load_physics_params, object_body
from hand.worlds.physics import PhysicsWorld
from qgait.errors import InputError, run_cli
from qgait.io import atomic_write_text, save_figure, write_json
from synth_data.objects.mesh import load_model

AXES = ("roll", "pitch", "yaw")
DIRECTIONS = ("pair_to_34", "34_to_pair")
PAPER_RHO_RAD = 0.2


@dataclass(frozen=True)
class CharacterizeConfig:
    """One characterization run: trials per axis and direction, seed, object, largest perturbation (rad),
    settle time after each phase (s, simulated), and the per-axis standard deviation of the seeded noise on the
    start pose (m, rad: the experimenter's hand is not exact)."""

    trials: int = 9
    seed: int = 0
    object: str = "cube"
    perturbation_max_rad: float = 0.5
    settle_s: float = 0.5
    start_noise_m: float = 0.001
    start_noise_rad: float = 0.02
    directions: tuple[str, ...] = DIRECTIONS


@dataclass(frozen=True)
class Trial:
    """One trial's record (rad, m)."""

    index: int
    direction: str
    axis: str
    perturbation_rad: float
    grasped_roll_rad: float
    grasped_pitch_rad: float
    grasped_yaw_rad: float
    reconf_roll_rad: float
    reconf_pitch_rad: float
    reconf_yaw_rad: float
    reconf_norm_rad: float
    displacement_m: float
    success: bool
    reason: str


def perturbations(n: int, max_rad: float, rng: np.random.Generator) -> np.ndarray:
    """``n`` perturbations stratified over [-max, max]: one uniform draw in each of n equal bins."""
    edges = np.linspace(-max_rad, max_rad, n + 1)
    return edges[:-1] + rng.random(n) * (edges[1] - edges[0])


def _pairs(direction: str) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """(first, second) opposing pair of a direction, as actuator ids."""
    return ((PAIR,), (FINGER_3, FINGER_4)) if direction == "pair_to_34" else ((FINGER_3, FINGER_4), (PAIR,))


_STATUS = {PAIR: "pair", FINGER_3: "finger_3", FINGER_4: "finger_4"}


def _grasp_changes(ids: tuple[int, ...], status: str) -> dict:
    return {_STATUS[i]: status for i in ids}


def run_trial(index: int, direction: str, axis: str, delta: float, config: CharacterizeConfig,
              seed: int) -> Trial:
    """Run one trial (see the module docstring) and return its record."""
    model = load_model(config.object)
    physics = load_physics_params()
    physics = dataclasses.replace(physics, start=dataclasses.replace(
        physics.start, pose_noise_m=config.start_noise_m, pose_noise_rad=config.start_noise_rad))
    body = object_body(model, physics.object)
    T0 = default_start_pose(body, physics)
    centre = T0[:3, :3] @ body.bbox_centre_m + T0[:3, 3]
    R = Rotation.from_rotvec(delta * np.eye(3)[AXES.index(axis)]).as_matrix()
    T = np.eye(4)
    T[:3, :3] = R @ T0[:3, :3]
    T[:3, 3] = centre - T[:3, :3] @ body.bbox_centre_m
    world = PhysicsWorld(model, T_hand_obj0=T, seed=seed, physics=physics)
    params = world.description.gait
    first, second = _pairs(direction)
    state = GaitState(pair=OPEN, finger_3=OPEN, finger_4=OPEN)
    hand = ModelQ(world, world.description, state=state, settle=False)
    open34 = {} if FINGER_3 in first else {"finger_3": CLEAR, "finger_4": CLEAR}
    grasp = hand.execute(plan_posture(hand.state, params, "first pair grasps", **_grasp_changes(first, HOLD),
                                      **open34), "grasp", 0.0)
    world.advance(config.settle_s)
    nan = float("nan")

    def record(ok: bool, reason: str, R0=None, R1=None, moved: float = nan) -> Trial:
        g = Rotation.from_matrix(R0).as_rotvec() if R0 is not None else np.full(3, nan)
        r = (Rotation.from_matrix(R1 @ R0.T).as_rotvec() if R1 is not None and R0 is not None
             else np.full(3, nan))
        return Trial(index, direction, axis, float(delta), *map(float, g), *map(float, r), float(np.linalg.norm(r)),
                     float(moved), ok, reason)

    if world.dropped() or world.supported:
        why = "dropped in the first grasp" if world.dropped() else "the first pair never touched it"
        return record(False, why + (f" ({', '.join(grasp.unreached)} unreached)" if grasp.unreached else ""))
    P0 = world.object_pose()
    hand.execute(plan_posture(hand.state, params, "second pair grasps", **_grasp_changes(second, HOLD)),
                 "transfer", 0.0)
    release = CLEAR
    hand.execute(plan_posture(hand.state, params, "first pair releases", **_grasp_changes(first, release)),
                 "transfer", 0.0)
    world.advance(config.settle_s)
    P1 = world.object_pose()
    moved = float(np.linalg.norm(P1[:3, 3] - P0[:3, 3]))
    if world.dropped():
        return record(False, "dropped in the transfer", P0[:3, :3], P1[:3, :3], moved)
    touching = world.finger_posture().touching
    receivers = {f.name for f in world.description.fingers if f.actuator in second}
    if not receivers <= touching:
        return record(False, f"receiving fingers {sorted(receivers - touching)} lost contact", P0[:3, :3],
                      P1[:3, :3], moved)
    return record(True, "", P0[:3, :3], P1[:3, :3], moved)


def summarize(trials: list[Trial]) -> dict:
    """Per perturbed axis: mean and largest |change| of roll, pitch and yaw (rad) over the successful trials,
    successes; overall: successes, the implied rho (largest change norm over the successes) and its 90th
    percentile, beside the paper's."""
    ok = [t for t in trials if t.success]
    out: dict = {"per_axis": {}, "trials": len(trials), "successes": len(ok)}
    for axis in AXES:
        mine = [t for t in ok if t.axis == axis]
        rows = np.array([[t.reconf_roll_rad, t.reconf_pitch_rad, t.reconf_yaw_rad] for t in mine]).reshape(-1, 3)
        out["per_axis"][axis] = {
            "trials": sum(t.axis == axis for t in trials),
            "successes": len(mine),
            "mean_abs_change_rad": dict(zip(AXES, np.abs(rows).mean(axis=0) if len(rows) else [None] * 3,
                                            strict=True)),
            "max_abs_change_rad": dict(zip(AXES, np.abs(rows).max(axis=0) if len(rows) else [None] * 3,
                                           strict=True)),
        }
    norms = np.array([t.reconf_norm_rad for t in ok])
    all_rows = np.array([[t.reconf_roll_rad, t.reconf_pitch_rad, t.reconf_yaw_rad] for t in ok]).reshape(-1, 3)
    out["mean_abs_change_rad"] = dict(zip(AXES, np.abs(all_rows).mean(axis=0) if len(ok) else [None] * 3,
                                          strict=True))
    out["implied_rho_rad"] = float(norms.max()) if len(norms) else None
    out["p90_change_norm_rad"] = float(np.percentile(norms, 90)) if len(norms) else None
    out["paper"] = {"rho_rad": PAPER_RHO_RAD, "perturbation_max_rad": 0.5,
                    "finding": "roll changes little, yaw most; every regrasp succeeds"}
    out["failures"] = [{"index": t.index, "direction": t.direction, "axis": t.axis,
                        "perturbation_rad": t.perturbation_rad, "reason": t.reason} for t in trials if not t.success]
    return out


def plot(trials: list[Trial], summary: dict, path: Path) -> Path:
    """Reconfiguration (roll, pitch, yaw change) against the perturbation, one panel per perturbed axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 4.2), sharey=True)
    colours = {"roll": "tab:red", "pitch": "tab:green", "yaw": "tab:blue"}
    markers = {"pair_to_34": "o", "34_to_pair": "^"}
    rho = summary.get("implied_rho_rad")
    for ax, axis in zip(axes, AXES, strict=True):
        mine = [t for t in trials if t.axis == axis]
        for direction in DIRECTIONS:
            rows = sorted((t for t in mine if t.direction == direction and t.success), key=lambda t: t.perturbation_rad)
            x = [t.perturbation_rad for t in rows]
            for comp in AXES:
                y = [getattr(t, f"reconf_{comp}_rad") for t in rows]
                ax.plot(x, y, marker=markers[direction], color=colours[comp], ms=4, lw=0.8,
                        ls="-" if direction == "pair_to_34" else "--",
                        label=f"{comp} change, {direction.replace('_', ' ')}")
        fails = [t for t in mine if not t.success]
        if fails:
            ax.plot([t.perturbation_rad for t in fails], [0.0] * len(fails), "kx", ms=8, label="failed regrasp")
        for r, style, name in ((PAPER_RHO_RAD, ":", "paper rho"), (rho, "-.", "twin's implied rho")):
            if r is not None:
                ax.axhline(r, color="grey", ls=style, lw=1, label=name)
                ax.axhline(-r, color="grey", ls=style, lw=1)
        ax.set_title(f"perturbed about hand {'xyz'[AXES.index(axis)]} ({axis})")
        ax.set_xlabel("perturbation (rad)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("reconfiguration at the grasp transfer (rad)")
    handles, labels = axes[0].get_legend_handles_labels()
    uniq = dict(zip(labels, handles, strict=True))
    fig.legend(uniq.values(), uniq.keys(), loc="lower center", ncol=5, fontsize=7, frameon=False)
    n_ok, n = summary["successes"], summary["trials"]
    fig.suptitle(f"Safe-modes characterization on the physics twin: {n_ok}/{n} regrasps held; implied rho "
                 f"{rho if rho is None else round(rho, 3)} rad (paper {PAPER_RHO_RAD})", fontsize=10)
    fig.tight_layout(rect=(0, 0.12, 1, 0.95))
    return save_figure(fig, path)


def trials_csv(trials: list[Trial]) -> str:
    """The trials as CSV text (header from the record's fields)."""
    names = [f.name for f in dataclasses.fields(Trial)]
    lines = [",".join(names)]
    for t in trials:
        row = []
        for n in names:
            v = getattr(t, n)
            row.append(f"{v:.6g}" if isinstance(v, float) else str(v).replace(",", ";"))
        lines.append(",".join(row))
    return "\n".join(lines) + "\n"


def characterize(config: CharacterizeConfig, out: Path) -> dict:
    """Run every trial, write the CSV, the plot, the summary and the config under ``out``; returns the summary."""
    rng = np.random.default_rng(config.seed)
    trials: list[Trial] = []
    total = len(config.directions) * len(AXES) * config.trials
    for direction in config.directions:
        for axis in AXES:
            for delta in perturbations(config.trials, config.perturbation_max_rad, rng):
                t = run_trial(len(trials), direction, axis, float(delta), config, int(rng.integers(2 ** 31)))
                trials.append(t)
                status = "ok" if t.success else f"FAILED: {t.reason}"
                print(f"[{len(trials)}/{total}] {direction} {axis} {delta:+.3f} rad -> change "
                      f"roll {t.reconf_roll_rad:+.3f} pitch {t.reconf_pitch_rad:+.3f} yaw {t.reconf_yaw_rad:+.3f} "
                      f"rad, {status}", flush=True)
    summary = summarize(trials)
    summary["config"] = asdict(config)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "config.json", asdict(config))
    atomic_write_text(out / "trials.csv", trials_csv(trials))
    write_json(out / "summary.json", summary)
    plot(trials, summary, out / "reconfiguration.png")
    return summary


def main(argv: list[str] | None = None) -> int:
    """CLI: ``python -m hand.worlds.characterize --out DIR [--trials N --seed S --object cube]``."""
    p = argparse.ArgumentParser(prog="python -m hand.worlds.characterize", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument("--trials", type=int, default=CharacterizeConfig.trials,
                   help="trials per perturbed axis and transfer direction")
    p.add_argument("--seed", type=int, default=CharacterizeConfig.seed)
    p.add_argument("--object", default=CharacterizeConfig.object, help="builtin object or mesh path")
    p.add_argument("--max-rad", type=float, default=CharacterizeConfig.perturbation_max_rad,
                   help="largest perturbation (rad)")
    args = p.parse_args(argv)
    if args.trials < 1:
        raise InputError(f"--trials must be at least 1, got {args.trials}")
    if not 0.0 < args.max_rad <= math.pi / 2:
        raise InputError(f"--max-rad must be in (0, pi/2], got {args.max_rad}")
    config = CharacterizeConfig(trials=args.trials, seed=args.seed, object=args.object,
                                perturbation_max_rad=args.max_rad)
    s = characterize(config, args.out)
    mean = s["mean_abs_change_rad"]
    print(f"{s['successes']}/{s['trials']} regrasps held; mean |change| roll {mean['roll']:.3f}, pitch "
          f"{mean['pitch']:.3f}, yaw {mean['yaw']:.3f} rad; implied rho {s['implied_rho_rad']:.3f} rad "
          f"(paper {PAPER_RHO_RAD}); wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
