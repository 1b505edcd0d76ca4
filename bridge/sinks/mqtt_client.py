"""The one owner of paho-mqtt: an asyncio MQTT client that reports what the broker answered.

Everything in bridge/ that talks to a broker (the service's sink, `accelbridge status`) builds
its client here, from one function (`client_settings`: address, credentials, TLS, protocol,
maximum packet size), and nothing else in bridge/ imports paho.

Theory of operation. paho does the protocol; this module drives its socket from the event
loop (a reader and, while paho has bytes to write, a writer on the socket; `loop_misc` once a
second for keepalive pings). paho's blocking `connect()` (TCP connect, TLS handshake, CONNECT)
runs in a worker thread, so the socket callbacks it fires there are passed to the loop with
`call_soon_threadsafe`. Every other paho call and callback happens in the loop's thread.
Two costs of paho's are cut without changing a byte on the wire (docs/decisions/publish-cost.md):
a publish's constant MQTT 5 properties are packed once (_PackedProperties), and the packets of
one write pass go out in one send() (_CoalescingClient), with the kernel's back-pressure as before.

Why not aiomqtt: its public `publish()` awaits a task per message and throws away the PUBACK
reason code, and its SUBACK result needs its private paho client to read in context. Here:
  - `publish_nowait()` hands a message to paho and returns its message id; `on_ack(mid, refusal)`
    is called when the broker acknowledges it, with the MQTT 5 reason name when the broker
    refused it (`"Not authorized"`), else None. Up to `max_inflight` are pipelined.
  - `subscribe()` returns one `Granted` per filter, refused ones with the reason.
  - incoming messages wait in bounded queues (`incoming_queue` each; the oldest is dropped and
    counted when one is full), read in turn with `async for message in client.messages()`.
    `admit(message)`, called as each arrives, names its queue (the sink keeps commands and
    fixes apart) or refuses it (None): what is refused is never queued, so a flood of messages
    that would be refused cannot push out one that would not.
  - MQTT 5 CONNECT carries Maximum Packet Size, so the broker never sends a bigger packet (it
    drops it for this client); MQTT 3.1.1 has no such field and paho reads any packet whole,
    so there the broker's own `max_packet_size` is the only bound.
  - the other way round, the broker's CONNACK may carry its own Maximum Packet Size (MQTT 5): a
    publish that would be bigger is never sent (a broker disconnects a client that sends one, and
    a retained state re-sent first on every connect would then loop): PacketTooLarge instead.
  - why a connection ended is told apart: the broker's DISCONNECT reason (MQTT 5; "Session taken
    over" when another client connected with this client id), the broker closing the socket
    without one, or no answer within keepalive_s. Only the broker closing the socket on an MQTT 5
    CONNECT reads as "does not speak MQTT 5". The CONNACK is awaited CONNECT_TIMEOUT_S whatever
    keepalive_s is (paho's keepalive runs from the CONNACK on, or it would cut a slow broker).
What a 3.1.1 broker cannot say: a refused publish is acknowledged like a delivered one (the
sink's self-subscription canary counts them instead); QoS 2's PUBREC reason code is ignored by
paho 2.x, and QoS 0 has no acknowledgement at all.

Errors (all MqttError, a BridgeError):
    MqttError             the connection failed or was lost; the caller reconnects
     +-- ConnectRefused   the broker answered CONNECT with a refusal (reason in the text)
     |    +-- ProtocolRefused   ...because of the protocol version: names mqtt.protocol
     +-- SessionTakenOver the broker gave the session to another client with the same client id
     +-- ClosedByBroker   the broker closed the socket without a reason (an MQTT 3.1.1 broker's
     |                    only way to end a session; some MQTT 5 brokers' on a takeover too)
     +-- PacketTooLarge   one publish was not sent (bigger than the broker takes); the
                          connection is fine and the caller goes on with the next message
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import logging
import socket
import ssl
import threading
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from typing import Any, Final

import paho.mqtt.client as paho
from paho.mqtt.enums import CallbackAPIVersion, MQTTErrorCode, MQTTProtocolVersion
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties
from paho.mqtt.reasoncodes import ReasonCode
from paho.mqtt.subscribeoptions import SubscribeOptions

from ..buffer import Lanes
from ..config import MqttConfig
from ..errors import BridgeError, ConfigError

log = logging.getLogger("accelbridge.mqtt")

CONNECT_TIMEOUT_S: Final = 10.0
DISCONNECT_TIMEOUT_S: Final = 2.0
MISC_LOOP_S: Final = 1.0  # paho's loop_misc: keepalive pings and its own timeouts
INCOMING_BATCH: Final = 64
#: paho's CONNACK codes for "wrong protocol version": 3.1.1's return code 1, MQTT 5's 0x84
_VERSION_REFUSED: Final = frozenset({1, 0x84})
SESSION_TAKEN_OVER: Final = 0x8E  # MQTT 5 DISCONNECT reason code
_KEEPALIVE_TIMEOUT: Final = 0x8D  # what paho reports for its own keepalive timeout
_NORMAL: Final = 0x00

#: (mid, refusal reason or None): a publish acknowledged by the broker
AckHandler = Callable[[int, str | None], None]
#: the incoming queue a message waits in, or None: refused, never queued
Admit = Callable[["Message"], str | None]
INCOMING_LANE: Final = "messages"  # without `admit`: one queue


class Protocol(enum.Enum):
    V5 = "5"
    V311 = "3.1.1"

    @property
    def paho(self) -> MQTTProtocolVersion:
        return MQTTProtocolVersion.MQTTv5 if self is Protocol.V5 else MQTTProtocolVersion.MQTTv311


class MqttError(BridgeError):
    """The connection could not be made or was lost (the text says why, in one line)."""


class ConnectRefused(MqttError):
    """CONNACK said no: bad credentials, not authorised, server unavailable..."""


def _retrieve(fut: asyncio.Future[Any]) -> None:
    """Mark a future's exception as seen (whoever awaits it still gets it)."""
    if not fut.cancelled():
        fut.exception()


