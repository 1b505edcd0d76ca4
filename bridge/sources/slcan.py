"""The slcan (Lawicel) serial line protocol, without I/O: what the loop reader
(bridge/sources/slcan_loop.py) feeds its reads to, and the commands it opens an adapter with.

`SlcanReader.feed` takes what a read brought and returns the frames in it. A line ends at `\\r`
(or `\\a`, the adapter's error bell), as python-can's slcan interface splits them, and is read as
python-can reads it (`can.interfaces.slcan.slcanBus._recv_internal`) with two differences, both
held by tests/bridge/sources/test_slcan_lines.py against python-can's own class on the same bytes:

- a line that python-can would take only by ignoring part of it (text after the data other than a
  4-digit timestamp, data shorter than its length code, a length code past 8 on a classic frame,
  signs or spaces that `int()` accepts in an identifier) is skipped and counted in `malformed`, as
  is a line whose first letter is no frame and no reply; python-can raises on some of these (the
  Notifier then fails the bus) and takes others as frames with bytes it did not check;
- a line longer than `LINE_MAX` is dropped, counted once, up to its end: python-can's buffer has
  no bound.

Replies an adapter sends between frames (`\\r` alone, `\\a`, `z`/`Z` transmit acks, `V`, `v`, `N`,
`F`) are skipped and not counted. The adapter's timestamp (4 hex digits after the data, when it
is enabled with `Z1`) is accepted and not used, as python-can does: it is a millisecond counter
that wraps every minute, not a time; frames take the time of the read that brought them.

A read made only of well-formed standard data frames (what an adapter on our bus sends, and nearly
every read) is parsed by one regular expression over the read; any other read goes line by line,
with the same result for the lines both would take.
"""

from __future__ import annotations

import re
from typing import Final

LINE_MAX: Final = 160  # the longest line, an FD frame: 'B' + 8 + 1 + 128 + a 4-digit timestamp = 142
#: python-can's CAN_FD_DLC: a length code's number of data bytes
FD_LENGTHS: Final = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
CLASSIC_DATA_MAX: Final = 8
TIMESTAMP_DIGITS: Final = 4

#: (arbitration_id, data, is_extended_id, is_remote_frame, length in bytes, fd) where fd is 0 for
#: a classic frame, 1 for CAN FD, 2 for CAN FD with bit-rate switch
SlcanFrame = tuple[int, bytes, bool, bool, int, int]

#: the first letter of a frame line -> (identifier digits, extended, remote, fd)
_KINDS: Final = {
    ord("t"): (3, False, False, 0),
    ord("T"): (8, True, False, 0),
    ord("x"): (8, True, False, 0),  # CANDapter's extended frame, which python-can takes too
    ord("r"): (3, False, True, 0),
    ord("R"): (8, True, True, 0),
    ord("d"): (3, False, False, 1),
    ord("D"): (8, True, False, 1),
    ord("b"): (3, False, False, 2),
    ord("B"): (8, True, False, 2),
}
#: replies an adapter sends that carry no frame: skipped, not counted
_REPLIES: Final = frozenset(b"zZVvNF")
_HEX: Final = frozenset(b"0123456789ABCDEFabcdef")
#: a standard data frame whose data and optional timestamp are hex pairs: the fast path's line
_FAST_LINE: Final = re.compile(rb"t([0-9A-Fa-f]{3})([0-8])((?:[0-9A-Fa-f]{2}){0,10})\r")
_FAST_FIXED: Final = len("t1238\r")  # the characters of such a line outside its data group


