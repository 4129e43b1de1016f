"""Fakes for testing and demonstrating ObjectControl without a hand or a camera, on a qgait.clock.SimClock.

* :class:`FakeWorld`: the true hand-frame object pose ``T_hand_obj``.
* :class:`FakeHand`: a control.core.ports.Hand that applies each ModeAction straight to the world (no gait
  library) through the one model of an imperfect grasp, synth_data.scene.grasp_noise, configured by
  :class:`FakeHandConfig` (no contact switches); it takes the action's duration on the clock.
* :class:`FakeTracker`: a PoseSource: frames at ``rate_hz`` of the true pose with Gaussian noise, timestamped on
  the clock; can be told to lose the object or freeze (stale timestamps) after a given time.

All randomness comes from ``numpy.random.Generator`` objects passed in. Noise magnitudes are RMS norms: a
rotation noise of 2 deg means each rotation-vector component has standard deviation 2 deg / sqrt(3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from control.core.ports import HandOutcome, PoseSample
from control.core.rotations import R_axis, small_rotation
from hand.modelq.modes import MODE_AXIS, MODES
from qgait.clock import Clock
from synth_data.scene.grasp_noise import GraspNoise, draw_motion


class FakeWorld:
    """Holds the true object pose ``T_hand_obj`` (4x4, m)."""

    def __init__(self, T_hand_obj: np.ndarray) -> None:
        self.T_hand_obj = np.array(T_hand_obj, dtype=float)


@dataclass(frozen=True)
class FakeHandConfig(GraspNoise):
    """The fake hand: a GraspNoise configuration (one draw per action; no contact switches, so no jumps) and its
    speeds: an action takes its step over ``omega`` (rad/s) or ``speed_T`` (m/s) plus ``t_overhead`` (s)."""

    gain_range: tuple[float, float] = (0.7, 1.3)
    drift_rot_frac: float = 0.05
    drift_trans: float = 0.0003
    switch_deg: tuple[float, float] = (0.0, 0.0)
    switch_trans: float = 0.0
    omega: float = math.radians(30.0)
    speed_T: float = 0.01
    t_overhead: float = 0.05


class FakeHand:
    """A hand that moves a :class:`FakeWorld` imperfectly; ``mode_action(action) -> HandOutcome``.

    Rotations turn the object about hand axes through its own centre (the position is left to drift only).
    Accepts any object with ``.mode`` and ``.step``; records every action in ``self.actions``. Its actuators
    always make the whole step, so the outcome's ``achieved`` is the step (the gain is the object's slip in the
    grasp, which only the tracker sees). ``gain_override`` fixes the gain of every action (slips included); 0
    makes a dead hand whose actuators move nothing (achieved 0, no drift either), for stall tests.
    """

    def __init__(self, world: FakeWorld, clock: Clock, rng: np.random.Generator,
                 config: FakeHandConfig = FakeHandConfig(), gain_override: float | None = None) -> None:
        self.world, self.clock, self.rng, self.config = world, clock, rng, config
        self.gain_override = gain_override
        self.actions: list = []
        self.n_slips = 0

    def mode_action(self, action) -> HandOutcome:
        """Apply ``action`` to the world, take its duration on the clock, and report it."""
        mode, step = action.mode, float(action.step)
        if mode not in MODES:
            raise ValueError(f"FakeHand: unknown mode {mode!r} (the Model Q cannot translate along x)")
        cfg = self.config
        self.actions.append(action)
        is_rot = mode.startswith("rot")
        axis = MODE_AXIS[mode]
        n = draw_motion(self.rng, cfg, abs(step) if is_rot else 0.0, axis if is_rot else None)
        self.n_slips += int(n.slip)
        gain = n.gain if self.gain_override is None else self.gain_override
        dead = self.gain_override is not None and self.gain_override == 0.0
        drift_rv = n.jolt_rotvec + (0.0 if dead else n.drift_rotvec)
        drift_t = n.jolt_trans + (0.0 if dead else n.drift_trans)
        T = self.world.T_hand_obj
        R, t = T[:3, :3].copy(), T[:3, 3].copy()
        if is_rot:
            R = R_axis("xyz"[axis], gain * step) @ small_rotation(drift_rv) @ R
        else:
            t[axis] += gain * step
            R = small_rotation(drift_rv) @ R
        t = t + drift_t
        T_new = np.eye(4)
        T_new[:3, :3], T_new[:3, 3] = R, t
        self.world.T_hand_obj = T_new
        dur = abs(step) / (cfg.omega if is_rot else cfg.speed_T) + cfg.t_overhead
        self.clock.wait(dur)
        return HandOutcome(mode, step, 0.0 if dead else step, dur)


class FakeTracker:
    """Pose source: ``latest() -> PoseSample`` (frame time s, noisy T_hand_obj) or None, frames at ``rate_hz``.

    The same frame (same timestamp) always returns the same noisy pose. ``noise_t`` (m) and ``noise_R`` (rad)
    are RMS norms. ``lose_after_s``: from that clock time on, ``latest()`` returns None (tracking lost).
    ``freeze_after_s``: from that time on, the last frame before it is returned again (stale timestamp).
    """

    def __init__(self, world: FakeWorld, clock: Clock, rng: np.random.Generator,
                 noise_t: float = 0.0015, noise_R: float = math.radians(2.0), rate_hz: float = 60.0,
                 lose_after_s: float | None = None, freeze_after_s: float | None = None) -> None:
        self.world, self.clock, self.rng = world, clock, rng
        self.noise_t, self.noise_R, self.rate_hz = noise_t, noise_R, rate_hz
        self.lose_after_s, self.freeze_after_s = lose_after_s, freeze_after_s
        self._frame: int | None = None
        self._pose: PoseSample | None = None
        self.n_calls = 0

    def latest(self) -> PoseSample | None:
        """The most recent frame's estimate, or None when there is none."""
        self.n_calls += 1
        now = self.clock.now()
        if self.lose_after_s is not None and now >= self.lose_after_s:
            return None
        if self.freeze_after_s is not None and now >= self.freeze_after_s and self._pose is not None:
            return self._pose
        k = math.floor(now * self.rate_hz + 1e-9)
        if k != self._frame:
            self._frame = k
            T = self.world.T_hand_obj
            rv = self.rng.normal(0.0, self.noise_R / math.sqrt(3.0), 3)
            dt = self.rng.normal(0.0, self.noise_t / math.sqrt(3.0), 3)
            T_obs = np.eye(4)
            T_obs[:3, :3] = small_rotation(rv) @ T[:3, :3]
            T_obs[:3, 3] = T[:3, 3] + dt
            self._pose = PoseSample(k / self.rate_hz, T_obs)
        return self._pose
