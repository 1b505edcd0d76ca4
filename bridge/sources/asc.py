"""Vector ASCII logs (.asc): the time base, written and read without python-can's quirks.

An .asc frame line carries seconds relative to the "Begin Triggerblock" line, whose date is a
wall-clock time to the millisecond, with no time zone. Theory of operation:
- **Milliseconds are three digits.** python-can's ASCWriter writes them unpadded (42 ms as
  ".42") and its ASCReader parses the field as a fraction (".42" = 420 ms), so a file whose first
  frame came in the first 100 ms of a second replayed up to 0.9 s late. AscWriter writes "042",
  as CANoe does; read_asc reads a field of one to three digits as whole milliseconds (what both
  writers meant), a longer one as a fraction of a second.
- **The zone is written down.** The wall clock is the recording machine's local time (what CANoe
  and python-can's readers show), and a comment line before the Triggerblock says its UTC offset
  (`// Triggerblock time zone UTC+05:30`). read_asc applies that offset, and reads a file without
  one as UTC: the same file gives the same times on every machine, whatever its zone. A zone
  line that does not read is reported like a mangled line.
- **A mangled line is one line.** python-can's reader stops at the first line it cannot parse;
  read_asc hands it each frame line on its own, so a bad line is reported (a LogSkip-style reason)
  and the next one read. Lines that are not frames (events, statistics, comments) are passed over
  as python-can and CANoe do.
"""

from __future__ import annotations

import datetime as dt
import io
import math
import pathlib
import re
from collections.abc import Iterator
from typing import Final

import can

_DAYS: Final = ("Mon", "Tue", "Wed", "Thu", "Fri", "Sat", "Sun")
_MONTHS: Final = ("Jan", "Feb", "Mar", "Apr", "May", "Jun", "Jul", "Aug", "Sep", "Oct", "Nov", "Dec")
#: month names python-can's reader knows too (CANoe in a German locale)
_MONTH_NUMBER: Final = {**{m.lower(): i for i, m in enumerate(_MONTHS, 1)},
                        "mär": 3, "mrz": 3, "mai": 5, "okt": 10, "dez": 12}  # fmt: skip
_DATE: Final = re.compile(
    r"(?:\w+\s+)?(?P<month>[^\W\d_]+)\s+(?P<day>\d{1,2})\s+(?P<h>\d{1,2}):(?P<m>\d{2}):(?P<s>\d{2})"
    r"(?:\.(?P<frac>\d+))?(?:\s+(?P<ampm>[AaPp][Mm]))?\s+(?P<year>\d{4})\s*$"
)
_TRIGGER: Final = re.compile(r"begin\s+triggerblock\s+(?P<date>.+)", re.IGNORECASE)
_DATE_LINE: Final = re.compile(r"date\s+(?P<date>.+)", re.IGNORECASE)
_BASE_LINE: Final = re.compile(r"base\s+(?P<base>hex|dec)\b", re.IGNORECASE)
_ZONE_LINE: Final = re.compile(r"//\s*triggerblock time zone\s+UTC(?P<sign>[+-])(?P<h>\d{2}):(?P<m>[0-5]\d)\s*$",
                               re.IGNORECASE)  # fmt: skip
_ZONE_COMMENT: Final = re.compile(r"//\s*triggerblock time zone\b", re.IGNORECASE)  # one that may not read
#: python-can's own test for a line it parses as a frame (can/io/asc.py ASC_MESSAGE_REGEX)
_FRAME_LINE: Final = re.compile(r"\d+\.\d+\s+(\d+\s+(\w+\s+(Tx|Rx)|ErrorFrame)|CANFD)", re.ASCII | re.IGNORECASE)


def format_date(when: dt.datetime) -> str:
    """CANoe's date form, English names whatever the locale, milliseconds in three digits."""
    return (f"{_DAYS[when.weekday()]} {_MONTHS[when.month - 1]} {when.day:02d} "
            f"{when:%H:%M:%S}.{when.microsecond // 1000:03d} {when.year}")  # fmt: skip


def zone_line(offset: dt.timedelta) -> str:
    minutes = round(offset.total_seconds() / 60)
    sign = "-" if minutes < 0 else "+"
    return f"// Triggerblock time zone UTC{sign}{abs(minutes) // 60:02d}:{abs(minutes) % 60:02d}"


