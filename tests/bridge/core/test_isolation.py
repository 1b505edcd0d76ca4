"""One part must not stall or push out the rest: one node id on two sources, a flooding source, a
slow pipeline step, a burst of smoothed estimates. The real Service and Dispatcher in-process, fed
through each source's own input buffer (what the source task writes to); the dispatcher is a
subclass of the real one where a test injects a slow step or a burst."""

# ruff: noqa: SLF001  the tests run the service's own tasks (_dispatch, _housekeeping...) one by one

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import socket
import threading
import time
from collections.abc import Awaitable, Callable, Coroutine
from typing import Any

import aiomqtt
import paho.mqtt.client as paho
import pytest

from bridge import config as config_mod
from bridge.core import service as service_mod
from bridge.core.dispatch import Dispatcher
from bridge.core.service import Service
from bridge.pipeline import Estimate
from bridge.pipeline.estimate import EstimateKind
from bridge.sources import base as sources_base
from protocol import FrameError, Message, Mode, RawSample, Status, StatusFlag
from protocol.uart import encode_uart
from tests.support import PrivateBroker, until

NODE_TIMEOUT_S = 2.0  # the smallest the config takes


def _config(sources: tuple[str, ...] = ("a", "b"), mqtt: bool = False, **pipeline: Any) -> config_mod.Config:
    return config_mod.parse({
        "mqtt": {"enabled": mqtt, "publish_rate_hz": 100_000.0, "state_interval_s": 1000.0},
        "pipeline": {"node_timeout_s": NODE_TIMEOUT_S, **pipeline},
        "sources": [{"name": n, "type": "uart", "port": "socket://127.0.0.1:9"} for n in sources],
    })  # fmt: skip


def _put(service: Service, source: str, events: list[Message], t: float = 0.0) -> None:
    """What the source task does with the frames it decoded."""
    out = next(s for s in service.sources if s.name == source).out
    out.put_many((source, t, e) for e in events)


