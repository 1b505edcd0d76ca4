"""The live service: sources -> dispatcher -> MQTT, in one asyncio TaskGroup.

    source:<name>   one task per configured source (bridge/sources/): open, pump, reopen with backoff
    dispatch        drains the input buffers (one per source, read in turn) into the per-node
                    pipelines (core/dispatch.py)
    smoothed        hands smoothed estimates to the sink a few at a time (SMOOTHED_AHEAD_MAX), so
                    that a segment's burst never queues ahead of the live positions
    loop_lag        measures how late the event loop runs (core/lag.py); the offline timeouts are
                    measured on a clock that leaves out the time the loop was held
    housekeeping    node offline timeouts, STATUS requests for nodes that never sent one, stats
    mqtt            the broker connection (sinks/mqtt.py), outside the inner group so that it can
                    deliver the final `offline` states after the sources have closed
    web             `[web]`: the live page's feed (sinks/web.py); its server is bound before the
                    group starts and closed after it
    (foxglove)      `[foxglove]` and `[record] mcap` (sinks/foxglove.py): the SDK's own threads
                    serve and write; the service only logs to its channels

A source with `nodes = [..]` takes only those nodes (a CAN bus filters the rest out below python-can;
what still comes, from a UART, is counted per source in `not_listed_<source>`). A node belongs to
the first source it is heard on. Frames for it from another source (two boards
left at one node id) are not fed to its pipeline: they are counted per source, logged once, and
the node's state lists them under `claimed_by`; another source takes the node over once the
node has gone offline, or at once when the owner's link is down and none of its frames wait to
be read (a board moved to another link: the old link cannot be carrying it).

`Service.run(stop)` returns once `stop` is set: sources and buses are closed, every node's
retained state says offline, and `<base>/bridge/state` says offline.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import time
from collections import Counter
from collections.abc import Callable, Coroutine
from dataclasses import asdict
from typing import TYPE_CHECKING, Any, Final

import numpy as np
import orjson

from protocol import Command, FrameError, Opcode, Position, RawSample, Status, Velocity, node_from_text

from ..buffer import DropOldest, Lanes
from ..config import Config
from ..errors import ServiceError, UsageError
from ..pipeline import Estimate, NodePipeline
from ..pipeline.calibration import Calibration, CalibrationStore
from ..pipeline.estimate import EstimateKind
from ..sinks.homeassistant import HomeAssistant
from ..sinks.mqtt import MqttSink, ReplyTo
from ..sinks.recorder import Recorder
from ..sinks.web import WebSink
from ..sources import Item, Source, make_source
from ..sources.can import CanSource
from ..stats import HistogramView, NodeView, Snapshot, SourceView
from .acks import Acks
from .commands import CommandGate, CommandRefused, HostCommand, LogLimiter, parse_command, parse_fix
from .dispatch import Dispatcher
from .lag import LoopLag

if TYPE_CHECKING:
    from ..gps.sink import GeodeticSink

log = logging.getLogger("accelbridge.service")
_clock = time.perf_counter  # the dispatcher's (a test replaces it to count time in frames)

#: decoded frames between each source and the pipelines; when the pipelines cannot keep up the
#: oldest go (counted, per source) so that what is published stays live: about 2 s at 16 kHz.
#: Each source has its own, read in turn at most INPUT_CHUNK frames and DISPATCH_QUANTUM_S at a
#: time: a source that floods delays another source's frames by at most one such turn.
INPUT_BUFFER: Final = 32_768
INPUT_CHUNK: Final = 64
#: smoothed estimates handed to the sink while its queue holds fewer than this many messages:
#: a live position waits behind at most this many of a segment's burst
SMOOTHED_AHEAD_MAX: Final = 64
SMOOTHED_POLL_S: Final = 0.005
#: each lane's share of a dispatcher round (Service._dispatch: deficit round robin), taken
#: DISPATCH_STEP frames at a time; what a lane overran is owed, at most DISPATCH_DEBT_S; what a
#: lane that emptied left of its quantum is saved, at most DISPATCH_SAVED_S, and pays its next
#: overrun (a quiet source's own costly frame, a smoothing pass, then costs it no rounds); a debt
#: is paid a quantum a round, the rounds a lane sits empty included
DISPATCH_QUANTUM_S: Final = 0.0005
DISPATCH_STEP: Final = 8
DISPATCH_DEBT_S: Final = 0.05
DISPATCH_SAVED_S: Final = 0.05
HOUSEKEEPING_S: Final = 0.5
#: The start-up objects are moved out of the garbage collector's sight (gc.freeze) in two steps:
#: what exists before the sources open (modules, config, servers: about 40,000 objects) as
#: `Service.run` starts, where the full collection before it holds no frame; what the first
#: seconds made (buses, clients) after this long, when that collection scans only those. Full
#: collections then scan only what the stream creates. Were the first step's objects frozen only
#: after this long, each full collection before that would scan them: 150 to 300 ms with a flood.
#: It shortens the pauses that set the p99 latency at 16 boards x 1 kHz (`make bench`, section 5:
#: the bridge's own p99 split is in its stats, mqtt.sample_to_queue_ms).
GC_FREEZE_AFTER_S: Final = 5.0
STATUS_REQUEST_S: Final = 1.0
FINAL_PUBLISH_TIMEOUT_S: Final = 3.0

EstimateListener = Callable[[Estimate], None]
DEVICE_MESSAGES: Final = (Status, RawSample, Position, Velocity)  # what a node sends (built once, not per frame)


def _source_of(item: Item) -> str:
    return item[0]


class _Stop(Exception):
    pass


_freezers: set[int] = set()  # running services that froze the heap (the CLI runs one; a test several)


def _freeze_start_up(service: Service) -> None:
    gc.collect()  # what is garbage now is collected, not frozen
    gc.freeze()
    _freezers.add(id(service))


def _unfreeze(service: Service) -> None:
    """The last service to stop gives the frozen objects back to the collector (a process that
    goes on, such as a test run, would otherwise never collect them once they are garbage)."""
    _freezers.discard(id(service))
    if not _freezers:
        gc.unfreeze()


async def _guard(name: str, coro: Coroutine[Any, Any, None]) -> None:
    """Run one of the service's tasks; a failure becomes a one-line ServiceError naming the task
    (the traceback goes to the log at debug level: a crash is reported, not dumped)."""
    try:
        await coro
    except Exception as exc:
        log.debug("task %s failed", name, exc_info=exc)
        raise ServiceError(f"task {name} failed: {_first_line(exc)}") from exc
    raise ServiceError(f"task {name} ended")  # every task runs until cancelled


async def _watch(task: asyncio.Task[None]) -> None:
    """The broker connection lives outside the group (it must outlast the sources); this makes
    its failure fail the group like any other task's."""
    await asyncio.shield(task)


