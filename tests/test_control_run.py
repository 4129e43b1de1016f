"""control.run, the wall-clock loop: goals, the emulated world's coupling, the bus keep-alive, and the ways a dry
run ends (SIGTERM, a lost track, a servo fault: the hand in its safe state, the summary saying why).

The end-to-end runs are on wall-clock time with the servo-bus emulator, so they take seconds; none asserts a
timing: each waits on files or events with generous timeouts.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from control.core.object_control import ObjectControlConfig
from control.loop.dryrun import KeptAliveBus
from control.loop.goals import face_rotation, goal_poses, parse_goals
from control.run import main
from hand.modelq.description import load_description
from hand.modelq.gaits import PAIR, ROTARY, GaitState, posture, rotary_to_normalized
from qgait.errors import InputError
from synth_data.objects.mesh import load_model
from synth_data.sensor.camera import load_camera

ROOT = Path(__file__).resolve().parents[1]
CUBE_MODEL = ROOT / "models" / "cube"


# ------------------------------------------------------------------------------------------------- goals
def test_face_goal_turns_the_face_toward_the_camera_with_its_letter_upright() -> None:
    cube = load_model("cube")
    T_cam_hand = load_camera().T_cam_hand
    for letter, spec in cube.info["letters"].items():
        R_cam_obj = T_cam_hand[:3, :3] @ face_rotation(letter, cube, T_cam_hand)
        # toward the camera: the outward normal along the camera's -z; upright: the letter's up along image -y
        assert np.allclose(R_cam_obj @ np.array(spec["normal"], float), [0, 0, -1], atol=1e-12)
        assert np.allclose(R_cam_obj @ np.array(spec["up"], float), [0, -1, 0], atol=1e-12)


def test_face_goal_needs_a_lettered_object() -> None:
    with pytest.raises(InputError, match="no lettered faces"):
        face_rotation("B", load_model("sphere"), np.eye(4))
    with pytest.raises(InputError, match="no face 'Q'"):
        face_rotation("Q", load_model("cube"), np.eye(4))


def test_goal_sequence_and_final_translation() -> None:
    goals = parse_goals("F,a,0:90:0", None)
    assert goals == [("face", "F"), ("face", "A"), ("rpy", (0.0, 90.0, 0.0))]
    T0 = np.eye(4)
    T0[:3, 3] = [0.0, 0.01, 0.07]
    poses = goal_poses(goals, load_model("cube"), load_camera().T_cam_hand, T0, (-18.0, 0.0))
    assert [p[0].split(",")[0] for p in poses] == ["face F", "face A", "rpy 0 90 0"]
    assert np.allclose(poses[0][1][:3, 3], T0[:3, 3])  # every goal at the start position ...
    assert np.allclose(poses[-1][1][:3, 3], [0.0, 0.01 - 0.018, 0.07])  # ... the last one then translated
    alone = goal_poses([], load_model("cube"), np.eye(4), T0, (0.0, 5.0))  # a translation alone
    assert np.allclose(alone[0][1][:3, :3], np.eye(3)) and np.isclose(alone[0][1][2, 3], 0.075)
    with pytest.raises(InputError):
        parse_goals("B", [0.0, 0.0, 0.0])
    with pytest.raises(InputError):
        parse_goals("B,,C", None)


# ---------------------------------------------------------------------------------------- emulated world
def test_the_emulated_world_follows_the_emulated_servos() -> None:
    from hand.worlds.emulated import EmulatedWorld

    desc = load_description()
    T0 = np.eye(4)
    T0[2, 3] = 0.07
    world = EmulatedWorld(T0, np.random.default_rng(0), desc)  # not started: no threads, the test moves the servos
    u0 = posture(GaitState(), desc.gait)
    assert world.bus.positions()[PAIR] == pytest.approx(desc.actuators[PAIR].to_ticks(u0[PAIR]))
    assert not world.follow_once()  # nothing moved
    # the pair holds: turning the rotary servo by 0.3 rad turns the object about hand z by 0.3 rad
    world.bus.place(ROTARY, desc.actuators[ROTARY].to_ticks(rotary_to_normalized(0.3, desc.gait)))
    assert world.follow_once()
    world.clock.wait(2 * world.follow_period_s)
    R = world.object_pose()[:3, :3]
    assert np.isclose(np.arctan2(R[1, 0], R[0, 0]), 0.3, atol=2e-3)  # ticks are whole: 0.088 deg each


# ---------------------------------------------------------------------------------------------- keep-alive
class _FakeDriver:
    def __init__(self) -> None:
        self.reads = 0
        self.read = threading.Event()

    def send(self, targets, duration_s=None) -> None:
        pass

    def wait_until_reached(self, timeout_s: float) -> bool:
        self.read_state()
        return True

    def read_state(self):
        self.reads += 1
        if self.reads >= 3:
            self.read.set()
        return None


def test_the_keep_alive_reads_the_quiet_bus_and_counts_the_drivers_own_polls() -> None:
    drv = _FakeDriver()
    bus = KeptAliveBus(drv, period_s=0.01)
    bus.wait_until_reached(1.0)  # the driver's own poll, through its instance attribute, is counted
    assert len(bus.polls) == 1 and len(bus.waits) == 1
    bus.start()
    try:
        assert drv.read.wait(30.0), "the keep-alive thread never read the bus"
    finally:
        bus.stop()
    assert len(bus.polls) >= 3


# ------------------------------------------------------------------------------------------ the dry runs
def _summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def _dry_run_args(out: Path, *extra: str) -> list[str]:
    return ["--camera", "sim", "--emulator", "--tracker", "gt", "--goal", "B", "--out", str(out), "--quiet", *extra]


@pytest.mark.timeout(300)
def test_a_lost_track_ends_the_run_with_the_hand_held(tmp_path: Path) -> None:
    code = main(_dry_run_args(tmp_path, "--inject", "occlude@2.5"))
    s = _summary(tmp_path)
    assert code == 1
    assert s["ended_by"] == "lost_tracking" and s["status"] == "lost_tracking"
    assert "lost" in s["reason"]
    held = s["hand"]["safe_state"]
    assert set(held) == {"1", "2", "3", "4"} or set(held) == {1, 2, 3, 4}
    assert all(v.startswith("held at") for v in held.values())
    for sv in s["hand"]["emulated_servos"].values():  # hold: torque on, goal where the servo is
        assert sv["torque"] and abs(sv["goal_ticks"] - sv["position_ticks"]) <= 25
    for name in ("run_config.json", "actions.csv", "trajectory.csv", "poses.csv"):
        assert (tmp_path / name).is_file()


@pytest.mark.timeout(300)
def test_a_servo_fault_ends_the_run_with_hand_fault_and_the_safe_state(tmp_path: Path) -> None:
    code = main(_dry_run_args(tmp_path, "--inject", "hardware-error:3@2.0"))
    s = _summary(tmp_path)
    assert code == 1
    assert s["ended_by"] == "hand_fault"
    assert "hardware error" in (s["reason"] or "") + (s["hand"]["keepalive_fault"] or "")
    servos = {int(k): v for k, v in s["hand"]["emulated_servos"].items()}
    assert not servos[3]["torque"]  # the faulted servo: torque off (its Shutdown bit, and the driver's safe state)
    for i in (1, 2, 4):  # the others held where they were
        assert servos[i]["torque"] and abs(servos[i]["goal_ticks"] - servos[i]["position_ticks"]) <= 25


@pytest.mark.timeout(300)
def test_sigterm_applies_the_safe_state_and_the_summary_says_so(tmp_path: Path) -> None:
    out = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-m", "control.run", *_dry_run_args(out)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 200.0
        poses = out / "poses.csv"
        while time.monotonic() < deadline and proc.poll() is None:  # running: the stream is writing poses
            if poses.is_file() and poses.read_text().count("\n") > 30:
                break
            time.sleep(0.2)
        assert proc.poll() is None, proc.communicate()[0]
        proc.send_signal(signal.SIGTERM)
        text = proc.communicate(timeout=120)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, text
    s = _summary(out)
    assert s["ended_by"] == "SIGTERM" and s["status"] == "SIGTERM"
    assert all(v.startswith("held at") or v.startswith("torque off") for v in s["hand"]["safe_state"].values())
    for sv in s["hand"]["emulated_servos"].values():
        assert sv["torque"] and abs(sv["goal_ticks"] - sv["position_ticks"]) <= 25


def test_bad_inputs_are_one_message(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="which hand"):
        main(["--camera", "sim", "--out", str(tmp_path)])
    with pytest.raises(InputError, match="--emulator"):
        main(["--camera", "sim", "--port", "/dev/null", "--out", str(tmp_path)])
    with pytest.raises(InputError, match="inject"):
        main(_dry_run_args(tmp_path, "--inject", "melt@1"))
    with pytest.raises(InputError, match="beyond the hand's reach"):
        main(_dry_run_args(tmp_path, "--translate-y", "-0.5"))
    with pytest.raises(InputError, match="gt needs --camera sim"):
        main(["--camera", "realsense", "--emulator", "--tracker", "gt", "--out", str(tmp_path)])


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_the_dry_run_reaches_face_b(tmp_path: Path) -> None:
    code = main(_dry_run_args(tmp_path))
    s = _summary(tmp_path)
    assert s["ended_by"] == "reached" and s["reached_by_ground_truth"], s["reason"]
    assert code == 0


@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.skipif(not (CUBE_MODEL / "weights.pt").is_file(), reason="models/cube is not trained")
def test_the_dry_run_with_the_trained_tracker_reaches_face_b(tmp_path: Path) -> None:
    """The trained tracker on the wall-clock sim camera (window render in its child process) closes the loop."""
    code = main(["--camera", "sim", "--emulator", "--goal", "B", "--out", str(tmp_path), "--quiet"])
    s = _summary(tmp_path)
    rt = s["realtime"]
    if s["ended_by"] == "lost_tracking" and s["reason"].startswith("stale pose"):  # the run kept its limit
        pytest.skip(f"this machine is too loaded for the wall-clock budget ({s['reason']}; {os.getloadavg()[0]:.1f} "
                    f"load, {rt['frames_per_s']:.1f} frames/s)")
    assert s["ended_by"] == "reached" and s["reached_by_ground_truth"], s["reason"]
    assert rt["frames_rendered"] >= rt["frames_tracked"] > 0 and rt["render_cpu_ms_per_frame"] > 0
    assert "sim camera process (render)" in rt["cpu_s"] and "sim camera thread (requests)" in rt["cpu_s"]
    assert "tracker thread" in rt["cpu_ms_per_frame"]
    assert code == 0


@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.skipif(not (CUBE_MODEL / "weights.pt").is_file(), reason="models/cube is not trained")
def test_the_trained_tracker_finds_the_cube_again_after_an_occlusion_and_the_run_goes_on(tmp_path: Path) -> None:
    """The camera blank for 1 s mid-run: the tracker is lost, ObjectControl holds the hand and waits, the
    tracker's re-initialization finds the cube on the face it showed, and the run reaches face B."""
    code = main(["--camera", "sim", "--emulator", "--goal", "B", "--out", str(tmp_path), "--quiet",
                 "--inject", "occlude@4+1"])
    s = _summary(tmp_path)
    rt = s["realtime"]
    if s["ended_by"] == "lost_tracking" and s["reason"].startswith("stale pose"):  # the run kept its limit
        pytest.skip(f"this machine is too loaded for the wall-clock budget ({s['reason']}; {os.getloadavg()[0]:.1f} "
                    f"load, {rt['frames_per_s']:.1f} frames/s)")
    poses = list(csv.DictReader((tmp_path / "trajectory.csv").open()))
    states = [r["state"] for r in poses]
    assert "lost" in states and "recovered" in states, sorted(set(states))
    after = [float(r["err_rotation_deg"]) for r in poses[states.index("recovered"):]]
    assert max(after) < 30.0, max(after)  # not a face swap (those are 90 deg and more)
    limit = ObjectControlConfig().reacquire_s
    assert len(s["reacquisitions"]) >= 1 and all(0.0 < w["waited_s"] < limit for w in s["reacquisitions"])
    assert s["ended_by"] == "reached" and s["reached_by_ground_truth"], s["reason"]
    assert code == 0


