"""The Dynamixel driver against the servo-bus emulator, through dynamixel-sdk over a real pty.

Every fault the driver guards against is injected in the emulator and must end as specified: recovered
within the retry budget, or a HandFault naming the servo, or a stop into the safe state. No goal outside
an actuator's configured tick range may ever reach the bus (checked on the emulator's goal log).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np
import pytest

from hand.driver import xm430
from hand.driver.dynamixel import DIRECT_LENGTH, INDIRECT_LENGTH, DynamixelHand
from hand.emulator.bus import BusEmulator
from hand.faults import CommunicationFault, ConnectionFault, HandFault, HardwareErrorFault, OverheatFault
from hand.modelq.description import load_description
from hand.modelq.executor import ModelQ

IDS = (1, 2, 3, 4)


@dataclass(frozen=True)
class Action:
    mode: str
    step: float


@pytest.fixture
def desc():
    return load_description()


@pytest.fixture
def emu():
    with BusEmulator(ids=IDS, seed=0, time_scale=4.0) as e:
        yield e


def assert_goals_in_range(emu, desc):
    assert emu.settle()
    for i in IDS:
        a = desc.actuators[i]
        log = emu.goal_log(i)
        assert log, f"no goal ever reached servo {i}"
        assert all(a.encoder_min <= g <= a.encoder_max for g in log), (i, min(log), max(log))


@pytest.mark.timeout(10)
def test_feedback_blocks():
    # torque 1 + error 1 + watchdog 1 + moving 1 + current 2 + velocity 4 + position 4 + temperature 1
    assert INDIRECT_LENGTH == 15
    assert DIRECT_LENGTH == 83  # 64..146 inclusive


@pytest.mark.timeout(60)
def test_enable_configures_every_servo(emu, desc):
    with DynamixelHand(desc, emu.path) as hand:
        for i in IDS:
            s, a = emu.servos[i], desc.actuators[i]
            assert s.get(xm430.OPERATING_MODE) == xm430.OPERATING_MODE_CURRENT_BASED_POSITION
            assert s.get(xm430.DRIVE_MODE) == xm430.DRIVE_MODE_TIME_BASED_PROFILE
            assert s.get(xm430.CURRENT_LIMIT) == 342  # 0.4 x 2.3 A = 0.92 A / 2.69 mA
            assert s.get(xm430.GOAL_CURRENT) == 342
            assert s.get(xm430.MIN_POSITION_LIMIT) == a.encoder_min
            assert s.get(xm430.MAX_POSITION_LIMIT) == a.encoder_max
            assert s.get(xm430.TORQUE_ENABLE) == 1
            assert s.get(xm430.BUS_WATCHDOG) == 15  # 0.3 s in 20 ms units
            assert s.get(xm430.indirect_address_register(5)) == xm430.PRESENT_CURRENT.address
        state = hand.read_state()
        assert state.actuators[2].ticks == 2048 and state.actuators[2].normalized == pytest.approx(0.5)
        assert 0.0 < state.actuators[1].current_a < desc.servo.overload_threshold_a
        assert state.actuators[3].temperature_c == pytest.approx(30.0)


@pytest.mark.timeout(60)
def test_one_megabaud_and_position_mode_refused():
    with pytest.raises(ValueError, match="Position mode .* no Current Limit"):
        load_description(operating_mode="position")
    desc = load_description(baudrate=1_000_000)
    with BusEmulator(ids=IDS, baudrate=1_000_000, time_scale=4.0) as emu, DynamixelHand(desc, emu.path) as hand:
        assert hand.bus.port.getBaudRate() == 1_000_000
        hand.send({2: 0.75})
        assert hand.wait_until_reached(10.0)
        assert abs(hand.read_state().actuators[2].ticks - desc.actuators[2].to_ticks(0.75)) <= 20


@pytest.mark.timeout(60)
def test_missing_port_wrong_model_and_missing_servo(desc):
    with pytest.raises(ConnectionFault, match="/dev/qgait-no-such-port does not exist"):
        DynamixelHand(desc, "/dev/qgait-no-such-port").connect()
    with BusEmulator(ids=(1, 2, 4)) as emu:
        with pytest.raises(ConnectionFault, match="servo 3") as info:
            DynamixelHand(desc, emu.path).connect()
        assert info.value.servo_id == 3
    with BusEmulator(ids=IDS) as emu:
        emu.servos[3].set(xm430.MODEL_NUMBER, 1060)
        with pytest.raises(ConnectionFault, match="servo 3 .* model number 1060"):
            DynamixelHand(desc, emu.path).connect()


@pytest.mark.timeout(60)
def test_a_latched_hardware_error_is_reported_at_the_start_of_motion(desc):
    with BusEmulator(ids=IDS) as emu:
        emu.set_hardware_error(2, 1 << 5)
        with pytest.raises(HardwareErrorFault, match="servo 2 .*overload error") as info, \
                DynamixelHand(desc, emu.path):
            pass
        assert info.value.names == ["overload error"]


@pytest.mark.timeout(90)
def test_gait_sequence_moves_the_servos(emu, desc):
    with DynamixelHand(desc, emu.path) as hand:
        q = ModelQ(hand, desc, settle=False)
        q.grasp()
        r = q.mode_action(Action("rot_z", math.radians(80.0)))
        assert [s.kind for s in r.contact_switches] == ["rot_z_regrasp"] and r.unreached == ()
        # rotary at -30 deg after the regrasp: its fraction of the rotary range, mapped onto the encoder range
        rotary, (lo, hi) = desc.actuators[2], desc.rotary_range_rad
        u = (math.radians(-30.0) - lo) / (hi - lo)
        expected = rotary.encoder_min + u * (rotary.encoder_max - rotary.encoder_min)
        assert abs(emu.servos[2].get(xm430.PRESENT_POSITION) - expected) <= desc.servo.position_tolerance_ticks + 1
        assert abs(emu.servos[1].get(xm430.PRESENT_POSITION) - desc.actuators[1].to_ticks(0.55)) <= 21
        r = q.mode_action(Action("rot_x", math.radians(20.0)))
        assert "realign" in [s.kind for s in r.contact_switches]
        centre = rotary.encoder_min + (0.0 - lo) / (hi - lo) * (rotary.encoder_max - rotary.encoder_min)
        assert abs(emu.servos[2].get(xm430.PRESENT_POSITION) - centre) <= 21
        # the file's pusher for a positive rot_x ends its push at contact closure + the push's tip travel
        g = desc.gait
        pusher = g.rot_x_positive_finger
        pushed = desc.actuators[pusher].to_ticks(g.finger_contact + math.radians(20.0) * g.push_lever_arm_m
                                                 / g.tip_travel_per_unit_m)
        assert abs(emu.servos[pusher].get(xm430.PRESENT_POSITION) - pushed) <= 21
        q.mode_action(Action("trans_y", 0.006))
        # finger 4 is mirror-mounted (direction -1 in the file): closing to 0.55 moves its shaft down from encoder_max
        assert abs(emu.servos[4].get(xm430.PRESENT_POSITION) - desc.actuators[4].to_ticks(0.55)) <= 21
        assert hand.events == []
    assert_goals_in_range(emu, desc)


@pytest.mark.timeout(60)
def test_dropped_replies_within_the_retry_budget_are_recovered(emu, desc):
    with DynamixelHand(desc, emu.path) as hand:
        emu.drop_replies(2, desc.servo.retries)  # 3 lost replies, 4 tries
        state = hand.read_state()
        assert state.actuators[2].ticks == 2048
        emu.corrupt_crc(3, 2)
        assert hand.read_state().actuators[3].ticks == 2048


@pytest.mark.timeout(60)
def test_dropped_replies_beyond_the_budget_fault_naming_the_servo(emu, desc):
    with DynamixelHand(desc, emu.path) as hand:
        emu.drop_replies(2, 100)
        with pytest.raises(CommunicationFault, match="servo 2 \\(rotary\\)") as info:
            hand.read_state()
        assert info.value.servo_id == 2 and "no status packet" in info.value.error


@pytest.mark.timeout(60)
def test_corrupted_crc_beyond_the_budget_faults_naming_the_servo(emu, desc):
    with DynamixelHand(desc, emu.path) as hand:
        emu.corrupt_crc(3, 100)
        with pytest.raises(CommunicationFault, match="servo 3 \\(finger_3\\)") as info:
            hand.read_state()
        assert info.value.servo_id == 3 and "Incorrect status packet" in info.value.error


@pytest.mark.timeout(60)
def test_hardware_error_stops_and_reports_the_bits(emu, desc):
    with DynamixelHand(desc, emu.path) as hand:
        hand.send({1: 0.6})
        emu.set_hardware_error(4, (1 << 2) | (1 << 5))
        with pytest.raises(HardwareErrorFault) as info:
            hand.wait_until_reached(10.0)
        fault = info.value
        assert fault.servo_id == 4 and fault.bits == 0x24
        assert fault.names == ["overheating error", "overload error"]
        assert "servo 4 (finger_4)" in str(fault) and "overheating error, overload error" in str(fault)
        with pytest.raises(HandFault, match="stopped"):
            hand.send({1: 0.0})
        assert emu.settle()
        for i in (1, 2, 3):  # held where they were: goal = present position
            s = emu.servos[i]
            assert abs(s.get(xm430.GOAL_POSITION) - s.get(xm430.PRESENT_POSITION)) <= 2
        assert emu.servos[4].get(xm430.TORQUE_ENABLE) == 0  # the servo's own shutdown


@pytest.mark.timeout(60)
def test_overheating_stops_with_an_error(emu, desc):
    with DynamixelHand(desc, emu.path) as hand:
        emu.set_temperature(1, 72.0)  # above our 70 C limit, below the servo's own 80 C shutdown
        with pytest.raises(OverheatFault, match="servo 1 \\(pair\\) is at 72 C") as info:
            hand.read_state()
        assert info.value.temperature_c == 72.0 and info.value.limit_c == 70.0
        assert emu.servos[1].get(xm430.HARDWARE_ERROR_STATUS) == 0


@pytest.mark.timeout(60)
def test_a_servo_that_disappears_is_a_fault_and_shutdown_still_completes(emu, desc):
    desc = dataclasses.replace(desc, servo=dataclasses.replace(desc.servo, safe_state="torque_off"))
    with pytest.raises(CommunicationFault) as info, DynamixelHand(desc, emu.path) as hand:
        q = ModelQ(hand, desc, settle=False)
        emu.remove_servo(3)
        q.mode_action(Action("rot_z", math.radians(10.0)))
    assert info.value.servo_id == 3 and "servo 3" in str(info.value)
    for i in (1, 2, 4):
        assert emu.servos[i].get(xm430.TORQUE_ENABLE) == 0


@pytest.mark.timeout(60)
def test_overload_holds_at_the_present_position(emu, desc):
    with DynamixelHand(desc, emu.path) as hand:
        emu.block(3, 2300.0)  # an obstacle 252 ticks on in finger 3's closing direction
        hand.send({3: 0.9})
        assert hand.wait_until_reached(10.0)
        assert [e.servo_id for e in hand.events] == [3] and hand.held == {3}
        event = hand.events[0]
        assert event.current_a > desc.servo.overload_threshold_a
        assert abs(event.held_at_ticks - 2300) <= 2
        assert emu.settle()
        assert abs(emu.servos[3].get(xm430.GOAL_POSITION) - 2300) <= 2
        # the servo's profile set-point ran on past the obstacle and returns to the hold at profile speed,
        # so the load falls within a bounded time (longer on a busy machine), not at once
        deadline = time.monotonic() + 5.0
        while abs(hand.read_state().actuators[3].current_a) >= desc.servo.overload_threshold_a:
            assert time.monotonic() < deadline, "the held servo still draws overload current after 5 s"
            time.sleep(0.05)


@pytest.mark.timeout(60)
def test_out_of_range_commands_never_reach_the_bus(emu, desc):
    with DynamixelHand(desc, emu.path) as hand:
        sent = hand.send_ticks({1: -500, 2: 99_999, 3: 5000, 4: 0})
        a = desc.actuators  # each clamped to the end of its encoder range it went past
        assert sent == {1: a[1].encoder_min, 2: a[2].encoder_max, 3: a[3].encoder_max, 4: a[4].encoder_min}
        hand.send({1: 1.7, 2: -3.0, 3: float("inf"), 4: -float("inf")})
        with pytest.raises(ValueError, match="NaN"):
            hand.send({2: float("nan")})
        q = ModelQ(hand, desc, settle=False)
        q.grasp()
        q.mode_action(Action("rot_z", math.radians(120.0)))
        q.mode_action(Action("trans_z", -0.015))
        assert emu.settle()
        assert 99_999 not in emu.goal_log(2) and 5000 not in emu.goal_log(3)
    assert_goals_in_range(emu, desc)
    pair = desc.actuators[1]
    assert emu.goal_log(1)[1:3] == [pair.encoder_min, pair.encoder_max]  # the clamped -500 and 1.7 (direction +1)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("safe_state", ["torque_off", "hold"])
def test_clean_shutdown_leaves_the_safe_state(emu, desc, safe_state):
    with DynamixelHand(desc, emu.path, safe_state=safe_state) as hand:
        hand.send({2: 0.8})
        hand.wait_until_reached(0.05)  # leave it moving
    assert emu.settle()
    for i in IDS:
        s = emu.servos[i]
        if safe_state == "torque_off":
            assert s.get(xm430.TORQUE_ENABLE) == 0
        else:
            assert s.get(xm430.TORQUE_ENABLE) == 1
            assert abs(s.get(xm430.GOAL_POSITION) - s.get(xm430.PRESENT_POSITION)) <= 2


@pytest.mark.timeout(60)
def test_an_exception_inside_the_context_applies_the_safe_state(emu, desc):
    with pytest.raises(RuntimeError, match="boom"), DynamixelHand(desc, emu.path, safe_state="torque_off"):
        raise RuntimeError("boom")
    assert all(emu.servos[i].get(xm430.TORQUE_ENABLE) == 0 for i in IDS)


@pytest.mark.timeout(60)
def test_reply_waits_block_on_the_port_instead_of_spinning(emu, desc, monkeypatch):
    """The SDK repeats a non-blocking read until a reply is whole; WaitingPort waits for bytes instead, so a read
    of the feedback (four status packets, ~17 ms on the wire at 57,600 baud) takes a few port reads, not hundreds,
    and a servo that does not answer still times out with the SDK's own fault."""
    from hand.driver import dynamixel as dx

    calls = [0]
    inner = dx.WaitingPort.readPort

    def counted(self, length):
        calls[0] += 1
        return inner(self, length)

    monkeypatch.setattr(dx.WaitingPort, "readPort", counted)
    with DynamixelHand(desc, emu.path) as hand:
        assert isinstance(hand.bus.port, dx.WaitingPort)
        calls[0] = 0
        n = 20
        for _ in range(n):
            hand.read_state()
        # four status packets a read, each read as it arrives (the spinning SDK loop read the port ~750 times)
        assert calls[0] <= 40 * n, calls[0] / n
        emu.servos[3].removed = True
        with pytest.raises(CommunicationFault, match="servo 3"):
            hand.bus.read_block(3, xm430.PRESENT_POSITION.address, 4, retries=0)


