"""The closed loop on simulated time: the simulated camera (a FrameSource on the world), the runner, the demo."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from control.core.object_control import ObjectControlConfig
from control.core.ports import PoseSample
from control.core.rotations import geodesic_angle
from control.demo import main as demo_main
from control.loop.runner import ClosedLoop, RunnerConfig, TrackedPoseSource, final_errors, tracker_accuracy
from hand.modelq.executor import ModelQ
from hand.worlds.kinematic import KinematicWorld
from qgait.clock import SimClock
from qgait.errors import run_cli

REPO = Path(__file__).resolve().parents[1]


def start_pose(z: float = 0.07) -> np.ndarray:
    T = np.eye(4)
    T[2, 3] = z
    return T


def act(mode: str, step: float) -> SimpleNamespace:
    return SimpleNamespace(mode=mode, step=step)


def world_on_clock(seed: int = 0) -> tuple[KinematicWorld, SimClock]:
    clock = SimClock()
    return KinematicWorld(start_pose(), np.random.default_rng(seed), clock), clock


# ------------------------------------------------------------------------------------------- camera


def test_camera_is_a_frame_source_on_the_worlds_clock(cube):
    from tracking.cameras.base import FrameSource
    from tracking.cameras.sim import SimCamera
    from tracking.runtime.frame import Frame

    world, clock = world_on_clock()
    hand = ModelQ(world, world.description, settle=False, clock=clock)
    with SimCamera(world, cube, clock, seed=0) as cam:
        assert isinstance(cam, FrameSource)
        frames = cam.frames()
        first = next(frames)
        assert isinstance(first, Frame) and (first.index, first.t) == (0, 0.0) and clock.now() == 0.0
        hand.mode_action(act("rot_z", 0.2))  # the world moves on the clock; the camera sees it as it is now
        f = next(frames)
        k = math.floor(clock.now() * 60 + 1e-9)
        assert (f.index, f.t) == (k, pytest.approx(k / 60)) and f.t <= clock.now()
        assert cam.stats.dropped == k - 1 and cam.stats.delivered == 2  # frames the consumer was too busy for
        assert f.rgb.shape == (480, 640, 3) and f.depth.shape == (480, 640) and f.intrinsics == cam.intrinsics
        truth = cam.last_truth
        assert truth.index == k and truth.visib_fract > 0.5
        assert np.allclose(truth.T_cam_obj, cam.T_cam_hand @ world.object_pose())
        c = truth.T_cam_obj[:3, 3]
        u, v = np.round(cam.intrinsics.project(c[None])[0]).astype(int)
        patch = f.depth[v - 2:v + 3, u - 2:u + 3]
        near = patch[patch > 0]
        assert near.size and c[2] - 0.045 < np.median(near) < c[2]  # the cube's near surface, before its centre
        g = next(frames)  # the next frame waits (on simulated time: advances the clock) to its grid time
        assert g.index == k + 1 and clock.now() == pytest.approx((k + 1) / 60)
        again, _ = cam.render_state(k, truth.T_hand_obj, world.posture_at(k / 60))
        assert np.array_equal(again.rgb, f.rgb) and np.array_equal(again.depth, f.depth)  # a frame is its state
    with pytest.raises(RuntimeError, match="closed"):
        cam.capture()


# ------------------------------------------------------------------------------------------- runner


def test_pose_source_gives_the_latest_estimate_with_its_state():
    src = TrackedPoseSource()
    assert src.latest() is None
    src.publish(PoseSample(0.5, np.eye(4), "tracking"))
    s = src.latest()
    assert (s.t, s.state) == (0.5, "tracking") and np.array_equal(s.T_hand_obj, np.eye(4))
    s.T_hand_obj[0, 3] = 1.0  # a copy: the reader cannot change the loop's estimate
    src.publish(PoseSample(0.6, np.eye(4), "lost"))
    assert src.latest().state == "lost" and src.latest().T_hand_obj[0, 3] == 0.0


def goal_60deg() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.radians(60.0) * np.array([1.0, 0.0, 1.0]) / math.sqrt(2)).as_matrix()
    T[:3, 3] = [0.0, 0.004, 0.066]
    return T


def run_gt(seed: int):
    world, clock = world_on_clock(seed)
    loop = ClosedLoop(world, clock, RunnerConfig(tracker="gt", seed=seed))
    cfg = ObjectControlConfig(T_center=(0.0, 0.0, 0.07), max_actions=150)
    return loop.run(goal_60deg(), cfg), cfg


@pytest.mark.timeout(60)
@pytest.mark.parametrize("seed", [0, 1])
def test_gt_runner_reaches_a_goal_60_degrees_away(seed):
    assert math.degrees(geodesic_angle(np.eye(3), goal_60deg()[:3, :3])) == pytest.approx(60.0)
    res, cfg = run_gt(seed)
    assert res.control.status == "reached", res.control.reason
    err = final_errors(res.T_final_true, res.T_goal)
    assert err["rotation_deg"] <= math.degrees(cfg.tau_R)
    assert err["translation_yz_mm"] <= cfg.tau_T * 1e3
    assert res.control.n_actions == len(res.actions) >= 4
    assert {a.mode for a in res.actions} >= {"rot_x", "rot_z"}
    # each action's achieved motion is the hand's measurement, which the controller logged beside its observation
    assert [r.achieved for r in res.control.log] == [a.achieved for a in res.actions]
    assert all(r.hand_state == "ok" for r in res.control.log)


@pytest.mark.timeout(60)
def test_gt_runner_frames_are_on_the_camera_grid_and_cover_each_action_end():
    res, _ = run_gt(0)
    idx = [f.index for f in res.frames]
    assert idx == sorted(set(idx)) and idx[0] == 0
    assert all(f.t == pytest.approx(f.index / 60) for f in res.frames)
    for i, a in enumerate(res.actions):
        in_action = [f for f in res.frames if f.action == i]
        assert in_action, f"action {i} has no frame"
        assert 0 <= a.t_start + a.duration_s - in_action[-1].t < 1 / 60 + 1e-9
    acc = tracker_accuracy(res.frames)
    assert acc["frames_with_pose"] == len(res.frames)
    assert 0.5 < acc["rotation_deg"]["median"] < 3.0 and 0.5 < acc["translation_mm"]["median"] < 2.5


@pytest.mark.timeout(120)
def test_gt_runner_is_deterministic():
    a, _ = run_gt(3)
    b, _ = run_gt(3)
    assert [(r.mode, r.step) for r in a.control.log] == [(r.mode, r.step) for r in b.control.log]
    assert np.array_equal(a.T_final_true, b.T_final_true)


def test_model_tracker_needs_camera_and_tracker_and_one_clock():
    world, clock = world_on_clock()
    with pytest.raises(ValueError, match="needs a camera"):
        ClosedLoop(world, clock, RunnerConfig(tracker="model"))
    with pytest.raises(ValueError, match="clock"):
        ClosedLoop(world, SimClock(), RunnerConfig(tracker="gt"))


# --------------------------------------------------------------------------------------------- demo


def demo(argv, capsys) -> tuple[int, str]:
    code = run_cli(demo_main, argv)
    return code, capsys.readouterr().err


@pytest.mark.timeout(60)
def test_demo_without_weights_exits_2_and_says_how_to_train(tmp_path, capsys):
    out = tmp_path / "out"
    code, err = demo(["--out", str(out), "--model", str(tmp_path / "no_model"), "--quiet"], capsys)
    assert code == 2
    assert "python -m tracking.train --mesh cube" in err and "--tracker gt" in err
    assert len(err.strip().splitlines()) == 1 and not out.exists()


@pytest.mark.timeout(60)
@pytest.mark.parametrize("argv, words", [
    (["--tracker", "gt", "--max-actions", "0"], "--max-actions 0"),
    (["--tracker", "gt", "--object", "no_such_mesh.obj"], "no_such_mesh.obj"),
    (["--tracker", "gt", "--set", "sim.no_such_key=1"], "no_such_key"),
    (["--tracker", "gt", "--set", "nosection.key=1"], "nosection"),
    (["--tracker", "gt", "--config", "missing.toml"], "missing.toml"),
    (["--tracker", "gt", "--goal-rpy-deg", "nan", "0", "0"], "--goal-rpy-deg nan"),
    (["--tracker", "gt", "--world", "physics", "--object", "no_such_mesh.obj"], "no_such_mesh.obj"),
])
def test_demo_bad_inputs_exit_2_with_one_line(tmp_path, capsys, argv, words):
    out = tmp_path / "out"
    code, err = demo(["--out", str(out), *argv], capsys)
    assert code == 2 and words in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


@pytest.mark.timeout(60)
def test_demo_out_is_a_file_exits_2(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    code, err = demo(["--out", str(f), "--tracker", "gt"], capsys)
    assert code == 2 and "not a folder" in err and f.read_text() == "x"


@pytest.mark.timeout(60)
def test_demo_script_bad_model_has_no_traceback(tmp_path):
    r = subprocess.run([sys.executable, "-m", "control.demo", "--out", str(tmp_path / "o"), "--model",
                        str(tmp_path / "none")], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "tracking.train" in r.stderr


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_demo_gt_writes_every_output(tmp_path, capsys):
    out = tmp_path / "demo"
    code, _ = demo(["--out", str(out), "--tracker", "gt", "--goal-rpy-deg", "30", "0", "30", "--quiet"], capsys)
    assert code == 0
    for name in ("actions.csv", "trajectory.csv", "summary.json", "run_config.json", "distance.png", "rpy.png",
                 "action_log.png", "contact_sheet.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "reached" and s["reached_by_ground_truth"]
    assert s["final_error_ground_truth"]["rotation_deg"] <= s["tolerances"]["tau_R_deg"]
    assert s["goal"]["start_to_goal_deg"] == pytest.approx(
        math.degrees(Rotation.from_euler("xyz", [30, 0, 30], degrees=True).magnitude()))
    rows = (out / "actions.csv").read_text().strip().splitlines()
    assert len(rows) == s["actions"] + 1
    cfg = json.loads((out / "run_config.json").read_text())
    assert cfg["object_control"]["T_center"] == pytest.approx([0.0, 0.0, 0.07])
    assert not list(out.glob(".*"))  # no temporary files left


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_demo_with_the_trained_tracker_reaches_a_short_goal(tmp_path, capsys):
    if not (REPO / "models" / "cube" / "weights.pt").is_file():
        pytest.skip("models/cube/weights.pt not trained yet (python -m tracking.train --mesh cube --out models/cube)")
    out = tmp_path / "demo"
    code, err = demo(["--out", str(out), "--model", str(REPO / "models" / "cube"), "--goal-rpy-deg", "25", "0",
                      "25", "--max-actions", "60", "--quiet"], capsys)
    s = json.loads((out / "summary.json").read_text())
    assert code == 0, (s["status"], s["reason"], err)
    assert s["reached_by_ground_truth"] and s["time"]["frames_rendered"] > 0
    assert s["tracker"]["accuracy_vs_ground_truth"]["rotation_deg"]["median"] < 5.0


class FakeCamera:
    """Stands in for SimCamera: no pixels, records the frames captured and the world's time at each."""

    def __init__(self, world, clock):
        from synth_data.sensor.intrinsics import D415_640x480

        self.world, self.clock, self.intrinsics, self.rendered = world, clock, D415_640x480, []
        self.T_cam_hand = np.eye(4)
        self.T_cam_hand[2, 3] = 0.45

    def capture(self):
        from tracking.runtime.frame import Frame

        k = math.floor(self.clock.now() * 60 + 1e-9)
        self.rendered.append(k)
        z = np.zeros((2, 2), np.float32)
        return Frame(k, k / 60, np.zeros((2, 2, 3), np.uint8), z, self.intrinsics)


