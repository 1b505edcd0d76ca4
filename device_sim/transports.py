"""The links a simulated board speaks over, device side. Each is a small Link subclass.

- CanBusLink: any python-can bus (virtual in-process, socketcan, ...), by its usual kwargs.
- SocketcandServer: a socketcand-protocol TCP server (rawmode), so a bridge in another process
  connects with python-can's own `socketcand` interface. Several clients share one "bus".
- SlcanPty: a pty that behaves like an SLCAN (Lawicel) USB-CAN adapter with the board behind it,
  for python-can's `slcan` interface.
- UartPty / UartTcpServer: the UART framing (protocol.uart) on a pty or a TCP port (pyserial's
  `socket://host:port`).
- FileLink: python-can logs through python-can's own writers (.log candump, .asc, .blf) or a
  raw UART capture (.bin).

Every link delivers COMMAND messages it receives to `commands` (bounded; refused or excess
frames are counted in `counters`). Frames are (timestamp, message) with epoch timestamps.
Loopback only: servers bind to the host given, 127.0.0.1 by default.
"""

from __future__ import annotations

import abc
import asyncio
import contextlib
import errno
import os
import pathlib
import pty
import time
import tty
from collections import Counter
from collections.abc import Iterable
from typing import Any, Final

import numpy as np

from protocol import (
    Command,
    FrameError,
    Message,
    RawSample,
    UartDecoder,
    decode_can,
    decode_can_message,
    encode_can,
    encode_uart,
)

COMMAND_QUEUE: Final = 256
OUT_BUFFER_MAX: Final = 1 << 16  # bytes held for a slow pty/TCP reader before frames are dropped
#: python-can's socketcand client reads its handshake replies with one recv(256) and compares
#: them whole, so nothing may follow "< ok >" in the same segment: wait before streaming.
SOCKETCAND_SETTLE_S: Final = 0.05

Frame = tuple[float, Message]
STAMP_WIDTH: Final = 17  # "SSSSSSSSSS.UUUUUU": 10-digit seconds, from 2001 to 2286


class Rendered:
    """Frames rendered once, before a real-time run, as the one byte string a link writes, so that
    sending them costs a slice and a write per batch instead of formatting each frame (`sim
    --play` and `--precompute`). Each frame's timestamp sits at the same place in it and has the
    same width, so `restamp` moves every frame to a new epoch in one numpy pass, with the digits
    that formatting each frame at that epoch gives (`socketcand_frame`'s rounding)."""

    def __init__(self, frames: list[Frame], texts: list[bytes], stamp_at: int) -> None:
        lengths = np.fromiter((len(x) for x in texts), np.int64, len(texts))
        self.ends = np.cumsum(lengths)
        self.blob = np.frombuffer(bytearray(b"".join(texts)), np.uint8)  # (writable: a bytearray's)
        t0 = frames[0][0] if frames else 0.0
        self.t_s = np.fromiter((t - t0 for t, _ in frames), float, len(frames))  # seconds from the first frame
        self._stamp_at = self.ends - lengths + stamp_at
        # what the run result counts of the frames sent, so that the frames need not be kept
        self.nodes = np.fromiter((m.node for _, m in frames), np.int64, len(frames))
        self.is_sample = np.fromiter((isinstance(m, RawSample) for _, m in frames), bool, len(frames))

    def restamp(self, epoch: float) -> None:
        """Every frame at epoch + its time; ValueError where the seconds do not have 10 digits."""
        t = epoch + self.t_s
        secs = np.floor(t)
        if len(t) and not (1e9 <= secs[0] and secs[-1] < 1e10):
            raise ValueError(f"epoch {epoch} has no 10-digit seconds")
        usecs = np.minimum(999999, np.rint((t - secs) * 1e6)).astype(np.int64)
        digits = np.empty((len(t), STAMP_WIDTH), np.uint8)
        digits[:, :10] = secs.astype(np.int64)[:, None] // 10 ** np.arange(9, -1, -1) % 10 + 48
        digits[:, 10] = ord(".")
        digits[:, 11:] = usecs[:, None] // 10 ** np.arange(5, -1, -1) % 10 + 48
        self.blob[self._stamp_at[:, None] + np.arange(STAMP_WIDTH)] = digits

    def upto(self, t_s: float) -> int:
        """How many frames are due by `t_s` (seconds from the first frame)."""
        return int(np.searchsorted(self.t_s, t_s, side="right"))

    def span(self, i: int, j: int) -> memoryview:
        """Frames i..j-1 as the bytes to write."""
        start = int(self.ends[i - 1]) if i else 0
        return self.blob.data[start : int(self.ends[j - 1]) if j else 0]


