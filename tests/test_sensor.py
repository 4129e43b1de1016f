"""The D415 sensor model: noise level, quantization, dropout at edges and grazing angles, RGB changes."""

import numpy as np
import pytest

from synth_data.sensor.d415 import D415Model, depth_edges, incidence_cosine, noisy_depth, noisy_rgb
from synth_data.sensor.intrinsics import D415_640x480, Intrinsics

CAM = D415_640x480
SMALL = Intrinsics(fx=615.0, fy=615.0, cx=79.5, cy=59.5, width=160, height=120)  # the D415's centre 160 x 120
MODEL = D415Model()


def flat(z: float, shape=(480, 640)) -> tuple[np.ndarray, np.ndarray]:
    """A plane facing the camera at depth z: depth (H, W) and normals (H, W, 3) pointing back at the camera."""
    depth = np.full(shape, z, np.float32)
    normals = np.zeros(shape + (3,), np.float32)
    normals[..., 2] = -1.0
    return depth, normals


def test_axial_sigma_at_half_a_metre_is_one_and_a_half_millimetres():
    # z^2 * subpixel / (f * baseline) = 0.25 * 0.2 / (615 * 0.055) = 1.478 mm
    assert MODEL.axial_sigma(0.5) == pytest.approx(0.25 * 0.2 / (615 * 0.055))
    assert 1e-3 < MODEL.axial_sigma(0.5) < 2e-3
    assert MODEL.axial_sigma(1.0) == pytest.approx(4 * MODEL.axial_sigma(0.5))  # grows with z^2


@pytest.mark.parametrize("z", [0.5, 0.8])
def test_noise_std_over_a_flat_plane_matches_the_model_within_20_percent(z):
    depth, normals = flat(z)
    stds = []
    for seed in range(3):
        out = noisy_depth(depth, normals, CAM, np.random.default_rng(seed))
        valid = out > 0
        assert valid.mean() > 0.9  # a flat plane facing the camera keeps most of its returns
        stds.append(float(np.std(out[valid] - z)))
        assert abs(float(np.mean(out[valid] - z))) < 0.2 * MODEL.axial_sigma(z)  # unbiased
    # quantization adds 1/12 mm^2 of variance: sqrt(1.478^2 + 0.083) = 1.51 mm at 0.5 m
    assert np.mean(stds) == pytest.approx(MODEL.axial_sigma(z), rel=0.2)


def test_depth_is_quantized_to_millimetres():
    depth, normals = flat(0.5123, (120, 160))
    out = noisy_depth(depth, normals, SMALL, np.random.default_rng(0))
    mm = out[out > 0] / 0.001
    assert np.abs(mm - np.round(mm)).max() < 1e-3
    assert len(np.unique(np.round(mm))) >= 5  # noise spans several millimetres


def test_zero_depth_stays_zero_and_out_of_range_gives_no_return():
    depth, normals = flat(0.5, (120, 160))
    depth[:, :40] = 0.0  # no surface
    depth[:, 40:60] = 0.1  # nearer than the D415's 0.16 m minimum
    depth[:, 60:80] = 3.5  # beyond its 3 m maximum
    out = noisy_depth(depth, normals, SMALL, np.random.default_rng(0))
    assert np.all(out[:, :80] == 0)
    assert (out[:, 90:] > 0).mean() > 0.8


def test_dropout_at_a_depth_edge_is_higher_than_on_the_flat_interior():
    depth, normals = flat(0.5, (240, 320))
    depth[:, 160:] = 0.7  # a 20 cm step between columns 159 and 160
    edge_drop, flat_drop = [], []
    for seed in range(5):
        out = noisy_depth(depth, normals, CAM, np.random.default_rng(seed))
        edge_drop.append(np.mean(out[:, 159:161] == 0))
        flat_drop.append(np.mean(out[:, 20:140] == 0))
    # the model drops an edge pixel with probability 0.7; the interior only loses its few holes
    assert np.mean(edge_drop) == pytest.approx(MODEL.edge_dropout, abs=0.1)
    assert np.mean(flat_drop) < 0.1
    assert np.mean(edge_drop) > np.mean(flat_drop) + 0.4


