"""The CAN source for `interface = "slcan"` on a serial device, read on the event loop (the default).

The adapter is opened and configured as python-can's slcanBus does it (its channel, `@baud`
suffix, `tty_baudrate`, `rtscts`, `bitrate` or `btr`, `listen_only`, `sleep_after_open`; the same
command bytes, slcan.py's `open_commands`); then its file descriptor is watched by the loop
(`loop.add_reader`) and each read (up to `READ_SIZE` bytes, never a wait for more) goes through
slcan.py's SlcanReader and into the source's lane as one batch, in the read's callback: no thread,
no `can.Message` per frame, no hand-over through the GIL per frame, and no system call per byte
(python-can's reader does a `read(1)` per byte). `options.reader = "notifier"` keeps python-can's
slcanBus read by its Notifier thread (bridge/sources/can.py), and so does a channel that is a
pyserial URL (`loop://`, `socket://`: no file descriptor to watch).

Towards the device, as socketcand_loop.py towards a server:

- a line that is not a frame is skipped and counted (`malformed_lines`), warned of once; python-
  can's reader raises on some such lines, and its Notifier then fails the bus and reopens it;
- the device going away (a pty whose other side closed: a hang-up that poll reports, or EIO;
  a USB adapter pulled: EIO) fails the link at once; the silence watchdog covers a device
  that stops sending without going away;
- while the lane is half full the device is not read (`paused`): the tty's buffer fills and the
  adapter drops in its own buffer, instead of frames being decoded here and then dropped;
- a command that the tty does not take within `SEND_TIMEOUT_S` fails the link (the line may be
  torn), and on close the adapter is sent `C` (close the channel) as python-can's shutdown does.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import select
import time
from typing import Any, Final

from protocol import Command, decode_can, encode_can

from ..errors import SourceError
from .base import SEND_TIMEOUT_S, log
from .can import CanSource
from .slcan import CLOSE_COMMAND, SlcanFrame, SlcanReader, open_commands, send_line
from .socketcand_loop import _matches

READ_SIZE: Final = 65536  # one read: what the tty holds (4 kB on Linux) and more


class SlcanSource(CanSource):
    """`interface = "slcan"` on the event loop; a CanSource in everything else."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._port: Any = None  # the pyserial Serial, open
        self._fd = -1
        self._loop: asyncio.AbstractEventLoop | None = None
        self._lines = SlcanReader()
        self._lost: asyncio.Future[str] | None = None  # why the link ended
        self._filters: list[dict[str, Any]] = []
        self._resuming: asyncio.Task[None] | None = None
        self._malformed = 0  # of the open link, already in counters
        self._channel = ""
        self._out = bytearray()  # written, not yet taken by the tty
        self._writing = False
        self._drained: asyncio.Future[None] | None = None

    def describe(self) -> str:
        return f"{super().describe()} (read on the event loop)"

    async def _open(self) -> None:
        import can
        import serial
        from can.interfaces.slcan import slcanBus

        config = can.util.load_config(config=self.bus_kwargs())
        channel = str(config.get("channel") or "")
        baudrate = int(config.get("tty_baudrate", 115200))
        if "@" in channel:  # python-can's `/dev/ttyUSB0@115200`
            channel, baud = channel.split("@")
            baudrate = int(baud)
        if not channel or "://" in channel:
            raise SourceError(f"slcan: channel {channel!r} is not a serial device "
                              "(a pyserial URL is read with options.reader = \"notifier\")")  # fmt: skip
        try:
            commands = open_commands(bitrate=config.get("bitrate"), btr=config.get("btr"),
                                     listen_only=bool(config.get("listen_only", False)))  # fmt: skip
        except ValueError as exc:
            raise SourceError(f"slcan on {channel}: {exc}") from None
        self._filters = list(config.get("can_filters") or [])
        self._channel = channel
        try:
            port = serial.Serial(channel, baudrate=baudrate, rtscts=bool(config.get("rtscts", False)), timeout=0,
                                 write_timeout=0)  # fmt: skip
        except (serial.SerialException, OSError, ValueError) as exc:
            raise SourceError(f"slcan: cannot open {channel}: {exc}") from exc
        loop = asyncio.get_running_loop()
        self._port, self._fd, self._loop = port, port.fileno(), loop
        os.set_blocking(self._fd, False)
        self._lost = loop.create_future()
        self._lines = SlcanReader()
        self._malformed = 0
        self._out.clear()
        # python-can's wait for an adapter that resets when its port opens (an Arduino's does)
        await asyncio.sleep(float(config.get("sleep_after_open", slcanBus._SLEEP_AFTER_SERIAL_OPEN)))  # noqa: SLF001
        await self._write(commands)
        loop.add_reader(self._fd, self._on_readable)

    def _lose(self, why: str) -> None:
        if self._lost is not None and not self._lost.done():
            self._lost.set_result(why)
        if self._drained is not None and not self._drained.done():
            self._drained.set_result(None)
        self._stop_io()

    def _stop_io(self) -> None:
        if self._loop is not None and self._fd >= 0:
            self._loop.remove_reader(self._fd)
            self._loop.remove_writer(self._fd)
            self._writing = False

    def _on_readable(self) -> None:
        """One read's frames: one batch into the lane."""
        try:
            data = os.read(self._fd, READ_SIZE)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:  # EIO: the pty's other side closed, or the adapter was pulled
            self._lose(f"receive failed: {os.strerror(exc.errno) if exc.errno else exc}")
            return
        if not data:  # (pyserial's VMIN = VTIME = 0: an empty tty reads 0 bytes, not EAGAIN)
            if self._hung_up():  # the pty's other side closed
                self._lose("the device hung up")
            return  # else another reader of the tty took the bytes first: the device is still there
        frames = self._lines.feed(data)
        if self._lines.malformed != self._malformed:
            self._sync_malformed()
        loop = self._loop
        assert loop is not None
        self.last_rx = loop.time()  # a read is a sign of life even when it held no frame
        self.counters["bytes"] += len(data)
        if self._filters:
            frames = [f for f in frames if _matches(self._filters, f[0], f[2])]
        if not frames:
            return
        t = time.time()  # python-can's time for an slcan frame too (the adapter's counter is no time)
        self.counters["frames"] += len(frames)
        if self.listeners:
            self._to_listeners(frames, t)
        name = self.name
        self.out.put_many([
            (name, t, decode_can(i, d) if not (x or r) else decode_can(i, d, is_extended_id=x, is_remote_frame=r))
            for i, d, x, r, _, _ in frames
        ])  # fmt: skip
        if self.out.half_full() and self._resuming is None:
            loop.remove_reader(self._fd)
            self._resuming = loop.create_task(self._resume_reading(), name=f"resume {self.name}")

    def _hung_up(self) -> bool:
        poller = select.poll()
        poller.register(self._fd, select.POLLIN)
        return any(events & (select.POLLHUP | select.POLLERR | select.POLLNVAL) for _, events in poller.poll(0))

    def _sync_malformed(self) -> None:
        now = self._lines.malformed
        if now != self._malformed:
            if not self.counters["malformed_lines"]:  # the first since the source started
                log.warning("source %s: skipped a line that is not a frame (%r); further ones are counted in "
                            "malformed_lines", self.name, self._lines.last_malformed)  # fmt: skip
            self.counters["malformed_lines"] += now - self._malformed
            self._malformed = now

    def _to_listeners(self, frames: list[SlcanFrame], t: float) -> None:
        import can

        for i, d, x, r, size, fd in frames:
            msg = can.Message(timestamp=t, arbitration_id=i, data=None if r else d, dlc=size, is_extended_id=x,
                              is_remote_frame=r, is_fd=fd > 0, bitrate_switch=fd == 2, is_rx=True,
                              channel=self._channel)  # fmt: skip
            for listener in self.listeners:
                listener.on_message_received(msg)

    async def _resume_reading(self) -> None:
        lost = self._lost
        try:
            await self._wait_room()
        finally:
            self._resuming = None
        if lost is self._lost and lost is not None and not lost.done() and self._loop is not None:
            self._loop.add_reader(self._fd, self._on_readable)

    async def _pump(self) -> None:
        assert self._lost is not None
        await self._until_failed(self._lost, lambda why: f"slcan: {why}")

    async def _close(self) -> None:
        port, self._port = self._port, None
        if self._resuming is not None:
            self._resuming.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._resuming
            self._resuming = None
        if port is None:
            return
        self._sync_malformed()
        self._lose("closed")
        with contextlib.suppress(OSError):  # best effort, as python-can's shutdown: the device may be gone
            os.write(self._fd, CLOSE_COMMAND)
        with contextlib.suppress(Exception):
            port.close()
        self._fd = -1

    async def _write(self, data: bytes) -> None:
        """Written whole, in order; a device that does not take it within SEND_TIMEOUT_S fails the link."""
        lost = self._lost
        if lost is None or lost.done():
            raise SourceError(f"source {self.name} is not connected")
        self._out += data
        self._flush()
        if not self._out or lost.done():
            if lost.done():
                raise SourceError(f"slcan: {lost.result()}")
            return
        if self._drained is None or self._drained.done():
            self._drained = asyncio.get_running_loop().create_future()
        try:
            async with asyncio.timeout(SEND_TIMEOUT_S):
                await asyncio.shield(self._drained)  # (several senders may wait on the one future)
        except TimeoutError:
            self._lose(f"a write not taken within {SEND_TIMEOUT_S:g} s")
            raise SourceError(f"slcan: write not taken within {SEND_TIMEOUT_S:g} s") from None
        if lost.done():
            raise SourceError(f"slcan: {lost.result()}")

    def _flush(self) -> None:
        try:
            n = os.write(self._fd, self._out)
        except (BlockingIOError, InterruptedError):
            n = 0
        except OSError as exc:
            self._lose(f"write failed: {os.strerror(exc.errno) if exc.errno else exc}")
            return
        del self._out[:n]
        loop = self._loop
        assert loop is not None
        if self._out and not self._writing:
            loop.add_writer(self._fd, self._flush)
            self._writing = True
        elif not self._out:
            if self._writing:
                loop.remove_writer(self._fd)
                self._writing = False
            if self._drained is not None and not self._drained.done():
                self._drained.set_result(None)

    async def send(self, cmd: Command) -> None:
        if self._port is None:
            raise SourceError(f"source {self.name} is not connected")
        await self._write(send_line(*encode_can(cmd)))