class ProtocolRefused(ConnectRefused):
    """The broker does not speak the configured MQTT version (a config problem, not transient)."""


class SessionTakenOver(MqttError):
    """The broker ended this session because another client connected with its client id."""


class ClosedByBroker(MqttError):
    """The broker (or something on the way) closed the socket without saying why."""


class PacketTooLarge(MqttError):
    """This one publish is bigger than the broker's Maximum Packet Size: it was not sent."""

    def __init__(self, topic: str, size: int, limit: int) -> None:
        super().__init__(f"Packet too large: {size} bytes, the broker takes at most {limit} (not sent)")
        self.topic, self.size, self.limit = topic, size, limit


def publish_size(topic: str, payload: bytes, qos: int, protocol: Protocol, properties_size: int = 1) -> int:
    """The bytes of the PUBLISH packet paho writes (what a broker's Maximum Packet Size counts);
    `properties_size`: the MQTT 5 properties with their length (1: none)."""
    remaining = 2 + len(topic.encode()) + len(payload) + (2 if qos else 0)
    return _packet_size(remaining + (properties_size if protocol is Protocol.V5 else 0))


@dataclass(frozen=True, slots=True)
class PublishProperties:
    """MQTT 5 PUBLISH properties (left out over MQTT 3.1.1, which has none)."""

    message_expiry_s: int = 0  # 0: none
    content_type: str | None = None
    user: tuple[tuple[str, str], ...] = ()


def connect_size(s: ClientSettings) -> int:
    """The bytes of the CONNECT packet paho writes for these settings (MQTT 5: Maximum Packet Size
    its only property)."""
    v5 = s.protocol is Protocol.V5
    remaining = 10 + 2 + len(s.client_id.encode()) + (6 if v5 else 0)  # (protocol name, level, flags, keepalive)
    if s.will is not None:
        remaining += 2 + len(s.will.topic.encode()) + 2 + len(s.will.payload) + (1 if v5 else 0)
    if s.username is not None:
        remaining += 2 + len(s.username.encode()) + (2 + len(s.password.encode()) if s.password is not None else 0)
    return _packet_size(remaining)


def _packet_size(remaining: int) -> int:
    """A packet's whole size from its remaining length (fixed header byte, 1-4 length bytes)."""
    return 1 + 1 + (remaining >= 128) + (remaining >= 16_384) + (remaining >= 2_097_152) + remaining


@dataclass(frozen=True, slots=True)
class Will:
    topic: str
    payload: bytes
    qos: int = 1
    retain: bool = True


