"""The Model Q's Dynamixel backend: XM430-W350 servos on Protocol 2.0 through dynamixel-sdk, with safety.

``DynamixelBus`` is the wire: ping, reads and writes, sync write and sync read of byte blocks, each with bounded
retries that end in a ``CommunicationFault`` naming the servo. ``DynamixelHand`` is the ``HandBackend`` for
``hand.modelq.ModelQ``. Its life has three steps, and only the last two write anything:

- ``connect()`` opens the port, pings every servo, checks its model and reads it (PING, READ and SYNC_READ
  only: ``status`` stops here, torque left as it is). Unless asked not to, a servo whose Present Position
  lies outside its configured encoder range is refused (``OutOfRangeFault``, naming servo, ticks and range)
  and nothing is written.
- ``configure()`` (the CLI's ``configure``) and ``enable()`` (the start of motion) write the EEPROM settings
  (Operating Mode 5, Drive Mode time-based profile, Current Limit, position limits, Return Delay Time; Baud
  Rate in ``configure`` only) *only where the stored value differs*, so a hand that holds an object keeps its
  torque between commands; ``enable()`` refuses a servo with torque on whose EEPROM differs (run configure).
  ``enable()`` then maps the feedback registers into one indirect block (Indirect Address 1..15), sets Goal
  Current to the current cap, keeps each torque-on servo's goal (if inside its range; else holds it where it
  is), turns torque on where it was off, and arms the Bus Watchdog (98) at ``bus_watchdog_s``.
- ``close()`` (every exit path of the context manager) applies the safe state.

Guards, all applied by ``read_state()``:
- every Goal Position goes through one gateway that clamps it to the actuator's configured tick range (in
  current-based position mode the servo's own Min/Max Position Limit do not apply, so this clamp is the guard);
- the current cap: ``operating_mode = "position"`` is refused by the parameter schema, so the servos always run
  in current-based position mode, where Goal Current = Current Limit caps the motor current;
- a servo drawing more than the overload threshold is held at its present position (``OverloadEvent``);
- a servo at or above the temperature limit, or with any Hardware Error Status bit: torque off on that servo,
  the configured safe state on the others, then ``OverheatFault`` / ``HardwareErrorFault`` whose message
  names the state each servo was left in; a servo that stops answering mid-motion likewise
  (``CommunicationFault``), so the others stop at once;
- a tripped Bus Watchdog (the host was silent too long): re-armed, the goal re-sent, ``WatchdogEvent``;
- a servo that stands short of its goal after the waypoint's planned time is settled with a ``StallEvent``.

Safe states (``hold``: goal = the position read after the fault, each servo where it is now; ``torque_off``)
use positions read after the fault (per servo when the sync read fails, so a missing servo does not leave the
others on stale goals); they run with SIGINT/SIGTERM/SIGHUP blocked, after resetting the SDK's port (an
interrupted transaction leaves it marked busy), and return a ``SafeStateReport``.

Timing: ``send(targets, duration_s)`` writes Profile Acceleration, Profile Velocity and Goal Position (108..119,
one 12-byte sync write) in time-based profile mode: Profile Velocity = the waypoint's planned duration in ms,
Profile Acceleration = ``profile_ramp_fraction`` of it, so every servo ends its move when the plan says.

Feedback: one SYNC_READ of 15 bytes per servo through the indirect block (torque, hardware error, bus watchdog,
moving, current, velocity, position, temperature); before ``enable()`` (``status``) the direct block 64..146.

Waiting for a reply: the SDK reads the port without blocking (pyserial timeout 0) in a loop until the reply is
whole or its packet timeout has passed, which spins a core for the reply's whole wire time; the port here
(``WaitingPort``) lets a read that finds nothing wait on the port's descriptor until a byte arrives (at most
``READ_WAIT_S``, never past the packet timeout), so bytes are read the moment they arrive and the SDK's timeouts
and retries are as before, without the spin.
"""

from __future__ import annotations

import contextlib
import os
import select
import signal
import threading
import time
from dataclasses import dataclass

from dynamixel_sdk import COMM_SUCCESS, GroupSyncRead, GroupSyncWrite, PacketHandler, PortHandler

from hand.driver import xm430
from hand.faults import (
    CommunicationFault,
    ConfigurationFault,
    ConnectionFault,
    HandFault,
    HardwareErrorFault,
    OutOfRangeFault,
    OverheatFault,
    OverloadEvent,
    SafeStateReport,
    StallEvent,
    WatchdogEvent,
)
from hand.modelq.backend import ActuatorReading, HandState
from hand.modelq.description import OPERATING_MODES, SERVO_BAUD_RATES, ModelQDescription

