"""Seeded RANSACs in numpy: the dominant plane of a point cloud, and a rigid transform from feature matches.

Every sample is drawn from the ``numpy.random.Generator`` passed in, so the same points and seed give the
same answer (open3d's ``segment_plane`` and ``registration_ransac_based_on_feature_matching`` do not repeat
under ``o3d.utility.random.seed``: isl-org/Open3D#7475). Hypotheses are drawn, checked and scored in
batches with numpy. Points in metres.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

SAMPLE_N = 3
"""Correspondences (points) per hypothesis."""


# ------------------------------------------------------------------------------------------ plane


def fit_plane(points: np.ndarray) -> np.ndarray:
    """Least-squares plane (a, b, c, d), unit normal (a, b, c), a x + b y + c z + d = 0, through points (N >= 3, 3)."""
    c = points.mean(axis=0)
    n = np.linalg.svd(points - c, full_matrices=False)[2][-1]
    return np.append(n, -n @ c)


def plane_ransac(points: np.ndarray, threshold_m: float, iterations: int, rng: np.random.Generator,
                 chunk: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """The plane through 3 sampled points that has the most points (N, 3) within ``threshold_m``, over
    ``iterations`` samples, refit by least squares on those points; returns (plane (a, b, c, d), the sorted
    indices of the points within ``threshold_m`` of the refit plane). No plane (4 zeros, no indices) for
    fewer than 3 points or only degenerate samples."""
    none = np.zeros(4), np.zeros(0, np.int64)
    if len(points) < SAMPLE_N or iterations < 1:
        return none
    idx = rng.integers(0, len(points), (iterations, SAMPLE_N))
    a, b, c = points[idx[:, 0]], points[idx[:, 1]], points[idx[:, 2]]
    normal = np.cross(b - a, c - a)
    length = np.linalg.norm(normal, axis=1)
    ok = length > 1e-12
    if not ok.any():
        return none
    normal = normal[ok] / length[ok, None]
    offset = -np.einsum("kd,kd->k", normal, a[ok])
    counts = np.concatenate([(np.abs(points @ normal[s:s + chunk].T + offset[s:s + chunk]) < threshold_m).sum(axis=0)
                             for s in range(0, len(normal), chunk)])
    best = int(np.argmax(counts))  # the first of equals: the same samples give the same plane
    plane = np.append(normal[best], offset[best])
    inliers = np.flatnonzero(np.abs(points @ plane[:3] + plane[3]) < threshold_m)
    plane = fit_plane(points[inliers])
    return plane, np.flatnonzero(np.abs(points @ plane[:3] + plane[3]) < threshold_m)


# ------------------------------------------------------------------------------------------ rigid fits


def kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Rigid transforms (..., 4, 4) minimizing sum_i |R src_i + t - dst_i|^2 for paired point sets (..., n, 3)
    (Kabsch / Umeyama without scale; a proper rotation, det +1, even for mirrored sets)."""
    cs, cd = src.mean(axis=-2), dst.mean(axis=-2)
    H = np.swapaxes(src - cs[..., None, :], -1, -2) @ (dst - cd[..., None, :])  # sum_i p_i q_i^T
    U, _, Vt = np.linalg.svd(H)
    V, Ut = np.swapaxes(Vt, -1, -2), np.swapaxes(U, -1, -2)
    D = np.broadcast_to(np.eye(3), H.shape).copy()
    D[..., 2, 2] = np.where(np.linalg.det(V @ Ut) < 0, -1.0, 1.0)
    T = np.broadcast_to(np.eye(4), H.shape[:-2] + (4, 4)).copy()
    T[..., :3, :3] = V @ D @ Ut
    T[..., :3, 3] = cd - np.einsum("...ij,...j->...i", T[..., :3, :3], cs)
    return T


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points (n, 3) moved by each of the transforms (..., 4, 4): (..., n, 3)."""
    return points @ np.swapaxes(T[..., :3, :3], -1, -2) + T[..., None, :3, 3]


def edge_lengths_agree(src: np.ndarray, dst: np.ndarray, similarity: float) -> np.ndarray:
    """Per sample (B, n, 3) pair: whether every edge between its points has lengths in src and dst within a
    factor ``similarity`` (0-1) of each other (open3d's CorrespondenceCheckerBasedOnEdgeLength)."""
    i, j = np.triu_indices(src.shape[-2], 1)
    ls = np.linalg.norm(src[..., i, :] - src[..., j, :], axis=-1)
    ld = np.linalg.norm(dst[..., i, :] - dst[..., j, :], axis=-1)
    return np.all((ls >= similarity * ld) & (ld >= similarity * ls), axis=-1)


# ------------------------------------------------------------------------------------------ feature matching


def match_features(src_feat: np.ndarray, dst_feat: np.ndarray, mutual: bool = True,
                   min_mutual: int = 3 * SAMPLE_N) -> np.ndarray:
    """Correspondences (K, 2) [src index, dst index] between features (Ns, D) and (Nd, D) by nearest neighbour:
    with ``mutual``, the pairs that are each other's nearest (if at least ``min_mutual``); otherwise each
    destination feature with its nearest source feature. One-way matching runs from the destination because
    it is the partial view (the scene): each of its points has a counterpart on the whole model, while most
    model points have none in the scene, and matching those drew them onto a few 'hub' scene features."""
    if len(src_feat) == 0 or len(dst_feat) == 0:
        return np.zeros((0, 2), np.int64)
    to_src = cKDTree(src_feat).query(dst_feat, k=1)[1]
    pairs = np.stack([to_src, np.arange(len(dst_feat))], axis=1).astype(np.int64)
    if mutual:
        to_dst = cKDTree(dst_feat).query(src_feat, k=1)[1]
        both = to_dst[to_src] == pairs[:, 1]
        if both.sum() >= min_mutual:
            pairs = pairs[both]
    return pairs


@dataclass(frozen=True)
class NearGrid:
    """Which cells of a box (edge ``cell_m``, corner ``origin``) have a point within ``radius_m`` of their
    centre or inside them: a constant-time, vectorized test of 'is there a point near here', exact to half a
    cell diagonal."""

    origin: np.ndarray
    cell_m: float
    shape: tuple[int, int, int]
    near: np.ndarray  # flat bool, C order over shape

    @classmethod
    def build(cls, points: np.ndarray, radius_m: float, cells_per_radius: float = 3.0,
              max_cells: int = 1 << 24) -> NearGrid:
        """The grid of points (N, 3) at cells of radius_m / cells_per_radius, coarser where the box would have
        more than about max_cells cells."""
        lo = points.min(axis=0) - radius_m
        size = points.max(axis=0) + radius_m - lo
        cell = max(radius_m / cells_per_radius, float(np.cbrt(np.prod(size + 1e-9) / max_cells)))
        shape = tuple(int(s) for s in np.ceil(size / cell).astype(int) + 1)
        reach = int(np.ceil(radius_m / cell)) + 1
        o = np.arange(-reach, reach + 1)
        stencil = np.stack(np.meshgrid(o, o, o, indexing="ij"), axis=-1).reshape(-1, 3)
        stencil = stencil[np.linalg.norm(stencil, axis=1) * cell <= radius_m + cell]  # all that can be in reach
        near = np.zeros(int(np.prod(shape)), bool)
        home = np.floor((points - lo) / cell).astype(np.int64)
        near[np.ravel_multi_index(tuple(home.T), shape)] = True
        for s in range(0, len(points), 512):
            cells = home[s:s + 512, None, :] + stencil[None]  # (n, S, 3)
            centres = lo + (cells + 0.5) * cell
            hit = np.linalg.norm(centres - points[s:s + 512, None, :], axis=-1) <= radius_m
            hit &= np.all((cells >= 0) & (cells < shape), axis=-1)
            near[np.ravel_multi_index(tuple(cells[hit].T), shape)] = True
        return cls(lo, cell, shape, near)

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Whether each point (..., 3) has a grid point within about radius_m."""
        cells = np.floor((points - self.origin) / self.cell_m).astype(np.int64)
        inside = np.all((cells >= 0) & (cells < self.shape), axis=-1)
        cells = np.where(inside[..., None], cells, 0)
        flat = (cells[..., 0] * self.shape[1] + cells[..., 1]) * self.shape[2] + cells[..., 2]
        return inside & self.near[flat]


@dataclass
class RansacResult:
    """The best transform (4, 4) mapping source points into the destination's frame; fitness, the fraction of
    source points with a destination point within the inlier distance, and their RMSE (m); the hypotheses
    drawn and the correspondences they were drawn from."""

    T: np.ndarray
    fitness: float
    rmse: float
    iterations: int
    correspondences: int


def required_iterations(inlier_ratio: float, confidence: float, n: int = SAMPLE_N) -> float:
    """Samples of n needed to draw one all-inlier sample with probability ``confidence`` at ``inlier_ratio``."""
    p = inlier_ratio**n
    if p <= 0.0:
        return float("inf")
    if p >= 1.0:
        return 1.0
    return float(np.log(1.0 - confidence) / np.log(1.0 - p))


def facing(T: np.ndarray, src: np.ndarray, src_normals: np.ndarray, viewpoint: np.ndarray) -> np.ndarray:
    """Which source points (n, 3) with outward normals (n, 3), moved by each transform (..., 4, 4), face the
    viewpoint (3,) (destination frame): (..., n) bool."""
    to_point = apply(T, src) - viewpoint
    return np.einsum("...nd,...nd->...n", to_point, src_normals @ np.swapaxes(T[..., :3, :3], -1, -2)) < 0


def _inliers(src: np.ndarray, dst_tree: cKDTree, T: np.ndarray, max_dist: float,
             use: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Source indices (of those in ``use``, a bool mask, if given) with a destination point within max_dist at
    T, and those points' destination indices."""
    d, j = dst_tree.query(apply(T, src), k=1, distance_upper_bound=max_dist)
    ok = np.isfinite(d) if use is None else np.isfinite(d) & use
    return np.flatnonzero(ok), j[ok]


def refit(src: np.ndarray, dst: np.ndarray, T: np.ndarray, max_dist: float, rounds: int = 3,
          dst_tree: cKDTree | None = None, src_normals: np.ndarray | None = None,
          viewpoint: np.ndarray | None = None) -> tuple[np.ndarray, float, float]:
    """T refit by Kabsch on its inliers (each source point, of those facing ``viewpoint`` where normals and
    viewpoint are given, with its nearest destination point within max_dist), a few rounds, keeping a round
    only if it keeps at least as many inliers; returns (T, fitness: inliers over all source points, RMSE m)."""
    tree = dst_tree if dst_tree is not None else cKDTree(dst)

    def use(T: np.ndarray) -> np.ndarray | None:
        return None if src_normals is None or viewpoint is None else facing(T, src, src_normals, viewpoint)

    i, j = _inliers(src, tree, T, max_dist, use(T))
    for _ in range(rounds):
        if len(i) < SAMPLE_N:
            break
        T_new = kabsch(src[i], dst[j])
        i_new, j_new = _inliers(src, tree, T_new, max_dist, use(T_new))
        if len(i_new) < len(i):
            break
        T, i, j = T_new, i_new, j_new
    rmse = float(np.sqrt(np.mean(np.sum((apply(T, src[i]) - dst[j]) ** 2, axis=1)))) if len(i) else float("inf")
    return T, len(i) / max(len(src), 1), rmse


def feature_ransac(src: np.ndarray, dst: np.ndarray, src_feat: np.ndarray, dst_feat: np.ndarray, max_dist: float,
                   rng: np.random.Generator, max_iterations: int = 60_000, confidence: float = 0.999,
                   edge_similarity: float = 0.9, mutual: bool = True, batch: int = 1000,
                   grid: NearGrid | None = None, src_normals: np.ndarray | None = None,
                   viewpoint: np.ndarray | None = None,
                   penalty: Callable[[np.ndarray], np.ndarray] | None = None) -> RansacResult:
    """The rigid transform taking source points (Ns, 3) onto destination points (Nd, 3), from their features
    (Ns, D), (Nd, D): hypotheses fit (Kabsch) to 3 random feature correspondences whose edge lengths agree
    within ``edge_similarity`` and that land within ``max_dist`` of their matches, scored by the number of
    source points with a destination point within ``max_dist`` (``grid``: a NearGrid of dst at max_dist, built
    here if not given), counting only those that face ``viewpoint`` (destination frame: the camera) where
    ``src_normals`` (outward) and ``viewpoint`` are given, less ``penalty`` (hypotheses (B, 4, 4) -> (B,)
    counts, e.g. of points the camera sees through) where given; in batches until ``max_iterations`` samples or
    enough for ``confidence`` at the best hypothesis's inlier ratio (the fraction of the correspondences it
    maps within ``max_dist``); the best refit on its inliers. Identity with fitness 0 when nothing passes."""
    pairs = match_features(src_feat, dst_feat, mutual)
    fail = RansacResult(np.eye(4), 0.0, float("inf"), 0, len(pairs))
    if len(pairs) < SAMPLE_N or len(src) < SAMPLE_N:
        return fail
    grid = grid if grid is not None else NearGrid.build(dst, max_dist)
    best_T, best_count, done, needed = None, 0, 0, float("inf")
    while done < max_iterations:
        n = min(batch, max_iterations - done)
        done += n
        pick = rng.integers(0, len(pairs), (n, SAMPLE_N))
        pick = pick[(pick[:, 0] != pick[:, 1]) & (pick[:, 0] != pick[:, 2]) & (pick[:, 1] != pick[:, 2])]
        ps, pd = src[pairs[pick, 0]], dst[pairs[pick, 1]]  # (b, 3, 3)
        area = np.linalg.norm(np.cross(ps[:, 1] - ps[:, 0], ps[:, 2] - ps[:, 0]), axis=1)
        ok = edge_lengths_agree(ps, pd, edge_similarity) & (area > 1e-12)
        if ok.any():
            ps, pd = ps[ok], pd[ok]
            hyp = kabsch(ps, pd)
            moved = np.einsum("bij,bnj->bni", hyp[:, :3, :3], ps) + hyp[:, None, :3, 3]
            hyp = hyp[np.all(np.linalg.norm(moved - pd, axis=-1) <= max_dist, axis=1)]
            for s in range(0, len(hyp), 128):
                support = grid.contains(apply(hyp[s:s + 128], src))
                if src_normals is not None and viewpoint is not None:
                    support &= facing(hyp[s:s + 128], src, src_normals, viewpoint)
                counts = support.sum(axis=1) if penalty is None else support.sum(axis=1) - penalty(hyp[s:s + 128])
                k = int(np.argmax(counts))
                if counts[k] > best_count:
                    best_T, best_count = hyp[s + k], int(counts[k])
                    ratio = np.mean(np.linalg.norm(apply(best_T, src[pairs[:, 0]]) - dst[pairs[:, 1]], axis=1)
                                    <= max_dist)
                    needed = required_iterations(float(ratio), confidence)
        if done >= needed:
            break
    if best_T is None:
        return RansacResult(np.eye(4), 0.0, float("inf"), done, len(pairs))
    T, fitness, rmse = refit(src, dst, best_T, max_dist, src_normals=src_normals, viewpoint=viewpoint)
    return RansacResult(T, fitness, rmse, done, len(pairs))
