"""Live behaviour no other system test reaches: fixes and host commands over MQTT, a
mode change mid-stream, POSITION mode end to end, the /smoothed topic, a protocol version the
bridge does not speak. Real simulator processes, a private Mosquitto, a real subscriber."""

from __future__ import annotations

import asyncio
import contextlib
import json
import pathlib
import signal
from collections.abc import Awaitable, Callable
from typing import Any

import aiomqtt
import jsonschema
import numpy as np

from bridge.pipeline.node import FIX_REANCHOR_AFTER
from protocol import Mode, RawSample, Status, StatusFlag, encode_uart
from protocol.messages import PROTOCOL_VERSION
from tests.support import (
    REPO,
    Collector,
    PrivateBroker,
    Proc,
    bridge_config,
    clean_exit,
    read_truth,
    stream_server,
    uart_source,
    until,
)

SCHEMA = json.loads((REPO / "bridge" / "estimate.schema.json").read_text())
NODE = 5
COMMANDS = '[commands]\nenabled = true\nfixes = true\nallow = ["recalibrate", "set_mode"]\nrate_per_s = 50.0\n'

During = Callable[[Collector, aiomqtt.Client], Awaitable[None]]


class Session:
    def __init__(self, collector: Collector, done: dict, stats: dict, truth: dict, err: str) -> None:
        self.collector, self.done, self.stats, self.truth, self.err = collector, done, stats, truth, err

    def states(self) -> list[dict[str, Any]]:
        return [json.loads(p) for p in self.collector.topic(f"accelbridge/{NODE}/state")]

    def estimates(self, leaf: str = "position") -> list[dict[str, Any]]:
        return [e for e in self.collector.estimates(leaf) if e["node"] == NODE]


async def _session(tmp: pathlib.Path, broker: PrivateBroker, *sim_args: str, duration: float = 8.0,
                   tables: str = "", during: During | None = None,
                   before: Callable[[aiomqtt.Client], Awaitable[None]] | None = None) -> Session:  # fmt: skip
    """One simulated board over UART TCP, the bridge, a subscriber to everything; `during` runs
    with an MQTT client of its own while the board streams."""
    truth_path = tmp / "truth.csv"
    sim = Proc("sim", "--transport", "uart-tcp", "--wait-client", "--node", str(NODE), "--realtime",
               "--duration", str(duration), "--truth", str(truth_path), *sim_args, stderr=tmp / "sim.err")  # fmt: skip
    try:
        ready = sim.event("ready")
        cfg = bridge_config(tmp / "bridge.toml", broker.url, uart_source(ready["url"]),
                            mqtt="state_interval_s = 1000.0\n", tables=tables)  # fmt: skip
        collector, subscribed = Collector(), asyncio.Event()
        sub = asyncio.create_task(collector.run(broker.port, subscribed))
        await asyncio.wait_for(subscribed.wait(), 10)
        if before is not None:
            async with aiomqtt.Client("127.0.0.1", broker.port) as client:
                await before(client)
        bridge = Proc("run", "--config", str(cfg), stderr=tmp / "bridge.err")
        try:
            if during is not None:
                async with aiomqtt.Client("127.0.0.1", broker.port) as client:
                    await during(collector, client)
            done = await asyncio.to_thread(sim.event, "done", duration + 30)
            # SIGINT only once the bridge has closed the link the board dropped and is retrying: a
            # SIGINT that meets the close is swallowed (asyncio.wait_for in sources.py, Python
            # 3.11) and the bridge never exits; not this test's subject
            log = tmp / "bridge.err"
            await until(lambda: log.read_text().count("source uart0:") >= 3, 10, "the bridge retrying the link")
            code = bridge.stop(signal.SIGINT)
        finally:
            bridge.stop()
        await until(lambda: collector.topic("accelbridge/bridge/state")[-1:] == [b"offline"], 10, "offline")
        await _cancel(sub)
    finally:
        sim.stop()
    err = (tmp / "bridge.err").read_text()
    assert code == 0 and "Traceback" not in err, err[-3000:]
    return Session(collector, done, json.loads(err.strip().splitlines()[-1]), read_truth(truth_path), err)


