"""The paper's experiments on a simulated world: the suites, their trials, and the Markdown report (the command,
its suites and what it writes: control.experiments)."""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from control.core.object_control import ObjectControlConfig
from control.loop import plots
from control.loop.runner import ClosedLoop, RunnerConfig, costs_from_hand, final_errors
from control.loop.worlds import make_world, perturb, physics_start_pose
from qgait.clock import SimClock
from qgait.errors import InputError
from qgait.io import atomic_write_text

SUITES = ("single", "long", "perturb", "objects", "safe_modes")
"""The suites, in the order they run."""
OBJECTS = ("cube", "sphere", "truck", "bunny", "duck")
"""The objects of the objects table: the shipped trackers."""
#: the paper's objects table (Table I): final error (deg), plan time (s), total time (s), successes of 5
PAPER_OBJECTS = {"sphere": (4.6, 13.2, 153.1, 5), "truck": (4.2, 10.8, 112.3, 5), "bunny": (9.5, 14.0, 128.0, 2),
                 "duck": (8.9, 7.1, 73.2, 3)}
PAPER_LONG_DEG = 8.0
PAPER_PERTURB_DEG = 6.0
PAPER_PERTURB_S = 205.0
PAPER_RHO = 0.2
LONG_FACES = ("F", "A", "B", "C", "D", "E", "F")
SINGLE_SHIFT_M = -0.018


@dataclasses.dataclass(frozen=True)
class Settings:
    """One experiments run: world, tracker, trials per suite (None: the paper's), objects, seed, action limit."""

    world: str = "kinematic"
    tracker: str = "model"
    trials: int | None = None
    objects: tuple[str, ...] = OBJECTS
    suites: tuple[str, ...] = SUITES
    seed: int = 0
    max_actions: int = 300


# ------------------------------------------------------------------------------------------------ faces
def T_cam_hand() -> np.ndarray:
    """The calibrated camera's pose (synth_data.sensor.camera)."""
    from synth_data.sensor.camera import load_camera

    return np.array(load_camera().T_cam_hand, float)


def face_rotation(letter: str, letters: dict, T_cam_hand_: np.ndarray) -> np.ndarray:
    """R_hand_obj (3x3) showing face ``letter`` to the camera, letter upright (module docstring)."""
    if letter not in letters:
        raise InputError(f"face {letter!r}: the cube has faces {sorted(letters)}")
    n, up = np.asarray(letters[letter]["normal"], float), np.asarray(letters[letter]["up"], float)
    B_obj = np.column_stack([n, up, np.cross(n, up)])
    c_n, c_up = np.array([0.0, 0.0, -1.0]), np.array([0.0, -1.0, 0.0])
    B_cam = np.column_stack([c_n, c_up, np.cross(c_n, c_up)])
    R_cam_obj = B_cam @ B_obj.T
    return T_cam_hand_[:3, :3].T @ R_cam_obj


# ------------------------------------------------------------------------------------------------ trials
def load_object(obj: str, tracker_kind: str):
    """The object model and (model tracker) the Tracker of models/<obj>; InputError when missing."""
    from synth_data.objects.mesh import load_model

    model_dir = Path("models") / obj
    if tracker_kind == "model":
        weights = model_dir / "weights.pt"
        if not weights.is_file():
            raise InputError(f"{weights}: no trained tracker for {obj!r}; train one or use --tracker gt")
        import open3d as o3d

        from synth_data.scene.motion import SequenceConfig
        from tracking.runtime.tracker import Tracker

        o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
        tracker = Tracker(model_dir, SequenceConfig().intrinsics)
        return tracker.model, tracker
    if model_dir.is_dir():  # the object the shipped tracker was trained on, as its card describes it
        from tracking.runtime.model_card import load_object_for_card, read_card

        return load_object_for_card(read_card(model_dir), model_dir), None
    return load_model(obj), None