class FakeTracker:
    """Returns the camera-frame true pose at the frame's time until frame ``lose_at``, then 'lost'."""

    def __init__(self, world, T_cam_hand, lose_at=10**9):
        self.world, self.T_cam_hand, self.lose_at = world, T_cam_hand, lose_at

    def init(self, frame, T_cam_obj=None):
        return self.update(frame)

    def update(self, frame):
        state = "lost" if frame.index >= self.lose_at else "tracking"
        T = self.T_cam_hand @ self.world.object_pose()  # what the camera saw: the world now
        assert np.allclose(T, self.T_cam_hand @ self.world.pose_at(frame.t))  # ... is the world at the frame's time
        return SimpleNamespace(T_cam_obj=T, state=state, score=1.0, flags=())


def fake_loop(seed=0, lose_at=10**9, policy="adaptive"):
    world, clock = world_on_clock(seed)
    cam = FakeCamera(world, clock)
    loop = ClosedLoop(world, clock, RunnerConfig(tracker="model", frame_policy=policy), camera=cam,
                      tracker=FakeTracker(world, cam.T_cam_hand, lose_at))
    return loop, cam


@pytest.mark.timeout(60)
def test_adaptive_frames_keep_motion_between_tracked_frames_small():
    loop, cam = fake_loop()
    res = loop.run(goal_60deg(), ObjectControlConfig(T_center=(0.0, 0.0, 0.07), max_actions=150))
    assert res.control.status == "reached" and cam.rendered == [f.index for f in res.frames]
    cfg = loop.cfg
    # the most one 60 Hz frame can add: the gait's rotation speed x the largest gain (+ small drift)
    step_R = loop.world.params.rot_speed_rad_s / 60 * loop.world.cfg.gain_range[1] + 1e-6
    for a, b in zip(res.frames[:-1], res.frames[1:], strict=True):
        if b.action >= 0 and b.index != max(f.index for f in res.frames if f.action == b.action):
            assert geodesic_angle(a.T_true[:3, :3], b.T_true[:3, :3]) <= cfg.max_frame_rot + 2 * step_R
    all_loop, all_cam = fake_loop(policy="all")
    all_loop.run(goal_60deg(), ObjectControlConfig(T_center=(0.0, 0.0, 0.07), max_actions=150))
    assert len(cam.rendered) < 0.6 * len(all_cam.rendered)  # adaptive renders far fewer frames
    assert all_cam.rendered == list(range(len(all_cam.rendered)))  # "all": every 60 Hz frame


