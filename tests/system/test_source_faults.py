"""What the commands say when a source is unplugged or silent: `run`'s logs stay bounded, and
`calibrate` says why it has nothing instead of waiting out its timeout in silence."""

from __future__ import annotations

import asyncio
import pathlib

from protocol import RawSample, encode_uart
from tests.support import PrivateBroker, Proc, bridge_config, uart_source, until

NODES = range(30, 50)


async def unplugged_after(data: bytes) -> tuple[asyncio.Server, asyncio.Event]:
    """A `socket://` UART device that sends `data` to its first client and is then unplugged:
    connection closed, nothing listening (set the event to unplug it)."""
    unplug = asyncio.Event()

    async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        writer.write(data)
        await writer.drain()
        await unplug.wait()
        writer.close()

    server = await asyncio.start_server(serve, "127.0.0.1", 0)
    return server, unplug


async def test_status_requests_to_an_unplugged_source_log_rate_limited(tmp_path: pathlib.Path,
                                                                       broker: PrivateBroker) -> None:  # fmt: skip
    """Twenty nodes that never sent a STATUS, their source unplugged: the bridge asks each for a
    STATUS every second and each send fails; the failures are logged as the bridge's other
    repeated warnings are (a burst, then one line every few seconds with the count held back)."""
    frames = b"".join(encode_uart(RawSample(node=n, seq=s, x=512, y=512, z=612)) for s in range(3) for n in NODES)
    server, unplug = await unplugged_after(frames)
    port = server.sockets[0].getsockname()[1]
    cfg = bridge_config(tmp_path / "bridge.toml", broker.url, uart_source(f"socket://127.0.0.1:{port}", "uart"))
    err = tmp_path / "bridge.err"
    bridge = Proc("run", "--config", str(cfg), "--duration", "60", stderr=err)
    try:
        await until(lambda: "source uart: connected" in err.read_text() or bridge.proc.poll() is not None, 30,
                    "connected")  # fmt: skip
        server.close()  # the frames are in the stream before its end: the nodes are seen
        unplug.set()
        await until(lambda: "more like this not logged" in err.read_text() or bridge.proc.poll() is not None, 40,
                    "a rate-limited line")  # fmt: skip
    finally:
        bridge.stop()
    text = err.read_text()
    assert "Traceback" not in text, text[-2000:]
    lines = [line for line in text.splitlines() if "could not send" in line]
    assert len(lines) <= 12, "\n".join(lines[:30])
    assert "more like this not logged" in lines[-1]
