"""Depth-based refinement and checking of a pose: back-projection, point-to-plane ICP, depth agreement.

Two point-to-plane ICPs, each with a bound on the correspondence distance and a Tukey kernel on the residuals,
applied to the pose estimate (metres):

- ``refine_projective`` (the tracker's): projective data association, the standard correspondence search of
  depth-image ICP (KinectFusion's): each model surface sample that faces the camera at the current estimate is
  paired with the observed depth point at the pixel it projects to, so a search costs one projection and one
  image look-up per sample, and a few Gauss-Newton steps take a fraction of a millisecond (one numba kernel);
  the correspondence bound shrinks step by step, so it reaches a pose farther off than its final bound.
- ``refine`` (open3d): nearest-neighbour association of observed points (the crop's depth points, source) to
  the camera-facing model samples (target, with normals) in a KD-tree; global registration uses it.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from synth_data.jit import kernel
from synth_data.sensor.intrinsics import Intrinsics

_REG = o3d.pipelines.registration


@dataclass(frozen=True)
class ICPConfig:
    """ICP settings: distances in metres."""

    max_correspondence_m: float = 0.006
    iterations: int = 30  # open3d's ICP (refine)
    projective_iterations: int = 12  # projective ICP (refine_projective): its pixel-quantized pairs settle in a few
    # steps at the final bound and then move the pose by a few tenths of a degree back and forth
    projective_start_m: float = 0.024  # projective ICP's first correspondence bound, halved each step down to
    # max_correspondence_m (the kernel scale with it): a pose off by more than the final bound (the network's
    # step, often 5-7 mm off on the bunny) has no pairs within it at its own pixels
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


@kernel
def _projective_system(depth, fx, fy, cx, cy, points, normals, R, t, max_d2, k):  # pragma: no cover (compiled)
    """One step of projective point-to-plane ICP: the model points (N, 3) and normals moved by (R, t), each
    paired with the observed point at its nearest pixel of ``depth`` (metres) when closer than sqrt(max_d2).
    Returns the 6x6 normal matrix and right-hand side of the Tukey-weighted (scale k) point-to-plane residuals
    for a small motion (w, v) about the pairs' centroid c, c, the number of pairs and their summed squared
    distance (m^2)."""
    n = points.shape[0]
    h, w = depth.shape
    m = np.empty((n, 3))
    nr = np.empty((n, 3))
    o = np.empty((n, 3))
    c = np.zeros(3)
    pairs = 0
    d2_sum = 0.0
    for i in range(n):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        mx = R[0, 0] * px + R[0, 1] * py + R[0, 2] * pz + t[0]
        my = R[1, 0] * px + R[1, 1] * py + R[1, 2] * pz + t[1]
        mz = R[2, 0] * px + R[2, 1] * py + R[2, 2] * pz + t[2]
        if mz <= 1e-3:
            continue
        uf = mx * fx / mz + cx
        vf = my * fy / mz + cy
        if not (uf > -0.5 and uf < w - 0.5 and vf > -0.5 and vf < h - 0.5):
            continue
        u = int(uf + 0.5)  # positive here: the nearest pixel
        v = int(vf + 0.5)
        zo = np.float64(depth[v, u])
        if zo <= 0.0:
            continue
        ox = (u - cx) * (zo / fx)
        oy = (v - cy) * (zo / fy)
        d2 = (ox - mx) ** 2 + (oy - my) ** 2 + (zo - mz) ** 2
        if d2 >= max_d2:
            continue
        qx, qy, qz = normals[i, 0], normals[i, 1], normals[i, 2]
        m[pairs, 0], m[pairs, 1], m[pairs, 2] = mx, my, mz
        nr[pairs, 0] = R[0, 0] * qx + R[0, 1] * qy + R[0, 2] * qz
        nr[pairs, 1] = R[1, 0] * qx + R[1, 1] * qy + R[1, 2] * qz
        nr[pairs, 2] = R[2, 0] * qx + R[2, 1] * qy + R[2, 2] * qz
        o[pairs, 0], o[pairs, 1], o[pairs, 2] = ox, oy, zo
        c[0] += mx
        c[1] += my
        c[2] += mz
        d2_sum += d2
        pairs += 1
    A = np.zeros((6, 6))
    b = np.zeros(6)
    if pairs == 0:
        return A, b, c, pairs, d2_sum
    c /= pairs
    J = np.empty(6)
    for j in range(pairs):
        ax, ay, az = m[j, 0] - c[0], m[j, 1] - c[1], m[j, 2] - c[2]
        qx, qy, qz = nr[j, 0], nr[j, 1], nr[j, 2]
        r = qx * (o[j, 0] - m[j, 0]) + qy * (o[j, 1] - m[j, 1]) + qz * (o[j, 2] - m[j, 2])
        s = 1.0 - (r / k) ** 2
        if s <= 0.0:
            continue
        wt = s * s  # Tukey's biweight
        J[0], J[1], J[2] = ay * qz - az * qy, az * qx - ax * qz, ax * qy - ay * qx  # (m - c) x n
        J[3], J[4], J[5] = qx, qy, qz
        for a in range(6):
            b[a] += wt * J[a] * r
            for e in range(a, 6):
                A[a, e] += wt * J[a] * J[e]
    for a in range(6):
        for e in range(a):
            A[a, e] = A[e, a]
    return A, b, c, pairs, d2_sum


@kernel
def _projective_icp(depth, fx, fy, cx, cy, points, normals, iterations, start_d, max_d, k, tol_rad, tol_m,
                    min_points):  # pragma: no cover (compiled)
    """Gauss-Newton steps of _projective_system (see refine_projective), the correspondence bound halving from
    start_d to max_d (metres) and the kernel scale k (at max_d) with it: the accumulated motion (R, t) of the
    model points, and the pairs and summed squared distance of the last step."""
    R = np.eye(3)
    t = np.zeros(3)
    pairs, d2_sum = 0, 0.0
    d = max(start_d, max_d)
    for _ in range(iterations):
        final = d <= max_d
        A, rhs, c, pairs, d2_sum = _projective_system(depth, fx, fy, cx, cy, points, normals, R, t, d * d,
                                                      k * d / max_d)
        d = max(0.5 * d, max_d)
        if pairs < min_points:
            if final:
                break
            continue
        damp = 1e-9 * (A[0, 0] + A[1, 1] + A[2, 2] + A[3, 3] + A[4, 4] + A[5, 5] + 1e-12)
        for a in range(6):
            A[a, a] += damp  # a face seen alone leaves 3 motions unobserved
        step = np.linalg.solve(A, rhs)
        wx, wy, wz = step[0], step[1], step[2]
        theta = np.sqrt(wx * wx + wy * wy + wz * wz)
        K = np.array([[0.0, -wz, wy], [wz, 0.0, -wx], [-wy, wx, 0.0]])
        if theta < 1e-8:
            R_step = np.eye(3) + K
        else:
            R_step = np.eye(3) + (np.sin(theta) / theta) * K + ((1.0 - np.cos(theta)) / theta**2) * (K @ K)
        R = R_step @ R  # the motion: a turn about the pairs' centroid c, then a shift
        t = R_step @ (t - c) + c + step[3:]
        if final and theta < tol_rad and np.sqrt(step[3] ** 2 + step[4] ** 2 + step[5] ** 2) < tol_m:
            break
    return R, t, pairs, d2_sum


def refine_projective(depth: np.ndarray, intrinsics: Intrinsics, model_points: np.ndarray,
                      model_normals: np.ndarray, T_cam_obj: np.ndarray, cfg: ICPConfig,
                      rng: np.random.Generator | None = None) -> ICPResult:
    """Point-to-plane ICP of camera-frame model points (the camera-facing samples at ``T_cam_obj``, with normals)
    onto a depth image (metres, 0 = no return; ``intrinsics`` its camera) by projective data association.

    Each Gauss-Newton step pairs every model point with the observed point at its pixel, keeps pairs closer than
    the step's bound (an occluder in front, a hole, a surface behind are left out), weights the point-to-plane
    residuals with Tukey's kernel and solves for the small motion of the model (6x6 normal equations). The bound
    starts at ``projective_start_m`` and halves each step down to ``max_correspondence_m``, the kernel's scale
    with it (``kernel_scale_m`` at the final bound): at its own pixels a pose 7 mm off has few pairs within 6 mm.
    It stops after ``projective_iterations`` steps, or at the final bound once a step is below ``step_tol_rad``
    and ``step_tol_m``. At most ``max_points`` model points are used (a random subset).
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
    points, normals = np.ascontiguousarray(model_points, np.float64), np.ascontiguousarray(model_normals, np.float64)
    R_acc, t_acc, pairs, d2_sum = _projective_icp(
        np.ascontiguousarray(depth), float(intrinsics.fx), float(intrinsics.fy), float(intrinsics.cx),
        float(intrinsics.cy), points, normals, int(cfg.projective_iterations), float(cfg.projective_start_m),
        float(cfg.max_correspondence_m), float(cfg.kernel_scale_m), float(cfg.step_tol_rad), float(cfg.step_tol_m),
        int(cfg.min_points))
    fitness, rmse = (pairs / n, float(np.sqrt(d2_sum / pairs))) if pairs else (0.0, float("inf"))
    converged = pairs >= cfg.min_points and fitness >= cfg.min_fitness
    if pairs < cfg.min_points:
        return ICPResult(T_cam_obj.copy(), fitness, rmse, pairs, False)
    T_step = np.eye(4)
    T_step[:3, :3], T_step[:3, 3] = R_acc, t_acc
    return ICPResult(T_step @ T_cam_obj, fitness, rmse, pairs, bool(converged))


