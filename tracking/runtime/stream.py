"""The pose stream: the tracker run on a camera's frames, published at camera rate for the controller.

``PoseStream`` consumes frames from a source (anything iterable of ``Frame``: a camera's ``frames()``,
a scene playback), runs the tracker on each, and keeps the latest estimate with the wall-clock time it
was published, so a reader gets the pose and its age; a reader can also block until the next estimate is
published (``published_count`` and ``wait_published``) instead of polling for it. It detects staleness (no
new estimate for ``stale_after_frames`` frame periods), records a pose log (one flushed line per frame, readable by
``tracking.evaluate``; the first frame's row, the initial pose, carries its ``init_source``) and the per-stage
timing of every frame. ``init_source`` (tracking.runtime.kalman.INIT_SOURCES) tells the tracker where the first
pose came from, which sets its filter's initial uncertainty. It runs in the caller's thread
(``run``) or in a background thread (``start`` / ``stop``); a fault in the source or the tracker ends
the stream with its error recorded and the last pose marked stale, never a hang.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tracking.offline.poselog import PoseLogWriter
from tracking.runtime.frame import Frame
from tracking.runtime.tracker import PoseEstimate, Tracker


@dataclass
class StreamSample:
    """What the controller reads: the latest estimate, its age (s, wall clock), whether it is stale."""

    estimate: PoseEstimate
    age_s: float
    stale: bool


@dataclass
class StreamStats:
    """Counts and timings of a stream: per-frame latency (s), per-stage times (s), flags seen."""

    frames: int = 0
    latencies: list[float] = field(default_factory=list)
    stages: dict[str, list[float]] = field(default_factory=dict)
    states: dict[str, int] = field(default_factory=dict)
    flags: dict[str, int] = field(default_factory=dict)
    wall_s: float = 0.0
    error: str | None = None

    def record(self, est: PoseEstimate, latency: float) -> None:
        """Add one frame's estimate and latency."""
        self.frames += 1
        self.latencies.append(latency)
        for stage, seconds in est.timings.items():
            self.stages.setdefault(stage, []).append(seconds)
        self.states[est.state] = self.states.get(est.state, 0) + 1
        for flag in est.flags:
            key = flag.split(":")[0]
            self.flags[key] = self.flags.get(key, 0) + 1

    def summary(self) -> dict:
        """Rate (Hz), latency median and p99 (ms), per-stage mean (ms), state counts, flags, error."""
        lat = np.asarray(self.latencies) * 1000
        return {
            "frames": self.frames,
            "rate_hz": self.frames / self.wall_s if self.wall_s > 0 else 0.0,
            "latency_ms_median": float(np.median(lat)) if lat.size else None,
            "latency_ms_p99": float(np.percentile(lat, 99)) if lat.size else None,
            "stage_ms_mean": {k: float(np.mean(v) * 1000) for k, v in self.stages.items()},
            "states": dict(self.states),
            "flags": dict(self.flags),
            "error": self.error,
        }


class PoseStream:
    """Runs a tracker over frames; see the module docstring."""

    def __init__(self, frames: Iterable[Frame], tracker: Tracker,
                 first_pose: np.ndarray | Callable[[Frame], np.ndarray | None] | None = None,
                 log_path: str | Path | None = None, rate_hz: float = 60.0, stale_after_frames: int = 5,
                 on_estimate: Callable[[PoseEstimate], None] | None = None, init_source: str | None = None):
        self.frames, self.tracker = frames, tracker
        self.first_pose = first_pose
        self.init_source = init_source
        self.log_path = Path(log_path) if log_path else None
        self.period_s = 1.0 / rate_hz
        self.stale_after_s = stale_after_frames * self.period_s
        self.on_estimate = on_estimate
        self.stats = StreamStats()
        self._latest: tuple[PoseEstimate, float] | None = None
        self._lock = threading.Lock()
        self._published = threading.Condition(self._lock)
        self._count = 0  # estimates published so far
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.finished = threading.Event()

    def latest(self) -> StreamSample | None:
        """The newest estimate with its age; stale when older than the limit or the stream has ended."""
        with self._lock:
            if self._latest is None:
                return None
            est, published = self._latest
        age = time.monotonic() - published
        return StreamSample(est, age, age > self.stale_after_s or self.finished.is_set())

    @property
    def published_count(self) -> int:
        """How many estimates have been published so far."""
        with self._lock:
            return self._count

    def wait_published(self, count: int, timeout_s: float) -> bool:
        """Block (wall clock, at most ``timeout_s``) until more than ``count`` estimates have been published or
        the stream has ended; whether it has."""
        with self._published:
            return self._published.wait_for(lambda: self._count > count or self.finished.is_set(),
                                            max(timeout_s, 0.0))

    def _publish(self, est: PoseEstimate) -> None:
        with self._published:
            self._latest = (est, time.monotonic())
            self._count += 1
            self._published.notify_all()
        if self.on_estimate is not None:
            self.on_estimate(est)

    def run(self) -> StreamStats:
        """Process frames until the source ends or ``stop`` is called; returns the statistics."""
        writer = PoseLogWriter(self.log_path, atomic=False) if self.log_path else None
        t_begin = time.perf_counter()
        try:
            started = False
            for frame in self.frames:
                if self._stop.is_set():
                    break
                t0 = time.perf_counter()
                init_source = ""
                if not started:
                    pose = self.first_pose(frame) if callable(self.first_pose) else self.first_pose
                    est = self.tracker.init(frame, pose) if self.init_source is None else \
                        self.tracker.init(frame, pose, source=self.init_source)
                    init_source = _init_source(est, pose, self.init_source)
                    started = True
                else:
                    est = self.tracker.update(frame)
                latency = time.perf_counter() - t0
                self.stats.record(est, latency)
                self._publish(est)
                if writer is not None:
                    writer.write(est.frame_index, est.t, est.state, est.score, est.T_cam_obj, init_source)
        except Exception as exc:  # the stream ends in a stated state: error recorded, pose stale
            self.stats.error = f"{type(exc).__name__}: {exc}"
        finally:
            self.stats.wall_s = time.perf_counter() - t_begin
            if writer is not None:
                writer.close()
            with self._published:
                self.finished.set()
                self._published.notify_all()
        return self.stats

    def start(self) -> None:
        """Run in a background thread."""
        self._thread = threading.Thread(target=self.run, name="pose-stream", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Ask the stream to stop and wait for it (bounded)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)


def _init_source(est: PoseEstimate, pose: np.ndarray | None, given: str | None) -> str:
    """What the pose log's init row names as the first pose's source: the tracker's ``init:<source>`` flag, else
    the source the stream was given, else registration (no pose) or ``given`` (a pose of unstated origin)."""
    for flag in getattr(est, "flags", ()):
        if flag.startswith("init:"):
            return flag.split(":", 1)[1]
    return given or ("registration" if pose is None else "given")
