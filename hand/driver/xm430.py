"""The ROBOTIS XM430-W350 control table (Protocol 2.0) and the servo's physical constants.

One source of truth for the driver (``hand.driver.dynamixel``) and the emulator (``hand.emulator.bus``).
Addresses, sizes and defaults are those of the ROBOTIS e-Manual for the XM430-W350 (firmware 4x);
units are the servo's own (ticks, 2.69 mA, 0.229 rev/min, degrees Celsius) and are converted to SI
only by the helpers at the bottom.
"""

from __future__ import annotations

from dataclasses import dataclass

MODEL_NUMBER_XM430_W350 = 1020
"""Value of the Model Number register (address 0) of an XM430-W350."""


@dataclass(frozen=True)
class Register:
    """One control-table entry: byte address, size in bytes, default value, and whether it is writable."""

    address: int
    size: int
    default: int = 0
    writable: bool = True
    eeprom: bool = False  # EEPROM entries can only be written while torque is off
    signed: bool = False


# EEPROM area
MODEL_NUMBER = Register(0, 2, MODEL_NUMBER_XM430_W350, writable=False, eeprom=True)
MODEL_INFORMATION = Register(2, 4, 0, writable=False, eeprom=True)
FIRMWARE_VERSION = Register(6, 1, 46, writable=False, eeprom=True)
ID = Register(7, 1, 1, eeprom=True)
BAUD_RATE = Register(8, 1, 1, eeprom=True)
RETURN_DELAY_TIME = Register(9, 1, 250, eeprom=True)
DRIVE_MODE = Register(10, 1, 0, eeprom=True)
OPERATING_MODE = Register(11, 1, 3, eeprom=True)
SECONDARY_ID = Register(12, 1, 255, eeprom=True)
PROTOCOL_TYPE = Register(13, 1, 2, eeprom=True)
HOMING_OFFSET = Register(20, 4, 0, eeprom=True, signed=True)
MOVING_THRESHOLD = Register(24, 4, 10, eeprom=True)
TEMPERATURE_LIMIT = Register(31, 1, 80, eeprom=True)
MAX_VOLTAGE_LIMIT = Register(32, 2, 160, eeprom=True)
MIN_VOLTAGE_LIMIT = Register(34, 2, 95, eeprom=True)
PWM_LIMIT = Register(36, 2, 885, eeprom=True)
CURRENT_LIMIT = Register(38, 2, 1193, eeprom=True)
VELOCITY_LIMIT = Register(44, 4, 200, eeprom=True)
MAX_POSITION_LIMIT = Register(48, 4, 4095, eeprom=True)
MIN_POSITION_LIMIT = Register(52, 4, 0, eeprom=True)
SHUTDOWN = Register(63, 1, 52, eeprom=True)

# RAM area
TORQUE_ENABLE = Register(64, 1, 0)
LED = Register(65, 1, 0)
STATUS_RETURN_LEVEL = Register(68, 1, 2)
REGISTERED_INSTRUCTION = Register(69, 1, 0, writable=False)
HARDWARE_ERROR_STATUS = Register(70, 1, 0, writable=False)
VELOCITY_I_GAIN = Register(76, 2, 1920)
VELOCITY_P_GAIN = Register(78, 2, 100)
POSITION_D_GAIN = Register(80, 2, 0)
POSITION_I_GAIN = Register(82, 2, 0)
POSITION_P_GAIN = Register(84, 2, 800)
FEEDFORWARD_2ND_GAIN = Register(88, 2, 0)
FEEDFORWARD_1ST_GAIN = Register(90, 2, 0)
BUS_WATCHDOG = Register(98, 1, 0, signed=True)  # 0 off, 1..127 x 20 ms armed, -1 tripped
GOAL_PWM = Register(100, 2, 885, signed=True)
GOAL_CURRENT = Register(102, 2, 1193, signed=True)
GOAL_VELOCITY = Register(104, 4, 0, signed=True)
PROFILE_ACCELERATION = Register(108, 4, 0)
PROFILE_VELOCITY = Register(112, 4, 0)
GOAL_POSITION = Register(116, 4, 2048, signed=True)
REALTIME_TICK = Register(120, 2, 0, writable=False)
MOVING = Register(122, 1, 0, writable=False)
MOVING_STATUS = Register(123, 1, 0, writable=False)
PRESENT_PWM = Register(124, 2, 0, writable=False, signed=True)
PRESENT_CURRENT = Register(126, 2, 0, writable=False, signed=True)
PRESENT_VELOCITY = Register(128, 4, 0, writable=False, signed=True)
PRESENT_POSITION = Register(132, 4, 2048, writable=False, signed=True)
VELOCITY_TRAJECTORY = Register(136, 4, 0, writable=False, signed=True)
POSITION_TRAJECTORY = Register(140, 4, 0, writable=False, signed=True)
PRESENT_INPUT_VOLTAGE = Register(144, 2, 120, writable=False)
PRESENT_TEMPERATURE = Register(146, 1, 30, writable=False)

CONTROL_TABLE_SIZE = 662
"""Bytes of control table modelled (addresses 0..661, through the second bank of indirect data)."""

REGISTERS: dict[str, Register] = {
    name: value for name, value in globals().items() if isinstance(value, Register)
}
"""Every register above by its upper-case name."""

