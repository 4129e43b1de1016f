"""tracking.runtime.tracker: training and tracking crops agree, tracking a rendered sequence (models/cube), bad input.

Most tests use a throwaway model folder written here in a second: the real card format (tracking.train's
model_card) with an untrained network whose output layers are zero, so the network step moves nothing and
the tracker is ICP + Kalman on top of it. The accuracy test needs the trained models/cube and is skipped
without it.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from qgait.errors import InputError
from synth_data.objects.mesh import load_model
from synth_data.renderer.raycast import crop_window, render, render_crop
from synth_data.scene import clutter
from synth_data.sensor.d415 import noisy_depth, noisy_rgb
from synth_data.sensor.intrinsics import Intrinsics
from tracking.runtime.frame import Frame, crop_frame
from tracking.runtime.icp import ICPConfig
from tracking.runtime.kalman import INIT_SOURCES, KalmanConfig
from tracking.runtime.model_card import CARD_NAME, WEIGHTS_NAME
from tracking.runtime.tracker import PoseEstimate, Tracker, TrackerConfig

CAM = Intrinsics(fx=615.0, fy=615.0, cx=319.5, cy=239.5, width=640, height=480)
"""The tests' own D415-like camera (not the camera file's): the window sizes below are worked out for it."""
ROOT = Path(__file__).resolve().parents[1]
TRAINED = ROOT / "models" / "cube"
DT = 1 / 60


@pytest.fixture(scope="module")
def cube():
    return load_model("cube")


@pytest.fixture(scope="module")
def wall():
    return clutter.textured_plane(clutter.random_texture(np.random.default_rng(3)), side_m=1.2)


def wall_pose(z: float = 0.6) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("x", 180, degrees=True).as_matrix()
    T[:3, 3] = [0.0, 0.0, z]
    return T


AXIS = np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2])
R0 = Rotation.from_euler("xyz", [25, -35, 15], degrees=True)


def true_pose(k: int, deg_per_frame: float = 1.0) -> np.ndarray:
    """The cube at 0.45 m turning about a fixed camera-frame axis through its centre."""
    T = np.eye(4)
    T[:3, :3] = (Rotation.from_rotvec(AXIS * np.radians(deg_per_frame * k)) * R0).as_matrix()
    T[:3, 3] = [0.01, -0.005, 0.45]
    return T


def make_frame(cube, wall, T: np.ndarray, k: int, rng: np.random.Generator | None = None) -> Frame:
    """Frame k (t = k / 60 s) of the cube at T before the wall, clean or through the D415 model."""
    ren = render([cube, wall], [T, wall_pose()], CAM)
    rgb, depth = ren.rgb, ren.depth
    if rng is not None:
        rgb, depth = noisy_rgb(rgb, rng), noisy_depth(depth, ren.normals, CAM, rng)
    return Frame(k, k * DT, rgb, depth, CAM)


def errors(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(translation mm, rotation deg)."""
    dr = Rotation.from_matrix(T_a[:3, :3] @ T_b[:3, :3].T).magnitude()
    return float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]) * 1000), float(np.degrees(dr))


@pytest.fixture(scope="module")
def frames(cube, wall) -> list[Frame]:
    return [make_frame(cube, wall, true_pose(k), k) for k in range(4)]


@pytest.fixture()
def tracker(model_dir, frames) -> Tracker:
    t = Tracker(model_dir, CAM)
    t.init(frames[0], true_pose(0))
    return t


def with_depth(frame: Frame, depth: np.ndarray, index: int | None = None, t: float | None = None) -> Frame:
    return Frame(frame.index if index is None else index, frame.t if t is None else t, frame.rgb, depth,
                 frame.intrinsics)


# ------------------------------------------------------------------------------------------- crops

