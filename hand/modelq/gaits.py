"""The Model Q finger-gait library: mode actions in, actuator waypoints out (pure functions).

A mode action (``mode``, ``step``) is turned into a sequence of ``Waypoint``: normalized targets in [0, 1]
(0 = open) for actuators 1 (coupled pair), 2 (palm rotary), 3 and 4 (individual fingers), each with the
time it should take, plus the contact switches that make the motion a finger gait. A ``GaitState`` (which
fingers hold, rotary angle, push stroke used, squeeze used, object offsets) is carried across actions so a
gait continues where the last action left it.

Kinematics are a first-order approximation, stated here once:
- rot_z: the coupled pair holds the object rigidly, so the object turns by exactly the rotary's angle.
- rot_x: the pair is a frictionless axle; the pushing fingertip moves ``tip_travel_per_unit_m`` metres per
  unit of normalized closure and rolls the object without slip at ``push_lever_arm_m`` from the axle,
  so angle = tip travel / lever arm.
- trans_y: fingers 3 and 4 move antagonistically; the object follows their tips (``tip_travel_per_unit_m``
  per unit closure) and the pair's flexures comply.
- trans_z: squeezing all four fingers beyond their grasp closure draws the object toward the palm by
  ``squeeze_z_per_unit_m`` per unit; a regrasp re-takes the object at the other end of the squeeze stroke.
Flexure deflection, slip and the dependence of contact closure on object size are ignored.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Protocol

from hand.faults import UnsupportedModeError
from hand.modelq.modes import MODES

PAIR, ROTARY, FINGER_3, FINGER_4 = 1, 2, 3, 4
ACTUATOR_IDS = (PAIR, ROTARY, FINGER_3, FINGER_4)
_EPS = 1e-9

# Finger contact status names used in GaitState
OPEN, CLEAR, TOUCH, HOLD = "open", "clear", "touch", "hold"


class ModeActionLike(Protocol):
    """Anything with a mode name and a signed step (rad for rotations, m for translations)."""

    @property
    def mode(self) -> str: ...

    @property
    def step(self) -> float: ...


@dataclass(frozen=True)
class GaitParams:
    """Every number the gait library uses (SI units; closures normalized to [0, 1], 0 = open)."""

    rotary_min_rad: float = math.radians(-55.0)
    rotary_max_rad: float = math.radians(55.0)
    pair_grasp: float = 0.55
    pair_clear: float = 0.35
    finger_grasp: float = 0.50
    finger_contact: float = 0.42
    finger_clear: float = 0.25
    rot_z_rewind_fraction: float = 1.0
    rot_x_positive_finger: int = FINGER_3
    rot_x_realign_tolerance_rad: float = math.radians(1.0)
    push_stroke_m: float = 0.020
    push_lever_arm_m: float = 0.030
    tip_travel_per_unit_m: float = 0.12
    trans_y_max_m: float = 0.012
    squeeze_stroke: float = 0.15
    squeeze_z_per_unit_m: float = 0.06
    trans_z_max_m: float = 0.020
    rot_speed_rad_s: float = 0.6
    trans_speed_m_s: float = 0.02
    actuator_speed_per_s: dict[int, float] = field(
        default_factory=lambda: {PAIR: 1.0, ROTARY: 1.2, FINGER_3: 1.0, FINGER_4: 1.0}
    )
    switch_settle_s: float = 0.15
    min_waypoint_s: float = 0.05


@dataclass(frozen=True)
class GaitState:
    """The hand's mode state; offsets and angles in the hand frame (m, rad)."""

    pair: str = HOLD
    finger_3: str = CLEAR
    finger_4: str = CLEAR
    rotary_rad: float = 0.0
    push_finger: int | None = None
    push_used_m: float = 0.0
    squeeze_pair: float = 0.0
    squeeze_34: float = 0.0
    y_offset_m: float = 0.0
    z_offset_m: float = 0.0

    @property
    def holding(self) -> frozenset[int]:
        """Actuator ids whose fingers hold (or push) the object."""
        status = {PAIR: self.pair, FINGER_3: self.finger_3, FINGER_4: self.finger_4}
        return frozenset(i for i, s in status.items() if s in (HOLD, TOUCH))


