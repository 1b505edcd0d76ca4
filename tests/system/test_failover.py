"""Broker failover (`mqtt.urls`): a bridge on two private Mosquittos, the one it uses killed,
stopped or frozen (SIGSTOP) mid-stream; a subscriber on each broker; what they received
together held against the bridge's `dropped` and `unconfirmed_on_failover`."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import pathlib
import signal
from typing import Any

import aiomqtt
import pytest

from tests.support import (
    PrivateBroker,
    Proc,
    bridge_config,
    free_port,
    socketcand_source,
    until,
    until_metrics,
)

NODE = 7


class Subscriber:
    """Positions from one broker, QoS 1, a persistent session (what was queued while the broker
    was frozen still arrives after it resumes); reconnects until cancelled."""

    def __init__(self, port: int, name: str) -> None:
        self.port, self.name = port, name
        self.seqs: list[int] = []
        self.subscribed = asyncio.Event()

    async def run(self) -> None:
        while True:
            with contextlib.suppress(aiomqtt.MqttError):
                async with aiomqtt.Client("127.0.0.1", self.port, identifier=f"failover-{self.name}",
                                          clean_session=False, keepalive=60) as client:  # fmt: skip
                    await client.subscribe(f"accelbridge/{NODE}/position", qos=1)
                    self.subscribed.set()
                    async for m in client.messages:
                        self.seqs.append(json.loads(bytes(m.payload))["seq"])  # type: ignore[arg-type]
            await asyncio.sleep(0.2)


def _brokers(tmp: pathlib.Path) -> list[PrivateBroker]:
    out = []
    for name in ("a", "b"):
        (tmp / name).mkdir()
        out.append(PrivateBroker(tmp / name, persistent=True))
    return out


async def _run_with_fault(tmp: pathlib.Path, fault: str) -> tuple[set[int], int, dict[str, Any]]:
    """The stream's seqs the subscribers got together, the last seq sent, the bridge's mqtt stats."""
    a, b = _brokers(tmp)
    a.start()
    b.start()
    subs = [Subscriber(a.port, "a"), Subscriber(b.port, "b")]
    tasks = [asyncio.create_task(s.run()) for s in subs]
    sim = Proc("sim", "--transport", "socketcand", "--port", str(free_port()), "--wait-client", "--node", str(NODE),
               "--realtime", "--duration", "60", "--scenario", "stop_and_go", stderr=tmp / "sim.err")  # fmt: skip
    metrics = free_port()
    bridge = None
    try:
        ready = sim.event("ready")
        for s in subs:
            await asyncio.wait_for(s.subscribed.wait(), 10)
        cfg = bridge_config(tmp / "bridge.toml", a.url, socketcand_source(ready["port"], ready["channel"]),
                            mqtt=f'urls = ["{a.url}", "{b.url}"]\nbuffer_size = 400\nkeepalive_s = 2\n'
                                 "state_interval_s = 1000.0\n",
                            tables="[pipeline]\nsmoothing = false\n", bridge=f"metrics_port = {metrics}\n")  # fmt: skip
        cfg.write_text(cfg.read_text().replace(f'url = "{a.url}"\n', "", 1))  # (urls instead)
        bridge = Proc("run", "--config", str(cfg), stderr=tmp / "bridge.err")
        await until(lambda: len(subs[0].seqs) > 300, 30, "streaming to the first broker")
        assert a.proc is not None
        if fault == "kill":
            a.proc.kill()
        elif fault == "stop":
            await asyncio.to_thread(a.stop)
        else:
            os.kill(a.proc.pid, signal.SIGSTOP)
        await until_metrics(metrics, lambda m: m["accelbridge_mqtt_failovers_total"] >= 1
                            and m["accelbridge_mqtt_connected"] == 1, 30, "failed over")  # fmt: skip
        await until(lambda: len(subs[1].seqs) > 50, 20, "streaming to the second broker")
        if fault == "sigstop":
            os.kill(a.proc.pid, signal.SIGCONT)  # what it held goes out to its subscriber now
        # the boards stop once the second broker has streamed (--duration is only an upper bound)
        done = await asyncio.to_thread(sim.finish)
        last = done["samples"][str(NODE)] - 1
        await until(lambda: last in subs[1].seqs, 20, "the last estimate delivered")
        assert bridge.stop(signal.SIGINT, 30) == 0  # one SIGINT (bridge/cli/signals.py never loses it)
        if fault == "sigstop":  # what the frozen broker took is on its way to its subscriber now
            text = (tmp / "bridge.err").read_text().strip().splitlines()[-1]
            mqtt = json.loads(text)["mqtt"]
            bound = mqtt["dropped"] + mqtt.get("unconfirmed_on_failover", 0)

            def missing() -> int:
                got = set(subs[0].seqs) | set(subs[1].seqs)
                return len(set(range(min(got), last + 1)) - got)

            with contextlib.suppress(TimeoutError):  # (the test's assertion says by how much if not)
                await until(lambda: missing() <= bound, 15, "the first broker's subscriber caught up")
    finally:
        if bridge is not None:
            bridge.stop()
        sim.stop()
        for t in tasks:
            t.cancel()
        if a.proc is not None and fault == "sigstop":
            os.kill(a.proc.pid, signal.SIGCONT)
        a.stop()
        b.stop()
    err = (tmp / "bridge.err").read_text()
    assert "Traceback" not in err, err[-3000:]
    stats: dict[str, Any] = json.loads(err.strip().splitlines()[-1])["mqtt"]
    return set(subs[0].seqs) | set(subs[1].seqs), last, stats


@pytest.mark.parametrize("fault", ["kill", "stop", "sigstop"])
async def test_a_failover_loses_at_most_what_the_bridge_counts(tmp_path: pathlib.Path, fault: str) -> None:
    """kill -9 and SIGSTOP: missing <= dropped + unconfirmed_on_failover (what was in flight is
    re-sent to the next broker, and may also have reached the first broker's subscriber);
    a graceful stop (SIGTERM: Mosquitto ends the sessions): missing == dropped."""
    got, last, stats = await _run_with_fault(tmp_path, fault)
    first = min(got)
    missing = len(set(range(first, last + 1)) - got)
    assert stats["failovers"] >= 1 and stats["connects"] >= 2, stats
    if fault == "stop":
        assert missing == stats["dropped"], (missing, stats)
    else:
        assert missing <= stats["dropped"] + stats.get("unconfirmed_on_failover", 0), (missing, stats)
    assert max(got) == last
