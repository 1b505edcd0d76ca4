"""Frame sources for the live service: python-can buses and UART ports.

A source is a small class with one long-running `run()` that opens its link, pumps decoded
events into the service's bounded input buffer, and when the link fails closes it and reopens
it with capped, jittered backoff. One failing source never stalls another: each has its own
task, and nothing here blocks the event loop (bus construction and sends run in threads).

CAN reception goes through python-can's Notifier, in its thread mode, with a listener that
hands frames to the loop in batches (buffer.ThreadFeeder): python-can's loop mode calls the
listener once per frame through `call_soon_threadsafe`, and on fd-backed buses (slcan) it reads
in the loop, where an unplugged adapter raises in every callback. Thread mode plus `on_error`
lets the source see a failure and reopen. A silence watchdog reopens a link from which nothing
has come for `SILENCE_S` (devices send STATUS at least once a second): python-can's socketcand
client does not notice a closed TCP connection, and a pulled USB adapter may not raise.

Registry: SOURCE_TYPES maps a config `type` to its class, imported lazily.
"""

from __future__ import annotations

import abc
import asyncio
import contextlib
import logging
import threading
import time
import urllib.parse
from collections import Counter
from typing import Any, Final

from protocol import Command, FrameError, Message, UartDecoder, decode_can_message, encode_can, encode_uart

from .backoff import Backoff
from .buffer import DropOldest, ThreadFeeder
from .config import SourceConfig
from .errors import SourceError

log = logging.getLogger("accelbridge.source")

SILENCE_S: Final = 5.0
OPEN_TIMEOUT_S: Final = 15.0
THREAD_BUFFER: Final = 65536  # frames held between the Notifier thread and the loop
NOTIFIER_TIMEOUT_S: Final = 0.2
SEND_TIMEOUT_S: Final = 1.0
UART_READ: Final = 4096

#: (source name, receive or log timestamp, event)
Item = tuple[str, float, Message | FrameError]


