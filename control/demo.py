"""The closed-loop demo on a simulated hand and camera (``make demo``)::

    python -m control.demo --out runs/demo [--object cube] [--model models/cube] [--goal-rpy-deg R P Y]
                           [--seed N] [--tracker model|gt] [--world kinematic|physics] [--max-actions N]
                           [--config demo.toml]
                           [--set section.key=value ...]

A simulated Model Q (``--world kinematic``, the default and fast one: hand.worlds.kinematic; or ``--world
physics``: the MuJoCo twin, hand.worlds.physics, through control.loop.worlds; either driven by the gait library
through ModelQ as the servos are) holds the object; a simulated D415 (tracking.cameras.sim) renders it at 60 Hz;
all on one simulated clock (control.loop.runner); the trained tracker (``--tracker model``, models/<object>) or the
ground truth with 1.5 mm / 2 deg noise (``--tracker gt``, no rendering) gives poses; ObjectControl reorients the
object to the goal orientation (hand frame, extrinsic roll-pitch-yaw in degrees from ``--goal-rpy-deg``; the
default, 45 0 80, is 90 degrees from the start and needs both rotation modes) and then moves it to the goal
position (``goal_offset_mm`` from the start, over y and z, the axes the hand can translate along).

Writes into ``--out``: actions.csv, trajectory.csv (every tracked frame: true and tracked pose, errors,
state, timings), summary.json (status, actions, final rotation/translation error w.r.t. the goal by ground
truth, tracker accuracy vs ground truth, times), run_config.json, distance.png (distance to goal over time),
rpy.png (true vs tracked roll/pitch/yaw), action_log.png (ObjectControl's log) and contact_sheet.png
(camera frames with the tracked pose's outline and axes). Every file is written through a temporary name.

A config file (TOML) may hold the tables [demo], [sim], [runner], [object_control], [planner_costs]; the
command line overrides it. Errors in the input: one message, exit code 2.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import math
import sys
from dataclasses import dataclass
from itertools import zip_longest
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from qgait import validate
from qgait.config import build_dataclass, parse_override, read_config_file
from qgait.errors import InputError, run_cli
from qgait.io import atomic_write_text

if TYPE_CHECKING:
    from control.loop.runner import ClosedLoop, LoopResult

# The run's machinery (renderer, tracker, worlds, plots) is imported inside the functions that use it, so that
# --help and argument errors answer before those libraries load.

@dataclass(frozen=True)
class DemoConfig:
    """The demo's own settings: the object (a builtin name or a mesh file, with ``units``/``scale`` as
    synth_data.objects.mesh.load_model takes them; the model tracker uses its model card's), the model folder
    (default models/<object>; for a mesh file models/<file name without extension>), start and goal
    orientation (deg, hand frame, extrinsic x-y-z), goal position offset from the start (mm, hand frame; x is
    not controllable and left at 0), the object's centre height above the palm (m, raised if the object is
    too big; the kinematic world's), seed, tracker kind, action limit, contact-sheet size and the world
    (control.loop.worlds: "kinematic", the default and fast one, or "physics", the MuJoCo twin)."""

    object: str | None = None
    units: str | None = None
    scale: float | None = None
    model: str | None = None
    start_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    goal_rpy_deg: tuple[float, float, float] = (45.0, 0.0, 80.0)
    goal_offset_mm: tuple[float, float, float] = (0.0, 4.0, -4.0)
    object_height_m: float = 0.07
    palm_clearance_m: float = 0.012
    seed: int = 0
    tracker: str = "model"
    max_actions: int = 200
    sheet_frames: int = 8
    world: str = "kinematic"

    def __post_init__(self) -> None:
        for name in ("start_rpy_deg", "goal_rpy_deg", "goal_offset_mm"):
            v = tuple(float(x) for x in getattr(self, name))
            if len(v) != 3 or not all(math.isfinite(x) for x in v):
                raise ValueError(f"{name} must be 3 finite numbers, got {getattr(self, name)!r}")
            object.__setattr__(self, name, v)
        from control.loop.worlds import WORLDS

        if self.world not in WORLDS:
            raise ValueError(f"world must be one of {WORLDS}, got {self.world!r}")
        if self.tracker not in ("model", "gt"):
            raise ValueError(f"tracker must be 'model' or 'gt', got {self.tracker!r}")
        if int(self.max_actions) < 1:
            raise ValueError(f"max_actions must be >= 1, got {self.max_actions!r}")
        if not self.object_height_m > 0:
            raise ValueError(f"object_height_m must be positive, got {self.object_height_m!r}")

    @property
    def model_dir(self) -> Path:
        """The tracker's model folder."""
        return Path(self.model) if self.model else Path("models") / Path(self.object_name).stem

    @property
    def object_name(self) -> str:
        """The object given, else the cube (with the model tracker, None lets the model card say)."""
        return self.object or "cube"


