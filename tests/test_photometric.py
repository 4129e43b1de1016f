"""tracking.runtime.photometric: the rotation Jacobian, recovering a textured sphere's rotation from colour alone
under another light and the D415 noise, refusing what colour cannot show, and the tracker using it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from synth_data.objects.mesh import load_model
from synth_data.renderer.raycast import Light, render
from synth_data.scene import clutter
from synth_data.sensor.d415 import noisy_depth, noisy_rgb
from synth_data.sensor.intrinsics import D415_640x480
from tracking.runtime.frame import Frame
from tracking.runtime.model_card import WEIGHTS_NAME
from tracking.runtime.photometric import albedo_template, has_texture, refine_rotation, rotate_about, rotation_jacobian
from tracking.runtime.tracker import Tracker, TrackerConfig

CAM = D415_640x480
SPHERE_MODEL = Path(__file__).resolve().parents[1] / "models" / "sphere"
OBS_LIGHT = Light(direction=(-0.4, 0.3, 1.0), diffuse=0.8, ambient=0.3)  # not the tracker's default light


@pytest.fixture(scope="module")
def sphere():
    return load_model("sphere")


def sphere_pose(seed: int, z: float = 0.5) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = [0.02, -0.01, z]
    return T


def observed(model, T: np.ndarray, rng: np.random.Generator, index: int = 0, occluder: bool = False) -> Frame:
    """A D415-noisy frame of the model at T under OBS_LIGHT, optionally with a finger across its front."""
    models, poses = [model], [T]
    if occluder:
        finger = clutter.finger_model()
        F = np.eye(4)
        F[:3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix()
        F[:3, 3] = T[:3, 3] + [0.0, 0.0, -0.045]
        models.append(finger)
        poses.append(F)
    ren = render(models, poses, CAM, light=OBS_LIGHT)
    return Frame(index, index / 60, noisy_rgb(ren.rgb, rng), noisy_depth(ren.depth, ren.normals, CAM, rng), CAM)


def angle_deg(A: np.ndarray, B: np.ndarray) -> float:
    return float(np.degrees(Rotation.from_matrix(A[:3, :3] @ B[:3, :3].T).magnitude()))


def test_rotation_jacobian_matches_finite_differences():
    rng = np.random.default_rng(0)
    c = np.array([0.01, -0.02, 0.5])
    pts = c + rng.normal(scale=0.02, size=(20, 3))
    J = rotation_jacobian(pts, c, CAM)
    for axis in range(3):
        w = np.zeros(3)
        w[axis] = 1e-6
        moved = c + (pts - c) @ Rotation.from_rotvec(w).as_matrix().T
        numeric = (CAM.project(moved) - CAM.project(pts)) / 1e-6
        np.testing.assert_allclose(J[:, :, axis], numeric, rtol=1e-4, atol=1e-3)


def test_rotate_about_keeps_the_centre_in_place():
    T = sphere_pose(1)
    centre = np.array([0.01, 0.0, -0.02])
    out = rotate_about(T, np.array([0.1, -0.2, 0.05]), centre)
    np.testing.assert_allclose(out[:3, :3] @ centre + out[:3, 3], T[:3, :3] @ centre + T[:3, 3], atol=1e-12)
    assert angle_deg(out, T) == pytest.approx(np.degrees(np.linalg.norm([0.1, -0.2, 0.05])), rel=1e-6)


def test_has_texture(sphere):
    assert has_texture(sphere) and has_texture(load_model("cube"))
    assert not has_texture(clutter.finger_model())


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_recovers_the_rotation_of_the_sphere_from_colour(sphere, seed):
    """Started 3-7 deg off about a random axis, under another light than the albedo's, through the D415 model:
    back within 1 deg, the centre untouched."""
    rng = np.random.default_rng(seed)
    T_true = sphere_pose(seed, z=rng.uniform(0.35, 0.7))
    frame = observed(sphere, T_true, rng)
    axis = rng.normal(size=3)
    start = rotate_about(T_true, axis / np.linalg.norm(axis) * np.radians(rng.uniform(3, 7)), np.zeros(3))
    res = refine_rotation(sphere, start, frame, CAM, np.zeros(3))
    assert res.accepted and res.residual_after < res.residual_before
    assert angle_deg(res.T_cam_obj, T_true) < 1.0, (angle_deg(start, T_true), angle_deg(res.T_cam_obj, T_true))
    np.testing.assert_allclose(res.T_cam_obj[:3, 3], start[:3, 3], atol=1e-12)


def test_a_template_rendered_at_a_nearby_pose_serves_as_well(sphere):
    """The albedo rendered at a pose 2 mm and 4 deg off the start (as the tracker renders it at its prior,
    before ICP) aligns the rotation as well as one rendered at the start itself: from 5.4 deg off, both end
    within 1.5 deg, within 0.3 deg of each other."""
    T_true = sphere_pose(5)
    frame = observed(sphere, T_true, np.random.default_rng(5))
    T_start = rotate_about(T_true, np.radians([3.0, -4.0, 2.0]), np.zeros(3))
    T_tpl = rotate_about(T_start, np.radians([2.0, 3.0, -2.0]), np.zeros(3))
    T_tpl[:3, 3] += [0.002, -0.001, 0.001]
    tpl = albedo_template(sphere, T_tpl, frame, CAM, np.zeros(3))
    own = refine_rotation(sphere, T_start, frame, CAM, np.zeros(3))
    other = refine_rotation(sphere, T_start, frame, CAM, np.zeros(3), template=tpl)
    err_own, err_other = angle_deg(own.T_cam_obj, T_true), angle_deg(other.T_cam_obj, T_true)
    assert angle_deg(T_start, T_true) > 5.0
    assert other.accepted and err_other < 1.5 and err_own < 1.5 and err_other < err_own + 0.3, (err_own, err_other)
    np.testing.assert_allclose(other.T_cam_obj[:3, 3], T_start[:3, 3], atol=1e-12)  # the centre stays


def test_a_finger_in_front_is_left_out(sphere):
    rng = np.random.default_rng(7)
    T_true = sphere_pose(7)
    frame = observed(sphere, T_true, rng, occluder=True)
    start = rotate_about(T_true, np.radians([4.0, -2.0, 1.0]), np.zeros(3))
    res = refine_rotation(sphere, start, frame, CAM, np.zeros(3))
    assert res.accepted and angle_deg(res.T_cam_obj, T_true) < 1.0, angle_deg(res.T_cam_obj, T_true)


def test_nothing_to_align_leaves_the_pose_alone(sphere):
    """No object in the frame (only far background depth): no pixel passes the depth gate, the pose is kept."""
    T = sphere_pose(3)
    frame = Frame(0, 0.0, np.full((480, 640, 3), 128, np.uint8), np.full((480, 640), 1.5, np.float32), CAM)
    res = refine_rotation(sphere, T, frame, CAM, np.zeros(3))
    assert not res.accepted and res.pixels == 0
    np.testing.assert_array_equal(res.T_cam_obj, T)


def test_a_blank_object_is_not_turned(sphere):
    """Depth says the sphere is there but its colours are flat grey: the residual cannot go down, so the pose
    stays what it was (a rotation colour cannot see is not made up)."""
    T = sphere_pose(5)
    ren = render(sphere, T, CAM)
    frame = Frame(0, 0.0, np.full((480, 640, 3), 128, np.uint8), ren.depth, CAM)
    start = rotate_about(T, np.radians([3.0, 0.0, 0.0]), np.zeros(3))
    res = refine_rotation(sphere, start, frame, CAM, np.zeros(3))
    assert angle_deg(res.T_cam_obj, start) < 0.5


@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.skipif(not (SPHERE_MODEL / WEIGHTS_NAME).is_file(), reason="models/sphere/weights.pt absent")
def test_tracker_follows_a_turning_sphere_only_with_photometric(sphere):
    """models/sphere on 30 frames of the sphere turning 1.5 deg/frame: the network alone falls several degrees
    behind; with the photometric step the rotation stays within 1.5 deg on average."""
    axis = np.array([0.2, 1.0, 0.3]) / np.linalg.norm([0.2, 1.0, 0.3])

    def pose(k: int) -> np.ndarray:
        T = sphere_pose(11, z=0.45)
        T[:3, :3] = Rotation.from_rotvec(axis * np.radians(1.5 * k)).as_matrix() @ T[:3, :3]
        return T

    rng = np.random.default_rng(11)
    frames = [observed(sphere, pose(k), rng, index=k) for k in range(30)]
    mean_err = {}
    for use in (False, True):
        tracker = Tracker(SPHERE_MODEL, CAM, TrackerConfig(use_photometric=use))
        tracker.init(frames[0], pose(0))
        errs = [angle_deg(tracker.update(f).T_cam_obj, pose(f.index)) for f in frames[1:]]
        mean_err[use] = float(np.mean(errs))
    assert mean_err[True] < 1.5 and mean_err[False] > 2 * mean_err[True], mean_err


@pytest.mark.skipif(not (SPHERE_MODEL / WEIGHTS_NAME).is_file(), reason="models/sphere/weights.pt absent")
def test_the_sphere_is_tracked_without_its_network_unless_asked():
    """Its network learnt no rotation (its card), so by default the tracker leaves it out; asked, it runs it."""
    assert not Tracker(SPHERE_MODEL, CAM).use_network
    assert Tracker(SPHERE_MODEL, CAM, TrackerConfig(use_network=True)).use_network
    assert Tracker(SPHERE_MODEL, CAM, TrackerConfig(use_photometric=False)).use_network


@pytest.mark.skipif(not (SPHERE_MODEL / WEIGHTS_NAME).is_file(), reason="models/sphere/weights.pt absent")
def test_the_tracker_keeps_opencv_to_its_thread_count():
    """The photometric step's blurs are OpenCV's: a tracker set to one thread runs them on one, as torch."""
    import cv2
    import torch

    before = (cv2.getNumThreads(), torch.get_num_threads())
    try:
        cv2.setNumThreads(2)
        Tracker(SPHERE_MODEL, CAM, TrackerConfig(threads=1))
        assert (cv2.getNumThreads(), torch.get_num_threads()) == (1, 1)
    finally:
        cv2.setNumThreads(before[0])
        torch.set_num_threads(before[1])


@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.skipif(not (SPHERE_MODEL / WEIGHTS_NAME).is_file(), reason="models/sphere/weights.pt absent")
def test_a_push_too_fast_for_icp_is_caught_by_the_network_translation(sphere):
    """The sphere held still, then pushed 12 mm sideways in one frame, with open3d's nearest-neighbour ICP
    (its correspondences reach 6 mm): without the network, the fall in depth agreement calls its translation
    step, and three frames on (the Kalman filter gates the first two as a jump) the track is back within 2 mm;
    with that step switched off (rescue_below 0) it is still more than 4 mm off. The default projective ICP
    pairs each model point with the depth at its pixel, which on a sphere pushed by less than its radius is
    still the sphere: it follows this push by itself (checked last)."""
    T0 = sphere_pose(3, z=0.45)
    T1 = T0.copy()
    T1[:3, 3] += [0.012, 0.0, 0.0]
    rng = np.random.default_rng(3)
    frames = [observed(sphere, T0 if k < 8 else T1, rng, index=k) for k in range(12)]
    err_mm = {}
    for rescue, projective in ((0.8, False), (0.0, False), (0.0, True)):
        tracker = Tracker(SPHERE_MODEL, CAM, TrackerConfig(rescue_below=rescue, projective_icp=projective))
        assert not tracker.use_network
        tracker.init(frames[0], T0)
        for f in frames[1:]:
            est = tracker.update(f)
        err_mm[rescue, projective] = float(np.linalg.norm(est.T_cam_obj[:3, 3] - T1[:3, 3]) * 1000)
    assert err_mm[0.8, False] < 2.0 and err_mm[0.0, False] > 4.0 and err_mm[0.0, True] < 2.0, err_mm