def _start_pose(world: str, model, R: np.ndarray) -> np.ndarray:
    rpy = Rotation.from_matrix(R).as_euler("xyz", degrees=True)
    if world == "physics":
        return physics_start_pose(model, rpy)
    centre, radius = model.bounding_sphere
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.array([0.0, 0.0, max(0.07, float(radius) + 0.012)]) - R @ np.asarray(centre, float)
    return T


def run_trial(settings: Settings, obj: str, R_start: np.ndarray, goals: list, seed: int,
              perturbations: list | None = None) -> tuple[dict, dict]:
    """One closed-loop trial: the object from ``R_start`` through ``goals`` (each ``(label, R_hand_obj or None,
    offset m (3,))``: a None rotation keeps the previous goal's), then ``perturbations`` (rotvec rad, shift m)
    each followed by a return to the last goal. Returns the result (JSON-able) and the trace for the plots."""
    model, tracker = load_object(obj, settings.tracker)
    clock = SimClock()
    T_start = _start_pose(settings.world, model, R_start)
    made = make_world(settings.world, model, clock, seed=seed, T0=T_start)
    from tracking.cameras.sim import SimCamera

    camera = SimCamera(made.world, model, clock, seed=seed)
    runner = RunnerConfig(tracker=settings.tracker, seed=seed)
    loop = ClosedLoop(made.world, clock, runner, camera=camera, tracker=tracker, gait_state=made.gait_state)
    T0 = made.T0
    ocfg = ObjectControlConfig(max_actions=settings.max_actions, T_center=tuple(T0[:3, 3].tolist()))
    costs = costs_from_hand(made.world.description)
    segments, goal_marks = [], []
    wall0 = time.perf_counter()
    R_goal, pos_goal = T0[:3, :3], T0[:3, 3].copy()
    steps = [(label, R, off, None) for label, R, off in goals]
    for k, (rv, dz) in enumerate(perturbations or []):
        steps.append((f"push {k + 1}", None, np.zeros(3), (rv, dz)))
    plan_s = 0.0
    for label, R, off, push in steps:
        if push is not None:
            perturb(made.world, np.asarray(push[0], float), np.array([0.0, 0.0, push[1]]))
        if R is not None:
            R_goal = R
        pos_goal = pos_goal + np.asarray(off, float)
        T_goal = np.eye(4)
        T_goal[:3, :3], T_goal[:3, 3] = R_goal, pos_goal
        t_begin = clock.now()
        before = final_errors(made.world.object_pose(), T_goal)
        goal_marks.append((t_begin, T_goal))
        res = loop.run(T_goal, ocfg, costs)
        c = res.control
        err = final_errors(res.T_final_true, T_goal)
        ok = (c.status == "reached" and err["rotation_deg"] <= math.degrees(ocfg.tau_R)
              and err["translation_yz_mm"] <= ocfg.tau_T * 1e3)
        recoveries, prev = 0, None
        for a in c.log:
            recoveries += a.phase == "recover" and prev != "recover"
            prev = a.phase
        plan_s += c.plan_wall_s
        segments.append({"goal": label, "status": c.status, "reason": c.reason, "success": bool(ok),
                         "actions": c.n_actions, "recoveries": recoveries,
                         "saturations": len(c.saturations), "t_start_s": t_begin, "sim_s": clock.now() - t_begin,
                         "plan_wall_s": c.plan_wall_s, "error_before": before, "error": err,
                         "pushed": None if push is None else {"rot_x_deg": math.degrees(float(push[0][0])),
                                                              "z_mm": float(push[1]) * 1e3}})
        if c.status in ("dropped", "hand_fault", "lost_tracking"):
            break
    wall = time.perf_counter() - wall0
    frames = loop.frames
    by_time = {round(t, 9): T for t, T in made.world.trajectory(runner.fps_hz)}
    by_time.update({round(f.t, 9): f.T_true for f in frames})
    dense = sorted(by_time.items(), key=lambda it: it[0])
    with_pose = [f for f in frames if f.T_track is not None]
    trace = {"t_true": np.array([t for t, _ in dense]), "T_true": np.stack([T for _, T in dense]),
             "t_track": np.array([f.t for f in with_pose]),
             "T_track": np.stack([f.T_track for f in with_pose]) if with_pose else np.zeros((0, 4, 4)),
             "spans": [(a.t_start, a.t_start + a.duration_s, a.mode) for a in loop.action_rows()],
             "goals": goal_marks}
    dropped = any(s["status"] == "dropped" for s in segments)
    result = {"object": obj, "world": settings.world, "tracker": settings.tracker, "seed": seed,
              "success": all(s["success"] for s in segments) and len(segments) == len(steps),
              "status": segments[-1]["status"] if segments else "none", "dropped": dropped,
              "reason": next((f"{s['goal']}: {s['status']} ({s['reason']})" for s in segments if not s["success"]), ""),
              "final_error": segments[-1]["error"] if segments else None,
              "sim_s": clock.now(), "wall_s": wall, "plan_wall_s": plan_s,
              "actions": sum(s["actions"] for s in segments), "segments": segments,
              "start_pose": T0.tolist()}
    return result, trace


