"""--device auto|cpu|cuda: which torch device each names, and the CPU's results unchanged by the device plumbing."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from qgait.errors import InputError
from tracking.runtime.network import resolve_device


def test_cpu_is_cpu_and_auto_follows_what_torch_sees(monkeypatch):
    assert resolve_device("cpu") == torch.device("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu")
    with pytest.raises(InputError, match="--device cuda: torch sees no CUDA device"):
        resolve_device("cuda")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device("auto") == torch.device("cuda") == resolve_device("cuda")


def test_an_unknown_device_is_refused():
    with pytest.raises(InputError, match="--device 'tpu'"):
        resolve_device("tpu")


@pytest.mark.timeout(300)
def test_tracker_on_auto_gives_the_cpu_estimates_on_a_machine_without_cuda(model_dir, cube):
    """The tracker's network step through .to(device) and back: the same poses as the default."""
    if torch.cuda.is_available():
        pytest.skip("auto means CUDA here; the CUDA results are compared in the README's measurements")
    from synth_data.renderer.raycast import Light, render
    from synth_data.sensor.intrinsics import D415_640x480
    from tracking.runtime.frame import Frame
    from tracking.runtime.icp import open3d_single_thread
    from tracking.runtime.tracker import Tracker, TrackerConfig

    T = np.eye(4)
    T[:3, 3] = (0.01, 0.0, 0.45)
    frames = []
    for k in range(3):
        T_k = T.copy()
        T_k[0, 3] += 0.002 * k
        r = render(cube, T_k, D415_640x480, light=Light(), nthreads=1)
        frames.append(Frame(index=k, t=k / 60, rgb=r.rgb, depth=r.depth, intrinsics=D415_640x480))
    poses = {}
    with open3d_single_thread():  # Open3D's parallel ICP sums differ run to run in the last bits
        for device in ("cpu", "auto"):
            tracker = Tracker(model_dir, cfg=TrackerConfig(device=device))
            tracker.init(frames[0], T)
            poses[device] = [tracker.update(f).T_cam_obj for f in frames[1:]]
    for a, b in zip(poses["cpu"], poses["auto"], strict=True):
        assert np.array_equal(a, b)