def config_sections() -> dict[str, type]:
    """The tables a demo config may hold, each with its dataclass."""
    from control.core.object_control import ObjectControlConfig
    from control.core.so3plan import PlannerCosts
    from control.loop.runner import RunnerConfig
    from hand.worlds.kinematic import KinematicConfig

    return {"demo": DemoConfig, "sim": KinematicConfig, "runner": RunnerConfig,
            "object_control": ObjectControlConfig, "planner_costs": PlannerCosts}


def load_config(args: argparse.Namespace) -> dict:
    """The run's configs: defaults, then --config's tables, then --set overrides, then the demo flags; each
    layer read by qgait.config.build_dataclass (every key and type checked) and blamed by name in its errors:
    the file for its tables, ``--set`` for overrides, the flag itself for a flag."""
    sections = config_sections()
    raw: dict[str, dict] = read_config_file(args.config) if args.config is not None else {}
    where = str(args.config) if args.config is not None else "defaults"
    unknown = sorted(set(raw) - set(sections))
    if unknown:
        raise InputError(f"{where}: unknown table(s) {unknown}; known: {sorted(sections)}")
    overrides: dict[str, dict] = {}
    for text in args.set or []:
        section, key, value = parse_override(text)
        if section not in sections:
            raise InputError(f"--set {text!r}: unknown section {section!r}; known: {sorted(sections)}")
        overrides.setdefault(section, {})[key] = value
    cfgs = {}
    for name, cls in sections.items():
        cfg = build_dataclass(cls, raw.get(name, {}), source=where, section=name)
        if name in overrides:
            cfg = build_dataclass(cls, overrides[name], source="--set", section=name, base=cfg)
        cfgs[name] = cfg
    flags = {"object": args.object, "units": args.units, "model": args.model, "goal_rpy_deg": args.goal_rpy_deg,
             "seed": args.seed, "tracker": args.tracker, "max_actions": args.max_actions,
             "world": args.world}
    if args.goal_rpy_deg is not None:
        for v in args.goal_rpy_deg:
            validate.number(v, "--goal-rpy-deg")
    if args.seed is not None:
        validate.number(args.seed, "--seed", lo=0)
    if args.max_actions is not None:
        validate.number(args.max_actions, "--max-actions", lo=1)
    given = {k: v for k, v in flags.items() if v is not None}
    if given:
        cfgs["demo"] = build_dataclass(DemoConfig, given, source="flags", section="demo", base=cfgs["demo"])
    demo = cfgs["demo"]
    validate.number(demo.seed, f"{where}: [demo] seed", lo=0)  # numpy refuses negative seeds
    cfgs["runner"] = dataclasses.replace(cfgs["runner"], tracker=demo.tracker, seed=demo.seed)
    cfgs["object_control"] = dataclasses.replace(cfgs["object_control"], max_actions=demo.max_actions)
    if "planner_costs" not in raw and "planner_costs" not in overrides:
        cfgs["planner_costs"] = None  # none given: the hand's own speeds and strokes (control.loop.runner)
    cfgs["_T_center_given"] = "T_center" in {**raw.get("object_control", {}), **overrides.get("object_control", {})}
    return cfgs


def pose(rpy_deg, xyz_m) -> np.ndarray:
    """A 4x4 pose from extrinsic x-y-z angles (deg) and a position (m)."""
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", rpy_deg, degrees=True).as_matrix()
    T[:3, 3] = xyz_m
    return T


