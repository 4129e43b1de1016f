"""The ports ObjectControl is written against: a pose source, a hand and a clock (qgait.clock.Clock).

- :class:`PoseSource`: ``latest()`` gives the newest :class:`PoseSample` (time on the controller's clock, the
  hand-frame object pose, the tracker's state) or None before the first estimate. A PoseStream around a
  Tracker, the simulated loop's tracker, or noisy ground truth in tests. A source may also have ``wait(timeout_s)``,
  which blocks until a newer estimate may be there (at most ``timeout_s`` on the controller's clock);
  ObjectControl calls it between reads where it exists, and the clock's ``wait`` where not.
- :class:`Hand`: ``mode_action(action)`` executes one ModeAction, blocking until it is done, and returns a
  :class:`HandOutcome`: what was achieved as the hand measured it (from Present Position on hardware, from the
  world in simulation, never the plan's value), how long it took on the clock, and the hand's state afterwards.
  ``ModelQ`` on any ``HandBackend`` is one through control.loop.hand.ModelQHand.

Units: seconds, metres, radians; poses are 4x4 ``T_hand_obj``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from hand.modelq.modes import ModeAction

#: tracker states after which a sample carries no usable pose ("ended": the stream stopped)
UNUSABLE_POSE_STATES: tuple[str, ...] = ("lost", "ended")

#: hand states of a HandOutcome: done; done, but some waypoint was not reached in time; stopped by a fault
HAND_STATES: tuple[str, ...] = ("ok", "unreached", "fault")


@dataclass(frozen=True)
class PoseSample:
    """One estimate: ``t`` (s, on the controller's clock: capture time of its frame), ``T_hand_obj`` (4x4, m),
    the tracker's ``state`` ("tracking", "recovered", "lost", or "ended" once the stream has stopped)."""

    t: float
    T_hand_obj: np.ndarray = field(repr=False)
    state: str = "tracking"


class PoseSource(Protocol):
    """Anything that gives the latest estimate, or None before the first one."""

    def latest(self) -> PoseSample | None: ...


@dataclass(frozen=True)
class HandOutcome:
    """What one mode action did, as measured by the hand.

    ``requested``/``achieved``: the step asked for and the motion the hand's actuators actually made along the
    mode's axis (rad or m, signed; measured, so a blocked finger or a saturated stroke shows as less);
    ``duration_s``: clock time the action took (s); ``state`` in HAND_STATES and ``detail`` in words (which
    waypoint was not reached, which servo faulted); ``actuators``: the measured normalized position of each
    actuator afterwards (0 = open), empty where the hand has none to report.
    """

    mode: str
    requested: float
    achieved: float
    duration_s: float
    state: str = "ok"
    detail: str = ""
    actuators: dict[int, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.state not in HAND_STATES:
            raise ValueError(f"HandOutcome.state must be one of {HAND_STATES}, got {self.state!r}")


class Hand(Protocol):
    """Anything that executes a mode action, blocking until done, and reports what it measured."""

    def mode_action(self, action: ModeAction) -> HandOutcome: ...
