"""The simulated D415: a FrameSource rendering a simulated world's current state at the camera's rate.

    camera = SimCamera(world, load_model("cube"), clock, seed=0)
    for frame in camera.frames():   # frame k at t = k / 60 s of the clock, the world as it is then
        ...
    frame = camera.capture()         # the frame of the clock's present grid time (a simulated-time loop's tick)

The world is anything with the small :class:`WorldView` port (hand.worlds.kinematic.KinematicWorld is one):
``object_pose()`` (true ``T_hand_obj`` now) and ``finger_posture()`` (palm rotary angle, the object rotation
carried by each push, each finger's reach). :meth:`SimCamera.frames` paces itself on the clock (on wall-clock
time a frame it could not render in time is dropped and counted in ``stats``; on simulated time it waits by
advancing the clock); :meth:`SimCamera.capture` renders the present grid frame without waiting.

The scene is synth_data.scene.hand_scene's (the one the tracking sequences use, so the tracker sees what it was
evaluated on): a fixed calibrated camera (``T_cam_hand``), the palm plate and hand body on a textured table
before a textured wall, the object at ``T_cam_obj = T_cam_hand @ T_hand_obj`` and the four two-link fingers
whose pads touch the object where the posture puts them (the coupled pair's contact directions turned with the
palm rotary, a pushing finger's contact rolled about hand x with the object it pushes), the D415 sensor model
with the scene's light, white balance, blur and exposure drift, per-frame noise seeded from (seed, frame index).
``hand_scene.render_frame(setup, k)`` reads frame k's pose and finger contacts as ``setup.<field>[k]``; this
module hands it a one-frame Setup whose per-frame fields answer for frame k alone.

``realtime=True`` (control.run's wall-clock dry run) renders through synth_data.scene.window_frame instead: only the
window of the image that can change (object and fingers, with a margin) is ray cast and noised, the rest is one of
a few noisy renditions of the static layer made at start (a real-time approximation, stated there), a frame in a
few ms of CPU instead of ~75. Each frame then shows the world at its own grid time (``pose_at`` / ``posture_at``
where the world has them), and :meth:`SimCamera.frames` renders in its own thread ("sim-camera"), one frame ahead
of the reader: once the reader has taken a frame, the grid frame that will be ready about when the reader asks
again (its pace and the render time measured as it runs, :class:`_Pace`) is rendered at its time and waits in a
one-frame slot, so rendering overlaps tracking and the frame is fresh when tracked; grid times passed while the
reader was busy are dropped (counted in ``stats``). With ``render="process"`` (below) every grid frame is rendered
at its time, as a camera streams, into that slot, a newer frame replacing one the reader has not taken (dropped):
the reader takes each frame as soon as it is rendered when it keeps up. ``render_cpu_s`` / ``rendered`` are the
rendering's CPU time (s) and frame count. The simulated-time path (``realtime`` False) is unchanged.

``render="process"`` (with ``realtime``) moves the rendering itself into a child process
(tracking.cameras.sim_process: spawned at construction, shared memory for the frames, the world's state at each
grid time sent to it), so it runs beside the tracker instead of taking turns with it on the global interpreter
lock; the "sim-camera" thread then only paces, reads the world's state, asks the child and copies the frame out
(its CPU time: ``request_cpu_s``). Its frames equal the in-process (``render="thread"``) ones bit for bit; a
child that fails or dies ends :meth:`SimCamera.frames` with a RuntimeError; :meth:`SimCamera.close` ends the child
and frees the shared memory.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy.spatial.transform import Rotation

from qgait.clock import GRID_TOLERANCE, Clock
from synth_data.objects.mesh import ObjectModel
from synth_data.scene.hand_scene import Setup, make_setup, render_frame
from synth_data.scene.motion import SequenceConfig
from synth_data.scene.window_frame import BANK_SIZE, make_static_bank, render_window_frame
from synth_data.sensor.intrinsics import Intrinsics
from tracking.cameras.base import FrameStats, _Closing
from tracking.cameras.sim_process import RenderProcess
from tracking.runtime.frame import Frame


class HandPosture(Protocol):
    """Where the fingers are: palm rotary angle (rad), object rotation about hand x carried by the push of finger
    3 and of finger 4 (rad), reach of pair a, pair b, finger 3, finger 4 in bounding radii (1 = touching)."""

    rotary_rad: float
    push_rad: tuple[float, float]
    reach: tuple[float, float, float, float]


class WorldView(Protocol):
    """What the simulated camera reads of a world: its state now."""

    def object_pose(self) -> np.ndarray:
        """The true T_hand_obj now (4x4, m)."""
        ...

    def finger_posture(self) -> HandPosture:
        """The finger posture now."""
        ...


@dataclass(frozen=True)
class SimTruth:
    """What a simulated frame showed: its index and time (s), the true poses (4x4, m), the object's visible
    fraction."""

    index: int
    t: float
    T_cam_obj: np.ndarray
    T_hand_obj: np.ndarray
    visib_fract: float


class _FrameField:
    """Frame k's value of a per-frame Setup field, answering ``field[k]`` and ``field[k, ...]`` for that k only."""

    def __init__(self, k: int, value) -> None:
        self.k, self.value = k, value

    def __getitem__(self, key):
        first, rest = (key[0], key[1:]) if isinstance(key, tuple) else (key, ())
        if first != self.k:
            raise IndexError(f"this one-frame Setup holds frame {self.k}, not {first}")
        return self.value[rest] if rest else self.value


