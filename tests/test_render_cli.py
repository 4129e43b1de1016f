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
        "nothing to do": (["--mesh", "cube", "--pairs", "0"], "nothing to do"),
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


TETRA_OBJ = "v 0 0 0\nv 0.05 0 0\nv 0 0.05 0\nv 0 0 0.05\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"


def test_only_mesh_makes_the_standard_set_in_data_stem_preview_first_and_resumes(tmp_path, monkeypatch, capsys):
    """`render.py --mesh tetra.obj` as typed: data/tetra/ with the preview and the standard set (its size cut to 3
    pairs by the environment variable), at the network's crop; a rerun keeps what is there."""
    from synth_data.render import PREVIEW_PAIRS, STANDARD_CROP_PX, STANDARD_PAIRS_ENV
    from tracking.runtime.network import NetConfig

    assert NetConfig().crop_px == STANDARD_CROP_PX
    (tmp_path / "tetra.obj").write_text(TETRA_OBJ)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv(STANDARD_PAIRS_ENV, "3")
    assert run_cli(main, ["--mesh", "tetra.obj"]) == 0
    out = tmp_path / "data" / "tetra"
    assert sorted(p.name for p in out.iterdir()) == ["metadata.json", "preview.png", "preview_config.json",
                                                      "shard_00000.npz"]
    printed = capsys.readouterr().out
    assert printed.index("preview.png") < printed.index("pairs: 3")  # the sheet first, then the pairs
    assert "data/tetra" in printed and "tracking.train --mesh tetra.obj" in printed
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["n_pairs"] == 3 and meta["pair_config"]["crop_px"] == STANDARD_CROP_PX
    assert json.loads((out / "preview_config.json").read_text())["pairs"] == PREVIEW_PAIRS
    kept = ("preview.png", "preview_config.json", "shard_00000.npz")
    before = {name: (out / name).stat().st_mtime_ns for name in kept}
    assert run_cli(main, ["--mesh", "tetra.obj"]) == 0  # a rerun: nothing made again
    assert {name: (out / name).stat().st_mtime_ns for name in kept} == before


def test_a_missing_mesh_is_said_before_any_other_complaint(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert run_cli(main, ["--mesh", "bunny.obj", "--crop", "5", "--pairs", "-1"]) == 2
    check_stderr(capsys.readouterr().err, "bunny.obj: mesh file not found")
    assert not (tmp_path / "data").exists()


def test_a_bad_pair_count_in_the_environment_is_one_error(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("QGAIT_STANDARD_PAIRS", "lots")
    assert run_cli(main, ["--mesh", "cube"]) == 2
    check_stderr(capsys.readouterr().err, "QGAIT_STANDARD_PAIRS")


def test_help_and_argument_errors_load_no_heavy_library():
    code = ("import sys\nfrom qgait.errors import run_cli\nfrom synth_data.render import main\n"
            "for argv in (['--help'], ['--mesh', 'cube', '--pairs', 'x']):\n"
            "    try:\n        run_cli(main, argv)\n    except SystemExit:\n        pass\n"
            "print([m for m in ('numpy', 'trimesh', 'open3d', 'numba', 'cv2', 'torch') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True).stdout
    assert out.strip().splitlines()[-1] == "[]"
