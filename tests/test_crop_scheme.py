"""Camera-independent crops: the same object at two focal lengths gives the same network input (``area``), the
legacy ``bilinear`` scheme is what the shipped models had, and the depth resampling never blends across an edge."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from synth_data.objects.procedural import BUILTINS
from synth_data.renderer.raycast import crop_window, render
from synth_data.sensor.intrinsics import Intrinsics
from synth_data.sensor.resample import MIN_VALID_FRACTION, block_depth
from tracking.runtime.frame import Frame, crop_frame
from tracking.runtime.model_card import crop_scheme, load_tracker_model

MODELS = Path(__file__).resolve().parents[1] / "models"
CROP = 64


def camera_frame(model, T, fx: float, width: int, height: int) -> Frame:
    """What a camera of focal ``fx`` sees: the scene rendered at twice its resolution and area-averaged 2 x 2
    (a sensor pixel integrates light over its area), depth the lower median of each 2 x 2 block's returns."""
    cam = Intrinsics(fx, fx, (width - 1) / 2, (height - 1) / 2, width, height)
    fine = Intrinsics(2 * fx, 2 * fx, width - 0.5, height - 0.5, 2 * width, 2 * height)
    res = render(model, T, fine, nthreads=1)
    rgb = cv2.resize(res.rgb, (width, height), interpolation=cv2.INTER_AREA)
    return Frame(0, 0.0, rgb, block_depth(res.depth.astype(np.float32), 2), cam)


@pytest.fixture(scope="module")
def two_cameras():
    """The lettered cube at one pose seen by fx 615 at 640 x 480 and fx 1230 at 1280 x 960 (the same field of
    view, twice the pixels), and the window each crop takes."""
    cube = BUILTINS["cube"]()
    T = np.eye(4)
    T[:3, :3] = trimesh.transformations.euler_matrix(0.5, 0.8, 0.3)[:3, :3]
    T[:3, 3] = [0.01, -0.005, 0.45]
    centre = cube.bounding_sphere[0]
    T[:3, 3] -= T[:3, :3] @ centre
    frames = [camera_frame(cube, T, 615.0, 640, 480), camera_frame(cube, T, 1230.0, 1280, 960)]
    windows = [crop_window(T, centre, cube.diameter, f.intrinsics) for f in frames]
    return frames, windows


def difference(frames, windows, scheme: str) -> tuple[float, float, float]:
    """Mean |RGB difference| (8-bit levels), median |depth difference| (m) where both have depth, and the
    fraction of pixels whose has-depth differs, between the two cameras' crops."""
    (rgb_a, d_a), (rgb_b, d_b) = (crop_frame(f, w, CROP, scheme) for f, w in zip(frames, windows, strict=True))
    both = (d_a > 0) & (d_b > 0)
    return (float(np.abs(rgb_a.astype(float) - rgb_b).mean()), float(np.median(np.abs(d_a - d_b)[both])),
            float(np.mean((d_a > 0) != (d_b > 0))))


def test_same_object_at_two_focal_lengths_gives_the_same_area_input(two_cameras):
    frames, windows = two_cameras
    assert windows[1][2] == pytest.approx(2 * windows[0][2])  # the window is metric: twice the pixels
    rgb, depth, mask = difference(frames, windows, "area")
    # Tolerance: the two crops average 2 x 2 and 4 x 4 blocks of images sampled at other points, so they differ
    # only where a block straddles an edge or a letter's stroke; inside faces they agree. Measured here: mean RGB
    # 0.65 of 255 levels, median depth 0.11 mm, has-depth differing on 0.24 % of the pixels (bilinear: 1.58 levels,
    # 0.21 mm, 0.44 %). Bounds at about twice those: 1.5 levels, 0.3 mm (the faces are planes: a block's median lies
    # within half a block's slope of its centre), 1 % of the pixels (the outline's half-covered blocks).
    assert rgb < 1.5 and depth < 0.3e-3 and mask < 0.01


def test_area_input_is_closer_across_focal_lengths_than_bilinear(two_cameras):
    frames, windows = two_cameras
    area, bilinear = difference(frames, windows, "area"), difference(frames, windows, "bilinear")
    # bilinear skips pixels of the larger image: the letters and edges alias
    assert area[0] < 0.6 * bilinear[0] and area[1] < bilinear[1]


def test_bilinear_is_the_earlier_crop_exactly():
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    depth = rng.uniform(0.3, 0.9, (480, 640)).astype(np.float32)
    frame = Frame(0, 0.0, rgb, depth, Intrinsics(615, 615, 319.5, 239.5, 640, 480))
    window = (201.3, 97.8, 171.6)
    x0, y0, side = window
    s = side / CROP
    M = np.array([[s, 0.0, x0 + 0.5 * s - 0.5], [0.0, s, y0 + 0.5 * s - 0.5]])  # the formula before the schemes
    flags = cv2.WARP_INVERSE_MAP
    old_rgb = cv2.warpAffine(rgb, M, (CROP, CROP), flags=cv2.INTER_LINEAR | flags, borderMode=cv2.BORDER_CONSTANT)
    old_depth = cv2.warpAffine(depth, M, (CROP, CROP), flags=cv2.INTER_NEAREST | flags,
                               borderMode=cv2.BORDER_CONSTANT)
    new_rgb, new_depth = crop_frame(frame, window, CROP)
    assert np.array_equal(new_rgb, old_rgb) and np.array_equal(new_depth, old_depth)


def test_block_depth_takes_a_depth_of_the_block_and_drops_sparse_blocks():
    k = 4
    depth = np.zeros((2 * k, 2 * k), np.float32)
    depth[:k, :k] = 0.5
    depth[:k, :2] = 0.8  # an edge through the first block: half at 0.5 m, half at 0.8 m
    depth[k:, k:] = 0.0
    n_sparse = int(np.ceil(MIN_VALID_FRACTION * k * k)) - 1
    depth[k:, :k].flat[:n_sparse] = 0.6  # too few returns
    depth[:k, k:] = 0.7
    depth[0, k] = 0.0  # one hole in a full block
    out = block_depth(depth, k)
    assert out[0, 0] in (np.float32(0.5), np.float32(0.8))  # never 0.65, a depth no pixel has
    assert out[1, 0] == 0.0 and out[1, 1] == 0.0 and out[0, 1] == np.float32(0.7)


@pytest.mark.parametrize("name", ["cube", "sphere", "bunny", "duck", "truck"])
def test_shipped_models_keep_the_bilinear_crop(name):
    card = json.loads((MODELS / name / "card.json").read_text())
    assert "crop" not in card and crop_scheme(card) == "bilinear"
    assert load_tracker_model(MODELS / name).crop_scheme == "bilinear"
