"""The wall-clock camera's frame (synth_data.scene.window_frame, SimCamera(realtime=True)) against the full render:
the same scene where it changes, the static layer cached as rendered, the sensor noise of the model, and the
threaded frames at the world's state at each grid time."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hand.worlds.contact import FingerPosture
from qgait.clock import SimClock
from synth_data.objects.mesh import load_model
from synth_data.renderer.raycast import render
from synth_data.scene import window_frame as wf
from synth_data.scene.hand_scene import render_frame, static_layer
from synth_data.sensor.d415 import noisy_rgb
from tracking.cameras.sim import SimCamera


class _World:
    """A world standing still at one pose and posture; records the times it was asked about."""

    def __init__(self, T: np.ndarray, posture: FingerPosture) -> None:
        self.T, self.posture, self.asked = T, posture, []
        self.lock = threading.Lock()

    def object_pose(self):
        return self.T.copy()

    def finger_posture(self):
        return self.posture

    def pose_at(self, t):
        with self.lock:
            self.asked.append(t)
        return self.T.copy()

    def posture_at(self, t):
        return self.posture


@pytest.fixture(scope="module")
def cube():
    return load_model("cube")


def _pose(cube, rpy_deg, height=0.07) -> np.ndarray:
    c, _ = cube.bounding_sphere
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", rpy_deg, degrees=True).as_matrix()
    T[:3, 3] = [0.0, 0.0, height]
    T[:3, 3] -= T[:3, :3] @ c
    return T


POSTURES = [FingerPosture(0.0, (0.0, 0.0), (1.0, 1.0, 1.3, 1.3)),
            FingerPosture(0.6, (0.3, -0.2), (1.0, 1.0, 1.0, 1.3)),
            FingerPosture(-1.2, (0.0, 0.4), (1.3, 1.3, 1.0, 1.0))]
ROTATIONS = [(0, 0, 0), (30, 10, 80), (-20, 45, -60)]


def _both(cube, k, rpy, posture):
    """Frame k through the full render and through the window render (the same one-frame Setup)."""
    cam = SimCamera(_World(_pose(cube, rpy), posture), cube, SimClock(), seed=3, realtime=True)
    captured = {}
    real_full, real_window = render_frame, wf.render_window_frame
    import tracking.cameras.sim as sim

    def full(setup, i):
        captured["full"] = real_full(setup, i)
        captured["window"] = real_window(setup, i, cam.bank)
        return captured["window"]

    sim.render_window_frame = lambda setup, i, bank: full(setup, i)
    try:
        cam.render_state(k, _pose(cube, rpy), posture)
    finally:
        sim.render_window_frame = real_window
    return cam, captured["full"], captured["window"]


@pytest.mark.parametrize("case", range(3))
def test_the_window_frame_shows_what_the_full_render_shows(cube, case) -> None:
    cam, full, win = _both(cube, 40 + case, ROTATIONS[case], POSTURES[case])
    x0, x1, y0, y1 = win["window"]
    sl = (slice(y0, y1), slice(x0, x1))
    # everything that is not the static layer lies inside the window
    changing = (full["inst"] == 1) | ((full["inst"] >= 10) & (full["inst"] < 18))
    assert changing.any() and not changing[:y0].any() and not changing[y1:].any()
    assert not changing[:, :x0].any() and not changing[:, x1:].any()
    # inside it: the same surfaces at the same depths (the window's own pixel rays: float32 rounding)
    same_inst = win["inst"] == full["inst"][sl]
    assert same_inst.mean() > 0.999
    both = same_inst & (win["clean_depth"] > 0)
    assert np.abs(win["clean_depth"][both] - full["clean_depth"][sl][both]).max() < 1e-5
    assert np.array_equal(win["obj_mask"], full["obj_mask"][sl])
    fi, wi = full["info"], win["info"]
    assert (wi.px_count_all, wi.px_count_visib, wi.bbox_obj, wi.bbox_visib) == (
        fi.px_count_all, fi.px_count_visib, fi.bbox_obj, fi.bbox_visib)
    assert (win["fingers_present"], win["fingers_lowered"]) == (full["fingers_present"], full["fingers_lowered"])
    # outside the window the clean scene is the static layer
    static = static_layer(cam.setup)
    outside = np.ones(static.depth.shape, bool)
    outside[sl] = False
    assert np.array_equal(full["clean_depth"][outside], static.depth[outside])


def test_the_cached_static_layer_equals_a_fresh_render(cube) -> None:
    cam = SimCamera(_World(_pose(cube, (0, 0, 0)), POSTURES[0]), cube, SimClock(), seed=5, realtime=True)
    s = cam.setup
    models, poses = zip(*s.statics, strict=True)
    fresh = render(list(models), list(poses), s.cfg.intrinsics, light=s.light, instance_ids=[2, 3, 4, 5], nthreads=1)
    cached = cam.bank.static
    assert cached is static_layer(s)
    for a, b in ((cached.rgb, fresh.rgb), (cached.depth, fresh.depth), (cached.mask, fresh.mask),
                 (cached.normals, fresh.normals)):
        assert np.array_equal(a, b)


def _depth_residual_sigma(noisy, clean, sel):
    ok = sel & (noisy > 0) & (clean > 0)
    r = (noisy - clean)[ok]
    return float(np.sqrt(np.mean(r * r))), float(np.mean(clean[ok]))


def test_the_noise_is_the_sensor_models(cube) -> None:
    cam, full, win = _both(cube, 7, ROTATIONS[1], POSTURES[0])
    model = cam.setup.cfg.sensor
    x0, x1, y0, y1 = win["inner"]
    sl = (slice(y0, y1), slice(x0, x1))
    # depth on the object: the axial noise of the model (plus 1 mm quantization) in both renders
    obj = full["obj_mask"][sl] & (full["inst"][sl] == 1)
    s_full, z = _depth_residual_sigma(full["depth"][sl], full["clean_depth"][sl], obj)
    s_win, _ = _depth_residual_sigma(win["depth"][sl], full["clean_depth"][sl], obj)
    expected = np.sqrt(model.axial_sigma(z) ** 2 + model.depth_unit_m ** 2 / 12)
    assert s_win == pytest.approx(expected, rel=0.3) and s_win == pytest.approx(s_full, rel=0.3)
    # dropout (edges, grazing, holes) at a like rate over the window
    valid = full["clean_depth"][sl] > 0
    drop_full = np.mean(full["depth"][sl][valid] == 0)
    drop_win = np.mean(win["depth"][sl][valid] == 0)
    assert abs(drop_full - drop_win) < 0.03
    # outside: a bank rendition of the static layer, with the model's noise there too
    static = cam.bank.static
    b = win["bank_index"]
    s_bank, z_bank = _depth_residual_sigma(cam.bank.depth[b], static.depth, static.depth < 1.0)
    assert s_bank == pytest.approx(np.sqrt(model.axial_sigma(z_bank) ** 2 + 1e-6 / 12), rel=0.3)
    # colour: the same read-noise spread about the same image in both renders
    d = win["rgb"][sl].astype(float) - full["rgb"][sl].astype(float)
    assert abs(d.mean()) < 1.0
    assert d.std() == pytest.approx(np.sqrt(2) * model.rgb_noise_sigma, rel=0.35)


def test_the_exposure_table_follows_the_gain(cube) -> None:
    """The bank (made at gain g0) through exposure_table(g / g0) is, level for level, the model at gain g."""
    cam = SimCamera(_World(_pose(cube, (0, 0, 0)), POSTURES[0]), cube, SimClock(), seed=2, realtime=True)
    s, bank = cam.setup, cam.bank
    g = bank.gain * 1.05
    at_g = noisy_rgb(wf._balanced(s, bank.static.rgb), np.random.default_rng(9), wf.frame_sensor(s, g),
                     fast_noise=True)
    scaled = wf.exposure_table(g / bank.gain, s.gamma)[bank.rgb[0]]
    d = scaled.astype(float) - at_g.astype(float)
    assert abs(d.mean()) < 0.5  # the same mean level (the noise differs: other draws)
    assert wf.exposure_table(1.0, s.gamma).tolist() == list(range(256))


def test_realtime_frames_show_the_world_at_each_grid_time(cube) -> None:
    world = _World(_pose(cube, (10, 0, 30)), POSTURES[1])
    clock = SimClock(1.0)
    with SimCamera(world, cube, clock, seed=1, realtime=True) as cam:
        frames = cam.frames()
        got = [next(frames) for _ in range(4)]
        assert [f.index for f in got] == sorted({f.index for f in got}) and got[0].index >= 60
        for f in got:
            assert f.t == pytest.approx(f.index / 60) and f.rgb.shape == (480, 640, 3)
        assert all(any(abs(t - f.t) < 1e-12 for t in world.asked) for f in got)  # the world at the frame's time
        assert cam.stats.delivered == 4 and cam.rendered >= 4 and cam.render_cpu_s > 0
        assert cam.render_thread is not None and cam.render_thread.name == "sim-camera"
        frames.close()
    assert not cam.render_thread.is_alive()


def test_the_render_thread_paces_itself_on_the_reader() -> None:
    from tracking.cameras.sim import _Pace

    pace = _Pace()
    assert pace.next_frame_time(5.0) == 5.0  # nothing known yet: render now
    for t in (0.0, 0.1, 0.2):
        pace.taken(t)
    pace.rendered(0.02)
    # the reader takes a frame every 0.1 s: the next one is due at 0.3, rendered to be ready a little before
    assert pace.next_frame_time(0.2) == pytest.approx(0.2 + _Pace.LEAD * 0.1 - 0.02)
    assert pace.next_frame_time(0.5) == 0.5  # already late: at once
