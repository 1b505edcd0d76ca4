"""Helpers shared by the tiers: free ports, a private Mosquitto, CLI subprocesses, truth files."""

from __future__ import annotations

import asyncio
import contextlib
import csv
import json
import os
import pathlib
import selectors
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import AsyncIterator, Callable, Iterator
from typing import Any, Final, NoReturn

import aiomqtt
import numpy as np
import pytest

from bridge.pipeline.node import KERNEL_AVAILABLE

MOSQUITTO = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
#: nats-server: an MQTT 3.1.1-only broker (the refusals' and the clusters' tests)
NATS = shutil.which("nats-server") or "/usr/sbin/nats-server"
REPO = pathlib.Path(__file__).resolve().parent.parent
# run as root, Mosquitto drops to user "mosquitto", which cannot read the test's private files
ROOT_USER = "user root\n" if os.geteuid() == 0 else ""


#: Under CI the compiled estimator must have been built: a test that needs it fails, never skips
#: (setup.py makes the extension required there, so a compile error fails the install too).
CI: Final = bool(os.environ.get("CI"))


def unavailable(reason: str) -> NoReturn:
    """Skip a test whose tool, privilege or build is missing here; under CI fail instead: CI
    installs every tool (the Makefile's ensure scripts), so a skip there would hide the test."""
    if CI:
        pytest.fail(f"under CI (env CI is set) this must not skip: {reason}")
    pytest.skip(reason)


def needs(available: bool, reason: str) -> pytest.MarkDecorator:
    """A marker: skip where not `available`, except under CI, where the test runs and fails."""
    return pytest.mark.skipif(not available and not CI, reason=reason)


needs_nats = needs(pathlib.Path(NATS).exists(), "nats-server is not installed (tools/ensure_nats.sh installs it)")

#: For tests that need the compiled estimator: skipped where it was not built, except under CI.
needs_kernel = pytest.mark.skipif(not KERNEL_AVAILABLE and not CI,
                                  reason="bridge.pipeline.estimator is not compiled (setup.py could not build it)")  # fmt: skip

#: Both builds of the estimator: estimator.py interpreted ("python") and compiled ("kernel"). The
#: compiled one skips where it was not built, except under CI, where its absence must fail
#: (NodePipeline(kernel=True) raises).
KERNELS = [
    pytest.param(False, id="python"),
    pytest.param(True, id="kernel", marks=needs_kernel),
]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_port(port: int, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return
        time.sleep(0.05)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port}")


class PrivateBroker:
    """A Mosquitto of our own on a free loopback port; can be stopped and started again."""

    def __init__(self, workdir: pathlib.Path, persistent: bool = False, *, extra: str = "") -> None:
        """`extra`: more lines of mosquitto.conf (a max_packet_size, an acl_file)."""
        self.port = free_port()
        self.conf = workdir / "mosquitto.conf"
        keep = f"persistence true\npersistence_location {workdir}/\n" if persistent else "persistence false\n"
        self.conf.write_text(f"listener {self.port} 127.0.0.1\nallow_anonymous true\n{keep}{extra}{ROOT_USER}")
        self.log = workdir / "mosquitto.log"
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> None:
        with self.log.open("ab") as log:
            self.proc = subprocess.Popen([MOSQUITTO, "-c", str(self.conf)], stdout=log, stderr=log)
        wait_port(self.port)

    def stop(self) -> None:
        if self.proc is not None:
            self.proc.terminate()
            self.proc.wait(10)
            self.proc = None

    @property
    def url(self) -> str:
        return f"mqtt://127.0.0.1:{self.port}"


@contextlib.contextmanager
def private_mosquitto(workdir: pathlib.Path, extra: str = "") -> Iterator[int]:
    """A PrivateBroker (with `extra` config lines) that runs for the block; yields its port."""
    broker = PrivateBroker(workdir, extra=extra)
    try:  # stop() also ends a Mosquitto that started but never listened
        broker.start()
        yield broker.port
    finally:
        broker.stop()


def cli(*args: str, **kwargs: Any) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "bridge.cli", *args], capture_output=True, text=True,
                          timeout=kwargs.pop("timeout", 120), cwd=kwargs.pop("cwd", REPO), **kwargs)  # fmt: skip


