"""Per-frame confidence of a pose hypothesis: the probability that it is off by more than 2 cm or 20 degrees.

A pose is checked against the frame's depth alone (metres), with the model's surface samples that face the
camera at the pose (the tracker's own samples):

- ``agree`` / ``agree_tight``: the fraction whose pixel holds a depth within 10 mm / 4 mm of the sample
  (tracking.runtime.icp.depth_agreement, the tracker's old score);
- ``seen_through``: the fraction with an observed depth more than 10 mm *behind* the sample: the camera sees
  through where the object should be (free-space violation, the strongest sign of a wrong pose);
- ``in_front``: the fraction with a depth more than 10 mm in front (fingers, palm, another object);
- ``missing``: the fraction with no depth (holes, outside the image);
- ``residual``: the mean |observed - model| depth of the agreeing samples over the tolerance (an ICP residual);
- ``ring_*``: the silhouette check. The samples are splatted on a coarse grid over the image (cells of a few
  pixels, ~20 across the object) to give the pose's silhouette; the cells of a ring one to two cells outside
  it are looked up in the observed depth: at a correct pose they see something else (the background behind,
  ``ring_behind``; an occluder in front, ``ring_front``), while a pose that slid over a larger surface (the
  palm, a neighbouring box's face) has that surface go on past its outline (``ring_continues``).

A small verifier on these features (one hidden layer of 16 units; weights, standardization and the decision
threshold in a small JSON beside the model's card, ``loss_detector.json``, written by python -m
tracking.calibrate_loss) turns them into the probability that the pose is off; the threshold was chosen on
synthetic validation frames for recall >= 95 % of wrong poses at <= 1 % false alarms on correct ones (false
alarms first where both cannot be had). For a textured object the detector may also read COLOUR_FEATURES
(python -m tracking.calibrate_loss --colour): the object rendered at the pose against the frame's colours
where the depth agrees (this needs colour registered to depth, as the simulated and aligned RealSense streams
are; an untextured object has nothing to check).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from qgait.errors import InputError
from synth_data.objects.model import ObjectModel
from synth_data.renderer.raycast import Light, crop_window, render
from synth_data.sensor.intrinsics import Intrinsics
from tracking.runtime.frame import Frame, crop_frame
from tracking.runtime.icp import facing_points

DETECTOR_NAME = "loss_detector.json"
FORMAT = "qgait-loss-detector/1"
FEATURES = ("agree", "agree_tight", "seen_through", "in_front", "missing", "residual", "inner_agree",
            "inner_seen_through", "near_tight", "near_behind", "near_front", "ring_continues", "ring_behind",
            "ring_front", "ring_missing", "ring_continues_side", "ring_continues_tight", "ring_tight_side",
            "far_continues", "far_continues_side", "far_tight_side")
COLOUR_FEATURES = ("colour_ncc", "colour_contrast", "colour_visible")
"""Added for a textured object when its detector was calibrated with colour (see colour_features)."""


@dataclass(frozen=True)
class ConfidenceConfig:
    """Tolerances of the features (metres) and the silhouette grid (cells across the object's image)."""

    tolerance_m: float = 0.01
    tight_m: float = 0.004
    near_m: float = 0.03
    ring_tolerance_m: float = 0.01
    cells_across: int = 20
    colour_crop_px: int = 48


def _project(points: np.ndarray, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel coordinates (float u, v) and depth z of camera-frame points with z > 1 mm."""
    z = points[:, 2]
    ok = z > 1e-3
    p = points[ok]
    z = z[ok]
    return intrinsics.fx * p[:, 0] / z + intrinsics.cx, intrinsics.fy * p[:, 1] / z + intrinsics.cy, z


def _lookup(depth: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Observed depth at (rounded) pixels; 0 outside the image."""
    ui, vi = np.round(u).astype(np.int64), np.round(v).astype(np.int64)
    inside = (ui >= 0) & (ui < depth.shape[1]) & (vi >= 0) & (vi < depth.shape[0])
    out = np.zeros(len(ui), np.float64)
    out[inside] = depth[vi[inside], ui[inside]]
    return out


def pose_features(points_cam: np.ndarray, depth: np.ndarray, intrinsics: Intrinsics,
                  cfg: ConfidenceConfig = ConfidenceConfig()) -> np.ndarray:
    """The FEATURES of a pose: ``points_cam`` are the model's camera-facing samples at the pose (N, 3, camera
    frame, metres; tracking.runtime.icp.facing_points), ``depth`` the frame's depth (m, 0 = none)."""
    u, v, z = _project(points_cam, intrinsics)
    if len(z) < 3:
        return np.array([0, 0, 0, 0, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0], float)
    n = len(points_cam)
    d = _lookup(depth, u, v)
    has = d > 0
    diff = d - z
    agree = has & (np.abs(diff) < cfg.tolerance_m)
    through = has & (diff > cfg.tolerance_m)
    n_agree = int(agree.sum())
    residual = float(np.abs(diff[agree]).mean() / cfg.tolerance_m) if n_agree else 1.0
    grid = _Grid(u, v, z, cfg.cells_across)
    inner = grid.inner()
    n_inner = max(1, int(inner.sum()))
    f_obj = [n_agree / n, float((has & (np.abs(diff) < cfg.tight_m)).sum()) / n, float(through.sum()) / n,
             float((has & (diff < -cfg.tolerance_m)).sum()) / n, 1.0 - float(has.sum()) / n + (n - len(z)) / n,
             residual, float((agree & inner).sum()) / n_inner, float((through & inner).sum()) / n_inner]
    near = has & (np.abs(diff) < cfg.near_m)  # on or near the surface: the shape of the residuals there
    n_near = max(1, int(near.sum()))
    f_obj += [float((near & (np.abs(diff) < cfg.tight_m)).sum()) / n_near,
              float((near & (diff >= cfg.tight_m)).sum()) / n_near,
              float((near & (diff <= -cfg.tight_m)).sum()) / n_near]
    near_ring = grid.ring(depth, cfg.ring_tolerance_m, cfg.tight_m, 0, 2)
    far_ring = grid.ring(depth, cfg.ring_tolerance_m, cfg.tight_m, 2, 5)
    return np.array(f_obj + near_ring + [far_ring[0], far_ring[4], far_ring[6]], float)


def colour_features(model: ObjectModel, T: np.ndarray, frame: Frame, intrinsics: Intrinsics, light: Light,
                    cfg: ConfidenceConfig = ConfidenceConfig()) -> list[float]:
    """COLOUR_FEATURES of a pose: the object rendered at T in a crop about it, compared with the frame's colours on
    the pixels whose observed depth agrees with the rendering (fingers and other occluders left out): the
    normalized cross-correlation of their grey levels, the observed grey levels' spread over the rendering's
    (a plain surface where a textured face should be), and the fraction of the rendered pixels compared."""
    centre = model.bounding_sphere[0]
    window = crop_window(T, centre, model.diameter, intrinsics)
    cam = intrinsics.crop(*window, cfg.colour_crop_px)
    ren = render(model, T, cam, light=light, nthreads=1)
    obs_rgb, obs_depth = crop_frame(frame, window, cfg.colour_crop_px)
    mask = ren.mask > 0
    vis = mask & (obs_depth > 0) & (np.abs(obs_depth - ren.depth) < cfg.tolerance_m)
    n_mask = max(1, int(mask.sum()))
    if vis.sum() < 20:
        return [0.0, 0.0, float(vis.sum()) / n_mask]
    weights = np.array([0.299, 0.587, 0.114], np.float32)
    a = ren.rgb[vis].astype(np.float32) @ weights
    b = obs_rgb[vis].astype(np.float32) @ weights
    sa, sb = float(a.std()), float(b.std())
    ncc = float(((a - a.mean()) * (b - b.mean())).mean() / (sa * sb)) if sa > 1e-3 and sb > 1e-3 else 0.0
    return [ncc, sb / (sa + 1.0), float(vis.sum()) / n_mask]


def frame_features(det: LossDetector, model: ObjectModel, points: np.ndarray, normals: np.ndarray, T: np.ndarray,
                   frame: Frame, intrinsics: Intrinsics, light: Light) -> np.ndarray:
    """The features ``det`` reads for pose T on a frame: pose_features of the model's samples (model frame, as
    the tracker's), and colour_features when the detector was calibrated with colour."""
    facing, _ = facing_points(points, normals, T)
    f = pose_features(facing, frame.depth, intrinsics, det.cfg)
    if det.colour:
        f = np.concatenate([f, colour_features(model, T, frame, intrinsics, light, det.cfg)])
    return f


class _Grid:
    """The samples splatted on a coarse image grid (cells of ``cell`` px, about ``cells_across`` across the
    object): the pose's silhouette, closed over the gaps between samples, with each cell's nearest depth."""

    PAD = 3

    def __init__(self, u: np.ndarray, v: np.ndarray, z: np.ndarray, cells_across: int):
        self.u0, self.v0 = float(u.min()), float(v.min())
        self.cell = max(1.0, max(float(u.max()) - self.u0, float(v.max()) - self.v0) / cells_across)
        self.gu = ((u - self.u0) / self.cell).astype(np.int64) + self.PAD
        self.gv = ((v - self.v0) / self.cell).astype(np.int64) + self.PAD
        w, h = int(self.gu.max()) + self.PAD + 1, int(self.gv.max()) + self.PAD + 1
        zgrid = np.full((h, w), 1e3, np.float32)
        np.minimum.at(zgrid, (self.gv, self.gu), z.astype(np.float32))
        self.k3 = np.ones((3, 3), np.uint8)
        self.mask = cv2.morphologyEx((zgrid < 1e2).astype(np.uint8), cv2.MORPH_CLOSE, self.k3)
        self.zgrid = zgrid

    def inner(self) -> np.ndarray:
        """Which samples lie at least two cells inside the silhouette (a few mm of error leave them on it)."""
        core = cv2.erode(self.mask, self.k3, iterations=2)
        return core[self.gv, self.gu] > 0

    def ring(self, depth: np.ndarray, tol: float, tight: float, inner: int, outer: int) -> list[float]:
        """Fractions of a ring about the silhouette (cells ``inner`` + 1 to ``outer`` out) whose observed depth
        continues the object's nearest surface (within ``tol``), lies behind it, in front of it, or is
        missing; the largest fraction continuing on one side (of four, by the angle about the silhouette's
        centre); and the fraction continuing within ``tight`` (a plane going on, not a finger's edge), overall
        and on its side with the most."""
        grown = cv2.dilate(self.mask, self.k3, iterations=outer) > 0
        ring = grown & ((cv2.dilate(self.mask, self.k3, iterations=inner) if inner else self.mask) == 0)
        size = 2 * outer + 1
        z_adj = cv2.erode(self.zgrid, np.ones((size, size), np.uint8))  # nearest object depth around each cell
        rv, ru = np.nonzero(ring & (z_adj < 1e2))
        if len(rv) == 0:
            return [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
        d = _lookup(depth, self.u0 + (ru - self.PAD + 0.5) * self.cell, self.v0 + (rv - self.PAD + 0.5) * self.cell)
        za = z_adj[rv, ru].astype(np.float64)
        has = d > 0
        m = len(rv)
        cont = has & (np.abs(d - za) < tol)
        cy, cx = np.mean(self.gv), np.mean(self.gu)
        side = (((np.arctan2(rv - cy, ru - cx) + np.pi / 4) // (np.pi / 2)).astype(np.int64)) % 4
        count = np.maximum(np.bincount(side, minlength=4), 1)
        flat = has & (np.abs(d - za) < tight)
        per_side = np.bincount(side, weights=cont, minlength=4) / count
        flat_side = np.bincount(side, weights=flat, minlength=4) / count
        return [float(cont.sum()) / m, float((has & (d >= za + tol)).sum()) / m,
                float((has & (d <= za - tol)).sum()) / m, 1.0 - float(has.sum()) / m, float(per_side.max()),
                float(flat.sum()) / m, float(flat_side.max())]


@dataclass(frozen=True)
class LossDetector:
    """A calibrated verifier on pose_features: standardized features x = (f - mean) / scale, one hidden layer
    h = tanh(x W1 + b1), p(off) = sigmoid(h . w2 + b2) (trained with the two classes weighted alike); a pose
    is declared off when p(off) >= threshold."""

    mean: np.ndarray
    scale: np.ndarray
    w1: np.ndarray
    b1: np.ndarray
    w2: np.ndarray
    b2: float
    threshold: float
    cfg: ConfidenceConfig
    record: dict
    colour: bool = False  # reads COLOUR_FEATURES after FEATURES

    def p_off(self, features: np.ndarray) -> np.ndarray | float:
        """Probability that the pose(s) (features (..., F)) are off by more than the calibration's bound."""
        return mlp_forward(params_of(self), (np.asarray(features, float) - self.mean) / self.scale)

    def is_off(self, features: np.ndarray) -> bool:
        """Whether one pose's features say it is off."""
        return bool(self.p_off(features) >= self.threshold)


def params_of(det: LossDetector) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """(W1, b1, w2, b2) of a detector."""
    return det.w1, det.b1, det.w2, det.b2


def mlp_forward(params: tuple[np.ndarray, np.ndarray, np.ndarray, float], x: np.ndarray) -> np.ndarray | float:
    """sigmoid(tanh(x W1 + b1) . w2 + b2) for standardized features x (..., F)."""
    w1, b1, w2, b2 = params
    s = np.tanh(x @ w1 + b1) @ w2 + b2
    return 1.0 / (1.0 + np.exp(-np.clip(s, -50, 50)))


def detector_from_record(record: dict, where: str = "loss detector") -> LossDetector:
    """A LossDetector from its JSON record (InputError naming ``where`` when malformed)."""
    try:
        colour = tuple(record["features"]) == FEATURES + COLOUR_FEATURES
        if record.get("format") != FORMAT or not (colour or tuple(record["features"]) == FEATURES):
            raise ValueError(f"format {record.get('format')!r} / features {record.get('features')!r}")
        mean, scale, b1, w2 = (np.asarray(record[k], float) for k in ("mean", "scale", "b1", "w2"))
        w1 = np.asarray(record["w1"], float)
        f, h = len(record["features"]), len(b1)
        if not (mean.shape == scale.shape == (f,) and w1.shape == (f, h) and w2.shape == (h,)) or np.any(scale <= 0):
            raise ValueError("mean and scale need one value per feature (scale > 0), w1 features x hidden, w2 hidden")
        cfg = ConfidenceConfig(**record.get("config", {}))
        return LossDetector(mean, scale, w1, b1, w2, float(record["b2"]), float(record["threshold"]), cfg, record,
                            colour)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{where}: not a loss detector this version reads ({exc}); recalibrate with "
                         "python -m tracking.calibrate_loss") from None


def load_detector(model_dir: str | Path, mesh_sha256: str | None = None) -> LossDetector | None:
    """The model folder's calibrated detector (``loss_detector.json``), or None when it has none. A file
    calibrated for another mesh (its recorded sha256) is refused with an InputError."""
    path = Path(model_dir) / DETECTOR_NAME
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: not readable JSON ({exc}); recalibrate with python -m tracking.calibrate_loss") \
            from None
    if mesh_sha256 is not None and record.get("mesh_sha256") not in (None, mesh_sha256):
        raise InputError(f"{path}: calibrated for another mesh (sha256 {str(record.get('mesh_sha256'))[:12]}...); "
                         "recalibrate with python -m tracking.calibrate_loss for this model")
    return detector_from_record(record, str(path))


def fit_verifier(x: np.ndarray, y: np.ndarray, hidden: int = 16, l2: float = 1e-3, seed: int = 0,
                 sample_weight: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, tuple]:
    """Fit the one-hidden-layer verifier (weighted cross-entropy + l2 on the weights, L-BFGS): returns the
    features' mean and scale and (W1, b1, w2, b2)."""
    from scipy.optimize import minimize

    mean = x.mean(axis=0)
    scale = x.std(axis=0)
    scale[scale < 1e-6] = 1.0
    xs = (x - mean) / scale
    n, f = xs.shape
    sw = np.ones(n) if sample_weight is None else np.asarray(sample_weight, float)
    sw = sw / sw.sum()
    rng = np.random.default_rng(seed)
    sizes = (f * hidden, hidden, hidden, 1)

    def unpack(theta: np.ndarray) -> tuple:
        w1, b1, w2, b2 = np.split(theta, np.cumsum(sizes)[:-1])
        return w1.reshape(f, hidden), b1, w2, float(b2[0])

    def loss(theta: np.ndarray) -> tuple[float, np.ndarray]:
        w1, b1, w2, b2 = unpack(theta)
        h = np.tanh(xs @ w1 + b1)
        s = h @ w2 + b2
        p = 1.0 / (1.0 + np.exp(-np.clip(s, -50, 50)))
        eps = 1e-12
        value = -np.sum(sw * (y * np.log(p + eps) + (1 - y) * np.log(1 - p + eps)))
        value += l2 * (np.sum(w1 ** 2) + np.sum(w2 ** 2))
        g_s = sw * (p - y)
        g_w2 = h.T @ g_s + 2 * l2 * w2
        g_h = np.outer(g_s, w2) * (1 - h ** 2)
        g_w1 = xs.T @ g_h + 2 * l2 * w1
        return float(value), np.concatenate([g_w1.ravel(), g_h.sum(0), g_w2, [g_s.sum()]])

    theta0 = np.concatenate([rng.normal(0, 1 / np.sqrt(f), f * hidden), np.zeros(hidden),
                             rng.normal(0, 1 / np.sqrt(hidden), hidden), [0.0]])
    res = minimize(loss, theta0, jac=True, method="L-BFGS-B", options={"maxiter": 3000})
    return mean, scale, unpack(res.x)


def shape_symmetries(points_obj: np.ndarray, centre_obj: np.ndarray, tolerance_m: float = 0.001) -> np.ndarray:
    """The proper rotations about the object's centre among the 24 that permute its model axes (signed
    permutations, det +1) that map its surface samples (N, 3, model frame) onto its surface: half the samples,
    turned, lie as near the other half as they do unturned, within ``tolerance_m`` (95th percentiles of the
    nearest-neighbour distances): (K, 3, 3), the identity first. A cube has 24, a box of three distinct
    sides 4, most meshes only the identity. Depth cannot tell these poses apart."""
    from itertools import permutations, product

    from scipy.spatial import cKDTree

    tree = cKDTree(points_obj[::2])
    q = points_obj[1::2] - centre_obj
    reference = np.percentile(tree.query(points_obj[1::2])[0], 95)
    found = [np.eye(3)]
    for perm in permutations(range(3)):
        for signs in product((1.0, -1.0), repeat=3):
            S = np.zeros((3, 3))
            S[range(3), perm] = signs
            if np.linalg.det(S) < 0 or np.allclose(S, np.eye(3)):
                continue
            dist, _ = tree.query(q @ S.T + centre_obj)
            if np.percentile(dist, 95) < reference + tolerance_m:
                found.append(S)
    return np.array(found)


def pose_error(T_est: np.ndarray, T_true: np.ndarray, centre_obj: np.ndarray, symmetric: bool,
               symmetries: np.ndarray | None = None) -> tuple[float, float]:
    """(Error of the object's centre in metres, rotation error in degrees): the rotation to the nearest of
    the true pose's ``symmetries`` (rotations S of the model, pose R S; shape_symmetries), 0 for a symmetric
    object (card), whose rotation neither depth nor the label can see."""
    c_est = T_est[:3, :3] @ centre_obj + T_est[:3, 3]
    c_true = T_true[:3, :3] @ centre_obj + T_true[:3, 3]
    if symmetric:
        return float(np.linalg.norm(c_est - c_true)), 0.0
    syms = np.eye(3)[None] if symmetries is None else symmetries
    R_true = T_true[:3, :3] @ syms  # (K, 3, 3)
    cos = (np.einsum("ij,kij->k", T_est[:3, :3], R_true) - 1) / 2  # trace(R_est^T R_k)
    return float(np.linalg.norm(c_est - c_true)), float(np.degrees(np.arccos(np.clip(cos.max(), -1, 1))))


def is_off_label(t_err_m: float, r_err_deg: float, translation_m: float = 0.02, rotation_deg: float = 20.0) -> bool:
    """The ground-truth label: off by more than ``translation_m`` or ``rotation_deg``."""
    return t_err_m > translation_m or r_err_deg > rotation_deg
