"""Mesh loading: the shared real meshes with their units and colour, the flags, derived data, bad input."""

from pathlib import Path

import numpy as np
import pytest
import trimesh

from qgait.errors import InputError
from synth_data.objects.mesh import DEFAULT_COLOUR, load_mesh, load_model, resolve_scale
from synth_data.renderer.raycast import crop_window, render_crop
from synth_data.sensor.intrinsics import D415_640x480

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "meshes"
BUNNY = SHARED / "stanford_bunny" / "stanford-bunny.obj"
LM_DUCK = SHARED / "lm_duck" / "duck.ply"
KHRONOS_DUCK = SHARED / "khronos_duck" / "Duck.glb"
TRUCK = SHARED / "milk_truck" / "CesiumMilkTruck.glb"
CAN = SHARED / "ycb" / "010_potted_meat_can" / "010_potted_meat_can.gltf"
MUSTARD = SHARED / "ycb" / "006_mustard_bottle" / "006_mustard_bottle.gltf"

needs_shared = pytest.mark.skipif(not SHARED.is_dir(), reason=f"shared meshes not found at {SHARED}")


def view(model, px: int = 96):
    """The model rendered 0.4 m in front of the camera in a crop around it: (rgb, mask) of its pixels."""
    centre, _ = model.bounding_sphere
    T = np.eye(4)
    T[:3, :3] = trimesh.transformations.euler_matrix(0.4, 0.7, 0.2)[:3, :3]
    T[:3, 3] = np.array([0, 0, 0.4]) - T[:3, :3] @ centre
    window = crop_window(T, centre, model.diameter, D415_640x480)
    res = render_crop(model, T, D415_640x480, window, px)
    return res.rgb, res.mask == 1


@needs_shared
def test_bunny_loads_in_metres_with_no_flag_and_no_colour():
    m = load_mesh(BUNNY)
    assert len(m.faces) == 69_451 and m.units == "m" and m.scale == 1.0
    assert m.extents.max() == pytest.approx(0.156, abs=0.001)
    assert m.vertex_colours is None and not m.textures
    # never recentred or reoriented: the vertices are the file's
    raw = trimesh.load(str(BUNNY), process=False)
    assert np.array_equal(m.vertices, np.asarray(raw.vertices, float))
    rgb, mask = view(m)
    assert mask.sum() > 1000
    assert np.all(rgb[mask][:, 0] == rgb[mask][:, 1])  # plain grey, shaded


@needs_shared
def test_linemod_duck_needs_millimetres_and_renders_yellow_from_its_vertex_colours():
    with pytest.raises(InputError, match=r"104\.4.*--units mm"):
        load_mesh(LM_DUCK)
    m = load_mesh(LM_DUCK, units="mm")
    assert m.units == "mm" and m.scale == 0.001
    assert np.allclose(np.sort(m.extents), np.sort([0.104, 0.077, 0.086]), atol=0.001)  # 104 x 77 x 86 mm
    assert m.vertex_colours is not None and len(m.vertex_colours) == len(m.vertices)
    rgb, mask = view(m)
    r, g, b = np.median(rgb[mask].astype(float), axis=0)
    assert mask.sum() > 1000
    assert r > 120 and g > 100 and b < 0.5 * g  # yellow, not the plain grey


@needs_shared
def test_khronos_duck_needs_a_scale_and_the_refusal_prints_its_extent():
    with pytest.raises(InputError, match=r"1\.65\d* in the file's units") as info:
        load_mesh(KHRONOS_DUCK)
    assert "--size" in str(info.value)
    by_scale = load_mesh(KHRONOS_DUCK, scale=0.06)
    assert by_scale.extents.max() == pytest.approx(1.655 * 0.06, rel=0.01)  # a 10 cm toy
    by_size = load_mesh(KHRONOS_DUCK, size=0.1)
    assert by_size.extents.max() == pytest.approx(0.1, rel=1e-9)
    assert by_size.textures and by_size.face_texture is not None and (by_size.face_texture >= 0).all()
    rgb, mask = view(by_size)
    r, g, b = np.median(rgb[mask].astype(float), axis=0)
    assert r > 100 and b < 0.5 * r  # its texture is yellow


