"""Where an estimate is published: the MQTT side of the bridge (through bridge/sinks/mqtt_client.py).

Topics under the base (default `accelbridge`):

    <base>/bridge/state        retained "online" / "offline" (the last will), online on every connect
    <base>/bridge/stats        JSON counters every state_interval_s (not retained)
    <base>/<node>/state        retained JSON: online/offline, version, mode, period, calibration, counters,
                               availability_topic (the bridge state it depends on)
    <base>/<node>/position     one JSON estimate per sample ("kind": "filtered"), decimated to publish_rate_hz
    <base>/<node>/smoothed     smoothed estimates of a motion segment once it ends in a rest
    <base>/<node>/cmd/<name>   commands in (never retained; only when commands.enabled)
    <base>/<node>/cmd/<name>/reply   MQTT 3.1.1: every command's answer (MQTT 5: the command's
                               Response Topic, with its Correlation Data; bridge/core/acks.py)
    <base>/<node>/ha           with Home Assistant discovery on: the entities' summary, rate_hz
                               (sinks/homeassistant.py; its configs go under the discovery prefix)

Delivery: estimates wait in a bounded buffer (mqtt.buffer_size) that drops the oldest first
and counts it, so a broker outage costs at most what the counter says; after a reconnect the
buffer is delivered at the configured QoS. Node states are kept apart, latest per topic, and
republished on every connect, so a retained state is never lost to overload. The client is
built inside the running loop on each connection attempt, and the reconnect waits with capped,
jittered backoff.

Availability, the one rule for every subscriber (`accelbridge status`, a dashboard, a client
library): a node is available only while its own state says `"online": true` AND the bridge
state its `availability_topic` names (`<base>/bridge/state`) says `online`. Only the bridge
state has a last will, so after a crash (kill -9, power) the node states still say online
and the bridge state says offline: the node is not available. Subscribers that read states
without an `availability_topic` (an older bridge) use `<base>/bridge/state`. The restarted
bridge says `online` again, so on every connect it reads the retained node states back and
republishes as offline each one that says online, names its bridge state and was not written
by this process (counted in `stale_states`): a node comes back only when it is heard again.

One bridge per base topic: two bridges under one base overwrite each other's retained states.
Each bridge's stats carry a random `instance` id, and the sink listens to `<base>/bridge/stats`:
live (not retained) stats from another instance are counted (`base_topic_clash`), logged once and listed in its
stats (`base_topic_shared_with`). Bridges that share a base topic by design would each publish
under a topic of their own (their own availability_topic), which this does not listen to.

One session per client id: a broker that gives the session to another client with the same
client id says so in MQTT 5 ("Session taken over"): logged as that, counted
(`session_taken_over`), and retried only after TAKEOVER_BACKOFF_INITIAL_S, doubling to
TAKEOVER_BACKOFF_MAX_S, so two bridges with one client id do not take it from each other
many times a second. A broker that just closes the socket (MQTT 3.1.1, and Mosquitto 2.0 with
MQTT 5 on a takeover) says nothing: the reconnect backoff is reset only by a session that lasted
STABLE_SESSION_S, and after SHORT_SESSIONS_WARN such short sessions in a row (with no failed
connect between them, which a broker restart would show) it is logged once, naming the client
id as a likely cause, and the takeover backoff applies.

Packet size: a publish bigger than the broker's CONNACK Maximum Packet Size is never sent: it is
dropped, counted (`too_large`, and as a refusal of its topic) and logged once per topic.

Refusals: with MQTT 5 (mqtt.protocol = "5", the default) the broker's PUBACK and SUBACK reason
codes are read; a refused publish or subscription is counted (`refused`, `refused_by_topic`,
`subscriptions_refused`, `refused_subscriptions`) and logged once per topic. MQTT 3.1.1 acknowledges a refused publish
like a delivered one, and no QoS 0 or (in paho 2.x) QoS 2 refusal is ever seen, so there the
sink also runs a canary: it subscribes to the first node's position topic (CANARY_ON_S in every
CANARY_PERIOD_S) and counts the acknowledged estimates that never come back within
CANARY_TIMEOUT_S (`canary_missing`).

Several bridges under one base (`bridge.claims`): bridge/sinks/claims.py decides which bridge
publishes a node; this sink feeds it the owner claims and bridge states it receives, asks it
before publishing an estimate or a node state, and points the will and every availability_topic
at `<base>/bridge/<id>/state` instead of `<base>/bridge/state` (docs/scaling.md).

Failover (`mqtt.urls`): after each failed or ended session the next broker is tried, after the
same backoff; what was in flight goes back to the queue and is counted in unconfirmed_on_failover.

MQTT 5 properties: every estimate carries a content type and user properties (estimate_properties);
positions expire after mqtt.message_expiry_s when it is set. MQTT 3.1.1 publishes carry none.

Decimation: a node sampling at r Hz publishes every k-th sample, k = max(1, floor(r / target)),
so the published rate is r / k, the nearest rate at or above publish_rate_hz (125 Hz at a
100 Hz target stays 125 Hz; 1 kHz gives 100 Hz; 250 Hz gives 125 Hz). k is chosen from the
sample times, and the kept samples are those with seq % k == 0, so gaps do not shift the phase.
"""

