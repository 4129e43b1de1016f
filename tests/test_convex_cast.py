"""The analytic intersection of convex polyhedra (renderer.convex_cast) against Embree, and which meshes take it."""

import numpy as np
import open3d as o3d
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from synth_data.objects import procedural
from synth_data.objects.model import ObjectModel
from synth_data.renderer import kernels as render_kernels
from synth_data.renderer.convex_cast import cast_convex, convex_of
from synth_data.renderer.raycast import _pixel_rays, cast_target, render
from synth_data.scene import clutter
from synth_data.sensor.intrinsics import D415_640x480


def _solid(mesh: trimesh.Trimesh, name: str) -> ObjectModel:
    return ObjectModel(name=name, vertices=np.asarray(mesh.vertices, float), faces=np.asarray(mesh.faces, np.int32),
                       face_colour=np.full((len(mesh.faces), 3), 0.5, np.float32), source="test", sha256=name)


def _dented_box() -> ObjectModel:
    """A box with one corner pushed in toward its centre: closed, flat-faced, not convex."""
    mesh = trimesh.creation.box(extents=(0.04, 0.03, 0.05))
    mesh.vertices[0] *= 0.4
    return _solid(mesh, "dented")


def test_boxes_and_the_lettered_cube_are_convex_and_other_meshes_are_not():
    cube = convex_of(procedural.make_cube())  # its corners are split per face for the texture
    assert cube is not None and len(cube.planes) == 6 and np.array_equal(np.diff(cube.plane_start), [2] * 6)
    assert np.allclose(np.abs(cube.planes[:, 3]), procedural.CUBE_SIZE_M / 2)
    assert convex_of(clutter.finger_model()) is not None
    inward = trimesh.creation.box(extents=(0.02, 0.03, 0.04))
    inward.faces = inward.faces[:, ::-1]  # wound inward: the same solid
    assert convex_of(_solid(inward, "inward")) is not None
    open_box = trimesh.creation.box(extents=(0.02, 0.03, 0.04))
    open_box.faces = open_box.faces[:-1]
    assert convex_of(_solid(open_box, "open")) is None  # not closed
    assert convex_of(_dented_box()) is None  # not convex
    assert convex_of(procedural.make_sphere()) is None  # too many planes
    cylinder = trimesh.creation.cylinder(radius=0.01, height=0.03, sections=24)
    assert convex_of(_solid(cylinder, "cyl")) is None  # convex, but 26 planes: Embree is faster
    assert convex_of(_solid(cylinder, "cyl"), max_planes=32) is not None


def _grid_rays(R: np.ndarray, t: np.ndarray, cam) -> np.ndarray:
    xs, ys = _pixel_rays(cam)
    size = cam.width * cam.height
    rays, pix = np.empty((size, 6), np.float32), np.empty(size, np.int64)
    n = render_kernels.gather_rays(np.ones((cam.height, cam.width), np.uint8), 0, 0, cam.width,
                                   np.full(size, np.inf, np.float32), np.float32(0), xs, ys, R.astype(np.float32),
                                   (-R.T @ t).astype(np.float32), rays, pix)
    return rays[:n]


@pytest.mark.parametrize("make", [procedural.make_cube, clutter.finger_model,
                                  lambda: _solid(trimesh.creation.cylinder(radius=0.015, height=0.03, sections=10),
                                                 "prism10")])
def test_analytic_hits_are_embrees_hits(make):
    model = make()
    target = cast_target(model)
    convex = convex_of(model)
    assert convex is not None
    cam = D415_640x480.crop(250, 170, 140, 128)
    rng = np.random.default_rng(0)
    rays_total = 0
    for _ in range(12):
        R = Rotation.random(random_state=rng).as_matrix()
        t = np.array([rng.uniform(-0.01, 0.01), rng.uniform(-0.01, 0.01), rng.uniform(0.3, 0.8)])
        rays = _grid_rays(R, t, cam)
        n = len(rays)
        hit = target.scene.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=1)
        t_ref, p_ref, b_ref = hit["t_hit"].numpy(), hit["primitive_ids"].numpy(), hit["primitive_uvs"].numpy()
        t_hit, prim, bary = np.empty(n, np.float32), np.empty(n, np.uint32), np.empty((n, 2), np.float32)
        assert cast_convex(convex.planes, convex.plane_start, convex.tris, convex.bary_maps, rays, n, t_hit, prim,
                           bary) == n
        seen = np.isfinite(t_ref)
        assert 100 < np.count_nonzero(seen) < n
        # only rays through an edge itself could differ
        assert np.count_nonzero(seen != np.isfinite(t_hit)) <= 2
        both = seen & np.isfinite(t_hit)
        same = p_ref[both] == prim[both]
        assert np.count_nonzero(~same) <= 2
        # the depth is the exact ray-plane distance rounded to float32 (Embree's, summed in float32, is within
        # a few micrometres: its error grows at grazing incidence)
        tri = model.vertices[model.faces[prim[both]]]
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        o, d = rays[both, :3].astype(float), rays[both, 3:].astype(float)
        exact = np.einsum("nd,nd->n", normal, tri[:, 0] - o) / np.einsum("nd,nd->n", normal, d)
        assert np.abs(t_hit[both] - exact).max() < 1e-7
        assert np.abs(t_hit[both] - t_ref[both]).max() < 5e-6
        # the barycentric coordinates give back the exact hit point (to float32 rounding), and Embree's point
        # within its own error
        exact_points = (o + exact[:, None] * d)[same]
        tri = tri[same]
        points = [tri[:, 0] + b[:, :1] * (tri[:, 1] - tri[:, 0]) + b[:, 1:] * (tri[:, 2] - tri[:, 0])
                  for b in (bary[both][same], b_ref[both][same])]
        assert np.linalg.norm(points[0] - exact_points, axis=1).max() < 1e-7
        assert np.linalg.norm(points[1] - exact_points, axis=1).max() < 1e-5
        rays_total += n
    assert rays_total == 12 * 128 * 128


def test_a_camera_inside_a_box_sees_its_walls_through_embree():
    box = _solid(trimesh.creation.box(extents=(0.4, 0.4, 0.4)), "room")
    target = cast_target(box)
    assert target.convex is not None
    cam = D415_640x480.crop(200, 140, 240, 64)
    T = np.eye(4)  # the camera at the box's centre: every ray leaves through a wall 0.2 m away in z or more
    res = render(box, T, cam)
    assert np.all(res.mask == 1)
    assert res.depth[32, 32] == pytest.approx(0.2, abs=1e-6) and np.all(res.depth >= 0.2 - 1e-6)
