"""tracking.runtime.stream: PoseStream with a fake tracker: counts, latest value and staleness, the pose log, faults,
and a background thread that stops when asked."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from synth_data.sensor.intrinsics import Intrinsics
from tracking.offline.poselog import read_pose_log
from tracking.runtime.frame import Frame
from tracking.runtime.stream import PoseStream, StreamStats
from tracking.runtime.tracker import PoseEstimate

CAM = Intrinsics(100.0, 100.0, 3.5, 3.5, 8, 8)


def frame(k: int, t: float | None = None) -> Frame:
    return Frame(k, k / 60 if t is None else t, np.zeros((8, 8, 3), np.uint8), np.ones((8, 8), np.float32), CAM)


def pose_of(k: int) -> np.ndarray:
    """A distinct pose per frame: 1 mm along x per frame, a 1 degree turn about z per frame."""
    a = np.radians(k)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    T[:3, 3] = [0.001 * k, 0.0, 0.45]
    return T


class FakeTracker:
    """Init/update like Tracker: the pose of the frame's index, a state and flags chosen by the test."""

    def __init__(self, fail_at: int | None = None, states: dict[int, str] | None = None,
                 flags: dict[int, tuple[str, ...]] | None = None):
        self.fail_at, self.states, self.flags = fail_at, states or {}, flags or {}
        self.init_pose: np.ndarray | None = None
        self.calls: list[str] = []

    def _estimate(self, f: Frame) -> PoseEstimate:
        if f.index == self.fail_at:
            raise RuntimeError(f"tracker broke on frame {f.index}")
        return PoseEstimate(f.t, pose_of(f.index), np.eye(6) * 1e-6, self.states.get(f.index, "tracking"),
                            0.9, f.index, self.flags.get(f.index, ()), {"render": 0.001, "network": 0.002})

    def init(self, f: Frame, T_cam_obj: np.ndarray | None = None, source: str | None = None) -> PoseEstimate:
        self.calls.append("init")
        self.init_pose, self.source = T_cam_obj, source
        return self._estimate(f)

    def update(self, f: Frame) -> PoseEstimate:
        self.calls.append("update")
        return self._estimate(f)


@pytest.mark.timeout(30)
def test_stream_counts_frames_and_keeps_the_latest(tmp_path):
    tracker = FakeTracker(states={3: "lost", 4: "recovered"}, flags={2: ("dropped:3",), 5: ("dropped:1", "gated")})
    seen = []
    stream = PoseStream([frame(k) for k in range(8)], tracker, first_pose=pose_of(0), log_path=tmp_path / "p.csv",
                        rate_hz=1.0, on_estimate=lambda est: seen.append((est.frame_index, stream.latest())))
    assert stream.latest() is None
    stats = stream.run()
    assert tracker.calls == ["init"] + ["update"] * 7
    np.testing.assert_array_equal(tracker.init_pose, pose_of(0))
    assert stats.frames == 8 and len(stats.latencies) == 8 and stats.error is None
    assert stats.states == {"tracking": 6, "lost": 1, "recovered": 1}
    assert stats.flags == {"dropped": 2, "gated": 1}
    assert len(stats.stages["render"]) == 8 and stats.wall_s > 0
    # while running, each new estimate is the latest one, fresh (5 s limit at 1 Hz) and not stale
    assert [k for k, _ in seen] == list(range(8))
    assert all(s.estimate.frame_index == k and not s.stale for k, s in seen)
    last = stream.latest()
    assert last.estimate.frame_index == 7 and 0.0 <= last.age_s < 5.0
    assert last.stale  # the stream has ended: nothing new will come
    assert stream.finished.is_set()


def test_summary_figures():
    stats = StreamStats()
    for k, latency in enumerate([0.010, 0.020, 0.030]):
        est = PoseEstimate(k / 60, np.eye(4), np.eye(6), "tracking", 1.0, k, (), {"icp": 0.004})
        stats.record(est, latency)
    stats.wall_s = 0.5
    s = stats.summary()
    assert s["frames"] == 3 and s["rate_hz"] == pytest.approx(6.0)
    assert s["latency_ms_median"] == pytest.approx(20.0)
    assert s["latency_ms_p99"] == pytest.approx(29.8)  # numpy's linear interpolation: 20 + 0.98 * 10
    assert s["stage_ms_mean"] == {"icp": pytest.approx(4.0)}
    assert StreamStats().summary()["latency_ms_median"] is None


