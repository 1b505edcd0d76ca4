"""Faults injected into a running bridge: broker outage, links that drop, corrupt streams.

Each test bounds its time, runs on loopback only, and checks what was delivered against what
the bridge reports: nothing may go missing that a counter does not account for."""

from __future__ import annotations

import asyncio
import json
import pathlib
import signal
import socket
import time

import aiomqtt
import pytest

from protocol import Mode, RawSample, Status, StatusFlag, encode_uart
from tests.support import (
    PrivateBroker,
    Proc,
    bridge_config,
    clean_exit,
    cli,
    free_port,
    socketcand_source,
    stream_server,
    uart_source,
    until,
    until_metrics,
)


class PersistentSubscriber:
    """QoS 1 with a persistent session: survives the broker restart and gets what was queued."""

    def __init__(self, port: int, topic: str) -> None:
        self.port, self.topic = port, topic
        self.messages: list[tuple[str, bytes]] = []
        self.connects = 0
        self.subscribed = asyncio.Event()

    async def run(self) -> None:
        while True:
            try:
                async with aiomqtt.Client("127.0.0.1", self.port, identifier="fault-test-sub",
                                          clean_session=False) as client:  # fmt: skip
                    self.connects += 1
                    await client.subscribe(self.topic, qos=1)
                    self.subscribed.set()
                    async for m in client.messages:
                        self.messages.append((m.topic.value, bytes(m.payload)))  # type: ignore[arg-type]
            except aiomqtt.MqttError:
                await asyncio.sleep(0.1)

    def seqs(self, leaf: str) -> list[int]:
        return [json.loads(p)["seq"] for t, p in self.messages if t.endswith(leaf)]


def _cfg(tmp: pathlib.Path, broker_port: int, sources: str, extra: str = "", buffer_size: int = 400,
         bridge: str = "", pipeline: str = "") -> pathlib.Path:  # fmt: skip
    return bridge_config(tmp / "bridge.toml", f"mqtt://127.0.0.1:{broker_port}", sources,
                         mqtt=f"buffer_size = {buffer_size}\nstate_interval_s = 1000.0\n{extra}",
                         tables=f"[pipeline]\nsmoothing = false\n{pipeline}", bridge=bridge)  # fmt: skip


@pytest.mark.slow
async def test_broker_outage_loses_exactly_what_it_reports(tmp_path: pathlib.Path) -> None:
    broker = PrivateBroker(tmp_path, persistent=True)
    broker.start()
    sim_port = free_port()
    sim = Proc("sim", "--transport", "socketcand", "--port", str(sim_port), "--wait-client", "--node", "7",
               "--realtime", "--duration", "60", "--scenario", "stop_and_go", stderr=tmp_path / "sim.err")  # fmt: skip
    sub = PersistentSubscriber(broker.port, "accelbridge/#")
    sub_task = asyncio.create_task(sub.run())
    metrics_port = free_port()
    bridge = None
    try:
        ready = sim.event("ready")
        await asyncio.wait_for(sub.subscribed.wait(), 10)
        cfg = _cfg(tmp_path, broker.port, socketcand_source(ready["port"], ready["channel"]),
                   bridge=f"metrics_port = {metrics_port}\n")  # fmt: skip
        bridge = Proc("run", "--config", str(cfg), stderr=tmp_path / "bridge.err")
        await until(lambda: len(sub.seqs("/position")) > 300, 30, "streaming before the outage")
        before = len(sub.seqs("/position"))
        await asyncio.to_thread(broker.stop)
        # the outage lasts until the 400-estimate buffer has overflowed (4 s at 100 Hz), however long
        # this machine takes to get there
        await until_metrics(metrics_port, lambda m: m["accelbridge_mqtt_dropped_total"] > 0, 30, "an overflow")
        await asyncio.to_thread(broker.start)
        await until_metrics(metrics_port, lambda m: m["accelbridge_mqtt_connected"] == 1
                            and m["accelbridge_mqtt_queue_depth"] == 0, 30, "the buffer flushed")  # fmt: skip
        # the boards go on after the reconnect (a second of live estimates), then stop (the run's
        # --duration is only an upper bound: the test ends them once this has happened)
        flushed = max(sub.seqs("/position"))
        await until(lambda: max(sub.seqs("/position")) > flushed + 100, 30, "streaming after the reconnect")
        done = await asyncio.to_thread(sim.finish)
        await until_metrics(metrics_port, lambda m: m["accelbridge_mqtt_connected"] == 1
                            and m["accelbridge_mqtt_queue_depth"] == 0, 30, "the buffer flushed")  # fmt: skip
        assert bridge.stop(signal.SIGINT) == 0
        last = done["samples"]["7"] - 1
        await until(lambda: last in sub.seqs("/position"), 10, "the last estimate delivered")
    finally:
        if bridge is not None:
            bridge.stop()
        sim.stop()
        sub_task.cancel()
        broker.stop()
    err = (tmp_path / "bridge.err").read_text()
    assert "Traceback" not in err
    stats = json.loads(err.strip().splitlines()[-1])
    seqs = sub.seqs("/position")
    unique = set(seqs)
    expected = set(range(min(unique), max(unique) + 1))
    lost = len(expected - unique)
    dropped = stats["mqtt"]["dropped"]
    assert dropped > 0  # (waited for above)
    assert lost == dropped, (lost, dropped)
    assert stats["mqtt"]["connects"] >= 2  # reconnected by itself
    states = [p for t, p in sub.messages if t == "accelbridge/bridge/state"]
    assert states.count(b"online") >= 2  # online again after the reconnect
    assert max(unique) == last > max(seqs[:before])  # it went on streaming to the end of the run