from __future__ import annotations

import asyncio
import bisect
import collections
import contextlib
import dataclasses
import logging
import math
import secrets
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Final

import orjson

from protocol import node_from_text

from ..backoff import Backoff
from ..buffer import DropOldest
from ..config import MqttConfig
from ..pipeline import Estimate, EstimateKind
from ..pipeline.estimate import ESTIMATE_SCHEMA  # also in every estimate's user properties
from .claims import Claims
from .homeassistant import HomeAssistant
from .mqtt_client import (
    ClientSettings,
    ClosedByBroker,
    Message,
    MqttClient,
    MqttError,
    PacketTooLarge,
    Protocol,
    ProtocolRefused,
    PublishProperties,
    SessionTakenOver,
    Will,
    client_settings,
)

log = logging.getLogger("accelbridge.mqtt")

BATCH: Final = 256
PUBLISH_TIMEOUT_S: Final = 10.0
MAX_INFLIGHT: Final = 256  # queued messages handed to paho and not yet acknowledged
CANARY_TIMEOUT_S: Final = 5.0  # an acknowledged canary estimate not back by then counts as missing
CANARY_ON_S: Final = 2.0  # the canary listens this long...
CANARY_PERIOD_S: Final = 20.0  # ...in every this long
MAX_REFUSED_TOPICS: Final = 256  # distinct refused topics remembered (then only counted)
DRAIN_TIMEOUT_S: Final = 3.0
#: MQTT 5's "Quota exceeded" (0x97) on a retained state: the broker's flow control (Mosquitto
#: answers it while too many of this client's QoS 2 messages wait for their PUBREL), not a verdict
#: on the message. The state is sent again this long after, unless a newer one replaced it.
QUOTA_EXCEEDED: Final = "Quota exceeded"
QUOTA_RETRY_S: Final = 0.05
STABLE_SESSION_S: Final = 30.0  # a session this long resets the reconnect backoff (3x BACKOFF_MAX_S)
SHORT_SESSIONS_WARN: Final = 3  # sessions in a row the broker closed before STABLE_SESSION_S: logged once
TAKEOVER_BACKOFF_INITIAL_S: Final = 30.0  # after "Session taken over": the other client keeps it this long...
TAKEOVER_BACKOFF_MAX_S: Final = 300.0  # ...doubling on every takeover up to this
MAX_CLASHES: Final = 16  # other instances remembered on the base topic (then only counted)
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


@dataclass(frozen=True, slots=True)
class ReplyTo:
    """Where a command's answer goes (bridge/core/acks.py): a topic and, with MQTT 5, the
    Correlation Data to echo."""

    topic: str
    correlation: bytes | None = None


#: (node segment, command name, payload, retained, where its answer goes or None)
CommandHandler = Callable[[str, str, bytes, bool, ReplyTo | None], None]
CommandAdmit = Callable[[str, str, bytes, bool, ReplyTo | None], bool]
FixHandler = Callable[[str, bytes, bool], None]


class _Decimator:
    """Which samples of one node and kind are published: every k-th (see the module docstring)."""

    __slots__ = ("idx", "k", "last_seq", "last_t", "ref_idx", "ref_t", "target_s")

    def __init__(self, target_s: float) -> None:
        self.target_s = target_s
        self.k = 1
        self.last_seq = -1
        self.last_t = self.ref_t = 0.0
        self.idx = self.ref_idx = 0

    def keep(self, seq: int, t: float) -> bool:
        dseq = (seq - self.last_seq) & 0xFFFF  # seq is 16 bits on the wire
        dt = t - self.last_t
        if self.last_seq < 0 or dseq == 0 or dseq > 0x8000 or dt <= 0.0:  # first, duplicate, reboot, clock step
            self.k, self.idx, self.ref_idx, self.ref_t = 1, 0, 0, t
        else:
            self.idx += dseq
            span = self.idx - self.ref_idx
            period = (t - self.ref_t) / span
            step = dt / dseq
            if abs(step - period) > 0.01 * period:  # the period changed (set_period): measure afresh
                self.ref_idx, self.ref_t, period = self.idx - dseq, self.last_t, step
            # (the reference spans many samples, so float noise in epoch seconds stays far below 0.1 %)
            self.k = max(1, math.floor(self.target_s / period + 1e-3))
        self.last_seq, self.last_t = seq, t
        return self.idx % self.k == 0


