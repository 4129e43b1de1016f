"""The ray-casting renderer against geometry worked out by hand: planes, spheres, a triangle, occlusion, crops."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from synth_data.objects import procedural
from synth_data.objects.model import ObjectModel
from synth_data.renderer.raycast import crop_window, render, render_crop, sample_texture
from synth_data.scene import clutter
from synth_data.sensor.intrinsics import Intrinsics

CAM = Intrinsics(fx=615.0, fy=615.0, cx=319.5, cy=239.5, width=640, height=480)
"""The tests' own camera (a D415-like one, not read from the camera file): the numbers below are worked out for it."""
SMALL = Intrinsics(fx=300.0, fy=300.0, cx=79.5, cy=59.5, width=160, height=120)


def pose(R=None, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = t
    return T


def pixel_rays(cam: Intrinsics) -> np.ndarray:
    """(H, W, 3) unnormalized rays with z = 1 through each pixel centre."""
    u, v = np.meshgrid(np.arange(cam.width, dtype=float), np.arange(cam.height, dtype=float))
    return np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], -1)


def plane_model() -> ObjectModel:
    return clutter.textured_plane(np.full((8, 8, 3), 200, np.uint8), side_m=2.0)


FACING = Rotation.from_euler("x", 180, degrees=True).as_matrix()  # plane normal +z -> -z (toward the camera)


def test_plane_facing_the_camera_at_half_a_metre_has_depth_half_a_metre_everywhere():
    res = render(plane_model(), pose(FACING, (0, 0, 0.5)), CAM)
    assert res.depth.shape == (480, 640) and res.depth.dtype == np.float32
    assert np.all(res.mask == 1)  # a 2 m plane at 0.5 m covers the 69 x 42 degree view
    assert np.abs(res.depth - 0.5).max() < 1e-4
    # the normal points back at the camera: (0, 0, -1) in the camera frame
    assert np.allclose(res.normals[240, 320], (0, 0, -1), atol=1e-5)


@pytest.mark.parametrize("axis, deg", [("y", 30.0), ("x", -40.0), ("xy", (20.0, 25.0))])
def test_tilted_plane_depth_matches_ray_plane_intersection(axis, deg):
    R = Rotation.from_euler(axis, deg, degrees=True).as_matrix() @ FACING
    p0 = np.array([0.02, -0.01, 0.5])
    res = render(plane_model(), pose(R, p0), CAM)
    n = R[:, 2]  # plane normal in the camera frame
    rays = pixel_rays(CAM)
    expected = (n @ p0) / (rays @ n)  # t with z = 1 rays is the depth itself
    assert np.all(res.mask == 1)
    assert np.abs(res.depth - expected).max() < 1e-4
    # a 30-40 degree tilt moves depth across the frame by centimetres: the check is not vacuous
    assert expected.max() - expected.min() > 0.05


