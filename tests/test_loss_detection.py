"""tracking.runtime.confidence and the tracker's use of it: synthetic failures are flagged, wrong tracks are lost.

The rate test draws hand-scene frames from seeds none of the calibration's splits used (tracking.calibrate_loss)
and checks that the detector installed in models/cube flags wrong poses and passes correct ones at rates
consistent with what its calibration file records for its own test split (one-sided binomial tests at 0.1 %).
The tracking tests force a track onto a wrong pose (4 cm off; on a neighbouring box's face) and check it is
declared lost within 5 frames and found again by re-initialization, and that a correct track is never lost.
They need the trained models/cube with its loss_detector.json, and are skipped without them.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation
from scipy.stats import binom

from qgait.errors import InputError
from synth_data.renderer.raycast import render
from synth_data.scene import clutter
from synth_data.sensor.d415 import noisy_depth, noisy_rgb
from synth_data.sensor.intrinsics import Intrinsics
from tracking.calibrate_loss import CalibrationConfig, seed_samples
from tracking.runtime.confidence import (
    COLOUR_FEATURES,
    DETECTOR_NAME,
    FEATURES,
    colour_features,
    detector_from_record,
    frame_features,
    load_detector,
    pose_error,
    pose_features,
    shape_symmetries,
)
from tracking.runtime.frame import Frame
from tracking.runtime.icp import facing_points
from tracking.runtime.tracker import Tracker, TrackerConfig

ROOT = Path(__file__).resolve().parents[1]
CUBE = ROOT / "models" / "cube"
CAM = Intrinsics(fx=615.0, fy=615.0, cx=319.5, cy=239.5, width=640, height=480)
DT = 1 / 60
FRESH_SEEDS = (7000, 7004)  # in none of the calibration's splits (checked below)

needs_detector = pytest.mark.skipif(not (CUBE / DETECTOR_NAME).is_file() or not (CUBE / "weights.pt").is_file(),
                                    reason="needs the trained models/cube with its loss_detector.json")


@pytest.fixture(scope="module")
def record() -> dict:
    return json.loads((CUBE / DETECTOR_NAME).read_text())


@pytest.fixture(scope="module")
def tracker_model() -> Tracker:
    return Tracker(CUBE, CAM)


# ------------------------------------------------------------------------------------ unit checks


@pytest.mark.parametrize("seed", range(6))
def test_a_support_slab_is_flush_with_a_side_facing_away_from_the_camera_and_clear_of_the_object(seed):
    """calibrate_loss._support: the slab's face toward the object lies 0-2 mm past the object's extent along one
    of its model axes, an axis pointing away from the camera (as a table under an object seen from above)."""
    from synth_data.objects.mesh import load_model
    from tracking.calibrate_loss import _support

    model = load_model("cube")
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(0.0, 0.8, 3)).as_matrix()
    T[:3, 3] = [0.02, -0.01, 0.45]
    c = T[:3, :3] @ model.bounding_sphere[0] + T[:3, 3]
    slab, Ts = _support(T, c, model, np.random.default_rng(seed + 10))
    d = Ts[:3, 2]  # the slab's thin axis, from the object toward it
    assert 0.05 < d @ (c / np.linalg.norm(c)) < 0.8
    assert min(np.linalg.norm(d - s * T[:3, i]) for i in range(3) for s in (1.0, -1.0)) < 1e-9  # a model axis
    reach = float(np.max((model.vertices @ T[:3, :3].T + T[:3, 3] - c) @ d))
    near_face = float((Ts[:3, 3] - c) @ d) - 0.005  # the 1 cm slab's face toward the object
    assert 0.0 <= near_face - reach <= 0.002 + 1e-9
    slab_pts = slab.vertices @ Ts[:3, :3].T + Ts[:3, 3]
    assert float(np.min((slab_pts - c) @ d)) >= reach - 1e-9  # the slab lies wholly beyond the object


def test_shape_symmetries_of_a_cube_and_a_box():
    cube = clutter._solid("c", trimesh.creation.box(extents=(0.05, 0.05, 0.05)), np.ones(3))
    box = clutter._solid("b", trimesh.creation.box(extents=(0.03, 0.05, 0.07)), np.ones(3))
    for model, count in ((cube, 24), (box, 4)):
        pts, _ = model.surface_samples(2500, seed=0)
        assert len(shape_symmetries(pts, model.bounding_sphere[0])) == count


def test_pose_error_is_taken_to_the_nearest_symmetric_pose():
    syms = np.array([np.eye(3), Rotation.from_euler("z", 90, degrees=True).as_matrix()])
    T = np.eye(4)
    T_turned = np.eye(4)
    T_turned[:3, :3] = Rotation.from_euler("z", 80, degrees=True).as_matrix()
    assert pose_error(T_turned, T, np.zeros(3), False)[1] == pytest.approx(80.0, abs=1e-6)
    assert pose_error(T_turned, T, np.zeros(3), False, syms)[1] == pytest.approx(10.0, abs=1e-6)
    assert pose_error(T_turned, T, np.zeros(3), True)[1] == 0.0


def test_the_object_seen_through_and_a_surface_going_on_past_it_are_features():
    """A square patch of samples before a far wall: seen through when the wall is behind it, and the ring
    continues when it lies on a larger plane."""
    g = np.linspace(-0.02, 0.02, 30)
    pts = np.array([[x, y, 0.4] for x in g for y in g])
    wall = np.full((480, 640), 0.6, np.float32)
    plane = np.full((480, 640), 0.4, np.float32)
    f_wall = dict(zip(FEATURES, pose_features(pts, wall, CAM), strict=True))
    f_plane = dict(zip(FEATURES, pose_features(pts, plane, CAM), strict=True))
    assert f_wall["seen_through"] == 1.0 and f_wall["agree"] == 0.0 and f_wall["ring_behind"] == 1.0
    assert f_plane["agree"] == 1.0 and f_plane["ring_continues"] == 1.0 and f_plane["far_continues_side"] == 1.0


@needs_detector
def test_a_detector_for_another_mesh_is_refused(tmp_path, record):
    folder = tmp_path / "m"
    folder.mkdir()
    (folder / DETECTOR_NAME).write_text(json.dumps(record))
    assert load_detector(folder, record["mesh_sha256"]) is not None
    with pytest.raises(InputError, match="another mesh"):
        load_detector(folder, "0" * 64)
    (folder / DETECTOR_NAME).write_text(json.dumps({**record, "w1": [[1.0]]}))
    with pytest.raises(InputError, match="recalibrate"):
        load_detector(folder)


# -------------------------------------------------------------------------- rates on fresh frames

@needs_detector
@pytest.mark.slow
@pytest.mark.timeout(600)
def test_synthetic_failures_are_flagged_and_correct_poses_pass(tracker_model, record):
    """Fresh hand-scene frames (neighbour boxes, extra fingers): the detector's recall and false-alarm rate are
    consistent with its calibration record's test split (one-sided binomial tests, p = 0.001)."""
    cal = record["calibration"]
    used = [range(*cal[k]) for k in ("train_seeds", "val_seeds", "test_seeds")]
    assert not any(s in r for r in used for s in range(*FRESH_SEEDS))
    det = tracker_model.loss_detector
    cfg = CalibrationConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in cal.items()})
    syms = shape_symmetries(tracker_model.points, tracker_model.centre)
    parts = [seed_samples(tracker_model, seed, cfg, det.cfg, bool(tracker_model.model.symmetric), syms)
             for seed in range(*FRESH_SEEDS)]
    off = np.concatenate([p["off"] for p in parts])
    flagged = det.p_off(np.concatenate([p["features"] for p in parts])) >= det.threshold
    n_off, n_ok = int(off.sum()), int((~off).sum())
    hits, alarms = int((flagged & off).sum()), int((flagged & ~off).sum())
    assert n_off > 50 and n_ok > 50
    # as few hits as these, or as many alarms, would happen by chance under 0.1 % of the time at the recorded rates
    assert binom.cdf(hits, n_off, record["test"]["recall"]) > 1e-3, (hits, n_off, record["test"])
    assert binom.sf(alarms - 1, n_ok, max(record["test"]["false_alarm"], 1e-3)) > 1e-3, (alarms, n_ok, record["test"])
    assert hits / n_off > 0.5 and alarms / n_ok < 0.05  # and, whatever the record says, it is a detector at all


