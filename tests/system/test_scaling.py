"""Bridges that share a bus: two `accelbridge run` processes on one socketcand bus (the device
simulator), a private Mosquitto, claims on `<base>/<node>/owner` (bridge/sinks/claims.py). What the
subscriber received is held against each bridge's counters."""

from __future__ import annotations

import asyncio
import collections
import json
import pathlib
import signal
from typing import Any

import aiomqtt
import pytest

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

NODES = (1, 2, 3, 4)


def _bridge_cfg(tmp: pathlib.Path, broker: PrivateBroker, ready: dict[str, Any], bridge_id: str,
                nodes: tuple[int, ...] = ()) -> pathlib.Path:  # fmt: skip
    folder = tmp / bridge_id
    folder.mkdir(exist_ok=True)
    source = socketcand_source(ready["port"], ready["channel"])
    if nodes:
        source += f"nodes = {list(nodes)}\n"
    return bridge_config(folder / "bridge.toml", broker.url, source, bridge=f'id = "{bridge_id}"\nclaims = true\n',
                         mqtt="state_interval_s = 1000.0\n", tables="[pipeline]\nsmoothing = false\n")  # fmt: skip


def _sim(tmp: pathlib.Path, duration: float) -> Proc:
    return Proc("sim", "--transport", "socketcand", "--port", str(free_port()), "--wait-client", "--realtime", "--duration",
                str(duration), *[a for n in NODES for a in ("--node", str(n))], stderr=tmp / "sim.err")  # fmt: skip


def _duplicates(collector: Collector) -> tuple[dict[int, int], int]:
    """Estimates per node, and how many (node, seq) arrived more than once."""
    seen = collections.Counter((e["node"], e["seq"]) for e in collector.estimates())
    per_node = collections.Counter(node for node, _ in seen)
    return dict(per_node), sum(n - 1 for n in seen.values())


async def _owners(port: int) -> dict[int, str]:
    """The retained `<base>/<node>/owner` claims: node -> bridge id."""
    out: dict[int, str] = {}
    async with aiomqtt.Client("127.0.0.1", port) as client:
        await client.subscribe("accelbridge/+/owner", qos=1)
        with pytest.raises(TimeoutError):  # (retained ones come at once; then nothing)
            async with asyncio.timeout(1.0):
                async for m in client.messages:
                    out[int(m.topic.value.split("/")[1])] = json.loads(bytes(m.payload))["bridge"]  # type: ignore[arg-type]
    return out


@pytest.mark.parametrize("split", ["disjoint", "overlapping"])
async def test_two_bridges_on_one_bus_publish_every_node_once(tmp_path: pathlib.Path, broker: PrivateBroker,
                                                             split: str) -> None:  # fmt: skip
    """disjoint: `nodes` splits the bus (can_filters); overlapping: both hear every node, started
    at the same instant, and the claims decide. Either way every node's estimates reach the
    subscriber, each once but for what the bridges count as duplicates."""
    sim = _sim(tmp_path, 8.0)
    collector, task = await Collector.started(broker.port)
    try:
        ready = sim.event("ready")
        halves = {"a": (1, 2), "b": (3, 4)} if split == "disjoint" else {"a": (), "b": ()}
        procs = {bid: Proc("run", "--config", str(_bridge_cfg(tmp_path, broker, ready, bid, nodes)),
                           stderr=tmp_path / f"{bid}.err") for bid, nodes in halves.items()}  # fmt: skip
        try:
            done = await asyncio.to_thread(sim.event, "done", 40)
            stats = {bid: final_stats(p, tmp_path / f"{bid}.err") for bid, p in procs.items()}
        finally:
            for p in procs.values():
                p.stop()
        await asyncio.sleep(0.3)
        owners = await _owners(broker.port)
    finally:
        sim.stop()
        task.cancel()
    per_node, duplicates = _duplicates(collector)
    claims = {bid: s["mqtt"]["claims"] for bid, s in stats.items()}
    counted = sum(c.get("claim_duplicates", 0) for c in claims.values())
    for node in NODES:  # every node reached the subscriber, most of its 8 s at 100 Hz
        assert per_node.get(node, 0) > 400, (node, per_node, claims)
    assert sorted(owners) == list(NODES), owners
    assert duplicates <= counted, (duplicates, claims)
    for bid, c in claims.items():  # what each bridge says it holds is what the retained claims say
        mine = [n for n, owner in owners.items() if owner == bid]
        assert c.get("owned", 0) == len(mine), (bid, c, owners)
    if split == "disjoint":
        assert owners == {1: "a", 2: "a", 3: "b", 4: "b"}
        assert duplicates == counted == 0 and not any(c.get("not_ours") for c in claims.values())
        # the bus filtered the other half out: neither bridge decoded a frame of the other's nodes
        for bid, nodes in halves.items():
            assert set(map(int, stats[bid]["nodes"])) == set(nodes), stats[bid]["nodes"]
    else:
        assert sum(c.get("not_ours", 0) for c in claims.values()) > 0  # the loser heard them and held back
    # node states name the owner's own bridge state (the availability rule), never the other's
    for node in NODES:
        topics = {json.loads(p)["availability_topic"] for p in collector.topic(f"accelbridge/{node}/state") if p}
        assert topics == {f"accelbridge/bridge/{owners[node]}/state"}, (node, topics)
    assert done["samples"]


