"""The closed loop on simulated time: a world (control.loop.worlds), the simulated camera, the tracker, ObjectControl.

    world (HandBackend) -> SimCamera (60 Hz) -> tracking.Tracker -> pose source (T_hand_obj) -> ObjectControl
        ^                                                                                          |
        +---------------- ModelQ (gait library) <- ModelQHand (control's Hand port) <- ModeAction --+

Everything runs on one qgait.clock.SimClock, deterministically and as fast as the machine allows. Time moves only
on that clock: ObjectControl waits on it for fresh poses, ModelQ's backend (the world) lets it run while its
actuators travel. The clock calls :meth:`ClosedLoop.tick` at every camera grid time it passes (frame k at
k / 60 s), with the world standing at that instant:

- while the hand is still (the controller's observations) every frame is rendered and tracked;
- while it moves, with ``frame_policy = "adaptive"`` only the frames where the object has moved more than
  ``max_frame_rot`` / ``max_frame_trans``, or a finger or the rotary more than ``max_frame_posture`` (rad, or
  bounding radii of pad travel), since the last tracked frame, plus the last frame before each motion of the
  actuators ends; every frame with ``"all"``;
- the pose source publishes ``T_hand_obj = inv(T_cam_hand) @ T_cam_obj`` with the frame's time and the tracker's
  state (ObjectControl refuses "lost" ones, waits, bounded, and ends ``lost_tracking``).

``tracker = "model"`` runs the trained tracker on the camera's frames (initialized at the true first pose);
``tracker = "gt"`` renders nothing and reports the true pose with ``gt_noise_t`` (m) / ``gt_noise_R`` (rad) RMS
noise, seeded per frame. Every tracked frame's true and tracked pose, state, score and timings are recorded.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from control.core.object_control import ControlResult, ObjectControl, ObjectControlConfig
from control.core.ports import PoseSample
from control.core.rotations import geodesic_angle
from control.core.so3plan import PlannerCosts
from control.core.translation import yz_translation_error
from control.loop.hand import HandActionRecord, ModelQHand
from hand.modelq.description import ModelQDescription
from hand.modelq.executor import ModelQ
from hand.modelq.gaits import GaitState
from hand.worlds.kinematic import KinematicWorld
from qgait.clock import GRID_TOLERANCE, SimClock
from tracking.cameras.sim import SimCamera

TRACKERS = ("model", "gt")
FRAME_POLICIES = ("adaptive", "all")


@dataclass(frozen=True)
class RunnerConfig:
    """How the loop runs (SI units): tracker kind, camera rate, which in-motion frames are tracked, gt noise."""

    tracker: str = "model"
    fps_hz: float = 60.0
    frame_policy: str = "adaptive"
    max_frame_rot: float = math.radians(3.0)
    max_frame_trans: float = 0.0015
    max_frame_posture: float = 0.1
    gt_noise_t: float = 0.0015
    gt_noise_R: float = math.radians(2.0)
    seed: int = 0

    def __post_init__(self) -> None:
        if self.tracker not in TRACKERS:
            raise ValueError(f"RunnerConfig.tracker must be one of {TRACKERS}, got {self.tracker!r}")
        if self.frame_policy not in FRAME_POLICIES:
            raise ValueError(f"RunnerConfig.frame_policy must be one of {FRAME_POLICIES}, got {self.frame_policy!r}")
        for name in ("fps_hz", "max_frame_rot", "max_frame_trans", "max_frame_posture"):
            if not getattr(self, name) > 0:
                raise ValueError(f"RunnerConfig.{name} must be positive, got {getattr(self, name)!r}")


@dataclass
class FrameRecord:
    """One tracked frame: index, time (s), the action under way (-1 between actions), the true and tracked
    T_hand_obj (None when the tracker reports no pose), tracker state, score, flags, render and track time (s)."""

    index: int
    t: float
    action: int
    T_true: np.ndarray
    T_track: np.ndarray | None
    state: str
    score: float
    flags: tuple[str, ...] = ()
    render_s: float = 0.0
    track_s: float = 0.0


@dataclass(frozen=True)
class ActionRow:
    """One action as the hand and the world saw it (SI units): start and duration (s), mode and step, the motion
    the gait planned and the one ModelQ measured (rad or m), the world's gain (mean over the motions that moved the
    object; 1 when none did), whether it slipped, its contact-switch kinds and jumps, and its waypoint count."""

    index: int
    t_start: float
    duration_s: float
    mode: str
    step: float
    planned: float
    achieved: float
    gain: float
    slip: bool
    switches: tuple[str, ...]
    jumps: int
    waypoints: int


@dataclass
class LoopResult:
    """A finished run: the controller's result, the goal, per-frame records, each action as the hand and world saw
    it, the world's final true pose and dense true trajectory, simulated time (s) and wall-clock timings (s)."""

    control: ControlResult
    T_goal: np.ndarray
    frames: list[FrameRecord]
    actions: list[ActionRow]
    T_final_true: np.ndarray
    sim_time_s: float
    trajectory: list[tuple[float, np.ndarray]] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)


