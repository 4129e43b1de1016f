"""runtime.ransac: seeded plane and feature-matching RANSACs, Kabsch, the edge-length check, the near-point grid."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tracking.runtime.ransac import (
    NearGrid,
    apply,
    edge_lengths_agree,
    facing,
    feature_ransac,
    fit_plane,
    kabsch,
    match_features,
    plane_ransac,
    refit,
    required_iterations,
)


def rigid(rotvec, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


# ------------------------------------------------------------------------------------------ plane

def test_fit_plane_by_hand():
    pts = np.array([[0.0, 0.0, 2.0], [1.0, 0.0, 2.0], [0.0, 1.0, 2.0], [1.0, 1.0, 2.0]])  # z = 2
    plane = fit_plane(pts)
    plane *= np.sign(plane[2])
    np.testing.assert_allclose(plane, [0.0, 0.0, 1.0, -2.0], atol=1e-12)


def wall_and_clutter(rng: np.random.Generator) -> tuple[np.ndarray, int]:
    """600 points on the plane x + y + z = 1 (1 mm noise) and 300 scattered within 0.5 m of it."""
    uv = rng.uniform(-0.5, 0.5, (600, 2))
    e1, e2 = np.array([1.0, -1.0, 0.0]) / np.sqrt(2), np.array([1.0, 1.0, -2.0]) / np.sqrt(6)
    n = np.ones(3) / np.sqrt(3)
    wall = uv[:, :1] * e1 + uv[:, 1:] * e2 + n / np.sqrt(3) + rng.normal(0, 0.001, (600, 1)) * n
    clutter = rng.uniform(-0.5, 0.5, (300, 3)) + n / np.sqrt(3) + 0.1 * n  # mostly off the wall
    return np.concatenate([wall, clutter]), 600


def test_plane_ransac_finds_the_wall_and_repeats_under_a_seed():
    points, n_wall = wall_and_clutter(np.random.default_rng(0))
    plane, inliers = plane_ransac(points, 0.006, 200, np.random.default_rng(5))
    plane *= np.sign(plane[0])
    np.testing.assert_allclose(plane[:3], np.ones(3) / np.sqrt(3), atol=0.01)
    assert plane[3] == pytest.approx(-1 / np.sqrt(3), abs=0.002)
    assert np.isin(np.arange(n_wall), inliers).all()  # every wall point (noise 1 mm, threshold 6 mm)
    assert (inliers >= n_wall).sum() < 30  # and few clutter points (those that happen to lie within 6 mm)
    again = plane_ransac(points, 0.006, 200, np.random.default_rng(5))
    np.testing.assert_array_equal(again[1], inliers)
    np.testing.assert_array_equal(again[0] * np.sign(again[0][0]), plane)


def test_plane_ransac_with_too_few_or_degenerate_points():
    plane, inliers = plane_ransac(np.zeros((2, 3)), 0.01, 10, np.random.default_rng(0))
    assert len(inliers) == 0 and not plane.any()
    plane, inliers = plane_ransac(np.zeros((50, 3)), 0.01, 10, np.random.default_rng(0))  # every sample collinear
    assert len(inliers) == 0


# ------------------------------------------------------------------------------------------ kabsch

def test_kabsch_recovers_transforms_in_a_batch():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(2, 6, 3))
    Ts = np.stack([rigid([0.3, -1.2, 0.5], [0.1, 0.2, 0.3]), rigid([2.5, 0.0, 0.4], [-1.0, 0.0, 2.0])])
    dst = np.stack([apply(Ts[k], src[k]) for k in range(2)])
    np.testing.assert_allclose(kabsch(src, dst), Ts, atol=1e-10)


def test_kabsch_gives_a_proper_rotation_for_mirrored_points():
    src = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    dst = src * [1, 1, -1]  # a reflection: no rotation maps one onto the other
    T = kabsch(src, dst)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)


def test_edge_lengths_agree_by_hand():
    tri = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    scaled = tri * 1.05  # every edge 5 % longer: within 0.9
    stretched = tri * [1.2, 1.0, 1.0]  # one edge 20 % longer (ratio 0.83), the hypotenuse 1.56 vs 1.41 (0.905)
    assert edge_lengths_agree(np.stack([tri, tri, tri]), np.stack([scaled, stretched, tri * 2]), 0.9).tolist() == [
        True, False, False]
    assert edge_lengths_agree(tri[None], stretched[None], 0.8).tolist() == [True]


# ------------------------------------------------------------------------------------------ matching

def test_match_features_mutual_and_one_way():
    src = np.array([[0.0, 0.0], [1.0, 0.0], [1.1, 0.0]])
    dst = np.array([[0.05, 0.0], [1.04, 0.0], [1.2, 0.0]])
    one_way = match_features(src, dst, mutual=False)  # each destination feature to its nearest source feature
    np.testing.assert_array_equal(one_way, [[0, 0], [1, 1], [2, 2]])
    both = match_features(src, dst, mutual=True, min_mutual=1)
    np.testing.assert_array_equal(both, [[0, 0], [1, 1]])  # source 2's nearest destination is 1, not 2
    # fewer mutual matches than min_mutual: all the one-way ones
    np.testing.assert_array_equal(match_features(src, dst, mutual=True, min_mutual=3), one_way)
    assert match_features(src, np.zeros((0, 2))).shape == (0, 2)


def test_near_grid_against_exact_distances():
    rng = np.random.default_rng(2)
    pts = rng.uniform(0, 0.1, (200, 3))
    grid = NearGrid.build(pts, 0.012)
    q = rng.uniform(-0.05, 0.15, (5000, 3))
    d = np.min(np.linalg.norm(q[:, None] - pts[None], axis=-1), axis=1)
    got = grid.contains(q)
    slack = grid.cell_m * np.sqrt(3) / 2  # a query point is at most half a cell diagonal from its cell's centre
    assert got[d < 0.012 - slack].all()
    assert not got[d > 0.012 + slack].any()
    assert got.any() and not got.all()
    assert grid.contains(q.reshape(50, 100, 3)).shape == (50, 100)


def test_near_grid_coarsens_to_its_cell_budget():
    pts = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])  # a 1 m box: 0.004 m cells would be 16 million
    grid = NearGrid.build(pts, 0.012, max_cells=100_000)
    assert grid.cell_m > 0.004 and np.prod(grid.shape) <= 1.2 * 100_000  # (a cell more on each side)
    assert grid.contains(np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.5, 0.5, 0.5]])).tolist() == [True, True, False]


def test_facing_by_hand():
    src = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    normals = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]])  # toward the camera, away from it
    at_half_metre = rigid([0.0, 0.0, 0.0], [0.0, 0.0, 0.5])
    flipped = rigid([np.pi, 0.0, 0.0], [0.0, 0.0, 0.5])  # half a turn about x swaps them
    got = facing(np.stack([at_half_metre, flipped]), src, normals, np.zeros(3))
    assert got.tolist() == [[True, False], [False, True]]


def test_required_iterations_by_hand():
    # fitness 0.5, 3 points: p = 1/8; log(0.001) / log(7/8) = 51.7
    assert required_iterations(0.5, 0.999) == pytest.approx(np.log(0.001) / np.log(0.875))
    assert required_iterations(0.0, 0.999) == float("inf")
    assert required_iterations(1.0, 0.999) == 1.0


# ------------------------------------------------------------------------------------------ feature RANSAC

def matched_clouds(seed: int, outliers: float) -> tuple[np.ndarray, ...]:
    """400 source points, their images under T_true plus 0.5 mm noise, and 8-D features equal for true pairs
    except for a fraction ``outliers`` of the destination whose features are shuffled."""
    rng = np.random.default_rng(seed)
    src = rng.uniform(-0.05, 0.05, (400, 3))
    T_true = rigid([0.4, -0.9, 1.3], [0.02, -0.01, 0.5])
    dst = apply(T_true, src) + rng.normal(0, 0.0005, src.shape)
    feat = rng.normal(size=(400, 8))
    dst_feat = feat.copy()
    bad = rng.choice(400, int(outliers * 400), replace=False)
    dst_feat[bad] = dst_feat[rng.permutation(bad)]
    return src, dst, feat, dst_feat, T_true


@pytest.mark.parametrize("outliers", [0.0, 0.7])
def test_feature_ransac_recovers_the_transform(outliers):
    src, dst, feat, dst_feat, T_true = matched_clouds(3, outliers)
    found = feature_ransac(src, dst, feat, dst_feat, 0.005, np.random.default_rng(0), batch=500)
    assert found.fitness > 0.99 and found.rmse < 0.0015
    assert np.degrees(Rotation.from_matrix(found.T[:3, :3] @ T_true[:3, :3].T).magnitude()) < 0.2
    np.testing.assert_allclose(found.T[:3, 3], T_true[:3, 3], atol=0.0005)
    assert found.iterations == 500  # confident after one batch at fitness near 1


def test_feature_ransac_repeats_under_a_seed():
    src, dst, feat, dst_feat, T_true = matched_clouds(4, 0.8)
    runs = [feature_ransac(src, dst, feat, dst_feat, 0.005, np.random.default_rng(s), batch=200) for s in (7, 7, 8)]
    np.testing.assert_array_equal(runs[0].T, runs[1].T)
    assert runs[0].iterations == runs[1].iterations
    for run in (runs[0], runs[2]):  # another seed draws other samples and lands as well
        assert run.fitness > 0.99
        np.testing.assert_allclose(run.T[:3, 3], T_true[:3, 3], atol=0.0005)


def test_feature_ransac_stops_at_the_budget_and_fails_cleanly():
    rng = np.random.default_rng(5)
    src, dst = rng.uniform(0, 0.1, (100, 3)), rng.uniform(5, 6, (100, 3))  # nothing can land near anything
    found = feature_ransac(src, dst, rng.normal(size=(100, 4)), rng.normal(size=(100, 4)), 0.005,
                           np.random.default_rng(0), max_iterations=1500, batch=400)
    assert found.iterations == 1500 and found.fitness == 0.0
    np.testing.assert_array_equal(found.T, np.eye(4))


def test_refit_moves_a_near_pose_onto_the_points():
    src, dst, _, _, T_true = matched_clouds(6, 0.0)
    T_near = rigid([0.0, 0.0, 0.02], [0.001, 0.0, 0.0]) @ T_true
    T, fitness, rmse = refit(src, dst, T_near, 0.005)
    assert fitness == 1.0 and rmse < 0.001
    np.testing.assert_allclose(T[:3, 3], T_true[:3, 3], atol=0.0003)
