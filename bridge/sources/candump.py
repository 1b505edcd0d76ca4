"""candump -L logs read in bulk: numpy over whole blocks of lines, python-can for the odd line.

Theory of operation. A candump log is mostly one line shape repeated: `(seconds.micros) channel
III#DDDDDDDDDDDDDDDD R`, the same length on every line of a run. A block of the file (BLOCK_BYTES,
cut at a newline) is split into lines with one search for b"\\n"; lines of one length are
gathered into a 2-D byte array, and each row is checked column by column against a *template*
taken from the first row of that length that matches LINE (the strict form below): which byte
each column may hold (the same punctuation, digits, hex digits, a channel's printable bytes, a
direction flag). A row that fits the template is parsed by arithmetic over its columns; the
rest of that length tries the next template (TEMPLATES_PER_LENGTH at most). Every line no
template takes (an extended id, a remote, error or CAN FD frame, a comment, a torn line, a
timestamp of another form, blank lines, non-ASCII bytes) goes through python-can's
CanutilsLogReader on its own, as every line did before: the two read every line alike
(tests/bridge/sources/test_candump.py, hypothesis over generated lines).

Why the strict form reads as python-can reads it: python-can splits a stripped line at
whitespace into timestamp, channel, frame and an optional r/t flag, takes float() of the
timestamp between its first and last character, an id of more than three hex digits as
extended, and the data two hex digits a byte. LINE admits only an 11-bit id of three hex
digits, whole bytes of data, and a timestamp of digits with a point: its value is the integer
of all its digits over a power of ten, both exact in a double (MAX_EXACT), and IEEE division of
exact operands rounds the quotient once, correctly, as float() rounds the decimal.

RAW_SAMPLE frames are decoded here too, in bulk (protocol/payload.py's layout: seq, x, y, z as
little-endian u16), and every other frame through protocol.decode_can. This module does no
decoding of its own beyond that layout, and no I/O beyond reading the file it is given.
"""

from __future__ import annotations

import io
import pathlib
import re
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Final, cast

import numpy as np

from protocol import FrameError, Message, MsgType, RawSample, decode_can, decode_can_message
from protocol.messages import NODE_MIN

#: Bytes read at a time (cut at the last newline): about 21,000 frames, whose estimates (some
#: 700 bytes of objects each) a replay holds until they are written.
BLOCK_BYTES: Final = 1 << 20
#: Templates tried per line length before the rest of that length goes to python-can.
TEMPLATES_PER_LENGTH: Final = 4
#: The strict line: (digits.digits) channel III#DD.. [rRtT], an optional CR before the newline.
LINE: Final = re.compile(rb"\((\d+)\.(\d+)\) ([!-~]+) ([0-9A-Fa-f]{3})#((?:[0-9A-Fa-f]{2}){0,8})( [RrTt])?\r?")
#: Integers up to this are exact in a double: a timestamp's digits must stay below it.
MAX_EXACT: Final = 1 << 53
_DIGITS_MAX: Final = 16  # digits of a timestamp (no int64 overflow before the MAX_EXACT check)

_HEX: Final = np.full(256, -1, np.int64)
for _c in b"0123456789":
    _HEX[_c] = _c - 48
for _c in b"abcdef":
    _HEX[_c] = _c - 87
    _HEX[_c - 32] = _c - 87
_ALLOWED_DIGIT: Final = _HEX[:] >= 0
_ALLOWED_DIGIT[[*b"abcdefABCDEF"]] = False
_ALLOWED_HEX: Final = _HEX >= 0
_ALLOWED_CHANNEL: Final = np.zeros(256, bool)
_ALLOWED_CHANNEL[0x21:0x7F] = True  # printable, not whitespace (str.split's separators)
_ALLOWED_FLAG: Final = np.zeros(256, bool)
_ALLOWED_FLAG[[*b"RrTt"]] = True


@dataclass(frozen=True, slots=True)
class LogSkip:
    """A line of a line-oriented log (candump, csv, asc) that is not a frame: skipped, counted by
    the caller (logfiles.read_frames yields it for every such format)."""

    reason: str


Item = tuple[float | None, Message | FrameError | LogSkip]


