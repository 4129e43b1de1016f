"""The builtin objects: the lettered cube reads right on every face, the sphere's texture shows its rotation."""

import numpy as np
import pytest

from synth_data.objects import procedural
from synth_data.renderer.raycast import Light, render
from synth_data.sensor.intrinsics import Intrinsics

TILE = 128
DIST = 0.3  # camera to cube centre, metres


def face_view(letter: str) -> tuple[np.ndarray, Intrinsics]:
    """T_cam_obj looking straight at the letter's face, image up = the letter's up; intrinsics that make
    the face (5 cm at DIST - 2.5 cm) fill a TILE x TILE image exactly."""
    spec = procedural.CUBE_FACES[letter]
    n, up = np.array(spec["normal"], float), np.array(spec["up"], float)
    z = -n  # the camera looks at the face from outside
    y = -up  # image y runs down, so the letter's up is -y
    x = np.cross(y, z)
    R_obj_cam = np.stack([x, y, z], axis=1)
    T_obj_cam = np.eye(4)
    T_obj_cam[:3, :3], T_obj_cam[:3, 3] = R_obj_cam, n * DIST
    f = TILE * (DIST - procedural.CUBE_SIZE_M / 2) / procedural.CUBE_SIZE_M
    cam = Intrinsics(fx=f, fy=f, cx=(TILE - 1) / 2, cy=(TILE - 1) / 2, width=TILE, height=TILE)
    return np.linalg.inv(T_obj_cam), cam


def grey(img: np.ndarray) -> np.ndarray:
    g = img.astype(float).mean(axis=2)
    inner = g[TILE // 8:-TILE // 8, TILE // 8:-TILE // 8]  # the letter, without the border all tiles share
    return (inner - inner.mean()) / (inner.std() + 1e-9)


def correlation(a: np.ndarray, b: np.ndarray) -> float:
    return float((grey(a) * grey(b)).mean())


def template(letter: str) -> np.ndarray:
    return procedural.letter_tile(letter, procedural.CUBE_FACES[letter]["colour"], tile=TILE)


@pytest.fixture(scope="module")
def cube():
    return procedural.make_cube()


@pytest.mark.parametrize("letter", list("ABCDEF"))
def test_each_letter_is_upright_and_unmirrored_on_the_face_the_table_says(cube, letter):
    T, cam = face_view(letter)
    res = render(cube, T, cam, light=Light(direction=(0, 0, 1), diffuse=0.6, ambient=0.4))
    assert np.all(res.mask == 1)  # the face fills the image
    assert np.allclose(res.depth, DIST - 0.025, atol=1e-5)
    tpl = template(letter)
    upright = correlation(res.rgb, tpl)
    variants = {"rot180": np.rot90(tpl, 2), "mirror": tpl[:, ::-1], "rot90": np.rot90(tpl, 1),
                "rot270": np.rot90(tpl, 3), "flip": tpl[::-1]}
    assert upright > 0.9
    for name, alt in variants.items():
        score = correlation(res.rgb, alt)
        # the rendering must be nearer the upright template than the variant, by at least half the gap
        # between the two templates (A mirrored is almost A: a gap of 0.06; C upside down: 0.97)
        gap = 1.0 - correlation(tpl, alt)
        assert upright > score + 0.5 * gap, f"{letter}: {name} correlates {score:.3f} vs upright {upright:.3f}"
    # and it is this letter, not another one
    others = {o: correlation(res.rgb, template(o)) for o in "ABCDEF" if o != letter}
    assert upright > max(others.values()) + 0.05, others


def test_cube_table_faces_are_distinct_axes_with_perpendicular_ups():
    normals = {tuple(v["normal"]) for v in procedural.CUBE_FACES.values()}
    assert len(normals) == 6 and all(sum(abs(c) for c in n) == 1 for n in normals)
    for spec in procedural.CUBE_FACES.values():
        assert np.dot(spec["normal"], spec["up"]) == 0


def test_cube_is_five_centimetres_centred_and_not_symmetric(cube):
    assert np.allclose(cube.vertices.min(axis=0), -0.025) and np.allclose(cube.vertices.max(axis=0), 0.025)
    assert cube.diameter == pytest.approx(0.05 * np.sqrt(3))  # 86.6 mm corner to corner
    centre, radius = cube.bounding_sphere
    assert np.allclose(centre, 0, atol=1e-9) and radius == pytest.approx(0.025 * np.sqrt(3))
    assert not cube.symmetric
    assert set(cube.info["letters"]) == set("ABCDEF")


def test_cube_outward_normals_agree_with_the_table(cube):
    for k in range(6):
        tri = cube.vertices[cube.faces[2 * k]]
        n = np.cross(tri[1] - tri[0], tri[2] - tri[0])
        n /= np.linalg.norm(n)
        assert np.allclose(n, procedural.CUBE_FACES["ABCDEF"[k]]["normal"])


def test_sphere_is_three_centimetres_radius_symmetric_and_its_texture_shows_rotation():
    sphere = procedural.make_sphere()
    r = np.linalg.norm(sphere.vertices, axis=1)
    assert np.allclose(r, procedural.SPHERE_RADIUS_M)
    assert sphere.symmetric
    assert sphere.diameter == pytest.approx(0.06, rel=1e-3)
    f = 600.0
    cam = Intrinsics(fx=f, fy=f, cx=63.5, cy=63.5, width=128, height=128)
    T = np.eye(4)
    T[2, 3] = 0.4
    a = render(sphere, T, cam).rgb
    T[:3, :3] = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]])  # 90 degrees about the camera axis
    b = render(sphere, T, cam).rgb
    # a geometrically symmetric object, but its picture changes when it turns
    assert np.abs(a.astype(int) - b.astype(int)).mean() > 20


def test_sphere_texture_has_eight_distinct_octant_colours():
    tex = procedural.sphere_texture()
    assert tex.shape == (256, 512, 3)
    assert len({tuple(c) for c in tex.reshape(-1, 3)[::97]}) >= 8