# Indirect Address n (2 bytes each, RAM) holds a control-table address (64..661); Indirect Data n (1 byte)
# reads and writes the byte at that address. Two banks of 28: (first address, first data, count).
INDIRECT_BANKS: tuple[tuple[int, int, int], ...] = ((168, 224, 28), (578, 634, 28))
INDIRECT_TARGET_RANGE = (64, 661)
"""Addresses an Indirect Address may hold (the RAM area; EEPROM cannot be mapped)."""


def indirect_address_register(n: int) -> Register:
    """Indirect Address ``n`` (1..56): its register, whose default points at Indirect Data ``n`` itself."""
    bank = 0 if n <= 28 else 1
    first_addr, first_data, count = INDIRECT_BANKS[bank]
    k = n - 1 - bank * count
    if not 0 <= k < count:
        raise ValueError(f"indirect address number {n} is outside 1..56")
    return Register(first_addr + 2 * k, 2, first_data + k)


def indirect_data_address(n: int) -> int:
    """Control-table address of Indirect Data ``n`` (1..56)."""
    return indirect_address_register(n).default


# Drive Mode (address 10) bits
DRIVE_MODE_REVERSE = 0x01
DRIVE_MODE_TIME_BASED_PROFILE = 0x04
"""Bit 2: Profile Velocity (112) is the profile's time span in ms, Profile Acceleration (108) its ramp time."""
DRIVE_MODE_TORQUE_ON_BY_GOAL = 0x08

# CLEAR instruction (0x10) parameters: reset the multi-turn part of Present Position (only while stopped)
CLEAR_MULTI_TURN = bytes([0x01, 0x44, 0x58, 0x4C, 0x22])

PROFILE_TIME_MAX_MS = 32737
"""Largest Profile Velocity in time-based mode (ms)."""
PROFILE_ACCELERATION_UNIT_RPM2 = 214.577
"""Profile Acceleration unit in velocity-based mode: 214.577 rev/min^2."""
BUS_WATCHDOG_UNIT_S = 0.020
"""Bus Watchdog (98) unit: 20 ms."""
RETURN_DELAY_UNIT_S = 2e-6
"""Return Delay Time (9) unit: 2 us."""

# Operating Mode (address 11) values
OPERATING_MODE_CURRENT = 0
OPERATING_MODE_VELOCITY = 1
OPERATING_MODE_POSITION = 3
OPERATING_MODE_EXTENDED_POSITION = 4
OPERATING_MODE_CURRENT_BASED_POSITION = 5
OPERATING_MODE_PWM = 16

# Baud Rate (address 8) register value -> bits per second
BAUD_RATES: dict[int, int] = {
    0: 9_600, 1: 57_600, 2: 115_200, 3: 1_000_000, 4: 2_000_000, 5: 3_000_000, 6: 4_000_000, 7: 4_500_000,
}

# Hardware Error Status (address 70) bits
HARDWARE_ERROR_BITS: dict[int, str] = {
    0: "input voltage error",
    2: "overheating error",
    3: "motor encoder error",
    4: "electrical shock error",
    5: "overload error",
}

# Physical constants (e-Manual, XM430-W350 at 12 V)
TICKS_PER_REV = 4096
"""Position resolution: 4096 ticks per revolution (0.088 degrees per tick)."""
CURRENT_UNIT_A = 0.00269
"""Present/Goal Current and Current Limit unit: 2.69 mA."""
VELOCITY_UNIT_RPM = 0.229
"""Profile Velocity and Present Velocity unit: 0.229 rev/min."""
STALL_CURRENT_A = 2.3
"""Stall current at 12 V, amperes."""
STALL_TORQUE_NM = 4.1
"""Stall torque at 12 V, newton-metres."""
NO_LOAD_SPEED_RPM = 46.0
"""No-load speed at 12 V, rev/min."""


def decode_hardware_error(status: int) -> list[str]:
    """Names of the bits set in a Hardware Error Status byte (unknown bits as 'bit N')."""
    return [HARDWARE_ERROR_BITS.get(bit, f"bit {bit}") for bit in range(8) if status & (1 << bit)]


def ticks_to_rad(ticks: float) -> float:
    """Position ticks to radians (2048 ticks = pi, no offset)."""
    return float(ticks) * 2.0 * 3.141592653589793 / TICKS_PER_REV


def rad_to_ticks(rad: float) -> float:
    """Radians to position ticks (not rounded)."""
    return float(rad) * TICKS_PER_REV / (2.0 * 3.141592653589793)


def current_units_to_amps(units: int) -> float:
    """Present Current register value (signed) to amperes."""
    return units * CURRENT_UNIT_A


def amps_to_current_units(amps: float) -> int:
    """Amperes to the nearest Current register unit."""
    return int(round(amps / CURRENT_UNIT_A))


def rad_s_to_velocity_units(rad_s: float) -> int:
    """Angular speed in rad/s to Profile Velocity units (0.229 rev/min), at least 1."""
    rpm = rad_s * 60.0 / (2.0 * 3.141592653589793)
    return max(1, int(round(rpm / VELOCITY_UNIT_RPM)))


def velocity_units_to_rad_s(units: int) -> float:
    """Profile/Present Velocity units (0.229 rev/min) to rad/s."""
    return units * VELOCITY_UNIT_RPM * 2.0 * 3.141592653589793 / 60.0


def baud_register_value(bps: int) -> int:
    """The Baud Rate (8) register value of a bit rate; ValueError for a rate the XM430 does not offer."""
    for value, rate in BAUD_RATES.items():
        if rate == int(bps):
            return value
    raise ValueError(f"{bps} baud is not an XM430 baud rate ({', '.join(str(r) for r in BAUD_RATES.values())})")
