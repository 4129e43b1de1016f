"""Global registration: finding the object in a depth image with no pose to start from.

The depth points inside the hand's workspace (a box in the camera frame), less their dominant plane when
it is wider than the object (a smaller one may be the object's own face), are matched to the model's
surface samples with FPFH features (open3d) and a seeded feature-matching RANSAC (tracking.runtime.ransac, numpy),
refined by point-to-plane ICP (open3d, run on one thread so that it repeats), and each candidate is scored
by depth agreement (the fraction of the model's camera-facing points that the observed depth confirms) less
the fraction the camera sees through. Every random draw comes from the ``rng`` passed in: the same depth and
seed give the same pose. Used to start the tracker without a pose and to re-initialize it when the track is
lost. Metres.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from synth_data.sensor.intrinsics import Intrinsics
from tracking.offline.metrics import re
from tracking.runtime.icp import ICPConfig, backproject, depth_agreement, facing_points, open3d_single_thread, refine
from tracking.runtime.ransac import NearGrid, apply, facing, feature_ransac, plane_ransac

_REG = o3d.pipelines.registration


@dataclass(frozen=True)
class Workspace:
    """An axis-aligned box in the camera frame (centre and half extents, metres) where the object can be."""

    centre: tuple[float, float, float]
    half_extents: tuple[float, float, float] = (0.12, 0.12, 0.12)

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Which points (N, 3) lie inside the box."""
        return np.all(np.abs(points - np.asarray(self.centre)) <= np.asarray(self.half_extents), axis=1)


@dataclass(frozen=True)
class RegistrationConfig:
    """Voxel size and RANSAC budgets; distances in metres."""

    voxel_m: float = 0.004
    ransac_iterations: int = 60_000  # 3-correspondence samples drawn per attempt, at most
    ransac_confidence: float = 0.999  # ... fewer once an all-inlier sample is this likely at the best inlier ratio
    ransac_batch: int = 1000  # samples drawn, checked and scored together (the early stop is checked per batch)
    edge_similarity: float = 0.9  # a sample's edge lengths in model and scene within this factor of each other
    mutual_filter: bool = True  # feature matches only where each is the other's nearest neighbour
    attempts: int = 5
    good_enough: float = 0.95  # stop trying once a candidate's depth agreement reaches this
    min_agreement: float = 0.3
    remove_plane: bool = True  # drop the dominant plane (palm, table, wall) before matching
    plane_iterations: int = 200  # 3-point samples of the plane RANSAC (threshold 1.5 voxels)


@dataclass
class RegistrationResult:
    """The best pose found, its depth agreement and RANSAC fitness (tracking.runtime.ransac.RansacResult)."""

    T_cam_obj: np.ndarray
    agreement: float
    fitness: float
    success: bool


def _features(pcd: o3d.geometry.PointCloud, voxel: float) -> _REG.Feature:
    """Normals and FPFH features of a down-sampled cloud."""
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel, max_nn=30))
    pcd.orient_normals_towards_camera_location(np.zeros(3))
    return _REG.compute_fpfh_feature(pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))


def seen_through(T_cam_obj: np.ndarray, points_obj: np.ndarray, normals_obj: np.ndarray, depth: np.ndarray,
                 intrinsics: Intrinsics, tolerance_m: float = 0.01) -> np.ndarray:
    """How many of the model's camera-facing points (model frame, outward normals) at each pose (..., 4, 4)
    have an observed depth more than ``tolerance_m`` beyond them: the camera sees through the object there, so
    the pose is wrong (occluders in front and missing returns do not count)."""
    p = apply(T_cam_obj, points_obj)
    z = p[..., 2]
    ok = z > 1e-3
    zs = np.where(ok, z, 1.0)
    u = np.round(intrinsics.fx * p[..., 0] / zs + intrinsics.cx).astype(np.int64)
    v = np.round(intrinsics.fy * p[..., 1] / zs + intrinsics.cy).astype(np.int64)
    ok &= (u >= 0) & (u < depth.shape[1]) & (v >= 0) & (v < depth.shape[0])
    observed = np.where(ok, depth[np.where(ok, v, 0), np.where(ok, u, 0)], 0.0)
    through = ok & (observed > 0) & (observed > z + tolerance_m)
    through &= facing(T_cam_obj, points_obj, normals_obj, np.zeros(3))
    return through.sum(axis=-1)


