"""The closed loop on a simulated hand and camera: the kinematic world, the simulated camera, the runner, the demo."""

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
from control.core.rotations import geodesic_angle
from control.demo import main as demo_main
from control.loop.runner import ClosedLoop, RunnerConfig, TrackedPoseSource, final_errors, tracker_accuracy
from hand.faults import UnsupportedModeError
from hand.modelq.gaits import plan_action
from hand.worlds.kinematic import SimConfig, SimHand
from qgait.errors import run_cli

REPO = Path(__file__).resolve().parents[1]
QUIET = SimConfig(slip_prob=0.0, switch_rot=0.0, switch_trans=0.0, drift_rot_abs=0.0, drift_rot_frac=0.0,
                  drift_trans=0.0)


def start_pose(z: float = 0.07) -> np.ndarray:
    T = np.eye(4)
    T[2, 3] = z
    return T


def act(mode: str, step: float) -> SimpleNamespace:
    return SimpleNamespace(mode=mode, step=step)


def rotvec_of(world: SimHand, action) -> tuple[np.ndarray, np.ndarray, float]:
    """Hand-frame rotation vector and centre displacement an action caused, and its duration."""
    before = world.T_hand_obj
    d = world.mode_action(action)
    after = world.T_hand_obj
    rv = Rotation.from_matrix(after[:3, :3] @ before[:3, :3].T).as_rotvec()
    return rv, after[:3, 3] - before[:3, 3], d


# ------------------------------------------------------------------------------------------ SimHand


@pytest.mark.parametrize("seed", range(5))
def test_rot_z_turns_about_hand_z_with_gain_in_range(seed):
    world = SimHand(start_pose(), np.random.default_rng(seed), QUIET)
    rv, dt, _ = rotvec_of(world, act("rot_z", 0.2))
    assert 0.8 * 0.2 - 1e-9 <= rv[2] <= 1.2 * 0.2 + 1e-9
    assert abs(rv[0]) < 1e-9 and abs(rv[1]) < 1e-9
    assert np.allclose(dt, 0.0, atol=1e-12)  # about the object's own centre


@pytest.mark.parametrize("seed", range(5))
def test_rot_x_rolls_about_hand_x_with_gain_in_range(seed):
    world = SimHand(start_pose(), np.random.default_rng(seed), QUIET)
    rv, _, _ = rotvec_of(world, act("rot_x", -0.25))
    assert -1.2 * 0.25 - 1e-9 <= rv[0] <= -0.8 * 0.25 + 1e-9
    assert abs(rv[1]) < 1e-9 and abs(rv[2]) < 1e-9


def test_gain_is_one_per_action_and_recorded():
    world = SimHand(start_pose(), np.random.default_rng(3), QUIET)
    rv, _, _ = rotvec_of(world, act("rot_z", 0.3))
    assert rv[2] == pytest.approx(world.log[-1].gain * 0.3, abs=1e-9)
    _, dt, _ = rotvec_of(world, act("trans_y", 0.004))
    assert dt[1] == pytest.approx(world.log[-1].gain * 0.004, abs=1e-12)
    assert 0.8 <= world.log[-1].gain <= 1.2


def test_translations_move_along_y_and_z():
    world = SimHand(start_pose(), np.random.default_rng(0), QUIET)
    _, dy, _ = rotvec_of(world, act("trans_y", 0.005))
    assert 0.8 * 0.005 <= dy[1] <= 1.2 * 0.005 and abs(dy[0]) < 1e-12 and abs(dy[2]) < 1e-12
    _, dz, _ = rotvec_of(world, act("trans_z", -0.004))
    assert -1.2 * 0.004 <= dz[2] <= -0.8 * 0.004 and abs(dz[1]) < 1e-12


def test_trans_x_is_refused_and_nothing_moves():
    world = SimHand(start_pose(), np.random.default_rng(0))
    T, t = world.T_hand_obj, world.t
    with pytest.raises(UnsupportedModeError, match="trans_x"):
        world.mode_action(act("trans_x", 0.01))
    assert world.t == t and np.array_equal(world.T_hand_obj, T) and world.log == []


def test_durations_are_the_gait_plans():
    world = SimHand(start_pose(), np.random.default_rng(0))
    for a in (act("rot_z", 0.3), act("rot_x", 0.4), act("trans_y", 0.003), act("trans_z", -0.003),
              act("rot_z", -1.2)):
        planned = plan_action(a, world.gait_state, world.params).duration_s
        t0 = world.t
        d = world.mode_action(a)
        assert d > 0 and d == pytest.approx(planned) and world.t == pytest.approx(t0 + d)


