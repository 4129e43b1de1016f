"""The kinematic world as a HandBackend: ModelQ and the gait library drive it, the object follows its actuators."""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hand.faults import UnsupportedModeError
from hand.modelq.description import load_description
from hand.modelq.executor import ModelQ
from hand.modelq.gaits import GaitState, plan_action, posture, waypoint_motion
from hand.worlds.contact import contacts_of, object_motion
from hand.worlds.kinematic import KinematicConfig, KinematicWorld
from qgait.clock import SimClock
from synth_data.scene.grasp_noise import GraspNoise

DESC = load_description()
P = DESC.gait
QUIET = KinematicConfig(slip_prob=0.0, switch_deg=(0.0, 0.0), switch_trans=0.0, drift_rot_abs=0.0,
                        drift_rot_frac=0.0, drift_trans=0.0)
LO, HI = GraspNoise().gain_range


def start_pose(z: float = 0.07) -> np.ndarray:
    T = np.eye(4)
    T[2, 3] = z
    return T


def act(mode: str, step: float) -> SimpleNamespace:
    return SimpleNamespace(mode=mode, step=step)


def make(seed: int = 0, cfg: KinematicConfig | None = None):
    clock = SimClock()
    world = KinematicWorld(start_pose(), np.random.default_rng(seed), clock, cfg or KinematicConfig(), DESC)
    return world, ModelQ(world, DESC, settle=False, clock=clock), clock


def motion_of(world, hand, action):
    """Hand-frame rotation vector and translation an action caused, and ModelQ's result."""
    before = world.T_hand_obj
    r = hand.mode_action(action)
    after = world.T_hand_obj
    rv = Rotation.from_matrix(after[:3, :3] @ before[:3, :3].T).as_rotvec()
    return rv, after[:3, 3] - before[:3, 3], r


def test_the_contact_model_reproduces_the_gait_librarys_motion_and_switches():
    # from actuator positions alone, every waypoint of a long random gait sequence moves the object exactly as the
    # gait library planned it, and a finger (re)takes the object exactly where the plan's holding set grows
    rng = np.random.default_rng(7)
    state, y = GaitState(), 0.0
    u = posture(state, P)
    steps = {"rot_x": 1.2, "rot_z": 2.5, "trans_y": 0.02, "trans_z": 0.03}
    n = 0
    for _ in range(300):
        mode = sorted(steps)[rng.integers(4)]
        plan = plan_action(act(mode, float(rng.uniform(-1.0, 1.0)) * steps[mode]), state, P)
        prev = state
        for wp in plan.waypoints:
            m, before, after = object_motion(u, wp.targets, y, P)
            assert m == pytest.approx(np.array(waypoint_motion(prev, wp.state, P)), abs=1e-9), (mode, wp.label)
            assert after.newly_touching(before) == bool(wp.state.holding - prev.holding), (mode, wp.label)
            y, u, prev = y + m[2], dict(wp.targets), wp.state
            n += 1
        state = plan.state
    assert n > 1000


def test_contacts_at_the_starting_grasp():
    c = contacts_of(posture(GaitState(), P), 0.0, P)
    assert (c.pair, c.finger_3, c.finger_4) == (True, False, False)


@pytest.mark.parametrize("seed", range(5))
def test_rot_z_turns_about_hand_z_with_gain_in_range(seed):
    world, hand, _ = make(seed, QUIET)
    rv, dt, r = motion_of(world, hand, act("rot_z", 0.2))
    assert LO * 0.2 - 1e-9 <= rv[2] <= HI * 0.2 + 1e-9
    assert abs(rv[0]) < 1e-9 and abs(rv[1]) < 1e-9
    assert np.allclose(dt, 0.0, atol=1e-12)  # about the object's own centre
    assert r.achieved == pytest.approx(0.2)  # the rotary's Present Position turned the whole step


@pytest.mark.parametrize("seed", range(5))
def test_rot_x_rolls_about_hand_x_with_gain_in_range(seed):
    world, hand, _ = make(seed, QUIET)
    rv, _, r = motion_of(world, hand, act("rot_x", -0.25))
    assert -HI * 0.25 - 1e-9 <= rv[0] <= -LO * 0.25 + 1e-9
    assert abs(rv[1]) < 1e-9 and abs(rv[2]) < 1e-9
    assert r.achieved == pytest.approx(-0.25)


