"""slcan.py's SlcanReader, the loop reader's parser, held to python-can's slcan interface reading
the same bytes: python-can's own `slcanBus` on pyserial's `loop://` (what is written is read
back), one `_recv_internal` per line. For any sequence of lines (frames of every kind, with and
without the adapter's timestamp, replies, malformed and garbage lines) cut anywhere:

- the frames ours returns are python-can's frames from the lines written exactly as python-can
  would write that frame (its `send`'s format, hex in either case, optionally a 4-digit
  timestamp), in order and field for field;
- every other line python-can either raised on or took by ignoring part of it, and ours counted
  it in `malformed` (replies excepted: neither reader counts or returns them).

Also: the fast path (one regular expression per read) is what reads the simulator's stream, and
an over-long line or a non-ASCII byte costs one count and no frame after it.
"""

from __future__ import annotations

import itertools
from typing import Any

import can
import pytest
from can.interfaces.slcan import slcanBus
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.sources.slcan import LINE_MAX, SlcanFrame, SlcanReader, open_commands, send_line

REPLIES = [b"", b"z", b"Z", b"V1013", b"NA123", b"F00", b"vSTM32"]
HEX = "0123456789ABCDEFabcdef"


FD_SIZES = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


@st.composite
def frame_lines(draw: Any) -> bytes:
    """A frame line as an adapter writes it: any kind, any identifier its digits hold, optionally
    the adapter's timestamp."""
    kind = draw(st.sampled_from("tttttTxrRdDbB"))
    digits = 3 if kind in "trdb" else 8
    can_id = draw(st.integers(0, 16**digits - 1))
    stamp = draw(st.sampled_from(["", "", "1A2F", "ffff"]))
    if kind in "tTx":
        data = draw(st.binary(max_size=8))
        body = f"{len(data)}{data.hex()}"
    elif kind in "rR":
        body = str(draw(st.integers(0, 8)))
    else:
        code = draw(st.integers(0, 15))
        body = f"{code:X}{bytes(range(FD_SIZES[code])).hex()}"
    return f"{kind}{can_id:0{digits}X}{body}{stamp}".encode()


garbage = st.text(st.sampled_from(HEX + "tTrRdDbBxXO +-_\n\t"), max_size=30).map(str.encode)


@st.composite
def mutated(draw: Any) -> bytes:
    line = bytearray(draw(frame_lines()))
    at = draw(st.integers(0, len(line)))
    how = draw(st.sampled_from(["cut", "insert", "replace"]))
    char = draw(st.sampled_from(list(b"0Fz +_g\n")))
    if how == "cut":
        del line[at:]
    elif how == "insert":
        line.insert(at, char)
    elif at < len(line):
        line[at] = char
    return bytes(line)


lines = st.lists(st.tuples(frame_lines() | mutated() | garbage | st.sampled_from(REPLIES), st.sampled_from([b"\r"] * 5
                                                                                                        + [b"\a"])),
                 max_size=25)  # fmt: skip


def _python_can(bus: slcanBus, written: list[tuple[bytes, bytes]]) -> list[can.Message | Exception | None]:
    """python-can's slcanBus on loop://, one line at a time: what it made of each line."""
    bus.serialPortOrig.write(b"".join(line + end for line, end in written))
    out: list[can.Message | Exception | None] = []
    for _ in written:
        try:
            out.append(bus._recv_internal(0)[0])  # noqa: SLF001  (a line's own outcome, no filters or retries)
        except Exception as exc:  # python-can raises what int() or fromhex raise
            out.append(exc)
    return out


def _canonical(msg: can.Message, line: bytes) -> bool:
    """Whether `line` is `msg` as python-can's slcanBus.send writes it (hex in either case), or
    that followed by a 4-digit timestamp, and `msg` has the data its length says."""
    sent: list[bytes] = []

    class Capture(slcanBus):
        def __init__(self) -> None:  # (no port: send only formats and calls _write)
            pass

        def _write(self, string: str) -> None:
            sent.append(string.encode())

    Capture.serialPortOrig = type("Port", (), {"write_timeout": None})()  # type: ignore[attr-defined]
    Capture().send(msg)
    want, got = sent[0][1:].upper(), line[1:].upper()
    stamped = len(got) == len(want) + 4 and got.startswith(want) and all(c in b"0123456789ABCDEF" for c in got[-4:])
    whole = msg.is_remote_frame or len(msg.data) == msg.dlc  # python-can takes "t0001" as 1 byte long, with none
    kind = b"T" if line[:1] == b"x" else line[:1]  # CANDapter's extended frame, written back as T
    return kind == sent[0][:1] and (got == want or stamped) and whole


