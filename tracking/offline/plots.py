"""Evaluation plots (matplotlib, Agg backend, PNG): data in, PNG path out, written atomically.

Trajectory angles are the extrinsic x-y-z Euler angles (roll about the camera's x, pitch about y, yaw
about z) of R_cam_obj in degrees; the true angles are unwrapped over time and each estimated angle is
shown in the turn (+-360 deg) nearest the true one, so a small error never shows as a 360 deg jump.
Frames where the tracker reported ``lost`` are shaded.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from qgait.io import save_figure  # noqa: E402
from tracking.offline.metrics import accuracy_curve, vocap_auc  # noqa: E402

LOST_COLOR = "tab:red"
LOST_ALPHA = 0.15


def lost_spans(t: np.ndarray, lost: np.ndarray) -> list[tuple[float, float]]:
    """(start, end) times of the runs of lost frames; each frame covers half a step either side."""
    t = np.asarray(t, dtype=float)
    lost = np.asarray(lost, dtype=bool)
    if t.size == 0 or not lost.any():
        return []
    dt = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    spans, start = [], None
    for i, flag in enumerate(lost):
        if flag and start is None:
            start = i
        if start is not None and (not flag or i == len(lost) - 1):
            end = i if flag else i - 1
            spans.append((t[start] - dt / 2, t[end] + dt / 2))
            start = None
    return spans


def _shade(ax: plt.Axes, spans: list[tuple[float, float]], label: bool) -> None:
    for k, (a, b) in enumerate(spans):
        ax.axvspan(a, b, color=LOST_COLOR, alpha=LOST_ALPHA, lw=0, label="lost" if label and k == 0 else None)


def plot_errors_over_time(
    path: Path | str,
    t_s: np.ndarray,
    rot_err_deg: np.ndarray,
    trans_err_mm: np.ndarray,
    add_mm: np.ndarray,
    adds_mm: np.ndarray,
    lost: np.ndarray,
    title: str = "",
) -> Path:
    """Rotation (deg), translation (mm) and ADD / ADD-S (mm) errors against time (s), lost spans shaded."""
    spans = lost_spans(t_s, lost)
    fig, axes = plt.subplots(3, 1, figsize=(10, 7.5), sharex=True)
    rows = [
        (axes[0], [(rot_err_deg, "rotation error", "tab:blue")], "rotation error (deg)"),
        (axes[1], [(trans_err_mm, "translation error", "tab:green")], "translation error (mm)"),
        (axes[2], [(add_mm, "ADD", "tab:purple"), (adds_mm, "ADD-S", "tab:orange")], "ADD / ADD-S (mm)"),
    ]
    for i, (ax, series, ylabel) in enumerate(rows):
        for y, name, color in series:
            ax.plot(t_s, np.where(np.isfinite(y), y, np.nan), color=color, lw=1.0, label=name)
        _shade(ax, spans, label=True)
        ax.set_ylabel(ylabel)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
        if i == 0 and title:
            ax.set_title(title)
    axes[-1].set_xlabel("time (s)")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_accuracy_curves(
    path: Path | str, add_m: np.ndarray, adds_m: np.ndarray, max_threshold_m: float = 0.1, title: str = ""
) -> Path:
    """ADD and ADD-S accuracy against threshold (mm) up to max_threshold_m, AUC (VOCap) in the legend."""
    fig, ax = plt.subplots(figsize=(6.5, 5))
    for errs, name, color in ((add_m, "ADD", "tab:purple"), (adds_m, "ADD-S", "tab:orange")):
        x, y = accuracy_curve(errs, max_threshold_m)
        ax.step(
            x * 1000.0,
            y,
            where="post",
            color=color,
            lw=1.8,
            label=f"{name} (AUC {vocap_auc(errs, max_threshold_m):.2f})",
        )
    ax.set_xlim(0, max_threshold_m * 1000.0)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("distance threshold (mm)")
    ax.set_ylabel("accuracy (fraction of frames)")
    ax.set_title(title or "ADD / ADD-S accuracy-threshold curves")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    return save_figure(fig, path)


def euler_deg(T: np.ndarray) -> np.ndarray:
    """Extrinsic x-y-z Euler angles (roll, pitch, yaw; deg) of (N, 4, 4) poses; NaN rows for NaN poses."""
    T = np.asarray(T, dtype=float)
    out = np.full((len(T), 3), np.nan)
    ok = np.all(np.isfinite(T[:, :3, :3]), axis=(1, 2))
    if ok.any():
        out[ok] = Rotation.from_matrix(T[ok, :3, :3]).as_euler("xyz", degrees=True)
    return out


def _unwrap_deg(a: np.ndarray) -> np.ndarray:
    out = a.copy()
    ok = np.isfinite(a)
    out[ok] = np.degrees(np.unwrap(np.radians(a[ok])))
    return out


def plot_trajectory(
    path: Path | str, t_s: np.ndarray, T_est: np.ndarray, T_gt: np.ndarray, lost: np.ndarray, title: str = ""
) -> Path:
    """Estimated vs true roll, pitch, yaw (deg) and x, y, z (mm) of T_cam_obj against time, lost shaded."""
    T_est = np.asarray(T_est, dtype=float)
    T_gt = np.asarray(T_gt, dtype=float)
    ang_gt = np.stack([_unwrap_deg(c) for c in euler_deg(T_gt).T], axis=1)
    ang_est = euler_deg(T_est)
    ang_est = ang_gt + (ang_est - ang_gt + 180.0) % 360.0 - 180.0
    xyz_gt, xyz_est = T_gt[:, :3, 3] * 1000.0, T_est[:, :3, 3] * 1000.0
    spans = lost_spans(t_s, lost)
    fig, axes = plt.subplots(3, 2, figsize=(12, 8), sharex=True)
    names = ["roll, about x", "pitch, about y", "yaw, about z"]
    for i in range(3):
        for col, (est, gt, label, unit) in enumerate(
            ((ang_est, ang_gt, names[i], "deg"), (xyz_est, xyz_gt, "xyz"[i], "mm"))
        ):
            ax = axes[i, col]
            ax.plot(t_s, gt[:, i], color="black", lw=1.2, label="true")
            ax.plot(t_s, est[:, i], color="tab:blue", lw=1.0, ls="--", label="estimated")
            _shade(ax, spans, label=True)
            ax.set_ylabel(f"{label} ({unit})")
            ax.grid(alpha=0.3)
            if i == 0:
                ax.legend(loc="upper right", fontsize=8)
    axes[0, 0].set_title("orientation of the object in the camera frame")
    axes[0, 1].set_title("position of the object in the camera frame")
    axes[-1, 0].set_xlabel("time (s)")
    axes[-1, 1].set_xlabel("time (s)")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path)