@dataclass(frozen=True)
class Waypoint:
    """Targets for all four actuators (normalized), the time to reach them (s), and the state after."""

    targets: dict[int, float]
    duration_s: float
    label: str
    state: GaitState
    switch: bool = False


@dataclass(frozen=True)
class ContactSwitch:
    """One contact switch of a gait: ``kind`` (e.g. 'rot_z_regrasp') and a human-readable detail."""

    kind: str
    detail: str


@dataclass(frozen=True)
class GaitPlan:
    """The waypoints of one action, its contact switches, the state at its end and the step achieved."""

    waypoints: tuple[Waypoint, ...]
    switches: tuple[ContactSwitch, ...]
    state: GaitState
    achieved: float

    @property
    def duration_s(self) -> float:
        """Sum of the waypoint durations (s)."""
        return float(sum(w.duration_s for w in self.waypoints))


def check_mode(mode: str) -> None:
    """Raise UnsupportedModeError unless ``mode`` is one the Model Q can perform."""
    if mode == "trans_x":
        raise UnsupportedModeError(
            "mode 'trans_x' is not possible on the Model Q: no finger pair can push the object along the "
            "hand's x axis; use rot_x, rot_z, trans_y or trans_z"
        )
    if mode not in MODES:
        raise UnsupportedModeError(f"unknown mode {mode!r}; the Model Q performs {', '.join(MODES)}")


def rotary_to_normalized(angle_rad: float, params: GaitParams) -> float:
    """Palm rotary angle (rad) to actuator 2's normalized command (0 at the negative limit)."""
    return (angle_rad - params.rotary_min_rad) / (params.rotary_max_rad - params.rotary_min_rad)


def normalized_to_rotary(u: float, params: GaitParams) -> float:
    """Actuator 2's normalized command to the palm rotary angle (rad)."""
    return params.rotary_min_rad + u * (params.rotary_max_rad - params.rotary_min_rad)


def _finger_closure(status: str, finger: int, state: GaitState, params: GaitParams) -> float:
    """Normalized closure of finger 3 or 4 in a given contact status."""
    dy_u = state.y_offset_m / params.tip_travel_per_unit_m
    shift = -dy_u if finger == FINGER_3 else dy_u  # +y moves the object toward finger 3: 3 opens, 4 closes
    if status == OPEN:
        return 0.0
    if status == CLEAR:
        return params.finger_clear
    if status == TOUCH:
        used = state.push_used_m if state.push_finger == finger else 0.0
        return params.finger_contact + shift + used / params.tip_travel_per_unit_m
    return params.finger_grasp + state.squeeze_34 + shift


def posture(state: GaitState, params: GaitParams) -> dict[int, float]:
    """Normalized targets of actuators 1..4 that realise a gait state."""
    pair = {OPEN: 0.0, CLEAR: params.pair_clear}.get(state.pair, params.pair_grasp + state.squeeze_pair)
    return {
        PAIR: pair,
        ROTARY: rotary_to_normalized(state.rotary_rad, params),
        FINGER_3: _finger_closure(state.finger_3, FINGER_3, state, params),
        FINGER_4: _finger_closure(state.finger_4, FINGER_4, state, params),
    }


class _Builder:
    """Accumulates waypoints from successive states (the one mutable helper; used inside a plan only)."""

    def __init__(self, state: GaitState, params: GaitParams) -> None:
        self.state = state
        self.params = params
        self.targets = posture(state, params)
        self.waypoints: list[Waypoint] = []
        self.switches: list[ContactSwitch] = []

    def go(self, label: str, switch: bool = False, motion: float = 0.0, speed: float = 1.0, **changes) -> None:
        """Append a waypoint to the state with ``changes``; ``motion`` is object travel at ``speed``."""
        new = replace(self.state, **changes)
        targets = posture(new, self.params)
        if not switch and motion <= _EPS and all(abs(targets[i] - self.targets[i]) < _EPS for i in targets):
            self.state = new
            return
        actuator_s = max(abs(targets[i] - self.targets[i]) / self.params.actuator_speed_per_s[i] for i in targets)
        duration = max(actuator_s, motion / speed, self.params.min_waypoint_s)
        if switch:
            duration += self.params.switch_settle_s
        self.waypoints.append(Waypoint(targets, duration, label, new, switch))
        self.state, self.targets = new, targets

    def event(self, kind: str, detail: str) -> None:
        """Record a contact switch."""
        self.switches.append(ContactSwitch(kind, detail))

    def plan(self, achieved: float) -> GaitPlan:
        """The finished plan."""
        return GaitPlan(tuple(self.waypoints), tuple(self.switches), self.state, achieved)