def build_loop(cfgs: dict):
    """World, camera, tracker and loop for a run, plus the start and goal poses and the object model.

    InputError (exit 2) for an unknown object or, with the model tracker, a missing or mismatched model.
    """
    from control.loop.runner import ClosedLoop
    from control.loop.worlds import make_world, physics_start_pose
    from qgait.clock import SimClock
    from synth_data.objects.mesh import load_model
    from synth_data.sensor.camera import load_camera
    from tracking.cameras.sim import SimCamera
    from tracking.runtime.model_card import load_object_for_card, read_card
    from tracking.runtime.resolve import resolve_object, tracker_inputs

    demo, runner = cfgs["demo"], cfgs["runner"]
    tracker = None
    if runner.tracker == "model":
        model_dir, mesh = tracker_inputs(demo.object_name, demo.model)
        weights = model_dir / "weights.pt"
        if not weights.is_file():
            raise InputError(f"{weights}: no trained tracker; run `python -m tracking.train --mesh {demo.object_name} "
                             f"--out {model_dir}` first, or use --tracker gt")
        import open3d as o3d

        from tracking.runtime.tracker import Tracker

        # registration while the track is lost would flood the terminal with Open3D's correspondence warnings
        o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
        # the object as the model folder stores it (its render mesh), or the mesh given, checked against the card
        tracker = Tracker(model_dir, load_camera().intrinsics, mesh=mesh)
        model = tracker.model
    else:
        resolved = resolve_object(demo.object_name)
        if resolved.kind == "model" and resolved.model_dir is not None:  # a model folder: the object it stores
            model = load_object_for_card(read_card(resolved.model_dir), resolved.model_dir)
        else:
            model = load_model(resolved.mesh or demo.object_name, units=demo.units, scale=demo.scale)
    clock = SimClock()
    if demo.world == "physics":  # the twin's own start: the experimenter holds the object at its grasp height
        T_start = physics_start_pose(model, demo.start_rpy_deg)
    else:
        centre_obj, radius = model.bounding_sphere
        height = max(demo.object_height_m, float(radius) + demo.palm_clearance_m)
        T_start = pose(demo.start_rpy_deg, [0.0, 0.0, height])
        T_start[:3, 3] -= T_start[:3, :3] @ centre_obj  # the object's centre at the nominal point
    made = make_world(demo.world, model, clock, seed=demo.seed, T0=T_start, sim_cfg=cfgs["sim"])
    world, T0 = made.world, made.T0  # on the physics world T0 is the settled grasp
    goal_xyz = T0[:3, 3] + np.array(demo.goal_offset_mm) * 1e-3 * np.array([0.0, 1.0, 1.0])
    T_goal = pose(demo.goal_rpy_deg, goal_xyz)
    camera = SimCamera(world, model, clock, seed=demo.seed)
    loop = ClosedLoop(world, clock, runner, camera=camera, tracker=tracker, gait_state=made.gait_state)
    if not cfgs.pop("_T_center_given", False):  # recovery returns the object to where it started
        cfgs["object_control"] = dataclasses.replace(cfgs["object_control"], T_center=tuple(T0[:3, 3].tolist()))
    return loop, T0, T_goal, model


def _csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    if rows:
        w = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    return buf.getvalue()


def _pose_cols(prefix: str, T: np.ndarray | None) -> dict:
    from scipy.spatial.transform import Rotation

    if T is None:
        return {f"{prefix}_{k}": "" for k in ("x_mm", "y_mm", "z_mm", "roll_deg", "pitch_deg", "yaw_deg")}
    rpy = Rotation.from_matrix(T[:3, :3]).as_euler("xyz", degrees=True)
    return {f"{prefix}_x_mm": f"{T[0, 3] * 1e3:.3f}", f"{prefix}_y_mm": f"{T[1, 3] * 1e3:.3f}",
            f"{prefix}_z_mm": f"{T[2, 3] * 1e3:.3f}", f"{prefix}_roll_deg": f"{rpy[0]:.3f}",
            f"{prefix}_pitch_deg": f"{rpy[1]:.3f}", f"{prefix}_yaw_deg": f"{rpy[2]:.3f}"}


