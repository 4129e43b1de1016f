"""The Model Q's command line, for people with a real hand::

    python -m hand.modelq --port /dev/ttyUSB0 [--baud 57600] status|configure|home|open|grasp|gait rot_z 30

``status`` only reads (PING, READ, SYNC_READ: torque and every register left as they are) and shows every servo,
faulted or silent ones included; it is how the encoder ranges are measured. ``configure`` writes the servos'
EEPROM settings (and baud rate) where they differ from the parameter file. The motion commands refuse a servo
outside its configured range, configure what differs (torque-off servos only), move, and leave the safe state on
every exit: normal, fault, Ctrl-C (SIGINT), SIGTERM or SIGHUP. Gait steps are degrees for rot_x/rot_z and
millimetres for trans_y/trans_z on the command line (SI inside), at most one turn or 50 mm.

Exit codes: 0 done; 1 the action ran but fell short (measured achievement under 90 % of the request, a waypoint
not reached, an overload hold or a blocked finger: each is printed); 2 a bad argument, parameter file, port or a
hand fault (one ``error:`` line naming the device and the safe state each servo was left in); 128 + the signal
number when interrupted.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
from dataclasses import dataclass
from pathlib import Path

import tomllib

from hand.driver import xm430
from hand.faults import HandFault, UnsupportedModeError, describe_event
from hand.modelq.description import (
    DEFAULT_PARAMS_PATH,
    SAFE_STATES,
    ModelQDescription,
    load_description,
)
from hand.modelq.executor import ModelQ
from hand.modelq.gaits import (
    GaitState,
    check_mode,
    plan_action,
    plan_grasp,
    plan_home,
    plan_open,
)

MAX_ROTATION_DEG = 360.0
MAX_TRANSLATION_MM = 50.0
SHORTFALL = 0.9
"""A motion command whose measured achievement is under this fraction of the request exits 1."""


class Interrupted(BaseException):  # noqa: N818 -- a signal, like KeyboardInterrupt
    """SIGINT, SIGTERM or SIGHUP arrived: unwind so the driver's close() applies the safe state."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _raise_interrupted(signum: int, _frame) -> None:
    raise Interrupted(signum)


def _step(text: str) -> float:
    """A gait step: a finite number (negative allowed)."""
    value = float(text)
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"step must be a finite number, got {text!r}")
    return value


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m hand.modelq", description="Drive a Yale OpenHand Model Q.")
    p.add_argument("--port", required=True, help="serial device of the Dynamixel bus, e.g. /dev/ttyUSB0")
    p.add_argument("--baud", type=int, default=None, help="bus baud rate (default from the params file: 57600)")
    p.add_argument("--params", default=None, help=f"hand parameter file (default {DEFAULT_PARAMS_PATH.name})")
    p.add_argument("--safe-state", choices=SAFE_STATES, default=None, help="state on exit (default: hold)")
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("status", help="read-only: each servo's position, range, current, temperature, torque, errors")
    sub.add_parser("configure", help="write the servos' EEPROM settings and baud rate where they differ")
    sub.add_parser("home", help="open every finger and centre the rotary")
    sub.add_parser("open", help="open every finger")
    sub.add_parser("grasp", help="close the coupled pair on the object")
    g = sub.add_parser("gait", help="one mode action, e.g. `gait rot_z 30` or `gait rot_z -30`")
    g.add_argument("mode", help="rot_x | rot_z (step in degrees) | trans_y | trans_z (step in mm)")
    g.add_argument("step", type=_step, help="signed step: degrees for rotations, millimetres for translations")
    args = list(sys.argv[1:] if argv is None else argv)
    if "gait" in args:  # a negative step is a number, not an option: `gait rot_z -30`, `gait rot_z -1e9`
        k = args.index("gait")
        if len(args) > k + 2 and args[k + 2].startswith("-") and args[k + 2] != "--":
            args.insert(k + 2, "--")
    return p.parse_args(args)


@dataclass(frozen=True)
class _CliAction:
    mode: str
    step: float


def _print_status(statuses, desc: ModelQDescription) -> None:
    print(f"{'id':>2} {'name':<9} {'ticks':>6} {'range':>11} {'norm':>6} {'current_A':>9} {'temp_C':>6} "
          f"{'torque':>6} {'watchdog':>8}  hardware error")
    for i, st in sorted(statuses.items()):
        a = desc.actuators[i]
        rng = f"{a.encoder_min}..{a.encoder_max}"
        if st.values is None:
            print(f"{i:>2} {st.name:<9} {'-':>6} {rng:>11} {'-':>6} {'-':>9} {'-':>6} {'-':>6} {'-':>8}  no reply")
            continue
        v = st.values
        where = "" if st.in_range else "  OUTSIDE RANGE"
        wd = {0: "off", -1: "tripped"}.get(v["watchdog"], f"{v['watchdog'] * 20}ms")
        errors = ", ".join(xm430.decode_hardware_error(v["hardware_error"])) or "none"
        print(f"{i:>2} {st.name:<9} {v['position']:>6} {rng:>11} {a.to_normalized(v['position']):>6.3f} "
              f"{xm430.current_units_to_amps(v['current']):>9.3f} {float(v['temperature']):>6.1f} "
              f"{'on' if v['torque'] else 'off':>6} {wd:>8}  {errors}{where}")


