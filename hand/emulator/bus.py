"""A bus of emulated XM430-W350 servos speaking Dynamixel Protocol 2.0 on a pseudo-terminal.

``BusEmulator.start()`` opens a pty and returns the slave path; give it to dynamixel-sdk's
``PortHandler`` exactly like ``/dev/ttyUSB0``. A daemon thread answers PING, READ, WRITE, REG_WRITE,
ACTION, FACTORY_RESET, REBOOT, SYNC_READ, SYNC_WRITE, BULK_READ and BULK_WRITE with the servo's
status packets, and moves each servo toward its goal at its Profile Velocity in emulated time
(real time x ``time_scale``). Faults are injected through the methods of :class:`BusEmulator`.

Behaviour that follows the ROBOTIS e-Manual: writes to read-only or undefined addresses, and to the
EEPROM area while Torque Enable is 1, are refused with the Access error (0x07); a write that covers a
register only in part gets the Data Length error (0x05); out-of-range values the Data Range error
(0x04); Goal Current/Velocity/PWM above their limits, and in Position mode (3) a Goal Position outside
Min/Max Position Limit, the Data Limit error (0x06; the goal is not stored). A hardware error whose bit is
enabled in Shutdown (63) latches, turns torque off and sets the alert bit (0x80) in every status packet
until REBOOT; while latched, Torque Enable = 1 is refused with Result Fail (0x01). Changing Operating Mode
resets Profile Velocity/Acceleration to 0 and Goal PWM/Current to their limits; REBOOT and power-on start
Goal Current at Current Limit. Indirect Address/Data (168-251, 578-661) and CLEAR (0x10, multi-turn reset)
are implemented. The Bus Watchdog (98): with torque on and 1..127 (x 20 ms) set, an interval without any
instruction packet longer than that stops the servo, sets the register to -1 and makes the goal values
read-only (Data Range error) until 0 is written. Each servo listens at its Baud Rate (8): a host whose port
runs at another rate is not heard (read from the pty's termios). Wire timing: a reply is written only after
the request's bytes, each servo's Return Delay Time (9, 2 us units) and its own bytes have taken their time
at that rate (10 bits a byte), plus ``ServoModel.usb_latency_s`` per batch; ``wire_timing=False`` drops it.
Modelling choices (not from the e-Manual): turning torque on sets Goal Position to the present position, so
the servo holds where it is until a goal arrives; every new goal starts its profile from rest; the Bus
Watchdog's clock is the real one (``clock``, default ``time.monotonic``), not the emulated time, since it
watches the host.

Test helpers: ``servos`` (id -> :class:`hand.emulator.servo.EmulatedServo`, removed servos stay in it
flagged ``removed``), ``goal_log(id)``, ``packet_log`` and ``settle()`` (wait until every byte already
sent has been handled, for broadcast writes that get no reply). Hardware-error bits are OR-ed in;
only REBOOT (or FACTORY_RESET) clears them.

CLI: ``python -m hand.emulator --ids 1 2 3 4 [--seed N] [--time-scale S] [--baudrate B]`` prints the device
path on one line and serves until Ctrl-C or SIGTERM.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import math
import os
import select
import signal
import struct
import sys
import termios
import threading
import time
import tty
from collections import deque
from typing import NamedTuple

import numpy as np

from hand.driver import protocol2 as p2
from hand.driver import xm430 as xm
from hand.emulator import servo as es


class LoggedPacket(NamedTuple):
    """An instruction packet as received: id, instruction and unstuffed parameters."""

    id: int
    instruction: int
    params: bytes


class PacketLog(list):
    """A list of :class:`LoggedPacket`; calling it returns itself, so ``packet_log`` and ``packet_log()``
    both work."""

    def __call__(self) -> PacketLog:
        return self


class BusEmulator:
    """Emulated XM430-W350 servos on a pseudo-terminal (see the module docstring)."""

    def __init__(self, ids: tuple[int, ...] | list[int] = (1, 2, 3, 4), baudrate: int = 57600,
                 seed: int = 0, time_scale: float = 1.0, model: es.ServoModel | None = None,
                 clock=time.monotonic) -> None:
        if len(set(ids)) != len(ids) or not all(0 <= i <= p2.MAX_ID for i in ids):
            raise ValueError(f"servo ids must be distinct and in 0..{p2.MAX_ID}, got {list(ids)}")
        if not (math.isfinite(time_scale) and time_scale > 0):
            raise ValueError(f"time scale must be a positive finite number, got {time_scale}")
        self.baudrate = int(baudrate)
        """The servos' Baud Rate (8) at power-on, bits per second."""
        self._baud_value = xm.baud_register_value(self.baudrate)
        self.time_scale = float(time_scale)
        self.clock = clock
        """The Bus Watchdog's clock (seconds); a test may pass a fake one."""
        self.model = model or es.ServoModel()
        self._rng = np.random.default_rng(seed)
        self._lock = threading.RLock()
        self.servos: dict[int, es.EmulatedServo] = {i: self._new_servo(i) for i in ids}
        self._packet_log: deque[LoggedPacket] = deque(maxlen=200_000)
        self.corrupt_packets = 0
        """Instruction packets received with a bad CRC."""
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._fds: list[int] = []
        self.path: str | None = None
        self._loops = 0
        self._line_free = 0.0
        self._reply_wire_s = 0.0
        self.last_reply_wire_s = 0.0
        """Wire time (s) of the last reply sent: its Return Delay Time plus its bytes at the host's baud rate."""
        self._host_baud: int | None = None
        self.emulated_time = 0.0
        """Emulated seconds since start()."""

    def _new_servo(self, servo_id: int) -> es.EmulatedServo:
        pos = self.model.initial_position
        s = es.EmulatedServo(servo_id, es.default_table(servo_id, self._baud_value), pos, pos, self.model.ambient_c)
        s.set(xm.GOAL_POSITION, round(pos))
        s.last_instruction_s = self.clock()
        es.refresh_registers(s, self.model)
        return s

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> str:
        """Open the pty, start serving it on a daemon thread; returns the slave device path."""
        with self._lock:
            if self._thread is not None:
                return self.path or ""
            master, slave = os.openpty()
            tty.setraw(slave)
            os.set_blocking(master, False)  # a client that stops reading loses bytes, as on a real bus
            self._master, self._slave = master, slave
            self._wake_r, self._wake_w = os.pipe()
            self._fds = [master, slave, self._wake_r, self._wake_w]
            self.path = os.ttyname(slave)
            self._stop.clear()
            self._thread = threading.Thread(target=self._serve, name="dxl-bus-emulator", daemon=True)
            self._thread.start()
            return self.path

    def stop(self) -> None:
        """Stop the serving thread and close the pty; safe to call twice."""
        thread = self._thread
        if thread is None:
            return
        self._stop.set()
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"x")
        thread.join(timeout=5.0)
        with self._lock:
            for fd in self._fds:
                with contextlib.suppress(OSError):
                    os.close(fd)
            self._fds = []
            self._thread = None

    def __enter__(self) -> BusEmulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ fault injection
    def _servo(self, servo_id: int) -> es.EmulatedServo:
        if servo_id not in self.servos:
            raise KeyError(f"no emulated servo with id {servo_id} (have {sorted(self.servos)})")
        return self.servos[servo_id]

    def drop_replies(self, servo_id: int, count: int) -> None:
        """The next ``count`` status packets of ``servo_id`` are not sent."""
        with self._lock:
            self._servo(servo_id).drop += int(count)

    def corrupt_crc(self, servo_id: int, count: int = 1) -> None:
        """The next ``count`` status packets of ``servo_id`` carry a wrong CRC."""
        with self._lock:
            self._servo(servo_id).corrupt += int(count)

    def set_hardware_error(self, servo_id: int, bits: int) -> None:
        """Latch Hardware Error Status bits (70); alert bit in replies, torque off per Shutdown (63)."""
        with self._lock:
            es.raise_hardware_error(self._servo(servo_id), bits)

    def set_temperature(self, servo_id: int, celsius: float) -> None:
        """Set the present temperature; at/above Temperature Limit (31) the overheating error latches."""
        with self._lock:
            s = self._servo(servo_id)
            s.temperature = float(celsius)
            if es.reported_temperature(s) >= s.get(xm.TEMPERATURE_LIMIT):
                es.raise_hardware_error(s, es.OVERHEATING_BIT)
            es.refresh_registers(s, self.model)

    def remove_servo(self, servo_id: int) -> None:
        """The servo leaves the bus: it never replies or obeys again."""
        with self._lock:
            self._servo(servo_id).removed = True

    def block(self, servo_id: int, position_ticks: float | None) -> None:
        """An obstacle at ``position_ticks``: the servo cannot move past it from where it is; None removes."""
        with self._lock:
            s = self._servo(servo_id)
            if position_ticks is None:
                s.block_at, s.block_side = None, 0
                return
            b = float(position_ticks)
            side = b - s.position if b != s.position else s.get(xm.GOAL_POSITION) - s.position
            s.block_at, s.block_side = b, (1 if side >= 0 else -1)

    def positions(self) -> dict[int, float]:
        """Every present servo's true position (ticks, emulated physics), read under the bus lock: what a world
        coupled to the emulator follows (hand.worlds.emulated)."""
        with self._lock:
            return {i: float(s.position) for i, s in self.servos.items() if not s.removed}

    def place(self, servo_id: int, position_ticks: float) -> None:
        """Put a servo at ``position_ticks`` at rest, its Goal Position there too (before a host connects: where
        the hand was left holding the object)."""
        with self._lock:
            s = self._servo(servo_id)
            s.position = s.trajectory = float(position_ticks)
            s.profile, s.velocity = None, 0.0
            s.set(xm.GOAL_POSITION, round(position_ticks))
            es.refresh_registers(s, self.model)

    def goal_log(self, servo_id: int) -> list[int]:
        """Every Goal Position (116) value that arrived on the bus for ``servo_id``, in order, unclamped."""
        with self._lock:
            return list(self._servo(servo_id).goal_log)

    @property
    def packet_log(self) -> PacketLog:
        """Every valid instruction packet received (the latest 200 000), oldest first (a copy)."""
        with self._lock:
            return PacketLog(self._packet_log)

    def settle(self, timeout_s: float = 1.0) -> bool:
        """Wait until every byte already written to the bus has been handled; False on timeout.

        Broadcast writes (SYNC_WRITE, BULK_WRITE) get no reply, so a test that checks ``goal_log``
        right after one calls this first.
        """
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and self._thread is not None:
            start = self._loops
            waiting = struct.unpack("i", fcntl.ioctl(self._master, termios.FIONREAD, b"\0\0\0\0"))[0]
            while self._loops < start + 2 and time.monotonic() < deadline:
                time.sleep(0.001)
            if not waiting:
                return self._loops >= start + 2
        return False

    # ------------------------------------------------------------------ serving
    def _serve(self) -> None:
        parser = p2.StreamParser()
        last = last_rx = time.monotonic()
        while not self._stop.is_set():
            self._loops += 1
            try:
                ready, _, _ = select.select([self._master, self._wake_r], [], [], self.model.timer_period_s)
            except (OSError, ValueError):
                return
            if self._stop.is_set():
                return
            packets: list[p2.Packet] = []
            now = time.monotonic()
            received = 0
            if self._master in ready:
                try:
                    data = os.read(self._master, 4096)
                except OSError:
                    time.sleep(self.model.timer_period_s)
                    continue
                packets = parser.feed(data)
                received = len(data)
                last_rx = now
            elif parser.pending and now - last_rx > self.model.stale_packet_s:
                packets = parser.expire()
            with self._lock:
                self._advance((now - last) * self.time_scale)
                last = now
                clock_now = self.clock()
                for s in self.servos.values():
                    if not s.removed:
                        es.check_watchdog(s, clock_now)
                self._host_baud = self._read_host_baud() if packets else self._host_baud
                self._reply_wire_s = 0.0
                out = b"".join(self._handle(pkt) for pkt in packets)
                reply_s = self._reply_wire_s
                if out:
                    self.last_reply_wire_s = reply_s
            if self.model.wire_timing and received:
                bit_s = 10.0 / (self._host_baud or self.baudrate)
                start = max(now, self._line_free)
                self._line_free = start + received * bit_s + reply_s
                if out:
                    done = self._line_free + self.model.usb_latency_s
                    while not self._stop.is_set() and time.monotonic() < done:
                        time.sleep(max(0.0, min(done - time.monotonic(), 0.05)))
            if out:
                self._write(out)

    def _read_host_baud(self) -> int | None:
        """The bit rate the host set on the pty (its termios output speed), or None if not a known rate."""
        try:
            speed = termios.tcgetattr(self._slave)[5]
        except (OSError, termios.error):
            return None
        return _TERMIOS_RATES.get(speed)

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view and not self._stop.is_set():
            try:
                n = os.write(self._master, view)
            except OSError:  # BlockingIOError: the client's buffer is full, the rest is lost
                return
            view = view[n:]

    def advance(self, dt: float) -> None:
        """Step every servo's physics by ``dt`` emulated seconds at once (a test's clock; the serving thread also
        advances time by real time x ``time_scale``)."""
        with self._lock:
            self._advance(dt)

    def _advance(self, dt: float) -> None:
        if dt <= 0:
            return
        self.emulated_time += dt
        tick = int(self.emulated_time * 1000) % 32768
        for s in self.servos.values():
            es.step_servo(s, dt, self.model, self._rng)
            s.set(xm.REALTIME_TICK, tick)

    # ------------------------------------------------------------------ instructions
    def _hears(self, s: es.EmulatedServo) -> bool:
        """Whether a servo is on the bus and listening at the host's bit rate (unknown rate: assumed equal)."""
        rate = xm.BAUD_RATES.get(s.get(xm.BAUD_RATE))
        return not s.removed and (self._host_baud is None or rate == self._host_baud)

    def _present(self, servo_id: int) -> list[es.EmulatedServo]:
        """Servos an instruction to ``servo_id`` reaches (all present ones for broadcast), by id."""
        if servo_id == p2.BROADCAST_ID:
            return [s for _, s in sorted(self.servos.items()) if self._hears(s)]
        s = self.servos.get(servo_id)
        return [s] if s is not None and self._hears(s) else []

    def _reply(self, s: es.EmulatedServo, error: int = 0, data: bytes = b"", level: int = 2) -> bytes:
        """Status packet of ``s`` unless Status Return Level is below ``level`` or a fault eats it."""
        if level > 0 and s.get(xm.STATUS_RETURN_LEVEL) < level:
            return b""
        if s.drop > 0:
            s.drop -= 1
            return b""
        alert = p2.ERR_ALERT if s.hardware_error else 0
        pkt = p2.build_status(s.id, error | alert, data)
        rate = self._host_baud or xm.BAUD_RATES.get(s.get(xm.BAUD_RATE), self.baudrate)
        self._reply_wire_s += s.get(xm.RETURN_DELAY_TIME) * xm.RETURN_DELAY_UNIT_S + len(pkt) * 10.0 / rate
        if s.corrupt > 0:
            s.corrupt -= 1
            pkt = pkt[:-2] + bytes([pkt[-2] ^ 0xFF, pkt[-1] ^ 0x5A])
        return pkt

    def _handle(self, pkt: p2.Packet) -> bytes:
        if not pkt.crc_ok:
            self.corrupt_packets += 1
            if pkt.id != p2.BROADCAST_ID:
                return b"".join(self._reply(s, p2.ERR_CRC) for s in self._present(pkt.id))
            return b""
        if pkt.instruction == p2.STATUS:
            return b""
        self._packet_log.append(LoggedPacket(pkt.id, pkt.instruction, pkt.params))
        now = self.clock()
        for s in self.servos.values():
            if self._hears(s):
                es.heard_instruction(s, now)
        handler = _HANDLERS.get(pkt.instruction)
        if handler is None:
            if pkt.id == p2.BROADCAST_ID:
                return b""
            return b"".join(self._reply(s, p2.ERR_INSTRUCTION) for s in self._present(pkt.id))
        return handler(self, pkt)

    def _on_ping(self, pkt: p2.Packet) -> bytes:
        out = []
        for s in self._present(pkt.id):
            info = p2.u16(s.get(xm.MODEL_NUMBER)) + bytes([s.get(xm.FIRMWARE_VERSION)])
            out.append(self._reply(s, 0, info, level=0))
        return b"".join(out)

    def _on_read(self, pkt: p2.Packet) -> bytes:
        if pkt.id == p2.BROADCAST_ID:
            return b""
        out = []
        for s in self._present(pkt.id):
            if len(pkt.params) != 4:
                out.append(self._reply(s, p2.ERR_DATA_LENGTH, level=1))
                continue
            addr, length = p2.from_le(pkt.params[:2]), p2.from_le(pkt.params[2:])
            out.append(self._read_reply(s, addr, length))
        return b"".join(out)

    def _read_reply(self, s: es.EmulatedServo, addr: int, length: int) -> bytes:
        data = es.read_bytes(s, addr, length)
        if data is None:
            return self._reply(s, p2.ERR_ACCESS, level=1)
        return self._reply(s, 0, data, level=1)

    def _on_write(self, pkt: p2.Packet) -> bytes:
        if len(pkt.params) < 3:
            return b"".join(self._reply(s, p2.ERR_DATA_LENGTH) for s in self._present(pkt.id)
                            if pkt.id != p2.BROADCAST_ID)
        addr, data = p2.from_le(pkt.params[:2]), pkt.params[2:]
        out = []
        for s in self._present(pkt.id):
            err = self._write_table(s, addr, data)
            if pkt.id != p2.BROADCAST_ID:
                out.append(self._reply(s, err))
        return b"".join(out)

    def _on_reg_write(self, pkt: p2.Packet) -> bytes:
        if len(pkt.params) < 3:
            return b""
        addr, data = p2.from_le(pkt.params[:2]), pkt.params[2:]
        out = []
        for s in self._present(pkt.id):
            self._log_goal(s, addr, data)
            err = es.check_write(s, addr, data, self.model)
            if not err:
                s.registered = (addr, bytes(data))
                s.set(xm.REGISTERED_INSTRUCTION, 1)
            if pkt.id != p2.BROADCAST_ID:
                out.append(self._reply(s, err))
        return b"".join(out)

    def _on_action(self, pkt: p2.Packet) -> bytes:
        out = []
        for s in self._present(pkt.id):
            err = 0
            if s.registered is None:
                err = p2.ERR_INSTRUCTION
            else:
                addr, data = s.registered
                s.registered = None
                s.set(xm.REGISTERED_INSTRUCTION, 0)
                err = self._write_table(s, addr, data, log=False)
            if pkt.id != p2.BROADCAST_ID:
                out.append(self._reply(s, err))
        return b"".join(out)

    def _on_factory_reset(self, pkt: p2.Packet) -> bytes:
        option = pkt.params[0] if pkt.params else 0xFF
        out = []
        for s in self._present(pkt.id):
            if pkt.id != p2.BROADCAST_ID:
                out.append(self._reply(s))
            es.factory_reset(s, option, self.model)
            self._rekey(s)
            es.refresh_registers(s, self.model)
        return b"".join(out)

    def _on_reboot(self, pkt: p2.Packet) -> bytes:
        out = []
        for s in self._present(pkt.id):
            if pkt.id != p2.BROADCAST_ID:
                out.append(self._reply(s))
            es.reboot(s, self.model)
        return b"".join(out)

    def _on_clear(self, pkt: p2.Packet) -> bytes:
        out = []
        for s in self._present(pkt.id):
            err = es.clear(s, pkt.params)
            es.refresh_registers(s, self.model)
            if pkt.id != p2.BROADCAST_ID:
                out.append(self._reply(s, err))
        return b"".join(out)

    def _on_sync_read(self, pkt: p2.Packet) -> bytes:
        if len(pkt.params) < 5:
            return b""
        addr, length = p2.from_le(pkt.params[:2]), p2.from_le(pkt.params[2:4])
        out = []
        for servo_id in pkt.params[4:]:
            for s in self._present(servo_id):
                out.append(self._read_reply(s, addr, length))
        return b"".join(out)

    def _on_sync_write(self, pkt: p2.Packet) -> bytes:
        if len(pkt.params) < 4:
            return b""
        addr, length = p2.from_le(pkt.params[:2]), p2.from_le(pkt.params[2:4])
        body = pkt.params[4:]
        for i in range(0, len(body) - length, length + 1):
            for s in self._present(body[i]):
                self._write_table(s, addr, body[i + 1:i + 1 + length])
        return b""

    def _on_bulk_read(self, pkt: p2.Packet) -> bytes:
        out = []
        for i in range(0, len(pkt.params) - 4, 5):
            entry = pkt.params[i:i + 5]
            for s in self._present(entry[0]):
                out.append(self._read_reply(s, p2.from_le(entry[1:3]), p2.from_le(entry[3:5])))
        return b"".join(out)

    def _on_bulk_write(self, pkt: p2.Packet) -> bytes:
        body, i = pkt.params, 0
        while i + 5 <= len(body):
            servo_id, addr, length = body[i], p2.from_le(body[i + 1:i + 3]), p2.from_le(body[i + 3:i + 5])
            for s in self._present(servo_id):
                self._write_table(s, addr, body[i + 5:i + 5 + length])
            i += 5 + length
        return b""

    # ------------------------------------------------------------------ control table writes
    def _log_goal(self, s: es.EmulatedServo, addr: int, data: bytes) -> None:
        g = xm.GOAL_POSITION.address - addr
        if g >= 0 and g + 4 <= len(data):
            s.goal_log.append(p2.from_le(data[g:g + 4], signed=True))

    def _write_table(self, s: es.EmulatedServo, addr: int, data: bytes, log: bool = True) -> int:
        """Apply a write to one servo's control table with the servo's checks; returns the error number."""
        if log:
            self._log_goal(s, addr, data)
        err = es.apply_write(s, addr, data, self.model)
        if err:
            return err
        if addr <= xm.ID.address < addr + len(data):
            self._rekey(s)
        return 0

    def _rekey(self, s: es.EmulatedServo) -> None:
        new_id = s.get(xm.ID)
        if new_id != s.id:
            self.servos.pop(s.id, None)
            s.id = new_id
            self.servos[new_id] = s


