"""Pose-error metrics, in the style of bop_toolkit's pose_error.py: small pure functions.

Inputs are SI: poses are 4x4 ``T_cam_obj`` (metres), model points (N, 3) in metres in the object frame,
K a 3x3 camera matrix in pixels. Outputs: distances in metres, rotation errors in degrees, projection
errors in pixels, accuracies and recalls as fractions in [0, 1], AUC in percent (0..100, as the YCB-Video
toolbox prints it).

References: ADD/ADI -- Hinterstoisser et al., ACCV'12; ``add``, ``adi``, ``mssd``, ``mspd``, ``re`` and ``te``
are bop_toolkit's pose_error definitions (read at commit cea62d65; bop_toolkit is not a dependency) on poses in
metres: they give bop_toolkit's numbers on the same matrices, AS STORED (a slightly non-orthonormal annotated
rotation is not projected onto SO(3) first). Which points they run over is the caller's choice and decides
which published table a number compares with: BOP scores over the vertices of ``models_eval/``, the YCB-Video
toolbox over each model's ``points.xyz``. MSSD/MSPD recall thresholds -- the BOP Challenge 2019
(scripts/eval_bop19_pose.py, eval_calc_scores.py); AUC -- the YCB-Video toolbox's VOCap
(evaluate_poses_keyframe.m / plot_accuracy_keyframe.m), as PoseCNN and se(3)-TrackNet report.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

BOP_MSSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)
"""MSSD correctness thresholds as fractions of the object diameter (BOP 2019: 0.05 to 0.5, step 0.05)."""

BOP_MSPD_THRESHOLDS_PX = np.arange(5, 51, 5).astype(float)
"""MSPD correctness thresholds in pixels at 640 px image width (BOP 2019: 5 to 50, step 5)."""

BOP_MAX_SYM_DISC_STEP = 0.01
"""BOP's discretisation of continuous symmetries (fraction of the diameter travelled per step)."""


def _nan_inf(x: Sequence[float]) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    return np.where(np.isnan(a), np.inf, a)


