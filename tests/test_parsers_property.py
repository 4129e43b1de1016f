"""Property-based tests of the parsers a user's text and files reach (issue 18): poses (``--init`` files and text),
configs (``parse_override``, ``build_dataclass``, ``load_sections``) and meshes (random bytes, junk OBJ and PLY).

The property is the project's promise in its smallest form: whatever the input, the parser returns a value that
passes its own checks or raises ``InputError`` (one message for the user), never another exception. Examples are
bounded and have no deadline, so the file runs in seconds on a loaded 2-core machine.
"""

from __future__ import annotations

import contextlib
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from qgait import validate
from qgait.config import build_dataclass, load_sections, parse_override
from qgait.errors import InputError, one_line

EXAMPLES = int(os.environ.get("QGAIT_HYPOTHESIS_EXAMPLES", "60"))
"""Examples per property (more for a thorough run: QGAIT_HYPOTHESIS_EXAMPLES=2000); the mesh ones get half."""
_QUIET = [HealthCheck.function_scoped_fixture, HealthCheck.too_slow]
SETTINGS = settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=_QUIET)
FEW = settings(max_examples=max(1, EXAMPLES // 2), deadline=None, suppress_health_check=_QUIET)

finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)
any_float = st.floats(allow_nan=True, allow_infinity=True)
junk_text = st.text(alphabet=st.characters(codec="utf-8", exclude_categories=("Cs",)), max_size=200)


def rigid(rotvec, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def pose_text(T: np.ndarray, sep: str = " ") -> str:
    return "\n".join(sep.join(f"{v:.17g}" for v in row) for row in T) + "\n"


# --------------------------------------------------------------------------------------------------- poses

def parse(text: str):
    from tracking.run import parse_pose_text

    return parse_pose_text(text, "--init test")


def check_accepted(T: np.ndarray) -> None:
    """What an accepted pose must be: finite, rigid, proper, at a plausible distance."""
    assert T.shape == (4, 4) and np.all(np.isfinite(T))
    R = T[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-4)
    assert np.linalg.det(R) > 0 and np.allclose(T[3], [0, 0, 0, 1])
    assert validate.MIN_POSE_DISTANCE_M <= np.linalg.norm(T[:3, 3]) <= validate.MAX_POSE_DISTANCE_M


@SETTINGS
@given(junk_text)
def test_pose_text_of_any_characters_is_a_pose_or_an_input_error(text):
    try:
        check_accepted(parse(text))
    except InputError as e:
        assert "\n" not in one_line(e) and "--init test" in str(e)


@SETTINGS
@given(st.lists(any_float, min_size=16, max_size=16), st.sampled_from([" ", ",", "\t", ", "]))
def test_sixteen_numbers_of_any_value_are_a_pose_or_an_input_error(values, sep):
    text = pose_text(np.array(values).reshape(4, 4), sep)
    with contextlib.suppress(InputError):
        check_accepted(parse(text))


@SETTINGS
@given(st.lists(st.floats(-math.pi, math.pi), min_size=3, max_size=3),
       st.lists(st.floats(-0.5, 0.5), min_size=2, max_size=2), st.floats(0.1, 3.0))
def test_a_rigid_pose_in_metres_reads_back_exactly_and_the_same_in_mm_is_refused(rotvec, xy, z):
    T = rigid(rotvec, [*xy, z])
    np.testing.assert_allclose(parse(pose_text(T)), T, atol=1e-12)
    mm = T.copy()
    mm[:3, 3] *= 1000.0
    with pytest.raises(InputError, match="millimetres"):
        parse(pose_text(mm))
    flipped = T.copy()
    flipped[:3, 0] *= -1
    with pytest.raises(InputError, match="reflection"):
        parse(pose_text(flipped))


@FEW
@given(st.binary(max_size=400), st.booleans())
def test_a_pose_file_of_random_bytes_is_an_input_error(tmp_path_factory, data, as_log):
    from tracking.run import read_pose_file

    path = tmp_path_factory.mktemp("pose") / "pose.txt"
    path.write_bytes((b"frame,timestamp_s,state\n" if as_log else b"") + data)
    with contextlib.suppress(InputError):
        check_accepted(read_pose_file(path))


# --------------------------------------------------------------------------------------------------- configs

@dataclass(frozen=True)
class Inner:
    gain: float = 1.0
    name: str = "x"


@dataclass(frozen=True)
class Sample:
    count: int = 1
    rate: float = 0.5
    label: str = "a"
    on: bool = False
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    maybe: float | None = None
    kind: Literal["fast", "slow"] = "fast"
    inner: Inner = field(default_factory=Inner)
    path: Path = Path("x")

    def __post_init__(self) -> None:
        if self.rate < 0:
            raise ValueError(f"rate must not be negative, got {self.rate}")


toml_scalars = st.one_of(st.integers(-10**6, 10**6), any_float, st.booleans(), junk_text)
toml_values = st.recursive(toml_scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                                 st.dictionaries(st.text(max_size=8), inner,
                                                                                 max_size=4)), max_leaves=10)
keys = st.one_of(st.sampled_from(["count", "rate", "label", "on", "xyz", "maybe", "kind", "inner", "path"]),
                 st.text(max_size=8))


@SETTINGS
@given(junk_text)
def test_parse_override_of_any_text_is_a_triple_or_an_input_error(text):
    try:
        section, key, _ = parse_override(text)
    except InputError as e:
        assert repr(text) in str(e)
        return
    assert section and key and "=" in text


@SETTINGS
@given(st.dictionaries(keys, toml_values, max_size=5))
def test_build_dataclass_of_any_table_is_an_instance_or_an_input_error(table):
    try:
        cfg = build_dataclass(Sample, table, source="cfg.toml", section="sample")
    except InputError as e:
        assert str(e).startswith("cfg.toml: [sample")
        return
    assert isinstance(cfg, Sample) and isinstance(cfg.count, int) and isinstance(cfg.inner, Inner)
    assert isinstance(cfg.xyz, tuple) and len(cfg.xyz) == 3 and cfg.kind in ("fast", "slow")


@SETTINGS
@given(st.dictionaries(keys, toml_values, max_size=5))
def test_build_dataclass_over_a_base_is_an_instance_or_an_input_error(table):
    try:
        cfg = build_dataclass(Sample, table, source="--set", section="sample", base=Sample(count=3))
    except InputError:
        return
    assert isinstance(cfg, Sample)


@SETTINGS
@given(st.lists(junk_text, max_size=4))
def test_load_sections_with_any_overrides_is_configs_or_an_input_error(overrides):
    try:
        cfgs = load_sections(None, {"sample": Sample, "inner": Inner}, overrides)
    except InputError:
        return
    assert isinstance(cfgs["sample"], Sample) and isinstance(cfgs["inner"], Inner)


@SETTINGS
@given(st.one_of(any_float, st.integers(-10**9, 10**9), st.booleans(), st.text(max_size=5)))
def test_validate_number_is_the_number_or_an_input_error(value):
    try:
        v = validate.number(value, "--x", lo=0, hi=10)
    except InputError as e:
        assert str(e).startswith("--x")
        return
    assert 0 <= v <= 10


# --------------------------------------------------------------------------------------------------- meshes

def load(tmp_path_factory, name: str, data: bytes, **flags):
    from synth_data.objects.mesh import load_mesh

    path = tmp_path_factory.mktemp("mesh") / name
    path.write_bytes(data)
    return load_mesh(path, **flags)


def check_model(m) -> None:
    assert np.all(np.isfinite(m.vertices)) and len(m.faces) > 0
    assert validate.OBJECT_EXTENT_M[0] <= m.extents.max() <= validate.OBJECT_EXTENT_M[1]


@FEW
@given(st.binary(max_size=2000), st.sampled_from(["a.obj", "a.ply", "a.stl", "a.glb", "a.gltf", "a.off"]))
def test_random_bytes_as_a_mesh_are_an_input_error(tmp_path_factory, data, name):
    try:
        check_model(load(tmp_path_factory, name, data))
    except InputError as e:
        assert name in str(e)


obj_number = st.one_of(finite.map(lambda v: f"{v:g}"), st.sampled_from(["nan", "inf", "-inf", "1e999", "x", ""]))
obj_index = st.integers(-5, 12).map(str)
obj_line = st.one_of(
    st.tuples(obj_number, obj_number, obj_number).map(lambda v: "v " + " ".join(v)),
    st.lists(obj_index, min_size=1, max_size=5).map(lambda ix: "f " + " ".join(ix)),
    st.lists(st.tuples(obj_index, obj_index), min_size=3, max_size=4).map(
        lambda ix: "f " + " ".join(f"{a}/{b}" for a, b in ix)),
    st.tuples(obj_number, obj_number).map(lambda v: "vt " + " ".join(v)),
    st.sampled_from(["mtllib missing.mtl", "usemtl none", "o part", "g group", "s off", "# comment"]),
    junk_text.map(lambda s: s.replace("\n", " ")),
)


@FEW
@given(st.lists(obj_line, max_size=14), st.sampled_from([None, "m", "mm", "cm"]))
def test_junk_obj_is_a_model_or_an_input_error(tmp_path_factory, lines, units):
    try:
        check_model(load(tmp_path_factory, "junk.obj", ("\n".join(lines) + "\n").encode(), units=units))
    except InputError as e:
        assert "junk.obj" in str(e)


@FEW
@given(st.integers(-2, 6), st.integers(-2, 4), st.lists(obj_number, max_size=24),
       st.lists(st.integers(-3, 8), max_size=12), st.sampled_from(["ascii", "binary_little_endian"]))
def test_junk_ply_is_a_model_or_an_input_error(tmp_path_factory, n_vertices, n_faces, coords, indices, fmt):
    header = (f"ply\nformat {fmt} 1.0\nelement vertex {n_vertices}\nproperty float x\nproperty float y\n"
              f"property float z\nelement face {n_faces}\nproperty list uchar int vertex_indices\nend_header\n")
    body = (" ".join(coords) + "\n" + " ".join(map(str, indices)) + "\n")
    try:
        check_model(load(tmp_path_factory, "junk.ply", (header + body).encode()))
    except InputError as e:
        assert "junk.ply" in str(e)