class MqttSink:
    def __init__(self, config: MqttConfig, *, commands_enabled: bool = False,
                 on_command: CommandHandler | None = None, fixes_enabled: bool = False,
                 on_fix: FixHandler | None = None, admit_command: CommandAdmit | None = None) -> None:  # fmt: skip
        self.config = config
        self.base = config.base_topic
        #: every node state's availability_topic, and the last will's topic (a connection has one):
        #: with bridge.claims, this bridge's own `<base>/bridge/<id>/state` (claims.py says why)
        self.shared_state_topic = f"{self.base}/bridge/state"
        self.state_topic = self.shared_state_topic
        self.stats_topic = f"{self.base}/bridge/stats"
        self.instance = secrets.token_hex(4)  # this process's bridge: tells our stats from another's
        self.clashes: set[str] = set()  # other instances seen publishing stats under our base topic
        self.backoff = Backoff()
        self.takeover_backoff = Backoff(TAKEOVER_BACKOFF_INITIAL_S, TAKEOVER_BACKOFF_MAX_S)
        self.retry_in_s = 0.0  # the wait before the next connection attempt (stats)
        self.commands_enabled = commands_enabled
        self.on_command = on_command
        self.fixes_enabled = fixes_enabled
        self.on_fix = on_fix
        self.admit_command = admit_command  # at arrival, before the queue (MqttClient.admit)
        self.protocol = Protocol(config.protocol)
        self.queue: DropOldest[Outgoing] = DropOldest(config.buffer_size)
        self.counters: Counter[str] = Counter()
        self.connected = False
        self._states: dict[str, bytes] = {}  # retained topics: republished on every connect
        self._dirty: dict[str, bytes] = {}  # retained updates not yet sent
        self._wake = asyncio.Event()
        self._target_s = 1.0 / config.publish_rate_hz
        self._decimators: dict[tuple[int, str], _Decimator] = {}
        self._client: MqttClient | None = None
        self._inflight: dict[int, Outgoing] = {}
        self._last_ack = time.monotonic()
        self._idle = asyncio.Event()
        self._idle.set()
        self.latency = Histogram()  # queued -> acknowledged (QoS 1/2) or written (QoS 0)
        self.sample_delay = Histogram()  # a filtered estimate's sample time -> queued here (wall clock)
        self.refused_by_topic: Counter[str] = Counter()
        self.subscriptions_refused: dict[str, str] = {}
        # the canary: where refusals are invisible (3.1.1, QoS 0 or 2), one estimate topic comes back to us
        self.canary_enabled = self.protocol is Protocol.V311 or config.qos != 1
        self.canary_topic: str | None = None
        self._canary_node: int | None = None
        self._canary_sent: collections.deque[float] = collections.deque()  # monotonic ack times, oldest first
        self._canary_live = False  # subscribed in this session
        self._canary_early = 0  # canary copies back before their PUBACK was read
        self._broker = 0  # index into config.brokers: the one connected to, or tried next
        self._position_props, self._smoothed_props = estimate_properties(config)
        self._unconfirmed = 0  # in flight when the last session ended (QoS 1/2)
        self.claims: Claims | None = None
        self._held_states: dict[int, bytes] = {}  # node states of nodes not (yet) ours (claims)
        if config.claims:
            self._start_claims()
        #: Home Assistant discovery (sinks/homeassistant.py), when enabled: its configs are read back
        self.homeassistant: HomeAssistant | None = None

    # --- what the service calls ----------------------------------------------------------------

    def publish_estimate(self, est: Estimate) -> None:
        key = (est.node, est.kind)
        dec = self._decimators.get(key)
        if dec is None:
            dec = self._decimators[key] = _Decimator(self._target_s)
        if not dec.keep(est.seq, est.t):
            self.counters["decimated"] += 1
            return
        if self.claims is not None and not self.claims.allows(est.node):
            return
        if est.kind == EstimateKind.FILTERED:  # (smoothed ones are late by design: a whole segment)
            self.sample_delay.observe(time.time() - est.t)
            if self._canary_node is None and self.canary_enabled:
                self._canary_node = est.node
                self.canary_topic = f"{self.base}/{est.node}/position"
                self._wake.set()
        leaf = "position" if est.kind == EstimateKind.FILTERED else "smoothed"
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

    def clear_retained(self, topic: str) -> None:
        """An empty retained message on `topic` (the broker forgets its retained one), sent once."""
        self._states.pop(topic, None)
        self._dirty[topic] = b""
        self._wake.set()

    def node_state(self, node: int, state: dict[str, object]) -> None:
        """A node's retained state (node_state_payload); with claims, once the node is this bridge's."""
        if self.homeassistant is not None:
            self.homeassistant.node_state(node, state)
        payload = self.node_state_payload(state)
        if self.claims is not None and not self.claims.owned(node):
            self._held_states[node] = payload
            return
        self.set_retained(f"{self.base}/{node}/state", payload)

    def node_state_payload(self, state: dict[str, object]) -> bytes:
        """A node state as published: stamped with when it was made (`accelbridge status` shows its
        age: a state is published on a change, so its counters are as old as that) and with the
        bridge state it depends on (the availability rule in the module docstring)."""
        return orjson.dumps({**state, "at": round(time.time(), 3), "availability_topic": self.state_topic})

    def stats(self) -> dict[str, Any]:
        """Counters, and where the latency goes: p50/p99 upper bucket bounds in ms, from a
        filtered sample's time to its queueing here (source, transport, dispatch, pipeline) and
        from the queue to the broker's acknowledgement."""
        out: dict[str, Any] = {**self.counters, "buffered": len(self.queue), "dropped": self.queue.dropped,
                               "connected": int(self.connected), "protocol": self.protocol.value,
                               "instance": self.instance}  # fmt: skip
        if len(self.config.brokers) > 1:
            host, port = self.config.brokers[self._broker]
            out["broker"] = f"{host}:{port}"
        if self.clashes:
            out["base_topic_shared_with"] = sorted(self.clashes)
        if self.homeassistant is not None:
            out["homeassistant"] = self.homeassistant.stats()
        if self.claims is not None:
            out["claims"] = self.claims.stats()
        if not self.connected and self.retry_in_s:
            out["retry_in_s"] = round(self.retry_in_s, 3)
        client = self._client
        if client is not None and client.incoming.dropped:
            out["incoming_dropped"] = client.incoming.dropped
        if client is not None and client.incoming_refused:
            out["incoming_refused"] = client.incoming_refused  # refused on arrival, never queued
        if self.refused_by_topic:
            out["refused_by_topic"] = dict(self.refused_by_topic)
        if self.subscriptions_refused:
            out["refused_subscriptions"] = dict(self.subscriptions_refused)
        if self.canary_enabled:
            out["canary"] = {"topic": self.canary_topic, "subscribed": self._canary_live,
                             "sent": self.counters["canary_sent"], "back": self.counters["canary_back"],
                             "missing": self.counters["canary_missing"]}  # fmt: skip
        for name, hist in (("sample_to_queue_ms", self.sample_delay), ("queue_to_ack_ms", self.latency)):
            if hist.count:
                out[name] = {f"p{int(q * 100)}": _ms(hist.quantile(q)) for q in (0.5, 0.99)}
        return out

    # --- refusals ----------------------------------------------------------------------------------

    def _refused(self, topic: str, reason: str) -> None:
        """A publish the broker acknowledged with a refusal: counted; logged once per topic."""
        self.counters["refused"] += 1
        if topic in self.refused_by_topic or len(self.refused_by_topic) < MAX_REFUSED_TOPICS:
            first = topic not in self.refused_by_topic
            self.refused_by_topic[topic] += 1
            if first:
                log.warning("mqtt: the broker refused a publish to %s: %s (counted from now on in mqtt.refused, "
                            "not logged again)", topic, reason)  # fmt: skip

    def _too_large(self, exc: PacketTooLarge) -> None:
        """A publish bigger than the broker takes: dropped (never sent, so never retried) and counted."""
        self.counters["too_large"] += 1
        self._refused(exc.topic, str(exc))

    async def _publish_retained(self, client: MqttClient, topic: str, payload: bytes) -> None:
        try:
            refusal = await client.publish(topic, payload, qos=1, retain=True)
        except PacketTooLarge as exc:
            self._too_large(exc)
            return
        if refusal == QUOTA_EXCEEDED:
            # a refused retained state would stay the broker's copy: a node's final state at
            # shutdown, refused so, left counters from seconds before on the broker
            self.counters["state_quota_retries"] += 1
            await asyncio.sleep(QUOTA_RETRY_S)  # (the in-flight messages' acknowledgements come in)
            if self._states.get(topic) is payload and topic not in self._dirty:
                self._dirty[topic] = payload
                self._wake.set()
        elif refusal is not None:
            self._refused(topic, refusal)

    def _other_bridge(self, payload: bytes) -> None:
        """bridge/stats under our base topic: ours, or another bridge's (a clash: module docstring)."""
        try:
            mqtt = orjson.loads(payload).get("mqtt")
            instance = mqtt.get("instance") if isinstance(mqtt, dict) else None
        except (orjson.JSONDecodeError, AttributeError):
            instance = None
        if instance == self.instance or self.claims is not None:  # (claims: bridges share the base by design)
            return
        # (ascii: remote text reaches the log and stats without an escape code or a line break)
        other = ascii(instance[:16])[1:-1] if isinstance(instance, str) else "unknown"
        self.counters["base_topic_clash"] += 1
        if other not in self.clashes and len(self.clashes) < MAX_CLASHES:
            if not self.clashes:
                log.warning("mqtt: another bridge (instance %s; this one is %s) publishes under base topic %s: the "
                            "two overwrite each other's retained states (bridge/state, node states), so neither's "
                            "availability can be trusted; give each bridge its own mqtt.base_topic (counted in "
                            "mqtt.base_topic_clash)", other, self.instance, self.base)  # fmt: skip
            self.clashes.add(other)

    def _left_online(self, topic: str, node: str, payload: bytes) -> None:
        """A retained node state this process has not published: left by a bridge that died (its
        will covers only bridge/state, which is online again now). Still saying online, it would
        make the node available until it is heard again, or for good: republished offline."""
        if topic in self._states or node_from_text(node) is None:
            return
        try:
            state = orjson.loads(payload)
        except orjson.JSONDecodeError:
            return
        if not isinstance(state, dict) or state.get("online") is not True:
            return
        if state.get("availability_topic", self.state_topic) != self.state_topic:
            return  # another bridge's node on this base topic (its own bridge state): not ours to say
        self.counters["stale_states"] += 1
        self.set_retained(topic, orjson.dumps({**state, "online": False, "state": "offline"}))

    def _on_ack(self, mid: int, refusal: str | None) -> None:
        item = self._inflight.pop(mid, None)
        if item is None:
            return
        self._last_ack = time.monotonic()
        if refusal is not None:
            self._refused(item[0], refusal)
        else:
            self.latency.observe(self._last_ack - item[2])
            self.counters["published"] += 1
            if self._canary_live and item[0] == self.canary_topic:
                self.counters["canary_sent"] += 1
                if self._canary_early:  # its copy came back before its PUBACK (the broker routes first)
                    self._canary_early -= 1
                else:
                    self._canary_sent.append(self._last_ack)
        self._wake.set()

    def _canary_check(self) -> None:
        """Acknowledged canary estimates that have not come back in CANARY_TIMEOUT_S: missing."""
        sent, cutoff = self._canary_sent, time.monotonic() - CANARY_TIMEOUT_S
        while sent and sent[0] < cutoff:
            sent.popleft()
            self.counters["canary_missing"] += 1
            if self.counters["canary_missing"] == 1:
                log.warning("mqtt: estimates published to %s do not come back to the bridge's own subscription: "
                            "the broker may be refusing them (MQTT %s cannot say so; see mqtt.canary in "
                            "bridge/stats)", self.canary_topic, self.protocol.value)  # fmt: skip

    def _canary_back(self) -> None:
        if self._canary_sent:  # delivered in order: the oldest outstanding one is this one
            self._canary_sent.popleft()
        elif self._canary_live:  # back before its own PUBACK: _on_ack settles it
            self._canary_early += 1
        else:
            return
        self.counters["canary_back"] += 1

    async def _subscribe(
        self, client: MqttClient, filters: list[tuple[str, int]], retain_as_published: bool = True
    ) -> bool:
        granted = await client.subscribe(filters, retain_as_published=retain_as_published)
        ok = True
        for g in granted:
            if g.refused:
                ok = False
                self.counters["subscriptions_refused"] += 1
                if g.topic not in self.subscriptions_refused:
                    log.warning("mqtt: the broker refused the subscription to %s: %s", g.topic, g.reason)
                self.subscriptions_refused[g.topic] = g.reason
        return ok

    # --- connection ------------------------------------------------------------------------------

    async def publish_final(self, final: dict[str, bytes]) -> None:
        """`final` retained states and `offline` over a connection of their own (the sink's task
        failed, so its connection is gone). Raises MqttError when the broker cannot be reached."""
        will = Will(self.state_topic, OFFLINE, qos=1, retain=True)
        settings = self._at_broker(client_settings(self.config, client_id=f"{self.config.client_id}-final", will=will))
        async with MqttClient(settings) as client:
            for topic, payload in self._ours(final).items():
                await self._publish_retained(client, topic, payload)
            await client.publish(self.state_topic, OFFLINE, qos=1, retain=True)

    async def run(self) -> None:
        """Connect, publish, reconnect: until cancelled (the module docstring says how long it waits)."""
        will = Will(self.state_topic, OFFLINE, qos=1, retain=True)
        base_settings = client_settings(self.config, will=will, max_inflight=MAX_INFLIGHT)
        short_sessions = 0  # in a row, closed by the broker before STABLE_SESSION_S
        refusal_logged = short_logged = False
        while True:
            began: float | None = None
            delay: float | None = None
            settings = self._at_broker(base_settings)
            try:
                async with MqttClient(settings, on_ack=self._on_ack, admit=self._admit) as client:
                    began = time.monotonic()
                    self._client = client
                    self.connected = True
                    self.counters["connects"] += 1
                    refusal_logged = False
                    log.info("mqtt: connected to %s (MQTT %s)", settings.url, self.protocol.value)
                    await self._session(client)
            except Exception as exc:
                self.counters["disconnects"] += 1
                self._next_broker(settings.url, began is not None)
                root = _root(exc)
                stable = began is not None and time.monotonic() - began >= STABLE_SESSION_S
                if stable or began is None:  # (a failed connect between them: a broker restart, not a clash)
                    short_sessions = 0
                if stable:
                    self.backoff.reset()
                if isinstance(root, ProtocolRefused):
                    self.counters["protocol_refused"] += 1
                    if not refusal_logged:  # a config problem: said once (until a connect), then counted
                        refusal_logged = True
                        log.error("mqtt: %s (retrying; counted in mqtt.protocol_refused, not logged again)",
                                  _first_line(root))  # fmt: skip
                elif isinstance(root, SessionTakenOver):
                    self.counters["session_taken_over"] += 1
                    delay = self.takeover_backoff.next_delay()
                    if self.counters["session_taken_over"] == 1:
                        log.error("mqtt: %s: two bridges with one mqtt.client_id take the session from each other; "
                                  "give each its own client_id (or leave it unset). Retrying in %.0f s, longer "
                                  "on every takeover (counted in mqtt.session_taken_over)",
                                  _first_line(root), delay)  # fmt: skip
                    else:
                        log.warning("mqtt: session taken over again (%d times); retrying in %.0f s",
                                    self.counters["session_taken_over"], delay)  # fmt: skip
                elif isinstance(root, ClosedByBroker) and began is not None and not stable:
                    self.counters["closed_by_broker"] += 1
                    short_sessions += 1
                    if short_sessions >= SHORT_SESSIONS_WARN:  # most likely a takeover the broker does not name
                        delay = self.takeover_backoff.next_delay()
                    if short_sessions == SHORT_SESSIONS_WARN and not short_logged:
                        short_logged = True
                        log.warning("mqtt: the broker closed %d sessions in a row within %.0f s of connecting, without "
                                    'a reason: is another client connecting with client_id "%s" (two bridges '
                                    "with one mqtt.client_id take the session from each other), or does the broker "
                                    "refuse something it cannot name (MQTT 3.1.1)? Retrying in %.0f s, longer each "
                                    "time (counted in mqtt.closed_by_broker)", short_sessions, STABLE_SESSION_S,
                                    settings.client_id, delay)  # fmt: skip
                    else:
                        log.warning("mqtt: %s; reconnecting", _first_line(root))
                elif isinstance(root, MqttError | OSError | TimeoutError):
                    log.warning("mqtt: %s; reconnecting", _first_line(root))
                else:
                    log.error("mqtt: unexpected error; reconnecting", exc_info=root)
            finally:
                self._client = None
                self.connected = False
                self._canary_live = False
                self._canary_sent.clear()  # what was on its way when the session ended proves nothing
                self._canary_early = 0
            self.retry_in_s = delay if delay is not None else self.backoff.next_delay()
            await asyncio.sleep(self.retry_in_s)

    async def _session(self, client: MqttClient) -> None:
        await self._publish_retained(client, self.state_topic, ONLINE)
        self._dirty = dict(self._states)  # republish every retained state on every connect
        filters = [(self.stats_topic, 0)]  # another bridge's stats under our base topic: a clash
        if self.claims is not None:
            await self._publish_retained(client, self.shared_state_topic, ONLINE)
            self.claims.on_connect()
            filters += self.claims.filters
        if self.commands_enabled:
            filters.append((f"{self.base}/+/cmd/+", 1))
        if self.fixes_enabled:
            filters.append((f"{self.base}/+/fix", 1))
        if self.homeassistant is not None:  # this bridge's discovery configs: those of nodes it no longer has go
            filters.append((self.homeassistant.config_filter, 1))
        if filters:
            await self._subscribe(client, filters)
        # the node states left online by a bridge that died: without retain-as-published, only
        # the broker's retained copies come with the retain flag
        await self._subscribe(client, [(f"{self.base}/+/state", 1)], retain_as_published=False)
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self._sender(client), name="mqtt:send")
            tg.create_task(self._receiver(client), name="mqtt:receive")
            if self.canary_enabled:
                tg.create_task(self._canary(client), name="mqtt:canary")

    async def _canary(self, client: MqttClient) -> None:
        """Subscribed CANARY_ON_S out of every CANARY_PERIOD_S (the traffic back costs one node's
        worth while on). A message acknowledged while subscribed was published before the
        UNSUBSCRIBE, so the broker routes it to us before it drops the subscription."""
        while self.canary_topic is None:
            self._wake.clear()
            await self._wake.wait()
        topic = self.canary_topic
        while True:
            # QoS 1 back at most: what the canary needs is the broker's verdict, not a second QoS 2 handshake
            self._canary_live = await self._subscribe(client, [(topic, min(self.config.qos, 1))])
            if not self._canary_live:
                return  # refused: logged and counted by _subscribe
            await asyncio.sleep(CANARY_ON_S)
            self._canary_live = False
            await client.unsubscribe([topic])
            for _ in range(int(CANARY_PERIOD_S - CANARY_ON_S)):
                await asyncio.sleep(1.0)
                self._canary_check()

    async def _sender(self, client: MqttClient) -> None:
        """Retained states awaited one by one; the queue pipelined, MAX_INFLIGHT at a time.

        Each queued message is counted when its own acknowledgement arrives (_on_ack, with the
        broker's reason code), so one slow PUBACK holds nothing else back. Unacknowledged
        messages go back to the front of the queue when the session ends.
        """
        qos = self.config.qos
        inflight = self._inflight
        wake = self._wake
        self._last_ack = time.monotonic()
        try:
            while True:
                if (not self._dirty and not len(self.queue)) or len(inflight) >= MAX_INFLIGHT:
                    if not inflight and not self._dirty and not len(self.queue):
                        self._idle.set()
                    wake.clear()
                    with contextlib.suppress(TimeoutError):
                        async with asyncio.timeout(1.0):
                            await wake.wait()
                    client.check()
                    if inflight and time.monotonic() - self._last_ack > PUBLISH_TIMEOUT_S:
                        raise TimeoutError(f"no PUBACK for {PUBLISH_TIMEOUT_S:.0f} s")
                    continue
                self._idle.clear()
                if self._dirty:
                    states, self._dirty = self._dirty, {}
                    try:
                        await asyncio.gather(*(self._publish_retained(client, t, p) for t, p in states.items()))
                    except BaseException:
                        self._dirty = {**states, **self._dirty}
                        raise
                if not inflight:
                    self._last_ack = time.monotonic()  # the timeout counts from the first unacknowledged message
                batch = self.queue.take(min(BATCH, MAX_INFLIGHT - len(inflight)))
                for i, item in enumerate(batch):
                    try:
                        mid = client.publish_nowait(item[0], item[1], qos, properties=self._properties(item[0]))
                    except PacketTooLarge as exc:
                        self._too_large(exc)
                        continue
                    except MqttError:
                        self.queue.push_front(batch[i:])
                        raise
                    if mid is None:  # QoS 0 written at once
                        self.latency.observe(time.monotonic() - item[2])
                        self.counters["published"] += 1
                        if self._canary_live and item[0] == self.canary_topic:
                            self._canary_sent.append(time.monotonic())
                            self.counters["canary_sent"] += 1
                    else:
                        inflight[mid] = item
                await asyncio.sleep(0)  # paho writes when the loop runs its socket callbacks
        finally:
            self._unconfirmed = len(inflight)
            if inflight:  # delivered after the reconnect, still bounded (QoS 1 may repeat them)
                self.queue.push_front(list(inflight.values()))
                inflight.clear()

    async def _receiver(self, client: MqttClient) -> None:
        prefix = self.base.split("/")
        async for message in client.messages():
            try:  # a handler's bug on one remote message must not cost the session
                self._received(message, prefix)
            except Exception:
                self.counters["handler_errors"] += 1
                if self.counters["handler_errors"] == 1:  # the first with its traceback, then counted only
                    log.exception("mqtt: error handling %s (counted as handler_errors)", message.topic[:128])

    def _admit(self, message: Message) -> str | None:
        """As a message arrives: the incoming queue it waits in, commands and fixes apart (a flood
        of one never pushes the other out), or None when it is refused before queueing."""
        try:
            parts = message.topic.split("/")
            depth = self.base.count("/") + 1
            if len(parts) == depth + 2 and parts[-1] == "fix":
                self.counters["fixes_received"] += 1
                return "fixes" if self.fixes_enabled and self.on_fix is not None else None
            if len(parts) == depth + 3 and parts[-2] == "cmd":
                self.counters["commands_received"] += 1
                if not self.commands_enabled or self.on_command is None:
                    return None
                reply = self.reply_to(message, parts[-3], parts[-1])
                if self.admit_command is not None and not self.admit_command(parts[-3], parts[-1], message.payload,
                                                                             message.retain, reply):  # fmt: skip
                    return None
                return "commands"
            return "other"  # the canary's copies
        except Exception:  # as in _receiver: a bug on one remote message must not cost the session
            self.counters["handler_errors"] += 1
            if self.counters["handler_errors"] == 1:
                log.exception("mqtt: error admitting %s (counted as handler_errors)", message.topic[:128])
            return None

    def _received(self, message: Message, prefix: list[str]) -> None:
        ha = self.homeassistant
        if ha is not None and message.topic.startswith(ha.config.discovery_prefix + "/") and message.retain:
            ha.on_config(message.topic, message.payload)
            return
        if message.topic == self.canary_topic:
            self._canary_back()
            return
        if message.topic == self.stats_topic:
            if not message.retain:  # (a retained stats is as old as whoever retained it: no running bridge)
                self._other_bridge(message.payload)
            return
        parts = message.topic.split("/")
        if self.claims is not None and self._claim_message(message, parts, len(prefix)):
            return
        if len(parts) == len(prefix) + 2 and parts[-1] == "state":
            if message.retain:
                self._left_online(message.topic, parts[-2], message.payload)
            return
        if len(parts) == len(prefix) + 2 and parts[-1] == "fix":
            if self.on_fix is not None and self.fixes_enabled:
                self.on_fix(parts[-2], message.payload, message.retain)
            return
        if len(parts) != len(prefix) + 3 or parts[-2] != "cmd":
            return
        if self.on_command is not None and self.commands_enabled:
            self.on_command(parts[-3], parts[-1], message.payload, message.retain,
                            self.reply_to(message, parts[-3], parts[-1]))  # fmt: skip

    def reply_to(self, message: Message, node_text: str, name: str) -> ReplyTo | None:
        """Where the answer to a command goes: its MQTT 5 Response Topic, or on MQTT 3.1.1 (which
        has none) `<base>/<node>/cmd/<name>/reply`; None when an MQTT 5 sender asked for none."""
        if message.response_topic:
            return ReplyTo(message.response_topic, message.correlation)
        if self.protocol is Protocol.V311:
            return ReplyTo(f"{self.base}/{node_text[:8]}/cmd/{name[:32]}/reply")
        return None

    def reply(self, to: ReplyTo, answer: dict[str, Any]) -> None:
        """A command's answer, at QoS 1, now (not behind the estimates' queue); when there is no
        connection it is dropped and counted (`replies_dropped`): it would be late."""
        client = self._client
        if client is None or not self.connected:
            self.counters["replies_dropped"] += 1
            return
        try:
            client.publish_nowait(to.topic, orjson.dumps(answer), 1, correlation=to.correlation)
        except MqttError:  # (PacketTooLarge too: a response topic longer than the broker takes)
            self.counters["replies_dropped"] += 1
            return
        self.counters["replies"] += 1

    async def drain(self, final: dict[str, bytes], timeout: float = DRAIN_TIMEOUT_S) -> bool:
        """Deliver what is queued plus `final` retained states, then `offline`. True if all went out."""
        if self.claims is not None:
            self.claims.stopping = True
        for topic, payload in self._ours(final).items():
            self.set_retained(topic, payload)
        with contextlib.suppress(TimeoutError, MqttError):
            async with asyncio.timeout(timeout):
                while self.connected and (self._dirty or len(self.queue) or not self._idle.is_set()):
                    await asyncio.sleep(0.02)
                client = self._client
                if client is not None and self.connected:
                    await client.publish(self.state_topic, OFFLINE, qos=1, retain=True)
                    return True
        return False

    # --- MQTT 5 properties on estimates ---------------------------------------------------------------

    def _properties(self, topic: str) -> PublishProperties | None:
        """An estimate's MQTT 5 properties (estimate_properties), by its topic's leaf; None for the rest."""
        if topic.endswith("/position"):
            return self._position_props
        if topic.endswith("/smoothed"):
            return self._smoothed_props
        return None

    # --- failover between brokers (mqtt.urls) -------------------------------------------------------

    def _at_broker(self, settings: ClientSettings) -> ClientSettings:
        """`settings` pointed at the broker in turn (mqtt.urls; one broker: always that one)."""
        host, port = self.config.brokers[self._broker]
        return dataclasses.replace(settings, host=host, port=port)

    def _next_broker(self, url: str, had_session: bool) -> None:
        """A connection ended or failed: the next broker is tried (after the usual backoff). What
        was in flight on a session that ended goes back to the front of the queue (re-sent, so
        QoS 1 may deliver it twice); it is counted in unconfirmed_on_failover because the broker
        that went away may or may not have delivered it."""
        if had_session and self._unconfirmed:
            self.counters["unconfirmed_on_failover"] += self._unconfirmed
        self._unconfirmed = 0
        brokers = self.config.brokers
        if len(brokers) > 1:
            self._broker = (self._broker + 1) % len(brokers)
            self.counters["failovers"] += 1
            host, port = brokers[self._broker]
            log.info("mqtt: %s %s; trying %s:%d next", url, "lost" if had_session else "unreachable", host, port)

    # --- claims across bridges (bridge/sinks/claims.py) ----------------------------------------------

    def _start_claims(self) -> None:
        self.state_topic = f"{self.base}/bridge/{self.config.bridge_id}/state"
        self.claims = Claims(base=self.base, bridge_id=self.config.bridge_id, instance=self.instance,
                             state_topic=self.state_topic, retain=self.set_retained, forget=self.forget_retained,
                             on_owned=self._on_owned, on_lost=self._on_lost)  # fmt: skip

    def forget_retained(self, topic: str) -> None:
        """A retained topic no longer this bridge's to republish (a claim it lost, its discovery configs)."""
        self._states.pop(topic, None)
        self._dirty.pop(topic, None)

    def _on_owned(self, node: int) -> None:
        held = self._held_states.pop(node, None)
        if held is not None:
            self.set_retained(f"{self.base}/{node}/state", held)
        if self.homeassistant is not None:
            self.homeassistant.owned(node)

    def _on_lost(self, node: int) -> None:
        """Another bridge's claim on a node this bridge owned won: its discovery configs go."""
        if self.homeassistant is not None:
            self.homeassistant.lost(node)

    def _ours(self, final: dict[str, bytes]) -> dict[str, bytes]:
        """The final node states to publish: with claims, only those of nodes this bridge owns."""
        if self.claims is None:
            return final
        claims = self.claims
        return {t: p for t, p in final.items() if (n := node_from_text(t.split("/")[-2])) is None or claims.owned(n)}

    def _claim_message(self, message: Message, parts: list[str], depth: int) -> bool:
        """An owner claim or another bridge's state, handed to the claims; True if it was one."""
        assert self.claims is not None
        if len(parts) == depth + 2 and parts[-1] == "owner":
            node = node_from_text(parts[-2])
            if node is not None:
                self.claims.on_owner(node, message.payload)
            return True
        if len(parts) == depth + 3 and parts[-3] == "bridge" and parts[-1] == "state":
            self.claims.on_bridge_state(message.topic, message.payload)
            return True
        return False


