"""The Model Q's Dynamixel backend: XM430-W350 servos on Protocol 2.0 through dynamixel-sdk, with safety.

``DynamixelBus`` is the wire: ping, single reads/writes, sync write, sync read, each with bounded retries
that end in a ``CommunicationFault`` naming the servo. ``DynamixelHand`` is the ``HandBackend`` for
``hand.modelq.ModelQ``: it configures the servos (operating mode, current limit, position limits, profile
velocity, torque) and guards every command:

- every Goal Position goes through one gateway that clamps it to the actuator's configured tick range
  before it is sent (in current-based position mode the servo's own Min/Max Position Limit registers do
  not apply, so this clamp is the guard that counts);
- a servo drawing more than the overload threshold is held at its present position (as the Yale OpenHand
  software does) and an ``OverloadEvent`` is recorded;
- a temperature at or above the limit, or any Hardware Error Status bit, stops the hand (safe state) and
  raises ``OverheatFault`` / ``HardwareErrorFault`` with the bits decoded;
- on exit (normal or by exception) the configured safe state is applied: "hold" (goal = present position,
  torque on) or "torque_off".

Sync read layout: Present Current (126) through Present Temperature (146) are one contiguous 21-byte block
(current, velocity, position, velocity and position trajectories, input voltage, temperature), read with
one GroupSyncRead; Hardware Error Status (70) is 56 bytes earlier, so it gets its own 1-byte GroupSyncRead.
Two transactions of 4 x 32 and 4 x 12 status bytes beat one spanning 77-byte read (4 x 88 bytes) at
57600 baud, and cost only one extra USB latency at 1 Mbaud.
"""

from __future__ import annotations

import os
import time

from dynamixel_sdk import COMM_SUCCESS, GroupSyncRead, GroupSyncWrite, PacketHandler, PortHandler

from hand.driver import xm430
from hand.faults import (
    CommunicationFault,
    ConnectionFault,
    HandFault,
    HardwareErrorFault,
    OverheatFault,
    OverloadEvent,
)
from hand.modelq.backend import ActuatorReading, HandState
from hand.modelq.description import OPERATING_MODES, ModelQDescription

PROTOCOL_VERSION = 2.0
STATE_START = xm430.PRESENT_CURRENT.address
STATE_LENGTH = xm430.PRESENT_TEMPERATURE.address + xm430.PRESENT_TEMPERATURE.size - STATE_START
STATE_REGISTERS = (xm430.PRESENT_CURRENT, xm430.PRESENT_VELOCITY, xm430.PRESENT_POSITION,
                   xm430.PRESENT_TEMPERATURE)
_ERROR_NUMBER_MASK = 0x7F  # status packet error byte: bit 7 is the hardware-error alert, the rest a number


def _to_signed(value: int, reg: xm430.Register) -> int:
    """Unsigned register value as read from the bus to the register's signed value where it is signed."""
    bits = 8 * reg.size
    if reg.signed and value >= 1 << (bits - 1):
        return value - (1 << bits)
    return value


def _to_bytes(value: int, reg: xm430.Register) -> list[int]:
    """A register value as the little-endian bytes of a sync write (two's complement if negative)."""
    return list((int(value) & ((1 << (8 * reg.size)) - 1)).to_bytes(reg.size, "little"))