def contact_directions(rest: np.ndarray, posture: HandPosture) -> np.ndarray:
    """Unit contact directions (4, 3), hand frame, of the fingers in a posture, from their rest directions
    (pair a, pair b, finger 3, finger 4): the pair turned about z by the rotary, 3 and 4 about x by their push."""
    rest = np.asarray(rest, float)
    Rz = Rotation.from_rotvec([0.0, 0.0, posture.rotary_rad]).as_matrix()
    dirs = np.empty((4, 3))
    dirs[:2] = rest[:2] @ Rz.T
    for j in range(2):
        Rx = Rotation.from_rotvec([posture.push_rad[j], 0.0, 0.0]).as_matrix()
        dirs[2 + j] = Rx @ rest[2 + j]
    return dirs


class _Pace:
    """When the render thread should take its next frame: the reader takes one every ``interval`` s (running mean
    of the gaps between takes) and a render takes ``render_s`` s (running mean, wall clock), so the frame whose
    grid time is ``LEAD`` x interval - render_s after the last take is ready about when it is asked for, neither
    waiting in the slot (older at the tracker) nor keeping the reader waiting. Until both are known: now."""

    LEAD = 0.8  # of the reader's interval: early rather than late (a late frame keeps the tracker idle)
    ALPHA = 0.2

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.last_take: float | None = None
        self.interval: float | None = None
        self.render_s: float | None = None

    def _mean(self, old: float | None, new: float) -> float:
        return new if old is None else (1 - self.ALPHA) * old + self.ALPHA * new

    def taken(self, now: float) -> None:
        with self.lock:
            if self.last_take is not None:
                self.interval = self._mean(self.interval, now - self.last_take)
            self.last_take = now

    def rendered(self, seconds: float) -> None:
        with self.lock:
            self.render_s = self._mean(self.render_s, seconds)

    def next_frame_time(self, now: float) -> float:
        with self.lock:
            if self.last_take is None or self.interval is None or self.render_s is None:
                return now
            return max(now, self.last_take + self.LEAD * self.interval - self.render_s)


RENDER_MODES = ("thread", "process")
"""Where ``realtime`` frames are rendered: in this process (the "sim-camera" thread), or in a child process."""


