"""Pictures of a closed-loop run (matplotlib Agg, PNG, written atomically), like the paper's Fig. 8 and 9.

- :func:`plot_distance`: rotation (deg, geodesic) and translation (mm, over y, z) distance to the goal over
  time, true (line) and tracked (dots), with each action's span shaded by its mode and the tolerances;
- :func:`plot_rpy`: true vs tracked roll, pitch, yaw (deg, hand frame, extrinsic x-y-z) over time with the
  goal's values;
- :func:`contact_sheet`: a few camera frames, cropped around the object, with the tracked pose's model
  outline and axes (x red, y green, z blue) drawn on them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import cv2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from control.core.rotations import geodesic_angle, wrap_angle  # noqa: E402
from control.core.translation import yz_translation_error  # noqa: E402
from qgait.io import save_figure  # noqa: E402
from synth_data.training.preview import write_png  # noqa: E402

MODE_COLOURS = {"rot_x": "tab:red", "rot_z": "tab:blue", "trans_y": "tab:green", "trans_z": "tab:purple"}


def _shade_actions(ax, spans: Sequence[tuple[float, float, str]]) -> None:
    """Shade each action's time span (t0, t1, mode) in its mode's colour."""
    for t0, t1, mode in spans:
        ax.axvspan(t0, t1, color=MODE_COLOURS.get(mode, "0.5"), alpha=0.12, lw=0)


def _legend_modes(ax, spans) -> None:
    """Legend patches for the modes that occur."""
    from matplotlib.patches import Patch

    seen = sorted({m for _, _, m in spans})
    handles, labels = ax.get_legend_handles_labels()
    handles += [Patch(color=MODE_COLOURS.get(m, "0.5"), alpha=0.3) for m in seen]
    labels += seen
    ax.legend(handles, labels, fontsize=7, ncol=3, loc="upper right")


def plot_distance(t_true: np.ndarray, T_true: np.ndarray, t_track: np.ndarray, T_track: np.ndarray,
                  T_goal: np.ndarray, spans: Sequence[tuple[float, float, str]], tau_R: float, tau_T: float,
                  path: str | Path, title: str) -> Path:
    """Distance to the goal over time (s): rotation in deg, translation over y, z in mm; true and tracked."""
    dR_true = np.degrees(np.atleast_1d(geodesic_angle(T_true[:, :3, :3], T_goal[:3, :3])))
    dR_track = np.degrees(np.atleast_1d(geodesic_angle(T_track[:, :3, :3], T_goal[:3, :3]))) if len(T_track) else []
    dT_true = [yz_translation_error(T[:3, 3], T_goal[:3, 3]) * 1e3 for T in T_true]
    dT_track = [yz_translation_error(T[:3, 3], T_goal[:3, 3]) * 1e3 for T in T_track]
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True, gridspec_kw={"height_ratios": [2, 1]})
    for ax in (ax1, ax2):
        _shade_actions(ax, spans)
        ax.grid(alpha=0.3)
    ax1.plot(t_true, dR_true, "-", color="k", lw=1.2, label="true")
    ax1.plot(t_track, dR_track, ".", color="tab:orange", ms=3, label="tracked")
    ax1.axhline(math.degrees(tau_R), color="tab:green", ls=":", lw=1, label="tau_R")
    ax1.set_ylabel("rotation to goal (deg)")
    _legend_modes(ax1, spans)
    ax2.plot(t_true, dT_true, "-", color="k", lw=1.2, label="true")
    ax2.plot(t_track, dT_track, ".", color="tab:orange", ms=3, label="tracked")
    ax2.axhline(tau_T * 1e3, color="tab:green", ls=":", lw=1, label="tau_T")
    ax2.set_ylabel("translation y,z (mm)")
    ax2.set_xlabel("time (s, simulated)")
    ax2.legend(fontsize=7, loc="upper right")
    ax1.set_title(title)
    fig.tight_layout()
    return save_figure(fig, path)


def continuous_rpy(R: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (deg, extrinsic x-y-z) of stacked rotations (N, 3, 3), unwrapped over N."""
    if len(R) == 0:
        return np.zeros((0, 3))
    return np.degrees(np.unwrap(Rotation.from_matrix(R).as_euler("xyz"), axis=0))


def near_branch(values_deg: np.ndarray, reference_deg: np.ndarray) -> np.ndarray:
    """Angles (deg) moved by multiples of 360 to lie within 180 of a reference (same shape or broadcast)."""
    return reference_deg + np.degrees(wrap_angle(np.radians(values_deg - reference_deg)))