def test_rot_z_from_rest_takes_step_over_rotation_speed_and_interpolates():
    # pair holds, rotary at 0: one waypoint; 0.3 rad at rot_speed 0.6 rad/s = 0.5 s (the rotary servo itself
    # needs 0.3 / 1.92 rad of travel at 0.78 of its range per s = 0.2 s, less)
    world = SimHand(start_pose(), np.random.default_rng(1), QUIET)
    d = world.mode_action(act("rot_z", 0.3))
    assert d == pytest.approx(0.5)
    turned = world.log[-1].gain * 0.3
    half = Rotation.from_matrix(world.pose_at(0.25)[:3, :3]).as_rotvec()
    assert half == pytest.approx([0.0, 0.0, turned / 2], abs=1e-9)
    assert world.posture_at(0.25).rotary_rad == pytest.approx(0.15)
    assert [s[0] for s in world.samples[:3]] == pytest.approx([0.0, 1 / 60, 2 / 60])
    assert world.samples[-1][0] == pytest.approx(0.5)


def test_regrasp_at_the_rotary_limit_jumps_and_rewinds():
    world = SimHand(start_pose(), np.random.default_rng(2), SimConfig(slip_prob=0.0))
    world.mode_action(act("rot_z", math.radians(70.0)))  # past the +55 deg limit: one regrasp
    rec = world.log[-1]
    assert "rot_z_regrasp" in rec.switches and rec.jumps >= 1
    assert world.gait_state.rotary_rad == pytest.approx(math.radians(-55.0 + 15.0))


def test_pushing_finger_touches_and_rolls_with_the_object():
    world = SimHand(start_pose(), np.random.default_rng(0), QUIET)
    assert world.posture_at(0.0).reach[2] > 1.0  # finger 3 clear at the start
    world.mode_action(act("rot_x", 0.3))
    p = world.posture_at(world.t)
    assert p.reach[2] == 1.0 and p.push_rad[0] == pytest.approx(0.3)  # 0.3 rad of push so far


def test_same_seed_same_world_other_seed_other_world():
    actions = [act("rot_z", 0.2), act("rot_x", 0.3), act("trans_y", 0.002), act("rot_z", -0.4)]

    def run(seed):
        w = SimHand(start_pose(), np.random.default_rng(seed))
        for a in actions:
            w.mode_action(a)
        return w.T_hand_obj, w.t

    (Ta, ta), (Tb, tb), (Tc, _) = run(5), run(5), run(6)
    assert np.array_equal(Ta, Tb) and ta == tb
    assert not np.allclose(Ta, Tc)


def test_slips_happen_with_low_gain():
    world = SimHand(start_pose(), np.random.default_rng(0), SimConfig(slip_prob=1.0))
    rv, _, _ = rotvec_of(world, act("rot_z", 0.3))
    assert world.log[-1].slip and abs(rv[2]) <= 0.3 * 0.3 + 0.05


# ------------------------------------------------------------------------------------------- camera


def test_camera_sees_the_object_where_the_world_puts_it():
    from synth_data.objects.mesh import load_model
    from tracking.cameras.sim import SimCamera

    world = SimHand(start_pose(), np.random.default_rng(0))
    world.mode_action(act("rot_z", 0.2))
    cam = SimCamera(world, load_model("cube"), seed=0)
    k = int(world.t * 60)
    f = cam.render(k)
    assert f.rgb.shape == (480, 640, 3) and f.depth.shape == (480, 640)
    assert f.t == pytest.approx(k / 60) and f.visib_fract > 0.5
    assert np.allclose(f.T_cam_obj, cam.T_cam_hand @ world.pose_at(k / 60))
    c = f.T_cam_obj[:3, 3]
    u, v = np.round(cam.intrinsics.project(c[None])[0]).astype(int)
    patch = f.depth[v - 2:v + 3, u - 2:u + 3]
    near = patch[patch > 0]
    assert near.size and c[2] - 0.045 < np.median(near) < c[2]  # the cube's near surface, before its centre
    with pytest.raises(ValueError, match="after the world's time"):
        cam.render(k + 10)


# ------------------------------------------------------------------------------------------- runner


def test_pose_source_reports_no_pose_while_lost():
    src = TrackedPoseSource()
    assert src.latest() is None
    src.set(0.5, np.eye(4), "tracking")
    t, T = src.latest()
    assert t == 0.5 and np.array_equal(T, np.eye(4))
    src.set(0.6, np.eye(4), "lost")
    assert src.latest() is None
    src.set(0.7, np.eye(4), "recovered")
    assert src.latest()[0] == 0.7


