"""The small rotation helpers of synth_data.vec3 against scipy, and the clutter placements built on them."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from synth_data.scene import clutter
from synth_data.vec3 import cross3, norm3, random_rotation, rotvec_matrix


@pytest.mark.parametrize("scale", [1e-9, 1e-5, 1e-3, 0.3, 3.0])
def test_rotvec_matrix_is_scipys_rotation(scale):
    rng = np.random.default_rng(0)
    for _ in range(200):
        v = rng.standard_normal(3) * scale
        assert np.abs(rotvec_matrix(v) - Rotation.from_rotvec(v).as_matrix()).max() < 1e-14


def test_rotvec_matrix_hand_value():
    R = rotvec_matrix(np.array([0.0, 0.0, np.pi / 2]))  # a quarter turn about z takes x to y
    assert np.allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-15) and np.allclose(R @ [0, 0, 1], [0, 0, 1])


def test_random_rotation_is_scipys_for_the_same_draws():
    for seed in range(300):
        a = random_rotation(np.random.default_rng(seed))
        b = Rotation.random(random_state=np.random.default_rng(seed)).as_matrix()
        assert np.abs(a - b).max() < 1e-14
    # and uniform: the mean of the matrices of many draws is near zero
    rng = np.random.default_rng(1)
    assert np.abs(np.mean([random_rotation(rng) for _ in range(4000)], axis=0)).max() < 0.05


def test_cross3_and_norm3_are_numpys():
    rng = np.random.default_rng(2)
    a, b = rng.standard_normal(3), rng.standard_normal(3)
    assert np.array_equal(cross3(a, b), np.cross(a, b))
    assert norm3(a) == pytest.approx(np.linalg.norm(a), rel=1e-15)


def test_a_placed_finger_pad_touches_the_bounding_sphere_facing_its_centre():
    rng = np.random.default_rng(3)
    centre, radius = np.array([0.02, -0.01, 0.5]), 0.04
    for _ in range(200):
        T = clutter.place_finger(centre, radius, rng)
        R = T[:3, :3]
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.linalg.det(R) == pytest.approx(1.0)
        pad = T[:3, 3] - R[:, 0] * clutter.FINGER_THICKNESS_M / 2  # the pad face's centre
        reach = np.linalg.norm(pad - centre)
        assert 0.75 * radius - 1e-12 <= reach <= radius + 1e-12
        # the pad's normal (-x) faces the centre, the link leaving at atan(0.4) from the tangent plane
        assert -R[:, 0] @ (centre - pad) / reach == pytest.approx(np.cos(np.arctan(0.4)))
        assert R[:, 2] @ (pad - centre) > 0  # the link leaves outward


def test_a_background_plane_faces_the_camera_behind_the_object_tilted_as_documented():
    rng = np.random.default_rng(4)
    tilts = []
    for _ in range(2000):
        T = clutter.background_pose(0.5, rng)
        assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12) and np.linalg.det(T[:3, :3]) > 0
        assert T[2, 2] < 0 and 0.54 <= T[2, 3] <= 1.1  # its normal toward the camera, 4-60 cm behind
        tilts.append(np.degrees(np.arccos(-T[2, 2])))
    # 35 deg x uniform x |2 normals| / sqrt 2: mean 35 x 0.5 x 0.886 = 15.5 deg (standard error 0.3)
    assert np.mean(tilts) == pytest.approx(15.5, abs=1.2)
