"""The closed loop on wall-clock time: tracker, ObjectControl and the Model Q's Dynamixel driver together::

    python -m control.run --camera sim --emulator --goal B                 # a full dry run of the hardware path
    python -m control.run --camera playback rec.db3 --emulator --init pose.txt
    python -m control.run --camera realsense [--serial S] --port /dev/ttyUSB0 [--baud B] --init pose.txt --goal B
    python -m control.run --sim --goal-rpy-deg 45 0 80                     # simulated time: control.demo

A PoseStream thread tracks every camera frame at the camera's rate; ObjectControl (in the main thread) reads the
latest estimate with its time, refuses stale ones (``object_control.max_pose_age_s``) and sends mode actions
through the Hand port to ModelQ on the Dynamixel driver (hand.driver.dynamixel), whose achieved motion is measured
from Present Position. While ObjectControl waits for poses a keep-alive thread reads the bus at least every
``--keepalive-s`` (the servos' Bus Watchdog stops them otherwise). ``--emulator`` starts the project's servo-bus
emulator on a pty, coupled to a kinematic world (hand.worlds.emulated) that moves the object with the emulated
servos; ``--camera sim`` renders that world: the same driver, executor and controller code as on a real hand, at
wall-clock pace. ``--tracker gt`` (sim only) replaces the trained tracker by the world's true pose with 1.5 mm /
2 deg noise, rendering nothing. With the trained tracker the sim camera renders in a child process
(``--sim-render process``, tracking.cameras.sim_process) or in a thread of this one (``--sim-render thread``).

Goals: ``--goal-rpy-deg R P Y`` (hand frame, extrinsic x-y-z), a cube face (``--goal B``: face B toward the camera,
its letter upright, from the builtin cube's letter table), a sequence (``--goal F,A,B,C,D,E,F``, each from where
the last left the object; faces and ``R:P:Y`` triples may be mixed) and a final translation from the start
position (``--translate-y -0.018`` / ``--translate-z``, m). The default goal is control.demo's (45 0 80 and its
offset); with ``--goal``/``--goal-rpy-deg`` given, the position goal is the start position plus the translation.

Writes into ``--out`` (default runs/run/<time>) what control.demo writes (run_config.json, actions.csv,
trajectory.csv, summary.json, and with a simulated camera its plots), plus poses.csv (the stream's pose log).
The summary says why the run ended (``ended_by``: reached, stalled, timeout, lost_tracking, hand_fault, or the
signal: SIGINT, SIGTERM, SIGHUP) and carries the real-time figures (``realtime``: frames tracked per second,
frames dropped, pose age at the controller, bus polls per second, CPU time per thread; ``realtime.pace``: whether
the wall-clock targets of control.loop.pace.REALTIME_TARGETS were met). On every way out the
hand is left in its safe state (the driver's close()) and the run folder is written up to that point.

Dry-run fault injection (``--emulator`` only): ``--inject occlude@T`` (the camera sees nothing from T s on: a lost
track), ``--inject occlude@T+D`` (nothing for D s from T s: a track lost and found again, ObjectControl waiting up to
``object_control.reacquire_s``), ``--inject hardware-error:ID@T`` (servo ID raises an overload error at T s),
``--inject overheat:ID@T``.
Exit codes: 0 the goal(s) reached, 1 not reached, 2 a bad input or a hand fault before motion, 128 + the signal.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from control.loop.dryrun import CpuMeter, KeptAliveBus, TimedSource, TruthTracker, occluded_after, truth_frames
from control.loop.goals import face_rotation, goal_poses, parse_goals
from control.loop.pace import camera_cpu, decision_ages, pace_verdict, realtime_figures, source_ages
from qgait.errors import InputError, run_cli

FAULT_BITS = {"hardware-error": 0x20, "overheat": None}  # 0x20: overload error (XM430 Hardware Error Status)
ENDED_BY_SIGNAL = ("SIGINT", "SIGTERM", "SIGHUP")
class Interrupted(BaseException):  # noqa: N818 -- a signal, like KeyboardInterrupt
    """SIGINT, SIGTERM or SIGHUP arrived: unwind so the driver's close() applies the safe state."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)


def _raise_interrupted(signum: int, _frame) -> None:
    raise Interrupted(signum)