def goal_60deg() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.radians(60.0) * np.array([1.0, 0.0, 1.0]) / math.sqrt(2)).as_matrix()
    T[:3, 3] = [0.0, 0.004, 0.066]
    return T


def run_gt(seed: int):
    world = SimHand(start_pose(), np.random.default_rng(seed))
    loop = ClosedLoop(world, RunnerConfig(tracker="gt", seed=seed))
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
    assert res.control.n_actions == len(res.sim_actions) >= 4
    assert {a.mode for a in res.sim_actions} >= {"rot_x", "rot_z"}


@pytest.mark.timeout(60)
def test_gt_runner_frames_are_on_the_camera_grid_and_cover_each_action_end():
    res, _ = run_gt(0)
    idx = [f.index for f in res.frames]
    assert idx == sorted(set(idx)) and idx[0] == 0
    assert all(f.t == pytest.approx(f.index / 60) for f in res.frames)
    for i, a in enumerate(res.sim_actions):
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


def test_model_tracker_needs_camera_and_tracker():
    with pytest.raises(ValueError, match="needs a camera"):
        ClosedLoop(SimHand(start_pose(), np.random.default_rng(0)), RunnerConfig(tracker="model"))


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
    (["--tracker", "gt", "--max-actions", "0"], "max_actions"),
    (["--tracker", "gt", "--object", "no_such_mesh.obj"], "no_such_mesh.obj"),
    (["--tracker", "gt", "--set", "sim.no_such_key=1"], "no_such_key"),
    (["--tracker", "gt", "--set", "nosection.key=1"], "nosection"),
    (["--tracker", "gt", "--config", "missing.toml"], "missing.toml"),
    (["--tracker", "gt", "--goal-rpy-deg", "nan", "0", "0"], "goal_rpy_deg"),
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


def test_translation_past_the_gait_range_does_nothing():
    world = SimHand(start_pose(), np.random.default_rng(0), QUIET)
    world.mode_action(act("trans_y", 0.02))  # clipped to trans_y_max_m = 12 mm by the gait library
    assert world.log[-1].achieved == pytest.approx(0.012)
    T, t = world.T_hand_obj, world.t
    assert world.mode_action(act("trans_y", 0.003)) == 0.0
    assert world.t == t and np.array_equal(world.T_hand_obj, T) and world.log[-1].achieved == 0.0


class FakeCamera:
    """Stands in for SimCamera: no pixels, counts the frames asked for."""

    def __init__(self, world):
        from synth_data.sensor.intrinsics import D415_640x480

        self.world, self.intrinsics, self.rendered = world, D415_640x480, []
        self.T_cam_hand = np.eye(4)
        self.T_cam_hand[2, 3] = 0.45

    def render(self, k):
        self.rendered.append(k)
        z = np.zeros((2, 2), np.float32)
        return SimpleNamespace(rgb=np.zeros((2, 2, 3), np.uint8), depth=z)


class FakeTracker:
    """Returns the camera-frame true pose until frame ``lose_at``, then 'lost'."""

    def __init__(self, world, T_cam_hand, lose_at=10**9):
        self.world, self.T_cam_hand, self.lose_at = world, T_cam_hand, lose_at

    def init(self, frame, T_cam_obj=None):
        return self.update(frame)

    def update(self, frame):
        state = "lost" if frame.index >= self.lose_at else "tracking"
        T = self.T_cam_hand @ self.world.pose_at(frame.t)
        return SimpleNamespace(T_cam_obj=T, state=state, score=1.0, flags=())


def fake_loop(seed=0, lose_at=10**9, policy="adaptive"):
    world = SimHand(start_pose(), np.random.default_rng(seed))
    cam = FakeCamera(world)
    loop = ClosedLoop(world, RunnerConfig(tracker="model", frame_policy=policy), camera=cam,
                      tracker=FakeTracker(world, cam.T_cam_hand, lose_at))
    return loop, cam


@pytest.mark.timeout(60)
def test_adaptive_frames_keep_motion_between_tracked_frames_small():
    loop, cam = fake_loop()
    res = loop.run(goal_60deg(), ObjectControlConfig(T_center=(0.0, 0.0, 0.07), max_actions=150))
    assert res.control.status == "reached" and cam.rendered == [f.index for f in res.frames]
    cfg = loop.cfg
    step_R = 0.6 / 60 * 1.2 + 1e-6  # the most one 60 Hz frame can add: rot speed x gain (+ small drift)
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