def test_depth_edges_mark_both_sides_of_a_jump_and_the_border_of_missing_returns():
    d = np.full((5, 6), 0.5, np.float32)
    d[:, 3:] = 0.52  # a 2 cm jump > 1 cm
    d[0, 0] = 0.0
    e = depth_edges(d, 0.01)
    assert e[:, 2].all() and e[:, 3].all()
    assert not e[2:, 0].any() and not e[:, 5].any()
    assert e[0, 1] and e[1, 0] and not e[0, 0]  # next to the hole, but the hole itself has no return


def test_grazing_surfaces_lose_their_returns():
    depth, normals = flat(0.5, (120, 160))
    normals[:, 80:] = (1.0, 0.0, 0.0)  # seen edge-on: incidence 90 degrees at the image centre
    cos = incidence_cosine(normals, SMALL)
    assert cos[60, 40] == pytest.approx(1.0, abs=0.01)  # ray (-0.064, 0.001, 1): 3.7 degrees off the normal
    assert cos[60, 90] < 0.02
    out = noisy_depth(depth, normals, SMALL, np.random.default_rng(0))
    assert np.mean(out[:, 90:] == 0) > 0.95
    assert np.mean(out[:, :70] == 0) < 0.1


def test_crop_resolution_scales_the_noise_correlation_not_its_size():
    depth, normals = flat(0.5, (128, 128))
    crop_cam = CAM.crop(200, 150, 64, 128)  # a 64 px window shown at 128 px: twice the focal length
    out = noisy_depth(depth, normals, crop_cam, np.random.default_rng(0))
    valid = out > 0
    assert np.std(out[valid] - 0.5) == pytest.approx(MODEL.axial_sigma(0.5), rel=0.3)


def test_noisy_rgb_keeps_shape_changes_pixels_and_is_deterministic_for_a_seed():
    rgb = np.full((64, 64, 3), 128, np.uint8)
    rgb[:, 32:] = 30
    a = noisy_rgb(rgb, np.random.default_rng(4))
    b = noisy_rgb(rgb, np.random.default_rng(4))
    c = noisy_rgb(rgb, np.random.default_rng(5))
    assert a.shape == rgb.shape and a.dtype == np.uint8
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert 0.5 < np.abs(a.astype(int) - rgb).mean() < 60
    assert a[:, :16].mean() > a[:, 48:].mean() + 40  # the picture is still there


def test_fast_standard_normal_is_a_standard_normal_and_repeats_for_a_seed():
    from synth_data.sensor.d415 import standard_normal

    z = standard_normal(np.random.default_rng(0), (400, 500), fast=True)
    assert z.shape == (400, 500) and z.dtype == np.float32
    assert np.array_equal(z, standard_normal(np.random.default_rng(0), (400, 500), fast=True))
    # 200k draws: mean 0 +- 0.0022 (1 sigma), variance 1 +- 0.0032, 4.55 % beyond 2 sigma, 0.27 % beyond 3
    assert abs(z.mean()) < 0.01 and z.var() == pytest.approx(1.0, abs=0.015)
    assert np.mean(np.abs(z) > 2) == pytest.approx(0.0455, abs=0.003)
    assert np.mean(np.abs(z) > 3) == pytest.approx(0.0027, abs=0.0006)
    assert len(np.unique(z)) <= 65_536 and np.abs(z).max() == pytest.approx(4.325, abs=0.001)  # the table's ends


def test_noisy_rgb_applies_gain_and_gamma_level_by_level():
    # without blur and read noise, level k becomes 255 (k / 255 * gain)^gamma, rounded
    quiet = D415Model(blur_sigma_px=(0.0, 0.0), rgb_noise_sigma=0.0, white_balance=0.0, exposure_gain=(1.2, 1.2),
                      gamma=(0.9, 0.9))
    rgb = np.arange(256, dtype=np.uint8).reshape(16, 16, 1).repeat(3, axis=2)
    out = noisy_rgb(rgb, np.random.default_rng(0), quiet)
    expected = np.clip(np.round(255 * np.minimum(np.arange(256) / 255 * 1.2, 1.0) ** 0.9), 0, 255)
    assert np.abs(out[..., 0].reshape(-1).astype(int) - expected).max() <= 1
    assert out[0, 1, 0] == 2  # level 1: 255 * (1.2 / 255)^0.9 = 1.6 -> 2