def test_crop_frame_matches_render_crop(cube, wall):
    """The tracker's crops of a full frame look like the renderer's crops that training used."""
    T = true_pose(0)
    full = render([cube, wall], [T, wall_pose()], CAM)
    window = crop_window(T, cube.bounding_sphere[0], cube.diameter, CAM)
    assert 129 < window[2] < 131  # 1.1 x 86.6 mm x 615 px / 0.45 m = 130.2 px, resampled to 64
    rgb, depth = crop_frame(Frame(0, 0.0, full.rgb, full.depth, CAM), window, 64)
    direct = render_crop([cube, wall], [T, wall_pose()], CAM, window, 64)
    assert rgb.shape == (64, 64, 3) and rgb.dtype == np.uint8 and depth.shape == (64, 64)
    diff = np.abs(rgb.astype(float) - direct.rgb.astype(float))
    assert diff.mean() < 4.0, diff.mean()  # 3.3 here; a half-pixel misalignment gives 4.7
    both = (depth > 0) & (direct.depth > 0)
    assert both.mean() > 0.95
    dz = np.abs(depth - direct.depth)[both]
    assert np.median(dz) < 0.0005 and np.percentile(dz, 95) < 0.002


def test_crop_frame_is_aligned_to_the_crop_intrinsics(cube):
    """The object's silhouette lands on the same crop pixels (a half-pixel shift would move it 0.4 px)."""
    T = true_pose(0)
    full = render(cube, T, CAM)
    window = crop_window(T, cube.bounding_sphere[0], cube.diameter, CAM)
    _, depth = crop_frame(Frame(0, 0.0, full.rgb, full.depth, CAM), window, 64)
    direct = render_crop(cube, T, CAM, window, 64)

    def centroid(mask: np.ndarray) -> np.ndarray:
        v, u = np.nonzero(mask)
        return np.array([u.mean(), v.mean()])

    np.testing.assert_allclose(centroid(depth > 0), centroid(direct.depth > 0), atol=0.1)
    assert abs((depth > 0).sum() - (direct.depth > 0).sum()) < 0.03 * (direct.depth > 0).sum()


def test_crop_frame_outside_the_image_is_empty(cube):
    full = render(cube, true_pose(0), CAM)
    rgb, depth = crop_frame(Frame(0, 0.0, full.rgb, full.depth, CAM), (700.0, 500.0, 80.0), 64)
    assert not rgb.any() and not depth.any()


# ------------------------------------------------------------------------------------------- init

def test_init_at_a_pose(model_dir, frames):
    tracker = Tracker(model_dir, CAM)
    est = tracker.init(frames[0], true_pose(0))
    assert isinstance(est, PoseEstimate)
    assert est.state == "tracking" and est.frame_index == 0 and est.t == 0.0
    np.testing.assert_allclose(est.T_cam_obj, true_pose(0))
    assert est.covariance.shape == (6, 6) and np.all(np.diag(est.covariance) > 0)


@pytest.mark.timeout(120)
def test_init_without_a_pose_finds_the_cube_and_its_faces(model_dir, frames):
    tracker = Tracker(model_dir, CAM)
    est = tracker.init(frames[0])
    assert est.state == "tracking" and est.score > 0.8
    dt_mm, dr_deg = errors(est.T_cam_obj, true_pose(0))
    assert dt_mm < 5.0 and dr_deg < 5.0, (dt_mm, dr_deg)
    pos_std, rot_std = KalmanConfig().initial_std("registration")  # the filter starts as wide as a registration is
    np.testing.assert_allclose(np.diag(est.covariance), [pos_std**2] * 3 + [rot_std**2] * 3)
    assert est.flags == ("init:registration",)


def test_intrinsics_come_from_the_first_frame(model_dir, frames):
    tracker = Tracker(model_dir)
    tracker.init(frames[0], true_pose(0))
    assert tracker.intrinsics == CAM
    est = tracker.update(frames[1])
    assert np.all(np.isfinite(est.T_cam_obj))


def test_update_before_init_raises(model_dir, frames):
    with pytest.raises(RuntimeError, match="before init"):
        Tracker(model_dir, CAM).update(frames[0])


# ------------------------------------------------------------------------------------------- tracking