def _frame(msg: object) -> bytes:
    return encode_uart(msg)  # type: ignore[arg-type]


async def test_corrupt_uart_stream_is_counted_and_resynced(tmp_path: pathlib.Path, broker: PrivateBroker) -> None:
    """The test is the device: a TCP server sending crafted UART bytes to a `socket://` source."""
    period = 10000
    status = Status(11, 1, Mode.RAW, 8, StatusFlag.CALIBRATED | StatusFlag.STREAMING | StatusFlag.BOOTED, period)
    rest = (8 * 512, 8 * 512, 8 * 717)

    def raw(seq: int) -> bytes:
        return _frame(RawSample(11, seq & 0xFFFF, *rest))

    def flipped(seq: int, byte: int) -> bytes:
        frame = bytearray(raw(seq))
        frame[byte] ^= 0x10
        return bytes(frame)

    # Each fault injected a known number of times, each count distinct, so that no counter can
    # stand in for another (what each one costs is worked out beside it).
    stream = [_frame(status)] + [raw(s) for s in range(200)]  # 1 s calibration, then running
    stream.append(bytes(range(1, 256)) * 2 + b"\x00")  # 510 bytes of garbage: overlong, once
    stream.append(flipped(200, 3))  # a bit flip in the body: crc 1; seq 200 missing (gap 1, missing 1)
    stream += [raw(201)] * 3  # duplicates 2
    stream += [raw(204), raw(203), raw(202)]  # gap 2 (missing 2), then both arrive late: late 2
    stream += [raw(s) for s in range(205, 300)]
    stream += [raw(300)[:5] + raw(301)]  # truncated: glued to the next frame, crc 2
    stream += [flipped(302, 0), raw(303)]  # a flip in the COBS code byte: cobs 1;
    # 300-302 missing: gap 3 (missing 6)
    stream += [raw(s) for s in range(304, 400)] + [raw(s) for s in range(410, 450)]  # gap 4 (missing 16)
    stream += [_frame(RawSample(11, 450, 8 * 1023 + 1, 0, 0))]  # a sum no 8 conversions give: bad_value 1,
    # and its seq is missing when 451 comes: gap 5 (missing 17)
    stream += [raw(s) for s in range(451, 470)]
    reboot = Status(11, 1, Mode.RAW, 8, StatusFlag.CALIBRATED | StatusFlag.STREAMING | StatusFlag.BOOTED, period)
    stream += [_frame(reboot)] + [raw(s) for s in range(0, 250)]  # reboot 1: seq from 0, a new calibration

    server = await stream_server(stream)
    port = server.sockets[0].getsockname()[1]
    cfg = _cfg(tmp_path, broker.port, uart_source(f"socket://127.0.0.1:{port}"))
    bridge = Proc("run", "--config", str(cfg), "--duration", "6", stderr=tmp_path / "bridge.err")
    try:
        code = await asyncio.to_thread(bridge.wait, 30)
    finally:
        bridge.stop()
        server.close()
    stats = clean_exit(code, tmp_path / "bridge.err")
    async with aiomqtt.Client("127.0.0.1", broker.port) as client:  # the retained state left at exit
        await client.subscribe("accelbridge/11/state", qos=1)
        async with asyncio.timeout(10):
            final = json.loads(bytes((await anext(aiter(client.messages))).payload))  # type: ignore[arg-type]
    assert final["online"] is False  # (the one published on the way out: final counters)
    assert stats["errors"] == {"overlong": 1, "crc": 2, "cobs": 1}, stats["errors"]
    frames = stats["frames"]
    assert frames == {"Status": 2, "RawSample": 200 + 3 + 3 + 95 + 1 + 96 + 40 + 1 + 19 + 250}, frames
    counters = final["counters"]
    injected = {"gaps": 5, "missing": 17, "duplicates": 2, "late": 2, "bad_value": 1, "reboots": 1}
    assert {k: counters[k] for k in injected} == injected, counters
    assert counters["samples"] == frames["RawSample"] - 2 - 2 - 1  # all but the duplicates, late and bad
    assert counters["restarts"] == counters["diverged"] == counters["no_status"] == 0
    node = json.loads((tmp_path / "state" / "node-11.rest.json").read_text())
    assert node["at_rest"] is True
    # the node ended running; the stats at exit say what its final state topic says (offline)
    node_stats = stats["nodes"]["11"]
    assert node_stats == {"online": False, "state": final["state"], "pipeline_state": "running"}, node_stats
    assert final["state"] == "offline"


