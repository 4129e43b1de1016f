"""The Model Q gait library: waypoints in range, contact switches, mode state carried across actions.

Hand-checked numbers use the explicit GaitParams P below (not the shipped file), so they do not move when
someone re-measures the hand.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pytest

from hand.faults import UnsupportedModeError
from hand.modelq.backend import ActuatorReading, HandState
from hand.modelq.description import DEFAULT_PARAMS_PATH, ActuatorSpec, load_description
from hand.modelq.executor import ModelQ
from hand.modelq.gaits import (
    CLEAR,
    HOLD,
    TOUCH,
    GaitParams,
    GaitState,
    plan_action,
    plan_home,
    plan_open,
    posture,
    rotary_to_normalized,
)
from hand.modelq.modes import ModeAction

P = GaitParams(
    rotary_min_rad=math.radians(-55.0), rotary_max_rad=math.radians(55.0), pair_grasp=0.55, pair_clear=0.35,
    finger_grasp=0.50, finger_contact=0.42, finger_clear=0.25, push_stroke_m=0.020, push_lever_arm_m=0.030,
    tip_travel_per_unit_m=0.12, trans_y_max_m=0.012, squeeze_stroke=0.15, squeeze_z_per_unit_m=0.06,
    trans_z_max_m=0.020, rot_speed_rad_s=0.6, trans_speed_m_s=0.02,
    actuator_speed_per_s={1: 1.0, 2: 1.2, 3: 1.0, 4: 1.0}, switch_settle_s=0.15, min_waypoint_s=0.05,
)


@dataclass(frozen=True)
class Action:
    mode: str
    step: float


def kinds(plan, kind):
    return [s for s in plan.switches if s.kind == kind]


def test_trans_x_and_unknown_modes_are_refused():
    with pytest.raises(UnsupportedModeError, match="trans_x"):
        plan_action(Action("trans_x", 0.01), GaitState(), P)
    with pytest.raises(UnsupportedModeError, match="unknown mode 'rot_y'"):
        plan_action(Action("rot_y", 0.1), GaitState(), P)
    with pytest.raises(ValueError, match="finite"):
        plan_action(Action("rot_z", float("nan")), GaitState(), P)


def test_rotary_mapping_hand_checked():
    assert rotary_to_normalized(0.0, P) == pytest.approx(0.5)
    assert rotary_to_normalized(math.radians(55.0), P) == pytest.approx(1.0)
    assert rotary_to_normalized(math.radians(-27.5), P) == pytest.approx(0.25)


def test_rot_z_80_then_80_regrasps_exactly_once_at_plus_55():
    first = plan_action(Action("rot_z", math.radians(80.0)), GaitState(), P)
    regrasps = kinds(first, "rot_z_regrasp")
    assert len(regrasps) == 1 and "+55.0 deg" in regrasps[0].detail
    # 0 -> +55 (55 deg), regrasp, rewind to -55, then the remaining 25 deg: -30 deg
    assert math.degrees(first.state.rotary_rad) == pytest.approx(-30.0)
    assert first.waypoints[-1].targets[2] == pytest.approx(25.0 / 110.0)
    labels = [w.label for w in first.waypoints]
    assert labels == ["rotary turns to its limit", "finger 3 + finger 4 grasp", "pair releases", "rotary rewinds",
                      "pair regrasps", "fingers 3+4 release", "rotary turns"]
    rewind = first.waypoints[3].targets
    # while the rotary winds back the pair is open and fingers 3+4 hold the object
    assert rewind == pytest.approx({1: 0.35, 2: 0.0, 3: 0.50, 4: 0.50})
    assert first.waypoints[0].targets[2] == pytest.approx(1.0)
    second = plan_action(Action("rot_z", math.radians(80.0)), first.state, P)
    assert kinds(second, "rot_z_regrasp") == []
    assert math.degrees(second.state.rotary_rad) == pytest.approx(50.0)
    assert second.waypoints[-1].targets[2] == pytest.approx(105.0 / 110.0)


def test_rot_z_large_and_negative_steps():
    big = plan_action(Action("rot_z", math.radians(200.0)), GaitState(), P)
    # 0->55 (55), regrasp, -55->55 (110, total 165), regrasp, -55->-20 (35)
    assert len(kinds(big, "rot_z_regrasp")) == 2
    assert math.degrees(big.state.rotary_rad) == pytest.approx(-20.0)
    neg = plan_action(Action("rot_z", math.radians(-60.0)), GaitState(), P)
    assert len(kinds(neg, "rot_z_regrasp")) == 1 and "-55.0 deg" in neg.switches[0].detail
    assert math.degrees(neg.state.rotary_rad) == pytest.approx(50.0)


def test_rot_z_duration_is_speed_limited():
    plan = plan_action(Action("rot_z", math.radians(30.0)), GaitState(), P)
    assert len(plan.waypoints) == 1
    # object speed 0.6 rad/s: 0.5236 / 0.6 = 0.8727 s (the rotary actuator alone would need 0.227 s)
    assert plan.duration_s == pytest.approx(math.radians(30.0) / 0.6)


def test_rot_x_pushes_use_up_the_stroke_and_re_engage():
    first = plan_action(Action("rot_x", math.radians(25.0)), GaitState(), P)
    assert [s.kind for s in first.switches] == ["engage"]
    assert first.state.push_finger == 3 and first.state.finger_3 == TOUCH and first.state.pair == HOLD
    # finger 3 at contact 0.42 plus tip travel 0.4363 rad x 0.03 m / 0.12 m per unit = 0.10908
    assert first.waypoints[-1].targets[3] == pytest.approx(0.42 + math.radians(25.0) * 0.03 / 0.12)
    assert first.waypoints[-1].targets[4] == pytest.approx(0.25)
    second = plan_action(Action("rot_x", math.radians(25.0)), first.state, P)
    assert len(kinds(second, "rot_x_reengage")) == 1 and kinds(second, "engage") == []
    labels = [w.label for w in second.waypoints]
    assert labels == ["finger 3 pushes to the end of its stroke", "finger 3 withdraws", "finger 3 re-engages",
                      "finger 3 pushes"]
    assert second.waypoints[0].targets[3] == pytest.approx(0.42 + 0.02 / 0.12)  # end of the 20 mm stroke
    assert second.waypoints[1].targets[3] == pytest.approx(0.25)  # withdrawn clear of the object
    assert second.waypoints[2].targets[3] == pytest.approx(0.42)  # re-engaged at contact
    # 50 deg in all = 26.18 mm of tip travel; 20 mm in the first stroke, 6.18 mm in the second
    assert second.state.push_used_m == pytest.approx(math.radians(50.0) * 0.03 - 0.02)
    assert second.waypoints[-1].targets[3] == pytest.approx(0.4715, abs=1e-4)


def test_rot_x_sign_chooses_the_pushing_finger():
    pos = plan_action(Action("rot_x", math.radians(10.0)), GaitState(), P)
    neg = plan_action(Action("rot_x", math.radians(-10.0)), pos.state, P)
    assert neg.state.push_finger == 4 and neg.state.finger_3 == CLEAR and neg.state.finger_4 == TOUCH
    assert neg.waypoints[-1].targets[4] == pytest.approx(0.42 + math.radians(10.0) * 0.03 / 0.12)
    assert neg.waypoints[-1].targets[3] == pytest.approx(0.25)


def test_rot_x_realigns_an_offset_rotary_first():
    state = GaitState(rotary_rad=math.radians(20.0))
    plan = plan_action(Action("rot_x", math.radians(5.0)), state, P)
    assert [s.kind for s in plan.switches] == ["realign", "engage"]
    rewind = next(w for w in plan.waypoints if w.label == "rotary rewinds")
    assert rewind.targets[2] == pytest.approx(0.5) and rewind.targets[1] == pytest.approx(0.35)
    assert plan.state.rotary_rad == 0.0


def test_trans_y_is_antagonistic_and_clipped():
    plan = plan_action(Action("trans_y", 0.006), GaitState(), P)
    assert [s.kind for s in plan.switches] == ["engage"]  # fingers 3+4 take the object first
    end = plan.waypoints[-1].targets
    assert end[3] == pytest.approx(0.50 - 0.05) and end[4] == pytest.approx(0.50 + 0.05)  # 6 mm / 0.12 m
    assert plan.achieved == pytest.approx(0.006)
    more = plan_action(Action("trans_y", 0.020), plan.state, P)
    assert more.achieved == pytest.approx(0.006) and more.state.y_offset_m == pytest.approx(0.012)
    assert more.waypoints[-1].targets[4] == pytest.approx(0.60)


def test_trans_z_squeezes_and_regrasps_per_stroke():
    one = plan_action(Action("trans_z", -0.005), GaitState(), P)
    # 5 mm at 0.06 m per unit squeeze: 0.08333 more closure on every finger
    assert one.waypoints[-1].targets == pytest.approx({1: 0.55 + 0.005 / 0.06, 2: 0.5, 3: 0.5 + 0.005 / 0.06,
                                                       4: 0.5 + 0.005 / 0.06})
    assert kinds(one, "trans_z_regrasp") == []
    two = plan_action(Action("trans_z", -0.005), one.state, P)
    # the stroke holds 9 mm: 4 mm more, regrasp (squeeze back to 0), then 1 mm
    assert len(kinds(two, "trans_z_regrasp")) == 1
    assert two.state.z_offset_m == pytest.approx(-0.010)
    assert two.state.squeeze_pair == pytest.approx(0.001 / 0.06)
    assert two.state.squeeze_34 == pytest.approx(0.001 / 0.06)
    clipped = plan_action(Action("trans_z", 0.050), GaitState(pair=HOLD, finger_3=HOLD, finger_4=HOLD), P)
    assert clipped.achieved == pytest.approx(0.020)


def test_every_mode_stays_in_range_over_a_long_random_sequence():
    desc = load_description()
    params = desc.gait
    rng = np.random.default_rng(7)
    state = GaitState()
    steps = {"rot_x": 1.2, "rot_z": 2.5, "trans_y": 0.02, "trans_z": 0.03}
    modes = sorted(steps)
    for _ in range(300):
        mode = modes[rng.integers(len(modes))]
        plan = plan_action(Action(mode, float(rng.uniform(-1.0, 1.0)) * steps[mode]), state, params)
        for w in plan.waypoints:
            assert set(w.targets) == {1, 2, 3, 4}
            assert all(0.0 <= u <= 1.0 for u in w.targets.values()), (mode, w)
            assert w.duration_s >= params.min_waypoint_s
            assert params.rotary_min_rad - 1e-12 <= w.state.rotary_rad <= params.rotary_max_rad + 1e-12
        assert plan.waypoints == () or plan.waypoints[-1].state == plan.state
        state = plan.state
        assert posture(state, params) == pytest.approx(plan.waypoints[-1].targets if plan.waypoints else
                                                        posture(state, params))
    assert all(0.0 <= u <= 1.0 for u in plan_home(state, params).waypoints[0].targets.values())
    assert plan_open(state, params).waypoints[0].targets[2] == pytest.approx(posture(state, params)[2])


def test_actuator_tick_mapping_as_openhand():
    a = ActuatorSpec(4, "finger_4", 400, 3100, direction=-1)
    assert a.to_ticks(0.0) == 3100 and a.to_ticks(1.0) == 400 and a.to_ticks(0.25) == 2425
    assert a.to_ticks(1.7) == 400 and a.to_ticks(-2.0) == 3100
    assert a.clamp_ticks(5000) == 3100 and a.clamp_ticks(-7) == 400 and a.clamp_ticks(float("inf")) == 3100
    assert a.to_normalized(2425) == pytest.approx(0.25)
    with pytest.raises(ValueError, match="NaN"):
        a.to_ticks(float("nan"))
    b = ActuatorSpec(2, "rotary", 1422, 2674)
    assert b.to_ticks(0.5) == 2048


def test_shipped_description_and_its_validation(tmp_path):
    desc = load_description()
    assert sorted(desc.actuators) == [1, 2, 3, 4]
    assert math.degrees(desc.rotary_range_rad[1] - desc.rotary_range_rad[0]) == pytest.approx(110.0)
    assert desc.servo.current_limit_a == pytest.approx(0.92)
    assert len(desc.fingers) == 4 and {f.actuator for f in desc.fingers} == {1, 3, 4}
    # finger 3's speed: 3 rad/s over 2700 ticks (4.1417 rad) = 0.7243 of its range per second
    assert desc.gait.actuator_speed_per_s[3] == pytest.approx(3.0 / (2700 * 2 * math.pi / 4096))
    text = DEFAULT_PARAMS_PATH.read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace('safe_state = "hold"', 'safe_state = "explode"'))
    with pytest.raises(ValueError, match="bad.toml.*safe_state"):
        load_description(bad)
    bad.write_text(text.replace("pair_grasp = 0.55", "pair_grasp = 0.95"))
    with pytest.raises(ValueError, match=r"\[gait\]"):
        load_description(bad)
    bad.write_text(text + "\n[extra]\n")
    load_description(bad)  # unknown top-level tables are ignored, unknown keys in known ones are not
    bad.write_text(text.replace("retries = 3", "retries = 3\nretires = 4"))
    with pytest.raises(ValueError, match="retires"):
        load_description(bad)


class FakeBackend:
    """Records every command and its duration; the actuators make ``reach`` of each commanded motion (1: all of it;
    ``stuck``: ids that never move)."""

    def __init__(self, reach: float = 1.0, stuck: tuple[int, ...] = ()):
        self.sent: list[dict[int, float]] = []
        self.durations: list[float | None] = []
        self.current = {1: 0.0, 2: 0.5, 3: 0.0, 4: 0.0}
        self.reach, self.stuck = reach, stuck

    def send(self, targets, duration_s=None):
        self.sent.append(dict(targets))
        self.durations.append(duration_s)
        for i, u in targets.items():
            if i not in self.stuck:
                self.current[i] += self.reach * (u - self.current[i])

    def wait_until_reached(self, timeout_s):
        assert timeout_s > 0
        return True

    def read_state(self):
        return HandState({i: ActuatorReading(i, 0, u) for i, u in self.current.items()}, 0.0)


def test_modelq_drives_a_backend_and_carries_state():
    backend = FakeBackend()
    desc = load_description()
    desc = replace(desc, gait=P)
    hand = ModelQ(backend, desc, settle=False)
    r1 = hand.mode_action(Action("rot_z", math.radians(80.0)))
    assert r1.waypoints_sent == len(backend.sent) == 7
    assert [s.kind for s in r1.contact_switches] == ["rot_z_regrasp"]
    assert r1.duration_s > 0 and r1.unreached == ()
    r2 = hand.mode_action(Action("rot_z", math.radians(80.0)))
    assert r2.contact_switches == () and math.degrees(hand.state.rotary_rad) == pytest.approx(50.0)
    n = len(backend.sent)
    with pytest.raises(UnsupportedModeError):
        hand.mode_action(Action("trans_x", 0.01))
    assert len(backend.sent) == n  # nothing was sent for the refused action
    backend.current[2] = 0.25
    hand.sync_rotary_from_backend()
    assert math.degrees(hand.state.rotary_rad) == pytest.approx(-27.5)


def test_achieved_is_measured_from_the_readings_not_copied_from_the_plan():
    desc = replace(load_description(), gait=P)
    full = ModelQ(FakeBackend(), desc, settle=False)
    r = full.mode_action(Action("rot_z", math.radians(30.0)))
    assert r.planned == pytest.approx(math.radians(30.0)) and r.achieved == pytest.approx(math.radians(30.0))
    assert full.backend.durations == [pytest.approx(w) for w in [math.radians(30.0) / 0.6]]  # planned duration sent
    # the rotary makes 80 % of the 30 deg turn it was sent (from 0 deg, at the middle of its range): 24 deg
    short = ModelQ(FakeBackend(reach=0.8), desc, settle=False)
    short.backend.current = posture(GaitState(), P)
    r = short.mode_action(Action("rot_z", math.radians(30.0)))
    assert r.achieved == pytest.approx(math.radians(24.0)) and r.readings.normalized[2] < posture(r.state, P)[2]
    # a push finger that never moves: the plan says 10 deg, the readings say nothing happened
    stuck = ModelQ(FakeBackend(stuck=(3,)), desc, settle=False)
    stuck.backend.current = posture(GaitState(), P)
    r = stuck.mode_action(Action("rot_x", math.radians(10.0)))
    assert r.planned == pytest.approx(math.radians(10.0)) and r.achieved == pytest.approx(0.0)


def test_control_mode_actions_are_accepted():
    plan = plan_action(ModeAction("rot_z", math.radians(80.0)), GaitState(), P)
    assert len(kinds(plan, "rot_z_regrasp")) == 1