class DynamixelBus:
    """One Protocol 2.0 bus through dynamixel-sdk, with bounded retries on every transaction."""

    def __init__(self, port: str, baudrate: int = 57600, ids: tuple[int, ...] = (1, 2, 3, 4),
                 retries: int = 3, retry_wait_s: float = 0.01, names: dict[int, str] | None = None) -> None:
        self.port_name, self.baudrate, self.ids = port, int(baudrate), tuple(ids)
        self.retries, self.retry_wait_s = int(retries), float(retry_wait_s)
        self.names = names or {}
        self.port: PortHandler | None = None
        self.packet = PacketHandler(PROTOCOL_VERSION)
        self._state_group: GroupSyncRead | None = None
        self._error_group: GroupSyncRead | None = None

    def _who(self, servo_id: int | None) -> str:
        if servo_id is None:
            return f"the bus on {self.port_name}"
        name = self.names.get(servo_id)
        return f"servo {servo_id}" + (f" ({name})" if name else "")

    def open(self) -> None:
        """Open the port at the baud rate; ConnectionFault naming the port if it is missing or unusable."""
        if not os.path.exists(self.port_name):
            raise ConnectionFault(f"serial port {self.port_name} does not exist: plug in the U2D2/USB2Dynamixel "
                                  "adapter or pass the right --port")
        self.port = PortHandler(self.port_name)
        try:
            opened = self.port.openPort() and self.port.setBaudRate(self.baudrate)
        except (OSError, ValueError) as exc:  # serial.SerialException is an OSError
            self.port = None
            raise ConnectionFault(f"cannot open serial port {self.port_name}: {exc}; check that it is the Dynamixel "
                                  "adapter, that you may open it (dialout group) and that no other program holds it"
                                  ) from exc
        if not opened:
            raise ConnectionFault(f"cannot open serial port {self.port_name} at {self.baudrate} baud")
        self._state_group = GroupSyncRead(self.port, self.packet, STATE_START, STATE_LENGTH)
        self._error_group = GroupSyncRead(self.port, self.packet, xm430.HARDWARE_ERROR_STATUS.address,
                                          xm430.HARDWARE_ERROR_STATUS.size)
        for i in self.ids:
            self._state_group.addParam(i)
            self._error_group.addParam(i)

    def close(self) -> None:
        """Close the port (idempotent)."""
        if self.port is not None and self.port.is_open:
            self.port.closePort()
        self.port = None

    def _flush(self) -> None:
        """Pause, then drop whatever late bytes are waiting, before a retry."""
        time.sleep(self.retry_wait_s)
        if self.port is not None:
            self.port.clearPort()

    def _transact(self, servo_id: int, what: str, fn):
        """Call an SDK TxRx function with retries; its result without the (result, error) tail."""
        if self.port is None:
            raise ConnectionFault(f"the bus on {self.port_name} is not open", servo_id)
        last = ""
        for _ in range(self.retries + 1):
            out = fn()
            result, error = out[-2], out[-1]
            if result == COMM_SUCCESS:
                if error & _ERROR_NUMBER_MASK:
                    raise HandFault(f"{self._who(servo_id)} refused {what}: "
                                    f"{self.packet.getRxPacketError(error & _ERROR_NUMBER_MASK)}", servo_id)
                return out[:-2]
            last = self.packet.getTxRxResult(result)
            self._flush()
        raise CommunicationFault(f"{self._who(servo_id)}: {what} failed after {self.retries + 1} tries: {last}; "
                                 "check its cable, power and id", servo_id, last)

    def ping(self, servo_id: int) -> int:
        """Ping one servo; its model number."""
        (model,) = self._transact(servo_id, "ping", lambda: self.packet.ping(self.port, servo_id))
        return int(model)

    def read(self, servo_id: int, reg: xm430.Register) -> int:
        """Read one register of one servo (signed where the register is)."""
        fn = {1: self.packet.read1ByteTxRx, 2: self.packet.read2ByteTxRx, 4: self.packet.read4ByteTxRx}[reg.size]
        (value,) = self._transact(servo_id, f"read of address {reg.address}",
                                  lambda: fn(self.port, servo_id, reg.address))
        return _to_signed(int(value), reg)

    def write(self, servo_id: int, reg: xm430.Register, value: int) -> None:
        """Write one register of one servo and check its status packet."""
        fn = {1: self.packet.write1ByteTxRx, 2: self.packet.write2ByteTxRx,
              4: self.packet.write4ByteTxRx}[reg.size]
        unsigned = int(value) & ((1 << (8 * reg.size)) - 1)
        self._transact(servo_id, f"write of {value} to address {reg.address}",
                       lambda: (*fn(self.port, servo_id, reg.address, unsigned),))

    def sync_write(self, reg: xm430.Register, values: dict[int, int]) -> None:
        """Write one register of several servos in one SYNC_WRITE packet (no status packets come back)."""
        if self.port is None:
            raise ConnectionFault(f"the bus on {self.port_name} is not open")
        group = GroupSyncWrite(self.port, self.packet, reg.address, reg.size)
        for i, v in values.items():
            group.addParam(i, _to_bytes(v, reg))
        last = ""
        for _ in range(self.retries + 1):
            result = group.txPacket()
            if result == COMM_SUCCESS:
                return
            last = self.packet.getTxRxResult(result)
            self._flush()
        raise CommunicationFault(f"{self._who(None)}: sync write to address {reg.address} failed: {last}", None, last)

    def _sync_read(self, group: GroupSyncRead, length: int, what: str) -> None:
        """Run one GroupSyncRead with retries; CommunicationFault names the servo whose reply failed."""
        last, culprit = "", None
        for _ in range(self.retries + 1):
            result = group.txRxPacket()
            if result == COMM_SUCCESS:
                return
            last = self.packet.getTxRxResult(result)
            # GroupSyncRead reads replies in id order and stops at the first failure, whose data it empties
            culprit = next((i for i in self.ids if len(group.data_dict.get(i, ())) != length), None)
            self._flush()
        raise CommunicationFault(f"{self._who(culprit)}: no valid reply to the sync read of {what} after "
                                 f"{self.retries + 1} tries: {last}; check its cable and power", culprit, last)

    def read_state(self) -> dict[int, dict[str, int]]:
        """Sync-read position, current, velocity, temperature and hardware error status of every servo."""
        if self.port is None or self._state_group is None or self._error_group is None:
            raise ConnectionFault(f"the bus on {self.port_name} is not open")
        self._sync_read(self._state_group, STATE_LENGTH, "present current..temperature")
        self._sync_read(self._error_group, xm430.HARDWARE_ERROR_STATUS.size, "hardware error status")
        out = {}
        for i in self.ids:
            values = {name: _to_signed(self._state_group.getData(i, reg.address, reg.size), reg)
                      for name, reg in zip(("current", "velocity", "position", "temperature"), STATE_REGISTERS,
                                           strict=True)}
            values["hardware_error"] = self._error_group.getData(i, xm430.HARDWARE_ERROR_STATUS.address, 1)
            out[i] = values
        return out


