"""A task of the running service fails: every retained state says offline afterwards, and the
process exits 1 with one line. Faults are injected by subclassing the real parts."""

from __future__ import annotations

import asyncio
import json
import pathlib
import sys
from typing import Any

import aiomqtt
import pytest

from bridge import config as config_mod
from bridge.core.service import Service
from bridge.errors import ServiceError
from bridge.pipeline import Estimate
from bridge.sinks.mqtt import MqttSink
from bridge.sources.uart import UartSource
from tests.support import PrivateBroker, Proc, bridge_config, uart_source

NODE = 23


async def retained_states(port: int, want: set[str], timeout: float = 10.0) -> dict[str, bytes]:
    """The retained messages on `want` topics, from a fresh subscriber (what a newcomer sees)."""
    got: dict[str, bytes] = {}
    async with aiomqtt.Client("127.0.0.1", port) as client:
        for topic in want:
            await client.subscribe(topic, qos=1)
        async with asyncio.timeout(timeout):
            async for m in client.messages:
                if m.retain:
                    got[m.topic.value] = bytes(m.payload)  # type: ignore[arg-type]
                if want <= set(got):
                    return got
    return got


class _ClosingFails(UartSource):
    """A source whose close raises once its link has gone (the sim ends): the source task dies."""

    async def _close(self) -> None:
        await super()._close()
        if self.counters["failures"]:
            raise RuntimeError("injected: close failed")


class _SinkDies(MqttSink):
    """A broker connection whose task dies (while connected) once estimates are flowing."""

    flowing = asyncio.Event()

    async def run(self) -> None:
        session = asyncio.ensure_future(super().run())
        await self.flowing.wait()
        session.cancel()
        raise RuntimeError("injected: the mqtt task broke")


class _StatsFail(Service):
    def stats(self) -> dict[str, Any]:
        if self.dispatcher.pipelines:
            raise RuntimeError("injected: stats broke")
        return super().stats()


def _inject(kind: str, cfg: config_mod.Config) -> Service:
    service: Service = (_StatsFail if kind == "housekeeping" else Service)(cfg)
    estimates = 0

    def count(est: Estimate) -> None:
        nonlocal estimates
        estimates += 1
        if estimates == 50:
            _SinkDies.flowing.set()
            if kind == "dispatch":
                raise ValueError("injected: a listener broke")

    service.listeners.append(count)
    if kind == "source":
        service.sources = [_ClosingFails(s.config, service.input.lane(s.config.name)) for s in service.sources]
    if kind == "mqtt":
        assert service.mqtt is not None
        mqtt = _SinkDies(cfg.mqtt, commands_enabled=False)
        service.mqtt = mqtt
    return service


@pytest.mark.parametrize("kind", ["dispatch", "source", "housekeeping", "mqtt"])
async def test_a_failed_task_leaves_offline_states(tmp_path: pathlib.Path, broker: PrivateBroker, kind: str) -> None:
    _SinkDies.flowing = asyncio.Event()
    sim = Proc("sim", "--transport", "uart-tcp", "--wait-client", "--node", str(NODE), "--realtime",
               "--duration", "3" if kind == "source" else "30", stderr=tmp_path / "sim.err")  # fmt: skip
    try:
        ready = sim.event("ready")
        path = bridge_config(tmp_path / "bridge.toml", broker.url, uart_source(ready["url"]),
                             mqtt="state_interval_s = 0.5\n")  # fmt: skip
        cfg = config_mod.load(path)
        service = _inject(kind, cfg)
        with pytest.raises(ServiceError) as failed:
            async with asyncio.timeout(40):
                await service.run(asyncio.Event())  # never set: only the failure ends the run
        assert f"task {kind}" in str(failed.value) or (kind == "source" and "task source:" in str(failed.value))
        assert "\n" not in str(failed.value)
    finally:
        sim.stop()
    states = await retained_states(broker.port, {"accelbridge/bridge/state", f"accelbridge/{NODE}/state"})
    assert states["accelbridge/bridge/state"] == b"offline"
    node_state = json.loads(states[f"accelbridge/{NODE}/state"])
    assert node_state["online"] is False and node_state["state"] == "offline"


SCRIPT = """
import sys
from bridge import cli
from bridge.cli import run as run_cmd
from bridge.core.service import Service

class StatsFail(Service):  # a fault in the housekeeping task, once a node is running
    def stats(self):
        if any(p.state == "running" for p in self.dispatcher.pipelines.values()):
            raise RuntimeError("injected: stats broke")
        return super().stats()

run_cmd.Service = StatsFail
sys.exit(cli.main(["run", "--config", sys.argv[1]]))
"""


async def test_the_process_exits_1_with_one_line(tmp_path: pathlib.Path, broker: PrivateBroker) -> None:
    sim = Proc("sim", "--transport", "uart-tcp", "--wait-client", "--node", str(NODE), "--realtime",
               "--duration", "30", stderr=tmp_path / "sim.err")  # fmt: skip
    try:
        ready = sim.event("ready")
        cfg = bridge_config(tmp_path / "bridge.toml", broker.url, uart_source(ready["url"]),
                            mqtt="state_interval_s = 0.5\n")  # fmt: skip
        err = tmp_path / "bridge.err"
        bridge = Proc(sys.executable, "-c", SCRIPT, str(cfg), stderr=err, command=True)
        code = await asyncio.to_thread(bridge.wait, 40)
    finally:
        sim.stop()
    text = err.read_text()
    assert code == 1, text
    assert "Traceback" not in text
    assert text.splitlines()[-1].startswith("accelbridge run: error: task housekeeping failed: RuntimeError")
    states = await retained_states(broker.port, {"accelbridge/bridge/state", f"accelbridge/{NODE}/state"})
    assert states["accelbridge/bridge/state"] == b"offline"
    assert json.loads(states[f"accelbridge/{NODE}/state"])["online"] is False
