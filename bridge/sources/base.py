"""Frame sources for the live service: python-can buses and UART ports.

A source is a small class with one long-running `run()` that opens its link, pumps decoded
events into the service's bounded input buffer, and when the link fails closes it and reopens
it with capped, jittered backoff. One failing source never stalls another: each has its own
task, and nothing here blocks the event loop (bus construction and sends run in threads).

A socketcand link is read on the event loop (socketcand_loop.py: one TCP read is one batch into
the lane, no thread), and so are an slcan adapter on a serial device (slcan_loop.py: one read of
the tty, one batch) and a UART (uart.py, asyncio streams). Other CAN reception goes
through python-can's Notifier, in its thread mode, with a listener that hands frames to the
loop in batches (buffer.ThreadFeeder): python-can's loop mode calls the
listener once per frame through `call_soon_threadsafe`, and on fd-backed buses (python-can's
slcan) it reads in the loop, where an unplugged adapter raises in every callback. Thread mode plus `on_error`
lets the source see a failure and reopen. A silence watchdog reopens a link from which nothing
has come for `SILENCE_S` (devices send STATUS at least once a second): a socketcand server may
stop sending without closing, and a pulled USB adapter may not raise. A link that keeps failing
for one reason (a simulator that has ended) is logged when the reason is new, then once every
`FAILURE_REPEAT_S` with the count in between; `failures` counts every one.

"""

from __future__ import annotations

import abc
import asyncio
import logging
from collections import Counter
from collections.abc import Callable
from typing import Any, Final

from protocol import Command, FrameError, Message

from ..backoff import Backoff
from ..buffer import DropOldest
from ..config import SourceConfig
from ..errors import SourceError

log = logging.getLogger("accelbridge.source")

SILENCE_S: Final = 5.0
OPEN_TIMEOUT_S: Final = 15.0
THREAD_BUFFER: Final = 65536  # frames held between the Notifier thread and the loop
NOTIFIER_TIMEOUT_S: Final = 0.2
SEND_TIMEOUT_S: Final = 1.0
UART_READ: Final = 4096
FAILURE_REPEAT_S: Final = 60.0  # a link failing the same way again is said at most this often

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
        self.paused = False  # not reading: its input buffer is half full (_wait_room)
        self.last_error = ""  # why the link last failed, until it connects again
        self._repeats = 0  # failures with that same reason not logged since the last line
        self._said_at = 0.0

    def _log_failure(self, text: str, now: float) -> None:
        """A new reason is logged at once; the same one again (a server that is simply not
        there, retried with backoff) once every FAILURE_REPEAT_S with the count in between."""
        if text != self.last_error:
            self.last_error, self._repeats, self._said_at = text, 0, now
            log.warning("source %s: %s", self.name, text)
        elif now - self._said_at >= FAILURE_REPEAT_S:
            log.warning("source %s: %s (%d more times since the last line; retrying)", self.name, text,
                        self._repeats + 1)  # fmt: skip
            self._repeats, self._said_at = 0, now
        else:
            self._repeats += 1
            log.debug("source %s: %s", self.name, text)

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
                self.last_error, self._repeats = "", 0
                self.last_rx = loop.time()
                self._set_connected(True)
                backoff.reset()
                await self._pump()
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # any failure of the link: report once, reopen
                self.counters["failures"] += 1
                self._log_failure(reason(exc), loop.time())
            finally:
                self._set_connected(False)
                await self._close()
            delay = backoff.next_delay()
            await asyncio.sleep(delay)

    async def _wait_room(self) -> None:
        """Stop reading while this source's own input buffer is half full: what is not read waits in
        the transport and the kernel (both bounded) and a TCP sender is slowed, where reading on
        would cost the loop the decoding of frames that are then dropped. Counted (`paused`,
        `paused_ms`); the silence watchdog does not count the pause as silence."""
        loop = asyncio.get_running_loop()
        start = loop.time()
        self.counters["paused"] += 1
        self.paused = True
        try:
            await self.out.wait_room()
        finally:
            self.paused = False
            self.last_rx = max(self.last_rx, loop.time())
            self.counters["paused_ms"] += round((loop.time() - start) * 1000)

    async def _watch_silence(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            asleep = loop.time()
            await asyncio.sleep(1.0)
            # woken later than asked: the loop was held (a slow step, the process stopped), and what
            # the link sent meanwhile waits unread in the kernel: that is not the link's silence
            self.last_rx += max(0.0, loop.time() - asleep - 1.0)
            if not self.paused and loop.time() - self.last_rx > SILENCE_S:
                raise SourceError(f"nothing received for {SILENCE_S:.0f} s")

    async def _until_failed(
        self,
        failed: asyncio.Future[Any],
        why: Callable[[Any], str],
        *,
        tick: Callable[[], None] | None = None,
        tick_s: float | None = None,
    ) -> None:
        """The pump of a link that reads itself (a protocol's callbacks, python-can's thread): until
        `failed` settles, raised as SourceError(why(its result)), or the silence watchdog fails the
        link. `tick` runs after every wake-up, and at least every `tick_s` meanwhile."""
        watchdog = asyncio.ensure_future(self._watch_silence())
        try:
            waiting: set[asyncio.Future[Any]] = {failed, watchdog}
            done: set[asyncio.Future[Any]] = set()
            while not done:
                done, _ = await asyncio.wait(waiting, timeout=tick_s, return_when=asyncio.FIRST_COMPLETED)
                if tick is not None:
                    tick()
            if failed in done:
                raise SourceError(why(failed.result()))
            watchdog.result()
        finally:
            watchdog.cancel()
            await asyncio.wait({watchdog})  # its end, not its error; a cancel of ours still raises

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


def reason(exc: BaseException) -> str:
    text = str(exc) or type(exc).__name__
    return text.splitlines()[0][:200]
