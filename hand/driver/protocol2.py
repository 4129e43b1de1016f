"""Dynamixel Protocol 2.0 packet codec: CRC-16, byte stuffing, instruction/status packets, a stream parser.

Pure functions on ``bytes``; no I/O. Wire format (ROBOTIS e-Manual, "Protocol 2.0")::

    FF FF FD 00 | ID | LEN_L LEN_H | INST | PARAM... | CRC_L CRC_H

``LEN`` counts the bytes after itself: instruction, (stuffed) parameters and the two CRC bytes.
A status packet is an instruction packet whose instruction is ``STATUS`` (0x55) and whose first
parameter is the error byte. Inside instruction + parameters, every occurrence of ``FF FF FD`` is
sent as ``FF FF FD FD`` (byte stuffing) so the header cannot appear inside a packet; the CRC is
computed over the stuffed packet, header included.
"""

from __future__ import annotations

from dataclasses import dataclass

HEADER = b"\xff\xff\xfd\x00"
"""The four bytes that open every Protocol 2.0 packet (three header bytes and the reserved 0x00)."""
BROADCAST_ID = 0xFE
MAX_ID = 0xFC
MAX_PACKET_BYTES = 1024
"""Largest packet (header to CRC) the parser accepts; dynamixel-sdk uses the same bound."""

# Instructions
PING = 0x01
READ = 0x02
WRITE = 0x03
REG_WRITE = 0x04
ACTION = 0x05
FACTORY_RESET = 0x06
REBOOT = 0x08
CLEAR = 0x10
STATUS = 0x55
SYNC_READ = 0x82
SYNC_WRITE = 0x83
FAST_SYNC_READ = 0x8A
BULK_READ = 0x92
BULK_WRITE = 0x93
FAST_BULK_READ = 0x9A

INSTRUCTION_NAMES: dict[int, str] = {
    PING: "PING", READ: "READ", WRITE: "WRITE", REG_WRITE: "REG_WRITE", ACTION: "ACTION",
    FACTORY_RESET: "FACTORY_RESET", REBOOT: "REBOOT", CLEAR: "CLEAR", STATUS: "STATUS",
    SYNC_READ: "SYNC_READ", SYNC_WRITE: "SYNC_WRITE", FAST_SYNC_READ: "FAST_SYNC_READ",
    BULK_READ: "BULK_READ", BULK_WRITE: "BULK_WRITE", FAST_BULK_READ: "FAST_BULK_READ",
}

# Status packet error byte: bit 7 is the alert flag, bits 0..6 an error number
ERR_NONE = 0x00
ERR_RESULT_FAIL = 0x01
ERR_INSTRUCTION = 0x02
ERR_CRC = 0x03
ERR_DATA_RANGE = 0x04
ERR_DATA_LENGTH = 0x05
ERR_DATA_LIMIT = 0x06
ERR_ACCESS = 0x07
ERR_ALERT = 0x80

ERROR_NAMES: dict[int, str] = {
    ERR_RESULT_FAIL: "result fail", ERR_INSTRUCTION: "instruction error", ERR_CRC: "CRC error",
    ERR_DATA_RANGE: "data range error", ERR_DATA_LENGTH: "data length error",
    ERR_DATA_LIMIT: "data limit error", ERR_ACCESS: "access error",
}

_CRC_POLY = 0x8005


def _crc_table() -> tuple[int, ...]:
    """The 256-entry table of the MSB-first CRC-16 with polynomial 0x8005 (CRC-16/BUYPASS)."""
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ _CRC_POLY) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc16(data: bytes, crc: int = 0) -> int:
    """CRC-16 of ``data`` as Protocol 2.0 computes it (poly 0x8005, init 0, not reflected)."""
    for byte in data:
        crc = ((crc << 8) ^ _CRC_TABLE[((crc >> 8) ^ byte) & 0xFF]) & 0xFFFF
    return crc


def stuff(body: bytes) -> bytes:
    """Byte-stuff an instruction+parameter field: after every ``FF FF FD`` insert an extra ``FD``."""
    out = bytearray()
    for byte in body:
        out.append(byte)
        if byte == 0xFD and len(out) >= 3 and out[-3] == 0xFF and out[-2] == 0xFF:
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes) -> bytes:
    """Undo :func:`stuff`: drop the ``FD`` that follows every ``FF FF FD``."""
    out = bytearray()
    i = 0
    n = len(body)
    while i < n:
        byte = body[i]
        out.append(byte)
        i += 1
        if byte == 0xFD and len(out) >= 3 and out[-3] == 0xFF and out[-2] == 0xFF and i < n \
                and body[i] == 0xFD:
            i += 1  # the stuffed byte
    return bytes(out)


def build_packet(servo_id: int, instruction: int, params: bytes = b"") -> bytes:
    """A complete, stuffed, CRC'd Protocol 2.0 packet (instruction or status) as bytes."""
    if not 0 <= servo_id <= 0xFF:
        raise ValueError(f"servo id {servo_id} is outside 0..255")
    body = stuff(bytes([instruction]) + bytes(params))
    length = len(body) + 2
    if length + 7 > MAX_PACKET_BYTES:
        raise ValueError(f"packet of {length + 7} bytes exceeds {MAX_PACKET_BYTES}")
    head = HEADER + bytes([servo_id, length & 0xFF, length >> 8])
    crc = crc16(head + body)
    return head + body + bytes([crc & 0xFF, crc >> 8])