@dataclass(frozen=True, slots=True)
class ClientSettings:
    """Everything needed to reach a broker: built by client_settings(), the only place."""

    host: str
    port: int
    client_id: str
    protocol: Protocol
    keepalive_s: int = 30
    username: str | None = None
    password: str | None = field(default=None, repr=False)
    tls_context: ssl.SSLContext | None = None
    max_packet_size: int = 65536
    max_inflight: int = 256  # paho's default, 20, caps QoS 1 at ~2,000 messages/s here
    incoming_queue: int = 1024
    will: Will | None = None
    #: small messages sent at once (Nagle off): for a client that sends few and waits on the
    #: answer (bridge/client.py's commands); the bridge's own stream leaves it on (see __aenter__)
    tcp_nodelay: bool = False
    #: > 0: a session the broker keeps this long after a disconnect (MQTT 5 Session Expiry
    #: Interval; 3.1.1: clean_session off), with the subscriptions and the QoS 1/2 messages
    #: queued for them; 0: a clean session on every connect (the bridge's)
    session_expiry_s: int = 0

    @property
    def url(self) -> str:
        return f"{'mqtts' if self.tls_context else 'mqtt'}://{self.host}:{self.port}"


def client_settings(cfg: MqttConfig, *, client_id: str | None = None, will: Will | None = None,
                    max_inflight: int = 256) -> ClientSettings:  # fmt: skip
    """The client's arguments for every command that talks to the broker (TLS included)."""
    context = None
    if cfg.tls:
        try:
            context = ssl.create_default_context(cafile=cfg.ca_file)
            if cfg.cert_file:
                context.load_cert_chain(cfg.cert_file, cfg.key_file)
        except (OSError, ssl.SSLError) as exc:  # the files exist (config checked): not PEM, or a wrong key
            raise ConfigError(f"mqtt.ca_file / cert_file / key_file: cannot load: {exc}") from None
    return ClientSettings(
        host=cfg.host, port=cfg.port, client_id=client_id if client_id is not None else cfg.client_id,
        protocol=Protocol(cfg.protocol), keepalive_s=cfg.keepalive_s, username=cfg.username,
        password=cfg.password, tls_context=context, max_packet_size=cfg.max_packet_size,
        max_inflight=max_inflight, incoming_queue=cfg.incoming_queue, will=will,
    )  # fmt: skip


@dataclass(frozen=True, slots=True)
class Message:
    topic: str
    payload: bytes
    retain: bool
    qos: int
    response_topic: str | None = None  # MQTT 5 Response Topic: where the sender wants an answer
    correlation: bytes | None = None  # MQTT 5 Correlation Data, echoed in the answer


@dataclass(frozen=True, slots=True)
class Granted:
    """One SUBACK entry: the granted QoS, or the refusal."""

    topic: str
    qos: int | None  # None: refused
    reason: str

    @property
    def refused(self) -> bool:
        return self.qos is None


def _default_lane(message: Message) -> str:
    return INCOMING_LANE


def _reason(rc: ReasonCode | int) -> str:
    return str(rc) if isinstance(rc, ReasonCode) else paho.error_string(rc)


