"""runtime.faces: which turns leave an object's depth image as it is, and the face check that catches a track on
the wrong face of a cube."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tracking.runtime.faces import FaceCheck, depth_ambiguous_rotations
from tracking.runtime.registration import turned_about_centre
from tracking.runtime.tracker import TrackerConfig

TOLERANCE = TrackerConfig().face_ambiguity_m


def box_samples(extents, n: int = 2500, seed: int = 0) -> np.ndarray:
    """n points uniform on the surface of an axis-aligned box (extents m) centred at the origin."""
    rng = np.random.default_rng(seed)
    e = np.asarray(extents, float)
    areas = np.array([e[1] * e[2], e[0] * e[2], e[0] * e[1]] * 2)
    faces = rng.choice(6, n, p=areas / areas.sum())
    pts = (rng.random((n, 3)) - 0.5) * e
    axis = faces % 3
    pts[np.arange(n), axis] = np.where(faces < 3, 0.5, -0.5) * e[axis]
    return pts


@pytest.mark.parametrize("extents,expected", [((0.05, 0.05, 0.05), 23), ((0.07, 0.05, 0.03), 3),
                                              ((0.05, 0.05, 0.03), 7)])
def test_a_cube_a_box_and_a_square_prism_are_the_same_under_their_symmetries(extents, expected, cube):
    found = depth_ambiguous_rotations(box_samples(extents), np.zeros(3), TOLERANCE)
    assert len(found) == expected
    for S in found:  # each maps the box onto itself: its extents permuted among equal ones
        np.testing.assert_allclose(np.abs(S) @ np.asarray(extents), extents, atol=1e-12)


def test_the_builtin_cube_has_23_and_a_shifted_centre_none(cube):
    pts, _ = cube.surface_samples(2500, seed=0)
    centre = cube.bounding_sphere[0]
    assert len(depth_ambiguous_rotations(pts, centre, TOLERANCE)) == 23
    # about a point off every symmetry axis of the cube, no turn maps it onto itself
    assert depth_ambiguous_rotations(pts, centre + [0.01, 0.005, 0.0], TOLERANCE) == []


def test_turned_about_centre_keeps_the_centre():
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix()
    T[:3, 3] = [0.1, -0.05, 0.4]
    c = np.array([0.01, 0.02, -0.01])
    S = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    T2 = turned_about_centre(T, S, c)
    np.testing.assert_allclose(T2[:3, :3] @ c + T2[:3, 3], T[:3, :3] @ c + T[:3, 3], atol=1e-12)
    np.testing.assert_allclose(T2[:3, :3], T[:3, :3] @ S, atol=1e-12)


def test_face_check_goes_round_the_alternatives_and_turns_only_on_confirmed_wins():
    alts = [np.eye(3) * k for k in (1.0, 2.0, 3.0)]  # stand-ins: only their identity matters here
    check = FaceCheck(alts, every=2, ratio=0.8, confirm=2)
    asked = []
    for _ in range(6):  # every second frame, each alternative in turn; losing moves on
        S = check.due()
        if S is not None:
            asked.append(float(S[0, 0]))
            assert check.judge(1.0, 0.9) is False  # 0.9 is not below 0.8 x 1.0
    assert asked == [1.0, 2.0, 3.0]
    assert check.due() is None
    S = check.due()
    assert float(S[0, 0]) == 1.0 and check.judge(1.0, 0.5) is False  # a first win ...
    S = check.due()  # ... is checked again on the very next frame, the same alternative
    assert S is not None and float(S[0, 0]) == 1.0
    assert check.judge(1.0, 0.5) is True  # the second win in a row turns the track
    assert check.wins == 0  # and the count starts over
    with pytest.raises(ValueError, match="ratio"):
        FaceCheck(alts, every=2, ratio=1.5, confirm=2)
