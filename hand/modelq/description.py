"""The Model Q's description: the schema of ``hand/modelq_params.toml`` (actuators, fingers, servo and
execution settings, gait parameters), loaded and checked. Every number of the hand is read from that file."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hand.driver import xm430
from hand.modelq.gaits import (
    ACTUATOR_IDS,
    GaitParams,
)
from qgait.config import build_dataclass, read_toml
from qgait.params import HAND_PARAMS_FILE

DEFAULT_PARAMS_PATH = HAND_PARAMS_FILE
SAFE_STATES = ("hold", "torque_off")
OPERATING_MODES = {
    "position": xm430.OPERATING_MODE_POSITION,
    "current_based_position": xm430.OPERATING_MODE_CURRENT_BASED_POSITION,
}


@dataclass(frozen=True)
class ActuatorSpec:
    """One servo: bus id, encoder range (ticks) and direction, OpenHand-style, and its speed limit."""

    id: int
    name: str
    encoder_min: int
    encoder_max: int
    direction: int = 1
    max_speed_rad_s: float = 3.0

    def to_ticks(self, u: float) -> int:
        """Normalized command (clipped to [0, 1], 0 = open) to encoder ticks inside [min, max]; NaN is refused."""
        if math.isnan(u):
            raise ValueError(f"actuator {self.id} ({self.name}): normalized command is NaN")
        u = min(max(float(u), 0.0), 1.0)
        span = self.encoder_max - self.encoder_min
        ticks = self.encoder_min + u * span if self.direction > 0 else self.encoder_max - u * span
        return int(round(ticks))

    def to_normalized(self, ticks: float) -> float:
        """Encoder ticks to the normalized command (not clipped: outside [0, 1] when outside the range)."""
        span = self.encoder_max - self.encoder_min
        if self.direction > 0:
            return (ticks - self.encoder_min) / span
        return (self.encoder_max - ticks) / span

    def clamp_ticks(self, ticks: float) -> int:
        """Ticks clamped to [encoder_min, encoder_max] (the safety clamp every goal goes through)."""
        if math.isnan(ticks):
            raise ValueError(f"actuator {self.id} ({self.name}): tick command is NaN")
        return int(round(min(max(float(ticks), self.encoder_min), self.encoder_max)))


@dataclass(frozen=True)
class FingerSpec:
    """One two-link flexure finger: its actuator, base position in the hand frame (m), link lengths, width and
    thickness (m), fingertip pad radius (m) and the flexures' stiffness ratio."""

    name: str
    actuator: int
    base_xyz_m: tuple[float, float, float]
    proximal_link_m: float
    distal_link_m: float
    fingertip_radius_m: float
    flexure_stiffness_ratio: float
    link_width_m: float
    link_thickness_m: float


@dataclass(frozen=True)
class ServoSettings:
    """How the driver configures and guards the XM430 servos."""

    baudrate: int = 57600
    operating_mode: str = "current_based_position"
    current_limit_fraction: float = 0.4
    overload_fraction: float = 0.9
    temperature_limit_c: float = 70.0
    retries: int = 3
    retry_wait_s: float = 0.01
    position_tolerance_ticks: int = 20
    stall_time_s: float = 0.3
    stall_ticks: int = 2
    safe_state: str = "hold"
    bus_watchdog_s: float = 0.3
    return_delay_us: int = 500
    profile_ramp_fraction: float = 0.2
    poll_rate_hz: float = 100.0

    @property
    def current_limit_a(self) -> float:
        """Current limit in amperes (fraction of the XM430-W350 stall current)."""
        return self.current_limit_fraction * xm430.STALL_CURRENT_A

    @property
    def overload_threshold_a(self) -> float:
        """Current (A) above which a servo is held at its present position."""
        return self.overload_fraction * self.current_limit_a


@dataclass(frozen=True)
class ExecutionSettings:
    """How long ModelQ waits for each waypoint: factor x planned duration + margin (s)."""

    wait_timeout_factor: float = 3.0
    wait_timeout_margin_s: float = 1.0