async def _cancel(task: asyncio.Task[None]) -> None:
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await task


async def _running(collector: Collector) -> None:
    def running() -> bool:
        return any(json.loads(p)["state"] == "running" for p in collector.topic(f"accelbridge/{NODE}/state"))

    await until(running, 20, f"node {NODE} running")


def _rms(estimates: list[dict], truth: dict) -> tuple[float, float]:
    """RMS position error (m) and the zero estimator's on the same samples."""
    err = [np.linalg.norm(np.subtract(e["position"], truth[e["node"], e["seq"]])) for e in estimates]
    zero = [np.linalg.norm(truth[e["node"], e["seq"]]) for e in estimates]
    return float(np.sqrt(np.mean(np.square(err)))), float(np.sqrt(np.mean(np.square(zero))))


async def test_fix_over_mqtt_moves_the_estimate_and_bad_ones_are_refused(tmp_path: pathlib.Path,
                                                                        broker: PrivateBroker) -> None:  # fmt: skip
    fix = [0.5, -0.2, 0.1]  # the board sits still at the origin; an external system says it is here

    async def during(collector: Collector, client: aiomqtt.Client) -> None:
        await _running(collector)
        n = len(collector.estimates())  # past the first rest window (a fix inside it: pipeline/test_behaviour.py)
        await until(lambda: len(collector.estimates()) > n + 150, 10, "1.5 s of estimates")
        topic = f"accelbridge/{NODE}/fix"
        await client.publish(topic, b"[1, 2, 3]", qos=1)  # not the fix object
        await client.publish(topic, b'{"position": [1, 2], "sd": 0.01}', qos=1)  # two coordinates
        await client.publish("accelbridge/99/fix", b'{"position": [1, 2, 3], "sd": 0.01}', qos=1)  # no such node

        # 10 um: far surer than the filter (its own sd at rest is ~0.5 mm), and 0.55 m from where it
        # knows it is: the innovation gate refuses it until such fixes have agreed for
        # FIX_REANCHOR_S of the board's time; then they re-anchor it. One every 0.2 s until then.
        def at_fix() -> bool:
            return any(np.allclose(e["position"], fix, atol=0.01) for e in collector.estimates() if e["node"] == NODE)

        async with asyncio.timeout(30):
            while not at_fix():
                await client.publish(topic, json.dumps({"position": fix, "sd": 1e-5}).encode(), qos=1)
                await asyncio.sleep(0.2)  # the sender's pace, not a bound: the loop waits on the estimate

    async def before(client: aiomqtt.Client) -> None:  # a stale fix waits on the broker for the bridge
        await client.publish(f"accelbridge/{NODE}/fix", b'{"position": [1, 2, 3], "sd": 0.01}', qos=1, retain=True)

    s = await _session(tmp_path, broker, "--scenario", "still", tables=COMMANDS, during=during, before=before)
    service = s.stats["service"]
    assert service["fixes_applied"] >= 1 and service["fixes_refused_innovation"] >= FIX_REANCHOR_AFTER - 1
    assert s.states()[-1]["counters"]["fixes_reanchored"] == 1
    assert service["fixes_refused_retained"] == 1
    assert service["fixes_refused_bad_payload"] == 1 and service["fixes_refused_bad_value"] == 1
    assert service["fixes_refused_unknown_node"] == 1
    assert s.states()[-1]["counters"]["fixes"] == 1
    at = next(i for i, e in enumerate(s.estimates()) if np.allclose(e["position"], fix, atol=0.01))
    later = s.estimates()[at:]
    assert len(later) > 100  # and the board at rest stays where the fix put it
    assert all(np.allclose(e["position"], fix, atol=0.01) for e in later), later[-1]["position"]