def plot_rpy(t_true: np.ndarray, T_true: np.ndarray, t_track: np.ndarray, T_track: np.ndarray,
             T_goal: np.ndarray, spans: Sequence[tuple[float, float, str]], path: str | Path, title: str) -> Path:
    """True (line) vs tracked (dots) roll, pitch, yaw (deg) over time (s), with the goal's (dashed)."""
    true = continuous_rpy(T_true[:, :3, :3])
    track = Rotation.from_matrix(T_track[:, :3, :3]).as_euler("xyz", degrees=True) if len(T_track) else np.zeros((0, 3))
    if len(track):  # put each tracked value on the branch of the true curve at the nearest time
        j = np.clip(np.searchsorted(t_true, t_track), 0, len(t_true) - 1)
        track = near_branch(track, true[j])
    goal = near_branch(Rotation.from_matrix(T_goal[:3, :3]).as_euler("xyz", degrees=True), true[-1])
    fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    for i, (ax, name) in enumerate(zip(axes, ("roll (x)", "pitch (y)", "yaw (z)"), strict=True)):
        _shade_actions(ax, spans)
        ax.plot(t_true, true[:, i], "-", color="k", lw=1.2, label="true")
        ax.plot(t_track, track[:, i], ".", color="tab:orange", ms=3, label="tracked")
        ax.axhline(goal[i], color="tab:green", ls="--", lw=1, label="goal")
        ax.set_ylabel(f"{name} (deg)")
        ax.grid(alpha=0.3)
    _legend_modes(axes[0], spans)
    axes[-1].set_xlabel("time (s, simulated)")
    axes[0].set_title(title)
    fig.tight_layout()
    return save_figure(fig, path)


def draw_pose(rgb: np.ndarray, model, T_cam_obj: np.ndarray, cam, colour=(0, 255, 0)) -> np.ndarray:
    """A copy of ``rgb`` with the model's silhouette outline at T_cam_obj and its axes (x red, y green,
    z blue, 0.6 diameters long from the bounding-sphere centre) drawn on it."""
    from synth_data.renderer.raycast import render

    out = rgb.copy()
    mask = (render(model, T_cam_obj, cam, nthreads=1).mask > 0).astype(np.uint8)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(out, contours, -1, colour, 1, cv2.LINE_AA)
    c = np.asarray(model.bounding_sphere[0], float)
    L = 0.6 * model.diameter
    pts = np.array([c, c + [L, 0, 0], c + [0, L, 0], c + [0, 0, L]]) @ T_cam_obj[:3, :3].T + T_cam_obj[:3, 3]
    if np.all(pts[:, 2] > 0.01):
        uv = np.round(cam.project(pts)).astype(int)
        for j, axis_colour in enumerate(((255, 0, 0), (0, 255, 0), (0, 0, 255))):
            cv2.line(out, tuple(uv[0]), tuple(uv[j + 1]), axis_colour, 2, cv2.LINE_AA)
    return out


def crop_around(rgb: np.ndarray, centre_px: np.ndarray, side: int, out_px: int) -> np.ndarray:
    """A square crop of ``side`` px centred on a pixel (clamped inside the image), resized to ``out_px``."""
    h, w = rgb.shape[:2]
    side = min(side, h, w)
    x0 = int(np.clip(round(centre_px[0] - side / 2), 0, w - side))
    y0 = int(np.clip(round(centre_px[1] - side / 2), 0, h - side))
    return cv2.resize(rgb[y0:y0 + side, x0:x0 + side], (out_px, out_px), interpolation=cv2.INTER_LINEAR)


def contact_sheet(tiles: Sequence[np.ndarray], labels: Sequence[str], path: str | Path, columns: int = 4) -> Path:
    """Tiles (same size, RGB uint8) in a grid with a label strip under each; written as PNG."""
    if not tiles:
        raise ValueError("contact_sheet: no tiles")
    h, w = tiles[0].shape[:2]
    strip = 34
    rows = math.ceil(len(tiles) / columns)
    sheet = np.full((rows * (h + strip), columns * w, 3), 255, np.uint8)
    for i, (tile, label) in enumerate(zip(tiles, labels, strict=True)):
        r, c = divmod(i, columns)
        y, x = r * (h + strip), c * w
        sheet[y:y + h, x:x + w] = tile
        for j, line in enumerate(label.split("\n")[:2]):
            cv2.putText(sheet, line, (x + 4, y + h + 14 + 15 * j), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1,
                        cv2.LINE_AA)
    write_png(path, sheet)
    return Path(path)