class _Recording(Dispatcher):
    """The real dispatcher, remembering the order it was fed in."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.order: list[Message | FrameError] = []

    def feed(self, t: float, event: Message | FrameError) -> list[Estimate]:
        self.order.append(event)
        return super().feed(t, event)


@contextlib.asynccontextmanager
async def _running(*coros: Coroutine[Any, Any, None]):  # type: ignore[no-untyped-def]
    tasks = [asyncio.create_task(c) for c in coros]
    try:
        yield tasks
    finally:
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task


def _samples(node: int, n: int, start: int = 0) -> list[Message]:
    return [RawSample(node, (start + i) & 0xFFFF, 0, 0, 4096) for i in range(n)]


async def until_async(condition: Callable[[], Awaitable[bool]], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not await condition():
        if time.monotonic() > deadline:
            raise TimeoutError(f"not within {timeout:.0f} s: {what}")
        await asyncio.sleep(0.1)


# --- one node id on two sources --------------------------------------------------------------


async def test_a_node_id_on_a_second_source_is_refused_counted_logged_once_and_shown(
        caplog: pytest.LogCaptureFixture) -> None:  # fmt: skip
    service = Service(_config())
    service.dispatcher = _Recording(service.config, store=service.store)
    service.sources[0].connected = True  # what its run() sets: a's link is up while b claims the node
    with caplog.at_level(logging.WARNING, "accelbridge"):
        async with _running(service._dispatch()):
            _put(service, "a", _samples(5, 50))
            await until(lambda: len(service.dispatcher.order) == 50, 10, "a's frames fed")
            for i in range(3):  # the second board: its own seq, interleaved with the first's
                _put(service, "b", _samples(5, 40, start=30_000 + 40 * i))
                _put(service, "a", _samples(5, 10, start=50 + 10 * i))
            await until(lambda: not len(service.input), 10, "everything dispatched")
    fed = service.dispatcher.order
    assert len(fed) == 80 and all(e.seq < 30_000 for e in fed if isinstance(e, RawSample))  # only a's
    assert service.node_source[5].name == "a"
    assert service.counters["node_claims_refused"] == 120
    state = service._describe(5, service.dispatcher.pipelines[5])
    assert state["source"] == "a" and state["claimed_by"] == {"b": 120}
    lines = [r for r in caplog.records if "node 5" in r.getMessage() and "source b" in r.getMessage()]
    assert len(lines) == 1, [r.getMessage() for r in caplog.records]


async def test_a_node_that_went_offline_may_come_back_on_another_source() -> None:
    service = Service(_config())
    async with _running(service._dispatch()):
        _put(service, "a", _samples(5, 20))
        await until(lambda: not len(service.input), 10, "a's frames dispatched")
        service.node_online[5] = False  # what housekeeping sets after node_timeout_s of silence
        _put(service, "b", _samples(5, 20, start=100))
        await until(lambda: not len(service.input), 10, "b's frames dispatched")
    assert service.node_source[5].name == "b"
    assert "claimed_by" not in service._describe(5, service.dispatcher.pipelines[5])


async def test_a_board_moved_to_another_link_is_handed_over_at_once_in_one_line(
        caplog: pytest.LogCaptureFixture) -> None:  # fmt: skip
    """Two real UART sources over TCP: the board on a, a's link closed (unplugged), then the board
    on b. b takes the node on its first frame (a cannot be carrying it), not node_timeout_s later
    with b's frames dropped in between; one line says so, none calls it two boards."""
    writers: dict[str, asyncio.StreamWriter] = {}

    def serve(name: str) -> Callable[[asyncio.StreamReader, asyncio.StreamWriter], Awaitable[None]]:
        async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            writers[name] = writer

        return handle

    servers = {n: await asyncio.start_server(serve(n), "127.0.0.1", 0) for n in ("a", "b")}
    cfg = config_mod.parse({
        "mqtt": {"enabled": False},
        "pipeline": {"node_timeout_s": NODE_TIMEOUT_S},
        "sources": [{"name": n, "type": "uart", "port": f"socket://127.0.0.1:{s.sockets[0].getsockname()[1]}"}
                    for n, s in servers.items()],
    })  # fmt: skip
    service = Service(cfg)
    fed = service.dispatcher.node_frames
    with caplog.at_level(logging.INFO, "accelbridge.service"):
        async with _running(service._dispatch(), *(s.run() for s in service.sources)):
            await until(lambda: len(writers) == 2, 20, "both links connected")
            writers["a"].write(b"".join(encode_uart(m) for m in _samples(5, 50)))
            await until(lambda: fed["RawSample", 5] == 50, 20, "a's frames fed")
            servers["a"].close()  # unplugged: a's link closes and cannot reopen
            writers["a"].close()
            await until(lambda: not service.sources[0].connected, 20, "a disconnected")
            writers["b"].write(b"".join(encode_uart(m) for m in _samples(5, 50, start=50)))
            await until(lambda: fed["RawSample", 5] == 100, 20, "b's frames fed to node 5")
    for server in servers.values():
        server.close()
    assert service.node_source[5].name == "b" and not service.counters["node_claims_refused"]
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("node 5")]
    assert len(lines) == 1 and "source b" in lines[0], lines


# --- per-source fairness -----------------------------------------------------------------------


@pytest.mark.parametrize("order", [("flood", "quiet"), ("quiet", "flood")])
async def test_a_flooding_source_delays_another_sources_frames_by_one_chunk_at_most(order: tuple[str, str]) -> None:
    service = Service(_config(order))
    service.dispatcher = _Recording(service.config, store=service.store)
    flood = [e for i in range(2_000) for e in _samples(2 + i % 8, 1, start=i)]  # valid frames, ids 2-9
    _put(service, "flood", flood * 5)
    _put(service, "quiet", _samples(1, 3))
    async with _running(service._dispatch()):
        await until(lambda: not len(service.input), 30, "everything dispatched")
    nodes = [getattr(e, "node", None) for e in service.dispatcher.order]
    first = nodes.index(1)
    assert first <= service_mod.INPUT_CHUNK, first  # (one shared queue: behind all 10,000)
    assert len(nodes) == 10_003