def _save_trace(path: Path, trace: dict) -> None:
    spans = np.array([(a, b) for a, b, _ in trace["spans"]], float).reshape(-1, 2)
    modes = np.array([m for *_, m in trace["spans"]], dtype="U8")
    gt = np.array([t for t, _ in trace["goals"]], float)
    gT = np.stack([T for _, T in trace["goals"]]) if trace["goals"] else np.zeros((0, 4, 4))
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, t_true=trace["t_true"], T_true=trace["T_true"], t_track=trace["t_track"],
                        T_track=trace["T_track"], spans=spans, modes=modes, goal_t=gt, goal_T=gT)
    tmp.replace(path)


def _load_trace(path: Path) -> dict:
    z = np.load(path)
    return {"t_true": z["t_true"], "T_true": z["T_true"], "t_track": z["t_track"], "T_track": z["T_track"],
            "spans": [(float(a), float(b), str(m)) for (a, b), m in zip(z["spans"], z["modes"], strict=True)],
            "goals": [(float(t), T) for t, T in zip(z["goal_t"], z["goal_T"], strict=True)]}


# ------------------------------------------------------------------------------------------------ suites
def _trial_specs(settings: Settings) -> list[tuple[str, str, dict]]:
    """(suite, trial name, spec) of every trial of the selected suites."""
    from synth_data.objects.mesh import load_model

    letters = load_model("cube").info["letters"]
    Tch = T_cam_hand()
    face = {k: face_rotation(k, letters, Tch) for k in letters}
    out = []
    if "single" in settings.suites:
        for i in range(settings.trials or 8):
            out.append(("single", f"trial_{i}", {"obj": "cube", "R_start": face["A"], "seed": settings.seed + i,
                                                  "goals": [("B", face["B"], np.zeros(3)),
                                                            ("-y 1.8 cm", None, np.array([0, SINGLE_SHIFT_M, 0]))]}))
    if "long" in settings.suites:
        out.append(("long", "trial_0", {"obj": "cube", "R_start": face[LONG_FACES[0]], "seed": settings.seed,
                                         "goals": [(k, face[k], np.zeros(3)) for k in LONG_FACES[1:]]}))
    if "perturb" in settings.suites:
        rng = np.random.default_rng([settings.seed, 13])
        pushes = []
        for _ in range(13):
            a = math.radians(rng.uniform(5.0, 15.0)) * rng.choice([-1.0, 1.0])
            dz = rng.uniform(0.002, 0.005) * rng.choice([-1.0, 1.0])
            pushes.append((np.array([a, 0.0, 0.0]), dz))
        out.append(("perturb", "trial_0", {"obj": "cube", "R_start": face["F"], "seed": settings.seed,
                                            "goals": [("A", face["A"], np.zeros(3))], "perturbations": pushes}))
    if "objects" in settings.suites:
        for obj in settings.objects:
            for i in range(settings.trials or 5):
                rng = np.random.default_rng([settings.seed, 17, i, sum(map(ord, obj))])
                axis = rng.normal(size=3)
                axis /= np.linalg.norm(axis)
                angle = math.radians(rng.uniform(60.0, 120.0))
                R_start = np.eye(3)
                R_goal = Rotation.from_rotvec(axis * angle).as_matrix() @ R_start
                out.append(("objects", f"{obj}_{i}", {"obj": obj, "R_start": R_start, "seed": settings.seed + i,
                                                      "goals": [(f"{math.degrees(angle):.0f} deg", R_goal,
                                                                 np.zeros(3))]}))
    return sorted(out, key=lambda spec: settings.suites.index(spec[0]))  # in the order the suites were given