def _run_motion(hand: ModelQ, backend, command: str, action: _CliAction | None, desc: ModelQDescription) -> int:
    planners = {"home": plan_home, "open": plan_open, "grasp": plan_grasp}
    start = hand.state
    if command == "gait":
        plan = plan_action(action, start, desc.gait)
        mode, requested = action.mode, action.step
    else:
        plan = planners[command](start, desc.gait)
        mode, requested = command, 0.0
    result = hand.execute(plan, mode, requested)
    achieved = result.achieved
    unit = "rad" if mode.startswith("rot") else "m"
    line = (f"{mode}: {result.waypoints_sent} waypoints, planned {result.duration_s:.2f} s, took "
            f"{result.elapsed_s:.2f} s")
    if command == "gait":
        line += f", achieved {achieved:+.4f} of {requested:+.4f} {unit} (measured from Present Position)"
    print(line)
    for s in result.contact_switches:
        print(f"  contact switch: {s.kind}: {s.detail}")
    for label in result.unreached:
        print(f"  not reached in time: {label}")
    for event in backend.events:
        print(f"  {describe_event(event, backend.names)}")
    short = command == "gait" and abs(achieved) < SHORTFALL * abs(requested)
    return 1 if short or result.unreached or backend.events else 0


def _error(message: str) -> int:
    print(f"error: {message}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; returns the exit code (module doc)."""
    args = _parse_args(argv)
    params_path = Path(args.params) if args.params else DEFAULT_PARAMS_PATH
    try:
        desc = load_description(params_path, baudrate=args.baud, safe_state=args.safe_state)
    except tomllib.TOMLDecodeError as exc:
        return _error(f"parameter file {params_path} is not valid TOML: {exc}")
    except OSError as exc:
        return _error(f"cannot read parameter file {params_path}: {exc.strerror or exc}")
    except ValueError as exc:
        return _error(f"parameter file {params_path}: {exc}" if str(params_path) not in str(exc) else str(exc))
    action = None
    if args.command == "gait":
        try:
            check_mode(args.mode)
        except UnsupportedModeError as exc:
            return _error(str(exc))
        rotation = args.mode.startswith("rot")
        limit, unit = (MAX_ROTATION_DEG, "degrees") if rotation else (MAX_TRANSLATION_MM, "mm")
        if abs(args.step) > limit:
            return _error(f"gait {args.mode} step {args.step:g} {unit} is too large for one action (at most "
                          f"{limit:g} {unit}); split it into several actions")
        action = _CliAction(args.mode, args.step * (math.radians(1.0) if rotation else 1e-3))
        try:
            plan_action(action, GaitState(), desc.gait)  # refuse a bad step before touching the hand
        except (UnsupportedModeError, ValueError) as exc:
            return _error(str(exc))
    from hand.driver.dynamixel import DynamixelHand  # the CLI is the one place that needs the hardware driver

    old = {sig: signal.signal(sig, _raise_interrupted) for sig in (signal.SIGTERM, signal.SIGHUP)}
    old[signal.SIGINT] = signal.signal(signal.SIGINT, _raise_interrupted)
    backend = DynamixelHand(desc, args.port)
    try:
        try:
            if args.command == "status":
                backend.connect(check_range=False, require_all=False)
                statuses = backend.status()
                _print_status(statuses, desc)
                silent = [i for i, st in statuses.items() if st.values is None]
                if silent:
                    return _error(f"no answer from {', '.join(backend.bus.who(i) for i in silent)} on {args.port} "
                                  f"at {backend.bus.baudrate} baud: check power, wiring, servo id and baud rate")
                return 0
            if args.command == "configure":
                changes = backend.configure()
                for line in changes or ["every servo already matches the parameter file: nothing written"]:
                    print(line)
                return 0
            with backend:
                hand = ModelQ(backend, desc)
                hand.sync_rotary_from_backend()
                return _run_motion(hand, backend, args.command, action, desc)
        finally:
            backend.close()
    except HandFault as exc:
        return _error(str(exc) if args.port in str(exc) else f"{args.port}: {exc}")
    except (Interrupted, KeyboardInterrupt) as exc:
        signum = exc.signum if isinstance(exc, Interrupted) else signal.SIGINT
        report = backend.last_safe_state
        state = report.summary() if report else "no motion had started"
        print(f"error: interrupted by {signal.Signals(signum).name} on {args.port}; {state}", file=sys.stderr)
        return 128 + int(signum)
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


if __name__ == "__main__":
    sys.exit(main())
