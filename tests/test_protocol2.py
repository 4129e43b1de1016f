"""Protocol 2.0 codec: CRC and packets against the e-Manual's worked examples, stuffing, stream parsing."""

from __future__ import annotations

import numpy as np
import pytest

from hand.driver import protocol2 as p2

# Worked examples of the ROBOTIS e-Manual, "Protocol 2.0" (instruction and status packets, hex)
PING_TO_1 = "FF FF FD 00 01 03 00 01 19 4E"
PING_STATUS_1 = "FF FF FD 00 01 07 00 55 00 06 04 26 65 5D"  # model 1030, firmware 38
READ_132_4 = "FF FF FD 00 01 07 00 02 84 00 04 00 1D 15"  # read Present Position of id 1
READ_STATUS = "FF FF FD 00 01 08 00 55 00 A6 00 00 00 8C C0"  # position 166


def hx(text: str) -> bytes:
    return bytes.fromhex(text.replace(" ", ""))


def test_crc_of_emanual_ping_packet():
    raw = hx(PING_TO_1)
    assert p2.crc16(raw[:-2]) == 0x4E19  # sent low byte first: 19 4E


@pytest.mark.parametrize("text", [PING_TO_1, PING_STATUS_1, READ_132_4, READ_STATUS])
def test_crc_of_emanual_examples(text):
    raw = hx(text)
    assert p2.crc16(raw[:-2]) == raw[-2] | (raw[-1] << 8)


def test_crc_can_be_chained():
    raw = hx(READ_132_4)[:-2]
    assert p2.crc16(raw[5:], p2.crc16(raw[:5])) == p2.crc16(raw)


def test_build_matches_emanual_examples():
    assert p2.build_instruction(1, p2.PING) == hx(PING_TO_1)
    assert p2.build_instruction(1, p2.READ, p2.u16(132) + p2.u16(4)) == hx(READ_132_4)
    assert p2.build_status(1, 0, p2.u16(1030) + bytes([38])) == hx(PING_STATUS_1)
    assert p2.build_status(1, 0, p2.u32(166)) == hx(READ_STATUS)


def test_parse_emanual_status():
    pkt = p2.parse_packet(hx(READ_STATUS))
    assert (pkt.id, pkt.instruction, pkt.error) == (1, p2.STATUS, 0)
    assert p2.from_le(pkt.data) == 166


def test_parse_rejects_bad_crc_and_length():
    raw = bytearray(hx(READ_STATUS))
    raw[-1] ^= 0x01
    with pytest.raises(p2.PacketError, match="CRC"):
        p2.parse_packet(bytes(raw))
    with pytest.raises(p2.PacketError, match="length"):
        p2.parse_packet(hx(READ_STATUS)[:-1])


def test_stuffing_examples():
    assert p2.stuff(b"\xff\xff\xfd") == b"\xff\xff\xfd\xfd"
    assert p2.stuff(b"\x01\xff\xff\xfd\x02") == b"\x01\xff\xff\xfd\xfd\x02"
    assert p2.stuff(b"\xff\xff\xfd\xfd") == b"\xff\xff\xfd\xfd\xfd"  # a literal FD after the header too
    assert p2.stuff(b"\xff\xfd\xfd") == b"\xff\xfd\xfd"  # no header pattern: unchanged
    assert p2.unstuff(b"\xff\xff\xfd\xfd\xfd") == b"\xff\xff\xfd\xfd"


def test_stuffing_round_trip_on_random_bytes():
    rng = np.random.default_rng(0)
    for _ in range(300):
        body = bytes(rng.choice([0x00, 0xFD, 0xFF, 0x55], size=int(rng.integers(0, 40))).tolist())
        stuffed = p2.stuff(body)
        for i in range(len(stuffed) - 2):  # every FF FF FD is followed by the stuffed FD
            if stuffed[i:i + 3] == b"\xff\xff\xfd":
                assert stuffed[i + 3:i + 4] == b"\xfd"
        assert p2.unstuff(stuffed) == body


def test_packet_with_header_pattern_in_params_round_trips():
    params = p2.u16(116) + b"\xff\xff\xfd\x00"
    raw = p2.build_instruction(3, p2.WRITE, params)
    length = raw[5] | (raw[6] << 8)
    assert length == 1 + len(params) + 1 + 2  # instruction, params, one stuffed byte, CRC
    assert p2.HEADER not in raw[4:]
    pkt = p2.parse_packet(raw)
    assert (pkt.id, pkt.instruction, pkt.params) == (3, p2.WRITE, params)


