"""The camera path end to end without a camera: a rendered sequence recorded through pyrealsense2's
software_device into a .db3, played back with PlaybackCamera and tracked, must give the same poses as
tracking the rendered frames directly, with every frame and its timestamp arriving."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from synth_data.bop.sequence import generate_sequence
from synth_data.objects.mesh import load_model
from synth_data.scene.motion import SequenceConfig
from tracking.cameras.realsense import PlaybackCamera
from tracking.cameras.scene import SceneCamera
from tracking.offline.metrics import rotation_error_deg
from tracking.recording import record_frames
from tracking.runtime.tracker import Tracker

ROOT = Path(__file__).resolve().parents[1]
CUBE_MODEL = ROOT / "models" / "cube"

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 24-frame cube sequence in the BOP format."""
    out = tmp_path_factory.mktemp("playback") / "scene"
    generate_sequence(load_model("cube"), out, replace(SequenceConfig(), n_frames=24), seed=5, progress=False)
    return out


def track(frames, first_pose: np.ndarray) -> list:
    """(index, t, T_cam_obj) of every frame tracked from a given first pose."""
    tracker = Tracker(CUBE_MODEL)
    out = []
    for k, frame in enumerate(frames):
        est = tracker.init(frame, first_pose) if k == 0 else tracker.update(frame)
        out.append((frame.index, frame.t, est.T_cam_obj))
    return out


@pytest.mark.skipif(not (CUBE_MODEL / "weights.pt").is_file(), reason="models/cube is not trained")
def test_playback_tracks_like_the_direct_path(scene: Path, tmp_path: Path) -> None:
    from synth_data.bop.scene import read_scene

    first = read_scene(scene).gt[0][0].T_cam_obj
    direct_frames = list(SceneCamera(scene).frames())
    recording = tmp_path / "cube.db3"
    assert record_frames(direct_frames, recording) == len(direct_frames)
    with PlaybackCamera(recording) as cam:
        played = list(cam.frames())
    assert [f.index for f in played] == [f.index for f in direct_frames]
    assert np.allclose([f.t for f in played], [f.t for f in direct_frames], atol=1e-3)

    direct, replayed = track(direct_frames, first), track(played, first)
    rot = [rotation_error_deg(a[2], b[2]) for a, b in zip(direct, replayed, strict=True)]
    trans = [np.linalg.norm(a[2][:3, 3] - b[2][:3, 3]) for a, b in zip(direct, replayed, strict=True)]
    # depth goes through Z16 at 0.1 mm and back: the two paths may differ by that quantization only
    assert max(rot) < 0.5 and max(trans) < 0.0005, (max(rot), max(trans))
