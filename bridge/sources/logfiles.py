"""Frames from recorded files: python-can logs (candump, asc, blf, csv, ...) and raw UART captures.

A source like any other, for `decode` and `replay`: it yields (timestamp or None, event) where
the event is a protocol message or a FrameError. Corrupt content is yielded and counted by the
caller: a frame that does not decode as a FrameError, a line of a line-oriented log (candump,
csv, asc) that is not a frame as a LogSkip (read on), a broken block of a binary log as a final
LogStop (what was read stays). A file that cannot be opened, or in which nothing reads as a frame
(not a log at all), raises UsageError: one line, exit 2. .asc files are read with absolute
timestamps, whatever the machine's time zone (bridge/sources/asc.py).
"""

from __future__ import annotations

import contextlib
import pathlib
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Final

from protocol import FrameError, Message, RawSample, UartDecoder, decode_can, decode_can_message
from protocol.messages import ErrorKind

from ..errors import UsageError
from .candump import Block, LogSkip, read_blocks
from .candump import one_line as _one_line

FORMATS: Final = ("auto", "candump", "asc", "blf", "csv", "uart")
_SUFFIX_FORMAT: Final = {".log": "candump", ".asc": "asc", ".blf": "blf", ".csv": "csv", ".bin": "uart"}
UART_CHUNK: Final = 4096  # read size for captures; the decoder takes any chunking
BLOCK_FRAMES: Final = 4096  # Frames.blocks: frames per block of the formats read one by one

Event = Message | FrameError


@dataclass(frozen=True, slots=True)
class LogStop:
    """Why reading a log ended before its end (a corrupt or truncated file)."""

    reason: str


#: A file whose first this many lines are all unreadable, with no frame among them, is not a log.
NOT_A_LOG_LINES: Final = 16

Read = tuple[float | None, Event | LogStop | LogSkip]
_STANDIN: Final = RawSample(1, 0, 0, 0, 0)  # a RAW_SAMPLE of a block, for _NotALog (it only counts frames)


def resolve_format(path: pathlib.Path, fmt: str) -> str:
    if fmt not in FORMATS:
        raise UsageError(f"unknown format {fmt!r} (choose from {', '.join(FORMATS)})")
    if fmt != "auto":
        return fmt
    found = _SUFFIX_FORMAT.get(path.suffix.lower())
    if found is None:
        known = ", ".join(sorted(_SUFFIX_FORMAT))
        raise UsageError(f"{path}: cannot tell the format from the suffix (known: {known}); pass --format")
    return found


def _check_readable(path: pathlib.Path) -> None:
    try:
        with path.open("rb"):
            pass
    except FileNotFoundError:
        raise UsageError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise UsageError(f"{path}: is a directory") from None
    except OSError as exc:
        raise UsageError(f"{path}: cannot read: {exc.strerror}") from exc


def _can_reader(path: pathlib.Path, fmt: str):  # type: ignore[no-untyped-def]
    import can  # imported here: `decode` of a UART capture needs no python-can

    try:
        return can.BLFReader(str(path))
    except Exception as exc:  # python-can raises assorted types for unreadable headers
        raise UsageError(f"{path}: not a readable {fmt} log: {_one_line(exc)}") from None


def _lines(path: pathlib.Path, header: int = 0) -> Iterator[tuple[int, str | None]]:
    """(line number, text) of each non-empty line; text None for a line that is not ASCII."""
    with path.open("rb") as fh:
        for number, raw in enumerate(fh, 1):
            if number <= header:
                continue
            try:
                line = raw.decode("ascii")
            except UnicodeDecodeError:
                yield number, None
                continue
            if line.strip():
                yield number, line


def _candump(path: pathlib.Path) -> Iterator[Read]:
    """candump -L lines, read in blocks by candump.py (numpy over the common lines, python-can's
    CanutilsLogReader for every other one: both read every line alike). A line neither reads is
    skipped (a LogSkip), like a torn last line after a crash."""
    for block in read_blocks(path):
        yield from block.items()


def _csv(path: pathlib.Path) -> Iterator[Read]:
    """python-can's CSV format (its CSVWriter's columns), read as its CSVReader does, line by line
    so that a bad line is skipped rather than ending the file."""
    from base64 import b64decode

    for number, line in _lines(path, header=1):
        if line is None:
            yield None, LogSkip(f"line {number}: not text")
            continue
        try:
            timestamp, arbitration_id, extended, remote, error, dlc, data = line.strip().split(",")
            int(dlc)
            yield float(timestamp), decode_can(int(arbitration_id, 16), b64decode(data, validate=True),
                                               is_extended_id=extended == "1", is_remote_frame=remote == "1",
                                               is_error_frame=error == "1")  # fmt: skip
        except Exception as exc:
            yield None, LogSkip(f"line {number}: {_one_line(exc)}")


