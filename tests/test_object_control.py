"""ObjectControl (Alg. 3) against the fake hand and tracker: success rate, guard rails, step adaptation."""

import math

import numpy as np
import pytest

from control.core.object_control import ObjectControl, ObjectControlConfig
from control.core.ports import HandOutcome, PoseSample
from control.core.rotations import R_x, geodesic_angle, random_rotations
from control.core.translation import yz_translation_error
from control.loop.fakes import FakeHand, FakeHandConfig, FakeTracker, FakeWorld
from hand.modelq.modes import MODES
from qgait.clock import SimClock

CFG = ObjectControlConfig()


def _scenario(seed, cfg=CFG, hand_cfg=None, gain_override=None, R_pair=None, **tracker_kw):
    rng = np.random.default_rng(seed)
    Rs, Rg = random_rotations(2, rng) if R_pair is None else R_pair
    c = np.array(cfg.T_center)
    T0, Tg = np.eye(4), np.eye(4)
    T0[:3, :3], T0[:3, 3] = Rs, c + rng.uniform(-0.003, 0.003, 3)
    Tg[:3, :3], Tg[:3, 3] = Rg, c + np.r_[0.0, rng.uniform(-0.004, 0.004, 2)]
    clock = SimClock()
    world = FakeWorld(T0)
    hand = FakeHand(world, clock, np.random.default_rng([seed, 1]), hand_cfg or FakeHandConfig(),
                    gain_override=gain_override)
    tracker = FakeTracker(world, clock, np.random.default_rng([seed, 2]), **tracker_kw)
    ctrl = ObjectControl(tracker, hand, clock, cfg)
    return ctrl, world, hand, tracker, Tg


def _true_ok(world, Tg, cfg=CFG):
    T = world.T_hand_obj
    return (geodesic_angle(T[:3, :3], Tg[:3, :3]) <= cfg.tau_R
            and yz_translation_error(T[:3, 3], Tg[:3, 3]) <= cfg.tau_T)


def _success_rate(n, seed0, cfg=CFG):
    good = 0
    for s in range(seed0, seed0 + n):
        ctrl, world, hand, _, Tg = _scenario(s, cfg)
        res = ctrl.run(Tg)
        assert res.status in ("reached", "stalled", "timeout", "lost_tracking")
        assert res.n_actions <= cfg.max_actions
        assert all(a.mode in MODES for a in hand.actions)  # never trans_x (ModeAction forbids it too)
        good += res.status == "reached" and _true_ok(world, Tg, cfg)
    return good / n


@pytest.mark.timeout(120)
def test_reaches_goal_from_30_random_starts():
    assert _success_rate(30, 10_000) >= 29 / 30


@pytest.mark.timeout(120)
def test_reaches_goal_with_analytic_planner_from_20_starts():
    cfg = ObjectControlConfig(planner="analytic")
    assert _success_rate(20, 20_000, cfg) >= 19 / 20


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_reaches_goal_from_1000_random_starts():
    assert _success_rate(1000, 0) >= 0.995


@pytest.mark.timeout(60)
def test_log_records_every_action():
    ctrl, world, hand, _, Tg = _scenario(3)
    res = ctrl.run(Tg)
    assert res.status == "reached"
    assert len(res.log) == len(hand.actions) == res.n_actions > 0
    assert [r.mode for r in res.log] == [a.mode for a in hand.actions]
    assert all(r.t >= 0 and r.sigma > 0 and r.dist_R >= 0 for r in res.log)
    assert res.log[-1].dist_R <= CFG.tau_R
    assert {r.phase for r in res.log} <= {"rotate", "recover", "translate"}


