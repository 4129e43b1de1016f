"""The closed loop on a simulated hand and camera: the one place that wires every package together.

    world -> camera (60 Hz) -> tracking.Tracker -> pose source (T_hand_obj) -> ObjectControl -> world

``ClosedLoop`` runs deterministically and synchronously on the simulated clock of a ``hand.worlds.kinematic.SimHand``:

- ObjectControl's ``clock`` is the world's time and its ``sleep(dt)`` lets the world's time pass (the hand
  still) while the frames falling in that time are rendered and tracked;
- its hand is an adapter that runs the action in the world and then renders and tracks the frames that
  cover the action, so the controller acts on the tracker's pose at the end of the action. Frames are on the
  60 Hz grid (index k at k / 60 s); during an action, with ``frame_policy = "adaptive"`` only those where the
  object has moved more than ``max_frame_rot`` / ``max_frame_trans``, or a finger or the rotary more than
  ``max_frame_posture`` (rad, or bounding radii of pad travel), since the last tracked frame are rendered,
  plus the last frame of the action (every grid frame with ``"all"``); frames while the hand is still (the
  controller's observations) are all rendered;
- the pose source gives ``T_hand_obj = inv(T_cam_hand) @ T_cam_obj`` with the estimate's time, or None while
  the tracker is ``lost`` (ObjectControl then waits, bounded, and ends ``lost_tracking``).

``tracker = "model"`` runs the trained tracker on rendered frames (initialized at the true first pose);
``tracker = "gt"`` skips rendering and reports the true pose with ``gt_noise_t`` (m) / ``gt_noise_R`` (rad)
RMS noise, seeded per frame. Every frame's true and tracked pose, state, score and timings are recorded.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from itertools import zip_longest

import numpy as np
from scipy.spatial.transform import Rotation

from control.core.object_control import ActionRecord, ControlResult, ObjectControl, ObjectControlConfig
from control.core.rotations import geodesic_angle
from control.core.so3plan import PlannerCosts
from control.core.translation import translation_error
from hand.modelq.description import ModelQDescription
from hand.modelq.modes import ModeAction
from hand.worlds.kinematic import SimActionRecord, SimHand
from tracking.cameras.sim import SimCamera

TRACKERS = ("model", "gt")
FRAME_POLICIES = ("adaptive", "all")


@dataclass(frozen=True)
class RunnerConfig:
    """How the loop runs (SI units): tracker kind, camera rate, which in-action frames are tracked, gt noise."""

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


@dataclass
class LoopResult:
    """A finished run: the controller's result, the goal, per-frame records, the hand's actions and the
    world's final true pose, with wall-clock timings (s)."""

    control: ControlResult
    T_goal: np.ndarray
    frames: list[FrameRecord]
    sim_actions: list[SimActionRecord]
    T_final_true: np.ndarray
    sim_time_s: float
    timings: dict[str, float] = field(default_factory=dict)

    def action_rows(self) -> list[tuple[ActionRecord | None, SimActionRecord | None]]:
        """The controller's and the hand's record of each action, side by side."""
        return list(zip_longest(self.control.log, self.sim_actions))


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
    """ObjectControl's PoseSource: the loop's latest estimate as ``(t, T_hand_obj)``, None while lost."""

    def __init__(self) -> None:
        self.latest_estimate: tuple[float, np.ndarray, str] | None = None

    def set(self, t: float, T_hand_obj: np.ndarray | None, state: str) -> None:
        """Publish an estimate (time s, pose or None, tracker state)."""
        self.latest_estimate = None if T_hand_obj is None else (float(t), T_hand_obj, state)

    def latest(self) -> tuple[float, np.ndarray] | None:
        """The latest (time s, T_hand_obj) or None when the tracker has none or is lost."""
        e = self.latest_estimate
        if e is None or e[2] == "lost":
            return None
        return e[0], e[1].copy()


class _LoopHand:
    """ObjectControl's Hand: runs the action in the world, then tracks the frames that cover it."""

    def __init__(self, loop: ClosedLoop) -> None:
        self.loop = loop

    def mode_action(self, action: ModeAction) -> float:
        t0 = self.loop.world.t
        duration = self.loop.world.mode_action(action)
        self.loop._track_action(t0, len(self.loop.world.log) - 1)
        if self.loop.on_action is not None:
            self.loop.on_action(self.loop.world.log[-1], self.loop.frames[-1] if self.loop.frames else None)
        return duration