@pytest.mark.timeout(120)
@pytest.mark.parametrize("use_kalman, limit", [(False, 1.0), (True, 3.0)])
def test_icp_follows_a_slow_turn(model_dir, cube, wall, use_kalman, limit):
    """With the network answering 'no motion', ICP keeps a clean 1 deg/frame turn within 1 mm / 1 deg; behind
    the Kalman filter, which takes a few frames to learn the turn's velocity, within 3 mm / 3 deg."""
    tracker = Tracker(model_dir, CAM, TrackerConfig(use_kalman=use_kalman))
    tracker.init(make_frame(cube, wall, true_pose(0), 0), true_pose(0))
    for k in range(1, 9):
        est = tracker.update(make_frame(cube, wall, true_pose(k), k))
        assert est.state == "tracking" and est.score > 0.8
        dt_mm, dr_deg = errors(est.T_cam_obj, true_pose(k))
        assert dt_mm < limit and dr_deg < limit, (k, dt_mm, dr_deg)
        assert {"render", "network", "icp", "filter", "total"} <= set(est.timings)


@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.skipif(not (TRAINED / WEIGHTS_NAME).is_file(),
                    reason="models/cube/weights.pt absent: train it with python -m tracking.train --mesh cube "
                           "--out models/cube")
def test_trained_cube_tracks_a_noisy_turn():
    """models/cube on 40 D415 frames of the cube turning 1 deg/frame at 0.45 m: 95 % of frames within 3 mm / 3 deg,
    none beyond 5 mm / 5 deg.

    Not the worst frame against 3 / 3: open3d's ICP sums in parallel, so identical runs differ in the last bits,
    and the tracker's thresholded choices now and then turn that into a different path (worst frame 1.97 mm in
    five runs of six, 3.13 mm in one; 95th percentile 1.6-1.9 mm, means 0.5 mm / 0.6 deg)."""
    cube, wall = load_model("cube"), clutter.textured_plane(clutter.random_texture(np.random.default_rng(3)), 1.2)
    rng = np.random.default_rng(11)
    tracker = Tracker(TRAINED, CAM)
    tracker.init(make_frame(cube, wall, true_pose(0), 0, rng), true_pose(0))
    errs = []
    for k in range(1, 40):
        est = tracker.update(make_frame(cube, wall, true_pose(k), k, rng))
        assert est.state == "tracking", (k, est.state, est.score)
        errs.append(errors(est.T_cam_obj, true_pose(k)))
    errs = np.array(errs)
    assert np.all(np.percentile(errs, 95, axis=0) < 3.0), np.percentile(errs, 95, axis=0)
    assert np.all(errs.max(axis=0) < 5.0) and np.all(errs.mean(axis=0) < 1.5), (errs.max(axis=0), errs.mean(axis=0))


def moving_pose(k: int, deg_per_frame: float, m_per_frame: tuple[float, float, float]) -> np.ndarray:
    """true_pose turning faster, and drifting in the camera frame."""
    T = true_pose(k, deg_per_frame)
    T[:3, 3] += np.asarray(m_per_frame) * k
    return T


@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.skipif(not (TRAINED / WEIGHTS_NAME).is_file(), reason="models/cube/weights.pt absent")
@pytest.mark.parametrize("name, cfg, deg, drift, limits", [
    # no Kalman prediction to lean on: 2 deg and 1 mm per frame (the zero-motion model drifts to 34 deg);
    # ICP on one thread, so that every run takes the same path (with open3d's parallel sums 2 of 15 runs
    # passed a worst frame of 5.3 and 8.6 deg)
    ("network + ICP", TrackerConfig(use_kalman=False, icp=ICPConfig(single_thread=True)), 2.0, (0.001, 0.0, 0.0),
     (5.0, 4.0)),
    # projective ICP (one serial kernel: every run takes the same path)
    ("network + projective ICP", TrackerConfig(use_kalman=False, projective_icp=True), 2.0, (0.001, 0.0, 0.0),
     (5.0, 4.0)),
    # the network alone, the ablation's first row (the zero-motion model ends 39 deg behind)
    ("network only", TrackerConfig(use_kalman=False, use_icp=False), 1.0, (0.0, 0.0, 0.0), (4.0, 4.0)),
])
def test_trained_network_carries_the_motion(name, cfg, deg, drift, limits):
    cube, wall = load_model("cube"), clutter.textured_plane(clutter.random_texture(np.random.default_rng(3)), 1.2)
    rng = np.random.default_rng(11)
    tracker = Tracker(TRAINED, CAM, cfg)
    tracker.init(make_frame(cube, wall, moving_pose(0, deg, drift), 0, rng), moving_pose(0, deg, drift))
    worst = np.zeros(2)
    for k in range(1, 40):
        est = tracker.update(make_frame(cube, wall, moving_pose(k, deg, drift), k, rng))
        worst = np.maximum(worst, errors(est.T_cam_obj, moving_pose(k, deg, drift)))
    assert worst[0] < limits[0] and worst[1] < limits[1], (name, worst)