@pytest.mark.parametrize("transport", ["uart-tcp", "socketcand", "uart-pty"])
async def test_sources_fail_and_come_back(tmp_path: pathlib.Path, broker: PrivateBroker, transport: str) -> None:
    """A dead CAN source never stalls a live one; a link that goes away and comes back is
    reopened: a server on the same port (socketcand: python-can's client does not see the TCP
    close, the silence watchdog does), or a UART pty unplugged and plugged again (a new pty behind
    the same device link, as udev gives a USB adapter); the node's reboot re-initialises it."""
    dead = free_port()  # nothing listens here
    live_port = free_port()
    if transport == "uart-pty":
        sim_args = ["sim", "--transport", transport, "--node", "12", "--realtime"]
    else:
        sim_args = ["sim", "--transport", transport, "--port", str(live_port), "--node", "12", "--realtime",
                    "--wait-client"]  # fmt: skip
    link = tmp_path / "ttyACM-accel"

    def plug(ready: dict) -> None:
        if transport == "uart-pty":
            tmp_link = tmp_path / "link.tmp"
            tmp_link.unlink(missing_ok=True)
            tmp_link.symlink_to(ready["device"])
            tmp_link.replace(link)

    # each run of the boards lasts until the bridge has read a second of it (--duration is only an
    # upper bound), however long this machine takes to start the bridge or reopen the link
    sim = Proc(*sim_args, "--duration", "60", stderr=tmp_path / "sim1.err")
    sim2: Proc | None = None
    plug(sim.event("ready"))
    live = {"uart-tcp": uart_source(f"socket://127.0.0.1:{live_port}", "live"),
            "uart-pty": uart_source(str(link), "live"),
            "socketcand": socketcand_source(live_port, name="live")}[transport]  # fmt: skip
    metrics_port = free_port()
    cfg = _cfg(tmp_path, broker.port, socketcand_source(dead, name="dead") + live,
               bridge=f"metrics_port = {metrics_port}\n")  # fmt: skip
    bridge = Proc("run", "--config", str(cfg), stderr=tmp_path / "bridge.err")
    connected = 'accelbridge_source_connected{source="live"}'
    frames = 'accelbridge_frames_total{node="12",type="RawSample"}'
    try:
        await until_metrics(metrics_port, lambda m: m.get(connected) == 1.0 and m.get(frames, 0) >= 100, 30,
                            "the first run read")  # fmt: skip
        done1 = await asyncio.to_thread(sim.finish)
        sim.stop()
        await until_metrics(metrics_port, lambda m: m.get(connected) == 0.0, 15, "the bridge saw the link go")
        sim2 = Proc(*sim_args, "--duration", "60", "--seed", "1", stderr=tmp_path / "sim2.err")
        plug(sim2.event("ready"))
        await until_metrics(metrics_port, lambda m: m.get(connected) == 1.0, 15, "the link reopened")
        await until_metrics(metrics_port, lambda m: m.get(frames, 0) >= done1["samples"]["12"] + 100, 30,
                            "the second run read")  # fmt: skip
        await asyncio.to_thread(sim2.finish)
        sim2.stop()
        assert await asyncio.to_thread(bridge.stop, signal.SIGINT, 30) == 0  # a clean exit, the dead source retrying
    finally:
        bridge.stop()
        sim.stop()
        if sim2 is not None:
            sim2.stop()
    err = (tmp_path / "bridge.err").read_text()
    assert "Traceback" not in err
    stats = json.loads(err.strip().splitlines()[-1])
    live = stats["sources"]["live"]
    assert live["connects"] >= 2 and live["failures"] >= 1
    assert stats["sources"]["dead"].get("connects", 0) == 0 and stats["sources"]["dead"]["failures"] >= 1
    assert stats["frames"]["RawSample"] > done1["samples"]["12"]  # more than the first run made: both went through
    assert "source live" in err and "source dead" in err  # one line per state change


