"""Photometric rotation refinement: the rotation of a textured object about its centre, from its colours.

Depth cannot fix a sphere's rotation (nor a cylinder's about its axis); its texture can. This is
direct image alignment (Lucas-Kanade, Gauss-Newton with Huber weights) of the observed colour crop
against the model's albedo rendered at the current estimate, over a small rotation ``omega``
(rad, camera frame) about the object's centre, which stays where it is:

    I_obs,c(u)  ~  S_c(u) * A_c(u - du(u; omega)),       S_c(u) = k_c + n(u) . L_c

``A`` is the unlit albedo rendering, ``n`` its camera-frame normals and ``S`` a Lambertian shading
field with an ambient term and a light vector per colour channel (absorbing exposure and white
balance), fitted by linear least squares each iteration; ``du`` is the pixel motion a rotation
``omega`` gives the surface point seen at ``u``. Pixels are used only inside the rendered
silhouette (eroded) where the observed depth agrees with the rendered one, so fingers and holes are
left out. The albedo is rendered once; each iteration warps its surface points by the current rotation
and samples the observed crop there, with the smoothing of ``blur_sigmas_px`` (coarse to fine).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from qgait.so3 import exp_so3, log_so3
from synth_data.objects.model import ObjectModel
from synth_data.renderer.raycast import Light, RenderResult, crop_window, render
from synth_data.sensor.intrinsics import Intrinsics
from tracking.runtime.frame import Frame, crop_frame

ALBEDO_LIGHT = Light(direction=(0.0, 0.0, 1.0), diffuse=0.0, ambient=1.0)
"""Renders the surface colour alone (no shading)."""


@dataclass(frozen=True)
class PhotometricConfig:
    """Window size, iterations, smoothing schedule (crop pixels), gates and robust weights."""

    max_px: int = 48  # the window is rendered at native resolution, or resampled down to this many pixels
    blur_sigmas_px: tuple[float, ...] = (1.2, 0.8)  # Gaussian smoothing of each iteration, coarse to fine
    depth_gate_m: float = 0.01  # observed depth must agree with the rendering this well (else: occluder, hole)
    erode_px: int = 2  # silhouette pixels left out (they mix object and background)
    huber: float = 1.5  # Huber threshold in robust standard deviations of the residual
    min_pixels: int = 150
    max_step_rad: float = 0.15  # a larger step in one iteration is clipped to this
    converged_rad: float = 2e-4


@dataclass
class PhotometricResult:
    """The refined pose (4x4, metres), whether it was accepted, iterations run, pixels used, and the
    robust RMS colour residual (0-255 grey levels) before and after."""

    T_cam_obj: np.ndarray
    accepted: bool
    iterations: int
    pixels: int
    residual_before: float
    residual_after: float


def has_texture(model: ObjectModel) -> bool:
    """Whether the model's surface colour varies (a texture, or vertex colours), so colour can show rotation."""
    if model.textures:
        return True
    return model.vertex_colours is not None and float(np.ptp(model.vertex_colours, axis=0).max()) > 0.05


def rotate_about(T: np.ndarray, omega: np.ndarray, centre_obj: np.ndarray) -> np.ndarray:
    """T rotated by ``omega`` (axis-angle, rad, camera frame) about the object point ``centre_obj`` (model
    frame, metres), which keeps its camera-frame position."""
    R_delta = exp_so3(np.asarray(omega, float))
    c_cam = T[:3, :3] @ centre_obj + T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R_delta @ T[:3, :3]
    out[:3, 3] = c_cam - out[:3, :3] @ centre_obj
    return out


def rotation_jacobian(points_cam: np.ndarray, centre_cam: np.ndarray, cam: Intrinsics) -> np.ndarray:
    """(N, 2, 3): pixel motion (crop pixels) per rad of rotation (camera frame) about ``centre_cam`` of the
    surface points ``points_cam`` (N, 3 metres): du = J_proj (omega x v) = -J_proj [v]x omega."""
    x, y, z = points_cam[:, 0], points_cam[:, 1], points_cam[:, 2]
    v = points_cam - centre_cam
    J_proj = np.zeros((len(z), 2, 3))
    J_proj[:, 0, 0] = cam.fx / z
    J_proj[:, 0, 2] = -cam.fx * x / z**2
    J_proj[:, 1, 1] = cam.fy / z
    J_proj[:, 1, 2] = -cam.fy * y / z**2
    neg_skew = np.zeros((len(z), 3, 3))  # -[v]x
    neg_skew[:, 0, 1], neg_skew[:, 0, 2] = v[:, 2], -v[:, 1]
    neg_skew[:, 1, 0], neg_skew[:, 1, 2] = -v[:, 2], v[:, 0]
    neg_skew[:, 2, 0], neg_skew[:, 2, 1] = v[:, 1], -v[:, 0]
    return J_proj @ neg_skew


