"""tracking.run --viz writes a rerun recording of the tracked poses (skipped without rerun-sdk)."""

from pathlib import Path

import pytest

from tracking.run import main

rerun = pytest.importorskip("rerun", reason="rerun-sdk is an optional extra: pip install 'qgait[viz]'")


@pytest.mark.timeout(300)
def test_viz_writes_a_rerun_recording(tmp_path: Path, model_dir, monkeypatch) -> None:
    from synth_data.bop.sequence import generate_sequence
    from synth_data.objects.mesh import load_model
    from synth_data.scene.motion import SequenceConfig

    monkeypatch.delenv("DISPLAY", raising=False)
    scene = tmp_path / "scene"
    generate_sequence(load_model("cube"), scene, SequenceConfig(n_frames=4), seed=1, progress=False)
    out = tmp_path / "out"
    assert main(["--camera", "sim", "--scene", str(scene), "--model", str(model_dir), "--viz", "--quiet",
                 "--out", str(out)]) == 0
    recording = out / "track.rrd"
    assert recording.is_file() and recording.stat().st_size > 1000
