"""The CAN source against socketcand peers it does not control, over real loopback TCP: a server
that sends lines that are not frames, servers that accept a connection and never answer, one
that hangs up.

Each test runs over both readers of `interface = "socketcand"` (the `reader` fixture): the
client on the event loop (bridge/sources/socketcand_loop.py, the default) and socketcand.py's
python-can bus read by python-can's Notifier thread (`options.reader = "notifier"`). The source
runs in this process (its `run()` in the test's loop) so that the threads and descriptors it
holds can be counted; the peers are small asyncio servers speaking socketcand's ASCII protocol,
hostile where the test says so.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import socket
import threading
import time
from collections.abc import AsyncIterator, Awaitable, Callable

import pytest

from bridge.backoff import Backoff
from bridge.buffer import DropOldest
from bridge.config import SourceConfig
from bridge.errors import SourceError
from bridge.sources import Item, base, make_source, socketcand
from bridge.sources import can as can_source
from bridge.sources.can import CanSource
from bridge.sources.socketcand_loop import SocketcandSource
from device_sim.transports import socketcand_frame
from protocol import Command, FrameError, Mode, Opcode, RawSample, Status, StatusFlag, encode_can
from tests.support import ThreadedSocketcandPeer, source_running, until

Session = Callable[[asyncio.StreamReader, asyncio.StreamWriter], Awaitable[None]]


@contextlib.asynccontextmanager
async def server(session: Session) -> AsyncIterator[int]:
    """A loopback TCP server running `session` for each client; yields its port."""
    tasks: set[asyncio.Task[None]] = set()

    async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        tasks.add(asyncio.current_task())  # type: ignore[arg-type]
        try:
            await session(reader, writer)
        except (ConnectionError, asyncio.IncompleteReadError):
            pass
        finally:
            writer.close()

    srv = await asyncio.start_server(serve, "127.0.0.1", 0)
    try:
        yield srv.sockets[0].getsockname()[1]
    finally:
        srv.close()
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)


async def handshake(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
    writer.write(b"< hi >")
    await writer.drain()
    await reader.readuntil(b">")  # < open vcan0 >
    writer.write(b"< ok >")
    await writer.drain()
    await reader.readuntil(b">")  # < rawmode >
    writer.write(b"< ok >")
    await writer.drain()


@pytest.fixture(params=["loop", "notifier"])
def reader(request: pytest.FixtureRequest) -> str:
    return str(request.param)


def source(port: int, out: DropOldest[Item], reader: str = "loop") -> CanSource:
    config = SourceConfig(type="can", name="hostile", interface="socketcand", channel="vcan0",
                          options=(("host", "127.0.0.1"), ("port", port), ("reader", reader)))  # fmt: skip
    src = make_source(config, out)
    assert isinstance(src, CanSource) and isinstance(src, SocketcandSource) == (reader == "loop")
    # what `accelbridge run` logs for the source says which reader it got
    assert ("read on the event loop" in src.describe()) == (reader == "loop"), src.describe()
    return src


def line(msg: Status | RawSample, t: float = 1.0) -> str:
    return socketcand_frame(t, *encode_can(msg))


COMMAND = Command(node=5, opcode=Opcode.SET_PERIOD, arg=2000)
STATUS = Status(node=5, version=1, mode=Mode.RAW, oversample=1, flags=StatusFlag.STREAMING, period_us=10000)
#: lines a socketcand peer might send that are not frames, each to be skipped and counted once
NOT_FRAMES = [
    "< frame 185 1.0 zz >",  # data not hex
    "< frame XYZ 1.0 00 >",  # identifier not hex
    "< frame 185 nan 0011 >",  # no time
    "< frame 185 1.0 001122334455667788 >",  # 9 bytes on classic CAN
    "< frame 800 1.0 00 >",  # an 11-bit identifier past 0x7FF
    "< frame -85 1.0 00 >",  # a sign: Python's int() reads it (as -0x85)
    "< frame +85 1.0 00 >",
    "< frame 0x5 1.0 00 >",
    "< frame 185 1_0.5 00 >",  # float() reads digit separators
    "< frame 185 >",  # torn short
    "< bogus words >",
    "stray text between lines",
    "< frame 185 1.0 00 < frame",  # torn by the next line's '<'
]


async def test_lines_that_are_not_frames_are_skipped_and_counted(reader: str) -> None:
    """Every valid frame around them arrives, on one connection: nothing reopens."""
    samples = [RawSample(node=5, seq=i, x=512 + i, y=512, z=612) for i in range(60)]
    good = [line(STATUS)] + [line(s, 1.0 + i / 100) for i, s in enumerate(samples)]
    stream = []
    for i, text in enumerate(good):
        stream.append(text)
        if i % 4 == 1 and i // 4 < len(NOT_FRAMES):
            stream.append(NOT_FRAMES[i // 4])
    assert sum(t in NOT_FRAMES for t in stream) == len(NOT_FRAMES)

    async def session(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        await handshake(reader, writer)
        await asyncio.sleep(0.05)  # python-can's client compared its last reply whole
        for text in stream:  # one segment per line, then the whole stream in one
            writer.write(text.encode())
            await writer.drain()
            await asyncio.sleep(0.002)
        writer.write("".join(stream).encode())
        await writer.drain()
        await asyncio.sleep(60)

    out: DropOldest[Item] = DropOldest(10_000)
    async with server(session) as port:
        src = source(port, out, reader)
        async with source_running(src):
            await until(lambda: len(out) >= 2 * len(good) or src.counters["failures"] > 0, 30,
                        "every frame, or a failure")  # fmt: skip
            await until(lambda: src.counters["malformed_lines"] >= 2 * len(NOT_FRAMES)
                        or src.counters["failures"] > 0, 30, "every line counted")  # fmt: skip
    events = [event for _, _, event in out.take(len(out))]
    assert src.counters["failures"] == 0 and src.counters["connects"] == 1, dict(src.counters)
    assert not any(isinstance(e, FrameError) for e in events)
    assert events == ([STATUS, *samples] * 2)
    assert src.counters["malformed_lines"] == 2 * len(NOT_FRAMES), dict(src.counters)


def _threads() -> int:
    return threading.active_count()


def _fds() -> int:
    return len(os.listdir("/proc/self/fd"))


# hostile peers; each reads until the client hangs up, so that its end of a connection closes
# when the source's does and the descriptors counted are the source's


async def _silent(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
    await reader.read()


async def _hi_only(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
    writer.write(b"< hi >")
    await writer.drain()
    await reader.read()


async def _no_rawmode(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
    writer.write(b"< hi >")
    await writer.drain()
    await reader.readuntil(b">")
    writer.write(b"< ok >")
    await writer.drain()
    await reader.read()


async def _babble(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
    while not reader.at_eof():  # never a '>'
        writer.write(b"<" + b"x" * 1000)
        await writer.drain()
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(0.01):
                await reader.read(4096)


@pytest.mark.parametrize("session", [_silent, _hi_only, _no_rawmode, _babble],
                         ids=["silent", "hi-only", "no-rawmode", "babbles"])  # fmt: skip
async def test_a_peer_that_never_answers_holds_nothing(
    monkeypatch: pytest.MonkeyPatch, session: Session, reader: str
) -> None:
    """Retrying against it, the source holds at most one socket (and python-can's path one opening
    thread; the loop's none); once it stops, every thread and descriptor it took is given back,
    while the peer is still there."""
    # short deadlines so that several retries fit in the test; the source's open timeout stays
    # longer than the bus's own deadline, as in the shipped constants
    monkeypatch.setattr(socketcand, "OPEN_DEADLINE_S", 0.3)
    monkeypatch.setattr(base, "OPEN_TIMEOUT_S", 0.6)
    monkeypatch.setattr(base, "Backoff", lambda: Backoff(initial_s=0.05, max_s=0.1))
    await asyncio.to_thread(lambda: None)  # asyncio's executor thread (the source closes in it) exists
    async with server(session) as port:
        threads, fds = _threads(), _fds()
        src = source(port, DropOldest(16), reader)
        most_threads = most_fds = 0
        async with source_running(src):
            while src.counters["failures"] < 6:
                most_threads, most_fds = max(most_threads, _threads() - threads), max(most_fds, _fds() - fds)
                await asyncio.sleep(0.02)
        assert src.counters["connects"] == 0
        # one opening thread; its socket and the peer's end of it (and one more of each while the
        # peer has yet to see the last close)
        assert most_threads <= (1 if reader == "notifier" else 0), most_threads
        assert most_fds <= 4, most_fds
        deadline = time.monotonic() + 20
        while (_threads() > threads or _fds() > fds) and time.monotonic() < deadline:
            await asyncio.sleep(0.05)  # the opening thread ends within the bus's deadline
        assert _threads() <= threads, "the opening thread never ended"
        assert _fds() <= fds, "a socket is still open"


async def test_drops_between_the_notifier_thread_and_the_loop_are_counted(monkeypatch: pytest.MonkeyPatch) -> None:
    """A loop too busy to drain the Notifier's buffer: what it drops is `thread_dropped`, live
    (while the bus is open, not only when it closes), and with the frames that got through it is
    every frame sent; the frames kept are the newest."""
    held = 8
    monkeypatch.setattr(can_source, "THREAD_BUFFER", held)
    sent = 300
    burst = "".join(line(RawSample(node=5, seq=i, x=1, y=2, z=3), 1.0 + i / 1000) for i in range(sent))
    peer = ThreadedSocketcandPeer(burst.encode())
    out: DropOldest[Item] = DropOldest(10_000)
    src = source(peer.port, out, "notifier")
    try:
        async with source_running(src):
            await until(lambda: src.connected, 20, "connected")
            feeder = src._feeder  # noqa: SLF001 (the buffer under test)
            assert feeder is not None
            peer.go.set()
            # this loop does not run until the thread's buffer has overflowed by all but `held`
            blocked_until = time.monotonic() + 30
            while feeder.dropped < sent - held and time.monotonic() < blocked_until:
                time.sleep(0.01)
            await until(lambda: src.counters["frames"] + src.counters["thread_dropped"] >= sent, 20, "all counted")
            assert src.connected
    finally:
        peer.close()
    assert src.counters["thread_dropped"] == sent - held, dict(src.counters)
    assert src.counters["frames"] == held == len(out)
    assert [e.seq for _, _, e in out.take(held)] == list(range(sent - held, sent))  # type: ignore[union-attr]


async def test_a_link_failing_the_same_way_is_logged_once_then_with_a_count(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture, reader: str
) -> None:
    """Nothing listening (a simulator that has ended): the first refusal is a warning, the
    retries are counted and said again once every FAILURE_REPEAT_S, not on every retry."""
    monkeypatch.setattr(base, "Backoff", lambda: Backoff(initial_s=0.02, max_s=0.04))
    listener = socket.create_server(("127.0.0.1", 0))
    port = listener.getsockname()[1]
    listener.close()  # nothing listens there now
    src = source(port, DropOldest(16), reader)
    caplog.set_level(logging.WARNING, logger="accelbridge.source")
    async with source_running(src):
        await until(lambda: src.counters["failures"] >= 8, 30, "eight failures")
        warned = [r for r in caplog.records if r.name == "accelbridge.source"]
        assert len(warned) == 1, [r.getMessage() for r in warned]
        assert "refused" in warned[0].getMessage().lower()
        monkeypatch.setattr(base, "FAILURE_REPEAT_S", 0.0)  # the next retry is past the repeat interval
        seen = src.counters["failures"]
        await until(lambda: src.counters["failures"] > seen, 30, "one more failure")
    again = [r.getMessage() for r in caplog.records if r.name == "accelbridge.source"][1]
    assert "more times since the last line" in again, again


async def test_frames_in_the_same_segment_as_the_last_reply_are_not_held(reader: str) -> None:
    """A server that streams right after `< ok >` (no pause): the first frames come in the
    handshake's last read and are delivered without waiting for more data."""

    async def session(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        writer.write(b"< hi >")
        await reader.readuntil(b">")
        writer.write(b"< ok >")
        await reader.readuntil(b">")
        writer.write(b"< ok >" + line(STATUS).encode())  # then nothing more
        await writer.drain()
        await reader.read()

    out: DropOldest[Item] = DropOldest(16)
    async with server(session) as port:
        src = source(port, out, reader)
        async with source_running(src):
            await until(lambda: len(out) > 0 or src.counters["failures"] > 0, 20, "the STATUS")
    assert [e for _, _, e in out.take(16)] == [STATUS], dict(src.counters)


async def test_malformed_lines_are_warned_of_once_per_source(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture, reader: str
) -> None:
    """A peer that sends a line that is not a frame and hangs up, on every connection: the
    warning says further ones are counted, so it is not said again on each reconnection."""
    monkeypatch.setattr(base, "Backoff", lambda: Backoff(initial_s=0.02, max_s=0.04))

    async def session(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        await handshake(reader, writer)
        writer.write(b"< frame 185 1.0 zz >")
        await writer.drain()

    caplog.set_level(logging.WARNING, logger="accelbridge.source")
    out: DropOldest[Item] = DropOldest(100)
    async with server(session) as port:
        src = source(port, out, reader)
        async with source_running(src):
            await until(lambda: src.counters["malformed_lines"] >= 4, 30, "four connections' lines counted")
    warned = [r.getMessage() for r in caplog.records if "not a frame" in r.getMessage()]
    assert len(warned) == 1, warned


async def test_a_server_that_hangs_up_is_noticed_at_once(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture, reader: str
) -> None:
    """The server closes after a frame: the source reopens on the close itself, not after the
    silence watchdog's SILENCE_S (made longer than the test here), and gets the frame again."""
    monkeypatch.setattr(base, "SILENCE_S", 600.0)
    monkeypatch.setattr(base, "Backoff", lambda: Backoff(initial_s=0.02, max_s=0.04))
    caplog.set_level(logging.WARNING, logger="accelbridge.source")

    async def session(reader_: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        await handshake(reader_, writer)
        writer.write(line(STATUS).encode())
        await writer.drain()

    out: DropOldest[Item] = DropOldest(100)
    async with server(session) as port:
        src = source(port, out, reader)
        async with source_running(src):
            await until(lambda: src.counters["connects"] >= 3, 30, "three connections")
    assert src.counters["failures"] >= 2, dict(src.counters)
    assert "closed the connection" in caplog.text, caplog.text
    assert [e for _, _, e in out.take(2)] == [STATUS, STATUS]


async def test_a_server_that_goes_mute_after_the_handshake_is_reopened(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture, reader: str
) -> None:
    """Connected, then nothing, the connection still open: the silence watchdog fails the link and
    the source reopens, each time on a fresh socket (the old one closed)."""
    monkeypatch.setattr(base, "SILENCE_S", 0.3)
    monkeypatch.setattr(base, "Backoff", lambda: Backoff(initial_s=0.02, max_s=0.04))
    caplog.set_level(logging.WARNING, logger="accelbridge.source")
    closed = 0

    async def session(reader_: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        nonlocal closed
        await handshake(reader_, writer)
        await reader_.read()  # until the source hangs up
        closed += 1

    async with server(session) as port:
        src = source(port, DropOldest(16), reader)
        async with source_running(src):
            await until(lambda: closed >= 2, 30, "two connections closed by the source")
    assert src.counters["connects"] >= 2 and src.counters["failures"] >= 1, dict(src.counters)
    assert "nothing received" in caplog.text


async def test_a_command_reaches_the_server_as_a_send_line(reader: str) -> None:
    got: asyncio.Queue[bytes] = asyncio.Queue()

    async def session(reader_: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        await handshake(reader_, writer)
        writer.write(line(STATUS).encode())
        await writer.drain()
        while True:
            await got.put(await reader_.readuntil(b">"))

    out: DropOldest[Item] = DropOldest(16)
    async with server(session) as port:
        src = source(port, out, reader)
        with pytest.raises(SourceError, match="not connected"):
            await src.send(COMMAND)
        async with source_running(src):
            await until(lambda: len(out) > 0, 20, "connected, the STATUS in")
            await src.send(COMMAND)
            async with asyncio.timeout(20):
                sent = await got.get()
    arbitration_id, data = encode_can(COMMAND)
    assert sent.decode() == f"< send {arbitration_id:03X} {len(data):X} {' '.join(f'{b:02X}' for b in data)} >"


async def test_a_flood_pauses_reading_and_drops_nothing() -> None:
    """The loop's reader against a server faster than the consumer: while its lane is half full it
    stops reading (TCP pushes back), so every frame arrives, in order, none dropped."""
    sent = 60_000
    frames = [RawSample(node=5, seq=i % 65536, x=i % 1000, y=2, z=3) for i in range(sent)]
    burst = "".join(line(f, 1.0 + i / 1e5) for i, f in enumerate(frames)).encode()

    async def session(reader_: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        await handshake(reader_, writer)
        writer.write(burst)
        await writer.drain()
        await reader_.read()

    out: DropOldest[Item] = DropOldest(20_000)  # half of it, plus the frames of one read, fits
    got: list[object] = []
    async with server(session) as port:
        src = source(port, out, "loop")
        async with source_running(src):
            while len(got) < sent and src.counters["failures"] == 0:
                got += [e for _, _, e in out.take(500)]
                await asyncio.sleep(0.002)
    assert out.dropped == 0 and src.counters["failures"] == 0, dict(src.counters)
    assert src.counters["paused"] >= 1, dict(src.counters)
    assert got == frames