@dataclass(slots=True)
class Block:
    """A block of lines, in line order, one index per frame or LogSkip (blank lines have none):
    `t` each one's time (None for a LogSkip); where `raw` is true a RAW_SAMPLE, given by `node`,
    `seq`, `x`, `y`, `z` at the same index (no RawSample is built for it); every other event
    and every LogSkip in `others`, by index."""

    t: list[float | None]
    raw: np.ndarray
    node: list[int]
    seq: list[int]
    x: list[int]
    y: list[int]
    z: list[int]
    others: dict[int, Message | FrameError | LogSkip]
    skips: int

    @classmethod
    def of_items(cls, items: list[Item]) -> Block:
        """A block of events read one by one (the formats read without templates)."""
        zeros = [0] * len(items)
        others = {i: event for i, (_, event) in enumerate(items)}
        skips = sum(isinstance(e, LogSkip) for e in others.values())
        return cls([t for t, _ in items], np.zeros(len(items), bool), zeros, zeros, zeros, zeros, zeros, others, skips)

    def __len__(self) -> int:
        return len(self.t)

    def items(self) -> Iterator[Item]:
        """(time, event or LogSkip) of each index, a RawSample built for each RAW_SAMPLE."""
        others, raw = self.others, self.raw.tolist()
        for i, t in enumerate(self.t):
            yield t, (RawSample(self.node[i], self.seq[i], self.x[i], self.y[i], self.z[i]) if raw[i] else others[i])


@dataclass(frozen=True, slots=True)
class _Template:
    allowed: np.ndarray  # (length, 256) bool: the bytes each column may hold
    seconds: tuple[int, int]  # spans of the timestamp's integer and fraction digits, the id, the data
    fraction: tuple[int, int]
    ident: tuple[int, int]
    data: tuple[int, int]


def _template(line: bytes) -> _Template | None:
    m = LINE.fullmatch(line)
    if m is None or len(m[1]) + len(m[2]) > _DIGITS_MAX:
        return None
    allowed = np.zeros((len(line), 256), bool)
    allowed[np.arange(len(line)), np.frombuffer(line, np.uint8)] = True  # punctuation: itself
    for group, table in ((1, _ALLOWED_DIGIT), (2, _ALLOWED_DIGIT), (3, _ALLOWED_CHANNEL), (4, _ALLOWED_HEX),
                         (5, _ALLOWED_HEX)):  # fmt: skip
        allowed[m.start(group) : m.end(group)] = table
    if m[6] is not None:
        allowed[m.start(6) + 1] = _ALLOWED_FLAG
    return _Template(allowed, m.span(1), m.span(2), m.span(4), m.span(5))


def _columns(rows: np.ndarray, span: tuple[int, int]) -> np.ndarray:
    """The hex (or decimal) value of each row's digits in `span`, as int64."""
    value = np.zeros(len(rows), np.int64)
    for col in range(*span):
        value = value * 16 + _HEX[rows[:, col]]
    return value


def _decimal(rows: np.ndarray, span: tuple[int, int]) -> np.ndarray:
    value = np.zeros(len(rows), np.int64)
    for col in range(*span):
        value = value * 10 + (rows[:, col].astype(np.int64) - 48)
    return value


@dataclass(slots=True)
class _Parsed:
    """The rows of a block that templates took: line index, time, id, data length, data (n, 8)."""

    line: list[np.ndarray]
    t: list[np.ndarray]
    ident: list[np.ndarray]
    dlc: list[np.ndarray]
    data: list[np.ndarray]

    def add(self, line: np.ndarray, rows: np.ndarray, tpl: _Template) -> None:
        n = len(rows)
        digits = tpl.fraction[1] - tpl.fraction[0]
        whole = _decimal(rows, tpl.seconds) * 10**digits + _decimal(rows, tpl.fraction)
        exact = whole < MAX_EXACT
        if not exact.all():  # (a timestamp beyond 2^53 in its digits: python-can's float() reads it)
            line, rows, whole, n = line[exact], rows[exact], whole[exact], int(exact.sum())
        self.line.append(line)
        self.t.append(whole.astype(np.float64) / float(10**digits))
        self.ident.append(_columns(rows, tpl.ident))
        dlc = (tpl.data[1] - tpl.data[0]) // 2
        self.dlc.append(np.full(n, dlc, np.int64))
        data = np.zeros((n, 8), np.uint8)
        for b in range(dlc):
            col = tpl.data[0] + 2 * b
            data[:, b] = _HEX[rows[:, col]] * 16 + _HEX[rows[:, col + 1]]
        self.data.append(data)


def parse_block(block: bytes, first_line: int = 1) -> Block:
    """Every line of `block` (whole lines; the last may lack its newline), numbered from
    `first_line`: frames as (time, event), lines that are not frames as Skips, blank lines left out."""
    buf = np.frombuffer(block, np.uint8)
    ends = np.flatnonzero(buf == 10)
    if len(block) and block[-1:] != b"\n":
        ends = np.append(ends, len(block))
    starts = np.empty_like(ends)
    starts[:1] = 0
    starts[1:] = ends[:-1] + 1
    lengths = ends - starts
    parsed = _Parsed([], [], [], [], [])
    taken = np.zeros(len(ends), bool)
    for length in np.unique(lengths):
        if length < 16:  # shorter than any frame LINE takes: blank lines and odd ones, one by one
            continue
        which = np.flatnonzero(lengths == length)
        rows = buf[starts[which, None] + np.arange(length)]
        left = np.ones(len(which), bool)
        for _ in range(TEMPLATES_PER_LENGTH):
            first = int(np.argmax(left))
            if not left[first]:
                break
            tpl = _template(rows[first].tobytes())
            if tpl is None:  # python-can reads this one; the next unmatched row may start a template
                left[first] = False
                continue
            fits = left & tpl.allowed[np.arange(length), rows].all(axis=1)
            parsed.add(which[fits], rows[fits], tpl)
            taken[which[fits]] = True
            left &= ~fits
    return _assemble(block, starts, ends, taken, parsed, first_line)


