"""``ModelQ``: the gait library's front end, turning mode actions into waypoints that drive any HandBackend,
and measuring what each action achieved from the backend's readings.

For every waypoint ModelQ sends the targets with the waypoint's planned duration, waits for the backend, and reads
the actuators back. The achieved motion of an action is summed over its waypoints: the waypoint's planned object
motion along the mode's axis (hand.modelq.gaits.waypoint_motion) times the fraction of its planned actuator motion
that the actuators actually made (the measured change of the normalized positions projected on the planned one).
For rot_z that is exactly the palm rotary's turn read from its Present Position while the pair holds; a finger
blocked half-way, an overload hold or a servo that never moved shows as less, whatever the plan said.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from hand.modelq.backend import HandBackend, HandState
from hand.modelq.description import ModelQDescription, load_description
from hand.modelq.gaits import (
    MOTION_INDEX,
    ROTARY,
    ContactSwitch,
    GaitPlan,
    GaitState,
    ModeActionLike,
    normalized_to_rotary,
    plan_action,
    plan_grasp,
    plan_home,
    plan_open,
    posture,
    waypoint_motion,
)
from qgait.clock import Clock, WallClock

_EPS = 1e-9


@dataclass(frozen=True)
class ActionResult:
    """What one action did (SI units: rad or m along the mode's axis, s).

    ``requested`` the step asked for; ``planned`` the motion the gait library planned (less than requested where a
    stroke's range clips it); ``achieved`` the motion measured from the backend's readings (module docstring);
    ``duration_s`` the planned duration and ``elapsed_s`` the time it took on the clock; ``unreached`` the labels
    of waypoints the backend did not reach in time; ``state`` the gait state carried on; ``readings`` the
    actuators' feedback after the last waypoint (None when nothing was sent).
    """

    mode: str
    requested: float
    achieved: float
    duration_s: float
    elapsed_s: float
    waypoints_sent: int
    contact_switches: tuple[ContactSwitch, ...]
    unreached: tuple[str, ...]
    state: GaitState
    planned: float = 0.0
    readings: HandState | None = None


def reached_fraction(planned: dict[int, float], measured: dict[int, float]) -> float:
    """The fraction of a planned actuator motion (normalized change per actuator id) that the measured change made:
    the projection <measured, planned> / <planned, planned> over the planned ids (1 for a motion of nothing)."""
    norm = sum(d * d for d in planned.values())
    if norm < _EPS * _EPS:
        return 1.0
    return sum(measured.get(i, 0.0) * d for i, d in planned.items()) / norm


class ModelQ:
    """The gait library's front end: turns mode actions into waypoints, drives a HandBackend with them and measures
    the result (module docstring). ``clock`` times the actions and the dwell after each contact switch (``settle``:
    the dwell of ``switch_settle_s`` after a switch waypoint, for backends that return as soon as the servos stop;
    a simulated world already spends the waypoint's planned duration, dwell included)."""

    def __init__(self, backend: HandBackend, description: ModelQDescription | None = None,
                 state: GaitState | None = None, settle: bool = True, clock: Clock | None = None) -> None:
        self.backend = backend
        self.settle = settle
        self.clock = clock if clock is not None else WallClock()
        self.description = description if description is not None else load_description()
        self._state = state if state is not None else GaitState()

    @property
    def state(self) -> GaitState:
        """The mode state carried across actions."""
        return self._state

    def sync_rotary_from_backend(self) -> None:
        """Set the mode state's rotary angle from the servo's present position (e.g. at start-up)."""
        u = self.backend.read_state().actuators[ROTARY].normalized
        self._state = dataclasses.replace(self._state, rotary_rad=normalized_to_rotary(u, self.description.gait))

    def mode_action(self, action: ModeActionLike) -> ActionResult:
        """Perform one mode action (step in rad or m, hand frame); raises UnsupportedModeError for trans_x."""
        plan = plan_action(action, self._state, self.description.gait)
        return self.execute(plan, action.mode, float(action.step))

    def open(self) -> ActionResult:
        """Open every finger."""
        return self.execute(plan_open(self._state, self.description.gait), "open", 0.0)

    def home(self) -> ActionResult:
        """Open every finger and centre the rotary."""
        return self.execute(plan_home(self._state, self.description.gait), "home", 0.0)

    def grasp(self) -> ActionResult:
        """Close the coupled pair on the object (the start of every gait)."""
        return self.execute(plan_grasp(self._state, self.description.gait), "grasp", 0.0)

    def execute(self, plan: GaitPlan, mode: str, requested: float) -> ActionResult:
        """Send each waypoint, wait for it, read the actuators back, and advance the mode state waypoint by
        waypoint; the achieved motion is measured (module docstring)."""
        ex, params = self.description.execution, self.description.gait
        axis = MOTION_INDEX.get(mode)
        t0 = self.clock.now()
        unreached = []
        achieved = 0.0
        readings = self.backend.read_state() if plan.waypoints else None
        prev_state, prev_targets = self._state, posture(self._state, params)
        for wp in plan.waypoints:
            self.backend.send(wp.targets, wp.duration_s)
            if not self.backend.wait_until_reached(wp.duration_s * ex.wait_timeout_factor + ex.wait_timeout_margin_s):
                unreached.append(wp.label)
            if wp.switch and self.settle:
                self.clock.wait(params.switch_settle_s)
            after = self.backend.read_state()
            if axis is not None:
                motion = waypoint_motion(prev_state, wp.state, params)[axis]
                if abs(motion) > _EPS:
                    planned = {i: u - prev_targets.get(i, u) for i, u in wp.targets.items()}
                    measured = {i: after.normalized[i] - readings.normalized[i] for i in planned
                                if i in after.normalized and i in readings.normalized}
                    achieved += motion * reached_fraction(planned, measured)
            readings = after
            prev_state, prev_targets = wp.state, dict(wp.targets)
            self._state = wp.state
        self._state = plan.state
        return ActionResult(mode, requested, achieved, plan.duration_s, self.clock.now() - t0, len(plan.waypoints),
                            plan.switches, tuple(unreached), self._state, float(plan.achieved), readings)