PROTOCOL_VERSION = 2.0
_ERROR_NUMBER_MASK = 0x7F  # status packet error byte: bit 7 is the hardware-error alert, the rest a number

FEEDBACK: tuple[tuple[str, xm430.Register], ...] = (
    ("torque", xm430.TORQUE_ENABLE), ("hardware_error", xm430.HARDWARE_ERROR_STATUS),
    ("watchdog", xm430.BUS_WATCHDOG), ("moving", xm430.MOVING), ("current", xm430.PRESENT_CURRENT),
    ("velocity", xm430.PRESENT_VELOCITY), ("position", xm430.PRESENT_POSITION),
    ("temperature", xm430.PRESENT_TEMPERATURE),
)
"""What every poll reads, in the order of the indirect block."""
INDIRECT_TARGETS = tuple(a for _, reg in FEEDBACK for a in range(reg.address, reg.address + reg.size))
INDIRECT_START = xm430.indirect_data_address(1)
INDIRECT_LENGTH = len(INDIRECT_TARGETS)  # 15 bytes
DIRECT_START = xm430.TORQUE_ENABLE.address
DIRECT_LENGTH = xm430.PRESENT_TEMPERATURE.address + 1 - DIRECT_START  # 64..146: 83 bytes
DIRECT_EXTRA = (("goal", xm430.GOAL_POSITION),)
PROFILE_BLOCK_START = xm430.PROFILE_ACCELERATION.address  # 108..119: acceleration, velocity, goal position
EEPROM_CHECKED = (xm430.OPERATING_MODE, xm430.DRIVE_MODE, xm430.CURRENT_LIMIT, xm430.MAX_POSITION_LIMIT,
                  xm430.MIN_POSITION_LIMIT, xm430.RETURN_DELAY_TIME)


READ_WAIT_S = 0.05
"""Longest single wait (s) of a port read that found nothing (WaitingPort)."""


class WaitingPort(PortHandler):
    """dynamixel-sdk's PortHandler whose read, when nothing has arrived and the packet timeout has not passed,
    waits (select) on the port until a byte arrives, at most ``READ_WAIT_S`` and no longer than the time left
    before the timeout, then reads what came (the module docstring's "Waiting for a reply")."""

    def readPort(self, length):  # noqa: N802 -- the SDK's name
        data = self.ser.read(length)
        if data or length <= 0:
            return data
        left_s = (self.packet_timeout - self.getTimeSinceStart()) * 1e-3  # the SDK keeps ms
        if left_s <= 0:
            return data
        try:
            select.select([self.ser.fileno()], [], [], min(left_s, READ_WAIT_S))
        except (OSError, ValueError, AttributeError):  # no descriptor to wait on: the SDK's own loop
            return data
        return self.ser.read(length)


def _to_signed(value: int, reg: xm430.Register) -> int:
    """Unsigned register value as read from the bus to the register's signed value where it is signed."""
    bits = 8 * reg.size
    if reg.signed and value >= 1 << (bits - 1):
        return value - (1 << bits)
    return value


def _le(value: int, size: int) -> bytes:
    """Little-endian bytes of a register value (two's complement if negative)."""
    return (int(value) & ((1 << (8 * size)) - 1)).to_bytes(size, "little")


def _layout(fields: tuple[tuple[str, xm430.Register], ...], start: int | None) -> dict[str, tuple[int, xm430.Register]]:
    """Offsets of ``fields`` in a block: at their addresses from ``start``, or packed in order (None)."""
    out, offset = {}, 0
    for name, reg in fields:
        out[name] = (reg.address - start if start is not None else offset, reg)
        offset += reg.size
    return out


INDIRECT_LAYOUT = _layout(FEEDBACK, None)
DIRECT_LAYOUT = _layout(FEEDBACK + DIRECT_EXTRA, DIRECT_START)


def decode_block(block: bytes, layout: dict[str, tuple[int, xm430.Register]]) -> dict[str, int]:
    """The named register values of one servo's feedback block."""
    return {name: _to_signed(int.from_bytes(block[o:o + reg.size], "little"), reg) for name, (o, reg) in layout.items()}


@contextlib.contextmanager
def _signals_deferred():
    """Block SIGINT, SIGTERM and SIGHUP (main thread only) so a second Ctrl-C cannot cut a safe state short."""
    blocked = threading.current_thread() is threading.main_thread()
    sigs = {signal.SIGINT, signal.SIGTERM, signal.SIGHUP}
    old = signal.pthread_sigmask(signal.SIG_BLOCK, sigs) if blocked else None
    try:
        yield
    finally:
        if blocked:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)