_TERMIOS_RATES: dict[int, int] = {getattr(termios, f"B{rate}"): rate for rate in xm.BAUD_RATES.values()
                                   if hasattr(termios, f"B{rate}")}

_HANDLERS = {
    p2.PING: BusEmulator._on_ping, p2.READ: BusEmulator._on_read, p2.WRITE: BusEmulator._on_write,
    p2.REG_WRITE: BusEmulator._on_reg_write, p2.ACTION: BusEmulator._on_action,
    p2.FACTORY_RESET: BusEmulator._on_factory_reset, p2.REBOOT: BusEmulator._on_reboot,
    p2.CLEAR: BusEmulator._on_clear,
    p2.SYNC_READ: BusEmulator._on_sync_read, p2.SYNC_WRITE: BusEmulator._on_sync_write,
    p2.BULK_READ: BusEmulator._on_bulk_read, p2.BULK_WRITE: BusEmulator._on_bulk_write,
}


def main(argv: list[str] | None = None) -> int:
    """CLI: serve emulated servos on a pty until SIGINT/SIGTERM; prints the device path first."""
    parser = argparse.ArgumentParser(prog="python -m hand.emulator", description=__doc__.splitlines()[0])
    parser.add_argument("--ids", type=int, nargs="+", default=[1, 2, 3, 4], help="servo ids on the bus")
    parser.add_argument("--seed", type=int, default=0, help="seed of the current-noise generator")
    parser.add_argument("--time-scale", type=float, default=1.0, help="emulated seconds per real second")
    parser.add_argument("--baudrate", type=int, default=57600,
                        help="the servos' Baud Rate (8) at power-on, bits per second (57600 as from the factory)")
    args = parser.parse_args(argv)
    try:
        emulator = BusEmulator(tuple(args.ids), args.baudrate, args.seed, args.time_scale)
    except ValueError as exc:
        print(f"error: hand.emulator: {exc}", file=sys.stderr)
        return 2
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    with emulator:
        print(emulator.path, flush=True)
        while not done.wait(0.2):
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