@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.skipif(not (CUBE_MODEL / "weights.pt").is_file(), reason="models/cube is not trained")
def test_playback_with_the_emulator_runs(tmp_path: Path) -> None:
    from dataclasses import replace

    from synth_data.bop.scene import read_scene
    from synth_data.bop.sequence import generate_sequence
    from synth_data.scene.motion import SequenceConfig
    from tracking.cameras.scene import SceneCamera
    from tracking.recording import record_frames

    scene = tmp_path / "scene"
    generate_sequence(load_model("cube"), scene, replace(SequenceConfig(), n_frames=30), seed=5, progress=False)
    recording = tmp_path / "cube.db3"
    assert record_frames(list(SceneCamera(scene).frames()), recording) == 30
    first = tmp_path / "first.txt"
    np.savetxt(first, read_scene(scene).gt[0][0].T_cam_obj)
    out = tmp_path / "run"
    main(["--camera", "playback", str(recording), "--emulator", "--init", str(first), "--goal", "B",
          "--max-actions", "2", "--out", str(out), "--quiet"])
    s = _summary(out)
    assert s["realtime"]["frames_tracked"] > 0
    assert s["ended_by"] in ("lost_tracking", "timeout", "stalled", "reached")  # the recording ends: lost_tracking
    assert s["hand"]["safe_state"] is not None
    assert (out / "actions.csv").is_file() and (out / "trajectory.csv").is_file()