_NAMES = {PAIR: "pair", FINGER_3: "finger_3", FINGER_4: "finger_4"}


def _grasp_with(b: _Builder, fingers: tuple[int, ...], record: bool = True) -> None:
    """Close those of the named fingers (PAIR, FINGER_3, FINGER_4) that do not hold yet, in one waypoint."""
    todo = [f for f in fingers if getattr(b.state, _NAMES[f]) != HOLD]
    if not todo:
        return
    changes: dict = {_NAMES[f]: HOLD for f in todo}
    if b.state.push_finger in todo:
        changes.update(push_finger=None, push_used_m=0.0)
    label = " + ".join(_NAMES[f].replace("_", " ") for f in todo) + " grasp"
    b.go(label, switch=True, **changes)
    if record:
        b.event("engage", f"{label} the object")


def _release_34(b: _Builder, record: bool = True) -> None:
    """Move fingers 3 and 4 clear of the object (if they touch it), in one waypoint."""
    if b.state.finger_3 in (HOLD, TOUCH) or b.state.finger_4 in (HOLD, TOUCH):
        b.go("fingers 3+4 release", switch=True, finger_3=CLEAR, finger_4=CLEAR, push_finger=None,
             push_used_m=0.0)
        if record:
            b.event("release", "fingers 3+4 release the object")


def _handover_rotary(b: _Builder, angle_rad: float, kind: str, detail: str) -> None:
    """Hand the object to fingers 3+4, open the pair, turn the rotary to ``angle_rad``, regrasp, release."""
    _grasp_with(b, (FINGER_3, FINGER_4), record=False)
    b.go("pair releases", switch=True, pair=CLEAR)
    b.go("rotary rewinds", rotary_rad=angle_rad)
    b.go("pair regrasps", switch=True, pair=HOLD)
    _release_34(b, record=False)
    b.event(kind, detail)


def plan_rot_z(step_rad: float, state: GaitState, params: GaitParams) -> GaitPlan:
    """Rotate the object about the hand z axis by ``step_rad`` with the palm rotary, regrasping at its limits."""
    b = _Builder(state, params)
    _grasp_with(b, (PAIR,))
    _release_34(b)
    remaining = step_rad
    while abs(remaining) > _EPS:
        limit = params.rotary_max_rad if remaining > 0 else params.rotary_min_rad
        room = limit - b.state.rotary_rad
        if abs(remaining) <= abs(room) + _EPS:
            b.go("rotary turns", motion=abs(remaining), speed=params.rot_speed_rad_s,
                 rotary_rad=b.state.rotary_rad + remaining)
            break
        if abs(room) > _EPS:
            b.go("rotary turns to its limit", motion=abs(room), speed=params.rot_speed_rad_s, rotary_rad=limit)
            remaining -= room
        rewind = -math.copysign(params.rot_z_rewind_fraction * abs(limit), remaining)
        if abs(rewind - limit) < _EPS:
            raise ValueError("rot_z_rewind_fraction leaves no rotary travel after a regrasp")
        detail = f"regrasp at {math.degrees(limit):+.1f} deg, rotary rewound to {math.degrees(rewind):+.1f} deg"
        _handover_rotary(b, rewind, "rot_z_regrasp", detail)
    return b.plan(step_rad)


