"""Fakes for testing and demonstrating ObjectControl without a hand or a camera.

* :class:`FakeClock`: a clock (callable returning s) with ``sleep`` that only advances it; nothing sleeps.
* :class:`FakeWorld`: the true hand-frame object pose ``T_hand_obj``.
* :class:`FakeHand`: applies each ModeAction to the world with a random gain, drift in the axes the mode does
  not control, and occasional slips; advances the clock by the action's duration.
* :class:`FakeTracker`: frames at ``rate_hz`` of the true pose with Gaussian noise, timestamped on the clock;
  can be told to lose the object or freeze (stale timestamps) after a given time.

All randomness comes from ``numpy.random.Generator`` objects passed in. Noise magnitudes are RMS norms: a
rotation noise of 2 deg means each rotation-vector component has standard deviation 2 deg / sqrt(3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from control.core.rotations import R_axis, small_rotation
from hand.modelq.modes import MODE_AXIS, MODES


class FakeClock:
    """Deterministic clock: ``clock()`` returns the current time (s); ``sleep(dt)`` advances it by dt."""

    def __init__(self, t0: float = 0.0) -> None:
        self.t = float(t0)

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        """Advance the clock by ``dt`` seconds (negative values are ignored)."""
        self.t += max(0.0, float(dt))


class FakeWorld:
    """Holds the true object pose ``T_hand_obj`` (4x4, m)."""

    def __init__(self, T_hand_obj: np.ndarray) -> None:
        self.T_hand_obj = np.array(T_hand_obj, dtype=float)


@dataclass(frozen=True)
class FakeHandConfig:
    """Fake hand behaviour: gain range, drift (uncontrolled axes), slips and speeds.

    ``drift_rot_frac`` x |rotation step| + ``drift_rot_abs`` (rad) is the per-axis standard deviation of the
    rotation drift about the two axes a rotation mode does not control (and about all axes for translations);
    ``drift_trans`` (m) the per-axis standard deviation of translation drift per action (all axes, including
    x, which no mode can correct). With probability ``slip_prob`` an action slips: its gain is drawn from
    ``slip_gain`` instead and a jolt (``slip_rot`` rad, ``slip_trans`` m, RMS) is added. Durations: step over
    ``omega`` (rad/s) or ``speed_T`` (m/s) plus ``t_overhead`` (s).
    """

    gain_range: tuple[float, float] = (0.7, 1.3)
    drift_rot_frac: float = 0.05
    drift_rot_abs: float = math.radians(0.2)
    drift_trans: float = 0.0003
    slip_prob: float = 0.02
    slip_gain: tuple[float, float] = (0.0, 0.3)
    slip_rot: float = math.radians(2.0)
    slip_trans: float = 0.001
    omega: float = math.radians(30.0)
    speed_T: float = 0.01
    t_overhead: float = 0.05


class FakeHand:
    """A hand that moves a :class:`FakeWorld` imperfectly; ``mode_action(action) -> duration`` (s).

    Rotations turn the object about hand axes through its own centre (the position is left to drift only).
    Accepts any object with ``.mode`` and ``.step``; records every action in ``self.actions``.
    ``gain_override`` fixes the gain of every action (slips included); 0 makes a dead hand that moves
    nothing at all (no drift either), for stall tests.
    """

    def __init__(self, world: FakeWorld, clock: FakeClock, rng: np.random.Generator,
                 config: FakeHandConfig = FakeHandConfig(), gain_override: float | None = None) -> None:
        self.world, self.clock, self.rng, self.config = world, clock, rng, config
        self.gain_override = gain_override
        self.actions: list = []
        self.n_slips = 0

    def mode_action(self, action) -> float:
        """Apply ``action`` to the world, advance the clock by its duration and return the duration (s)."""
        mode, step = action.mode, float(action.step)
        if mode not in MODES:
            raise ValueError(f"FakeHand: unknown mode {mode!r} (the Model Q cannot translate along x)")
        cfg, rng = self.config, self.rng
        self.actions.append(action)
        slip = rng.random() < cfg.slip_prob
        self.n_slips += int(slip)
        gain = rng.uniform(*(cfg.slip_gain if slip else cfg.gain_range))
        if self.gain_override is not None:
            gain = self.gain_override
        axis = MODE_AXIS[mode]
        T = self.world.T_hand_obj
        R, t = T[:3, :3].copy(), T[:3, 3].copy()
        is_rot = mode.startswith("rot")
        sd = cfg.drift_rot_frac * abs(step) + cfg.drift_rot_abs if is_rot else cfg.drift_rot_abs
        drift_rv = rng.normal(0.0, sd, 3)
        if is_rot:
            drift_rv[axis] = 0.0
        drift_t = rng.normal(0.0, cfg.drift_trans, 3)
        if self.gain_override is not None and self.gain_override == 0.0:
            drift_rv[:] = 0.0
            drift_t[:] = 0.0
        if slip:
            drift_rv += rng.normal(0.0, cfg.slip_rot / math.sqrt(3.0), 3)
            drift_t += rng.normal(0.0, cfg.slip_trans / math.sqrt(3.0), 3)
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
        self.clock.sleep(dur)
        return dur


class FakeTracker:
    """Pose source: ``latest() -> (t_frame, T_hand_obj noisy)`` or None, frames at ``rate_hz`` on ``clock``.

    The same frame (same timestamp) always returns the same noisy pose. ``noise_t`` (m) and ``noise_R`` (rad)
    are RMS norms. ``lose_after_s``: from that clock time on, ``latest()`` returns None (tracking lost).
    ``freeze_after_s``: from that time on, the last frame before it is returned again (stale timestamp).
    """

    def __init__(self, world: FakeWorld, clock: FakeClock, rng: np.random.Generator,
                 noise_t: float = 0.0015, noise_R: float = math.radians(2.0), rate_hz: float = 60.0,
                 lose_after_s: float | None = None, freeze_after_s: float | None = None) -> None:
        self.world, self.clock, self.rng = world, clock, rng
        self.noise_t, self.noise_R, self.rate_hz = noise_t, noise_R, rate_hz
        self.lose_after_s, self.freeze_after_s = lose_after_s, freeze_after_s
        self._frame: int | None = None
        self._pose: tuple[float, np.ndarray] | None = None
        self.n_calls = 0

    def latest(self) -> tuple[float, np.ndarray] | None:
        """The most recent frame's (timestamp s, noisy T_hand_obj), or None when there is none."""
        self.n_calls += 1
        now = self.clock()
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
            self._pose = (k / self.rate_hz, T_obs)
        return self._pose
