"""python -m tracking.run as a user runs it: a tiny rendered BOP scene through the sim camera writes the pose log,
the stream summary and the run configuration; bad scenes, models, --init files and flags get one error line
(exit code 2) and leave no output folder."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from qgait.errors import run_cli
from synth_data.bop.scene import read_scene
from synth_data.objects.mesh import load_model
from tracking.offline.poselog import POSE_LOG_HEADER, read_pose_log
from tracking.run import main

ROOT = Path(__file__).resolve().parents[1]
N_FRAMES = 8


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("scenes") / "cube"
    result = subprocess.run([sys.executable, "synth_data/render.py", "--mesh", "cube", "--sequence", "--frames",
                             str(N_FRAMES), "--out", str(out), "--workers", "1", "--quiet"], cwd=ROOT,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    return out


def run_cli_process(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tracking.run", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)


def error_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.strip()]


def gt_pose(scene: Path, frame: int) -> np.ndarray:
    return read_scene(scene).gt[frame][0].T_cam_obj


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_sim_scene_writes_poses_summary_and_config(scene, model_dir, tmp_path):
    out = tmp_path / "run"
    result = run_cli_process("--camera", "sim", "--scene", str(scene), "--model", str(model_dir), "--out", str(out),
                             "--quiet")
    assert result.returncode == 0, result.stderr
    assert f"{N_FRAMES} frames" in result.stdout
    records = read_pose_log(out / "poses.csv")
    assert [r.frame for r in records] == list(range(N_FRAMES))
    np.testing.assert_allclose(records[0].T_cam_obj, gt_pose(scene, 0), atol=1e-12)  # --init gt by default
    for r in records:
        assert r.state == "tracking" and r.timestamp_s == pytest.approx(r.frame / 60)
        assert np.linalg.norm(r.T_cam_obj[:3, 3] - gt_pose(scene, r.frame)[:3, 3]) < 0.005
    summary = json.loads((out / "stream_summary.json").read_text())
    assert summary["frames"] == N_FRAMES and summary["error"] is None
    assert sum(summary["states"].values()) == N_FRAMES and summary["rate_hz"] > 0
    assert {"render", "network", "icp", "filter"} <= set(summary["stage_ms_mean"])
    config = json.loads((out / "run_config.json").read_text())
    assert config["init"] == "gt" and config["tracker"]["use_icp"] is True
    assert config["model_card"]["mesh"]["sha256"] == load_model("cube").sha256


@pytest.mark.timeout(300)
def test_init_from_files_and_frame_limit(scene, model_dir, tmp_path, capsys):
    matrix = tmp_path / "pose.txt"
    T0 = gt_pose(scene, 0)
    matrix.write_text("\n".join(" ".join(f"{v:.17g}" for v in row) for row in T0) + "\n")
    out = tmp_path / "from_matrix"
    argv = ["--camera", "sim", "--scene", str(scene), "--model", str(model_dir), "--quiet", "--frames", "3"]
    assert run_cli(main, [*argv, "--init", str(matrix), "--out", str(out)]) == 0
    first = read_pose_log(out / "poses.csv")
    assert len(first) == 3
    np.testing.assert_allclose(first[0].T_cam_obj, T0, atol=1e-12)
    assert json.loads((out / "run_config.json").read_text())["init"] == str(matrix)
    # a pose log works as an --init file too: its first row
    again = tmp_path / "from_log"
    assert run_cli(main, [*argv, "--init", str(out / "poses.csv"), "--out", str(again)]) == 0
    np.testing.assert_allclose(read_pose_log(again / "poses.csv")[0].T_cam_obj, T0, atol=1e-12)


def bad_runs(tmp: Path, scene: Path, model_dir: Path) -> dict[str, tuple[list[str], str]]:
    files = {
        "three.txt": "1 2 3\n",
        "scaled.txt": "2 0 0 0\n0 1 0 0\n0 0 1 0.4\n0 0 0 1\n",
        "nan.txt": "nan 0 0 0\n0 1 0 0\n0 0 1 0.4\n0 0 0 1\n",
        "empty_log.csv": POSE_LOG_HEADER + "\n",
        "lost_log.csv": POSE_LOG_HEADER + "\n0,0.0,lost,0.0," + ",".join(["nan"] * 12) + ",\n",
        "afile": "not a folder\n",
    }
    for name, text in files.items():
        (tmp / name).write_text(text)
    sim = ["--camera", "sim", "--scene", str(scene), "--model", str(model_dir)]
    return {
        "missing scene": (["--camera", "sim", "--scene", str(tmp / "noscene"), "--model", str(model_dir)],
                          "noscene"),
        "sim without scene": (["--camera", "sim", "--model", str(model_dir)], "--scene"),
        "unknown camera": (["--camera", "webcam", "--model", str(model_dir)], "webcam"),
        "missing model": (["--camera", "sim", "--scene", str(scene), "--model", str(tmp / "nomodel")], "nomodel"),
        "missing init file": ([*sim, "--init", str(tmp / "none.txt")], "none.txt"),
        "init with 3 numbers": ([*sim, "--init", str(tmp / "three.txt")], "16 numbers"),
        "init not rigid": ([*sim, "--init", str(tmp / "scaled.txt")], "rigid"),
        "init with NaN": ([*sim, "--init", str(tmp / "nan.txt")], "nan.txt"),
        "init from an empty log": ([*sim, "--init", str(tmp / "empty_log.csv")], "no rows"),
        "init from a lost row": ([*sim, "--init", str(tmp / "lost_log.csv")], "has no pose"),
        "zero frames": ([*sim, "--frames", "0"], "--frames 0"),
        "playback without file": (["--camera", "playback", "--model", str(model_dir)], "playback"),
        "out is a file": ([*sim, "--out", str(tmp / "afile")], "afile"),
    }


NAMES = ["missing scene", "sim without scene", "unknown camera", "missing model", "missing init file",
         "init with 3 numbers", "init not rigid", "init with NaN", "init from an empty log", "init from a lost row",
         "zero frames", "playback without file", "out is a file"]


@pytest.mark.timeout(120)
@pytest.mark.parametrize("name", NAMES)
def test_bad_input_exits_2_with_one_line(name, scene, model_dir, tmp_path, capsys):
    args, expected = bad_runs(tmp_path, scene, model_dir)[name]
    out = tmp_path / "out"
    if "--out" not in args:
        args = [*args, "--out", str(out)]
    assert run_cli(main, [*args, "--quiet"]) == 2
    lines = error_lines(capsys.readouterr().err)
    assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0], lines
    assert not out.exists()


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_bad_input_as_a_process_has_no_traceback(model_dir, tmp_path):
    result = run_cli_process("--camera", "sim", "--scene", str(tmp_path / "noscene"), "--model", str(model_dir),
                             "--out", str(tmp_path / "out"), "--quiet")
    assert result.returncode == 2
    lines = error_lines(result.stderr)
    assert len(lines) == 1 and "noscene" in lines[0] and "Traceback" not in result.stderr
    assert not (tmp_path / "out").exists()
