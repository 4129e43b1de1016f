"""The compiled kernels against the numpy / OpenCV code they replace: the same bits, not just close."""

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from synth_data.objects import procedural
from synth_data.objects.model import ObjectModel
from synth_data.renderer import kernels as render_kernels
from synth_data.renderer.plane_cast import cast_rectangle
from synth_data.renderer.raycast import Light, _cast, _pixel_rays, cast_target, render
from synth_data.renderer.shading import face_shading as shade_face
from synth_data.renderer.shading import shade_hits
from synth_data.scene import clutter
from synth_data.sensor import kernels as noise_kernels
from synth_data.sensor.d415 import (
    D415Model,
    _smooth_noise,
    depth_edges,
    incidence_cosine,
    noisy_depth,
    noisy_rgb,
    standard_normal,
)
from synth_data.sensor.intrinsics import D415_640x480, Intrinsics

CAM = Intrinsics(fx=300.0, fy=300.0, cx=63.5, cy=47.5, width=128, height=96)


@pytest.mark.parametrize("shape", [(256, 512), (7, 5), (512, 768)])
def test_bilinear_sampling_is_cv2_remap_bit_for_bit_including_the_wrapped_borders(shape):
    rng = np.random.default_rng(0)
    h, w = shape
    img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    n = 60_000
    mx = (rng.random(n, dtype=np.float32) * w - 0.5).astype(np.float32)
    my = (rng.random(n, dtype=np.float32) * h - 0.5).astype(np.float32)
    mx[:100], my[100:200], mx[200:300], my[300:400] = w - 0.5, h - 0.5, -0.5, -0.5  # the wrapped edges
    mx[400:500] = rng.integers(0, w, 100) - 0.5  # exactly between texels
    ref = cv2.remap(img, mx.reshape(-1, 600), my.reshape(-1, 600), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_WRAP).reshape(-1, 3)
    got = np.array([render_kernels.sample_rgb(img.reshape(-1), 0, h, w, x, y) for x, y in zip(mx, my, strict=True)])
    assert np.array_equal(got, ref)


def _two_texture_ball() -> ObjectModel:
    """An icosphere with vertex normals, half its faces on one texture and half on another, some on none."""
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.03)
    m = len(mesh.faces)
    rng = np.random.default_rng(1)
    face_texture = np.where(np.arange(m) % 3 == 0, 0, np.where(np.arange(m) % 3 == 1, 1, -1)).astype(np.int16)
    return ObjectModel(name="ball2", vertices=np.asarray(mesh.vertices), faces=np.asarray(mesh.faces, np.int32),
                       face_colour=rng.uniform(0.2, 1.0, (m, 3)).astype(np.float32),
                       face_uv=rng.uniform(-1.0, 2.0, (m, 3, 2)).astype(np.float32), face_texture=face_texture,
                       textures=[rng.integers(0, 256, (32, 48, 3), dtype=np.uint8),
                                 rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)], source="test", sha256="ball2")


def _vertex_coloured_box() -> ObjectModel:
    import trimesh

    mesh = trimesh.creation.box(extents=(0.04, 0.03, 0.05))
    rng = np.random.default_rng(2)
    return ObjectModel(name="vbox", vertices=np.asarray(mesh.vertices), faces=np.asarray(mesh.faces, np.int32),
                       face_colour=np.ones((len(mesh.faces), 3), np.float32),
                       vertex_colours=rng.uniform(0, 1, (len(mesh.vertices), 3)).astype(np.float32), source="test",
                       sha256="vbox")


