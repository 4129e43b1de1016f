"""The simulated hand-object world: a Model Q gaiting a grasped object, imperfectly, on a simulated clock.

    world = SimHand(T_hand_obj0, np.random.default_rng(seed))
    duration_s = world.mode_action(action)       # any object with .mode and .step (rad or m, hand frame)
    T = world.pose_at(t)                         # true T_hand_obj at any past time t (s), interpolated
    posture = world.posture_at(t)                # where the fingers and the palm rotary are at t

Each action is planned by the gait library (``hand.modelq.gaits.plan_action``) and executed through
``hand.modelq.ModelQ`` on a :class:`SimBackend` (every actuator target reached at once, no real-time
settling: ``settle=False``). The world's timeline is the plan's own waypoints, so durations, contact switches
and finger postures are the gait library's; the waypoint durations already include actuator travel at the
servo speeds of ``modelq_params.toml``. The object follows the gait's kinematics, waypoint by waypoint:

- the palm rotary turns the object about hand z while the coupled pair holds it (not while it is rewound
  during a regrasp), a push of finger 3/4 rolls it about hand x (push travel / lever arm), fingers 3+4 shift
  it along y, a squeeze moves it along z;
- imperfectly: one gain per action drawn from ``gain_range`` (with probability ``slip_prob`` a slip: gain from
  ``slip_gain`` plus a jolt), a drift about the axes the mode does not control and of the position (all axes,
  x included, which no mode can correct), and a small jump whenever a finger (re)takes the object (a contact
  switch: engage, regrasp).

Rotations turn the object about hand axes through its own bounding-sphere centre. The true pose is kept as
keyframes at every waypoint boundary and interpolated between them (rotation by scipy Slerp, so a one-axis
motion is exact); ``samples`` records it every 1 / ``sample_hz`` s during each action. Time only moves through
:meth:`SimHand.mode_action` and :meth:`SimHand.wait`. All randomness comes from the Generator passed in.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from hand.modelq.backend import ActuatorReading, HandState
from hand.modelq.description import ModelQDescription, load_description
from hand.modelq.executor import ModelQ
from hand.modelq.gaits import CLEAR, FINGER_3, FINGER_4, HOLD, TOUCH, GaitParams, GaitState, plan_action, posture

_EPS = 1e-12


@dataclass(frozen=True)
class SimConfig:
    """How imperfectly the simulated hand moves the object (SI units: rad, m, s).

    ``drift_rot_frac`` x |rotation of the action| + ``drift_rot_abs`` is the per-axis standard deviation of
    the rotation drift about the uncontrolled axes (all three for a translation); ``drift_trans`` (m) that of
    the position drift per action, every axis. ``switch_rot`` / ``switch_trans`` are RMS norms of the jump at
    each waypoint where a finger (re)takes the object; ``slip_rot`` / ``slip_trans`` of a slip's jolt.
    ``release_factor`` / ``open_factor``: a released / opened finger's pad sits this many bounding radii
    from the object's centre (1 = touching); ``sample_hz``: rate of the recorded dense trajectory.
    """

    gain_range: tuple[float, float] = (0.8, 1.2)
    drift_rot_frac: float = 0.03
    drift_rot_abs: float = math.radians(0.2)
    drift_trans: float = 0.0002
    slip_prob: float = 0.02
    slip_gain: tuple[float, float] = (0.0, 0.3)
    slip_rot: float = math.radians(2.0)
    slip_trans: float = 0.001
    switch_rot: float = math.radians(1.5)
    switch_trans: float = 0.0003
    release_factor: float = 1.3
    open_factor: float = 1.6
    sample_hz: float = 60.0

    def __post_init__(self) -> None:
        lo, hi = self.gain_range
        if not 0.0 <= lo <= hi:
            raise ValueError(f"SimConfig.gain_range must be 0 <= lo <= hi, got {self.gain_range!r}")
        if not 0.0 <= self.slip_prob <= 1.0:
            raise ValueError(f"SimConfig.slip_prob must be in [0, 1], got {self.slip_prob!r}")
        if self.sample_hz <= 0:
            raise ValueError(f"SimConfig.sample_hz must be positive, got {self.sample_hz!r}")
        object.__setattr__(self, "gain_range", (float(lo), float(hi)))
        object.__setattr__(self, "slip_gain", tuple(float(v) for v in self.slip_gain))


@dataclass(frozen=True)
class FingerPosture:
    """Where the hand is at one instant: palm rotary angle (rad), the signed object rotation (rad, about
    hand x) carried by the push of finger 3 and of finger 4 so far, and each finger's reach in bounding radii
    (order: pair a, pair b, finger 3, finger 4; 1 = touching the object)."""

    rotary_rad: float
    push_rad: tuple[float, float]
    reach: tuple[float, float, float, float]

    def as_vector(self) -> np.ndarray:
        """The posture as 7 numbers (rotary, push 3, push 4, reach x 4), for interpolation."""
        return np.array([self.rotary_rad, *self.push_rad, *self.reach], float)

    @classmethod
    def from_vector(cls, v: np.ndarray) -> FingerPosture:
        """Inverse of :meth:`as_vector`."""
        return cls(float(v[0]), (float(v[1]), float(v[2])), (float(v[3]), float(v[4]), float(v[5]), float(v[6])))


@dataclass(frozen=True)
class SimActionRecord:
    """One simulated action: what was asked, what the gait planned, what the object did (SI units).

    ``gain`` the one drawn for the action, ``slip`` whether it slipped, ``motion`` the planned object motion
    (rad or m, signed, along the mode's axis), ``switches`` the contact switch kinds, ``jumps`` how many
    re-grasp jumps were applied, ``waypoints`` the gait's waypoint count.
    """

    index: int
    mode: str
    step: float
    achieved: float
    t_start: float
    duration_s: float
    gain: float
    slip: bool
    motion: float
    switches: tuple[str, ...]
    jumps: int
    waypoints: int


class SimBackend:
    """A HandBackend for ModelQ that reaches every actuator target at once; records what it was sent."""

    def __init__(self, description: ModelQDescription, initial: dict[int, float] | None = None) -> None:
        self.description = description
        self.positions: dict[int, float] = {i: 0.0 for i in description.actuators}
        self.positions.update(initial or {})
        self.sent: list[dict[int, float]] = []

    def send(self, targets: dict[int, float]) -> None:
        """Record normalized targets and move there (instantly)."""
        clean = {int(i): float(u) for i, u in targets.items()}
        self.sent.append(clean)
        self.positions.update(clean)

    def wait_until_reached(self, timeout_s: float) -> bool:
        """Always reached: the simulated servos have no travel time of their own."""
        return True

    def read_state(self) -> HandState:
        """The present positions as servo feedback (ticks through each actuator's mapping)."""
        readings = {i: ActuatorReading(i, a.to_ticks(self.positions[i]), self.positions[i])
                    for i, a in self.description.actuators.items()}
        return HandState(readings, 0.0)


def _reach(status: str, cfg: SimConfig) -> float:
    """A finger's pad distance in bounding radii for a contact status."""
    if status in (HOLD, TOUCH):
        return 1.0
    return cfg.release_factor if status == CLEAR else cfg.open_factor


def posture_of(state: GaitState, params: GaitParams, cfg: SimConfig) -> FingerPosture:
    """The finger posture that realises a gait state (see :class:`FingerPosture`)."""
    push = [0.0, 0.0]
    for j, finger in enumerate((FINGER_3, FINGER_4)):
        status = state.finger_3 if finger == FINGER_3 else state.finger_4
        if state.push_finger == finger and status == TOUCH:
            sign = 1.0 if finger == params.rot_x_positive_finger else -1.0
            push[j] = sign * state.push_used_m / params.push_lever_arm_m
    pair = _reach(state.pair, cfg)
    return FingerPosture(state.rotary_rad, (push[0], push[1]),
                         (pair, pair, _reach(state.finger_3, cfg), _reach(state.finger_4, cfg)))


def waypoint_motion(prev: GaitState, new: GaitState, params: GaitParams) -> np.ndarray:
    """The object's planned motion over one waypoint, hand frame: (rot x rad, rot z rad, trans y m, trans z m).

    The rotary moves the object only while the pair holds it before and after; a push only while the same
    finger touches before and after.
    """
    rot_z = new.rotary_rad - prev.rotary_rad if prev.pair == HOLD and new.pair == HOLD else 0.0
    rot_x = 0.0
    p = new.push_finger
    if p is not None and prev.push_finger == p:
        before = prev.finger_3 if p == FINGER_3 else prev.finger_4
        after = new.finger_3 if p == FINGER_3 else new.finger_4
        if before == TOUCH and after == TOUCH:
            sign = 1.0 if p == params.rot_x_positive_finger else -1.0
            rot_x = sign * (new.push_used_m - prev.push_used_m) / params.push_lever_arm_m
    return np.array([rot_x, rot_z, new.y_offset_m - prev.y_offset_m, new.z_offset_m - prev.z_offset_m])


def _regrasps(prev: GaitState, new: GaitState) -> bool:
    """Whether some finger takes hold of the object at this waypoint (a contact switch that may jolt it)."""
    return bool(new.holding - prev.holding)


def _moved(T: np.ndarray, centre_obj: np.ndarray, rotvec: np.ndarray, dcentre: np.ndarray) -> np.ndarray:
    """T_hand_obj turned by hand-frame ``rotvec`` about the object's centre and shifted by ``dcentre`` (m)."""
    R = Rotation.from_rotvec(rotvec).as_matrix() @ T[:3, :3]
    centre = T[:3, :3] @ centre_obj + T[:3, 3] + dcentre
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R, centre - R @ centre_obj
    return out


class SimHand:
    """The simulated world (see the module docstring): true object pose, hand, clock."""

    def __init__(self, T_hand_obj0: np.ndarray, rng: np.random.Generator, config: SimConfig = SimConfig(),
                 description: ModelQDescription | None = None, centre_obj: np.ndarray | None = None,
                 t0: float = 0.0) -> None:
        T0 = np.asarray(T_hand_obj0, float)
        if T0.shape != (4, 4) or not np.all(np.isfinite(T0)):
            raise ValueError(f"SimHand: T_hand_obj0 must be a finite 4x4 pose, got shape {T0.shape}")
        self.rng, self.cfg = rng, config
        self.description = description if description is not None else load_description()
        self.params = self.description.gait
        self.centre_obj = np.zeros(3) if centre_obj is None else np.asarray(centre_obj, float)
        state = GaitState()
        self.backend = SimBackend(self.description)
        self.modelq = ModelQ(self.backend, self.description, state=state, settle=False)
        self.backend.send(posture(state, self.params))
        self._t = float(t0)
        self._times: list[float] = [self._t]
        self._poses: list[np.ndarray] = [T0.copy()]
        self._postures: list[np.ndarray] = [posture_of(state, self.params, config).as_vector()]
        self.log: list[SimActionRecord] = []
        self.samples: list[tuple[float, np.ndarray]] = [(self._t, T0.copy())]

    # ----------------------------------------------------------------------------------------- queries
    @property
    def t(self) -> float:
        """The simulated time now (s)."""
        return self._t

    @property
    def T_hand_obj(self) -> np.ndarray:
        """The true object pose now (4x4, m)."""
        return self._poses[-1].copy()

    @property
    def gait_state(self) -> GaitState:
        """The gait library's mode state now."""
        return self.modelq.state

    def _segment(self, t: float) -> tuple[int, float]:
        """Keyframe index i and fraction s in [0, 1] with t between keyframes i and i + 1."""
        i = bisect.bisect_right(self._times, t) - 1
        if i < 0:
            raise ValueError(f"SimHand: time {t:.4f} s is before the start of the simulation")
        if i >= len(self._times) - 1:
            return len(self._times) - 1, 0.0
        t0, t1 = self._times[i], self._times[i + 1]
        return i, (t - t0) / (t1 - t0) if t1 > t0 else 1.0

    def pose_at(self, t: float) -> np.ndarray:
        """The true T_hand_obj (4x4, m) at time ``t`` (s), interpolated; the last pose after the last keyframe."""
        i, s = self._segment(t)
        if s <= 0.0:
            return self._poses[i].copy()
        A, B = self._poses[i], self._poses[i + 1]
        R = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([A[:3, :3], B[:3, :3]])))([s]).as_matrix()[0]
        cA, cB = A[:3, :3] @ self.centre_obj + A[:3, 3], B[:3, :3] @ self.centre_obj + B[:3, 3]
        out = np.eye(4)
        out[:3, :3], out[:3, 3] = R, (1 - s) * cA + s * cB - R @ self.centre_obj
        return out

    def posture_at(self, t: float) -> FingerPosture:
        """The finger posture at time ``t`` (s), linearly interpolated over each waypoint."""
        i, s = self._segment(t)
        v = self._postures[i] if s <= 0.0 else (1 - s) * self._postures[i] + s * self._postures[i + 1]
        return FingerPosture.from_vector(v)

    # ----------------------------------------------------------------------------------------- actions
    def wait(self, dt: float) -> None:
        """Let ``dt`` seconds pass with the hand still (negative values are ignored)."""
        self._t += max(0.0, float(dt))

    def mode_action(self, action) -> float:
        """Plan ``action`` with the gait library, run it through ModelQ, move the object; returns its duration (s).

        Raises hand.faults.UnsupportedModeError (before anything moves) for ``trans_x`` or an unknown mode.
        """
        before = self.modelq.state
        plan = plan_action(action, before, self.params)
        self.modelq.execute(plan, action.mode, float(action.step))
        cfg, rng = self.cfg, self.rng
        prevs = ([before] + [w.state for w in plan.waypoints])[:len(plan.waypoints)]
        if not plan.waypoints:  # nothing to do (e.g. a translation at the end of its range): nothing moves
            self.log.append(SimActionRecord(len(self.log), action.mode, float(action.step), float(plan.achieved),
                                            self._t, 0.0, 1.0, False, 0.0, (), 0, 0))
            return 0.0
        motions = np.array([waypoint_motion(p, w.state, self.params) for p, w in zip(prevs, plan.waypoints,
                                                                                    strict=True)]).reshape(-1, 4)
        slip = bool(rng.random() < cfg.slip_prob)
        gain = float(rng.uniform(*(cfg.slip_gain if slip else cfg.gain_range)))
        is_rot = action.mode.startswith("rot")
        rot_total = float(np.abs(motions[:, :2]).sum())
        sd = cfg.drift_rot_frac * rot_total + cfg.drift_rot_abs
        drift_rv = rng.normal(0.0, sd, 3)
        if is_rot:
            drift_rv[0 if action.mode == "rot_x" else 2] = 0.0
        drift_t = rng.normal(0.0, cfg.drift_trans, 3)
        if slip:
            drift_rv += rng.normal(0.0, cfg.slip_rot / math.sqrt(3.0), 3)
            drift_t += rng.normal(0.0, cfg.slip_trans / math.sqrt(3.0), 3)
        amount = np.abs(motions).sum(axis=1)  # one action moves along one axis only: no unit mixing
        durations = np.array([w.duration_s for w in plan.waypoints])
        share = amount / amount.sum() if amount.sum() > _EPS else (
            durations / durations.sum() if durations.sum() > 0 else np.ones(len(durations)) / max(1, len(durations)))
        t_start, T, jumps = self._t, self._poses[-1], 0
        for prev, wp, m, w in zip(prevs, plan.waypoints, motions, share, strict=True):
            rotvec = gain * np.array([m[0], 0.0, m[1]]) + w * drift_rv
            dcentre = gain * np.array([0.0, m[2], m[3]]) + w * drift_t
            if _regrasps(prev, wp.state):
                jumps += 1
                rotvec = rotvec + rng.normal(0.0, cfg.switch_rot / math.sqrt(3.0), 3)
                dcentre = dcentre + rng.normal(0.0, cfg.switch_trans / math.sqrt(3.0), 3)
            T = _moved(T, self.centre_obj, rotvec, dcentre)
            self._keyframe(self._t + wp.duration_s, T, posture_of(wp.state, self.params, cfg))
        duration = self._t - t_start
        self._record_samples(t_start)
        axis_motion = {"rot_x": 0, "rot_z": 1, "trans_y": 2, "trans_z": 3}[action.mode]
        self.log.append(SimActionRecord(len(self.log), action.mode, float(action.step), float(plan.achieved),
                                        t_start, duration, gain, slip, float(motions[:, axis_motion].sum()),
                                        tuple(s.kind for s in plan.switches), jumps, len(plan.waypoints)))
        return duration

    def _keyframe(self, t: float, T: np.ndarray, posture: FingerPosture) -> None:
        """Append a keyframe at time t (s) and move the clock there."""
        self._t = float(t)
        self._times.append(self._t)
        self._poses.append(T.copy())
        self._postures.append(posture.as_vector())

    def _record_samples(self, t_start: float) -> None:
        """Append the dense trajectory of the action that ran from ``t_start`` to now."""
        dt = 1.0 / self.cfg.sample_hz
        k = math.floor(t_start / dt + 1e-9) + 1
        while k * dt < self._t - 1e-9:
            self.samples.append((k * dt, self.pose_at(k * dt)))
            k += 1
        self.samples.append((self._t, self._poses[-1].copy()))