async def test_overload_keeps_queues_bounded(tmp_path: pathlib.Path, broker: PrivateBroker) -> None:
    """More estimates than the broker link may take: the outage buffer stays at its size, drops
    the oldest and counts them; whatever this machine's speed, published + dropped + still
    buffered is every estimate made (the latency this costs is measured by `make bench`)."""
    port = free_port()
    nodes = [str(n) for n in range(41, 57)]
    log = tmp_path / "sixteen.log"  # 16 boards simulated beforehand (live, the simulator would lag), played
    # at rest throughout, calibrated over 0.2 s: each node's start-up calibration completes on the
    # first 200 samples it gets, whichever of them a slow machine's input buffer dropped (a moving
    # board's would be refused; 16 x 1000 samples did not get through in 12 s on a loaded machine)
    made = cli("sim", "--transport", "file", "--out", str(log), "--period-us", "1000", "--duration", "6",
               "--scenario", "still", *[a for n in nodes for a in ("--node", n)], timeout=300)  # fmt: skip
    assert made.returncode == 0, made.stderr
    sim = Proc("sim", "--play", str(log), "--transport", "socketcand", "--port", str(port), "--wait-client",
               "--realtime", stderr=tmp_path / "sim.err")  # fmt: skip
    ready = sim.event("ready", 120)  # (it reads the whole log first: 30 s was not enough under load)
    cfg = _cfg(
        tmp_path,
        broker.port,
        socketcand_source(ready["port"], ready["channel"]),
        extra="publish_rate_hz = 10000.0\nqos = 2\n",
        buffer_size=300,
        pipeline=f"calibration_s = {CALIBRATION / 1000}\n",
    )
    received: list[tuple[int, int]] = []

    async def listen() -> None:
        async with aiomqtt.Client("127.0.0.1", broker.port) as client:
            await client.subscribe("accelbridge/+/position", qos=0)
            async for m in client.messages:
                e = json.loads(bytes(m.payload))  # type: ignore[arg-type]
                received.append((e["node"], e["seq"]))

    listener = asyncio.create_task(listen())
    bridge = Proc("run", "--config", str(cfg), stderr=tmp_path / "bridge.err")
    try:
        await asyncio.to_thread(sim.event, "done", 120)
        # a loaded machine is still working through its input buffer: until each node has
        # calibrated and published (the stop goes on racing the dispatch: what it leaves in the
        # buffer is counted in input.buffered)
        await until(lambda: len({n for n, _ in received}) == len(nodes), 120, "an estimate from every node")
        assert bridge.stop(signal.SIGINT) == 0
    finally:
        bridge.stop()
        sim.stop()
        listener.cancel()
    stats = json.loads((tmp_path / "bridge.err").read_text().strip().splitlines()[-1])
    mqtt, given = stats["mqtt"], stats["input"]
    finals = await _retained_states(broker.port, len(nodes))
    counts = {n: s["counters"] for n, s in finals.items()}
    produced = sum(c["estimates"] for c in counts.values())
    # every frame the source read was fed to a pipeline, dropped from the input buffer (counted) or
    # still in it when SIGINT stopped the dispatch (`input.buffered`): how many got through on this
    # machine is its own business, losing one uncounted is not
    fed = sum(stats["frames"].values()) + sum(stats["errors"].values())
    assert fed + given["dropped"] + given["buffered"] == stats["sources"]["can0"]["frames"], (stats, fed)
    # each RawSample fed is a sample or counted as why it is not one (no STATUS yet, duplicate, late...)
    refused = sum(c[k] for c in counts.values() for k in NOT_SAMPLES)
    assert sum(c["samples"] for c in counts.values()) + refused == stats["frames"]["RawSample"] > 0, counts
    # one estimate per sample from the one that completes the node's calibration (the filter runs
    # over the held samples, publishing none of them late); none before it
    for node, c in counts.items():
        assert c["estimates"] == (c["samples"] - CALIBRATION + 1 if c["calibrations"] else 0), (node, c)
    assert produced > 0, counts
    # every estimate queued is published, dropped (counted), refused by the broker (counted: its
    # flow control may answer Quota exceeded) or still buffered at exit: nothing else may go
    # missing, however fast this machine's link to the broker happens to be
    turned_down = sum(n for topic, n in mqtt.get("refused_by_topic", {}).items() if topic.endswith("/position"))
    assert mqtt["published"] + mqtt["dropped"] + mqtt["buffered"] + turned_down == produced, (mqtt, produced)
    assert mqtt["buffered"] <= 300  # the buffer's size
    for node in nodes:  # dropping the oldest never reorders what is delivered
        seqs = [seq for n, seq in received if n == int(node)]
        assert seqs == sorted(seqs)