class _FakeTime:
    """hand.driver.dynamixel's ``time`` on a simulated clock: sleep advances it, nothing waits."""

    def __init__(self) -> None:
        self.t = 0.0

    def monotonic(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.t += max(dt, 0.0)


@pytest.mark.parametrize("read_s", [0.004, 0.025])
def test_feedback_reads_while_a_waypoint_runs_keep_the_poll_rate_schedule(monkeypatch, read_s):
    """wait_until_reached reads Present Position on a fixed start-to-start schedule (servo.poll_rate_hz): a read
    shorter than the period leaves the rate at poll_rate_hz, however long it takes; one longer than the period
    runs back to back, with no burst of reads to catch up."""
    from types import SimpleNamespace

    import hand.driver.dynamixel as dx

    clock = _FakeTime()
    monkeypatch.setattr(dx, "time", clock)
    settings = load_description().servo
    reads: list[float] = []

    def read_state():  # a servo short of its goal within its waypoint's time: on its way, never settled
        reads.append(clock.t)
        clock.t += read_s
        return SimpleNamespace(stamp_s=clock.t, actuators={1: SimpleNamespace(ticks=1000)})

    hand = SimpleNamespace(settings=settings, read_state=read_state, goals={1: 4000}, _held=set(), _stalled=set(),
                           events=[], _segment_end=math.inf, poll_period_s=1.0 / settings.poll_rate_hz)
    assert DynamixelHand.wait_until_reached(hand, 2.0) is False
    starts = list(np.diff(reads))
    period = 1.0 / settings.poll_rate_hz
    expected = max(period, read_s)
    assert all(abs(d - expected) < 1e-9 for d in starts[:-1]), starts  # the last one meets the deadline
    assert abs(len(reads) - 2.0 / expected) <= 2
