"""The pose-tracking network: se(3)-TrackNet's idea (Wen et al., IROS 2020), sized for a 2-core CPU.

Two RGB-D branches, one for the rendering at the previous pose A and one for the observed crop, are
fused by concatenation (early, at half resolution) and reduced to two heads: the relative translation
and the axis-angle rotation of the observed pose B with respect to A (camera frame), each normalized
by its training range so the targets lie in [-1, 1]. Inputs are crops of ``crop_px`` pixels; depth
enters relative to the object's depth at pose A, in units of the object's diameter.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

DEPTH_CLIP = 1.5
"""Normalized depth is clipped to +-DEPTH_CLIP object diameters; missing depth is set to +DEPTH_CLIP."""


@dataclass(frozen=True)
class NetConfig:
    """Network size and input normalization. Crop in pixels; ranges in metres and radians."""

    crop_px: int = 64
    width: int = 16  # channels of the first branch layer; later layers are multiples of it
    hidden: int = 256
    max_translation_m: float = 0.02
    max_rotation_rad: float = float(np.radians(15.0))

    def to_dict(self) -> dict:
        """JSON-able form (stored in the model card)."""
        return asdict(self)


def _conv(c_in: int, c_out: int, stride: int) -> nn.Sequential:
    """3x3 convolution, batch norm, ReLU."""
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))


class TrackNet(nn.Module):
    """Maps (rendered A, observed B) RGB-D crops, each (N, 4, S, S), to normalized (d_t, d_rot), each (N, 3).

    Each branch is one strided convolution; the branches are fused at half resolution so that the
    following layers compare the two images pixel by pixel (as DeepIM's early fusion does), which
    learns rotation far faster on a CPU budget than fusing late.
    """

    def __init__(self, cfg: NetConfig = NetConfig()):
        super().__init__()
        self.cfg = cfg
        w = cfg.width
        self.render_branch = _conv(4, w, 2)
        self.observed_branch = _conv(4, w, 2)
        self.fused = nn.Sequential(_conv(2 * w, 2 * w, 1), _conv(2 * w, 4 * w, 2), _conv(4 * w, 4 * w, 1),
                                   _conv(4 * w, 8 * w, 2), _conv(8 * w, 8 * w, 2))
        self.pool = nn.AdaptiveAvgPool2d(2)
        flat = 8 * w * 4
        self.head_t = nn.Sequential(nn.Linear(flat, cfg.hidden), nn.ReLU(inplace=True), nn.Linear(cfg.hidden, 3))
        self.head_r = nn.Sequential(nn.Linear(flat, cfg.hidden), nn.ReLU(inplace=True), nn.Linear(cfg.hidden, 3))

    def forward(self, rendered: torch.Tensor, observed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalized translation and rotation of B relative to A."""
        f = torch.cat([self.render_branch(rendered), self.observed_branch(observed)], dim=1)
        f = torch.flatten(self.pool(self.fused(f)), 1)
        return self.head_t(f), self.head_r(f)


def inference_net(net: TrackNet, device: torch.device | str = "cpu") -> torch.nn.Module:
    """The network in its fast inference form: batch norm folded into the convolutions (torch.fx), weights and
    activations in channels-last layout, traced and frozen by TorchScript. It computes the same function
    (to float32 rounding, about 1e-7 of the outputs) on inputs of the training crop size, 3-4 times faster than
    the eager module on one CPU thread, where most of the eager time is per-layer Python dispatch.
    Falls back to the eager module in eval mode when tracing fails (it is checked against it on a random pair)."""
    import copy

    from torch.fx.experimental.optimization import fuse

    net = net.eval()
    s = net.cfg.crop_px
    gen = torch.Generator().manual_seed(0)
    x = [torch.randn(1, 4, s, s, generator=gen).to(device).contiguous(memory_format=torch.channels_last)
         for _ in range(2)]
    try:
        with torch.inference_mode(False), torch.no_grad():
            fused = fuse(copy.deepcopy(net)).to(memory_format=torch.channels_last)
            fast = torch.jit.freeze(torch.jit.trace(fused, x))
            want, got = net(*x), fast(*x)
        if all(torch.allclose(a, b, atol=1e-4, rtol=1e-4) for a, b in zip(want, got, strict=True)):
            return fast
    except (RuntimeError, TypeError):  # an operator TorchScript or fx cannot take: the eager module does
        pass
    return net


def encode_rgbd(rgb: np.ndarray, depth: np.ndarray, depth_centre: np.ndarray | float,
                diameter: float) -> np.ndarray:
    """Network input (N, 4, S, S) float32 from RGB (N, S, S, 3) uint8 and depth (N, S, S) metres.

    Colour becomes [-0.5, 0.5]; depth becomes (z - depth_centre) / diameter, clipped to +-DEPTH_CLIP,
    with no-return pixels at +DEPTH_CLIP. ``depth_centre`` (metres) is per crop (N,) or one value.
    """
    rgb = np.asarray(rgb)
    if rgb.ndim == 3:
        rgb, depth = rgb[None], np.asarray(depth)[None]
    centre = np.asarray(depth_centre, np.float32).reshape(-1, 1, 1)
    d = (np.asarray(depth, np.float32) - centre) / np.float32(diameter)
    d = np.where(depth > 0, np.clip(d, -DEPTH_CLIP, DEPTH_CLIP), DEPTH_CLIP).astype(np.float32)
    out = np.empty((rgb.shape[0], 4) + rgb.shape[1:3], np.float32)
    out[:, :3] = rgb.transpose(0, 3, 1, 2).astype(np.float32) * (1.0 / 255.0) - 0.5
    out[:, 3] = d
    return out


def encode_rgbd_tensor(rgb: np.ndarray, depth: np.ndarray, depth_centre: float, diameter: float,
                       device: torch.device | str = "cpu") -> torch.Tensor:
    """One crop's network input as a (1, 4, S, S) channels-last float32 tensor on ``device``: the values of
    ``encode_rgbd`` (RGB (S, S, 3) uint8, depth (S, S) metres), written pixel-major so that no transpose is
    copied (what ``inference_net`` takes fastest)."""
    s0, s1 = depth.shape
    out = np.empty((1, s0, s1, 4), np.float32)
    np.multiply(rgb, np.float32(1.0 / 255.0), out=out[0, :, :, :3], casting="unsafe")
    out[0, :, :, :3] -= np.float32(0.5)
    d = (depth.astype(np.float32) - np.float32(depth_centre)) / np.float32(diameter)
    out[0, :, :, 3] = np.where(depth > 0, np.clip(d, -DEPTH_CLIP, DEPTH_CLIP), DEPTH_CLIP)
    return torch.from_numpy(out).permute(0, 3, 1, 2).to(device)


def decode_output(t_norm: np.ndarray, r_norm: np.ndarray, cfg: NetConfig) -> tuple[np.ndarray, np.ndarray]:
    """Network outputs back to a translation (metres) and a rotation vector (radians), each (N, 3)."""
    return np.asarray(t_norm) * cfg.max_translation_m, np.asarray(r_norm) * cfg.max_rotation_rad


DEVICES = ("auto", "cpu", "cuda")
"""The ``--device`` choices: auto is CUDA when torch sees a CUDA device, else the CPU."""


def resolve_device(name: str = "cpu") -> torch.device:
    """The torch device for a ``--device`` value (InputError for cuda when torch sees no CUDA device)."""
    from qgait.errors import InputError

    if name not in DEVICES:
        raise InputError(f"--device {name!r}: use one of {', '.join(DEVICES)}")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda: torch sees no CUDA device (a CPU-only torch build, or no GPU); "
                         "use --device cpu or auto")
    return torch.device(name)


def count_parameters(net: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in net.parameters() if p.requires_grad)
