"""The ``qgait`` command: one entry point whose subcommands are the module CLIs.

    qgait render --mesh bunny.obj        (= python synth_data/render.py --mesh bunny.obj)
    qgait train --mesh bunny.obj         (= python -m tracking.train ...)
    qgait --help                         (lists the subcommands, one line each)

Each subcommand's module is imported only when that subcommand runs (by its dotted name), so ``qgait --help``
loads none of the heavy libraries; ``qgait SUB --help`` is the module's own help. The module forms
(``python -m tracking.train`` etc.) keep working and take the same arguments.
"""

from __future__ import annotations

import importlib
import sys

from qgait.errors import run_cli

#: subcommand -> (module whose ``main(argv)`` runs it, one-line summary)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "render": ("synth_data.render", "render training pairs, preview sheets or BOP sequences from a mesh"),
    "train": ("tracking.train", "train a tracker for one object on synthetic pairs"),
    "track": ("tracking.run", "run the tracker on a camera (RealSense live, recording, BOP scene)"),
    "evaluate": ("tracking.evaluate", "offline pose accuracy of a tracker or a pose file on a BOP scene"),
    "benchmark": ("tracking.benchmark", "the fixed tracking benchmark of the shipped models"),
    "run": ("control.run", "tracker + controller + hand on wall-clock time: a real Model Q, or the emulator dry run"),
    "demo": ("control.demo", "the closed loop on a simulated hand and camera, on simulated time"),
    "experiments": ("control.experiments", "the paper's experiments on a simulated world, with a Markdown report"),
    "hand": ("hand.modelq.__main__", "drive a real Model Q over its Dynamixel bus (status, configure, gaits)"),
    "emulator": ("hand.emulator.bus", "a bus of emulated XM430-W350 servos on a pseudo-terminal"),
    "record": ("tracking.recording", "write a BOP scene as a RealSense recording"),
    "bench-render": ("synth_data.bench", "renderer benchmark: pairs per second, frame time"),
    "bench-planner": ("control.bench", "planner benchmark: planning time and plan length"),
}


def usage() -> str:
    """The top-level help text: the subcommands with their one-line summaries."""
    width = max(map(len, SUBCOMMANDS))
    lines = ["usage: qgait SUBCOMMAND [ARGS...]   (qgait SUBCOMMAND --help for its options)", "", "subcommands:"]
    lines += [f"  {name:<{width}}  {summary}" for name, (_, summary) in SUBCOMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run ``qgait SUBCOMMAND ARGS``; returns the subcommand's exit code (2 for an unknown subcommand)."""
    args = sys.argv[1:] if argv is None else list(argv)
    if not args or args[0] in ("-h", "--help"):
        print(usage())
        return 0 if args else 2
    name, rest = args[0], args[1:]
    if name not in SUBCOMMANDS:
        print(f"error: unknown subcommand {name!r}; run `qgait --help` for the list", file=sys.stderr)
        return 2
    module = importlib.import_module(SUBCOMMANDS[name][0])
    return run_cli(module.main, rest)


if __name__ == "__main__":
    sys.exit(main())
