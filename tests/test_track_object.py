"""python -m tracking.run --object NAME: the shipped model folder of that name tracks a scene; the status goes out as
plain lines when the output is no terminal; --help and argument errors load no heavy library."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from qgait.errors import run_cli
from synth_data.render import main as render_main
from tracking import run as track

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("scene") / "cube"
    assert run_cli(render_main, ["--mesh", "cube", "--sequence", "--frames", "4", "--out", str(out), "--workers", "1",
                                 "--quiet"]) == 0
    return out


@pytest.mark.timeout(300)
def test_object_cube_finds_the_shipped_model_and_logs_plain_lines(scene, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # no models/ here: the installed package's models/cube
    monkeypatch.setattr(track, "LOG_EVERY_FRAMES", 2)
    out = tmp_path / "run"
    assert run_cli(track.main, ["--camera", "sim", "--scene", str(scene), "--object", "cube", "--frames", "4",
                                "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "\r" not in printed  # captured output is no terminal
    status = [line for line in printed.splitlines() if line.startswith("frame ")]
    assert len(status) == 2 and "tracking" in status[-1]
    config = json.loads((out / "run_config.json").read_text())
    assert config["model_card"]["object"] == "cube" and "render_mesh" in config["model_card"]
    assert len((out / "poses.csv").read_text().splitlines()) == 1 + 4


def test_an_unknown_object_is_one_error_line(scene, tmp_path, capsys):
    out = tmp_path / "run"
    assert run_cli(track.main, ["--camera", "sim", "--scene", str(scene), "--object", "teapot", "--out",
                                str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --object teapot") and not out.exists()


def test_neither_object_nor_model_is_one_error_line(scene, capsys):
    assert run_cli(track.main, ["--camera", "sim", "--scene", str(scene)]) == 2
    assert "--object NAME" in capsys.readouterr().err


def test_help_and_argument_errors_load_no_heavy_library():
    code = ("import sys\nfrom qgait.errors import run_cli\nfrom tracking.run import main\n"
            "for argv in (['--help'], ['--camera', 'sim', '--frames', 'x'], ['--camera', 'sim', '--object', 'nope']):\n"
            "    try:\n        run_cli(main, argv)\n    except SystemExit:\n        pass\n"
            "print([m for m in ('numpy', 'torch', 'trimesh', 'open3d', 'numba', 'cv2') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True).stdout
    assert out.strip().splitlines()[-1] == "[]"
