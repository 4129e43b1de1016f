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
left out. Each iteration re-renders at the new estimate with less smoothing (coarse to fine).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from synth_data.intrinsics import Intrinsics
from synth_data.mesh import ObjectModel
from synth_data.renderer import Light, RenderResult, crop_window, render
from tracking.frame import Frame, crop_frame

ALBEDO_LIGHT = Light(direction=(0.0, 0.0, 1.0), diffuse=0.0, ambient=1.0)
"""Renders the surface colour alone (no shading)."""


@dataclass(frozen=True)
class PhotometricConfig:
    """Window size, iterations, smoothing schedule (crop pixels), gates and robust weights."""

    max_px: int = 48  # the window is rendered at native resolution, or resampled down to this many pixels
    blur_sigmas_px: tuple[float, ...] = (1.2, 0.8)  # Gaussian smoothing of each iteration (coarse to fine if falling)
    depth_gate_m: float = 0.01  # observed depth must agree with the rendering this well (else: occluder, hole)
    erode_px: int = 2  # silhouette pixels left out (they mix object and background)
    huber: float = 1.5  # Huber threshold in robust standard deviations of the residual
    min_pixels: int = 150
    max_pixels: int = 2500  # template pixels used at most (an even spread), for a bounded cost
    max_step_rad: float = 0.15  # a larger step in one iteration is clipped to this
    converged_rad: float = 2e-4
    min_improvement: float = 0.03  # accepted only where the robust residual falls by this fraction at least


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
    R_delta = Rotation.from_rotvec(omega).as_matrix()
    c_cam = T[:3, :3] @ centre_obj + T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R_delta @ T[:3, :3]
    out[:3, 3] = c_cam - out[:3, :3] @ centre_obj
    return out


def rotation_jacobian(points_cam: np.ndarray, centre_cam: np.ndarray, cam: Intrinsics) -> np.ndarray:
    """(N, 2, 3): pixel motion (crop pixels) per rad of rotation (camera frame) about ``centre_cam`` of the
    surface points ``points_cam`` (N, 3 metres): du = J_proj (omega x v) = -J_proj [v]x omega."""
    x, y, z = points_cam[:, 0], points_cam[:, 1], points_cam[:, 2]
    vx, vy, vz = (points_cam - centre_cam).T
    zero = np.zeros_like(z)
    # rows of -[v]x: d(omega x v)/d omega
    m0, m1, m2 = np.stack([zero, vz, -vy], 1), np.stack([-vz, zero, vx], 1), np.stack([vy, -vx, zero], 1)
    inv_z = 1.0 / z
    du = (cam.fx * inv_z)[:, None] * (m0 - (x * inv_z)[:, None] * m2)
    dv = (cam.fy * inv_z)[:, None] * (m1 - (y * inv_z)[:, None] * m2)
    return np.stack([du, dv], axis=1)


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


def _fit(obs: np.ndarray, albedo: np.ndarray, basis: tuple[np.ndarray, np.ndarray], huber: float,
         passes: int = 2) -> tuple[np.ndarray, ...]:
    """Shading fit with ``passes`` rounds of Huber reweighting: shading S, residuals r = obs - S * albedo,
    weights, and the robust RMS residual (residuals clipped at 3 robust sigma)."""
    w = np.ones_like(obs)
    for _ in range(passes):  # shading, robust weights from its residuals, (shading again, ...)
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