@dataclass
class _Status:
    """The live status line: one rewritten line on a terminal, plain lines otherwise."""

    quiet: bool
    tty: bool
    last: float = 0.0
    width: int = 0

    def show(self, text: str, force: bool = False) -> None:
        if self.quiet:
            return
        now = time.monotonic()
        if not force and now - self.last < (0.25 if self.tty else 2.0):
            return
        self.last = now
        if self.tty:
            print("\r" + text.ljust(self.width), end="", flush=True)
            self.width = len(text)
        else:
            print(text, flush=True)

    def done(self) -> None:
        if self.tty and not self.quiet and self.width:
            print()


# ------------------------------------------------------------------------------------------------- CLI
def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m control.run", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=None, help="output folder (default runs/run/<time>)")
    p.add_argument("--camera", nargs="+", metavar="KIND", default=None,
                   help="sim | playback FILE.db3 | realsense (default sim)")
    p.add_argument("--serial", default=None, help="RealSense serial number (--camera realsense)")
    p.add_argument("--sim-render", choices=("process", "thread"), default="process",
                   help="where the sim camera renders for the trained tracker: a child process (default, beside the "
                        "tracker) or a thread of this process")
    hand = p.add_mutually_exclusive_group()
    hand.add_argument("--port", default=None, help="serial device of the Model Q's Dynamixel bus, e.g. /dev/ttyUSB0")
    hand.add_argument("--emulator", action="store_true", help="the servo-bus emulator coupled to the simulated world")
    hand.add_argument("--sim", action="store_true", help="the simulated-time loop of control.demo instead")
    p.add_argument("--baud", type=int, default=None, help="bus baud rate (default from the hand's parameter file)")
    p.add_argument("--params", default=None, help="hand parameter file (default hand/modelq_params.toml)")
    p.add_argument("--safe-state", choices=("hold", "torque_off"), default=None, help="the hand's state on exit")
    p.add_argument("--object", default=None, help="builtin object name or mesh path (default: cube)")
    p.add_argument("--units", default=None, help="units of a mesh file (mm, cm, m) for --tracker gt")
    p.add_argument("--model", default=None, help="tracker model folder (default: models/<object>)")
    p.add_argument("--tracker", choices=("model", "gt"), default=None,
                   help="trained tracker (default) or, with --camera sim, the noisy true pose")
    p.add_argument("--init", default=None, help="first pose for a real camera: a 4x4 T_cam_obj file or a pose log "
                                                "(default: registration); the sim camera starts at the true pose")
    p.add_argument("--goal", default=None, help="cube face(s) toward the camera, e.g. B or F,A,B,C,D,E,F "
                                                "(R:P:Y degree triples may be mixed in)")
    p.add_argument("--goal-rpy-deg", type=float, nargs=3, metavar=("R", "P", "Y"), default=None,
                   help="goal orientation, hand frame, extrinsic x-y-z degrees (default: 45 0 80)")
    p.add_argument("--translate-y", type=float, default=None, help="final translation along hand y (m)")
    p.add_argument("--translate-z", type=float, default=None, help="final translation along hand z (m)")
    p.add_argument("--seed", type=int, default=None, help="seed of the simulated world, camera and noise")
    p.add_argument("--max-actions", type=int, default=None, help="stop after this many actions per goal")
    p.add_argument("--keepalive-s", type=float, default=0.05, help="longest quiet time on the bus (s)")
    p.add_argument("--inject", action="append", default=[], metavar="KIND[:ID]@T",
                   help="dry-run fault (--emulator): occlude@T, occlude@T+D, hardware-error:ID@T, overheat:ID@T "
                        "(T, D s)")
    p.add_argument("--config", type=Path, default=None, help="TOML file with [demo] [sim] [runner] "
                                                              "[object_control] [planner_costs] tables")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="override one config value")
    p.add_argument("--viz", action="store_true", help="3D view in rerun (needs rerun-sdk): OUT/run.rrd")
    p.add_argument("--quiet", action="store_true", help="print only the result line")
    return p.parse_args(argv)