def _as_frame(msg: can.Message) -> SlcanFrame:
    fd = 2 if msg.bitrate_switch else 1 if msg.is_fd else 0
    return (msg.arbitration_id, bytes(msg.data), msg.is_extended_id, msg.is_remote_frame, msg.dlc, fd)


@pytest.fixture(scope="module")
def bus() -> Any:
    b = slcanBus("loop://", sleep_after_open=0)
    assert b._recv_internal(0)[0] is None  # noqa: SLF001  (its own "O\r", read back)
    yield b
    b.shutdown()


@settings(max_examples=100, deadline=None)
@given(written=lines, cuts=st.lists(st.integers(0, 600), max_size=6))
def test_frames_are_python_cans_from_the_lines_it_would_write(bus: Any, written: list[tuple[bytes, bytes]],
                                                              cuts: list[int]) -> None:  # fmt: skip
    theirs = _python_can(bus, written)
    stream = b"".join(line + end for line, end in written)
    bounds = sorted({0, len(stream), *(c for c in cuts if c < len(stream))})
    reader = SlcanReader()
    ours: list[SlcanFrame] = []
    for a, b in itertools.pairwise(bounds):
        ours += reader.feed(stream[a:b])
    expected = [_as_frame(m) for (line, _), m in zip(written, theirs, strict=True)
                if isinstance(m, can.Message) and _canonical(m, line)]  # fmt: skip
    assert ours == expected
    taken_or_reply = sum(
        1 for (line, _), m in zip(written, theirs, strict=True)
        if (isinstance(m, can.Message) and _canonical(m, line)) or line[:1] in (b"", *(r[:1] for r in REPLIES[1:]))
    )  # fmt: skip
    assert reader.malformed == len(written) - taken_or_reply
    assert reader.held == b""


def test_the_simulators_stream_takes_the_fast_path() -> None:
    stream = b"".join(send_line(0x80 | n, bytes([n, 1, 2, 3, 4, 5, 6, 7])) for n in range(1, 9)) + b"t0850\r"
    fast = SlcanReader()._fast  # noqa: SLF001  (equal results alone could not show which path read)
    assert fast(stream) is not None
    assert fast(stream + b"t08500001\r") is not None  # with the adapter's timestamp
    assert fast(stream + b"z\r") is None  # anything else: line by line


def test_an_over_long_line_is_counted_once_and_the_next_line_is_read() -> None:
    reader = SlcanReader()
    frames: list[SlcanFrame] = []
    for _ in range(40):  # 40 x 100 bytes without an end, in reads
        frames += reader.feed(b"t1" * 50)
    frames += reader.feed(b"\rt0851AA\r")
    assert frames == [(0x085, b"\xaa", False, False, 1, 0)]
    assert reader.malformed == 1 and len(reader.held) <= LINE_MAX


def test_a_byte_that_is_not_ascii_costs_one_line() -> None:
    """python-can's slcanBus keeps a line that is not UTF-8 in its buffer (its decode raises before
    the clear), so every later line fails too until the bus is reopened; here it is one count."""
    reader = SlcanReader()
    assert reader.feed(b"t08\xff1AA\rt0851BB\r") == [(0x085, b"\xbb", False, False, 1, 0)]
    assert reader.malformed == 1


@pytest.mark.filterwarnings("ignore:The 'btr' argument is deprecated:DeprecationWarning")  # (python-can 4.5+)
def test_open_commands_are_python_cans() -> None:
    """The bytes python-can's slcanBus writes when it opens, for each way of giving a bit rate."""
    for kwargs in ({}, {"bitrate": 500000}, {"btr": "031C"}, {"listen_only": True}, {"bitrate": 125000,
                                                                                       "listen_only": True}):  # fmt: skip
        b = slcanBus("loop://", sleep_after_open=0, **kwargs)
        try:
            written = b.serialPortOrig.read(b.serialPortOrig.in_waiting)
        finally:
            b.shutdown()
        assert open_commands(bitrate=kwargs.get("bitrate"), btr=kwargs.get("btr"),  # type: ignore[arg-type]
                             listen_only=bool(kwargs.get("listen_only"))) == written, kwargs  # fmt: skip
    with pytest.raises(ValueError, match="Invalid bitrate"):
        open_commands(bitrate=12345, btr=None, listen_only=False)