@pytest.mark.timeout(60)
def test_adaptive_step_update_hand_worked():
    # no noise, no drift, constant gain 0.5: first rot step c = sigma0 = 10 deg, observed 5 deg, so
    # sigma <- 10 + 0.5 (10 - 5) = 12.5 deg for the second action
    quiet = FakeHandConfig(drift_rot_frac=0.0, drift_rot_abs=0.0, drift_trans=0.0, slip_prob=0.0)
    cfg = ObjectControlConfig(max_actions=2)
    ctrl, *_rest, Tg = _scenario(5, cfg, quiet, gain_override=0.5, R_pair=(np.eye(3), R_x(1.5)),
                                 noise_t=0.0, noise_R=0.0)
    res = ctrl.run(Tg)
    assert res.status == "timeout" and res.n_actions == 2
    first, second = res.log
    assert (first.mode, first.step) == ("rot_x", pytest.approx(math.radians(10)))
    assert first.observed == pytest.approx(math.radians(5))
    assert second.sigma == pytest.approx(math.radians(12.5))
    assert second.step == pytest.approx(math.radians(12.5))


@pytest.mark.timeout(60)
def test_guard_max_actions():
    ctrl, *_rest, Tg = _scenario(1, ObjectControlConfig(max_actions=3))
    res = ctrl.run(Tg)
    assert (res.status, res.n_actions) == ("timeout", 3)
    assert "max_actions" in res.reason


@pytest.mark.timeout(60)
def test_guard_max_seconds():
    ctrl, *_rest, Tg = _scenario(1, ObjectControlConfig(max_seconds=1.0))
    res = ctrl.run(Tg)
    assert res.status == "timeout" and "max_seconds" in res.reason
    assert 1.0 <= res.elapsed_s < 3.0 and 0 < res.n_actions < 10


@pytest.mark.timeout(60)
def test_guard_stall_with_dead_hand():
    ctrl, world, hand, _, Tg = _scenario(2, ObjectControlConfig(stall_window=15, max_actions=2000),
                                         gain_override=0.0)
    res = ctrl.run(Tg)
    assert res.status == "stalled" and "15" in res.reason
    assert 15 <= res.n_actions < 2000


@pytest.mark.timeout(60)
def test_guard_stale_pose():
    ctrl, _, hand, _, Tg = _scenario(4, freeze_after_s=1.0)
    res = ctrl.run(Tg)
    assert res.status == "lost_tracking" and "stale" in res.reason
    assert res.n_actions >= 1 and res.log[-1].t < 1.0 + 1.0  # stopped soon after the tracker froze


@pytest.mark.timeout(60)
def test_guard_lost_tracking_mid_run():
    ctrl, _, hand, tracker, Tg = _scenario(4, lose_after_s=1.0)
    res = ctrl.run(Tg)
    assert res.status == "lost_tracking" and "no pose" in res.reason
    assert res.n_actions >= 1


class _NoPoseSource:
    def __init__(self):
        self.calls = 0

    def latest(self):
        self.calls += 1
        return None


class _OldPoseSource:
    def latest(self):
        return PoseSample(-10.0, np.eye(4))


class _LostPoseSource:
    def __init__(self, clock):
        self.clock = clock

    def latest(self):
        return PoseSample(self.clock.now(), np.eye(4), "lost")


class _RecordingHand:
    def __init__(self, clock, fault_at=None):
        self.actions, self.clock, self.fault_at = [], clock, fault_at

    def mode_action(self, action):
        self.actions.append(action)
        self.clock.wait(0.1)
        if self.fault_at is not None and len(self.actions) >= self.fault_at:
            return HandOutcome(action.mode, action.step, 0.0, 0.1, "fault", "servo 3 (finger_3) overheated")
        return HandOutcome(action.mode, action.step, 0.5 * action.step, 0.1)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("make_source,why", [(lambda c: _NoPoseSource(), "no pose"),
                                             (lambda c: _OldPoseSource(), "stale"),
                                             (lambda c: _LostPoseSource(c), "no pose: the tracker is 'lost'")])
