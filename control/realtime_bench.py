"""The real-time budget of the wall-clock loop on this machine (a benchmark, not a test)::

    python -m control.realtime_bench [--seconds 60] [--tracker model gt] [--baud 57600]
        [--sim-render process thread] [--out runs/rt_bench]

1. The idle loop: the servo-bus emulator and the Dynamixel driver alone, ModelQ alternating rot_z +-0.3 rad
   for ``--idle-actions`` actions: bus reads per second inside the driver's waits.
2. The full dry run, per tracker: ``python -m control.run --camera sim --emulator --goal B`` (in this process),
   stopped by SIGTERM after ``--seconds`` s (or when it ends): frames tracked per second, frames dropped of the
   camera's 60 Hz grid, the pose age when the controller first reads each estimate, bus reads per second inside
   the driver's waits, and the CPU time of each thread as a share of one core.
   ``--sim-render``: where the camera renders for the trained tracker, its child process (the default) and/or a
   thread of this process, a run each.
3. Load-independent figures: the CPU time per frame (ms) of the camera's rendering and of the tracker thread,
   the other threads' CPU share (per second of run, whatever the frame rate), and the frame rate those imply on
   ``os.cpu_count()`` idle cores: the lesser of one frame per the slower of the two threads (each runs on one core
   at a time) and the cores left by the other threads over the two threads' CPU per frame. CPU time measured on a
   loaded machine runs somewhat higher than on an idle one (shared caches), and contention for the GIL between the
   threads is not in it, so this is an upper estimate of the idle rate.

Targets (issue 14): >= 60 frames/s with <= 1 % dropped; pose age p99 <= 35 ms; the bus's poll rate as in the idle
loop. Prints a markdown table with the machine's load (os.getloadavg, CPU count) and writes ``bench.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

from control.loop.pace import frames_per_s_floor


def idle_bus(actions: int, baud: int | None) -> dict:
    """Bus reads per second inside the driver's waits with nothing else running (emulator + driver + ModelQ)."""
    from control.loop.dryrun import KeptAliveBus
    from hand.driver.dynamixel import DynamixelHand
    from hand.modelq.description import load_description
    from hand.modelq.executor import ModelQ
    from hand.modelq.modes import ModeAction
    from hand.worlds.emulated import EmulatedWorld

    desc = load_description(baudrate=baud)
    T0 = np.eye(4)
    T0[2, 3] = 0.07
    world = EmulatedWorld(T0, np.random.default_rng(0), desc)
    port = world.start()
    t0 = time.monotonic()
    cpu0 = time.thread_time()
    try:
        with DynamixelHand(desc, port) as backend:
            bus = KeptAliveBus(backend)
            q = ModelQ(bus, desc)
            q.sync_rotary_from_backend()
            for k in range(actions):
                q.mode_action(ModeAction("rot_z", 0.3 if k % 2 == 0 else -0.3))
    finally:
        world.stop()
    wall = time.monotonic() - t0
    return {"baud": desc.servo.baudrate, "actions": actions, "wall_s": wall,
            "bus_polls_per_s_in_motion": bus.poll_rate_in_motion(),
            "controller_cpu_share": (time.thread_time() - cpu0) / wall}


def implied_rate(rt: dict, cores: int) -> dict:
    """The per-frame CPU costs (ms) of the frame-rate-bound threads, the other threads' CPU share, and the frame
    rate (Hz) they imply on ``cores`` idle cores (see the module docstring)."""
    per_frame = rt.get("cpu_ms_per_frame") or {}
    share = rt.get("cpu_share_of_one_core") or {}
    framed = {k: v for k, v in per_frame.items()
              if k.startswith(("tracker thread", "sim camera thread (render)", "sim camera process"))}
    others = sum(v for k, v in share.items() if k not in framed)
    if not framed:
        return {"framed_ms": {}, "others_share": others, "implied_hz": None}
    bound_thread = 1e3 / max(framed.values())
    bound_cpu = max(cores - others, 0.0) * 1e3 / sum(framed.values())
    return {"framed_ms": framed, "others_share": others, "implied_hz": min(bound_thread, bound_cpu),
            "bound_by_slowest_thread_hz": bound_thread, "bound_by_cores_hz": bound_cpu}


