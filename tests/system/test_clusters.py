"""Real broker clusters, started here on loopback ports: three nats-server processes clustered
with JetStream and their MQTT listeners (MQTT 3.1.1 only: mqtt.protocol = "3.1.1"), and two
Mosquittos bridged to each other. Two bridges on one socketcand bus (half the boards each, with
claims) publish to different brokers; a subscriber on another receives every estimate; the
broker one bridge uses is killed, the bridge fails over (mqtt.urls), and what the subscriber
missed of that bridge's nodes is held against its counters."""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import pathlib
import subprocess
import time
from collections.abc import Iterator

import aiomqtt
import pytest

from tests.support import (
    MOSQUITTO,
    NATS,
    ROOT_USER,
    Proc,
    bridge_config,
    final_stats,
    free_port,
    needs_nats,
    socketcand_source,
    until,
    until_metrics,
)

HALVES = {"a": (1, 2), "b": (3, 4)}
#: positions published per node per second: the boards sample at 100 Hz, every DECIMATION-th is
#: published (at 100 Hz per node, a NATS node on a loaded 2-core machine kept its QoS 1 stores
#: seconds behind once a peer had died, and refused subscriptions)
DECIMATION = 4
CLUSTER_READY_S = 60.0  # JetStream elects its meta leader and creates the MQTT streams first


class Broker:
    """One broker process of a cluster: its MQTT port, killed or stopped by the test."""

    def __init__(self, argv: list[str], log: pathlib.Path, mqtt_port: int) -> None:
        self.argv, self.log, self.port = argv, log, mqtt_port
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> None:
        with self.log.open("ab") as out:
            self.proc = subprocess.Popen(self.argv, stdout=out, stderr=out)

    def kill(self) -> None:
        if self.proc is not None:
            self.proc.kill()
            self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)

    @property
    def url(self) -> str:
        return f"mqtt://127.0.0.1:{self.port}"


@contextlib.contextmanager
def _running(brokers: list[Broker]) -> Iterator[None]:
    """Each broker started; on the way out each one stopped (those that started)."""
    try:
        for b in brokers:
            b.start()
        yield
    finally:
        for b in brokers:
            b.stop()


@contextlib.contextmanager
def nats_cluster(tmp: pathlib.Path, size: int = 3) -> Iterator[list[Broker]]:
    ports = [(free_port(), free_port(), free_port()) for _ in range(size)]  # client, route, mqtt
    brokers = []
    for i, (client, _route, mqtt) in enumerate(ports):
        routes = ", ".join(f"nats://127.0.0.1:{p[1]}" for j, p in enumerate(ports) if j != i)
        conf = tmp / f"nats{i}.conf"
        conf.write_text(f"""server_name: n{i}
listen: 127.0.0.1:{client}
jetstream {{ store_dir: "{tmp / f"js{i}"}", max_memory_store: 64MB, max_file_store: 256MB }}
cluster {{ name: accelbridge, listen: 127.0.0.1:{ports[i][1]}, routes: [{routes}] }}
mqtt {{ listen: 127.0.0.1:{mqtt}, stream_replicas: 3, consumer_replicas: 3 }}
""")
        brokers.append(Broker([NATS, "-c", str(conf)], tmp / f"nats{i}.log", mqtt))
    with _running(brokers):
        yield brokers


@contextlib.contextmanager
def mosquitto_pair(tmp: pathlib.Path) -> Iterator[list[Broker]]:
    """Two Mosquittos; the second bridges `accelbridge/#` both ways with the first, QoS 1."""
    ports = [free_port(), free_port()]
    brokers = []
    for i, port in enumerate(ports):
        conf = tmp / f"mosquitto{i}.conf"
        bridge = "" if i == 0 else (f"connection pair\naddress 127.0.0.1:{ports[0]}\ntopic accelbridge/# both 1\n"
                                    "cleansession true\nrestart_timeout 1\n")  # fmt: skip
        conf.write_text(f"listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\n{ROOT_USER}{bridge}")
        brokers.append(Broker([MOSQUITTO, "-c", str(conf)], tmp / f"mosquitto{i}.log", port))
    with _running(brokers):
        yield brokers


async def _connectable(port: int, deadline: float) -> None:
    """Until an MQTT 3.1.1 CONNECT on `port` is accepted (a NATS node answers once JetStream is up)."""
    while True:
        try:
            async with aiomqtt.Client("127.0.0.1", port, identifier=f"ready-{port}", timeout=5):
                return
        except aiomqtt.MqttError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.3)


class Subscriber:
    """(node, seq) of every position the broker at `port` delivers, QoS 1, a persistent session
    (a NATS node whose peer died may close it while JetStream elects new leaders): reconnects."""

    def __init__(self, port: int, qos: int) -> None:
        self.port, self.qos = port, qos
        self.got: collections.Counter[tuple[int, int]] = collections.Counter()
        self.subscribed = asyncio.Event()

    async def run(self) -> None:
        while True:
            with contextlib.suppress(aiomqtt.MqttError):
                async with aiomqtt.Client("127.0.0.1", self.port, identifier="cluster-sub", keepalive=60,
                                          clean_session=False) as client:  # fmt: skip
                    await client.subscribe("accelbridge/+/position", qos=self.qos)
                    self.subscribed.set()
                    async for m in client.messages:
                        e = json.loads(bytes(m.payload))  # type: ignore[arg-type]
                        self.got[e["node"], e["seq"]] += 1
            await asyncio.sleep(0.2)

    def nodes(self, nodes: tuple[int, ...]) -> int:
        return sum(1 for node, _ in self.got if node in nodes)


