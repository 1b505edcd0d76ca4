"""What a broker refuses, seen by the bridge: the paho adapter against real brokers (a private
Mosquitto with an ACL, a private nats-server whose MQTT listener speaks only 3.1.1), then the
bridge itself counting, logging and reporting (bridge/stats, `accelbridge status`)."""

from __future__ import annotations

import asyncio
import contextlib
import json
import pathlib
import signal
import subprocess
from collections.abc import Iterator
from typing import Any

import aiomqtt
import pytest

from bridge import config as config_mod
from bridge.sinks.mqtt import CANARY_TIMEOUT_S
from bridge.sinks.mqtt_client import MqttClient, ProtocolRefused, client_settings
from tests.support import (
    NATS,
    PrivateBroker,
    Proc,
    cli,
    free_port,
    needs_nats,
    private_mosquitto,
    stats_until,
    uart_source,
    wait_port,
    write_config,
)

#: anonymous clients may read everything of accelbridge's but publish only under accelbridge/bridge/
ACL = "topic read accelbridge/#\ntopic readwrite accelbridge/bridge/#\n"


@contextlib.contextmanager
def _acl_broker(tmp: pathlib.Path) -> Iterator[int]:
    (tmp / "acl").write_text(ACL)
    with private_mosquitto(tmp, f"acl_file {tmp / 'acl'}\n") as port:
        yield port


@contextlib.contextmanager
def _nats(tmp: pathlib.Path) -> Iterator[int]:
    """nats-server's MQTT listener (3.1.1 only), user `bridge` may not subscribe to commands."""
    port, mqtt_port = free_port(), free_port()
    conf = tmp / "nats.conf"
    conf.write_text(f"""server_name: accelbridge_test
listen: 127.0.0.1:{port}
jetstream {{ store_dir: "{tmp / "js"}" }}
mqtt {{ listen: 127.0.0.1:{mqtt_port} }}
authorization {{ users: [ {{ user: bridge, password: pw, permissions: {{ subscribe: {{ deny: ["accelbridge.*.cmd.*"] }} }} }} ] }}
""")
    with (tmp / "nats.log").open("wb") as log:
        proc = subprocess.Popen([NATS, "-c", str(conf)], stdout=log, stderr=log)
    try:
        wait_port(mqtt_port)
        yield mqtt_port
    finally:
        proc.terminate()
        proc.wait(10)


def _mqtt_cfg(port: int, **keys: Any) -> config_mod.MqttConfig:
    return config_mod.parse({"mqtt": {"url": f"mqtt://127.0.0.1:{port}", **keys}}).mqtt


# --- the adapter -----------------------------------------------------------------------------------


