"""Polls per second of the driver's feedback read against the emulator with wire timing, per baud rate::

    python -m hand.driver.bench [--polls 200] [--usb-latency-ms 0]

For each baud rate and Return Delay Time, four emulated XM430s answer at that rate (their bytes, 10 bits each,
and their Return Delay Time take their real time); the driver is enabled and ``read_state()`` (one SYNC_READ of
the 15-byte indirect block, guards included) is timed over ``--polls`` polls, then the read-only direct block
(83 bytes, what ``status`` reads) likewise. A real USB adapter adds its latency timer to every poll (FTDI
default 16 ms, set it to 1 ms: see the README), which ``--usb-latency-ms`` models.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

from hand.driver.dynamixel import DIRECT_LENGTH, DIRECT_START, DynamixelHand
from hand.emulator import servo as es
from hand.emulator.bus import BusEmulator
from hand.modelq.description import SERVO_BAUD_RATES, load_description


def measure(baudrate: int, return_delay_us: int, polls: int, usb_latency_s: float) -> tuple[float, float]:
    """(indirect-block polls/s, direct-block polls/s) at one baud rate and Return Delay Time."""
    desc = load_description(baudrate=baudrate)
    desc = dataclasses.replace(desc, servo=dataclasses.replace(desc.servo, return_delay_us=return_delay_us))
    model = es.ServoModel(wire_timing=True, usb_latency_s=usb_latency_s)
    with BusEmulator(baudrate=baudrate, model=model) as emu, DynamixelHand(desc, emu.path) as hand:
        hand.read_state()
        t0 = time.perf_counter()
        for _ in range(polls):
            hand.read_state()
        indirect = polls / (time.perf_counter() - t0)
        t0 = time.perf_counter()
        for _ in range(polls):
            hand.bus.sync_read(DIRECT_START, DIRECT_LENGTH)
        direct = polls / (time.perf_counter() - t0)
    return indirect, direct


def main(argv: list[str] | None = None) -> int:
    """Print the table of polls per second per baud rate and Return Delay Time."""
    p = argparse.ArgumentParser(prog="python -m hand.driver.bench", description=__doc__.splitlines()[0])
    p.add_argument("--polls", type=int, default=200, help="polls timed per configuration")
    p.add_argument("--usb-latency-ms", type=float, default=0.0, help="modelled USB adapter latency per poll")
    args = p.parse_args(argv)
    if args.polls < 1 or not 0.0 <= args.usb_latency_ms <= 100.0:
        print("error: --polls must be >= 1 and --usb-latency-ms in 0..100", file=sys.stderr)
        return 2
    print(f"{'baud':>9} {'return delay':>12} {'indirect 15 B/servo':>20} {'direct 83 B/servo':>18}")
    for baud in SERVO_BAUD_RATES:
        for rdt in (500, 0):
            indirect, direct = measure(baud, rdt, args.polls, args.usb_latency_ms / 1000.0)
            print(f"{baud:>9} {rdt:>9} us {indirect:>13.0f} /s {direct:>15.0f} /s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
