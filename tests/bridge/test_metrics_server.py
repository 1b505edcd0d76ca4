"""The metrics endpoint answers many concurrent scrapers (issue 12, item 13)."""

from __future__ import annotations

import asyncio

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