class DynamixelHand:
    """The Model Q on a Dynamixel bus: a HandBackend with configuration and safety guards (module doc)."""

    def __init__(self, description: ModelQDescription, port: str, baudrate: int | None = None,
                 safe_state: str | None = None, poll_period_s: float = 0.005) -> None:
        self.description = description
        self.settings = description.servo
        self.actuators = description.actuators
        self.safe_state = safe_state or self.settings.safe_state
        self.poll_period_s = poll_period_s
        self.bus = DynamixelBus(port, baudrate or self.settings.baudrate, tuple(sorted(self.actuators)),
                                self.settings.retries, self.settings.retry_wait_s,
                                {i: a.name for i, a in self.actuators.items()})
        self.events: list[OverloadEvent] = []
        self.goals: dict[int, int] = {}
        self._held: set[int] = set()
        self._last: HandState | None = None
        self._stopped: str | None = None
        self._connected = False

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> DynamixelHand:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def connect(self) -> None:
        """Open the port, ping and check every servo, configure it and enable torque."""
        self.bus.open()
        self._connected = True
        try:
            for i in self.bus.ids:
                try:
                    model = self.bus.ping(i)
                except CommunicationFault as exc:
                    raise ConnectionFault(f"no answer from servo {i} ({self.actuators[i].name}) on "
                                          f"{self.bus.port_name} at {self.bus.baudrate} baud ({exc.error}): check "
                                          "power, wiring, servo id and baud rate", i) from exc
                if model != xm430.MODEL_NUMBER_XM430_W350:
                    raise ConnectionFault(f"servo {i} on {self.bus.port_name} has model number {model}, expected "
                                          f"{xm430.MODEL_NUMBER_XM430_W350} (XM430-W350)", i)
            self.configure()
        except BaseException:
            self.bus.close()
            self._connected = False
            raise

    def configure(self) -> None:
        """Torque off, write operating mode, current limit, position limits, profile velocity; torque on."""
        s = self.settings
        limit_units = xm430.amps_to_current_units(s.current_limit_a)
        mode = OPERATING_MODES[s.operating_mode]
        for i in self.bus.ids:  # a latched error would refuse Torque Enable; say why instead
            bits = self.bus.read(i, xm430.HARDWARE_ERROR_STATUS)
            if bits:
                names = xm430.decode_hardware_error(bits)
                raise HardwareErrorFault(f"servo {i} ({self.actuators[i].name}) reports hardware error 0x{bits:02x}: "
                                         f"{', '.join(names)}; fix the cause, then reboot or power-cycle it",
                                         i, bits, names)
        for i, a in sorted(self.actuators.items()):
            self.bus.write(i, xm430.TORQUE_ENABLE, 0)
            self.bus.write(i, xm430.OPERATING_MODE, mode)
            self.bus.write(i, xm430.CURRENT_LIMIT, limit_units)
            self.bus.write(i, xm430.MAX_POSITION_LIMIT, a.encoder_max)
            self.bus.write(i, xm430.MIN_POSITION_LIMIT, a.encoder_min)
            if mode == xm430.OPERATING_MODE_CURRENT_BASED_POSITION:
                self.bus.write(i, xm430.GOAL_CURRENT, limit_units)
            self.bus.write(i, xm430.PROFILE_VELOCITY, xm430.rad_s_to_velocity_units(a.max_speed_rad_s))
            self.bus.write(i, xm430.TORQUE_ENABLE, 1)
        state = self.read_state()
        self._write_goals({i: r.ticks for i, r in state.actuators.items()})  # hold, inside the range

    def close(self) -> None:
        """Apply the safe state (best effort) and close the port; safe to call twice."""
        if not self._connected:
            return
        try:
            self.apply_safe_state()
        finally:
            self.bus.close()
            self._connected = False

    def apply_safe_state(self) -> list[str]:
        """Hold every servo at its present position, or turn torque off; returns what could not be done."""
        problems: list[str] = []
        if self.safe_state == "torque_off":
            for i in self.bus.ids:
                try:
                    self.bus.write(i, xm430.TORQUE_ENABLE, 0)
                except HandFault as exc:
                    problems.append(str(exc))
            return problems
        try:
            raw = self.bus.read_state()
            present = {i: v["position"] for i, v in raw.items()}
        except HandFault as exc:
            problems.append(str(exc))
            present = {i: r.ticks for i, r in self._last.actuators.items()} if self._last else dict(self.goals)
        try:
            self._write_goals(present)
        except HandFault as exc:
            problems.append(str(exc))
        return problems

    # ------------------------------------------------------------------ commands
    def _write_goals(self, ticks: dict[int, float]) -> dict[int, int]:
        """The one gateway to Goal Position: clamp to each actuator's range, then sync-write all of them."""
        goals = dict(self.goals)
        for i, t in ticks.items():
            goals[i] = self.actuators[i].clamp_ticks(t)
        self.bus.sync_write(xm430.GOAL_POSITION, goals)
        self.goals = goals
        return goals

    def send_ticks(self, ticks: dict[int, float]) -> dict[int, int]:
        """Command raw encoder ticks (clamped to the range before sending); the ticks actually sent."""
        if self._stopped:
            raise HandFault(f"the hand was stopped ({self._stopped}); reconnect after fixing the cause")
        self._held.clear()
        return self._write_goals(ticks)

    def send(self, targets: dict[int, float]) -> None:
        """Command normalized targets (0 = open, clipped to [0, 1]) for some or all actuators."""
        self.send_ticks({i: self.actuators[i].to_ticks(u) for i, u in targets.items()})

    # ------------------------------------------------------------------ feedback and guards
    def read_state(self) -> HandState:
        """Sync-read every servo and apply the guards (hold on overload; stop and raise on heat/error)."""
        raw = self.bus.read_state()
        readings = {
            i: ActuatorReading(i, v["position"], self.actuators[i].to_normalized(v["position"]),
                               xm430.current_units_to_amps(v["current"]), float(v["temperature"]),
                               v["hardware_error"])
            for i, v in raw.items()
        }
        state = HandState(readings, time.monotonic())
        self._last = state
        self._guard(state)
        return state

    def _stop_with(self, fault: HandFault) -> None:
        self._stopped = str(fault)
        self.apply_safe_state()
        raise fault

    def _guard(self, state: HandState) -> None:
        s = self.settings
        for i, r in sorted(state.actuators.items()):
            name = self.actuators[i].name
            if r.hardware_error:
                names = xm430.decode_hardware_error(r.hardware_error)
                self._stop_with(HardwareErrorFault(
                    f"servo {i} ({name}) reports hardware error 0x{r.hardware_error:02x}: {', '.join(names)}; "
                    f"the hand was stopped ({self.safe_state}); fix the cause, then reboot or power-cycle the servo",
                    i, r.hardware_error, names))
            if r.temperature_c >= s.temperature_limit_c:
                self._stop_with(OverheatFault(
                    f"servo {i} ({name}) is at {r.temperature_c:.0f} C, at or above the limit of "
                    f"{s.temperature_limit_c:.0f} C; the hand was stopped ({self.safe_state}); let it cool",
                    i, r.temperature_c, s.temperature_limit_c))
        over = {i: r for i, r in state.actuators.items()
                if abs(r.current_a) > s.overload_threshold_a and i not in self._held}
        if over:
            sent = self._write_goals({i: r.ticks for i, r in over.items()})
            for i, r in over.items():
                self._held.add(i)
                self.events.append(OverloadEvent(i, r.current_a, s.overload_threshold_a, sent[i]))

    def wait_until_reached(self, timeout_s: float) -> bool:
        """Poll until every servo is at its goal, held after an overload, or stalled; False on timeout."""
        s = self.settings
        deadline = time.monotonic() + timeout_s
        anchor: dict[int, tuple[int, float]] = {}
        while True:
            state = self.read_state()
            settled = True
            for i, r in state.actuators.items():
                if i in self._held or abs(r.ticks - self.goals.get(i, r.ticks)) <= s.position_tolerance_ticks:
                    continue
                ticks0, t0 = anchor.get(i, (r.ticks, state.stamp_s))
                if abs(r.ticks - ticks0) > s.stall_ticks:
                    ticks0, t0 = r.ticks, state.stamp_s
                anchor[i] = (ticks0, t0)
                if state.stamp_s - t0 < s.stall_time_s:
                    settled = False
            if settled:
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(self.poll_period_s)

    @property
    def held(self) -> frozenset[int]:
        """Servos held at their present position by the overload guard since the last command."""
        return frozenset(self._held)