class MqttClient:
    """One connection: `async with MqttClient(settings) as client:` connects (raising MqttError)."""

    def __init__(self, settings: ClientSettings, *, on_ack: AckHandler | None = None,
                 admit: Admit | None = None) -> None:  # fmt: skip
        self.settings = settings
        self.on_ack = on_ack
        self.admit = admit
        self.incoming: Lanes[Message] = Lanes(settings.incoming_queue, key=_default_lane)
        self.incoming_refused = 0  # refused by `admit`, never queued
        self._loop: asyncio.AbstractEventLoop | None = None
        self._connected: asyncio.Future[None] | None = None
        self._lost: asyncio.Future[None] | None = None
        self._subacks: dict[int, asyncio.Future[list[ReasonCode]]] = {}
        self._acks: dict[int, asyncio.Future[str | None]] = {}
        self._misc: asyncio.Task[None] | None = None
        self._fd = -1
        self._loop_thread = -1
        #: the broker's Maximum Packet Size from its CONNACK (MQTT 5), None: it named none
        self.broker_max_packet: int | None = None
        self._props: dict[PublishProperties, tuple[Properties, int]] = {}  # paho's, and their packed size
        self._paho = self._build()

    @property
    def protocol(self) -> Protocol:
        return self.settings.protocol

    def _build(self) -> paho.Client:
        s = self.settings
        keep = {"clean_session": False} if s.session_expiry_s > 0 and s.protocol is Protocol.V311 else {}
        c = _CoalescingClient(CallbackAPIVersion.VERSION2, client_id=s.client_id, protocol=s.protocol.paho,
                        reconnect_on_failure=False, **keep)  # type: ignore[arg-type]  # fmt: skip
        c.max_inflight_messages_set(s.max_inflight)
        if s.username is not None:
            c.username_pw_set(s.username, s.password)
        if s.tls_context is not None:
            c.tls_set_context(s.tls_context)
        if s.will is not None:
            c.will_set(s.will.topic, s.will.payload, s.will.qos, s.will.retain)
        c.on_connect = self._on_connect
        c.on_disconnect = self._on_disconnect
        c.on_publish = self._on_publish
        c.on_subscribe = self._on_subscribe
        c.on_unsubscribe = self._on_subscribe
        c.on_message = self._on_message
        c.on_socket_open = self._on_socket_open
        c.on_socket_close = self._on_socket_close
        c.on_socket_register_write = self._on_register_write
        c.on_socket_unregister_write = self._on_unregister_write
        return c

    # --- connect / disconnect --------------------------------------------------------------------

    async def __aenter__(self) -> MqttClient:
        loop = self._loop = asyncio.get_running_loop()
        self._loop_thread = threading.get_ident()
        self._connected, self._lost = loop.create_future(), loop.create_future()
        # a CONNACK refusal that arrives after this attempt was given up (cancelled at shutdown,
        # timed out) must not surface as asyncio's "Future exception was never retrieved"
        self._connected.add_done_callback(_retrieve)
        s = self.settings
        props = None
        if s.protocol is Protocol.V5:
            props = Properties(PacketTypes.CONNECT)  # type: ignore[no-untyped-call]
            props.MaximumPacketSize = s.max_packet_size
            if s.session_expiry_s > 0:
                props.SessionExpiryInterval = s.session_expiry_s
        try:
            await loop.run_in_executor(None, self._connect_blocking, props)
        except (OSError, ValueError) as exc:
            raise MqttError(f"cannot connect to {s.url}: {exc}") from None
        try:
            async with asyncio.timeout(CONNECT_TIMEOUT_S):
                await asyncio.wait({self._connected, self._lost}, return_when=asyncio.FIRST_COMPLETED)
        except TimeoutError:
            self._close()
            raise MqttError(f"no CONNACK from {s.url} within {CONNECT_TIMEOUT_S:.0f} s") from None
        if not self._connected.done():
            lost = self._lost.exception()
            self._close()
            if not isinstance(lost, ClosedByBroker):  # (our keepalive ran out: a slow broker, not a refusal)
                raise MqttError(f"no CONNACK: {lost} (a slow broker, not a protocol problem)") from None
            # (Mosquitto closes on a CONNECT bigger than its max_packet_size too, and says so only in its log)
            size = f"a broker whose max_packet_size is below this CONNECT's {connect_size(s)} bytes closes too"
            if s.protocol is Protocol.V5:
                # paho reports no reason: the broker closed the connection on an MQTT 5 CONNECT
                raise ProtocolRefused(f"{s.url} closed the connection before acknowledging an MQTT 5 CONNECT "
                                      f'(mqtt.protocol = "5"; set mqtt.protocol = "3.1.1" if the broker '
                                      f"speaks only 3.1.1; {size}: its log says which)")  # fmt: skip
            raise MqttError(f"{s.url} closed the connection before acknowledging CONNECT ({size})")
        refused = self._connected.exception()
        if refused is not None:
            self._close()
            raise refused
        # keepalive from CONNACK on: before it, paho's keepalive would cut a broker slower than
        # keepalive_s to answer (CONNECT_TIMEOUT_S bounds that wait)
        self._misc = loop.create_task(self._misc_loop(), name="mqtt:misc")
        return self  # (no TCP_NODELAY: with it every PUBREL/PUBACK is a segment of its own, and the
        # QoS 2 overload test lost input to the extra CPU; aiomqtt, used before, did not set it either)

    def _connect_blocking(self, props: Properties | None) -> None:
        s = self.settings
        if props is None:
            self._paho.connect(s.host, s.port, s.keepalive_s)
        else:
            self._paho.connect(s.host, s.port, s.keepalive_s, clean_start=s.session_expiry_s <= 0, properties=props)

    async def __aexit__(self, *exc: object) -> None:
        assert self._lost is not None
        try:
            if not self._lost.done() and self._paho.disconnect() == paho.MQTT_ERR_SUCCESS:
                with contextlib.suppress(TimeoutError, MqttError):
                    async with asyncio.timeout(DISCONNECT_TIMEOUT_S):
                        await asyncio.shield(self._lost)
        finally:
            self._close()

    def _close(self) -> None:
        if self._misc is not None:
            self._misc.cancel()
        self._detach(self._fd)
        with contextlib.suppress(Exception):
            self._paho.disconnect()
        # disconnect() only queues a DISCONNECT, which nothing writes once detached: a broker that
        # never sent CONNACK kept the socket until the garbage collector found this client
        sock = self._paho.socket()
        if sock is not None:
            sock.close()
        self._fail(MqttError("connection closed"))

    def _fail(self, exc: MqttError) -> None:
        if self._lost is not None and not self._lost.done():
            self._lost.set_exception(exc)
            self._lost.exception()  # retrieved: a lost connection is reported by whoever waits, if anyone
        pending: list[asyncio.Future[Any]] = [*self._subacks.values(), *self._acks.values()]
        for fut in pending:
            if not fut.done():
                fut.set_exception(exc)
        self._subacks.clear()
        self._acks.clear()

    def check(self) -> None:
        """Raise the MqttError that ended the connection, if it has ended."""
        if self._lost is not None and self._lost.done():
            raise self._lost.exception() or MqttError("disconnected")

    async def wait_lost(self) -> None:
        """Return never; raise MqttError when the connection ends."""
        assert self._lost is not None
        await asyncio.shield(self._lost)
        raise MqttError("disconnected")

    # --- what callers do --------------------------------------------------------------------------

    def publish_nowait(self, topic: str, payload: bytes, qos: int, retain: bool = False,
                       properties: PublishProperties | None = None, *, correlation: bytes | None = None,
                       response_topic: str | None = None) -> int | None:  # fmt: skip
        """Hand a message to paho: its mid (acknowledged later through on_ack), or None when
        it is already written (QoS 0). Raises MqttError when paho refuses it (disconnected), and
        PacketTooLarge, having sent nothing, when it is bigger than the broker takes.
        `correlation` and `response_topic` are MQTT 5 properties (left out on 3.1.1)."""
        self.check()
        props, props_size = (
            (None, 1) if properties is None or self.protocol is Protocol.V311 else self._paho_props(properties)
        )
        limit = self.broker_max_packet
        if self.protocol is Protocol.V5 and (correlation is not None or response_topic is not None):
            props = Properties(PacketTypes.PUBLISH)  # type: ignore[no-untyped-call]  # (a reply's own: never cached)
            if correlation is not None:
                props.CorrelationData = correlation
            if response_topic is not None:
                props.ResponseTopic = response_topic
            props_size = len(props.pack())  # type: ignore[no-untyped-call]
        if limit is not None and (size := publish_size(topic, payload, qos, self.protocol, props_size)) > limit:
            raise PacketTooLarge(topic, size, limit)
        info = self._paho.publish(topic, payload, qos, retain, props)
        if info.rc != paho.MQTT_ERR_SUCCESS:
            raise MqttError(f"could not publish: {paho.error_string(info.rc)}")
        return None if info.is_published() else info.mid

    def _paho_props(self, properties: PublishProperties) -> tuple[Properties, int]:
        """paho's Properties for these (built once per distinct value: the sink has a few)."""
        cached = self._props.get(properties)
        if cached is None:
            props = Properties(PacketTypes.PUBLISH)  # type: ignore[no-untyped-call]
            if properties.message_expiry_s:
                props.MessageExpiryInterval = properties.message_expiry_s
            if properties.content_type is not None:
                props.ContentType = properties.content_type
            if properties.user:
                props.UserProperty = list(properties.user)
            packed = _PackedProperties.of(props)
            cached = self._props[properties] = (packed, len(packed.pack()))
        return cached

    async def publish(self, topic: str, payload: bytes, qos: int = 1, retain: bool = False,
                      timeout: float = CONNECT_TIMEOUT_S, *, correlation: bytes | None = None,
                      response_topic: str | None = None) -> str | None:  # fmt: skip
        """Publish and wait for the acknowledgement: None, or the broker's refusal reason
        (PacketTooLarge, as publish_nowait, when it was not sent)."""
        assert self._loop is not None
        fut: asyncio.Future[str | None] = self._loop.create_future()
        mid = self.publish_nowait(topic, payload, qos, retain, correlation=correlation, response_topic=response_topic)
        if mid is None:
            return None
        self._acks[mid] = fut
        try:
            async with asyncio.timeout(timeout):
                return await fut
        except TimeoutError:
            raise MqttError(f"no acknowledgement for {topic} within {timeout:.0f} s") from None
        finally:
            self._acks.pop(mid, None)

    async def subscribe(self, filters: list[tuple[str, int]], *, retain_as_published: bool = False,
                        timeout: float = CONNECT_TIMEOUT_S) -> list[Granted]:  # fmt: skip
        """Subscribe (MQTT 5: with retain-as-published, so a retained message forwarded live
        still says so) and return what the broker granted, per filter."""
        assert self._loop is not None
        self.check()
        if self.protocol is Protocol.V5:
            topics: list[tuple[str, Any]] = [(t, SubscribeOptions(qos=q, retainAsPublished=retain_as_published))
                                             for t, q in filters]  # fmt: skip
        else:
            topics = list(filters)
        rc, mid = self._paho.subscribe(topics)
        if rc != paho.MQTT_ERR_SUCCESS or mid is None:
            raise MqttError(f"could not subscribe: {paho.error_string(rc)}")
        fut: asyncio.Future[list[ReasonCode]] = self._loop.create_future()
        self._subacks[mid] = fut
        try:
            async with asyncio.timeout(timeout):
                codes = await fut
        except TimeoutError:
            raise MqttError(f"no SUBACK within {timeout:.0f} s") from None
        finally:
            self._subacks.pop(mid, None)
        return [
            Granted(t, None if rc.is_failure else rc.value, _reason(rc))
            for (t, _), rc in zip(filters, codes, strict=False)
        ]

    async def unsubscribe(self, topics: list[str], timeout: float = CONNECT_TIMEOUT_S) -> None:
        assert self._loop is not None
        self.check()
        rc, mid = self._paho.unsubscribe(topics)
        if rc != paho.MQTT_ERR_SUCCESS or mid is None:
            raise MqttError(f"could not unsubscribe: {paho.error_string(rc)}")
        fut: asyncio.Future[list[ReasonCode]] = self._loop.create_future()
        self._subacks[mid] = fut  # (UNSUBACK shares the mid space and the handling)
        try:
            async with asyncio.timeout(timeout):
                await fut
        except TimeoutError:
            raise MqttError(f"no UNSUBACK within {timeout:.0f} s") from None
        finally:
            self._subacks.pop(mid, None)

    async def messages(self) -> AsyncIterator[Message]:
        """Incoming messages until the connection ends (then MqttError)."""
        assert self._lost is not None
        while True:
            self.check()
            get = asyncio.ensure_future(self.incoming.get_batch(INCOMING_BATCH))
            waits: set[asyncio.Future[Any]] = {get, self._lost}
            try:
                done, _ = await asyncio.wait(waits, return_when=asyncio.FIRST_COMPLETED)
            finally:
                if not get.done():
                    get.cancel()  # (also when the caller's timeout cancels us)
            if get not in done:
                self.check()
            for message in get.result():
                yield message

    # --- paho callbacks (the loop's thread, except the socket ones during connect) -----------------

    def _on_connect(self, client: paho.Client, userdata: Any, flags: Any, rc: ReasonCode, props: Any = None) -> None:
        fut = self._connected
        if fut is None or fut.done():
            return
        if not rc.is_failure:
            limit = getattr(props, "MaximumPacketSize", None)
            self.broker_max_packet = limit if isinstance(limit, int) and limit > 0 else None
            fut.set_result(None)
        elif rc.value in _VERSION_REFUSED and self.protocol is Protocol.V5:
            fut.set_exception(
                ProtocolRefused(
                    f'{self.settings.url} refused MQTT 5 ({rc}; mqtt.protocol = "5": '
                    f'set mqtt.protocol = "3.1.1" for a broker that speaks only 3.1.1)'
                )
            )
        elif rc.value in _VERSION_REFUSED:
            fut.set_exception(
                ProtocolRefused(f'{self.settings.url} refused MQTT 3.1.1 ({rc}; mqtt.protocol = "3.1.1")')
            )
        else:
            fut.set_exception(ConnectRefused(f"{self.settings.url} refused the connection: {rc}"))

    def _on_disconnect(self, client: paho.Client, userdata: Any, flags: Any, rc: ReasonCode, props: Any = None) -> None:
        self._fail(self._why_disconnected(bool(getattr(flags, "is_disconnect_packet_from_server", False)), rc))

    def _why_disconnected(self, from_broker: bool, rc: ReasonCode) -> MqttError:
        """paho reports a socket the broker closed as "Unspecified error", like a DISCONNECT that
        says so: the flag tells them apart, and each gets a sentence that says what happened."""
        s = self.settings
        if from_broker and rc.value == SESSION_TAKEN_OVER:
            return SessionTakenOver(f'{s.url} gave this session to another client with client_id "{s.client_id}" '
                                    f"(MQTT 5 DISCONNECT: {rc})")  # fmt: skip
        if from_broker:
            return MqttError(f"{s.url} disconnected this client: {rc}")
        if rc.value == _KEEPALIVE_TIMEOUT:
            return MqttError(f"no answer from {s.url} within keepalive_s ({s.keepalive_s} s)")
        if rc.value == _NORMAL:
            return MqttError("disconnected")
        return ClosedByBroker(f"{s.url} closed the connection without a reason")

    def _on_publish(self, client: paho.Client, userdata: Any, mid: int, rc: ReasonCode, props: Any) -> None:
        refusal = str(rc) if rc.is_failure else None
        fut = self._acks.pop(mid, None)
        if fut is not None:
            if not fut.done():
                fut.set_result(refusal)
        elif self.on_ack is not None:
            self.on_ack(mid, refusal)

    def _on_subscribe(self, client: paho.Client, userdata: Any, mid: int, codes: list[ReasonCode], props: Any) -> None:
        fut = self._subacks.pop(mid, None)
        if fut is not None and not fut.done():
            fut.set_result(codes)

    def _on_message(self, client: paho.Client, userdata: Any, m: paho.MQTTMessage) -> None:
        props = getattr(m, "properties", None)
        response = getattr(props, "ResponseTopic", None) if props is not None else None
        correlation = getattr(props, "CorrelationData", None) if props is not None else None
        message = Message(m.topic, bytes(m.payload), bool(m.retain), m.qos, response,
                          bytes(correlation) if correlation is not None else None)  # fmt: skip
        lane = INCOMING_LANE if self.admit is None else self.admit(message)
        if lane is None:
            self.incoming_refused += 1
            return
        self.incoming.lane(lane).put(message)

    def _in_loop(self, fn: Callable[..., None], *args: Any) -> None:
        """Run fn in the loop's thread: now if this is it, else soon (paho's connect thread)."""
        assert self._loop is not None
        if threading.get_ident() == self._loop_thread:
            fn(*args)
        else:
            with contextlib.suppress(RuntimeError):  # (the loop closed: nothing left to watch or unwatch)
                self._loop.call_soon_threadsafe(fn, *args)

    def _on_socket_open(self, client: paho.Client, userdata: Any, sock: Any) -> None:
        if self.settings.tcp_nodelay:
            with contextlib.suppress(OSError, AttributeError):  # (not TCP: nothing to turn off)
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._in_loop(self._attach, sock.fileno())

    def _attach(self, fd: int) -> None:
        assert self._loop is not None
        self._fd = fd
        self._loop.add_reader(fd, self._readable)
        if self._paho.want_write():
            self._loop.add_writer(fd, self._writable)

    def _on_socket_close(self, client: paho.Client, userdata: Any, sock: Any) -> None:
        self._in_loop(self._detach, sock.fileno())

    def _detach(self, fd: int) -> None:
        assert self._loop is not None
        if self._fd == fd and fd >= 0:
            self._loop.remove_reader(fd)
            self._loop.remove_writer(fd)
            self._fd = -1

    def _on_register_write(self, client: paho.Client, userdata: Any, sock: Any) -> None:
        self._in_loop(self._want_write, sock.fileno(), True)

    def _on_unregister_write(self, client: paho.Client, userdata: Any, sock: Any) -> None:
        self._in_loop(self._want_write, sock.fileno(), False)

    def _want_write(self, fd: int, want: bool) -> None:
        if self._fd != fd or self._loop is None:
            return  # (registered before _attach: _attach looks at want_write itself; or already closed)
        try:
            if want:
                self._loop.add_writer(fd, self._writable)
            else:
                self._loop.remove_writer(fd)
        except OSError as exc:  # closed under us (a broker killed): paho's close callback is on its way
            self._fail(MqttError(f"connection lost: {exc}"))

    def _readable(self) -> None:
        try:
            while True:
                rc = self._paho.loop_read()
                sock = self._paho.socket()
                # an SSLSocket may hold decoded bytes the selector will not announce again
                if rc != paho.MQTT_ERR_SUCCESS or not (isinstance(sock, ssl.SSLSocket) and sock.pending()):
                    break
        except Exception as exc:  # a broken socket: paho raises what the OS said
            self._fail(MqttError(f"connection lost: {exc}"))
            return
        if rc not in (paho.MQTT_ERR_SUCCESS, paho.MQTT_ERR_AGAIN):
            self._fail(MqttError(f"connection lost: {paho.error_string(rc)}"))

    def _writable(self) -> None:
        try:
            rc = self._paho.loop_write()
        except Exception as exc:
            self._fail(MqttError(f"connection lost: {exc}"))
            return
        if rc not in (paho.MQTT_ERR_SUCCESS, paho.MQTT_ERR_AGAIN):
            self._fail(MqttError(f"connection lost: {paho.error_string(rc)}"))

    async def _misc_loop(self) -> None:
        while self._paho.loop_misc() == paho.MQTT_ERR_SUCCESS:
            await asyncio.sleep(MISC_LOOP_S)
        self._fail(MqttError("connection lost (keepalive)"))