class Link(abc.ABC):
    kind: str = "link"

    def __init__(self) -> None:
        self.commands: asyncio.Queue[Command] = asyncio.Queue(COMMAND_QUEUE)
        self.counters: Counter[str] = Counter()
        #: True (as fast as possible): wait for slow readers. False (real time): drop for them.
        self.lossless = False

    @abc.abstractmethod
    async def start(self) -> dict[str, Any]:
        """Open the link; returns what a peer needs to connect (path, host, port...)."""

    @abc.abstractmethod
    async def send(self, frames: list[Frame]) -> None: ...

    def render(self, frames: list[Frame]) -> Rendered | None:
        """`frames` (times from the first) rendered for `send_rendered`, or None where this link
        renders each batch as it goes."""
        return None

    async def send_rendered(self, data: memoryview) -> None:
        raise NotImplementedError

    async def close(self) -> None:
        return None

    def _deliver(self, event: Message | FrameError) -> None:
        if isinstance(event, FrameError):
            self.counters[f"rx_{event.kind.value}"] += 1
        elif not isinstance(event, Command):
            self.counters["rx_not_command"] += 1
        else:
            try:
                self.commands.put_nowait(event)
                self.counters["rx_commands"] += 1
            except asyncio.QueueFull:
                self.counters["rx_dropped"] += 1


# --- python-can buses ----------------------------------------------------------------------


class CanBusLink(Link):
    kind = "can"

    def __init__(self, **bus_kwargs: Any) -> None:
        super().__init__()
        self._kwargs = bus_kwargs
        self._bus: Any = None
        self._notifier: Any = None

    async def start(self) -> dict[str, Any]:
        import can

        loop = asyncio.get_running_loop()
        self._bus = can.Bus(**self._kwargs)

        def on_message(msg: can.Message) -> None:  # runs in the Notifier's thread
            loop.call_soon_threadsafe(self._deliver, decode_can_message(msg))

        self._notifier = can.Notifier(self._bus, [on_message], timeout=0.1)
        return {"interface": self._kwargs.get("interface"), "channel": self._kwargs.get("channel")}

    async def send(self, frames: list[Frame]) -> None:
        import can

        for t, msg in frames:
            arbitration_id, data = encode_can(msg)
            self._bus.send(can.Message(timestamp=t, arbitration_id=arbitration_id, data=data, is_extended_id=False))

    async def close(self) -> None:
        if self._notifier is not None:
            self._notifier.stop()  # before bus.shutdown(): the thread must not recv on a closed bus
        if self._bus is not None:
            self._bus.shutdown()


# --- byte-stream helpers -------------------------------------------------------------------


class _FdWriter:
    """Non-blocking writes to a pty master with a bounded backlog; drops whole frames past it."""

    def __init__(self, fd: int, counters: Counter[str]) -> None:
        self.fd = fd
        self.counters = counters
        self.backlog = bytearray()
        self._loop = asyncio.get_running_loop()
        self._writing = False
        self.empty = asyncio.Event()
        self.empty.set()

    def write_frames(self, chunks: Iterable[bytes], lossless: bool = False) -> None:
        for chunk in chunks:
            if not lossless and len(self.backlog) + len(chunk) > OUT_BUFFER_MAX:
                self.counters["tx_dropped_frames"] += 1
                continue
            self.backlog += chunk
        self._flush()

    def _flush(self) -> None:
        while self.backlog:
            try:
                n = os.write(self.fd, self.backlog)
            except BlockingIOError:
                break
            except OSError as exc:
                if exc.errno in (errno.EIO, errno.EBADF):  # nobody at the other end
                    self.counters["tx_lost_bytes"] += len(self.backlog)
                    self.backlog.clear()
                    self.empty.set()
                    return
                raise
            del self.backlog[:n]
        want = bool(self.backlog)
        if want:
            self.empty.clear()
        else:
            self.empty.set()
        if want and not self._writing:
            self._loop.add_writer(self.fd, self._flush)
            self._writing = True
        elif not want and self._writing:
            self._loop.remove_writer(self.fd)
            self._writing = False

    def close(self) -> None:
        if self._writing:
            self._loop.remove_writer(self.fd)
            self._writing = False


class _Pty:
    """A pty pair in raw mode; we keep the slave open so the master never sees a hang-up."""

    def __init__(self) -> None:
        self.master, self.slave = pty.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)

    def close(self) -> None:
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)