FLOOD_COST_S = 0.001  # one flood frame's pipeline time, on the dispatcher's clock (a fake one)
QUIET_COST_S = 0.00001
SMOOTHING_COST_S = 0.02  # one quiet frame that ends a rest: its smoothing pass (13 to 34 ms measured)


class _Costly(_Recording):
    """The real dispatcher, each frame advancing a fake dispatcher clock by what it costs: a
    flood frame 100 times a quiet one. Each flood frame fed puts the next quiet frame into the
    quiet lane when it is empty (a board's next sample, arriving mid-round), noting the round."""

    def __init__(self, service: Service, quiet_frames: int, *, batch: int = 1, costly: int = -1) -> None:
        super().__init__(service.config, store=service.store)
        self.service, self.quiet_left = service, quiet_frames
        self.batch = batch  # quiet frames put at once (one read's worth)
        self.costly = costly  # the index of the quiet frame that costs SMOOTHING_COST_S (a smoothing pass)
        self.now = 0.0
        self.flood_s = 0.0
        self.put_in: list[int] = []  # round in which each quiet frame was put
        self.fed_in: list[int] = []  # round in which each was fed

    def clock(self) -> float:
        return self.now

    def feed(self, t: float, event: Message | FrameError) -> list[Estimate]:
        if getattr(event, "node", None) == 1:
            self.now += SMOOTHING_COST_S if len(self.fed_in) == self.costly else QUIET_COST_S
            self.fed_in.append(self.service.rounds)
        else:
            self.now += FLOOD_COST_S
            self.flood_s += FLOOD_COST_S
            quiet = self.service.input.lane("quiet")
            if self.quiet_left and not len(quiet):
                n = min(self.batch, self.quiet_left)
                self.quiet_left -= n
                _put(self.service, "quiet", _samples(1, n, start=len(self.put_in)))
                self.put_in += [self.service.rounds] * n
        return super().feed(t, event)