@dataclass(frozen=True)
class ModelQDescription:
    """Everything about the hand: fingers, actuators, rotary range, servo settings and gait parameters."""

    fingers: tuple[FingerSpec, ...]
    actuators: dict[int, ActuatorSpec]
    rotary_range_rad: tuple[float, float]
    rotary_gear_ratio: float
    servo: ServoSettings = field(default_factory=ServoSettings)
    execution: ExecutionSettings = field(default_factory=ExecutionSettings)
    gait: GaitParams = field(default_factory=GaitParams)
    source: str = ""

    def within_reach(self, centre_hand_m, object_radius_m: float) -> bool:
        """Whether an object of bounding radius ``object_radius_m`` (m) centred at ``centre_hand_m`` (hand frame,
        m) can be in this hand: in front of the palm (z > 0) and no farther from a finger's base than the
        finger's outstretched length plus its pad and the object's radius. A pose outside it is no grasp (a
        tracker's lock on the palm behind it, or on something beyond the fingertips)."""
        c = np.asarray(centre_hand_m, float)
        if not c[2] > 0.0:
            return False
        return any(float(np.linalg.norm(c - np.asarray(f.base_xyz_m, float)))
                   <= f.proximal_link_m + f.distal_link_m + f.fingertip_radius_m + object_radius_m
                   for f in self.fingers)


def description_from_dict(data: dict, source: str = "<dict>") -> ModelQDescription:
    """Build and validate a ModelQDescription from the parsed parameter file (degrees converted here); a missing,
    unknown or mistyped key is an InputError (a ValueError) naming the file, the table and the key."""
    def build(cls, table, section, **given):
        return build_dataclass(cls, table, source=source, section=section, given=given)

    try:
        finger, rotary = data["finger"], data["rotary"]
        actuators = {}
        for a in data["actuators"]:
            spec = build(ActuatorSpec, a, "actuators")
            actuators[spec.id] = spec
        fingers = tuple(build(FingerSpec, {**finger, **f}, f"fingers {f.get('name', i)!s} + finger")
                        for i, f in enumerate(data["fingers"]))
        rotary_range = (math.radians(rotary["min_deg"]), math.radians(rotary["max_deg"]))
    except KeyError as exc:
        raise ValueError(f"{source}: missing entry {exc}; compare with {DEFAULT_PARAMS_PATH}") from None
    gait_table = dict(data.get("gait", {}))
    if "rot_x_realign_tolerance_deg" in gait_table:
        gait_table["rot_x_realign_tolerance_rad"] = math.radians(gait_table.pop("rot_x_realign_tolerance_deg"))
    speeds = {i: a.max_speed_rad_s / xm430.ticks_to_rad(a.encoder_max - a.encoder_min) for i, a in actuators.items()}
    gait = build(GaitParams, gait_table, "gait", rotary_min_rad=rotary_range[0], rotary_max_rad=rotary_range[1],
                 actuator_speed_per_s=speeds)
    servo = build(ServoSettings, data.get("servo", {}), "servo")
    execution = build(ExecutionSettings, data.get("execution", {}), "execution")
    desc = ModelQDescription(fingers, actuators, rotary_range, float(rotary.get("gear_ratio", 1.0)),
                             servo, execution, gait, source)
    validate_description(desc)
    return desc


def validate_description(desc: ModelQDescription) -> None:
    """Raise ValueError naming the parameter file and value if the description is inconsistent."""
    src = desc.source or "Model Q description"
    if set(desc.actuators) != set(ACTUATOR_IDS):
        raise ValueError(f"{src}: actuator ids must be {list(ACTUATOR_IDS)}, got {sorted(desc.actuators)}")
    for a in desc.actuators.values():
        if not 0 <= a.encoder_min < a.encoder_max < xm430.TICKS_PER_REV:
            raise ValueError(f"{src}: actuator {a.id} needs 0 <= encoder_min < encoder_max <= 4095")
        if a.direction not in (1, -1):
            raise ValueError(f"{src}: actuator {a.id} direction must be 1 or -1, got {a.direction}")
    s, g = desc.servo, desc.gait
    if s.safe_state not in SAFE_STATES:
        raise ValueError(f"{src}: servo.safe_state must be one of {SAFE_STATES}, got {s.safe_state!r}")
    if s.operating_mode not in OPERATING_MODES:
        raise ValueError(f"{src}: servo.operating_mode must be one of {sorted(OPERATING_MODES)}")
    if s.baudrate not in xm430.BAUD_RATES.values():
        raise ValueError(f"{src}: servo.baudrate {s.baudrate} is not an XM430 baud rate")
    validate_servo_settings(s, src)
    if not 0.0 < s.current_limit_fraction <= 1.0 or not 0.0 < s.overload_fraction <= 1.0:
        raise ValueError(f"{src}: current_limit_fraction and overload_fraction must be in (0, 1]")
    dy = g.trans_y_max_m / g.tip_travel_per_unit_m
    push = g.push_stroke_m / g.tip_travel_per_unit_m
    highest = max(g.pair_grasp + g.squeeze_stroke, g.finger_grasp + g.squeeze_stroke + dy,
                  g.finger_contact + dy + push)
    if highest > 1.0 or g.finger_contact - dy < g.finger_clear or g.finger_clear < 0.0:
        raise ValueError(f"{src}: [gait] closures leave [0, 1] or put finger_clear above finger_contact - "
                         "trans_y_max_m / tip_travel_per_unit_m")


