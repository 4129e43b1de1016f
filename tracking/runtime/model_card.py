"""Shipped tracker models: ``models/<object>/`` with ``weights.pt``, ``card.json`` and the render mesh, written and
read back.

The card says what the weights were trained for (the mesh's sha256, units and scale, its diameter,
the crop size and normalizers, the sensor model), how (training time and figures), and which weights it
describes: ``card["weights"]`` records the weights file's sha256 (``tie_weights``). Loading checks that the
weights are the ones the card names (a card from another model folder beside these weights is refused), and
that the mesh the user gives is the one the model was trained on. A card that records no weights hash (made
before the record existed) is loaded on the network's own checks alone.

A model folder is self-contained: it carries the mesh the tracker renders (``render_mesh.ply`` and its textures, see
synth_data.objects.render_mesh: metres, the source's model frame), whose sha256 the card records beside the
source mesh's, so the folder works copied anywhere. Loading checks the stored mesh against its hashes; a mesh
the user gives instead (``mesh=``) is checked against the source's sha256. A card without a render mesh (an
older folder) falls back to its source path.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import torch

from qgait import validate
from qgait.errors import InputError
from qgait.io import write_json
from synth_data.objects.mesh import file_sha256, load_model
from synth_data.objects.model import ObjectModel
from synth_data.objects.render_mesh import RENDER_MESH_NAME, read_render_mesh, write_render_mesh
from tracking.runtime.frame import CROP_SCHEMES, LEGACY_SCHEME
from tracking.runtime.network import NetConfig, TrackNet, resolve_device
from tracking.runtime.resolve import CARD_NAME, WEIGHTS_NAME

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

    @property
    def crop_scheme(self) -> str:
        """How the network's crops are resampled (tracking.runtime.frame.CROP_SCHEMES): the card's ``crop``
        entry, ``bilinear`` for a card without one (models trained before the schemes had names)."""
        return crop_scheme(self.card)


def crop_scheme(card: dict) -> str:
    """The crop resampling scheme a card's network was trained with (``bilinear`` when the card names none)."""
    return card.get("crop", {}).get("scheme", LEGACY_SCHEME)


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
    if not isinstance(card, dict):
        raise InputError(f"{path}: not a model card (a JSON table is expected); retrain or restore the file")
    for key in ("format", "mesh", "network"):
        if key not in card:
            raise InputError(f"{path}: missing entry {key!r}; this is not a qgait tracker card")
    scheme = card.get("crop", {}).get("scheme", LEGACY_SCHEME) if isinstance(card.get("crop", {}), dict) else None
    if scheme not in CROP_SCHEMES:
        raise InputError(f"{path}: the crop scheme {scheme!r} is not one of {', '.join(CROP_SCHEMES)}; "
                         "retrain or restore the card")
    return card


def tie_weights(card: dict, weights: str | Path) -> dict:
    """``card`` with ``card["weights"]`` naming the weights file and recording its sha256 (what loading checks)."""
    weights = Path(weights)
    return {**card, "weights": {"file": weights.name, "sha256": validate.sha256_file(weights)}}


def check_weights(card: dict, folder: Path) -> Path:
    """The folder's weights file, checked against the sha256 its card records (InputError naming both)."""
    weights = validate.input_file(folder / WEIGHTS_NAME, "weights file",
                                  "retrain with python -m tracking.train or restore the file")
    record = card.get("weights")
    if record is None:
        return weights
    if not isinstance(record, dict) or not isinstance(record.get("sha256"), str):
        raise InputError(f"{folder / CARD_NAME}: the 'weights' entry must record the weights' sha256; "
                         "retrain or restore the card")
    validate.check_sha256(weights, record["sha256"], folder / CARD_NAME,
                          "the card and the weights must come from the same training run: restore both from one "
                          "model folder, or write them again with python -m tracking.train --export")
    return weights


def check_scene_object(card: dict, folder: Path, scene_dir: str | Path) -> None:
    """InputError when the scene's sequence (synth_data.bop.sequence's sequence_meta.json) was rendered from another
    mesh than the card's; scenes without that record (downloaded BOP data) are not checked."""
    import json

    from synth_data.bop.scene import scene_folder

    try:
        meta_path = scene_folder(scene_dir) / "sequence_meta.json"
        obj = json.loads(meta_path.read_text()).get("object", {}) if meta_path.is_file() else {}
    except (InputError, OSError, ValueError, AttributeError):
        return  # the scene's own reader names what is wrong with it
    scene_sha, card_sha = obj.get("sha256"), card.get("mesh", {}).get("sha256")
    if scene_sha and card_sha and scene_sha != card_sha:
        raise InputError(f"{scene_dir}: the scene shows {obj.get('name', 'another object')} (mesh sha256 "
                         f"{scene_sha[:12]}...), but the model {folder} was trained on {card.get('object')} "
                         f"({card_sha[:12]}...); give the model of the scene's object")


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


