"""runtime.registration: the 24 cube rotations, finding the cube with no pose, telling its faces apart by colour."""

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

from synth_data.renderer.raycast import Light, crop_window, render
from synth_data.scene import clutter
from synth_data.sensor.d415 import noisy_depth, noisy_rgb
from synth_data.sensor.intrinsics import D415_640x480
from tracking.runtime.frame import Frame, crop_frame
from tracking.runtime.icp import depth_agreement, facing_points
from tracking.runtime.registration import (
    Workspace,
    colour_error,
    disambiguate,
    octahedral_rotations,
    planar_extent,
    register,
    seen_through,
    visible_mask,
)

CAM = D415_640x480
WHOLE_VIEW = Workspace(centre=(0.0, 0.0, 0.75), half_extents=(0.75, 0.75, 0.75))  # what Tracker.init searches


@pytest.fixture(scope="module")
def plane():
    return clutter.textured_plane(clutter.random_texture(np.random.default_rng(1)), side_m=1.0)


def plane_pose(z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("x", 180, degrees=True).as_matrix()  # normal toward the camera
    T[:3, 3] = [0.0, 0.0, z]
    return T


@pytest.fixture(scope="module")
def scene(cube, plane):
    """The cube at 0.45 m, turned, 15 cm in front of a textured wall: (T_cam_obj, clean frame)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [25, -35, 15], degrees=True).as_matrix()
    T[:3, 3] = [0.02, -0.01, 0.45]
    ren = render([cube, plane], [T, plane_pose(0.6)], CAM)
    return T, Frame(0, 0.0, ren.rgb, ren.depth, CAM)


def rotation_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    return float(np.degrees(Rotation.from_matrix(R_a @ R_b.T).magnitude()))


def as_tracker_does(cube, samples, frame: Frame, T_found: np.ndarray, visible: bool = True) -> np.ndarray:
    """disambiguate with the depth score and the colour appearance Tracker._by_appearance uses."""
    centre = cube.bounding_sphere[0]
    window = crop_window(T_found, centre, cube.diameter, CAM)
    crop_cam = CAM.crop(*window, 64)
    obs_rgb, obs_depth = crop_frame(frame, window, 64)

    def appearance(T: np.ndarray) -> float:
        ren = render(cube, T, crop_cam, light=Light(), nthreads=1)
        return colour_error(obs_rgb, ren.rgb, visible_mask(ren.mask > 0, ren.depth, obs_depth) if visible
                            else ren.mask > 0)

    def depth_score(T: np.ndarray) -> float:
        return depth_agreement(facing_points(*samples, T)[0], frame.depth, CAM, 0.01)

    return disambiguate(T_found, depth_score, appearance, centre)


# ------------------------------------------------------------------------------------------ rotations

def test_octahedral_rotations_are_the_24_proper_ones():
    Rs = octahedral_rotations()
    assert Rs.shape == (24, 3, 3)
    for R in Rs:
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        assert set(np.abs(R).sum(axis=0)) == {1.0}  # each column a signed axis
    flat = {tuple(R.astype(int).reshape(-1)) for R in Rs}
    assert len(flat) == 24
    assert tuple(np.eye(3, dtype=int).reshape(-1)) in flat
    products = {tuple((A @ B).astype(int).reshape(-1)) for A in Rs for B in Rs}
    assert products == flat  # a group: closed under composition
    angles = sorted(np.round(np.degrees(Rotation.from_matrix(Rs).magnitude())).astype(int))
    # identity, 9 quarter/half turns about faces (6 x 90, 3 x 180), 8 x 120 about corners, 6 x 180 about edges
    assert angles == [0] + [90] * 6 + [120] * 8 + [180] * 9


# ------------------------------------------------------------------------------------------ register

@pytest.mark.timeout(120)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_register_finds_the_cube_with_no_pose(cube, samples, scene, seed):
    T_true, frame = scene
    found = register(frame.depth, CAM, *samples, WHOLE_VIEW, rng=np.random.default_rng(seed))
    assert found.success and found.agreement > 0.9
    centre = cube.bounding_sphere[0]
    c_found = found.T_cam_obj[:3, :3] @ centre + found.T_cam_obj[:3, 3]
    assert np.linalg.norm(c_found - (T_true[:3, :3] @ centre + T_true[:3, 3])) < 0.005
    # geometry alone fixes the rotation up to one of the cube's 24 symmetries
    S = T_true[:3, :3].T @ found.T_cam_obj[:3, :3]
    assert np.abs(np.abs(S).max(axis=1) - 1).max() < 0.05
    T_final = as_tracker_does(cube, samples, frame, found.T_cam_obj)
    assert rotation_deg(T_final[:3, :3], T_true[:3, :3]) < 5.0
    assert np.linalg.norm(T_final[:3, 3] - T_true[:3, 3]) < 0.005


@pytest.mark.slow
@pytest.mark.timeout(120)
@pytest.mark.parametrize("noise_seed", [0, 1, 2, 3])
def test_register_and_colours_with_d415_noise(cube, samples, plane, scene, noise_seed):
    """Through the D415 noise model the cube is found within 5 mm and 5 degrees (24 of 24 trials, noise seeds
    0-11 with registration seeds 0 and 1, when the seeded RANSAC came in)."""
    T_true, _ = scene
    ren = render([cube, plane], [T_true, plane_pose(0.6)], CAM)
    rng = np.random.default_rng(noise_seed)
    noisy = Frame(0, 0.0, noisy_rgb(ren.rgb, rng), noisy_depth(ren.depth, ren.normals, CAM, rng), CAM)
    found = register(noisy.depth, CAM, *samples, WHOLE_VIEW, rng=np.random.default_rng(0))
    assert found.success
    T_final = as_tracker_does(cube, samples, noisy, found.T_cam_obj)
    assert np.linalg.norm(T_final[:3, 3] - T_true[:3, 3]) < 0.005
    assert rotation_deg(T_final[:3, :3], T_true[:3, :3]) < 5.0


@pytest.mark.timeout(120)
def test_register_is_repeatable(cube, samples):
    wall = clutter.textured_plane(clutter.random_texture(np.random.default_rng(3)), side_m=1.2)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [25, -35, 15], degrees=True).as_matrix()
    T[:3, 3] = [0.05, -0.005, 0.45]
    depth = render([cube, wall], [T, plane_pose(0.6)], CAM).depth
    ws = Workspace(centre=(0.01, -0.005, 0.45), half_extents=(0.15, 0.15, 0.15))
    threads = o3d.utility.get_max_threads()
    runs = [register(depth, CAM, *samples, ws, rng=np.random.default_rng(0)) for _ in range(4)]
    assert o3d.utility.get_max_threads() == threads  # register's single-thread block restores open3d's setting
    for r in runs[1:]:
        np.testing.assert_array_equal(r.T_cam_obj, runs[0].T_cam_obj)
        assert (r.agreement, r.fitness, r.success) == (runs[0].agreement, runs[0].fitness, runs[0].success)
    centre = cube.bounding_sphere[0]
    for seed in (0, 1, 2, 3):  # other seeds draw other samples and find the cube as well
        found = runs[0] if seed == 0 else register(depth, CAM, *samples, ws, rng=np.random.default_rng(seed))
        assert found.success and found.agreement > 0.9, (seed, found.agreement)
        c_found = found.T_cam_obj[:3, :3] @ centre + found.T_cam_obj[:3, 3]
        assert np.linalg.norm(c_found - (T[:3, :3] @ centre + T[:3, 3])) < 0.005, seed


@pytest.mark.timeout(60)
def test_register_fails_where_there_is_no_object(samples, plane):
    wall_only = render(plane, plane_pose(0.6), CAM)
    assert not register(wall_only.depth, CAM, *samples, WHOLE_VIEW).success
    assert not register(np.zeros((480, 640), np.float32), CAM, *samples, WHOLE_VIEW).success
    # the cube is there but outside the workspace searched
    far = Workspace(centre=(0.3, 0.3, 1.2), half_extents=(0.1, 0.1, 0.1))
    assert not register(wall_only.depth, CAM, *samples, far).success


def test_planar_extent_by_hand():
    # a 0.2 m x 0.05 m grid of points on a tilted plane: the long side's 5-95 percentile range, 0.9 x 0.2 m
    u, v = np.meshgrid(np.linspace(0, 0.2, 201), np.linspace(0, 0.05, 51))
    R = Rotation.from_euler("xyz", [30, -20, 10], degrees=True).as_matrix()
    pts = np.stack([u.ravel(), v.ravel(), np.zeros(u.size)], axis=1) @ R.T + [0.1, 0.0, 0.5]
    assert planar_extent(pts) == pytest.approx(0.18, abs=0.001)
    assert planar_extent(pts[u.ravel() <= 0.03]) == pytest.approx(0.045, abs=0.001)  # 0.03 x 0.05: the short side


def test_seen_through_counts_only_what_lies_in_front_of_the_observed_depth(samples):
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, 0.3]  # the cube's front face at 0.275 m
    n_facing = len(facing_points(*samples, T)[0])
    wall = np.full((480, 640), 0.5, np.float32)
    assert seen_through(T, *samples, wall, CAM) == n_facing  # a wall behind the cube, nothing where the cube is
    assert seen_through(T, *samples, np.full((480, 640), 0.2, np.float32), CAM) == 0  # an occluder in front
    assert seen_through(T, *samples, np.zeros((480, 640), np.float32), CAM) == 0  # no returns
    both = seen_through(np.stack([T, T]), *samples, wall, CAM)
    assert both.tolist() == [n_facing, n_facing]


def test_workspace_contains():
    ws = Workspace(centre=(0.0, 0.0, 0.5), half_extents=(0.1, 0.2, 0.3))
    pts = np.array([[0.1, 0.0, 0.5], [0.0, -0.19, 0.79], [0.11, 0.0, 0.5], [0.0, 0.0, 0.19]])
    np.testing.assert_array_equal(ws.contains(pts), [True, True, False, False])


# ------------------------------------------------------------------------------------------ disambiguate

@pytest.mark.parametrize("k", [3, 9, 17])
def test_disambiguate_undoes_a_face_swap(cube, samples, scene, k):
    T_true, frame = scene
    S = octahedral_rotations()[k]
    assert not np.allclose(S, np.eye(3))
    T_swapped = T_true.copy()
    T_swapped[:3, :3] = T_true[:3, :3] @ S  # the cube's centre is its origin: the same box in the depth image
    T_final = as_tracker_does(cube, samples, frame, T_swapped)
    assert rotation_deg(T_final[:3, :3], T_true[:3, :3]) < 1.0
    np.testing.assert_allclose(T_final[:3, 3], T_true[:3, 3], atol=1e-9)


def test_disambiguate_leaves_out_what_a_finger_hides(cube, samples, plane):
    """A 3.5 cm plate 4 cm in front hides a fifth of the cube: the colours are compared only where the depth shows
    the cube (the tracker's appearance, registration.visible_mask), and the right face is found for every swap."""
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=2).as_matrix()
    T[:3, 3] = [0.02, -0.01, 0.45]
    off = np.random.default_rng(2).uniform(-0.025, 0.025, 2)
    plate = clutter.textured_plane(clutter.random_texture(np.random.default_rng(7)), side_m=0.035)
    plate_pose = plane_pose(0.41)
    plate_pose[:2, 3] = [0.02 + off[0], -0.01 + off[1]]
    ren = render([cube, plane, plate], [T, plane_pose(0.6), plate_pose], CAM)
    frame = Frame(0, 0.0, ren.rgb, ren.depth, CAM)
    for k in (1, 9, 17):
        T_swapped = T.copy()
        T_swapped[:3, :3] = T[:3, :3] @ octahedral_rotations()[k]
        assert rotation_deg(as_tracker_does(cube, samples, frame, T_swapped)[:3, :3], T[:3, :3]) < 1.0, k
    alone = render(cube, T, CAM)  # the plate's pixels are left out of the comparison
    seen = visible_mask(alone.mask > 0, alone.depth, frame.depth)
    assert 0.1 < 1.0 - seen.sum() / (alone.mask > 0).sum() < 0.5


def test_disambiguate_keeps_only_what_the_depth_confirms():
    T0 = np.eye(4)
    Rs = octahedral_rotations()

    def depth_score(T: np.ndarray) -> float:  # only the identity and one other candidate are confirmed
        return 1.0 if np.allclose(T[:3, :3], np.eye(3)) or np.allclose(T[:3, :3], Rs[5]) else 0.5

    def appearance(T: np.ndarray) -> float:  # the colours prefer an unconfirmed candidate most
        return 0.0 if np.allclose(T[:3, :3], Rs[7]) else (1.0 if np.allclose(T[:3, :3], Rs[5]) else 2.0)

    out = disambiguate(T0, depth_score, appearance, np.zeros(3))
    np.testing.assert_allclose(out[:3, :3], Rs[5])


@pytest.mark.parametrize("prior_turn_deg,expected", [(30.0, 5), (60.0, 7)])
def test_disambiguate_takes_the_confirmed_candidate_near_a_recent_rotation(prior_turn_deg, expected):
    """A prior rotation within 45 deg of a depth-confirmed candidate picks it over what the colours prefer;
    one farther from every confirmed candidate leaves the choice to the colours."""
    T0 = np.eye(4)
    Rs = octahedral_rotations()
    confirmed = (Rs[5], Rs[7])

    def depth_score(T: np.ndarray) -> float:
        return 1.0 if any(np.allclose(T[:3, :3], R) for R in confirmed) else 0.5

    def appearance(T: np.ndarray) -> float:  # the colours prefer Rs[7]
        return 0.0 if np.allclose(T[:3, :3], Rs[7]) else 1.0

    axis = np.array([1.0, 2.0, 2.0]) / 3.0
    prior = Rs[5] @ Rotation.from_rotvec(np.radians(prior_turn_deg) * axis).as_matrix()
    out = disambiguate(T0, depth_score, appearance, np.zeros(3), prior_R=prior)
    np.testing.assert_allclose(out[:3, :3], Rs[expected])


def test_disambiguate_keeps_the_centre_in_place():
    T0 = np.eye(4)
    T0[:3, 3] = [0.1, 0.0, 0.5]
    centre = np.array([0.01, 0.02, 0.0])  # off the model origin
    for S in octahedral_rotations()[:5]:
        out = disambiguate(T0, lambda T, S=S: 1.0, lambda T, S=S: 0.0 if np.allclose(T[:3, :3], S) else 1.0, centre)
        np.testing.assert_allclose(out[:3, :3] @ centre + out[:3, 3], T0[:3, :3] @ centre + T0[:3, 3], atol=1e-12)


# ------------------------------------------------------------------------------------------ colour_error

def test_colour_error_zero_for_the_same_image_a_brightness_gain_and_shading():
    rng = np.random.default_rng(0)
    img = rng.integers(40, 200, (8, 8, 3)).astype(np.float32)
    mask = np.ones((8, 8), bool)
    assert colour_error(img, img, mask) == 0.0
    shade = rng.uniform(0.5, 1.0, (8, 8, 1))  # per-pixel shading, and the dark offset scaled with it
    assert colour_error((img + 8.0) * shade - 8.0, img, mask) == pytest.approx(0.0, abs=1e-5)
    assert colour_error(img, rng.integers(40, 200, (8, 8, 3)).astype(np.float32), mask) > 0.1


def test_colour_error_by_hand():
    red = np.array([[[247, 0, 0]]], np.float32)  # + 8: (255, 8, 8), chromaticity (0.944, 0.030, 0.030)
    blue = np.array([[[0, 0, 247]]], np.float32)
    grey = np.array([[[100, 100, 100]]], np.float32)
    one = np.ones((1, 1), bool)
    assert colour_error(red, blue, one) == pytest.approx(2 * (255 - 8) / 271)
    assert colour_error(red, grey, one) == pytest.approx(abs(255 / 271 - 1 / 3) + 2 * abs(8 / 271 - 1 / 3))
    assert colour_error(grey, grey * 0.5, one) < colour_error(grey, red, one) / 10  # (near) black stays grey
    assert colour_error(red, blue, np.zeros((1, 1), bool)) == float("inf")