async def test_a_flood_gets_its_share_of_each_dispatcher_round_whatever_its_frames_cost(
        monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    """Deficit round robin, counted on the dispatcher's own clock (a fake one, so that the machine's
    speed plays no part): a flood whose frames cost 100 times a quiet source's gets no more than
    its quantum of pipeline time per round (what a turn overran is paid back out of its next
    turns), and the quiet source's frame is fed in the round it arrived in or the next."""
    service = Service(_config(("flood", "quiet")))
    dispatcher = _Costly(service, quiet_frames=200)
    service.dispatcher = dispatcher
    monkeypatch.setattr(service_mod, "_clock", dispatcher.clock)
    flood = [e for i in range(2_000) for e in _samples(2 + i % 8, 1, start=i)]
    _put(service, "flood", flood)
    async with _running(service._dispatch()):
        await until(lambda: not len(service.input), 30, "everything dispatched")
    lag = [fed - put for put, fed in zip(dispatcher.put_in, dispatcher.fed_in, strict=True)]
    # (the quiet frames' count is checked last: fewer of them are put when the flood gets more turns)
    assert max(lag) <= 1, lag  # (a turn per lane per round: before, a 2 ms slice per batch for all)
    # its quantum a round, plus what one step of DISPATCH_STEP frames overran (then paid back)
    share = service.rounds * service_mod.DISPATCH_QUANTUM_S + service_mod.DISPATCH_STEP * FLOOD_COST_S
    assert dispatcher.flood_s <= share, (dispatcher.flood_s, service.rounds)
    assert dispatcher.flood_s > 0.5 * share  # a flood alone in its lane gets the rounds the quiet one leaves
    assert len(dispatcher.put_in) == 200 and len(dispatcher.order) == 2_000 + 200


async def test_a_quiet_source_sits_out_no_rounds_for_one_costly_frame_of_its_own_under_a_flood(
        monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    """On the same fake clock: the quiet source's frames come ten at a time (one read), and its
    600th costs 20 ms (a smoothing pass), 40 quanta. Having used less than its share until then, it
    pays that from what it saved: none of its frames waits past the next round, and it sits out no
    round. (With nothing saved, DISPATCH_SAVED_S = 0, the two frames after the costly one's step
    waited 41 rounds of the flood.) The flood, which never empties its lane, saves nothing: its
    share is as in the test above."""
    service = Service(_config(("flood", "quiet")))
    dispatcher = _Costly(service, quiet_frames=800, batch=10, costly=600)
    service.dispatcher = dispatcher
    monkeypatch.setattr(service_mod, "_clock", dispatcher.clock)
    flood = [e for i in range(2_000) for e in _samples(2 + i % 8, 1, start=i)]
    _put(service, "flood", flood)
    async with _running(service._dispatch()):
        await until(lambda: not len(service.input), 30, "everything dispatched")
    assert len(dispatcher.put_in) == 800 == len(dispatcher.fed_in), len(dispatcher.put_in)
    lag = [fed - put for put, fed in zip(dispatcher.put_in, dispatcher.fed_in, strict=True)]
    assert max(lag) <= 1, (max(lag), lag.index(max(lag)))
    assert service.counters["dispatch_owed_quiet"] == 0, service.counters
    share = service.rounds * service_mod.DISPATCH_QUANTUM_S + service_mod.DISPATCH_STEP * FLOOD_COST_S
    assert dispatcher.flood_s <= share, (dispatcher.flood_s, service.rounds)


async def test_a_debt_is_paid_in_the_rounds_a_lane_sits_empty(monkeypatch: pytest.MonkeyPatch) -> None:
    """On the same fake clock: the quiet source's first frame costs 20 ms with nothing saved, and
    its lane empties; what it owes is paid a quantum a round while it is away, so its next frame,
    60 rounds of the flood later, is fed in the round it came in or the next."""
    service = Service(_config(("flood", "quiet")))
    dispatcher = _Costly(service, quiet_frames=0, costly=0)
    service.dispatcher = dispatcher
    monkeypatch.setattr(service_mod, "_clock", dispatcher.clock)
    _put(service, "flood", [e for i in range(2_000) for e in _samples(2 + i % 8, 1, start=i)])
    _put(service, "quiet", _samples(1, 1))
    async with _running(service._dispatch()):
        await until(lambda: len(dispatcher.fed_in) == 1, 30, "the costly frame fed")
        assert service.balance["quiet"] < -0.019, service.balance  # owed, not forgiven
        back = dispatcher.fed_in[0] + 60  # (40 quanta owed)
        await until(lambda: service.rounds >= back, 30, "60 rounds of the flood")
        came_in = service.rounds
        _put(service, "quiet", _samples(1, 1, start=1))
        await until(lambda: len(dispatcher.fed_in) == 2, 30, "the next frame fed")
    assert dispatcher.fed_in[1] - came_in <= 1, (came_in, dispatcher.fed_in)
    assert service.counters["dispatch_owed_quiet"] == 0, service.counters


QUIET_SAMPLES = 200
SILENCE_S = 1.0  # a flood not read for longer must not be taken for a link gone silent


async def test_a_flood_that_empties_its_lane_each_turn_still_gets_only_its_share(
        monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    """On the same fake clock: the flood's device brings one step of costly frames (8 ms, 16
    quanta) each time its lane is empty, so the lane empties in each of its turns. What it overran
    is owed all the same, and paid a quantum a round, rounds it sits empty included: its share is
    the held flood's. (When an empty lane owed nothing, this flood took 2.0 s against a share of
    0.13 s: fifteen times it, never owing a round.)"""
    service = Service(_config(("flood", "quiet")))
    dispatcher = _Costly(service, quiet_frames=200)
    service.dispatcher = dispatcher
    monkeypatch.setattr(service_mod, "_clock", dispatcher.clock)
    sent = 0

    async def reads() -> None:  # one read of DISPATCH_STEP frames whenever the lane is empty, between rounds
        nonlocal sent
        while sent < 400:
            if not len(service.input.lane("flood")):
                _put(service, "flood", _samples(2, service_mod.DISPATCH_STEP, start=sent))
                sent += service_mod.DISPATCH_STEP
            await asyncio.sleep(0)

    async with _running(service._dispatch(), reads()):
        await until(lambda: sent >= 400 and not len(service.input), 30, "everything dispatched")
    share = service.rounds * service_mod.DISPATCH_QUANTUM_S + service_mod.DISPATCH_STEP * FLOOD_COST_S
    assert dispatcher.flood_s <= share, (dispatcher.flood_s, service.rounds)
    assert service.counters["dispatch_owed_flood"] > 0, service.counters
    lag = [fed - put for put, fed in zip(dispatcher.put_in, dispatcher.fed_in, strict=True)]
    assert max(lag) <= 1, lag


def _quiet(dispatcher: _Recording) -> list[RawSample]:
    return [e for e in dispatcher.order if isinstance(e, RawSample) and e.node == 1]


async def test_a_flooding_source_over_tcp_is_not_read_while_its_buffer_is_half_full(
        monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    """Real sockets and the real UART source: the flood's sender is held by TCP, the source reads
    nothing more, drops nothing and is not taken for silent, and the quiet source's frames are all
    delivered."""
    monkeypatch.setattr(service_mod, "INPUT_BUFFER", 2_048)
    monkeypatch.setattr(sources_base, "SILENCE_S", SILENCE_S)
    flood_bytes = b"".join(encode_uart(e) for e in (e for i in range(512) for e in _samples(2 + i % 8, 1, start=i)))
    senders: list[asyncio.StreamWriter] = []

    async def flood(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        senders.append(writer)
        with contextlib.suppress(OSError):
            while True:
                writer.write(flood_bytes)
                await writer.drain()

    async def quiet(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        writer.write(b"".join(encode_uart(e) for e in _samples(1, QUIET_SAMPLES)))
        with contextlib.suppress(OSError):
            while True:  # a STATUS now and then, as a board sends: the link is not silent
                writer.write(encode_uart(Status(1, 1, Mode.RAW, 8, StatusFlag(0x0B), 1000)))
                await writer.drain()
                await asyncio.sleep(SILENCE_S / 10)

    servers = [await asyncio.start_server(handler, "127.0.0.1", 0) for handler in (flood, quiet)]
    ports = [s.sockets[0].getsockname()[1] for s in servers]
    service = Service(config_mod.parse({
        "mqtt": {"enabled": False},
        "pipeline": {"node_timeout_s": NODE_TIMEOUT_S},
        "sources": [{"name": n, "type": "uart", "port": f"socket://127.0.0.1:{p}"} for n, p in zip(("flood", "quiet"), ports, strict=True)],
    }))  # fmt: skip
    service.dispatcher = _Recording(service.config, store=service.store)
    source, other = service.sources
    lane, quiet_lane = source.out, other.out
    try:
        async with _running(source.run(), other.run()):
            await until(
                lambda: len(lane) >= lane.maxlen // 2 and len(quiet_lane) >= QUIET_SAMPLES, 30, "both buffers filled"
            )
            read = source.counters["bytes"]
            await until(lambda: senders[0].transport.get_write_buffer_size() > 0, 30, "the flood's sender held")
            loop = asyncio.get_running_loop()
            await until(lambda: loop.time() - source.last_rx > 3 * SILENCE_S + 1, 30, "silence watchdog rounds")
            assert len(quiet_lane) > QUIET_SAMPLES  # its STATUS lines: the quiet source is still read
            assert source.counters["bytes"] == read  # (read, decoded and dropped before)
            assert lane.dropped == 0 and quiet_lane.dropped == 0
            assert source.counters["paused"] == 1

            async with _running(service._dispatch()):  # the buffer drains: the flood is read again
                await until(lambda: source.counters["bytes"] > read, 30, "the flood read again")
                await until(lambda: len(_quiet(service.dispatcher)) >= QUIET_SAMPLES, 30, "the quiet frames fed")
            assert lane.dropped == 0 and source.counters["connects"] == 1  # a pause is not a silence
    finally:
        for server in servers:
            server.close()
    fed = _quiet(service.dispatcher)
    assert [e.seq for e in fed] == list(range(QUIET_SAMPLES))


# --- a slow step ---------------------------------------------------------------------------------

SLOW_NODE = 9
SLOW_S = NODE_TIMEOUT_S + 1.5  # longer than the offline timeout
BURST = 3_000


class _SlowStep(Dispatcher):
    """The real dispatcher, except that one frame of SLOW_NODE holds the loop for SLOW_S (as a long
    smoother call did) and returns a segment's worth of smoothed estimates at once."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.armed = False
        self.done = False

    def feed(self, t: float, event: Message | FrameError) -> list[Estimate]:
        if self.armed and isinstance(event, RawSample) and event.node == SLOW_NODE:
            self.armed = False
            time.sleep(SLOW_S)  # the injected fault: the loop is held (not a wait in the test)
            self.done = True
            return [_estimate(SLOW_NODE, i, EstimateKind.SMOOTHED) for i in range(BURST)]
        out = super().feed(t, event)
        if isinstance(event, RawSample) and event.node != SLOW_NODE:
            out.append(_estimate(event.node, event.seq, EstimateKind.FILTERED))
        return out


def _estimate(node: int, seq: int, kind: EstimateKind) -> Estimate:
    z = (0.0, 0.0, 0.0)
    return Estimate(node, 1000.0 + seq * 0.01, seq, kind.value, z, z, z, (1.0, 1.0, 1.0), False)


async def _stream(service: Service, nodes: range, stop: asyncio.Event) -> None:
    """Three live boards at 100 Hz, through their source's buffer, until `stop`."""
    seq = 0
    while not stop.is_set():
        for node in nodes:
            _put(service, "a", _samples(node, 1, start=seq))
        seq += 1
        await asyncio.sleep(0.01)


async def test_a_slow_step_neither_takes_the_other_nodes_offline_nor_queues_smoothed_ahead_of_live(
        caplog: pytest.LogCaptureFixture) -> None:  # fmt: skip
    service = Service(_config(("a",), mqtt=True))
    slow = service.dispatcher = _SlowStep(service.config, store=service.store)
    assert service.mqtt is not None
    queue = service.mqtt.queue
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    with caplog.at_level(logging.WARNING, "accelbridge.service"):
        async with _running(service._dispatch(), service._housekeeping(), service.lag.run(),
                            service._smoothed(service.mqtt), _stream(service, range(1, 4), stop)):  # fmt: skip
            await until(lambda: all(service.node_online.get(n) for n in range(1, 4)), 20, "nodes 1-3 online")
            queue.take(len(queue))
            slow.armed = True
            _put(service, "a", _samples(SLOW_NODE, 1))
            await until(lambda: slow.done, 20, "the slow step")
            after = loop.time()
            # the live positions queued after the burst: behind at most SMOOTHED_AHEAD_MAX smoothed ones
            await until(lambda: sum(t.endswith("/position") for t, _, _ in queue._items) >= 30, 20, "live again")
            topics = [t for t, _, _ in queue.take(len(queue))]
            assert sum(t.endswith("/smoothed") for t in topics) <= service_mod.SMOOTHED_AHEAD_MAX
            assert "accelbridge/1/position" in topics
            smoothed = 0

            def drained() -> bool:  # a sender taking what is queued: every smoothed one arrives
                nonlocal smoothed
                smoothed += sum(t.endswith("/smoothed") for t, _, _ in queue.take(len(queue)))
                return smoothed >= BURST - service_mod.SMOOTHED_AHEAD_MAX

            await until(drained, 20, "the smoothed estimates delivered")
            await until(lambda: loop.time() > after + 2 * service_mod.HOUSEKEEPING_S, 20, "two housekeeping rounds")
            offline = [r.getMessage() for r in caplog.records if "offline" in r.getMessage()]
            assert offline == [], offline  # the loop was held, the boards were not silent
            assert service.lag.max_s >= SLOW_S * 0.9
            stats = service.stats()["loop"]
            assert stats["max_ms"] >= SLOW_S * 900 and stats["held_s"] >= SLOW_S * 0.9
            stop.set()  # now the boards are silent: the detector still works
            await until(lambda: not any(service.node_online.get(n) for n in range(1, 4)), 30, "nodes 1-3 offline")


async def test_the_start_up_heap_is_out_of_the_collectors_sight_before_any_source_opens(
        monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    """Every full collection scans what is not frozen. What exists before the sources open (here a
    test run's whole heap; in a bridge the modules, about 40,000 objects) is frozen as the service
    starts, not GC_FREEZE_AFTER_S later: a collection of it held the loop 150 to 300 ms while a
    flood streamed. The last service to stop gives it back to the collector."""
    service = Service(_config(("a",)))
    source = service.sources[0]
    seen: list[tuple[int, int]] = []  # (frozen, not frozen) as the source first opens

    async def _open() -> None:
        seen.append((gc.get_freeze_count(), len(gc.get_objects())))
        raise OSError("no board here")

    monkeypatch.setattr(source, "_open", _open)
    gc.unfreeze()  # as a bridge's process starts (a test that ran _housekeeping alone froze it)
    gc.collect()
    before = len(gc.get_objects())
    stop = asyncio.Event()
    run = asyncio.create_task(service.run(stop))
    try:
        await until(lambda: bool(seen), 20, "the source opened")
    finally:
        stop.set()
        await run
    frozen, young = seen[0]
    assert frozen >= before * 0.9 and young < before / 10, (frozen, young, before)
    assert gc.get_freeze_count() == 0


# --- commands and fixes in, under a flood -------------------------------------------------------

JUNK = 3_000


def _publish_flood(port: int, messages: list[tuple[str, bytes]]) -> None:
    """Another client: QoS 0 (never held back by the broker's in-flight window), then one QoS 1
    message whose PUBACK means the broker has routed everything before it."""
    client = paho.Client(paho.CallbackAPIVersion.VERSION2, client_id="flood", protocol=paho.MQTTv5)
    client.connect("127.0.0.1", port)
    client.loop_start()
    try:
        for topic, payload in messages:
            client.publish(topic, payload, qos=0)
        client.publish("elsewhere/done", b"1", qos=1).wait_for_publish(30)
    finally:
        client.loop_stop()
        client.disconnect()


async def test_a_flood_of_refused_commands_and_of_fixes_never_pushes_out_a_stop(
        broker: PrivateBroker, caplog: pytest.LogCaptureFixture) -> None:  # fmt: skip
    service = Service(config_mod.parse({
        "mqtt": {"url": broker.url, "incoming_queue": 16, "state_interval_s": 1000.0},
        "commands": {"enabled": True, "fixes": True, "allow": ["stop"]},
        "sources": [{"name": "a", "type": "uart", "port": "socket://127.0.0.1:9"}],
    }))  # fmt: skip
    sink = service.mqtt
    assert sink is not None
    fix = b'{"position": [0, 0, 0], "sd": 1}'
    flood = [("accelbridge/0/cmd/stop", b"0")]  # the operator's, first
    flood += [(f"accelbridge/{1 + i % 100}/cmd/launch", b"0") for i in range(JUNK)]  # not in commands.allow
    flood += [("accelbridge/7/fix", fix)] * JUNK  # fixes for a node never seen
    with caplog.at_level(logging.INFO, "accelbridge.commands"):
        async with _running(sink.run()):
            # subscribed when a probe comes back refused
            async def probe() -> bool:
                async with aiomqtt.Client("127.0.0.1", broker.port) as client:
                    await client.publish("accelbridge/1/cmd/probe", b"0", qos=1)
                return service.counters["commands_refused_not_allowed"] > 0

            await until_async(probe, 20, "the bridge subscribed")
            refused = service.counters["commands_refused_not_allowed"]
            # the loop is held while the flood arrives (a busy bridge): it reaches the bridge at once
            _publish_flood(broker.port, flood)
            client = sink._client
            assert client is not None

            def through() -> bool:
                return sink.counters["commands_received"] + client.incoming.dropped >= refused + 1 + JUNK

            await until(through, 30, "the flood read")
            await until(lambda: service.counters["fixes_refused_unknown_node"] + client.incoming.dropped >= JUNK, 30,
                        "the fixes handled")  # fmt: skip

            # A bridge busy publishing has hundreds of messages in flight, and paho's loop_read then
            # reads that many packets in one callback, faster than the receiver takes them: the
            # same burst, handed to the client's paho callback in one go as loop_read does.
            def handled() -> int:  # every message of the burst is handled, refused or dropped
                c = service.counters
                return (c["commands_refused_not_allowed"] + c["fixes_refused_unknown_node"] + len(forwarded(caplog))
                        + client.incoming.dropped)  # fmt: skip

            before, refused = handled(), service.counters["commands_refused_not_allowed"]
            for topic, payload in flood:
                message = paho.MQTTMessage(topic=topic.encode())
                message.payload = payload
                client._on_message(client._paho, None, message)
            await until(lambda: handled() >= before + len(flood), 30, "the burst handled")
    assert len(forwarded(caplog)) == 2, sink.stats()  # once each time
    assert service.counters["commands_refused_not_allowed"] == refused + JUNK  # refused, counted, never queued
    assert client.incoming.lane("commands").dropped == 0


def forwarded(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [r.getMessage() for r in caplog.records if "command stop 0 for node 0 forwarded" in r.getMessage()]


async def test_a_node_gone_silent_stays_offline_while_the_others_stream(caplog: pytest.LogCaptureFixture) -> None:
    service = Service(_config(("a",)))
    stop_all, stop_two = asyncio.Event(), asyncio.Event()
    loop = asyncio.get_running_loop()
    with caplog.at_level(logging.WARNING, "accelbridge.service"):
        async with _running(service._dispatch(), service._housekeeping(), service.lag.run(),
                            _stream(service, range(1, 2), stop_all), _stream(service, range(2, 3), stop_two)):  # fmt: skip
            await until(lambda: service.node_online.get(1) and service.node_online.get(2), 20, "nodes 1-2 online")
            stop_two.set()
            await until(lambda: service.node_online.get(2) is False, 30, "node 2 offline")
            after = loop.time()
            flips = []

            def watched() -> bool:  # node 1's frames keep the dispatcher busy: node 2 must not come back
                flips.append(service.node_online.get(2))
                return loop.time() > after + 4 * service_mod.HOUSEKEEPING_S

            await until(watched, 20, "four housekeeping rounds")
    assert not any(flips), flips
    offline = [r.getMessage() for r in caplog.records if "node 2: offline" in r.getMessage()]
    assert len(offline) == 1, offline
    assert service.node_online.get(1)


def _streaming_board(listener: socket.socket, stop: threading.Event) -> None:
    """A board on a TCP serial link, in its own thread: a frame every 5 ms whatever the loop does."""
    conn, _ = listener.accept()
    with conn:
        seq = 0
        while not stop.is_set():
            conn.sendall(encode_uart(RawSample(5, seq & 0xFFFF, 0, 0, 4096)))
            seq += 1
            time.sleep(0.005)


async def test_a_loop_held_past_the_silence_watchdog_keeps_a_streaming_link() -> None:
    listener = socket.create_server(("127.0.0.1", 0))
    stop = threading.Event()
    board = threading.Thread(target=_streaming_board, args=(listener, stop), daemon=True)
    board.start()
    cfg = config_mod.parse({
        "mqtt": {"enabled": False},
        "sources": [{"name": "a", "type": "uart", "port": f"socket://127.0.0.1:{listener.getsockname()[1]}"}],
    })  # fmt: skip
    service = Service(cfg)
    source, fed = service.sources[0], service.dispatcher.node_frames
    tasks = [asyncio.create_task(c) for c in (service._dispatch(), service.lag.run(), source.run())]
    try:
        await until(lambda: fed["RawSample", 5] > 20, 20, "the board's frames fed")
        time.sleep(sources_base.SILENCE_S + 1)  # the loop held (a slow step; the process stopped): the board streams on
        held_at = fed["RawSample", 5]
        await until(lambda: fed["RawSample", 5] > held_at + 200, 20, "frames after the hold")
    finally:
        stop.set()
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        listener.close()
    assert source.counters["failures"] == 0 and source.counters["connects"] == 1, dict(source.counters)
