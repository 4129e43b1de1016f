"""The wall-clock loop's driver (control.loop.realtime), with fakes on a simulated clock: nothing sleeps."""

from __future__ import annotations

import math
import threading
from types import SimpleNamespace

import numpy as np
import pytest

from control.core.object_control import ObjectControlConfig
from control.core.rotations import R_x, R_z
from control.loop.fakes import FakeHand, FakeWorld
from control.loop.realtime import RealtimeLoop, StreamPoseSource
from qgait.clock import SimClock

CFG = ObjectControlConfig()


def camera_pose() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R_x(2.0)
    T[:3, 3] = [0.01, -0.02, 0.45]
    return T


class FakeStream:
    """Stands in for tracking.runtime.stream.PoseStream on a SimClock: frame k taken at k / rate_hz, its estimate
    (the true pose, camera frame) published ``latency_s`` later; frozen from ``freeze_after_s`` on."""

    def __init__(self, world, clock, T_cam_hand, rate_hz=60.0, latency_s=0.01, freeze_after_s=None):
        self.world, self.clock, self.T_cam_hand = world, clock, T_cam_hand
        self.rate_hz, self.latency_s, self.freeze_after_s = rate_hz, latency_s, freeze_after_s
        self.finished = threading.Event()
        self.calls: list[str] = []
        self._last = None

    def start(self):
        self.calls.append("start")

    def stop(self, timeout_s=5.0):
        self.calls.append("stop")
        self.finished.set()

    def latest(self):
        now = self.clock.now()
        if self.freeze_after_s is None or now < self.freeze_after_s:
            k = math.floor((now - self.latency_s) * self.rate_hz + 1e-9)
            if k >= 0 and (self._last is None or self._last[0].frame_index != k):
                est = SimpleNamespace(t=k / self.rate_hz, T_cam_obj=self.T_cam_hand @ self.world.T_hand_obj,
                                      state="tracking", frame_index=k)
                self._last = (est, k / self.rate_hz + self.latency_s)
        if self._last is None:
            return None
        est, published = self._last
        return SimpleNamespace(estimate=est, age_s=now - published, stale=False)


class StubTracker:
    """A tracker that reports ``T_cam_obj`` for every frame."""

    def __init__(self, T_cam_obj):
        self.T_cam_obj = T_cam_obj

    def init(self, frame, pose):
        return self.update(frame)

    def update(self, frame):
        return SimpleNamespace(t=frame.t, T_cam_obj=self.T_cam_obj, state="tracking", score=1.0, flags=(),
                               frame_index=frame.index, timings={})


def scenario(seed=0, **stream_kw):
    clock = SimClock()
    T0, Tg = np.eye(4), np.eye(4)
    T0[:3, 3] = Tg[:3, 3] = CFG.T_center
    Tg[:3, :3] = R_z(0.6) @ R_x(0.5)
    world = FakeWorld(T0)
    hand = FakeHand(world, clock, np.random.default_rng(seed))
    stream = FakeStream(world, clock, camera_pose(), **stream_kw)
    return RealtimeLoop(stream, hand, camera_pose(), clock=clock), stream, hand, world, Tg


@pytest.mark.timeout(60)
def test_the_realtime_driver_reaches_the_goal_and_stops_the_stream():
    loop, stream, hand, world, Tg = scenario()
    res = loop.run(Tg, ObjectControlConfig(settle_s=0.02))
    assert res.status == "reached", res.reason
    assert stream.calls == ["start", "stop"] and res.n_actions == len(hand.actions) > 0
    assert all(r.hand_state == "ok" and r.achieved == r.step for r in res.log)


@pytest.mark.timeout(60)
def test_a_frozen_stream_is_refused_as_stale():
    loop, stream, hand, _, Tg = scenario(freeze_after_s=1.0)
    res = loop.run(Tg)
    assert res.status == "lost_tracking" and "stale" in res.reason
    assert stream.calls == ["start", "stop"]


@pytest.mark.timeout(60)
def test_the_stream_is_stopped_when_the_run_is_interrupted():
    loop, stream, hand, _, Tg = scenario()

    def interrupt(action):
        raise KeyboardInterrupt

    hand.mode_action = interrupt
    with pytest.raises(KeyboardInterrupt):
        loop.run(Tg)
    assert stream.calls == ["start", "stop"]


def test_stream_samples_are_hand_frame_poses_timed_on_the_controllers_clock():
    clock = SimClock()
    world = FakeWorld(np.eye(4))
    world.T_hand_obj[:3, 3] = [0.0, 0.003, 0.1]
    stream = FakeStream(world, clock, camera_pose(), latency_s=0.01)
    published = StreamPoseSource(stream, camera_pose(), clock)
    captured = StreamPoseSource(stream, camera_pose(), clock, frame_times_on_clock=True)
    assert published.latest() is None  # before the first estimate
    clock.advance_to(0.1)
    s, c = published.latest(), captured.latest()
    assert np.allclose(s.T_hand_obj, world.T_hand_obj) and s.state == "tracking"
    # frame 5 was taken at 5 / 60 s and published 10 ms later
    assert c.t == pytest.approx(5 / 60) and s.t == pytest.approx(5 / 60 + 0.01)
    stream.stop()
    assert published.latest().state == "ended"


