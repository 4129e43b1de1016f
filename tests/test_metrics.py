"""Each metric against a number worked out by hand."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tracking.offline import metrics


def pose(R=None, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = t
    return T


def rot(axis: str, deg: float) -> np.ndarray:
    return Rotation.from_euler(axis, deg, degrees=True).as_matrix()


PTS3 = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.05, 0.02]])


def test_add_of_a_1cm_translation_is_1cm():
    T_gt = pose(t=(0.0, 0.0, 0.5))
    T_est = pose(t=(0.01, 0.0, 0.5))
    assert metrics.add(T_est, T_gt, PTS3) == pytest.approx(0.01)


def test_adi_nearest_neighbour_by_hand():
    # points 0 and 1 cm on x; the estimate shifts them +1 cm: gt point 0 is 1 cm from its nearest
    # estimated point, gt point 1 cm coincides with one -> mean 0.5 cm; ADD stays 1 cm.
    pts = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]])
    T_est = pose(t=(0.01, 0.0, 0.0))
    assert metrics.adi(T_est, np.eye(4), pts) == pytest.approx(0.005)
    assert metrics.add(T_est, np.eye(4), pts) == pytest.approx(0.01)


def test_symmetric_object_rotated_half_turn_has_adi_zero_but_add_positive():
    pts = np.array([[0.1, 0.0, 0.0], [-0.1, 0.0, 0.0], [0.0, 0.05, 0.0], [0.0, -0.05, 0.0]])
    T_est = pose(rot("z", 180.0), (0.0, 0.0, 0.4))
    T_gt = pose(t=(0.0, 0.0, 0.4))
    assert metrics.adi(T_est, T_gt, pts) == pytest.approx(0.0, abs=1e-12)
    # each point moves to its mirror: distances 0.2, 0.2, 0.1, 0.1 -> mean 0.15
    assert metrics.add(T_est, T_gt, pts) == pytest.approx(0.15)


def test_rotation_error_is_the_geodesic_angle_in_degrees():
    R_gt = rot("x", 40.0)
    assert metrics.rotation_error_deg(pose(R_gt @ rot("y", 90.0)), pose(R_gt)) == pytest.approx(90.0)
    assert metrics.rotation_error_deg(rot("z", 30.0), np.eye(3)) == pytest.approx(30.0)
    assert metrics.rotation_error_deg(rot("z", 180.0), np.eye(3)) == pytest.approx(180.0)
    assert metrics.rotation_error_deg(rot("z", -170.0), rot("z", 170.0)) == pytest.approx(20.0)


def test_re_by_hand_as_bop_toolkit_defines_it():
    # re = arccos((trace(R_est inv(R_gt)) - 1) / 2): Rz(90) against I: trace = 0 + 0 + 1 = 1 -> cos 0 -> 90 deg
    assert metrics.re(rot("z", 90.0), np.eye(3)) == pytest.approx(90.0, abs=1e-12)
    # Rz(60) against Rz(-60): R_est inv(R_gt) = Rz(120), trace = 1 + 2 cos 120 = 0 -> cos -1/2 -> 120 deg
    assert metrics.re(rot("z", 60.0), rot("z", -60.0)) == pytest.approx(120.0, abs=1e-9)


def test_re_on_a_slightly_non_orthonormal_stored_matrix():
    # A stored annotation R_gt = diag(1, 1, 1.01) (|R R^T - I| = 0.0201, as far off as real LM-O matrices go) and
    # the estimate R_est = I. bop_toolkit does not project R_gt: inv(R_gt) = diag(1, 1, 1/1.01), so
    # trace = 2 + 0.990099 = 2.990099, cos = (2.990099 - 1) / 2 = 0.9950495, arccos -> 5.7035 deg.
    # Projected onto SO(3) first, R_gt would be I and the error 0 deg.
    R_gt = np.diag([1.0, 1.0, 1.01])
    assert metrics.re(np.eye(3), R_gt) == pytest.approx(5.7034977, abs=1e-6)
    assert metrics.rotation_error_deg(pose(np.eye(3)), pose(R_gt)) == pytest.approx(5.7034977, abs=1e-6)
    # a uniform scale s = 1.005: trace(inv) = 3 / 1.005 = 2.985075, cos = 0.9925373 -> 7.0042 deg
    assert metrics.re(np.eye(3), 1.005 * np.eye(3)) == pytest.approx(7.0041540, abs=1e-6)
    # s = 0.99: cos = (3 / 0.99 - 1) / 2 = 1.01515 is clipped to 1 -> 0 deg (bop_toolkit clips the same way)
    assert metrics.re(np.eye(3), 0.99 * np.eye(3)) == 0.0
    # inv, not the transpose: with R_gt^T = diag(1, 1, 1.01) the trace would be 3.01, cos 1.005, clipped: 0 deg


def test_te_is_euclidean():
    # (3, 4, 0) mm apart -> 5 mm; units are the caller's (metres here)
    assert metrics.te(np.array([0.003, 0.004, 1.0]), np.array([0.0, 0.0, 1.0])) == pytest.approx(0.005)
    assert metrics.te(np.array([[1.0], [2.0], [2.0]]), np.zeros(3)) == pytest.approx(3.0)


def test_add_and_adi_over_a_box_s_vertices_by_hand():
    # BOP scores over the model's vertices: a 40 x 60 x 80 mm box has 8, all at sqrt(20^2 + 30^2) = 36.056 mm from
    # its z axis; 7 deg about z moves each by the chord 2 r sin(3.5 deg) = 4.40227 mm, so ADD = 4.40227 mm.
    v = np.array([[x, y, z] for x in (-0.02, 0.02) for y in (-0.03, 0.03) for z in (-0.04, 0.04)])
    T_gt = pose(t=(0.0, 0.0, 0.5))
    T_est = pose(rot("z", 7.0), (0.0, 0.0, 0.5))
    assert metrics.add(T_est, T_gt, v) == pytest.approx(2 * np.sqrt(0.02**2 + 0.03**2) * np.sin(np.radians(3.5)))
    # ADI: each true vertex's nearest estimated vertex is its own moved copy (4.4 mm; the next is 40 mm away)
    assert metrics.adi(T_est, T_gt, v) == pytest.approx(metrics.add(T_est, T_gt, v))
    # a half turn about z maps the vertex set onto itself: ADI 0, ADD = mean distance to the mirror 2 r = 72.1 mm
    T_half = pose(rot("z", 180.0), (0.0, 0.0, 0.5))
    assert metrics.adi(T_half, T_gt, v) == pytest.approx(0.0, abs=1e-12)
    assert metrics.add(T_half, T_gt, v) == pytest.approx(2 * np.sqrt(0.02**2 + 0.03**2))


def test_vocap_auc_of_a_hand_made_error_list():
    # errors 1, 2, 5 cm and one over 10 cm (a failure) of n = 4: accuracy 1/4, 2/4, 3/4 at 1, 2, 5 cm;
    # the toolbox sums width x accuracy at each step's right end: .01*.25 + .01*.5 + .03*.75 + .05*.75
    # = 0.0675, over 0.1 m -> 67.5 %.
    assert metrics.vocap_auc([0.05, 0.2, 0.01, 0.02]) == pytest.approx(67.5)


def test_vocap_auc_edge_cases_as_the_toolbox():
    assert metrics.vocap_auc([0.0, 0.0, 0.0]) == pytest.approx(100.0)
    assert metrics.vocap_auc([]) == 0.0
    assert metrics.vocap_auc([0.2, np.inf, np.nan]) == 0.0
    # duplicates: the first of equal errors carries the step (accuracy 1/2): .01*.5 + .09*1 = .095 -> 95
    assert metrics.vocap_auc([0.01, 0.01]) == pytest.approx(95.0)
    # five frames all 5 mm off: .005*.2 + .095*1 = .096 -> 96
    assert metrics.vocap_auc([0.005] * 5) == pytest.approx(96.0)


def test_accuracy_curve_pads_with_zero_and_the_threshold():
    x, y = metrics.accuracy_curve([0.05, 0.2, 0.01, 0.02], 0.1)
    np.testing.assert_allclose(x, [0.0, 0.01, 0.02, 0.05, 0.1])
    np.testing.assert_allclose(y, [0.0, 0.25, 0.5, 0.75, 0.75])


def test_fraction_within_2deg_2mm():
    r = [1.0, 3.0, 1.0, np.nan]
    t = [0.001, 0.001, 0.003, 0.001]
    assert metrics.fraction_within(r, t) == pytest.approx(0.25)


def test_mssd_translation_rotation_and_symmetries():
    pts = np.array([[0.1, 0.0, 0.0], [0.0, 0.1, 0.0], [-0.1, 0.0, 0.0], [0.0, -0.1, 0.0]])
    ident = [np.eye(4)]
    assert metrics.mssd(pose(t=(0, 0.01, 0)), np.eye(4), pts, ident) == pytest.approx(0.01)
    # 90 deg about z moves every point at radius 0.1 by a chord of 0.1 * sqrt(2)
    T_est = pose(rot("z", 90.0))
    assert metrics.mssd(T_est, np.eye(4), pts, ident) == pytest.approx(0.1 * np.sqrt(2))
    syms = metrics.symmetry_transforms([pose(rot("z", 90.0))])
    assert metrics.mssd(T_est, np.eye(4), pts, syms) == pytest.approx(0.0, abs=1e-12)


def test_continuous_symmetry_is_discretised_as_bop():
    syms = metrics.symmetry_transforms([], [(np.array([0.0, 0.0, 2.0]), np.zeros(3))])
    assert len(syms) == int(np.ceil(np.pi / 0.01)) == 315
    np.testing.assert_allclose(syms[0], np.eye(4))
    # a 37 deg turn about the axis is within half a step (1.143 deg / 2) of a symmetry:
    # chord at radius 0.1 m below 2 * 0.1 * sin(0.58 deg / 2) = 1.0 mm
    pts = np.array([[0.1, 0.0, 0.0], [0.0, 0.1, 0.05], [-0.1, 0.0, -0.05]])
    T_est = pose(rot("z", 37.0))
    assert metrics.mssd(T_est, np.eye(4), pts, syms) < 0.001
    assert metrics.add(T_est, np.eye(4), pts) > 0.05
    both = metrics.symmetry_transforms([pose(rot("x", 180.0))], [(np.array([0, 0, 1.0]), np.zeros(3))])
    assert len(both) == 2 * 315


def test_mspd_of_a_1cm_shift_at_1m_with_500px_focal_is_5px():
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    pts = np.array([[0.0, 0.0, 0.0], [0.02, 0.01, 0.0]])
    T_gt = pose(t=(0.0, 0.0, 1.0))
    T_est = pose(t=(0.01, 0.0, 1.0))
    assert metrics.mspd(T_est, T_gt, K, pts, [np.eye(4)]) == pytest.approx(5.0)


def test_mssd_recall_over_bop_thresholds():
    # errors / diameter = 0.04, 0.12, 0.6: below 10, 8 and 0 of the 10 thresholds -> (1 + 0.8 + 0) / 3
    assert metrics.mssd_recall([0.004, 0.012, 0.06], 0.1) == pytest.approx(0.6)
    assert metrics.mssd_recall([np.inf, np.nan], 0.1) == 0.0


def test_mspd_recall_normalised_by_image_width():
    assert metrics.mspd_recall([4.0, 12.0, 60.0], 640) == pytest.approx(0.6)
    # at 1280 px the errors count half: 2, 6, 30 px -> 10, 9 and 4 of 10 thresholds
    assert metrics.mspd_recall([4.0, 12.0, 60.0], 1280) == pytest.approx((1.0 + 0.9 + 0.4) / 3)
