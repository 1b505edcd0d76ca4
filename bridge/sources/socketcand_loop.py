"""The CAN source for `interface = "socketcand"`, read on the event loop (the default).

An `asyncio.Protocol` on the loop's own socket: each TCP read goes through socketcand.py's
LineReader (the parser python-can's bus there uses too) and its frames are decoded and put into
the source's lane as one batch, in the read's callback: no thread, no hand-over through the GIL
per frame, no wait for more data. `options.reader = "notifier"` keeps the previous path
(socketcand.py's `can.BusABC` read by python-can's Notifier thread, bridge/sources/can.py);
both behave alike towards a peer, and tests/bridge/sources/test_sources.py runs over both:

- connect and handshake share one deadline (`socketcand.OPEN_DEADLINE_S`); a peer that accepts
  TCP and never answers costs one socket per attempt, closed when the attempt ends;
- a line that is not a frame is skipped and counted (`malformed_lines`), warned of once;
- the server closing the connection fails the link at once; the silence watchdog covers a
  server that stops sending without closing;
- while the lane is half full the transport stops reading (`paused`): TCP pushes back on the
  server instead of frames being decoded and then dropped;
- a command written while the kernel does not take more waits at most `SEND_TIMEOUT_S` for room,
  then fails the link.

What python-can still does here: its config (`can.util.load_config`: host and port may come from
~/.canrc or the environment) and the recorder's `can.Message`s, made only when a recorder
listens. `can_filters` (the source's `nodes`, or the option) are applied as python-can's
BusABC applies them in software.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import socket
from typing import Any, cast

from protocol import Command, decode_can, encode_can

from ..errors import SourceError
from . import socketcand
from .base import SEND_TIMEOUT_S, log
from .can import CanSource
from .socketcand import RAWMODE, Frame, LineReader, check_reply, open_command, send_command


class _Link(asyncio.Protocol):
    """One connection: reads fed to `on_read` (the handshake's waiter until it is set)."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        self.lines = LineReader()
        self.transport: asyncio.Transport | None = None
        self.on_read: Any = None  # Callable[[list[Frame]], None], set once the handshake is done
        self.lost: asyncio.Future[str] = loop.create_future()  # why the link ended
        self._waiter: asyncio.Future[None] | None = None
        self._drained: asyncio.Future[None] | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.Transport, transport)  # (uvloop's is not a subclass of asyncio's)

    def data_received(self, data: bytes) -> None:
        if self.on_read is not None:
            self.on_read(self.lines.feed(data))
            return
        self.lines.hold(data)
        self._wake()

    def eof_received(self) -> bool:
        self.fail("the server closed the connection")
        return False  # the transport closes itself

    def connection_lost(self, exc: Exception | None) -> None:
        self.fail(f"receive failed: {exc}" if exc is not None else "the connection closed")
        if self._drained is not None and not self._drained.done():
            self._drained.set_result(None)

    def fail(self, why: str) -> None:
        if not self.lost.done():
            self.lost.set_result(why)
        self._wake()

    def _wake(self) -> None:
        if self._waiter is not None and not self._waiter.done():
            self._waiter.set_result(None)

    async def reply(self, word: str) -> None:
        """The next `< ... >` line, which must be `< word >`."""
        while (reply := self.lines.reply()) is None:
            if self.lost.done():
                raise SourceError(f"socketcand handshake: {self.lost.result()} before '< {word} >'")
            self._waiter = self.loop.create_future()
            await self._waiter
        check_reply(reply, word)

    def pause_writing(self) -> None:
        self._drained = self.loop.create_future()

    def resume_writing(self) -> None:
        if self._drained is not None and not self._drained.done():
            self._drained.set_result(None)
        self._drained = None

    async def drain(self) -> None:
        if self._drained is not None:
            await asyncio.shield(self._drained)  # (several senders may wait on the one future)