def run_suites(settings: Settings, out: Path, log=print) -> dict:
    """Run (or resume) every selected trial, then the safe-modes characterization; returns the suites' times."""
    specs = _trial_specs(settings)
    times: dict[str, float] = {}
    for n, (suite, name, spec) in enumerate(specs, 1):
        folder = out / suite / name
        if (folder / "result.json").is_file():
            log(f"[{n}/{len(specs)}] {suite}/{name}: done earlier, skipped")
            continue
        folder.mkdir(parents=True, exist_ok=True)
        log(f"[{n}/{len(specs)}] {suite}/{name}: {spec['obj']} on the {settings.world} world, "
            f"{settings.tracker} tracker ...")
        w0 = time.perf_counter()
        result, trace = run_trial(settings, spec["obj"], spec["R_start"], spec["goals"], spec["seed"],
                                  spec.get("perturbations"))
        _save_trace(folder / "trace.npz", trace)
        atomic_write_text(folder / "result.json", json.dumps(result, indent=1) + "\n")
        times[suite] = times.get(suite, 0.0) + time.perf_counter() - w0
        e = result["final_error"] or {}
        log(f"[{n}/{len(specs)}] {suite}/{name}: {'success' if result['success'] else 'FAILED'} "
            f"({result['status']}), final {e.get('rotation_deg', math.nan):.1f} deg, {result['actions']} actions, "
            f"{result['sim_s']:.0f} s simulated, {time.perf_counter() - w0:.0f} s wall")
    if "safe_modes" in settings.suites and settings.world == "physics":
        folder = out / "safe_modes"
        if (folder / "summary.json").is_file():
            log("safe_modes: done earlier, skipped")
        else:
            from hand.worlds.characterize import CharacterizeConfig, characterize

            log("safe_modes: the characterization on the physics twin ...")
            w0 = time.perf_counter()
            trials = settings.trials if settings.trials is not None else CharacterizeConfig().trials
            characterize(CharacterizeConfig(trials=trials, seed=settings.seed), folder)
            times["safe_modes"] = time.perf_counter() - w0
    return times


# ------------------------------------------------------------------------------------------------ report
def _results(out: Path, suite: str) -> list[tuple[str, dict]]:
    folder = out / suite
    if not folder.is_dir():
        return []
    return [(p.parent.name, json.loads(p.read_text())) for p in sorted(folder.glob("*/result.json"))]


def _fmt(v, spec=".1f") -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def _rot_ok(r: dict, tol: ObjectControlConfig) -> bool:
    """The true rotation within tau_R of the goal at the end, the object not dropped."""
    e = r["final_error"]
    return bool(e and not r["dropped"] and e["rotation_deg"] <= math.degrees(tol.tau_R))


def _plot_suite(out: Path, suite: str, names: list[str], title: str) -> str | None:
    runs = []
    goals = []
    for name in names:
        p = out / suite / name / "trace.npz"
        if p.is_file():
            tr = _load_trace(p)
            runs.append(dict(tr, label=name))
            if not goals:
                goals = tr["goals"]
    if not runs:
        return None
    plots.plot_fig8(runs, out / f"{suite}.png", title, goals=goals)
    return f"{suite}.png"