class ClosedLoop:
    """SimHand + SimCamera + tracker + ObjectControl on the simulated clock (see the module docstring).

    ``tracker`` is a ``tracking.runtime.tracker.Tracker`` (needed for ``tracker = "model"``), ``camera`` a SimCamera
    (needed then; with ``"gt"`` it is used only for its calibration ``T_cam_hand``, if given). ``on_action``
    is called after each action with the hand's record of it and the last tracked frame (for progress).
    """

    def __init__(self, world: SimHand, cfg: RunnerConfig = RunnerConfig(), camera: SimCamera | None = None,
                 tracker=None,
                 on_action: Callable[[SimActionRecord, FrameRecord | None], None] | None = None) -> None:
        if cfg.tracker == "model" and (camera is None or tracker is None):
            raise ValueError("ClosedLoop: tracker='model' needs a camera and a tracker")
        self.world, self.cfg, self.camera, self.tracker = world, cfg, camera, tracker
        self.on_action = on_action
        self.T_cam_hand = camera.T_cam_hand if camera is not None else np.eye(4)
        self.T_hand_cam = np.linalg.inv(self.T_cam_hand)
        self.source = TrackedPoseSource()
        self.hand = _LoopHand(self)
        self.frames: list[FrameRecord] = []
        self.next_index = 0
        self._last_tracked_T: np.ndarray | None = None
        self._last_posture = np.zeros(7)
        self._started = False
        self.timings = {"render_s": 0.0, "track_s": 0.0}

    # ---------------------------------------------------------------------------------------- clock
    def clock(self) -> float:
        """The simulated time (s)."""
        return self.world.t

    def sleep(self, dt: float) -> None:
        """Let ``dt`` s of simulated time pass with the hand still, tracking every frame in that time."""
        self.world.wait(dt)
        last = math.floor(self.world.t * self.cfg.fps_hz + 1e-9)
        for k in range(self.next_index, last + 1):
            self._process(k, -1)

    # --------------------------------------------------------------------------------------- frames
    def _track_action(self, t0: float, action_index: int) -> None:
        """Track the frames in (t0, now] of the action just run (adaptively chosen, always the last)."""
        fps = self.cfg.fps_hz
        last = math.floor(self.world.t * fps + 1e-9)
        for k in range(self.next_index, last + 1):
            if self.cfg.frame_policy == "adaptive" and k < last and self._last_tracked_T is not None:
                T = self.world.pose_at(k / fps)
                moved_R = geodesic_angle(self._last_tracked_T[:3, :3], T[:3, :3])
                moved_t = float(np.linalg.norm(T[:3, 3] - self._last_tracked_T[:3, 3]))
                moved_p = float(np.abs(self.world.posture_at(k / fps).as_vector() - self._last_posture).max())
                if (moved_R <= self.cfg.max_frame_rot and moved_t <= self.cfg.max_frame_trans
                        and moved_p <= self.cfg.max_frame_posture):
                    continue
            self._process(k, action_index)
        self.next_index = max(self.next_index, last + 1)

    def _process(self, k: int, action_index: int) -> None:
        """Render (unless gt) and track frame k; publish and record the estimate."""
        t = k / self.cfg.fps_hz
        T_true = self.world.pose_at(t)
        render_s = track_s = 0.0
        flags: tuple[str, ...] = ()
        if self.cfg.tracker == "gt":
            rng = np.random.default_rng([self.cfg.seed, 7, k])
            T_track, state, score = noisy_pose(T_true, rng, self.cfg.gt_noise_t, self.cfg.gt_noise_R), "tracking", 1.0
        else:
            from tracking.runtime.frame import Frame

            t0 = time.perf_counter()
            cf = self.camera.render(k)
            frame = Frame(k, t, cf.rgb, cf.depth, self.camera.intrinsics)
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
        self.source.set(t, T_track, state)
        self._last_tracked_T = T_true
        self._last_posture = self.world.posture_at(t).as_vector()
        self.frames.append(FrameRecord(k, t, action_index, T_true, None if state == "lost" else T_track, state,
                                       score, flags, render_s, track_s))
        self.next_index = k + 1

    # ------------------------------------------------------------------------------------------ run
    def start(self) -> None:
        """Track the frame at the world's present time (initializing the tracker there)."""
        if not self.frames:
            self.next_index = math.floor(self.world.t * self.cfg.fps_hz + 1e-9)
            self._process(self.next_index, -1)

    def run(self, T_goal: np.ndarray, control_cfg: ObjectControlConfig | None = None,
            costs: PlannerCosts | None = None) -> LoopResult:
        """Drive the object to ``T_goal`` (hand frame) with ObjectControl (default config; planner costs from
        the hand's description unless given); returns everything recorded."""
        control_cfg = control_cfg if control_cfg is not None else ObjectControlConfig()
        wall0 = time.perf_counter()
        self.start()
        costs = costs if costs is not None else costs_from_hand(self.world.description)
        oc = ObjectControl(self.source, self.hand, control_cfg, costs=costs, clock=self.clock, sleep=self.sleep)
        result = oc.run(np.asarray(T_goal, float))
        wall = time.perf_counter() - wall0
        timings = dict(self.timings, wall_s=wall,
                       control_s=max(0.0, wall - self.timings["render_s"] - self.timings["track_s"]))
        return LoopResult(result, np.asarray(T_goal, float), self.frames, list(self.world.log),
                          self.world.T_hand_obj, self.world.t, timings)


def final_errors(T: np.ndarray, T_goal: np.ndarray) -> dict[str, float]:
    """Rotation (deg, geodesic) and translation (mm, over y and z) distance of pose T to the goal, and the
    x offset (mm) no mode can correct."""
    return {"rotation_deg": math.degrees(geodesic_angle(T[:3, :3], T_goal[:3, :3])),
            "translation_yz_mm": translation_error(T[:3, 3], T_goal[:3, 3]) * 1e3,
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