@pytest.mark.timeout(60)
def test_lost_tracker_ends_the_run_lost_tracking_and_records_no_pose():
    loop, _ = fake_loop(lose_at=40)
    res = loop.run(goal_60deg(), ObjectControlConfig(T_center=(0.0, 0.0, 0.07)))
    assert res.control.status == "lost_tracking"
    lost = [f for f in res.frames if f.index >= 40]
    assert lost and all(f.T_track is None and f.state == "lost" for f in lost)
    assert tracker_accuracy(res.frames)["states"]["lost"] == len(lost)


def test_plot_helpers_branch_and_crop():
    from control.loop.plots import continuous_rpy, crop_around, near_branch

    assert near_branch(np.array([350.0, 10.0]), np.array([5.0, 170.0])) == pytest.approx([-10.0, 10.0])
    R = Rotation.from_euler("z", [[170.0], [179.0], [-179.0], [-170.0]], degrees=True).as_matrix()
    assert continuous_rpy(R)[:, 2] == pytest.approx([170.0, 179.0, 181.0, 190.0])
    img = np.arange(100 * 120 * 3, dtype=np.uint32).reshape(100, 120, 3).astype(np.uint8)
    tile = crop_around(img, np.array([0.0, 0.0]), 40, 40)  # clamped into the image's top-left corner
    assert tile.shape == (40, 40, 3) and np.array_equal(tile, img[:40, :40])