def test_sim_delegates_to_the_simulated_time_demo(tmp_path: Path) -> None:
    main(["--sim", "--tracker", "gt", "--goal", "B", "--max-actions", "2", "--out", str(tmp_path), "--quiet"])
    s = _summary(tmp_path)
    assert s["actions"] == 2 and s["tracker"]["kind"] == "gt"
    cfg = json.loads((tmp_path / "run_config.json").read_text())
    R = Rotation.from_euler("xyz", cfg["demo"]["goal_rpy_deg"], degrees=True).as_matrix()
    assert np.allclose(R, face_rotation("B", load_model("cube"), load_camera().T_cam_hand), atol=1e-6)


def test_viz_without_rerun_is_one_clear_message(tmp_path: Path) -> None:
    try:
        import rerun  # noqa: F401
    except ImportError:
        with pytest.raises(InputError, match="rerun-sdk"):
            main(_dry_run_args(tmp_path, "--viz"))
    else:
        pytest.skip("rerun-sdk is installed")


def test_the_summary_says_whether_the_run_kept_wall_clock_pace() -> None:
    from control.loop.pace import REALTIME_TARGETS, pace_verdict

    t = REALTIME_TARGETS
    good = {"frames_per_s": t["frames_per_s"], "dropped_fraction": t["dropped_fraction"],
            "pose_age_ms": {"p99": t["pose_age_p99_ms"]}}
    v = pace_verdict(good)
    assert v["all_met"] and all(v["met"].values()) and v["targets"] == t
    slow = dict(good, frames_per_s=t["frames_per_s"] * 0.5)
    assert pace_verdict(slow)["met"] == {"frames_per_s": False, "dropped_fraction": True, "pose_age_p99_ms": True}
    # the camera's rate less the frames the dropped-frames target allows meets the rate; one frame more does not
    allowed = t["frames_per_s"] * (1 - t["dropped_fraction"])
    assert pace_verdict(dict(good, frames_per_s=allowed + 1e-9))["met"]["frames_per_s"]
    assert not pace_verdict(dict(good, frames_per_s=allowed - t["frames_per_s"] / 1000))["met"]["frames_per_s"]
    stale = dict(good, pose_age_ms={"p99": t["pose_age_p99_ms"] * 2})
    assert not pace_verdict(stale)["all_met"] and not pace_verdict(stale)["met"]["pose_age_p99_ms"]
    assert not pace_verdict(dict(good, pose_age_ms=None))["all_met"]  # no decision read a pose: not shown met
