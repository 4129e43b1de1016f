"""The paper's experiments (Morgan et al. RA-L 2022, Sec. VI; ../shared/PAPER.md) on a simulated world::

    python -m control.experiments paper --world kinematic|physics --out runs/paper
                                        [--trials N] [--objects cube,sphere,truck,bunny,duck]
                                        [--suites single,long,perturb,objects,safe_modes]
                                        [--tracker model|gt] [--seed S] [--max-actions N]

Suites (each trial a closed loop of control.loop.runner on the world of control.loop.worlds):

- ``single``: the cube from face A to face B, then 1.8 cm along -y (``--trials``, default 8; the paper's 8);
- ``long``: the cube through faces F, A, B, C, D, E, F (one trial);
- ``perturb``: the cube held at face A while it is pushed 13 times at random, each push a rotation about hand x
  (5-15 deg, either sign) and a shift along hand z (2-5 mm, either sign), the controller recovering after each;
- ``objects``: each object (``--objects``, default the shipped trackers: sphere, truck, bunny, duck and the
  cube), ``--trials`` (default 5) purely rotational goals, each a random rotation of 60 to 120 deg from the start
  (seeded by object and trial), the goal position the start's;
- ``safe_modes``: the physics world only: hand.worlds.characterize (the grasp moved to the other opposing pair
  after perturbations of up to +-0.5 rad about each axis), and the rho it implies.

Faces: the builtin cube's letter table (synth_data.objects.procedural.CUBE_FACES, the model's ``info``) gives each
letter's outward normal and letter-up direction; "face X" is the orientation that turns that face toward the
camera (its normal along the camera's -z) with its letter upright (its up along the image's up, camera -y), in the
frame of the calibrated camera (T_cam_hand, synth_data.sensor.camera.load_camera).

A trial succeeds when ObjectControl ends ``reached`` and the true pose is within tau_R (and tau_T) of the goal.
Times: "total time" is the simulated time the trial took (s; the paper's wall-clock time on the real hand),
"plan time" the computer's time spent in the planner (wall-clock s). Each finished trial leaves
``<suite>/<trial>/result.json`` and ``trace.npz``; a trial whose result.json exists is skipped (resume by running
the same command again). Writes ``report.md`` (our numbers beside the paper's, every trial with its reason if it
failed, the suites' run times) and Fig. 8-like plots (``<suite>.png``: roll, pitch, yaw, x, y, z over time, true
against tracked, the first trial's mode spans shaded). Bad input: one ``error:`` line, exit 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from qgait.errors import InputError, run_cli
from qgait.io import atomic_write_text

# The suites (control.loop.experiments) are imported after the arguments are parsed: --help answers at once.


def _parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m control.experiments", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    q = sub.add_parser("paper", help="the paper's experiments and a Markdown report")
    q.add_argument("--world", default="kinematic", help="kinematic (default) | physics")
    q.add_argument("--out", type=Path, required=True)
    q.add_argument("--trials", type=int, default=None, help="trials per suite (default: the paper's: 8, 5)")
    q.add_argument("--objects", default=None, help="comma-separated (default: the shipped trackers)")
    q.add_argument("--suites", default=None, help="comma-separated (default: all)")
    q.add_argument("--tracker", choices=("model", "gt"), default="model")
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--max-actions", type=int, default=300, help="per goal (default 300)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Run the experiments; 0 when every trial ran (successful or not), 2 on a bad input."""
    a = _parse(argv)
    from control.loop.experiments import OBJECTS, SUITES, Settings, load_object, run_suites, write_report
    from control.loop.worlds import WORLDS

    if a.world not in WORLDS:
        raise InputError(f"--world {a.world!r}: expected one of {list(WORLDS)}")
    objects = tuple(o.strip() for o in a.objects.split(",") if o.strip()) if a.objects else OBJECTS
    suites = tuple(s.strip() for s in a.suites.split(",") if s.strip()) if a.suites else SUITES
    bad = [s for s in suites if s not in SUITES]
    if bad:
        raise InputError(f"--suites: unknown {bad}; known: {list(SUITES)}")
    if a.trials is not None and a.trials < 1:
        raise InputError(f"--trials must be >= 1, got {a.trials}")
    if a.max_actions < 1:
        raise InputError(f"--max-actions must be >= 1, got {a.max_actions}")
    for obj in objects:
        if a.tracker == "model":
            if not (Path("models") / obj / "weights.pt").is_file():
                raise InputError(f"models/{obj}/weights.pt: no trained tracker for {obj!r}; use --tracker gt or "
                                 f"one of the shipped models")
        else:
            load_object(obj, "gt")  # an unknown object: InputError from the loader
    if a.out.exists() and not a.out.is_dir():
        raise InputError(f"{a.out}: exists and is not a folder; choose another --out")
    a.out.mkdir(parents=True, exist_ok=True)
    settings = Settings(world=a.world, tracker=a.tracker, trials=a.trials, objects=objects, suites=suites,
                        seed=a.seed, max_actions=a.max_actions)
    atomic_write_text(a.out / "settings.json", json.dumps(dataclasses.asdict(settings), indent=1) + "\n")
    times = run_suites(settings, a.out, log=lambda m: print(m, flush=True))
    path = write_report(settings, a.out, times)
    print(f"experiments: wrote {path}", flush=True)
    return 0



if __name__ == "__main__":
    sys.exit(run_cli(main))
