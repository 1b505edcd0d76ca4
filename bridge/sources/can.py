"""A python-can bus as a source (any interface python-can has; bridge/sources/base.py says how
sources run). Reception goes through python-can's Notifier in its thread mode (see base.py).

`interface = "socketcand"` is read on the event loop by bridge/sources/socketcand_loop.py (a
subclass of this one); with `options.reader = "notifier"` it opens bridge/sources/socketcand.py's
bus instead of python-can's (that module says why) and is read here. `interface = "slcan"` on a
serial device is read on the event loop by bridge/sources/slcan_loop.py (a subclass too); with
`options.reader = "notifier"`, or a pyserial URL for a channel, python-can's slcanBus is read
here. A bus opens in a thread of its own; while one is still opening (a driver
that blocks past the open timeout) no second is started, so a retrying source holds at most one
opening thread and whatever it opened. Counts kept on the far side of the thread boundary (the
Notifier's buffer drops, `thread_dropped`; socketcand's skipped lines, `malformed_lines`) are
brought into the source's counters as frames arrive and when the bus closes.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from typing import Any, Final

from protocol import Command, decode_can_message, encode_can
from protocol.can_codec import NODE_MASK

from ..buffer import DropOldest, ThreadFeeder
from ..config import SourceConfig
from ..errors import SourceError
from .base import NOTIFIER_TIMEOUT_S, SEND_TIMEOUT_S, THREAD_BUFFER, Item, Source, log, reason

COUNTERS_S: Final = 1.0  # how often counts kept in the bus's thread are brought over without frames


class CanSource(Source):
    """Any python-can bus. Keys the config leaves out come from python-can's own config."""

    def __init__(self, config: SourceConfig, out: DropOldest[Item]) -> None:
        super().__init__(config, out)
        self._bus: Any = None
        self._notifier: Any = None
        self._failed: asyncio.Future[BaseException] | None = None
        self.listeners: list[Any] = []  # extra python-can listeners (the recorder)
        self._opening: threading.Thread | None = None
        self._feeder: ThreadFeeder[Any] | None = None
        self._counted = {"thread_dropped": 0, "malformed_lines": 0}  # of the open bus, already in counters

    def describe(self) -> str:
        return f"can interface={self.config.interface} channel={self.config.channel}"

    def bus_kwargs(self) -> dict[str, Any]:
        kwargs: dict[str, Any] = dict(self.config.options)
        kwargs.pop("reader", None)  # ours (socketcand_loop.py), not the interface's
        for key in ("interface", "channel", "bitrate"):
            value = getattr(self.config, key)
            if value is not None:
                kwargs[key] = value
        if self.config.nodes:  # the kernel or the adapter drops the others; python-can filters the rest itself
            kwargs["can_filters"] = node_filters(self.config.nodes)
        return kwargs

    async def _open(self) -> None:
        import can

        from .socketcand import make_bus

        if self._opening is not None and self._opening.is_alive():
            raise SourceError("the previous attempt to open the bus has not returned yet (not starting another)")
        loop = asyncio.get_running_loop()
        opened: asyncio.Future[Any] = loop.create_future()

        def open_bus() -> None:  # a daemon thread: a driver may block in its constructor
            try:
                bus = make_bus(self.bus_kwargs())
            except BaseException as exc:
                loop.call_soon_threadsafe(_settle, opened, None, exc)
            else:
                loop.call_soon_threadsafe(_settle, opened, bus, None)

        self._opening = threading.Thread(target=open_bus, name=f"open {self.name}", daemon=True)
        self._opening.start()
        self._bus = await opened
        self._counted = dict.fromkeys(self._counted, 0)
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

    def _sync_counters(self, bus: Any, feeder: ThreadFeeder[Any] | None) -> None:
        if bus is None:  # a batch drained after the bus closed: counted at its close
            return
        now = {"thread_dropped": 0 if feeder is None else feeder.dropped,
               "malformed_lines": getattr(bus, "malformed", 0)}  # fmt: skip
        if now["malformed_lines"] and not self.counters["malformed_lines"]:  # the first on any connection
            log.warning("source %s: skipped a line that is not a frame (%r); further ones are counted in "
                        "malformed_lines", self.name, getattr(bus, "last_malformed", ""))  # fmt: skip
        for key, value in now.items():
            if value != self._counted[key]:
                self.counters[key] += value - self._counted[key]
                self._counted[key] = value

    def _on_frames(self, msgs: list[Any]) -> None:
        self.last_rx = asyncio.get_running_loop().time()
        self._sync_counters(self._bus, self._feeder)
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
        # the counters from the far side of the thread are synced also when no frame comes
        await self._until_failed(self._failed, lambda exc: f"bus failed: {reason(exc)}",
                                 tick=lambda: self._sync_counters(self._bus, self._feeder), tick_s=COUNTERS_S)  # fmt: skip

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
        self._sync_counters(bus, self._feeder)
        self._feeder = None

    async def send(self, cmd: Command) -> None:
        import can

        bus = self._bus
        if bus is None:
            raise SourceError(f"source {self.name} is not connected")
        arbitration_id, data = encode_can(cmd)
        msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)
        async with asyncio.timeout(SEND_TIMEOUT_S * 2):  # (not wait_for: see UartSource._close)
            await asyncio.to_thread(bus.send, msg, SEND_TIMEOUT_S)


def node_filters(nodes: frozenset[int]) -> list[dict[str, Any]]:
    """python-can `can_filters` that pass every frame type of these nodes (`id = (type << 7) | node`)."""
    return [{"can_id": node, "can_mask": NODE_MASK, "extended": False} for node in sorted(nodes)]


def _settle(fut: asyncio.Future[Any], value: Any, exc: BaseException | None) -> None:
    if fut.done():  # cancelled while the thread was opening: close what it opened
        if value is not None:
            threading.Thread(target=value.shutdown, daemon=True).start()
        return
    if exc is not None:
        fut.set_exception(exc)
    else:
        fut.set_result(value)