class SimCamera(_Closing):
    """A FrameSource on a simulated world (see the module docstring); frames at ``cfg.fps_hz`` on ``clock``."""

    def __init__(self, world: WorldView, model: ObjectModel, clock: Clock, cfg: SequenceConfig | None = None,
                 seed: int = 0, realtime: bool = False, bank_size: int = BANK_SIZE, render: str = "thread") -> None:
        if render not in RENDER_MODES:
            raise ValueError(f"SimCamera: render must be one of {RENDER_MODES}, got {render!r}")
        cfg = dataclasses.replace(cfg or SequenceConfig(), n_frames=1)
        self.world, self.model, self.clock, self.cfg, self.seed = world, model, clock, cfg, int(seed)
        self.setup: Setup = make_setup(model, cfg, self.seed)
        self.centre_obj = np.asarray(model.bounding_sphere[0], float)
        self.rest = np.asarray(self.setup.rest, float)[0]
        self.stats = FrameStats()
        self.last_truth: SimTruth | None = None
        self._closed = False
        self.realtime = bool(realtime)
        self.render_mode = render if self.realtime else "thread"
        self.process = (RenderProcess(model, cfg, self.seed, bank_size) if self.render_mode == "process"
                        else None)
        self.bank = make_static_bank(self.setup, bank_size) if self.realtime and self.process is None else None
        self.render_cpu_s = 0.0
        self.request_cpu_s = 0.0
        self.rendered = 0
        self.render_thread: threading.Thread | None = None
        self.render_error: str | None = None

    @property
    def T_cam_hand(self) -> np.ndarray:
        """The fixed camera's calibration: hand frame to camera frame (4x4, m)."""
        return self.setup.T_cam_hand.copy()

    @property
    def intrinsics(self) -> Intrinsics:
        """The colour (and aligned depth) intrinsics."""
        return self.cfg.intrinsics

    @property
    def fps_hz(self) -> float:
        """Frame rate (Hz)."""
        return self.cfg.fps_hz

    def time_of(self, index: int) -> float:
        """Capture time (s) of frame ``index``."""
        return index / self.cfg.fps_hz

    def index_now(self) -> int:
        """The frame of the clock's present grid time: the last k with k / rate at or before now."""
        return math.floor(self.clock.now() * self.cfg.fps_hz + GRID_TOLERANCE)

    def render_state(self, index: int, T_hand_obj: np.ndarray, posture: HandPosture) -> tuple[Frame, SimTruth]:
        """Frame ``index`` (time index / rate) showing the object at ``T_hand_obj`` (4x4, m) with the fingers in
        ``posture``, and what it showed."""
        if index < 0:
            raise ValueError(f"SimCamera: frame index must be >= 0, got {index}")
        T_hand_obj = np.asarray(T_hand_obj, float)
        if self.process is not None:
            return self._render_remote(int(index), T_hand_obj, posture)
        s, k = self.setup, int(index)
        centre = T_hand_obj[:3, :3] @ self.centre_obj + T_hand_obj[:3, 3]
        one = dataclasses.replace(
            s, track=dataclasses.replace(s.track, centre_hand=_FrameField(k, centre)),
            T_hand_obj=_FrameField(k, T_hand_obj), rest=_FrameField(k, self.rest),
            contact_dirs=_FrameField(k, contact_directions(self.rest, posture)),
            contact_reach=_FrameField(k, np.asarray(posture.reach, float)),
            rotary=_FrameField(k, np.float64(posture.rotary_rad)))
        t0 = time.thread_time()
        f = render_window_frame(one, k, self.bank) if self.realtime else render_frame(one, k)
        self.render_cpu_s += time.thread_time() - t0
        self.rendered += 1
        t = self.time_of(k)
        truth = SimTruth(k, t, np.asarray(f["T_cam_obj"], float).copy(), T_hand_obj.copy(),
                         float(f["info"].visib_fract))
        return Frame(k, t, f["rgb"], f["depth"], self.intrinsics), truth

    def _render_remote(self, k: int, T_hand_obj: np.ndarray, posture: HandPosture) -> tuple[Frame, SimTruth]:
        """render_state through the child process: the same frame, rendered there."""
        rgb, depth, T_cam_obj, visib, cpu_s = self.process.render(k, T_hand_obj, posture.rotary_rad,
                                                                  posture.push_rad, posture.reach)
        self.render_cpu_s += cpu_s
        self.rendered += 1
        t = self.time_of(k)
        return (Frame(k, t, rgb, depth, self.intrinsics),
                SimTruth(k, t, np.asarray(T_cam_obj, float), T_hand_obj.copy(), float(visib)))

    def capture(self) -> Frame:
        """The frame of the clock's present grid time, showing the world's current state (no waiting)."""
        if self._closed:
            raise RuntimeError("SimCamera: closed")
        k = self.index_now()
        frame, truth = self._render(k)
        self.last_truth = truth
        self.stats.note(k)
        return frame

    def _render(self, k: int) -> tuple[Frame, SimTruth]:
        """Frame k: the world now, or (``realtime``, a world with ``pose_at``) the world at the frame's time."""
        w = self.world
        if self.realtime and hasattr(w, "pose_at") and hasattr(w, "posture_at"):
            t = self.time_of(k)
            return self.render_state(k, w.pose_at(t), w.posture_at(t))
        return self.render_state(k, w.object_pose(), w.finger_posture())

    def frames(self) -> Iterator[Frame]:
        """Frames at the camera's rate on the clock, each the world's state at its grid time; a grid time the
        clock has passed before the frame could be taken is dropped (counted in ``stats``). ``realtime``: rendered
        one frame ahead in a thread (module docstring)."""
        if self.realtime:
            yield from self._frames_ahead()
            return
        k = self.index_now()
        while not self._closed:
            wait = self.time_of(k) - self.clock.now()
            if wait > 0:
                self.clock.wait(wait)
            k = max(k, self.index_now())
            yield self.capture()
            k += 1

    def _frames_ahead(self) -> Iterator[Frame]:
        slot: list = []  # at most one rendered (frame, truth) not yet taken: the newest
        cond = threading.Condition()
        # rendered in the child process, every grid frame is rendered at its time, as a camera streams, and the
        # reader takes the newest (a frame rendered here would take the tracker's turns on the interpreter lock:
        # then only the frame the reader will next ask for is rendered)
        streaming = self.process is not None
        ended = threading.Event()
        pace = _Pace()

        def produce() -> None:
            k = self.index_now()
            cpu0 = time.thread_time()
            try:
                if self.process is not None:
                    self.process.wait_ready()  # the child's start (seconds) before the first grid time is chosen
                    k = self.index_now()
                while not self._closed:
                    if streaming:  # every grid frame, as a camera streams: the next one not yet passed
                        k = max(k, self.index_now())
                    else:
                        with cond:
                            while slot and not self._closed:
                                cond.wait(0.05)
                        if self._closed:
                            break
                        # just in time: the grid frame that will be ready about when the reader next asks
                        target = pace.next_frame_time(self.clock.now())
                        k = max(k, self.index_now(), math.floor(target * self.cfg.fps_hz + GRID_TOLERANCE))
                    wait = self.time_of(k) - self.clock.now()
                    if wait > 0:
                        self.clock.wait(wait)
                    if self._closed:
                        break
                    t0 = self.clock.now()
                    item = self._render(k)
                    pace.rendered(self.clock.now() - t0)
                    with cond:
                        slot.clear()  # (streaming) a frame the reader did not take in time: dropped
                        slot.append(item)
                        cond.notify_all()
                    k += 1
                    self.request_cpu_s = time.thread_time() - cpu0
            except Exception as exc:  # the reader ends with it (not a child ended by close())
                if not self._closed:
                    self.render_error = f"{type(exc).__name__}: {exc}"
            finally:
                ended.set()
                with cond:
                    cond.notify_all()

        self.render_thread = threading.Thread(target=produce, name="sim-camera", daemon=True)
        self.render_thread.start()
        try:
            while not self._closed:
                with cond:
                    while not slot and not ended.is_set():
                        cond.wait(0.05)
                    if not slot:
                        break
                    frame, truth = slot.pop()
                    pace.taken(self.clock.now())
                    cond.notify_all()
                self.last_truth = truth
                self.stats.note(frame.index)
                yield frame
            if self.render_error is not None:
                raise RuntimeError(f"SimCamera: rendering failed: {self.render_error}")
        finally:
            self._closed = True
            self.render_thread.join(timeout=5.0)
            if self.process is not None:
                self.process.close()

    def close(self) -> None:
        """Stop the frames (and end the render process with its shared memory); safe to call twice."""
        self._closed = True
        if self.process is not None:
            self.process.close()
