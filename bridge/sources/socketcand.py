"""The socketcand client the CAN source uses for `interface = "socketcand"` (rawmode only).

A python-can bus (a `can.BusABC`: the Notifier, the recorder's listeners and `send` work as with
any interface), written here rather than taken from python-can 4.6 (`can.interfaces.socketcand`)
because that client cannot be run against a peer we do not control:

- its connect retries in a tight loop for 10 s, logging a warning per attempt, and its handshake
  reads each reply with one `recv` and no timeout: a peer that accepts TCP and never answers holds
  the opening thread and its socket for ever, one more each time the source retries;
- a frame line that does not parse (`< frame 185 1.0 zz >`) raises out of `recv` with the line
  still in its receive buffer, so the bus can never read past it and the source reopens in a loop;
- it does not notice that the server closed the connection.

Here connect and handshake share one deadline (`OPEN_DEADLINE_S`, shorter than the source's own
open timeout, so the opening thread always ends) and the socket is closed on any failure; a line
that is not a frame is skipped and counted in `malformed` (the source reports it as
`malformed_lines`), as the UART decoder and the log readers skip and count; text without a `>`
is held up to `LINE_MAX` characters; a closed connection raises, so the source reopens at once.
Sends have a timeout (`SEND_TIMEOUT_S`); one that times out part-way leaves the stream torn, so
the bus then fails and the source reopens it.
"""

from __future__ import annotations

import math
import re
import select
import socket
import threading
import time
from collections import deque
from typing import Any, Final

import can

OPEN_DEADLINE_S: Final = 5.0  # connect plus the three handshake replies
SEND_TIMEOUT_S: Final = 1.0
LINE_MAX: Final = 256  # a frame line is under 60 characters; text without '>' past this is junk
RECV_SIZE: Final = 65536
CAN_STD_MAX: Final = 0x7FF
CAN_EXT_MAX: Final = 0x1FFFFFFF
CLASSIC_DATA_MAX: Final = 8


class SocketcandBus(can.BusABC):
    """A socketcand server's CAN channel, in rawmode: `SocketcandBus(channel, host=, port=)`."""

    def __init__(self, channel: str, host: str, port: int, tcp_tune: bool = False,
                 can_filters: Any = None, **kwargs: Any) -> None:  # fmt: skip
        self.channel = channel
        self.channel_info = f"socketcand on {channel}@{host}:{port}"
        self.malformed = 0  # lines skipped; written by the receiving thread only
        self.last_malformed = ""  # the latest of them, capped, for the log
        self._rx: deque[can.Message] = deque()
        self._text = ""
        self._torn = False
        self._send_lock = threading.Lock()  # sends come from a thread each: one line at a time
        deadline = time.monotonic() + OPEN_DEADLINE_S
        self._sock = socket.create_connection((host, int(port)), timeout=OPEN_DEADLINE_S)
        try:
            if tcp_tune:
                self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._expect("hi", deadline)
            self._sock.settimeout(max(0.01, deadline - time.monotonic()))  # 0 would mean non-blocking
            self._sock.sendall(f"< open {channel} >".encode("ascii"))
            self._expect("ok", deadline)
            self._sock.sendall(b"< rawmode >")
            self._expect("ok", deadline)
            self._sock.settimeout(SEND_TIMEOUT_S)  # recv only after select, so this bounds sends
        except BaseException:
            self._sock.close()
            raise
        self._feed("")  # frames that came in the same segment as the last reply
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    def _expect(self, word: str, deadline: float) -> None:
        """Read one `< ... >` reply before `deadline`; it must be `< word >`."""
        while (end := self._text.find(">")) < 0:
            if len(self._text) > LINE_MAX:
                raise can.CanInitializationError(f"socketcand handshake: no reply in {self._text[:40]!r}...")
            left = deadline - time.monotonic()
            if left <= 0:
                raise can.CanInitializationError(
                    f"socketcand handshake: no '< {word} >' within {OPEN_DEADLINE_S:g} s ({self.channel_info})"
                )
            self._sock.settimeout(left)
            try:
                data = self._sock.recv(RECV_SIZE)
            except TimeoutError:
                continue
            if not data:
                raise can.CanInitializationError(f"socketcand handshake: the server closed the connection "
                                                 f"before '< {word} >'")  # fmt: skip
            self._text += data.decode("ascii", "replace")
        reply, self._text = self._text[: end + 1], self._text[end + 1 :]
        words = reply[reply.rfind("<") + 1 : -1].split()
        if words != [word]:
            raise can.CanInitializationError(f"socketcand handshake: expected '< {word} >', got {reply.strip()[:80]!r}")

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._rx:
            return self._rx.popleft(), False
        if self._torn:
            raise can.CanOperationError("socketcand: a send timed out part-way; the stream is torn")
        try:
            readable, _, _ = select.select([self._sock], [], [], timeout)
            if not readable:
                return None, False
            data = self._sock.recv(RECV_SIZE)
        except OSError as exc:
            raise can.CanOperationError(f"socketcand: receive failed: {exc}") from exc
        if not data:
            raise can.CanOperationError(f"socketcand: the server closed the connection ({self.channel_info})")
        self._feed(data.decode("ascii", "replace"))
        return (self._rx.popleft() if self._rx else None), False

    def _feed(self, text: str) -> None:
        buf = self._text + text
        pos = 0
        while True:
            start = buf.find("<", pos)
            if start < 0:
                if buf[pos:].strip():
                    self._skip(buf[pos:])  # text outside any line
                pos = len(buf)
                break
            if buf[pos:start].strip():
                self._skip(buf[pos:start])
            pos = start
            end = buf.find(">", start)
            if end < 0:
                break
            nested = buf.rfind("<", start + 1, end)
            if nested >= 0:  # a '<' inside: what came before it was a torn line
                self._skip(buf[start:nested])
                start = nested
            msg = parse_line(buf[start + 1 : end])
            if msg is None:
                self._skip(buf[start : end + 1])
            elif msg is not _IGNORED:
                msg.channel = self.channel
                self._rx.append(msg)
            pos = end + 1
        rest = buf[pos:]
        if len(rest) > LINE_MAX:
            self._skip(rest)
            rest = ""
        self._text = rest

    def _skip(self, text: str) -> None:
        self.malformed += 1
        self.last_malformed = text.strip()[:80]

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.is_extended_id:
            can_id = f"{msg.arbitration_id & CAN_EXT_MAX:08X}"
        else:
            can_id = f"{msg.arbitration_id & CAN_STD_MAX:03X}"
        data = " ".join(f"{b:02X}" for b in msg.data[: msg.dlc])
        try:
            with self._send_lock:
                self._sock.sendall(f"< send {can_id} {msg.dlc:X} {data} >".encode("ascii"))
        except TimeoutError as exc:
            self._torn = True
            raise can.CanOperationError(f"socketcand: send not taken within {SEND_TIMEOUT_S:g} s") from exc
        except OSError as exc:
            raise can.CanOperationError(f"socketcand: send failed: {exc}") from exc

    def shutdown(self) -> None:
        super().shutdown()
        self._sock.close()


