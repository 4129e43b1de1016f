"""Real samples without ground truth: the ViSP files read right, depth aligned to colour, errors up to the cube's
symmetries, and a fitted pose on the real cube whose depth residual is the README's (about 1 mm)."""

import numpy as np
import pytest

from qgait.errors import InputError
from synth_data.objects.mesh import load_model
from synth_data.sensor.intrinsics import Intrinsics
from tracking.realdata import offset_about_centre
from tracking.realfit import (
    VISP_CUBE,
    aligned_depth,
    depth_residual,
    fit_pose,
    load_visp_cube,
    read_visp_depth,
    symmetric_error,
    symmetries,
)

needs_visp = pytest.mark.skipif(not VISP_CUBE.is_dir(), reason=f"ViSP cube sample not found at {VISP_CUBE}")


def test_visp_depth_header_and_size_are_checked(tmp_path):
    good = tmp_path / "d.bin"
    good.write_bytes(np.array([2, 3], "<u4").tobytes() + np.arange(6, dtype="<u2").tobytes())
    assert read_visp_depth(good) == pytest.approx(np.arange(6).reshape(2, 3) * 1e-3)
    bad = tmp_path / "bad.bin"
    bad.write_bytes(np.array([2, 3], "<u4").tobytes() + b"\0" * 10)
    with pytest.raises(InputError, match="not the 8"):
        read_visp_depth(bad)


def test_aligned_depth_into_a_camera_twice_as_fine_fills_it():
    depth_cam = Intrinsics(300.0, 300.0, 31.5, 23.5, 64, 48)
    colour_cam = Intrinsics(600.0, 600.0, 63.5, 47.5, 128, 96)
    depth = np.full((48, 64), 0.5, np.float32)
    out = aligned_depth(depth, depth_cam, colour_cam, np.eye(4))
    assert np.all(out[2:-2, 2:-2] == np.float32(0.5))  # every colour pixel covered, no depth invented
    shifted = np.eye(4)
    shifted[0, 3] = 0.01  # the colour camera 1 cm along +x of the depth camera: the scene moves 12 px left
    moved = aligned_depth(depth, depth_cam, colour_cam, shifted)
    assert np.all(moved[:, -10:] == 0) and np.all(moved[2:-2, 2:-16] == np.float32(0.5))


def test_symmetric_error_is_zero_for_every_symmetry_of_a_cube_and_not_for_a_turn():
    cube = load_model("cube")
    syms = symmetries(cube)
    assert len(syms) == 24
    centre = cube.bounding_sphere[0]
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, 0.5]
    for S in syms:
        t, r = symmetric_error(T @ S, T, centre, syms)
        assert t < 1e-9 and r < 1e-6
    turned = offset_about_centre(T, centre, np.zeros(3), np.radians(20.0) * np.array([0.0, 0.0, 1.0]))
    t, r = symmetric_error(turned, T, centre, syms)
    assert t < 1e-9 and r == pytest.approx(20.0, abs=1e-6)


@needs_visp
@pytest.mark.timeout(300)
def test_real_cube_fit_has_a_millimetre_depth_residual():
    sample = load_visp_cube()
    assert len(sample.frames) == 10 and sample.intrinsics.fx == pytest.approx(614.9617, abs=1e-3)
    assert sample.depth_intrinsics.fx == pytest.approx(383.97, abs=1e-3)
    model = load_model(sample.mesh)
    frame = sample.frames[0]
    T = fit_pose(model, frame)
    assert depth_residual(model, T, frame) < 1.5e-3
    assert 0.15 < (T[:3, :3] @ model.bounding_sphere[0] + T[:3, 3])[2] < 0.5