def test_build_matches_dynamixel_sdk_on_the_wire():
    """dynamixel-sdk's own packet builder produces the same bytes as ours (code we did not write)."""
    sdk = pytest.importorskip("dynamixel_sdk")

    class CapturePort:
        is_using = False
        sent = b""

        def clearPort(self):
            pass

        def writePort(self, packet):
            self.sent = bytes(packet)
            return len(packet)

    port = CapturePort()
    ph = sdk.PacketHandler(2.0)
    ph.regWriteTxOnly(port, 7, 112, 4, [100, 0, 0, 0])
    assert port.sent == p2.build_instruction(7, p2.REG_WRITE, p2.u16(112) + p2.u32(100))
    ph.syncWriteTxOnly(port, 116, 4, [1, 0, 8, 0, 0, 2, 0xFF, 0x0F, 0, 0], 10)
    expected = p2.u16(116) + p2.u16(4) + bytes([1]) + p2.u32(2048) + bytes([2]) + p2.u32(4095)
    assert port.sent == p2.build_instruction(p2.BROADCAST_ID, p2.SYNC_WRITE, expected)


def test_stuffing_matches_dynamixel_sdk():
    """The SDK's addStuffing returns the same stuffed packet. (Its txPacket drops that return value, so
    the SDK 4.1 sends FF FF FD in parameters unstuffed; the emulator's parser accepts both.)"""
    sdk = pytest.importorskip("dynamixel_sdk")
    params = p2.u16(116) + b"\xff\xff\xfd\x00"
    ours = p2.build_instruction(2, p2.WRITE, params)
    unstuffed = list(p2.HEADER) + [2, 9, 0, p2.WRITE] + list(params) + [0, 0]
    theirs = sdk.PacketHandler(2.0).addStuffing(unstuffed)
    assert bytes(theirs[:-2]) == ours[:-2]
    assert sdk.PacketHandler(2.0).updateCRC(0, theirs, len(theirs) - 2) == p2.crc16(ours[:-2])
    sdk_wire = bytes(unstuffed[:-2]) + p2.u16(p2.crc16(bytes(unstuffed[:-2])))
    assert p2.StreamParser().feed(sdk_wire)[0].params == params


def test_parser_finds_packets_in_garbage_and_split_feeds():
    a = p2.build_status(1, 0, p2.u32(166))
    b = p2.build_instruction(2, p2.PING)
    stream = b"\x00\xff\x12\xff\xff" + a + b"\xfd\xfd\xff" + b
    parser = p2.StreamParser()
    got = []
    for i in range(len(stream)):  # one byte at a time
        got += parser.feed(stream[i:i + 1])
    assert [(p.id, p.instruction) for p in got] == [(1, p2.STATUS), (2, p2.PING)]
    assert got[0].data == p2.u32(166)
    assert parser.pending == 0
    assert parser.garbage_bytes == 8


def test_parser_reports_bad_crc_and_resyncs():
    bad = bytearray(p2.build_instruction(1, p2.READ, p2.u16(132) + p2.u16(4)))
    bad[-2] ^= 0xFF
    good = p2.build_instruction(1, p2.PING)
    got = p2.StreamParser().feed(bytes(bad) + good)
    assert [(p.id, p.instruction, p.crc_ok) for p in got] == [(1, p2.READ, False), (1, p2.PING, True)]


def test_parser_skips_impossible_length_and_expire_unsticks_a_stalled_packet():
    good = p2.build_instruction(4, p2.PING)
    # a header with a length above the maximum is skipped at once
    got = p2.StreamParser().feed(p2.HEADER + b"\x01\xff\xff" + good)
    assert [(p.id, p.instruction) for p in got] == [(4, p2.PING)]
    # a header claiming 200 bytes would swallow the good packet: expire() gives it up
    parser = p2.StreamParser()
    assert parser.feed(p2.HEADER + b"\x01\xc8\x00\x02" + good) == []
    got = parser.expire()
    assert [(p.id, p.instruction) for p in got] == [(4, p2.PING)]
    assert parser.pending == 0
