"""Faults of the hand: the exceptions its gait library and drivers raise, and the events they report.

A ``HandFault`` always says which servo (if one is to blame) and what happened, in words a person at
the bench can act on. Overload is not an exception: the driver holds the servo where it is and reports
an ``OverloadEvent``, as the Yale OpenHand software does; a servo that stopped short of its goal after its
planned time (a blocked finger) is a ``StallEvent``; a Bus Watchdog that tripped and was re-armed is a
``WatchdogEvent``. ``SafeStateReport`` says what the safe state did to each servo.
"""

from __future__ import annotations

from dataclasses import dataclass


class HandFault(RuntimeError):  # noqa: N818 -- the name the project asked for
    """A fault of the hand or its bus; ``servo_id`` is the servo to blame, or None for the whole bus."""

    def __init__(self, message: str, servo_id: int | None = None) -> None:
        super().__init__(message)
        self.servo_id = servo_id


class ConnectionFault(HandFault):
    """The port cannot be opened, or a servo does not answer a ping, or it is the wrong model."""


class CommunicationFault(HandFault):
    """A servo did not answer (or answered garbage) after every retry."""

    def __init__(self, message: str, servo_id: int | None, error: str) -> None:
        super().__init__(message, servo_id)
        self.error = error


class HardwareErrorFault(HandFault):
    """A servo reported bits in its Hardware Error Status register; ``bits`` is the raw byte."""

    def __init__(self, message: str, servo_id: int, bits: int, names: list[str]) -> None:
        super().__init__(message, servo_id)
        self.bits = bits
        self.names = names


class OverheatFault(HandFault):
    """A servo's temperature reached the configured limit."""

    def __init__(self, message: str, servo_id: int, temperature_c: float, limit_c: float) -> None:
        super().__init__(message, servo_id)
        self.temperature_c = temperature_c
        self.limit_c = limit_c


class OutOfRangeFault(HandFault):
    """A servo's present position lies outside its configured encoder range: the hand is not moved."""

    def __init__(self, message: str, servo_id: int, ticks: int, encoder_range: tuple[int, int]) -> None:
        super().__init__(message, servo_id)
        self.ticks = ticks
        self.encoder_range = encoder_range


class ConfigurationFault(HandFault):
    """A servo's stored (EEPROM) settings differ from the parameter file and cannot be written now."""


class UnsupportedModeError(ValueError):
    """A mode action the Model Q cannot perform (e.g. ``trans_x``) or an unknown mode name."""


@dataclass(frozen=True)
class OverloadEvent:
    """A servo drew more current than the overload threshold and was held at its present position."""

    servo_id: int
    current_a: float
    threshold_a: float
    held_at_ticks: int


@dataclass(frozen=True)
class StallEvent:
    """A servo stopped short of its goal after the waypoint's planned time (e.g. a blocked finger)."""

    servo_id: int
    ticks: int
    goal_ticks: int


@dataclass(frozen=True)
class WatchdogEvent:
    """A servo's Bus Watchdog had tripped (the servo stopped); the driver re-armed it and re-sent the goal."""

    servo_id: int
    ticks: int


@dataclass(frozen=True)
class SafeStateReport:
    """What the safe state did: for each servo id, e.g. 'held at 2272 ticks', 'torque off', 'no reply'."""

    applied: dict[int, str]
    names: dict[int, str]

    def summary(self) -> str:
        """One line: 'safe state: servo 1 (pair) held at 2272 ticks, servo 2 (rotary) torque off, ...'."""
        parts = [f"servo {i} ({self.names.get(i, '?')}) {what}" for i, what in sorted(self.applied.items())]
        return "safe state: " + ", ".join(parts)


def describe_event(event: object, names: dict[int, str]) -> str:
    """One line for a driver event, in words (overload hold, stall, watchdog)."""
    if isinstance(event, OverloadEvent):
        return (f"overload: servo {event.servo_id} ({names.get(event.servo_id, '?')}) drew {event.current_a:.2f} A "
                f"(threshold {event.threshold_a:.2f} A) and was held at {event.held_at_ticks} ticks")
    if isinstance(event, StallEvent):
        return (f"blocked: servo {event.servo_id} ({names.get(event.servo_id, '?')}) stopped at {event.ticks} ticks, "
                f"goal {event.goal_ticks}")
    if isinstance(event, WatchdogEvent):
        return (f"bus watchdog: servo {event.servo_id} ({names.get(event.servo_id, '?')}) had stopped at "
                f"{event.ticks} ticks for lack of bus traffic; re-armed and its goal re-sent")
    return str(event)
