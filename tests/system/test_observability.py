"""Prometheus metrics and `accelbridge status` against a running bridge."""

from __future__ import annotations

import asyncio
import json
import pathlib
import signal

from tests.support import PrivateBroker, Proc, cli, free_port, until_metrics, write_config


async def test_metrics_and_status(tmp_path: pathlib.Path, broker: PrivateBroker) -> None:
    sim = Proc("sim", "--transport", "uart-tcp", "--wait-client", "--node", "21", "--realtime", "--duration", "30",
               stderr=tmp_path / "sim.err")  # fmt: skip
    ready = sim.event("ready")
    metrics_port = free_port()
    cfg = write_config(
        tmp_path / "bridge.toml",
        f"""
[bridge]
state_dir = "state"
metrics_port = {metrics_port}
log_format = "json"
[mqtt]
url = "{broker.url}"
[[sources]]
type = "uart"
name = "sim"
port = "{ready["url"]}"
""",
    )
    bridge = Proc("run", "--config", str(cfg), stderr=tmp_path / "bridge.err")
    key = 'accelbridge_frames_total{node="21",type="RawSample"}'
    try:  # conditions with deadlines: how soon they hold is this machine's business
        first = await until_metrics(metrics_port, lambda m: m.get(key, 0) > 200
                                    and m.get("accelbridge_publish_latency_seconds_count", 0) > 100
                                    and m.get("accelbridge_sample_delay_seconds_count", 0) > 100, 20,
                                    "200 frames and 100 estimates")  # fmt: skip
        second = await until_metrics(metrics_port, lambda m: m[key] > first[key] + 50, 20, "counting on")
        status = await asyncio.to_thread(cli, "status", "--config", str(cfg), "--json", "--wait", "1.5")
    finally:
        assert bridge.stop(signal.SIGTERM) == 0
        sim.stop()
    assert first[key] > 200 and second[key] > first[key] + 50  # counting as frames arrive
    assert second['accelbridge_source_connected{source="sim"}'] == 1.0
    assert second["accelbridge_mqtt_connected"] == 1.0
    assert second["accelbridge_publish_latency_seconds_count"] > 100
    # every published filtered estimate's delay from its sample time, in buckets up to 30 s
    assert second["accelbridge_sample_delay_seconds_count"] > 100
    assert (
        second['accelbridge_sample_delay_seconds_bucket{le="+Inf"}'] == second["accelbridge_sample_delay_seconds_count"]
    )
    buckets = [v for k, v in second.items() if k.startswith("accelbridge_sample_delay_seconds_bucket")]
    assert buckets == sorted(buckets) and len(buckets) > 5  # cumulative (how fast they fill is make bench's)
    assert second['accelbridge_node_online{node="21"}'] == 1.0
    assert status.returncode == 0, status.stderr
    seen = json.loads(status.stdout)
    assert seen["bridge"] == "online" and seen["nodes"]["21"]["state"] == "running"
    # JSON logs: one object per line, state changes only (no line per frame)
    lines = (tmp_path / "bridge.err").read_text().strip().splitlines()
    records = [json.loads(x) for x in lines[:-1]]
    assert records and all({"t", "level", "logger", "msg"} <= set(r) for r in records)
    assert len(records) < 30
