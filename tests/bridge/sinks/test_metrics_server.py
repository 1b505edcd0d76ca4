"""The metrics endpoint answers many concurrent scrapers, and holds bounded
threads, each for a bounded time, against scrapers that never finish their request."""

from __future__ import annotations

import asyncio
import contextlib
import select
import socket
import threading
import time
from wsgiref.simple_server import WSGIServer

import pytest

from bridge import config as config_mod
from bridge.core.service import Service
from bridge.sinks import metrics
from tests.support import free_port

SCRAPERS = 300
DEADLINE_S = 20.0  # generous: with a backlog of 5, some were still unanswered after 30 s


async def _scrape(port: int) -> bytes:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    try:
        writer.write(b"GET /metrics HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n")
        await writer.drain()
        return await reader.read()
    finally:
        writer.close()


async def _scrape_all(port: int) -> list[bytes | BaseException]:
    async def bounded() -> bytes:
        async with asyncio.timeout(DEADLINE_S):
            return await _scrape(port)

    return await asyncio.gather(*(bounded() for _ in range(SCRAPERS)), return_exceptions=True)


def test_many_concurrent_scrapes_are_all_answered() -> None:
    port = free_port()
    server = metrics.serve(Service(config_mod.parse({"mqtt": {"enabled": False}})).snapshot, port)
    try:
        answers = asyncio.run(_scrape_all(port))
    finally:
        server.shutdown()
        server.server_close()
    failed = [a for a in answers if not isinstance(a, bytes) or not a.startswith(b"HTTP/1.0 200")]
    assert not failed, f"{len(failed)} of {SCRAPERS} scrapes unanswered: {failed[:3]}"
    assert all(b"accelbridge_input_queue_depth 0.0" in a for a in answers)  # type: ignore[operator]


HALF_SENT = 300


def _serve(monkeypatch: pytest.MonkeyPatch, deadline_s: float) -> tuple[WSGIServer, int]:
    monkeypatch.setattr(metrics, "REQUEST_DEADLINE_S", deadline_s)
    monkeypatch.setattr(metrics._Handler, "timeout", deadline_s)  # noqa: SLF001 (the constant, bound at class creation)
    port = free_port()
    return metrics.serve(Service(config_mod.parse({"mqtt": {"enabled": False}})).snapshot, port), port


def _scrape_blocking(port: int) -> bytes:
    with socket.create_connection(("127.0.0.1", port), timeout=60) as sock:
        sock.sendall(b"GET /metrics HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n")
        out = b""
        while data := sock.recv(65536):
            out += data
        return out


def test_half_sent_requests_hold_bounded_threads_and_time_out(monkeypatch: pytest.MonkeyPatch) -> None:
    """Hundreds of connections that send half a request and wait: the server holds at most
    MAX_CONNECTIONS threads for them, cuts each off at its deadline, and then answers a scrape."""
    threads = threading.active_count()
    server, port = _serve(monkeypatch, 0.5)
    socks = []
    try:
        for _ in range(HALF_SENT):
            sock = socket.create_connection(("127.0.0.1", port), timeout=60)
            sock.sendall(b"GET /metrics HTTP/1.0\r\nHost: 127")
            socks.append(sock)
        most = 0
        open_ = list(socks)
        deadline = time.monotonic() + 60
        while open_ and time.monotonic() < deadline:
            most = max(most, threading.active_count() - threads)
            readable, _, _ = select.select(open_, [], [], 0.01)
            for sock in readable:
                assert sock.recv(1) == b""  # closed by the server, unanswered
                open_.remove(sock)
        assert most <= metrics.MAX_CONNECTIONS + 1, most  # + the accepting thread
        assert not open_, f"{len(open_)} never closed"
        assert server.counters["timed_out"] == HALF_SENT, server.counters  # type: ignore[attr-defined]
        assert _scrape_blocking(port).startswith(b"HTTP/1.0 200")
    finally:
        for sock in socks:
            sock.close()
        server.shutdown()
        server.server_close()


def test_a_request_sent_a_byte_at_a_time_is_cut_off(monkeypatch: pytest.MonkeyPatch) -> None:
    """Each byte comes well within the per-read timeout; the whole request never within the
    deadline: the server hangs up before the request is done."""
    server, port = _serve(monkeypatch, 0.5)
    request = b"GET /metrics HTTP/1.0\r\n" + b"X-Pad: " + b"a" * 400 + b"\r\n\r\n"
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=60) as sock:
            sent = 0
            with contextlib.suppress(OSError):  # the server's close may reset the next send
                for byte in request:
                    sock.sendall(bytes([byte]))
                    sent += 1
                    readable, _, _ = select.select([sock], [], [], 0.05)
                    if readable:
                        break
            assert sent < len(request), "the whole request went through"
            with contextlib.suppress(ConnectionResetError):
                assert sock.recv(65536) == b""
        assert server.counters["timed_out"] == 1  # type: ignore[attr-defined]
        # and a scraper can see it: counted where nobody could read it, it was not reported at all
        assert b'accelbridge_metrics_connections_cut_total{reason="timed_out"} 1.0' in _scrape_blocking(port)
    finally:
        server.shutdown()
        server.server_close()


def test_a_scrape_is_answered_while_half_sent_requests_hold_every_slot(monkeypatch: pytest.MonkeyPatch) -> None:
    """Twice MAX_CONNECTIONS connections that send half a request and wait, under a 60 s deadline:
    a scrape behind them waited for their deadline (64 local clients kept Prometheus, with its
    10 s timeout, out for good); a connection without its whole head yields its slot when
    another waits."""
    server, port = _serve(monkeypatch, 60.0)
    socks = []
    try:
        for _ in range(2 * metrics.MAX_CONNECTIONS):
            sock = socket.create_connection(("127.0.0.1", port), timeout=60)
            sock.sendall(b"GET /metrics HTTP/1.0\r\nHost: 127")
            socks.append(sock)
        with socket.create_connection(("127.0.0.1", port), timeout=40) as sock:  # well before 60 s
            sock.sendall(b"GET /metrics HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n")
            answer = b""
            while data := sock.recv(65536):
                answer += data
        assert answer.startswith(b"HTTP/1.0 200"), answer[:80]
    finally:
        for sock in socks:
            sock.close()
        server.shutdown()
        server.server_close()