def transform_points(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Points (N, 3) mapped by the 4x4 transform T: T[:3, :3] @ p + T[:3, 3]."""
    T = np.asarray(T, dtype=float)
    return np.asarray(pts, dtype=float) @ T[:3, :3].T + T[:3, 3]


def project_points(K: np.ndarray, pts_cam: np.ndarray) -> np.ndarray:
    """Pixel coordinates (N, 2) of camera-frame points (N, 3) under the pinhole K."""
    p = np.asarray(pts_cam, dtype=float) @ np.asarray(K, dtype=float).T
    return p[:, :2] / p[:, 2:3]


def add(T_est: np.ndarray, T_gt: np.ndarray, pts: np.ndarray) -> float:
    """ADD: mean distance (m) between model points at the estimated and the true pose.

    :param T_est: 4x4 estimated T_cam_obj (m). :param T_gt: 4x4 true T_cam_obj (m).
    :param pts: (N, 3) model points in the object frame (m).
    """
    return float(np.linalg.norm(transform_points(T_est, pts) - transform_points(T_gt, pts), axis=1).mean())


def adi(T_est: np.ndarray, T_gt: np.ndarray, pts: np.ndarray) -> float:
    """ADD-S (ADI): mean distance (m) from each true-pose point to its nearest estimated-pose point.

    :param T_est: 4x4 estimated T_cam_obj (m). :param T_gt: 4x4 true T_cam_obj (m).
    :param pts: (N, 3) model points in the object frame (m).
    """
    nn_dists, _ = cKDTree(transform_points(T_est, pts)).query(transform_points(T_gt, pts), k=1)
    return float(np.mean(nn_dists))


def re(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Rotation error (degrees) as bop_toolkit's pose_error.re: arccos((trace(R_est inv(R_gt)) - 1) / 2), the
    cosine clipped to [-1, 1], on the matrices as given (no projection onto SO(3)).

    :param R_est: 3x3 estimated rotation. :param R_gt: 3x3 true rotation.
    """
    R_est, R_gt = np.asarray(R_est, dtype=float), np.asarray(R_gt, dtype=float)
    if R_est.shape != (3, 3) or R_gt.shape != (3, 3):
        raise ValueError(f"re takes two 3x3 matrices, got {R_est.shape} and {R_gt.shape}")
    cos = 0.5 * (np.trace(R_est @ np.linalg.inv(R_gt)) - 1.0)
    return float(np.degrees(np.arccos(min(1.0, max(-1.0, float(cos))))))


def te(t_est: np.ndarray, t_gt: np.ndarray) -> float:
    """Translation error as bop_toolkit's pose_error.te: |t_gt - t_est| (in the vectors' units).

    :param t_est: 3-vector. :param t_gt: 3-vector.
    """
    t_est, t_gt = np.asarray(t_est, dtype=float).reshape(-1), np.asarray(t_gt, dtype=float).reshape(-1)
    if t_est.size != 3 or t_gt.size != 3:
        raise ValueError(f"te takes two 3-vectors, got sizes {t_est.size} and {t_gt.size}")
    return float(np.linalg.norm(t_gt - t_est))


def rotation_error_deg(T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """``re`` (degrees) of the rotation blocks of two 4x4 poses (or of two 3x3 rotations), as stored.

    :param T_est: estimated pose or rotation. :param T_gt: true pose or rotation.
    """
    return re(np.asarray(T_est, dtype=float)[:3, :3], np.asarray(T_gt, dtype=float)[:3, :3])


def accuracy_curve(errors: Sequence[float], max_threshold: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """The accuracy-threshold curve as the YCB-Video toolbox builds it, ready to plot as steps.

    Errors above max_threshold (or non-finite) become failures; the rest are sorted and accuracy at the
    k-th smallest is k / n over ALL n errors. Returns (thresholds, accuracy) padded with (0, 0) in front
    and (max_threshold, last accuracy) behind.

    :param errors: per-frame errors (e.g. ADD in m). :param max_threshold: the curve's end (m).
    """
    e = np.asarray(errors, dtype=float).reshape(-1)
    n = e.size
    if n == 0:
        return np.array([0.0, max_threshold]), np.array([0.0, 0.0])
    d = np.sort(np.where(np.isfinite(e) & (e <= max_threshold), e, np.inf))
    acc = np.arange(1, n + 1) / n
    keep = np.isfinite(d)
    d, acc = d[keep], acc[keep]
    last = acc[-1] if acc.size else 0.0
    return np.concatenate([[0.0], d, [max_threshold]]), np.concatenate([[0.0], acc, [last]])


def vocap_auc(errors: Sequence[float], max_threshold: float = 0.1) -> float:
    """Area under the accuracy-threshold curve up to max_threshold, in percent (YCB-Video VOCap).

    Exactly the toolbox's VOCap: curve as in accuracy_curve, precision made non-decreasing, then
    sum over the points where the threshold changes of (step width) x (accuracy at the step's right end),
    divided by max_threshold, times 100. No errors -> 0.

    :param errors: per-frame errors (m). :param max_threshold: the area's end (m), 0.1 in the toolbox.
    """
    mrec, mpre = accuracy_curve(errors, max_threshold)
    mpre = np.maximum.accumulate(mpre)
    i = np.nonzero(mrec[1:] != mrec[:-1])[0] + 1
    return float(np.sum((mrec[i] - mrec[i - 1]) * mpre[i]) / max_threshold * 100.0)


def fraction_within(
    rot_errors_deg: Sequence[float],
    trans_errors_m: Sequence[float],
    max_deg: float = 2.0,
    max_m: float = 0.002,
) -> float:
    """Fraction of frames whose rotation error < max_deg AND translation error < max_m (NaN fails).

    :param rot_errors_deg: per-frame rotation errors (deg). :param trans_errors_m: per-frame errors (m).
    :param max_deg: rotation bound (deg). :param max_m: translation bound (m).
    """
    r = np.asarray(rot_errors_deg, dtype=float)
    t = np.asarray(trans_errors_m, dtype=float)
    if r.size == 0:
        return 0.0
    ok = (_nan_inf(r) < max_deg) & (_nan_inf(t) < max_m)
    return float(np.mean(ok))


def symmetry_transforms(
    symmetries_discrete: Sequence[np.ndarray] = (),
    symmetries_continuous: Sequence[tuple[np.ndarray, np.ndarray]] = (),
    max_sym_disc_step: float = BOP_MAX_SYM_DISC_STEP,
) -> list[np.ndarray]:
    """The set of 4x4 symmetry transforms (identity first) as bop_toolkit's get_symmetry_transformations.

    Continuous symmetries (unit axis, offset in m) are discretised into ceil(pi / max_sym_disc_step)
    rotations about the axis through the offset, and composed with every discrete one.

    :param symmetries_discrete: 4x4 transforms (m). :param symmetries_continuous: (axis, offset m) pairs.
    :param max_sym_disc_step: fraction of the diameter the farthest vertex travels per step.
    """
    disc = [np.eye(4)] + [np.asarray(S, dtype=float) for S in symmetries_discrete]
    cont = []
    for axis, offset in symmetries_continuous:
        steps = int(np.ceil(np.pi / max_sym_disc_step))
        axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
        offset = np.asarray(offset, dtype=float)
        for i in range(steps):
            C = np.eye(4)
            C[:3, :3] = Rotation.from_rotvec(axis * (2.0 * np.pi * i / steps)).as_matrix()
            C[:3, 3] = offset - C[:3, :3] @ offset
            cont.append(C)
    if not cont:
        return disc
    return [C @ D for D in disc for C in cont]


def mssd(T_est: np.ndarray, T_gt: np.ndarray, pts: np.ndarray, syms: Sequence[np.ndarray]) -> float:
    """MSSD: min over symmetries S of the max distance (m) between points at T_est and at T_gt S.

    :param T_est: 4x4 estimated pose (m). :param T_gt: 4x4 true pose (m).
    :param pts: (N, 3) model points (m), usually the vertices.
    :param syms: 4x4 symmetries (symmetry_transforms).
    """
    p_est = transform_points(T_est, pts)
    return float(min(np.linalg.norm(p_est - transform_points(np.asarray(T_gt) @ S, pts), axis=1).max() for S in syms))


def mspd(T_est: np.ndarray, T_gt: np.ndarray, K: np.ndarray, pts: np.ndarray, syms: Sequence[np.ndarray]) -> float:
    """MSPD: min over symmetries S of the max distance (px) between projections at T_est and at T_gt S.

    :param T_est: 4x4 estimated pose (m). :param T_gt: 4x4 true pose (m). :param K: 3x3 camera matrix (px).
    :param pts: (N, 3) model points (m). :param syms: 4x4 symmetries (symmetry_transforms).
    """
    uv_est = project_points(K, transform_points(T_est, pts))
    return float(
        min(
            np.linalg.norm(uv_est - project_points(K, transform_points(np.asarray(T_gt) @ S, pts)), axis=1).max()
            for S in syms
        )
    )


def mssd_recall(
    errors_m: Sequence[float], diameter_m: float, thresholds: Sequence[float] = BOP_MSSD_THRESHOLDS
) -> float:
    """BOP MSSD average recall: mean over thresholds th of the fraction of errors < th * diameter.

    :param errors_m: per-frame MSSD (m; NaN/inf fail). :param diameter_m: object diameter (m).
    :param thresholds: fractions of the diameter.
    """
    e = _nan_inf(errors_m) / float(diameter_m)
    if e.size == 0:
        return 0.0
    return float(np.mean([np.mean(e < th) for th in thresholds]))


def mspd_recall(
    errors_px: Sequence[float], image_width: int, thresholds_px: Sequence[float] = BOP_MSPD_THRESHOLDS_PX
) -> float:
    """BOP MSPD average recall: errors scaled by 640 / image_width, mean over thresholds of fraction < th.

    :param errors_px: per-frame MSPD (px; NaN/inf fail). :param image_width: image width (px).
    :param thresholds_px: thresholds (px at 640 px width).
    """
    e = _nan_inf(errors_px) * (640.0 / float(image_width))
    if e.size == 0:
        return 0.0
    return float(np.mean([np.mean(e < th) for th in thresholds_px]))