def _asc(path: pathlib.Path) -> Iterator[Read]:
    from .asc import read_asc  # imports python-can: `decode` of a UART capture needs none

    for item in read_asc(path):
        if isinstance(item, str):
            yield None, LogSkip(item)
            continue
        t, msg = item
        yield t, decode_can_message(msg)


def _python_can(path: pathlib.Path, fmt: str) -> Iterator[Read]:
    reader = _can_reader(path, fmt)
    try:
        for msg in reader:
            yield msg.timestamp, decode_can_message(msg)
    except Exception as exc:  # a corrupt line or block: report it, keep what was read
        yield None, LogStop(_one_line(exc))
    finally:
        stop = getattr(reader, "stop", None)
        if stop is not None:
            with contextlib.suppress(Exception):
                stop()


def _uart(path: pathlib.Path) -> Iterator[Read]:
    decoder = UartDecoder()
    with path.open("rb") as fh:
        while chunk := fh.read(UART_CHUNK):
            for event in decoder.feed(chunk):
                yield None, event
    if decoder.buffered:
        yield None, FrameError(ErrorKind.LENGTH, f"{decoder.buffered} bytes after the last delimiter")


class _NotALog:
    """The rule that tells a file that is not a log at all: its first NOT_A_LOG_LINES items are
    all unreadable with no frame among them, or it ends (or stops) before any frame."""

    def __init__(self, path: pathlib.Path, fmt: str) -> None:
        self.path, self.fmt = path, fmt
        self.frames = self.junk = 0

    def see(self, event: Event | LogStop | LogSkip) -> None:
        if isinstance(event, (LogSkip, LogStop)) or (self.fmt == "uart" and isinstance(event, FrameError)):
            self.junk += 1
            if not self.frames and (self.junk >= NOT_A_LOG_LINES or isinstance(event, LogStop)):
                raise UsageError(f"{self.path}: not {_a(self.fmt)} file: {_what(event)}")
        else:
            self.frames += 1

    def end(self) -> None:
        if self.junk and not self.frames:
            raise UsageError(f"{self.path}: not {_a(self.fmt)} file: nothing in it reads as a frame")


def _reader(path: pathlib.Path, fmt: str) -> tuple[str, Iterator[Read]]:
    fmt = resolve_format(path, fmt)
    _check_readable(path)
    readers = {"uart": _uart, "candump": _candump, "csv": _csv, "asc": _asc}
    return fmt, readers[fmt](path) if fmt in readers else _python_can(path, fmt)


def read_frames(path: pathlib.Path, fmt: str = "auto") -> Iterator[Read]:
    """Every frame in the file, decoded; LogSkip for a skipped line, a final LogStop if the file is
    corrupt past some point. A file in which nothing reads (no frame, only junk) raises UsageError."""
    fmt, inner = _reader(path, fmt)
    rule = _NotALog(path, fmt)
    for t, event in inner:
        rule.see(event)
        yield t, event
    rule.end()


@dataclass
class Frames:
    """read_frames for a caller that only wants the frames: iterating yields (t, frame or
    FrameError); skipped lines are counted in `skipped`, and `stop` holds the LogStop that ended
    the file early, if one did (decode and replay both read logs this way)."""

    path: pathlib.Path
    fmt: str = "auto"
    skipped: int = 0
    stop: LogStop | None = None

    def __iter__(self) -> Iterator[tuple[float | None, Event]]:
        for t, event in read_frames(self.path, self.fmt):
            if isinstance(event, LogStop):
                self.stop = event
                return
            if isinstance(event, LogSkip):
                self.skipped += 1
                continue
            yield t, event

    def blocks(self) -> Iterator[Block]:
        """The same frames a block at a time (candump.Block: RAW_SAMPLEs as fields, no object
        each); a block's LogSkips are counted in `skipped` and stay in it (the caller passes them)."""
        fmt = resolve_format(self.path, self.fmt)
        if fmt != "candump":
            items: list[tuple[float | None, Event | LogSkip]] = []
            for t, event in self:
                items.append((t, event))
                if len(items) == BLOCK_FRAMES:
                    yield Block.of_items(items)
                    items = []
            if items:
                yield Block.of_items(items)
            return
        _check_readable(self.path)
        rule = _NotALog(self.path, fmt)
        for block in read_blocks(self.path):
            if not rule.frames:  # until the first frame, item by item: is it a log at all?
                for i in range(len(block)):
                    rule.see(_STANDIN if block.raw[i] else block.others[i])
                    if rule.frames:
                        break
            self.skipped += block.skips
            yield block
        rule.end()


def _a(fmt: str) -> str:
    """The format's name with its article, as it is read aloud: an asc, a blf, a candump, a uart."""
    return f"an {fmt}" if fmt == "asc" else f"a {fmt}"


def _what(event: Message | FrameError | LogSkip | LogStop) -> str:
    if isinstance(event, (LogSkip, LogStop)):
        return event.reason
    if isinstance(event, FrameError):
        return f"{event.kind.value}: {event.detail}"
    return "?"
