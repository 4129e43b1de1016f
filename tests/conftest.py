"""Fixtures shared by the tracking tests."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from qgait.io import write_json
from synth_data.objects.mesh import load_model
from synth_data.training.pairs import PairConfig
from tracking.runtime.model_card import CARD_NAME, WEIGHTS_NAME, tie_weights
from tracking.runtime.network import NetConfig, TrackNet, count_parameters


def write_zero_motion_model(folder: Path) -> Path:
    """A cube model folder (weights.pt + card.json) whose network always answers 'no motion'."""
    from tracking.train import TrainConfig, model_card

    cube = load_model("cube")
    net_cfg = NetConfig()
    torch.manual_seed(0)
    net = TrackNet(net_cfg)
    for head in (net.head_t, net.head_r):
        torch.nn.init.zeros_(head[-1].weight)
        torch.nn.init.zeros_(head[-1].bias)
    folder.mkdir(parents=True, exist_ok=True)
    torch.save({k: v.half() if v.is_floating_point() else v for k, v in net.state_dict().items()},
               folder / WEIGHTS_NAME)
    pair_cfg = PairConfig(crop_px=net_cfg.crop_px)
    card = model_card(cube, {"units_flag": None, "scale_flag": None, "size_flag": None}, net_cfg, pair_cfg,
                      TrainConfig(epochs=0), {"note": "untrained, zero output layers (tests)"},
                      count_parameters(net))
    write_json(folder / CARD_NAME, tie_weights(card, folder / WEIGHTS_NAME))
    return folder


@pytest.fixture(scope="session")
def model_dir(tmp_path_factory) -> Path:
    """A zero-motion cube model (see write_zero_motion_model), made once per test session."""
    return write_zero_motion_model(tmp_path_factory.mktemp("models") / "cube")


@pytest.fixture(scope="session")
def cube():
    """The builtin cube model."""
    return load_model("cube")


@pytest.fixture(scope="session")
def samples(cube):
    """2500 surface samples (points, normals) of the cube, seed 0."""
    return cube.surface_samples(2500, seed=0)
