"""`accelbridge demo` (the README's first command), with the configured broker and with none."""

from __future__ import annotations

import asyncio
import json
import pathlib
import signal
import subprocess
import sys

import aiomqtt
import pytest

from tests.support import REPO, PrivateBroker, free_port, wait_port, write_config


def _enough(seen: list[tuple[str, bytes]]) -> bool:
    nodes = {json.loads(p)["node"] for t, p in seen if t.endswith("/position")}
    positions = sum(1 for t, _ in seen if t.endswith("/position"))
    return nodes == {1, 2} and positions > 300 and ("accelbridge/bridge/state", b"online") in seen


async def _watch(port: int, seconds: float) -> list[tuple[str, bytes]]:
    """What the demo publishes, until `_check` could pass (or `seconds`, a generous cap)."""
    seen: list[tuple[str, bytes]] = []
    async with aiomqtt.Client("127.0.0.1", port) as client:
        await client.subscribe("accelbridge/#", qos=1)
        try:
            async with asyncio.timeout(seconds):
                async for m in client.messages:
                    seen.append((m.topic.value, bytes(m.payload)))  # type: ignore[arg-type]
                    if m.topic.value.endswith("/position") and len(seen) % 50 == 0 and _enough(seen):
                        break
        except TimeoutError:
            pass
    return seen


def _demo(cfg: pathlib.Path, seconds: float, err: pathlib.Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-m", "bridge.cli", "demo", "--config", str(cfg), "--duration",
                             str(seconds), "--plain"], stdout=subprocess.PIPE, stderr=err.open("wb"), cwd=REPO)  # fmt: skip


def _check(seen: list[tuple[str, bytes]]) -> None:
    positions = [json.loads(p) for t, p in seen if t.endswith("/position")]
    assert {e["node"] for e in positions} == {1, 2}
    assert len(positions) > 300
    assert ("accelbridge/bridge/state", b"online") in seen


@pytest.mark.parametrize("embedded", [False, True])
async def test_demo_streams_positions(tmp_path: pathlib.Path, embedded: bool) -> None:
    if embedded:
        port = free_port()  # nothing answers here: the demo starts its own broker on it
        broker = None
    else:
        broker = PrivateBroker(tmp_path)
        broker.start()
        port = broker.port
    cfg = write_config(
        tmp_path / "demo.toml", f'[bridge]\nstate_dir = "state"\n[mqtt]\nurl = "mqtt://127.0.0.1:{port}"\n'
    )
    # a long --duration: the test ends the demo with Ctrl-C once it has seen enough, so that a
    # slow machine gets more time rather than a failure (test_package runs the installed demo with --duration)
    proc = _demo(cfg, 120.0, tmp_path / "demo.err")
    try:
        await asyncio.to_thread(wait_port, port, 20.0)
        seen = await _watch(port, 40.0)
        proc.send_signal(signal.SIGINT)
        out, _ = await asyncio.to_thread(proc.communicate, timeout=40)
    finally:
        if proc.poll() is None:
            proc.kill()
        if broker is not None:
            broker.stop()
    err = (tmp_path / "demo.err").read_text()
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    _check(seen)
    assert ("embedded" in err) is embedded
    assert "node 1 running" in out.decode() and "node 2 running" in out.decode()