class SlcanReader:
    """slcan's serial stream in, frames out; no I/O. Lines that are not frames or replies are
    skipped and counted in `malformed`; a line without its end is held up to LINE_MAX bytes."""

    def __init__(self) -> None:
        self.held = b""  # the start of a line whose end has not come yet
        self.malformed = 0
        self.last_malformed = ""  # the latest line skipped, capped, for the log
        self._dropping = False  # inside a line past LINE_MAX, already counted: skip to its end

    def feed(self, data: bytes) -> list[SlcanFrame]:
        buf = self.held + data if self.held else data
        end = max(buf.rfind(b"\r"), buf.rfind(b"\a")) + 1
        if not end:
            self._hold(buf)
            return []
        head, rest = buf[:end], buf[end:]
        if self._dropping:  # the rest of an over-long line: up to its end, not counted again
            cut = min(i for i in (head.find(b"\r"), head.find(b"\a")) if i >= 0) + 1
            head, self._dropping = head[cut:], False
        self.held = b""
        frames = self._fast(head)
        if frames is None:
            frames = self._lines(head)
        self._hold(rest)
        return frames

    def _fast(self, head: bytes) -> list[SlcanFrame] | None:
        found = _FAST_LINE.findall(head)
        if not found or sum(len(d) for _, _, d in found) + _FAST_FIXED * len(found) != len(head):
            return None  # something between the lines, or a line of another kind
        frames: list[SlcanFrame] = []
        for i, n, d in found:
            size = int(n)
            if len(d) != 2 * size:  # a timestamp after the data, or data that does not fit its length code
                if len(d) != 2 * size + TIMESTAMP_DIGITS:
                    return None
                d = d[: 2 * size]
            frames.append((int(i, 16), bytes.fromhex(d.decode()), False, False, size, 0))
        return frames

    def _lines(self, head: bytes) -> list[SlcanFrame]:
        frames: list[SlcanFrame] = []
        for line in re.split(rb"[\r\a]", head)[:-1]:
            if not line or line[0] in _REPLIES:
                continue
            frame = parse_line(line)
            if frame is None:
                self._skip(line)
            else:
                frames.append(frame)
        return frames

    def _hold(self, rest: bytes) -> None:
        if self._dropping:
            self.held = b""
        elif len(rest) > LINE_MAX:
            self._skip(rest)
            self.held, self._dropping = b"", True
        else:
            self.held = rest

    def _skip(self, line: bytes) -> None:
        self.malformed += 1
        self.last_malformed = line[:80].decode("ascii", "backslashreplace")


def parse_line(line: bytes) -> SlcanFrame | None:
    """One line (without its `\\r`) as a frame; None if it is not one, exactly as written."""
    kind = _KINDS.get(line[0]) if line else None
    if kind is None:
        return None
    digits, extended, remote, fd = kind
    code_at = 1 + digits
    if len(line) <= code_at or not _HEX.issuperset(line[1:]):
        return None
    code = line[code_at] - 0x30 if fd == 0 else int(line[code_at : code_at + 1], 16)
    if fd == 0 and not 0 <= code <= CLASSIC_DATA_MAX:
        return None
    size = FD_LENGTHS[code]
    data_digits = 0 if remote else 2 * size
    tail = len(line) - code_at - 1 - data_digits
    if tail not in (0, TIMESTAMP_DIGITS):
        return None
    data = bytes.fromhex(line[code_at + 1 : code_at + 1 + data_digits].decode())
    return (int(line[1:code_at], 16), data, extended, remote, size, fd)


def open_commands(*, bitrate: int | None, btr: str | None, listen_only: bool) -> bytes:
    """What python-can's slcanBus writes when it opens an adapter, byte for byte: close, the bit
    rate (its `S` code and an empty data-rate command, or `s` and the BTR registers), open (twice
    after a bit rate, as python-can's constructor does). A ValueError for a bit rate slcan has no
    code for, with python-can's text."""
    from can.interfaces.slcan import slcanBus

    opening = b"L\r" if listen_only else b"O\r"
    if bitrate is not None and btr is not None:
        raise ValueError("Bitrate and btr mutually exclusive.")
    out = b""
    if bitrate is not None:
        codes = slcanBus._BITRATES  # noqa: SLF001  (python-can's table of slcan's S codes: one source for it)
        if bitrate not in codes:
            raise ValueError(f"Invalid bitrate, choose one of {', '.join(str(k) for k in codes)}.")
        out += b"C\r" + codes[bitrate].encode() + b"\r" + b"\r" + opening
    elif btr is not None:
        out += b"C\rs" + btr.encode() + b"\r" + opening
    return out + opening


CLOSE_COMMAND: Final = b"C\r"


def send_line(arbitration_id: int, data: bytes) -> bytes:
    """A standard data frame to send, as python-can's slcanBus.send writes it."""
    return f"t{arbitration_id:03X}{len(data):d}{data.hex().upper()}\r".encode("ascii")