ESTIMATE_CONTENT_TYPE: Final = "application/json"
#: what an estimate's numbers are in (the schema's description says the same)
ESTIMATE_UNITS: Final = "m,m/s,m/s^2,s"  # position, velocity, acceleration, t (epoch)
ESTIMATE_FRAME: Final = "sensor"  # the sensor's axes, origin where the node was at calibration


def estimate_properties(config: MqttConfig) -> tuple[PublishProperties, PublishProperties]:
    """MQTT 5 properties of positions and of smoothed estimates: content type and user properties
    (schema, units, frame, bridge); positions also expire after mqtt.message_expiry_s, so that a
    consumer connecting late is not handed a queue of stale ones (smoothed estimates do not: they
    are late by design, a whole segment at once)."""
    user: tuple[tuple[str, str], ...] = (
        ("schema", str(ESTIMATE_SCHEMA)),
        ("units", ESTIMATE_UNITS),
        ("frame", ESTIMATE_FRAME),
    )
    if config.bridge_id:
        user += (("bridge", config.bridge_id),)
    smoothed = PublishProperties(content_type=ESTIMATE_CONTENT_TYPE, user=user)
    return dataclasses.replace(smoothed, message_expiry_s=config.message_expiry_s), smoothed


def _ms(seconds: float | None) -> float | None:
    return None if seconds is None or seconds == float("inf") else round(seconds * 1e3, 3)


def _root(exc: BaseException) -> BaseException:
    while isinstance(exc, BaseExceptionGroup):
        exc = exc.exceptions[0]
    return exc


def _first_line(exc: BaseException) -> str:
    return (str(exc) or type(exc).__name__).splitlines()[0][:200]