def _sample(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear samples of an image (H, W, C) float32 at pixel positions uv (N, 2): (N, C); 0 outside."""
    if len(uv) == 0:
        return np.zeros((0, image.shape[2] if image.ndim == 3 else 1))
    m = uv.astype(np.float32).reshape(-1, 1, 2)
    out = cv2.remap(image, m[..., 0], m[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    return out.reshape(len(uv), -1).astype(float)


@dataclass
class Template:
    """What the alignment needs from one crop: the albedo rendering (ALBEDO_LIGHT) of the model at
    ``T_cam_obj`` through the crop intrinsics ``cam``, and the frame's observed colour and depth (metres)
    resampled to the same crop."""

    render: RenderResult
    cam: Intrinsics
    T_cam_obj: np.ndarray
    obs_rgb: np.ndarray
    obs_depth: np.ndarray


def albedo_template(model: ObjectModel, T_cam_obj: np.ndarray, frame: Frame, intrinsics: Intrinsics,
                    centre_obj: np.ndarray, cfg: PhotometricConfig = PhotometricConfig()) -> Template:
    """A Template rendered for this alignment alone: the crop around the object's centre at T_cam_obj, at
    native resolution or ``cfg.max_px`` pixels."""
    window, px = _window(model, T_cam_obj, intrinsics, centre_obj, cfg)
    cam = intrinsics.crop(*window, px)
    obs_rgb, obs_depth = crop_frame(frame, window, px)
    ren = render(model, T_cam_obj, cam, light=ALBEDO_LIGHT, nthreads=1)
    return Template(ren, cam, np.asarray(T_cam_obj, float), obs_rgb, obs_depth)


def refine_rotation(model: ObjectModel, T_cam_obj: np.ndarray, frame: Frame, intrinsics: Intrinsics,
                    centre_obj: np.ndarray, cfg: PhotometricConfig = PhotometricConfig(),
                    template: Template | None = None) -> PhotometricResult:
    """Refine the rotation of T_cam_obj about ``centre_obj`` (model frame, metres) so that the model's
    texture lines up with the frame's colours; the centre's position is kept.

    The albedo is rendered once (``template``: at T_cam_obj unless given; one rendered at another nearby
    pose works too, but one from before the frame's network step, at the prior, lost the benchmark sphere
    during a fast stroke where one at T_cam_obj did not); each Gauss-Newton step then samples the observed
    crop where the template's surface points land under the current pose (a warp through the rendered
    depth), with the template's gradients as the Jacobian (inverse compositional). Each rotation is scored
    by its robust colour residual at the finest smoothing; the best is returned, and accepted only where it
    beats T_cam_obj's own by ``cfg.min_improvement`` (a texture that shows nothing turns nothing)."""
    T0 = np.asarray(T_cam_obj, float)
    if template is None:
        template = albedo_template(model, T0, frame, intrinsics, centre_obj, cfg)
    ren, cam, T_ref = template.render, template.cam, template.T_cam_obj
    obs_rgb, obs_depth = template.obs_rgb.astype(np.float32), template.obs_depth
    kernel = np.ones((2 * cfg.erode_px + 1,) * 2, np.uint8)
    inner = cv2.erode((ren.mask > 0).astype(np.uint8), kernel).astype(bool)
    vv, uu = np.nonzero(inner)
    if len(vv) < cfg.min_pixels:  # too little of the object in view to align
        return PhotometricResult(T0, False, 0, len(vv), np.inf, np.inf)
    if len(vv) > cfg.max_pixels:  # an even spread of at most max_pixels template pixels
        keep = np.linspace(0, len(vv) - 1, cfg.max_pixels).round().astype(int)
        vv, uu = vv[keep], uu[keep]
    z = ren.depth[vv, uu].astype(float)
    pts = np.stack([(uu - cam.cx) / cam.fx * z, (vv - cam.cy) / cam.fy * z, z], axis=1)
    n0 = ren.normals[vv, uu].astype(float)
    c_ref = T_ref[:3, :3] @ centre_obj + T_ref[:3, 3]
    c = T0[:3, :3] @ centre_obj + T0[:3, 3]
    albedo_img = ren.rgb.astype(np.float32)
    fine = min(cfg.blur_sigmas_px)
    obs_fine = cv2.GaussianBlur(obs_rgb, (0, 0), fine)
    A_fine = cv2.GaussianBlur(albedo_img, (0, 0), fine)[vv, uu].astype(float)

    def evaluate(R_w: np.ndarray) -> tuple | None:
        """Where the template's points land under the rotation R_w (template -> candidate) about the centre,
        which of them the observed depth confirms, and the robust residual there (None: too few)."""
        q = c + (pts - c_ref) @ R_w.T
        uv = np.stack([cam.fx * q[:, 0] / q[:, 2] + cam.cx, cam.fy * q[:, 1] / q[:, 2] + cam.cy], axis=1)
        z_obs = _sample(obs_depth[..., None], uv)[:, 0]
        valid = (z_obs > 0) & (np.abs(z_obs - q[:, 2]) < cfg.depth_gate_m)
        if valid.sum() < cfg.min_pixels:
            return None
        basis = _shading_basis(n0[valid] @ R_w.T)
        return q, uv, valid, basis, _fit(_sample(obs_fine, uv[valid]), A_fine[valid], basis, cfg.huber)

    R_start = T0[:3, :3] @ T_ref[:3, :3].T  # the template's rotation -> T_cam_obj's
    state = evaluate(R_start)
    if state is None:
        return PhotometricResult(T0, False, 0, 0, np.inf, np.inf)
    first = state[4][3]
    R_w, best_R, best_rms, it = R_start, R_start, np.inf, 0
    for it, sigma in enumerate((*cfg.blur_sigmas_px, None), start=1):  # the last pass only scores
        if it > 1:
            state = evaluate(R_w)
            if state is None:
                break
        q, uv, valid, basis, fit_fine = state
        rms = fit_fine[3]
        if rms < best_rms:
            best_R, best_rms = R_w, rms
        elif it > 1:  # the last step made it worse: stop at the best rotation so far
            break
        if sigma is None:
            break
        albedo = cv2.GaussianBlur(albedo_img, (0, 0), sigma)
        gx = cv2.Sobel(albedo, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8)[vv, uu][valid].astype(float)
        gy = cv2.Sobel(albedo, cv2.CV_32F, 0, 1, ksize=3, scale=1 / 8)[vv, uu][valid].astype(float)
        if sigma == fine:
            S, r, w, _ = fit_fine
        else:
            obs = _sample(cv2.GaussianBlur(obs_rgb, (0, 0), sigma), uv[valid])
            S, r, w, _ = _fit(obs, albedo[vv, uu][valid].astype(float), basis, cfg.huber)
        J = rotation_jacobian(q[valid], c, cam)  # (N, 2, 3) pixel motion per rad about c
        # r(delta) ~ r + grad(O) . J delta, with grad(O) ~ S grad(A) once aligned: Gauss-Newton for delta
        H, g = np.zeros((3, 3)), np.zeros(3)
        for k in range(3):
            rows = (S[:, k] * gx[:, k])[:, None] * J[:, 0] + (S[:, k] * gy[:, k])[:, None] * J[:, 1]
            weighted = rows * w[:, k:k + 1]
            H += weighted.T @ rows
            g += weighted.T @ r[:, k]
        delta = -np.linalg.solve(H + 1e-9 * np.trace(H) * np.eye(3), g)
        norm = float(np.linalg.norm(delta))
        if norm > cfg.max_step_rad:
            delta *= cfg.max_step_rad / norm
        R_w = Rotation.from_rotvec(delta).as_matrix() @ R_w
        if norm < cfg.converged_rad:
            break
    accepted = bool(np.isfinite(first) and best_rms < (1.0 - cfg.min_improvement) * first)
    pixels = int(state[2].sum()) if state is not None else 0
    if not accepted:
        return PhotometricResult(T0, False, it, pixels, first, best_rms)
    T = np.eye(4)
    T[:3, :3] = best_R @ T_ref[:3, :3]
    T[:3, 3] = c - T[:3, :3] @ centre_obj
    return PhotometricResult(T, True, it, pixels, first, best_rms)