@pytest.mark.timeout(120)
def test_demo_physics_world_with_a_flat_mesh_exits_2_naming_it(tmp_path, capsys):
    flat = tmp_path / "flat.obj"  # a 40 mm square: no volume, no convex body for the physics world
    flat.write_text("v 0 0 0\nv 40 0 0\nv 40 40 0\nv 0 40 0\nf 1 2 3\nf 1 3 4\n")
    out = tmp_path / "out"
    code, err = demo(["--out", str(out), "--tracker", "gt", "--world", "physics", "--object", str(flat),
                      "--units", "mm"], capsys)
    assert code == 2 and "flat.obj" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_demo_on_the_physics_world_writes_every_output_and_states_its_speed(tmp_path, capsys):
    out = tmp_path / "out"
    code, _ = demo(["--out", str(out), "--tracker", "gt", "--world", "physics", "--max-actions", "4",
                    "--goal-rpy-deg", "0", "0", "30", "--quiet"], capsys)
    assert code in (0, 1)
    for name in ("summary.json", "actions.csv", "trajectory.csv", "run_config.json", "rpy.png", "distance.png",
                 "contact_sheet.png", "action_log.png"):
        assert (out / name).is_file(), name
    s = json.loads((out / "summary.json").read_text())
    assert s["world"] == "physics" and s["time"]["simulated_s_per_wall_s"] > 0
