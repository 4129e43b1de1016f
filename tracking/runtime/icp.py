"""Depth-based refinement and checking of a pose: back-projection, point-to-plane ICP, depth agreement.

Two point-to-plane ICPs, each with a bound on the correspondence distance and a Tukey kernel on the residuals,
applied to the pose estimate (metres):

- ``refine_projective`` (the tracker's): projective data association, the standard correspondence search of
  depth-image ICP (KinectFusion's): each model surface sample that faces the camera at the current estimate is
  paired with the observed depth point at the pixel it projects to, so a search costs one projection and one
  image look-up per sample, and a few Gauss-Newton steps take a fraction of a millisecond in numpy.
- ``refine`` (open3d): nearest-neighbour association of observed points (the crop's depth points, source) to
  the camera-facing model samples (target, with normals) in a KD-tree; global registration uses it.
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
    iterations: int = 30  # open3d's ICP (refine)
    projective_iterations: int = 6  # projective ICP (refine_projective): its pixel-quantized pairs settle in a few
    # steps and then move the pose by a few tenths of a degree back and forth, below the depth's own noise
    symmetric_iterations: int = 10  # for symmetric objects, whose ICP rotation is not used: the position converges
    # in a few iterations, while the rotation depth cannot fix wanders on and would keep a sphere's ICP at 30
    relative_rmse: float = 1e-5  # stop once an iteration changes the inlier RMSE (and fitness) by less than this
    single_thread: bool = False  # repeatable to the bit (open3d on one thread), at a slower frame
    kernel_scale_m: float = 0.003  # Tukey kernel on point-to-plane residuals
    depth_gate_m: float = 0.015  # observed points farther than this from the rendered surface are ignored
    max_points: int = 1200
    min_points: int = 40
    min_fitness: float = 0.25
    step_tol_rad: float = 1e-4  # projective ICP stops once a step turns by less than this ...
    step_tol_m: float = 1e-5  # ... and moves by less than this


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


def _associate(depth: np.ndarray, cam: Intrinsics, m: np.ndarray, max_d2: float) -> tuple[np.ndarray, np.ndarray]:
    """Projective association: the observed points (K, 3) at the pixels (nearest) of camera-frame points m (N, 3),
    and the indices (K,) of the points of m that have one within sqrt(max_d2) metres."""
    h, w = depth.shape
    z = np.maximum(m[:, 2], 1e-3)  # a point behind the camera projects far outside the image
    uf = m[:, 0] * cam.fx / z + cam.cx
    vf = m[:, 1] * cam.fy / z + cam.cy
    idx = np.flatnonzero((uf > -0.5) & (uf < w - 0.5) & (vf > -0.5) & (vf < h - 0.5) & (m[:, 2] > 1e-3))
    u = (uf[idx] + 0.5).astype(np.intp)  # non-negative here, so this rounds to the nearest pixel
    v = (vf[idx] + 0.5).astype(np.intp)
    zo = depth.ravel()[v * w + u].astype(np.float64)
    o = np.empty((len(idx), 3))
    o[:, 0] = (u - cam.cx) * (zo / cam.fx)
    o[:, 1] = (v - cam.cy) * (zo / cam.fy)
    o[:, 2] = zo
    d = o - m[idx]
    near = (zo > 0) & (np.einsum("nd,nd->n", d, d) < max_d2)
    return o[near], idx[near]


def refine_projective(depth: np.ndarray, intrinsics: Intrinsics, model_points: np.ndarray,
                      model_normals: np.ndarray, T_cam_obj: np.ndarray, cfg: ICPConfig,
                      rng: np.random.Generator | None = None) -> ICPResult:
    """Point-to-plane ICP of camera-frame model points (the camera-facing samples at ``T_cam_obj``, with normals)
    onto a depth image (metres, 0 = no return; ``intrinsics`` its camera) by projective data association.

    Each Gauss-Newton step pairs every model point with the observed point at its pixel, keeps pairs closer than
    ``max_correspondence_m`` (an occluder in front, a hole, a surface behind are left out), weights the
    point-to-plane residuals with Tukey's kernel (``kernel_scale_m``) and solves for the small motion of the
    model (6x6 normal equations); it stops after ``projective_iterations`` steps or once a step is below
    ``step_tol_rad`` and ``step_tol_m``. At most ``max_points`` model points are used (a random subset).
    Fitness is the fraction of model points with a pair at the last step, rmse their residual distance (metres);
    with fewer than ``min_points`` pairs the pose comes back unchanged with converged False.
    """
    n = len(model_points)
    if n < cfg.min_points:
        return ICPResult(T_cam_obj.copy(), 0.0, float("inf"), 0, False)
    if n > cfg.max_points:
        rng = rng or np.random.default_rng(0)
        keep = rng.choice(n, cfg.max_points, replace=False)
        model_points, model_normals, n = model_points[keep], model_normals[keep], cfg.max_points
    R_acc, t_acc = np.eye(3), np.zeros(3)
    max_d2, k = cfg.max_correspondence_m ** 2, cfg.kernel_scale_m
    fitness, rmse, pairs = 0.0, float("inf"), 0
    for _ in range(cfg.projective_iterations):
        m = model_points @ R_acc.T + t_acc
        o, idx = _associate(depth, intrinsics, m, max_d2)
        pairs = len(idx)
        if pairs < cfg.min_points:
            break
        mi, ni = m[idx], model_normals[idx] @ R_acc.T
        d = o - mi
        fitness, rmse = pairs / n, float(np.sqrt(np.einsum("nd,nd->n", d, d).mean()))
        r = np.einsum("nd,nd->n", ni, d)
        wt = np.clip(1.0 - (r / k) ** 2, 0.0, None) ** 2  # Tukey's biweight
        c = mi.mean(axis=0)  # rotations about the points' centroid: the six unknowns are then well scaled
        mc = mi - c
        J = np.empty((pairs, 6))  # d(n . (m + w x (m - c) + v)) / d(w, v)
        J[:, 0] = mc[:, 1] * ni[:, 2] - mc[:, 2] * ni[:, 1]
        J[:, 1] = mc[:, 2] * ni[:, 0] - mc[:, 0] * ni[:, 2]
        J[:, 2] = mc[:, 0] * ni[:, 1] - mc[:, 1] * ni[:, 0]
        J[:, 3:] = ni
        Jw = J * wt[:, None]
        A = Jw.T @ J
        A[np.diag_indices(6)] += 1e-9 * (np.trace(A) + 1e-12)  # a face seen alone leaves 3 motions unobserved
        try:
            step = np.linalg.solve(A, Jw.T @ r)
        except np.linalg.LinAlgError:
            break
        R_step = _exp(step[:3])
        R_acc, t_acc = R_step @ R_acc, R_step @ (t_acc - c) + c + step[3:]
        if np.linalg.norm(step[:3]) < cfg.step_tol_rad and np.linalg.norm(step[3:]) < cfg.step_tol_m:
            break
    converged = pairs >= cfg.min_points and fitness >= cfg.min_fitness
    if pairs < cfg.min_points:
        return ICPResult(T_cam_obj.copy(), fitness, rmse, pairs, False)
    T_step = np.eye(4)
    T_step[:3, :3], T_step[:3, 3] = R_acc, t_acc
    return ICPResult(T_step @ T_cam_obj, fitness, rmse, pairs, bool(converged))


def _exp(w: np.ndarray) -> np.ndarray:
    """The rotation matrix of a rotation vector (rad), Rodrigues' formula."""
    theta = float(np.linalg.norm(w))
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if theta < 1e-8:
        return np.eye(3) + K
    return np.eye(3) + (np.sin(theta) / theta) * K + ((1.0 - np.cos(theta)) / theta**2) * (K @ K)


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
