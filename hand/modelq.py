"""The Yale OpenHand Model Q: its description (from ``modelq_params.toml``), the gait-library front end
``ModelQ`` that drives any ``HandBackend``, and a CLI for people with a real hand::

    python -m hand.modelq --port /dev/ttyUSB0 [--baud 57600] status|home|open|grasp|gait rot_z 30

(gait steps are degrees for rot_x/rot_z and millimetres for trans_y/trans_z on the command line; SI inside).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import tomllib

from hand import xm430
from hand.faults import HandFault, UnsupportedModeError
from hand.gaits import (
    ACTUATOR_IDS,
    ROTARY,
    ContactSwitch,
    GaitParams,
    GaitPlan,
    GaitState,
    ModeActionLike,
    normalized_to_rotary,
    plan_action,
    plan_grasp,
    plan_home,
    plan_open,
)

DEFAULT_PARAMS_PATH = Path(__file__).with_name("modelq_params.toml")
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
    """One two-link flexure finger: its actuator, base position in the hand frame (m) and link lengths (m)."""

    name: str
    actuator: int
    base_xyz_m: tuple[float, float, float]
    proximal_link_m: float
    distal_link_m: float
    fingertip_radius_m: float
    flexure_stiffness_ratio: float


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


def _fields(cls, table: dict, where: str) -> dict:
    """Keys of ``table`` that are fields of dataclass ``cls``; unknown keys are an error."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(table) - names
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {sorted(unknown)}; expected some of {sorted(names)}")
    return dict(table)


def description_from_dict(data: dict, source: str = "<dict>") -> ModelQDescription:
    """Build and validate a ModelQDescription from the parsed parameter file (degrees converted here)."""
    try:
        finger = data["finger"]
        rotary = data["rotary"]
        actuators = {int(a["id"]): ActuatorSpec(**_fields(ActuatorSpec, a, f"{source} [[actuators]]"))
                     for a in data["actuators"]}
        fingers = tuple(
            FingerSpec(name=f["name"], actuator=int(f["actuator"]), base_xyz_m=tuple(f["base_xyz_m"]), **finger)
            for f in data["fingers"]
        )
        rotary_range = (math.radians(rotary["min_deg"]), math.radians(rotary["max_deg"]))
        gait_table = dict(data.get("gait", {}))
        if "rot_x_realign_tolerance_deg" in gait_table:
            gait_table["rot_x_realign_tolerance_rad"] = math.radians(gait_table.pop("rot_x_realign_tolerance_deg"))
        speeds = {i: a.max_speed_rad_s / xm430.ticks_to_rad(a.encoder_max - a.encoder_min)
                  for i, a in actuators.items()}
        gait = GaitParams(rotary_min_rad=rotary_range[0], rotary_max_rad=rotary_range[1],
                          actuator_speed_per_s=speeds, **_fields(GaitParams, gait_table, f"{source} [gait]"))
        servo = ServoSettings(**_fields(ServoSettings, data.get("servo", {}), f"{source} [servo]"))
        execution = ExecutionSettings(**_fields(ExecutionSettings, data.get("execution", {}),
                                                f"{source} [execution]"))
        desc = ModelQDescription(fingers, actuators, rotary_range, float(rotary.get("gear_ratio", 1.0)),
                                 servo, execution, gait, source)
    except (KeyError, TypeError) as exc:
        raise ValueError(f"{source}: missing or malformed entry ({exc}); compare with {DEFAULT_PARAMS_PATH}") from exc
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
    if not 0.0 < s.current_limit_fraction <= 1.0 or not 0.0 < s.overload_fraction <= 1.0:
        raise ValueError(f"{src}: current_limit_fraction and overload_fraction must be in (0, 1]")
    dy = g.trans_y_max_m / g.tip_travel_per_unit_m
    push = g.push_stroke_m / g.tip_travel_per_unit_m
    highest = max(g.pair_grasp + g.squeeze_stroke, g.finger_grasp + g.squeeze_stroke + dy,
                  g.finger_contact + dy + push)
    if highest > 1.0 or g.finger_contact - dy < g.finger_clear or g.finger_clear < 0.0:
        raise ValueError(f"{src}: [gait] closures leave [0, 1] or put finger_clear above finger_contact - "
                         "trans_y_max_m / tip_travel_per_unit_m")


