"""What the commands say when a source is unplugged or silent: `run`'s logs stay bounded, and
`calibrate` says why it has nothing instead of waiting out its timeout in silence."""

from __future__ import annotations

import asyncio
import contextlib
import json
import pathlib
import subprocess
import time

from device_sim.transports import socketcand_frame
from protocol import Command, Opcode, RawSample, UartDecoder, encode_uart
from tests.support import (
    Collector,
    PrivateBroker,
    Proc,
    bridge_config,
    clean_exit,
    cli,
    free_port,
    socketcand_source,
    uart_source,
    until,
    until_metrics,
    write_config,
)

NODES = range(30, 50)


async def unplugged_after(data: bytes) -> tuple[asyncio.Server, asyncio.Event]:
    """A `socket://` UART device that sends `data` to its first client and is then unplugged:
    connection closed, nothing listening (set the event to unplug it)."""
    unplug = asyncio.Event()

    async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        writer.write(data)
        await writer.drain()
        await unplug.wait()
        writer.close()

    server = await asyncio.start_server(serve, "127.0.0.1", 0)
    return server, unplug


async def test_status_requests_to_an_unplugged_source_log_rate_limited(tmp_path: pathlib.Path,
                                                                       broker: PrivateBroker) -> None:  # fmt: skip
    """Twenty nodes that never sent a STATUS, their source unplugged: the bridge asks each for a
    STATUS every second and each send fails; the failures are logged as the bridge's other
    repeated warnings are (a burst, then one line every few seconds with the count held back)."""
    frames = b"".join(encode_uart(RawSample(node=n, seq=s, x=512, y=512, z=612)) for s in range(3) for n in NODES)
    server, unplug = await unplugged_after(frames)
    port = server.sockets[0].getsockname()[1]
    cfg = bridge_config(tmp_path / "bridge.toml", broker.url, uart_source(f"socket://127.0.0.1:{port}", "uart"))
    err = tmp_path / "bridge.err"
    bridge = Proc("run", "--config", str(cfg), "--duration", "60", stderr=err)
    try:
        await until(lambda: "source uart: connected" in err.read_text() or bridge.proc.poll() is not None, 30,
                    "connected")  # fmt: skip
        server.close()  # the frames are in the stream before its end: the nodes are seen
        unplug.set()
        await until(lambda: "more like this not logged" in err.read_text() or bridge.proc.poll() is not None, 40,
                    "a rate-limited line")  # fmt: skip
    finally:
        bridge.stop()
    text = err.read_text()
    assert "Traceback" not in text, text[-2000:]
    lines = [line for line in text.splitlines() if "could not send" in line]
    assert len(lines) <= 12, "\n".join(lines[:30])
    assert "more like this not logged" in lines[-1]


def _calibrate_cfg(tmp_path: pathlib.Path, url: str) -> pathlib.Path:
    return write_config(tmp_path / "bridge.toml", f'[bridge]\nstate_dir = "state"\n[mqtt]\nenabled = false\n'
                                                  f"{uart_source(url, 'uart')}")  # fmt: skip


def test_calibrate_says_when_nothing_arrives(tmp_path: pathlib.Path) -> None:
    """No source connects: it says so, with the source's error, before its timeout, and the
    timeout's error carries the reason."""
    port = free_port()  # nothing listens there
    result = cli("calibrate", "--config", str(_calibrate_cfg(tmp_path, f"socket://127.0.0.1:{port}")),
                 "--node", "3", "--timeout", "8")  # fmt: skip
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    waiting = [line for line in result.stderr.splitlines() if "waiting:" in line]
    assert waiting and "nothing received from any source" in waiting[0] and "uart not connected" in waiting[0]
    assert "timed out" in result.stderr.splitlines()[-1] and "nothing received" in result.stderr.splitlines()[-1]


def _calibrate_node_3(tmp_path: pathlib.Path, *sim_args: str) -> subprocess.CompletedProcess[str]:
    """`calibrate --node 3` against a live simulator whose boards `sim_args` choose."""
    sim = Proc("sim", "--transport", "uart-tcp", "--wait-client", *sim_args, "--realtime", "--duration", "60",
               stderr=tmp_path / "sim.err")  # fmt: skip
    try:
        ready = sim.event("ready")
        return cli("calibrate", "--config", str(_calibrate_cfg(tmp_path, ready["url"])), "--node", "3",
                   "--timeout", "8")  # fmt: skip
    finally:
        sim.stop()


def test_calibrate_names_the_nodes_it_hears_when_not_its_own(tmp_path: pathlib.Path) -> None:
    result = _calibrate_node_3(tmp_path, "--node", "7", "--node", "9")
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    assert "no frames from node 3; heard from node(s) 7, 9 (is --node right?)" in result.stderr, result.stderr