class SocketcandSource(CanSource):
    """`interface = "socketcand"` on the event loop; a CanSource in everything else."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._link: _Link | None = None
        self._filters: list[dict[str, Any]] = []
        self._resuming: asyncio.Task[None] | None = None
        self._malformed = 0  # of the open link, already in counters
        self._channel = ""  # the server's CAN channel: the recorder's can.Message.channel, as python-can's

    def describe(self) -> str:
        return f"{super().describe()} (read on the event loop)"

    async def _open(self) -> None:
        import can

        config = can.util.load_config(config=self.bus_kwargs())
        host, port, channel = config["host"], int(config["port"]), str(config["channel"])
        self._filters = list(config.get("can_filters") or [])
        self._channel = channel
        loop = asyncio.get_running_loop()
        deadline_s = socketcand.OPEN_DEADLINE_S
        step = "a connection"
        try:
            async with asyncio.timeout(deadline_s):
                try:
                    _, link = await loop.create_connection(lambda: _Link(loop), host, port)
                except OSError as exc:  # asyncio's text says "Connect call failed": the errno says why
                    why = os.strerror(exc.errno) if exc.errno else str(exc)
                    raise SourceError(f"socketcand on {channel}@{host}:{port}: cannot connect: {why}") from exc
                self._link = link
                if config.get("tcp_tune"):
                    sock = link.transport.get_extra_info("socket") if link.transport else None
                    if sock is not None:
                        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                step = "'< hi >'"
                await link.reply("hi")
                assert link.transport is not None
                link.transport.write(open_command(channel))
                step = "'< ok >' to open"
                await link.reply("ok")
                link.transport.write(RAWMODE)
                step = "'< ok >' to rawmode"
                await link.reply("ok")
        except TimeoutError:
            raise SourceError(f"socketcand handshake: no {step} within {deadline_s:g} s "
                              f"(socketcand on {channel}@{host}:{port})") from None  # fmt: skip
        self._malformed = 0
        link.on_read = self._on_read
        self._on_read(link.lines.feed(""))  # frames that came in the same segment as the last reply

    def _sync_malformed(self, link: _Link) -> None:
        now = link.lines.malformed
        if now != self._malformed:
            if not self.counters["malformed_lines"]:  # the first on any connection
                log.warning("source %s: skipped a line that is not a frame (%r); further ones are counted in "
                            "malformed_lines", self.name, link.lines.last_malformed)  # fmt: skip
            self.counters["malformed_lines"] += now - self._malformed
            self._malformed = now

    def _on_read(self, frames: list[Frame]) -> None:
        """One TCP read's frames: one batch into the lane."""
        link = self._link
        if link is None:
            return
        if link.lines.malformed != self._malformed:
            self._sync_malformed(link)
        if self._filters:
            frames = [f for f in frames if _matches(self._filters, f[0], f[3])]
        if not frames:
            return
        self.last_rx = link.loop.time()
        self.counters["frames"] += len(frames)
        if self.listeners:
            self._to_listeners(frames)
        name = self.name
        self.out.put_many([
            (name, t, decode_can(i, d) if not (x or e) else decode_can(i, d, is_extended_id=x, is_error_frame=e))
            for i, t, d, x, e in frames
        ])  # fmt: skip
        if self.out.half_full() and self._resuming is None and link.transport is not None:
            link.transport.pause_reading()
            self._resuming = link.loop.create_task(self._resume_reading(link), name=f"resume {self.name}")

    def _to_listeners(self, frames: list[Frame]) -> None:
        import can

        channel = self._channel
        for i, t, d, x, e in frames:
            msg = can.Message(timestamp=t, arbitration_id=i, data=d, is_extended_id=x, is_error_frame=e, is_rx=True,
                              channel=channel)  # fmt: skip
            for listener in self.listeners:
                listener.on_message_received(msg)

    async def _resume_reading(self, link: _Link) -> None:
        try:
            await self._wait_room()
        finally:
            self._resuming = None
        if link is self._link and link.transport is not None and not link.lost.done():
            link.transport.resume_reading()

    async def _pump(self) -> None:
        link = self._link
        assert link is not None
        await self._until_failed(link.lost, lambda why: f"socketcand: {why}")

    async def _close(self) -> None:
        link, self._link = self._link, None
        if self._resuming is not None:
            self._resuming.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._resuming
            self._resuming = None
        if link is None:
            return
        self._sync_malformed(link)
        link.fail("closed")
        if link.transport is not None:
            if link.transport.get_write_buffer_size():
                link.transport.abort()  # a peer that does not read must not keep the socket open
            else:
                link.transport.close()

    async def send(self, cmd: Command) -> None:
        link = self._link
        if link is None or link.on_read is None or link.lost.done() or link.transport is None:
            raise SourceError(f"source {self.name} is not connected")
        arbitration_id, data = encode_can(cmd)
        link.transport.write(send_command(arbitration_id, data, False))
        try:
            async with asyncio.timeout(SEND_TIMEOUT_S):
                await link.drain()
        except TimeoutError:
            link.fail(f"a command not taken within {SEND_TIMEOUT_S:g} s")
            raise SourceError(f"socketcand: send not taken within {SEND_TIMEOUT_S:g} s") from None


def _matches(filters: list[dict[str, Any]], can_id: int, extended: bool) -> bool:
    """python-can's BusABC._matches_filters, for a frame that is not a can.Message."""
    for f in filters:
        if "extended" in f and f["extended"] != extended:
            continue
        if (f["can_id"] ^ can_id) & f["can_mask"] == 0:
            return True
    return False