SERVO_BAUD_RATES = (57_600, 115_200, 1_000_000)
"""Bus speeds the driver supports (XM430 rates from the factory default up to 1 Mbaud)."""
SERVO_TEMPERATURE_LIMIT_MAX_C = 80.0
"""The XM430's own Temperature Limit (31) default: a driver guard above it would never act first."""


def validate_servo_settings(s: ServoSettings, src: str) -> None:
    """Raise ValueError naming the file and key for a [servo] setting the driver must not run with."""
    if s.operating_mode == "position":
        raise ValueError(f"{src}: servo.operating_mode = \"position\" is refused: in Position mode the XM430 "
                         "applies no Current Limit, so nothing would cap the current into a blocked finger; use "
                         "\"current_based_position\"")
    if s.baudrate not in SERVO_BAUD_RATES:
        raise ValueError(f"{src}: servo.baudrate {s.baudrate} is not one of {list(SERVO_BAUD_RATES)}")
    if not (math.isfinite(s.temperature_limit_c) and 30.0 <= s.temperature_limit_c <= SERVO_TEMPERATURE_LIMIT_MAX_C):
        raise ValueError(f"{src}: servo.temperature_limit_c = {s.temperature_limit_c} C is implausible: it must lie "
                         f"in 30..{SERVO_TEMPERATURE_LIMIT_MAX_C:.0f} C (the XM430 shuts itself down at 80 C)")
    if not (math.isfinite(s.bus_watchdog_s) and 0.02 <= s.bus_watchdog_s <= 127 * xm430.BUS_WATCHDOG_UNIT_S):
        raise ValueError(f"{src}: servo.bus_watchdog_s = {s.bus_watchdog_s} must lie in 0.02..2.54 s (units of 20 ms)")
    if not (math.isfinite(s.poll_rate_hz) and 1.0 <= s.poll_rate_hz <= 1000.0):
        raise ValueError(f"{src}: servo.poll_rate_hz = {s.poll_rate_hz} must lie in 1..1000 Hz (feedback reads "
                         "while a waypoint runs)")
    if not (isinstance(s.return_delay_us, int) and 0 <= s.return_delay_us <= 508 and s.return_delay_us % 2 == 0):
        raise ValueError(f"{src}: servo.return_delay_us = {s.return_delay_us} must be an even number of "
                         "microseconds in 0..508")
    if not 0.0 <= s.profile_ramp_fraction <= 0.5:
        raise ValueError(f"{src}: servo.profile_ramp_fraction = {s.profile_ramp_fraction} must lie in 0..0.5")
    if not (math.isfinite(s.current_limit_fraction) and math.isfinite(s.overload_fraction)):
        raise ValueError(f"{src}: current_limit_fraction and overload_fraction must be finite")


def load_description(path: str | Path | None = None, **servo_overrides) -> ModelQDescription:
    """Read the parameter file (default: hand/modelq_params.toml), apply [servo] overrides (e.g. baudrate)."""
    path = Path(path) if path is not None else DEFAULT_PARAMS_PATH
    desc = description_from_dict(read_toml(path), str(path))
    overrides = {k: v for k, v in servo_overrides.items() if v is not None}
    if overrides:
        desc = dataclasses.replace(desc, servo=dataclasses.replace(desc.servo, **overrides))
        validate_description(desc)
    return desc
