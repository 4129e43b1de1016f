"""The kinematic world: a Model Q holding an object, as a HandBackend, on a clock (qgait.clock).

    clock = SimClock()
    world = KinematicWorld(T_hand_obj0, np.random.default_rng(seed), clock)
    hand = ModelQ(world, world.description, settle=False, clock=clock)   # the same executor as on the servos
    hand.mode_action(action)              # waypoints -> world.send(targets, duration_s), wait, read_state
    T = world.object_pose()               # the true T_hand_obj now; pose_at(t) at any past time t (s)
    posture = world.finger_posture()      # where the fingers and the palm rotary are now (the camera's view)

The world receives actuator targets (normalized, 0 = open) with the time to reach them, moves its actuators there
linearly on the clock and reads them back as servo feedback; the object's motion follows the actuators it
receives through the contact model of hand.worlds.contact (the rotary turns the object while the pair holds it, a
pushing finger rolls it, fingers 3+4 shift it, a squeeze moves it toward the palm), imperfectly as
synth_data.scene.grasp_noise draws it: one gain, drift and possible slip per motion of the object, and a jump
whenever a finger (re)takes it. Rotations turn the object about hand axes through its bounding-sphere centre.

The true pose is kept as keyframes at the start and end of every motion and interpolated between them (rotation along
the geodesic, qgait.so3.slerp, so a one-axis motion is exact). Time moves only on the clock: the world lets it pass in
:meth:`KinematicWorld.wait_until_reached`, as a servo takes its time. On a wall clock a camera thread may read the
world while the hand's thread drives it: every read and change holds one lock. All randomness comes from the
Generator passed in.
"""

from __future__ import annotations

import bisect
import math
import threading
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from hand.modelq.backend import ActuatorReading, HandState
from hand.modelq.description import ModelQDescription, load_description
from hand.modelq.gaits import ACTUATOR_IDS, GaitState, posture
from hand.worlds.contact import FingerPosture, object_motion, posture_of
from qgait.clock import Clock
from qgait.so3 import slerp
from synth_data.scene.grasp_noise import GraspNoise, draw_motion, draw_switch_jump

_EPS = 1e-12


@dataclass(frozen=True)
class KinematicConfig(GraspNoise):
    """How imperfectly the world's hand moves the object (synth_data.scene.grasp_noise.GraspNoise, SI units)
    and where released fingers sit: ``release_factor`` / ``open_factor`` bounding radii from the object's centre
    for a finger at its clear / fully open closure (1 = touching)."""

    release_factor: float = 1.3
    open_factor: float = 1.6


@dataclass(frozen=True)
class MotionRecord:
    """One motion the world was sent (SI units): start time and duration (s), the targets, the object's kinematic
    motion (rot x rad, rot z rad, trans y m, trans z m), the gain and slip drawn for it (1.0 and False when it
    did not move the object) and whether a finger (re)took the object (a jump)."""

    t_start: float
    duration_s: float
    targets: dict[int, float]
    motion: tuple[float, float, float, float]
    gain: float
    slip: bool
    jump: bool


def moved_pose(T: np.ndarray, centre_obj: np.ndarray, rotvec: np.ndarray, dcentre: np.ndarray) -> np.ndarray:
    """T_hand_obj turned by hand-frame ``rotvec`` about the object's centre and shifted by ``dcentre`` (m)."""
    R = Rotation.from_rotvec(rotvec).as_matrix() @ T[:3, :3]
    centre = T[:3, :3] @ centre_obj + T[:3, 3] + dcentre
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R, centre - R @ centre_obj
    return out


