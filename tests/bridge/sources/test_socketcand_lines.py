"""socketcand.py's LineReader, the parser both socketcand clients feed their reads to: its fast
path (one regular expression over a read of well-formed lines) gives what the line-by-line scan
gives, for any stream cut anywhere; h11-style, fed a byte at a time too."""

from __future__ import annotations

import itertools

from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.sources.socketcand import Frame, LineReader, parse_line

GOOD = [
    "< frame 185 1.000000 0011AA >",
    "< frame 7FF 12.5 >",  # no data
    "< frame 105 3.250000 0102030405060708 >",
    "< frame 185 1.0 00 11 22 >",  # a word per byte: not the fast path's, taken by the scan
    "< frame 1ABCDEF0 2.0 00 >",  # extended
    "< error 00000004 4.5 >",
    "< ok >",
    "< echo >",
]
BAD = ["< frame 185 1.0 zz >", "< frame 800 1.0 00 >", "< frame 185 nan 00 >", "junk", "< bogus >",
       "< frame 185", "<<", ">", " ", "\n", "< frame 185 1.0 001122334455667788 >", "\xff"]  # fmt: skip


class LineByLine(LineReader):
    """The reference: every read through the line-by-line scan."""

    def feed(self, data: bytes | str) -> list[Frame]:
        text = self.text + (data if isinstance(data, str) else data.decode("ascii", "replace"))
        self.text = ""
        return self._scan(text)


def _run(reader: LineReader, chunks: list[bytes]) -> tuple[list[Frame], int, str]:
    frames: list[Frame] = []
    for chunk in chunks:
        frames += reader.feed(chunk)
    return frames, reader.malformed, reader.text


@settings(max_examples=300, deadline=None)
@given(st.lists(st.sampled_from(GOOD + BAD), max_size=40), st.lists(st.integers(0, 400), max_size=8))
def test_the_fast_path_reads_as_the_scan_does(lines: list[str], cuts: list[int]) -> None:
    stream = "".join(lines).encode("utf-8")
    bounds = sorted({0, len(stream), *(c for c in cuts if c < len(stream))})
    chunks = [stream[a:b] for a, b in itertools.pairwise(bounds)]
    assert _run(LineReader(), chunks) == _run(LineByLine(), chunks)


def test_a_read_of_well_formed_lines_and_a_torn_tail() -> None:
    reader = LineReader()
    assert reader.feed(b"< frame 185 1.000000 0011 >< frame 105 2.5 >< frame 1") == [
        (0x185, 1.0, b"\x00\x11", False, False),
        (0x105, 2.5, b"", False, False),
    ]
    assert reader.text == "< frame 1" and reader.malformed == 0
    assert reader.feed(b"85 3.0 FF >") == [(0x185, 3.0, b"\xff", False, False)]
    assert reader.text == ""


def test_a_read_of_server_lines_takes_the_fast_path() -> None:
    """What a socketcand server sends is read by the one expression: the line-by-line scan sees
    only the torn tail."""
    scanned: list[str] = []

    class Watched(LineReader):
        def _scan(self, buf: str) -> list[Frame]:
            scanned.append(buf)
            return super()._scan(buf)

    reader = Watched()
    frames = reader.feed(b"< frame 181 1.000000 0300F401FE016C02 >< frame 7FF 2.5 00 >< frame 18")
    assert len(frames) == 2 and scanned == ["< frame 18"]


def test_one_byte_at_a_time() -> None:
    stream = "".join(GOOD + BAD[:5]).encode()
    whole = _run(LineReader(), [stream])
    assert _run(LineReader(), [stream[i : i + 1] for i in range(len(stream))]) == whole
    assert whole[1] == 5 and whole[2] == ""  # "junk" once, counted when the next line begins


def test_parse_line_takes_no_sign_prefix_or_separator() -> None:
    for inner in ("frame -85 1.0 00", "frame +85 1.0 00", "frame 0x5 1.0 00", "frame 185 1_0.5 00", "frame 185 1e3"):
        assert parse_line(inner) is None, inner
