"""The servo-bus emulator coupled to the kinematic world: a dry run of the hardware path on wall-clock time.

    world = EmulatedWorld(T_hand_obj0, np.random.default_rng(seed), description, centre_obj=c)
    port = world.start()                       # the emulated bus's pty, used exactly like /dev/ttyUSB0
    with DynamixelHand(description, port) as backend:
        ModelQ(backend, description)...        # the same driver and executor code as on a real hand
    camera = SimCamera(world, model, world.clock)   # renders the object where the emulated servos put it
    world.stop()

Nothing here drives the servos: the host's driver does, over the pty, through hand.emulator.bus.BusEmulator (wire
timing, Profile Velocity, watchdog, faults). A follower thread reads the emulated servos' true positions
(``BusEmulator.positions``) every ``follow_period_s`` and, where any actuator moved, sends the kinematic world those
positions (normalized through each actuator's mapping) to be reached by the next sample; the world's contact model
then moves the object with the servos as they actually move (a blocked finger, an overload hold or a servo that
stopped moves nothing). At start the servos are placed at the gait's start posture (the pair holding the object).

The world's grasp noise is drawn per motion it is sent; the follower sends hundreds of small motions a second, so
the default here is :data:`QUIET_GRASP` (gain 1, no drift, no slip, the contact-switch jumps kept): the dry run
exercises the hardware path and the servos' own timing, not the grasp's imperfection (control.demo does that).
"""

from __future__ import annotations

import threading

import numpy as np

from hand.emulator.bus import BusEmulator
from hand.emulator.servo import ServoModel
from hand.modelq.description import ModelQDescription, load_description
from hand.modelq.gaits import GaitState, posture
from hand.worlds.contact import FingerPosture
from hand.worlds.kinematic import KinematicConfig, KinematicWorld
from qgait.clock import WallClock

QUIET_GRASP = KinematicConfig(gain_range=(1.0, 1.0), drift_rot_frac=0.0, drift_rot_abs=0.0, drift_trans=0.0,
                              slip_prob=0.0)
"""The emulated world's grasp: the object follows the servos exactly but for the jumps at contact switches."""


class EmulatedWorld:
    """BusEmulator + KinematicWorld on one WallClock, the world following the emulated servos (module doc).

    ``baudrate`` is the emulated servos' (default: the description's); ``servo_model`` the emulator's physics and
    wire timing; ``follow_period_s`` how often the follower samples the servos (s). The world's queries
    (``object_pose``, ``finger_posture``, ``pose_at``, ``posture_at``) make it the simulated camera's WorldView.
    """

    def __init__(self, T_hand_obj0: np.ndarray, rng: np.random.Generator,
                 description: ModelQDescription | None = None, config: KinematicConfig = QUIET_GRASP,
                 centre_obj: np.ndarray | None = None, baudrate: int | None = None,
                 servo_model: ServoModel | None = None, seed: int = 0, follow_period_s: float = 0.005) -> None:
        self.description = description if description is not None else load_description()
        self.clock = WallClock()
        self.follow_period_s = float(follow_period_s)
        actuators = self.description.actuators
        self.bus = BusEmulator(tuple(sorted(actuators)), baudrate=baudrate or self.description.servo.baudrate,
                               seed=seed, model=servo_model)
        u0 = dict(posture(GaitState(), self.description.gait))
        for i, u in u0.items():
            self.bus.place(i, actuators[i].to_ticks(u))
        self.world = KinematicWorld(T_hand_obj0, rng, self.clock, config, self.description, centre_obj,
                                    initial=self._normalized(self.bus.positions()))
        self._last = self._normalized(self.bus.positions())
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.samples = 0
        """Follower samples taken (each a read of every servo's position)."""
        self.error: str | None = None
        """Why the follower stopped, if it failed."""

    def _normalized(self, ticks: dict[int, float]) -> dict[int, float]:
        return {i: self.description.actuators[i].to_normalized(t) for i, t in ticks.items()}

    # ------------------------------------------------------------------------------------------ lifecycle
    def start(self) -> str:
        """Start the emulated bus and the follower; returns the bus's device path."""
        port = self.bus.start()
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._follow, name="emulated-world", daemon=True)
            self._thread.start()
        return port

    def stop(self) -> None:
        """Stop the follower and the emulated bus; safe to call twice."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self.bus.stop()

    def __enter__(self) -> EmulatedWorld:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _follow(self) -> None:
        try:
            while not self._stop.wait(self.follow_period_s):
                self.follow_once()
        except Exception as exc:  # the world stands still; the camera shows it where it was
            self.error = f"{type(exc).__name__}: {exc}"

    def follow_once(self) -> bool:
        """Read the servos once and move the world to them (reached one follow period later) if any moved;
        True when the world was sent a motion."""
        u = self._normalized(self.bus.positions())
        self.samples += 1
        moved = any(abs(u[i] - self._last.get(i, u[i])) > 1e-6 for i in u)
        if moved:
            self.world.send(u, duration_s=self.follow_period_s)
            self._last = u
        return moved

    # ------------------------------------------------------------------------------------- the world's view
    def object_pose(self) -> np.ndarray:
        """The true T_hand_obj now (4x4, m)."""
        return self.world.object_pose()

    def finger_posture(self) -> FingerPosture:
        """The finger posture now."""
        return self.world.finger_posture()

    def pose_at(self, t: float) -> np.ndarray:
        """The true T_hand_obj at wall-clock time ``t`` (s, time.monotonic)."""
        return self.world.pose_at(t)

    def posture_at(self, t: float) -> FingerPosture:
        """The finger posture at wall-clock time ``t`` (s)."""
        return self.world.posture_at(t)

    def trajectory(self, rate_hz: float) -> list[tuple[float, np.ndarray]]:
        """The true pose every 1 / ``rate_hz`` s from the start to now (KinematicWorld.trajectory)."""
        return self.world.trajectory(rate_hz)