class Source(abc.ABC):
    def __init__(self, config: SourceConfig, out: DropOldest[Item]) -> None:
        self.config = config
        self.name = config.name
        self.out = out
        self.counters: Counter[str] = Counter()
        self.connected = False
        self.last_rx = 0.0  # loop time

    def _set_connected(self, value: bool) -> None:
        if value and not self.connected:
            self.counters["connects"] += 1
        self.connected = value

    async def run(self) -> None:
        """Open, pump, reopen: until cancelled."""
        backoff = Backoff()
        loop = asyncio.get_running_loop()
        while True:
            try:
                async with asyncio.timeout(OPEN_TIMEOUT_S):
                    await self._open()
                log.info("source %s: connected (%s)", self.name, self.describe())
                self.last_rx = loop.time()
                self._set_connected(True)
                backoff.reset()
                await self._pump()
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # any failure of the link: report once, reopen
                self.counters["failures"] += 1
                log.warning("source %s: %s", self.name, _reason(exc))
            finally:
                self._set_connected(False)
                await self._close()
            delay = backoff.next_delay()
            await asyncio.sleep(delay)

    async def _watch_silence(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            await asyncio.sleep(1.0)
            if loop.time() - self.last_rx > SILENCE_S:
                raise SourceError(f"nothing received for {SILENCE_S:.0f} s")

    @abc.abstractmethod
    async def _open(self) -> None: ...

    @abc.abstractmethod
    async def _pump(self) -> None:
        """Returns or raises when the link has failed."""

    @abc.abstractmethod
    async def _close(self) -> None: ...

    @abc.abstractmethod
    async def send(self, cmd: Command) -> None: ...

    @abc.abstractmethod
    def describe(self) -> str: ...


def _reason(exc: BaseException) -> str:
    text = str(exc) or type(exc).__name__
    return text.splitlines()[0][:200]


class CanSource(Source):
    """Any python-can bus. Keys the config leaves out come from python-can's own config."""

    def __init__(self, config: SourceConfig, out: DropOldest[Item]) -> None:
        super().__init__(config, out)
        self._bus: Any = None
        self._notifier: Any = None
        self._failed: asyncio.Future[BaseException] | None = None
        self.listeners: list[Any] = []  # extra python-can listeners (the recorder)

    def describe(self) -> str:
        return f"can interface={self.config.interface} channel={self.config.channel}"

    def bus_kwargs(self) -> dict[str, Any]:
        kwargs: dict[str, Any] = dict(self.config.options)
        for key in ("interface", "channel", "bitrate"):
            value = getattr(self.config, key)
            if value is not None:
                kwargs[key] = value
        return kwargs

    async def _open(self) -> None:
        import can

        loop = asyncio.get_running_loop()
        opened: asyncio.Future[Any] = loop.create_future()

        def open_bus() -> None:  # a daemon thread: socketcand retries its connect for 10 s
            try:
                bus = can.Bus(**self.bus_kwargs())
            except BaseException as exc:
                loop.call_soon_threadsafe(_settle, opened, None, exc)
            else:
                loop.call_soon_threadsafe(_settle, opened, bus, None)

        threading.Thread(target=open_bus, name=f"open {self.name}", daemon=True).start()
        self._bus = await opened
        self._failed = loop.create_future()
        feeder: ThreadFeeder[Any] = ThreadFeeder(loop, self._on_frames, THREAD_BUFFER)
        self._feeder = feeder
        source = self

        class _Listener(can.Listener):
            def on_message_received(self, msg: can.Message) -> None:
                feeder.push(msg)

            def on_error(self, exc: Exception) -> None:
                loop.call_soon_threadsafe(source._fail, exc)

        self._notifier = can.Notifier(self._bus, [_Listener(), *self.listeners], timeout=NOTIFIER_TIMEOUT_S)

    def _fail(self, exc: BaseException) -> None:
        if self._failed is not None and not self._failed.done():
            self._failed.set_result(exc)

    def _on_frames(self, msgs: list[Any]) -> None:
        self.last_rx = asyncio.get_running_loop().time()
        self.counters["frames"] += len(msgs)
        name = self.name
        items = [
            (
                name,
                m.timestamp,
                decode_can_message(m),
            )
            for m in msgs
        ]  # fmt: skip
        self.out.put_many(items)

    async def _pump(self) -> None:
        assert self._failed is not None
        watchdog = asyncio.ensure_future(self._watch_silence())
        try:
            waiting: set[asyncio.Future[Any]] = {self._failed, watchdog}
            done, _ = await asyncio.wait(waiting, return_when=asyncio.FIRST_COMPLETED)
            if self._failed in done:
                raise SourceError(f"bus failed: {_reason(self._failed.result())}")
            watchdog.result()
        finally:
            watchdog.cancel()
            with contextlib.suppress(BaseException):
                await watchdog

    async def _close(self) -> None:
        notifier, bus = self._notifier, self._bus
        self._notifier = self._bus = None
        if notifier is None and bus is None:
            return

        def close() -> None:
            # the Notifier must stop before bus.shutdown(): its thread must not recv on a closed bus
            if notifier is not None:
                with contextlib.suppress(Exception):
                    notifier.stop(timeout=1.0)
            if bus is not None:
                with contextlib.suppress(Exception):
                    bus.shutdown()

        await asyncio.to_thread(close)
        dropped = getattr(self, "_feeder", None)
        if dropped is not None and dropped.dropped:
            self.counters["thread_dropped"] += dropped.dropped

    async def send(self, cmd: Command) -> None:
        import can

        bus = self._bus
        if bus is None:
            raise SourceError(f"source {self.name} is not connected")
        arbitration_id, data = encode_can(cmd)
        msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)
        await asyncio.wait_for(asyncio.to_thread(bus.send, msg, SEND_TIMEOUT_S), SEND_TIMEOUT_S * 2)


def _settle(fut: asyncio.Future[Any], value: Any, exc: BaseException | None) -> None:
    if fut.done():  # cancelled while the thread was opening: close what it opened
        if value is not None:
            threading.Thread(target=value.shutdown, daemon=True).start()
        return
    if exc is not None:
        fut.set_exception(exc)
    else:
        fut.set_result(value)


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
            with contextlib.suppress(BaseException):
                await watchdog

    async def _close(self) -> None:
        writer = self._writer
        self._reader = self._writer = None
        if writer is not None:
            writer.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(writer.wait_closed(), 1.0)

    async def send(self, cmd: Command) -> None:
        if self._writer is None:
            raise SourceError(f"source {self.name} is not connected")
        self._writer.write(encode_uart(cmd))
        await asyncio.wait_for(self._writer.drain(), SEND_TIMEOUT_S)


SOURCE_TYPES: Final[dict[str, type[Source]]] = {"can": CanSource, "uart": UartSource}


def make_source(config: SourceConfig, out: DropOldest[Item]) -> Source:
    return SOURCE_TYPES[config.type](config, out)