# ------------------------------------------------------------------------------------------- bad input

def test_nan_depth_is_flagged_and_tracked_through(tracker, frames):
    depth = frames[1].depth.copy()
    depth[100:200, 200:400] = np.nan
    depth[0, 0] = -1.0
    est = tracker.update(with_depth(frames[1], depth))
    assert "nan_depth" in est.flags and "no_depth" not in est.flags
    assert np.all(np.isfinite(est.T_cam_obj)) and est.state == "tracking"
    assert errors(est.T_cam_obj, true_pose(1))[0] < 2.0


def test_all_nan_depth_is_nan_and_no_depth(tracker, frames):
    est = tracker.update(with_depth(frames[1], np.full_like(frames[1].depth, np.nan)))
    assert {"nan_depth", "no_depth"} <= set(est.flags)
    assert np.all(np.isfinite(est.T_cam_obj))


def test_zero_depth_coasts_on_the_prediction_then_is_lost(tracker, frames):
    tracker.update(frames[1])
    expected = copy.deepcopy(tracker.kf).predict(frames[2].t - frames[1].t)
    est = tracker.update(with_depth(frames[2], np.zeros_like(frames[2].depth)))
    assert "no_depth" in est.flags and est.score == 0.0 and est.state == "tracking"
    np.testing.assert_allclose(est.T_cam_obj, expected)
    states = [tracker.update(with_depth(frames[2], np.zeros_like(frames[2].depth), index=k, t=k * DT)).state
              for k in (3, 4, 5)]
    assert states == ["tracking", "lost", "lost"]  # lost after 3 frames in a row with nothing to measure


def test_repeated_frame_gives_the_same_estimate(tracker, frames):
    first = tracker.update(frames[1])
    again = tracker.update(frames[1])
    assert "repeated" in again.flags
    np.testing.assert_array_equal(again.T_cam_obj, first.T_cam_obj)
    assert again.frame_index == first.frame_index and again.t == first.t and again.state == first.state
    after = tracker.update(frames[2])
    assert "repeated" not in after.flags and after.frame_index == 2


def test_time_going_backwards_is_flagged(tracker, frames):
    tracker.update(frames[1])
    est = tracker.update(with_depth(frames[2], frames[2].depth, t=frames[1].t - 0.5))
    assert "time_backwards" in est.flags
    assert np.all(np.isfinite(est.T_cam_obj)) and errors(est.T_cam_obj, true_pose(2))[0] < 2.0


def test_index_gap_is_flagged_as_dropped_frames(tracker, frames):
    est = tracker.update(with_depth(frames[3], frames[3].depth, index=4, t=4 * DT))
    assert "dropped:3" in est.flags
    assert est.frame_index == 4


def test_a_card_for_another_mesh_is_refused(model_dir, tmp_path):
    other = tmp_path / "box.obj"
    import trimesh

    trimesh.creation.box(extents=(0.05, 0.05, 0.05)).export(other)
    with pytest.raises(InputError) as info:
        Tracker(model_dir, CAM, mesh=str(other))
    message = str(info.value)
    assert str(other) in message and str(model_dir / CARD_NAME) in message and "sha256" in message


