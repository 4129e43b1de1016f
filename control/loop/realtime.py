"""The closed loop on wall-clock time: a PoseStream thread tracks every camera frame at the camera's rate while
ObjectControl, in the caller's thread, reads the latest estimate, refuses stale ones and acts through the Hand port.

    stream = PoseStream(camera.frames(), tracker, first_pose=...)        # tracking.runtime.stream
    hand = ModelQHand(ModelQ(DynamixelHand(...), desc))                  # or the emulator, or a world
    result = RealtimeLoop(stream, hand, T_cam_hand).run(T_goal, config)

:class:`StreamPoseSource` turns the stream's latest estimate into a control.core.ports.PoseSample in the hand frame
(``T_hand_obj = inv(T_cam_hand) @ T_cam_obj``), timed on the controller's clock: by default the time it was
published (the clock's now less the estimate's age; ObjectControlConfig.settle_s should then cover the tracker's
latency, so a frame taken before an action ended is not read as taken after it), or the frame's own capture time
where the frames are timestamped on that clock (``frame_times_on_clock``: the simulated camera on a WallClock).
Between two reads ObjectControl calls the source's ``wait(timeout_s)``: on a WallClock it blocks until the stream
publishes a newer estimate (at most ``timeout_s``), so a pose is taken as soon as it is there rather than at the
next poll; on any other clock it is the clock's wait. Once the stream has ended (its source stopped or it faulted)
every sample says "ended" and ObjectControl stops with ``lost_tracking``. The stream is started by
:meth:`RealtimeLoop.run` (one goal) or :meth:`RealtimeLoop.run_goals` (a sequence, each goal from where the last
left the object), which wait (bounded) for its first estimate before ObjectControl starts, and stopped on every
way out of them. control.run wires this to the cameras and the driver.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np

from control.core.object_control import ControlResult, ObjectControl, ObjectControlConfig
from control.core.ports import Hand, PoseSample
from control.core.so3plan import DEFAULT_COSTS, PlannerCosts
from qgait.clock import Clock, WallClock


class StreamLike(Protocol):
    """What the loop needs of tracking.runtime.stream.PoseStream: start, stop, the latest sample and whether it
    has ended (``published_count`` and ``wait_published``, where a stream has them, let a reader block for the
    next estimate)."""

    finished: object

    def start(self) -> None: ...

    def stop(self, timeout_s: float = 5.0) -> None: ...

    def latest(self): ...


class StreamPoseSource:
    """control.core.ports.PoseSource on a PoseStream (see the module docstring)."""

    def __init__(self, stream: StreamLike, T_cam_hand: np.ndarray, clock: Clock | None = None,
                 frame_times_on_clock: bool = False) -> None:
        self.stream = stream
        self.T_hand_cam = np.linalg.inv(np.asarray(T_cam_hand, float))
        self.clock = clock if clock is not None else WallClock()
        self.frame_times_on_clock = frame_times_on_clock
        self._seen = 0  # the stream's published count at the last read

    def latest(self) -> PoseSample | None:
        """The stream's newest estimate as a hand-frame sample on the clock, or None before the first one."""
        self._seen = getattr(self.stream, "published_count", 0)
        sample = self.stream.latest()
        if sample is None:
            return None
        est = sample.estimate
        t = float(est.t) if self.frame_times_on_clock else self.clock.now() - float(sample.age_s)
        state = "ended" if self.stream.finished.is_set() else est.state
        return PoseSample(t, self.T_hand_cam @ np.asarray(est.T_cam_obj, float), state)

    def wait(self, timeout_s: float) -> None:
        """Until the stream publishes an estimate newer than the last read one, at most ``timeout_s`` (s); on a
        clock other than a WallClock (a SimClock in tests) the clock's own wait."""
        wait_published = getattr(self.stream, "wait_published", None)
        if isinstance(self.clock, WallClock) and wait_published is not None:
            wait_published(self._seen, timeout_s)
        else:
            self.clock.wait(timeout_s)


