"""``--object NAME``: which tracker model folder and which mesh a name means.

In this order, the first that exists wins:

1. a model folder: NAME itself when it is a folder holding card.json, else ``models/NAME`` under the working
   directory, else under the installed ``models`` package (the shipped trackers: bunny, cube, duck, sphere, truck);
2. a builtin object (cube, sphere);
3. a mesh file. Its model folder, if one was trained, is ``models/<file name without extension>`` (where
   ``python -m tracking.train --mesh FILE`` writes by default), used when its card names this file's sha256.

``--model DIR`` still overrides the folder. A model folder carries its own render mesh, so the tracker needs no
mesh for it (``mesh`` None); for a mesh file the tracker is given the file, checked against the card.
Light on purpose (no numpy, no torch): CLIs resolve names right after parsing their arguments.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

from qgait.errors import InputError

CARD_NAME = "card.json"
"""A model folder's card (tracking.runtime.model_card reads and writes it)."""
WEIGHTS_NAME = "weights.pt"
"""A model folder's network weights."""
BUILTIN_NAMES = ("cube", "sphere")  # = synth_data.objects.procedural.BUILTINS (checked by a test)


@dataclass(frozen=True)
class ResolvedObject:
    """What a name resolved to: ``kind`` is model, builtin or mesh; ``model_dir`` the tracker's model folder
    (None when none was found); ``mesh`` the builtin name or mesh path to give the tracker (None: the model
    folder's own)."""

    name: str
    kind: str
    model_dir: Path | None
    mesh: str | None


def model_roots() -> list[Path]:
    """Where model folders are looked for: ``models/`` in the working directory, then the installed package's."""
    import models

    roots = [Path("models"), Path(models.__file__).resolve().parent]
    unique: list[Path] = []
    for root in roots:
        if not any(root.resolve() == u.resolve() for u in unique):
            unique.append(root)
    return unique


def _is_model_dir(path: Path) -> bool:
    return (path / CARD_NAME).is_file()


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _card_sha(folder: Path) -> str | None:
    try:
        return json.loads((folder / CARD_NAME).read_text())["mesh"]["sha256"]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def resolve_object(name: str, roots: list[Path] | None = None) -> ResolvedObject:
    """Resolve ``--object NAME`` (see the module docstring); InputError when it names nothing."""
    roots = model_roots() if roots is None else roots
    path = Path(name)
    if _is_model_dir(path):
        return ResolvedObject(name, "model", path, None)
    if path.name == name:  # a plain name, not a path: a model folder of that name
        for root in roots:
            if _is_model_dir(root / name):
                return ResolvedObject(name, "model", root / name, None)
    if name in BUILTIN_NAMES:
        return ResolvedObject(name, "builtin", None, name)
    if path.is_file():
        sha = _sha256(path)
        for root in roots:
            folder = root / path.stem
            if _is_model_dir(folder) and _card_sha(folder) == sha:
                return ResolvedObject(name, "mesh", folder, str(path))
        return ResolvedObject(name, "mesh", None, str(path))
    looked = ", ".join(str(r / name) for r in roots)
    raise InputError(f"--object {name}: no model folder ({looked}), not a builtin ({', '.join(BUILTIN_NAMES)}) "
                     "and no such mesh file; give a model name (ls models/), a builtin or a mesh path")


def tracker_inputs(obj: str | None, model: str | Path | None) -> tuple[Path, str | None]:
    """The model folder and mesh for a tracker from ``--object`` and ``--model`` (which overrides the folder);
    InputError when neither gives a model folder."""
    resolved = resolve_object(obj) if obj else None
    if model is not None:
        mesh = resolved.mesh if resolved is not None and resolved.kind != "model" else None
        return Path(model), mesh
    if resolved is None:
        raise InputError("give --object NAME (e.g. --object bunny) or --model DIR")
    if resolved.model_dir is None:
        stem = Path(resolved.name).stem
        raise InputError(f"--object {obj}: no trained tracker for this {resolved.kind}; train one with "
                         f"`python -m tracking.train --mesh {obj}` (writes models/{stem}) or give --model DIR")
    return resolved.model_dir, resolved.mesh
