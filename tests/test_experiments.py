"""control.experiments end to end on a tiny configuration (kinematic world, gt tracker, one trial), resumable, with
its report; the cube's face goals from the letter table and the camera."""

from __future__ import annotations

import json

import numpy as np
import pytest

from control import experiments
from control.loop import experiments as suites
from synth_data.objects.mesh import load_model


def test_each_face_is_shown_to_the_camera_upright():
    letters = load_model("cube").info["letters"]
    T = suites.T_cam_hand()
    for k, spec in letters.items():
        R_cam_obj = T[:3, :3] @ suites.face_rotation(k, letters, T)
        np.testing.assert_allclose(R_cam_obj @ np.asarray(spec["normal"], float), [0, 0, -1], atol=1e-12)  # toward
        np.testing.assert_allclose(R_cam_obj @ np.asarray(spec["up"], float), [0, -1, 0], atol=1e-12)  # image up
    with pytest.raises(suites.InputError):
        suites.face_rotation("Q", letters, T)


@pytest.mark.timeout(300)
def test_tiny_run_writes_the_report_and_resumes(tmp_path, capsys):
    argv = ["paper", "--world", "kinematic", "--tracker", "gt", "--trials", "1", "--objects", "cube",
            "--suites", "objects,safe_modes", "--max-actions", "4", "--out", str(tmp_path)]
    assert experiments.main(argv) == 0
    out = capsys.readouterr().out
    assert "[1/1] objects/cube_0" in out and "report.md" in out
    result = json.loads((tmp_path / "objects" / "cube_0" / "result.json").read_text())
    assert result["world"] == "kinematic" and result["tracker"] == "gt" and result["actions"] <= 4
    assert (tmp_path / "objects" / "cube_0" / "trace.npz").is_file()
    report = (tmp_path / "report.md").read_text()
    assert "| cube |" in report and "Every trial" in report and "Physics world only" in report
    assert experiments.main(argv) == 0  # resumed: the finished trial is skipped
    assert "done earlier, skipped" in capsys.readouterr().out


@pytest.mark.parametrize("argv, words", [
    (["--suites", "nonsense"], "unknown"),
    (["--objects", "no_such_object"], "no_such_object"),
    (["--trials", "0"], "--trials"),
])
def test_bad_input_is_one_error_line_and_exit_2(tmp_path, capsys, argv, words):
    from qgait.errors import run_cli

    code = run_cli(experiments.main, ["paper", "--tracker", "gt", "--out", str(tmp_path / "o"), *argv])
    err = capsys.readouterr().err
    assert code == 2 and words in err and "Traceback" not in err