class Proc:
    """A CLI subprocess whose stdout is read line by line (the simulator's JSON events).

    `args` are accelbridge's arguments, or with command=True a whole command line (the
    firmware harness prints the same kind of events)."""

    def __init__(self, *args: str, stderr: pathlib.Path | None = None, command: bool = False) -> None:
        self._err = stderr.open("wb") if stderr is not None else subprocess.DEVNULL
        argv = list(args) if command else [sys.executable, "-m", "bridge.cli", *args]
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=self._err, cwd=REPO)
        self._sel = selectors.DefaultSelector()
        assert self.proc.stdout is not None
        os.set_blocking(self.proc.stdout.fileno(), False)
        self._sel.register(self.proc.stdout, selectors.EVENT_READ)
        self._buf = b""

    def event(self, name: str, timeout: float = 30.0) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        assert self.proc.stdout is not None
        while time.monotonic() < deadline:
            while b"\n" in self._buf:
                line, self._buf = self._buf.split(b"\n", 1)
                with contextlib.suppress(ValueError):
                    obj = json.loads(line)
                    if obj.get("event") == name:
                        return obj
            if self._sel.select(0.1):
                chunk = self.proc.stdout.read()
                if not chunk and self.proc.poll() is not None:
                    break
                self._buf += chunk or b""
        raise TimeoutError(f"no {name!r} event (exit code {self.proc.poll()})")

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 20.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
            if hasattr(self._err, "close"):
                self._err.close()

    def wait(self, timeout: float) -> int:
        return self.proc.wait(timeout)

    def finish(self, timeout: float = 30.0) -> dict[str, Any]:
        """A simulator ended now (SIGTERM: it stops its boards and closes its link, as at the end
        of its --duration); its "done" event. A test that stops the boards once what it checks has
        happened waits for a condition, not for a fixed run length."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        return self.event("done", timeout)


def read_truth(path: pathlib.Path) -> dict[tuple[int, int], np.ndarray]:
    """(node, seq) -> true position (m), from a simulator truth CSV."""
    out = {}
    with path.open() as fh:
        for row in csv.DictReader(fh):
            out[int(row["node"]), int(row["seq"])] = np.array([float(row[k]) for k in ("px", "py", "pz")])
    return out


def write_config(path: pathlib.Path, text: str) -> pathlib.Path:
    path.write_text(text)
    return path


def socketcand_source(port: int, channel: str = "vcan0", name: str = "", reader: str = "") -> str:
    """A [[sources]] table for a socketcand client, pointed at a simulator's server: the one on the
    event loop, or with `reader = "notifier"` socketcand.py's python-can bus in python-can's Notifier."""
    named = f'name = "{name}"\n' if name else ""
    read = f', reader = "{reader}"' if reader else ""
    return (f'[[sources]]\n{named}type = "can"\ninterface = "socketcand"\nchannel = "{channel}"\n'
            f'options = {{ host = "127.0.0.1", port = {port}{read} }}\n')  # fmt: skip


def uart_source(port: str, name: str = "") -> str:
    """A [[sources]] table for a UART: a device path or a socket:// URL."""
    named = f'name = "{name}"\n' if name else ""
    return f'[[sources]]\n{named}type = "uart"\nport = "{port}"\n'


def bridge_config(path: pathlib.Path, mqtt_url: str, sources: str, *, mqtt: str = "", tables: str = "",
                  bridge: str = "") -> pathlib.Path:  # fmt: skip
    """A bridge TOML with its state beside it: `mqtt` and `bridge` add keys to [mqtt] and [bridge],
    `tables` whole tables."""
    return write_config(path, f'[bridge]\nstate_dir = "state"\n{bridge}\n[mqtt]\nurl = "{mqtt_url}"\n{mqtt}\n'
                              f"{tables}\n{sources}")  # fmt: skip


def scrape(port: int) -> dict[str, float]:
    """A running bridge's Prometheus metrics (`[bridge] metrics_port`), by sample name."""
    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
    out = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            name, _, value = line.rpartition(" ")
            out[name] = float(value)
    return out


async def until(condition: Callable[[], bool], timeout: float, what: str) -> None:
    """Wait for a condition with a deadline (never a fixed sleep followed by a count)."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise TimeoutError(f"not within {timeout:.0f} s: {what}")
        await asyncio.sleep(0.05)


async def until_metrics(port: int, condition: Callable[[dict[str, float]], bool], timeout: float,
                        what: str) -> dict[str, float]:  # fmt: skip
    """Scrape a bridge's metrics until `condition` holds for them; the metrics it held for."""
    deadline = time.monotonic() + timeout
    while True:
        with contextlib.suppress(OSError):
            seen = await asyncio.to_thread(scrape, port)
            if condition(seen):
                return seen
        if time.monotonic() > deadline:
            raise TimeoutError(f"not within {timeout:.0f} s: {what}")
        await asyncio.sleep(0.1)


@contextlib.asynccontextmanager
async def source_running(src: Any) -> AsyncIterator[None]:
    """`src.run()` (a bridge source) as a task for the length of the block, cancelled and awaited
    on the way out."""
    task = asyncio.create_task(src.run())
    try:
        yield
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)


@contextlib.contextmanager
def running(proc: Proc) -> Iterator[Proc]:
    try:
        yield proc
    finally:
        proc.stop()