def action_rows(res: LoopResult, world) -> list[dict]:
    """One row per action: the hand's record, the controller's, and the true distance to goal after it."""
    from control.loop.runner import final_errors

    rows = []
    for i, (c, s) in enumerate(zip_longest(res.control.log, res.actions)):
        row = {"index": i}
        if s is not None:
            err = final_errors(world.pose_at(s.t_start + s.duration_s), res.T_goal)
            row.update(t_start_s=f"{s.t_start:.4f}", duration_s=f"{s.duration_s:.4f}", mode=s.mode,
                       step=f"{s.step:.6f}", planned_by_gait=f"{s.planned:.6f}",
                       achieved_by_hand=f"{s.achieved:.6f}", gain=f"{s.gain:.4f}",
                       slip=int(s.slip), switches=";".join(s.switches), regrasp_jumps=s.jumps,
                       waypoints=s.waypoints, true_dist_R_deg=f"{err['rotation_deg']:.3f}",
                       true_dist_T_mm=f"{err['translation_yz_mm']:.3f}")
        if c is not None:
            row.update(phase=c.phase, sigma=f"{c.sigma:.6f}", observed=f"{c.observed:.6f}",
                       tracked_dist_R_deg=f"{math.degrees(c.dist_R):.3f}", tracked_dist_T_mm=f"{c.dist_T * 1e3:.3f}")
        rows.append(row)
    keys = list(dict.fromkeys(k for r in rows for k in r))
    return [{k: r.get(k, "") for k in keys} for r in rows]


def trajectory_rows(res: LoopResult) -> list[dict]:
    """One row per tracked frame: time, action, state, true and tracked pose, errors, timings."""
    from control.loop.runner import final_errors

    rows = []
    for f in res.frames:
        row = {"index": f.index, "t_s": f"{f.t:.4f}", "action": f.action, "state": f.state,
               "score": f"{f.score:.3f}", **_pose_cols("true", f.T_true), **_pose_cols("tracked", f.T_track)}
        if f.T_track is not None:
            e = final_errors(f.T_track, f.T_true)
            row["err_rotation_deg"] = f"{e['rotation_deg']:.3f}"
            row["err_translation_mm"] = f"{np.linalg.norm(f.T_track[:3, 3] - f.T_true[:3, 3]) * 1e3:.3f}"
        else:
            row["err_rotation_deg"] = row["err_translation_mm"] = ""
        g = final_errors(f.T_true, res.T_goal)
        row.update(true_dist_R_deg=f"{g['rotation_deg']:.3f}", true_dist_T_mm=f"{g['translation_yz_mm']:.3f}",
                   render_ms=f"{f.render_s * 1e3:.1f}", track_ms=f"{f.track_s * 1e3:.1f}", flags=";".join(f.flags))
        rows.append(row)
    return rows


def summary(res: LoopResult, cfgs: dict, T0: np.ndarray) -> dict:
    """The run's figures (see the module docstring)."""
    from control.loop.runner import final_errors, tracker_accuracy

    oc = cfgs["object_control"]
    true_err = final_errors(res.T_final_true, res.T_goal)
    n_frames = len(res.frames)
    rendered = sum(1 for f in res.frames if f.render_s > 0)
    modes: dict[str, int] = {}
    for a in res.actions:
        modes[a.mode] = modes.get(a.mode, 0) + 1
    tm = res.timings
    return {
        "status": res.control.status,
        "reason": res.control.reason,
        "world": cfgs["demo"].world,
        "saturations": [{"action": i, "mode": m, "sign": sg} for i, m, sg in res.control.saturations],
        "reached_by_ground_truth": bool(true_err["rotation_deg"] <= math.degrees(oc.tau_R)
                                        and true_err["translation_yz_mm"] <= oc.tau_T * 1e3),
        "actions": res.control.n_actions,
        "actions_by_mode": modes,
        "slips": sum(a.slip for a in res.actions),
        "regrasp_jumps": sum(a.jumps for a in res.actions),
        "start": {"rpy_deg": list(cfgs["demo"].start_rpy_deg), "position_mm": (T0[:3, 3] * 1e3).tolist()},
        "goal": {"rpy_deg": list(cfgs["demo"].goal_rpy_deg), "position_mm": (res.T_goal[:3, 3] * 1e3).tolist(),
                 "start_to_goal_deg": final_errors(T0, res.T_goal)["rotation_deg"]},
        "tolerances": {"tau_R_deg": math.degrees(oc.tau_R), "tau_T_mm": oc.tau_T * 1e3},
        "final_error_ground_truth": true_err,
        "final_error_tracked": {"rotation_deg": math.degrees(res.control.dist_R),
                                "translation_yz_mm": res.control.dist_T * 1e3},
        "tracker": {"kind": cfgs["runner"].tracker,
                    "model": str(cfgs["demo"].model_dir) if cfgs["runner"].tracker == "model" else None,
                    "accuracy_vs_ground_truth": tracker_accuracy(res.frames)},
        "time": {"simulated_s": res.sim_time_s, "wall_s": tm.get("wall_s"),
                 "simulated_s_per_wall_s": res.sim_time_s / tm["wall_s"] if tm.get("wall_s") else None,
                 "render_s": tm.get("render_s"),
                 "track_s": tm.get("track_s"), "control_and_sim_s": tm.get("control_s"), "frames_tracked": n_frames,
                 "frames_rendered": rendered,
                 "render_ms_per_frame": tm["render_s"] / rendered * 1e3 if rendered else None,
                 "track_ms_per_frame": tm["track_s"] / rendered * 1e3 if rendered else None},
    }


