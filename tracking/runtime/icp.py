"""Depth-based refinement and checking of a pose: back-projection, point-to-plane ICP, depth agreement.

ICP (open3d, point-to-plane) aligns the observed depth points inside the crop (source) to the model's
surface samples that face the camera at the current estimate (target, with normals), with a bound on
correspondence distance and a robust kernel; the result is applied to the pose estimate. Metres.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from synth_data.sensor.intrinsics import Intrinsics

_REG = o3d.pipelines.registration


@dataclass(frozen=True)
class ICPConfig:
    """ICP settings: distances in metres."""

    max_correspondence_m: float = 0.006
    iterations: int = 30
    symmetric_iterations: int = 10  # for symmetric objects, whose ICP rotation is not used: the position converges
    # in a few iterations, while the rotation depth cannot fix wanders on and would keep a sphere's ICP at 30
    relative_rmse: float = 1e-5  # stop once an iteration changes the inlier RMSE (and fitness) by less than this
    single_thread: bool = False  # repeatable to the bit (open3d on one thread), at a slower frame
    kernel_scale_m: float = 0.003  # Tukey kernel on point-to-plane residuals
    depth_gate_m: float = 0.015  # observed points farther than this from the rendered surface are ignored
    max_points: int = 1200
    min_points: int = 40
    min_fitness: float = 0.25


@dataclass
class ICPResult:
    """The refined pose and how well it fits: fitness is the fraction of observed points with a model
    point within the correspondence bound, rmse their residual (metres)."""

    T_cam_obj: np.ndarray
    fitness: float
    rmse: float
    n_points: int
    converged: bool


@contextmanager
def open3d_single_thread() -> Iterator[None]:
    """Open3D on one thread inside the block: its ICP sums over points in parallel (TBB), in an order that
    differs run to run, and the last bits of difference can grow into another pose (and, through the
    tracker's thresholded choices, another track)."""
    before = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(1)
    try:
        yield
    finally:
        o3d.utility.set_max_threads(before)


def backproject(depth: np.ndarray, intrinsics: Intrinsics, mask: np.ndarray | None = None) -> np.ndarray:
    """Camera-frame points (N, 3) metres of the pixels with depth > 0 (and inside ``mask`` if given)."""
    sel = depth > 0
    if mask is not None:
        sel &= mask
    v, u = np.nonzero(sel)
    z = depth[v, u].astype(np.float64)
    return np.stack([(u - intrinsics.cx) / intrinsics.fx * z, (v - intrinsics.cy) / intrinsics.fy * z, z], axis=1)


def facing_points(points_obj: np.ndarray, normals_obj: np.ndarray,
                  T_cam_obj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Model samples and normals moved into the camera frame, keeping those that face the camera."""
    R, t = T_cam_obj[:3, :3], T_cam_obj[:3, 3]
    p = points_obj @ R.T + t
    n = normals_obj @ R.T
    keep = np.einsum("nd,nd->n", n, p) < 0
    return p[keep], n[keep]


def refine(obs_points: np.ndarray, model_points: np.ndarray, model_normals: np.ndarray,
           T_cam_obj: np.ndarray, cfg: ICPConfig, rng: np.random.Generator | None = None) -> ICPResult:
    """Point-to-plane ICP of observed points onto camera-frame model points at ``T_cam_obj``.

    Returns the corrected pose; when there are too few points the pose comes back unchanged with
    fitness 0 and converged False.
    """
    if len(obs_points) < cfg.min_points or len(model_points) < cfg.min_points:
        return ICPResult(T_cam_obj.copy(), 0.0, float("inf"), len(obs_points), False)
    if len(obs_points) > cfg.max_points:
        rng = rng or np.random.default_rng(0)
        obs_points = obs_points[rng.choice(len(obs_points), cfg.max_points, replace=False)]
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(obs_points))
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(model_points))
    target.normals = o3d.utility.Vector3dVector(model_normals)
    estimation = _REG.TransformationEstimationPointToPlane(_REG.TukeyLoss(k=cfg.kernel_scale_m))
    with open3d_single_thread() if cfg.single_thread else nullcontext():  # same points, same pose
        criteria = _REG.ICPConvergenceCriteria(relative_fitness=cfg.relative_rmse, relative_rmse=cfg.relative_rmse,
                                               max_iteration=cfg.iterations)
        result = _REG.registration_icp(source, target, cfg.max_correspondence_m, np.eye(4), estimation, criteria)
    T_corr = np.asarray(result.transformation)  # maps observed points onto the model at T_cam_obj
    T_new = np.linalg.inv(T_corr) @ T_cam_obj
    return ICPResult(T_new, float(result.fitness), float(result.inlier_rmse), len(obs_points),
                     bool(result.fitness >= cfg.min_fitness))


def depth_agreement(model_points: np.ndarray, depth: np.ndarray, intrinsics: Intrinsics,
                    tolerance_m: float = 0.01) -> float:
    """Fraction of camera-facing model points whose pixel holds an observed depth within ``tolerance_m``.

    Occluders in front (fingers) and missing returns count as disagreement, so a well-tracked object
    scores its visible fraction; a lost track scores near zero."""
    if len(model_points) == 0:
        return 0.0
    z = model_points[:, 2]
    ok = z > 1e-3
    u = np.round(intrinsics.fx * model_points[ok, 0] / z[ok] + intrinsics.cx).astype(np.int64)
    v = np.round(intrinsics.fy * model_points[ok, 1] / z[ok] + intrinsics.cy).astype(np.int64)
    inside = (u >= 0) & (u < depth.shape[1]) & (v >= 0) & (v < depth.shape[0])
    observed = np.zeros(len(u))
    observed[inside] = depth[v[inside], u[inside]]
    good = (observed > 0) & (np.abs(observed - z[ok]) < tolerance_m)
    return float(good.sum() / len(model_points))
