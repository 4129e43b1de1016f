"""One emulated XM430-W350: its control table, the checks it applies to writes, and its physics.

Used by ``hand.emulator.bus``; pure functions on an :class:`EmulatedServo` (no I/O, no threads). Units are
the servo's own inside the control table (ticks, 2.69 mA, 0.229 rev/min, degrees Celsius) and
emulated seconds for time. The physics is deliberately simple: a profile set-point follows the e-Manual's
profile toward the goal (velocity-based: Profile Velocity and Profile Acceleration as maximum speed and
acceleration; time-based, Drive Mode bit 2: Profile Velocity is the time span and Profile Acceleration the
ramp time, in ms; rectangular when Profile Acceleration is 0, a step when Profile Velocity is 0; every new
goal starts a profile from the present set-point at rest), the output follows it at no-load speed unless an
obstacle stops it, current is idle current plus a P-gain-like term in the set-point error (capped at Current
Limit, or Goal Current in current-based position mode), temperature is first order in current squared.

Indirect Address n (168.., 578..) maps Indirect Data n (224.., 634..) onto any RAM address; reads and writes
of Indirect Data act on that address with its own checks. The Bus Watchdog (98) is checked by
:func:`check_watchdog` against the time of the last instruction packet (the bus's clock, real seconds).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hand.driver import protocol2 as p2
from hand.driver import xm430 as xm

POSITION_MODES = (xm.OPERATING_MODE_POSITION, xm.OPERATING_MODE_EXTENDED_POSITION,
                  xm.OPERATING_MODE_CURRENT_BASED_POSITION)
VALUE_RANGES: dict[int, tuple[int, int]] = {
    xm.ID.address: (0, 252), xm.BAUD_RATE.address: (0, 7), xm.RETURN_DELAY_TIME.address: (0, 254),
    xm.DRIVE_MODE.address: (0, 13), xm.SECONDARY_ID.address: (0, 255), xm.PROTOCOL_TYPE.address: (1, 2),
    xm.MOVING_THRESHOLD.address: (0, 1023), xm.TEMPERATURE_LIMIT.address: (0, 100),
    xm.MAX_VOLTAGE_LIMIT.address: (95, 160), xm.MIN_VOLTAGE_LIMIT.address: (95, 160),
    xm.PWM_LIMIT.address: (0, 885), xm.CURRENT_LIMIT.address: (0, 1193),
    xm.VELOCITY_LIMIT.address: (0, 1023), xm.MAX_POSITION_LIMIT.address: (0, 4095),
    xm.MIN_POSITION_LIMIT.address: (0, 4095), xm.TORQUE_ENABLE.address: (0, 1), xm.LED.address: (0, 1),
    xm.STATUS_RETURN_LEVEL.address: (0, 2), xm.BUS_WATCHDOG.address: (0, 127),
    xm.PROFILE_ACCELERATION.address: (0, 32767), xm.PROFILE_VELOCITY.address: (0, 32767),
    xm.VELOCITY_I_GAIN.address: (0, 16383), xm.VELOCITY_P_GAIN.address: (0, 16383),
    xm.POSITION_D_GAIN.address: (0, 16383), xm.POSITION_I_GAIN.address: (0, 16383),
    xm.POSITION_P_GAIN.address: (0, 16383), xm.GOAL_POSITION.address: (-1_048_575, 1_048_575),
}
for _n in range(1, 57):
    VALUE_RANGES[xm.indirect_address_register(_n).address] = xm.INDIRECT_TARGET_RANGE
GOAL_REGISTERS = (xm.GOAL_PWM, xm.GOAL_CURRENT, xm.GOAL_VELOCITY, xm.GOAL_POSITION)
"""Read-only while the Bus Watchdog has tripped (a write gets the Data Range error)."""
WATCHDOG_TRIPPED = -1
OPERATING_MODES = (0, 1, 3, 4, 5, 16)
OVERHEATING_BIT = 1 << 2
INPUT_VOLTAGE_BIT = 1 << 0
_REGISTER_AT: dict[int, xm.Register] = {}
_INDIRECT_ADDRESS_REGISTERS = tuple(xm.indirect_address_register(n) for n in range(1, 57))
for _reg in (*xm.REGISTERS.values(), *_INDIRECT_ADDRESS_REGISTERS):
    for _a in range(_reg.address, _reg.address + _reg.size):
        _REGISTER_AT[_a] = _reg
_INDIRECT_DATA: dict[int, xm.Register] = {xm.indirect_data_address(n): xm.indirect_address_register(n)
                                          for n in range(1, 57)}
"""Indirect Data address -> the Indirect Address register that says where it points."""


@dataclass
class ServoModel:
    """Physical and behavioural parameters of an emulated servo (emulated seconds, ticks, amperes, C)."""

    max_speed_rpm: float = xm.NO_LOAD_SPEED_RPM  # speed when Profile Velocity is 0, and the cap
    idle_current_a: float = 0.05  # drawn while torque is on and the servo is not loaded
    current_per_tick: float = 1.0 / 128.0  # current units per tick of position error per unit of P gain
    current_noise_units: float = 1.0  # std of the Present Current noise, in 2.69 mA units
    ambient_c: float = 30.0
    thermal_rise_c_per_a2: float = 25.0  # steady-state rise above ambient per A^2 drawn
    thermal_tau_s: float = 600.0  # first-order thermal time constant
    initial_position: float = 2048.0
    timer_period_s: float = 0.01  # real seconds between physics updates when the bus is idle
    stale_packet_s: float = 0.05  # a partial packet idle this long is dropped
    wire_timing: bool = True  # replies take the time the bytes and the Return Delay Time take at the baud rate
    usb_latency_s: float = 0.0  # extra delay of every reply batch (a USB adapter's latency timer)


def get_reg(table: bytearray, reg: xm.Register) -> int:
    """Value of ``reg`` in a control table (little-endian, signed where the register is)."""
    return int.from_bytes(table[reg.address:reg.address + reg.size], "little", signed=reg.signed)


def set_reg(table: bytearray, reg: xm.Register, value: int) -> None:
    """Store ``value`` in ``reg`` of a control table (two's complement for negative values)."""
    mask = (1 << (8 * reg.size)) - 1
    table[reg.address:reg.address + reg.size] = (int(value) & mask).to_bytes(reg.size, "little")


def default_table(servo_id: int, baud_value: int | None = None) -> bytearray:
    """A control table with every register at its XM430-W350 default, ID = ``servo_id`` (and Baud Rate)."""
    table = bytearray(xm.CONTROL_TABLE_SIZE)
    for reg in (*xm.REGISTERS.values(), *_INDIRECT_ADDRESS_REGISTERS):
        set_reg(table, reg, reg.default)
    set_reg(table, xm.ID, servo_id)
    if baud_value is not None:
        set_reg(table, xm.BAUD_RATE, baud_value)
    return table


def rpm_to_ticks_s(rpm: float) -> float:
    """Revolutions per minute to position ticks per second."""
    return rpm * xm.TICKS_PER_REV / 60.0


@dataclass
class Profile:
    """A trapezoidal profile from ``start`` to ``goal`` (ticks): ramp ``t_acc`` and span ``t_total`` (s)."""

    start: float
    goal: float
    t_acc: float
    t_total: float
    elapsed: float = 0.0

    def position(self) -> float:
        """The set-point after ``elapsed`` seconds (the goal once the span is over)."""
        d = self.goal - self.start
        t, ta, tt = self.elapsed, self.t_acc, self.t_total
        if tt <= 0.0 or t >= tt:
            return self.goal
        vp = abs(d) / (tt - ta)  # peak speed of the trapezoid (a triangle when ta = tt / 2)
        if ta > 0.0 and t < ta:
            s = 0.5 * vp / ta * t * t
        elif t <= tt - ta:
            s = vp * (t - 0.5 * ta)
        else:
            s = abs(d) - 0.5 * vp / ta * (tt - t) ** 2
        return self.start + math.copysign(s, d)


def make_profile(s: EmulatedServo, start: float, goal: float, vmax: float) -> Profile:
    """The profile a new goal starts, from Drive Mode (10), Profile Velocity (112) and Acceleration (108)."""
    d = abs(goal - start)
    pv, pa = s.get(xm.PROFILE_VELOCITY), s.get(xm.PROFILE_ACCELERATION)
    if s.get(xm.DRIVE_MODE) & xm.DRIVE_MODE_TIME_BASED_PROFILE:
        t_total = pv / 1000.0
        t_acc = min(pa, pv / 2.0) / 1000.0
    else:
        v = rpm_to_ticks_s(pv * xm.VELOCITY_UNIT_RPM) if pv else 0.0
        a = rpm_to_ticks_s(pa * xm.PROFILE_ACCELERATION_UNIT_RPM2) / 60.0 if pa else 0.0
        if not v:
            t_total, t_acc = 0.0, 0.0  # Profile Velocity 0: a step
        elif not a:
            t_total, t_acc = d / v, 0.0  # rectangular
        elif d >= v * v / a:
            t_acc = v / a
            t_total = d / v + t_acc
        else:  # triangular: the ramp ends before Profile Velocity is reached
            t_acc = math.sqrt(d / a)
            t_total = 2.0 * t_acc
    if d > 0.0 and (t_total <= 0.0 or d / max(t_total - t_acc, 1e-9) > vmax):
        t_acc = min(t_acc, 0.5 * d / vmax)  # the motor cannot follow faster than its no-load speed
        t_total = d / vmax + t_acc
    return Profile(float(start), float(goal), t_acc, t_total)


@dataclass
class EmulatedServo:
    """State of one emulated servo; ``table`` is the 147-byte control table the bus sees."""

    id: int
    table: bytearray
    position: float  # true position, ticks
    trajectory: float  # profile set-point, ticks
    temperature: float  # C
    current: float = 0.0  # signed, 2.69 mA units
    velocity: float = 0.0  # ticks per emulated second
    hardware_error: int = 0
    removed: bool = False
    block_at: float | None = None
    block_side: int = 0  # +1: cannot go above block_at, -1: cannot go below
    drop: int = 0
    corrupt: int = 0
    registered: tuple[int, bytes] | None = None
    goal_log: list[int] = field(default_factory=list)
    profile: Profile | None = None
    last_instruction_s: float = 0.0  # bus clock time of the last instruction packet heard (Bus Watchdog)

    @property
    def torque(self) -> bool:
        """Torque Enable (64)."""
        return bool(self.table[xm.TORQUE_ENABLE.address])

    def get(self, reg: xm.Register) -> int:
        """Value of a register of this servo."""
        return get_reg(self.table, reg)

    def set(self, reg: xm.Register, value: int) -> None:
        """Set a register of this servo (no checks)."""
        set_reg(self.table, reg, value)


def reported_temperature(s: EmulatedServo) -> int:
    """The Present Temperature register value (whole degrees Celsius) of a servo's modelled temperature."""
    return int(np.clip(round(s.temperature), 0, 255))


def step_servo(s: EmulatedServo, dt: float, model: ServoModel, rng: np.random.Generator) -> None:
    """Advance one servo by ``dt`` emulated seconds: motion, current, temperature, registers."""
    vmax = rpm_to_ticks_s(model.max_speed_rpm)
    mode = s.get(xm.OPERATING_MODE)
    old = s.position
    if s.torque and mode in POSITION_MODES:
        goal = float(s.get(xm.GOAL_POSITION))
        if s.profile is None or s.profile.goal != goal:
            s.profile = make_profile(s, s.trajectory, goal, vmax)
        s.profile.elapsed += dt
        s.trajectory = s.profile.position()
        s.position += float(np.clip(s.trajectory - s.position, -vmax * dt, vmax * dt))
    elif s.torque and mode == xm.OPERATING_MODE_VELOCITY:
        vel = rpm_to_ticks_s(s.get(xm.GOAL_VELOCITY) * xm.VELOCITY_UNIT_RPM)
        s.position += float(np.clip(vel, -vmax, vmax)) * dt
        s.trajectory, s.profile = s.position, None
    else:
        s.trajectory, s.profile = s.position, None
    if s.block_at is not None:
        s.position = min(s.position, s.block_at) if s.block_side > 0 else max(s.position, s.block_at)
    s.velocity = (s.position - old) / dt if dt > 0 else 0.0

    noise = float(rng.normal(0.0, model.current_noise_units)) if model.current_noise_units else 0.0
    if s.torque:
        err = s.trajectory - s.position
        load = model.current_per_tick * s.get(xm.POSITION_P_GAIN) * err
        idle = xm.amps_to_current_units(model.idle_current_a) * (math.copysign(1.0, s.velocity) if s.velocity
                                                                  else 1.0)
        cap = s.get(xm.CURRENT_LIMIT)
        if mode == xm.OPERATING_MODE_CURRENT_BASED_POSITION:
            cap = min(cap, abs(s.get(xm.GOAL_CURRENT)))
        s.current = float(np.clip(load + idle + noise, -cap, cap))
    else:
        s.current = noise
    amps = xm.current_units_to_amps(s.current)
    t_inf = model.ambient_c + model.thermal_rise_c_per_a2 * amps * amps
    s.temperature += (t_inf - s.temperature) * (1.0 - math.exp(-dt / model.thermal_tau_s))
    if reported_temperature(s) >= s.get(xm.TEMPERATURE_LIMIT):  # the servo compares what it reports
        raise_hardware_error(s, OVERHEATING_BIT)
    refresh_registers(s, model)


def raise_hardware_error(s: EmulatedServo, bits: int) -> None:
    """Latch hardware-error ``bits``; torque off if any of them is enabled in Shutdown (63)."""
    s.hardware_error |= bits & 0xFF
    if bits & s.get(xm.SHUTDOWN):
        s.set(xm.TORQUE_ENABLE, 0)
        s.trajectory, s.profile = s.position, None
    s.set(xm.HARDWARE_ERROR_STATUS, s.hardware_error)


def refresh_registers(s: EmulatedServo, model: ServoModel) -> None:
    """Copy the physical state into the read-only registers."""
    vel_units = s.velocity * 60.0 / xm.TICKS_PER_REV / xm.VELOCITY_UNIT_RPM
    s.set(xm.PRESENT_POSITION, round(s.position))
    s.set(xm.PRESENT_VELOCITY, round(vel_units))
    s.set(xm.PRESENT_CURRENT, round(s.current))
    pwm_limit = s.get(xm.PWM_LIMIT)
    s.set(xm.PRESENT_PWM, round(np.clip(s.current / xm.CURRENT_LIMIT.default * 885, -pwm_limit, pwm_limit)))
    s.set(xm.PRESENT_TEMPERATURE, reported_temperature(s))
    arrived = abs(s.get(xm.GOAL_POSITION) - s.position) < 1.0
    profiling = s.torque and (abs(s.get(xm.GOAL_POSITION) - s.trajectory) >= 0.5
                              or (s.profile is not None and s.profile.elapsed < s.profile.t_total))
    # e-Manual: 1 while |Present Velocity| > Moving Threshold, and always while a profile is in progress
    moving = abs(vel_units) > s.get(xm.MOVING_THRESHOLD) or profiling
    s.set(xm.MOVING, int(moving))
    s.set(xm.MOVING_STATUS, int(arrived) | (int(profiling) << 1) | ((3 << 4) if profiling else 0))
    s.set(xm.POSITION_TRAJECTORY, round(s.trajectory))
    s.set(xm.HARDWARE_ERROR_STATUS, s.hardware_error)


def read_bytes(s: EmulatedServo, addr: int, length: int) -> bytes | None:
    """The ``length`` bytes a READ at ``addr`` returns (Indirect Data resolved); None past the table's end."""
    if length <= 0 or addr < 0 or addr + length > xm.CONTROL_TABLE_SIZE:
        return None
    out = bytearray(s.table[addr:addr + length])
    for k, a in enumerate(range(addr, addr + length)):
        pointer = _INDIRECT_DATA.get(a)
        if pointer is not None:
            out[k] = s.table[get_reg(s.table, pointer)]
    return bytes(out)


def _runs(addr: int, data: bytes, s: EmulatedServo) -> list[tuple[int, bytes]]:
    """A write at ``addr`` as runs of consecutive target addresses (Indirect Data bytes resolved)."""
    runs: list[tuple[int, bytearray]] = []
    for k, byte in enumerate(data):
        a = addr + k
        pointer = _INDIRECT_DATA.get(a)
        target = get_reg(s.table, pointer) if pointer is not None else a
        if runs and runs[-1][0] + len(runs[-1][1]) == target:
            runs[-1][1].append(byte)
        else:
            runs.append((target, bytearray([byte])))
    return [(a, bytes(d)) for a, d in runs]


def _check_run(s: EmulatedServo, new: bytearray, addr: int, data: bytes) -> tuple[int, list[xm.Register]]:
    """Error number of one direct write run (0 if accepted) and the registers it sets."""
    end = addr + len(data)
    regs = []
    for a in range(addr, end):
        reg = _REGISTER_AT.get(a)
        if reg is None or not reg.writable:
            return p2.ERR_ACCESS, []
        if reg.eeprom and s.torque:
            return p2.ERR_ACCESS, []
        if reg.address < addr or reg.address + reg.size > end:
            return p2.ERR_DATA_LENGTH, []
        if reg.address == a:
            regs.append(reg)
    new[addr:end] = data
    return 0, regs


def check_write(s: EmulatedServo, addr: int, data: bytes, model: ServoModel) -> int:
    """Error number a write of ``data`` at ``addr`` would get (0 if it is accepted)."""
    if not data or addr < 0 or addr + len(data) > xm.CONTROL_TABLE_SIZE:
        return p2.ERR_ACCESS if data else p2.ERR_DATA_LENGTH
    new = bytearray(s.table)
    regs: list[xm.Register] = []
    for run_addr, run_data in _runs(addr, data, s):
        err, run_regs = _check_run(s, new, run_addr, run_data)
        if err:
            return err
        regs.extend(run_regs)
    tripped = get_reg(s.table, xm.BUS_WATCHDOG) == WATCHDOG_TRIPPED
    time_based = get_reg(new, xm.DRIVE_MODE) & xm.DRIVE_MODE_TIME_BASED_PROFILE
    for reg in regs:
        value = get_reg(new, reg)
        lo, hi = VALUE_RANGES.get(reg.address, (-(1 << 31), 1 << 32))
        if reg is xm.OPERATING_MODE and value not in OPERATING_MODES:
            return p2.ERR_DATA_RANGE
        if not lo <= value <= hi:
            return p2.ERR_DATA_RANGE
        if tripped and reg in GOAL_REGISTERS:
            return p2.ERR_DATA_RANGE  # e-Manual: the goal values are read-only after a Bus Watchdog error
        if reg is xm.GOAL_CURRENT and abs(value) > get_reg(new, xm.CURRENT_LIMIT):
            return p2.ERR_DATA_LIMIT
        if reg is xm.PROFILE_VELOCITY and time_based and value > xm.PROFILE_TIME_MAX_MS:
            return p2.ERR_DATA_RANGE
        if (reg is xm.GOAL_VELOCITY or (reg is xm.PROFILE_VELOCITY and not time_based)) \
                and abs(value) > get_reg(new, xm.VELOCITY_LIMIT):
            return p2.ERR_DATA_LIMIT
        if reg is xm.GOAL_PWM and abs(value) > get_reg(new, xm.PWM_LIMIT):
            return p2.ERR_DATA_LIMIT
        if reg is xm.GOAL_POSITION and get_reg(new, xm.OPERATING_MODE) == xm.OPERATING_MODE_POSITION \
                and not get_reg(new, xm.MIN_POSITION_LIMIT) <= value <= get_reg(new, xm.MAX_POSITION_LIMIT):
            return p2.ERR_DATA_LIMIT  # Position mode: the goal must lie inside Min/Max Position Limit
        if reg is xm.TORQUE_ENABLE and value and s.hardware_error & s.get(xm.SHUTDOWN):
            return p2.ERR_RESULT_FAIL
    return 0


def apply_write(s: EmulatedServo, addr: int, data: bytes, model: ServoModel) -> int:
    """Write ``data`` at ``addr`` if :func:`check_write` accepts it, with its side effects; the error number.

    Turning torque on starts the profile from the present position (and, unless the same write sets
    Goal Position, makes the present position the goal). Changing Operating Mode resets Profile
    Velocity/Acceleration to 0 and Goal PWM/Current to PWM/Current Limit, as the e-Manual says.
    """
    err = check_write(s, addr, data, model)
    if err:
        return err
    was_on, old_mode = s.torque, s.get(xm.OPERATING_MODE)
    runs = _runs(addr, data, s)
    for run_addr, run_data in runs:
        s.table[run_addr:run_addr + len(run_data)] = run_data
    goal_written = any(a <= xm.GOAL_POSITION.address < a + len(d) for a, d in runs)
    if s.torque and not was_on:
        s.trajectory, s.profile = s.position, None
        if not goal_written:
            s.set(xm.GOAL_POSITION, round(s.position))
    if s.get(xm.OPERATING_MODE) != old_mode:
        _reset_goals_and_profile(s)
    return 0


def _reset_goals_and_profile(s: EmulatedServo) -> None:
    s.set(xm.PROFILE_VELOCITY, 0)
    s.set(xm.PROFILE_ACCELERATION, 0)
    s.set(xm.GOAL_PWM, s.get(xm.PWM_LIMIT))
    s.set(xm.GOAL_CURRENT, s.get(xm.CURRENT_LIMIT))


def clear(s: EmulatedServo, params: bytes) -> int:
    """CLEAR: with the multi-turn parameters, Present Position back inside one turn (Result Fail if moving)."""
    if bytes(params) != xm.CLEAR_MULTI_TURN:
        return p2.ERR_DATA_RANGE
    if s.get(xm.MOVING) or abs(s.velocity) > 0.0:
        return p2.ERR_RESULT_FAIL
    turns = math.floor(s.position / xm.TICKS_PER_REV) * xm.TICKS_PER_REV
    if turns:
        s.position -= turns
        s.trajectory -= turns
        s.profile = None
        s.set(xm.GOAL_POSITION, s.get(xm.GOAL_POSITION) - turns)
    return 0


def heard_instruction(s: EmulatedServo, now_s: float) -> None:
    """An instruction packet reached the servo at bus time ``now_s`` (feeds the Bus Watchdog)."""
    s.last_instruction_s = now_s


def check_watchdog(s: EmulatedServo, now_s: float) -> bool:
    """Trip the Bus Watchdog if torque is on and no instruction came for longer than it allows; True if so.

    e-Manual: the servo stops, Bus Watchdog (98) reads -1 and the goal values become read-only until 0 is
    written to it. Modelling choice: the stop is immediate (the profile is dropped) and Goal Position is
    set to the present position, so the servo holds where it stopped.
    """
    wd = s.get(xm.BUS_WATCHDOG)
    if not s.torque or wd <= 0 or now_s - s.last_instruction_s <= wd * xm.BUS_WATCHDOG_UNIT_S:
        return False
    s.set(xm.BUS_WATCHDOG, WATCHDOG_TRIPPED)
    s.trajectory, s.profile = s.position, None
    s.set(xm.GOAL_POSITION, round(s.position))
    s.set(xm.GOAL_VELOCITY, 0)
    return True


def reboot(s: EmulatedServo, model: ServoModel) -> None:
    """REBOOT: RAM area back to defaults (torque off), hardware error cleared, goal = present position.

    Goal PWM and Goal Current start at PWM Limit and Current Limit (EEPROM), as after power-on.
    """
    for reg in (*xm.REGISTERS.values(), *_INDIRECT_ADDRESS_REGISTERS):
        if not reg.eeprom:
            s.set(reg, reg.default)
    _settle(s, model)


def factory_reset(s: EmulatedServo, option: int, model: ServoModel) -> None:
    """FACTORY_RESET: 0xFF resets everything (ID becomes 1), 0x01 keeps the ID, 0x02 keeps ID and baud."""
    keep_id, keep_baud = s.get(xm.ID), s.get(xm.BAUD_RATE)
    s.table[:] = default_table(1)
    if option in (0x01, 0x02):
        s.set(xm.ID, keep_id)
    if option == 0x02:
        s.set(xm.BAUD_RATE, keep_baud)
    _settle(s, model)


def _settle(s: EmulatedServo, model: ServoModel) -> None:
    s.hardware_error, s.registered, s.trajectory, s.profile = 0, None, s.position, None
    s.set(xm.GOAL_POSITION, round(s.position))
    s.set(xm.GOAL_PWM, s.get(xm.PWM_LIMIT))
    s.set(xm.GOAL_CURRENT, s.get(xm.CURRENT_LIMIT))
    refresh_registers(s, model)
