"""Where an estimate is published: the MQTT side of the bridge (aiomqtt 2.x).

Topics under the base (default `accelbridge`):

    <base>/bridge/state        retained "online" / "offline" (the last will), online on every connect
    <base>/bridge/stats        JSON counters every state_interval_s (not retained)
    <base>/<node>/state        retained JSON: online/offline, version, mode, period, calibration, counters
    <base>/<node>/position     one JSON estimate per sample ("kind": "filtered"), decimated to publish_rate_hz
    <base>/<node>/smoothed     smoothed estimates of a motion segment once it ends in a rest
    <base>/<node>/cmd/<name>   commands in (never retained; only when commands.enabled)

Delivery: estimates wait in a bounded buffer (mqtt.buffer_size) that drops the oldest first
and counts it, so a broker outage costs at most what the counter says; after a reconnect the
buffer is delivered at the configured QoS. Node states are kept apart, latest per topic, and
republished on every connect, so a retained state is never lost to overload. The client is
built inside the running loop on each connection attempt, and the reconnect waits with capped,
jittered backoff.
"""

from __future__ import annotations

import asyncio
import bisect
import contextlib
import logging
import ssl
import time
from collections import Counter
from collections.abc import Callable
from typing import Any, Final

import aiomqtt
import orjson
from paho.mqtt.client import MQTT_ERR_SUCCESS

from .backoff import Backoff
from .buffer import DropOldest
from .config import MqttConfig
from .pipeline import Estimate

log = logging.getLogger("accelbridge.mqtt")

BATCH: Final = 256
PUBLISH_TIMEOUT_S: Final = 10.0
MAX_INFLIGHT: Final = 256  # queued messages handed to paho and not yet acknowledged
DRAIN_TIMEOUT_S: Final = 3.0
ONLINE: Final = b"online"
OFFLINE: Final = b"offline"

#: (topic, payload, monotonic time queued)
Outgoing = tuple[str, bytes, float]
LATENCY_BUCKETS_S: Final = (0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)


class Histogram:
    """Fixed buckets, cumulative on export (Prometheus style); observe() is a bisect and an add."""

    def __init__(self, bounds: tuple[float, ...] = LATENCY_BUCKETS_S) -> None:
        self.bounds = bounds
        self.counts = [0] * (len(bounds) + 1)
        self.sum = 0.0
        self.count = 0

    def observe(self, value: float) -> None:
        self.counts[bisect.bisect_left(self.bounds, value)] += 1
        self.sum += value
        self.count += 1

    def quantile(self, q: float) -> float | None:
        """The upper bound of the bucket that holds the q-quantile (an "at most"), or None."""
        if not self.count:
            return None
        rank, total = q * self.count, 0
        for bound, n in zip((*self.bounds, float("inf")), self.counts, strict=True):
            total += n
            if total >= rank:
                return bound
        return float("inf")

    def cumulative(self) -> list[tuple[str, int]]:
        out, total = [], 0
        for bound, n in zip((*map(str, self.bounds), "+Inf"), self.counts, strict=True):
            total += n
            out.append((bound, total))
        return out


CommandHandler = Callable[[str, str, bytes, bool], None]
FixHandler = Callable[[str, bytes, bool], None]


