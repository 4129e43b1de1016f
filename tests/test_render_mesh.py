"""The render mesh a model folder carries: written and read back bit for bit, rendered the same as the source mesh,
and a shipped model folder that works copied where no ../shared lies beside it."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from qgait.errors import InputError
from qgait.io import json_round_trip
from synth_data.objects.mesh import file_sha256, load_model
from synth_data.objects.render_mesh import RENDER_MESH_NAME, read_render_mesh, write_render_mesh
from synth_data.renderer.raycast import Light, crop_window, render
from synth_data.sensor.intrinsics import D415_640x480
from tracking.runtime.model_card import load_tracker_model

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "meshes"
ARRAYS = ("vertices", "faces", "face_colour", "vertex_colours", "face_uv", "face_texture")


def same_model(a, b) -> None:
    for name in ARRAYS:
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.dtype == y.dtype and np.array_equal(x, y), name
    assert len(a.textures) == len(b.textures)
    assert all(np.array_equal(s, t) for s, t in zip(a.textures, b.textures, strict=True))
    assert a.name == b.name and json_round_trip(a.info) == b.info


def pose(distance: float = 0.45) -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(0.7), np.sin(0.7)
    T[:3, :3] = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]) @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    T[:3, 3] = (0.01, -0.02, distance)
    return T


def same_render(a, b) -> None:
    """Both models render the same full frame and the same tracker-sized crop, bit for bit."""
    T = pose()
    full_a = render(a, T, D415_640x480, light=Light(), nthreads=1)
    full_b = render(b, T, D415_640x480, light=Light(), nthreads=1)
    window = crop_window(T, a.bounding_sphere[0], a.diameter, D415_640x480)
    crop_a = render(a, T, D415_640x480.crop(*window, 64), light=Light(), nthreads=1)
    crop_b = render(b, T, D415_640x480.crop(*window, 64), light=Light(), nthreads=1)
    for x, y in ((full_a, full_b), (crop_a, crop_b)):
        assert (x.mask > 0).sum() > 50
        assert np.array_equal(x.rgb, y.rgb) and np.array_equal(x.depth, y.depth) and np.array_equal(x.mask, y.mask)


@pytest.mark.parametrize("name", ["cube", "sphere"])
def test_builtins_round_trip_bit_for_bit(tmp_path, name):
    model = load_model(name)
    paths = write_render_mesh(model, tmp_path)
    assert [p.name for p in paths] == ["render_mesh_tex0.png", RENDER_MESH_NAME]
    back = read_render_mesh(tmp_path / RENDER_MESH_NAME)
    same_model(model, back)
    same_render(model, back)


def test_vertex_coloured_mesh_in_mm_round_trips_in_metres(tmp_path):
    duck = SHARED / "lm_duck" / "duck.ply"
    if not duck.is_file():
        pytest.skip("the LM duck is in ../shared/meshes")
    model = load_model(duck, units="mm")
    write_render_mesh(model, tmp_path)
    back = read_render_mesh(tmp_path / RENDER_MESH_NAME)
    same_model(model, back)
    assert back.vertex_colours is not None and back.extents.max() == pytest.approx(0.1044, abs=1e-3)  # metres
    same_render(model, back)


def test_the_file_is_a_plain_ply_other_tools_read(tmp_path):
    import trimesh

    model = load_model("cube")
    write_render_mesh(model, tmp_path)
    mesh = trimesh.load(tmp_path / RENDER_MESH_NAME, process=False)
    assert len(mesh.faces) == 12 and np.allclose(mesh.vertices, model.vertices)


def test_a_truncated_or_foreign_file_is_refused(tmp_path):
    write_render_mesh(load_model("cube"), tmp_path)
    path = tmp_path / RENDER_MESH_NAME
    path.write_bytes(path.read_bytes()[:-10])
    with pytest.raises(InputError, match="truncated"):
        read_render_mesh(path)
    path.write_text("ply\nformat ascii 1.0\nend_header\n")
    with pytest.raises(InputError, match="not a qgait render mesh"):
        read_render_mesh(path)


# ------------------------------------------------------------------------------------- shipped model folders

SHIPPED = ["bunny", "cube", "duck", "sphere", "truck"]


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_folder_is_self_contained_and_small(name):
    folder = ROOT / "models" / name
    card = json.loads((folder / "card.json").read_text())
    entry = card["render_mesh"]
    assert file_sha256(folder / entry["file"]) == entry["sha256"]
    for texture, sha in entry["textures"].items():
        assert file_sha256(folder / texture) == sha
    assert len(card["mesh"]["sha256"]) == 64  # the source mesh's, beside the stored one's
    assert sum(p.stat().st_size for p in folder.iterdir()) <= 10 * 2**20
    # no byte copy of the source mesh under its own name
    source = card["mesh"]["source"]
    assert source.startswith("builtin:") or not (folder / Path(source).name).exists()


@pytest.mark.parametrize("name", ["duck", "cube"])
def test_a_model_folder_copied_where_no_shared_meshes_lie_loads(tmp_path, name):
    copy = tmp_path / "elsewhere" / "models" / name
    shutil.copytree(ROOT / "models" / name, copy)
    assert not (tmp_path / "shared").exists() and not (tmp_path / "elsewhere" / "shared").exists()
    tm = load_tracker_model(copy)
    card = json.loads((copy / "card.json").read_text())
    assert tm.model.sha256 == card["mesh"]["sha256"] and len(tm.model.faces) == card["render_mesh"]["faces"]
    assert tm.model.diameter == pytest.approx(card["mesh"]["diameter_m"], rel=1e-9)
    assert tm.model.source == str(copy / RENDER_MESH_NAME)


def test_the_stored_mesh_renders_as_the_source_mesh():
    """The duck's folder: its stored mesh and the LM duck file (mm, through the card's flags) render the same."""
    duck = SHARED / "lm_duck" / "duck.ply"
    if not duck.is_file():
        pytest.skip("the LM duck is in ../shared/meshes")
    stored = load_tracker_model(ROOT / "models" / "duck").model
    source = load_tracker_model(ROOT / "models" / "duck", mesh=str(duck)).model
    assert stored.sha256 == source.sha256
    same_render(stored, source)


def test_an_altered_stored_mesh_is_named(tmp_path):
    copy = tmp_path / "cube"
    shutil.copytree(ROOT / "models" / "cube", copy)
    (copy / "render_mesh_tex0.png").unlink()
    with pytest.raises(InputError, match="render_mesh_tex0.png"):
        load_tracker_model(copy)
    shutil.copy(ROOT / "models" / "cube" / "render_mesh_tex0.png", copy)
    ply = copy / RENDER_MESH_NAME
    data = bytearray(ply.read_bytes())
    data[-5] ^= 0xFF
    ply.write_bytes(bytes(data))
    with pytest.raises(InputError, match="sha256"):
        load_tracker_model(copy)