def _assemble(block: bytes, starts: np.ndarray, ends: np.ndarray, taken: np.ndarray, parsed: _Parsed,
              first_line: int) -> Block:  # fmt: skip
    lines = np.concatenate(parsed.line) if parsed.line else np.zeros(0, np.int64)
    t = np.concatenate(parsed.t) if parsed.t else np.zeros(0)
    ident = np.concatenate(parsed.ident) if parsed.ident else np.zeros(0, np.int64)
    dlc = np.concatenate(parsed.dlc) if parsed.dlc else np.zeros(0, np.int64)
    data = np.concatenate(parsed.data) if parsed.data else np.zeros((0, 8), np.uint8)
    extra_lines: list[int] = []
    extra: list[Item] = []
    for i in np.flatnonzero(~taken).tolist():  # python-can's turn
        got = _one_line(block[starts[i] : ends[i]], first_line + i)
        if got is not None:
            extra_lines.append(i)
            extra.append(got)
    # line order: the templates' rows and python-can's, merged
    at = np.empty(len(lines) + len(extra), np.int64)
    at[np.argsort(np.concatenate([lines, np.array(extra_lines, np.int64)]), kind="stable")] = np.arange(len(at))
    fast_at, extra_at = at[: len(lines)], at[len(lines) :].tolist()
    node = ident & 0x7F
    raw = (dlc == 8) & ((ident >> 7) == MsgType.RAW_SAMPLE) & (node >= NODE_MIN)
    raw_at = np.zeros(len(at), bool)
    raw_at[fast_at[raw]] = True
    fields = np.zeros((5, len(at)), np.int64)
    d = data[raw].astype(np.int64)
    fields[:, fast_at[raw]] = node[raw], d[:, 0] | d[:, 1] << 8, d[:, 2] | d[:, 3] << 8, d[:, 4] | d[:, 5] << 8, \
        d[:, 6] | d[:, 7] << 8  # fmt: skip
    times_all = np.zeros(len(at))
    times_all[fast_at] = t
    times = cast("list[float | None]", times_all.tolist())
    others: dict[int, Message | FrameError | LogSkip] = {}
    for i in np.flatnonzero(~raw).tolist():
        others[int(fast_at[i])] = decode_can(int(ident[i]), data[i, : dlc[i]].tobytes())
    skips = 0
    for pos, (when, event) in zip(extra_at, extra, strict=True):
        times[pos] = when
        others[pos] = event
        skips += isinstance(event, LogSkip)
    n, s, x, y, z = fields.tolist()
    return Block(times, raw_at, n, s, x, y, z, others, skips)


def one_line(exc: BaseException) -> str:
    """An exception as one short line (a skipped line's reason)."""
    text = str(exc) or type(exc).__name__
    return f"{type(exc).__name__}: {text.splitlines()[0][:200]}"


def _one_line(raw: bytes, number: int) -> Item | None:
    """One line through python-can's reader; None for a blank line."""
    import can  # only for the lines the templates do not take

    try:
        line = raw.decode("ascii")
    except UnicodeDecodeError:
        return None, LogSkip(f"line {number}: not text")
    if not line.strip():
        return None
    try:
        msgs = list(can.CanutilsLogReader(io.StringIO(line + "\n")))
        if not msgs:
            raise ValueError("not a candump line")
        msg = msgs[0]  # (one line holds one frame)
        return msg.timestamp, decode_can_message(msg)
    except Exception as exc:  # a corrupt line: report it, read on
        return None, LogSkip(f"line {number}: {one_line(exc)}")


def read_blocks(path: pathlib.Path, block_bytes: int = BLOCK_BYTES) -> Iterator[Block]:
    """The file, a block of whole lines at a time."""
    number = 1
    carry = b""
    with path.open("rb") as fh:
        while True:
            chunk = fh.read(block_bytes)
            if not chunk:
                break
            data = carry + chunk
            cut = data.rfind(b"\n") + 1
            if cut == 0:  # no newline yet: a line longer than a block
                carry = data
                continue
            carry = data[cut:]
            yield parse_block(data[:cut], number)
            number += data.count(b"\n", 0, cut)
    if carry:
        yield parse_block(carry, number)