def load_description(path: str | Path | None = None, **servo_overrides) -> ModelQDescription:
    """Read the parameter file (default: hand/modelq_params.toml), apply [servo] overrides (e.g. baudrate)."""
    path = Path(path) if path is not None else DEFAULT_PARAMS_PATH
    with open(path, "rb") as f:
        data = tomllib.load(f)
    desc = description_from_dict(data, str(path))
    overrides = {k: v for k, v in servo_overrides.items() if v is not None}
    if overrides:
        desc = dataclasses.replace(desc, servo=dataclasses.replace(desc.servo, **overrides))
        validate_description(desc)
    return desc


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
    """What ModelQ drives: the Dynamixel bus (hand.dynamixel) or a simulated hand."""

    def send(self, targets: dict[int, float]) -> None:
        """Command normalized targets (0 = open) for some or all actuator ids."""
        ...

    def wait_until_reached(self, timeout_s: float) -> bool:
        """Block until the last targets are reached or settled; False on timeout."""
        ...

    def read_state(self) -> HandState:
        """Present feedback of every actuator."""
        ...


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


# ----------------------------------------------------------------------------------------------- CLI


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m hand.modelq", description="Drive a Yale OpenHand Model Q.")
    p.add_argument("--port", required=True, help="serial device of the Dynamixel bus, e.g. /dev/ttyUSB0")
    p.add_argument("--baud", type=int, default=None, help="bus baud rate (default from the params file: 57600)")
    p.add_argument("--params", default=None, help=f"hand parameter file (default {DEFAULT_PARAMS_PATH.name})")
    p.add_argument("--safe-state", choices=SAFE_STATES, default=None, help="state on exit (default: hold)")
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("status", help="print each servo's position, current, temperature and errors")
    sub.add_parser("home", help="open every finger and centre the rotary")
    sub.add_parser("open", help="open every finger")
    sub.add_parser("grasp", help="close the coupled pair on the object")
    g = sub.add_parser("gait", help="one mode action, e.g. `gait rot_z 30`")
    g.add_argument("mode", help="rot_x | rot_z (step in degrees) | trans_y | trans_z (step in mm)")
    g.add_argument("step", type=float, help="signed step: degrees for rotations, millimetres for translations")
    return p.parse_args(argv)


@dataclass(frozen=True)
class _CliAction:
    mode: str
    step: float


def _print_status(state: HandState, desc: ModelQDescription) -> None:
    print(f"{'id':>2} {'name':<9} {'ticks':>6} {'norm':>6} {'current_A':>9} {'temp_C':>6}  hardware error")
    for i, r in sorted(state.actuators.items()):
        errors = ", ".join(xm430.decode_hardware_error(r.hardware_error)) or "none"
        print(f"{i:>2} {desc.actuators[i].name:<9} {r.ticks:>6} {r.normalized:>6.3f} {r.current_a:>9.3f} "
              f"{r.temperature_c:>6.1f}  {errors}")


def _print_result(result: ActionResult) -> None:
    print(f"{result.mode}: {result.waypoints_sent} waypoints, planned {result.duration_s:.2f} s, "
          f"took {result.elapsed_s:.2f} s, achieved {result.achieved:+.4f} of {result.requested:+.4f}")
    for s in result.contact_switches:
        print(f"  contact switch: {s.kind}: {s.detail}")
    for label in result.unreached:
        print(f"  not reached in time: {label}")


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; returns the exit code (2 with one message for a bad port, argument or fault)."""
    args = _parse_args(argv)
    try:
        desc = load_description(args.params, baudrate=args.baud, safe_state=args.safe_state)
    except (OSError, ValueError, tomllib.TOMLDecodeError) as exc:
        print(f"hand.modelq: cannot use parameter file: {exc}", file=sys.stderr)
        return 2
    action = None
    if args.command == "gait":
        scale = math.radians(1.0) if args.mode.startswith("rot") else 1e-3
        action = _CliAction(args.mode, args.step * scale)
        try:
            plan_action(action, GaitState(), desc.gait)  # refuse a bad mode before touching the hand
        except (UnsupportedModeError, ValueError) as exc:
            print(f"hand.modelq: {exc}", file=sys.stderr)
            return 2
    from hand.dynamixel import DynamixelHand  # the CLI is the one place that needs the hardware driver

    try:
        with DynamixelHand(desc, args.port) as backend:
            hand = ModelQ(backend, desc)
            hand.sync_rotary_from_backend()
            if args.command == "status":
                _print_status(backend.read_state(), desc)
            elif args.command == "gait":
                _print_result(hand.mode_action(action))
            else:
                _print_result(getattr(hand, args.command)())
    except HandFault as exc:
        print(f"hand.modelq: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("hand.modelq: interrupted; the hand was left in its safe state", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