async def _failover_run(tmp: pathlib.Path, brokers: list[Broker], sub_on: Broker, protocol: str, qos: int,
                        kill: bool = True, boards_s: float | None = None) -> None:  # fmt: skip
    """Bridge a on brokers[0] (then brokers[1]), bridge b on brokers[1] (then brokers[0]); the
    subscriber on `sub_on`; brokers[0] killed mid-stream (with `kill`). The boards run for
    `boards_s`, or (None) until both halves have delivered a second more after the failover."""
    deadline = time.monotonic() + CLUSTER_READY_S
    for b in brokers:
        await _connectable(b.port, deadline)
    sub = Subscriber(sub_on.port, qos)
    sub_task = asyncio.create_task(sub.run())
    sim = Proc("sim", "--transport", "socketcand", "--port", str(free_port()), "--wait-client", "--realtime",
               "--duration", str(boards_s or 60), *[a for n in (1, 2, 3, 4) for a in ("--node", str(n))],
               stderr=tmp / "sim.err")  # fmt: skip
    procs: dict[str, Proc] = {}
    metrics = {"a": free_port(), "b": free_port()}
    try:
        await asyncio.wait_for(sub.subscribed.wait(), 20)
        ready = sim.event("ready")
        order = {"a": [brokers[0], brokers[1]], "b": [brokers[1], brokers[0]]}
        for bid, nodes in HALVES.items():
            (tmp / bid).mkdir()
            urls = ", ".join(f'"{b.url}"' for b in order[bid])
            cfg = bridge_config(tmp / bid / "bridge.toml", "", socketcand_source(ready["port"], ready["channel"])
                                + f"nodes = {list(nodes)}\n",
                                mqtt=f'urls = [{urls}]\nprotocol = "{protocol}"\nqos = {qos}\nkeepalive_s = 5\npublish_rate_hz = {100 / DECIMATION}\n'
                                     "state_interval_s = 1000.0\n",
                                bridge=f'id = "{bid}"\nclaims = true\nmetrics_port = {metrics[bid]}\n',
                                tables="[pipeline]\nsmoothing = false\n")  # fmt: skip
            cfg.write_text(cfg.read_text().replace('url = ""\n', "", 1))  # (urls instead)
            procs[bid] = Proc("run", "--config", str(cfg), stderr=tmp / f"{bid}.err")
        await until(lambda: sub.nodes(HALVES["a"]) > 75 and sub.nodes(HALVES["b"]) > 75, 40,
                    "both bridges' estimates at the subscriber")  # fmt: skip
        if kill:
            brokers[0].kill()
            await until_metrics(metrics["a"], lambda m: m["accelbridge_mqtt_failovers_total"] >= 1
                                and m["accelbridge_mqtt_connected"] == 1, 40, "bridge a failed over")  # fmt: skip
        if boards_s is None:  # a second of both halves after the failover, then the boards stop
            after = {bid: sub.nodes(nodes) for bid, nodes in HALVES.items()}
            await until(lambda: all(sub.nodes(nodes) > after[bid] + 50 for bid, nodes in HALVES.items()), 40,
                        "both bridges' estimates after the failover")  # fmt: skip
            done = await asyncio.to_thread(sim.finish)
        else:
            done = await asyncio.to_thread(sim.event, "done", 60)
        sent = {int(n): c - 1 for n, c in done["samples"].items()}  # the last seq each board sent

        def last(node: int) -> int:  # the last one published: every DECIMATION-th from the first heard
            first = min((s for n, s in sub.got if n == node), default=sent[node] + 1)  # (none yet: not reached)
            return first + (sent[node] - first) // DECIMATION * DECIMATION

        await until(lambda: all((n, last(n)) in sub.got for n in sent), 40, "every node's last estimate")
        stats = {bid: final_stats(p, tmp / f"{bid}.err")["mqtt"] for bid, p in procs.items()}
    finally:
        for p in procs.values():
            p.stop()
        sim.stop()
        sub_task.cancel()
    for bid, nodes in HALVES.items():
        missing = 0
        for node in nodes:
            seqs = {s for n, s in sub.got if n == node}
            missing += len(set(range(min(seqs), last(node) + 1, DECIMATION)) - seqs)
        s = stats[bid]
        assert s["claims"].get("owned") == len(nodes), s["claims"]
        if bid == "b" or not kill:  # its broker stayed up: it lost nothing
            assert missing == s["dropped"] == 0, (bid, missing, s)
        else:  # what was in flight when its broker died was re-sent to the next one
            assert s["dropped"] <= missing <= s["dropped"] + s.get("unconfirmed_on_failover", 0), (bid, missing, s)
            assert s["failovers"] >= 1


@needs_nats
@pytest.mark.slow
async def test_a_nats_cluster_delivers_every_estimate_across_nodes_and_survives_one(tmp_path: pathlib.Path) -> None:
    """Every estimate at the subscriber is published at a quarter of the boards' rate (DECIMATION)."""
    with nats_cluster(tmp_path) as nodes:
        # a fixed 14 s of boards: ended on a condition instead (as the Mosquittos' run is), this
        # run took longer, not shorter (docs/decisions/suite-time.md)
        await _failover_run(tmp_path, nodes, nodes[2], "3.1.1", 1, boards_s=14.0)


@pytest.mark.slow
async def test_two_bridged_mosquittos_deliver_every_estimate_and_survive_one(tmp_path: pathlib.Path) -> None:
    with mosquitto_pair(tmp_path) as pair:
        await _failover_run(tmp_path, pair, pair[1], "5", 1)