def _numpy_render(model: ObjectModel, T: np.ndarray, cam: Intrinsics, light: Light):
    """The renderer's numpy reference for one model: every pixel's ray cast (by Embree, or analytically for a
    convex polyhedron, as the renderer casts it: tests/test_convex_cast.py compares the two), shaded by
    shade_hits."""
    target = cast_target(model)
    xs, ys = _pixel_rays(cam)
    R, t = T[:3, :3], T[:3, 3]
    origin = -R.T @ t
    x, y = np.meshgrid(xs, ys)
    x, y = x.reshape(-1), y.reshape(-1)
    rays = np.empty((len(x), 6), np.float32)
    rays[:, :3] = origin.astype(np.float32)
    R32 = R.astype(np.float32)
    for k in range(3):
        rays[:, 3 + k] = x * R32[0, k] + y * R32[1, k] + R32[2, k]
    t_hit, prim, bary = _cast(target, rays, len(rays), 1)
    ok = np.flatnonzero(np.isfinite(t_hit))
    colour, n_cam = shade_hits(target, prim[ok].astype(np.int64), bary[ok], R, x[ok], y[ok], light, origin)
    rgb = np.zeros((len(x), 3), np.uint8)
    rgb[ok] = np.clip(colour * 255.0 + 0.5, 0, 255).astype(np.uint8)
    normals = np.zeros((len(x), 3), np.float32)
    normals[ok] = n_cam
    depth = np.where(np.isfinite(t_hit), t_hit, 0).astype(np.float32)
    return rgb.reshape(cam.height, cam.width, 3), depth.reshape(cam.height, cam.width), normals.reshape(
        cam.height, cam.width, 3)


@pytest.mark.parametrize("make", [procedural.make_cube, procedural.make_sphere, _two_texture_ball, _vertex_coloured_box,
                                  clutter.finger_model])
def test_the_shading_kernel_gives_the_numpy_shading_bit_for_bit(make):
    model = make()
    rng = np.random.default_rng(3)
    for k in range(4):
        T = np.eye(4)
        T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
        T[:3, 3] = [rng.uniform(-0.01, 0.01), rng.uniform(-0.01, 0.01), 0.25 + 0.05 * k] - T[:3, :3] @ \
            model.bounding_sphere[0]
        light = Light(direction=tuple(rng.standard_normal(3)), diffuse=float(rng.uniform(0.3, 1)),
                      ambient=float(rng.uniform(0.1, 0.5)))
        res = render(model, T, CAM, light=light, nthreads=1)
        rgb, depth, normals = _numpy_render(model, T, CAM, light)
        assert np.count_nonzero(res.mask) > 100
        assert np.array_equal(res.rgb, rgb) and np.array_equal(res.depth, depth)
        assert np.array_equal(res.normals, normals)


def test_the_plane_kernel_gives_the_numpy_ray_plane_depth_bit_for_bit():
    plane = clutter.textured_plane(clutter.random_texture(np.random.default_rng(4)), side_m=0.3)
    target = cast_target(plane)
    rng = np.random.default_rng(5)
    for _ in range(6):  # some poses leave the plane's edges in view
        T = clutter.background_pose(0.4, rng)
        T[:2, 3] = rng.uniform(-0.12, 0.12, 2)
        xs, ys = _pixel_rays(CAM)
        ref = cast_rectangle(target.rectangle, T, xs, ys, textured=True)
        res = render(plane, T, CAM)
        assert np.array_equal(res.depth, np.where(np.isfinite(ref.depth), ref.depth, 0))


def test_the_hull_candidates_cover_every_pixel_the_mesh_covers():
    bunny_like = _two_texture_ball()
    target = cast_target(bunny_like)
    rng = np.random.default_rng(6)
    xs, ys = _pixel_rays(CAM)
    cam = np.array([CAM.fx, CAM.fy, CAM.cx, CAM.cy])
    for _ in range(20):
        R = Rotation.random(random_state=rng).as_matrix()
        t = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.04, 0.04), rng.uniform(0.1, 0.3)])
        n_poly = render_kernels.hull_polygon(target.hull, R, t, cam, target.poly)
        rays, pix = np.empty((CAM.width * CAM.height, 6), np.float32), np.empty(CAM.width * CAM.height, np.int64)
        n = render_kernels.polygon_rays(target.poly, n_poly, 0, CAM.width, 0, CAM.height, CAM.width,
                                        np.full(CAM.width * CAM.height, np.inf, np.float32), np.float32(0), xs, ys,
                                        R.astype(np.float32), (-R.T @ t).astype(np.float32), rays, pix)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        covered = np.flatnonzero(render(bunny_like, T, CAM).mask.reshape(-1))
        assert set(covered) <= set(pix[:n]) and n < 2 * len(covered) + 4 * CAM.height


