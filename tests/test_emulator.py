"""The servo-bus emulator, with dynamixel-sdk itself as the client over the real pseudo-terminal."""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sdk = pytest.importorskip("dynamixel_sdk")

from hand.driver import protocol2 as p2  # noqa: E402
from hand.driver import xm430 as xm  # noqa: E402
from hand.emulator import servo as es  # noqa: E402
from hand.emulator.bus import BusEmulator  # noqa: E402

pytestmark = pytest.mark.timeout(30)
REPO = Path(__file__).resolve().parents[1]
IDS = (1, 2, 3, 4)


@pytest.fixture
def bus():
    """A running emulator (4 servos, emulated time 4x real), an open PortHandler and a PacketHandler."""
    with BusEmulator(ids=IDS, seed=0, time_scale=4.0) as emu:
        port = sdk.PortHandler(emu.path)
        assert port.openPort()
        assert port.setBaudRate(57600)
        yield emu, port, sdk.PacketHandler(2.0)
        port.closePort()


def wait_until(predicate, timeout_s: float = 10.0, period_s: float = 0.02) -> bool:
    """Poll ``predicate`` until true or ``timeout_s`` real seconds pass; returns its last value."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period_s)
    return bool(predicate())


def ok_write(ph, port, servo_id, reg: xm.Register, value: int) -> None:
    writer = {1: ph.write1ByteTxRx, 2: ph.write2ByteTxRx, 4: ph.write4ByteTxRx}[reg.size]
    result, error = writer(port, servo_id, reg.address, value & ((1 << (8 * reg.size)) - 1))
    assert (result, error) == (sdk.COMM_SUCCESS, 0), (reg, value, result, error)


def read(ph, port, servo_id, reg: xm.Register) -> int:
    data, result, error = ph.readTxRx(port, servo_id, reg.address, reg.size)
    assert result == sdk.COMM_SUCCESS, ph.getTxRxResult(result)
    return int.from_bytes(bytes(data), "little", signed=reg.signed)


def sync_read(port, ph, ids, reg: xm.Register):
    group = sdk.GroupSyncRead(port, ph, reg.address, reg.size)
    for i in ids:
        assert group.addParam(i)
    result = group.txRxPacket()
    values = {}
    if result == sdk.COMM_SUCCESS:
        for i in ids:
            assert group.isAvailable(i, reg.address, reg.size)
            raw = group.getData(i, reg.address, reg.size)
            values[i] = raw - (1 << 32) if reg.signed and raw >= 1 << 31 else raw
    return result, values


def sync_write_goals(port, ph, goals: dict[int, int]) -> None:
    group = sdk.GroupSyncWrite(port, ph, xm.GOAL_POSITION.address, 4)
    for i, goal in goals.items():
        assert group.addParam(i, list((goal & 0xFFFFFFFF).to_bytes(4, "little")))
    assert group.txPacket() == sdk.COMM_SUCCESS


# ---------------------------------------------------------------------------- basics


def test_ping_returns_model_number_of_every_servo(bus):
    emu, port, ph = bus
    for i in IDS:
        model, result, error = ph.ping(port, i)
        assert (model, result, error) == (1020, sdk.COMM_SUCCESS, 0)
    _, result, _ = ph.ping(port, 9)
    assert result == sdk.COMM_RX_TIMEOUT
    assert [(pkt.id, pkt.instruction) for pkt in emu.packet_log] == [(i, p2.PING) for i in (*IDS, 9)]
    assert emu.packet_log() == emu.packet_log and emu.packet_log[0].params == b""


def test_read_defaults_and_write_registers(bus):
    _, port, ph = bus
    assert read(ph, port, 2, xm.MODEL_NUMBER) == 1020
    assert read(ph, port, 2, xm.PRESENT_POSITION) == 2048
    assert read(ph, port, 2, xm.CURRENT_LIMIT) == 1193
    assert read(ph, port, 2, xm.TEMPERATURE_LIMIT) == 80
    ok_write(ph, port, 2, xm.LED, 1)
    assert read(ph, port, 2, xm.LED) == 1
    ok_write(ph, port, 2, xm.PROFILE_VELOCITY, 123)
    assert read(ph, port, 2, xm.PROFILE_VELOCITY) == 123
    ok_write(ph, port, 2, xm.GOAL_CURRENT, -300)
    assert read(ph, port, 2, xm.GOAL_CURRENT) == -300
    assert read(ph, port, 3, xm.PROFILE_VELOCITY) == 0  # other servos untouched


def test_refused_writes_carry_the_emanual_error_numbers(bus):
    _, port, ph = bus
    # read-only register: Access error
    assert ph.write4ByteTxRx(port, 1, xm.PRESENT_POSITION.address, 100) == (sdk.COMM_SUCCESS, p2.ERR_ACCESS)
    # 2 bytes into a 4-byte register: Data Length error
    assert ph.write2ByteTxRx(port, 1, xm.GOAL_POSITION.address, 100) == (sdk.COMM_SUCCESS, p2.ERR_DATA_LENGTH)
    # operating mode 2 does not exist: Data Range error
    assert ph.write1ByteTxRx(port, 1, xm.OPERATING_MODE.address, 2) == (sdk.COMM_SUCCESS, p2.ERR_DATA_RANGE)
    # goal current above Current Limit: Data Limit error, value unchanged
    assert ph.write2ByteTxRx(port, 1, xm.GOAL_CURRENT.address, 1500) == (sdk.COMM_SUCCESS, p2.ERR_DATA_LIMIT)
    assert read(ph, port, 1, xm.GOAL_CURRENT) == 1193
    # Profile Velocity above Velocity Limit (44, default 200): Data Limit error
    assert ph.write4ByteTxRx(port, 1, xm.PROFILE_VELOCITY.address, 201) == (sdk.COMM_SUCCESS, p2.ERR_DATA_LIMIT)
    # a read past the end of the modelled table: Access error
    _, result, error = ph.readTxRx(port, 1, 650, 20)
    assert (result, error) == (sdk.COMM_SUCCESS, p2.ERR_ACCESS)


def test_eeprom_write_refused_while_torque_is_on(bus):
    _, port, ph = bus
    ok_write(ph, port, 1, xm.OPERATING_MODE, xm.OPERATING_MODE_CURRENT_BASED_POSITION)
    ok_write(ph, port, 1, xm.TORQUE_ENABLE, 1)
    result, error = ph.write1ByteTxRx(port, 1, xm.OPERATING_MODE.address, xm.OPERATING_MODE_POSITION)
    assert (result, error) == (sdk.COMM_SUCCESS, p2.ERR_ACCESS)
    result, error = ph.write4ByteTxRx(port, 1, xm.MAX_POSITION_LIMIT.address, 3000)
    assert (result, error) == (sdk.COMM_SUCCESS, p2.ERR_ACCESS)
    assert read(ph, port, 1, xm.OPERATING_MODE) == xm.OPERATING_MODE_CURRENT_BASED_POSITION
    ok_write(ph, port, 1, xm.TORQUE_ENABLE, 0)
    ok_write(ph, port, 1, xm.OPERATING_MODE, xm.OPERATING_MODE_POSITION)
    assert read(ph, port, 1, xm.OPERATING_MODE) == xm.OPERATING_MODE_POSITION


def test_status_packet_with_header_bytes_is_stuffed_and_the_sdk_unstuffs_it(bus):
    _, port, ph = bus
    ok_write(ph, port, 1, xm.GOAL_PWM, -1)  # FF FF
    ok_write(ph, port, 1, xm.GOAL_CURRENT, -3)  # FD FF
    data, result, error = ph.readTxRx(port, 1, xm.GOAL_PWM.address, 4)
    assert (result, error, bytes(data)) == (sdk.COMM_SUCCESS, 0, b"\xff\xff\xfd\xff")


def test_status_return_level_one_answers_reads_only(bus):
    _, port, ph = bus
    assert ph.write1ByteTxOnly(port, 3, xm.STATUS_RETURN_LEVEL.address, 1) == sdk.COMM_SUCCESS
    time.sleep(0.05)
    assert read(ph, port, 3, xm.STATUS_RETURN_LEVEL) == 1
    result, _ = ph.write1ByteTxRx(port, 3, xm.LED.address, 1)
    assert result == sdk.COMM_RX_TIMEOUT  # the write was obeyed but not answered
    assert read(ph, port, 3, xm.LED) == 1
    model, result, _ = ph.ping(port, 3)
    assert (model, result) == (1020, sdk.COMM_SUCCESS)  # PING always answers


# ---------------------------------------------------------------------------- motion


def test_sync_write_goal_and_sync_read_show_motion_at_profile_velocity(bus):
    emu, port, ph = bus
    for i in IDS:
        ok_write(ph, port, i, xm.PROFILE_VELOCITY, 50)  # 50 x 0.229 rpm = 781.7 ticks/s
        ok_write(ph, port, i, xm.TORQUE_ENABLE, 1)
    sync_write_goals(port, ph, {1: 4000, 2: 500, 3: 2048, 4: 2600})  # >= 2 emulated s of travel for 1, 2
    assert emu.settle()
    assert [emu.goal_log(i) for i in IDS] == [[4000], [500], [2048], [2600]]

    # Realtime Tick (120, emulated ms) and Present Position (132) in one snapshot per servo
    group = sdk.GroupSyncRead(port, ph, xm.REALTIME_TICK.address, 16)
    for i in IDS:
        group.addParam(i)

    def snapshot():
        assert group.txRxPacket() == sdk.COMM_SUCCESS
        return {i: (group.getData(i, 120, 2), group.getData(i, 132, 4), group.getData(i, 128, 4),
                    group.getData(i, 122, 1)) for i in IDS}

    first = snapshot()
    time.sleep(0.1)
    second = snapshot()
    expected = 50 * xm.VELOCITY_UNIT_RPM * xm.TICKS_PER_REV / 60.0
    for i, sign in ((1, 1), (2, -1)):
        dt = ((second[i][0] - first[i][0]) % 32768) / 1000.0
        speed = (second[i][1] - first[i][1]) / dt
        assert speed == pytest.approx(sign * expected, rel=0.03)
        velocity = second[i][2] - (1 << 32) if second[i][2] >= 1 << 31 else second[i][2]
        assert velocity == sign * 50  # Present Velocity in 0.229 rpm units
        assert second[i][3] == 1  # Moving
    assert second[3][1] == 2048 and second[3][3] == 0
    final = {1: 4000, 2: 500, 3: 2048, 4: 2600}
    assert wait_until(lambda: sync_read(port, ph, IDS, xm.PRESENT_POSITION)[1] == final)
    assert read(ph, port, 1, xm.MOVING) == 0


def test_bulk_write_and_bulk_read_address_each_servo_separately(bus):
    emu, port, ph = bus
    write = sdk.GroupBulkWrite(port, ph)
    assert write.addParam(1, xm.LED.address, 1, [1])
    assert write.addParam(3, xm.PROFILE_VELOCITY.address, 8, list(p2.u32(77) + p2.u32(2222)))
    assert write.txPacket() == sdk.COMM_SUCCESS
    assert emu.settle()
    assert emu.goal_log(3) == [2222] and emu.goal_log(1) == []
    bulk = sdk.GroupBulkRead(port, ph)
    assert bulk.addParam(1, xm.LED.address, 1)
    assert bulk.addParam(3, xm.PROFILE_VELOCITY.address, 4)
    assert bulk.addParam(2, xm.MODEL_NUMBER.address, 2)
    assert bulk.txRxPacket() == sdk.COMM_SUCCESS
    assert bulk.getData(1, xm.LED.address, 1) == 1
    assert bulk.getData(3, xm.PROFILE_VELOCITY.address, 4) == 77
    assert bulk.getData(2, xm.MODEL_NUMBER.address, 2) == 1020
    # torque was off, so the goal was stored but the servo did not move
    assert read(ph, port, 3, xm.GOAL_POSITION) == 2222 and read(ph, port, 3, xm.PRESENT_POSITION) == 2048


def test_factory_reset_keeping_id_restores_defaults(bus):
    _, port, ph = bus
    ok_write(ph, port, 2, xm.TEMPERATURE_LIMIT, 70)
    ok_write(ph, port, 2, xm.LED, 1)
    assert ph.factoryReset(port, 2, 0x01) == (sdk.COMM_SUCCESS, 0)
    assert read(ph, port, 2, xm.TEMPERATURE_LIMIT) == 80
    assert read(ph, port, 2, xm.LED) == 0


def test_goal_outside_position_limits_is_a_data_limit_error_and_not_stored(bus):
    emu, port, ph = bus
    ok_write(ph, port, 1, xm.MAX_POSITION_LIMIT, 3000)
    ok_write(ph, port, 1, xm.TORQUE_ENABLE, 1)
    assert ph.write4ByteTxRx(port, 1, xm.GOAL_POSITION.address, 3500) == (sdk.COMM_SUCCESS, p2.ERR_DATA_LIMIT)
    assert read(ph, port, 1, xm.GOAL_POSITION) == 2048
    sync_write_goals(port, ph, {1: -20})  # no status packet comes back from a sync write: ignored
    assert emu.settle()
    assert read(ph, port, 1, xm.GOAL_POSITION) == 2048
    assert emu.goal_log(1) == [3500, -20]
    ok_write(ph, port, 1, xm.GOAL_POSITION, 2990)  # inside the limits: accepted
    assert read(ph, port, 1, xm.GOAL_POSITION) == 2990


def test_reg_write_applies_on_action(bus):
    emu, port, ph = bus
    ok_write(ph, port, 2, xm.TORQUE_ENABLE, 1)
    result, error = ph.regWriteTxRx(port, 2, xm.GOAL_POSITION.address, 4, list((2100).to_bytes(4, "little")))
    assert (result, error) == (sdk.COMM_SUCCESS, 0)
    assert read(ph, port, 2, xm.REGISTERED_INSTRUCTION) == 1
    assert read(ph, port, 2, xm.GOAL_POSITION) == 2048
    assert ph.action(port, p2.BROADCAST_ID) == sdk.COMM_SUCCESS
    assert wait_until(lambda: read(ph, port, 2, xm.GOAL_POSITION) == 2100)
    assert read(ph, port, 2, xm.REGISTERED_INSTRUCTION) == 0
    assert emu.goal_log(2) == [2100]


def test_blocked_servo_stops_and_draws_current_up_to_its_limits(bus):
    emu, port, ph = bus
    ok_write(ph, port, 1, xm.TORQUE_ENABLE, 1)
    assert abs(read(ph, port, 1, xm.PRESENT_CURRENT)) < 30  # idle: 0.05 A = 19 units, plus noise
    emu.block(1, 2100)
    ok_write(ph, port, 1, xm.GOAL_POSITION, 2150)
    assert wait_until(lambda: read(ph, port, 1, xm.POSITION_TRAJECTORY) == 2150)
    assert read(ph, port, 1, xm.PRESENT_POSITION) == 2100
    # P gain 800/128 = 6.25 units per tick x 50 ticks = 312.5, plus 19 idle
    assert read(ph, port, 1, xm.PRESENT_CURRENT) == pytest.approx(331, abs=8)
    ok_write(ph, port, 1, xm.GOAL_POSITION, 2600)  # 500 ticks: capped at Current Limit
    assert wait_until(lambda: read(ph, port, 1, xm.PRESENT_CURRENT) == 1193)
    # current-based position mode: capped at Goal Current
    ok_write(ph, port, 1, xm.TORQUE_ENABLE, 0)
    ok_write(ph, port, 1, xm.OPERATING_MODE, xm.OPERATING_MODE_CURRENT_BASED_POSITION)
    ok_write(ph, port, 1, xm.GOAL_CURRENT, 200)
    ok_write(ph, port, 1, xm.TORQUE_ENABLE, 1)
    ok_write(ph, port, 1, xm.GOAL_POSITION, 2600)
    assert wait_until(lambda: read(ph, port, 1, xm.PRESENT_CURRENT) == 200)
    assert read(ph, port, 1, xm.PRESENT_POSITION) == 2100
    emu.block(1, None)
    assert wait_until(lambda: read(ph, port, 1, xm.PRESENT_POSITION) == 2600)
    assert abs(read(ph, port, 1, xm.PRESENT_CURRENT)) < 30


def test_moving_reads_0_at_boot_and_goal_current_starts_at_current_limit(bus):
    _, port, ph = bus
    assert [read(ph, port, i, xm.MOVING) for i in IDS] == [0, 0, 0, 0]
    assert read(ph, port, 1, xm.GOAL_CURRENT) == read(ph, port, 1, xm.CURRENT_LIMIT) == 1193


def test_switching_operating_mode_resets_profile_and_goal_values(bus):
    _, port, ph = bus
    ok_write(ph, port, 2, xm.CURRENT_LIMIT, 400)
    ok_write(ph, port, 2, xm.PWM_LIMIT, 600)
    ok_write(ph, port, 2, xm.PROFILE_VELOCITY, 90)
    ok_write(ph, port, 2, xm.PROFILE_ACCELERATION, 30)
    ok_write(ph, port, 2, xm.GOAL_CURRENT, 100)
    ok_write(ph, port, 2, xm.GOAL_PWM, 200)
    ok_write(ph, port, 2, xm.OPERATING_MODE, xm.OPERATING_MODE_POSITION)  # the same mode: nothing changes
    assert read(ph, port, 2, xm.PROFILE_VELOCITY) == 90 and read(ph, port, 2, xm.GOAL_CURRENT) == 100
    ok_write(ph, port, 2, xm.OPERATING_MODE, xm.OPERATING_MODE_CURRENT_BASED_POSITION)
    assert read(ph, port, 2, xm.PROFILE_VELOCITY) == 0 and read(ph, port, 2, xm.PROFILE_ACCELERATION) == 0
    assert read(ph, port, 2, xm.GOAL_CURRENT) == 400 and read(ph, port, 2, xm.GOAL_PWM) == 600


def test_after_reboot_goal_current_is_the_current_limit(bus):
    _, port, ph = bus
    ok_write(ph, port, 3, xm.CURRENT_LIMIT, 342)
    assert ph.reboot(port, 3) == (sdk.COMM_SUCCESS, 0)
    assert read(ph, port, 3, xm.GOAL_CURRENT) == 342  # not the 1193 default, which would exceed the limit
    assert read(ph, port, 3, xm.CURRENT_LIMIT) == 342  # EEPROM kept


def test_indirect_addresses_map_remote_registers_into_one_block(bus):
    emu, port, ph = bus
    # Indirect Address 1..4 -> Present Position (132..135), 5 -> Hardware Error Status (70), 6 -> LED (65)
    for n, target in zip(range(1, 7), (132, 133, 134, 135, 70, 65), strict=True):
        ok_write(ph, port, 1, xm.indirect_address_register(n), target)
    data, result, error = ph.readTxRx(port, 1, xm.indirect_data_address(1), 6)
    assert (result, error) == (sdk.COMM_SUCCESS, 0)
    assert int.from_bytes(bytes(data[:4]), "little") == 2048 and data[4] == 0 and data[5] == 0
    ok_write(ph, port, 1, xm.Register(xm.indirect_data_address(6), 1), 1)  # writes LED through the map
    assert read(ph, port, 1, xm.LED) == 1
    # the mapped byte keeps its own register's access: Present Position is read-only
    result, error = ph.write1ByteTxRx(port, 1, xm.indirect_data_address(1), 7)
    assert (result, error) == (sdk.COMM_SUCCESS, p2.ERR_ACCESS)
    # an EEPROM address cannot be mapped: Data Range error
    result, error = ph.write2ByteTxRx(port, 1, xm.indirect_address_register(7).address, xm.OPERATING_MODE.address)
    assert (result, error) == (sdk.COMM_SUCCESS, p2.ERR_DATA_RANGE)
    # the second bank (578.. -> 634..): Goal Position written as 4 mapped bytes moves the servo
    for k in range(4):
        ok_write(ph, port, 1, xm.indirect_address_register(29 + k), xm.GOAL_POSITION.address + k)
    assert xm.indirect_address_register(29).address == 578 and xm.indirect_data_address(29) == 634
    ok_write(ph, port, 1, xm.TORQUE_ENABLE, 1)
    ok_write(ph, port, 1, xm.Register(634, 4, signed=True), 2100)
    assert read(ph, port, 1, xm.GOAL_POSITION) == 2100
    assert wait_until(lambda: read(ph, port, 1, xm.PRESENT_POSITION) == 2100)


def test_clear_resets_the_multi_turn_position_only_while_stopped(bus):
    emu, port, ph = bus
    ok_write(ph, port, 4, xm.OPERATING_MODE, xm.OPERATING_MODE_EXTENDED_POSITION)
    with emu._lock:  # two and a bit turns on
        s = emu.servos[4]
        s.position = s.trajectory = 2 * 4096 + 100.0
        es.refresh_registers(s, emu.model)
    assert read(ph, port, 4, xm.PRESENT_POSITION) == 8292
    assert ph.clearMultiTurn(port, 4) == (sdk.COMM_SUCCESS, 0)
    assert read(ph, port, 4, xm.PRESENT_POSITION) == 100
    assert [pkt.params for pkt in emu.packet_log if pkt.instruction == p2.CLEAR] == [xm.CLEAR_MULTI_TURN]
    ok_write(ph, port, 4, xm.PROFILE_VELOCITY, 20)
    ok_write(ph, port, 4, xm.TORQUE_ENABLE, 1)
    ok_write(ph, port, 4, xm.GOAL_POSITION, 3000)
    assert wait_until(lambda: read(ph, port, 4, xm.MOVING) == 1)
    assert ph.clearMultiTurn(port, 4) == (sdk.COMM_SUCCESS, p2.ERR_RESULT_FAIL)


def test_time_based_profile_follows_its_time_span():
    """Drive Mode bit 2: Profile Velocity 1000 ms span, Profile Acceleration 200 ms ramp, 1000 ticks to go."""
    s = es.EmulatedServo(1, es.default_table(1), 0.0, 0.0, 30.0)
    s.set(xm.DRIVE_MODE, xm.DRIVE_MODE_TIME_BASED_PROFILE)
    s.set(xm.PROFILE_VELOCITY, 1000)
    s.set(xm.PROFILE_ACCELERATION, 200)
    prof = es.make_profile(s, 0.0, 1000.0, vmax=1e6)
    assert (prof.t_acc, prof.t_total) == (0.2, 1.0)
    # peak speed 1000 / (1.0 - 0.2) = 1250 ticks/s; after the ramp 0.5 x 1250 x 0.2 = 125 ticks
    prof.elapsed = 0.2
    assert prof.position() == pytest.approx(125.0)
    prof.elapsed = 0.5
    assert prof.position() == pytest.approx(500.0)
    prof.elapsed = 1.0
    assert prof.position() == 1000.0
    s.set(xm.PROFILE_ACCELERATION, 900)  # the ramp never exceeds half the span
    assert es.make_profile(s, 0.0, 1000.0, vmax=1e6).t_acc == 0.5


def test_velocity_based_profile_with_acceleration_is_a_trapezoid():
    """Profile Velocity 100 (x 0.229 rpm = 381.6 ticks/s), Acceleration 10 (x 214.577 rpm^2 = 610.4 ticks/s^2)."""
    s = es.EmulatedServo(1, es.default_table(1), 0.0, 0.0, 30.0)
    s.set(xm.PROFILE_VELOCITY, 100)
    s.set(xm.PROFILE_ACCELERATION, 10)
    prof = es.make_profile(s, 0.0, 2000.0, vmax=1e6)
    v = 100 * 0.229 * 4096 / 60  # 1563.3 ticks/s
    a = 10 * 214.577 * 4096 / 3600  # 2441.4 ticks/s^2
    assert prof.t_acc == pytest.approx(v / a) and prof.t_total == pytest.approx(2000 / v + v / a)
    model = es.ServoModel(current_noise_units=0.0)
    s.set(xm.TORQUE_ENABLE, 1)
    s.set(xm.GOAL_POSITION, 2000)
    rng = np.random.default_rng(0)
    for _ in range(int(prof.t_total / 0.001) + 5):
        es.step_servo(s, 0.001, model, rng)
    assert s.trajectory == pytest.approx(2000.0)


def test_wire_timing_at_the_servos_baud_rate(bus):
    """A PING at 57600 baud: 10 request + 14 reply bytes x 10 bits, plus the 500 us Return Delay Time."""
    emu, port, ph = bus
    t0 = time.monotonic()
    assert ph.ping(port, 1)[1] == sdk.COMM_SUCCESS
    elapsed = time.monotonic() - t0
    expected = 24 * 10 / 57600 + 250 * 2e-6  # 4.67 ms
    assert emu.last_reply_wire_s == pytest.approx(14 * 10 / 57600 + 250 * 2e-6)  # set before the reply is sent
    assert elapsed >= expected * 0.95  # a lower bound: the reply cannot come earlier, however idle the machine


def test_a_servo_only_hears_the_host_at_its_own_baud_rate():
    with BusEmulator(ids=(1,), baudrate=1_000_000) as emu:
        port = sdk.PortHandler(emu.path)
        assert port.openPort() and port.setBaudRate(57600)
        ph = sdk.PacketHandler(2.0)
        assert ph.ping(port, 1)[1] == sdk.COMM_RX_TIMEOUT
        assert port.setBaudRate(1_000_000)
        assert ph.ping(port, 1)[:2] == (1020, sdk.COMM_SUCCESS)
        ok_write(ph, port, 1, xm.BAUD_RATE, 1)  # answered at the old rate, then it listens at 57600
        assert ph.ping(port, 1)[1] == sdk.COMM_RX_TIMEOUT
        assert port.setBaudRate(57600)
        assert ph.ping(port, 1)[:2] == (1020, sdk.COMM_SUCCESS)
        port.closePort()


def test_bus_watchdog_stops_the_servo_and_locks_the_goals_until_cleared():
    now = [100.0]
    with BusEmulator(ids=(1,), time_scale=4.0, clock=lambda: now[0]) as emu:
        port = sdk.PortHandler(emu.path)
        assert port.openPort() and port.setBaudRate(57600)
        ph = sdk.PacketHandler(2.0)
        ok_write(ph, port, 1, xm.PROFILE_VELOCITY, 10)  # slow: 156 ticks/s
        ok_write(ph, port, 1, xm.TORQUE_ENABLE, 1)
        ok_write(ph, port, 1, xm.BUS_WATCHDOG, 5)  # 100 ms
        ok_write(ph, port, 1, xm.GOAL_POSITION, 4000)
        now[0] += 0.09  # within the watchdog: still moving
        assert emu.settle() and emu.servos[1].get(xm.BUS_WATCHDOG) == 5
        now[0] += 0.02  # 110 ms without an instruction packet
        assert wait_until(lambda: emu.servos[1].get(xm.BUS_WATCHDOG) == -1)
        stopped_at = read(ph, port, 1, xm.PRESENT_POSITION)
        assert read(ph, port, 1, xm.GOAL_POSITION) == stopped_at < 4000
        assert ph.write4ByteTxRx(port, 1, xm.GOAL_POSITION.address, 3000) == (sdk.COMM_SUCCESS, p2.ERR_DATA_RANGE)
        assert read(ph, port, 1, xm.TORQUE_ENABLE) == 1  # it stops, it does not let go
        ok_write(ph, port, 1, xm.BUS_WATCHDOG, 0)  # clears the error
        ok_write(ph, port, 1, xm.GOAL_POSITION, 3000)
        assert read(ph, port, 1, xm.GOAL_POSITION) == 3000
        port.closePort()


# ---------------------------------------------------------------------------- faults


def test_dropped_reply_is_a_timeout_then_the_servo_answers_again(bus):
    emu, port, ph = bus
    emu.drop_replies(2, 2)
    assert ph.ping(port, 2)[1] == sdk.COMM_RX_TIMEOUT
    result, _ = sync_read(port, ph, IDS, xm.PRESENT_POSITION)
    assert result == sdk.COMM_RX_TIMEOUT
    assert ph.ping(port, 2)[:2] == (1020, sdk.COMM_SUCCESS)
    assert sync_read(port, ph, IDS, xm.PRESENT_POSITION) == (sdk.COMM_SUCCESS, dict.fromkeys(IDS, 2048))


def test_corrupt_crc_is_rx_corrupt(bus):
    emu, port, ph = bus
    emu.corrupt_crc(3)
    _, result, _ = ph.readTxRx(port, 3, xm.PRESENT_POSITION.address, 4)
    assert result == sdk.COMM_RX_CORRUPT
    assert read(ph, port, 3, xm.PRESENT_POSITION) == 2048


def test_hardware_error_sets_alert_bit_turns_torque_off_until_reboot(bus):
    emu, port, ph = bus
    ok_write(ph, port, 1, xm.TORQUE_ENABLE, 1)
    emu.set_hardware_error(1, 1 << 5)  # overload
    _, result, error = ph.ping(port, 1)
    assert result == sdk.COMM_SUCCESS and error & p2.ERR_ALERT
    assert read(ph, port, 1, xm.HARDWARE_ERROR_STATUS) == 0x20
    assert read(ph, port, 1, xm.TORQUE_ENABLE) == 0
    result, error = ph.write1ByteTxRx(port, 1, xm.TORQUE_ENABLE.address, 1)
    assert error == p2.ERR_ALERT | p2.ERR_RESULT_FAIL
    assert ph.reboot(port, 1) == (sdk.COMM_SUCCESS, p2.ERR_ALERT)  # answered before rebooting
    assert ph.ping(port, 1) == (1020, sdk.COMM_SUCCESS, 0)
    assert read(ph, port, 1, xm.HARDWARE_ERROR_STATUS) == 0
    assert read(ph, port, 1, xm.TORQUE_ENABLE) == 0
    ok_write(ph, port, 1, xm.TORQUE_ENABLE, 1)
    assert [pkt.instruction for pkt in emu.packet_log].count(p2.REBOOT) == 1


def test_input_voltage_error_alerts_but_keeps_torque(bus):
    emu, port, ph = bus
    ok_write(ph, port, 2, xm.TORQUE_ENABLE, 1)
    emu.set_hardware_error(2, 1 << 0)
    assert ph.ping(port, 2)[2] == p2.ERR_ALERT
    assert read(ph, port, 2, xm.TORQUE_ENABLE) == 1


def test_overheating_at_temperature_limit(bus):
    emu, port, ph = bus
    ok_write(ph, port, 4, xm.TORQUE_ENABLE, 1)
    emu.set_temperature(4, 79.0)
    assert read(ph, port, 4, xm.PRESENT_TEMPERATURE) == 79
    assert read(ph, port, 4, xm.HARDWARE_ERROR_STATUS) == 0
    emu.set_temperature(4, 80.0)
    assert read(ph, port, 4, xm.PRESENT_TEMPERATURE) == 80
    assert read(ph, port, 4, xm.HARDWARE_ERROR_STATUS) == 1 << 2
    assert read(ph, port, 4, xm.TORQUE_ENABLE) == 0
    assert ph.ping(port, 4)[2] == p2.ERR_ALERT


def test_sustained_stall_current_heats_the_servo_until_it_shuts_down():
    """Emulated time is stepped by the test (the serving thread's own pace is a negligible 1e-9 x real time)."""
    model = es.ServoModel(current_noise_units=0.0)
    with BusEmulator(ids=(1,), time_scale=1e-9, model=model) as emu:
        port = sdk.PortHandler(emu.path)
        assert port.openPort() and port.setBaudRate(57600)
        ph = sdk.PacketHandler(2.0)
        ok_write(ph, port, 1, xm.TORQUE_ENABLE, 1)
        emu.block(1, 2048)
        ok_write(ph, port, 1, xm.GOAL_POSITION, 3000)  # stalled at Current Limit: 3.2 A
        temps = [read(ph, port, 1, xm.PRESENT_TEMPERATURE)]
        for _ in range(2000):  # 5 emulated seconds a step, at most about 2.8 emulated hours
            emu.advance(5.0)
            temps.append(read(ph, port, 1, xm.PRESENT_TEMPERATURE))
            if read(ph, port, 1, xm.HARDWARE_ERROR_STATUS) == 1 << 2:
                break
        assert read(ph, port, 1, xm.HARDWARE_ERROR_STATUS) == 1 << 2  # overheating latched
        assert temps[0] < 60 and max(temps) >= 75  # it heated up to the limit (80 C) before it latched
        assert temps == sorted(temps)  # while stalled, it only heats
        assert read(ph, port, 1, xm.TORQUE_ENABLE) == 0
        for _ in range(2000):  # torque off: no current, it cools back toward ambient
            emu.advance(5.0)
            if read(ph, port, 1, xm.PRESENT_TEMPERATURE) < 40:
                break
        assert read(ph, port, 1, xm.PRESENT_TEMPERATURE) < 40
        port.closePort()


def test_removed_servo_never_answers_again(bus):
    emu, port, ph = bus
    emu.remove_servo(4)
    assert ph.ping(port, 4)[1] == sdk.COMM_RX_TIMEOUT
    assert sync_read(port, ph, IDS, xm.PRESENT_POSITION)[0] == sdk.COMM_RX_TIMEOUT
    assert sync_read(port, ph, (1, 2, 3), xm.PRESENT_POSITION) == (sdk.COMM_SUCCESS, dict.fromkeys((1, 2, 3), 2048))
    assert ph.write1ByteTxRx(port, 4, xm.LED.address, 1)[0] == sdk.COMM_RX_TIMEOUT
    assert emu.servos[4].get(xm.LED) == 0


def test_stop_is_idempotent_and_start_returns_a_tty():
    emu = BusEmulator(ids=(7,))
    path = emu.start()
    assert os.path.exists(path) and os.isatty(os.open(path, os.O_RDWR | os.O_NOCTTY))
    emu.stop()
    emu.stop()
    assert not emu._fds


# ---------------------------------------------------------------------------- CLI


def test_cli_prints_a_path_serves_it_and_exits_on_sigterm():
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-m", "hand.emulator", "--ids", "1", "2", "--seed", "3"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=REPO)
    try:
        ready, _, _ = select.select([proc.stdout], [], [], 15.0)
        assert ready, "the emulator printed no path"
        path = proc.stdout.readline().strip()
        assert path.startswith("/dev/")
        port = sdk.PortHandler(path)
        assert port.openPort() and port.setBaudRate(57600)
        ph = sdk.PacketHandler(2.0)
        assert ph.ping(port, 2)[:2] == (1020, sdk.COMM_SUCCESS)
        assert ph.ping(port, 3)[1] == sdk.COMM_RX_TIMEOUT
        port.closePort()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
        assert proc.stderr.read() == ""
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.parametrize("args", [["--time-scale", "nan"], ["--time-scale", "-1"], ["--baudrate", "12345"]])
def test_cli_bad_numbers_exit_2_with_one_error_line(args):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run([sys.executable, "-m", "hand.emulator", *args], capture_output=True, text=True, env=env,
                          cwd=REPO, timeout=20)
    assert proc.returncode == 2 and proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: hand.emulator: ")


def test_cli_bad_ids_exit_2_with_one_message():
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run([sys.executable, "-m", "hand.emulator", "--ids", "1", "1"], capture_output=True,
                          text=True, env=env, cwd=REPO, timeout=20)
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert len(proc.stderr.strip().splitlines()) == 1 and "distinct" in proc.stderr