def full_loop(tracker: str, seconds: float, baud: int | None, out: Path, max_pose_age_s: float | None,
              sim_render: str = "process") -> dict:
    """One control.run dry run, stopped by SIGTERM after ``seconds``; its summary's real-time figures."""
    from control import run

    argv = ["--camera", "sim", "--emulator", "--tracker", tracker, "--goal", "B", "--out", str(out), "--quiet",
            "--sim-render", sim_render]
    if max_pose_age_s is not None:
        argv += ["--set", f"object_control.max_pose_age_s={max_pose_age_s}"]
    if baud:
        argv += ["--baud", str(baud)]
    timer = threading.Timer(seconds, lambda: os.kill(os.getpid(), signal.SIGTERM))
    timer.daemon = True
    # the run handles SIGTERM while its loop runs; one that comes before or after (the run already ended and is
    # writing its folder) is ignored here rather than killing the benchmark
    old = signal.signal(signal.SIGTERM, lambda *_: None)
    timer.start()
    load0 = os.getloadavg()
    try:
        run.main(argv)
    finally:
        timer.cancel()
        signal.signal(signal.SIGTERM, old)
    s = json.loads((out / "summary.json").read_text())
    return {"tracker": tracker, "sim_render": sim_render, "ended_by": s["ended_by"], "actions": s["actions"],
            "wall_s": s["time"]["wall_s"],
            "load_before": load0,
            "load_after": os.getloadavg(), **s["realtime"]}


def _fmt(v, spec: str = ".1f") -> str:
    return "-" if v is None else format(v, spec)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m control.realtime_bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=60.0, help="length of each full dry run (s)")
    p.add_argument("--tracker", nargs="+", default=["model", "gt"], choices=("model", "gt"))
    p.add_argument("--baud", type=int, default=None, help="bus baud rate (default: the parameter file's)")
    p.add_argument("--idle-actions", type=int, default=6)
    p.add_argument("--max-pose-age-s", type=float, default=None,
                   help="ObjectControl's stale-pose limit during the benchmark (default: the run's own, 0.25 s)")
    p.add_argument("--sim-render", nargs="+", default=["process"], choices=("process", "thread"),
                   help="where the sim camera renders for the trained tracker (each is a run of its own)")
    p.add_argument("--out", type=Path, default=Path("runs/rt_bench"))
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    result = {"cpus": os.cpu_count(), "load_start": os.getloadavg(), "idle": idle_bus(args.idle_actions, args.baud),
              "runs": []}
    for tr in args.tracker:
        for mode in (args.sim_render if tr == "model" else ["process"]):  # gt renders nothing
            name = tr if tr == "gt" or len(args.sim_render) == 1 else f"{tr}-{mode}"
            r = full_loop(tr, args.seconds, args.baud, args.out / name, args.max_pose_age_s, mode)
            r["name"] = name
            r["implied"] = implied_rate(r, result["cpus"])
            result["runs"].append(r)
    result["load_end"] = os.getloadavg()
    (args.out / "bench.json").write_text(json.dumps(result, indent=1, default=str) + "\n")
    idle = result["idle"]
    print(f"machine: {result['cpus']} CPUs, load average (1/5/15 min) at start "
          f"{' / '.join(f'{v:.1f}' for v in result['load_start'])}, at end "
          f"{' / '.join(f'{v:.1f}' for v in result['load_end'])}; bus at {idle['baud']} baud")
    print(f"idle loop (emulator + driver only): {_fmt(idle['bus_polls_per_s_in_motion'])} bus reads/s in the "
          f"driver's waits\n")
    print(f"| tracker | wall s | actions | frames/s (target >= {frames_per_s_floor():.1f}) | dropped (<= 1 %) | "
          "pose age median / p99 ms "
          "(p99 <= 35) | bus reads/s in waits (idle: "
          f"{_fmt(idle['bus_polls_per_s_in_motion'])}) | CPU share of one core per thread |")
    print("|---|---|---|---|---|---|---|---|")
    for r in result["runs"]:
        age = r["pose_age_ms"] or {}
        cpu = ", ".join(f"{k} {v:.2f}" for k, v in sorted(r["cpu_share_of_one_core"].items()))
        render = r["render_cpu_s"]
        print(f"| {r['name']} | {r['wall_s']:.0f} ({r['ended_by']}) | {r['actions']} | {r['frames_per_s']:.1f} | "
              f"{r['dropped_fraction'] * 100:.1f} % | {_fmt(age.get('median'), '.0f')} / {_fmt(age.get('p99'), '.0f')} "
              f"| {_fmt(r['bus_polls_per_s_in_motion'])} | {cpu}; rendering {render:.1f} s CPU |")
    print("\n| tracker | CPU ms per frame (load-independent) | other threads, share of a core | implied frame rate on "
          f"{result['cpus']} idle cores |")
    print("|---|---|---|---|")
    for r in result["runs"]:
        im = r["implied"]
        framed = ", ".join(f"{k} {v:.1f}" for k, v in sorted(im["framed_ms"].items())) or "-"
        print(f"| {r['name']} | {framed} | {im['others_share']:.2f} | {_fmt(im['implied_hz'], '.0f')} Hz |")
    print(f"\nwrote {args.out / 'bench.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
