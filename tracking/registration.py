"""Global registration: finding the object in a depth image with no pose to start from.

The depth points inside the hand's workspace (a box in the camera frame) are matched to the model's
surface samples with FPFH features and RANSAC (open3d), refined by point-to-plane ICP, and each
candidate is scored by depth agreement (the fraction of the model's camera-facing points that the
observed depth confirms). Used to start the tracker without a pose and to re-initialize it when the
track is lost. Metres.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from synth_data.intrinsics import Intrinsics
from tracking.icp import ICPConfig, backproject, depth_agreement, facing_points, refine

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
    """Voxel size and RANSAC budget; distances in metres."""

    voxel_m: float = 0.004
    ransac_iterations: int = 60_000
    ransac_confidence: float = 0.999
    attempts: int = 5
    good_enough: float = 0.95  # stop trying once a candidate's depth agreement reaches this
    min_agreement: float = 0.3
    remove_plane: bool = True  # drop the dominant plane (palm, table, wall) before matching


@dataclass
class RegistrationResult:
    """The best pose found, its depth agreement and ICP fitness."""

    T_cam_obj: np.ndarray
    agreement: float
    fitness: float
    success: bool


def _features(pcd: o3d.geometry.PointCloud, voxel: float) -> _REG.Feature:
    """Normals and FPFH features of a down-sampled cloud."""
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel, max_nn=30))
    pcd.orient_normals_towards_camera_location(np.zeros(3))
    return _REG.compute_fpfh_feature(pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))


def register(depth: np.ndarray, intrinsics: Intrinsics, points_obj: np.ndarray, normals_obj: np.ndarray,
             workspace: Workspace, cfg: RegistrationConfig = RegistrationConfig(),
             rng: np.random.Generator | None = None) -> RegistrationResult:
    """Find T_cam_obj for a model (surface samples and normals, model frame) in a full depth image."""
    rng = rng or np.random.default_rng(0)
    scene = backproject(depth, intrinsics)
    scene = scene[workspace.contains(scene)]
    fail = RegistrationResult(np.eye(4), 0.0, 0.0, False)
    if len(scene) < 50:
        return fail
    scene_pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scene)).voxel_down_sample(cfg.voxel_m)
    if cfg.remove_plane and len(scene_pcd.points) > 200:
        _, inliers = scene_pcd.segment_plane(cfg.voxel_m * 1.5, 3, 200)
        if len(inliers) > 0.3 * len(scene_pcd.points):
            scene_pcd = scene_pcd.select_by_index(inliers, invert=True)
    if len(scene_pcd.points) < 30:
        return fail
    model_pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_obj))
    model_pcd.normals = o3d.utility.Vector3dVector(normals_obj)  # outward, like the scene's camera-facing ones
    model_pcd = model_pcd.voxel_down_sample(cfg.voxel_m)
    model_feat = _REG.compute_fpfh_feature(model_pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * cfg.voxel_m,
                                                                                             max_nn=100))
    scene_feat = _features(scene_pcd, cfg.voxel_m)
    best = fail
    icp_cfg = ICPConfig(max_correspondence_m=2 * cfg.voxel_m, iterations=30)
    scene_points = np.asarray(scene_pcd.points)
    for _ in range(cfg.attempts):
        o3d.utility.random.seed(int(rng.integers(0, 2**31 - 1)))
        result = _REG.registration_ransac_based_on_feature_matching(
            model_pcd, scene_pcd, model_feat, scene_feat, True, 3 * cfg.voxel_m,
            _REG.TransformationEstimationPointToPoint(False), 3,
            [_REG.CorrespondenceCheckerBasedOnEdgeLength(0.9),
             _REG.CorrespondenceCheckerBasedOnDistance(3 * cfg.voxel_m)],
            _REG.RANSACConvergenceCriteria(cfg.ransac_iterations, cfg.ransac_confidence))
        T = np.asarray(result.transformation)
        for icp_round in range(2):
            pts, nrm = facing_points(points_obj, normals_obj, T)
            near = scene_points[np.linalg.norm(scene_points - T[:3, 3], axis=1) < np.ptp(points_obj, axis=0).max()]
            T = refine(near, pts, nrm, T, icp_cfg if icp_round == 0 else ICPConfig(), rng).T_cam_obj
        pts, _ = facing_points(points_obj, normals_obj, T)
        score = depth_agreement(pts, depth, intrinsics)
        if score > best.agreement:
            best = RegistrationResult(T, score, float(result.fitness), score >= cfg.min_agreement)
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


def colour_error(observed_rgb: np.ndarray, rendered_rgb: np.ndarray, mask: np.ndarray) -> float:
    """Mean absolute colour difference (0-255) over a mask, each image normalized to zero mean per channel
    inside the mask (so a global exposure change does not count); inf for an empty mask."""
    if not mask.any():
        return float("inf")
    a = observed_rgb[mask].astype(np.float32)
    b = rendered_rgb[mask].astype(np.float32)
    return float(np.abs((a - a.mean(0)) - (b - b.mean(0))).mean())


def disambiguate(T_cam_obj: np.ndarray, depth_score: Callable[[np.ndarray], float],
                 appearance: Callable[[np.ndarray], float], centre_obj: np.ndarray,
                 keep_fraction: float = 0.85) -> np.ndarray:
    """Among the pose and its 24 axis-permuting rotations about the object's centre, the one that looks
    most like the image (``appearance``: lower is better) of those the depth confirms almost as well as
    the best (``depth_score`` at least ``keep_fraction`` of the best). Resolves what depth alone cannot:
    a cube's faces, a box's ends."""
    candidates = []
    c = np.asarray(centre_obj, float)
    for S in octahedral_rotations():
        T = np.eye(4)
        T[:3, :3] = T_cam_obj[:3, :3] @ S
        T[:3, 3] = T_cam_obj[:3, :3] @ c + T_cam_obj[:3, 3] - T[:3, :3] @ c  # same centre in the camera
        candidates.append(T)
    scores = np.array([depth_score(T) for T in candidates])
    good = [T for T, s in zip(candidates, scores, strict=True) if s >= keep_fraction * scores.max()]
    return min(good, key=appearance)