def _leaves(group: BaseExceptionGroup[Any]) -> list[BaseException]:
    out: list[BaseException] = []
    for exc in group.exceptions:
        out.extend(_leaves(exc) if isinstance(exc, BaseExceptionGroup) else [exc])
    return out


def _first_line(exc: BaseException) -> str:
    text = str(exc) or type(exc).__name__
    return f"{type(exc).__name__}: {text.splitlines()[0][:300]}" if not isinstance(exc, ServiceError) else text


async def _publish_once(sink: MqttSink, final: dict[str, bytes]) -> bool:
    """The final states over a connection of their own, for when the sink's is gone (its task failed)."""
    try:
        async with asyncio.timeout(FINAL_PUBLISH_TIMEOUT_S):
            await sink.publish_final(final)
        return True
    except Exception as exc:  # the broker is unreachable too: the will is all there is
        log.debug("mqtt: final states over a new connection failed: %s", exc)  # the caller warns
        return False


class Service:
    def __init__(self, config: Config, *, store: CalibrationStore | None = None) -> None:
        self.config = config
        self.input: Lanes[Item] = Lanes(INPUT_BUFFER, key=_source_of, chunk=INPUT_CHUNK)
        self.sources: list[Source] = [make_source(s, self.input.lane(s.name)) for s in config.sources]
        self.lag = LoopLag()
        self.rounds = 0  # dispatcher rounds (_dispatch): each lane that holds frames gets a turn in each
        #: per input lane: pipeline time saved (> 0) or owed (< 0, what it overran, paid back next rounds)
        self.balance: dict[str, float] = {}
        self.dispatcher = Dispatcher(config, store=store)
        self.gate = CommandGate(config.commands)
        self.acks = Acks(self._reply, config.commands.ack_timeout_s)  # answers to commands that ask for one
        self.counters: Counter[str] = Counter()
        #: a send that fails fails again each housekeeping tick (a STATUS request per silent node
        #: to an unplugged source): counted in send_failures, logged rate-limited
        self._log_send = LogLimiter(log)
        self.listeners: list[EstimateListener] = []
        self.mqtt: MqttSink | None = None
        if config.mqtt.enabled:
            self.mqtt = MqttSink(config.mqtt, commands_enabled=config.commands.enabled, on_command=self.on_command,
                                 fixes_enabled=config.commands.fixes, on_fix=self.on_fix,
                                 admit_command=self.admit_command)  # fmt: skip
        self.homeassistant: HomeAssistant | None = None
        if config.homeassistant.enabled and self.mqtt is not None:
            geodetic = config.geodetic.nodes if config.geodetic is not None else ()
            self.homeassistant = HomeAssistant(config.homeassistant, base=self.mqtt.base,
                                               set_retained=self.mqtt.set_retained,
                                               clear_retained=self.mqtt.clear_retained, publish=self.mqtt.publish,
                                               geodetic_nodes=frozenset(n.node for n in geodetic),
                                               bridge_state=self.mqtt.state_topic,
                                               owns=None if self.mqtt.claims is None else self.mqtt.claims.owned,
                                               forget=self.mqtt.forget_retained)  # fmt: skip
            self.mqtt.homeassistant = self.homeassistant
            self.listeners.append(self.homeassistant.on_estimate)
        self.store = self.dispatcher.store
        problem = self.store.check_writable()
        if problem is not None:
            log.warning("state: cannot write %s; calibrations will not outlive this run (failures counted, retried)",
                        problem)  # fmt: skip
        self.recorder = Recorder(config.record) if config.record is not None else None
        #: per node: the timestamp of the last frame fed and how many of its frames had that
        #: timestamp; where a fix or command was applied in the stream (the sidecar's `after`)
        self._node_t: dict[int, float] = {}
        self._node_same: dict[int, int] = {}
        self._in_force: dict[int, dict[str, Any] | None] = {}  # six-position calibration per node
        if self.recorder is not None:
            for source in self.sources:
                if isinstance(source, CanSource):
                    source.listeners.append(self.recorder)
            self.store.load_listeners.append(self._on_load)
            self.recorder.on_open.append(self._calibrations_in_force)
        self.node_source: dict[int, Source] = {}  # the source that owns the node (the module docstring)
        self.node_claims: dict[int, Counter[str]] = {}  # node -> frames from other sources, by source
        self.node_seen: dict[int, float] = {}  # service time (lag.py) of the last frame
        #: smoothed estimates not yet handed to the sink (the `smoothed` task); never dropped here
        self.smoothed: DropOldest[Estimate] = DropOldest(config.mqtt.buffer_size)
        self.node_online: dict[int, bool] = {}
        self._status_asked: dict[int, float] = {}
        self._sends: set[asyncio.Task[None]] = set()
        self._smoothed_ready = asyncio.Event()
        self._uart_names = {s.name for s in self.sources if not isinstance(s, CanSource)}
        #: sources limited to some nodes (`nodes = [..]`): frames for others are counted and dropped
        self._listed = {s.name: s.config.nodes for s in self.sources if s.config.nodes}
        self.web: WebSink | None = None
        if config.web.enabled:
            self.web = WebSink(config.web, counters=self.counters, states=self._web_states,
                               commands_enabled=config.commands.enabled, admit=self.admit_command,
                               on_command=self.on_command)  # fmt: skip
            self.web.stats_json = self.stats
            self.listeners.append(self.web.on_estimate)
        self.foxglove: Any = None  # bridge.sinks.foxglove.FoxgloveSink: made here, serving from run()
        if config.foxglove.enabled or config.mcap is not None:
            from ..sinks.foxglove import FoxgloveSink

            self.foxglove = FoxgloveSink()
            self.listeners.append(self.foxglove.on_estimate)
        self.geodetic: GeodeticSink | None = None  # the nodes with a geodetic frame
        if config.geodetic is not None:
            from ..gps.sink import attach

            mqtt = self.mqtt
            self.geodetic, on_fix = attach(config.geodetic, pipelines=self.dispatcher.pipelines,
                                           publish=mqtt.publish if mqtt else None, base=config.mqtt.base_topic,
                                           gate=self.gate, counters=self.counters,
                                           on_fix=mqtt.on_fix if mqtt else None)  # fmt: skip
            self.listeners.append(self.geodetic)
            if mqtt is not None:
                mqtt.on_fix = on_fix
            if self.recorder is not None:
                self.geodetic.fix_listeners.append(self._on_gps_fix)
            if self.geodetic is not None and self.foxglove is not None:
                self.geodetic.epoch_listeners.append(self.foxglove.on_geodetic)

    # --- the run -------------------------------------------------------------------------------

    async def run(self, stop: asyncio.Event) -> None:
        """Until `stop` is set; raises ServiceError (one line) if any task failed. Either way the
        sources are closed and every node's retained state and `bridge/state` say offline."""
        if self.config.metrics_port is not None:
            from ..sinks import metrics

            try:
                metrics.serve(self.snapshot, self.config.metrics_port)
            except OSError as exc:
                raise UsageError(f"bridge.metrics_port {self.config.metrics_port}: {exc.strerror}") from None
            log.info("metrics on http://127.0.0.1:%d/metrics", self.config.metrics_port)
        if self.web is not None:
            await self.web.start()  # binds, or a one-line UsageError
        if self.foxglove is not None:
            if self.config.mcap is not None:
                self.foxglove.record(self.config.mcap)
            if self.config.foxglove.enabled:
                self.foxglove.serve(self.config.foxglove.host, self.config.foxglove.port)
                log.info("foxglove on ws://%s:%d", self.config.foxglove.host, self.foxglove.port)
        if self.geodetic is not None:
            try:
                await self.geodetic.start()  # the NMEA servers bind before anything runs
            except OSError as exc:
                raise UsageError(str(exc)) from None
        _freeze_start_up(self)  # (GC_FREEZE_AFTER_S): before any source is open
        mqtt_task = asyncio.create_task(_guard("mqtt", self.mqtt.run()), name="mqtt") if self.mqtt is not None else None
        failures: list[BaseException] = []
        try:
            async with asyncio.TaskGroup() as tg:
                for source in self.sources:
                    tg.create_task(_guard(f"source:{source.name}", source.run()), name=f"source:{source.name}")
                tg.create_task(_guard("dispatch", self._dispatch()), name="dispatch")
                tg.create_task(_guard("loop_lag", self.lag.run()), name="loop_lag")
                if self.mqtt is not None:
                    tg.create_task(_guard("smoothed", self._smoothed(self.mqtt)), name="smoothed")
                tg.create_task(_guard("housekeeping", self._housekeeping()), name="housekeeping")
                if self.geodetic is not None:
                    tg.create_task(_guard("geodetic", self.geodetic.run()), name="geodetic")
                if self.web is not None:
                    tg.create_task(_guard("web", self.web.run()), name="web")
                if mqtt_task is not None:
                    tg.create_task(_watch(mqtt_task), name="mqtt:watch")
                await stop.wait()
                raise _Stop
        except* _Stop:
            pass
        except* Exception as group:
            failures.extend(_leaves(group))
        finally:
            await self._shutdown(mqtt_task)
            if self.web is not None:
                await self.web.close()
            if self.foxglove is not None:
                self.foxglove.close()
            _unfreeze(self)
        if failures:
            first = failures[0]
            if isinstance(first, ServiceError):
                raise first
            raise ServiceError(_first_line(first)) from first
        log.info("stopped")

    async def _shutdown(self, mqtt_task: asyncio.Task[None] | None) -> None:
        """The final path of every run, clean or not: offline states out, then the connection closed."""
        self.acks.close()
        for task in list(self._sends):
            task.cancel()
        for node in self.dispatcher.pipelines:  # every node's final state says offline: so do the stats
            self.node_online[node] = False
        if self.mqtt is not None and mqtt_task is not None:
            for est in self.smoothed.take(len(self.smoothed)):  # what the drain delivers
                self.mqtt.publish_estimate(est)
            final = {f"{self.mqtt.base}/{n}/state": self.mqtt.node_state_payload(self._describe(n, p, online=False))
                     for n, p in self.dispatcher.pipelines.items()}  # fmt: skip
            delivered = False
            if not mqtt_task.done():
                delivered = await self.mqtt.drain(final)
            if not delivered:
                delivered = await _publish_once(self.mqtt, final)
            if not delivered:
                log.warning("mqtt: could not deliver the final states before shutdown")
            mqtt_task.cancel()
            with contextlib.suppress(BaseException):
                await mqtt_task
        if self.recorder is not None:
            self.recorder.stop()

    async def _dispatch(self) -> None:
        """Deficit round robin over the sources' input lanes. Each round, every lane that holds
        frames gets DISPATCH_QUANTUM_S of pipeline time (and at most INPUT_CHUNK frames); time a
        lane overran (one frame may cost a calibration save) is owed and paid back out of its next
        quanta, up to DISPATCH_DEBT_S, so a flooding source gets its share of each round and no
        more, whatever its frames cost. A lane that empties in its turn saves what it left of its
        credit, up to DISPATCH_SAVED_S, and its next overrun is paid from that first: a source that
        uses less than its share is not made to sit out rounds for one costly frame of its own or
        one deschedule, while a lane that always holds frames (a flood) never saves, so its share
        is as before. A lane that empties owes what it overran past its savings, as one that holds
        frames does, and a debt is paid a quantum a round, rounds the lane sits empty included: a
        flood that empties its lane each turn (one read of costly frames a round) gets no more than
        its share, and a source back after at most 100 rounds away (DISPATCH_DEBT_S) owes nothing.
        Rounds a lane sits out are counted (`dispatch_owed_<source>`). After each
        round the loop runs its other tasks (the sources' reads, the sender). A turn is charged
        its wall time: a clock of the thread's CPU time was tried and not kept
        (docs/decisions/fairness-stalls.md; the saving: docs/decisions/fairness-round3.md)."""
        loop = asyncio.get_running_loop()
        feed = self.dispatcher.feed
        mqtt, listeners, recorder = self.mqtt, self.listeners, self.recorder
        node_t, node_same = self._node_t, self._node_same
        clock = _clock
        smoothed, wake_smoothed = self.smoothed, self._smoothed_ready
        node_source, node_seen = self.node_source, self.node_seen
        raw_sink = self.foxglove.on_raw if self.foxglove is not None else None
        balance = self.balance
        turned: dict[str, int] = {}  # per lane: the round of its latest turn
        acks = self.acks
        while True:
            await self.input.wait()
            now = self.lag.service_time(loop.time())
            served = False
            for lane_name, lane in self.input.turns():
                before = balance.get(lane_name, 0.0)
                if before < 0.0:  # a debt is paid a quantum a round, rounds the lane sat empty included
                    before = min(
                        0.0, before + (self.rounds - turned.get(lane_name, self.rounds - 1) - 1) * DISPATCH_QUANTUM_S
                    )
                turned[lane_name] = self.rounds
                credit = DISPATCH_QUANTUM_S + before
                if credit <= 0.0:  # this round pays back what the lane overran before
                    balance[lane_name] = credit
                    self.counters[f"dispatch_owed_{lane_name}"] += 1
                    continue
                start = clock()
                taken, spent = 0, 0.0
                # looked at every 8 frames, because one frame may cost a calibration save
                while taken < INPUT_CHUNK and spent < credit:
                    some = lane.take(DISPATCH_STEP)
                    if not some:
                        break
                    taken += len(some)
                    served = True
                    for name, t, event in some:
                        if isinstance(event, DEVICE_MESSAGES):
                            node = event.node
                            source = node_source.get(node)
                            if (source is None or source.name != name) and not self._claim(node, name):
                                continue
                            node_seen[node] = now
                            if raw_sink is not None and isinstance(event, RawSample):
                                raw_sink(t, event)
                            if recorder is not None:
                                if name in self._uart_names:
                                    recorder.record_message(t, event, name)
                                if node_t.get(node) == t:
                                    node_same[node] += 1
                                else:
                                    node_t[node], node_same[node] = t, 1
                            if acks.waiting and type(event) is Status:  # the answer to a command, maybe
                                acks.on_status(event)
                        elif isinstance(event, FrameError):
                            self.counters[f"frame_error_{name}"] += 1
                        for est in feed(t, event):
                            if mqtt is not None:
                                if est.kind == EstimateKind.SMOOTHED:
                                    if len(smoothed) >= smoothed.maxlen:  # the sink's queue drops and counts
                                        mqtt.publish_estimate(smoothed.take(1)[0])
                                    smoothed.put(est)
                                    wake_smoothed.set()
                                else:
                                    mqtt.publish_estimate(est)
                            for listener in listeners:
                                listener(est)
                    spent = clock() - start
                left = credit - spent
                if len(lane):  # still holds frames: owes what it overran, saves nothing of this turn
                    balance[lane_name] = max(-DISPATCH_DEBT_S, min(left, max(before, 0.0)))
                else:  # emptied: keeps what is left (bounded), owes what it overran past its savings
                    balance[lane_name] = max(-DISPATCH_DEBT_S, min(left, DISPATCH_SAVED_S))
            self.rounds += 1
            if served:  # (a round of lanes that all pay back debts feeds nothing)
                self._publish_states()
            await asyncio.sleep(0)  # let the sources and the sender run between rounds

    def _source(self, name: str) -> Source:
        return next(s for s in self.sources if s.name == name)

    def _claim(self, node: int, name: str) -> bool:
        """A frame for `node` from source `name`, which does not own it: True when `name` takes
        the node (it had no owner, the owner's node went offline, or the owner's link is down with
        none of its frames left to read: a board moved to another link), else counted and dropped."""
        listed = self._listed.get(name)
        if listed is not None and node not in listed:  # (a bus filters them already; a UART cannot)
            self.counters[f"not_listed_{name}"] += 1
            return False
        owner = self.node_source.get(node)
        gone = owner is not None and not owner.connected and not len(self.input.lane(owner.name))
        if owner is None or gone or self.node_online.get(node) is False:
            if owner is not None:
                why = "its link is down" if gone else "it went offline"
                log.info("node %d: now on source %s (%s on %s)", node, name, why, owner.name)
                pipe = self.dispatcher.pipelines.get(node)
                if pipe is not None:
                    pipe.changed = True  # the state names the new source
            self.node_source[node] = self._source(name)
            self.node_claims.pop(node, None)
            return True
        claims = self.node_claims.setdefault(node, Counter())
        if not claims[name]:
            log.warning("node %d: frames from source %s too, but the node is on %s (two boards with one "
                        "node id?): they are dropped and counted (node state: claimed_by)", node, name, owner.name)  # fmt: skip
            pipe = self.dispatcher.pipelines.get(node)
            if pipe is not None:
                pipe.changed = True  # the state says so
        claims[name] += 1
        self.counters["node_claims_refused"] += 1
        return False

    def _describe(self, node: int, pipe: NodePipeline, online: bool | None = None) -> dict[str, Any]:
        """The node's state topic: the pipeline's description, the source that owns the node and
        the other sources that sent frames for it (with how many)."""
        out = pipe.describe() if online is None else pipe.describe(online=online)
        source = self.node_source.get(node)
        if source is not None:
            out["source"] = source.name
        claims = self.node_claims.get(node)
        if claims:
            out["claimed_by"] = dict(claims)
        return out

    def _web_states(self) -> dict[int, dict[str, Any]]:
        """Each node's state topic as the page shows it, with its link (source, connected)."""
        out = {}
        for node, pipe in self.dispatcher.pipelines.items():
            state = self._describe(node, pipe, online=bool(self.node_online.get(node)))
            source = self.node_source.get(node)
            state["link"] = None if source is None else {"source": source.name, "connected": source.connected}
            out[node] = state
        return out

    async def _smoothed(self, mqtt: MqttSink) -> None:
        """Smoothed estimates to the sink while its queue is short (SMOOTHED_AHEAD_MAX)."""
        while True:
            if not len(self.smoothed):
                self._smoothed_ready.clear()
                await self._smoothed_ready.wait()
            room = SMOOTHED_AHEAD_MAX - len(mqtt.queue)
            if room <= 0:
                await asyncio.sleep(SMOOTHED_POLL_S)
                continue
            for est in self.smoothed.take(room):
                mqtt.publish_estimate(est)
            await asyncio.sleep(0)

    def _publish_states(self) -> None:
        for node, pipe in self.dispatcher.pipelines.items():
            online = self.node_online.get(node)
            if not online and node in self.node_seen:
                self.node_online[node] = True
                pipe.changed = True
            if pipe.changed and self.node_online.get(node):
                pipe.changed = False
                if self.mqtt is not None:
                    self.mqtt.node_state(node, self._describe(node, pipe))
                if self.foxglove is not None:
                    self.foxglove.on_state(time.time(), self._describe(node, pipe))

    async def _housekeeping(self) -> None:
        loop = asyncio.get_running_loop()
        last_stats = loop.time()
        freeze_at = loop.time() + GC_FREEZE_AFTER_S
        while True:
            await asyncio.sleep(HOUSEKEEPING_S)
            self.store.retry()
            if self.recorder is not None:
                self.recorder.tick()
            if freeze_at and loop.time() >= freeze_at:
                freeze_at = 0.0
                gc.collect()  # (what the first seconds made: the rest is frozen since run began)
                gc.freeze()
            now = loop.time()
            silent_at = self.lag.service_time(now)  # a silence the loop's own stalls are not part of
            timeout = self.config.pipeline.node_timeout_s
            for node, pipe in self.dispatcher.pipelines.items():
                if self.node_online.get(node) and silent_at - self.node_seen.get(node, silent_at) > timeout:
                    self.node_online[node] = False
                    del self.node_seen[node]  # online again on its next frame, not on the next batch
                    log.warning("node %d: offline (nothing for %.1f s)", node, timeout)
                    if self.mqtt is not None:
                        self.mqtt.node_state(node, self._describe(node, pipe, online=False))
                if pipe.status is None and now - self._status_asked.get(node, -1e9) > STATUS_REQUEST_S:
                    self._status_asked[node] = now
                    self._send(Command(node, Opcode.REQUEST_STATUS, 0), self.node_source.get(node), "status_request")
            if now - last_stats >= self.config.mqtt.state_interval_s:
                last_stats = now
                if self.mqtt is not None:
                    self.mqtt.publish(f"{self.mqtt.base}/bridge/stats", orjson.dumps(self.stats()))

    # --- commands ------------------------------------------------------------------------------

    def admit_command(self, node_text: str, name: str, payload: bytes, retained: bool,
                      reply: ReplyTo | None = None) -> bool:  # fmt: skip
        """An MQTT command message as it arrives, before it waits in the incoming queue: the gate
        (enabled, retained, allowlist, parse, rate limit). A refused one is counted, logged and
        answered (when it asked: `reply`) here and never queued, so no flood of refused commands
        can push a good one out."""
        try:
            self.gate.check(node_text, name, payload, retained)
            return True
        except CommandRefused as refused:
            self._command_refused(node_text, name, refused, reply)
            return False

    def _command_refused(self, node_text: str, name: str, refused: CommandRefused, reply: ReplyTo | None) -> None:
        self.counters[f"commands_refused_{refused.counter}"] += 1
        self.gate.refused(f"command {node_text[:8]}/{name[:32]}", refused)
        if reply is not None:
            node = node_from_text(node_text, broadcast=True)
            self.acks.refuse(reply, node if node is not None else node_text[:16], name[:32], refused.counter,
                             str(refused))  # fmt: skip

    def _reply(self, to: ReplyTo, answer: dict[str, Any]) -> None:
        self.counters["commands_answered_ok" if answer.get("ok") else "commands_answered_not_ok"] += 1
        if self.mqtt is not None:
            self.mqtt.reply(to, answer)

    def on_command(self, node_text: str, name: str, payload: bytes, retained: bool,
                   reply: ReplyTo | None = None) -> None:  # fmt: skip
        """An admitted command (admit_command), its turn come: forwarded, or refused (logged and
        counted) when its node has not been seen. With `reply`, answered (bridge/core/acks.py):
        at once for a refusal or a host command, else when its board's STATUS shows it."""
        try:
            cmd = parse_command(node_text, name, payload)  # admitted: parses as it did at the gate
            if isinstance(cmd, HostCommand):
                pipe = self.dispatcher.pipelines.get(cmd.node)
                if pipe is None:
                    raise CommandRefused(f"node {cmd.node} has not been seen", "unknown_node")
                pipe.recalibrate()
                self._meta("command", cmd.node, name=name, applied=True)
                self.counters["commands_host"] += 1
                self.gate.forwarded(cmd, "its pipeline (recalibrating)")
                if reply is not None:
                    self.acks.done_now(reply, cmd.node, name)
                return
            if cmd.node == 0:
                targets = [s for s in self.sources if s.connected]
                boards = sorted(n for n, s in self.node_source.items() if s in targets and self.node_online.get(n))
            else:
                source = self.node_source.get(cmd.node)
                if source is None:
                    raise CommandRefused(f"node {cmd.node} has not been seen", "unknown_node")
                targets, boards = [source], [cmd.node]
            if reply is not None:  # before the send: a send that fails at once answers its waiting ones
                self.acks.expect(reply, name, cmd, boards)
            for source in targets:
                self._send(cmd, source, "commands_sent")
            self._meta("command", cmd.node, name=name, applied=False)  # acts on the device: in the frames
            self.gate.forwarded(cmd, ", ".join(s.name for s in targets) or "no connected source")
        except CommandRefused as refused:
            self._command_refused(node_text, name, refused, reply)

    def on_fix(self, node_text: str, payload: bytes, retained: bool) -> None:
        """An external position fix; refused ones are logged and counted, never enter a filter."""
        try:
            if retained:
                raise CommandRefused("retained fix ignored (a fix is only good when it is made)", "retained")
            fix = parse_fix(node_text, payload)
            pipe = self.dispatcher.pipelines.get(fix.node)
            if pipe is None:
                raise CommandRefused(f"node {fix.node} has not been seen", "unknown_node")
            if not self.gate.fix_bucket(fix.node).take():
                raise CommandRefused(f"rate limit for node {fix.node}", "rate_limited")
            result = pipe.apply_fix(np.array(fix.position), np.array(fix.sd))
            # refused ones too: a refusal changes the filter's state (the count that re-anchors it)
            self._meta("fix", fix.node, position=list(fix.position), sd=list(fix.sd), applied=bool(result))
            if not result:
                raise CommandRefused(f"node {fix.node}: fix refused ({result.reason})", result.reason)
            self.counters["fixes_applied"] += 1
        except CommandRefused as refused:
            self.counters[f"fixes_refused_{refused.counter}"] += 1
            self.gate.refused(f"fix for {node_text[:8]}", refused)

    # --- the recording's sidecar -----------------------------------------------------------------

    def _meta(self, event: str, node: int, **fields: Any) -> None:
        """A fix or command into the sidecar, with where in the node's stream it took effect:
        after the `after_n`-th frame of that node stamped `after_t` (frames of one UART read share
        a timestamp), which replay finds again in the recorded frames."""
        if self.recorder is None:
            return
        self.recorder.meta({"event": event, "node": node, "t": time.time(), "after_t": self._node_t.get(node),
                            "after_n": self._node_same.get(node, 0), **fields})  # fmt: skip

    def _on_gps_fix(
        self, node: int, position: np.ndarray, sd: np.ndarray, applied: bool, widened: np.ndarray | None
    ) -> None:
        """A GPS fix (NMEA, gpsd, MQTT geodetic) as the filter got it: local metres, board frame;
        `widened`, the origin's variance added to the filter's position just before it."""
        extra = {} if widened is None else {"widen": [float(v) for v in widened]}
        self._meta("fix", node, position=[float(v) for v in position], sd=[float(v) for v in sd], applied=applied,
                   source="gps", **extra)  # fmt: skip

    def _on_load(self, node: int, kind: str, cal: Calibration | None) -> None:
        record = None if cal is None else asdict(cal)
        if kind == "six_position":
            self._in_force[node] = record
        if self.recorder is not None:
            self.recorder.meta({"event": "calibration", "node": node, "kind": kind, "calibration": record})

    def _calibrations_in_force(self) -> list[dict[str, Any]]:
        """For a new file's sidecar (a rotation): the six-position calibrations the pipelines hold."""
        return [{"event": "calibration", "node": n, "kind": "six_position", "calibration": c, "in_force": True}
                for n, c in dict(self._in_force).items()]  # fmt: skip

    def _send(self, cmd: Command, source: Source | None, counter: str) -> None:
        if source is None:
            return
        task = asyncio.get_running_loop().create_task(self._send_one(cmd, source, counter), name=f"send:{source.name}")
        self._sends.add(task)
        task.add_done_callback(self._sends.discard)

    async def _send_one(self, cmd: Command, source: Source, counter: str) -> None:
        try:
            await source.send(cmd)
        except Exception as exc:
            self.counters["send_failures"] += 1
            self._log_send(logging.WARNING, "source %s: could not send %s to node %d: %s", source.name,
                           cmd.opcode.name, cmd.node, exc)  # fmt: skip
            for node in [cmd.node] if cmd.node else [n for n, s in self.node_source.items() if s is source]:
                self.acks.failed(cmd, node, "send_failed", f"source {source.name}: {_first_line(exc)}")
        else:
            self.counters[counter] += 1

    # --- reporting -----------------------------------------------------------------------------

    def snapshot(self) -> Snapshot:
        """Every counter and state at this moment (bridge/stats.py): what `bridge/stats` publishes,
        what the metrics endpoint translates. The one place they are gathered."""
        mqtt = self.mqtt
        histograms = {} if mqtt is None else {
            "publish_latency": HistogramView(tuple(mqtt.latency.cumulative()), mqtt.latency.sum),
            "sample_delay": HistogramView(tuple(mqtt.sample_delay.cumulative()), mqtt.sample_delay.sum),
        }  # fmt: skip
        pipelines = sorted(self.dispatcher.pipelines.items())
        # (each node's counters are a flat dataclass of ints: a shallow copy; asdict's recursive
        # one held the loop at every stats publish, in proportion to the number of nodes)
        return Snapshot(
            input={"buffered": len(self.input), "dropped": self.input.dropped, "high_water": self.input.high_water},
            sources={s.name: self._source_view(s) for s in self.sources},
            frames=dict(self.dispatcher.frames),
            frames_by_node=dict(self.dispatcher.node_frames),
            errors=dict(self.dispatcher.errors),
            service={**self.counters, **self._smoothed_counts()},
            mqtt=mqtt.stats() if mqtt is not None else None,
            mqtt_histograms=histograms,
            persist=self.store.stats(),  # calibration saves: errors, pending retries
            record=self.recorder.stats() if self.recorder is not None else None,
            geodetic=self.geodetic.stats() if self.geodetic is not None else None,
            loop=self.lag.stats(),
            loop_lag=HistogramView(tuple(self.lag.histogram.cumulative()), self.lag.histogram.sum),
            nodes={
                n: NodeView(bool(self.node_online.get(n)), str(p.state), dict(vars(p.counters))) for n, p in pipelines
            },
        )

    def _smoothed_counts(self) -> dict[str, int]:
        """Smoothed estimates waiting for the sink (more than mqtt.buffer_size go to the sink's
        queue anyway, where the oldest are dropped and counted)."""
        return {"smoothed_waiting": len(self.smoothed)} if len(self.smoothed) else {}

    def _source_view(self, source: Source) -> SourceView:
        """The source's counters and its own input buffer's drops (a flood costs only its own frames)."""
        return SourceView(source.connected, {**source.counters, "input_dropped": self.input.lane(source.name).dropped})

    def stats(self) -> dict[str, Any]:
        """The `<base>/bridge/stats` payload: the snapshot, serialised."""
        return self.snapshot().as_dict()