class _PtyLink(Link):
    """A link on a pty of its own: the device path to open, a non-blocking writer on the master;
    a subclass reads what the host writes (`_read`) and frames what it sends (`_write`)."""

    def __init__(self) -> None:
        super().__init__()
        self._pty: _Pty | None = None
        self._writer: _FdWriter | None = None

    async def start(self) -> dict[str, Any]:
        self._pty = _Pty()
        self._writer = _FdWriter(self._pty.master, self.counters)
        asyncio.get_running_loop().add_reader(self._pty.master, self._on_readable)
        return {"device": self._pty.path}

    def _on_readable(self) -> None:
        raise NotImplementedError

    def _read(self) -> bytes:
        """What the host wrote, b"" when nothing is there or the pty is gone."""
        assert self._pty is not None
        try:
            return os.read(self._pty.master, 4096)
        except OSError:  # BlockingIOError and InterruptedError included
            return b""

    async def _write(self, chunks: Iterable[bytes]) -> None:
        assert self._writer is not None
        self._writer.write_frames(chunks, self.lossless)
        if self.lossless:
            await self._writer.empty.wait()

    async def close(self) -> None:
        if self._pty is not None:
            asyncio.get_running_loop().remove_reader(self._pty.master)
            if self._writer is not None:
                self._writer.close()
            self._pty.close()


class UartPty(_PtyLink):
    kind = "uart-pty"

    def __init__(self) -> None:
        super().__init__()
        self._decoder = UartDecoder()

    def _on_readable(self) -> None:
        for event in self._decoder.feed(self._read()):
            self._deliver(event)

    async def send(self, frames: list[Frame]) -> None:
        await self._write(encode_uart(m) for _, m in frames)


class SlcanPty(_PtyLink):
    """An SLCAN adapter on a pty: `t<id><dlc><data>\\r` frames, O/C/S/V commands answered."""

    kind = "slcan"

    def __init__(self) -> None:
        super().__init__()
        self._line = bytearray()
        self.open = False

    def _on_readable(self) -> None:
        assert self._writer is not None
        replies = []
        for byte in self._read():
            if byte in (0x0D, 0x07):
                replies.append(self._command(self._line.decode("ascii", "replace")))
                self._line.clear()
            elif len(self._line) < 64:
                self._line.append(byte)
        self._writer.write_frames(r for r in replies if r)

    def _command(self, line: str) -> bytes:
        if not line:
            return b""
        head = line[0]
        if head == "O":
            self.open = True
        elif head == "C":
            self.open = False
        elif head in "VvN":
            return {"V": b"V1013\r", "v": b"vSTM32\r", "N": b"NA123\r"}[head]
        elif head == "F":
            return b"F00\r"
        elif head == "t":
            try:
                arbitration_id, dlc = int(line[1:4], 16), int(line[4])
                data = bytes.fromhex(line[5 : 5 + 2 * dlc])
            except ValueError:
                self.counters["rx_bad_slcan"] += 1
                return b"\a"
            self._deliver(decode_can(arbitration_id, data))
            return b"z\r"
        elif head in "TrR":
            self.counters["rx_not_command"] += 1
            return b"z\r"
        return b"\r"

    async def send(self, frames: list[Frame]) -> None:
        if not self.open:
            self.counters["tx_channel_closed"] += len(frames)
            return
        out = []
        for _, msg in frames:
            arbitration_id, data = encode_can(msg)
            out.append(f"t{arbitration_id:03X}{len(data)}{data.hex().upper()}\r".encode())
        await self._write(out)


# --- TCP servers ---------------------------------------------------------------------------


