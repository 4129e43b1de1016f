"""Faults of the hand: the exceptions its gait library and drivers raise, and the events they report.

A ``HandFault`` always says which servo (if one is to blame) and what happened, in words a person at
the bench can act on. Overload is not an exception: the driver holds the servo where it is and reports
an ``OverloadEvent``, as the Yale OpenHand software does.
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


class UnsupportedModeError(ValueError):
    """A mode action the Model Q cannot perform (e.g. ``trans_x``) or an unknown mode name."""


@dataclass(frozen=True)
class OverloadEvent:
    """A servo drew more current than the overload threshold and was held at its present position."""

    servo_id: int
    current_a: float
    threshold_a: float
    held_at_ticks: int