def costs_from_hand(desc: ModelQDescription) -> PlannerCosts:
    """Planner execution-time model from the hand description: rotation speeds, palm travel, push angle."""
    g = desc.gait
    return PlannerCosts(omega_x=g.rot_speed_rad_s, omega_z=g.rot_speed_rad_s,
                        palm_travel=g.rotary_max_rad - g.rotary_min_rad,
                        x_push_angle=g.push_stroke_m / g.push_lever_arm_m)


def noisy_pose(T: np.ndarray, rng: np.random.Generator, noise_t: float, noise_R: float) -> np.ndarray:
    """T (4x4) with Gaussian noise of RMS norm ``noise_t`` (m) on the position and ``noise_R`` (rad) on the
    rotation (hand-frame rotation vector)."""
    out = np.array(T, float)
    out[:3, :3] = Rotation.from_rotvec(rng.normal(0.0, noise_R / math.sqrt(3.0), 3)).as_matrix() @ out[:3, :3]
    out[:3, 3] += rng.normal(0.0, noise_t / math.sqrt(3.0), 3)
    return out


class TrackedPoseSource:
    """ObjectControl's PoseSource in the simulated loop: the latest published estimate."""

    def __init__(self) -> None:
        self.sample: PoseSample | None = None

    def publish(self, sample: PoseSample) -> None:
        """Make ``sample`` the latest estimate."""
        self.sample = sample

    def latest(self) -> PoseSample | None:
        """The latest estimate (its pose a copy), or None before the first one."""
        s = self.sample
        return None if s is None else PoseSample(s.t, s.T_hand_obj.copy(), s.state)