def planar_extent(points: np.ndarray) -> float:
    """How far (m) points (N, 3) on a plane spread: the larger of their 5-95 percentile ranges along their two
    principal axes (a square of side a: 0.9 a to 1.27 a)."""
    centred = points - points.mean(axis=0)
    proj = centred @ np.linalg.svd(centred, full_matrices=False)[2][:2].T
    lo, hi = np.percentile(proj, [5, 95], axis=0)
    return float((hi - lo).max())


def _scene_points(depth: np.ndarray, intrinsics: Intrinsics, workspace: Workspace, cfg: RegistrationConfig,
                  rng: np.random.Generator, object_size_m: float) -> np.ndarray:
    """The depth points (N, 3) inside the workspace, voxel down-sampled, less their dominant plane when it holds
    more than 30 % of them and spreads wider than the object (``object_size_m``, its bounding-box diagonal: a
    smaller plane may be one of the object's own faces); empty when fewer than 50 points were inside."""
    scene = backproject(depth, intrinsics)
    scene = scene[workspace.contains(scene)]
    if len(scene) < 50:
        return np.zeros((0, 3))
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scene)).voxel_down_sample(cfg.voxel_m)
    points = np.asarray(cloud.points)
    if cfg.remove_plane and len(points) > 200:
        _, inliers = plane_ransac(points, cfg.voxel_m * 1.5, cfg.plane_iterations, rng)
        if len(inliers) > 0.3 * len(points) and planar_extent(points[inliers]) > object_size_m:
            points = np.delete(points, inliers, axis=0)
    return points


def register(depth: np.ndarray, intrinsics: Intrinsics, points_obj: np.ndarray, normals_obj: np.ndarray,
             workspace: Workspace, cfg: RegistrationConfig = RegistrationConfig(),
             rng: np.random.Generator | None = None) -> RegistrationResult:
    """Find T_cam_obj for a model (surface samples and normals, model frame) in a full depth image; the same
    inputs and rng state give the same result."""
    rng = rng or np.random.default_rng(0)
    fail = RegistrationResult(np.eye(4), 0.0, 0.0, False)
    with open3d_single_thread():
        size = float(np.linalg.norm(np.ptp(points_obj, axis=0)))
        scene_points = _scene_points(depth, intrinsics, workspace, cfg, rng, size)
        if len(scene_points) < 30:
            return fail
        scene_pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scene_points))
        model_pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_obj))
        model_pcd.normals = o3d.utility.Vector3dVector(normals_obj)  # outward, like the scene's camera-facing ones
        model_pcd = model_pcd.voxel_down_sample(cfg.voxel_m)
        model_feat = _REG.compute_fpfh_feature(model_pcd, o3d.geometry.KDTreeSearchParamHybrid(
            radius=5 * cfg.voxel_m, max_nn=100))
        # FPFH histograms compared by Hellinger distance (Euclidean between square roots): fewer hub matches
        scene_feat = np.sqrt(np.asarray(_features(scene_pcd, cfg.voxel_m).data).T)
        model_feat = np.sqrt(np.asarray(model_feat.data).T)
        model_points, model_normals = np.asarray(model_pcd.points), np.asarray(model_pcd.normals)
        grid = NearGrid.build(scene_points, 3 * cfg.voxel_m)  # the same scene for every attempt
        icp_cfgs = (ICPConfig(max_correspondence_m=2 * cfg.voxel_m, iterations=30), ICPConfig())  # coarse, then fine
        best, best_rank = fail, 0.0
        for _ in range(cfg.attempts):
            result = feature_ransac(model_points, scene_points, model_feat, scene_feat, 3 * cfg.voxel_m, rng,
                                    cfg.ransac_iterations, cfg.ransac_confidence, cfg.edge_similarity,
                                    cfg.mutual_filter, cfg.ransac_batch, grid, model_normals, np.zeros(3),
                                    lambda T: seen_through(T, model_points, model_normals, depth, intrinsics))
            T = result.T
            for icp_cfg in icp_cfgs:
                pts, nrm = facing_points(points_obj, normals_obj, T)
                near = scene_points[np.linalg.norm(scene_points - T[:3, 3], axis=1) < np.ptp(points_obj, axis=0).max()]
                T = refine(near, pts, nrm, T, icp_cfg, rng).T_cam_obj
            pts, _ = facing_points(points_obj, normals_obj, T)
            score = depth_agreement(pts, depth, intrinsics)
            # ranked by agreement less the fraction the camera sees through (a pose on the hand, not the object)
            rank = score - seen_through(T, points_obj, normals_obj, depth, intrinsics) / max(len(pts), 1)
            if rank > best_rank:
                best, best_rank = RegistrationResult(T, score, float(result.fitness), score >= cfg.min_agreement), rank
            if best.agreement >= cfg.good_enough:
                break
    return best


