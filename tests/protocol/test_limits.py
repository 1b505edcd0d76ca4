"""The codec's CRC and length limits, held by Python tests on their own (the firmware comparison
needs avr-gcc and simavr; a CRC compared on one byte, or a limit one off, must fail here too).

Every frame is built by hand from its parts (type, node, payload, CRC) so that each check is
met or missed by exactly one thing, and fed to decode_frame, to the stream decoder whole, and
to it one byte at a time (h11 style): all three must refuse alike and count what they refuse.
"""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import ErrorKind, FrameError, RawSample, UartDecoder, decode_can, encode_uart
from protocol.messages import PAYLOAD_LEN, MsgType
from protocol.uart import MAX_BODY, MAX_ENCODED, MIN_BODY, cobs_encode, crc16_ccitt_false, decode_frame

RAW_TYPE = int(MsgType.RAW_SAMPLE)


def _frame(head: bytes, crc: int | None = None) -> bytes:
    """COBS(head + crc16 LE), no delimiter; `crc` overrides the right one."""
    value = crc16_ccitt_false(head) if crc is None else crc
    return cobs_encode(head + value.to_bytes(2, "little"))


def _three_ways(encoded: bytes) -> list[object]:
    """decode_frame's event, the stream decoder's (whole) and the byte-at-a-time decoder's."""
    whole, bytewise = UartDecoder(), UartDecoder()
    events = [decode_frame(encoded)]
    got = whole.feed(encoded + b"\x00")
    assert len(got) == 1, got
    events.append(got[0])
    one: list[object] = []
    for b in encoded + b"\x00":
        one += bytewise.feed(bytes((b,)))
    assert len(one) == 1, one
    events.append(one[0])
    for decoder, event in ((whole, events[1]), (bytewise, events[2])):
        key = event.kind.value if isinstance(event, FrameError) else "messages"
        assert decoder.counters == {key: 1}, decoder.counters  # refused frames are counted
    return events


def _kinds(events: list[object]) -> set[ErrorKind | None]:
    return {e.kind if isinstance(e, FrameError) else None for e in events}


HEAD = bytes((RAW_TYPE, 5)) + bytes.fromhex("0700010002000300")  # RawSample(5, 7, 1, 2, 3)


def test_the_hand_built_frame_is_the_encoder_s() -> None:
    assert _frame(HEAD) + b"\x00" == encode_uart(RawSample(5, 7, 1, 2, 3))
    assert _three_ways(_frame(HEAD)) == [RawSample(5, 7, 1, 2, 3)] * 3


@pytest.mark.parametrize("wrong", [0x0100, 0x0001, 0x8000, 0x0080, 0xFFFF])
def test_a_crc_wrong_in_either_byte_is_refused(wrong: int) -> None:
    """Both CRC bytes are compared: a high byte alone, or a low byte alone, off is a mismatch."""
    crc = crc16_ccitt_false(HEAD) ^ wrong
    assert _kinds(_three_ways(_frame(HEAD, crc))) == {ErrorKind.CRC}


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 0xFFFF), st.integers(0, 0xFFFF), st.integers(0, 0xFFFF), st.integers(0, 0xFFFF))
def test_every_single_bit_flip_of_a_body_is_a_crc_error(seq: int, x: int, y: int, z: int) -> None:
    """CRC-16 catches every one-bit error: flip each bit of type, node, payload and CRC in turn."""
    head = bytes((RAW_TYPE, 5)) + seq.to_bytes(2, "little") + x.to_bytes(2, "little") + y.to_bytes(2, "little")
    head += z.to_bytes(2, "little")
    body = head + crc16_ccitt_false(head).to_bytes(2, "little")
    for bit in range(len(body) * 8):
        damaged = bytearray(body)
        damaged[bit // 8] ^= 1 << (bit % 8)
        event = decode_frame(cobs_encode(bytes(damaged)))
        assert isinstance(event, FrameError) and event.kind is ErrorKind.CRC, (bit, event)


def test_the_longest_frame_is_decoded_and_one_byte_more_is_overlong() -> None:
    """MAX_BODY is the longest body the decoder reads: it gets to the payload check; one byte
    more is OVERLONG, whole and byte by byte, reported once."""
    for body_len, expect in ((MAX_BODY, ErrorKind.LENGTH), (MAX_BODY + 1, ErrorKind.OVERLONG)):
        head = bytes((RAW_TYPE, 5)) + b"\x11" * (body_len - 4)  # no zeros: COBS adds exactly one byte
        encoded = _frame(head)
        assert len(encoded) == body_len + 1
        assert _kinds(_three_ways(encoded)) == {expect}, body_len
    assert MAX_ENCODED == MAX_BODY + 1


def test_the_buffer_holds_the_longest_frame_and_never_more() -> None:
    decoder = UartDecoder()
    head = bytes((RAW_TYPE, 5)) + b"\x11" * (MAX_BODY - 4)
    encoded = _frame(head)
    decoder.feed(encoded)
    assert decoder.buffered == MAX_ENCODED and not decoder.counters  # the longest frame is still waiting
    decoder.feed(b"\x11")
    assert decoder.buffered == 0 and decoder.counters == {"overlong": 1}


@pytest.mark.parametrize(
    ("payload_len", "expect"),
    [
        (0, ErrorKind.LENGTH),
        (PAYLOAD_LEN - 1, ErrorKind.LENGTH),
        (PAYLOAD_LEN, None),
        (PAYLOAD_LEN + 1, ErrorKind.LENGTH),
    ],
)
def test_the_payload_is_exactly_its_length(payload_len: int, expect: ErrorKind | None) -> None:
    """With a right CRC, a payload one byte short or long is LENGTH, on UART and on CAN."""
    payload = bytes.fromhex("07000100020003000000")[:payload_len]
    assert _kinds(_three_ways(_frame(bytes((RAW_TYPE, 5)) + payload))) == {expect}
    can = decode_can(RAW_TYPE << 7 | 5, payload)  # the identifier: type << 7 | node
    assert (can.kind if isinstance(can, FrameError) else None) is expect


def test_the_shortest_body() -> None:
    """Below MIN_BODY (type, node, CRC) there is no CRC to check: LENGTH before CRC. At it, the
    CRC passes and the empty payload is LENGTH."""
    short = _three_ways(cobs_encode(bytes((RAW_TYPE, 5, 0x22))))  # MIN_BODY - 1 bytes, any CRC
    assert _kinds(short) == {ErrorKind.LENGTH} and all("shorter than" in e.detail for e in short)  # type: ignore[attr-defined]
    assert len(bytes((RAW_TYPE, 5))) + 2 == MIN_BODY
    empty = _three_ways(_frame(bytes((RAW_TYPE, 5))))
    assert _kinds(empty) == {ErrorKind.LENGTH} and all("needs 8 bytes" in e.detail for e in empty)  # type: ignore[attr-defined]
