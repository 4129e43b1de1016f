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
Once the stream has ended (its source stopped or it faulted) every sample says "ended" and ObjectControl stops with
``lost_tracking``. The stream is started by :meth:`RealtimeLoop.run` and stopped on every way out of it.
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
    has ended."""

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

    def latest(self) -> PoseSample | None:
        """The stream's newest estimate as a hand-frame sample on the clock, or None before the first one."""
        sample = self.stream.latest()
        if sample is None:
            return None
        est = sample.estimate
        t = float(est.t) if self.frame_times_on_clock else self.clock.now() - float(sample.age_s)
        state = "ended" if self.stream.finished.is_set() else est.state
        return PoseSample(t, self.T_hand_cam @ np.asarray(est.T_cam_obj, float), state)


class RealtimeLoop:
    """ObjectControl between a running PoseStream and a Hand on a wall clock (see the module docstring).

    ``clock`` is the controller's (a WallClock; tests pass a SimClock with a stream on it); ``source`` replaces
    the StreamPoseSource built from the stream where the estimates need another conversion.
    """

    def __init__(self, stream: StreamLike, hand: Hand, T_cam_hand: np.ndarray, clock: Clock | None = None,
                 source=None, frame_times_on_clock: bool = False) -> None:
        self.stream, self.hand = stream, hand
        self.clock = clock if clock is not None else WallClock()
        self.source = source if source is not None else StreamPoseSource(stream, T_cam_hand, self.clock,
                                                                         frame_times_on_clock)

    def run(self, T_goal: np.ndarray, config: ObjectControlConfig | None = None,
            costs: PlannerCosts = DEFAULT_COSTS, on_start: Callable[[], None] | None = None) -> ControlResult:
        """Start the stream, drive the object to ``T_goal`` (hand frame) with ObjectControl (default config), stop
        the stream (also on an exception or Ctrl-C); returns ObjectControl's result. ``on_start`` is called once the
        stream runs."""
        config = config if config is not None else ObjectControlConfig()
        self.stream.start()
        try:
            if on_start is not None:
                on_start()
            return ObjectControl(self.source, self.hand, self.clock, config, costs).run(np.asarray(T_goal, float))
        finally:
            self.stream.stop()
