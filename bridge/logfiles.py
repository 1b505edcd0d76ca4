"""Frames from recorded files: python-can logs (candump, asc, blf, csv, ...) and raw UART captures.

A source like any other, for `decode` and `replay`: it yields (timestamp or None, event) where
the event is a protocol message or a FrameError. Corrupt content is yielded as FrameError and
counted by the caller; only a file that cannot be opened at all raises UsageError.
"""

from __future__ import annotations

import pathlib
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Final

from protocol import FrameError, Message, UartDecoder, decode_can
from protocol.messages import ErrorKind

from .errors import UsageError

FORMATS: Final = ("auto", "candump", "asc", "blf", "csv", "uart")
_SUFFIX_FORMAT: Final = {".log": "candump", ".asc": "asc", ".blf": "blf", ".csv": "csv", ".bin": "uart"}
UART_CHUNK: Final = 4096  # read size for captures; the decoder takes any chunking

Event = Message | FrameError


@dataclass(frozen=True, slots=True)
class LogStop:
    """Why reading a log ended before its end (a corrupt or truncated file)."""

    reason: str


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

    readers = {"candump": can.CanutilsLogReader, "asc": can.ASCReader, "blf": can.BLFReader, "csv": can.CSVReader}
    try:
        return readers[fmt](str(path))
    except Exception as exc:  # python-can raises assorted types for unreadable headers
        raise UsageError(f"{path}: not a readable {fmt} log: {exc}") from exc


def _candump(path: pathlib.Path) -> Iterator[tuple[float | None, Event | LogStop]]:
    """candump -L lines. The common line (an 11-bit data frame) is parsed here, three times as
    fast as python-can's CanutilsLogReader; any other line (extended, remote, FD, error frames)
    goes through that reader, so both read every line alike (tests/bridge/test_replay.py)."""
    import io

    import can

    with path.open() as fh:
        for number, line in enumerate(fh, 1):
            parts = line.split()
            if not parts:
                continue
            try:
                if 3 <= len(parts) <= 4:
                    can_id, sep, data = parts[2].partition("#")
                    if sep and len(can_id) <= 3 and data[:1] not in ("#", "r", "R") and len(data) % 2 == 0:
                        yield float(parts[0][1:-1]), decode_can(int(can_id, 16), bytes.fromhex(data))
                        continue
                for msg in can.CanutilsLogReader(io.StringIO(line)):
                    yield msg.timestamp, decode_can(msg.arbitration_id, msg.data, is_extended_id=msg.is_extended_id,
                                                    is_remote_frame=msg.is_remote_frame,
                                                    is_error_frame=msg.is_error_frame)  # fmt: skip
            except Exception as exc:  # a corrupt line: report it, keep what was read
                yield None, LogStop(f"line {number}: {type(exc).__name__}: {exc}")
                return


def read_frames(path: pathlib.Path, fmt: str = "auto") -> Iterator[tuple[float | None, Event | LogStop]]:
    """Every frame in the file, decoded; a final LogStop if the file is corrupt past some point."""
    fmt = resolve_format(path, fmt)
    _check_readable(path)
    if fmt == "uart":
        decoder = UartDecoder()
        with path.open("rb") as fh:
            while chunk := fh.read(UART_CHUNK):
                for event in decoder.feed(chunk):
                    yield None, event
        if decoder.buffered:
            yield None, FrameError(ErrorKind.LENGTH, f"{decoder.buffered} bytes after the last delimiter")
        return
    if fmt == "candump":
        yield from _candump(path)
        return
    reader = _can_reader(path, fmt)
    try:
        for msg in reader:
            event = decode_can(
                msg.arbitration_id,
                msg.data,
                is_extended_id=msg.is_extended_id,
                is_remote_frame=msg.is_remote_frame,
                is_error_frame=msg.is_error_frame,
            )
            yield msg.timestamp, event
    except Exception as exc:  # a corrupt line or block: report it, keep what was read
        yield None, LogStop(f"{type(exc).__name__}: {exc}")
    finally:
        stop = getattr(reader, "stop", None)
        if stop is not None:
            stop()