def plot_fig8(runs: Sequence[dict], path: str | Path, title: str, goals: Sequence[tuple[float, np.ndarray]] = (),
              shade: int = 0) -> Path:
    """The paper's Fig. 8: roll, pitch, yaw (deg) and x, y, z (mm, hand frame) over time (s) for one or more
    trials, true (line) against tracked (dots), the mode spans of trial ``shade`` shaded, and the goals
    (``(t_from, T_goal)``: each goal's values dashed from the time it was set).

    Each run is a dict with ``t_true`` (N,), ``T_true`` (N, 4, 4), ``t_track`` (M,), ``T_track`` (M, 4, 4),
    ``spans`` [(t0, t1, mode)] and ``label``.
    """
    fig, axes = plt.subplots(6, 1, figsize=(10, 11), sharex=True)
    names = ("roll (x, deg)", "pitch (y, deg)", "yaw (z, deg)", "x (mm)", "y (mm)", "z (mm)")
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    if runs and 0 <= shade < len(runs):
        for ax in axes:
            _shade_actions(ax, runs[shade]["spans"])
    ref = None
    for n, run in enumerate(runs):
        c = colours[n % len(colours)]
        T_true = np.asarray(run["T_true"])
        if len(T_true) == 0:
            continue
        true = continuous_rpy(T_true[:, :3, :3])
        if ref is None:
            ref = true[0]
        true = true + 360.0 * np.round((ref - true[0]) / 360.0)  # every trial on the first one's branch
        t_true = np.asarray(run["t_true"])
        T_track = np.asarray(run["T_track"]) if len(run["T_track"]) else np.zeros((0, 4, 4))
        t_track = np.asarray(run["t_track"])
        for i in range(3):
            axes[i].plot(t_true, true[:, i], "-", color=c, lw=1.0, label=f"{run['label']} true" if i == 0 else None)
            axes[3 + i].plot(t_true, T_true[:, i, 3] * 1e3, "-", color=c, lw=1.0)
        if len(T_track):
            tr = Rotation.from_matrix(T_track[:, :3, :3]).as_euler("xyz", degrees=True)
            j = np.clip(np.searchsorted(t_true, t_track), 0, len(t_true) - 1)
            tr = near_branch(tr, true[j])
            for i in range(3):
                axes[i].plot(t_track, tr[:, i], ".", color=c, ms=1.5, alpha=0.5,
                             label=f"{run['label']} tracked" if (i == 0 and n == 0) else None)
                axes[3 + i].plot(t_track, T_track[:, i, 3] * 1e3, ".", color=c, ms=1.5, alpha=0.5)
    ends = [float(np.asarray(r["t_true"])[-1]) for r in runs if len(r["t_true"])]
    t_end = max(ends) if ends else 1.0
    first = next((r for r in runs if len(r["t_true"])), None)
    for k, (t_from, Tg) in enumerate(goals):
        t_to = goals[k + 1][0] if k + 1 < len(goals) else t_end
        g = Rotation.from_matrix(np.asarray(Tg)[:3, :3]).as_euler("xyz", degrees=True)
        if first is not None:  # on the branch of the first trial's curve where this goal ends
            tt = np.asarray(first["t_true"])
            rpy = continuous_rpy(np.asarray(first["T_true"])[:, :3, :3])
            rpy = rpy + 360.0 * np.round((ref - rpy[0]) / 360.0)
            g = near_branch(g, rpy[int(np.clip(np.searchsorted(tt, t_to) - 1, 0, len(tt) - 1))])
        for i in range(3):
            axes[i].plot([t_from, t_to], [g[i], g[i]], "--", color="tab:green", lw=1.0,
                         label="goal" if (i == 0 and k == 0) else None)
            axes[3 + i].plot([t_from, t_to], [Tg[i, 3] * 1e3] * 2, "--", color="tab:green", lw=1.0)
    for ax, name in zip(axes, names, strict=True):
        ax.set_ylabel(name, fontsize=8)
        ax.grid(alpha=0.3)
    if runs:
        _legend_modes(axes[0], runs[shade]["spans"] if 0 <= shade < len(runs) else [])
    axes[-1].set_xlabel("time (s, simulated)")
    axes[0].set_title(title)
    fig.tight_layout()
    return save_figure(fig, path)