def test_gain_is_drawn_per_motion_and_recorded():
    world, hand, _ = make(3, QUIET)
    rv, _, _ = motion_of(world, hand, act("rot_z", 0.3))
    assert rv[2] == pytest.approx(world.log[-1].gain * 0.3, abs=1e-9)
    _, dt, _ = motion_of(world, hand, act("trans_y", 0.004))
    assert dt[1] == pytest.approx(world.log[-1].gain * 0.004, abs=1e-12)
    assert LO <= world.log[-1].gain <= HI


def test_translations_move_along_y_and_z():
    world, hand, _ = make(0, QUIET)
    _, dy, _ = motion_of(world, hand, act("trans_y", 0.005))
    assert LO * 0.005 <= dy[1] <= HI * 0.005 and abs(dy[0]) < 1e-12 and abs(dy[2]) < 1e-12
    _, dz, r = motion_of(world, hand, act("trans_z", -0.004))
    assert -HI * 0.004 <= dz[2] <= -LO * 0.004 and abs(dz[1]) < 1e-12
    assert r.achieved == pytest.approx(-0.004)


def test_trans_x_is_refused_and_nothing_moves():
    world, hand, clock = make()
    T, t = world.T_hand_obj, clock.now()
    with pytest.raises(UnsupportedModeError, match="trans_x"):
        hand.mode_action(act("trans_x", 0.01))
    assert clock.now() == t and np.array_equal(world.T_hand_obj, T) and world.log == []


def test_durations_are_the_gait_plans():
    world, hand, clock = make()
    for a in (act("rot_z", 0.3), act("rot_x", 0.4), act("trans_y", 0.003), act("trans_z", -0.003),
              act("rot_z", -1.2)):
        planned = plan_action(a, hand.state, P).duration_s
        t0 = clock.now()
        r = hand.mode_action(a)
        assert r.duration_s > 0 and r.duration_s == pytest.approx(planned)
        assert clock.now() == pytest.approx(t0 + planned) and r.elapsed_s == pytest.approx(planned)


def test_rot_z_from_rest_moves_actuators_and_object_linearly_on_the_clock():
    # pair holds, rotary at 0: one waypoint of step / rot_speed_rad_s s (the object's speed limit)
    world, hand, clock = make(1, QUIET)
    step = 0.3
    hand.mode_action(act("rot_z", step))
    d = step / P.rot_speed_rad_s
    assert clock.now() == pytest.approx(d)
    turned = world.log[-1].gain * step
    half = Rotation.from_matrix(world.pose_at(d / 2)[:3, :3]).as_rotvec()
    assert half == pytest.approx([0.0, 0.0, turned / 2], abs=1e-9)
    assert world.posture_at(d / 2).rotary_rad == pytest.approx(step / 2)
    u_half = world.actuators_at(d / 2)[2]
    assert u_half == pytest.approx((posture(GaitState(), P)[2] + hand.backend.read_state().normalized[2]) / 2)
    traj = world.trajectory(60.0)
    assert [t for t, _ in traj[:3]] == pytest.approx([0.0, 1 / 60, 2 / 60]) and traj[-1][0] == pytest.approx(d)


def test_readings_follow_the_actuators_and_a_new_target_cuts_the_motion():
    world, _, clock = make(0, dataclasses.replace(QUIET, gain_range=(1.0, 1.0)))
    u0 = world.read_state().normalized[2]
    world.send({2: 1.0}, duration_s=2.0)
    assert not world.wait_until_reached(0.5)  # timed out a quarter of the way
    assert clock.now() == pytest.approx(0.5)
    r = world.read_state()
    assert r.normalized[2] == pytest.approx(u0 + 0.25 * (1.0 - u0)) and r.stamp_s == pytest.approx(0.5)
    assert r.actuators[2].ticks == DESC.actuators[2].to_ticks(r.normalized[2])
    world.send({2: u0}, duration_s=0.5)  # back from where it is now
    assert world.wait_until_reached(10.0) and clock.now() == pytest.approx(1.0)
    assert world.read_state().normalized[2] == pytest.approx(u0)
    assert Rotation.from_matrix(world.T_hand_obj[:3, :3]).magnitude() < 1e-9  # there and back again (gain 1)