def write_plots(res: LoopResult, loop: ClosedLoop, model, cfgs: dict, out: Path, title: str) -> list[Path]:
    """distance.png, rpy.png, action_log.png and contact_sheet.png."""
    from control.loop import plots as demo_plots
    from control.loop.runner import final_errors
    from control.plots import plot_action_log

    world, oc = loop.world, cfgs["object_control"]
    by_time = {round(t, 9): T for t, T in res.trajectory}
    by_time.update({round(f.t, 9): f.T_true for f in res.frames})
    dense = sorted(by_time.items(), key=lambda item: item[0])
    t_true = np.array([t for t, _ in dense])
    T_true = np.stack([T for _, T in dense])
    with_pose = [f for f in res.frames if f.T_track is not None]
    t_track = np.array([f.t for f in with_pose])
    T_track = np.stack([f.T_track for f in with_pose]) if with_pose else np.zeros((0, 4, 4))
    spans = [(a.t_start, a.t_start + a.duration_s, a.mode) for a in res.actions]
    paths = [demo_plots.plot_distance(t_true, T_true, t_track, T_track, res.T_goal, spans, oc.tau_R, oc.tau_T,
                                      out / "distance.png", title),
             demo_plots.plot_rpy(t_true, T_true, t_track, T_track, res.T_goal, spans, out / "rpy.png", title),
             plot_action_log(res.control, oc, out / "action_log.png")]
    n = max(1, cfgs["demo"].sheet_frames)
    picks = sorted({int(round(i)) for i in np.linspace(0, len(res.frames) - 1, n)}) if res.frames else []
    cam = loop.camera
    tiles, labels = [], []
    for i in picks:
        f = res.frames[i]
        frame, truth = cam.render_state(f.index, world.pose_at(f.t), world.posture_at(f.t))
        T_draw = f.T_track if f.T_track is not None else None
        rgb = frame.rgb
        if T_draw is not None:
            rgb = demo_plots.draw_pose(rgb, model, loop.T_cam_hand @ T_draw, cam.intrinsics)
        c_cam = truth.T_cam_obj[:3, :3] @ model.bounding_sphere[0] + truth.T_cam_obj[:3, 3]
        tiles.append(demo_plots.crop_around(rgb, cam.intrinsics.project(c_cam[None])[0], 200, 280))
        err = final_errors(f.T_track, f.T_true) if f.T_track is not None else None
        acc = f"err {err['rotation_deg']:.1f} deg {np.linalg.norm(f.T_track[:3, 3] - f.T_true[:3, 3]) * 1e3:.1f} mm" \
            if err else "no pose"
        doing = f"action {f.action} {res.actions[f.action].mode}" if 0 <= f.action < len(res.actions) else "still"
        labels.append(f"t {f.t:.2f} s  frame {f.index}  {f.state}\n{doing}  {acc}")
    if tiles:
        paths.append(demo_plots.contact_sheet(tiles, labels, out / "contact_sheet.png"))
    return paths


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m control.demo", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help="output folder (created; files in it are replaced)")
    p.add_argument("--object", default=None, help="builtin object name or mesh path (default: cube, or the "
                                                   "object of --model's card)")
    p.add_argument("--units", default=None, help="units of a mesh file (mm, cm, m) for --tracker gt; the model "
                                                  "tracker takes them from its model card")
    p.add_argument("--model", default=None, help="tracker model folder (default: models/<object>)")
    p.add_argument("--goal-rpy-deg", type=float, nargs=3, metavar=("R", "P", "Y"), default=None,
                   help="goal orientation, hand frame, extrinsic x-y-z degrees (default: 45 0 80)")
    p.add_argument("--seed", type=int, default=None, help="seed of the simulated world and camera (default 0)")
    p.add_argument("--tracker", choices=("model", "gt"), default=None,
                   help="trained tracker on rendered frames (default) or noisy ground truth without rendering")
    p.add_argument("--world", default=None,
                   help="the kinematic world (default, fast) or the MuJoCo physics twin (slower, about real time)")
    p.add_argument("--max-actions", type=int, default=None, help="stop after this many actions (default 200)")
    p.add_argument("--config", type=Path, default=None, help="TOML file with [demo] [sim] [runner] "
                                                              "[object_control] [planner_costs] tables")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="override one config value")
    p.add_argument("--quiet", action="store_true", help="print only the result line")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Run the demo; returns 0 when the goal was reached (by ground truth), 1 when not, 2 on a bad input."""
    args = _parse_args(argv)
    from control.loop.runner import costs_from_hand, final_errors

    cfgs = load_config(args)
    out: Path = args.out
    validate.output_folder(out)
    loop, T0, T_goal, model = build_loop(cfgs)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"{out}: cannot create the output folder ({e.strerror}); choose another --out") from None
    costs = cfgs["planner_costs"] or costs_from_hand(loop.world.description)
    cfgs["planner_costs"] = costs
    if not args.quiet:
        print(f"demo: {model.name}, tracker {cfgs['runner'].tracker}, goal rpy "
              f"{cfgs['demo'].goal_rpy_deg} deg ({final_errors(T0, T_goal)['rotation_deg']:.1f} deg away)", flush=True)
    from qgait.progress import progress as progress_bar

    # a bar on a terminal; in a log one plain line every 10 actions
    with progress_bar(total=cfgs["demo"].max_actions, unit="action", desc="closed loop", every=10,
                      enabled=not args.quiet) as bar:
        def progress(rec, frame) -> None:
            if frame is not None:
                err = final_errors(frame.T_true, T_goal)
                bar.set_postfix(mode=rec.action.mode, to_goal=f"{err['rotation_deg']:.1f} deg "
                                f"{err['translation_yz_mm']:.1f} mm", tracker=frame.state)
            bar.update(1)

        loop.on_action = progress
        res = loop.run(T_goal, cfgs["object_control"], costs)
    s = summary(res, cfgs, T0)
    title = (f"{model.name}, {cfgs['runner'].tracker} tracker: {s['status']} after {s['actions']} actions, "
             f"{res.sim_time_s:.1f} s")
    run_config = {name: dataclasses.asdict(c) for name, c in cfgs.items()}
    run_config["camera"] = {"T_cam_hand": loop.T_cam_hand.tolist(), "seed": cfgs["demo"].seed,
                            "intrinsics": dataclasses.asdict(loop.camera.intrinsics)}
    run_config["argv"] = sys.argv[1:] if argv is None else list(argv)
    atomic_write_text(out / "run_config.json", json.dumps(run_config, indent=1, default=str) + "\n")
    atomic_write_text(out / "actions.csv", _csv(action_rows(res, loop.world)))
    atomic_write_text(out / "trajectory.csv", _csv(trajectory_rows(res)))
    write_plots(res, loop, model, cfgs, out, title)
    atomic_write_text(out / "summary.json", json.dumps(s, indent=1) + "\n")
    e = s["final_error_ground_truth"]
    acc = s["tracker"]["accuracy_vs_ground_truth"]
    print(f"demo: {s['status']} ({'reached' if s['reached_by_ground_truth'] else 'NOT reached'} by ground truth) "
          f"after {s['actions']} actions, {res.sim_time_s:.1f} s simulated, {res.timings['wall_s']:.1f} s wall; "
          f"final error {e['rotation_deg']:.2f} deg, {e['translation_yz_mm']:.2f} mm; tracker "
          f"{acc.get('rotation_deg', {}).get('median', float('nan')):.2f} deg / "
          f"{acc.get('translation_mm', {}).get('median', float('nan')):.2f} mm median error; wrote {out}")
    return 0 if s["reached_by_ground_truth"] and s["status"] == "reached" else 1


if __name__ == "__main__":
    sys.exit(run_cli(main))