def parse_date(text: str, zone: dt.tzinfo) -> float:
    """A Triggerblock (or `date`) line's time as a Unix timestamp; ValueError if it is not one."""
    found = _DATE.match(text.strip())
    if found is None:
        raise ValueError(f"not an .asc date: {text.strip()[:60]!r}")
    month = _MONTH_NUMBER.get(found["month"].lower())
    if month is None:
        raise ValueError(f"not a month: {found['month'][:12]!r}")
    hour = int(found["h"])
    if found["ampm"] is not None:
        hour = hour % 12 + (12 if found["ampm"].lower() == "pm" else 0)
    frac = found["frac"] or "0"
    # up to three digits are milliseconds (CANoe pads them, python-can does not); more are a fraction
    micros = int(frac) * 1000 if len(frac) <= 3 else int(frac[:6].ljust(6, "0"))
    when = dt.datetime(int(found["year"]), month, int(found["day"]), hour, int(found["m"]), int(found["s"]),
                       micros, tzinfo=zone)  # fmt: skip
    return when.timestamp()


class AscWriter(can.ASCWriter):
    """python-can's ASCWriter with the time base written exactly: the Triggerblock on the first
    frame's whole millisecond, in three digits, with its zone on the line before, and every
    offset relative to that millisecond (python-can's are relative to the exact time, so a file
    read with absolute times was up to 1 ms off). A frame earlier than its block's start (the
    clock set back) begins a new Triggerblock."""

    def _format_header_datetime(self, when: dt.datetime) -> str:  # python-can's hook for both header dates
        return format_date(when)

    def log_event(self, message: str, timestamp: float | None = None) -> None:
        if message and timestamp is not None and (not self.header_written or timestamp < self.started):
            # an offset cannot be negative (python-can's writer put such a frame down in absolute
            # seconds): a clock set back starts a new Triggerblock, which both readers follow
            if self.header_written:
                self.file.write("End TriggerBlock\n")
            self._begin(timestamp)
        super().log_event(message, timestamp)

    def _begin(self, timestamp: float) -> None:
        first = not self.header_written
        ms = math.floor(timestamp * 1000)
        if ms / 1000 > timestamp:  # timestamp * 1000 rounded up to a whole ms: the block is never after its frame
            ms -= 1
        self.started = self.last_timestamp = ms / 1000
        start = dt.datetime.fromtimestamp(ms // 1000, dt.UTC).astimezone()  # local, with its offset
        start = start.replace(microsecond=(ms % 1000) * 1000)
        offset = start.utcoffset() or dt.timedelta(0)
        self.file.write(f"{zone_line(offset)}\nBegin Triggerblock {format_date(start)}\n")
        self.header_written = True
        if first:
            super().log_event("Start of measurement")


def read_asc(path: pathlib.Path) -> Iterator[tuple[float, can.Message] | str]:
    """Every frame of an .asc file with its absolute time, or for a line python-can cannot parse
    as the frame it looks like, the reason (a string), and reading goes on."""
    zone: dt.tzinfo = dt.UTC
    start = 0.0
    base = "hex"
    with path.open("rb") as fh:
        for number, raw in enumerate(fh, 1):
            try:
                line = raw.decode("ascii").strip()
            except UnicodeDecodeError:
                yield f"line {number}: not text"
                continue
            if not line:
                continue
            try:
                if _FRAME_LINE.match(line):
                    # each line on its own reader: an exception ends that reader, not the file
                    # (the blank first line is the one its header scan consumes)
                    for msg in can.ASCReader(io.StringIO("\n" + line), base=base):
                        msg.timestamp += start
                        yield msg.timestamp, msg
                elif found := _TRIGGER.match(line):
                    start = parse_date(found["date"], zone)
                elif found := _ZONE_LINE.match(line):
                    sign = -1 if found["sign"] == "-" else 1
                    zone = dt.timezone(sign * dt.timedelta(hours=int(found["h"]), minutes=int(found["m"])))
                elif _ZONE_COMMENT.match(line):  # read as UTC in silence, it would shift every time
                    raise ValueError(f"not a time zone: {line[:60]!r} (the zone before it is kept)")
                elif found := _DATE_LINE.match(line):
                    start = parse_date(found["date"], zone)
                elif found := _BASE_LINE.match(line):
                    base = found["base"].lower()
            except Exception as exc:  # python-can raises assorted types for a mangled line
                text = str(exc).splitlines()[0][:200] if str(exc) else "?"
                yield f"line {number}: {type(exc).__name__}: {text}"
