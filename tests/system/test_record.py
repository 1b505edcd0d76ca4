"""Recording: what the live bridge records, `accelbridge replay` turns into the same estimates."""

from __future__ import annotations

import asyncio
import json
import pathlib
import signal

import aiomqtt

from tests.support import PrivateBroker, Proc, bridge_config, cli, uart_source


async def test_recorded_log_replays_to_the_live_estimates(tmp_path: pathlib.Path, broker: PrivateBroker) -> None:
    sim = Proc("sim", "--transport", "uart-tcp", "--wait-client", "--node", "31", "--realtime", "--duration", "6",
               stderr=tmp_path / "sim.err")  # fmt: skip
    ready = sim.event("ready")
    cfg = bridge_config(tmp_path / "bridge.toml", broker.url, uart_source(ready["url"]),
                        tables='[record]\npath = "rec/bridge.log"\nmax_seconds = 3.0\n')  # fmt: skip
    live: list[dict] = []
    async with aiomqtt.Client("127.0.0.1", broker.port) as client:
        await client.subscribe("accelbridge/31/position", qos=1)
        bridge = Proc("run", "--config", str(cfg), stderr=tmp_path / "bridge.err")
        try:
            done = await asyncio.to_thread(sim.event, "done", 30)
            expected = done["samples"]["31"] - 100  # one estimate per sample after the 1 s calibration
            # a missing estimate fails here (TimeoutError), and never skips the clean-exit check below
            async with asyncio.timeout(10):
                async for m in client.messages:
                    live.append(json.loads(bytes(m.payload)))  # type: ignore[arg-type]
                    if len(live) >= expected:
                        break
            assert bridge.stop(signal.SIGINT) == 0
        finally:
            bridge.stop()
            sim.stop()
    logs = sorted((tmp_path / "rec").glob("*.log"))
    assert len(logs) >= 2, logs  # rotated by age (3 s) during a 6 s run
    merged = tmp_path / "all.log"
    merged.write_text("".join(p.read_text() for p in sorted(logs, key=lambda p: p.stat().st_mtime)))
    out = tmp_path / "replay.jsonl"
    result = cli("replay", str(merged), "--config", str(cfg), "--out", str(out))
    assert result.returncode == 0, result.stderr
    replayed = {e["seq"]: e for e in map(json.loads, out.read_text().splitlines()) if e["kind"] == "filtered"}
    assert len(live) == expected == 500  # 6 s at 100 Hz
    for e in live:
        again = dict(replayed[e["seq"]])
        # the candump format keeps timestamps to the microsecond: the anchor may round by 1 us, and
        # the board's rate fitted over the first blocks extrapolates their rounding (sample_clock.py)
        assert abs(again.pop("t") - e["t"]) <= 20e-6
        assert again == {k: v for k, v in e.items() if k != "t"}  # the rest bit for bit