def _huber_weights(r: np.ndarray, k: float) -> tuple[np.ndarray, float]:
    """Huber IRLS weights for residuals r (any shape), with one robust scale (1.4826 x the median absolute
    residual, at least one grey level); returns (weights, scale)."""
    scale = max(1.4826 * float(np.median(np.abs(r))), 1.0)
    a = np.abs(r) * (1.0 / (k * scale))
    return 1.0 / np.maximum(a, 1.0), scale


def _shading_basis(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The shading model's basis (1, n_x, n_y, n_z) per pixel, (N, 4), and its outer products, (N, 16)."""
    basis = np.concatenate([np.ones((len(normals), 1)), normals], axis=1)
    return basis, (basis[:, :, None] * basis[:, None, :]).reshape(len(basis), 16)


def _fit_shading(obs: np.ndarray, albedo: np.ndarray, basis: tuple[np.ndarray, np.ndarray],
                 w: np.ndarray) -> np.ndarray:
    """Per-channel shading S (N, 3) = k_c + n . L_c fitted by weighted least squares to obs ~ S * albedo
    (normal equations of the four unknowns per channel, all channels at once)."""
    b, outer = basis
    wa = w * albedo
    G = ((wa * albedo).T @ outer).reshape(3, 4, 4)
    rhs = (wa * obs).T @ b  # (3, 4)
    G += (1e-6 * (np.trace(G, axis1=1, axis2=2) + 1.0))[:, None, None] * np.eye(4)
    coef = np.linalg.solve(G, rhs[..., None])[..., 0]  # (3, 4)
    return b @ coef.T


def _fit(obs: np.ndarray, albedo: np.ndarray, basis: tuple[np.ndarray, np.ndarray],
         huber: float) -> tuple[np.ndarray, ...]:
    """Shading fit with Huber reweighting: shading S, residuals r = obs - S * albedo, weights, and the
    robust RMS residual (residuals clipped at 3 robust sigma)."""
    w = np.ones_like(obs)
    for _ in range(2):  # shading, robust weights from its residuals, shading again
        S = _fit_shading(obs, albedo, basis, w)
        r = obs - S * albedo
        w, scale = _huber_weights(r, huber)
    rms = float(np.sqrt(np.mean(np.minimum(r**2, (3 * scale) ** 2))))
    return S, r, w, rms


def _window(model: ObjectModel, T: np.ndarray, intrinsics: Intrinsics, centre_obj: np.ndarray,
            cfg: PhotometricConfig) -> tuple[tuple[float, float, float], int]:
    """The crop around the object's projected centre (x0, y0, side pixels) and its resolution."""
    window = crop_window(T, centre_obj, model.diameter, intrinsics)
    return window, int(np.clip(np.ceil(window[2]), 16, cfg.max_px))


@dataclass
class Template:
    """What an alignment needs from one crop: the albedo rendering (ALBEDO_LIGHT) of the model at
    ``T_cam_obj`` (4x4, metres) through the crop intrinsics ``cam``, and the frame's colour (uint8) and
    depth (metres) resampled to the same crop. Its depth and mask also serve ICP (tracking.runtime.tracker)."""

    render: RenderResult
    cam: Intrinsics
    T_cam_obj: np.ndarray
    obs_rgb: np.ndarray
    obs_depth: np.ndarray


def albedo_template(model: ObjectModel, T_cam_obj: np.ndarray, frame: Frame, intrinsics: Intrinsics,
                    centre_obj: np.ndarray, cfg: PhotometricConfig = PhotometricConfig()) -> Template:
    """The Template of the crop around the object's centre at T_cam_obj: ``crop_window``'s square at native
    resolution, or resampled to ``cfg.max_px`` pixels when larger."""
    T = np.asarray(T_cam_obj, float)
    window, px = _window(model, T, intrinsics, centre_obj, cfg)
    cam = intrinsics.crop(*window, px)
    obs_rgb, obs_depth = crop_frame(frame, window, px)
    return Template(render(model, T, cam, light=ALBEDO_LIGHT, nthreads=1), cam, T, obs_rgb, obs_depth)


def _sample(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear samples of an image (H, W, C) float32 at pixel positions uv (N, 2): (N, C); 0 outside."""
    m = uv.astype(np.float32).reshape(-1, 1, 2)
    out = cv2.remap(image, m[..., 0], m[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    return out.reshape(len(uv), -1).astype(float)


def refine_rotation(model: ObjectModel, T_cam_obj: np.ndarray, frame: Frame, intrinsics: Intrinsics,
                    centre_obj: np.ndarray, cfg: PhotometricConfig = PhotometricConfig(),
                    template: Template | None = None) -> PhotometricResult:
    """Refine the rotation of T_cam_obj about ``centre_obj`` (model frame, metres) so that the model's
    texture lines up with the frame's colours; the centre's position is kept.

    The albedo is rendered once (``template``; at T_cam_obj when not given; one rendered at a nearby pose
    of the same frame, such as the tracker's prior, serves as well: its surface points are first moved to
    T_cam_obj); each Gauss-Newton step then samples the observed crop where the template's surface points
    land under the current rotation (a warp through the rendered depth), with the template's gradients as
    the Jacobian (inverse compositional). Each rotation is scored by its robust colour residual at the
    finest smoothing; the best is returned, and accepted only where it beats T_cam_obj's own."""
    T0 = np.asarray(T_cam_obj, float)
    own = template is None
    if own:
        template = albedo_template(model, T0, frame, intrinsics, centre_obj, cfg)
    ren, cam, T_ref = template.render, template.cam, template.T_cam_obj
    obs_rgb, obs_depth = template.obs_rgb.astype(np.float32), template.obs_depth
    kernel = np.ones((2 * cfg.erode_px + 1,) * 2, np.uint8)
    inner = cv2.erode((ren.mask > 0).astype(np.uint8), kernel).astype(bool)
    vv, uu = np.nonzero(inner)
    z = ren.depth[inner].astype(float)
    pts = np.stack([(uu - cam.cx) / cam.fx * z, (vv - cam.cy) / cam.fy * z, z], axis=1)
    n0 = ren.normals[inner].astype(float)
    c = T0[:3, :3] @ centre_obj + T0[:3, 3]
    if not own:  # the template's surface points, moved to T_cam_obj (about and with the centre)
        c_ref = T_ref[:3, :3] @ centre_obj + T_ref[:3, 3]
        R_start = T0[:3, :3] @ T_ref[:3, :3].T
        pts = c + (pts - c_ref) @ R_start.T
        n0 = n0 @ R_start.T
    albedo_img = ren.rgb.astype(np.float32)
    fine = min(cfg.blur_sigmas_px)
    obs_fine = cv2.GaussianBlur(obs_rgb, (0, 0), fine)
    A_fine = cv2.GaussianBlur(albedo_img, (0, 0), fine)[inner].astype(float)
    R_w = np.eye(3)
    best_R, best_rms, first, pixels, it = R_w, np.inf, np.inf, 0, 0
    for it, sigma in enumerate((*cfg.blur_sigmas_px, None), start=1):  # the last pass only scores
        q = c + (pts - c) @ R_w.T  # where the template's surface points are under the current rotation
        uv = np.stack([cam.fx * q[:, 0] / q[:, 2] + cam.cx, cam.fy * q[:, 1] / q[:, 2] + cam.cy], axis=1)
        z_obs = _sample(obs_depth[..., None], uv)[:, 0]
        valid = (z_obs > 0) & (np.abs(z_obs - q[:, 2]) < cfg.depth_gate_m)
        pixels = int(valid.sum())
        if pixels < cfg.min_pixels:
            break
        basis = _shading_basis(n0[valid] @ R_w.T)
        fit_fine = _fit(_sample(obs_fine, uv[valid]), A_fine[valid], basis, cfg.huber)
        rms = fit_fine[3]
        if it == 1:
            first = rms
        if rms < best_rms:
            best_R, best_rms = R_w, rms
        elif it > 1:  # the last step made it worse: stop at the best rotation so far
            break
        if sigma is None:
            break
        albedo = cv2.GaussianBlur(albedo_img, (0, 0), sigma)
        gx = cv2.Sobel(albedo, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8)[inner][valid].astype(float)
        gy = cv2.Sobel(albedo, cv2.CV_32F, 0, 1, ksize=3, scale=1 / 8)[inner][valid].astype(float)
        if sigma == fine:
            S, r, w, _ = fit_fine
        else:
            obs = _sample(cv2.GaussianBlur(obs_rgb, (0, 0), sigma), uv[valid])
            S, r, w, _ = _fit(obs, albedo[inner][valid].astype(float), basis, cfg.huber)
        J = rotation_jacobian(q[valid], c, cam)  # (N, 2, 3) pixel motion per rad about c
        # r(delta) ~ r + grad(O) . J delta, with grad(O) ~ S grad(A) once aligned: solve for delta
        rows = np.concatenate([(S[:, k:k + 1] * gx[:, k:k + 1]) * J[:, 0] + (S[:, k:k + 1] * gy[:, k:k + 1]) * J[:, 1]
                               for k in range(3)])
        rr, ww = r.T.reshape(-1), w.T.reshape(-1)
        H = (rows * ww[:, None]).T @ rows
        delta = -np.linalg.solve(H + 1e-9 * np.trace(H) * np.eye(3), (rows * ww[:, None]).T @ rr)
        norm = float(np.linalg.norm(delta))
        if norm > cfg.max_step_rad:
            delta *= cfg.max_step_rad / norm
        R_w = exp_so3(delta) @ R_w
        if norm < cfg.converged_rad:
            break
    accepted = bool(np.isfinite(first) and best_rms < first)
    T = rotate_about(T0, log_so3(best_R), centre_obj) if accepted else T0
    return PhotometricResult(T, accepted, it, pixels, first, best_rms)