def analytic_sphere_depth(cam: Intrinsics, centre: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel: the depth of the first ray-sphere hit (nan for a miss) and the cosine of incidence."""
    d = pixel_rays(cam)
    a = np.einsum("hwc,hwc->hw", d, d)
    b = -2 * d @ centre
    c = centre @ centre - r * r
    disc = b * b - 4 * a * c
    t = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.nan)
    hit = d * t[..., None]
    normal = (hit - centre) / r
    cos_inc = -np.einsum("hwc,hwc->hw", normal, d) / np.sqrt(a)
    return t, cos_inc


@pytest.mark.parametrize("centre", [(0.0, 0.0, 0.5), (0.06, -0.04, 0.4)])
def test_sphere_depth_matches_ray_sphere_intersection_within_a_tenth_of_a_millimetre(centre):
    centre = np.asarray(centre)
    sphere = procedural.make_sphere()
    r = procedural.SPHERE_RADIUS_M
    res = render(sphere, pose(Rotation.from_euler("xyz", (10, 20, 30), degrees=True).as_matrix(), centre), CAM)
    t, cos_inc = analytic_sphere_depth(CAM, centre, r)
    # where the ray meets the sphere at less than 60 degrees of incidence the 48 x 96 facet mesh is within
    # r (1 - cos(3.75 deg / sqrt 2)) = 0.03 mm of the sphere, i.e. < 0.06 mm along the ray
    core = np.isfinite(t) & (cos_inc > 0.5)
    assert core.sum() > 2000
    assert np.all(res.mask[core] == 1)
    err = res.depth[core] - t[core]
    assert np.abs(err).max() < 1e-4
    # the facets lie inside the sphere (vertices on it), so rendered depth is never nearer than analytic
    assert err.min() > -1e-6
    # no return where the ray misses a 5% larger sphere
    far = ~np.isfinite(analytic_sphere_depth(CAM, centre, r * 1.05)[0])
    assert np.all(res.mask[far] == 0) and np.all(res.depth[far] == 0)


def test_sphere_mask_area_matches_its_projected_disk_within_two_percent():
    # A sphere of radius r centred on the optical axis at distance d is seen under a cone of half-angle
    # asin(r / d): its image is a disk of radius f tan(asin(r/d)) = f r / sqrt(d^2 - r^2).
    r, d = procedural.SPHERE_RADIUS_M, 0.45
    rho = CAM.fx * r / np.sqrt(d * d - r * r)  # 615 * 0.03 / 0.44900 = 41.09 px
    assert rho == pytest.approx(41.09, abs=0.01)
    expected = np.pi * rho**2  # 5305 px
    res = render(procedural.make_sphere(), pose(t=(0, 0, d)), CAM)
    area = np.count_nonzero(res.mask == 1)
    assert area == pytest.approx(expected, rel=0.02)


def test_off_axis_sphere_mask_matches_the_pixels_inside_its_tangent_cone():
    # Off axis the image is an ellipse; the pixels whose ray is inside the tangent cone
    # (d . c)^2 >= |d|^2 (|c|^2 - r^2) with d . c > 0 are exactly those the sphere covers.
    r = procedural.SPHERE_RADIUS_M
    c = np.array([0.15, 0.1, 0.42])
    res = render(procedural.make_sphere(), pose(t=c), CAM)
    d = pixel_rays(CAM)
    inside = ((d @ c) ** 2 >= np.einsum("hwc,hwc->hw", d, d) * (c @ c - r * r)) & (d @ c > 0)
    area = np.count_nonzero(res.mask == 1)
    assert inside.sum() > 2000
    assert area == pytest.approx(inside.sum(), rel=0.02)
    assert np.count_nonzero((res.mask == 1) & ~inside) == 0  # the inscribed facets never stick out


def triangle_model(vertices: np.ndarray) -> ObjectModel:
    return ObjectModel(name="tri", vertices=np.asarray(vertices, float), faces=np.array([[0, 1, 2]], np.int32),
                       face_colour=np.ones((1, 3), np.float32), sha256=str(np.asarray(vertices).tobytes()))


def test_triangle_mask_is_the_pinhole_projection_of_its_vertices():
    verts = np.array([[-0.03, -0.02, 0.40], [0.05, -0.01, 0.45], [0.0, 0.04, 0.42]])
    res = render(triangle_model(verts), np.eye(4), CAM)
    px = CAM.project(verts)
    # by hand for the first vertex: u = 615 * -0.03 / 0.4 + 319.5 = 273.375, v = 615 * -0.02 / 0.4 + 239.5
    assert px[0] == pytest.approx((273.375, 208.75))
    u, v = np.meshgrid(np.arange(CAM.width, dtype=float), np.arange(CAM.height, dtype=float))

    def edge(a, b):
        return (b[0] - a[0]) * (v - a[1]) - (b[1] - a[1]) * (u - a[0])

    e = np.stack([edge(px[0], px[1]), edge(px[1], px[2]), edge(px[2], px[0])])
    inside = np.all(e > 0, axis=0) | np.all(e < 0, axis=0)
    lengths = [np.hypot(*(px[(k + 1) % 3] - px[k])) for k in range(3)]
    dist = np.min(np.abs(e) / np.array(lengths)[:, None, None], axis=0)
    clear = dist > 1e-3  # pixel centres not on an edge
    assert inside.sum() > 1000
    assert np.array_equal((res.mask == 1)[clear], inside[clear])
    # depth at a covered pixel is that of the plane through the three vertices
    n = np.cross(verts[1] - verts[0], verts[2] - verts[0])
    rays = pixel_rays(CAM)
    expected = (n @ verts[0]) / (rays @ n)
    assert np.abs(res.depth[inside & clear] - expected[inside & clear]).max() < 1e-5


def test_cube_front_face_covers_exactly_the_pixels_between_its_projected_corners():
    # The cube face-on at distance D: front face at z = D - 0.025 spans u = cx +- f 0.025 / (D - 0.025).
    # Choose D so that the half-width is 40.25 px: corners at 279.25 and 359.75 -> columns 280..359.
    half = 40.25
    D = 0.025 + CAM.fx * 0.025 / half
    res = render(procedural.make_cube(), pose(t=(0, 0, D)), CAM)
    cols = np.nonzero((res.mask == 1).any(axis=0))[0]
    rows = np.nonzero((res.mask == 1).any(axis=1))[0]
    assert (cols.min(), cols.max()) == (280, 359)
    assert (rows.min(), rows.max()) == (200, 279)  # 239.5 +- 40.25 -> 199.25 .. 279.75
    assert np.count_nonzero(res.mask == 1) == 80 * 80
    assert np.abs(res.depth[res.mask == 1] - (D - 0.025)).max() < 1e-5


def test_nearer_object_occludes_and_instance_ids_are_right_whatever_the_order():
    sphere, cube, plane = procedural.make_sphere(), procedural.make_cube(), plane_model()
    T_s, T_c, T_p = pose(t=(0, 0, 0.40)), pose(t=(0.04, 0, 0.55)), pose(FACING, (0, 0, 0.8))
    a = render([sphere, cube, plane], [T_s, T_c, T_p], CAM, instance_ids=[5, 7, 9])
    b = render([plane, cube, sphere], [T_p, T_c, T_s], CAM, instance_ids=[9, 7, 5])
    assert np.array_equal(a.mask, b.mask) and np.array_equal(a.depth, b.depth) and np.array_equal(a.rgb, b.rgb)
    # sphere: image radius 615 * 0.03 / sqrt(0.4^2 - 0.03^2) = 46.25 px, so u in 273.3 .. 365.8 on row 240
    # cube front face (z = 0.525): x in 0.015 .. 0.065 m, so u in 337.1 .. 395.6
    assert a.mask[240, 320] == 5
    assert a.depth[240, 320] == pytest.approx(0.40 - procedural.SPHERE_RADIUS_M, abs=1e-4)
    assert a.mask[240, 385] == 7
    assert a.depth[240, 385] == pytest.approx(0.525, abs=1e-4)
    assert a.mask[10, 10] == 9 and a.depth[10, 10] == pytest.approx(0.8, abs=1e-4)
    assert set(np.unique(a.mask)) == {5, 7, 9}
    # at u = 350 both are on the ray: the cube alone is seen there, with the sphere in front the sphere is
    alone = render(cube, T_c, CAM)
    assert alone.mask[240, 350] == 1 and alone.depth[240, 350] == pytest.approx(0.525, abs=1e-4)
    assert a.mask[240, 350] == 5 and a.depth[240, 350] < 0.40


def test_a_crop_rendered_directly_equals_the_same_window_cut_from_the_full_frame():
    cube, plane = procedural.make_cube(), plane_model()
    T = pose(Rotation.from_euler("xyz", (30, -20, 50), degrees=True).as_matrix(), (0.03, -0.02, 0.45))
    T_p = pose(FACING, (0, 0, 0.6))
    full = render([cube, plane], [T, T_p], CAM)
    x0, y0, side = 300, 190, 96
    crop = render_crop([cube, plane], [T, T_p], CAM, (x0, y0, side), side)
    assert crop.rgb.shape == (96, 96, 3)
    win = np.s_[y0:y0 + side, x0:x0 + side]
    assert np.array_equal(crop.mask, full.mask[win])
    assert np.array_equal(crop.rgb, full.rgb[win])
    assert np.abs(crop.depth - full.depth[win]).max() < 1e-6
    assert np.count_nonzero(crop.mask == 1) > 1000  # the cube is in the window


def test_crop_window_is_margin_times_diameter_around_the_projected_centre():
    T = pose(t=(0.05, 0.0, 0.5))
    x0, y0, side = crop_window(T, np.zeros(3), 0.1, CAM, margin=1.1)
    # centre projects to u = 615 * 0.05 / 0.5 + 319.5 = 381, v = 239.5; side = 1.1 * 0.1 * 615 / 0.5 = 135.3
    assert side == pytest.approx(135.3)
    assert x0 == pytest.approx(381 - 135.3 / 2 + 0.5)
    assert y0 == pytest.approx(239.5 - 135.3 / 2 + 0.5)


def test_crop_resampled_to_fewer_pixels_sees_the_same_scene():
    sphere = procedural.make_sphere()
    T = pose(t=(0, 0, 0.5))
    window = crop_window(T, np.zeros(3), 0.06, CAM)
    crop = render_crop(sphere, T, CAM, window, 64)
    # the sphere (0.06 m wide) fills 1 / 1.1 of the window's width: about pi (32 / 1.1)^2 = 2659 px
    r_px = 32 / 1.1 * 0.5 / np.sqrt(0.25 - 0.03**2)
    assert np.count_nonzero(crop.mask) == pytest.approx(np.pi * r_px**2, rel=0.03)


def test_texture_sampling_follows_opengl_v_up_and_handles_many_samples():
    img = np.zeros((2, 2, 3), np.uint8)
    img[0, 0] = (255, 0, 0)  # top-left: v near 1
    img[1, 1] = (0, 0, 255)  # bottom-right: u near 1, v near 0
    out = sample_texture(img, np.array([[0.25, 0.75], [0.75, 0.25]], np.float32))
    assert np.allclose(out[0], (1, 0, 0)) and np.allclose(out[1], (0, 0, 1))
    # more samples than cv2.remap's 32767 limit per dimension (a full frame's worth)
    many = sample_texture(img, np.tile(np.array([[0.25, 0.75]], np.float32), (640 * 480, 1)))
    assert many.shape == (640 * 480, 3) and np.allclose(many, (1, 0, 0))


def test_full_frame_with_a_textured_background_renders():
    bg = clutter.textured_plane(clutter.random_texture(np.random.default_rng(3)))
    res = render([procedural.make_cube(), bg], [pose(t=(0, 0, 0.5)), pose(FACING, (0, 0, 0.7))], CAM)
    assert np.all(res.mask > 0) and res.rgb.std() > 5


def test_lambert_shading_darkens_a_surface_turned_away_from_the_light():
    lit = render(plane_model(), pose(FACING, (0, 0, 0.5)), SMALL)  # default light travels along +z, mostly
    R = Rotation.from_euler("y", 75, degrees=True).as_matrix() @ FACING
    grazing = render(plane_model(), pose(R, (0, 0, 0.5)), SMALL)
    assert lit.rgb[60, 80].mean() > grazing.rgb[60, 80].mean() + 20


def test_a_plane_is_intersected_analytically_with_the_depth_embree_finds():
    from synth_data.renderer.raycast import cast_target

    plane = plane_model()
    assert cast_target(plane).rectangle is not None  # flat textured rectangles skip Embree
    R = Rotation.from_euler("xy", (25.0, -15.0), degrees=True).as_matrix() @ FACING
    T = pose(R, (0.01, 0.02, 0.7))
    res = render(plane, T, SMALL)
    # Embree on the same rays, cast by hand in the plane's frame
    import open3d as o3d

    rays = pixel_rays(SMALL).reshape(-1, 3).astype(np.float32)
    origin = -R.T @ T[:3, 3]
    o3d_rays = np.concatenate([np.tile(origin, (len(rays), 1)), rays @ R.astype(np.float32)], 1).astype(np.float32)
    t_hit = cast_target(plane).scene.cast_rays(o3d.core.Tensor(o3d_rays))["t_hit"].numpy().reshape(SMALL.height,
                                                                                                   SMALL.width)
    assert np.all(np.isfinite(t_hit)) and np.all(res.mask == 1)
    assert np.abs(res.depth - t_hit).max() < 1e-6


def test_a_plane_edge_in_view_ends_the_mask_where_the_plane_ends():
    # a 2 m plane facing the camera at 0.5 m, shifted 1.1 m right: its left edge x = 0.1 m projects to
    # u = 615 * 0.1 / 0.5 + 319.5 = 442.5, so columns 443.. see it and 0..442 do not
    res = render(plane_model(), pose(FACING, (1.1, 0.0, 0.5)), CAM)
    cols = np.nonzero((res.mask == 1).all(axis=0))[0]
    assert cols.min() == 443 and cols.max() == 639
    assert not (res.mask[:, :443] != 0).any() and np.all(res.depth[:, :443] == 0)


def test_a_background_texture_sampled_last_gives_the_image_sampled_at_once():
    # with distinct instance ids the background's texture is sampled only where it is still seen, after the
    # meshes; with a repeated id it is sampled at once: the images must not tell the two apart
    rng = np.random.default_rng(11)
    cube, finger = procedural.make_cube(), clutter.finger_model()
    bg = clutter.textured_plane(clutter.random_texture(rng))
    cam = CAM.crop(250, 170, 140, 128)
    for _ in range(5):
        T = np.eye(4)
        T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
        T[:3, 3] = [rng.uniform(-0.01, 0.01), rng.uniform(-0.01, 0.01), 0.5]
        poses = [T, clutter.place_finger(T[:3, 3], 0.04, rng), clutter.background_pose(0.55, rng)]
        last = render([cube, finger, bg], poses, cam)
        at_once = render([cube, finger, bg], poses, cam, instance_ids=[1, 2, 2])
        assert 0 < np.count_nonzero(last.mask == 3) < 128 * 128 - np.count_nonzero(last.mask == 1)
        assert np.array_equal(last.rgb, at_once.rgb) and np.array_equal(last.depth, at_once.depth)
