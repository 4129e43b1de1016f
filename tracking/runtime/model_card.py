"""Shipped tracker models: ``models/<object>/weights.pt`` plus ``card.json``, written and read back.

The card says what the weights were trained for (the mesh's sha256, units and scale, its diameter,
the crop size and normalizers, the sensor model) and how (training time and figures). Loading checks
that the mesh the user gives is the one the model was trained on.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import torch

from qgait.errors import InputError
from synth_data.objects.mesh import load_model
from synth_data.objects.model import ObjectModel
from tracking.runtime.network import NetConfig, TrackNet

CARD_NAME = "card.json"
WEIGHTS_NAME = "weights.pt"
CARD_FORMAT = "qgait-tracker/1"
ROTATION_GAIN_LEARNT = 0.2
"""A network has learnt rotation when its validation rotation error is at least this fraction below the
error of predicting no rotation at all."""


@dataclass
class TrackerModel:
    """A loaded tracker model: its network (eval mode), network config, object model and card."""

    net: TrackNet
    cfg: NetConfig
    model: ObjectModel
    card: dict
    folder: Path


def read_card(folder: str | Path) -> dict:
    """The model card of a model folder (InputError when missing or malformed)."""
    folder = Path(folder)
    path = folder / CARD_NAME
    if not path.is_file():
        raise InputError(f"{folder}: no {CARD_NAME}; give a model folder made by python -m tracking.train "
                         "(e.g. models/cube)")
    try:
        card = json.loads(path.read_text())
    except ValueError as exc:
        raise InputError(f"{path}: not valid JSON ({exc}); retrain or restore the file") from None
    for key in ("format", "mesh", "network"):
        if key not in card:
            raise InputError(f"{path}: missing entry {key!r}; this is not a qgait tracker card")
    return card


def resolve_mesh_source(source: str, folder: Path) -> str:
    """A usable path for a card's mesh source: builtin names as they are, files relative to the working
    directory, the model folder, or the repository root (the folder above ``models/``)."""
    if source.startswith("builtin:"):
        return source.split(":", 1)[1]
    above_models = folder.resolve().parents[1:2]  # empty for a folder just under the filesystem root
    candidates = [Path(source), folder / source, *(p / source for p in above_models)]
    for c in candidates:
        if c.is_file():
            return str(c)
    return source


def load_object_for_card(card: dict, folder: Path, mesh: str | None = None) -> ObjectModel:
    """The object model a card was trained on (or ``mesh`` if given), checked against the card's sha256."""
    spec = card["mesh"]
    source = mesh if mesh is not None else resolve_mesh_source(spec["source"], folder)
    model = load_model(source, units=spec.get("units_flag"), scale=spec.get("scale_flag"),
                       size=spec.get("size_flag"), symmetric=bool(spec.get("symmetric", False)))
    if model.sha256 != spec["sha256"]:
        raise InputError(f"{source}: this mesh's sha256 {model.sha256[:12]}... does not match the model card "
                         f"{folder / CARD_NAME} ({spec['sha256'][:12]}...); give the mesh the model was trained on "
                         "or train a model for this mesh")
    return model


def load_tracker_model(folder: str | Path, mesh: str | None = None) -> TrackerModel:
    """Read a model folder: card, object model (hash-checked) and network weights (CPU, eval mode)."""
    folder = Path(folder)
    card = read_card(folder)
    weights = folder / WEIGHTS_NAME
    if not weights.is_file():
        raise InputError(f"{weights}: weights missing; retrain with python -m tracking.train")
    cfg = NetConfig(**card["network"])
    net = TrackNet(cfg)
    try:
        state = torch.load(weights, map_location="cpu", weights_only=True)
        net.load_state_dict({k: v.float() for k, v in state.items()})
    except Exception as exc:
        raise InputError(f"{weights}: cannot load the weights ({type(exc).__name__}: {exc})") from None
    net.eval()
    return TrackerModel(net=net, cfg=cfg, model=load_object_for_card(card, folder, mesh), card=card, folder=folder)


def uncorrected_rotation_deg(max_rotation_deg: float) -> float:
    """Mean rotation (degrees) between the two poses of a training pair, which is the error of a network
    that predicts no rotation: the magnitude is |N(0, max)| truncated at max, whose mean is
    max * (phi(0) - phi(1)) / (Phi(1) - 1/2) = 0.4598 max."""
    phi = (1.0 - math.exp(-0.5)) / math.sqrt(2.0 * math.pi)  # phi(0) - phi(1)
    return max_rotation_deg * phi / (0.5 * math.erf(1.0 / math.sqrt(2.0)))


def rotation_learnt(card: dict) -> bool:
    """Whether the card's network predicts rotation: its held-out validation rotation error is at least
    ROTATION_GAIN_LEARNT below ``uncorrected_rotation_deg`` of its training range (True when the card
    does not say)."""
    val = card.get("training", {}).get("val_rot_deg")
    max_deg = card.get("pairs", {}).get("max_rotation_deg")
    if val is None or max_deg is None:
        return True
    return float(val) < (1.0 - ROTATION_GAIN_LEARNT) * uncorrected_rotation_deg(float(max_deg))
