"""The simulated worlds the closed loop runs on, made one way: ``make_world(kind, ...)``.

    made = make_world("physics", model, clock, seed=7)      # or "kinematic" (the default, the fast one)
    loop = ClosedLoop(made.world, clock, cfg, camera=SimCamera(made.world, model, clock), tracker=...)

Both kinds return a HandBackend on the loop's :class:`qgait.clock.SimClock` that is also the simulated camera's
WorldView (``object_pose()``, ``finger_posture()``) and answers the loop's questions about the past
(``pose_at(t)``, ``posture_at(t)``, ``moving_at(t)``, ``trajectory(rate)``):

- ``"kinematic"``: hand.worlds.kinematic.KinematicWorld, the object moved by the gait's kinematics with drawn
  gains, drift and jumps; starts holding the object.
- ``"physics"``: hand.worlds.physics.PhysicsWorld (MuJoCo) wrapped in :class:`ClockedPhysicsWorld`, which steps
  the simulation with the clock (at ``sync_hz`` grid times, so every camera frame, at a multiple of 1/60 s, sees
  the simulation at its own instant) and keeps the object pose and finger posture at every such time for the
  plots. The hand starts open with the experimenter holding the object at its start pose; ``make_world`` grasps
  it with the gait library and lets it settle (``settle_s``), and the settled pose is the run's start. The
  camera's finger posture is read from the simulated pads: each finger's reach (pad distance from the object's
  centre in bounding radii) and, for fingers 3 and 4, the angle of the pad about hand x (their "push").
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np

from hand.modelq.backend import HandState
from hand.modelq.executor import ModelQ
from hand.modelq.gaits import GaitState
from hand.worlds.contact import FingerPosture
from hand.worlds.kinematic import KinematicConfig, KinematicWorld, moved_pose
from qgait.clock import SimClock
from synth_data.objects.mesh import ObjectModel

WORLDS = ("kinematic", "physics")


class ClockedPhysicsWorld:
    """A PhysicsWorld stepped by a SimClock (see the module docstring): the HandBackend and WorldView of the loop."""

    def __init__(self, physics, model: ObjectModel, clock: SimClock, sync_hz: float = 120.0) -> None:
        self.physics, self.clock, self.description = physics, clock, physics.description
        self.centre_obj = np.asarray(model.bounding_sphere[0], float)
        self.radius = float(model.bounding_sphere[1])
        self.t0 = clock.now() - physics.sim_time_s  # clock time of the simulation's time 0
        self.log: list = []  # no drawn motions: action rows report gain 1, no slips or jumps
        self.motion_end_s = clock.now()
        self.dropped_at_s: float | None = None  # clock time of the first tick at which the object had left the hand
        # drops are watched for once the hand holds the object (watch_drops, after the grasp): before it, the
        # open fingers of an object not yet grasped are no drop (a small object lies beyond every pad's margin)
        self.watching_drops = False
        self._drop_pose: np.ndarray | None = None
        self._times: list[float] = []
        self._poses: list[np.ndarray] = []
        self._postures: list[np.ndarray] = []
        self._record()
        clock.every(sync_hz, self._sync)

    # --------------------------------------------------------------------------------------- the clock
    def _sync(self, k: int) -> None:
        """Clock tick: step the simulation to the clock's time and record the state there; at the first tick at
        which the object has left the hand the record ends (the run's trace is cut at the drop; the simulation
        still steps, so the servos' waits end as on the hand)."""
        self.physics.step_to(self.clock.now() - self.t0)
        if self.dropped_at_s is not None:
            return
        self._record()
        if self.watching_drops and self.physics.dropped():
            self.dropped_at_s = self.clock.now()
            self._drop_pose = self._poses[-1].copy()

    def watch_drops(self) -> None:
        """From now on, the object leaving the hand is a drop (call once the hand has grasped it)."""
        self.watching_drops = True

    def _record(self) -> None:
        if self.dropped_at_s is not None:
            return
        t = self.clock.now()
        if self._times and t <= self._times[-1]:
            self._times.pop(), self._poses.pop(), self._postures.pop()
        self._times.append(t)
        self._poses.append(self.physics.object_pose())
        self._postures.append(self._posture_now().as_vector())

    def _posture_now(self) -> FingerPosture:
        """The camera's finger posture from the simulated pads (module docstring)."""
        T = self.physics.object_pose()
        c = T[:3, :3] @ self.centre_obj + T[:3, 3]
        hp = self.physics.finger_posture()
        reach, push = [], []
        for f in hp.fingers:
            v = np.asarray(f.tip_m, float) - c
            reach.append(float(np.linalg.norm(v)) / self.radius)
        for f in hp.fingers[2:4]:
            v = np.asarray(f.tip_m, float) - c
            side = 1.0 if v[1] >= 0 else -1.0
            push.append(math.atan2(side * v[2], side * v[1]))
        while len(push) < 2:
            push.append(0.0)
        return FingerPosture(float(hp.rotary_rad), (push[0], push[1]), tuple(reach[:4]))

    # ------------------------------------------------------------------------------------- HandBackend
    def send(self, targets: dict[int, float], duration_s: float | None = None) -> None:
        """Forward the targets to the simulated servos (their ramps start now)."""
        self.physics.step_to(self.clock.now() - self.t0)
        self.physics.send(targets, duration_s)
        ends = [r.t1 for r in self.physics._ramps.values()]
        self.motion_end_s = max(self.motion_end_s, max(ends) + self.t0)

    def wait_until_reached(self, timeout_s: float) -> bool:
        """The simulated servos' settle check, time passing on the clock (which steps the simulation)."""
        return self.physics.wait_until_reached(timeout_s, step=self.clock.wait)

    def read_state(self) -> HandState:
        """The simulated servos' readings, stamped on the clock."""
        s = self.physics.read_state()
        return HandState(s.actuators, self.clock.now())

    # -------------------------------------------------------------------------------------- WorldView
    @property
    def T_hand_obj(self) -> np.ndarray:
        """The true object pose now (4x4, m); after a drop, where it was when it left the hand."""
        return self.object_pose()

    def object_pose(self) -> np.ndarray:
        """The true object pose now (4x4, m); after a drop, where it was when it left the hand (the world ends
        there: where it falls to is no part of the run)."""
        if self._drop_pose is not None:
            return self._drop_pose.copy()
        return self.physics.object_pose()

    def finger_posture(self) -> FingerPosture:
        """The finger posture now, as the simulated camera draws it (after a drop: as it was then)."""
        if self.dropped_at_s is not None:
            return FingerPosture.from_vector(self._postures[-1])
        return self._posture_now()

    def dropped(self) -> bool:
        """Whether the object has left the hand (hand.worlds.physics.PhysicsWorld.dropped), now or at a tick since."""
        if self.dropped_at_s is None and self.watching_drops and self.physics.dropped():
            self.dropped_at_s = self.clock.now()
            self._record_final()
        return self.dropped_at_s is not None

    def _record_final(self) -> None:
        """Keep the pose at the drop (found between ticks) as the last of the record."""
        self._drop_pose = self.physics.object_pose()
        t = self.clock.now()
        if self._times and t <= self._times[-1]:
            self._times.pop(), self._poses.pop(), self._postures.pop()
        self._times.append(t)
        self._poses.append(self._drop_pose.copy())
        self._postures.append(self._posture_now().as_vector())

    def push(self, rotvec: np.ndarray, shift: np.ndarray) -> None:
        """The experimenter pushes the object now: it is placed turned by hand-frame ``rotvec`` (rad) about its
        bounding-sphere centre and shifted by ``shift`` (m), at rest; the contacts push back as the simulation
        goes on (control.loop.worlds.perturb)."""
        rotvec, shift = np.asarray(rotvec, float).reshape(3), np.asarray(shift, float).reshape(3)
        if not (np.all(np.isfinite(rotvec)) and np.all(np.isfinite(shift))):
            raise ValueError("ClockedPhysicsWorld.push: rotvec and shift must be finite 3-vectors")
        if self.dropped_at_s is not None:
            return
        self.physics.step_to(self.clock.now() - self.t0)
        self.physics.set_object_pose(moved_pose(self.physics.object_pose(), self.centre_obj, rotvec, shift))
        self._record()

    def _index(self, t: float) -> int:
        return max(0, bisect.bisect_right(self._times, t + 1e-9) - 1)

    def pose_at(self, t: float) -> np.ndarray:
        """The true pose at the last recorded time at or before ``t`` (s); now for t at or after now."""
        if t >= self.clock.now() - 1e-9:
            return self.object_pose()
        return self._poses[self._index(t)].copy()

    def posture_at(self, t: float) -> FingerPosture:
        """The finger posture at the last recorded time at or before ``t`` (s)."""
        if t >= self.clock.now() - 1e-9 and self.dropped_at_s is None:
            return self._posture_now()
        return FingerPosture.from_vector(self._postures[self._index(t)])

    def moving_at(self, t: float) -> bool:
        """Whether a servo reference is still ramping at clock time ``t`` (s)."""
        return t < self.motion_end_s - 1e-9

    def trajectory(self, rate_hz: float) -> list[tuple[float, np.ndarray]]:
        """The recorded true pose (t s, T_hand_obj) about every 1 / ``rate_hz`` s."""
        out, next_t = [], -math.inf
        for t, T in zip(self._times, self._poses, strict=True):
            if t >= next_t - 1e-9:
                out.append((t, T.copy()))
                next_t = t + 1.0 / rate_hz
        return out


@dataclass
class MadeWorld:
    """What :func:`make_world` made: the world, the object's start pose (T_hand_obj, 4x4 m: where the loop starts
    from, on the physics world the settled grasp), the gait state the hand is in, and the world's kind."""

    world: object
    T0: np.ndarray
    gait_state: GaitState | None
    kind: str


def make_world(kind: str, model: ObjectModel, clock: SimClock, seed: int = 0, T0: np.ndarray | None = None,
               sim_cfg: KinematicConfig | None = None, settle_s: float = 0.5) -> MadeWorld:
    """The loop's world of ``kind`` ("kinematic" or "physics") holding ``model`` on ``clock``.

    ``T0``: the object's start pose (hand frame; on the physics world the experimenter's, before the grasp;
    default: the physics file's start pose there, required for the kinematic world). ValueError for an unknown
    kind; the physics world's own errors (a mesh it cannot build a body from) pass through.
    """
    if kind == "kinematic":
        if T0 is None:
            raise ValueError("make_world: the kinematic world needs a start pose T0")
        world = KinematicWorld(T0, np.random.default_rng([seed, 11]), clock, sim_cfg or KinematicConfig(),
                               centre_obj=np.asarray(model.bounding_sphere[0], float))
        return MadeWorld(world, np.asarray(T0, float), None, kind)
    if kind != "physics":
        raise ValueError(f"make_world: unknown world {kind!r}; known: {WORLDS}")
    from hand.worlds.physics import PhysicsWorld

    physics = PhysicsWorld(model, T_hand_obj0=T0, seed=np.random.default_rng([seed, 11]))
    world = ClockedPhysicsWorld(physics, model, clock)
    hand = ModelQ(world, world.description, settle=False, clock=clock)
    hand.grasp()
    clock.wait(settle_s)
    world.watch_drops()
    return MadeWorld(world, world.object_pose(), hand.state, kind)


def physics_start_pose(model: ObjectModel, rpy_deg) -> np.ndarray:
    """The physics world's start pose (its file's grasp height) turned by extrinsic x-y-z ``rpy_deg`` about the
    object's bounding-box centre."""
    from scipy.spatial.transform import Rotation

    from hand.worlds.mjcf import default_start_pose, load_physics_params, object_body

    params = load_physics_params()
    body = object_body(model, params.object)
    T = default_start_pose(body, params)
    R = Rotation.from_euler("xyz", rpy_deg, degrees=True).as_matrix()
    c = T[:3, :3] @ body.bbox_centre_m + T[:3, 3]
    T[:3, :3] = R
    T[:3, 3] = c - R @ body.bbox_centre_m
    return T


def perturb(world, rotvec: np.ndarray, shift: np.ndarray) -> None:
    """The experimenter pushes the object: turned by hand-frame ``rotvec`` (rad) about its bounding-sphere centre
    and shifted by ``shift`` (m), at once (the paper's perturbation experiment), through the world's ``push``.

    On the kinematic world the push is a keyframe at the present time (the fingers hold where they are); on the
    physics world the object is placed there at rest and the contacts push back as the simulation goes on.
    """
    if not isinstance(world, (ClockedPhysicsWorld, KinematicWorld)):
        raise TypeError(f"perturb: not a world of control.loop.worlds: {type(world).__name__}")
    world.push(np.asarray(rotvec, float), np.asarray(shift, float))
