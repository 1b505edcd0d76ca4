"""The bytes a publish puts on the wire are paho's own: the client's pre-packed MQTT 5
properties and its one send() per write pass against stock paho (its Properties packed on every
publish, a send() per packet), both to a stand-in broker on a real loopback TCP socket that
records every byte and answers CONNECT, PUBLISH (QoS 1 and 2) and PUBREL as a broker does."""

from __future__ import annotations

import asyncio
import socket
from typing import Any

import paho.mqtt.client as paho
import pytest

from bridge import config as config_mod
from bridge.sinks import mqtt_client
from bridge.sinks.mqtt import MqttSink, estimate_properties
from bridge.sinks.mqtt_client import ClientSettings, MqttClient, Protocol

ROUNDS = 300  # x 5 publishes: many times the kernel's buffers (4 KiB each way) while the stand-in reads nothing
PAYLOAD = b'{"node": 5, "t": 1765000000.01, "seq": 1, "kind": "filtered", "position": [0.1, 0.2, 0.3]}' * 2


class StandIn:
    """A broker's side of one connection: records the bytes, answers; `reading` cleared: reads
    nothing (the client's kernel buffer fills: back-pressure)."""

    def __init__(self, v5: bool) -> None:
        self.v5 = v5
        self.received = bytearray()
        self.reading = asyncio.Event()
        self.reading.set()
        self.done = asyncio.Event()

    async def start(self) -> int:
        sock = socket.socket()
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # (inherited by the accepted socket)
        sock.bind(("127.0.0.1", 0))
        self.server = await asyncio.start_server(self._serve, sock=sock)
        return int(sock.getsockname()[1])

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while True:
                await self.reading.wait()
                head = await reader.readexactly(1)
                length, shift, raw = 0, 0, bytearray()
                while True:
                    b = (await reader.readexactly(1))[0]
                    raw.append(b)
                    length |= (b & 0x7F) << shift
                    shift += 7
                    if not b & 0x80:
                        break
                body = await reader.readexactly(length)
                self.received += head + raw + body
                kind = head[0] >> 4
                if kind == 1:  # CONNECT
                    writer.write(b"\x20\x03\x00\x00\x00" if self.v5 else b"\x20\x02\x00\x00")
                elif kind == 3 and head[0] & 0x06:  # PUBLISH at QoS 1/2: its mid after the topic
                    at = 2 + int.from_bytes(body[:2], "big")
                    writer.write((b"\x40\x02" if head[0] & 0x06 == 2 else b"\x50\x02") + body[at : at + 2])
                elif kind == 6:  # PUBREL
                    writer.write(b"\x70\x02" + body[:2])
                elif kind == 12:  # PINGREQ
                    writer.write(b"\xd0\x00")
                elif kind == 14:  # DISCONNECT
                    break
                await writer.drain()
        except asyncio.IncompleteReadError:
            pass
        finally:
            self.done.set()
            writer.close()


def _packets(stream: bytes) -> list[bytes]:
    """The packets of a byte stream, in order."""
    out, at = [], 0
    while at < len(stream):
        length, shift, n = 0, 0, 1
        while True:
            b = stream[at + n]
            length |= (b & 0x7F) << shift
            shift, n = shift + 7, n + 1
            if not b & 0x80:
                break
        out.append(stream[at : at + n + length])
        at += n + length
    return out


async def _session(v5: bool, back_pressure: bool) -> tuple[bytes, int]:
    """Every kind of publish the sink makes; the bytes the stand-in received, and the client's
    send() calls."""
    cfg = config_mod.parse({"mqtt": {"message_expiry_s": 30}} if v5 else
                           {"mqtt": {"protocol": "3.1.1"}}).mqtt  # fmt: skip
    sink = MqttSink(cfg)
    position = sink._properties("accelbridge/5/position")  # noqa: SLF001  the sink's own choice, by leaf
    smoothed = sink._properties("accelbridge/5/smoothed")  # noqa: SLF001
    assert (position, smoothed) == estimate_properties(cfg) and position is not None
    broker = StandIn(v5)
    port = await broker.start()
    sends = 0
    real_send = paho.Client._sock_send  # noqa: SLF001  counted: the send() calls

    def counted(self: paho.Client, buf: Any) -> int:
        nonlocal sends
        sends += 1
        return real_send(self, buf)

    acked: list[int] = []
    settings = ClientSettings("127.0.0.1", port, "wire", Protocol.V5 if v5 else Protocol.V311)
    real_open = MqttClient._on_socket_open  # noqa: SLF001  wrapped: a small send buffer

    def small_buffer(self: MqttClient, client: paho.Client, userdata: Any, sock: socket.socket) -> None:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)  # (the kernel holds little: back-pressure soon)
        real_open(self, client, userdata, sock)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(paho.Client, "_sock_send", counted)
        mp.setattr(MqttClient, "_on_socket_open", small_buffer)
        async with MqttClient(settings, on_ack=lambda mid, refusal: acked.append(mid)) as client:
            if back_pressure:
                broker.reading.clear()
            expected = 0
            for i in range(ROUNDS):
                node = i % 16 + 1
                sent = [
                    client.publish_nowait(f"accelbridge/{node}/position", PAYLOAD, 1, properties=position),
                    client.publish_nowait(f"accelbridge/{node}/smoothed", PAYLOAD, 2, properties=smoothed),
                    client.publish_nowait(f"accelbridge/{node}/state", b'{"online": true}', 1, retain=True),
                    client.publish_nowait("accelbridge/bridge/stats", PAYLOAD, 0),
                    client.publish_nowait("accelbridge/5/position", PAYLOAD, 0, properties=position),
                ]
                if i % 50 == 0:
                    sent.append(client.publish_nowait(f"accelbridge/{node}/cmd/x/reply", b"{}", 1,
                                                      correlation=b"c%d" % i, response_topic="r/x"))  # fmt: skip
                expected += sum(mid is not None for mid in sent)
                if i % 8 == 7:
                    await asyncio.sleep(0)
            if back_pressure:
                while not client._paho.want_write():  # noqa: SLF001  the kernel took no more: paho holds the rest
                    await asyncio.sleep(0.01)
                broker.reading.set()
            while len(acked) < expected:
                await asyncio.sleep(0.01)
        await broker.done.wait()
    broker.server.close()
    return bytes(broker.received), sends


@pytest.mark.parametrize("v5", [True, False], ids=["mqtt5", "mqtt311"])
@pytest.mark.parametrize("back_pressure", [False, True], ids=["flowing", "back-pressure"])
async def test_publishes_put_the_same_bytes_on_the_wire_as_stock_paho(v5: bool, back_pressure: bool) -> None:
    ours, our_sends = await _session(v5, back_pressure)
    with pytest.MonkeyPatch.context() as mp:  # stock paho: its client, its Properties packed per publish
        mp.setattr(mqtt_client, "_CoalescingClient", paho.Client)
        mp.setattr(mqtt_client._PackedProperties, "of", staticmethod(lambda props: props))  # noqa: SLF001
        stock, stock_sends = await _session(v5, back_pressure)
    # (the order of the two streams' packets differs where a PUBREL or a publish held back by
    # max_inflight meets the read side's timing: every packet, bytes and count, is the same)
    assert len(ours) > 100_000 and sorted(_packets(ours)) == sorted(_packets(stock))
    assert len(_packets(ours)) > 5 * ROUNDS
    assert our_sends * 4 < stock_sends  # (the point of it: a send() per pass, not per packet)
