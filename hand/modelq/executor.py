"""``ModelQ``: the gait library's front end, turning mode actions into waypoints that drive any HandBackend."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

from hand.modelq.backend import HandBackend
from hand.modelq.description import (
    ModelQDescription,
    load_description,
)
from hand.modelq.gaits import (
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
)


@dataclass(frozen=True)
class ActionResult:
    """What one action did: planned duration and measured time (s), waypoints, contact switches."""

    mode: str
    requested: float
    achieved: float
    duration_s: float
    elapsed_s: float
    waypoints_sent: int
    contact_switches: tuple[ContactSwitch, ...]
    unreached: tuple[str, ...]
    state: GaitState


class ModelQ:
    """The gait library's front end: turns mode actions into waypoints and drives a HandBackend with them."""

    def __init__(self, backend: HandBackend, description: ModelQDescription | None = None,
                 state: GaitState | None = None, settle: bool = True) -> None:
        self.backend = backend
        self.settle = settle  # dwell switch_settle_s (real time) after each contact switch; off for a fast sim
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
        """Send each waypoint, wait for it, and advance the mode state waypoint by waypoint."""
        ex = self.description.execution
        t0 = time.monotonic()
        unreached = []
        for wp in plan.waypoints:
            self.backend.send(wp.targets)
            if not self.backend.wait_until_reached(wp.duration_s * ex.wait_timeout_factor + ex.wait_timeout_margin_s):
                unreached.append(wp.label)
            if wp.switch and self.settle:
                time.sleep(self.description.gait.switch_settle_s)
            self._state = wp.state
        self._state = plan.state
        return ActionResult(mode, requested, plan.achieved, plan.duration_s, time.monotonic() - t0,
                            len(plan.waypoints), plan.switches, tuple(unreached), self._state)