async def test_a_refusal_after_a_cancelled_connect_is_no_unretrieved_future() -> None:
    """A broker that refuses MQTT 5 only after the bridge gave the attempt up (shutdown while
    connecting): asyncio logged "Future exception was never retrieved" with the ProtocolRefused
    (seen once in CI, on a 3.1.1-only broker stopped after 3 s)."""
    refused = asyncio.Event()

    async def broker(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        await reader.read(256)  # the CONNECT
        await asyncio.sleep(0.3)
        writer.write(bytes([0x20, 0x03, 0x00, 0x84, 0x00]))  # CONNACK: 0x84 Unsupported protocol version
        await writer.drain()
        refused.set()
        await asyncio.sleep(0.5)
        writer.close()

    server = await asyncio.start_server(broker, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    async with server:
        client = MqttClient(client_settings(_mqtt_cfg(port)))
        attempt = asyncio.create_task(client.__aenter__())
        await asyncio.sleep(0.1)
        attempt.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await attempt
        await asyncio.wait_for(refused.wait(), 5)
        await asyncio.sleep(0.2)  # the refusal is read now, by the socket still registered
        connected = client._connected  # noqa: SLF001  the future asyncio would report at collection
        assert connected is not None and connected.done()
        # asyncio logs "Future exception was never retrieved" when such a future is collected
        # with this flag still set (at the process's exit in CI); reading it first would clear it
        assert not connected._log_traceback  # noqa: SLF001  asyncio's own flag for exactly that
        assert isinstance(connected.exception(), ProtocolRefused)
        client._close()  # noqa: SLF001  what the sink does with an attempt it gave up


async def test_adapter_reads_puback_reason_codes(tmp_path: pathlib.Path) -> None:
    with _acl_broker(tmp_path) as port:
        async with MqttClient(client_settings(_mqtt_cfg(port))) as v5:
            assert await v5.publish("accelbridge/5/position", b"{}", qos=1) == "Not authorized"
            assert await v5.publish("accelbridge/bridge/stats", b"{}", qos=1) is None
        async with MqttClient(client_settings(_mqtt_cfg(port, protocol="3.1.1"))) as v311:
            # what MQTT 3.1.1 cannot say: the same refusal is acknowledged like a delivery
            assert await v311.publish("accelbridge/5/position", b"{}", qos=1) is None


async def test_adapter_max_packet_size_and_bounded_queue(tmp_path: pathlib.Path, broker: PrivateBroker) -> None:
    async with MqttClient(client_settings(_mqtt_cfg(broker.port, max_packet_size=65536, incoming_queue=10))) as c:
        granted = await c.subscribe([("t/#", 1)])
        assert [g.refused for g in granted] == [False]
        async with aiomqtt.Client("127.0.0.1", broker.port) as other:
            await other.publish("t/big", b"x" * 1_000_000, qos=1)
            for i in range(50):
                await other.publish("t/small", str(i).encode(), qos=1)
        async with asyncio.timeout(10):
            while c.incoming.dropped < 40:
                await asyncio.sleep(0.02)
        got = []
        async with asyncio.timeout(5):
            async for m in c.messages():
                got.append((m.topic, m.payload))
                if len(got) == 10:
                    break
    # the broker never sent the 1 MB message (Maximum Packet Size); the queue kept the newest 10
    assert got == [("t/small", str(i).encode()) for i in range(40, 50)]
    assert c.incoming.dropped == 40


@needs_nats
async def test_adapter_against_a_3_1_1_only_broker(tmp_path: pathlib.Path) -> None:
    with _nats(tmp_path) as port:
        with pytest.raises(ProtocolRefused, match=r'mqtt\.protocol = "5"'):
            async with MqttClient(client_settings(_mqtt_cfg(port, username="bridge", password="pw"))):
                pass
        cfg = _mqtt_cfg(port, username="bridge", password="pw", protocol="3.1.1")
        async with MqttClient(client_settings(cfg)) as c:
            granted = await c.subscribe([("accelbridge/+/cmd/+", 1), ("accelbridge/+/fix", 1)])
        assert [g.refused for g in granted] == [True, False]


# --- the bridge --------------------------------------------------------------------------------------


def _bridge_cfg(tmp: pathlib.Path, port: int, source: str, mqtt: str = "", tables: str = "") -> pathlib.Path:
    return write_config(tmp / "bridge.toml", f'[bridge]\nstate_dir = "state"\n[mqtt]\nurl = "mqtt://127.0.0.1:{port}"\n'
                                             f"state_interval_s = 0.5\n{mqtt}\n{tables}\n{source}")  # fmt: skip


@pytest.mark.parametrize("protocol", ["5", "3.1.1"])
async def test_bridge_reports_what_the_broker_refuses(tmp_path: pathlib.Path, protocol: str) -> None:
    """ACL: only accelbridge/bridge/# may be published. MQTT 5: every refused estimate and state is
    counted and each topic logged once; 3.1.1: the canary counts the estimates that never return."""
    sim = Proc("sim", "--transport", "uart-tcp", "--wait-client", "--node", "31", "--realtime", "--duration", "30",
               stderr=tmp_path / "sim.err")  # fmt: skip
    with _acl_broker(tmp_path) as port:
        ready = sim.event("ready")
        cfg = _bridge_cfg(tmp_path, port, uart_source(ready["url"]), f'protocol = "{protocol}"')
        bridge = Proc("run", "--config", str(cfg), stderr=tmp_path / "bridge.err")
        try:
            if protocol == "5":
                stats = await stats_until(
                    port, lambda s: s["mqtt"].get("refused_by_topic", {}).get("accelbridge/31/position", 0) > 200
                )
                refused = stats["mqtt"]["refused_by_topic"]
                assert refused["accelbridge/31/position"] > 200 and refused["accelbridge/31/state"] >= 1
            else:
                stats = await stats_until(port, lambda s: s["mqtt"].get("canary", {}).get("missing", 0) > 50)
                canary = stats["mqtt"]["canary"]
                assert canary["topic"] == "accelbridge/31/position" and canary["sent"] >= canary["missing"]
                assert canary["back"] == 0
            table = await asyncio.to_thread(cli, "status", "--config", str(cfg), "--wait", "1.5")
        finally:
            assert bridge.stop(signal.SIGINT) == 0
            sim.stop()
    assert table.returncode == 0, table.stderr
    if protocol == "5":
        assert "the broker refused" in table.stdout and "accelbridge/31/position" in table.stdout, table.stdout
    else:
        assert "canary:" in table.stdout and "never came back" in table.stdout, table.stdout
    err = (tmp_path / "bridge.err").read_text()
    final = json.loads(err.strip().splitlines()[-1])["mqtt"]
    if protocol == "5":
        # once per topic, then counters
        assert err.count("refused a publish to accelbridge/31/position") == 1, err[-3000:]
        assert err.count("refused a publish to accelbridge/31/state") == 1
        assert final["refused"] >= final["refused_by_topic"]["accelbridge/31/position"] > 200
        assert final.get("published", 0) < 50  # (only what accelbridge/bridge/ may take: stats, bridge/state)
    else:
        assert err.count("do not come back") == 1
    assert "Traceback" not in err


@needs_nats
async def test_bridge_against_a_3_1_1_only_broker(tmp_path: pathlib.Path) -> None:
    """MQTT 5 refused: one line naming mqtt.protocol (run and status), no silent fallback;
    on 3.1.1 the refused command subscription is logged and counted."""
    with _nats(tmp_path) as port:
        source = uart_source("socket://127.0.0.1:9")
        cfg = _bridge_cfg(tmp_path, port, source, 'username = "bridge"\npassword = "pw"\n',
                          "[commands]\nenabled = true\n")  # fmt: skip
        status = await asyncio.to_thread(cli, "status", "--config", str(cfg), "--wait", "1")
        assert status.returncode == 2
        assert status.stderr.count("\n") == 1 and 'mqtt.protocol = "5"' in status.stderr, status.stderr
        run = await asyncio.to_thread(cli, "run", "--config", str(cfg), "--duration", "3")
        assert run.returncode == 0
        lines = [x for x in run.stderr.splitlines() if "mqtt.protocol" in x]
        assert lines and all("ERROR" in x and "refused MQTT 5" in x for x in lines), run.stderr[-2000:]
        stats = json.loads(run.stderr.strip().splitlines()[-1])["mqtt"]
        assert stats.get("connects", 0) == 0 and stats["protocol_refused"] >= 1

        cfg = _bridge_cfg(tmp_path, port, source, 'username = "bridge"\npassword = "pw"\nprotocol = "3.1.1"\n',
                          "[commands]\nenabled = true\nfixes = true\n")  # fmt: skip
        run = await asyncio.to_thread(cli, "run", "--config", str(cfg), "--duration", "3")
        assert run.returncode == 0, run.stderr[-2000:]
        stats = json.loads(run.stderr.strip().splitlines()[-1])["mqtt"]
        assert stats["connects"] >= 1 and stats["subscriptions_refused"] >= 1
        assert list(stats["refused_subscriptions"]) == ["accelbridge/+/cmd/+"]  # (the fix subscription was granted)
        assert "refused the subscription to accelbridge/+/cmd/+" in run.stderr
        assert "Traceback" not in run.stderr


@needs_nats
async def test_status_survives_an_availability_topic_the_broker_refuses(tmp_path: pathlib.Path) -> None:
    """A node state names as its availability_topic one the status user may not subscribe to:
    nats-server refuses it in its SUBACK, and `status` exited 2 for every node. It notes the
    refusal; that node is not available, the others are shown as usual."""
    with _nats(tmp_path) as port:
        async with aiomqtt.Client("127.0.0.1", port, username="bridge", password="pw",
                                  protocol=aiomqtt.ProtocolVersion.V311) as client:  # fmt: skip
            hostile = {"online": True, "availability_topic": "accelbridge/9/cmd/x"}  # (denied: cmd topics)
            await client.publish("accelbridge/5/state", json.dumps(hostile).encode(), qos=1, retain=True)
            await client.publish("accelbridge/6/state", b'{"online": true}', qos=1, retain=True)
            await client.publish("accelbridge/bridge/state", b"online", qos=1, retain=True)
        cfg = _bridge_cfg(tmp_path, port, "", 'username = "bridge"\npassword = "pw"\nprotocol = "3.1.1"\n')
        table = await asyncio.to_thread(cli, "status", "--config", str(cfg), "--wait", "2")
        as_json = await asyncio.to_thread(cli, "status", "--config", str(cfg), "--json", "--wait", "2")
    assert table.returncode == 0, table.stderr
    assert "refused the subscription to accelbridge/9/cmd/x" in table.stdout, table.stdout
    assert json.loads(as_json.stdout)["available"] == {"5": False, "6": True}, as_json.stdout


async def test_canary_is_quiet_when_nothing_is_refused(tmp_path: pathlib.Path, broker: PrivateBroker) -> None:
    sim = Proc("sim", "--transport", "uart-tcp", "--wait-client", "--node", "32", "--realtime", "--duration", "30",
               stderr=tmp_path / "sim.err")  # fmt: skip
    ready = sim.event("ready")
    cfg = _bridge_cfg(tmp_path, broker.port, uart_source(ready["url"]), 'protocol = "3.1.1"')
    bridge = Proc("run", "--config", str(cfg), stderr=tmp_path / "bridge.err")
    try:
        stats = await stats_until(broker.port, lambda s: s["mqtt"].get("canary", {}).get("back", 0) > 100)
        await asyncio.sleep(CANARY_TIMEOUT_S + 1.0)  # a negative needs its window: past the timeout of the first ones
        later = await stats_until(broker.port, lambda s: True)
    finally:
        assert bridge.stop(signal.SIGINT) == 0
        sim.stop()
    assert stats["mqtt"]["canary"]["missing"] == 0 and later["mqtt"]["canary"]["missing"] == 0, later["mqtt"]
    assert "do not come back" not in (tmp_path / "bridge.err").read_text()