class KinematicWorld:
    """The kinematic world (see the module docstring): a HandBackend, and the simulated camera's view of it."""

    def __init__(self, T_hand_obj0: np.ndarray, rng: np.random.Generator, clock: Clock,
                 config: KinematicConfig = KinematicConfig(), description: ModelQDescription | None = None,
                 centre_obj: np.ndarray | None = None, initial: dict[int, float] | None = None) -> None:
        T0 = np.asarray(T_hand_obj0, float)
        if T0.shape != (4, 4) or not np.all(np.isfinite(T0)):
            raise ValueError(f"KinematicWorld: T_hand_obj0 must be a finite 4x4 pose, got shape {T0.shape}")
        self.rng, self.cfg, self.clock = rng, config, clock
        self.description = description if description is not None else load_description()
        self.params = self.description.gait
        self.centre_obj = np.zeros(3) if centre_obj is None else np.asarray(centre_obj, float)
        u0 = dict(posture(GaitState(), self.params))
        u0.update({int(i): float(v) for i, v in (initial or {}).items()})
        t0 = clock.now()
        self._times: list[float] = [t0]
        self._poses: list[np.ndarray] = [T0.copy()]
        self._actuators: list[np.ndarray] = [self._vector(u0)]
        self._y: list[float] = [0.0]
        self._postures: list[np.ndarray] = [self._posture(u0, 0.0).as_vector()]
        self.motion_end_s = t0
        self.log: list[MotionRecord] = []
        self._lock = threading.RLock()

    # ------------------------------------------------------------------------------------------ helpers
    @staticmethod
    def _vector(u: dict[int, float]) -> np.ndarray:
        return np.array([u[i] for i in ACTUATOR_IDS], float)

    @staticmethod
    def _dict(v: np.ndarray) -> dict[int, float]:
        return {i: float(x) for i, x in zip(ACTUATOR_IDS, v, strict=True)}

    def _posture(self, u: dict[int, float], y: float) -> FingerPosture:
        return posture_of(u, y, self.params, self.cfg.release_factor, self.cfg.open_factor)

    def _segment(self, t: float) -> tuple[int, float]:
        """Keyframe index i and fraction s in [0, 1] with t between keyframes i and i + 1."""
        i = bisect.bisect_right(self._times, t) - 1
        if i < 0:
            raise ValueError(f"KinematicWorld: time {t:.4f} s is before the start of the simulation")
        if i >= len(self._times) - 1:
            return len(self._times) - 1, 0.0
        t0, t1 = self._times[i], self._times[i + 1]
        return i, (t - t0) / (t1 - t0) if t1 > t0 else 1.0

    # ------------------------------------------------------------------------------------- queries (s)
    @property
    def t(self) -> float:
        """The clock's time now (s)."""
        return self.clock.now()

    @property
    def T_hand_obj(self) -> np.ndarray:
        """The true object pose now (4x4, m)."""
        return self.pose_at(self.clock.now())

    def object_pose(self) -> np.ndarray:
        """The true object pose now (4x4, m): the simulated camera's view of the object."""
        return self.pose_at(self.clock.now())

    def finger_posture(self) -> FingerPosture:
        """The finger posture now: the simulated camera's view of the hand."""
        return self.posture_at(self.clock.now())

    def moving_at(self, t: float) -> bool:
        """Whether the actuators are in motion at time ``t`` (s): before the end of the last motion sent."""
        return t < self.motion_end_s - 1e-9

    def pose_at(self, t: float) -> np.ndarray:
        """The true T_hand_obj (4x4, m) at time ``t`` (s), interpolated; the last pose after the last keyframe."""
        with self._lock:
            i, s = self._segment(t)
            if s <= 0.0:
                return self._poses[i].copy()
            A, B = self._poses[i], self._poses[i + 1]
        R = slerp(A[:3, :3], B[:3, :3], s)
        cA, cB = A[:3, :3] @ self.centre_obj + A[:3, 3], B[:3, :3] @ self.centre_obj + B[:3, 3]
        out = np.eye(4)
        out[:3, :3], out[:3, 3] = R, (1 - s) * cA + s * cB - R @ self.centre_obj
        return out

    def posture_at(self, t: float) -> FingerPosture:
        """The finger posture at time ``t`` (s), linearly interpolated over each motion."""
        with self._lock:
            i, s = self._segment(t)
            v = self._postures[i] if s <= 0.0 else (1 - s) * self._postures[i] + s * self._postures[i + 1]
        return FingerPosture.from_vector(v)

    def actuators_at(self, t: float) -> dict[int, float]:
        """The actuators' normalized positions at time ``t`` (s), moving linearly to each target."""
        with self._lock:
            i, s = self._segment(t)
            v = self._actuators[i] if s <= 0.0 else (1 - s) * self._actuators[i] + s * self._actuators[i + 1]
        return self._dict(v)

    def trajectory(self, rate_hz: float) -> list[tuple[float, np.ndarray]]:
        """The true pose (t s, T_hand_obj) every 1 / ``rate_hz`` s from the start to now, and at every keyframe."""
        with self._lock:
            t0, t1 = self._times[0], self.clock.now()
            grid = {round(t0 + k / rate_hz, 9) for k in range(int(math.floor((t1 - t0) * rate_hz + 1e-9)) + 1)}
            grid |= {round(t, 9) for t in self._times if t <= t1}
        return [(t, self.pose_at(t)) for t in sorted(grid)]

    # ------------------------------------------------------------------------------------- HandBackend
    def send(self, targets: dict[int, float], duration_s: float | None = None) -> None:
        """Move the actuators from where they are now to ``targets`` (normalized, clipped to [0, 1]) over
        ``duration_s`` (s; None: at the actuators' speeds of the description), and the object with them."""
        with self._lock:
            self._send(targets, duration_s)

    def _send(self, targets: dict[int, float], duration_s: float | None) -> None:
        now = self.clock.now()
        self._cut(now)
        u_a = self._dict(self._actuators[-1])
        u_b = dict(u_a)
        for i, v in targets.items():
            if int(i) not in u_b:
                raise ValueError(f"KinematicWorld: no actuator {i}; the Model Q's are {list(ACTUATOR_IDS)}")
            if math.isnan(float(v)):
                raise ValueError(f"KinematicWorld: actuator {i} target is NaN")
            u_b[int(i)] = min(max(float(v), 0.0), 1.0)
        if duration_s is None:
            speeds = self.params.actuator_speed_per_s
            duration_s = max(abs(u_b[i] - u_a[i]) / speeds[i] for i in ACTUATOR_IDS)
        duration_s = max(0.0, float(duration_s))
        y = self._y[-1]
        m, before, after = object_motion(u_a, u_b, y, self.params)
        T = self._poses[-1]
        gain, slip = 1.0, False
        rotvec, dcentre = np.zeros(3), np.zeros(3)
        if np.abs(m).max() > _EPS:
            rotation = abs(m[0]) + abs(m[1])
            axis = (0 if abs(m[0]) >= abs(m[1]) else 2) if rotation > _EPS else None
            n = draw_motion(self.rng, self.cfg, rotation, axis)
            gain, slip = n.gain, n.slip
            rotvec = gain * np.array([m[0], 0.0, m[1]]) + n.drift_rotvec + n.jolt_rotvec
            dcentre = gain * np.array([0.0, m[2], m[3]]) + n.drift_trans + n.jolt_trans
        jump = after.newly_touching(before)
        if jump:
            j_rv, j_t = draw_switch_jump(self.rng, self.cfg)
            rotvec, dcentre = rotvec + j_rv, dcentre + j_t
        if np.abs(rotvec).max() > 0.0 or np.abs(dcentre).max() > 0.0:
            T = moved_pose(T, self.centre_obj, rotvec, dcentre)
        y_b = y + m[2]
        if not (after.pair or after.finger_3 or after.finger_4):  # nothing holds it: the offsets start anew
            y_b = 0.0
        t_end = now + duration_s
        self._append(t_end, T, u_b, y_b)
        self.motion_end_s = t_end
        self.log.append(MotionRecord(now, duration_s, {int(i): float(v) for i, v in targets.items()},
                                     tuple(float(x) for x in m), gain, slip, jump))

    def push(self, rotvec: np.ndarray, shift: np.ndarray) -> None:
        """The experimenter pushes the object now: turned by hand-frame ``rotvec`` (rad) about its centre and shifted
        by ``shift`` (m), at once. A motion under way is cut where it is (the fingers hold where they are then) and
        the pushed pose is a keyframe at the present time; the next motion starts from it."""
        rotvec, shift = np.asarray(rotvec, float).reshape(3), np.asarray(shift, float).reshape(3)
        if not (np.all(np.isfinite(rotvec)) and np.all(np.isfinite(shift))):
            raise ValueError("KinematicWorld.push: rotvec and shift must be finite 3-vectors")
        with self._lock:
            now = self.clock.now()
            self._cut(now)
            T = moved_pose(self._poses[-1], self.centre_obj, rotvec, shift)
            self._append(now, T, self._dict(self._actuators[-1]), self._y[-1])
            self.motion_end_s = max(self.motion_end_s, now)

    def wait_until_reached(self, timeout_s: float) -> bool:
        """Let the clock run until the last motion ends (True), or for ``timeout_s`` s if that is sooner (False)."""
        remaining = self.motion_end_s - self.clock.now()
        if remaining <= timeout_s:
            self.clock.wait(remaining)
            return True
        self.clock.wait(timeout_s)
        return False

    def read_state(self) -> HandState:
        """The actuators now, as servo feedback (ticks through each actuator's mapping; no current, no errors)."""
        now = self.clock.now()
        u = self.actuators_at(now)
        readings = {i: ActuatorReading(i, a.to_ticks(u[i]), u[i]) for i, a in self.description.actuators.items()}
        return HandState(readings, now)

    # ----------------------------------------------------------------------------------------- keyframes
    def _append(self, t: float, T: np.ndarray, u: dict[int, float], y: float) -> None:
        """A keyframe at time ``t`` (s); an instant motion gives two keyframes at one time (the later one wins)."""
        self._times.append(float(t))
        self._poses.append(T.copy())
        self._actuators.append(self._vector(u))
        self._y.append(float(y))
        self._postures.append(self._posture(u, y).as_vector())

    def _cut(self, t: float) -> None:
        """End the motion under way at time ``t`` (s) where it is then, so a new one starts from there."""
        if t >= self._times[-1]:
            if t > self._times[-1]:  # still since the last keyframe: a keyframe where the new motion starts
                self._times.append(float(t))
                self._poses.append(self._poses[-1].copy())
                self._actuators.append(self._actuators[-1].copy())
                self._y.append(self._y[-1])
                self._postures.append(self._postures[-1].copy())
            return
        T, u, p = self.pose_at(t), self.actuators_at(t), self.posture_at(t).as_vector()
        i, s = self._segment(t)
        y = (1 - s) * self._y[i] + s * self._y[i + 1]
        del self._times[i + 1:], self._poses[i + 1:], self._actuators[i + 1:], self._y[i + 1:], self._postures[i + 1:]
        self._times.append(float(t))
        self._poses.append(T)
        self._actuators.append(self._vector(u))
        self._y.append(float(y))
        self._postures.append(p)