class ClosedLoop:
    """World + ModelQ + SimCamera + tracker + ObjectControl on one SimClock (see the module docstring).

    ``world`` must run on ``clock``. ``tracker`` is a ``tracking.runtime.tracker.Tracker`` and ``camera`` a
    SimCamera on the world (both needed for ``tracker = "model"``; with ``"gt"`` the camera, if given, is used only
    for its calibration ``T_cam_hand``). ``on_action(record, frame)`` is called after each action with the hand's
    record of it and the last tracked frame (for progress). ``world`` is a world of control.loop.worlds (the
    kinematic or the clocked physics world); ``gait_state`` the gait state the hand is in (default: holding, as
    the kinematic world starts); a world with ``dropped()`` ends the run ``dropped`` when the object leaves the
    hand.
    """

    def __init__(self, world: KinematicWorld, clock: SimClock, cfg: RunnerConfig = RunnerConfig(),
                 camera: SimCamera | None = None, tracker=None,
                 on_action: Callable[[HandActionRecord, FrameRecord | None], None] | None = None,
                 gait_state: GaitState | None = None) -> None:
        if cfg.tracker == "model" and (camera is None or tracker is None):
            raise ValueError("ClosedLoop: tracker='model' needs a camera and a tracker")
        if world.clock is not clock:
            raise ValueError("ClosedLoop: the world must run on the loop's clock")
        self.world, self.clock, self.cfg, self.camera, self.tracker = world, clock, cfg, camera, tracker
        self.on_action = on_action
        self.modelq = ModelQ(world, world.description, state=gait_state, settle=False, clock=clock)
        self.hand = ModelQHand(self.modelq, on_action=self._after_action)
        self.T_cam_hand = camera.T_cam_hand if camera is not None else np.eye(4)
        self.T_hand_cam = np.linalg.inv(self.T_cam_hand)
        self.source = TrackedPoseSource()
        self.frames: list[FrameRecord] = []
        self._last_tracked_T: np.ndarray | None = None
        self._last_posture = np.zeros(7)
        self._started = False
        self.timings = {"render_s": 0.0, "track_s": 0.0}

    # --------------------------------------------------------------------------------------- frames
    def tick(self, k: int) -> None:
        """Camera frame k (the clock stands at k / rate): tracked, or skipped by the frame policy."""
        fps = self.cfg.fps_hz
        t = k / fps
        if (self.cfg.frame_policy == "adaptive" and self._last_tracked_T is not None
                and self.world.moving_at(t) and self.world.moving_at((k + 1) / fps)):
            T = self.world.pose_at(t)
            moved_R = geodesic_angle(self._last_tracked_T[:3, :3], T[:3, :3])
            moved_t = float(np.linalg.norm(T[:3, 3] - self._last_tracked_T[:3, 3]))
            moved_p = float(np.abs(self.world.posture_at(t).as_vector() - self._last_posture).max())
            if (moved_R <= self.cfg.max_frame_rot and moved_t <= self.cfg.max_frame_trans
                    and moved_p <= self.cfg.max_frame_posture):
                return
        self._process(k)

    def _process(self, k: int) -> None:
        """Render (unless gt) and track frame k; publish and record the estimate."""
        t = k / self.cfg.fps_hz
        T_true = self.world.pose_at(t)
        render_s = track_s = 0.0
        flags: tuple[str, ...] = ()
        if self.cfg.tracker == "gt":
            rng = np.random.default_rng([self.cfg.seed, 7, k])
            T_track, state, score = noisy_pose(T_true, rng, self.cfg.gt_noise_t, self.cfg.gt_noise_R), "tracking", 1.0
        else:
            t0 = time.perf_counter()
            frame = self.camera.capture()
            t1 = time.perf_counter()
            if not self._started:
                est = self.tracker.init(frame, self.T_cam_hand @ T_true)
                self._started = True
            else:
                est = self.tracker.update(frame)
            track_s, render_s = time.perf_counter() - t1, t1 - t0
            T_track = self.T_hand_cam @ est.T_cam_obj
            state, score, flags = est.state, float(est.score), tuple(est.flags)
        self.timings["render_s"] += render_s
        self.timings["track_s"] += track_s
        self.source.publish(PoseSample(t, T_track, state))
        self._last_tracked_T = T_true
        self._last_posture = self.world.posture_at(t).as_vector()
        self.frames.append(FrameRecord(k, t, self.hand.active, T_true, None if state == "lost" else T_track, state,
                                       score, flags, render_s, track_s))

    def _after_action(self, record: HandActionRecord) -> None:
        if self.on_action is not None:
            self.on_action(record, self.frames[-1] if self.frames else None)

    # ------------------------------------------------------------------------------------------ run
    def start(self) -> None:
        """Track the frame of the clock's present grid time (initializing the tracker there) and from then on every
        frame time the clock passes."""
        if not self.frames:
            k = math.floor(self.clock.now() * self.cfg.fps_hz + GRID_TOLERANCE)
            self._process(k)
            self.clock.every(self.cfg.fps_hz, self.tick, first_index=k + 1)

    def action_rows(self) -> list[ActionRow]:
        """Each action so far as the hand and the world saw it."""
        rows = []
        log = self.world.log
        for rec in self.hand.records:
            r = rec.result
            t_end = rec.t_start + rec.outcome.duration_s
            motions = [m for m in log if rec.t_start - 1e-12 <= m.t_start < t_end - 1e-12]
            moving = [m for m in motions if any(abs(x) > 1e-12 for x in m.motion)]
            gain = float(np.mean([m.gain for m in moving])) if moving else 1.0
            rows.append(ActionRow(rec.index, rec.t_start, rec.outcome.duration_s, rec.action.mode, rec.action.step,
                                  r.planned if r is not None else math.nan, rec.outcome.achieved, gain,
                                  any(m.slip for m in moving), tuple(s.kind for s in r.contact_switches) if r else (),
                                  sum(m.jump for m in motions), r.waypoints_sent if r else 0))
        return rows

    def run(self, T_goal: np.ndarray, control_cfg: ObjectControlConfig | None = None,
            costs: PlannerCosts | None = None) -> LoopResult:
        """Drive the object to ``T_goal`` (hand frame) with ObjectControl (default config; planner costs from
        the hand's description unless given); returns everything recorded."""
        control_cfg = control_cfg if control_cfg is not None else ObjectControlConfig()
        wall0 = time.perf_counter()
        self.start()
        costs = costs if costs is not None else costs_from_hand(self.world.description)
        oc = ObjectControl(self.source, self.hand, self.clock, control_cfg, costs=costs,
                           dropped=getattr(self.world, "dropped", None))
        result = oc.run(np.asarray(T_goal, float))
        wall = time.perf_counter() - wall0
        timings = dict(self.timings, wall_s=wall,
                       control_s=max(0.0, wall - self.timings["render_s"] - self.timings["track_s"]))
        return LoopResult(result, np.asarray(T_goal, float), self.frames, self.action_rows(), self.world.T_hand_obj,
                          self.clock.now(), self.world.trajectory(self.cfg.fps_hz), timings)


