"""The bulk candump reader (bridge/sources/candump.py) reads every line as python-can does.

The reference is python-can's CanutilsLogReader on each line alone, its messages through
protocol.decode_can_message: the same time to the bit, the same event, and a skip (with its line
number) wherever python-can raises. Lines are generated in the common shape and in every odd one
(extended ids, remote, error and CAN FD frames, comments, blank lines, CRLF, torn lines, long
timestamps, other bytes), several of a length so that the templates take some rows and not others.
"""

from __future__ import annotations

import io
import pathlib
import tempfile
from typing import Any

import can
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.sources.candump import LogSkip, parse_block, read_blocks
from bridge.sources.logfiles import Frames
from protocol import decode_can_message

HEX = "0123456789abcdefABCDEF"


def _reference(data: bytes) -> list[tuple[Any, Any]]:
    out: list[tuple[Any, Any]] = []
    lines = data.split(b"\n")
    if lines and lines[-1] == b"":
        lines.pop()
    for number, raw in enumerate(lines, 1):
        try:
            line = raw.decode("ascii")
        except UnicodeDecodeError:
            out.append((None, ("skip", number)))
            continue
        if not line.strip():
            continue
        try:
            msgs = list(can.CanutilsLogReader(io.StringIO(line + "\n")))
            assert len(msgs) == 1
        except Exception:
            out.append((None, ("skip", number)))
            continue
        out.append((msgs[0].timestamp.hex(), decode_can_message(msgs[0])))
    return out


def _ours(items: Any) -> list[tuple[Any, Any]]:
    out: list[tuple[Any, Any]] = []
    for t, event in items:
        if isinstance(event, LogSkip):
            out.append((None, ("skip", int(event.reason.split()[1].rstrip(":")))))
        else:
            out.append((t.hex(), event))
    return out


hexes = st.text(HEX, min_size=1, max_size=1)


@st.composite
def frame_line(draw: st.DrawFn) -> bytes:
    whole = draw(st.integers(0, 10 ** draw(st.integers(1, 12)) - 1))
    digits = draw(st.sampled_from([6, 6, 6, 0, 1, 3, 9]))
    frac = draw(st.integers(0, 10**digits - 1)) if digits else 0
    stamp = f"({whole}.{frac:0{digits}d})" if digits else draw(st.sampled_from([f"({whole})", f"({whole}.)"]))
    channel = draw(st.sampled_from(["vcan0", "can1", "3", "can10", "v#c(an)"]))
    id_len = draw(st.sampled_from([3, 3, 3, 3, 8, 2, 1, 4]))
    ident = "".join(draw(st.lists(hexes, min_size=id_len, max_size=id_len)))
    if id_len == 8 and draw(st.booleans()):
        ident = "200000" + draw(st.sampled_from(["80", "81", "00"]))  # error frames (CAN_ERR_FLAG | BUSERROR)
    kind = draw(st.sampled_from(["data"] * 6 + ["odd", "remote", "fd", "empty"]))
    payload = "".join(draw(st.lists(hexes, min_size=0, max_size=16)))
    if kind == "data":
        payload = payload[: len(payload) // 2 * 2]
    elif kind == "remote":
        payload = draw(st.sampled_from(["R", "r", "R8", "R0"]))
    elif kind == "fd":
        payload = "#" + draw(st.sampled_from(["0", "1", "3"])) + payload[: len(payload) // 2 * 2]
    elif kind == "empty":
        payload = ""
    flag = draw(st.sampled_from(["", " R", " T", " r", " t", " X", "  R"]))
    end = draw(st.sampled_from(["\n", "\n", "\r\n", " \n"]))
    return f"{stamp} {channel} {ident}#{payload}{flag}{end}".encode()


odd_line = st.one_of(
    st.sampled_from(
        [
            b"\n",
            b"   \n",
            b"\r\n",
            b"# a comment\n",
            b"(1.0) vcan0\n",
            b"(1.000000) vcan0 123#\n",
            b"(1.000000) vcan0 123#11 R extra\n",
            b"\xff\xfe junk\n",
        ]
    ),
    st.binary(max_size=60).map(lambda b: b.replace(b"\n", b"") + b"\n"),
)
common = b"(1700000000.000000) vcan0 185#0100A41F5E20A42C R\n"


@settings(max_examples=150, deadline=None)
@given(lines=st.lists(st.one_of(frame_line(), frame_line(), odd_line, st.just(common)), min_size=1, max_size=40),
       torn=st.booleans(), block=st.integers(16, 400))  # fmt: skip
def test_reads_like_python_can(lines: list[bytes], torn: bool, block: int) -> None:
    data = b"".join(lines)
    if torn:
        data = data[:-1]  # a last line without its newline
    expected = _reference(data)
    assert _ours(parse_block(data).items()) == expected
    with tempfile.TemporaryDirectory() as tmp:  # the same cut into blocks at other places
        path = pathlib.Path(tmp) / "x.log"
        path.write_bytes(data)
        assert _ours(item for b in read_blocks(path, block) for item in b.items()) == expected


def test_the_common_lines_take_the_template(tmp_path: pathlib.Path) -> None:
    """A simulator's log: every frame parsed by the templates (no line for python-can), and the
    blocks the replay reads give the same frames as the frame-by-frame reader."""
    lines = [
        f"(1700000000.{i:06d}) vcan0 {0x180 + 1 + i % 3:03X}#{i & 0xFF:02X}00A41F5E20A42C R\n" for i in range(5000)
    ]
    lines[100] = "(1700000000.100000) vcan0 105#01011003803E0000 R\n"  # a STATUS
    lines[200] = "(1700000000.200000) vcan0 00000185#0200A41F5E20A42C R\n"  # extended: python-can's
    data = "".join(lines).encode()
    block = parse_block(data)
    assert int(block.raw.sum()) == 4998 and sorted(block.others) == [100, 200]
    assert _ours(block.items()) == _reference(data)
    path = tmp_path / "sim.log"
    path.write_bytes(data)
    frames = Frames(path)
    assert [(t, e) for b in frames.blocks() for t, e in b.items()] == list(Frames(path))
