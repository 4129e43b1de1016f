"""Start-up time of every CLI: how long ``--help`` and an argument error take to answer, as a user types them.

    python -m qgait.startup_bench [--repeats 5] [--only render train]

For each subcommand of the ``qgait`` command (qgait.cli.SUBCOMMANDS) it runs, in fresh processes, the module form
(``python -m MODULE --help``; ``python synth_data/render.py --help`` for the render script) and the qgait form
(``qgait SUB --help``), and ``--no-such-flag`` (an argument error, exit code 2), and prints the median wall time of
each over ``--repeats`` runs, with the machine's load average, as a Markdown table. Wall times depend on the machine
and on what else runs on it; nothing asserts them.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def wall_s(argv: list[str], expect: int) -> float:
    """Seconds one process takes to run ``argv`` (its exit code must be ``expect``)."""
    t0 = time.perf_counter()
    proc = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True)
    elapsed = time.perf_counter() - t0
    if proc.returncode != expect:
        raise SystemExit(f"error: {' '.join(argv)} exited {proc.returncode}, expected {expect}:\n{proc.stderr[-500:]}")
    return elapsed


def module_form(name: str, module: str) -> list[str]:
    """The command a user types for a subcommand's module."""
    if name == "render":
        return [sys.executable, "synth_data/render.py"]
    return [sys.executable, "-m", module.removesuffix(".__main__")]


def main(argv: list[str] | None = None) -> int:
    """Entry point; prints the table."""
    from qgait.cli import SUBCOMMANDS

    p = argparse.ArgumentParser(prog="python -m qgait.startup_bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=5, help="runs per cell (the median is shown)")
    p.add_argument("--only", nargs="+", metavar="SUB", help="these subcommands only")
    args = p.parse_args(argv)
    names = args.only or list(SUBCOMMANDS)
    unknown = [n for n in names if n not in SUBCOMMANDS]
    if unknown or args.repeats < 1:
        p.error(f"unknown subcommand(s) {' '.join(unknown)}" if unknown else "--repeats must be at least 1")
    qgait = [sys.executable, "-m", "qgait.cli"]
    rows = [("qgait --help", statistics.median(wall_s([*qgait, "--help"], 0) for _ in range(args.repeats)), None)]
    for name in names:
        module = SUBCOMMANDS[name][0]
        cmd = module_form(name, module)
        cells = []
        for form, expect in ((cmd + ["--help"], 0), (cmd + ["--no-such-flag"], 2), ([*qgait, name, "--help"], 0)):
            cells.append(statistics.median(wall_s(form, expect) for _ in range(args.repeats)))
        label = "python synth_data/render.py" if name == "render" else f"python -m {module.removesuffix('.__main__')}"
        rows.append((f"{name} ({label})", cells[0], cells[1:]))
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    print(f"median of {args.repeats} runs, seconds; {os.cpu_count()} CPUs, load average {load[0]:.2f} "
          f"{load[1]:.2f} {load[2]:.2f}; Python {sys.version.split()[0]}\n")
    print("| command | `--help` | `--no-such-flag` (exit 2) | `qgait SUB --help` |")
    print("|---|---:|---:|---:|")
    for label, help_s, rest in rows:
        extra = " | ".join(f"{x:.2f}" for x in rest) if rest else "- | -"
        print(f"| {label} | {help_s:.2f} | {extra} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