def final_errors(T: np.ndarray, T_goal: np.ndarray) -> dict[str, float]:
    """Rotation (deg, geodesic) and translation (mm, over y and z) distance of pose T to the goal, and the
    x offset (mm) no mode can correct."""
    return {"rotation_deg": math.degrees(geodesic_angle(T[:3, :3], T_goal[:3, :3])),
            "translation_yz_mm": yz_translation_error(T[:3, 3], T_goal[:3, 3]) * 1e3,
            "offset_x_mm": float(T[0, 3] - T_goal[0, 3]) * 1e3}


def tracker_accuracy(frames: list[FrameRecord]) -> dict:
    """Tracked vs true pose over the frames with a pose: rotation (deg) and translation (mm) error mean,
    median, p95 and max; state counts; frames without a pose."""
    pairs = [(f.T_true, f.T_track) for f in frames if f.T_track is not None]
    states: dict[str, int] = {}
    for f in frames:
        states[f.state] = states.get(f.state, 0) + 1
    out: dict = {"frames": len(frames), "frames_with_pose": len(pairs), "states": states}
    if pairs:
        Tt = np.stack([p[0] for p in pairs])
        Te = np.stack([p[1] for p in pairs])
        rot = np.degrees(np.atleast_1d(geodesic_angle(Tt[:, :3, :3], Te[:, :3, :3])))
        trans = np.linalg.norm(Tt[:, :3, 3] - Te[:, :3, 3], axis=1) * 1e3
        for name, v in (("rotation_deg", rot), ("translation_mm", trans)):
            out[name] = {"mean": float(v.mean()), "median": float(np.median(v)),
                         "p95": float(np.percentile(v, 95)), "max": float(v.max())}
    return out