@kernel
def _facing_agreement(points, normals, R, t, depth, fx, fy, cx, cy, tol):  # pragma: no cover (compiled)
    """The number of model samples (object frame) that face the camera at (R, t) and, of those, the number whose
    pixel (nearest, rounding half to even as np.round) holds an observed depth within ``tol`` (metres)."""
    h, w = depth.shape
    facing = 0
    good = 0
    for i in range(points.shape[0]):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        mx = px * R[0, 0] + py * R[0, 1] + pz * R[0, 2] + t[0]
        my = px * R[1, 0] + py * R[1, 1] + pz * R[1, 2] + t[1]
        mz = px * R[2, 0] + py * R[2, 1] + pz * R[2, 2] + t[2]
        qx, qy, qz = normals[i, 0], normals[i, 1], normals[i, 2]
        nx = qx * R[0, 0] + qy * R[0, 1] + qz * R[0, 2]
        ny = qx * R[1, 0] + qy * R[1, 1] + qz * R[1, 2]
        nz = qx * R[2, 0] + qy * R[2, 1] + qz * R[2, 2]
        if not nx * mx + ny * my + nz * mz < 0.0:
            continue
        facing += 1
        if mz <= 1e-3:
            continue
        u = np.rint(fx * mx / mz + cx)
        v = np.rint(fy * my / mz + cy)
        if u < 0 or u >= w or v < 0 or v >= h:
            continue
        zo = np.float64(depth[int(v), int(u)])
        if zo > 0.0 and abs(zo - mz) < tol:
            good += 1
    return facing, good


def pose_agreement(points_obj: np.ndarray, normals_obj: np.ndarray, T_cam_obj: np.ndarray, depth: np.ndarray,
                   intrinsics: Intrinsics, tolerance_m: float = 0.01) -> float:
    """``depth_agreement(facing_points(points_obj, normals_obj, T_cam_obj)[0], depth, intrinsics, tolerance_m)``
    in one compiled pass over the object-frame samples (metres), without the moved copies."""
    R = np.ascontiguousarray(T_cam_obj[:3, :3], np.float64)
    t = np.ascontiguousarray(T_cam_obj[:3, 3], np.float64)
    points_obj = np.ascontiguousarray(points_obj, np.float64)
    normals_obj = np.ascontiguousarray(normals_obj, np.float64)
    facing, good = _facing_agreement(points_obj, normals_obj, R, t, np.ascontiguousarray(depth), float(intrinsics.fx),
                                     float(intrinsics.fy), float(intrinsics.cx), float(intrinsics.cy),
                                     float(tolerance_m))
    return good / facing if facing else 0.0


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
