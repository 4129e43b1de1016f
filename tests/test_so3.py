"""qgait.so3: the numpy rotation helpers per-frame paths use agree with scipy's Rotation and Slerp."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from qgait.so3 import exp_so3, log_so3, slerp


@pytest.mark.parametrize("angle", [0.0, 1e-9, 0.3, 2.0, np.pi - 1e-3])
def test_exp_and_log_agree_with_scipy(angle: float) -> None:
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    w = angle * axis
    R = exp_so3(w)
    assert np.allclose(R, Rotation.from_rotvec(w).as_matrix(), atol=1e-12)
    assert np.allclose(log_so3(R), w, atol=1e-9)


def test_slerp_matches_scipy_between_random_rotations() -> None:
    rng = np.random.default_rng(4)
    Rs = Rotation.random(40, rng=rng).as_matrix()
    for A, B in zip(Rs[::2], Rs[1::2], strict=True):
        ref = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([A, B])))
        for s in (0.0, 0.25, 0.5, 0.9, 1.0):
            assert np.allclose(slerp(A, B, s), ref([s]).as_matrix()[0], atol=1e-9)


def test_slerp_about_one_axis_turns_by_the_fraction_of_the_angle() -> None:
    A = Rotation.from_euler("xyz", [10, -20, 30], degrees=True).as_matrix()
    B = Rotation.from_rotvec([0.0, 0.0, 1.2]).as_matrix() @ A
    mid = slerp(A, B, 0.25)
    assert np.allclose(mid, Rotation.from_rotvec([0.0, 0.0, 0.3]).as_matrix() @ A, atol=1e-12)