async def test_a_killed_bridge_s_claims_lapse_with_its_will(tmp_path: pathlib.Path, broker: PrivateBroker) -> None:
    """Both bridges hear every node; the owner of node 1 is killed with -9: its will says its
    state is offline, its claims lapse, and the other bridge publishes the nodes from then on."""
    sim = _sim(tmp_path, 14.0)
    collector, task = await Collector.started(broker.port)
    try:
        ready = sim.event("ready")
        procs = {bid: Proc("run", "--config", str(_bridge_cfg(tmp_path, broker, ready, bid)),
                           stderr=tmp_path / f"{bid}.err") for bid in ("a", "b")}  # fmt: skip
        try:
            await until(lambda: all(collector.topic(f"accelbridge/{n}/owner") for n in NODES), 20, "claims")
            await until(lambda: len(collector.estimates()) > 200, 20, "estimates")
            owner = json.loads(collector.topic("accelbridge/1/owner")[-1])["bridge"]
            other = "b" if owner == "a" else "a"
            procs[owner].stop(signal.SIGKILL)
            killed_at = len(collector.messages)
            await until(lambda: b"offline" in collector.topic(f"accelbridge/bridge/{owner}/state"), 10, "the will")

            def after_kill(node: int) -> list[dict[str, Any]]:
                return [
                    json.loads(p) for t, p, _ in collector.messages[killed_at:] if t == f"accelbridge/{node}/position"
                ]

            await until(lambda: all(len(after_kill(n)) > 100 for n in NODES), 20, "the other bridge publishing")
            stats = final_stats(procs[other], tmp_path / f"{other}.err")
        finally:
            for p in procs.values():
                p.stop()
    finally:
        sim.stop()
        task.cancel()
    claims = stats["mqtt"]["claims"]
    assert claims["owned"] == len(NODES), claims
    assert "lapsed" in (tmp_path / f"{other}.err").read_text()
    owner_msgs = [json.loads(p)["bridge"] for p in collector.topic("accelbridge/1/owner")]
    assert owner_msgs[-1] == other


async def test_a_bridge_id_used_by_two_processes_is_reported(tmp_path: pathlib.Path, broker: PrivateBroker) -> None:
    """Two processes with one bridge.id: the broker hands the session (client id accelbridge-<id>)
    from one to the other, and the claims of the other instance are counted and logged."""
    sim = _sim(tmp_path, 30.0)
    try:
        ready = sim.event("ready")
        cfg = _bridge_cfg(tmp_path, broker, ready, "same")
        first = Proc("run", "--config", str(cfg), stderr=tmp_path / "first.err")
        second = None
        try:
            collector, task = await Collector.started(broker.port)
            await until(lambda: len(collector.estimates()) > 50, 20, "the first bridge publishing")
            task.cancel()
            (tmp_path / "same2").mkdir()
            second = Proc("run", "--config", str(_bridge_cfg(tmp_path / "same2", broker, ready, "same")),
                          stderr=tmp_path / "second.err")  # fmt: skip
            await until(lambda: "another process claims nodes as bridge same" in (tmp_path / "second.err").read_text(),
                        20, "the reuse logged")  # fmt: skip
            stats = final_stats(second, tmp_path / "second.err")
        finally:
            first.stop()
            if second is not None:
                second.stop()
    finally:
        sim.stop()
    assert stats["mqtt"]["claims"]["bridge_id_reused"] >= 1


async def test_a_late_earlier_claim_stops_the_bridge_and_its_duplicates_are_counted(
    tmp_path: pathlib.Path, broker: PrivateBroker
) -> None:
    """The window forced open: bridge a owns node 1, then a claim from bridge 0 arrives, made
    before a's (as if it had been held on the way for seconds). Bridge a stops publishing node 1
    at once and counts, as duplicates, what it published after that claim's `since`: the
    estimates the subscriber got from a whose sample time is after it."""
    sim = _sim(tmp_path, 30.0)
    collector, task = await Collector.started(broker.port)
    try:
        ready = sim.event("ready")
        proc = Proc("run", "--config", str(_bridge_cfg(tmp_path, broker, ready, "a", (1,))),
                    stderr=tmp_path / "a.err")  # fmt: skip
        try:
            await until(lambda: len(collector.estimates()) > 300, 30, "bridge a publishing node 1")
            # earlier than a's own claim: as if bridge 0 had claimed first and its claim been held
            since = json.loads(collector.topic("accelbridge/1/owner")[-1])["since"] - 0.5
            claim = {"bridge": "0", "instance": "test", "since": since, "state_topic": "accelbridge/bridge/0/state"}
            async with aiomqtt.Client("127.0.0.1", broker.port) as client:
                await client.publish("accelbridge/bridge/0/state", b"online", qos=1, retain=True)
                await client.publish("accelbridge/1/owner", json.dumps(claim).encode(), qos=1, retain=True)
            await until(lambda: "bridge 0 claimed it first" in (tmp_path / "a.err").read_text(), 10, "a lost node 1")
            await asyncio.sleep(1.0)  # (nothing more of node 1 must come)
            stats = final_stats(proc, tmp_path / "a.err")
        finally:
            proc.stop()
    finally:
        sim.stop()
        task.cancel()
    claims = stats["mqtt"]["claims"]
    after = [e for e in collector.estimates() if e["node"] == 1 and e["t"] >= since]
    # (a's count uses the time each was queued, the subscriber's the sample time: a few apart at most)
    assert abs(claims["claim_duplicates"] - len(after)) <= 5, (claims, len(after))
    assert len(after) > 250  # the 3 s and more a published: the window was open
    assert claims.get("lost") == 1 and not claims.get("owned")
    lost_at = next(i for i, (t, p, _) in enumerate(collector.messages) if t == "accelbridge/1/owner"
                   and json.loads(p)["bridge"] == "0")  # fmt: skip
    late = [t for t, _, _ in collector.messages[lost_at + 1 :] if t == "accelbridge/1/position"]
    assert len(late) <= 5, len(late)  # what was already on its way