@needs_shared
def test_milk_truck_parts_are_merged_and_textured():
    with pytest.raises(InputError, match="4.869"):
        load_mesh(TRUCK)
    m = load_mesh(TRUCK, scale=0.04)
    scene = trimesh.load(str(TRUCK), process=False)
    parts = scene.dump()
    assert len(scene.geometry) == 4 and len(parts) == 5  # 4 meshes, the wheels placed twice
    assert len(m.faces) == sum(len(p.faces) for p in parts) == 3624
    assert m.extents.max() == pytest.approx(4.869 * 0.04, rel=0.01)
    assert m.face_texture is not None
    assert (m.face_texture >= 0).sum() == 1744 + 768 + 768  # the body and both wheel sets carry the texture
    rgb, mask = view(m)
    assert mask.sum() > 1000 and rgb[mask].std(axis=0).max() > 25


@needs_shared
@pytest.mark.parametrize("path", [CAN, MUSTARD], ids=["potted_meat_can", "mustard_bottle"])
def test_ycb_gltf_loads_in_metres_textured_and_renders_varied_colour(path):
    m = load_mesh(path)
    assert m.units == "m" and len(m.faces) == 16_384
    assert 0.05 < m.extents.max() < 0.25
    assert m.textures and (m.face_texture >= 0).all()
    rgb, mask = view(m)
    px = rgb[mask].astype(float)
    assert mask.sum() > 1000
    assert px.std(axis=0).max() > 20  # varied, not one plain colour
    assert np.abs(px[:, 0] - px[:, 2]).mean() > 15  # coloured, not the default grey (R = G = B)


@needs_shared
def test_gltf_is_kept_y_up_as_stored():
    m = load_mesh(MUSTARD)
    assert int(np.argmax(m.extents)) == 1  # the bottle stands along glTF's y


def test_resolve_scale_flags():
    assert resolve_scale(0.2, None, None, None, "x") == (1.0, "m")
    assert resolve_scale(120.0, "mm", None, None, "x") == (0.001, "mm")
    assert resolve_scale(12.0, "cm", None, None, "x") == (0.01, "cm")
    assert resolve_scale(2.0, None, None, 0.1, "x") == (pytest.approx(0.05), "size")
    f, _ = resolve_scale(50.0, "cm", 0.5, None, "x")
    assert f == pytest.approx(0.005)


@pytest.mark.parametrize("kwargs, match", [
    ({"units": "inch"}, "--units 'inch'"),
    ({"scale": -1.0}, "--scale -1.0"),
    ({"scale": 0.0}, "--scale 0.0"),
    ({"scale": float("nan")}, "--scale nan"),
    ({"size": 0.0}, "--size 0.0"),
    ({"size": float("inf")}, "--size inf"),
])
def test_bad_unit_flags_are_refused_by_name(kwargs, match):
    with pytest.raises(InputError, match=match.replace("(", r"\(").replace(".", r"\.")):
        resolve_scale(0.1, kwargs.get("units"), kwargs.get("scale"), kwargs.get("size"), "x")


def test_implausible_size_without_a_flag_is_refused_with_the_extent(tmp_path):
    p = tmp_path / "big.obj"
    p.write_text("v 0 0 0\nv 2.5 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(InputError, match=r"big\.obj.*2\.5 in the file's units"):
        load_mesh(p)
    m = load_mesh(p, units="cm")
    assert m.extents.max() == pytest.approx(0.025)


def write(tmp_path, name: str, data: str | bytes) -> Path:
    p = tmp_path / name
    p.write_bytes(data if isinstance(data, bytes) else data.encode())
    return p


POINT_CLOUD_PLY = ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                   "property float z\nend_header\n0 0 0\n0.01 0 0\n0 0.02 0\n")


