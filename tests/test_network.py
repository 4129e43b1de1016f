"""tracking.runtime.network: output shapes, input encoding on a hand-made image, output scaling, size, determinism."""

import numpy as np
import pytest
import torch

from tracking.runtime.network import (
    DEPTH_CLIP,
    NetConfig,
    TrackNet,
    count_parameters,
    decode_output,
    encode_rgbd,
    encode_rgbd_tensor,
    inference_net,
)


@pytest.fixture(scope="module")
def net() -> TrackNet:
    torch.manual_seed(0)
    return TrackNet(NetConfig()).eval()


def random_inputs(n: int, size: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 4, size, size, generator=g) - 0.5, torch.rand(n, 4, size, size, generator=g) - 0.5


def test_output_shapes(net):
    ren, obs = random_inputs(3, NetConfig().crop_px)
    t, r = net(ren, obs)
    assert t.shape == (3, 3) and r.shape == (3, 3)
    assert t.dtype == torch.float32 and torch.isfinite(t).all() and torch.isfinite(r).all()


def test_other_crop_size_gives_same_shapes():
    net = TrackNet(NetConfig(crop_px=96)).eval()
    t, r = net(*random_inputs(2, 96))
    assert t.shape == (2, 3) and r.shape == (2, 3)


def test_encode_hand_made_2x2():
    rgb = np.array([[[0, 255, 51], [255, 0, 102]],
                    [[51, 51, 51], [204, 153, 0]]], np.uint8)
    # centre 0.50 m, diameter 0.10 m: 0.55 -> +0.5, 0.40 -> -1.0, 0.80 -> +3.0 clipped to +1.5, no return -> +1.5
    depth = np.array([[0.55, 0.40], [0.80, 0.0]], np.float32)
    x = encode_rgbd(rgb, depth, 0.5, 0.1)
    assert x.shape == (1, 4, 2, 2) and x.dtype == np.float32
    np.testing.assert_allclose(x[0, 0], [[-0.5, 0.5], [-0.3, 0.3]], atol=1e-6)  # red channel
    np.testing.assert_allclose(x[0, 1], [[0.5, -0.5], [-0.3, 0.1]], atol=1e-6)  # green
    np.testing.assert_allclose(x[0, 2], [[-0.3, -0.1], [-0.3, -0.5]], atol=1e-6)  # blue
    np.testing.assert_allclose(x[0, 3], [[0.5, -1.0], [DEPTH_CLIP, DEPTH_CLIP]], atol=1e-6)


def test_encode_clips_near_side_and_takes_per_crop_centres():
    rgb = np.zeros((2, 2, 2, 3), np.uint8)
    depth = np.full((2, 2, 2), 0.30, np.float32)
    depth[1] = 0.62
    x = encode_rgbd(rgb, depth, np.array([0.5, 0.6]), 0.1)
    assert x.shape == (2, 4, 2, 2)
    np.testing.assert_allclose(x[0, 3], -DEPTH_CLIP)  # (0.30 - 0.50) / 0.1 = -2 -> -1.5
    np.testing.assert_allclose(x[1, 3], 0.2, atol=1e-5)  # (0.62 - 0.60) / 0.1
    np.testing.assert_allclose(x[:, :3], -0.5)


def test_encode_treats_nan_depth_as_no_return():
    x = encode_rgbd(np.zeros((1, 2, 3), np.uint8), np.array([[np.nan, 0.5]], np.float32), 0.5, 0.1)
    np.testing.assert_allclose(x[0, 3], [[DEPTH_CLIP, 0.0]], atol=1e-6)


def test_decode_scales_by_training_ranges():
    cfg = NetConfig(max_translation_m=0.02, max_rotation_rad=np.radians(15.0))
    d_t, d_rot = decode_output(np.array([[1.0, -0.5, 0.0]]), np.array([[0.0, 1.0, -2.0]]), cfg)
    np.testing.assert_allclose(d_t, [[0.02, -0.01, 0.0]])
    np.testing.assert_allclose(np.degrees(d_rot), [[0.0, 15.0, -30.0]])


def test_parameter_count_is_cpu_sized(net):
    n = count_parameters(net)
    assert 50_000 < n < 1_000_000, n  # the published se(3)-TrackNet has about 13.5 M


def test_eval_mode_is_deterministic_and_batch_independent(net):
    ren, obs = random_inputs(4, NetConfig().crop_px, seed=3)
    with torch.inference_mode():
        t1, r1 = net(ren, obs)
        t2, r2 = net(ren, obs)
        t_one, r_one = net(ren[2:3], obs[2:3])  # batch norm uses running statistics: no dependence on the batch
    assert torch.equal(t1, t2) and torch.equal(r1, r2)
    torch.testing.assert_close(t_one[0], t1[2], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(r_one[0], r1[2], atol=1e-5, rtol=1e-4)


def test_branches_see_different_inputs(net):
    ren, obs = random_inputs(1, NetConfig().crop_px, seed=5)
    with torch.inference_mode():
        t_a, _ = net(ren, obs)
        t_b, _ = net(obs, ren)
    assert not torch.allclose(t_a, t_b)  # the rendered and observed inputs are not interchangeable


def test_the_inference_form_computes_what_the_module_does():
    """Batch norm folded into the convolutions, channels last, traced: the same outputs to float32 rounding, on
    a network whose batch-norm statistics are not the identity (else folding would change nothing)."""
    torch.manual_seed(1)
    net = TrackNet(NetConfig())
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
    net.eval()
    fast = inference_net(net)
    assert fast is not net  # the traced form, not the eager fallback
    ren, obs = random_inputs(1, NetConfig().crop_px, seed=4)
    with torch.inference_mode():
        want = net(ren, obs)
        got = fast(ren.contiguous(memory_format=torch.channels_last), obs.contiguous(memory_format=torch.channels_last))
    for a, b in zip(want, got, strict=True):
        torch.testing.assert_close(b, a, atol=1e-5, rtol=1e-5)


def test_the_channels_last_encoding_has_the_values_of_encode_rgbd():
    rng = np.random.default_rng(2)
    rgb = rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)
    depth = rng.uniform(0.3, 0.7, (16, 16)).astype(np.float32)
    depth[rng.random((16, 16)) < 0.2] = 0.0
    x = encode_rgbd_tensor(rgb, depth, 0.5, 0.08)
    assert x.shape == (1, 4, 16, 16) and x.is_contiguous(memory_format=torch.channels_last)
    np.testing.assert_array_equal(x.numpy(), encode_rgbd(rgb, depth, 0.5, 0.08))