def test_a_card_with_a_changed_hash_is_refused(model_dir, tmp_path):
    folder = tmp_path / "tampered"
    folder.mkdir()
    (folder / WEIGHTS_NAME).write_bytes((model_dir / WEIGHTS_NAME).read_bytes())
    card = json.loads((model_dir / CARD_NAME).read_text())
    card["mesh"]["sha256"] = "0" * 64
    (folder / CARD_NAME).write_text(json.dumps(card))
    with pytest.raises(InputError, match="does not match the model card"):
        Tracker(folder, CAM)


def test_a_folder_without_a_model_is_refused(tmp_path):
    with pytest.raises(InputError, match="card.json"):
        Tracker(tmp_path, CAM)


@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.parametrize("projective", [True, False], ids=["projective ICP", "open3d ICP"])
def test_a_jump_is_lost_then_recovered(model_dir, cube, wall, frames, projective):
    """The cube jumps 4 cm between frames: lost after ``lost_after`` bad frames, then found again by registration.

    open3d's ICP (pairs near the stale rendering) cannot reach it: the stale pose scores 0.12, a bad frame each.
    Projective ICP's wide first pairing bound slides the measurement part of the way (depth agreement 0.5), and
    the filter's gate rejects it twice, then re-seeds at it (turned 90 deg): each counts as a bad frame (its depth
    agreement is well below the track's), or the track would go on from there."""
    cfg = TrackerConfig(projective_icp=projective)
    tracker = Tracker(model_dir, CAM, cfg)
    tracker.init(frames[0], true_pose(0))
    for f in frames[1:]:  # a few good frames first: the jump is judged against the track's depth agreement
        assert tracker.update(f).state == "tracking"
    moved = true_pose(len(frames) - 1)
    moved[0, 3] += 0.04
    states = []
    for k in range(len(frames), len(frames) + 8):
        est = tracker.update(make_frame(cube, wall, moved, k))
        states.append(est.state)
        if est.state == "recovered":
            break
    n = cfg.lost_after
    assert states[:n] == ["tracking"] * (n - 1) + ["lost"] and states[-1] == "recovered", states
    # the registration's pose (here 0.04 mm / 0.06 deg off; it may stop at depth agreement 0.95 short of
    # exact) ...
    assert errors(est.T_cam_obj, moved)[0] < 15.0 and errors(est.T_cam_obj, moved)[1] < 5.0
    # ... and tracking refines it within a few frames (the re-seeded filter blends in the ICP measurements)
    for j in range(k + 1, k + 5):
        nxt = tracker.update(make_frame(cube, wall, moved, j))
        assert nxt.state == "tracking"
    assert errors(nxt.T_cam_obj, moved)[0] < 1.0 and errors(nxt.T_cam_obj, moved)[1] < 1.0


def test_a_jump_the_depth_confirms_is_followed_not_lost(model_dir, cube, wall, frames):
    """A regrasp's jump (the cube turned 15 deg at once): the filter's gate rejects the measurement, which the
    depth confirms as well as the track's good frames: not a bad frame, never lost, on the turned cube."""
    tracker = Tracker(model_dir, CAM, TrackerConfig())
    tracker.init(frames[0], true_pose(0))
    for f in frames[1:]:
        tracker.update(f)
    moved = true_pose(len(frames) - 1)
    moved[:3, :3] = Rotation.from_euler("x", 15.0, degrees=True).as_matrix() @ moved[:3, :3]
    flags = set()
    for k in range(len(frames), len(frames) + 8):
        est = tracker.update(make_frame(cube, wall, moved, k))
        assert est.state == "tracking" and tracker.bad_frames == 0, (k, est.flags)
        flags |= set(est.flags)
    assert "gated" in flags  # the gate did reject the jump
    t_mm, r_deg = errors(est.T_cam_obj, moved)
    assert t_mm < 1.0 and r_deg < 3.0, (t_mm, r_deg)


def test_card_mesh_lookup_in_a_folder_under_the_root(tmp_path, monkeypatch):
    from tracking.runtime.model_card import resolve_mesh_source

    monkeypatch.chdir(tmp_path)  # not found relative to the working directory

    assert resolve_mesh_source("meshes/duck.ply", Path("/cube")) == "meshes/duck.ply"  # not found: as given
    assert resolve_mesh_source("builtin:cube", Path("/cube")) == "cube"
    assert resolve_mesh_source("tracking/run.py", ROOT / "models" / "cube") == str(ROOT / "tracking" / "run.py")


