"""A serial port or a pyserial `socket://` URL as a source, framed by protocol/uart.py (COBS + CRC)."""

from __future__ import annotations

import asyncio
import contextlib
import time
import urllib.parse

from protocol import Command, UartDecoder, encode_uart

from ..buffer import DropOldest
from ..config import SourceConfig
from ..errors import SourceError
from .base import SEND_TIMEOUT_S, UART_READ, Item, Source


class UartSource(Source):
    """A serial port (device path, via pyserial-asyncio-fast) or a pyserial `socket://` URL."""

    def __init__(self, config: SourceConfig, out: DropOldest[Item]) -> None:
        super().__init__(config, out)
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self.decoder = UartDecoder()

    def describe(self) -> str:
        return f"uart port={self.config.port} baudrate={self.config.baudrate}"

    async def _open(self) -> None:
        port = self.config.port or ""
        if port.startswith("socket://"):
            parsed = urllib.parse.urlsplit(port)
            self._reader, self._writer = await asyncio.open_connection(parsed.hostname, parsed.port)
        else:
            import serial_asyncio_fast

            self._reader, self._writer = await serial_asyncio_fast.open_serial_connection(
                url=port, baudrate=self.config.baudrate
            )
        self.decoder = UartDecoder()

    async def _pump(self) -> None:
        assert self._reader is not None
        loop = asyncio.get_running_loop()
        watchdog = asyncio.ensure_future(self._watch_silence())
        name = self.name
        try:
            while True:
                if self.out.half_full():
                    await self._wait_room()
                read = asyncio.ensure_future(self._reader.read(UART_READ))
                done, _ = await asyncio.wait({read, watchdog}, return_when=asyncio.FIRST_COMPLETED)
                if watchdog in done:
                    read.cancel()
                    watchdog.result()
                data = read.result()
                if not data:
                    raise SourceError("port closed")
                self.last_rx = loop.time()
                t = time.time()
                self.counters["bytes"] += len(data)
                events = self.decoder.feed(data)
                if events:
                    self.out.put_many([(name, t, e) for e in events])
        finally:
            watchdog.cancel()
            await asyncio.wait({watchdog})  # its end, not its error; a cancel of ours still raises

    async def _close(self) -> None:
        writer = self._writer
        self._reader = self._writer = None
        if writer is not None:
            writer.close()
            # asyncio.timeout, not wait_for: 3.11's wait_for returns the result when a cancel
            # lands as the inner future completes, and the task (SIGINT's shutdown) never ends
            with contextlib.suppress(Exception):
                async with asyncio.timeout(1.0):
                    await writer.wait_closed()

    async def send(self, cmd: Command) -> None:
        if self._writer is None:
            raise SourceError(f"source {self.name} is not connected")
        self._writer.write(encode_uart(cmd))
        async with asyncio.timeout(SEND_TIMEOUT_S):  # (not wait_for: see _close)
            await self._writer.drain()