@pytest.mark.parametrize("name, data, match", [
    ("cloud.ply", POINT_CLOUD_PLY, "no triangle faces"),
    ("nan.obj", "v nan 0 0\nv 0.05 0 0\nv 0 0.05 0\nf 1 2 3\n", "NaN"),
    ("zero.obj", "v 0.01 0 0\nv 0.01 0 0\nv 0.01 0 0\nf 1 2 3\n", "zero size"),
    ("empty.obj", "", "empty"),
    ("garbage.ply", bytes(range(256)) * 8, "cannot read"),
    ("garbage.glb", bytes(range(256)) * 8, "cannot read"),
    ("model.xyz", "0 0 0\n", "unsupported mesh format"),
])
def test_bad_mesh_files_get_one_clear_error_naming_the_file(tmp_path, name, data, match):
    p = write(tmp_path, name, data)
    with pytest.raises(InputError, match=match) as info:
        load_mesh(p)
    assert name in str(info.value)


def test_missing_file_and_folder_are_refused(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_model(tmp_path / "nope.obj")
    with pytest.raises(InputError, match="folder"):
        load_mesh(tmp_path)


def test_tiny_after_scaling_is_refused(tmp_path):
    p = write(tmp_path, "t.obj", "v 0 0 0\nv 0.05 0 0\nv 0 0.05 0\nf 1 2 3\n")
    with pytest.raises(InputError, match="only"):
        load_mesh(p, units="mm")  # 0.05 mm


def test_builtins_by_name_and_resized():
    assert load_model("cube").extents.max() == pytest.approx(0.05)
    assert load_model("sphere").extents.max() == pytest.approx(0.06, rel=1e-3)
    big = load_model("cube", size=0.1)
    assert big.extents.max() == pytest.approx(0.1) and big.scale == pytest.approx(2.0)
    assert big.uid != load_model("cube").uid  # different render caches


def test_plain_colour_mesh_gets_the_default_colour(tmp_path):
    p = write(tmp_path, "tri.obj", "v 0 0 0\nv 0.05 0 0\nv 0 0.05 0\nf 1 2 3\n")
    m = load_mesh(p)
    assert np.allclose(m.face_colour, DEFAULT_COLOUR)
    assert m.sha256 and len(m.sha256) == 64 and m.source == str(p)


def test_surface_samples_lie_on_the_cube_with_its_face_normals():
    cube = load_model("cube")
    pts, normals = cube.surface_samples(3000, seed=1)
    assert pts.shape == (3000, 3)
    assert np.allclose(np.abs(pts).max(axis=1), 0.025)  # every point on a face
    assert np.allclose(np.abs(normals).max(axis=1), 1.0)
    # uniform by area: each of the six faces gets about 500
    counts = np.bincount(np.argmax(np.abs(normals), axis=1) * 2 + (normals.max(axis=1) > 0.5), minlength=6)
    assert counts.min() > 400 and counts.max() < 600
    again, _ = cube.surface_samples(3000, seed=1)
    assert np.array_equal(pts, again)


def test_diameter_and_bounding_sphere_of_a_tetrahedron(tmp_path):
    # corners of a unit-ish regular tetrahedron: every edge 0.1 * sqrt(2) long
    s = 0.05
    p = write(tmp_path, "tet.obj", f"v {s} {s} {s}\nv {s} -{s} -{s}\nv -{s} {s} -{s}\nv -{s} -{s} {s}\n"
                                   "f 1 2 3\nf 1 3 4\nf 1 4 2\nf 2 4 3\n")
    m = load_mesh(p)
    assert m.diameter == pytest.approx(0.1 * np.sqrt(2))
    centre, radius = m.bounding_sphere
    assert np.allclose(centre, 0, atol=1e-6) and radius == pytest.approx(s * np.sqrt(3), rel=1e-4)
