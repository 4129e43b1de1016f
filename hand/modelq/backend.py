"""The hand-backend port: actuator targets in, actuator readings out (the Dynamixel bus, the emulator through
the driver, a simulated world)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol


@dataclass(frozen=True)
class ActuatorReading:
    """One servo's feedback: ticks, normalized position, current (A), temperature (C), hardware error byte."""

    id: int
    ticks: int
    normalized: float
    current_a: float = 0.0
    temperature_c: float = 0.0
    hardware_error: int = 0


@dataclass(frozen=True)
class HandState:
    """Feedback of all actuators at one time (``stamp_s``, time.monotonic)."""

    actuators: dict[int, ActuatorReading]
    stamp_s: float

    @property
    def normalized(self) -> dict[int, float]:
        """Normalized position of each actuator."""
        return {i: r.normalized for i, r in self.actuators.items()}


class HandBackend(Protocol):
    """What ModelQ drives: the Dynamixel bus (hand.driver.dynamixel) or a simulated hand."""

    def send(self, targets: dict[int, float]) -> None:
        """Command normalized targets (0 = open) for some or all actuator ids."""
        ...

    def wait_until_reached(self, timeout_s: float) -> bool:
        """Block until the last targets are reached or settled; False on timeout."""
        ...

    def read_state(self) -> HandState:
        """Present feedback of every actuator."""
        ...