async def test_absurd_fix_is_refused(tmp_path: pathlib.Path, broker: PrivateBroker) -> None:
    async def during(collector: Collector, client: aiomqtt.Client) -> None:
        await _running(collector)
        n = len(collector.estimates())
        await until(lambda: len(collector.estimates()) > n + 150, 10, "1.5 s of estimates")
        await client.publish(f"accelbridge/{NODE}/fix", b'{"position": [1e6, 0, 0], "sd": 0.001}', qos=1)
        n = len(collector.estimates())
        await until(lambda: len(collector.estimates()) > n + 100, 10, "estimates after the fix")

    s = await _session(tmp_path, broker, "--scenario", "still", tables=COMMANDS, during=during)
    # 1000 km from a board that sits still at the origin, with a millimetre's confidence
    assert s.stats["service"].get("fixes_applied", 0) == 0
    assert sum(v for k, v in s.stats["service"].items() if k.startswith("fixes_refused")) == 1
    assert max(np.linalg.norm(e["position"]) for e in s.estimates()) < 0.05


async def test_recalibrate_command_reruns_the_rest_calibration(tmp_path: pathlib.Path, broker: PrivateBroker) -> None:
    async def during(collector: Collector, client: aiomqtt.Client) -> None:
        await _running(collector)
        await client.publish(f"accelbridge/{NODE}/cmd/recalibrate", b"0", qos=1)  # never empty (README, Commands)

        def calibrated_twice() -> bool:
            return any(json.loads(p)["counters"]["calibrations"] == 2 and json.loads(p)["state"] == "running"
                       for p in collector.topic(f"accelbridge/{NODE}/state"))  # fmt: skip

        await until(calibrated_twice, 15, "a second calibration")

    s = await _session(tmp_path, broker, "--scenario", "still", tables=COMMANDS, during=during)
    assert s.stats["service"]["commands_host"] == 1 and s.stats["service"].get("commands_sent", 0) == 0
    states = [x["state"] for x in s.states()]
    first = states.index("running")
    assert "calibrating" in states[first:]  # it went back to calibrating, then ran again
    assert s.states()[-1]["counters"]["calibrations"] == 2
    assert s.done["commands"] == 0  # a host command: nothing reached the board
    seqs = [e["seq"] for e in s.estimates()]
    missing = set(range(seqs[0], seqs[-1] + 1)) - set(seqs)
    assert 50 <= len(missing) <= 150  # about 1 s (100 samples) of calibration again, no estimates meanwhile


async def test_set_mode_mid_stream_goes_on_in_the_new_mode(tmp_path: pathlib.Path, broker: PrivateBroker) -> None:
    async def during(collector: Collector, client: aiomqtt.Client) -> None:
        await _running(collector)
        await client.publish(f"accelbridge/{NODE}/cmd/set_mode", b"position", qos=1)
        await until(lambda: any(json.loads(p).get("mode") == "position"
                                for p in collector.topic(f"accelbridge/{NODE}/state")), 10, "position mode")  # fmt: skip

    s = await _session(tmp_path, broker, "--scenario", "stop_and_go", "--profile", "ideal", duration=10.0,
                       tables=COMMANDS, during=during)  # fmt: skip
    assert s.done["commands"] == 1 and s.stats["service"]["commands_sent"] == 1
    final = s.states()[-1]
    assert final["mode"] == "position" and final["counters"]["restarts"] == 1
    switch = next(i for i, x in enumerate(s.states()) if x.get("mode") == "position")
    assert any(x["state"] == "running" for x in s.states()[switch:])
    last = s.estimates()[-1]
    assert last["seq"] >= sum(s.done["samples"].values()) - 5  # estimates to the end of the run