def plan_rot_x(step_rad: float, state: GaitState, params: GaitParams) -> GaitPlan:
    """Roll the object about the hand x axis: the pair is the axle, finger 3 (+) or 4 (-) pushes it round."""
    b = _Builder(state, params)
    _grasp_with(b, (PAIR,))
    if abs(b.state.rotary_rad) > params.rot_x_realign_tolerance_rad:
        _handover_rotary(b, 0.0, "realign", "rotary realigned to 0 deg so the axle lies along hand x")
    if abs(step_rad) <= _EPS:
        return b.plan(0.0)
    other = FINGER_4 if params.rot_x_positive_finger == FINGER_3 else FINGER_3
    pusher = params.rot_x_positive_finger if step_rad > 0 else other
    pusher_name, other_name = (f"finger_{pusher}", f"finger_{FINGER_3 + FINGER_4 - pusher}")
    if b.state.push_finger != pusher or getattr(b.state, pusher_name) != TOUCH:
        changes = {other_name: CLEAR} if getattr(b.state, other_name) in (HOLD, TOUCH) else {}
        b.go(f"finger {pusher} engages", switch=True, push_finger=pusher, push_used_m=0.0,
             **{pusher_name: TOUCH}, **changes)
        b.event("engage", f"finger {pusher} engages to push")
    travel = abs(step_rad) * params.push_lever_arm_m
    while travel > _EPS:
        avail = params.push_stroke_m - b.state.push_used_m
        if travel <= avail + _EPS:
            b.go(f"finger {pusher} pushes", motion=travel / params.push_lever_arm_m,
                 speed=params.rot_speed_rad_s, push_used_m=min(b.state.push_used_m + travel, params.push_stroke_m))
            break
        if avail > _EPS:
            b.go(f"finger {pusher} pushes to the end of its stroke", motion=avail / params.push_lever_arm_m,
                 speed=params.rot_speed_rad_s, push_used_m=params.push_stroke_m)
            travel -= avail
        b.go(f"finger {pusher} withdraws", switch=True, **{pusher_name: CLEAR})
        b.go(f"finger {pusher} re-engages", switch=True, push_used_m=0.0, **{pusher_name: TOUCH})
        b.event("rot_x_reengage", f"finger {pusher} withdrew and re-engaged at the end of its stroke")
    return b.plan(step_rad)


def plan_trans_y(step_m: float, state: GaitState, params: GaitParams) -> GaitPlan:
    """Translate the object along hand y by antagonistic motion of fingers 3 and 4 (clipped to the range)."""
    b = _Builder(state, params)
    _grasp_with(b, (FINGER_3, FINGER_4))
    target = min(max(b.state.y_offset_m + step_m, -params.trans_y_max_m), params.trans_y_max_m)
    achieved = target - b.state.y_offset_m
    b.go("fingers 3+4 shift the object", motion=abs(achieved), speed=params.trans_speed_m_s, y_offset_m=target)
    return b.plan(achieved)


def _squeeze_regrasp(b: _Builder, squeeze: float) -> None:
    """Re-take the object group by group at squeeze level ``squeeze``: pair first, then fingers 3+4."""
    b.go("pair releases", switch=True, pair=CLEAR)
    b.go("pair regrasps", switch=True, pair=HOLD, squeeze_pair=squeeze)
    b.go("fingers 3+4 release", switch=True, finger_3=CLEAR, finger_4=CLEAR)
    b.go("fingers 3+4 regrasp", switch=True, finger_3=HOLD, finger_4=HOLD, squeeze_34=squeeze)