def test_no_action_without_a_usable_pose(make_source, why):
    clock = SimClock()
    hand = _RecordingHand(clock)
    res = ObjectControl(make_source(clock), hand, clock, CFG).run(np.eye(4))
    assert res.status == "lost_tracking" and why in res.reason
    assert hand.actions == [] and res.T_final is None
    # the wait for a pose is bounded: by max_pose_age_s, or reacquire_s for a tracker that says it is lost
    limit = CFG.reacquire_s if "lost" in why else CFG.max_pose_age_s
    assert limit - 2 * CFG.poll_s <= clock.now() <= limit + 2 * CFG.poll_s


class _RelostTracker:
    """FakeTracker's poses, except 'lost' (at a frozen wrong pose) from clock time t_lost for ``lost_s``."""

    def __init__(self, tracker, clock, t_lost, lost_s):
        self.tracker, self.clock, self.t_lost, self.lost_s = tracker, clock, t_lost, lost_s

    def latest(self):
        now = self.clock.now()
        if self.t_lost <= now < self.t_lost + self.lost_s:
            return PoseSample(self.t_lost, np.eye(4), "lost")
        return self.tracker.latest()


@pytest.mark.timeout(60)
@pytest.mark.parametrize("lost_s", [1.5, CFG.reacquire_s + 1.0])
def test_a_lost_track_is_waited_for_up_to_reacquire_s(lost_s):
    """A track lost between actions holds the run (no action) until the tracker finds the object again, or
    ends it lost_tracking once reacquire_s has passed."""
    clock = SimClock()
    world = FakeWorld(np.eye(4))
    tracker = FakeTracker(world, clock, np.random.default_rng(0), noise_t=0.0, noise_R=0.0)
    hand = _RecordingHand(clock)
    Tg = np.eye(4)
    Tg[:3, :3] = R_x(1.5)
    source = _RelostTracker(tracker, clock, t_lost=0.35, lost_s=lost_s)
    control = ObjectControl(source, hand, clock, CFG)
    res = control.run(Tg)
    assert len(hand.actions) >= 3
    if lost_s < CFG.reacquire_s:
        assert res.status != "lost_tracking", res.reason
        assert len(control.reacquisitions) == 1
        t_wait, waited = control.reacquisitions[0]
        assert t_wait >= 0.35 and lost_s - 0.35 - 2 * CFG.poll_s < waited <= lost_s + 2 * CFG.poll_s
    else:
        assert res.status == "lost_tracking" and "reacquire_s" in res.reason
        assert control.reacquisitions == []


@pytest.mark.timeout(60)
def test_a_hand_fault_ends_the_run_and_the_log_keeps_what_the_hand_measured():
    clock = SimClock()
    world = FakeWorld(np.eye(4))
    tracker = FakeTracker(world, clock, np.random.default_rng(0), noise_t=0.0, noise_R=0.0)
    hand = _RecordingHand(clock, fault_at=3)
    Tg = np.eye(4)
    Tg[:3, :3] = R_x(1.5)
    res = ObjectControl(tracker, hand, clock, CFG).run(Tg)
    assert res.status == "hand_fault" and "overheated" in res.reason
    assert len(hand.actions) == res.n_actions == 3  # nothing was commanded after the fault
    assert [r.hand_state for r in res.log] == ["ok", "ok", "fault"]
    assert res.log[0].achieved == pytest.approx(0.5 * res.log[0].step)  # the hand's measurement, not the step
    assert math.isnan(res.log[-1].observed)


def test_config_validation():
    with pytest.raises(ValueError, match="rho"):
        ObjectControlConfig(rho=0.2, tau_R=0.1, planner="search")
    with pytest.raises(ValueError, match="planner"):
        ObjectControlConfig(planner="rrt")
    with pytest.raises(ValueError, match="sigma_R_min"):
        ObjectControlConfig(sigma_R=math.radians(50))
    with pytest.raises(ValueError, match="T_goal"):
        _scenario(0)[0].run(np.eye(3))