@pytest.mark.timeout(30)
def test_a_pose_goes_stale_after_the_frame_limit():
    ages = []

    def slow_reader(est: PoseEstimate) -> None:
        time.sleep(0.03)  # longer than 2 frame periods at 100 Hz
        ages.append(stream.latest())

    stream = PoseStream([frame(0), frame(1)], FakeTracker(), rate_hz=100.0, stale_after_frames=2,
                        on_estimate=slow_reader)
    stream.run()
    assert all(s.stale and s.age_s >= 0.03 for s in ages)


@pytest.mark.timeout(30)
def test_pose_log_reads_back(tmp_path):
    path = tmp_path / "run" / "poses.csv"
    PoseStream([frame(k) for k in range(6)], FakeTracker(states={2: "lost"}), log_path=path).run()
    records = read_pose_log(path)
    assert [r.frame for r in records] == list(range(6))
    assert [r.state for r in records] == ["tracking", "tracking", "lost", "tracking", "tracking", "tracking"]
    for r in records:
        np.testing.assert_array_equal(r.T_cam_obj, pose_of(r.frame))  # repr floats: exact
        assert r.timestamp_s == r.frame / 60 and r.score == 0.9


@pytest.mark.timeout(30)
def test_the_first_row_of_the_log_is_marked_as_the_init_pose(tmp_path):
    tracker = FakeTracker()
    PoseStream([frame(k) for k in range(3)], tracker, first_pose=pose_of(0), log_path=tmp_path / "a.csv",
               init_source="pose_file").run()
    assert tracker.source == "pose_file"  # the tracker was told, for its filter's initial uncertainty
    assert [r.init_source for r in read_pose_log(tmp_path / "a.csv")] == ["pose_file", "", ""]
    PoseStream([frame(k) for k in range(2)], FakeTracker(), log_path=tmp_path / "b.csv").run()  # no pose: searched
    assert [r.init_source for r in read_pose_log(tmp_path / "b.csv")] == ["registration", ""]


@pytest.mark.timeout(30)
def test_first_pose_can_be_chosen_from_the_first_frame():
    tracker = FakeTracker()
    picked = []

    def choose(f: Frame) -> np.ndarray:
        picked.append(f.index)
        return pose_of(40)

    PoseStream([frame(k) for k in range(3)], tracker, first_pose=choose).run()
    assert picked == [0]
    np.testing.assert_array_equal(tracker.init_pose, pose_of(40))


@pytest.mark.timeout(30)
def test_a_source_that_fails_ends_the_stream_with_its_error(tmp_path):
    def camera():
        for k in range(3):
            yield frame(k)
        raise OSError("camera unplugged")

    stream = PoseStream(camera(), FakeTracker(), log_path=tmp_path / "poses.csv")
    stats = stream.run()
    assert stats.frames == 3 and "OSError" in stats.error and "camera unplugged" in stats.error
    assert stream.finished.is_set() and stream.latest().stale
    assert [r.frame for r in read_pose_log(tmp_path / "poses.csv")] == [0, 1, 2]  # the log is complete, closed


@pytest.mark.timeout(30)
def test_a_tracker_that_fails_ends_the_stream_with_its_error():
    stream = PoseStream([frame(k) for k in range(6)], FakeTracker(fail_at=4))
    stats = stream.run()
    assert stats.frames == 4 and "tracker broke on frame 4" in stats.error
    assert stream.latest().estimate.frame_index == 3 and stream.latest().stale


@pytest.mark.timeout(30)
def test_background_thread_stops_when_asked(tmp_path):
    def endless():
        k = 0
        while True:
            yield frame(k)
            k += 1
            time.sleep(0.002)

    stream = PoseStream(endless(), FakeTracker(), log_path=tmp_path / "poses.csv")
    stream.start()
    deadline = time.monotonic() + 20
    while stream.stats.frames < 5 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert stream.stats.frames >= 5
    stream.stop(timeout_s=10)
    assert stream.finished.is_set() and not stream._thread.is_alive()
    assert stream.stats.error is None
    n = stream.stats.frames
    time.sleep(0.05)
    assert stream.stats.frames == n  # nothing runs after stop
    assert len(read_pose_log(tmp_path / "poses.csv")) == n


@pytest.mark.timeout(30)
def test_stop_is_bounded_when_the_source_hangs():
    release = threading.Event()

    def stuck():
        yield frame(0)
        release.wait(20)  # a camera that stops delivering
        yield frame(1)

    stream = PoseStream(stuck(), FakeTracker())
    stream.start()
    deadline = time.monotonic() + 20
    while stream.latest() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    t0 = time.monotonic()
    stream.stop(timeout_s=0.2)
    assert time.monotonic() - t0 < 10  # returned although the thread is still blocked in the source
    assert not stream.finished.is_set()
    release.set()
    stream._thread.join(10)
    assert stream.finished.is_set() and stream.stats.frames == 1  # the stop request was honoured