def plan_trans_z(step_m: float, state: GaitState, params: GaitParams) -> GaitPlan:
    """Translate the object along hand z: squeeze (toward the palm, -z) or relax (+z), regrasping per stroke."""
    b = _Builder(state, params)
    _grasp_with(b, (PAIR, FINGER_3, FINGER_4))
    if abs(b.state.squeeze_pair - b.state.squeeze_34) > _EPS:  # left unequal by an interrupted regrasp
        _squeeze_regrasp(b, b.state.squeeze_pair)
    target = min(max(b.state.z_offset_m + step_m, -params.trans_z_max_m), params.trans_z_max_m)
    achieved = target - b.state.z_offset_m
    k = params.squeeze_z_per_unit_m
    remaining = achieved
    while abs(remaining) > _EPS:
        s = b.state.squeeze_pair
        room = (params.squeeze_stroke - s) if remaining < 0 else s  # normalized squeeze available
        need = abs(remaining) / k
        sign = 1.0 if remaining < 0 else -1.0  # squeezing (+) moves the object toward the palm (-z)
        if need <= room + _EPS:
            new_s = min(max(s + sign * need, 0.0), params.squeeze_stroke)
            b.go("fingers squeeze" if sign > 0 else "fingers relax", motion=abs(remaining),
                 speed=params.trans_speed_m_s, squeeze_pair=new_s, squeeze_34=new_s, z_offset_m=target)
            break
        if room > _EPS:
            z_new = b.state.z_offset_m - sign * room * k
            b.go("fingers squeeze to the end of the stroke" if sign > 0 else "fingers relax fully",
                 motion=room * k, speed=params.trans_speed_m_s, squeeze_pair=s + sign * room,
                 squeeze_34=s + sign * room, z_offset_m=z_new)
            remaining -= -sign * room * k
        reset = 0.0 if sign > 0 else params.squeeze_stroke
        _squeeze_regrasp(b, reset)
        b.event("trans_z_regrasp", f"regrasp at the end of the squeeze stroke, squeeze reset to {reset:.2f}")
    return b.plan(achieved)


#: index of each mode's component in :func:`waypoint_motion`
MOTION_INDEX: dict[str, int] = {"rot_x": 0, "rot_z": 1, "trans_y": 2, "trans_z": 3}


def waypoint_motion(prev: GaitState, new: GaitState, params: GaitParams) -> tuple[float, float, float, float]:
    """The object's planned motion over one waypoint, hand frame: (rot x rad, rot z rad, trans y m, trans z m).

    The rotary moves the object only while the pair holds it before and after; a push only while the same
    finger touches before and after (components in the order of MOTION_INDEX).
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
    return rot_x, rot_z, new.y_offset_m - prev.y_offset_m, new.z_offset_m - prev.z_offset_m


_PLANNERS = {"rot_x": plan_rot_x, "rot_z": plan_rot_z, "trans_y": plan_trans_y, "trans_z": plan_trans_z}


def plan_action(action: ModeActionLike, state: GaitState, params: GaitParams) -> GaitPlan:
    """Waypoints, contact switches and end state for one mode action (step in rad or m)."""
    check_mode(action.mode)
    step = float(action.step)
    if not math.isfinite(step):
        raise ValueError(f"mode action step must be finite, got {action.step!r}")
    return _PLANNERS[action.mode](step, state, params)


def plan_posture(state: GaitState, params: GaitParams, label: str, **changes) -> GaitPlan:
    """A one-waypoint plan to a state with ``changes`` (open, home, grasp)."""
    b = _Builder(state, params)
    b.go(label, switch=True, **changes)
    return b.plan(0.0)


def plan_open(state: GaitState, params: GaitParams) -> GaitPlan:
    """Open every finger (the rotary stays where it is)."""
    return plan_posture(state, params, "open all fingers", pair=OPEN, finger_3=OPEN, finger_4=OPEN,
                        push_finger=None, push_used_m=0.0)


def plan_home(state: GaitState, params: GaitParams) -> GaitPlan:
    """Open every finger and centre the rotary; resets every offset of the mode state."""
    return plan_posture(state, params, "home", pair=OPEN, finger_3=OPEN, finger_4=OPEN, rotary_rad=0.0,
                        push_finger=None, push_used_m=0.0, squeeze_pair=0.0, squeeze_34=0.0,
                        y_offset_m=0.0, z_offset_m=0.0)


def plan_grasp(state: GaitState, params: GaitParams) -> GaitPlan:
    """Close the coupled pair on the object (fingers 3 and 4 clear): the starting grasp of every gait."""
    return plan_posture(state, params, "pair grasps", pair=HOLD, finger_3=CLEAR, finger_4=CLEAR,
                        push_finger=None, push_used_m=0.0)