def octahedral_rotations() -> np.ndarray:
    """The 24 rotations (24, 3, 3) that map the coordinate axes onto themselves (a cube's symmetries)."""
    from itertools import permutations, product

    out = []
    for perm in permutations(range(3)):
        for signs in product((1, -1), repeat=3):
            M = np.zeros((3, 3))
            for row, (col, sign) in enumerate(zip(perm, signs, strict=True)):
                M[row, col] = sign
            if np.linalg.det(M) > 0:
                out.append(M)
    return np.array(out)


def turned_about_centre(T_cam_obj: np.ndarray, S: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """The pose turned by S (3x3, object frame) about the object's centre, which stays where it is in the camera."""
    T = np.eye(4)
    T[:3, :3] = T_cam_obj[:3, :3] @ S
    c = np.asarray(centre, float)
    T[:3, 3] = T_cam_obj[:3, :3] @ c + T_cam_obj[:3, 3] - T[:3, :3] @ c
    return T


def colour_error(observed_rgb: np.ndarray, rendered_rgb: np.ndarray, mask: np.ndarray, dark: float = 8.0) -> float:
    """Mean absolute difference of chromaticity over a mask: each pixel's (r, g, b) divided by r + g + b, after
    ``dark`` (0-255 units) is added to every channel so that black stays defined (as grey). In [0, 4/3], inf for
    an empty mask. A brightness gain and shading (a face turned from the light) do not change it, so it compares
    what the object's colours are, not how brightly they are lit: on the cube's benchmark sequence every other
    face's rendering scores at least 1.28x the true pose's (zero-mean RGB differences, the measure before it,
    let some wrong faces score 0.90x)."""
    if not mask.any():
        return float("inf")
    a = observed_rgb[mask].astype(np.float32) + dark
    b = rendered_rgb[mask].astype(np.float32) + dark
    return float(np.abs(a / a.sum(1, keepdims=True) - b / b.sum(1, keepdims=True)).sum(1).mean())


def visible_mask(rendered_mask: np.ndarray, rendered_depth: np.ndarray, observed_depth: np.ndarray,
                 tolerance_m: float = 0.01, min_fraction: float = 0.2) -> np.ndarray:
    """The rendered object's pixels where the observed depth lies within ``tolerance_m`` of the rendering (not
    hidden by a finger in front, not a hole), so that a colour comparison sees the object and not its occluders;
    the whole rendered mask when fewer than ``min_fraction`` of its pixels are visible."""
    visible = rendered_mask & (observed_depth > 0) & (np.abs(observed_depth - rendered_depth) < tolerance_m)
    return visible if visible.sum() >= min_fraction * rendered_mask.sum() else rendered_mask


def disambiguate(T_cam_obj: np.ndarray, depth_score: Callable[[np.ndarray], float],
                 appearance: Callable[[np.ndarray], float], centre_obj: np.ndarray,
                 keep_fraction: float = 0.85, prior_R: np.ndarray | None = None) -> np.ndarray:
    """Among the pose and its 24 axis-permuting rotations about the object's centre, those the depth confirms
    almost as well as the best (``depth_score`` at least ``keep_fraction`` of the best): the one within 45 deg
    of ``prior_R`` (a rotation the object had a moment ago) where one is (the 24 lie at least 90 deg apart, so at
    most one is), else the one that looks most like the image (``appearance``: lower is better). Resolves what
    depth alone cannot: a cube's faces, a box's ends."""
    candidates = [turned_about_centre(T_cam_obj, S, centre_obj) for S in octahedral_rotations()]
    scores = np.array([depth_score(T) for T in candidates])
    good = [T for T, s in zip(candidates, scores, strict=True) if s >= keep_fraction * scores.max()]
    if prior_R is not None:
        near = [T for T in good if re(prior_R, T[:3, :3]) <= 45.0]
        if near:
            return near[0]
    return min(good, key=appearance)