class Collector:
    """Everything a broker delivers under accelbridge/#, in arrival order."""

    def __init__(self) -> None:
        self.messages: list[tuple[str, bytes, bool]] = []

    async def run(self, port: int, ready: asyncio.Event) -> None:
        async with aiomqtt.Client("127.0.0.1", port) as client:
            await client.subscribe("accelbridge/#", qos=1)
            ready.set()
            async for m in client.messages:
                payload = m.payload if isinstance(m.payload, bytes) else str(m.payload).encode()
                self.messages.append((m.topic.value, payload, bool(m.retain)))

    @classmethod
    async def started(cls, port: int) -> tuple[Collector, asyncio.Task[None]]:
        """A collector subscribed on the broker at `port`, and its task (cancel it when done)."""
        collector, subscribed = cls(), asyncio.Event()
        task = asyncio.create_task(collector.run(port, subscribed))
        await asyncio.wait_for(subscribed.wait(), 10)
        return collector, task

    def topic(self, topic: str) -> list[bytes]:
        return [p for t, p, _ in self.messages if t == topic]

    def estimates(self, leaf: str = "position") -> list[dict[str, Any]]:
        return [json.loads(p) for t, p, _ in self.messages if t.endswith("/" + leaf)]


@contextlib.asynccontextmanager
async def bridge_run(config: pathlib.Path, broker_port: int, err: pathlib.Path, *,
                     linger_s: float = 0.0) -> AsyncIterator[tuple[Proc, Collector]]:  # fmt: skip
    """A collector subscribed on the broker at `broker_port`, then `accelbridge run --config
    config` with its stderr in `err`. On the way out the bridge is stopped (SIGTERM, unless the
    test stopped it already: `code = bridge.stop(signal.SIGINT)`, then `clean_exit(code, err)`),
    the collector is given `linger_s` for what is still in flight, then cancelled."""
    collector, sub = await Collector.started(broker_port)
    bridge = Proc("run", "--config", str(config), stderr=err)
    try:
        yield bridge, collector
    finally:
        bridge.stop()
        await asyncio.sleep(linger_s)
        sub.cancel()


def clean_exit(code: int, err_file: pathlib.Path) -> dict[str, Any]:
    """Assert a bridge run ended with exit 0 and no traceback; its final stats line."""
    err = err_file.read_text()
    assert code == 0 and "Traceback" not in err, err[-3000:]
    stats: dict[str, Any] = json.loads(err.strip().splitlines()[-1])
    return stats


def interrupt(proc: Proc) -> int:
    """SIGINT, again every 2 s until it exits (a signal that finds the loop's wakeup pipe full can
    be lost: "Exception ignored when trying to write to the signal wakeup fd"); its exit code."""
    for _ in range(10):
        proc.proc.send_signal(signal.SIGINT)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.proc.wait(2.0)
            break
    return proc.stop(signal.SIGINT)


def final_stats(proc: Proc, err: pathlib.Path) -> dict[str, Any]:
    """A bridge interrupted, its clean exit asserted; its final stats line."""
    return clean_exit(interrupt(proc), err)


async def stats_until(port: int, ok: Callable[[dict[str, Any]], bool], timeout: float = 30.0) -> dict[str, Any]:
    """bridge/stats as the bridge publishes them on the broker at `port`, until ok(stats) holds."""
    async with aiomqtt.Client("127.0.0.1", port) as client:
        await client.subscribe("accelbridge/bridge/stats", qos=0)
        async with asyncio.timeout(timeout):
            async for m in client.messages:
                stats: dict[str, Any] = json.loads(bytes(m.payload))  # type: ignore[arg-type]
                if ok(stats):
                    return stats
    raise AssertionError("unreachable")


async def stream_server(chunks: list[bytes], gap_s: float = 0.002) -> asyncio.Server:
    """A `socket://` UART device on a free loopback port: it writes `chunks` to each client, one
    every `gap_s`, then stays connected (`server.sockets[0].getsockname()[1]` is the port)."""

    async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        for chunk in chunks:
            writer.write(chunk)
            await writer.drain()
            await asyncio.sleep(gap_s)
        await asyncio.sleep(30)

    return await asyncio.start_server(serve, "127.0.0.1", 0)


class ThreadedSocketcandPeer:
    """A socketcand peer in a thread of its own, so that it writes while the client's event loop
    is blocked or busy: the handshake (`< hi >`, then `< ok >` to the open and to the rawmode),
    then `stream` once `go` is set, then open until the client hangs up. One connection; the
    listener closes after it, or at `close()`."""

    #: how long the peer waits for `go` before it sends anyway (a test that failed first)
    GO_WAIT_S: Final = 60.0

    def __init__(self, stream: bytes) -> None:
        self.stream = stream
        self.go = threading.Event()
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port: int = self.listener.getsockname()[1]
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        conn, _ = self.listener.accept()
        with conn:
            conn.sendall(b"< hi >")
            for _ in range(2):
                while b">" not in conn.recv(256):
                    pass
                conn.sendall(b"< ok >")
            self.go.wait(self.GO_WAIT_S)
            conn.sendall(self.stream)
            conn.recv(1)  # until the client hangs up
        self.listener.close()

    def close(self) -> None:
        self.listener.close()