CALIBRATION = 200  # samples in the overload test's start-up calibration (0.2 s at 1 kHz)
#: a node's counters for the RawSamples it was fed and did not take as samples (bridge/pipeline/node.py)
NOT_SAMPLES = ("no_status", "unsupported", "wrong_mode", "bad_value", "duplicates", "late", "bad_time")


async def _retained_states(port: int, count: int) -> dict[int, dict]:
    """The retained `<node>/state` payloads the bridge left on the broker (its final counters)."""
    out: dict[int, dict] = {}
    async with aiomqtt.Client("127.0.0.1", port) as client:
        await client.subscribe("accelbridge/+/state", qos=1)
        async with asyncio.timeout(60):  # (returns as soon as all are in)
            async for m in client.messages:
                if m.topic.value != "accelbridge/bridge/state":  # (that one is online/offline)
                    state = json.loads(bytes(m.payload))  # type: ignore[arg-type]
                    out[state["node"]] = state
                if len(out) == count:
                    return out
    return out


def test_sigint_while_closing_a_dropped_uart_link_exits_cleanly(tmp_path: pathlib.Path, broker: PrivateBroker) -> None:
    """The board drops the link and SIGINT comes with it: the source is cancelled while it
    closes. Python 3.11's wait_for swallowed that cancel (the bridge then reconnected for ever
    and never exited); each round must end with exit 0."""
    for i in range(8):
        with socket.create_server(("127.0.0.1", 0)) as server:
            server.settimeout(20)
            cfg = _cfg(tmp_path, broker.port, uart_source(f"socket://127.0.0.1:{server.getsockname()[1]}"))
            err = tmp_path / f"bridge{i}.err"
            bridge = Proc("run", "--config", str(cfg), stderr=err)
            try:
                conn, _ = server.accept()
                deadline = time.monotonic() + 20
                while "source uart0: connected" not in err.read_text():  # the pump reads the link
                    assert time.monotonic() < deadline and bridge.proc.poll() is None, err.read_text()
                    time.sleep(0.01)
                conn.close()
                bridge.proc.send_signal(signal.SIGINT)
                assert bridge.wait(15) == 0, f"round {i}: " + err.read_text()[-2000:]
            finally:
                bridge.stop(signal.SIGKILL)
        assert "Traceback" not in err.read_text()
