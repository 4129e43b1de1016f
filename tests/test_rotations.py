"""Hand-worked numbers for control.core.rotations and the ModeAction vocabulary."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from control.core.rotations import (
    R_x,
    R_z,
    angle_of_chord,
    chord_of_angle,
    dist_R,
    geodesic_angle,
    rotvec_between,
    wrap_angle,
)
from hand.modelq.modes import ModeAction


def test_wrap_angle_hand_values():
    assert wrap_angle(math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)  # half-open (-pi, pi]
    assert wrap_angle(1.5 * math.pi) == pytest.approx(-0.5 * math.pi)
    assert wrap_angle(7.0) == pytest.approx(7.0 - 2 * math.pi)
    np.testing.assert_allclose(wrap_angle(np.array([0.1, -3.5])), [0.1, -3.5 + 2 * math.pi])


def test_elementary_rotations_map_axes():
    np.testing.assert_allclose(R_x(math.pi / 2) @ [0, 1, 0], [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(R_z(math.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    for a in (0.3, -2.0):
        np.testing.assert_allclose(R_x(a), Rotation.from_euler("x", a).as_matrix(), atol=1e-15)
        np.testing.assert_allclose(R_z(a), Rotation.from_euler("z", a).as_matrix(), atol=1e-15)
    assert R_z(np.array([0.1, 0.2])).shape == (2, 3, 3)


def test_geodesic_angle_hand_values():
    assert geodesic_angle(np.eye(3), R_x(0.3)) == pytest.approx(0.3, abs=1e-15)
    # z turns of +3 and -3 rad are 2 pi - 6 = 0.28319 rad apart the short way
    assert geodesic_angle(R_z(3.0), R_z(-3.0)) == pytest.approx(2 * math.pi - 6.0, abs=1e-12)
    assert geodesic_angle(np.eye(3), R_z(1e-10)) == pytest.approx(1e-10, rel=1e-6)  # accurate near zero
    np.testing.assert_allclose(geodesic_angle(np.stack([np.eye(3)] * 2), np.stack([R_x(0.1), R_z(0.2)])),
                               [0.1, 0.2], atol=1e-15)


def test_dist_R_is_wrapped_rpy_norm():
    assert dist_R(np.eye(3), R_z(3.0)) == pytest.approx(3.0)
    assert dist_R(R_z(3.0), R_z(-3.0)) == pytest.approx(2 * math.pi - 6.0, abs=1e-12)  # wrapped
    R = Rotation.from_euler("xyz", [0.1, 0.2, -0.2]).as_matrix()
    assert dist_R(np.eye(3), R) == pytest.approx(0.3)  # sqrt(0.01 + 0.04 + 0.04)


def test_chord_roundtrip_and_values():
    assert chord_of_angle(math.pi) == pytest.approx(2 * math.sqrt(2))
    assert np.linalg.norm(np.eye(3) - R_x(0.7)) == pytest.approx(chord_of_angle(0.7))
    assert angle_of_chord(chord_of_angle(0.2)) == pytest.approx(0.2)


def test_rotvec_between_is_extrinsic():
    R0 = Rotation.from_euler("xyz", [0.3, -0.2, 1.0]).as_matrix()
    np.testing.assert_allclose(rotvec_between(R0, R_x(0.25) @ R0), [0.25, 0, 0], atol=1e-12)


def test_mode_action_vocabulary():
    a = ModeAction("rot_x", 0.1)
    assert (a.mode, a.step, a.axis, a.is_rotation) == ("rot_x", 0.1, 0, True)
    assert ModeAction("trans_y", -0.002).axis == 1
    with pytest.raises(ValueError, match="cannot translate along x"):
        ModeAction("trans_x", 0.001)
    with pytest.raises(ValueError, match="cannot translate along x"):
        ModeAction("rot_y", 0.1)
    with pytest.raises(ValueError, match="finite"):
        ModeAction("rot_z", math.nan)