def _numpy_noisy_depth(depth, normals, intrinsics, rng, model, fast_noise):
    """sensor.noisy_depth as it was in numpy (the reference of its kernel)."""
    scale = intrinsics.fx / model.focal_px
    h, w = depth.shape
    valid = depth > 0
    sigma = model.axial_sigma(depth).astype(np.float32)
    white = standard_normal(rng, (h, w), fast_noise)
    smooth = _smooth_noise((h, w), model.correlation_px * scale, rng)
    cf = model.correlated_fraction
    out = depth + sigma * (np.sqrt(1 - cf) * white + np.sqrt(cf) * smooth)
    drop = ~valid | (depth < model.min_depth_m) | (depth > model.max_depth_m)
    edges = depth_edges(depth, model.edge_jump_m)
    width = max(1, int(round(model.edge_width_px * scale)))
    if width > 1:
        edges = cv2.dilate(edges.astype(np.uint8), np.ones((2 * width - 1,) * 2, np.uint8)).astype(bool) & valid
    if fast_noise:  # 16-bit levels, the centre of each
        bits = rng.bit_generator.random_raw(-(-h * w // 2)).view(np.uint16)
        r_edge = (bits[:h * w].reshape(h, w) + 0.5) / 65536
        r_graze = (bits[h * w:2 * h * w].reshape(h, w) + 0.5) / 65536
    else:
        r_edge, r_graze = rng.random((h, w)), rng.random((h, w))
    drop |= edges & (r_edge < model.edge_dropout)
    cosang = incidence_cosine(normals, intrinsics)
    c0, c1 = np.cos(np.radians(model.grazing_start_deg)), np.cos(np.radians(model.grazing_full_deg))
    p_graze = np.clip((c0 - cosang) / max(c0 - c1, 1e-6), 0.0, 1.0)
    drop |= valid & (r_graze < p_graze)
    n_holes = rng.poisson(model.holes_mean * (h * w) / (640 * 480) / max(scale, 1e-3) ** 2)
    if n_holes:
        holes = np.zeros((h, w), np.uint8)
        for _ in range(min(int(n_holes), 64)):
            centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
            axes = tuple(max(1, int(rng.uniform(*model.hole_radius_px) * scale)) for _ in range(2))
            cv2.ellipse(holes, centre, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
        drop |= holes.astype(bool)
    out[drop] = 0.0
    out = np.round(out / model.depth_unit_m) * model.depth_unit_m
    out[out < 0] = 0.0
    return out.astype(np.float32)


def _numpy_noisy_rgb(rgb, rng, model, pixel_scale, fast_noise):
    """sensor.noisy_rgb as it was in numpy (the reference of its kernels)."""
    gain = rng.uniform(*model.exposure_gain) * (1.0 + rng.uniform(-1, 1, 3) * model.white_balance)
    gamma = rng.uniform(*model.gamma)
    level = np.arange(256, dtype=np.uint8).astype(np.float32) / 255.0
    lut = np.power(np.clip(level[:, None] * gain.astype(np.float32), 0, 1), gamma)
    img = cv2.LUT(np.ascontiguousarray(rgb, dtype=np.uint8), np.ascontiguousarray(lut[None]))
    sigma = rng.uniform(*model.blur_sigma_px) * pixel_scale
    if sigma > 0.25:
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    noise = standard_normal(rng, img.shape, fast_noise)
    noise *= model.rgb_noise_sigma
    img = img * 255.0
    img += noise
    img += 0.5
    np.clip(img, 0, 255, out=img)
    return img.astype(np.uint8)


@pytest.mark.parametrize("fast", [False, True])
def test_the_sensor_kernels_give_the_numpy_noise_bit_for_bit(fast):
    cube = procedural.make_cube()
    bg = clutter.textured_plane(clutter.random_texture(np.random.default_rng(7)))
    rng = np.random.default_rng(8)
    for k, scale in enumerate((0.6, 1.0, 1.7, 2.4)):  # edge dilation from 1.5 on; blur or not
        cam = D415_640x480.crop(260, 180, 128 / scale, 128)
        T = np.eye(4)
        T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
        T[:3, 3] = [0, 0, 0.3 + 0.3 * k]
        res = render([cube, bg], [T, clutter.background_pose(0.4 + 0.3 * k, rng)], cam)
        for seed in range(3):
            a = _numpy_noisy_depth(res.depth, res.normals, cam, np.random.default_rng(seed), D415Model(), fast)
            b = noisy_depth(res.depth, res.normals, cam, np.random.default_rng(seed), D415Model(), fast)
            assert np.array_equal(a, b) and a.dtype == b.dtype
            a = _numpy_noisy_rgb(res.rgb, np.random.default_rng(seed), D415Model(), scale, fast)
            b = noisy_rgb(res.rgb, np.random.default_rng(seed), D415Model(), scale, fast)
            assert np.array_equal(a, b)


def test_depth_to_tenths_of_a_millimetre_is_numpys_rounding():
    d = np.random.default_rng(9).uniform(-0.1, 7.0, (40, 50)).astype(np.float32)
    d[0, :5] = [0.0, 0.00005, 0.00015, 6.5535, 6.55355]
    out = np.empty(d.shape, np.uint16)
    noise_kernels.to_tenths_mm(d, out)
    assert np.array_equal(out, np.clip(np.round(d * 10_000.0), 0, 65_535).astype(np.uint16))


def test_a_smooth_model_seen_in_a_single_pixel_is_shaded_as_numpy_shades_it():
    tiny = Intrinsics(fx=2.0, fy=2.0, cx=1.0, cy=1.0, width=3, height=3)  # only the centre ray meets the ball
    sphere = procedural.make_sphere()
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", (10, 20, 30), degrees=True).as_matrix()
    T[:3, 3] = (0.001, -0.002, 0.5)
    res = render(sphere, T, tiny, light=Light())
    rgb, depth, normals = _numpy_render(sphere, T, tiny, Light())
    assert np.count_nonzero(res.mask) == 1
    assert np.array_equal(res.rgb, rgb) and np.array_equal(res.depth, depth) and np.array_equal(res.normals, normals)


def test_face_shading_turns_each_face_to_the_camera_and_lights_it_as_lambert_says():
    # the kernel is the renderer's (and shade_hits') one source of per-face shading: check it against float64
    cube = procedural.make_cube()
    target = cast_target(cube)
    rng = np.random.default_rng(12)
    for _ in range(50):
        R = Rotation.random(random_state=rng).as_matrix()
        t = np.array([0.0, 0.0, 0.4]) + rng.normal(0, 0.02, 3)
        light = Light(direction=tuple(rng.standard_normal(3)), diffuse=float(rng.uniform(0.3, 1)),
                      ambient=float(rng.uniform(0.1, 0.5)))
        fn, shade = shade_face(target, R, -R.T @ t, light)
        ref = target.face_normals.astype(float) @ R.T  # each face's normal in the camera frame
        centre_of_face = cube.vertices[cube.faces].mean(axis=1) @ R.T + t
        facing = np.where(np.einsum("md,md->m", ref, centre_of_face) > 0, -1.0, 1.0)  # toward the camera
        ref *= facing[:, None]
        to_light = -np.asarray(light.direction) / np.linalg.norm(light.direction)
        expected = light.ambient + light.diffuse * np.clip(ref @ to_light, 0, None)
        assert np.abs(fn - ref).max() < 1e-6 and np.abs(shade - expected).max() < 1e-6
