"""socketcand's ASCII protocol (rawmode only): the parser both of the bridge's clients use, and
the python-can bus that `interface = "socketcand"` opens with `options.reader = "notifier"`
(the default reader, on the event loop, is bridge/sources/socketcand_loop.py).

`LineReader` takes what a read brought and returns the frames in it, without I/O: a line that is
not a frame is skipped and counted in `malformed` (the source reports it as `malformed_lines`),
as the UART decoder and the log readers skip and count; text without a `>` is held up to
`LINE_MAX` characters.

`SocketcandBus` is a python-can bus (a `can.BusABC`: the Notifier, the recorder's listeners and
`send` work as with any interface), written here rather than taken from python-can 4.6
(`can.interfaces.socketcand`) because that client cannot be run against a peer we do not control:

- its connect retries in a tight loop for 10 s, logging a warning per attempt, and its handshake
  reads each reply with one `recv` and no timeout: a peer that accepts TCP and never answers holds
  the opening thread and its socket for ever, one more each time the source retries;
- a frame line that does not parse (`< frame 185 1.0 zz >`) raises out of `recv` with the line
  still in its receive buffer, so the bus can never read past it and the source reopens in a loop;
- it does not notice that the server closed the connection.

Here connect and handshake share one deadline (`OPEN_DEADLINE_S`, shorter than the source's own
open timeout, so the opening thread always ends) and the socket is closed on any failure; a
closed connection raises, so the source reopens at once. Sends have a timeout
(`SEND_TIMEOUT_S`); one that times out part-way leaves the stream torn, so the bus then fails and
the source reopens it.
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
        self.lines = LineReader()  # fed by the receiving thread only
        self._rx: deque[can.Message] = deque()
        self._torn = False
        self._send_lock = threading.Lock()  # sends come from a thread each: one line at a time
        deadline = time.monotonic() + OPEN_DEADLINE_S
        self._sock = socket.create_connection((host, int(port)), timeout=OPEN_DEADLINE_S)
        try:
            if tcp_tune:
                self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._expect("hi", deadline)
            self._sock.settimeout(max(0.01, deadline - time.monotonic()))  # 0 would mean non-blocking
            self._sock.sendall(open_command(channel))
            self._expect("ok", deadline)
            self._sock.sendall(RAWMODE)
            self._expect("ok", deadline)
            self._sock.settimeout(SEND_TIMEOUT_S)  # recv only after select, so this bounds sends
        except BaseException:
            self._sock.close()
            raise
        self._feed("")  # frames that came in the same segment as the last reply
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    @property
    def malformed(self) -> int:
        return self.lines.malformed

    @property
    def last_malformed(self) -> str:
        return self.lines.last_malformed

    def _expect(self, word: str, deadline: float) -> None:
        """Read one `< ... >` reply before `deadline`; it must be `< word >`."""
        while (reply := self.lines.reply()) is None:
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
            self.lines.hold(data)
        check_reply(reply, word)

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
        self._feed(data)
        return (self._rx.popleft() if self._rx else None), False

    def _feed(self, data: bytes | str) -> None:
        channel = self.channel
        for can_id, timestamp, payload, extended, error in self.lines.feed(data):
            self._rx.append(can.Message(timestamp=timestamp, arbitration_id=can_id, data=payload,
                                        is_extended_id=extended, is_error_frame=error, is_rx=True,
                                        channel=channel))  # fmt: skip

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        try:
            with self._send_lock:
                self._sock.sendall(send_command(msg.arbitration_id, bytes(msg.data[: msg.dlc]), msg.is_extended_id))
        except TimeoutError as exc:
            self._torn = True
            raise can.CanOperationError(f"socketcand: send not taken within {SEND_TIMEOUT_S:g} s") from exc
        except OSError as exc:
            raise can.CanOperationError(f"socketcand: send failed: {exc}") from exc

    def shutdown(self) -> None:
        super().shutdown()
        self._sock.close()


# --- the protocol, without I/O: what both clients feed their reads to ---------------------------

#: a frame line: (arbitration_id, the server's timestamp, data, is_extended_id, is_error_frame)
Frame = tuple[int, float, bytes, bool, bool]


def open_command(channel: str) -> bytes:
    return f"< open {channel} >".encode("ascii")


RAWMODE: Final = b"< rawmode >"


def send_command(arbitration_id: int, data: bytes, extended: bool) -> bytes:
    can_id = f"{arbitration_id & CAN_EXT_MAX:08X}" if extended else f"{arbitration_id & CAN_STD_MAX:03X}"
    return f"< send {can_id} {len(data):X} {' '.join(f'{b:02X}' for b in data)} >".encode("ascii")


def check_reply(reply: str, word: str) -> None:
    """`reply` (a whole `< ... >` line) must be `< word >`."""
    if reply[reply.rfind("<") + 1 : -1].split() != [word]:
        raise can.CanInitializationError(f"socketcand handshake: expected '< {word} >', got {reply.strip()[:80]!r}")


class LineReader:
    """socketcand's ASCII stream in, frames out; no I/O (both clients feed it what they read).

    Lines that are not frames are skipped and counted in `malformed`; text without a `>` is held
    up to LINE_MAX characters. A read made only of well-formed standard-frame lines (what a
    socketcand server sends, and nearly every read) is parsed by one regular expression over the
    read; any other read goes line by line, with the same result for the lines both would take.
    """

    def __init__(self) -> None:
        self.text = ""  # held: the start of a line whose '>' has not come yet
        self.malformed = 0
        self.last_malformed = ""  # the latest line skipped, capped, for the log

    def hold(self, data: bytes) -> None:
        """Keep a read made during the handshake, for `reply` (and, after it, `feed("")`)."""
        self.text += data.decode("ascii", "replace")

    def reply(self) -> str | None:
        """The next whole `< ... >` line held, taken out; None while its '>' has not come."""
        end = self.text.find(">")
        if end < 0:
            if len(self.text) > LINE_MAX:
                raise can.CanInitializationError(f"socketcand handshake: no reply in {self.text[:40]!r}...")
            return None
        reply, self.text = self.text[: end + 1], self.text[end + 1 :]
        return reply

    def feed(self, data: bytes | str) -> list[Frame]:
        buf = self.text + (data if isinstance(data, str) else data.decode("ascii", "replace"))
        whole = buf.rfind(">") + 1
        if whole:
            head = buf[:whole]
            found = _FAST_LINE.findall(head)
            # every character of the head in a well-formed line: nothing between them to look at
            if sum(len(i) + len(t) + len(d) for i, t, d in found) + _FAST_FIXED * len(found) == whole:
                frames: list[Frame] = [(int(i, 16), float(t), bytes.fromhex(d), False, False) for i, t, d in found]
                self.text = ""
                frames += self._scan(buf[whole:])
                return frames
        self.text = ""
        return self._scan(buf)

    def _scan(self, buf: str) -> list[Frame]:
        """Line by line: `buf` is what is held plus a read."""
        frames: list[Frame] = []
        pos = 0
        while True:
            start = buf.find("<", pos)
            if start < 0:  # text after the last line: held, so that a run of it counts once however it is cut
                break
            if buf[pos:start].strip():
                self._skip(buf[pos:start])  # text outside any line
            pos = start
            end = buf.find(">", start)
            if end < 0:
                break
            nested = buf.rfind("<", start + 1, end)
            if nested >= 0:  # a '<' inside: what came before it was a torn line
                self._skip(buf[start:nested])
                start = nested
            frame = parse_line(buf[start + 1 : end])
            if frame is None:
                self._skip(buf[start : end + 1])
            elif frame is not IGNORED:
                frames.append(frame)
            pos = end + 1
        rest = buf[pos:]
        if len(rest) > LINE_MAX:
            if rest.strip():
                self._skip(rest)
            rest = ""
        self.text = rest
        return frames

    def _skip(self, text: str) -> None:
        self.malformed += 1
        self.last_malformed = text.strip()[:80]


#: a standard frame line as a socketcand server writes it, data in one word: the fast path
_FAST_LINE: Final = re.compile(r"< frame ([0-7][0-9A-F]{2}) ([0-9]+\.[0-9]+) ((?:[0-9A-F]{2}){0,8}) >")
_FAST_FIXED: Final = len("< frame    >")  # the characters of such a line outside its three groups
_HEX: Final = re.compile(r"[0-9A-Fa-f]+")
_TIME: Final = re.compile(r"[0-9]+(\.[0-9]+)?")  # secs.usecs
#: a line that is understood and carries no frame (a server's `< echo >` or `< ok >`)
IGNORED: Final[Frame] = (0, 0.0, b"", False, False)


def parse_line(inner: str) -> Frame | None:
    """A `< ... >` line's inside as a frame; IGNORED for a reply that is not a frame; None if it
    does not parse. A frame is `frame <hex id> <secs.usecs> <hex data>`, the data in one word
    (socketcand) or one word per byte; an error frame `error <hex id> <secs.usecs>`."""
    words = inner.split()
    if not words:
        return None
    if words[0] in ("ok", "echo") and len(words) == 1:
        return IGNORED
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
        return (can_id, timestamp, b"\x00", True, True)  # as python-can's client had it
    if len(data) > CLASSIC_DATA_MAX:
        return None
    return (can_id, timestamp, data, extended, False)


def make_bus(kwargs: dict[str, Any]) -> can.BusABC:
    """`can.Bus(**kwargs)`, except that interface "socketcand" (in the kwargs or python-can's own
    config) opens a SocketcandBus with the same keys."""
    config = can.util.load_config(config=dict(kwargs))
    if config.get("interface") != "socketcand":
        return can.Bus(**kwargs)
    del config["interface"]
    return SocketcandBus(**config)