def _sim(args: argparse.Namespace, argv: list[str] | None) -> int:
    """``--sim``: control.demo with the flags it shares."""
    from control import demo

    if args.camera not in (None, ["sim"]) or args.inject or args.viz or args.init:
        raise InputError("--sim runs the simulated-time demo: it takes no --camera other than sim, no --inject, "
                         "--init or --viz")
    goals = parse_goals(args.goal, args.goal_rpy_deg)
    if len(goals) > 1:
        raise InputError("--sim runs one goal (control.demo); for a sequence use --camera sim --emulator")
    out = args.out or Path("runs/run") / time.strftime("%Y%m%d-%H%M%S")
    dv = ["--out", str(out)]
    for flag, v in (("--object", args.object), ("--units", args.units), ("--model", args.model),
                    ("--seed", args.seed), ("--tracker", args.tracker), ("--max-actions", args.max_actions),
                    ("--config", args.config)):
        if v is not None:
            dv += [flag, str(v)]
    if goals:
        kind, value = goals[0]
        if kind == "face":
            from synth_data.objects.mesh import load_model
            from synth_data.sensor.camera import load_camera

            R = face_rotation(value, load_model(args.object or "cube"), load_camera().T_cam_hand)
            value = Rotation.from_matrix(R).as_euler("xyz", degrees=True)
        dv += ["--goal-rpy-deg", *(f"{v:.6f}" for v in value)]
    for s in args.set or []:
        dv += ["--set", s]
    if goals or args.translate_y is not None or args.translate_z is not None:
        ty, tz = (args.translate_y or 0.0) * 1e3, (args.translate_z or 0.0) * 1e3
        dv += ["--set", f"demo.goal_offset_mm=[0.0, {ty}, {tz}]"]
    if args.quiet:
        dv.append("--quiet")
    return demo.main(dv)