def render_mesh_entry(model: ObjectModel, folder: Path) -> dict:
    """Write ``model`` as the folder's render mesh; returns the card's ``render_mesh`` entry (file names and
    sha256s, sizes)."""
    paths = write_render_mesh(model, folder)
    ply = paths[-1]
    return {"file": ply.name, "sha256": file_sha256(ply),
            "textures": {p.name: file_sha256(p) for p in paths[:-1]},
            "vertices": len(model.vertices), "faces": len(model.faces), "decimated": False, "units": "m",
            "frame": "the source mesh's model frame (not recentred or reoriented)"}


def store_render_mesh(folder: str | Path, mesh: str | None = None) -> dict:
    """Add the render mesh to a model folder whose card has none (loaded from the card's source, or ``mesh``,
    hash-checked) and record it in the card; returns the updated card."""
    folder = Path(folder)
    card = read_card(folder)
    model = load_object_for_card({**card, "render_mesh": None}, folder, mesh)
    card["render_mesh"] = render_mesh_entry(model, folder)
    write_json(folder / CARD_NAME, card)
    return card


def _read_stored_mesh(card: dict, folder: Path) -> ObjectModel:
    """The render mesh stored in a model folder, checked against the card's sha256s."""
    entry = card["render_mesh"]
    files = {entry.get("file", RENDER_MESH_NAME): entry.get("sha256"), **entry.get("textures", {})}
    for name, sha in files.items():
        path = folder / name
        if not path.is_file():
            raise InputError(f"{path}: the model's render mesh is missing; copy the whole model folder "
                             f"(card.json names {', '.join(files)})")
        if file_sha256(path) != sha:
            raise InputError(f"{path}: its sha256 does not match {folder / CARD_NAME}; restore the model folder "
                             "or retrain the model")
    model = read_render_mesh(folder / entry.get("file", RENDER_MESH_NAME))
    spec = card["mesh"]
    model.sha256 = spec["sha256"]  # the object's identity stays the source mesh's (data sets, scenes name it)
    model.units, model.scale = spec.get("units", "m"), float(spec.get("scale", 1.0))
    model.symmetric = bool(spec.get("symmetric", False))
    model.info = {**model.info, "mesh_source": spec.get("source")}
    return model


def load_object_for_card(card: dict, folder: Path, mesh: str | None = None) -> ObjectModel:
    """The object model a card was trained on: the folder's stored render mesh (hash-checked), else ``mesh`` if
    given or the card's source mesh, checked against the card's sha256."""
    spec = card["mesh"]
    if mesh is None and card.get("render_mesh"):
        return _read_stored_mesh(card, folder)
    source = mesh if mesh is not None else resolve_mesh_source(spec["source"], folder)
    model = load_model(source, units=spec.get("units_flag"), scale=spec.get("scale_flag"),
                       size=spec.get("size_flag"), symmetric=bool(spec.get("symmetric", False)))
    if model.sha256 != spec["sha256"]:
        raise InputError(f"{source}: this mesh's sha256 {model.sha256[:12]}... does not match the model card "
                         f"{folder / CARD_NAME} ({spec['sha256'][:12]}...); give the mesh the model was trained on "
                         "or train a model for this mesh")
    return model


def load_tracker_model(folder: str | Path, mesh: str | None = None, device: str = "cpu") -> TrackerModel:
    """Read a model folder: card, object model (hash-checked) and network weights (eval mode, on ``device``:
    cpu, cuda or auto, see tracking.runtime.network.resolve_device)."""
    folder = Path(folder)
    card = read_card(folder)
    weights = check_weights(card, folder)
    try:
        cfg = NetConfig(**card["network"])
    except (TypeError, ValueError) as exc:
        raise InputError(f"{folder / CARD_NAME}: the 'network' entry does not describe a TrackNet "
                         f"({validate_message(exc)}); retrain or restore the card") from None
    net = TrackNet(cfg)
    try:
        state = torch.load(weights, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types (and long advice) for a file that is not its own
        raise InputError(f"{weights}: not a weights file torch can read ({type(exc).__name__}); retrain with "
                         "python -m tracking.train or restore the file") from None
    try:
        net.load_state_dict({k: v.float() for k, v in state.items()})
    except Exception as exc:
        raise InputError(f"{weights}: the weights do not fit the network {folder / CARD_NAME} describes "
                         f"({type(exc).__name__}); give the card and weights of one model folder") from None
    net.to(resolve_device(device)).eval()
    return TrackerModel(net=net, cfg=cfg, model=load_object_for_card(card, folder, mesh), card=card, folder=folder)


def validate_message(exc: BaseException) -> str:
    """The first line of an exception's message (library messages can run to many lines)."""
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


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
