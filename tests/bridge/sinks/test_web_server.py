"""The live page's server against clients that never finish a request (real TCP sockets on
loopback): each connection's request head has a deadline, and half-sent requests are bounded."""

from __future__ import annotations

import asyncio
import contextlib
from collections import Counter
from collections.abc import AsyncIterator

import pytest

from bridge.config import WebConfig
from bridge.sinks import web
from bridge.sinks.web import WebSink
from tests.support import needs

try:
    import aiohttp
except ImportError:  # the [web] extra
    aiohttp = None  # type: ignore[assignment]

pytestmark = needs(aiohttp is not None, "aiohttp (the [web] extra)")

DEADLINE_S = 0.3  # the head deadline these tests give the server (the default is 10 s)
WAIT_S = 30.0  # how long a test waits for what must happen (a loaded machine is slow)


@pytest.fixture
async def sink() -> AsyncIterator[WebSink]:
    s = WebSink(WebConfig(enabled=True, port=0), counters=Counter(), states=dict, commands_enabled=False,
                head_deadline_s=DEADLINE_S)  # fmt: skip
    await s.start()
    task = asyncio.create_task(s.run())
    try:
        yield s
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        await s.close()


async def _closed_by_server(reader: asyncio.StreamReader) -> bool:
    """True once the server closes or resets the connection (reading whatever it sends)."""
    async with asyncio.timeout(WAIT_S):
        try:
            while await reader.read(4096):
                pass
        except ConnectionError:
            pass
    return True


async def _get(port: int, path: str = "/") -> bytes:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    try:
        writer.write(f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nConnection: close\r\n\r\n".encode())
        async with asyncio.timeout(WAIT_S):
            return await reader.read()
    finally:
        writer.close()


async def test_a_partial_request_line_is_cut_at_the_deadline(sink: WebSink) -> None:
    reader, writer = await asyncio.open_connection("127.0.0.1", sink.port)
    try:
        writer.write(b"GET / HT")  # and nothing more
        await writer.drain()
        assert await _closed_by_server(reader)
    finally:
        writer.close()
    assert sink.counters["web_heads_timed_out"] == 1
    assert (await _get(sink.port)).startswith(b"HTTP/1.1 200")  # the server still serves


async def test_a_head_sent_a_byte_at_a_time_is_cut_though_bytes_keep_coming(sink: WebSink) -> None:
    reader, writer = await asyncio.open_connection("127.0.0.1", sink.port)
    head = f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{sink.port}\r\nX-Slow: ".encode() + b"a" * 2000
    closed = asyncio.create_task(_closed_by_server(reader))
    try:
        for byte in head:  # a byte every tenth of the deadline: never idle, never done
            if closed.done():
                break
            with contextlib.suppress(ConnectionError):
                writer.write(bytes([byte]))
                await writer.drain()
            await asyncio.sleep(DEADLINE_S / 10)
        assert await closed, "the server waited for the whole 2 kB header"
    finally:
        writer.close()
    assert sink.counters["web_heads_timed_out"] == 1


async def test_a_connection_that_never_sends_is_cut(sink: WebSink) -> None:
    reader, writer = await asyncio.open_connection("127.0.0.1", sink.port)
    try:
        assert await _closed_by_server(reader)
    finally:
        writer.close()
    assert sink.counters["web_heads_timed_out"] == 1


async def test_a_kept_alive_connection_gets_the_same_deadline_for_its_next_head(sink: WebSink) -> None:
    reader, writer = await asyncio.open_connection("127.0.0.1", sink.port)
    try:
        writer.write(f"GET /style.css HTTP/1.1\r\nHost: 127.0.0.1:{sink.port}\r\n\r\n".encode())
        async with asyncio.timeout(WAIT_S):
            status = await reader.readline()
        assert status.startswith(b"HTTP/1.1 200"), status
        writer.write(b"GET / HT")  # the second request, never finished
        assert await _closed_by_server(reader)
    finally:
        writer.close()


async def test_the_feed_outlives_the_head_deadline(sink: WebSink) -> None:
    loop = asyncio.get_running_loop()
    async with aiohttp.ClientSession() as session, session.ws_connect(f"http://127.0.0.1:{sink.port}/feed") as ws:
        past = loop.time() + 3 * DEADLINE_S
        async with asyncio.timeout(WAIT_S):
            hello = await ws.receive_json()
            assert hello["type"] == "hello"
            while loop.time() < past:  # states frames, one a second, well past the deadline
                msg = await ws.receive()
                assert msg.type == aiohttp.WSMsgType.TEXT, msg
    assert sink.counters["web_heads_timed_out"] == 0


async def test_half_sent_requests_past_the_bound_cut_the_oldest(sink: WebSink, monkeypatch: pytest.MonkeyPatch) -> None:

    sink.head_deadline_s = WAIT_S * 2  # only the bound cuts here
    monkeypatch.setattr(web, "MAX_PENDING_HEADS", 4)
    monkeypatch.setattr(web, "EVICT_AFTER_S", 0.0)
    conns = []
    try:
        for _ in range(6):
            reader, writer = await asyncio.open_connection("127.0.0.1", sink.port)
            writer.write(b"GET / HT")
            await writer.drain()
            conns.append((reader, writer))
            await asyncio.sleep(0)
        for reader, _ in conns[:2]:
            assert await _closed_by_server(reader)
        async with asyncio.timeout(WAIT_S):
            while sink.counters["web_heads_evicted"] < 2:
                await asyncio.sleep(0.01)
        assert all(not r.at_eof() for r, _ in conns[2:])  # the newer ones still wait
        assert (await _get(sink.port)).startswith(b"HTTP/1.1 200")  # a whole request gets in
        assert sink.counters["web_heads_evicted"] == 3  # (and took the place of the oldest left)
    finally:
        for _, writer in conns:
            writer.close()


async def test_a_burst_of_fresh_connections_is_not_cut_by_the_bound(
    sink: WebSink, monkeypatch: pytest.MonkeyPatch
) -> None:
    sink.head_deadline_s = WAIT_S * 2
    monkeypatch.setattr(web, "MAX_PENDING_HEADS", 4)
    monkeypatch.setattr(web, "EVICT_AFTER_S", WAIT_S * 2)  # none has waited that long
    conns = [await asyncio.open_connection("127.0.0.1", sink.port) for _ in range(8)]
    try:
        answers = await asyncio.gather(*(_get(sink.port) for _ in range(8)))
        assert all(a.startswith(b"HTTP/1.1 200") for a in answers)
        assert sink.counters["web_heads_evicted"] == 0
    finally:
        for _, writer in conns:
            writer.close()