@pytest.mark.timeout(60)
def test_stream_pose_source_on_a_real_pose_stream_thread():
    from synth_data.sensor.intrinsics import D415_640x480
    from tracking.runtime.frame import Frame
    from tracking.runtime.stream import PoseStream

    T_cam_obj = camera_pose()  # the object at the hand frame origin

    z = np.zeros((2, 2), np.float32)
    frames = [Frame(k, k / 60, np.zeros((2, 2, 3), np.uint8), z, D415_640x480) for k in range(5)]
    stream = PoseStream(frames, StubTracker(T_cam_obj), first_pose=T_cam_obj)
    source = StreamPoseSource(stream, camera_pose())
    stream.start()
    assert stream.finished.wait(30.0)  # a finite source: the thread ends after its last frame
    stream.stop()
    s = source.latest()
    assert s.state == "ended" and np.allclose(s.T_hand_obj, np.eye(4)) and stream.stats.frames == 5


@pytest.mark.timeout(60)
def test_stream_pose_source_wait_returns_when_the_stream_publishes_its_next_estimate():
    """On a WallClock the source's wait blocks on the stream until a newer estimate is published (bounded by its
    timeout, which here is far longer than it takes), and returns at once once the stream has ended."""
    import time

    from synth_data.sensor.intrinsics import D415_640x480
    from tracking.runtime.frame import Frame
    from tracking.runtime.stream import PoseStream

    T_cam_obj = camera_pose()
    release = [threading.Event() for _ in range(2)]

    def frames():  # frame k + 1 comes only once release[k] is set
        z = np.zeros((2, 2), np.float32)
        for k in range(3):
            if k:
                release[k - 1].wait(30.0)
            yield Frame(k, k / 60, np.zeros((2, 2, 3), np.uint8), z, D415_640x480)

    stream = PoseStream(frames(), StubTracker(T_cam_obj), first_pose=T_cam_obj)
    source = StreamPoseSource(stream, camera_pose(), frame_times_on_clock=True)
    stream.start()
    try:
        assert stream.wait_published(0, 30.0) and stream.published_count == 1
        assert source.latest().t == 0.0
        t0 = time.monotonic()
        source.wait(0.05)  # nothing new: back after its timeout with the same estimate
        assert time.monotonic() - t0 >= 0.04 and source.latest().t == 0.0
        threading.Timer(0.05, release[0].set).start()
        t0 = time.monotonic()
        source.wait(30.0)
        assert time.monotonic() - t0 < 20.0 and source.latest().t == pytest.approx(1 / 60)
        release[1].set()
        assert stream.finished.wait(30.0)
        t0 = time.monotonic()
        source.wait(30.0)  # ended: no wait
        assert time.monotonic() - t0 < 20.0 and source.latest().state == "ended"
    finally:
        for r in release:
            r.set()
        stream.stop()


@pytest.mark.timeout(60)
def test_the_controller_starts_once_the_stream_has_published_steady_frames_after_its_first():
    """wait_for_first_pose returns after the first estimate and ``steady_frames`` more (the tracker at its own
    pace, not the frames queued behind its initialization), or at once when the stream has ended."""
    loop, stream, _, _, _ = scenario()
    assert loop.wait_for_first_pose()
    k = stream.latest().estimate.frame_index
    assert k >= loop.steady_frames and loop.clock.now() >= loop.steady_frames / stream.rate_hz + stream.latency_s
    assert k <= loop.steady_frames + 2  # and not much later
    loop, stream, _, _, _ = scenario(freeze_after_s=0.1)
    stream.finished.set()  # ended after its first estimates: no wait for more
    t0 = loop.clock.now()
    loop.clock.advance_to(0.05)
    assert loop.wait_for_first_pose() and loop.clock.now() == pytest.approx(max(t0, 0.05))


def test_reach_check_carries_the_object_centre_into_the_hand_frame() -> None:
    from control.loop.realtime import reach_check

    T_cam_hand = np.eye(4)
    T_cam_hand[:3, 3] = [0.0, 0.0, 0.4]  # the palm 0.4 m in front of the camera, hand z along camera z
    seen: list[np.ndarray] = []

    def in_front(c: np.ndarray, radius: float) -> bool:
        seen.append(np.asarray(c))
        return bool(c[2] > radius)

    check = reach_check(in_front, T_cam_hand, np.array([0.0, 0.0, 0.01]), 0.02)
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, 0.45]  # origin 5 cm beyond the palm, centre 1 cm beyond that
    assert check(T)
    np.testing.assert_allclose(seen[-1], [0.0, 0.0, 0.06])
    T[:3, 3] = [0.0, 0.0, 0.39]  # behind the palm
    assert not check(T)
