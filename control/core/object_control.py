"""Object control (paper Alg. 3): poses in, mode actions out, until the object reaches a goal pose.

Each iteration reads the latest tracked pose ``T_hand_obj`` and chooses ONE action:

1. rotation not yet within tolerance and the object has drifted more than ``tau_T`` from ``T_center``
   (over the controllable y, z axes): recovery, an Alg. 2 step toward ``T_center``, repeated until the drift is
   back within ``goal_margin * tau_T``;
2. rotation not within tolerance: replan (Alg. 1 search, the default, or the exact analytic planner) from the
   observed orientation, warm-started at what was left of the previous plan (``prefer``: the search's outward
   order starts there, the analytic planner keeps that decomposition unless another is ``switch_margin_s``
   faster), and execute the first plan segment of at least ``min_step_R`` (else the largest), limited to
   ``sigma_R``; then update ``sigma_R <- sigma_R + lambda_ (c - delta)`` clamped to
   [sigma_R_min, sigma_R_max], with ``c`` the commanded step magnitude and ``delta`` the observed rotation
   about the commanded axis in the commanded direction (the paper writes ``sigma_R - delta``; the two agree
   whenever the full step is commanded, and using ``c`` keeps short final steps from inflating sigma);
3. rotation within tolerance: the final translation, an Alg. 2 step toward the goal position.

Every observation is the mean of ``n_obs`` successive fresh frames (rotation mean through scipy), taken after
the action has ended. "Within tolerance" for acting means within ``goal_margin`` times ``tau_R``/``tau_T``; the
run ends ``reached`` only when the mean of ``n_confirm`` further frames is also within those bounds, so that
the true pose is inside ``tau_R``/``tau_T`` despite tracker noise. Translation errors are measured over y and
z only: the Model Q cannot move the object along x.

Why these defaults (judgement, the paper gives no numbers to copy). Alg. 1's first-found connection lands at the
edge of the ``rho`` ball, and the last z turn then drifts the object out of it again, which costs a new z-x-z tour
(a small tilt about y needs psi and phi near 90 deg). So the connection radius has hysteresis: whenever the tilt
(the exact distance to the goal manifold, the angle between the hand-z rows of R and R_g) is within ``rho_hold``,
the plan is the z turn alone ("z-finish"); otherwise Alg. 1 plans with the smaller ``rho`` so that tours end well
inside ``rho_hold``. Both must stay below ``goal_margin * tau_R``. Once finishing, the z turn goes on while the tilt
stays within the acting tolerance ``goal_margin * tau_R`` (where a z turn alone can still end) and the turn left is
at least ``min_step_R``: the tracked tilt of a cube whose true tilt sits near ``rho_hold`` crosses it from one view
to the next (in a dry run 2.3-5.2 deg against a true 3.07), and with ``rho_hold`` as the only bound the plan flipped
between the z turn and a tour at each decision, the z turns alternating in direction near the goal. The same
z-finish also removes the analytic planner's ill-conditioning near theta = 0 (psi and phi individually
undetermined). With the fake hand and tracker of control.loop.fakes (2 deg / 1.5 mm noise, 0.7-1.3 gain, 5 %
cross-axis drift, 2 % slips) the defaults reach the goal in 1,000 of 1,000 seeded runs (median 28 actions).

Saturated modes (not in the paper): a mode whose actions achieve nothing (the hand measures less than
``saturate_frac`` of the commanded step, e.g. the squeeze at the end of its travel, a pushing finger at its limit)
``saturate_n`` times in a row in one direction is *saturated* in that direction for the next ``saturate_block``
actions, and ObjectControl does not command it there: a recovery along a saturated axis moves along the other
controllable axis if that one is off centre, else it is given up (the rotation goes on from where the object
is, and the workspace centre is not pursued along that axis until the block ends); a rotation whose planned
segment is saturated takes the plan's next segment in another mode (a replan from the new pose follows), or,
when none remains, the other decomposition of the same rotation (theta of opposite sign); a final translation
with every useful axis saturated ends the run ``stalled`` at once, naming the mode. Without this a saturated
squeeze was repeated until the stall guard (80 actions achieving 0 mm). The hand's measurement decides (the
tracker's observation when the hand reports none), so tracker noise cannot saturate a mode.

Guard rails (not in the paper): at most ``max_actions`` actions and ``max_seconds`` of clock time
(``timeout``); no new best in any progress measure for ``stall_window`` consecutive actions (``stalled``);
no pose, or only poses that are older than ``max_pose_age_s`` or not newer than the end of the last action
(``lost_tracking``); a tracker that says its track is lost is given ``reacquire_s`` to find the object again
(its re-initialization), the hand holding still between actions, before the run ends ``lost_tracking`` (each
such wait is kept in ``ObjectControl.reacquisitions``); the hand reporting a fault (``hand_fault``); the
``dropped`` check given to the constructor (a simulated world's: the object left the hand) saying so after an
action (``dropped``). Every wait for a pose is bounded, so ``run`` always returns.

Ports (control.core.ports): the pose source's sample times are on the same ``clock`` (qgait.clock.Clock) that
ObjectControl reads and waits on; the hand blocks until its action is done and reports what it measured, which
each ActionRecord keeps beside what the tracker observed. ObjectControl never moves time itself other than by
waiting on the clock for a fresh pose.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from control.core.ports import UNUSABLE_POSE_STATES, Hand, PoseSource
from control.core.rotations import geodesic_angle, rotvec_between
from control.core.so3plan import DEFAULT_COSTS, PlannerCosts, PlanningError, RotationPlan, so3_plan, zxz_solutions
from control.core.translation import CONTROLLABLE_AXES, translation_step, yz_translation_error
from hand.modelq.modes import ModeAction
from qgait.clock import Clock

STATUSES = ("reached", "stalled", "timeout", "lost_tracking", "hand_fault", "dropped")


@dataclass(frozen=True)
class ObjectControlConfig:
    """Parameters of Alg. 3 and its guard rails (SI units: rad, m, s).

    ``rho``/``plan_sigma``: connection radius and grid step of the search planner (used when ``planner`` is
    "search"); ``rho_hold``: tilt below which the plan is a z turn alone (needs
    ``rho <= rho_hold < goal_margin * tau_R``);
    ``sigma_R``: initial rotation step; ``sigma_T``: translation step; ``tau_R``/``tau_T``: goal tolerances;
    ``lambda_``: adaptive step gain; ``T_center``: translation (hand frame) of the workspace centre the
    recovery phase returns to; ``min_step_R``: plan segments smaller than this are skipped when a later one is
    larger. ``switch_margin_s``: hysteresis (s of predicted execution time) before the analytic planner
    abandons the decomposition it was following; ``stall_eps_R``/``stall_eps_T``: the smallest improvement
    counted as progress. ``saturate_n``/``saturate_frac``/``saturate_block``: a mode direction whose last
    ``saturate_n`` actions each achieved less than ``saturate_frac`` of their step is not commanded for the
    next ``saturate_block`` actions (see the module docstring).
    """

    rho: float = 0.035
    rho_hold: float = 0.06
    sigma_R: float = math.radians(10.0)
    sigma_T: float = 0.004
    tau_R: float = 0.1
    tau_T: float = 0.005
    lambda_: float = 0.5
    T_center: tuple[float, float, float] = (0.0, 0.0, 0.1)
    planner: str = "search"
    plan_sigma: float = 0.02
    sigma_R_min: float = math.radians(4.0)
    sigma_R_max: float = math.radians(20.0)
    min_step_R: float = math.radians(3.0)
    switch_margin_s: float = 1.0
    goal_margin: float = 0.7
    n_obs: int = 3
    n_confirm: int = 6
    max_actions: int = 500
    max_seconds: float = 900.0
    stall_window: int = 80
    saturate_n: int = 3
    saturate_frac: float = 0.2
    saturate_block: int = 12
    stall_eps_R: float = math.radians(1.0)
    stall_eps_T: float = 0.0005
    max_pose_age_s: float = 0.25
    reacquire_s: float = 5.0
    poll_s: float = 1.0 / 120.0
    settle_s: float = 0.0

    def __post_init__(self) -> None:
        positive = ("rho", "rho_hold", "sigma_R", "sigma_T", "tau_R", "tau_T", "plan_sigma", "sigma_R_min",
                    "sigma_R_max", "max_seconds", "max_pose_age_s", "reacquire_s", "poll_s")
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"ObjectControlConfig.{name} must be a positive number, got {v!r}")
        if self.planner not in ("search", "analytic"):
            raise ValueError(f"ObjectControlConfig.planner must be 'search' or 'analytic', got {self.planner!r}")
        if not self.sigma_R_min <= self.sigma_R <= self.sigma_R_max:
            raise ValueError("ObjectControlConfig needs sigma_R_min <= sigma_R <= sigma_R_max "
                             f"(got {self.sigma_R_min}, {self.sigma_R}, {self.sigma_R_max})")
        if not 0.0 < self.goal_margin <= 1.0:
            raise ValueError(f"ObjectControlConfig.goal_margin must be in (0, 1], got {self.goal_margin!r}")
        if not self.rho <= self.rho_hold < self.goal_margin * self.tau_R:
            raise ValueError(f"ObjectControlConfig needs rho ({self.rho}) <= rho_hold ({self.rho_hold}) < "
                             f"goal_margin * tau_R ({self.goal_margin * self.tau_R}) to converge")
        if not 0.0 <= self.saturate_frac < 1.0:
            raise ValueError(f"ObjectControlConfig.saturate_frac must be in [0, 1), got {self.saturate_frac!r}")
        for name in ("max_actions", "stall_window", "n_obs", "n_confirm", "saturate_n", "saturate_block"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"ObjectControlConfig.{name} must be >= 1, got {getattr(self, name)!r}")
        if len(self.T_center) != 3:
            raise ValueError(f"ObjectControlConfig.T_center must be 3 numbers (m), got {self.T_center!r}")
        object.__setattr__(self, "T_center", tuple(float(v) for v in self.T_center))


@dataclass(frozen=True)
class ActionRecord:
    """One executed action: ``t`` (s since start), the action, observed displacement along its axis in its
    direction (rad or m), ``sigma`` the step limit it ran under (rad or m), distances to goal after it
    (``dist_R`` rad geodesic, ``dist_T`` m over y, z), ``phase`` ('rotate', 'recover' or 'translate');
    ``achieved`` the motion the hand measured along the mode's axis (signed, rad or m), ``hand_state`` its
    state afterwards (control.core.ports.HAND_STATES)."""

    t: float
    mode: str
    step: float
    observed: float
    sigma: float
    dist_R: float
    dist_T: float
    phase: str
    achieved: float = math.nan
    hand_state: str = "ok"


@dataclass(frozen=True)
class ControlResult:
    """Outcome of :meth:`ObjectControl.run`: ``status`` in STATUSES, a human-readable ``reason``, the action
    log, the elapsed clock time (s), the last observed pose and its distances to the goal; ``saturations``: each
    time a mode direction was found saturated, (action index, mode, sign); ``plan_wall_s`` the computer's time
    (wall-clock s, not the clock's) spent planning."""

    status: str
    reason: str
    log: tuple[ActionRecord, ...]
    elapsed_s: float
    T_final: np.ndarray | None = field(repr=False)
    dist_R: float = math.nan
    dist_T: float = math.nan
    sigma_R: float = math.nan
    n_plan_fallbacks: int = 0
    saturations: tuple[tuple[int, str, float], ...] = ()
    plan_wall_s: float = 0.0

    @property
    def n_actions(self) -> int:
        """Number of actions executed."""
        return len(self.log)


class _Progress:
    """Stall detector: counts actions since any measure last improved on its best by its epsilon."""

    def __init__(self, eps: dict[str, float]) -> None:
        self.eps = eps
        self.best = {k: math.inf for k in eps}
        self.since = 0

    def update(self, values: dict[str, float]) -> None:
        improved = False
        for k, v in values.items():
            if v < self.best[k] - self.eps[k]:
                self.best[k] = v
                improved = True
        self.since = 0 if improved else self.since + 1


class _Saturation:
    """Which mode directions are saturated: ``n`` ineffective actions in a row (each achieving less than ``frac``
    of its step) block that (mode, sign) for the next ``block`` actions."""

    def __init__(self, n: int, frac: float, block: int) -> None:
        self.n, self.frac, self.block = int(n), float(frac), int(block)
        self.count: dict[tuple[str, float], int] = {}
        self.until: dict[tuple[str, float], int] = {}
        self.events: list[tuple[int, str, float]] = []

    @staticmethod
    def key(action: ModeAction) -> tuple[str, float]:
        return action.mode, math.copysign(1.0, action.step)

    def note(self, index: int, action: ModeAction, achieved: float, observed: float) -> None:
        """Record action ``index``: the hand's ``achieved`` (signed; NaN: none, the ``observed`` is used)."""
        k = self.key(action)
        moved = float(achieved) * k[1] if math.isfinite(achieved) else float(observed)
        if abs(action.step) > 0.0 and moved < self.frac * abs(action.step):
            self.count[k] = self.count.get(k, 0) + 1
        else:
            self.count[k] = 0
        if self.count[k] >= self.n:
            self.until[k] = index + 1 + self.block
            self.count[k] = 0
            self.events.append((index, k[0], k[1]))

    def blocked(self, mode: str, sign: float, index: int) -> bool:
        """Whether ``mode`` in direction ``sign`` is saturated at action ``index``."""
        return self.until.get((mode, math.copysign(1.0, sign)), -1) > index


class _NoPoseError(Exception):
    """Raised inside ObjectControl when no usable pose arrives in time; carries the reason."""


class ObjectControl:
    """Closed-loop object control (Alg. 3) between a :class:`PoseSource` and a :class:`Hand` on a ``clock``
    (qgait.clock: a WallClock on hardware, a SimClock in simulation and tests, so nothing sleeps there)."""

    def __init__(self, pose_source: PoseSource, hand: Hand, clock: Clock,
                 config: ObjectControlConfig = ObjectControlConfig(), costs: PlannerCosts = DEFAULT_COSTS,
                 dropped: Callable[[], bool] | None = None) -> None:
        self.source, self.hand, self.clock, self.cfg, self.costs = pose_source, hand, clock, config, costs
        self.dropped = dropped
        self.saturation = _Saturation(config.saturate_n, config.saturate_frac, config.saturate_block)
        self.pose_ages_s: list[float] = []  # the age (clock s) of each pose a decision took, when it took it
        self.reacquisitions: list[tuple[float, float]] = []  # (clock s, s waited) of each wait through a lost track

    # -------------------------------------------------------------------------------------------- poses
    def _pose(self, newer_than: float) -> tuple[float, np.ndarray]:
        """Wait (bounded) for a usable pose with timestamp > ``newer_than`` and age <= max_pose_age_s: at most
        max_pose_age_s, or reacquire_s once the tracker has said it is lost."""
        cfg = self.cfg
        t0 = self.clock.now()
        limit_s = cfg.max_pose_age_s
        # a source's own wait (PoseSource) may return as soon as an estimate is published, up to camera rate
        wait = getattr(self.source, "wait", None) or self.clock.wait
        max_polls = 4 * (int(math.ceil(max(cfg.max_pose_age_s, cfg.reacquire_s) / cfg.poll_s)) + 2)
        why = "the pose source returned no pose"
        lost_since: float | None = None
        for i in range(max_polls):
            r = self.source.latest()
            now = self.clock.now()
            if r is not None:
                t_pose, T = float(r.t), np.asarray(r.T_hand_obj, dtype=float)
                if r.state in UNUSABLE_POSE_STATES:
                    why = f"no pose: the tracker is {r.state!r}"
                    if r.state == "lost":
                        if lost_since is None:
                            lost_since, limit_s = now, max(limit_s, now - t0 + cfg.reacquire_s)
                        why += f" (waited {now - lost_since:.2f} s of reacquire_s={cfg.reacquire_s} s for it to find " \
                               "the object again)"
                elif T.shape != (4, 4) or not np.all(np.isfinite(T)):
                    why = f"the pose source returned an invalid pose (shape {T.shape} or non-finite values)"
                elif now - t_pose > cfg.max_pose_age_s:
                    why = f"stale pose: {now - t_pose:.3f} s old, limit max_pose_age_s={cfg.max_pose_age_s} s"
                elif t_pose <= newer_than:
                    why = "no pose newer than the end of the last action"
                else:
                    self.pose_ages_s.append(now - t_pose)
                    if lost_since is not None:
                        self.reacquisitions.append((lost_since, now - lost_since))
                    return t_pose, T
            if i + 1 < max_polls and now - t0 < limit_s:
                wait(cfg.poll_s)
            else:
                break
        raise _NoPoseError(why)

    def _observe(self, newer_than: float, n: int) -> tuple[float, np.ndarray]:
        """Mean pose of ``n`` successive fresh frames newer than ``newer_than`` (rotation mean via scipy).

        Returns the last frame's timestamp and the mean pose. With n = 1 it is just the next fresh frame.
        """
        ts, Ts = [], []
        t_last = newer_than
        while len(Ts) < n:
            t_last, T = self._pose(newer_than=t_last)
            ts.append(t_last)
            Ts.append(T)
        if n == 1:
            return t_last, Ts[0]
        Ts_arr = np.stack(Ts)
        T_mean = np.eye(4)
        T_mean[:3, :3] = Rotation.from_matrix(Ts_arr[:, :3, :3]).mean().as_matrix()
        T_mean[:3, 3] = Ts_arr[:, :3, 3].mean(axis=0)
        return t_last, T_mean

    # ----------------------------------------------------------------------------------------- planning
    def _plan(self, R: np.ndarray, R_g: np.ndarray, sigma: float,
              prefer: tuple[float, float, float] | None, finishing: bool = False) -> tuple[RotationPlan, bool]:
        """A fresh plan from R to R_g warm-started at ``prefer``; True when the search failed (analytic used).
        ``finishing``: the last plan was the z turn alone (see the module docstring's hysteresis)."""
        cfg = self.cfg
        # distance from R to the goal manifold {R_z(phi) R_g} is exactly the angle between the hand-z rows
        tilt = math.acos(min(1.0, max(-1.0, float(R[2] @ R_g[2]))))
        if tilt <= (cfg.goal_margin * cfg.tau_R if finishing else cfg.rho_hold):  # finish with a z turn alone
            (psi0, _, phi0), _ = zxz_solutions(R_g @ R.T)
            phi = math.remainder(psi0 + phi0, 2.0 * math.pi)
            if tilt <= cfg.rho_hold or abs(phi) >= cfg.min_step_R:
                return RotationPlan(0.0, 0.0, phi, method="z-finish", sigma=sigma, connect_angle=tilt,
                                    costs=self.costs), False
        if cfg.planner == "search":
            try:
                return so3_plan(R, R_g, rho=cfg.rho, sigma=cfg.plan_sigma, method="search", costs=self.costs,
                                prefer=prefer), False
            except PlanningError:
                pass
        plan = so3_plan(R, R_g, sigma=sigma, method="analytic", costs=self.costs, prefer=prefer,
                        switch_margin=cfg.switch_margin_s)
        return plan, cfg.planner == "search"

    def _rotation_action(self, plan: RotationPlan, sigma: float, index: int = 0) -> tuple[ModeAction | None, int]:
        """The plan's first segment of at least ``min_step_R`` (else its largest), limited to ``sigma``, skipping
        saturated mode directions (then the other z-x-z decomposition of the same rotation; index -1).

        Returns the action and the index (0 psi, 1 theta, 2 phi) of the segment it belongs to.
        """
        segs = plan.segments()
        moving = [k for k, (_, a) in enumerate(segs) if a != 0.0]
        free = [k for k in moving if not self.saturation.blocked(segs[k][0], segs[k][1], index)]
        if moving and not free:  # every segment saturated: the other decomposition of the same rotation
            psi, theta, phi = zxz_solutions(plan.compose(np.eye(3)))[1]
            for mode, a in (("rot_z", psi), ("rot_x", theta), ("rot_z", phi)):
                if abs(a) >= self.cfg.min_step_R and not self.saturation.blocked(mode, a, index):
                    return ModeAction(mode, math.copysign(min(abs(a), sigma), a)), -1
            free = moving  # nothing else to do: the stall guard decides
        if not moving:
            return None, 0
        big = [k for k in free if abs(segs[k][1]) >= self.cfg.min_step_R]
        i = big[0] if big else max(free, key=lambda k: abs(segs[k][1]))
        mode, a = segs[i]
        return ModeAction(mode, math.copysign(min(abs(a), sigma), a)), i

    def _translation_action(self, p: np.ndarray, target: np.ndarray, tol: float,
                            index: int) -> tuple[ModeAction | None, bool]:
        """Alg. 2's step from ``p`` toward ``target``, along the other controllable axis when its axis is
        saturated (if that one is off by more than ``stall_eps_T``); True when every useful axis is saturated."""
        cfg = self.cfg
        action = translation_step(p, target, cfg.sigma_T, tol)
        if action is None or not self.saturation.blocked(action.mode, action.step, index):
            return action, False
        d = np.asarray(target, float) - np.asarray(p, float)
        for axis, mode in CONTROLLABLE_AXES:
            e = float(d[axis])
            if mode != action.mode and abs(e) > cfg.stall_eps_T and not self.saturation.blocked(mode, e, index):
                return ModeAction(mode, math.copysign(min(abs(e), cfg.sigma_T), e)), False
        return None, True

    # ------------------------------------------------------------------------------------------------ run
    def run(self, T_goal: np.ndarray) -> ControlResult:
        """Drive the object to ``T_goal`` (4x4 hand-frame pose; only y, z of its translation are reachable)."""
        cfg = self.cfg
        T_goal = np.asarray(T_goal, dtype=float)
        if T_goal.shape != (4, 4) or not np.all(np.isfinite(T_goal)):
            raise ValueError(f"T_goal must be a finite 4x4 pose, got shape {T_goal.shape}")
        R_g, t_g = T_goal[:3, :3], T_goal[:3, 3]
        center = np.asarray(cfg.T_center)
        tol_R, tol_T = cfg.goal_margin * cfg.tau_R, cfg.goal_margin * cfg.tau_T
        start = self.clock.now()
        self.saturation = _Saturation(cfg.saturate_n, cfg.saturate_frac, cfg.saturate_block)
        log: list[ActionRecord] = []
        sigma = cfg.sigma_R
        recovering = False
        prefer: tuple[float, float, float] | None = None
        finishing = False
        fallbacks = 0
        plan_s = [0.0]
        progress = _Progress({"rot": cfg.stall_eps_R, "goal_T": cfg.stall_eps_T, "center": cfg.stall_eps_T})
        T = None

        def result(status: str, reason: str) -> ControlResult:
            dR = float(geodesic_angle(T[:3, :3], R_g)) if T is not None else math.nan
            dT = yz_translation_error(T[:3, 3], t_g) if T is not None else math.nan
            return ControlResult(status, reason, tuple(log), self.clock.now() - start,
                                 None if T is None else T.copy(), dR, dT, sigma, fallbacks,
                                 tuple(self.saturation.events), plan_s[0])

        try:
            t_pose, T = self._observe(-math.inf, cfg.n_obs)
            while True:
                R, p = T[:3, :3], T[:3, 3]
                e_R = float(geodesic_angle(R, R_g))
                e_T = yz_translation_error(p, t_g)
                if e_R <= tol_R and e_T <= tol_T:
                    t_pose, T = self._observe(t_pose, cfg.n_confirm)
                    R, p = T[:3, :3], T[:3, 3]
                    e_R = float(geodesic_angle(R, R_g))
                    e_T = yz_translation_error(p, t_g)
                    if e_R <= tol_R and e_T <= tol_T:
                        return result("reached", f"within {e_R:.4f} rad and {e_T * 1e3:.2f} mm of the goal "
                                                 f"(mean of {cfg.n_confirm} frames)")
                if len(log) >= cfg.max_actions:
                    return result("timeout", f"max_actions={cfg.max_actions} actions executed")
                if self.clock.now() - start >= cfg.max_seconds:
                    return result("timeout", f"max_seconds={cfg.max_seconds} s elapsed")
                e_C = yz_translation_error(p, center)
                plan = None
                if e_R > tol_R:
                    w0 = time.perf_counter()
                    plan, fb = self._plan(R, R_g, sigma, prefer, finishing)
                    plan_s[0] += time.perf_counter() - w0
                    fallbacks += int(fb)
                finishing = plan is not None and plan.method == "z-finish"
                rot_left = 0.0 if plan is None else plan.total_rotation
                progress.update({"rot": rot_left, "goal_T": e_T if e_R <= tol_R else math.inf,
                                 "center": e_C})
                if progress.since >= cfg.stall_window:
                    return result("stalled", f"no progress in the last {cfg.stall_window} actions")
                # choose one action
                action = None
                n = len(log)
                if e_R > tol_R:
                    if recovering or e_C > cfg.tau_T:
                        action, _ = self._translation_action(p, center, tol_T, n)
                        recovering = action is not None
                        phase, lim = "recover", cfg.sigma_T
                    if action is None:
                        action, seg = self._rotation_action(plan, sigma, n)
                        phase, lim = "rotate", sigma
                        if action is not None and seg >= 0:  # what should be left of this plan after the action
                            left = [plan.psi, plan.theta, plan.phi]
                            left[seg] -= action.step
                            prefer = (left[0], left[1], left[2])
                        elif action is not None:  # the other decomposition: the next plan starts afresh
                            prefer = None
                else:
                    recovering = False
                    prefer = None
                    action, saturated = self._translation_action(p, t_g, tol_T, n)
                    phase, lim = "translate", cfg.sigma_T
                    if saturated:
                        blocked = translation_step(p, t_g, cfg.sigma_T, tol_T)
                        return result("stalled", f"{blocked.mode} is saturated toward the goal position (its last "
                                                 f"{cfg.saturate_n} actions achieved nothing) and no other "
                                                 "translation mode can reduce the error")
                if action is None:  # the search connected without moving: nothing useful to do
                    return result("stalled", "the planner returned an empty plan outside the tolerance")
                t_act = self.clock.now()
                outcome = self.hand.mode_action(action)
                t_end = max(self.clock.now(), t_act) + cfg.settle_s
                if outcome.state == "fault":  # the hand stopped: nothing more to observe or command
                    log.append(ActionRecord(t_act - start, action.mode, action.step, math.nan, lim, e_R, e_T, phase,
                                            float(outcome.achieved), outcome.state))
                    return result("hand_fault", f"the hand faulted during {action.mode}: {outcome.detail}")
                if self.dropped is not None and self.dropped():
                    log.append(ActionRecord(t_act - start, action.mode, action.step, math.nan, lim, e_R, e_T, phase,
                                            float(outcome.achieved), outcome.state))
                    return result("dropped", f"the object left the hand during {action.mode} "
                                             f"(action {len(log) - 1})")
                R_before, p_before = R, p
                t_pose, T = self._observe(t_end - 1e-12, cfg.n_obs)
                if action.is_rotation:
                    rv = rotvec_between(R_before, T[:3, :3])
                    observed = float(rv[action.axis]) * math.copysign(1.0, action.step)
                    c = abs(action.step)
                    sigma = min(cfg.sigma_R_max, max(cfg.sigma_R_min, sigma + cfg.lambda_ * (c - observed)))
                else:
                    observed = float(T[action.axis, 3] - p_before[action.axis]) * math.copysign(1.0, action.step)
                self.saturation.note(len(log), action, float(outcome.achieved), observed)
                log.append(ActionRecord(t_act - start, action.mode, action.step, observed, lim,
                                        float(geodesic_angle(T[:3, :3], R_g)), yz_translation_error(T[:3, 3], t_g),
                                        phase, float(outcome.achieved), outcome.state))
        except _NoPoseError as e:
            return result("lost_tracking", str(e))
