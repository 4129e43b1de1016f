"""runtime.motion: the rotation angle and the track's turn rate over a window of poses."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tracking.offline.metrics import re
from tracking.runtime.motion import MotionWindow


def pose(rotvec) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    return T


@pytest.mark.parametrize("angle", [0.0, 0.3, 1.0, 3.0, math.pi])
def test_the_turn_rate_is_the_geodesic_angle_over_the_time(angle):
    axis = np.array([0.6, 0.0, 0.8])
    R_a = Rotation.from_rotvec([0.2, -0.4, 0.1]).as_matrix()
    T_a, T_b = np.eye(4), np.eye(4)
    T_a[:3, :3], T_b[:3, :3] = R_a, R_a @ Rotation.from_rotvec(angle * axis).as_matrix()
    window = MotionWindow(2)
    window.push(0.0, T_a)
    assert window.push(0.5, T_b) == pytest.approx(angle / 0.5, abs=1e-6)


def test_turn_rate_is_measured_from_the_oldest_pose_of_the_window():
    window = MotionWindow(4)
    axis = np.array([0.0, 0.0, 1.0])
    assert window.push(0.0, pose(0.0 * axis)) == 0.0
    rates = [window.push(k / 60, pose(0.05 * k * axis)) for k in range(1, 8)]  # 3 rad/s
    assert rates == pytest.approx([0.0] * 2 + [3.0] * 5)  # nothing until the window holds its 4 poses
    t_old, T_old = window.oldest()
    assert t_old == pytest.approx(4 / 60) and re(T_old[:3, :3], pose(0.2 * axis)[:3, :3]) < 1e-6
    rate = window.push(8 / 60, pose(0.85 * axis))  # a 0.5 rad jump: the window holds frames 5-8
    assert rate == pytest.approx((0.85 - 0.25) / (3 / 60))
    assert window.oldest()[0] == pytest.approx(5 / 60)

def test_clear_and_a_repeated_time_give_no_rate():
    window = MotionWindow(2)
    window.push(1.0, pose([0.0, 0.0, 0.0]))
    assert window.push(1.0, pose([0.0, 1.0, 0.0])) == 0.0  # no time has passed
    assert window.push(1.5, pose([0.0, 1.5, 0.0])) == pytest.approx(0.5 / 0.5)
    window.clear()
    assert window.oldest() is None
    assert window.push(2.0, pose([0.0, 0.0, 1.0])) == 0.0
    with pytest.raises(ValueError, match="at least 2"):
        MotionWindow(1)
