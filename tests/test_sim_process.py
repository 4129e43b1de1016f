"""The sim camera's render process (tracking.cameras.sim_process, SimCamera(realtime=True, render="process")):
its frames equal the in-process windowed render's, closing leaves no child and no shared memory, a child that
dies or fails ends the frames with an error instead of a hang, and a parent that dies takes its child along."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from hand.worlds.contact import FingerPosture
from qgait.clock import SimClock
from synth_data.objects.mesh import load_model
from tracking.cameras.sim import SimCamera
from tracking.cameras.sim_process import REPO_ROOT

POSTURES = [FingerPosture(0.0, (0.0, 0.0), (1.0, 1.0, 1.3, 1.3)),
            FingerPosture(0.6, (0.3, -0.2), (1.0, 1.0, 1.0, 1.3))]


class _World:
    """A world standing still at one pose and posture."""

    def __init__(self, T: np.ndarray, posture: FingerPosture) -> None:
        self.T, self.posture = T, posture

    def object_pose(self):
        return self.T.copy()

    def finger_posture(self):
        return self.posture

    def pose_at(self, t):
        return self.T.copy()

    def posture_at(self, t):
        return self.posture


def _pose(rz: float, height: float = 0.07) -> np.ndarray:
    c, s = np.cos(rz), np.sin(rz)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[2, 3] = height
    return T


def _gone(pid: int) -> bool:
    """The process no longer runs (absent, or a zombie not yet reaped by whoever is its parent now)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return True
    return state in ("Z", "X")


def _wait_for(pred, limit_s: float = 120.0) -> bool:
    """Whether ``pred()`` came true within a generous limit (an order of events, not a timing)."""
    end = time.monotonic() + limit_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.1)
    return pred()


@pytest.fixture(scope="module")
def cube():
    return load_model("cube")


def test_process_frames_equal_the_in_process_render(cube) -> None:
    with SimCamera(None, cube, SimClock(), seed=3, realtime=True, render="process") as proc, \
            SimCamera(None, cube, SimClock(), seed=3, realtime=True, render="thread") as local:
        assert proc.bank is None and local.bank is not None  # the bank lives in the child
        for k, rz, posture in ((0, 0.0, POSTURES[0]), (77, 0.7, POSTURES[1]), (1234, -0.4, POSTURES[1])):
            fp, tp = proc.render_state(k, _pose(rz), posture)
            fl, tl = local.render_state(k, _pose(rz), posture)
            assert (fp.index, fp.t) == (fl.index, fl.t)
            assert fp.rgb.dtype == fl.rgb.dtype and np.array_equal(fp.rgb, fl.rgb)
            assert fp.depth.dtype == fl.depth.dtype and np.array_equal(fp.depth, fl.depth)
            assert np.array_equal(tp.T_cam_obj, tl.T_cam_obj) and tp.visib_fract == tl.visib_fract
            assert tp.visib_fract > 0
        a, _ = proc.render_state(5, _pose(0.0), POSTURES[0])
        b, _ = proc.render_state(6, _pose(0.0), POSTURES[0])
        assert not np.array_equal(a.rgb, b.rgb)  # frames are copies: an earlier one is not overwritten
        assert np.array_equal(a.rgb, local.render_state(5, _pose(0.0), POSTURES[0])[0].rgb)
        assert proc.rendered == 5 and proc.render_cpu_s > 0


def test_close_leaves_no_child_and_no_shared_memory(cube) -> None:
    world = _World(_pose(0.3), POSTURES[1])
    cam = SimCamera(world, cube, SimClock(1.0), seed=1, realtime=True, render="process")
    pid, shm = cam.process.pid, Path("/dev/shm") / cam.process.shm_name
    assert shm.exists() and not _gone(pid)
    frames = cam.frames()
    got = [next(frames) for _ in range(3)]
    assert [f.index for f in got] == sorted({f.index for f in got})
    assert got[0].rgb.shape == (480, 640, 3) and got[0].depth.dtype == np.float32
    assert cam.render_thread.name == "sim-camera" and cam.request_cpu_s >= 0
    frames.close()  # the generator's end closes the camera
    assert _gone(pid) and not shm.exists()
    assert not cam.render_thread.is_alive()
    cam.close()  # twice is fine


def test_the_child_renders_every_grid_frame_and_the_reader_takes_the_newest(cube) -> None:
    """As a camera streams: while the reader is busy the frames go on (each at its grid time), a newer one replaces
    one not taken (dropped), and the next frame read is the newest rendered."""
    world = _World(_pose(0.2), POSTURES[0])
    with SimCamera(world, cube, SimClock(1.0), seed=4, realtime=True, render="process") as cam:
        frames = cam.frames()
        first = next(frames)
        assert _wait_for(lambda: cam.rendered >= 6)  # five more while the reader took nothing
        rendered = cam.rendered
        nxt = next(frames)
        assert nxt.index >= first.index + 4 and cam.rendered >= rendered  # the newest, not the one after first
        assert cam.stats.dropped == nxt.index - first.index - 1 >= 3
        assert nxt.t == pytest.approx(nxt.index / 60)
        frames.close()


def test_a_child_that_dies_ends_the_frames_with_an_error(cube) -> None:
    world = _World(_pose(0.0), POSTURES[0])
    cam = SimCamera(world, cube, SimClock(1.0), seed=2, realtime=True, render="process")
    shm = Path("/dev/shm") / cam.process.shm_name
    frames = cam.frames()
    next(frames)
    os.kill(cam.process.pid, signal.SIGKILL)
    with pytest.raises(RuntimeError, match="render process exited"):
        for _ in range(100):
            next(frames)
    assert not shm.exists() and not cam.render_thread.is_alive()
    with pytest.raises(RuntimeError, match="closed"):
        cam.render_state(0, _pose(0.0), POSTURES[0])


def test_an_error_in_the_child_is_raised_here(cube) -> None:
    with SimCamera(None, cube, SimClock(), seed=2, realtime=True, render="process") as cam:
        bad = FingerPosture(0.0, (0.0, 0.0), (1.0, 1.0, 1.0, 1.0))
        with pytest.raises(RuntimeError, match="render process failed"):
            cam.render_state(3, np.full((4, 4), np.nan), bad)  # a pose that is no pose
        assert _wait_for(lambda: _gone(cam.process.pid))  # the child ended with its error


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_a_parent_that_dies_takes_its_child_and_segment_along(sig) -> None:
    """Killed (no cleanup at all) or terminated by the default SIGTERM action (no atexit either)."""
    script = textwrap.dedent(f"""
        import os, signal, sys
        from qgait.clock import SimClock
        from synth_data.objects.mesh import load_model
        from tracking.cameras.sim import SimCamera
        cam = SimCamera(None, load_model("cube"), SimClock(), seed=0, realtime=True, render="process")
        cam.process.wait_ready()
        print(cam.process.pid, cam.process.shm_name, flush=True)
        os.kill(os.getpid(), {int(sig)})
    """)
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=600)
    assert out.returncode == -sig, out.stderr
    pid, name = out.stdout.split()
    assert _wait_for(lambda: _gone(int(pid)))
    assert _wait_for(lambda: not (Path("/dev/shm") / name).exists())


def test_render_mode_is_checked(cube) -> None:
    with pytest.raises(ValueError, match="render must be one of"):
        SimCamera(None, cube, SimClock(), realtime=True, render="gpu")
    assert SimCamera(None, cube, SimClock(), render="process").process is None  # simulated time: in process
