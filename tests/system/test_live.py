"""End to end across processes: simulator -> (socketcand TCP | UART pty | UART TCP) -> `accelbridge run`
-> a private Mosquitto -> a subscriber that checks the schema and the truth."""

from __future__ import annotations

import asyncio
import json
import pathlib
import signal
from typing import Any

import aiomqtt
import jsonschema
import numpy as np
import pytest

from tests.support import (
    REPO,
    Collector,
    PrivateBroker,
    Proc,
    bridge_config,
    free_port,
    read_truth,
    socketcand_source,
    uart_source,
)

SCHEMA = json.loads((REPO / "bridge" / "estimate.schema.json").read_text())
NODES = (3, 4)


def _config(tmp: pathlib.Path, broker: PrivateBroker, source: str, extra: str = "", bridge: str = "") -> pathlib.Path:
    return bridge_config(
        tmp / "bridge.toml", broker.url, source, mqtt="state_interval_s = 0.5\n" + extra, bridge=bridge
    )


async def _bridge_session(tmp: pathlib.Path, broker: PrivateBroker, sim_args: list[str], source_for: Any,
                          duration: float = 9.0, extra: str = "", during: Any = None,
                          before: Any = None, bridge_keys: str = "") -> tuple[Collector, dict, dict]:  # fmt: skip
    truth_path = tmp / "truth.csv"
    sim = Proc("sim", *sim_args, "--realtime", "--duration", str(duration), "--truth", str(truth_path),
               *[a for n in NODES for a in ("--node", str(n))], stderr=tmp / "sim.err")  # fmt: skip
    try:
        ready = sim.event("ready")
        cfg = _config(tmp, broker, source_for(ready), extra, bridge_keys)
        collector = Collector()
        subscribed = asyncio.Event()
        sub = asyncio.create_task(collector.run(broker.port, subscribed))
        await asyncio.wait_for(subscribed.wait(), 10)
        if before is not None:
            await before()
        bridge = Proc("run", "--config", str(cfg), stderr=tmp / "bridge.err")
        try:
            if during is not None:
                await during(collector, bridge)
            done = await asyncio.to_thread(sim.event, "done", duration + 30)
            await asyncio.sleep(1.0)
            code = bridge.stop(signal.SIGINT)
        finally:
            bridge.stop()
        await asyncio.sleep(0.5)
        sub.cancel()
        assert code == 0, (tmp / "bridge.err").read_text()[-2000:]
        err = (tmp / "bridge.err").read_text()
        assert "Traceback" not in err, err[-3000:]
        stats = json.loads(err.strip().splitlines()[-1])
        return collector, done, {"stats": stats, "truth": read_truth(truth_path), "log": err}
    finally:
        sim.stop()