class MqttSink:
    def __init__(self, config: MqttConfig, *, commands_enabled: bool = False,
                 on_command: CommandHandler | None = None, fixes_enabled: bool = False,
                 on_fix: FixHandler | None = None) -> None:  # fmt: skip
        self.config = config
        self.base = config.base_topic
        self.commands_enabled = commands_enabled
        self.on_command = on_command
        self.fixes_enabled = fixes_enabled
        self.on_fix = on_fix
        self.queue: DropOldest[Outgoing] = DropOldest(config.buffer_size)
        self.counters: Counter[str] = Counter()
        self.connected = False
        self._states: dict[str, bytes] = {}  # retained topics: republished on every connect
        self._dirty: dict[str, bytes] = {}  # retained updates not yet sent
        self._wake = asyncio.Event()
        self._min_dt = 1.0 / config.publish_rate_hz
        self._last_t: dict[tuple[int, str], float] = {}
        self._client: aiomqtt.Client | None = None
        self._idle = asyncio.Event()
        self._idle.set()
        self.latency = Histogram()  # queued -> acknowledged (QoS 1/2) or written (QoS 0)
        self.sample_delay = Histogram()  # a filtered estimate's sample time -> queued here (wall clock)

    # --- what the service calls ----------------------------------------------------------------

    def publish_estimate(self, est: Estimate) -> None:
        key = (est.node, est.kind)
        last = self._last_t.get(key)
        if last is not None and 0.0 <= est.t - last < self._min_dt * 0.999:
            self.counters["decimated"] += 1
            return
        self._last_t[key] = est.t
        if est.kind == "filtered":  # (smoothed ones are late by design: a whole segment)
            self.sample_delay.observe(time.time() - est.t)
        leaf = "position" if est.kind == "filtered" else "smoothed"
        self.queue.put((f"{self.base}/{est.node}/{leaf}", est.to_json(), time.monotonic()))
        self._wake.set()

    def publish(self, topic: str, payload: bytes) -> None:
        """Anything else not retained (bridge/stats): queued like an estimate."""
        self.queue.put((topic, payload, time.monotonic()))
        self._wake.set()

    def set_retained(self, topic: str, payload: bytes) -> None:
        self._states[topic] = payload
        self._dirty[topic] = payload
        self._wake.set()

    def node_state(self, node: int, state: dict[str, object]) -> None:
        self.set_retained(f"{self.base}/{node}/state", orjson.dumps(state))

    def stats(self) -> dict[str, Any]:
        """Counters, and where the latency goes: p50/p99 upper bucket bounds in ms, from a
        filtered sample's time to its queueing here (source, transport, dispatch, pipeline) and
        from the queue to the broker's acknowledgement."""
        out: dict[str, Any] = {**self.counters, "buffered": len(self.queue), "dropped": self.queue.dropped,
                               "connected": int(self.connected)}  # fmt: skip
        for name, hist in (("sample_to_queue_ms", self.sample_delay), ("queue_to_ack_ms", self.latency)):
            if hist.count:
                out[name] = {f"p{int(q * 100)}": _ms(hist.quantile(q)) for q in (0.5, 0.99)}
        return out

    # --- connection ------------------------------------------------------------------------------

    def _client_kwargs(self) -> dict[str, object]:
        cfg = self.config
        kwargs: dict[str, object] = dict(
            hostname=cfg.host, port=cfg.port, identifier=cfg.client_id or None, keepalive=cfg.keepalive_s,
            username=cfg.username, password=cfg.password, timeout=PUBLISH_TIMEOUT_S,
            will=aiomqtt.Will(f"{self.base}/bridge/state", OFFLINE, qos=1, retain=True),
            max_inflight_messages=MAX_INFLIGHT,  # paho's default, 20, caps QoS 1 at ~2,000 messages/s here
        )  # fmt: skip
        if cfg.tls:
            context = ssl.create_default_context(cafile=cfg.ca_file)
            if cfg.cert_file:
                context.load_cert_chain(cfg.cert_file, cfg.key_file)
            kwargs["tls_context"] = context
        return kwargs

    async def run(self) -> None:
        """Connect, publish, reconnect: until cancelled."""
        backoff = Backoff()
        while True:
            try:
                client = aiomqtt.Client(**self._client_kwargs())  # type: ignore[arg-type]
                client.pending_calls_threshold = BATCH * 2  # we batch on purpose: no warning per batch
                async with client:
                    self._client = client
                    self.connected = True
                    self.counters["connects"] += 1
                    backoff.reset()
                    log.info("mqtt: connected to %s", self.config.url)
                    await self._session(client)
            except Exception as exc:
                self.counters["disconnects"] += 1
                root = _root(exc)
                if isinstance(root, aiomqtt.MqttError | OSError | TimeoutError):
                    log.warning("mqtt: %s; reconnecting", _first_line(root))
                else:
                    log.error("mqtt: unexpected error; reconnecting", exc_info=root)
            finally:
                self._client = None
                self.connected = False
            await asyncio.sleep(backoff.next_delay())

    async def _session(self, client: aiomqtt.Client) -> None:
        await client.publish(f"{self.base}/bridge/state", ONLINE, qos=1, retain=True)
        self._dirty = dict(self._states)  # republish every retained state on every connect
        if self.commands_enabled:
            await client.subscribe(f"{self.base}/+/cmd/+", qos=1)
        if self.fixes_enabled:
            await client.subscribe(f"{self.base}/+/fix", qos=1)
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self._sender(client), name="mqtt:send")
            if self.commands_enabled or self.fixes_enabled:
                tg.create_task(self._receiver(client), name="mqtt:receive")

    async def _sender(self, client: aiomqtt.Client) -> None:
        """Retained states through aiomqtt; the queue straight through its paho client, pipelined.

        aiomqtt's publish() costs a task, a timeout and two scans of every pending call per
        message, and awaiting a batch of them holds the next batch back until the slowest
        PUBACK: at 1,500 estimates/s that was 85 ms from queue to acknowledgement. Here up to
        MAX_INFLIGHT messages are with paho at a time and each is counted when its own PUBACK
        arrives (paho's on_publish, which aiomqtt already routes through the event loop).
        Unacknowledged messages go back to the front of the queue when the session ends.
        """
        qos = self.config.qos
        paho = client._client
        inflight: dict[int, Outgoing] = {}
        wake = self._wake
        last_ack = time.monotonic()
        chained = paho.on_publish

        def on_publish(c: Any, userdata: Any, mid: int, *rest: Any) -> None:
            nonlocal last_ack
            if chained is not None:
                chained(c, userdata, mid, *rest)
            item = inflight.pop(mid, None)
            if item is not None:
                last_ack = time.monotonic()
                self.latency.observe(last_ack - item[2])
                self.counters["published"] += 1
                wake.set()

        paho.on_publish = on_publish
        try:
            while True:
                if (not self._dirty and not len(self.queue)) or len(inflight) >= MAX_INFLIGHT:
                    if not inflight and not self._dirty and not len(self.queue):
                        self._idle.set()
                    wake.clear()
                    with contextlib.suppress(TimeoutError):
                        async with asyncio.timeout(1.0):
                            await wake.wait()
                    if inflight and time.monotonic() - last_ack > PUBLISH_TIMEOUT_S:
                        raise TimeoutError(f"no PUBACK for {PUBLISH_TIMEOUT_S:.0f} s")
                    continue
                self._idle.clear()
                if self._dirty:
                    states, self._dirty = self._dirty, {}
                    try:
                        await asyncio.gather(*(client.publish(t, p, qos=1, retain=True) for t, p in states.items()))
                    except BaseException:
                        self._dirty = {**states, **self._dirty}
                        raise
                if not inflight:
                    last_ack = time.monotonic()  # the timeout counts from the first unacknowledged message
                batch = self.queue.take(min(BATCH, MAX_INFLIGHT - len(inflight)))
                for i, item in enumerate(batch):
                    info = paho.publish(item[0], item[1], qos=qos)
                    if info.rc != MQTT_ERR_SUCCESS:
                        self.queue.push_front(batch[i:])
                        raise aiomqtt.MqttCodeError(info.rc, "Could not publish message")
                    if info.is_published():  # QoS 0 written at once
                        self.latency.observe(time.monotonic() - item[2])
                        self.counters["published"] += 1
                    else:
                        inflight[info.mid] = item
                await asyncio.sleep(0)  # paho writes when the loop runs its socket callbacks
        finally:
            paho.on_publish = chained
            if inflight:  # delivered after the reconnect, still bounded (QoS 1 may repeat them)
                self.queue.push_front(list(inflight.values()))

    async def _receiver(self, client: aiomqtt.Client) -> None:
        prefix = self.base.split("/")
        async for message in client.messages:
            parts = message.topic.value.split("/")
            payload = message.payload if isinstance(message.payload, bytes) else str(message.payload or "").encode()
            try:  # a handler's bug on one remote message must not cost the session (issue 12)
                if len(parts) == len(prefix) + 2 and parts[-1] == "fix":
                    self.counters["fixes_received"] += 1
                    if self.on_fix is not None:
                        self.on_fix(parts[-2], payload, bool(message.retain))
                    continue
                if len(parts) != len(prefix) + 3 or parts[-2] != "cmd":
                    continue
                self.counters["commands_received"] += 1
                if self.on_command is not None:
                    self.on_command(parts[-3], parts[-1], payload, bool(message.retain))
            except Exception:
                self.counters["handler_errors"] += 1
                if self.counters["handler_errors"] == 1:  # the first with its traceback, then counted only
                    log.exception("mqtt: error handling %s (counted as handler_errors)", message.topic.value[:128])

    async def drain(self, final: dict[str, bytes], timeout: float = DRAIN_TIMEOUT_S) -> bool:
        """Deliver what is queued plus `final` retained states, then `offline`. True if all went out."""
        for topic, payload in final.items():
            self.set_retained(topic, payload)
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(timeout):
                while self.connected and (self._dirty or len(self.queue) or not self._idle.is_set()):
                    await asyncio.sleep(0.02)
                client = self._client
                if client is not None and self.connected:
                    await client.publish(f"{self.base}/bridge/state", OFFLINE, qos=1, retain=True)
                    return True
        return False


def _ms(seconds: float | None) -> float | None:
    return None if seconds is None or seconds == float("inf") else round(seconds * 1e3, 3)


def _root(exc: BaseException) -> BaseException:
    while isinstance(exc, BaseExceptionGroup):
        exc = exc.exceptions[0]
    return exc


def _first_line(exc: BaseException) -> str:
    return (str(exc) or type(exc).__name__).splitlines()[0][:200]