# ------------------------------------------------------------------------------- the tracker uses it

R0 = Rotation.from_euler("xyz", [25, -35, 15], degrees=True)
AXIS = np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2])


def cube_pose(k: int = 0, deg_per_frame: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = (Rotation.from_rotvec(AXIS * np.radians(deg_per_frame * k)) * R0).as_matrix()
    T[:3, 3] = [0.0, 0.0, 0.45]
    return T


@pytest.fixture(scope="module")
def scene():
    """The cube, a 7 x 7 x 6 cm box 7.5 cm to its side, a wall behind."""
    wall = clutter.textured_plane(clutter.random_texture(np.random.default_rng(3)), side_m=1.2)
    T_wall = np.eye(4)
    T_wall[:3, :3] = Rotation.from_euler("x", 180, degrees=True).as_matrix()
    T_wall[:3, 3] = [0.0, 0.0, 0.6]
    box = clutter._solid("box", trimesh.creation.box(extents=(0.07, 0.07, 0.06)), np.array([0.6, 0.5, 0.3]))
    T_box = np.eye(4)
    T_box[:3, :3] = R0.as_matrix()
    T_box[:3, 3] = [0.075, 0.0, 0.455]
    return {"wall": (wall, T_wall), "box": (box, T_box)}


def make_frame(tracker: Tracker, scene: dict, T: np.ndarray, k: int, with_box: bool = True) -> Frame:
    parts = [(tracker.model, T), scene["wall"]] + ([scene["box"]] if with_box else [])
    ren = render([m for m, _ in parts], [p for _, p in parts], CAM, nthreads=1)
    rng = np.random.default_rng([5, k])
    return Frame(k, k * DT, noisy_rgb(ren.rgb, rng), noisy_depth(ren.depth, ren.normals, CAM, rng), CAM)


def run_wrong_track(start: np.ndarray, scene: dict, n: int = 12) -> tuple[list, np.ndarray, Tracker]:
    tracker = Tracker(CUBE, CAM, TrackerConfig())
    truth = cube_pose()
    tracker.init(make_frame(tracker, scene, truth, 0), start)
    return [tracker.update(make_frame(tracker, scene, truth, k)) for k in range(1, n)], truth, tracker


def lock_on_the_box(scene: dict) -> np.ndarray:
    """The cube's pose with its faces on the box's (a corner of the cube in the box's visible corner)."""
    box_T = scene["box"][1]
    T = box_T.copy()
    T[:3, 3] = box_T[:3, 3] + box_T[:3, :3] @ (np.array([0.07, 0.07, 0.06]) / 2 - 0.025) * np.sign(
        box_T[:3, :3].T @ -box_T[:3, 3])
    return T


@needs_detector
@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.parametrize("how", ["4cm", "box"])
def test_a_wrong_track_is_lost_within_5_frames_and_found_again(scene, how):
    truth = cube_pose()
    start = truth.copy()
    if how == "4cm":
        start[:3, 3] += [0.0, 0.04, 0.0]
    else:
        start = lock_on_the_box(scene)
    ests, truth, tracker = run_wrong_track(start, scene)
    states = [e.state for e in ests]
    assert "lost" in states[:5], (states, [e.p_off for e in ests])
    assert "recovered" in states, states
    k = states.index("recovered")
    assert k > states.index("lost")
    t_err, r_err = pose_error(ests[-1].T_cam_obj, truth, tracker.centre, False,
                              shape_symmetries(tracker.points, tracker.centre))
    assert t_err < 0.01 and r_err < 10.0, (t_err, r_err, states)
    assert states[-1] == "tracking"


@needs_detector
@pytest.mark.slow
@pytest.mark.timeout(600)
def test_without_the_detector_the_box_lock_stays_tracking(scene):
    """The old rule alone (depth agreement below min_score) keeps the lock: what the detector is for."""
    tracker = Tracker(CUBE, CAM, TrackerConfig(use_loss_detector=False))
    truth = cube_pose()
    tracker.init(make_frame(tracker, scene, truth, 0), lock_on_the_box(scene))
    states = [tracker.update(make_frame(tracker, scene, truth, k)).state for k in range(1, 6)]
    assert states == ["tracking"] * 5


@needs_detector
@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_correct_track_is_never_lost(scene):
    """The cube turning 1 degree a frame beside the box, tracked from its true pose: 40 frames, all tracking."""
    tracker = Tracker(CUBE, CAM, TrackerConfig())
    tracker.init(make_frame(tracker, scene, cube_pose(0, 1.0), 0), cube_pose(0, 1.0))
    ests = [tracker.update(make_frame(tracker, scene, cube_pose(k, 1.0), k)) for k in range(1, 40)]
    assert all(e.state == "tracking" for e in ests), [(e.state, e.p_off) for e in ests]
    assert all(e.p_off is not None for e in ests)


@needs_detector
def test_a_model_folder_without_a_detector_tracks_as_before(tmp_path, model_dir):
    """No loss_detector.json: no detector, p_off None (the zero-motion folder of conftest)."""
    folder = tmp_path / "cube"
    shutil.copytree(model_dir, folder)
    tracker = Tracker(folder, CAM, replace(TrackerConfig(), lost_window=3))
    assert tracker.loss_detector is None
    frame = Frame(0, 0.0, np.zeros((480, 640, 3), np.uint8), np.full((480, 640), 0.6, np.float32), CAM)
    tracker.init(frame, cube_pose())
    est = tracker.update(Frame(1, DT, frame.rgb, frame.depth, CAM))
    assert est.p_off is None and "off" not in est.flags


def test_features_of_facing_points_are_cheap_to_call_twice_alike():
    """Same inputs, same features (no hidden state)."""
    model = clutter._solid("c", trimesh.creation.box(extents=(0.05, 0.05, 0.05)), np.ones(3))
    pts, nrm = model.surface_samples(2500, seed=0)
    facing, _ = facing_points(pts, nrm, cube_pose())
    depth = np.full((480, 640), 0.6, np.float32)
    assert np.array_equal(pose_features(facing, depth, CAM), pose_features(facing, depth, CAM))


def test_colour_features_see_the_texture_and_a_plain_surface(scene):
    """The textured cube rendered where it is: its colours correlate; a plain grey frame with the same depth does
    not (no spread where the texture should be)."""
    from synth_data.objects.mesh import load_model
    from synth_data.renderer.raycast import Light

    cube = load_model("cube")
    ren = render([cube, scene["wall"][0]], [cube_pose(), scene["wall"][1]], CAM, nthreads=1)
    frame = Frame(0, 0.0, ren.rgb, ren.depth, CAM)
    ncc, contrast, visible = colour_features(cube, cube_pose(), frame, CAM, Light())
    assert ncc > 0.9 and visible > 0.9 and contrast > 0.5
    plain = Frame(0, 0.0, np.full_like(ren.rgb, 128), ren.depth, CAM)
    ncc, contrast, visible = colour_features(cube, cube_pose(), plain, CAM, Light())
    assert ncc == 0.0 and contrast < 0.05 and visible > 0.9


@needs_detector
def test_a_detector_calibrated_with_colour_reads_the_colour_features(record, tracker_model, scene):
    """A record over FEATURES + COLOUR_FEATURES loads as a colour detector, and the features it is given have
    one value per name."""
    extra = len(COLOUR_FEATURES)
    rec = {**record, "features": list(FEATURES + COLOUR_FEATURES), "mean": record["mean"] + [0.0] * extra,
           "scale": record["scale"] + [1.0] * extra, "w1": record["w1"] + [[0.0] * len(record["b1"])] * extra}
    det = detector_from_record(rec)
    assert det.colour and not tracker_model.loss_detector.colour
    frame = make_frame(tracker_model, scene, cube_pose(), 0)
    f = frame_features(det, tracker_model.model, tracker_model.points, tracker_model.normals, cube_pose(), frame,
                       CAM, tracker_model.light)
    assert f.shape == (len(FEATURES) + extra,)
    assert det.p_off(f) == pytest.approx(tracker_model.loss_detector.p_off(f[:len(FEATURES)]))