class _TcpServer(Link):
    def __init__(self, host: str, port: int) -> None:
        super().__init__()
        self.host, self.port = host, port
        self._server: asyncio.base_events.Server | None = None
        self._clients: set[asyncio.StreamWriter] = set()
        self._tasks: set[asyncio.Task[None]] = set()

    async def start(self) -> dict[str, Any]:
        self._server = await asyncio.start_server(self._accept, self.host, self.port)
        self.port = self._server.sockets[0].getsockname()[1]
        return {"host": self.host, "port": self.port}

    def _accept(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.get_running_loop().create_task(self._serve(reader, writer), name=f"{self.kind}-client")
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            await self._session(reader, writer)
        except (ConnectionError, asyncio.IncompleteReadError):
            pass
        finally:
            self._clients.discard(writer)
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()

    @abc.abstractmethod
    async def _session(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None: ...

    def _broadcast(self, data: bytes, skip: asyncio.StreamWriter | None = None) -> None:
        for client in list(self._clients):
            if client is skip:
                continue
            if not self.lossless and client.transport.get_write_buffer_size() > OUT_BUFFER_MAX:
                self.counters["tx_dropped_batches"] += 1  # a slow client loses frames, others do not wait
                continue
            client.write(data)

    async def _drain(self) -> None:
        if self.lossless:
            await asyncio.gather(*(c.drain() for c in list(self._clients)), return_exceptions=True)

    async def wait_for_client(self) -> None:
        """Until a client can receive frames: for socketcand, once its rawmode handshake is done
        (a bare TCP accept is not enough: the client would miss the boot STATUS and samples)."""
        while not self._clients:
            await asyncio.sleep(0.01)

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
        for client in list(self._clients):
            client.close()
        for task in list(self._tasks):
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        if self._server is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 1.0)


class UartTcpServer(_TcpServer):
    kind = "uart-tcp"

    async def start(self) -> dict[str, Any]:
        info = await super().start()
        info["url"] = f"socket://{self.host}:{self.port}"
        return info

    async def _session(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._clients.add(writer)
        decoder = UartDecoder()
        while data := await reader.read(4096):
            for event in decoder.feed(data):
                self._deliver(event)

    async def send(self, frames: list[Frame]) -> None:
        if frames:
            self._broadcast(b"".join(encode_uart(m) for _, m in frames))
            await self._drain()


RENDER_EPOCH: Final = 1_000_000_000.0  # any 10-digit seconds: Rendered.restamp() overwrites them


def socketcand_frame(t: float, arbitration_id: int, data: bytes) -> str:
    secs = int(t)
    usecs = min(999999, round((t - secs) * 1e6))
    return f"< frame {arbitration_id:03X} {secs}.{usecs:06d} {data.hex().upper()} >"


class SocketcandServer(_TcpServer):
    """socketcand's ASCII protocol, rawmode only: `< hi >`, `< open ch >`, `< rawmode >`, frames."""

    kind = "socketcand"

    def __init__(self, host: str, port: int, channel: str = "vcan0") -> None:
        super().__init__(host, port)
        self.channel = channel

    async def start(self) -> dict[str, Any]:
        info = await super().start()
        info["channel"] = self.channel
        return info

    async def _session(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        writer.write(b"< hi >")
        await writer.drain()
        opened = False
        while True:
            raw = await reader.readuntil(b">")
            text = raw.decode("ascii", "replace").strip()
            start = text.rfind("<")
            words = text[start + 1 : -1].split() if start >= 0 else []
            if not words:
                continue
            if words[0] == "open" and len(words) == 2:
                if words[1] != self.channel:
                    writer.write(f"< error unknown channel {words[1]} >".encode())
                    return
                opened = True
                writer.write(b"< ok >")
            elif words[0] == "rawmode" and opened:
                writer.write(b"< ok >")
                await writer.drain()
                await asyncio.sleep(SOCKETCAND_SETTLE_S)
                self._clients.add(writer)
            elif words[0] == "send" and writer in self._clients:
                self._on_send(words[1:], writer)
            elif words[0] == "echo":
                writer.write(b"< echo >")
            else:
                self.counters["rx_bad_socketcand"] += 1

    def _on_send(self, words: list[str], sender: asyncio.StreamWriter) -> None:
        try:
            arbitration_id, dlc = int(words[0], 16), int(words[1], 16)
            data = bytes(int(b, 16) for b in words[2 : 2 + dlc])
            if len(data) != dlc:
                raise ValueError("short")
        except (ValueError, IndexError):
            self.counters["rx_bad_socketcand"] += 1
            return
        self._deliver(decode_can(arbitration_id, data, is_extended_id=len(words[0]) > 3))
        # a bus: every other client sees what one client sends
        self._broadcast(socketcand_frame(time.time(), arbitration_id, data).encode(), skip=sender)

    async def send(self, frames: list[Frame]) -> None:
        if frames:
            text = "".join(socketcand_frame(t, *encode_can(m)) for t, m in frames)
            self._broadcast(text.encode("ascii"))
            await self._drain()

    def render(self, frames: list[Frame]) -> Rendered | None:
        # "< frame XXX " puts the stamp at 12 (an 11-bit identifier is 3 hex digits)
        texts = [socketcand_frame(RENDER_EPOCH, *encode_can(m)).encode("ascii") for _, m in frames]
        return Rendered(frames, texts, stamp_at=12)

    async def send_rendered(self, data: memoryview) -> None:
        if data:
            self._broadcast(bytes(data))
            await self._drain()


# --- files ---------------------------------------------------------------------------------


class FileLink(Link):
    kind = "file"

    def __init__(self, path: pathlib.Path) -> None:
        super().__init__()
        self.path = path
        self._logger: Any = None
        self._fh: Any = None

    async def start(self) -> dict[str, Any]:
        suffix = self.path.suffix.lower()
        if suffix == ".bin":
            self._fh = self.path.open("wb")
        else:
            import can

            self._logger = can.Logger(str(self.path))
        return {"file": str(self.path)}

    async def send(self, frames: list[Frame]) -> None:
        if self._fh is not None:
            self._fh.write(b"".join(encode_uart(m) for _, m in frames))
            return
        import can

        for t, msg in frames:
            arbitration_id, data = encode_can(msg)
            self._logger(can.Message(timestamp=t, arbitration_id=arbitration_id, data=data,
                                     is_extended_id=False, channel="vcan0"))  # fmt: skip

    async def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
        if self._logger is not None:
            self._logger.stop()


FILE_SUFFIXES: Final = (".log", ".asc", ".blf", ".bin")
