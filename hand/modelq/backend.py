"""The hand-backend port: actuator targets in, actuator readings out (the Dynamixel bus, the emulator through
the driver, the kinematic world, a physics world). ModelQ's executor and the gait library drive every one of them
through this port alone."""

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
    """Feedback of all actuators at one time (``stamp_s``, s, on the backend's clock: time.monotonic on hardware,
    the simulated time in a simulated world)."""

    actuators: dict[int, ActuatorReading]
    stamp_s: float

    @property
    def normalized(self) -> dict[int, float]:
        """Normalized position of each actuator."""
        return {i: r.normalized for i, r in self.actuators.items()}


class HandBackend(Protocol):
    """What ModelQ drives: the Dynamixel bus (hand.driver.dynamixel) or a simulated world (hand.worlds)."""

    def send(self, targets: dict[int, float], duration_s: float | None = None) -> None:
        """Command normalized targets (0 = open) for some or all actuator ids, to be reached in ``duration_s``
        (s, the waypoint's planned duration; None: as fast as the actuators' own speed allows)."""
        ...

    def wait_until_reached(self, timeout_s: float) -> bool:
        """Block until the last targets are reached or settled; False on timeout."""
        ...

    def read_state(self) -> HandState:
        """Present feedback of every actuator."""
        ...