def write_report(settings: Settings, out: Path, times: dict) -> Path:
    """report.md (see the module docstring) from every result.json under ``out``."""
    timing_path = out / "suite_times.json"
    all_times = json.loads(timing_path.read_text()) if timing_path.is_file() else {}
    for k, v in times.items():
        all_times[k] = all_times.get(k, 0.0) + v
    atomic_write_text(timing_path, json.dumps(all_times, indent=1) + "\n")
    tol = ObjectControlConfig()
    what = ("the shipped trained trackers, models/<object>" if settings.tracker == "model"
            else "ground truth with 1.5 mm / 2 deg noise, no rendering")
    L = [f"# The paper's experiments on the {settings.world} world ({settings.tracker} tracker)", "",
         f"World: `{settings.world}`; tracker: `{settings.tracker}` ({what}); "
         f"success: ObjectControl `reached` and the true pose within tau_R = {math.degrees(tol.tau_R):.1f} deg "
         f"(and tau_T = {tol.tau_T * 1e3:.0f} mm over y, z) of the goal. Total time: simulated s (the paper's: "
         "real s on the hand); plan time: the computer's s in the planner.", ""]
    L += ["## Suite run times (wall-clock, this machine)", "", "| suite | wall time (s) |", "|---|---|"]
    L += [f"| {k} | {v:.0f} |" for k, v in all_times.items()] + [""]
    # objects
    res = _results(out, "objects")
    if res:
        L += ["## Objects (purely rotational goals)", "",
              "| object | final error (deg) | plan time (s) | total time (s) | successes (rotation) | "
              "successes (rotation and position) | paper: error, plan, total, successes |",
              "|---|---|---|---|---|---|---|"]
        for obj in settings.objects:
            rows = [r for n, r in res if r["object"] == obj]
            if not rows:
                continue
            errs = [r["final_error"]["rotation_deg"] for r in rows if r["final_error"]]
            p = PAPER_OBJECTS.get(obj)
            paper = f"{p[0]}, {p[1]}, {p[2]}, {p[3]}/5" if p else "- (not in the paper's table)"
            L.append(f"| {obj} | {_fmt(float(np.mean(errs)) if errs else None)} | "
                     f"{_fmt(float(np.mean([r['plan_wall_s'] for r in rows])))} | "
                     f"{_fmt(float(np.mean([r['sim_s'] for r in rows])))} | "
                     f"{sum(_rot_ok(r, tol) for r in rows)}/{len(rows)} | "
                     f"{sum(r['success'] for r in rows)}/{len(rows)} | {paper} |")
        L += ["", "Final error: mean over all trials (successes and failures) of the true rotation error at the end. "
              "Successes (rotation): the paper's criterion for its purely rotational goals, the true rotation within "
              "tau_R at the end and the object not dropped; (rotation and position): also ObjectControl `reached`, "
              "the position back within tau_T of the start over y, z.", ""]
    # single
    res = _results(out, "single")
    if res:
        L += ["## Single trajectory: cube face A to face B, then 1.8 cm along -y", "",
              "| trial | A->B error (deg) | -y shift achieved (mm) | recoveries | actions | total time (s) | result |",
              "|---|---|---|---|---|---|---|"]
        for n, r in res:
            segs = r["segments"]
            ab = segs[0]["error"]["rotation_deg"] if segs else None
            shift = None
            tr = out / "single" / n / "trace.npz"
            if len(segs) > 1 and tr.is_file():
                z = _load_trace(tr)
                t1 = segs[1]["t_start_s"]
                i0 = int(np.searchsorted(z["t_true"], t1))
                shift = (z["T_true"][-1][1, 3] - z["T_true"][min(i0, len(z["t_true"]) - 1)][1, 3]) * 1e3
            L.append(f"| {n} | {_fmt(ab)} | {_fmt(shift)} | {sum(s['recoveries'] for s in segs)} | {r['actions']} | "
                     f"{r['sim_s']:.0f} | {'success' if r['success'] else 'failed: ' + r['reason']} |")
        L += ["", "Paper: roll and yaw follow closely across its 8 trials, pitch and x drift, recoveries at similar "
              "times.", ""]
        if (p := _plot_suite(out, "single", [n for n, _ in res], "single trajectory: cube A -> B, then -1.8 cm y")):
            L += [f"![single]({p})", ""]
    res = _results(out, "long")
    if res:
        n, r = res[0]
        L += ["## Long sequence F, A, B, C, D, E, F", "", "| face | error (deg) | actions | result |",
              "|---|---|---|---|"]
        for s in r["segments"]:
            L.append(f"| {s['goal']} | {_fmt(s['error']['rotation_deg'])} | {s['actions']} | "
                     f"{'reached' if s['success'] else s['status'] + ': ' + s['reason']} |")
        worst = max((s["error"]["rotation_deg"] for s in r["segments"]), default=math.nan)
        L += ["", f"Worst face: {worst:.1f} deg (paper: every face within {PAPER_LONG_DEG:.0f} deg; target 4 deg); "
              f"{len(r['segments'])} of {len(LONG_FACES) - 1} faces attempted; {r['sim_s']:.0f} s simulated.", ""]
        if (p := _plot_suite(out, "long", [n], "long sequence F, A, B, C, D, E, F")):
            L += [f"![long]({p})", ""]
    res = _results(out, "perturb")
    if res:
        n, r = res[0]
        L += ["## 13 random perturbations (x rotation, z translation) while holding face A", "",
              "| step | push | error after the push (deg) | error after recovery (deg) | actions | result |",
              "|---|---|---|---|---|---|"]
        for s in r["segments"]:
            push = s["pushed"]
            ptxt = f"{push['rot_x_deg']:+.1f} deg x, {push['z_mm']:+.1f} mm z" if push else "(reach A)"
            L.append(f"| {s['goal']} | {ptxt} | {_fmt(s['error_before']['rotation_deg'])} | "
                     f"{_fmt(s['error']['rotation_deg'])} | {s['actions']} | "
                     f"{'reached' if s['success'] else s['status'] + ': ' + s['reason']} |")
        fe = r["final_error"]["rotation_deg"] if r["final_error"] else math.nan
        L += ["", f"Final error {fe:.1f} deg after {r['sim_s']:.0f} s simulated (paper: within {PAPER_PERTURB_DEG:.0f}"
              f" deg after {PAPER_PERTURB_S:.0f} s; target 4 deg).", ""]
        if (p := _plot_suite(out, "perturb", [n], "13 perturbations while holding face A")):
            L += [f"![perturb]({p})", ""]
    sm = out / "safe_modes" / "summary.json"
    if sm.is_file():
        s = json.loads(sm.read_text())
        L += ["## Safe-modes characterization (physics twin)", "", "```", json.dumps(s, indent=1)[:3000], "```", "",
              f"Paper: rho = {PAPER_RHO} rad, every regrasp succeeded, roll changed little, yaw most.", "",
              "![safe modes](safe_modes/reconfiguration.png)", ""]
    elif "safe_modes" in settings.suites and settings.world != "physics":
        L += ["## Safe-modes characterization", "", "Physics world only; not run on the kinematic world.", ""]
    # every trial
    L += ["## Every trial", "", "| suite | trial | object | seed | result | final error (deg) | actions | "
          "simulated (s) | wall (s) | reason if failed |", "|---|---|---|---|---|---|---|---|---|---|"]
    for suite in ("single", "long", "perturb", "objects"):
        for n, r in _results(out, suite):
            e = r["final_error"]["rotation_deg"] if r["final_error"] else None
            L.append(f"| {suite} | {n} | {r['object']} | {r['seed']} | {'success' if r['success'] else 'failed'} | "
                     f"{_fmt(e)} | {r['actions']} | {r['sim_s']:.0f} | {r['wall_s']:.0f} | {r['reason']} |")
    L.append("")
    path = out / "report.md"
    atomic_write_text(path, "\n".join(L))
    return path
