"""ViSP .cao models: the shared real cube loads as a closed outward 4.2 cm box; other forms and bad files."""

from pathlib import Path

import numpy as np
import pytest
import trimesh

from qgait.errors import InputError
from synth_data.objects.cao import read_cao
from synth_data.objects.mesh import load_mesh

VISP_CUBE = Path(__file__).resolve().parents[1].parent / "shared" / "real_rgbd" / "visp_cube" / "cube.cao"


@pytest.mark.skipif(not VISP_CUBE.is_file(), reason=f"shared ViSP cube not found at {VISP_CUBE}")
def test_visp_cube_loads_closed_outward_in_metres():
    m = load_mesh(VISP_CUBE)
    assert m.units == "m" and len(m.vertices) == 8 and len(m.faces) == 12
    assert m.extents == pytest.approx([0.042] * 3, abs=1e-9)
    # The corner at the origin and edges along -x, +y, +z, as the file's README says.
    assert m.vertices.min(axis=0) == pytest.approx([-0.042, 0, 0]) and m.vertices.max(axis=0) == pytest.approx(
        [0, 0.042, 0.042])
    mesh = trimesh.Trimesh(m.vertices, m.faces, process=False)
    assert mesh.is_watertight and mesh.volume == pytest.approx(0.042 ** 3, rel=1e-9)
    # Every face normal points away from the centre.
    centre = m.vertices.mean(axis=0)
    assert np.all(np.einsum("ij,ij->i", mesh.face_normals, mesh.triangles_center - centre) > 0)


def write(tmp_path, text: str, name: str = "m.cao") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


SQUARE_FROM_LINES = """V1
4
0 0 0
0.05 0 0 name=corner
0.05 0.05 0
0 0.05 0
4
0 1
2 1
2 3
3 0
1
4 0 1 2 3
0
0
0
"""


def test_face_from_lines_is_chained_into_a_polygon(tmp_path):
    v, f = read_cao(write(tmp_path, SQUARE_FROM_LINES))
    assert v.shape == (4, 3) and f.shape == (2, 3)
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum()
    assert area == pytest.approx(0.05 ** 2)


def test_units_flags_apply_to_cao(tmp_path):
    text = SQUARE_FROM_LINES.replace("0.05", "50")
    m = load_mesh(write(tmp_path, text), units="mm")
    assert m.extents.max() == pytest.approx(0.05)


@pytest.mark.parametrize("text, phrase", [
    ("V9\n0\n", "header"),
    ("V1\n3\n0 0 0\n1 0 0\n", "file ends"),
    ("V1\n3\n0 0 0\n0.1 0 0\n0 0.1 0\n0\n0\n1\n3 0 1 7\n0\n0\n", "point 7"),
    ("V1\n3\n0 0 0\n0.1 0 0\n0 0.1 0\n0\n0\n0\n0\n0\n", "no faces"),
    ("V1\n3\n0 0 0\n0.1 0 0\n0 0.1 0\n0\n0\n1\n3 0 1 2\n1\n0 1 0.02\n0\n", "cylinders"),
    ("V1\n3\n0 0 x\n", "not a number"),
    ("load(\"other.cao\")\nV1\n", "includes"),
])
def test_bad_cao_files_are_refused_with_the_reason(tmp_path, text, phrase):
    with pytest.raises(InputError, match=phrase):
        load_mesh(write(tmp_path, text))
