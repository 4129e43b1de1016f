"""The one adapter from ``hand.modelq.executor.ModelQ`` (on any HandBackend) to control's Hand port.

``ModelQHand(modelq).mode_action(action)`` runs the action through ModelQ and returns a
control.core.ports.HandOutcome with the motion ModelQ measured from the backend's readings (never the plan's),
the time the action took on ModelQ's clock, and the hand's state: "ok", "unreached" (a waypoint was not reached
in time; the detail names it) or "fault" (a hand.faults.HandFault: a servo error, overheating, a lost servo; the
adapter then refuses every further action with the same detail, and the driver below has applied its safe state).
Every action is kept in ``records`` with its start time and ModelQ's full result.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from control.core.ports import HandOutcome
from hand.faults import HandFault
from hand.modelq.executor import ActionResult, ModelQ
from hand.modelq.modes import ModeAction


@dataclass(frozen=True)
class HandActionRecord:
    """One action through the adapter: its index, start time (s, ModelQ's clock), the outcome given to the
    controller and ModelQ's result (None when the hand faulted)."""

    index: int
    t_start: float
    action: ModeAction
    outcome: HandOutcome
    result: ActionResult | None


class ModelQHand:
    """control.core.ports.Hand on ModelQ (see the module docstring). ``on_action(record)`` is called after each
    action (a status line, a progress bar); ``active`` is the index of the action under way, -1 between actions."""

    def __init__(self, modelq: ModelQ, on_action: Callable[[HandActionRecord], None] | None = None) -> None:
        self.modelq = modelq
        self.on_action = on_action
        self.records: list[HandActionRecord] = []
        self.fault: str | None = None
        self.active = -1

    def mode_action(self, action: ModeAction) -> HandOutcome:
        """Execute ``action`` (blocking until done) and report what the hand measured."""
        clock = self.modelq.clock
        t0 = clock.now()
        result = None
        if self.fault is not None:
            outcome = HandOutcome(action.mode, float(action.step), math.nan, 0.0, "fault",
                                  f"the hand stopped earlier: {self.fault}")
        else:
            self.active = len(self.records)
            try:
                result = self.modelq.mode_action(action)
            except HandFault as exc:
                self.fault = str(exc)
                outcome = HandOutcome(action.mode, float(action.step), math.nan, clock.now() - t0, "fault", str(exc))
            else:
                state = "unreached" if result.unreached else "ok"
                detail = f"not reached in time: {', '.join(result.unreached)}" if result.unreached else ""
                actuators = result.readings.normalized if result.readings is not None else {}
                outcome = HandOutcome(result.mode, result.requested, result.achieved, result.elapsed_s, state,
                                      detail, dict(actuators))
            finally:
                self.active = -1
        record = HandActionRecord(len(self.records), t0, action, outcome, result)
        self.records.append(record)
        if self.on_action is not None:
            self.on_action(record)
        return outcome
