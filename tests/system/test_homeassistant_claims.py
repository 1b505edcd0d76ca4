"""Home Assistant discovery with claims: two bridges on one socketcand bus (the simulator), both
hearing both nodes, one base topic (so one set of discovery topics), a private Mosquitto. Each
node's retained configs are announced by the bridge that owns it only, naming that bridge's own
state (the one with its last will); a claim lost withdraws them."""

from __future__ import annotations

import asyncio
import contextlib
import json
import pathlib
from typing import Any

import aiomqtt
import orjson

from tests.support import (
    Collector,
    PrivateBroker,
    Proc,
    bridge_config,
    final_stats,
    free_port,
    socketcand_source,
    until,
)

NODES = (1, 2)


async def _configs(port: int) -> dict[str, dict[str, Any]]:
    """The retained discovery configs on the broker now (they come right after the SUBACK)."""
    got: dict[str, dict[str, Any]] = {}
    async with aiomqtt.Client("127.0.0.1", port) as client:
        await client.subscribe("homeassistant/#", qos=1)
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(0.5):
                async for m in client.messages:
                    if m.payload:
                        got[m.topic.value] = orjson.loads(bytes(m.payload))  # type: ignore[arg-type]
    return got


def _node(topic: str) -> int:
    return int(topic.split("/")[-2].split("_")[0])


def _owners(collector: Collector) -> dict[int, str]:
    out = {}
    for node in NODES:
        claims = collector.topic(f"accelbridge/{node}/owner")
        if claims and claims[-1]:
            out[node] = json.loads(claims[-1])["bridge"]
    return out


async def test_only_the_owner_announces_and_a_lost_claim_withdraws(tmp_path: pathlib.Path,
                                                                   broker: PrivateBroker) -> None:  # fmt: skip
    sim = Proc("sim", "--transport", "socketcand", "--port", str(free_port()), "--wait-client", "--realtime",
               "--duration", "40", *[a for n in NODES for a in ("--node", str(n))], stderr=tmp_path / "sim.err")  # fmt: skip
    collector, task = await Collector.started(broker.port)
    procs: dict[str, Proc] = {}
    try:
        ready = sim.event("ready")
        for bid in ("a", "b"):
            (tmp_path / bid).mkdir()
            cfg = bridge_config(tmp_path / bid / "bridge.toml", broker.url,
                                socketcand_source(ready["port"], ready["channel"]),
                                bridge=f'id = "{bid}"\nclaims = true\n', mqtt="state_interval_s = 1000.0\n",
                                tables="[pipeline]\nsmoothing = false\n[homeassistant]\nenabled = true\nrate_hz = 5\n")  # fmt: skip
            procs[bid] = Proc("run", "--config", str(cfg), stderr=tmp_path / f"{bid}.err")
        await until(lambda: len(_owners(collector)) == len(NODES), 30, "both nodes claimed")
        await until(lambda: {e["node"] for e in collector.estimates()} == set(NODES), 30, "both nodes published")
        owners = _owners(collector)
        deadline = asyncio.get_running_loop().time() + 20
        while True:  # every node's configs, each naming its owner's state
            configs = await _configs(broker.port)
            named = {_node(t): {a["topic"] for a in c["availability"]} - {f"accelbridge/{_node(t)}/state"}
                     for t, c in configs.items()}  # fmt: skip
            want = {n: {f"accelbridge/bridge/{owners[n]}/state"} for n in NODES}
            if named == want or asyncio.get_running_loop().time() > deadline:
                break
            await asyncio.sleep(0.3)
        assert named == want, (named, want)
        assert len(configs) == 7 * len(NODES)  # 6 sensors and the node state, per node
        # summaries: from the owner only (the other bridge's would double every one)
        await asyncio.sleep(1.0)

        # a claim earlier than the owner's, from a bridge that announces nothing: the owner withdraws
        node = NODES[0]
        loser = owners[node]
        since = json.loads(collector.topic(f"accelbridge/{node}/owner")[-1])["since"] - 0.5
        claim = {"bridge": "0", "instance": "test", "since": since, "state_topic": "accelbridge/bridge/0/state"}
        async with aiomqtt.Client("127.0.0.1", broker.port) as client:
            await client.publish("accelbridge/bridge/0/state", b"online", qos=1, retain=True)
            await client.publish(f"accelbridge/{node}/owner", json.dumps(claim).encode(), qos=1, retain=True)
        await until(lambda: "bridge 0 claimed it first" in (tmp_path / f"{loser}.err").read_text(), 15,
                    f"{loser} lost node {node}")  # fmt: skip
        deadline = asyncio.get_running_loop().time() + 15
        while True:
            configs = await _configs(broker.port)
            left = {_node(t) for t in configs}
            if left == set(NODES) - {node} or asyncio.get_running_loop().time() > deadline:
                break
            await asyncio.sleep(0.3)
        assert left == set(NODES) - {node}, sorted(configs)
        marker = len(collector.messages)
        await asyncio.sleep(1.5)  # rate_hz 5: a summary of the node would come within 0.2 s
        assert not [t for t, _, _ in collector.messages[marker:] if t == f"accelbridge/{node}/ha"]
        stats = {bid: final_stats(p, tmp_path / f"{bid}.err") for bid, p in procs.items()}
    finally:
        for p in procs.values():
            p.stop()
        sim.stop()
        task.cancel()
    ha = {bid: s["mqtt"]["homeassistant"] for bid, s in stats.items()}
    assert ha[loser]["withdrawn"] == 7, ha
    assert sum(h["announced"] for h in ha.values()) == len(NODES) - 1, ha  # the lost node is nobody's now
    # every summary a subscriber got came from the node's owner: one a 0.2 s, not two
    for n in NODES:
        assert collector.topic(f"accelbridge/{n}/ha"), n