async def test_calibrate_asks_a_node_without_a_status_for_one(tmp_path: pathlib.Path) -> None:
    """Samples from the node but never a STATUS (the calibration needs its oversampling): it
    says so and sends the node REQUEST_STATUS."""
    commands: list[object] = []

    async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        decoder = UartDecoder()
        seq = 0
        while not reader.at_eof():
            writer.write(b"".join(encode_uart(RawSample(node=3, seq=(seq + i) % 65536, x=512, y=512, z=612))
                                  for i in range(10)))  # fmt: skip
            seq += 10
            await writer.drain()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(0.1):
                    commands.extend(e for e in decoder.feed(await reader.read(4096)) if isinstance(e, Command))

    server = await asyncio.start_server(serve, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    try:
        result = await asyncio.to_thread(cli, "calibrate", "--config",
                                         str(_calibrate_cfg(tmp_path, f"socket://127.0.0.1:{port}")),
                                         "--node", "3", "--timeout", "8")  # fmt: skip
    finally:
        server.close()
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    assert "node 3: frames but no STATUS yet (asked it for one)" in result.stderr, result.stderr
    assert Command(3, Opcode.REQUEST_STATUS, 0) in commands, commands


def test_sim_says_when_its_run_ends(tmp_path: pathlib.Path) -> None:
    """A live run lasts its scenario: stderr says how long when it starts and that the link is
    closed when it ends (stdout keeps the JSON events)."""
    result = cli("sim", "--transport", "uart-tcp", "--node", "3", "--duration", "0.5")
    assert result.returncode == 0, result.stderr
    first, last = result.stderr.splitlines()[0], result.stderr.splitlines()[-1]
    assert first.startswith("sim: running stop_and_go for 0.5 s, then the boards stop") and "--duration" in first
    assert last.startswith("sim: ended after 0.5 s; the uart-tcp link is closed")
    assert [json.loads(line)["event"] for line in result.stdout.splitlines()] == ["ready", "done"]


def test_calibrate_says_when_the_node_is_not_in_raw_mode(tmp_path: pathlib.Path) -> None:
    result = _calibrate_node_3(tmp_path, "--node", "3", "--mode", "position")
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    assert "node 3 is in position mode: calibration reads raw samples" in result.stderr, result.stderr


async def test_a_malformed_socketcand_line_costs_only_itself(tmp_path: pathlib.Path, broker: PrivateBroker) -> None:
    """A board's frames over socketcand with a line that is not a frame every 100 frames (the
    field trial's `< frame 185 1.0 zz >`): the bridge keeps its one connection, publishes
    estimates throughout, counts every bad line and logs no traceback."""
    import can

    log = tmp_path / "board.log"
    made = cli("sim", "--transport", "file", "--out", str(log), "--node", "4", "--duration", "8")
    assert made.returncode == 0, made.stderr
    frames = [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(log))]
    bad = "< frame 185 1.0 zz >"
    bad_sent = 0
    streamed = asyncio.Event()

    async def session(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        nonlocal bad_sent
        writer.write(b"< hi >")
        await reader.readuntil(b">")
        writer.write(b"< ok >")
        await reader.readuntil(b">")
        writer.write(b"< ok >")
        start, t0 = time.time(), frames[0][0]
        for i, (t, arbitration_id, data) in enumerate(frames):
            if (delay := (t - t0) - (time.time() - start)) > 0:
                await asyncio.sleep(delay)  # the board's own pace
            text = socketcand_frame(start + t - t0, arbitration_id, data)
            if i % 100 == 50:
                text += bad
                bad_sent += 1
            writer.write(text.encode())
        await writer.drain()
        streamed.set()
        await reader.read()

    server = await asyncio.start_server(session, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    metrics_port = free_port()
    cfg = bridge_config(tmp_path / "bridge.toml", broker.url, socketcand_source(port, name="board"),
                        bridge=f"metrics_port = {metrics_port}\n")  # fmt: skip
    collector, sub = await Collector.started(broker.port)
    err = tmp_path / "bridge.err"
    bridge = Proc("run", "--config", str(cfg), "--duration", "60", stderr=err)
    received = 'accelbridge_source_events_total{counter="frames",source="board"}'
    try:
        await asyncio.wait_for(streamed.wait(), 40)
        await until_metrics(metrics_port, lambda m: m.get(received, 0) >= len(frames), 20, "every frame read")
    finally:
        stats = clean_exit(await asyncio.to_thread(bridge.stop), err)
        sub.cancel()
        server.close()
    board = stats["sources"]["board"]
    assert board["connects"] == 1 and board.get("failures", 0) == 0, board
    assert board["malformed_lines"] == bad_sent > 5, board
    assert board["frames"] == len(frames)
    assert len(collector.estimates()) > 100, len(collector.estimates())
    assert err.read_text().count("skipped a line") == 1


async def test_calibrate_says_when_what_arrives_is_not_the_protocol(tmp_path: pathlib.Path) -> None:
    """A bus with other traffic only (another device's extended frames, lines that are not frames):
    it said "nothing received from any source yet (can0 connected)"."""

    async def session(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        writer.write(b"< hi >")
        await reader.readuntil(b">")
        writer.write(b"< ok >")
        await reader.readuntil(b">")
        writer.write(b"< ok >")
        with contextlib.suppress(ConnectionError):
            while True:
                writer.write(b"< frame 18FEF100 1.000000 0011 >< frame 185 1.0 zz >")
                await writer.drain()
                await asyncio.sleep(0.02)

    server = await asyncio.start_server(session, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    cfg = write_config(tmp_path / "bridge.toml", f'[bridge]\nstate_dir = "state"\n[mqtt]\nenabled = false\n'
                                                 f"{socketcand_source(port, name='can0')}")  # fmt: skip
    try:
        result = await asyncio.to_thread(cli, "calibrate", "--config", str(cfg), "--node", "3", "--timeout", "5")
    finally:
        server.close()
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    waiting = [line for line in result.stderr.splitlines() if "waiting:" in line]
    assert waiting and "do not decode" in waiting[0] and "not frames" in waiting[0], result.stderr
