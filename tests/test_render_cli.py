"""synth_data/render.py as a user runs it: one clear error and exit code 2 per bad input, nothing half-written;
the preview sheet and a small data set when all is well."""

import json
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

from qgait.errors import run_cli
from synth_data.render import main

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "synth_data" / "render.py"

POINT_CLOUD_PLY = ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                   "property float z\nend_header\n0 0 0\n0.01 0 0\n0 0.02 0\n")


def bad_inputs(tmp: Path) -> dict[str, tuple[list[str], str]]:
    """Case name -> (arguments after --out, text the error line must contain)."""
    files = {
        "cloud.ply": POINT_CLOUD_PLY,
        "nan.obj": "v nan 0 0\nv 0.05 0 0\nv 0 0.05 0\nf 1 2 3\n",
        "zero.obj": "v 0.01 0 0\nv 0.01 0 0\nv 0.01 0 0\nf 1 2 3\n",
        "huge.obj": "v 0 0 0\nv 3 0 0\nv 0 1 0\nf 1 2 3\n",
        "unknown.toml": "[pairs]\ncrop_pixels = 64\n",
        "badtype.toml": "[pairs]\ncrop_px = \"big\"\n",
        "afile": "I am a file\n",
    }
    for name, text in files.items():
        (tmp / name).write_text(text)
    (tmp / "garbage.glb").write_bytes(bytes(range(256)) * 8)
    (tmp / "garbage.ply").write_bytes(bytes(range(256)) * 8)
    return {
        "missing file": (["--mesh", str(tmp / "nope.obj"), "--preview", "1"], "nope.obj"),
        "garbage glb": (["--mesh", str(tmp / "garbage.glb"), "--preview", "1"], "garbage.glb"),
        "garbage ply": (["--mesh", str(tmp / "garbage.ply"), "--preview", "1"], "garbage.ply"),
        "no faces": (["--mesh", str(tmp / "cloud.ply"), "--preview", "1"], "cloud.ply"),
        "nan vertices": (["--mesh", str(tmp / "nan.obj"), "--preview", "1"], "NaN"),
        "zero size": (["--mesh", str(tmp / "zero.obj"), "--preview", "1"], "zero size"),
        "implausible size": (["--mesh", str(tmp / "huge.obj"), "--preview", "1"], "extent is 3"),
        "bad units": (["--mesh", "cube", "--units", "inch", "--preview", "1"], "inch"),
        "negative scale": (["--mesh", str(tmp / "huge.obj"), "--scale", "-1", "--preview", "1"], "--scale -1"),
        "zero size flag": (["--mesh", "cube", "--size", "0", "--preview", "1"], "--size 0"),
        "non-number scale": (["--mesh", "cube", "--scale", "abc", "--preview", "1"], "abc"),
        "unknown config key": (["--mesh", "cube", "--config", str(tmp / "unknown.toml"), "--preview", "1"],
                               "crop_pixels"),
        "config value type": (["--mesh", "cube", "--config", str(tmp / "badtype.toml"), "--preview", "1"],
                              "crop_px"),
        "missing config": (["--mesh", "cube", "--config", str(tmp / "none.toml"), "--preview", "1"], "none.toml"),
        "nothing to do": (["--mesh", "cube"], "nothing to do"),
        "negative pairs": (["--mesh", "cube", "--pairs", "-3"], "--pairs -3"),
    }


NAMES = ["missing file", "garbage glb", "garbage ply", "no faces", "nan vertices", "zero size", "implausible size",
         "bad units", "negative scale", "zero size flag", "non-number scale", "unknown config key",
         "config value type", "missing config", "nothing to do", "negative pairs"]
ARGPARSE = {"bad units", "non-number scale"}  # refused by argparse itself (exit 2, usage line first)


def check_stderr(err: str, expect: str) -> None:
    lines = [ln for ln in err.splitlines() if "error:" in ln]
    assert len(lines) == 1, err
    assert expect in lines[0], lines[0]
    assert "Traceback" not in err


@pytest.mark.parametrize("name", [n for n in NAMES if n not in ARGPARSE])
def test_bad_input_in_process_gives_one_error_line_and_exit_2(tmp_path, capsys, name):
    args, expect = bad_inputs(tmp_path)[name]
    out = tmp_path / "out"
    assert run_cli(main, args + ["--out", str(out)]) == 2
    check_stderr(capsys.readouterr().err, expect)
    assert not out.exists()  # nothing written


def test_out_that_is_a_file_is_refused(tmp_path, capsys):
    f = tmp_path / "afile"
    f.write_text("keep me\n")
    assert run_cli(main, ["--mesh", "cube", "--preview", "1", "--out", str(f)]) == 2
    check_stderr(capsys.readouterr().err, str(f))
    assert f.read_text() == "keep me\n"


def test_a_refused_rerun_leaves_the_existing_folder_untouched(tmp_path, capsys):
    out = tmp_path / "data"
    assert run_cli(main, ["--mesh", "cube", "--pairs", "2", "--shard-size", "2", "--crop", "32", "--workers", "1",
                          "--quiet", "--out", str(out)]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert sorted(before) == ["metadata.json", "shard_00000.npz"]
    assert run_cli(main, ["--mesh", "cube", "--pairs", "2", "--shard-size", "2", "--crop", "32", "--workers", "1",
                          "--quiet", "--seed", "5", "--out", str(out)]) == 2
    check_stderr(capsys.readouterr().err, str(out))
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["seed"] == 0 and meta["pair_config"]["crop_px"] == 32 and len(meta["object"]["sha256"]) == 64


def run_script(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=120,
                          cwd=ROOT)


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_bad_input_as_a_script_gives_one_error_line_exit_2_and_no_output(tmp_path):
    cases = bad_inputs(tmp_path)
    for name in NAMES:
        args, expect = cases[name]
        out = tmp_path / f"out_{name.replace(' ', '_')}"
        proc = run_script(*args, "--out", str(out))
        assert proc.returncode == 2, (name, proc.stderr)
        check_stderr(proc.stderr, expect)
        assert not out.exists(), name
    proc = run_script("--mesh", "cube", "--preview", "1", "--out", str(tmp_path / "afile"))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and "afile" in proc.stderr


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_preview_writes_a_contact_sheet_of_the_expected_size(tmp_path):
    proc = run_script("--mesh", "cube", "--preview", "4", "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    img = cv2.imread(str(tmp_path / "preview.png"))
    # a 22 px header, then one row per pair of four 128 px tiles each with a 1 px frame
    assert img.shape == (22 + 4 * 130, 4 * 130, 3)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["preview.png", "preview_config.json"]  # no .partial
    config = json.loads((tmp_path / "preview_config.json").read_text())
    assert config["pairs"] == 4 and config["seed"] == 0 and config["pair_config"]["crop_px"] == 128


def test_preview_in_process_for_the_sphere_at_a_smaller_crop(tmp_path):
    assert run_cli(main, ["--mesh", "sphere", "--preview", "2", "--crop", "64", "--out", str(tmp_path)]) == 0
    img = cv2.imread(str(tmp_path / "preview.png"))
    assert img.shape == (22 + 2 * 130, 4 * 130, 3)  # tiles are shown at 128 px whatever the crop
    assert img[22:].std() > 10
