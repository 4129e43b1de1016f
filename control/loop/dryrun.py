"""control.run's wall-clock instruments and stand-ins: frames and a tracker for the ground-truth dry run, a blanked
camera for the occlusion rehearsal, per-thread CPU time, the bus with its keep-alive and poll times, and the pose
source that records each estimate's age at its first read.
"""

from __future__ import annotations

import dataclasses
import math
import os
import threading
import time
from pathlib import Path

import numpy as np


def truth_frames(clock, fps: float, stats):
    """Placeholder frames at ``fps`` on ``clock`` (nothing rendered) for the ground-truth tracker: frame k at
    k / fps, dropped (counted in ``stats``, a tracking.cameras.base.FrameStats) when the clock has passed it."""
    from synth_data.scene.motion import SequenceConfig
    from tracking.runtime.frame import Frame

    intr = SequenceConfig().intrinsics
    rgb, depth = np.zeros((1, 1, 3), np.uint8), np.ones((1, 1), np.float32)
    k = math.floor(clock.now() * fps)
    while True:
        wait = k / fps - clock.now()
        if wait > 0:
            clock.wait(wait)
        k = max(k, math.floor(clock.now() * fps))
        stats.note(k)
        yield Frame(k, k / fps, rgb, depth, intr)
        k += 1


def occluded_after(frames, t_lost: float, duration_s: float = math.inf):
    """The frames, blank (black, no depth) from capture time ``t_lost`` (s, the frames' clock) for ``duration_s``
    (s; for good by default)."""
    for f in frames:
        if t_lost <= f.t < t_lost + duration_s:
            f = dataclasses.replace(f, rgb=np.zeros_like(f.rgb), depth=np.zeros_like(f.depth))
        yield f


class TruthTracker:
    """A Tracker stand-in for the dry run: the world's true pose at each frame's time with Gaussian noise
    (``noise_t`` m, ``noise_R`` rad RMS, seeded per frame), "lost" on a frame without depth."""

    def __init__(self, world, T_cam_hand: np.ndarray, model, noise_t: float, noise_R: float, seed: int) -> None:
        self.world, self.T_cam_hand, self.model = world, np.asarray(T_cam_hand, float), model
        self.noise_t, self.noise_R, self.seed = noise_t, noise_R, seed

    def init(self, frame, _pose=None):
        return self.update(frame)

    def update(self, frame):
        from control.loop.runner import noisy_pose
        from tracking.runtime.tracker import PoseEstimate

        rng = np.random.default_rng([self.seed, 7, int(frame.index)])
        T = self.T_cam_hand @ noisy_pose(self.world.pose_at(frame.t), rng, self.noise_t, self.noise_R)
        state = "tracking" if frame.depth.any() else "lost"
        return PoseEstimate(frame.t, T, np.eye(6) * 1e-6, state, 1.0 if state == "tracking" else 0.0, frame.index)


class CpuMeter:
    """CPU time (s) each named thread of this process spent since it was named, from
    /proc/self/task/<tid>/stat (user + system, 10 ms ticks); a thread that reports its own ``time.thread_time()``
    (``own``) is counted from that, as it may have ended before the last read."""

    def __init__(self) -> None:
        self.tids: dict[str, int] = {}
        self.base: dict[str, float] = {}
        self.own: dict[str, list[float]] = {}
        self.hz = os.sysconf("SC_CLK_TCK")

    def _cpu(self, tid: int) -> float | None:
        try:
            fields = Path(f"/proc/self/task/{tid}/stat").read_text().rsplit(")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / self.hz
        except (OSError, IndexError, ValueError):
            return None

    def name(self, label: str, native_id: int | None) -> None:
        """Count thread ``native_id`` as ``label`` from now on."""
        if native_id is not None and label not in self.tids:
            self.tids[label] = native_id
            self.base[label] = self._cpu(native_id) or 0.0

    def report_own(self, label: str) -> None:
        """Called from a thread: its CPU time so far (the first call is the baseline)."""
        t = time.thread_time()
        self.own.setdefault(label, [t, t])[1] = t

    def read(self) -> dict[str, float]:
        out = {}
        for label, tid in self.tids.items():
            v = self._cpu(tid)
            if v is not None:
                out[label] = v - self.base[label]
        for label, (t0, t1) in self.own.items():
            out[label] = t1 - t0
        return out


class KeptAliveBus:
    """A HandBackend around the Dynamixel driver for a wall-clock loop: one lock serializes the driver between the
    controller's thread and a keep-alive thread that reads the bus whenever it has been quiet ``period_s`` (so the
    servos' Bus Watchdog never trips while ObjectControl waits for poses). Every read of the bus (the driver's own
    polls inside ``wait_until_reached`` included) is timed in ``polls``; a fault seen by the keep-alive thread is
    kept in ``fault`` (the driver has applied its safe state; the next command raises)."""

    def __init__(self, backend, period_s: float = 0.05) -> None:
        self.backend, self.period_s = backend, float(period_s)
        self.lock = threading.RLock()
        self.polls: list[float] = []
        self.waits: list[tuple[float, float]] = []
        self.fault: str | None = None
        self._inner_read = backend.read_state
        backend.read_state = self._timed_read  # the driver's polls inside wait_until_reached count too
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _timed_read(self):
        state = self._inner_read()
        self.polls.append(time.monotonic())
        return state

    def start(self) -> None:
        self._thread = threading.Thread(target=self._keep_alive, name="bus-keepalive", daemon=True)
        self._thread.start()

    def _keep_alive(self) -> None:
        from hand.faults import HandFault

        while not self._stop.wait(self.period_s / 2):
            if self.fault is not None or (self.polls and time.monotonic() - self.polls[-1] < self.period_s):
                continue
            if not self.lock.acquire(timeout=self.period_s):
                continue
            try:
                self.backend.read_state()
            except HandFault as exc:
                self.fault = str(exc)
            except Exception as exc:  # noqa: BLE001 -- the controller's next command reports the bus
                self.fault = f"{type(exc).__name__}: {exc}"
            finally:
                self.lock.release()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    def send(self, targets: dict[int, float], duration_s: float | None = None) -> None:
        with self.lock:
            self.backend.send(targets, duration_s)

    def wait_until_reached(self, timeout_s: float) -> bool:
        with self.lock:
            t0 = time.monotonic()
            try:
                return self.backend.wait_until_reached(timeout_s)
            finally:
                self.waits.append((t0, time.monotonic()))

    def read_state(self):
        with self.lock:
            return self.backend.read_state()

    def poll_rate_in_motion(self) -> float | None:
        """Bus reads per second inside the driver's waits for its servos (None without a wait)."""
        span = sum(b - a for a, b in self.waits)
        if span <= 0:
            return None
        polls = np.asarray(self.polls)
        n = sum(int(((polls >= a) & (polls <= b)).sum()) for a, b in self.waits)
        return n / span


class TimedSource:
    """The controller's PoseSource around StreamPoseSource: the age (s) of every new estimate when the controller
    first reads it (``ages``)."""

    def __init__(self, inner, clock) -> None:
        self.inner, self.clock = inner, clock
        self.ages: list[float] = []
        self._last_t: float | None = None

    def latest(self):
        s = self.inner.latest()
        if s is not None and s.t != self._last_t:
            self._last_t = s.t
            if s.state not in ("lost", "ended"):
                self.ages.append(self.clock.now() - s.t)
        return s

    def wait(self, timeout_s: float) -> None:
        """The inner source's wait for a newer estimate (StreamPoseSource.wait)."""
        self.inner.wait(timeout_s)
