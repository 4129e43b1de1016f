"""python -m tracking.train as a user runs it: a tiny run's outputs and model card, refusing to overwrite,
resuming with more epochs, and one-line errors for bad flags (exit code 2, nothing written)."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from qgait.errors import run_cli
from synth_data.objects.mesh import load_model
from tracking.runtime.model_card import load_tracker_model
from tracking.runtime.network import count_parameters
from tracking.train import TrainConfig, cosine_lr, main

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--mesh", "cube", "--epochs", "1", "--steps", "3", "--batch", "8", "--workers", "1", "--quiet"]


def train_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tracking.train", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=240)


def error_lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.strip()]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("train") / "cube"
    result = train_cli(*TINY, "--out", str(out))
    assert result.returncode == 0, result.stderr
    return out


def read_log(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_tiny_run_writes_weights_card_log_and_config(tiny):
    for name in ("weights.pt", "card.json", "train_log.csv", "train_config.json", "checkpoint.pt"):
        assert (tiny / name).is_file(), name
    assert not list(tiny.glob("*.partial"))
    assert (tiny / "weights.pt").stat().st_size < 10 * 2**20  # the 10 MB per shipped model
    card = json.loads((tiny / "card.json").read_text())
    cube = load_model("cube")
    assert card["format"] == "qgait-tracker/1" and card["object"] == "cube"
    assert card["mesh"]["sha256"] == cube.sha256 and card["mesh"]["units"] == "m"
    assert card["mesh"]["source"] == "builtin:cube"
    assert card["mesh"]["diameter_m"] == pytest.approx(0.05 * np.sqrt(3))  # the cube's space diagonal
    assert card["network"]["crop_px"] == 64 and card["pairs"]["crop_px"] == 64
    assert card["normalizers"]["translation_m"] == pytest.approx(0.02)
    assert card["normalizers"]["rotation_rad"] == pytest.approx(np.radians(15.0))
    assert card["sensor_model"]["baseline_m"] == pytest.approx(0.055)
    t = card["training"]
    assert (t["epochs"], t["steps_per_epoch"], t["batch"]) == (1, 3, 8)
    assert t["pairs_seen"] == 24 and t["training_time_s"] > 0
    for key in ("final_train_loss", "val_loss", "val_trans_mm", "val_rot_deg"):
        assert np.isfinite(t[key]) and t[key] > 0, key
    config = json.loads((tiny / "train_config.json").read_text())
    assert config["train"]["epochs"] == 1 and config["mesh"]["sha256"] == cube.sha256
    rows = read_log(tiny / "train_log.csv")
    assert len(rows) == 1 and rows[0]["epoch"] == "1"
    assert {"train_loss", "val_loss", "val_trans_mm", "val_rot_deg", "lr", "elapsed_s"} <= set(rows[0])
    # the weights load back as the card says, hash-checked
    tm = load_tracker_model(tiny)
    assert count_parameters(tm.net) == card["parameters"] and not tm.net.training


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_rerun_into_the_same_folder_is_refused(tiny):
    before = {p.name: p.stat().st_mtime_ns for p in tiny.iterdir()}
    result = train_cli(*TINY, "--out", str(tiny))
    assert result.returncode == 2
    lines = error_lines(result.stderr)
    assert len(lines) == 1 and lines[0].startswith("error: ") and "--resume" in lines[0] and str(tiny) in lines[0]
    assert {p.name: p.stat().st_mtime_ns for p in tiny.iterdir()} == before


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_resume_with_more_epochs_continues(tiny, tmp_path):
    out = tmp_path / "cube"
    shutil.copytree(tiny, out)
    first = read_log(out / "train_log.csv")
    args = list(TINY)
    args[args.index("--epochs") + 1] = "3"
    result = train_cli(*args, "--out", str(out), "--resume")
    assert result.returncode == 0, result.stderr
    rows = read_log(out / "train_log.csv")
    assert len(rows) == 3 and rows[0] == first[0] and rows[1]["epoch"] == "2"
    assert float(rows[1]["elapsed_s"]) > float(rows[0]["elapsed_s"])
    # the first run annealed to lr_min; the extended run follows the cosine of its new length (2 of 3 epochs
    # done: a quarter of the way back up), not the old curve's floor
    cfg = TrainConfig()
    assert float(rows[0]["lr"]) == pytest.approx(cfg.lr_min)
    assert float(rows[1]["lr"]) == pytest.approx(cosine_lr(6, 9, cfg.lr, cfg.lr_min), rel=1e-6)
    assert float(rows[1]["lr"]) > 10 * cfg.lr_min
    card = json.loads((out / "card.json").read_text())
    assert card["training"]["epochs"] == 3 and card["training"]["pairs_seen"] == 72


def test_cosine_schedule_ends():
    assert cosine_lr(0, 100, 1e-3, 1e-5) == pytest.approx(1e-3)
    assert cosine_lr(50, 100, 1e-3, 1e-5) == pytest.approx(0.5 * (1e-3 + 1e-5))
    assert cosine_lr(100, 100, 1e-3, 1e-5) == pytest.approx(1e-5) == cosine_lr(250, 100, 1e-3, 1e-5)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_resume_with_other_flags_is_refused(tiny, tmp_path):
    out = tmp_path / "cube"
    shutil.copytree(tiny, out)
    args = list(TINY)
    args[args.index("--batch") + 1] = "16"
    result = train_cli(*args, "--out", str(out), "--resume")
    assert result.returncode == 2
    lines = error_lines(result.stderr)
    assert len(lines) == 1 and "another configuration" in lines[0]


# ------------------------------------------------------------------------------ bad flags (fast, in process)

def bad_cases(tmp: Path) -> dict[str, tuple[list[str], str]]:
    (tmp / "afile").write_text("not a folder\n")
    (tmp / "empty").mkdir()
    return {
        "zero epochs": (["--mesh", "cube", "--epochs", "0"], "--epochs 0"),
        "negative steps": (["--mesh", "cube", "--steps", "-2"], "--steps -2"),
        "zero batch": (["--mesh", "cube", "--batch", "0"], "--batch 0"),
        "negative lr": (["--mesh", "cube", "--lr", "-1"], "--lr -1"),
        "crop not a multiple of 16": (["--mesh", "cube", "--crop", "50"], "--crop 50"),
        "missing data folder": (["--mesh", "cube", "--data", str(tmp / "nodata")], "nodata"),
        "data folder without metadata": (["--mesh", "cube", "--data", str(tmp / "empty")], "metadata.json"),
        "missing mesh": (["--mesh", str(tmp / "nope.obj")], "nope.obj"),
        "resume without checkpoint": (["--mesh", "cube", "--resume"], "no checkpoint"),
    }


NAMES = ["zero epochs", "negative steps", "zero batch", "negative lr", "crop not a multiple of 16",
         "missing data folder", "data folder without metadata", "missing mesh", "resume without checkpoint"]


@pytest.mark.timeout(120)
@pytest.mark.parametrize("name", NAMES)
def test_bad_flags_exit_2_with_one_line(name, tmp_path, capsys):
    args, expected = bad_cases(tmp_path)[name]
    out = tmp_path / "model"
    assert run_cli(main, [*args, "--out", str(out), "--quiet"]) == 2
    lines = error_lines(capsys.readouterr().err)
    assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0], lines
    assert not out.exists() or not any(out.iterdir())  # nothing written


def test_out_that_is_a_file_is_refused(tmp_path, capsys):
    target = tmp_path / "afile"
    target.write_text("keep me\n")
    assert run_cli(main, ["--mesh", "cube", "--out", str(target), "--quiet"]) == 2
    assert "not a folder" in capsys.readouterr().err
    assert target.read_text() == "keep me\n"


def test_unknown_or_malformed_flags_exit_2(tmp_path):
    for args in (["--mesh", "cube", "--out", str(tmp_path), "--epochs", "many"],
                 ["--mesh", "cube", "--out", str(tmp_path), "--colour", "red"],
                 ["--out", str(tmp_path)]):
        with pytest.raises(SystemExit) as info:
            main(args)
        assert info.value.code == 2


# -------------------------------------------------------------------------- defaults: the card's commands as typed

TETRA_OBJ = "v 0 0 0\nv 0.05 0 0\nv 0 0.05 0\nv 0 0 0.05\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"


@pytest.mark.timeout(300)
def test_only_mesh_trains_into_models_stem_from_data_stem(tmp_path, monkeypatch, capsys):
    """`render.py --mesh tetra.obj` then `tracking.train --mesh tetra.obj`: the data set in data/tetra is found,
    the model goes to models/tetra with its render mesh, and that folder loads copied where the mesh is not."""
    from synth_data.render import main as render_main

    (tmp_path / "tetra.obj").write_text(TETRA_OBJ)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("QGAIT_STANDARD_PAIRS", "12")
    assert run_cli(render_main, ["--mesh", "tetra.obj", "--preview", "0", "--pairs", "12", "--crop", "64",
                                 "--quiet"]) == 0
    assert run_cli(main, ["--mesh", "tetra.obj", "--epochs", "1", "--steps", "2", "--batch", "4", "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "from data/tetra (pair shards) on cpu" in printed and "models/tetra" in printed
    out = tmp_path / "models" / "tetra"
    assert json.loads((out / "train_config.json").read_text())["data"] == "data/tetra"
    card = json.loads((out / "card.json").read_text())
    assert card["render_mesh"]["file"] == "render_mesh.ply" and card["render_mesh"]["faces"] == 4
    # trained from shards: the card records the data set's pairs (render.py's plain D415 configuration, whose
    # observed crops are rendered at the crop's size: the bilinear scheme), not the on-the-fly defaults
    meta = json.loads((tmp_path / "data" / "tetra" / "metadata.json").read_text())
    assert card["pairs"] == meta["pair_config"] and card["crop"]["scheme"] == "bilinear"
    elsewhere = tmp_path / "far" / "tetra"
    shutil.copytree(out, elsewhere)
    (tmp_path / "tetra.obj").unlink()  # the source mesh is gone: the folder's own mesh serves
    tm = load_tracker_model(elsewhere)
    assert tm.model.sha256 == card["mesh"]["sha256"] and tm.model.extents.max() == pytest.approx(0.05)


def test_a_finished_model_in_the_default_folder_is_not_overwritten(tmp_path, monkeypatch, capsys):
    shutil.copytree(ROOT / "models" / "cube", tmp_path / "models" / "cube")
    monkeypatch.chdir(tmp_path)
    before = {p.name: p.read_bytes() for p in (tmp_path / "models" / "cube").iterdir()}
    assert run_cli(main, ["--mesh", "cube", "--quiet"]) == 2
    lines = error_lines(capsys.readouterr().err)
    assert len(lines) == 1 and "models/cube: holds a trained model" in lines[0] and "--out" in lines[0]
    assert {p.name: p.read_bytes() for p in (tmp_path / "models" / "cube").iterdir()} == before


def test_device_cuda_without_a_gpu_is_one_error(tmp_path, capsys):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    assert run_cli(main, ["--mesh", "cube", "--device", "cuda", "--out", str(tmp_path / "m"), "--quiet"]) == 2
    lines = error_lines(capsys.readouterr().err)
    assert len(lines) == 1 and "--device cuda" in lines[0]
    assert not (tmp_path / "m").exists()


def test_help_and_argument_errors_load_no_heavy_library():
    code = ("import sys\nfrom tracking.train import main\n"
            "for argv in (['--help'], ['--mesh', 'cube', '--epochs', 'x'], ['--mesh', 'nope.obj']):\n"
            "    try:\n        main(argv)\n    except BaseException:\n        pass\n"
            "print([m for m in ('numpy', 'torch', 'trimesh', 'open3d', 'numba', 'cv2') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True).stdout
    assert out.strip().splitlines()[-1] == "[]"