def build_instruction(servo_id: int, instruction: int, params: bytes = b"") -> bytes:
    """An instruction packet (same as :func:`build_packet`, named for readability)."""
    return build_packet(servo_id, instruction, params)


def build_status(servo_id: int, error: int = 0, params: bytes = b"") -> bytes:
    """A status packet from ``servo_id`` with error byte ``error`` and ``params`` (e.g. read data)."""
    return build_packet(servo_id, STATUS, bytes([error & 0xFF]) + bytes(params))


@dataclass(frozen=True)
class Packet:
    """One decoded packet: id, instruction and the unstuffed parameters (for STATUS the error comes first)."""

    id: int
    instruction: int
    params: bytes
    crc_ok: bool = True

    @property
    def error(self) -> int:
        """Error byte of a status packet (0 for other packets)."""
        return self.params[0] if self.instruction == STATUS and self.params else 0

    @property
    def data(self) -> bytes:
        """The parameters after the error byte of a status packet (the parameters otherwise)."""
        return self.params[1:] if self.instruction == STATUS else self.params


class PacketError(ValueError):
    """A byte string that is not one well-formed Protocol 2.0 packet."""


def parse_packet(raw: bytes) -> Packet:
    """Decode one complete packet; raises :class:`PacketError` on a bad header, length or CRC."""
    raw = bytes(raw)
    if len(raw) < 10 or raw[:4] != HEADER:
        raise PacketError(f"not a Protocol 2.0 packet: {raw[:8].hex(' ')}")
    length = raw[5] | (raw[6] << 8)
    if length < 3 or len(raw) != 7 + length:
        raise PacketError(f"length field {length} does not match {len(raw)} bytes")
    crc = raw[-2] | (raw[-1] << 8)
    if crc16(raw[:-2]) != crc:
        raise PacketError(f"CRC mismatch: got {crc:#06x}, expected {crc16(raw[:-2]):#06x}")
    body = unstuff(raw[7:-2])
    return Packet(raw[4], body[0], body[1:])


def u16(value: int) -> bytes:
    """Little-endian 2 bytes."""
    return int(value & 0xFFFF).to_bytes(2, "little")


def u32(value: int) -> bytes:
    """Little-endian 4 bytes (negative values as two's complement)."""
    return int(value & 0xFFFFFFFF).to_bytes(4, "little")


def from_le(data: bytes, signed: bool = False) -> int:
    """Little-endian bytes to an int."""
    return int.from_bytes(bytes(data), "little", signed=signed)


class StreamParser:
    """Finds packets in a byte stream: skips garbage, waits for partial packets, reports bad CRCs.

    ``feed(data)`` returns the packets completed by ``data``, in order; a packet whose CRC fails is
    returned with ``crc_ok=False`` (its id and instruction as received) and the parser resynchronises
    on the byte after its header. ``expire()`` gives up on a partial packet (call it when the line has
    been idle longer than a packet takes) so a corrupted length cannot stall the stream.
    """

    def __init__(self, max_packet_bytes: int = MAX_PACKET_BYTES) -> None:
        self._buf = bytearray()
        self._max = max_packet_bytes
        self.garbage_bytes = 0
        """Bytes skipped because they were not part of any packet (for diagnostics)."""

    @property
    def pending(self) -> int:
        """Bytes buffered that do not yet form a complete packet."""
        return len(self._buf)

    def feed(self, data: bytes) -> list[Packet]:
        """Append ``data`` and return every packet now complete."""
        self._buf.extend(data)
        return self._scan()

    def expire(self) -> list[Packet]:
        """Drop a stalled partial packet's header and rescan the rest; returns any packets found."""
        if not self._buf:
            return []
        skip = 1 if self._buf.startswith(HEADER) else len(self._buf)
        self._drop(skip)
        packets = self._scan()
        if self._buf and not self._buf.startswith(HEADER[: len(self._buf)]):
            self._drop(len(self._buf))
        return packets

    def _drop(self, n: int) -> None:
        self.garbage_bytes += n
        del self._buf[:n]

    def _scan(self) -> list[Packet]:
        packets: list[Packet] = []
        buf = self._buf
        while True:
            start = self._find_header(buf)
            if start < 0:
                # keep a tail that could be the start of a header
                keep = 0
                for k in (3, 2, 1):
                    if len(buf) >= k and buf[-k:] == HEADER[:k]:
                        keep = k
                        break
                self._drop(len(buf) - keep)
                return packets
            if start:
                self._drop(start)
            if len(buf) < 7:
                return packets
            length = buf[5] | (buf[6] << 8)
            if length < 3 or length + 7 > self._max:
                self._drop(1)
                continue
            if len(buf) < 7 + length:
                return packets
            raw = bytes(buf[: 7 + length])
            crc = raw[-2] | (raw[-1] << 8)
            if crc16(raw[:-2]) == crc:
                body = unstuff(raw[7:-2])
                packets.append(Packet(raw[4], body[0], body[1:]))
                del buf[: 7 + length]
            else:
                packets.append(Packet(raw[4], raw[7], b"", crc_ok=False))
                self._drop(3)

    @staticmethod
    def _find_header(buf: bytearray) -> int:
        """Index of the first complete ``FF FF FD 00`` in ``buf``, or -1."""
        return buf.find(HEADER)