class _PackedProperties(Properties):
    """paho's Properties whose bytes are packed once: paho packs a publish's properties on every
    send, and a constant set (an estimate's) cost more than the rest of the publish (docs/decisions/publish-cost.md).
    The bytes are paho's own pack() of the same values, so the wire is unchanged."""

    _packed: bytes

    @classmethod
    def of(cls, props: Properties) -> _PackedProperties:
        packed = cls(props.packetType)
        for name, value in vars(props).items():
            object.__setattr__(packed, name, value)  # (the values as set, past paho's checks once)
        object.__setattr__(packed, "_packed", bytes(props.pack()))  # type: ignore[no-untyped-call]
        return packed

    def pack(self) -> bytes:
        return self._packed


#: bytes gathered before a send() even within one write pass (a bound on what is held here)
COALESCE_BYTES: Final = 65_536
_DISCONNECT: Final = bytes([PacketTypes.DISCONNECT << 4])  # a DISCONNECT packet's first byte


class _CoalescingClient(paho.Client):
    """paho's client with one send() per write pass instead of one per packet (docs/decisions/publish-cost.md).

    paho's `_packet_write` (the body of `loop_write`, which the loop's writer callback runs) sends
    each queued packet with a send() of its own. Here the packets of one pass are gathered and sent
    together at its end (or every COALESCE_BYTES): the same bytes in the same order. What the
    kernel does not take stays in `_unsent`, and while it does, `want_write()` is True (so paho
    keeps the writer registered) and no packet is taken from paho's queue: back-pressure is the
    kernel's, as before, with at most COALESCE_BYTES more held here. A packet is handed to paho's
    bookkeeping (QoS 0 "written", keepalive) when it joins the gathered bytes, as it was when the
    kernel took it; a send error surfaces from the pass as paho's own (connection lost). Outside a
    pass (paho's other callers of _sock_send, if any) packets go out at once, after `_unsent`."""

    _gather: bytearray | None = None
    _unsent: bytes = b""

    def _flush(self) -> None:
        """Send what waits (gathered, then unsent); what the kernel does not take stays unsent.
        Raises BlockingIOError when some stays, OSError as the socket does."""
        if self._gather:
            self._unsent += bytes(self._gather)  # (after what waits already: the order is kept)
            self._gather.clear()
        while self._unsent:
            sent = super()._sock_send(self._unsent)  # (paho's: TLS want-read/write as BlockingIOError)
            self._unsent = self._unsent[sent:]
            if sent <= 0:
                raise BlockingIOError

    def _sock_send(self, buf: bytes | bytearray) -> int:
        if self._unsent:
            self._flush()  # (BlockingIOError: paho keeps the packet and waits for writable)
        gather = self._gather
        if gather is None:
            return super()._sock_send(buf)
        if buf[:1] == _DISCONNECT:
            # paho closes the socket as soon as a DISCONNECT is written: it goes out now, after
            # what was gathered, or (BlockingIOError) waits in paho's queue as it did before
            self._flush()
            return super()._sock_send(buf)
        gather += buf
        if len(gather) >= COALESCE_BYTES:
            try:
                self._flush()
            except BlockingIOError:
                pass  # (taken: held in _unsent, and the next packet waits for it)
        return len(buf)

    def _packet_write(self) -> MQTTErrorCode:
        if self._gather is not None:  # (re-entered from a callback: paho's plain pass)
            return super()._packet_write()
        self._gather = bytearray()
        try:
            rc = super()._packet_write()
        finally:
            gather, self._gather = self._gather, None
        if gather:
            self._unsent += bytes(gather)
        try:
            self._flush()
        except BlockingIOError:
            self._call_socket_register_write()  # (want_write() says so too)
            return MQTTErrorCode.MQTT_ERR_AGAIN if rc == paho.MQTT_ERR_SUCCESS else rc
        except (AttributeError, ValueError):
            return rc  # (no socket: as paho's own pass)
        except OSError as exc:
            self._easy_log(paho.MQTT_LOG_ERR, "failed to send on socket: %s", exc)
            return MQTTErrorCode.MQTT_ERR_CONN_LOST
        return rc

    def want_write(self) -> bool:
        return bool(self._unsent) or super().want_write()

    def _sock_close(self) -> None:
        self._unsent = b""  # (a closed socket's: what was in flight is re-sent by the sink, as ever)
        super()._sock_close()