_HEX: Final = re.compile(r"[0-9A-Fa-f]+")
_TIME: Final = re.compile(r"[0-9]+(\.[0-9]+)?")  # secs.usecs
#: a line that is understood and carries no frame (a server's `< echo >` or `< ok >`)
_IGNORED: Final = can.Message()


def parse_line(inner: str) -> can.Message | None:
    """A `< ... >` line's inside as a CAN message; _IGNORED for a reply that is not a frame;
    None if it does not parse. A frame is `frame <hex id> <secs.usecs> <hex data>`, the data in
    one word (socketcand) or one word per byte; an error frame `error <hex id> <secs.usecs>`."""
    words = inner.split()
    if not words:
        return None
    if words[0] in ("ok", "echo") and len(words) == 1:
        return _IGNORED
    # int() and float() also take signs, 0x, digit separators, nan and exponents: none is socketcand's
    if (
        words[0] not in ("frame", "error")
        or len(words) < 3
        or not _HEX.fullmatch(words[1])
        or not _TIME.fullmatch(words[2])
    ):
        return None
    try:
        data = bytes.fromhex("".join(words[3:]))
    except ValueError:
        return None
    can_id, timestamp, extended = int(words[1], 16), float(words[2]), len(words[1]) != 3
    if not math.isfinite(timestamp) or can_id > (CAN_EXT_MAX if extended else CAN_STD_MAX):  # 400 digits: inf
        return None
    if words[0] == "error":
        return can.Message(timestamp=timestamp, arbitration_id=can_id, is_error_frame=True, data=b"\x00",
                           is_extended_id=True, is_rx=True)  # fmt: skip
    if len(data) > CLASSIC_DATA_MAX:
        return None
    return can.Message(timestamp=timestamp, arbitration_id=can_id, data=data, is_extended_id=extended, is_rx=True)


def make_bus(kwargs: dict[str, Any]) -> can.BusABC:
    """`can.Bus(**kwargs)`, except that interface "socketcand" (in the kwargs or python-can's own
    config) opens a SocketcandBus with the same keys."""
    config = can.util.load_config(config=dict(kwargs))
    if config.get("interface") != "socketcand":
        return can.Bus(**kwargs)
    del config["interface"]
    return SocketcandBus(**config)