def test_config_from_toml_and_overrides(tmp_path):
    from control.core.config import load_configs
    from control.core.so3plan import PlannerCosts
    from qgait.errors import InputError

    p = tmp_path / "control.toml"
    p.write_text("[object_control]\ntau_R = 0.12\nT_center = [0.0, 0.01, 0.09]\n\n"
                 "[planner_costs]\nomega_z = 0.7\n")
    cfgs = load_configs(p, overrides=["object_control.max_actions=77", "planner_costs.t_regrasp_z=1.5"])
    oc, pc = cfgs["object_control"], cfgs["planner_costs"]
    assert (oc.tau_R, oc.T_center, oc.max_actions) == (0.12, (0.0, 0.01, 0.09), 77)
    assert (pc.omega_z, pc.t_regrasp_z) == (0.7, 1.5)
    assert cfgs["planner_costs"].omega_x == PlannerCosts().omega_x  # defaults where the file is silent
    assert set(cfgs) == {"object_control", "planner_costs"}
    p.write_text("[object_control]\ntau_r = 0.1\n")
    with pytest.raises(InputError, match="tau_r"):
        load_configs(p)
    with pytest.raises(InputError, match="not found"):
        load_configs(tmp_path / "missing.toml")


@pytest.mark.timeout(60)
def test_plot_of_action_log_is_written(tmp_path):
    from control.plots import plot_action_log

    ctrl, *_rest, Tg = _scenario(0)
    res = ctrl.run(Tg)
    out = plot_action_log(res, CFG, tmp_path / "log.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
    assert list(tmp_path.iterdir()) == [out]  # no temporary file left behind


@pytest.mark.timeout(60)
def test_small_tilt_is_finished_by_a_z_turn_alone():
    # tilt 0.03 rad < rho_hold: only rot_z actions; with a perfect hand and tracker the first one is the full
    # sigma_R = 10 deg toward the goal, and the run ends within the tolerance after ceil(0.5 / 10 deg) = 3 turns
    from control.core.rotations import R_z

    quiet = FakeHandConfig(gain_range=(1.0, 1.0), drift_rot_frac=0.0, drift_rot_abs=0.0, drift_trans=0.0,
                           slip_prob=0.0)
    ctrl, world, hand, _, Tg = _scenario(6, CFG, quiet, R_pair=(R_z(0.5) @ R_x(0.03), np.eye(3)),
                                         noise_t=0.0, noise_R=0.0)
    res = ctrl.run(Tg)
    rot = [r for r in res.log if r.mode.startswith("rot")]
    assert res.status == "reached" and _true_ok(world, Tg)
    assert [r.mode for r in rot] == ["rot_z"] * 3
    assert rot[0].step == pytest.approx(-math.radians(10.0))
    assert sum(r.step for r in rot) == pytest.approx(-0.5, abs=1e-6)


class _SaturatedSqueezeHand(FakeHand):
    """The fake hand with its squeeze at the end of its travel: trans_z moves nothing and measures 0 m."""

    def mode_action(self, action):
        if action.mode != "trans_z":
            return super().mode_action(action)
        self.actions.append(action)
        self.clock.wait(0.3)
        return HandOutcome(action.mode, float(action.step), 0.0, 0.3)


def _saturated_scenario(seed, z_off, goal_z_off, cfg=CFG):
    quiet = FakeHandConfig(drift_rot_frac=0.0, drift_rot_abs=0.0, drift_trans=0.0, slip_prob=0.0)
    c = np.array(cfg.T_center)
    T0, Tg = np.eye(4), np.eye(4)
    T0[:3, 3] = c + [0.0, 0.0, z_off]  # off centre along z by more than tau_T: recovery wants to squeeze
    Tg[:3, :3] = R_x(0.8) @ Rotation_z(1.2)
    Tg[:3, 3] = T0[:3, 3] + [0.0, 0.0, goal_z_off]
    clock = SimClock()
    world = FakeWorld(T0)
    hand = _SaturatedSqueezeHand(world, clock, np.random.default_rng([seed, 1]), quiet)
    tracker = FakeTracker(world, clock, np.random.default_rng([seed, 2]))
    return ObjectControl(tracker, hand, clock, cfg), world, hand, Tg


def Rotation_z(a):
    from control.core.rotations import R_z
    return R_z(a)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_saturated_squeeze_is_not_repeated_the_rotation_goes_on(seed):
    # recovery toward T_center along z is impossible (trans_z achieves 0 mm): after saturate_n such actions the
    # controller rotates instead of repeating the squeeze until the stall guard (80 actions)
    ctrl, world, hand, Tg = _saturated_scenario(seed, z_off=0.008, goal_z_off=0.0)
    res = ctrl.run(Tg)
    assert res.status == "reached", res.reason
    assert _true_ok(world, Tg)
    n_z = sum(a.mode == "trans_z" for a in hand.actions)
    # at most saturate_n tries per block of saturate_block actions
    assert n_z <= CFG.saturate_n * (1 + res.n_actions // CFG.saturate_block)
    run = longest = 0
    for a in hand.actions:
        run = run + 1 if a.mode == "trans_z" else 0
        longest = max(longest, run)
    assert longest <= CFG.saturate_n
    assert res.saturations and res.saturations[0][1] == "trans_z"


@pytest.mark.timeout(60)
def test_a_saturated_final_translation_ends_stalled_at_once_naming_the_mode():
    ctrl, world, hand, Tg = _saturated_scenario(3, z_off=0.0, goal_z_off=-0.008)
    res = ctrl.run(Tg)
    assert res.status == "stalled" and "trans_z" in res.reason and "saturated" in res.reason
    assert geodesic_angle(world.T_hand_obj[:3, :3], Tg[:3, :3]) <= CFG.tau_R  # the rotation was done
    assert res.n_actions < CFG.stall_window // 2


def test_a_dropped_object_ends_the_run_dropped():
    ctrl, world, hand, _, Tg = _scenario(6)
    ctrl.dropped = lambda: len(hand.actions) >= 4
    res = ctrl.run(Tg)
    assert res.status == "dropped" and res.n_actions == 4 and "left the hand" in res.reason


class _LaggingSource:
    """Estimates of frames on a ``period`` s grid, each available ``latency`` s after its capture time."""

    def __init__(self, clock, period, latency):
        self.clock, self.period, self.latency = clock, period, latency

    def latest(self):
        g = math.floor((self.clock.now() - self.latency) / self.period + 1e-9) * self.period
        return PoseSample(g, np.eye(4))


@pytest.mark.timeout(60)
def test_pose_ages_are_those_of_the_poses_the_decisions_took():
    """A pose taken before the last action ended is refused and not counted; each pose a decision takes after an
    action is ``latency`` old when it becomes available, plus at most one poll (the first, taken at the start, is
    whatever is newest then: up to a period older)."""
    clock = SimClock()
    hand = _RecordingHand(clock)  # each action takes 0.1 s
    period, latency = 0.05, 0.02  # 20 Hz frames: the newest at an action's end is up to 70 ms old
    Tg = np.eye(4)
    Tg[:3, :3] = R_x(0.6)
    cfg = ObjectControlConfig(max_actions=6)
    ctrl = ObjectControl(_LaggingSource(clock, period, latency), hand, clock, cfg)
    res = ctrl.run(Tg)
    assert res.n_actions >= 2
    ages = np.array(ctrl.pose_ages_s)
    assert len(ages) >= cfg.n_obs * (res.n_actions + 1)
    assert latency - 1e-9 <= ages[0] <= period + latency + 1e-9
    assert ages[1:].min() >= latency - 1e-9 and ages[1:].max() <= latency + cfg.poll_s + 1e-9, ages


class _TiltBiasedSource:
    """FakeTracker's poses with the tilt misread as a tracker at two views misreads it: turned about the hand's
    y axis by ``near`` rad while the object's yaw is within ``within`` rad of the goal's, by ``far`` otherwise."""

    def __init__(self, tracker, yaw_goal, within, near, far):
        self.tracker, self.yaw_goal, self.within, self.near, self.far = tracker, yaw_goal, within, near, far

    def latest(self):
        from control.core.ports import PoseSample
        from control.core.rotations import R_axis

        s = self.tracker.latest()
        if s is None:
            return None
        T = np.array(s.T_hand_obj, float)
        yaw = math.atan2(T[1, 0], T[0, 0])
        bias = self.near if abs(math.remainder(yaw - self.yaw_goal, 2 * math.pi)) < self.within else self.far
        T[:3, :3] = R_axis("y", bias) @ T[:3, :3]
        return PoseSample(s.t, T, s.state)


@pytest.mark.timeout(60)
def test_a_tilt_misread_across_rho_hold_near_the_goal_does_not_flip_the_z_finish():
    """True tilt 0.052 rad about the hand's y axis (just under rho_hold 0.06); the tracker reads 0.066 (over
    rho_hold, under the acting tolerance 0.07) within 12 deg of the goal's yaw and 0.043 farther out. Deciding on
    rho_hold alone, the plan flips to a z-x-z tour whenever the turn comes near (its first z turn, of the other
    sign, takes it away) and back to the z turn out there: +-0.175 rad turns until the stall guard (81 actions).
    With the hysteresis the z turn goes on and the run ends reached."""
    from control.core.rotations import R_axis, R_z

    quiet = FakeHandConfig(gain_range=(1.0, 1.0), drift_rot_frac=0.0, drift_rot_abs=0.0, drift_trans=0.0,
                           slip_prob=0.0)
    tilt = 0.052
    assert tilt < CFG.rho_hold < tilt + 0.014 < CFG.goal_margin * CFG.tau_R  # the case this test is about
    ctrl, world, hand, tracker, Tg = _scenario(6, CFG, quiet, R_pair=(R_z(0.5) @ R_axis("y", tilt), np.eye(3)),
                                                noise_t=0.0, noise_R=0.0)
    source = _TiltBiasedSource(tracker, 0.0, math.radians(12.0), near=0.014, far=-0.009)
    res = ObjectControl(source, hand, ctrl.clock, CFG).run(Tg)
    rot = [r for r in res.log if r.mode.startswith("rot")]
    assert res.status == "reached" and _true_ok(world, Tg), (res.status, [(r.mode, round(r.step, 3)) for r in rot])
    assert [r.mode for r in rot] == ["rot_z"] * len(rot) and len(rot) <= 4
    assert all(r.step < 0 for r in rot)  # every turn toward the goal: no flip


class _WakingSource(_LaggingSource):
    """A _LaggingSource whose ``wait`` returns when its next estimate is published (as StreamPoseSource.wait does
    on a PoseStream), never later than the timeout; it counts its waits."""

    waits = 0

    def wait(self, timeout_s):
        self.waits += 1
        now = self.clock.now()
        g_next = (math.floor((now - self.latency) / self.period + 1e-9) + 1) * self.period + self.latency
        self.clock.advance_to(min(g_next, now + timeout_s))


@pytest.mark.timeout(60)
def test_a_source_that_can_wait_for_its_next_estimate_is_waited_on_and_its_poses_are_taken_when_published():
    """With the source's own wait (no poll quantization) each pose after an action is taken exactly when it is
    published: its age is the latency, where a polling read adds up to one poll."""
    clock = SimClock()
    hand = _RecordingHand(clock)
    period, latency = 0.05, 0.02
    Tg = np.eye(4)
    Tg[:3, :3] = R_x(0.6)
    cfg = ObjectControlConfig(max_actions=6)
    assert cfg.poll_s < period  # so that a poll alone could not land on the publication times
    source = _WakingSource(clock, period, latency)
    ctrl = ObjectControl(source, hand, clock, cfg)
    res = ctrl.run(Tg)
    assert res.n_actions >= 2 and source.waits >= res.n_actions
    ages = np.array(ctrl.pose_ages_s[1:])
    assert np.allclose(ages, latency, atol=1e-9), ages