class DynamixelBus:
    """One Protocol 2.0 bus through dynamixel-sdk, with bounded retries on every transaction."""

    def __init__(self, port: str, baudrate: int = 57600, ids: tuple[int, ...] = (1, 2, 3, 4),
                 retries: int = 3, retry_wait_s: float = 0.01, names: dict[int, str] | None = None) -> None:
        self.port_name, self.baudrate, self.ids = port, int(baudrate), tuple(ids)
        self.retries, self.retry_wait_s = int(retries), float(retry_wait_s)
        self.names = names or {}
        self.port: PortHandler | None = None
        self.packet = PacketHandler(PROTOCOL_VERSION)
        self._groups: dict[tuple[int, int, tuple[int, ...]], GroupSyncRead] = {}

    def who(self, servo_id: int | None) -> str:
        """'servo 3 (finger_3)', or 'the bus on /dev/ttyUSB0' for None."""
        if servo_id is None:
            return f"the bus on {self.port_name}"
        name = self.names.get(servo_id)
        return f"servo {servo_id}" + (f" ({name})" if name else "")

    def open(self) -> None:
        """Open the port at the baud rate; ConnectionFault naming the port if it is missing or unusable."""
        if not os.path.exists(self.port_name):
            raise ConnectionFault(f"serial port {self.port_name} does not exist: plug in the U2D2/USB2Dynamixel "
                                  "adapter or pass the right --port")
        self.port = WaitingPort(self.port_name)
        try:
            opened = self.port.openPort() and self.port.setBaudRate(self.baudrate)
        except (OSError, ValueError) as exc:  # serial.SerialException is an OSError
            self.port = None
            raise ConnectionFault(f"cannot open serial port {self.port_name}: {exc}; check that it is the Dynamixel "
                                  "adapter, that you may open it (dialout group) and that no other program holds it"
                                  ) from exc
        if not opened:
            raise ConnectionFault(f"cannot open serial port {self.port_name} at {self.baudrate} baud")
        self._groups.clear()

    def set_baudrate(self, baudrate: int) -> None:
        """Switch the open port to another bit rate."""
        self._port().setBaudRate(int(baudrate))
        self.baudrate = int(baudrate)

    def close(self) -> None:
        """Close the port (idempotent)."""
        if self.port is not None and self.port.is_open:
            self.port.closePort()
        self.port = None

    def reset(self) -> None:
        """Make the port usable after an interrupted transaction: clear the SDK's busy flag, drop late bytes."""
        if self.port is not None:
            self.port.is_using = False
            time.sleep(self.retry_wait_s)
            with contextlib.suppress(OSError):
                self.port.clearPort()

    def _port(self) -> PortHandler:
        if self.port is None:
            raise ConnectionFault(f"the bus on {self.port_name} is not open")
        return self.port

    def _flush(self) -> None:
        """Pause, then drop whatever late bytes are waiting, before a retry."""
        time.sleep(self.retry_wait_s)
        if self.port is not None:
            self.port.clearPort()

    def _transact(self, servo_id: int, what: str, fn, retries: int | None = None):
        """Call an SDK TxRx function with retries; its result without the (result, error) tail."""
        self._port()
        last = ""
        for _ in range((self.retries if retries is None else retries) + 1):
            out = fn()
            result, error = out[-2], out[-1]
            if result == COMM_SUCCESS:
                if error & _ERROR_NUMBER_MASK:
                    raise HandFault(f"{self.who(servo_id)} refused {what}: "
                                    f"{self.packet.getRxPacketError(error & _ERROR_NUMBER_MASK)}", servo_id)
                return out[:-2]
            last = self.packet.getTxRxResult(result)
            self._flush()
        tries = (self.retries if retries is None else retries) + 1
        raise CommunicationFault(f"{self.who(servo_id)}: {what} failed after {tries} tries: {last}; "
                                 "check its cable, power and id", servo_id, last)

    def ping(self, servo_id: int, retries: int | None = None) -> int:
        """Ping one servo; its model number."""
        (model,) = self._transact(servo_id, "ping", lambda: self.packet.ping(self.port, servo_id), retries)
        return int(model)

    def read(self, servo_id: int, reg: xm430.Register) -> int:
        """Read one register of one servo (signed where the register is)."""
        data = self.read_block(servo_id, reg.address, reg.size)
        return _to_signed(int.from_bytes(data, "little"), reg)

    def read_block(self, servo_id: int, address: int, length: int, retries: int | None = None) -> bytes:
        """READ ``length`` bytes from ``address`` of one servo."""
        (data,) = self._transact(servo_id, f"read of {length} bytes at address {address}",
                                 lambda: self.packet.readTxRx(self.port, servo_id, address, length), retries)
        return bytes(data)

    def write(self, servo_id: int, reg: xm430.Register, value: int) -> None:
        """Write one register of one servo and check its status packet."""
        self.write_block(servo_id, reg.address, _le(value, reg.size), f"write of {value} to address {reg.address}")

    def write_block(self, servo_id: int, address: int, data: bytes, what: str | None = None) -> None:
        """WRITE bytes at ``address`` of one servo and check its status packet."""
        self._transact(servo_id, what or f"write of {len(data)} bytes at address {address}",
                       lambda: (*self.packet.writeTxRx(self.port, servo_id, address, len(data), list(data)),))

    def sync_write(self, address: int, values: dict[int, bytes]) -> None:
        """Write the same address range of several servos in one SYNC_WRITE (no status packets come back)."""
        if not values:
            return
        length = len(next(iter(values.values())))
        group = GroupSyncWrite(self._port(), self.packet, address, length)
        for i, v in values.items():
            group.addParam(i, list(v))
        last = ""
        for _ in range(self.retries + 1):
            result = group.txPacket()
            if result == COMM_SUCCESS:
                return
            last = self.packet.getTxRxResult(result)
            self._flush()
        raise CommunicationFault(f"{self.who(None)}: sync write to address {address} failed: {last}", None, last)

    def sync_read(self, address: int, length: int, ids: tuple[int, ...] | None = None) -> dict[int, bytes]:
        """SYNC_READ ``length`` bytes at ``address`` of every servo; CommunicationFault names the one that failed."""
        ids = tuple(ids or self.ids)
        key = (address, length, ids)
        group = self._groups.get(key)
        if group is None:
            group = GroupSyncRead(self._port(), self.packet, address, length)
            for i in ids:
                group.addParam(i)
            self._groups[key] = group
        last, culprit = "", None
        for _ in range(self.retries + 1):
            result = group.txRxPacket()
            if result == COMM_SUCCESS:
                return {i: bytes(group.data_dict[i]) for i in ids}
            last = self.packet.getTxRxResult(result)
            # GroupSyncRead reads replies in id order and stops at the first failure, whose data it empties
            culprit = next((i for i in ids if len(group.data_dict.get(i, ())) != length), None)
            self._flush()
        raise CommunicationFault(f"{self.who(culprit)}: no valid reply to the sync read of {length} bytes at "
                                 f"address {address} after {self.retries + 1} tries: {last}; check its cable and "
                                 "power", culprit, last)