@pytest.mark.skipif(not (ROOT / "models" / "bunny" / WEIGHTS_NAME).is_file(), reason="models/bunny absent")
def test_the_filter_state_is_the_centre_so_a_turn_about_it_keeps_its_position():
    """The bunny's origin is ~11 cm from its centre: turned 30 deg about the centre, the origin moves by
    centimetres, the filter's state position (the centre) not at all; and the conversion goes back exactly."""
    tracker = Tracker(ROOT / "models" / "bunny", CAM)
    assert np.linalg.norm(tracker.centre) > 0.05
    T = np.eye(4)
    T[:3, 3] = [0.01, -0.02, 0.5]
    turned = T.copy()
    R = Rotation.from_rotvec([np.radians(30.0), 0.0, 0.0]).as_matrix()
    c_cam = T[:3, :3] @ tracker.centre + T[:3, 3]
    turned[:3, :3] = R @ T[:3, :3]
    turned[:3, 3] = c_cam - turned[:3, :3] @ tracker.centre
    assert np.linalg.norm(turned[:3, 3] - T[:3, 3]) > 0.03
    np.testing.assert_allclose(tracker._to_centre(turned)[:3, 3], tracker._to_centre(T)[:3, 3], atol=1e-12)
    np.testing.assert_allclose(tracker._from_centre(tracker._to_centre(turned)), turned, atol=1e-12)


# ------------------------------------------------------------------------------ the first pose's source

@pytest.mark.parametrize("source", INIT_SOURCES)
def test_the_filter_starts_with_the_uncertainty_of_the_init_source(model_dir, frames, source):
    tracker = Tracker(model_dir, CAM)
    est = tracker.init(frames[0], true_pose(0), source=source)
    pos_std, rot_std = tracker.cfg.kalman.initial_std(source)
    np.testing.assert_allclose(np.diag(est.covariance), [pos_std**2] * 3 + [rot_std**2] * 3)
    assert est.flags == (f"init:{source}",) and tracker.init_source == source
    with pytest.raises(ValueError, match="'nowhere'"):
        tracker.init(frames[0], true_pose(0), source="nowhere")


def off_pose(T: np.ndarray, shift_m: np.ndarray, turn_deg: float, axis: np.ndarray) -> np.ndarray:
    """T shifted by shift_m and turned by turn_deg about a camera-frame axis through the cube's centre."""
    out = T.copy()
    out[:3, :3] = Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.radians(turn_deg)).as_matrix() @ T[:3, :3]
    out[:3, 3] = T[:3, 3] + shift_m
    return out