async def test_position_mode_end_to_end(tmp_path: pathlib.Path, broker: PrivateBroker) -> None:
    s = await _session(tmp_path, broker, "--mode", "position", "--profile", "ideal", "--scenario", "stop_and_go",
                       duration=10.0)  # fmt: skip
    est = s.estimates()
    for e in est[:: max(1, len(est) // 100)]:
        jsonschema.validate(e, SCHEMA)
    assert s.states()[-1]["mode"] == "position"
    assert len(est) >= s.done["samples"][str(NODE)] - 10  # no calibration in position mode: every sample
    rms, zero = _rms(est, s.truth)
    # measured 0.10 m live (10 s stop_and_go, ideal sensor); the zero estimator scores 0.55 m on it
    assert rms < 0.2 and rms < zero / 2, (rms, zero)
    assert s.stats["errors"] == {} and s.stats["mqtt"]["dropped"] == 0


async def test_smoothed_topic_is_published_and_beats_the_filter(tmp_path: pathlib.Path, broker: PrivateBroker) -> None:
    s = await _session(tmp_path, broker, "--scenario", "stop_and_go", "--profile", "noise-only", duration=12.0)
    smoothed = s.estimates("smoothed")
    assert len(smoothed) > 300 and all(e["kind"] == "smoothed" for e in smoothed)
    for e in smoothed[:: max(1, len(smoothed) // 100)]:
        jsonschema.validate(e, SCHEMA)
    filtered = {e["seq"]: e for e in s.estimates()}
    # one smoothed per filtered sample of a segment, and the start-up calibration's samples (the filter
    # ran over them once calibrated: their filtered estimates were late, not published)
    assert all(e["seq"] < min(filtered) for e in smoothed if e["seq"] not in filtered)
    smoothed = [e for e in smoothed if e["seq"] in filtered]
    rms_s, zero = _rms(smoothed, s.truth)
    rms_f, _ = _rms([filtered[e["seq"]] for e in smoothed], s.truth)
    assert rms_s < rms_f < zero / 5, (rms_s, rms_f, zero)


async def test_unsupported_protocol_version_publishes_no_estimate(tmp_path: pathlib.Path,
                                                                 broker: PrivateBroker) -> None:  # fmt: skip
    """The test is the device: a board speaking a newer protocol, over a `socket://` UART."""
    flags = StatusFlag.CALIBRATED | StatusFlag.STREAMING | StatusFlag.BOOTED
    stream = [encode_uart(Status(NODE, PROTOCOL_VERSION + 1, Mode.RAW, 8, flags, 10000))]
    stream += [encode_uart(RawSample(NODE, s, 8 * 512, 8 * 512, 8 * 717)) for s in range(300)]

    server = await stream_server(stream)
    port = server.sockets[0].getsockname()[1]
    cfg = bridge_config(tmp_path / "bridge.toml", broker.url, uart_source(f"socket://127.0.0.1:{port}"))
    collector, subscribed = Collector(), asyncio.Event()
    sub = asyncio.create_task(collector.run(broker.port, subscribed))
    await asyncio.wait_for(subscribed.wait(), 10)
    bridge = Proc("run", "--config", str(cfg), "--duration", "4", stderr=tmp_path / "bridge.err")
    try:
        code = await asyncio.to_thread(bridge.wait, 30)
    finally:
        bridge.stop()
        server.close()
    await until(lambda: collector.topic("accelbridge/bridge/state")[-1:] == [b"offline"], 10, "offline")
    await _cancel(sub)
    clean_exit(code, tmp_path / "bridge.err")
    states = [json.loads(p) for p in collector.topic(f"accelbridge/{NODE}/state")]
    assert any(x["state"] == "unsupported" for x in states) and states[-1]["version"] == PROTOCOL_VERSION + 1
    assert states[-1]["counters"]["unsupported"] == 300 and states[-1]["counters"]["samples"] == 0
    assert collector.estimates() == [] and collector.estimates("smoothed") == []
