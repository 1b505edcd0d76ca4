"""UART framing: `COBS(body) + 0x00`, `body = type u8, node u8, payload, crc16 u16 LE`.

Theory of operation: a serial line gives an unframed byte stream that may start in the middle
of a frame and may carry noise. 0x00 never occurs inside a COBS-encoded frame, so every 0x00
is a frame boundary: the decoder collects bytes up to the next 0x00, COBS-decodes them, checks
the CRC-16/CCITT-FALSE over type, node and payload, and only then decodes the payload. Garbage
costs at most the frame it lands in: decoding resumes at the next 0x00. The buffer is capped
at the longest legal encoded frame; past that the decoder reports OVERLONG once and drops
bytes until the next delimiter. Nothing here raises on input: refused frames become
FrameError events and are counted.

This module does no I/O.
"""

from __future__ import annotations

import binascii
from collections import Counter
from typing import Final

from .messages import ErrorKind, FrameError, Message
from .payload import decode_payload, encode_payload

DELIMITER: Final = 0x00
MAX_BODY: Final = 64  # type + node + payload + crc
MIN_BODY: Final = 4  # type + node + crc, empty payload
#: COBS adds one byte per 254 (here, one), plus the delimiter is not buffered.
MAX_ENCODED: Final = MAX_BODY + 1
RAW_KEEP: Final = 80  # bytes of a refused frame kept in its FrameError


def crc16_ccitt_false(data: bytes) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final xor."""
    return binascii.crc_hqx(data, 0xFFFF)


def cobs_encode(data: bytes) -> bytes:
    out = bytearray()
    block = bytearray()
    for byte in data:
        if byte == 0:
            out.append(len(block) + 1)
            out += block
            block.clear()
        else:
            block.append(byte)
            if len(block) == 254:
                out.append(255)
                out += block
                block.clear()
    out.append(len(block) + 1)
    out += block
    return bytes(out)


def cobs_decode(data: bytes) -> bytes | None:
    """The decoded bytes, or None when `data` is not valid COBS."""
    out = bytearray()
    i = 0
    n = len(data)
    while i < n:
        code = data[i]
        end = i + code
        if code == 0 or end > n:
            return None
        block = data[i + 1 : end]
        if 0 in block:
            return None
        out += block
        i = end
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


def encode_body(kind: int, node: int, payload: bytes) -> bytes:
    """One framed UART frame, delimiter included, for an already encoded payload."""
    head = bytes((kind, node)) + payload
    body = head + crc16_ccitt_false(head).to_bytes(2, "little")
    return cobs_encode(body) + b"\x00"


def encode_uart(msg: Message) -> bytes:
    """One framed UART frame for `msg`, delimiter included; EncodeError if out of range."""
    kind, node, payload = encode_payload(msg)
    return encode_body(int(kind), node, payload)


def decode_frame(encoded: bytes) -> Message | FrameError:
    """Decode one frame's bytes (between delimiters, delimiter excluded)."""
    raw = encoded[:RAW_KEEP]
    if len(encoded) > MAX_ENCODED:
        return FrameError(ErrorKind.OVERLONG, f"{len(encoded)} bytes before a delimiter", raw)
    body = cobs_decode(encoded)
    if body is None:
        return FrameError(ErrorKind.COBS, "invalid COBS encoding", raw)
    if len(body) < MIN_BODY:
        return FrameError(ErrorKind.LENGTH, f"body of {len(body)} bytes is shorter than {MIN_BODY}", raw)
    head, crc = body[:-2], int.from_bytes(body[-2:], "little")
    if crc16_ccitt_false(head) != crc:
        return FrameError(ErrorKind.CRC, "CRC mismatch", raw)
    return decode_payload(head[0], head[1], head[2:])


class UartDecoder:
    """Incremental decoder: feed bytes in any chunking, get messages and FrameError events.

    `counters` counts refused frames by ErrorKind value plus "messages" for accepted ones.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._discarding = False
        self.counters: Counter[str] = Counter()

    def feed(self, data: bytes | bytearray | memoryview) -> list[Message | FrameError]:
        events: list[Message | FrameError] = []
        buf = self._buf
        start = 0
        data = bytes(data)
        while True:
            end = data.find(b"\x00", start)
            if end < 0:
                self._append(data[start:], events)
                return events
            if self._discarding:
                self._discarding = False
                buf.clear()
            else:
                self._append(data[start:end], events)
                if self._discarding:
                    self._discarding = False
                    buf.clear()
                elif buf:
                    events.append(self._count(decode_frame(bytes(buf))))
                    buf.clear()
            start = end + 1

    def _append(self, chunk: bytes, events: list[Message | FrameError]) -> None:
        if self._discarding or not chunk:
            return
        buf = self._buf
        if len(buf) + len(chunk) > MAX_ENCODED:
            raw = bytes(buf[:RAW_KEEP])
            events.append(self._count(FrameError(ErrorKind.OVERLONG, f"no delimiter within {MAX_ENCODED} bytes", raw)))
            buf.clear()
            self._discarding = True
            return
        buf += chunk

    def _count(self, event: Message | FrameError) -> Message | FrameError:
        if isinstance(event, FrameError):
            self.counters[event.kind.value] += 1
        else:
            self.counters["messages"] += 1
        return event

    @property
    def buffered(self) -> int:
        """Bytes held waiting for a delimiter (never more than MAX_ENCODED)."""
        return len(self._buf)