@pytest.mark.timeout(300)
@pytest.mark.skipif(not (TRAINED / CARD_NAME).is_file(), reason="needs the trained models/cube")
@pytest.mark.parametrize("shift_mm, turn_deg", [((15.0, -10.0, 10.0), 15.0), ((-20.0, 20.0, 15.0), 20.0)])
def test_an_imprecise_first_pose_is_corrected_at_once_unless_it_claims_to_be_ground_truth(cube, wall, shift_mm,
                                                                                           turn_deg):
    """A first pose 2-3 cm and 15-20 deg off: from a pose file (or a registration) the first frame's correction
    passes the gate and the track is on the cube at once; said to be ground truth, the tight initial covariance
    stays and gates the same correction away (the issue's repeated initial error)."""
    frames = [make_frame(cube, wall, true_pose(k), k) for k in range(2)]
    start = off_pose(true_pose(0), np.array(shift_mm) * 1e-3, turn_deg, np.array([0.2, -1.0, 0.4]))
    first = {}
    for source in ("pose_file", "registration", "ground_truth"):
        tracker = Tracker(TRAINED, CAM)
        tracker.init(frames[0], start, source=source)
        first[source] = tracker.update(frames[1])
    start_mm, start_deg = errors(start, true_pose(1))
    for source in ("pose_file", "registration"):
        dt_mm, dr_deg = errors(first[source].T_cam_obj, true_pose(1))
        assert "gated" not in first[source].flags, source
        # the network's step (at most 2 cm, 15 deg) and ICP move it toward the truth at once
        assert dt_mm < 0.5 * start_mm and dr_deg < start_deg, (source, dt_mm, dr_deg, start_mm, start_deg)
    dt_mm, dr_deg = errors(first["ground_truth"].T_cam_obj, true_pose(1))
    assert "gated" in first["ground_truth"].flags and dt_mm > 0.8 * start_mm, (dt_mm, start_mm)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_track_turning_faster_than_an_object_in_a_hand_is_lost_then_found(model_dir, cube, wall, frames):
    """The cube spins at twice ``max_turn_rate`` (a rate no gait turns an object at, the signature of a track
    run away): flagged too_fast and lost, then, the cube at rest again, re-initialized on the face it shows
    (the alternative within 45 deg of the last trusted rotation)."""
    cfg = TrackerConfig()
    tracker = Tracker(model_dir, CAM, cfg)
    tracker.init(frames[0], true_pose(0))
    for f in frames[1:]:
        assert tracker.update(f).state == "tracking"
    deg_per_frame = np.degrees(2.0 * cfg.max_turn_rate) * DT
    k0 = len(frames) - 1
    states, flags = [], set()
    for k in range(len(frames), len(frames) + cfg.motion_window + cfg.lost_after + 2):
        est = tracker.update(make_frame(cube, wall, true_pose(k0 + (k - k0) * deg_per_frame), k))
        states.append(est.state)
        flags |= set(est.flags)
        if est.state == "lost":
            break
    assert states[-1] == "lost" and "too_fast" in flags, (states, flags)
    at_rest = true_pose(k0 + (k - k0) * deg_per_frame)
    for j in range(k + 1, k + 4):
        est = tracker.update(make_frame(cube, wall, at_rest, j))
        if est.state == "recovered":
            break
    assert est.state == "recovered"
    t_mm, r_deg = errors(est.T_cam_obj, at_rest)
    assert t_mm < 15.0 and r_deg < 5.0, (t_mm, r_deg)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_track_on_the_wrong_face_is_turned_onto_the_right_one(model_dir, cube, wall):
    """Started on the cube turned 90 deg about an axis (the same depth image, other colours: ICP and the depth
    agreement are content with it), the face check turns the track onto the face the camera sees within one
    round of the 23 alternatives; a track on the right face is never turned."""
    cfg = TrackerConfig()
    truth = true_pose(0)
    frames_needed = cfg.face_check_every * 24 + cfg.face_check_confirm + 2
    still = [make_frame(cube, wall, truth, k) for k in range(2)]  # the cube at rest: two frames, replayed
    for start, should_turn in [(truth, False), (None, True)]:
        tracker = Tracker(model_dir, CAM, cfg)
        if start is None:
            S = Rotation.from_euler("x", 90, degrees=True).as_matrix()
            start = truth.copy()
            start[:3, :3] = truth[:3, :3] @ S  # the cube's centre is its origin
        tracker.init(still[0], start)
        turned_at = None
        for k in range(1, frames_needed):
            f = still[k % 2]
            est = tracker.update(Frame(k, k * DT, f.rgb, f.depth, CAM))
            if "face_turned" in est.flags:
                turned_at = k if turned_at is None else turned_at
        assert (turned_at is not None) == should_turn, (turned_at, should_turn)
        t_mm, r_deg = errors(est.T_cam_obj, truth)
        assert est.state == "tracking" and t_mm < 1.0 and r_deg < 2.0, (t_mm, r_deg)