class RealtimeLoop:
    """ObjectControl between a running PoseStream and a Hand on a wall clock (see the module docstring).

    ``clock`` is the controller's (a WallClock; tests pass a SimClock with a stream on it); ``source`` replaces
    the StreamPoseSource built from the stream where the estimates need another conversion.
    """

    def __init__(self, stream: StreamLike, hand: Hand, T_cam_hand: np.ndarray, clock: Clock | None = None,
                 source=None, frame_times_on_clock: bool = False) -> None:
        self.stream, self.hand = stream, hand
        self.first_pose_timeout_s = 60.0
        self.steady_frames = 10  # estimates after the first one before ObjectControl starts (wait_for_first_pose)
        self.controls: list[ObjectControl] = []  # one per goal run, kept for what they measured (pose_ages_s)
        self.clock = clock if clock is not None else WallClock()
        self.source = source if source is not None else StreamPoseSource(stream, T_cam_hand, self.clock,
                                                                         frame_times_on_clock)

    def wait_for_first_pose(self, timeout_s: float | None = None) -> bool:
        """Wait (on the clock, bounded by ``timeout_s``, default ``first_pose_timeout_s``) until the stream has
        published its first estimate and ``steady_frames`` more, or ended; whether it has an estimate. The
        tracker's first frame (rendering, network, registration) may take longer than ObjectControl's pose age
        limit, which then applies to every later one, and the frames queued behind it come late too: the
        controller starts on a pose of the tracker at its own pace."""
        timeout_s = self.first_pose_timeout_s if timeout_s is None else timeout_s
        t_end = self.clock.now() + timeout_s
        wait = getattr(self.source, "wait", None) or self.clock.wait  # StreamPoseSource.wait: for the next one
        seen: set[float] = set()
        while not self.stream.finished.is_set() and self.clock.now() < t_end:
            sample = self.source.latest()
            if sample is not None:
                seen.add(float(sample.t))
                if len(seen) > self.steady_frames:
                    break
            wait(0.01)
        return self.stream.latest() is not None

    def run(self, T_goal: np.ndarray, config: ObjectControlConfig | None = None,
            costs: PlannerCosts = DEFAULT_COSTS, on_start: Callable[[], None] | None = None) -> ControlResult:
        """Start the stream, drive the object to ``T_goal`` (hand frame) with ObjectControl (default config), stop
        the stream (also on an exception or Ctrl-C); returns ObjectControl's result. ``on_start`` is called once the
        stream runs."""
        return self.run_goals([T_goal], config, costs, on_start)[0]

    def run_goals(self, goals: list[np.ndarray], config: ObjectControlConfig | None = None,
                  costs: PlannerCosts = DEFAULT_COSTS, on_start: Callable[[], None] | None = None,
                  on_goal: Callable[[int, ControlResult], None] | None = None) -> list[ControlResult]:
        """A sequence of goals (hand frame) on one running stream, each from where the last one left the object,
        until one is not reached; the results so far (``on_goal(k, result)`` after each). The stream is stopped
        on every way out."""
        config = config if config is not None else ObjectControlConfig()
        results: list[ControlResult] = []
        self.stream.start()
        try:
            self.wait_for_first_pose()
            if on_start is not None:
                on_start()
            for k, T_goal in enumerate(goals):
                control = ObjectControl(self.source, self.hand, self.clock, config, costs)
                self.controls.append(control)
                res = control.run(np.asarray(T_goal, float))
                results.append(res)
                if on_goal is not None:
                    on_goal(k, res)
                if res.status != "reached":
                    break
            return results
        finally:
            self.stream.stop()


def reach_check(within_reach: Callable[[np.ndarray, float], bool], T_cam_hand: np.ndarray, centre_obj: np.ndarray,
                radius_m: float) -> Callable[[np.ndarray], bool]:
    """A tracker's plausibility check (tracking.runtime.tracker.Tracker.plausible): T_cam_obj (4x4, m) -> whether
    the object's centre ``centre_obj`` (model frame, m), carried to the hand frame through ``T_cam_hand``, lies
    where the hand can hold an object of bounding radius ``radius_m`` (``within_reach(centre_hand_m, radius_m)``,
    e.g. hand.modelq.description.ModelQDescription.within_reach)."""
    T_hand_cam = np.linalg.inv(np.asarray(T_cam_hand, float))
    c = np.asarray(centre_obj, float)

    def plausible(T_cam_obj: np.ndarray) -> bool:
        T = T_hand_cam @ np.asarray(T_cam_obj, float)
        return bool(within_reach(T[:3, :3] @ c + T[:3, 3], float(radius_m)))

    return plausible
