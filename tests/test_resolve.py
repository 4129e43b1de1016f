"""``--object NAME``: a model folder of that name first, then a builtin, then a mesh path; ``--model`` overrides."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from qgait.errors import InputError
from tracking.runtime.resolve import BUILTIN_NAMES, resolve_object, tracker_inputs

ROOT = Path(__file__).resolve().parents[1]


def test_builtin_names_are_the_procedural_builtins():
    from synth_data.objects.procedural import BUILTINS

    assert set(BUILTIN_NAMES) == set(BUILTINS)


@pytest.mark.parametrize("name", ["bunny", "duck", "truck", "cube", "sphere"])
def test_a_shipped_name_finds_its_model_folder_from_anywhere(name, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # no models/ here: the installed package's
    r = resolve_object(name)
    assert r.kind == "model" and r.mesh is None
    assert r.model_dir.resolve() == (ROOT / "models" / name).resolve()


def test_a_model_folder_in_the_working_directory_wins(tmp_path, monkeypatch):
    shutil.copytree(ROOT / "models" / "cube", tmp_path / "models" / "cube")
    monkeypatch.chdir(tmp_path)
    r = resolve_object("cube")
    assert r.kind == "model" and r.model_dir == Path("models") / "cube"


def test_a_builtin_without_a_model_folder(tmp_path, monkeypatch):
    r = resolve_object("sphere", roots=[tmp_path])
    assert (r.kind, r.model_dir, r.mesh) == ("builtin", None, "sphere")
    monkeypatch.setattr("tracking.runtime.resolve.model_roots", lambda: [tmp_path])
    with pytest.raises(InputError, match="tracking.train --mesh sphere"):
        tracker_inputs("sphere", None)


def test_a_mesh_path_finds_the_folder_trained_on_it(tmp_path):
    mesh = tmp_path / "widget.obj"
    mesh.write_text("v 0 0 0\nv 0.05 0 0\nv 0 0.05 0\nf 1 2 3\n")
    assert resolve_object(str(mesh), roots=[tmp_path / "models"]).model_dir is None
    folder = tmp_path / "models" / "widget"
    folder.mkdir(parents=True)
    import hashlib

    (folder / "card.json").write_text(json.dumps({"mesh": {"sha256": hashlib.sha256(mesh.read_bytes()).hexdigest()}}))
    r = resolve_object(str(mesh), roots=[tmp_path / "models"])
    assert (r.kind, r.model_dir, r.mesh) == ("mesh", folder, str(mesh))
    (folder / "card.json").write_text(json.dumps({"mesh": {"sha256": "0" * 64}}))  # trained on another mesh
    assert resolve_object(str(mesh), roots=[tmp_path / "models"]).model_dir is None


def test_a_folder_path_is_a_model_folder():
    r = resolve_object(str(ROOT / "models" / "duck"))
    assert r.kind == "model" and r.model_dir == ROOT / "models" / "duck"


def test_model_overrides_the_folder():
    assert tracker_inputs("bunny", "elsewhere/bunny") == (Path("elsewhere/bunny"), None)
    assert tracker_inputs(None, "models/cube") == (Path("models/cube"), None)


def test_an_unknown_name_says_where_it_looked(tmp_path):
    with pytest.raises(InputError, match="--object bunnny: no model folder"):
        resolve_object("bunnny", roots=[tmp_path])
    with pytest.raises(InputError, match="--object NAME"):
        tracker_inputs(None, None)


def test_resolving_imports_nothing_heavy():
    code = ("import sys; from tracking.runtime.resolve import resolve_object; resolve_object('bunny'); "
            "print([m for m in ('numpy', 'torch', 'trimesh', 'open3d') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "[]"