@pytest.mark.timeout(300)
def test_a_track_lost_in_place_is_taken_up_from_its_last_trusted_pose_without_registration(model_dir, cube, wall):
    """A cube held still, hidden for a few frames (no depth) after a long track: the re-initialization tracks on
    from the last trusted pose (flag reinit:local) instead of searching by registration; a short track (fewer
    than reinit_prior_frames good frames) searches by registration; a track taken up locally and lost again a
    few frames later is taken up locally again."""
    cfg = TrackerConfig()
    truth = true_pose(0)
    still = [make_frame(cube, wall, truth, k) for k in range(2)]
    for good, how in [(cfg.reinit_prior_frames + 2, "local"), (3, "registration")]:
        tracker = Tracker(model_dir, CAM, cfg)
        tracker.init(still[0], truth)
        k = 0
        for k in range(1, good + 1):
            f = still[k % 2]
            assert tracker.update(Frame(k, k * DT, f.rgb, f.depth, CAM)).state == "tracking"
        first_hidden = k + 1
        for j in range(first_hidden, first_hidden + cfg.lost_after):  # hidden: coasting, then lost
            est = tracker.update(Frame(j, j * DT, np.zeros_like(still[0].rgb), np.zeros_like(still[0].depth), CAM))
        assert est.state == "lost"
        est = tracker.update(Frame(j + 1, (j + 1) * DT, still[0].rgb, still[0].depth, CAM))
        assert est.state == "recovered" and f"reinit:{how}" in est.flags, (est.state, est.flags)
        assert ("registration" in est.timings) == (how == "registration")
        t_mm, r_deg = errors(est.T_cam_obj, truth)
        assert t_mm < 2.0 and r_deg < 2.0, (t_mm, r_deg)
        if how == "local":  # lost again a few frames later: the same track, taken up locally again
            k = j + 1
            for k in range(j + 2, j + 5):
                f = still[k % 2]
                assert tracker.update(Frame(k, k * DT, f.rgb, f.depth, CAM)).state == "tracking"
            for j in range(k + 1, k + 1 + cfg.lost_after):
                est = tracker.update(Frame(j, j * DT, np.zeros_like(still[0].rgb), np.zeros_like(still[0].depth),
                                           CAM))
            assert est.state == "lost"
            est = tracker.update(Frame(j + 1, (j + 1) * DT, still[0].rgb, still[0].depth, CAM))
            assert est.state == "recovered" and "reinit:local" in est.flags, (est.state, est.flags)
            assert "registration" not in est.timings
            # lost again at once, a third time: local again only while the re-takes in a row are under the limit
            start = j + 2
            for i in range(start, start + cfg.lost_after):
                est = tracker.update(Frame(i, i * DT, np.zeros_like(still[0].rgb), np.zeros_like(still[0].depth),
                                           CAM))
            i = start + cfg.lost_after
            est = tracker.update(Frame(i, i * DT, still[0].rgb, still[0].depth, CAM))
            local = cfg.reinit_local_retakes > 2  # two local re-takes so far
            assert ("reinit:local" in est.flags) == local and ("registration" in est.timings) != local, est.flags


def test_a_pose_where_the_object_cannot_be_is_a_bad_frame_and_no_reinitialization(model_dir, cube, wall):
    """With a plausibility check (control.run: the hand's reach), a track outside it is flagged ``implausible``
    and lost within ``lost_after`` frames, and a re-initialization that comes back outside it is not taken; a
    check the track meets changes nothing."""
    cfg = TrackerConfig()
    truth = true_pose(0)
    still = [make_frame(cube, wall, truth, k) for k in range(2)]
    depth_of_truth = float(truth[2, 3])
    for limit, inside in ((depth_of_truth + 0.05, True), (depth_of_truth - 0.05, False)):
        tracker = Tracker(model_dir, CAM, cfg, plausible=lambda T, lim=limit: float(T[2, 3]) < lim)
        tracker.init(still[0], truth)
        states, flags = [], []
        for k in range(1, cfg.lost_after + 4):
            f = still[k % 2]
            est = tracker.update(Frame(k, k * DT, f.rgb, f.depth, CAM))
            states.append(est.state)
            flags.append(est.flags)
        if inside:
            assert set(states) == {"tracking"} and not any("implausible" in fl for fl in flags)
        else:
            assert "implausible" in flags[0]
            assert states.index("lost") <= cfg.lost_after  # declared lost within lost_after frames
            assert "recovered" not in states  # every re-initialization came back where the object cannot be
            assert any("reinit_implausible" in fl for fl in flags)