def _check_tracking(collector: Collector, truth: dict, samples: dict | None) -> None:
    """Estimates track the truth. With `samples` (what the board sent, per node), all but the
    first 1.6 s arrive (calibration, the first STATUS); without (a pty, which drops what nobody
    reads before the bridge opens it, however long the bridge takes to start), every sample from
    the first estimate to the last one arrives and they span at least 2 s (a bridge that meets the
    board moving waits for its next rest to calibrate; its positions count from the first sample it met)."""
    est = collector.estimates()
    assert est, "no estimates arrived"
    for e in est[:: max(1, len(est) // 200)]:
        jsonschema.validate(e, SCHEMA)
    for node in NODES:
        mine = [e for e in est if e["node"] == node]
        if samples is not None:
            assert len(mine) >= samples[str(node)] - 160, (node, len(mine), samples)
        else:
            span = mine[-1]["seq"] - mine[0]["seq"] + 1  # (no wrap: 16 s at 100 Hz)
            assert len(mine) == span and span >= 200, (node, len(mine), span)
        # the origin is where the bridge met the node (0 from a start at rest): its first sample, the
        # first smoothed estimate's when the filter ran over the samples its calibration held
        met = min(e["seq"] for e in collector.estimates("smoothed") + mine if e["node"] == node)
        origin = np.asarray(truth[node, met])
        errors = [np.linalg.norm(np.subtract(e["position"], truth[node, e["seq"]] - origin)) for e in mine]
        rms = float(np.sqrt(np.mean(np.square(errors))))
        assert rms < 0.25, (node, rms)
        travelled = max(np.linalg.norm(truth[node, e["seq"]] - origin) for e in mine)
        assert travelled > 0.3  # the scenario moved: tracking it is not trivially zero
        seqs = [e["seq"] for e in mine]
        assert seqs == sorted(seqs)


def _check_states(collector: Collector) -> None:
    states = collector.topic("accelbridge/bridge/state")
    assert states[0] == b"online" and states[-1] == b"offline"
    for node in NODES:
        node_states = [json.loads(p) for p in collector.topic(f"accelbridge/{node}/state")]
        running = [s for s in node_states if s["state"] == "running"]
        assert running and running[-1]["calibration"]["at_rest"] is True
        assert node_states[-1]["online"] is False  # the final state on a clean shutdown


@pytest.mark.parametrize("event_loop", ["asyncio", "uvloop"], ids=["loop-reader", "loop-reader-on-uvloop"])
async def test_bridge_over_socketcand(tmp_path: pathlib.Path, broker: PrivateBroker, event_loop: str) -> None:
    """The socketcand source's default reader (on the event loop), on asyncio's loop and on
    uvloop's (whose transports are its own). The other reader, python-can's Notifier, hands the
    same items to the same queue: tests/bridge/sources/test_sources.py runs every source test over
    both readers, so it is not run end to end here a second time."""
    port = free_port()
    source = lambda ready: socketcand_source(ready["port"], ready["channel"])  # noqa: E731
    collector, done, info = await _bridge_session(
        tmp_path, broker, ["--transport", "socketcand", "--port", str(port), "--wait-client"], source,
        bridge_keys=f'event_loop = "{event_loop}"\n',
    )  # fmt: skip
    assert f"event loop: {event_loop}" in info["log"]
    assert "read on the event loop" in info["log"]
    _check_tracking(collector, info["truth"], done["samples"])
    _check_states(collector)
    assert info["stats"]["errors"] == {}
    assert info["stats"]["mqtt"]["dropped"] == 0
    mqtt = info["stats"]["mqtt"]
    # where the latency goes is reported (its size is make bench's business, not a test's) ...
    assert mqtt["sample_to_queue_ms"]["p50"] <= mqtt["sample_to_queue_ms"]["p99"]
    assert mqtt["queue_to_ack_ms"]["p50"] <= mqtt["queue_to_ack_ms"]["p99"]
    # ... and what the design guarantees holds: with nothing dropped, every message queued reached
    # the broker and the subscriber (every estimate, filtered and smoothed, and each bridge/stats)
    queued = [p for t, p, retained in collector.messages if not retained and not t.endswith("/state")]
    assert mqtt["published"] == len(queued), (mqtt["published"], len(queued))


async def test_bridge_over_uart_pty(tmp_path: pathlib.Path, broker: PrivateBroker) -> None:
    source = lambda ready: uart_source(ready["device"])  # noqa: E731
    # 16 s, not 9: a bridge that starts late meets the board moving and calibrates at its next
    # rest; the scenario must still move after that for the tracking check to mean something
    collector, _, info = await _bridge_session(tmp_path, broker, ["--transport", "uart-pty"], source, duration=16.0)
    # the pty drops what nobody reads before the bridge opens it: what arrives must be whole
    _check_tracking(collector, info["truth"], None)
    _check_states(collector)


async def test_bridge_over_uart_tcp_with_commands(tmp_path: pathlib.Path, broker: PrivateBroker) -> None:
    """Commands reach the board: set_period changes the STATUS the board sends; bad ones never leave."""
    source = lambda ready: uart_source(ready["url"])  # noqa: E731
    extra = '[commands]\nenabled = true\nallow = ["set_period", "stop", "start", "request_status"]\nrate_per_s = 50.0\n'

    async def during(collector: Collector, bridge: Proc) -> None:
        async with aiomqtt.Client("127.0.0.1", broker.port) as client:
            for _ in range(100):  # until node 3 runs
                if any(json.loads(p)["state"] == "running" for p in collector.topic("accelbridge/3/state")):
                    break
                await asyncio.sleep(0.1)
            await client.publish("accelbridge/3/cmd/set_period", b"abc", qos=1)  # malformed
            await client.publish("accelbridge/3/cmd/set_period", b"0", qos=1)  # out of range
            await client.publish("accelbridge/3/cmd/calibrate", b"", qos=1)  # not allowed
            await client.publish("accelbridge/3/cmd/set_period", b"20000", qos=1)
            for _ in range(50):
                if any(json.loads(p).get("period_us") == 20000 for p in collector.topic("accelbridge/3/state")):
                    return
                await asyncio.sleep(0.1)

    async def before() -> None:  # a stale retained command waits on the broker when the bridge subscribes
        async with aiomqtt.Client("127.0.0.1", broker.port) as client:
            await client.publish("accelbridge/3/cmd/stop", b" ", qos=1, retain=True)  # (empty would delete)

    collector, done, info = await _bridge_session(
        tmp_path,
        broker,
        ["--transport", "uart-tcp", "--wait-client"],
        source,
        extra=extra,
        during=during,
        before=before,
    )
    states3 = [json.loads(p) for p in collector.topic("accelbridge/3/state")]
    assert any(s.get("period_us") == 20000 for s in states3), "set_period did not reach the board"
    assert all(json.loads(p).get("period_us") == 10000 for p in collector.topic("accelbridge/4/state")
               if "period_us" in json.loads(p))  # fmt: skip
    service = info["stats"]["service"]
    assert service["commands_sent"] == 1
    assert service["commands_refused_bad_payload"] == 1
    assert service["commands_refused_bad_argument"] == 1
    assert service["commands_refused_not_allowed"] == 1
    assert service["commands_refused_retained"] == 1
    assert done["commands"] >= 1
    # node 3 kept streaming (the retained stops were ignored) at the new period
    later = [e for e in collector.estimates() if e["node"] == 3]
    gaps = np.diff([e["t"] for e in later[-50:]])
    assert np.allclose(gaps, 0.02, rtol=1e-3)  # at the board's period as fitted to its arrivals (sample_clock.py)


async def test_last_will_when_the_bridge_dies(tmp_path: pathlib.Path, broker: PrivateBroker) -> None:
    cfg = _config(tmp_path, broker, uart_source("socket://127.0.0.1:9"), "keepalive_s = 1\n")
    bridge = Proc("run", "--config", str(cfg), stderr=tmp_path / "bridge.err")
    try:
        async with aiomqtt.Client("127.0.0.1", broker.port) as client:
            await client.subscribe("accelbridge/bridge/state", qos=1)
            seen = []
            async with asyncio.timeout(30):
                async for m in client.messages:
                    seen.append(bytes(m.payload))  # type: ignore[arg-type]
                    if seen[-1] == b"online":
                        bridge.proc.send_signal(signal.SIGKILL)
                    if seen[-1] == b"offline":
                        break
        assert seen[-2:] == [b"online", b"offline"]
    finally:
        bridge.stop()