@dataclass(frozen=True)
class ServoStatus:
    """One servo as ``status`` shows it: None values where it did not answer."""

    id: int
    name: str
    values: dict[str, int] | None
    encoder_range: tuple[int, int]
    error: str = ""

    @property
    def in_range(self) -> bool | None:
        """Whether Present Position lies inside the configured encoder range (None without a reading)."""
        if self.values is None:
            return None
        return self.encoder_range[0] <= self.values["position"] <= self.encoder_range[1]


class DynamixelHand:
    """The Model Q on a Dynamixel bus: a HandBackend with configuration and safety guards (module doc)."""

    def __init__(self, description: ModelQDescription, port: str, baudrate: int | None = None,
                 safe_state: str | None = None, poll_period_s: float | None = None) -> None:
        self.description = description
        self.settings = description.servo
        self.actuators = description.actuators
        self.safe_state = safe_state or self.settings.safe_state
        # start-to-start period of the feedback reads in wait_until_reached (s)
        self.poll_period_s = poll_period_s if poll_period_s is not None else 1.0 / self.settings.poll_rate_hz
        self.names = {i: a.name for i, a in self.actuators.items()}
        self.bus = DynamixelBus(port, baudrate or self.settings.baudrate, tuple(sorted(self.actuators)),
                                self.settings.retries, self.settings.retry_wait_s, self.names)
        self.events: list[OverloadEvent | StallEvent | WatchdogEvent] = []
        self.goals: dict[int, int] = {}
        self.last_safe_state: SafeStateReport | None = None
        self._held: set[int] = set()
        self._stalled: set[int] = set()
        self._last: HandState | None = None
        self._stopped: str | None = None
        self._connected = False
        self._enabled = False
        self._wrote = False  # enable() has begun writing: close() must apply the safe state
        self._segment_end = 0.0
        self._watchdog_units = max(1, min(127, round(self.settings.bus_watchdog_s / xm430.BUS_WATCHDOG_UNIT_S)))

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> DynamixelHand:
        self.connect()
        try:
            self.enable()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def connect(self, check_range: bool = True, require_all: bool = True) -> dict[int, ServoStatus]:
        """Open the port, ping and read every servo (reads only); refuse a servo outside its range.

        Returns what each servo reported; with ``require_all=False`` a missing servo is listed, not raised.
        """
        self.bus.open()
        self._connected = True
        try:
            survey = self._survey(require_all)
            if check_range:
                for st in survey.values():
                    if st.values is not None and not st.in_range:
                        lo, hi = st.encoder_range
                        ticks = st.values["position"]
                        raise OutOfRangeFault(
                            f"{self.bus.who(st.id)} on {self.bus.port_name} is at {ticks} ticks, outside its "
                            f"configured range {lo}..{hi}; nothing was moved: move it into the range by hand with "
                            "torque off, or re-measure the range with `status` and fix the parameter file",
                            st.id, ticks, (lo, hi))
        except BaseException:
            self.bus.close()
            self._connected = False
            raise
        return survey

    def _survey(self, require_all: bool) -> dict[int, ServoStatus]:
        """Ping (model check) and read the direct block of every servo; PING and READ only."""
        out: dict[int, ServoStatus] = {}
        answered = 0
        for i in self.bus.ids:
            a = self.actuators[i]
            rng = (a.encoder_min, a.encoder_max)
            try:
                model = self.bus.ping(i, retries=None if require_all else 1)
                if model != xm430.MODEL_NUMBER_XM430_W350:
                    raise ConnectionFault(f"servo {i} on {self.bus.port_name} has model number {model}, expected "
                                          f"{xm430.MODEL_NUMBER_XM430_W350} (XM430-W350)", i)
                block = self.bus.read_block(i, DIRECT_START, DIRECT_LENGTH)
            except CommunicationFault as exc:
                if require_all:
                    hint = ("check power, wiring, servo id and baud rate" if answered else
                            "check power and wiring; if the servos run at another baud rate, `configure` finds "
                            "them and switches them to the configured one")
                    raise ConnectionFault(f"no answer from {self.bus.who(i)} on {self.bus.port_name} at "
                                          f"{self.bus.baudrate} baud ({exc.error}): {hint}", i) from exc
                out[i] = ServoStatus(i, a.name, None, rng, "no reply")
                continue
            answered += 1
            out[i] = ServoStatus(i, a.name, decode_block(block, DIRECT_LAYOUT), rng)
        return out

    def status(self) -> dict[int, ServoStatus]:
        """Read every servo (PING, READ only; faulted and missing servos included); connect first."""
        return self._survey(require_all=False)

    def _desired_eeprom(self, i: int, stored_drive_mode: int) -> dict[xm430.Register, int]:
        s, a = self.settings, self.actuators[i]
        return {
            xm430.OPERATING_MODE: OPERATING_MODES[s.operating_mode],
            # keep a user's reverse bit (ranges are measured in it); time-based profile on; torque-on-by-goal off
            xm430.DRIVE_MODE: (stored_drive_mode & xm430.DRIVE_MODE_REVERSE) | xm430.DRIVE_MODE_TIME_BASED_PROFILE,
            xm430.CURRENT_LIMIT: xm430.amps_to_current_units(s.current_limit_a),
            xm430.MAX_POSITION_LIMIT: a.encoder_max,
            xm430.MIN_POSITION_LIMIT: a.encoder_min,
            xm430.RETURN_DELAY_TIME: s.return_delay_us // 2,
        }

    def _eeprom_differences(self) -> dict[int, dict[xm430.Register, tuple[int, int]]]:
        """For every servo, the EEPROM registers whose stored value differs: register -> (stored, wanted)."""
        out = {}
        for i in self.bus.ids:
            stored = {reg: self.bus.read(i, reg) for reg in EEPROM_CHECKED}
            wanted = self._desired_eeprom(i, stored[xm430.DRIVE_MODE])
            out[i] = {reg: (stored[reg], v) for reg, v in wanted.items() if stored[reg] != v}
        return out

    def _write_eeprom(self, allow_torque_off: bool) -> list[str]:
        changes = []
        reg_names = {v: k.lower() for k, v in xm430.REGISTERS.items()}
        for i, diff in self._eeprom_differences().items():
            if not diff:
                continue
            what = ", ".join(f"{reg_names[r]} {old} -> {new}" for r, (old, new) in diff.items())
            if self.bus.read(i, xm430.TORQUE_ENABLE):
                if not allow_torque_off:
                    raise ConfigurationFault(
                        f"{self.bus.who(i)} has torque on and stored settings that differ from the parameter file "
                        f"({what}); run `python -m hand.modelq --port {self.bus.port_name} configure` (it turns that "
                        "servo's torque off to write them)", i)
                self.bus.write(i, xm430.TORQUE_ENABLE, 0)
                changes.append(f"{self.bus.who(i)}: torque turned off to write its EEPROM")
            for reg, (_, new) in diff.items():
                self.bus.write(i, reg, new)
            changes.append(f"{self.bus.who(i)}: {what}")
        return changes

    def configure(self) -> list[str]:
        """Find the servos' baud rate and set the configured one, then write the EEPROM settings that differ.

        Opens the port itself (call instead of connect). Returns one line per change; [] if nothing differed.
        """
        target = self.bus.baudrate
        self.bus.open()
        self._connected = True
        changes: list[str] = []
        try:
            first = self.bus.ids[0]
            found = None
            for rate in (target, *(r for r in SERVO_BAUD_RATES if r != target)):
                self.bus.set_baudrate(rate)
                with contextlib.suppress(CommunicationFault):
                    self.bus.ping(first, retries=1)
                    found = rate
                    break
            if found is None:
                raise ConnectionFault(f"no answer from {self.bus.who(first)} on {self.bus.port_name} at any of "
                                      f"{list(SERVO_BAUD_RATES)} baud: check power, wiring and servo id", first)
            if found != target:
                for i in self.bus.ids:
                    if self.bus.read(i, xm430.TORQUE_ENABLE):
                        self.bus.write(i, xm430.TORQUE_ENABLE, 0)
                        changes.append(f"{self.bus.who(i)}: torque turned off to write its EEPROM")
                    self.bus.write(i, xm430.BAUD_RATE, xm430.baud_register_value(target))
                    changes.append(f"{self.bus.who(i)}: baud rate {found} -> {target}")
                self.bus.set_baudrate(target)
                time.sleep(0.05)
            self._survey(require_all=True)
            changes += self._write_eeprom(allow_torque_off=True)
        except BaseException:
            self.bus.close()
            self._connected = False
            raise
        return changes

    def enable(self) -> None:
        """Start of motion: EEPROM where it differs (torque off only), feedback map, goals, torque, watchdog."""
        self._wrote = True
        self._write_eeprom(allow_torque_off=False)
        s = self.settings
        indirect = b"".join(_le(a, 2) for a in INDIRECT_TARGETS)
        limit_units = xm430.amps_to_current_units(s.current_limit_a)
        direct = self.bus.sync_read(DIRECT_START, DIRECT_LENGTH)
        hold: dict[int, int] = {}
        for i in self.bus.ids:
            v = decode_block(direct[i], DIRECT_LAYOUT)
            if v["hardware_error"]:
                names = xm430.decode_hardware_error(v["hardware_error"])
                raise HardwareErrorFault(f"{self.bus.who(i)} reports hardware error 0x{v['hardware_error']:02x}: "
                                         f"{', '.join(names)}; fix the cause, then reboot or power-cycle it",
                                         i, v["hardware_error"], names)
            if v["watchdog"]:
                self.bus.write(i, xm430.BUS_WATCHDOG, 0)  # disarm (and clear a tripped one) while setting up
            self.bus.write_block(i, xm430.indirect_address_register(1).address, indirect, "indirect address map")
            self.bus.write(i, xm430.GOAL_CURRENT, limit_units)
            a = self.actuators[i]
            if v["torque"] and a.encoder_min <= v["goal"] <= a.encoder_max:
                self.goals[i] = v["goal"]  # holding something: keep its goal, and its grip
            else:
                hold[i] = a.clamp_ticks(v["position"])
        self._write_profile_goals(hold, {i: 0.0 for i in hold})
        for i in self.bus.ids:
            if not decode_block(direct[i], DIRECT_LAYOUT)["torque"]:
                self.bus.write(i, xm430.TORQUE_ENABLE, 1)
            self.bus.write(i, xm430.BUS_WATCHDOG, self._watchdog_units)
        self._enabled = True
        self.read_state()

    def close(self) -> None:
        """Apply the safe state (best effort) and close the port; safe to call twice."""
        if not self._connected:
            return
        try:
            if self._enabled or self._wrote:
                self.apply_safe_state(final=True)
        finally:
            self.bus.close()
            self._connected = False
            self._enabled = self._wrote = False

    # ------------------------------------------------------------------ safe state
    def _read_positions(self) -> dict[int, dict[str, int] | None]:
        """Fresh feedback of every servo: one sync read, else one read per servo (None for no reply)."""
        start, length, layout = self._feedback_block()
        try:
            return {i: decode_block(b, layout) for i, b in self.bus.sync_read(start, length).items()}
        except HandFault:
            out: dict[int, dict[str, int] | None] = {}
            for i in self.bus.ids:
                try:
                    out[i] = decode_block(self.bus.read_block(i, start, length, retries=1), layout)
                except HandFault:
                    out[i] = None
            return out

    def apply_safe_state(self, off: frozenset[int] | set[int] = frozenset(), final: bool = False) -> SafeStateReport:
        """Hold every servo where it is now (or turn torque off), ``off`` servos torque off; the report.

        Positions are read now, after whatever went wrong. ``final`` (on close) disarms the Bus Watchdog of held
        servos so they keep holding; otherwise it is re-armed, so a host that then dies still stops the hand.
        """
        with _signals_deferred():
            self.bus.reset()
            fresh = self._read_positions()
            applied: dict[int, str] = {}
            hold: dict[int, int] = {}
            for i in self.bus.ids:
                v = fresh.get(i)
                if v is None:
                    applied[i] = "no reply (state unknown)"
                elif self.safe_state == "torque_off" or i in off:
                    try:
                        self.bus.write(i, xm430.TORQUE_ENABLE, 0)
                        applied[i] = "torque off"
                    except HandFault as exc:
                        applied[i] = f"torque off failed ({exc})"
                elif not v["torque"]:
                    applied[i] = "torque off (it already was)"
                else:
                    hold[i] = self.actuators[i].clamp_ticks(v["position"])
            try:
                self._write_profile_goals(hold, {i: 0.0 for i in hold})
                for i, g in hold.items():
                    applied[i] = f"held at {g} ticks"
                    with contextlib.suppress(HandFault):
                        self.bus.write(i, xm430.BUS_WATCHDOG, 0)
                        if not final:
                            self.bus.write(i, xm430.BUS_WATCHDOG, self._watchdog_units)
            except HandFault as exc:
                for i in hold:
                    applied[i] = f"hold failed ({exc})"
            report = SafeStateReport(applied, self.names)
            self.last_safe_state = report
            return report

    # ------------------------------------------------------------------ commands
    def _write_profile_goals(self, goals: dict[int, int], durations: dict[int, float]) -> None:
        """One sync write of Profile Acceleration, Profile Velocity (time-based, ms) and Goal Position."""
        if not goals:
            return
        ramp = self.settings.profile_ramp_fraction
        block = {}
        for i, g in goals.items():
            ms = min(max(int(round(durations[i] * 1000.0)), 0), xm430.PROFILE_TIME_MAX_MS)
            block[i] = _le(int(ms * ramp), 4) + _le(ms, 4) + _le(g, 4)
        self.bus.sync_write(PROFILE_BLOCK_START, block)
        self.goals.update(goals)

    def _clamped(self, ticks: dict[int, float]) -> dict[int, int]:
        """The one gateway to Goal Position: each tick target clamped to its actuator's configured range."""
        return {i: self.actuators[i].clamp_ticks(t) for i, t in ticks.items()}

    def send_ticks(self, ticks: dict[int, float], duration_s: float | None = None) -> dict[int, int]:
        """Command raw encoder ticks (clamped to the range), reached in ``duration_s``; the ticks sent."""
        if self._stopped:
            raise HandFault(f"the hand was stopped ({self._stopped}); reconnect after fixing the cause")
        if not self._enabled:
            raise HandFault("the hand is not enabled: use `with DynamixelHand(...)` or call enable() first")
        goals = self._clamped(ticks)
        now = self._last.actuators if self._last else {}
        durations = {}
        for i, g in goals.items():
            if duration_s is not None:
                durations[i] = max(float(duration_s), 0.0)
            else:  # as fast as the actuator's configured speed allows
                here = now[i].ticks if i in now else self.goals.get(i, g)
                speed = xm430.rad_to_ticks(self.actuators[i].max_speed_rad_s)
                durations[i] = max(abs(g - here) / speed, 0.02)
        self._held.clear()
        self._stalled.clear()
        self._write_profile_goals(goals, durations)
        self._segment_end = time.monotonic() + max(durations.values(), default=0.0)
        return goals

    def send(self, targets: dict[int, float], duration_s: float | None = None) -> None:
        """Command normalized targets (0 = open, clipped to [0, 1]), to be reached in ``duration_s`` seconds."""
        self.send_ticks({i: self.actuators[i].to_ticks(u) for i, u in targets.items()}, duration_s)

    # ------------------------------------------------------------------ feedback and guards
    def _feedback_block(self) -> tuple[int, int, dict[str, tuple[int, xm430.Register]]]:
        if self._enabled:
            return INDIRECT_START, INDIRECT_LENGTH, INDIRECT_LAYOUT
        return DIRECT_START, DIRECT_LENGTH, DIRECT_LAYOUT

    def read_state(self) -> HandState:
        """Read every servo in one sync read and apply the guards (module doc)."""
        start, length, layout = self._feedback_block()
        try:
            raw = {i: decode_block(b, layout) for i, b in self.bus.sync_read(start, length).items()}
        except CommunicationFault as exc:
            if self._enabled and not self._stopped:
                self._stop_with(lambda tail, e=exc: CommunicationFault(f"{e}; {tail}", e.servo_id, e.error))
            raise
        readings = {
            i: ActuatorReading(i, v["position"], self.actuators[i].to_normalized(v["position"]),
                               xm430.current_units_to_amps(v["current"]), float(v["temperature"]),
                               v["hardware_error"])
            for i, v in raw.items()
        }
        state = HandState(readings, time.monotonic())
        self._last = state
        if self._enabled and not self._stopped:
            self._guard(state, raw)
        return state

    def _stop_with(self, make_fault, off: frozenset[int] = frozenset()) -> None:
        report = self.apply_safe_state(off=off)
        fault = make_fault(report.summary())
        self._stopped = str(fault)
        raise fault

    def _guard(self, state: HandState, raw: dict[int, dict[str, int]]) -> None:
        s = self.settings
        for i, r in sorted(state.actuators.items()):
            who = self.bus.who(i)
            if r.hardware_error:
                bits = r.hardware_error
                names = xm430.decode_hardware_error(bits)
                self._stop_with(lambda tail, i=i, bits=bits, names=names, who=who: HardwareErrorFault(
                    f"{who} reports hardware error 0x{bits:02x}: {', '.join(names)}; {tail}; fix the cause, then "
                    "reboot or power-cycle the servo", i, bits, names), frozenset({i}))
            if r.temperature_c >= s.temperature_limit_c:
                t = r.temperature_c
                self._stop_with(lambda tail, i=i, t=t, who=who: OverheatFault(
                    f"{who} is at {t:.0f} C, at or above the limit of {s.temperature_limit_c:.0f} C; {tail}; "
                    "let it cool before running again", i, t, s.temperature_limit_c), frozenset({i}))
        for i, v in raw.items():
            if v["watchdog"] == -1:  # the servo stopped for lack of traffic: re-arm, re-send the goal
                self.bus.write(i, xm430.BUS_WATCHDOG, 0)
                self.bus.write(i, xm430.BUS_WATCHDOG, self._watchdog_units)
                left = max(self._segment_end - time.monotonic(), 0.0)
                if i in self.goals:
                    self._write_profile_goals({i: self.goals[i]}, {i: left})
                self.events.append(WatchdogEvent(i, v["position"]))
        over = {i: r for i, r in state.actuators.items()
                if abs(r.current_a) > s.overload_threshold_a and i not in self._held}
        if over:
            held = self._clamped({i: r.ticks for i, r in over.items()})
            self._write_profile_goals(held, {i: 0.0 for i in held})
            for i, r in over.items():
                self._held.add(i)
                self.events.append(OverloadEvent(i, r.current_a, s.overload_threshold_a, held[i]))

    def wait_until_reached(self, timeout_s: float) -> bool:
        """Poll until every servo is at its goal, held after an overload, or stalled; False on timeout.

        Before the waypoint's planned time is over a servo short of its goal is on its way; after it, one that
        has not moved for ``stall_time_s`` is settled and reported (``StallEvent``, e.g. a blocked finger).
        """
        s = self.settings
        deadline = time.monotonic() + timeout_s
        anchor: dict[int, tuple[int, float]] = {}
        next_read = time.monotonic()
        while True:
            state = self.read_state()
            settled = True
            for i, r in state.actuators.items():
                goal = self.goals.get(i, r.ticks)
                if i in self._held or abs(r.ticks - goal) <= s.position_tolerance_ticks:
                    continue
                if state.stamp_s < self._segment_end:
                    settled = False
                    continue
                ticks0, t0 = anchor.get(i, (r.ticks, state.stamp_s))
                if abs(r.ticks - ticks0) > s.stall_ticks:
                    ticks0, t0 = r.ticks, state.stamp_s
                anchor[i] = (ticks0, t0)
                if state.stamp_s - t0 < s.stall_time_s:
                    settled = False
                elif i not in self._stalled:
                    self._stalled.add(i)
                    self.events.append(StallEvent(i, r.ticks, goal))
            if settled:
                return True
            now = time.monotonic()
            if now >= deadline:
                return False
            # reads on a fixed schedule (poll_rate_hz); one that ran past its slot starts it again, no burst
            next_read = next_read + self.poll_period_s if next_read + self.poll_period_s > now else now
            time.sleep(max(0.0, min(next_read, deadline) - now))

    @property
    def held(self) -> frozenset[int]:
        """Servos held at their present position by the overload guard since the last command."""
        return frozenset(self._held)