def _injections(items: list[str]) -> list[tuple[str, int | None, float, float]]:
    """(kind, servo ID or None, from T s, for D s) of each --inject item (D infinite unless occlude@T+D)."""
    out = []
    usage = "write occlude@T, occlude@T+D, hardware-error:ID@T or overheat:ID@T (T, D seconds)"
    for text in items:
        head, _, t = text.partition("@")
        kind, _, sid = head.partition(":")
        t, plus, d = t.partition("+")
        try:
            t_s, d_s = float(t), float(d) if plus else math.inf
            servo = int(sid) if sid else None
        except ValueError:
            raise InputError(f"--inject {text!r}: {usage}") from None
        if not (math.isfinite(t_s) and d_s > 0) or plus and kind != "occlude":
            raise InputError(f"--inject {text!r}: {usage}")
        if kind == "occlude" and servo is None or kind in FAULT_BITS and servo is not None:
            out.append((kind, servo, t_s, d_s))
        else:
            raise InputError(f"--inject {text!r}: {usage}")
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the loop; 0 when every goal was reached, 1 when not, 2 on a bad input, 128 + signal when interrupted."""
    args = _parse_args(argv)
    if args.sim:
        return _sim(args, argv)
    return _realtime(args, argv)


def _realtime(args: argparse.Namespace, argv: list[str] | None) -> int:  # noqa: C901 -- the one wiring place
    from control import demo
    from control.core.object_control import ControlResult
    from control.loop.hand import ModelQHand
    from control.loop.realtime import RealtimeLoop, StreamPoseSource, reach_check
    from control.loop.runner import ActionRow, FrameRecord, LoopResult, costs_from_hand, final_errors
    from hand.faults import HandFault
    from hand.modelq.description import DEFAULT_PARAMS_PATH, load_description
    from qgait.clock import WallClock
    from qgait.io import atomic_write_text

    camera_kind = (args.camera or ["sim"])[0]
    if camera_kind not in ("sim", "playback", "realsense"):
        raise InputError(f"--camera {camera_kind!r}: use sim, playback FILE.db3 or realsense")
    if camera_kind == "playback" and len(args.camera) != 2:
        raise InputError("--camera playback needs a recording: --camera playback FILE.db3")
    if not args.emulator and args.port is None:
        raise InputError("say which hand: --port /dev/ttyUSB0 (a real Model Q), --emulator (the dry run) or --sim")
    if camera_kind == "sim" and not args.emulator:
        raise InputError("--camera sim renders the simulated world: use it with --emulator (a real hand is not in "
                         "the simulated picture)")
    injections = _injections(args.inject)
    if injections and not args.emulator:
        raise InputError("--inject is for the dry run: use it with --emulator")
    if any(k == "occlude" for k, _, _, _ in injections) and camera_kind != "sim":
        raise InputError("--inject occlude needs --camera sim")
    tracker_kind = args.tracker or "model"
    if tracker_kind == "gt" and camera_kind != "sim":
        raise InputError("--tracker gt needs --camera sim (the true pose comes from the simulated world)")
    if not args.keepalive_s > 0:
        raise InputError(f"--keepalive-s {args.keepalive_s}: give a positive number of seconds")
    ns = argparse.Namespace(config=args.config, set=args.set, object=args.object, units=args.units, model=args.model,
                            goal_rpy_deg=None, seed=args.seed, tracker=tracker_kind, max_actions=args.max_actions,
                            world="kinematic")  # the emulator drives the kinematic world
    cfgs = demo.load_config(ns)
    dcfg, oc = cfgs["demo"], cfgs["object_control"]
    params_path = Path(args.params) if args.params else DEFAULT_PARAMS_PATH
    try:
        desc = load_description(params_path, baudrate=args.baud, safe_state=args.safe_state)
    except (OSError, ValueError) as exc:
        raise InputError(f"parameter file {params_path}: {exc}") from None
    if args.emulator:  # the emulator shares this machine's cores with the host (a real bus does not) and may
        # answer late when they are busy: the dry run retries more before it calls a servo lost
        desc = dataclasses.replace(desc, servo=dataclasses.replace(desc.servo, retries=max(desc.servo.retries, 10),
                                                                   retry_wait_s=max(desc.servo.retry_wait_s, 0.02)))
    goals_spec = parse_goals(args.goal, args.goal_rpy_deg)
    translate = ((args.translate_y or 0.0) * 1e3, (args.translate_z or 0.0) * 1e3)
    reach_y = desc.gait.trans_y_max_m
    if abs(translate[0]) > reach_y * 1e3 + 1e-9:
        raise InputError(f"--translate-y {args.translate_y:g}: beyond the hand's reach along y (trans_y_max_m = "
                         f"{reach_y:g} m in {params_path}); give at most {reach_y:g} m either way")
    out: Path = args.out or Path("runs/run") / time.strftime("%Y%m%d-%H%M%S")
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder; choose another --out")

    # ---- the object, its tracker and the camera's calibration
    from synth_data.objects.mesh import load_model
    from synth_data.scene.motion import SequenceConfig

    tracker = None
    if tracker_kind == "model":
        weights = dcfg.model_dir / "weights.pt"
        if not weights.is_file():
            raise InputError(f"{weights}: no trained tracker; run `python -m tracking.train --mesh "
                             f"{dcfg.object_name} --out {dcfg.model_dir}` first, or use --tracker gt")
        import open3d as o3d

        from tracking.runtime.tracker import Tracker

        o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
        tracker = Tracker(dcfg.model_dir, SequenceConfig().intrinsics if camera_kind == "sim" else None,
                          mesh=dcfg.object)
        model = tracker.model
    else:
        model = load_model(dcfg.object_name, units=dcfg.units, scale=dcfg.scale)
    centre_obj, radius = model.bounding_sphere
    height = max(dcfg.object_height_m, float(radius) + dcfg.palm_clearance_m)
    T0 = demo.pose(dcfg.start_rpy_deg, [0.0, 0.0, height])
    T0[:3, 3] -= T0[:3, :3] @ centre_obj
    if not cfgs.pop("_T_center_given", False):  # recovery returns the object to where it started
        oc = dataclasses.replace(oc, T_center=tuple(T0[:3, 3].tolist()))
    # ---- world, camera, hand
    clock = WallClock()
    world = None
    if args.emulator:
        from hand.worlds.emulated import EmulatedWorld

        world = EmulatedWorld(T0, np.random.default_rng([dcfg.seed, 11]), desc, centre_obj=centre_obj,
                              seed=dcfg.seed)
    camera, frames, first_pose = None, None, None
    init_source = None  # where the first pose comes from (tracking.runtime.kalman.INIT_SOURCES): the filter's start
    frame_times_on_clock = False
    fps = cfgs["runner"].fps_hz
    if camera_kind == "sim":
        from tracking.cameras.sim import SimCamera

        # the wall-clock camera: only the changing window rendered, a frame ahead of the tracker, in a child process
        # (--sim-render process) or a thread of this one
        camera = SimCamera(world, model, world.clock, seed=dcfg.seed, realtime=tracker_kind == "model",
                           render=args.sim_render)
        T_cam_hand = camera.T_cam_hand
        fps = camera.fps_hz
        frame_times_on_clock = True
        if tracker_kind == "gt":
            r = cfgs["runner"]
            tracker = TruthTracker(world, T_cam_hand, model, r.gt_noise_t, r.gt_noise_R, dcfg.seed)
        first_pose = T_cam_hand @ T0
        init_source = "ground_truth" if tracker_kind == "model" else None
    else:
        from synth_data.sensor.camera import load_camera
        from tracking.cameras.realsense import PlaybackCamera, RealSenseCamera
        from tracking.run import read_pose_file

        T_cam_hand = load_camera().T_cam_hand
        camera = (PlaybackCamera(args.camera[1], realtime=True) if camera_kind == "playback"
                  else RealSenseCamera(serial=args.serial))
        if args.init and args.init != "registration":
            first_pose = read_pose_file(Path(args.init))
            init_source = "pose_file"
    if not goals_spec and not any(translate):  # control.demo's default goal
        goals = [("rpy " + " ".join(f"{v:g}" for v in dcfg.goal_rpy_deg),
                  demo.pose(dcfg.goal_rpy_deg, T0[:3, 3] + np.array(dcfg.goal_offset_mm) * 1e-3 * [0, 1, 1]))]
    else:  # faces as this camera sees them
        goals = goal_poses(goals_spec, model, T_cam_hand, T0, translate)
    if tracker_kind == "model":  # a pose beyond the hand's reach is no grasp: a bad frame, no re-initialization
        tracker.plausible = reach_check(desc.within_reach, T_cam_hand, centre_obj, float(radius))

    viz = None
    if args.viz:
        from tracking.run import _rerun_logger

        viz = _rerun_logger(tracker, out / "run.rrd")

    out.mkdir(parents=True, exist_ok=True)
    status = _Status(args.quiet, sys.stdout.isatty())
    cpu = CpuMeter()
    cpu.name("controller+driver", threading.get_native_id())
    frames_rec: list[FrameRecord] = []
    t_origin = clock.now()
    render_cpu = [0.0]
    hand_ref: list = [None]

    def on_estimate(est) -> None:
        cpu.report_own("tracker thread" if camera_kind == "sim" and tracker_kind == "model" else
                       "tracker thread (frames + tracker)")
        T_hand = np.linalg.inv(T_cam_hand) @ est.T_cam_obj
        T_true = world.pose_at(est.t) if (world is not None and camera_kind == "sim") else T_hand
        active = hand_ref[0].active if hand_ref[0] is not None else -1
        frames_rec.append(FrameRecord(int(est.frame_index), float(est.t) - t_origin if frame_times_on_clock
                                      else clock.now() - t_origin, active, T_true,
                                      None if est.state == "lost" else T_hand, est.state, float(est.score),
                                      tuple(est.flags), 0.0, float(sum(est.timings.values())) if est.timings else 0.0))
        if viz is not None:
            viz(est)
        if status.tty:
            status.show(line())

    def timed_frames(source):
        it = iter(source)
        while True:
            t0 = time.thread_time()
            try:
                f = next(it)
            except StopIteration:
                return
            render_cpu[0] += time.thread_time() - t0
            yield f

    if camera_kind == "sim":
        if tracker_kind == "gt":
            from tracking.cameras.base import FrameStats

            camera.stats = FrameStats()  # the placeholder frames' count; nothing is rendered
            frames = truth_frames(world.clock, fps, camera.stats)
        else:
            frames = camera.frames()
    else:
        frames = camera.frames()
    for kind, _, t_s, d_s in injections:
        if kind == "occlude":
            frames = occluded_after(frames, t_origin + t_s, d_s)
    frames = timed_frames(frames)

    old = {sig: signal.signal(sig, _raise_interrupted) for sig in (signal.SIGTERM, signal.SIGHUP, signal.SIGINT)}
    ended_by, error, results = None, None, []
    backend = bus = modelq_hand = stream = source = cpu_s = loop = None
    port = args.port
    report = None
    goal_log: list[dict] = []

    def line() -> str:
        h = modelq_hand
        n = len(h.records) if h is not None else 0
        f = frames_rec[-1] if frames_rec else None
        rate = stream.stats.frames / max(clock.now() - t_origin, 1e-9) if stream is not None else 0.0
        polls = len(bus.polls) if bus is not None else 0
        to_goal = ""
        if f is not None and f.T_track is not None:
            e = final_errors(f.T_track, goals[min(len(goal_log), len(goals) - 1)][1])
            to_goal = f" | to goal {e['rotation_deg']:5.1f} deg {e['translation_yz_mm']:4.1f} mm (tracked)"
        last = f" | {h.records[-1].action.mode}" if n else ""
        return (f"t {clock.now() - t_origin:6.1f} s | goal {min(len(goal_log) + 1, len(goals))}/{len(goals)} | "
                f"actions {n}{last}{to_goal} | tracker {f.state if f else '-'} {rate:4.1f} Hz | bus {polls} polls")

    try:
        try:
            if world is not None:
                port = world.start()
                cpu.name("emulator", world.bus._thread.native_id if world.bus._thread else None)
                cpu.name("emulated world", world._thread.native_id if world._thread else None)
            else:
                port = args.port
            from hand.driver.dynamixel import DynamixelHand
            from hand.modelq.executor import ModelQ
            from tracking.runtime.stream import PoseStream

            backend = DynamixelHand(desc, port)
            injected = []
            with backend:
                bus = KeptAliveBus(backend, args.keepalive_s)
                bus.start()
                try:
                    cpu.name("bus keep-alive", bus._thread.native_id)
                    modelq = ModelQ(bus, desc, clock=clock)
                    modelq.sync_rotary_from_backend()

                    def on_action(rec) -> None:
                        status.show(line(), force=True)

                    modelq_hand = ModelQHand(modelq, on_action=on_action)
                    hand_ref[0] = modelq_hand
                    if getattr(camera, "process", None) is not None:  # the render child's start is not loop time
                        camera.process.wait_ready()
                    stream = PoseStream(frames, tracker, first_pose=first_pose, log_path=out / "poses.csv", rate_hz=fps,
                                        on_estimate=on_estimate, init_source=init_source)
                    source = TimedSource(StreamPoseSource(stream, T_cam_hand, clock, frame_times_on_clock), clock)
                    loop = RealtimeLoop(stream, modelq_hand, T_cam_hand, clock, source=source)
                    for kind, servo, t_s, _ in injections:
                        if kind in FAULT_BITS:
                            def fire(kind=kind, servo=servo) -> None:
                                if kind == "overheat":
                                    world.bus.set_temperature(servo, 90.0)
                                else:
                                    world.bus.set_hardware_error(servo, FAULT_BITS[kind])
                            timer = threading.Timer(max(0.0, t_origin + t_s - clock.now()), fire)
                            timer.daemon = True
                            timer.start()
                            injected.append(timer)
                    costs = cfgs["planner_costs"] or costs_from_hand(desc)
                    cfgs["planner_costs"] = costs

                    def on_goal(k, res) -> None:
                        goal_log.append({"goal": goals[k][0], "status": res.status, "reason": res.reason,
                                         "actions": res.n_actions, "elapsed_s": res.elapsed_s})

                    if not args.quiet:
                        print(f"run: {model.name}, tracker {tracker_kind}, camera {camera_kind}, hand "
                              f"{'emulator' if args.emulator else port} at {backend.bus.baudrate} baud; goal "
                              f"{' -> '.join(g[0] for g in goals)}", flush=True)
                    results = loop.run_goals([g[1] for g in goals], oc, costs, on_goal=on_goal)
                finally:  # the keep-alive stops before the driver's close() applies the safe state
                    cpu_s = cpu.read()  # before the threads end
                    if getattr(camera, "rendered", 0) and camera.realtime:
                        cpu_s.update(camera_cpu(camera))
                    for timer in injected:
                        timer.cancel()
                    bus.stop()
        except Interrupted as exc:
            ended_by = signal.Signals(exc.signum).name
        except KeyboardInterrupt:
            ended_by = "SIGINT"
        except HandFault as exc:
            error = str(exc)
            ended_by = "hand_fault"
        finally:
            if cpu_s is None:
                cpu_s = cpu.read()
            if getattr(camera, "rendered", 0) and camera.realtime:  # rendered in its own thread
                render_cpu[0] = camera.render_cpu_s
            if bus is not None:
                bus.stop()
            if backend is not None:
                backend.close()  # idempotent: the safe state was applied by the context manager's exit
                report = backend.last_safe_state
            if stream is not None:
                stream.stop()
            if world is not None:
                world.stop()
            if camera is not None:
                camera.close()
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
    status.done()
    if stream is None and error is not None:  # nothing ran: the hand refused at connect
        raise InputError(error if str(port) in error else f"{port}: {error}")

    # ---- the run folder
    with contextlib_suppress_signals():
        wall = clock.now() - t_origin
        if ended_by is None:
            ended_by = results[-1].status if results else "no_result"
        log = tuple(r for res in results for r in res.log)
        last = results[-1] if results else None
        if ended_by in ENDED_BY_SIGNAL or last is None:
            reason = f"interrupted by {ended_by}" if ended_by in ENDED_BY_SIGNAL else (error or "no result")
            control = ControlResult(ended_by, reason, log, wall, None)
        else:
            control = dataclasses.replace(last, log=log)
        recs = modelq_hand.records if modelq_hand is not None else []
        actions = [ActionRow(r.index, r.t_start - t_origin, r.outcome.duration_s, r.action.mode, r.action.step,
                             r.result.planned if r.result is not None else math.nan, r.outcome.achieved, math.nan,
                             False, tuple(s.kind for s in r.result.contact_switches) if r.result else (), 0,
                             r.result.waypoints_sent if r.result else 0) for r in recs]
        truth = world is not None and camera_kind == "sim"
        shifted = _Shifted(world, t_origin) if world is not None else None
        T_final = (shifted.pose_at(wall) if truth else
                   (frames_rec[-1].T_track if frames_rec and frames_rec[-1].T_track is not None else T0))
        trajectory: list = []  # the frames carry the true pose at 60 Hz; the follower's keyframes are too dense
        stats = stream.stats if stream is not None else None
        timings = {"wall_s": wall, "render_s": render_cpu[0], "track_s": float(sum(stats.latencies)) if stats else 0.0}
        timings["control_s"] = max(0.0, wall - timings["render_s"] - timings["track_s"])
        T_goal = goals[min(len(results), len(goals)) - 1][1] if results else goals[0][1]
        res = LoopResult(control, T_goal, frames_rec, actions, T_final, wall, trajectory, timings)
        cfgs["object_control"] = oc
        cfgs["demo"] = dataclasses.replace(dcfg, goal_rpy_deg=tuple(
            Rotation.from_matrix(T_goal[:3, :3]).as_euler("xyz", degrees=True).tolist()))
        cfgs.pop("_T_center_given", None)
        s = demo.summary(res, cfgs, T0)
        s["ended_by"] = ended_by
        s["actions"] = len(actions)
        s["hand_error"] = error
        s["goals"] = [{"goal": g[0], **(goal_log[k] if k < len(goal_log) else {"status": "not run"})}
                      for k, g in enumerate(goals)]
        s["reached_all_goals"] = bool(results) and len(results) == len(goals) and all(
            r.status == "reached" for r in results)
        if not truth:
            s["reached_by_ground_truth"] = None
            s["final_error_ground_truth"] = None
        s["hand"] = {"port": "emulator" if args.emulator else args.port,
                     "baudrate": backend.bus.baudrate if backend is not None else None,
                     "safe_state": report.applied if report is not None else None,
                     "safe_state_summary": report.summary() if report is not None else None,
                     "keepalive_fault": bus.fault if bus is not None else None,
                     "events": [repr(e) for e in backend.events] if backend is not None else []}
        if world is not None:
            s["hand"]["emulated_servos"] = {i: {"torque": bool(sv.torque), "position_ticks": float(sv.position),
                                                "goal_ticks": int(sv.get(_goal_register()))}
                                            for i, sv in world.bus.servos.items()}
        s["realtime"] = realtime_figures(stats, camera, decision_ages(loop), bus, cpu_s, wall, render_cpu[0],
                                         source_ages(source))
        s["realtime"]["pace"] = pace_verdict(s["realtime"])
        s["reacquisitions"] = [{"t_s": t - t_origin, "waited_s": w} for control in
                               (loop.controls if loop is not None else []) for t, w in control.reacquisitions]
        title = (f"{model.name}, {tracker_kind} tracker, wall clock: {ended_by} after {len(actions)} actions, "
                 f"{wall:.1f} s")
        run_config = {name: dataclasses.asdict(c) for name, c in cfgs.items() if dataclasses.is_dataclass(c)}
        run_config["run"] = {"camera": args.camera or ["sim"], "hand": "emulator" if args.emulator else args.port,
                             "tracker": tracker_kind, "goals": [[g[0], g[1].tolist()] for g in goals],
                             "keepalive_s": args.keepalive_s, "inject": args.inject,
                             "params": str(params_path), "T_cam_hand": np.asarray(T_cam_hand).tolist()}
        run_config["argv"] = sys.argv[1:] if argv is None else list(argv)
        atomic_write_text(out / "run_config.json", json.dumps(run_config, indent=1, default=str) + "\n")
        if truth:
            atomic_write_text(out / "actions.csv", demo._csv(demo.action_rows(res, shifted)))
            atomic_write_text(out / "trajectory.csv", demo._csv(demo.trajectory_rows(res)))
            try:
                view = argparse.Namespace(world=shifted, camera=camera, T_cam_hand=T_cam_hand)
                demo.write_plots(res, view, model, cfgs, out, title)
            except Exception as exc:  # noqa: BLE001 -- the figures must not cost the run's record
                s["plots_error"] = f"{type(exc).__name__}: {exc}"
        else:
            atomic_write_text(out / "actions.csv", demo._csv(_action_rows_tracked(res)))
            atomic_write_text(out / "trajectory.csv", demo._csv(_trajectory_rows_tracked(res)))
        atomic_write_text(out / "summary.json", json.dumps(s, indent=1, default=str) + "\n")
    rt = s["realtime"]
    print(f"run: {ended_by}{' (all goals reached)' if s['reached_all_goals'] else ''} after {len(actions)} actions, "
          f"{wall:.1f} s wall; tracker {rt['frames_per_s']:.1f} frames/s, "
          f"{rt['dropped_fraction'] * 100:.1f} % dropped, "
          f"pose age p99 {rt['pose_age_ms']['p99'] if rt['pose_age_ms'] else float('nan'):.0f} ms "
          f"(real-time targets {'met' if rt['pace']['all_met'] else 'not met'}); hand: "
          f"{s['hand']['safe_state_summary'] or 'no motion had started'}; wrote {out}")
    if ended_by in ENDED_BY_SIGNAL:
        return 128 + int(signal.Signals[ended_by])
    return 0 if s["reached_all_goals"] else 1


class _Shifted:
    """A world's view with times counted from ``t0`` (the run's records are relative to its start)."""

    def __init__(self, world, t0: float) -> None:
        self.world, self.t0 = world, t0

    def pose_at(self, t: float) -> np.ndarray:
        return self.world.pose_at(t + self.t0)

    def posture_at(self, t: float):
        return self.world.posture_at(t + self.t0)


def _goal_register():
    from hand.driver import xm430

    return xm430.GOAL_POSITION


class contextlib_suppress_signals:  # noqa: N801 -- used as a statement
    """SIGINT/SIGTERM/SIGHUP held off while the run folder is written (a second Ctrl-C must not leave half a
    folder); they are delivered afterwards."""

    def __enter__(self):
        self.sigs = {signal.SIGINT, signal.SIGTERM, signal.SIGHUP}
        self.old = signal.pthread_sigmask(signal.SIG_BLOCK, self.sigs)
        return self

    def __exit__(self, *exc):
        signal.pthread_sigmask(signal.SIG_SETMASK, self.old)


def _action_rows_tracked(res) -> list[dict]:
    """actions.csv without a ground truth (a real camera): the hand's and the controller's records."""
    from itertools import zip_longest

    rows = []
    for i, (c, a) in enumerate(zip_longest(res.control.log, res.actions)):
        row = {"index": i}
        if a is not None:
            row.update(t_start_s=f"{a.t_start:.4f}", duration_s=f"{a.duration_s:.4f}", mode=a.mode,
                       step=f"{a.step:.6f}", planned_by_gait=f"{a.planned:.6f}", achieved_by_hand=f"{a.achieved:.6f}",
                       switches=";".join(a.switches), waypoints=a.waypoints)
        if c is not None:
            row.update(phase=c.phase, sigma=f"{c.sigma:.6f}", observed=f"{c.observed:.6f}",
                       tracked_dist_R_deg=f"{math.degrees(c.dist_R):.3f}", tracked_dist_T_mm=f"{c.dist_T * 1e3:.3f}")
        rows.append(row)
    keys = list(dict.fromkeys(k for r in rows for k in r))
    return [{k: r.get(k, "") for k in keys} for r in rows]


def _trajectory_rows_tracked(res) -> list[dict]:
    """trajectory.csv without a ground truth: every tracked frame's time, state and tracked pose."""
    rows = []
    for f in res.frames:
        rows.append({"index": f.index, "t_s": f"{f.t:.4f}", "action": f.action, "state": f.state,
                     "score": f"{f.score:.3f}", **demo_pose_cols(f.T_track), "track_ms": f"{f.track_s * 1e3:.1f}",
                     "flags": ";".join(f.flags)})
    return rows


def demo_pose_cols(T):
    from control.demo import _pose_cols

    return _pose_cols("tracked", T)


if __name__ == "__main__":
    sys.exit(run_cli(main))
