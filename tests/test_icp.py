"""tracking.runtime.icp: back-projection by hand, camera-facing samples, ICP on a rendered cube, depth agreement."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from synth_data.renderer.raycast import render
from synth_data.sensor.intrinsics import D415_640x480, Intrinsics
from synth_data.training.pairs import perturb_pose
from tracking.runtime.icp import (
    ICPConfig,
    backproject,
    depth_agreement,
    facing_points,
    pose_agreement,
    refine,
    refine_projective,
)


@pytest.fixture(scope="module")
def scene(cube):
    """The cube 0.45 m in front of a D415, turned so three faces show, and its clean rendering."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [30, 40, 10], degrees=True).as_matrix()
    T[:3, 3] = [0.01, -0.005, 0.45]
    return T, render(cube, T, D415_640x480)


def pose_error(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(translation mm, rotation deg) between two poses."""
    dt = np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]) * 1000
    dr = np.degrees(Rotation.from_matrix(T_a[:3, :3] @ T_b[:3, :3].T).magnitude())
    return float(dt), float(dr)


# ------------------------------------------------------------------------------------------- backproject

def test_backproject_hand_made_depth():
    cam = Intrinsics(fx=100.0, fy=200.0, cx=1.0, cy=0.5, width=3, height=2)
    depth = np.array([[0.0, 1.0, 2.0], [0.5, 0.0, 1.0]], np.float32)
    pts = backproject(depth, cam)
    # row-major over valid pixels: (u, v) = (1, 0), (2, 0), (0, 1), (2, 1); x = (u - cx) z / fx, y = (v - cy) z / fy
    expected = [[0.0, -0.0025, 1.0], [0.02, -0.005, 2.0], [-0.005, 0.00125, 0.5], [0.01, 0.0025, 1.0]]
    np.testing.assert_allclose(pts, expected, atol=1e-12)


def test_backproject_mask_selects_pixels():
    cam = Intrinsics(fx=100.0, fy=100.0, cx=0.0, cy=0.0, width=2, height=2)
    depth = np.ones((2, 2), np.float32)
    mask = np.array([[False, True], [False, False]])
    np.testing.assert_allclose(backproject(depth, cam, mask), [[0.01, 0.0, 1.0]])
    assert backproject(np.zeros((2, 2), np.float32), cam).shape == (0, 3)


def test_backprojected_points_project_back_to_their_pixels(scene):
    _, ren = scene
    pts = backproject(ren.depth, D415_640x480)
    v, u = np.nonzero(ren.depth > 0)
    np.testing.assert_allclose(D415_640x480.project(pts), np.stack([u, v], 1), atol=1e-6)


# ------------------------------------------------------------------------------------------ facing_points

def test_facing_points_keeps_the_two_faces_seen(cube, samples):
    pts, nrm = samples
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.0, 0.5]  # to the right of the optical axis: the -z face and the -x face face the camera
    p, n = facing_points(pts, nrm, T)
    seen = {tuple(np.round(x).astype(int)) for x in n}
    assert seen == {(0, 0, -1), (-1, 0, 0)}
    assert 0.28 < len(p) / len(pts) < 0.39  # two of six equal faces
    # the kept samples are the model's, moved into the camera frame
    keep = (np.isclose(nrm[:, 2], -1) | np.isclose(nrm[:, 0], -1))
    np.testing.assert_allclose(p, pts[keep] + T[:3, 3], atol=1e-12)


def test_facing_points_rotate_normals(samples):
    pts, nrm = samples
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("y", 90, degrees=True).as_matrix()  # the model's +x face now looks along -z
    T[:3, 3] = [0.0, 0.0, 0.5]
    _, n = facing_points(pts, nrm, T)
    np.testing.assert_allclose(n, np.tile([0.0, 0.0, -1.0], (len(n), 1)), atol=1e-9)


# --------------------------------------------------------------------------------------------------- refine

def test_refine_recovers_a_small_offset(scene, samples):
    T_true, ren = scene
    obs = backproject(ren.depth, D415_640x480)
    d = np.array([1.0, 2.0, -1.0]) / np.sqrt(6)
    a = np.array([0.3, -1.0, 0.5]) / np.linalg.norm([0.3, -1.0, 0.5])
    T_start = perturb_pose(T_true, 0.004 * d, np.radians(3.0) * a)
    assert pose_error(T_start, T_true)[0] > 3.9
    model_pts, model_nrm = facing_points(*samples, T_start)
    result = refine(obs, model_pts, model_nrm, T_start, ICPConfig(), np.random.default_rng(0))
    dt_mm, dr_deg = pose_error(result.T_cam_obj, T_true)
    assert result.converged and result.fitness > 0.9
    assert dt_mm < 1.0 and dr_deg < 1.0, (dt_mm, dr_deg)
    assert result.n_points == ICPConfig().max_points  # the observed points were subsampled
    np.testing.assert_allclose(result.T_cam_obj[3], [0, 0, 0, 1])


def test_projective_refine_recovers_a_small_offset(scene, samples):
    """Projective association on the frame's depth: from 4 mm and 3 deg off, a few steps land within 0.5 mm and
    0.5 deg (a clean rendering), with nearly every camera-facing sample paired."""
    T_true, ren = scene
    d = np.array([1.0, 2.0, -1.0]) / np.sqrt(6)
    a = np.array([0.3, -1.0, 0.5]) / np.linalg.norm([0.3, -1.0, 0.5])
    T_start = perturb_pose(T_true, 0.004 * d, np.radians(3.0) * a)
    model_pts, model_nrm = facing_points(*samples, T_start)
    cfg = ICPConfig()
    result = refine_projective(ren.depth, D415_640x480, model_pts, model_nrm, T_start, cfg, np.random.default_rng(0))
    dt_mm, dr_deg = pose_error(result.T_cam_obj, T_true)
    assert result.converged and result.fitness > 0.8 and result.rmse < 1e-3
    assert dt_mm < 0.5 and dr_deg < 0.5, (dt_mm, dr_deg)
    assert result.n_points <= cfg.max_points
    np.testing.assert_allclose(result.T_cam_obj[3], [0, 0, 0, 1])
    R = result.T_cam_obj[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


def test_projective_refine_reaches_beyond_its_final_bound(scene, samples):
    """From 9 mm along the depth and 1.5 deg off, farther than the final correspondence bound, the shrinking
    bound still brings the pose within 0.5 mm / 0.5 deg; with the bound fixed at its final value from the first
    step the same start is not fixed."""
    T_true, ren = scene
    T_start = perturb_pose(T_true, np.array([0.0, 0.0, 0.009]), np.radians([1.0, -1.0, 0.5]))
    model_pts, model_nrm = facing_points(*samples, T_start)
    cfg = ICPConfig()
    assert pose_error(T_start, T_true)[0] > 1.45 * cfg.max_correspondence_m * 1000
    result = refine_projective(ren.depth, D415_640x480, model_pts, model_nrm, T_start, cfg, np.random.default_rng(0))
    dt_mm, dr_deg = pose_error(result.T_cam_obj, T_true)
    assert result.converged and dt_mm < 0.5 and dr_deg < 0.5, (dt_mm, dr_deg)
    fixed = replace(cfg, projective_start_m=cfg.max_correspondence_m)
    stuck = refine_projective(ren.depth, D415_640x480, model_pts, model_nrm, T_start, fixed, np.random.default_rng(0))
    assert pose_error(stuck.T_cam_obj, T_true)[0] > 2.0


def test_projective_refine_leaves_out_an_occluder_and_a_pose_without_depth(scene, samples):
    """Depth in front of the cube over half its pixels (fingers), farther than the first step's correspondence
    bound, leaves those samples unpaired, and the other half still fixes the offset; an empty depth image leaves
    the pose as it was, not converged. (An occluder within that bound of the surface is paired in the first
    steps: 2 cm in front pulls this pose off by more than 0.5 mm.)"""
    T_true, ren = scene
    T_start = perturb_pose(T_true, np.array([0.002, -0.001, 0.002]), np.radians([1.0, -1.0, 0.5]))
    model_pts, model_nrm = facing_points(*samples, T_start)
    depth = ren.depth.copy()
    v, u = np.nonzero(depth > 0)
    hand = u < np.median(u)
    cfg = ICPConfig()
    depth[v[hand], u[hand]] -= cfg.projective_start_m + 0.005
    result = refine_projective(depth, D415_640x480, model_pts, model_nrm, T_start, cfg, np.random.default_rng(0))
    dt_mm, dr_deg = pose_error(result.T_cam_obj, T_true)
    assert result.converged and 0.3 < result.fitness < 0.7 and dt_mm < 0.5 and dr_deg < 0.5, (result, dt_mm)
    empty = refine_projective(np.zeros_like(depth), D415_640x480, model_pts, model_nrm, T_start, cfg)
    assert not empty.converged and empty.n_points == 0
    np.testing.assert_array_equal(empty.T_cam_obj, T_start)


def test_refine_with_too_few_points_leaves_the_pose(samples):
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, 0.5]
    model_pts, model_nrm = facing_points(*samples, T)
    obs = model_pts[:10] + 0.002
    result = refine(obs, model_pts, model_nrm, T, ICPConfig(min_points=40))
    assert not result.converged and result.fitness == 0.0 and result.n_points == 10
    np.testing.assert_array_equal(result.T_cam_obj, T)
    assert result.T_cam_obj is not T  # a copy: the caller's pose is not aliased


# ------------------------------------------------------------------------------------------ depth_agreement

def test_depth_agreement_true_pose_and_shifted(scene, samples):
    T_true, ren = scene
    pts, _ = facing_points(*samples, T_true)
    assert depth_agreement(pts, ren.depth, D415_640x480) > 0.97  # nothing occludes the cube: all of it is seen
    back = T_true.copy()
    back[2, 3] += 0.03
    assert depth_agreement(facing_points(*samples, back)[0], ren.depth, D415_640x480) < 0.02
    aside = T_true.copy()
    aside[0, 3] += 0.03
    assert depth_agreement(facing_points(*samples, aside)[0], ren.depth, D415_640x480) < 0.3


def test_depth_agreement_counts_the_visible_fraction(scene, samples):
    T_true, ren = scene
    pts, _ = facing_points(*samples, T_true)
    depth = ren.depth.copy()
    depth[:, :320] = 0.0  # the left half of the image has no return (an occluder with no depth, say)
    visible = float(np.mean(np.round(D415_640x480.project(pts)[:, 0]) >= 320))
    assert 0.4 < visible < 0.9
    assert depth_agreement(pts, depth, D415_640x480) == pytest.approx(visible, abs=0.02)


def test_depth_agreement_tolerance_and_empty(scene, samples):
    T_true, ren = scene
    pts, _ = facing_points(*samples, T_true)
    nearer = np.where(ren.depth > 0, ren.depth - 0.005, 0.0)  # a surface 5 mm in front of the model
    assert depth_agreement(pts, nearer, D415_640x480, tolerance_m=0.01) > 0.97
    assert depth_agreement(pts, nearer, D415_640x480, tolerance_m=0.003) < 0.02
    assert depth_agreement(np.zeros((0, 3)), ren.depth, D415_640x480) == 0.0


def test_pose_agreement_is_depth_agreement_of_the_facing_samples(scene, samples):
    """The compiled one-pass score equals the two-step numpy one, at poses on, near and off the cube."""
    T_true, ren = scene
    rng = np.random.default_rng(5)
    depth = np.where(rng.random(ren.depth.shape) < 0.2, 0.0, ren.depth).astype(np.float32)  # holes as well
    scores = []
    for k in range(30):
        T = perturb_pose(T_true, rng.normal(0.0, 0.004 * (k % 6), 3), rng.normal(0.0, 0.05 * (k % 6), 3))
        expected = depth_agreement(facing_points(*samples, T)[0], depth, D415_640x480)
        assert pose_agreement(*samples, T, depth, D415_640x480) == pytest.approx(expected, abs=1e-3), k
        scores.append(expected)
    assert min(scores) < 0.3 < 0.7 < max(scores)  # the poses span agreeing and disagreeing ones
    behind = T_true.copy()
    behind[2, 3] = -0.5  # behind the camera: nothing projects
    assert pose_agreement(*samples, behind, depth, D415_640x480) == 0.0


def test_single_thread_refine_repeats_to_the_bit_and_restores_the_threads(scene, samples):
    import open3d as o3d

    T_true, ren = scene
    obs = backproject(ren.depth, D415_640x480)
    T_start = perturb_pose(T_true, np.array([0.002, -0.001, 0.001]), np.radians([1.0, 2.0, -1.0]))
    model_pts, model_nrm = facing_points(*samples, T_start)
    before = o3d.utility.get_max_threads()
    cfg = ICPConfig(single_thread=True)
    runs = [refine(obs, model_pts, model_nrm, T_start, cfg, np.random.default_rng(0)).T_cam_obj for _ in range(4)]
    assert all(np.array_equal(runs[0], r) for r in runs[1:])
    assert o3d.utility.get_max_threads() == before
    assert pose_error(runs[0], T_true)[0] < 1.0