def test_regrasp_at_the_rotary_limit_jumps_and_rewinds():
    world, hand, _ = make(2, KinematicConfig(slip_prob=0.0))
    r = hand.mode_action(act("rot_z", math.radians(70.0)))  # past the +55 deg limit: one regrasp
    assert "rot_z_regrasp" in [s.kind for s in r.contact_switches]
    assert sum(m.jump for m in world.log) >= 1
    assert hand.state.rotary_rad == pytest.approx(P.rotary_min_rad + math.radians(70.0) - P.rotary_max_rad)
    assert world.read_state().normalized[2] == pytest.approx(posture(hand.state, P)[2])


def test_pushing_finger_touches_and_rolls_with_the_object():
    world, hand, clock = make(0, QUIET)
    pusher = world.params.rot_x_positive_finger  # 3 or 4: reach index pusher - 1, push index pusher - 3
    assert world.posture_at(0.0).reach[pusher - 1] > 1.0  # the pusher clear at the start
    hand.mode_action(act("rot_x", 0.3))
    p = world.finger_posture()
    assert p.reach[pusher - 1] == 1.0 and p.push_rad[pusher - 3] == pytest.approx(0.3)  # 0.3 rad of push so far


def test_same_seed_same_world_other_seed_other_world():
    actions = [act("rot_z", 0.2), act("rot_x", 0.3), act("trans_y", 0.002), act("rot_z", -0.4)]

    def run(seed):
        world, hand, clock = make(seed)
        for a in actions:
            hand.mode_action(a)
        return world.T_hand_obj, clock.now()

    (Ta, ta), (Tb, tb), (Tc, _) = run(5), run(5), run(6)
    assert np.array_equal(Ta, Tb) and ta == tb
    assert not np.allclose(Ta, Tc)


def test_slips_happen_with_low_gain():
    world, hand, _ = make(0, KinematicConfig(slip_prob=1.0))
    rv, _, _ = motion_of(world, hand, act("rot_z", 0.3))
    lo, hi = GraspNoise().slip_gain
    assert world.log[-1].slip and abs(rv[2]) <= hi * 0.3 + 0.05


def test_translation_past_the_gait_range_does_nothing():
    world, hand, clock = make(0, QUIET)
    r = hand.mode_action(act("trans_y", 0.02))  # clipped to trans_y_max_m by the gait library
    assert r.planned == pytest.approx(P.trans_y_max_m) and r.achieved == pytest.approx(P.trans_y_max_m)
    T, t = world.T_hand_obj, clock.now()
    r = hand.mode_action(act("trans_y", 0.003))
    assert r.waypoints_sent == 0 and r.achieved == 0.0
    assert clock.now() == t and np.array_equal(world.T_hand_obj, T)


def test_push_moves_the_object_at_once_and_cuts_the_motion_under_way():
    clock = SimClock()
    world = KinematicWorld(np.eye(4), np.random.default_rng(0), clock, KinematicConfig())
    world.send({2: 0.8}, 2.0)  # a rotary turn under way
    clock.wait(0.5)
    before = world.object_pose()
    world.push(np.array([0.1, 0.0, 0.0]), np.array([0.0, 0.0, 0.003]))
    after = world.object_pose()
    rv = Rotation.from_matrix(after[:3, :3] @ before[:3, :3].T).as_rotvec()
    np.testing.assert_allclose(rv, [0.1, 0.0, 0.0], atol=1e-9)
    assert after[2, 3] - before[2, 3] == pytest.approx(0.003, abs=1e-9)
    clock.wait(2.0)
    np.testing.assert_allclose(world.object_pose(), after, atol=1e-12)  # the cut turn does not go on
    with pytest.raises(ValueError):
        world.push(np.array([math.nan, 0.0, 0.0]), np.zeros(3))
