"""The Model Q's command line, for people with a real hand::

    python -m hand.modelq --port /dev/ttyUSB0 [--baud 57600] status|home|open|grasp|gait rot_z 30

(gait steps are degrees for rot_x/rot_z and millimetres for trans_y/trans_z on the command line; SI inside).
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass

import tomllib

from hand.driver import xm430
from hand.faults import HandFault, UnsupportedModeError
from hand.modelq.backend import HandState
from hand.modelq.description import (
    DEFAULT_PARAMS_PATH,
    SAFE_STATES,
    ModelQDescription,
    load_description,
)
from hand.modelq.executor import ActionResult, ModelQ
from hand.modelq.gaits import (
    GaitState,
    plan_action,
)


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
    from hand.driver.dynamixel import DynamixelHand  # the CLI is the one place that needs the hardware driver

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
