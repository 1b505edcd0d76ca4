"""Two bridges sharing one socketcand bus (the simulator), half the boards each with claims,
one private Mosquitto, one subscriber: each bridge's CPU, samples/s and published/s, the
broker's CPU and messages/s, duplicates and loss at the subscriber. Figures for docs/scaling.md.

    python -m benchmarks.scaling [--boards 16] [--rate-hz 1000] [--seconds 10]
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import json
import pathlib
import signal
import subprocess
import tempfile
import time
from typing import Any

import aiomqtt

from tests.support import PrivateBroker, Proc, bridge_config, free_port, socketcand_source


def _cpu_s(pid: int) -> float:
    fields = pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / 100.0  # utime + stime, clock ticks of 10 ms


async def run(boards: int, rate_hz: float, seconds: float) -> dict[str, Any]:
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="accelbridge-scaling-"))
    broker = PrivateBroker(tmp)
    broker.start()
    nodes = list(range(1, boards + 1))
    halves = {"a": nodes[: boards // 2], "b": nodes[boards // 2 :]}
    sim = Proc("sim", "--transport", "socketcand", "--port", str(free_port()), "--wait-client", "--realtime",
               "--period-us", str(round(1e6 / rate_hz)), "--duration", str(seconds + 15),
               *[a for n in nodes for a in ("--node", str(n))], stderr=tmp / "sim.err")  # fmt: skip
    got: collections.Counter[tuple[int, int]] = collections.Counter()
    procs: dict[str, Proc] = {}

    async def subscribe(ready: asyncio.Event) -> None:
        async with aiomqtt.Client("127.0.0.1", broker.port, max_queued_incoming_messages=0) as client:
            await client.subscribe("accelbridge/+/position", qos=1)
            ready.set()
            async for m in client.messages:
                e = json.loads(bytes(m.payload))  # type: ignore[arg-type]
                got[e["node"], e["seq"]] += 1

    ready = asyncio.Event()
    sub = asyncio.create_task(subscribe(ready))
    try:
        await asyncio.wait_for(ready.wait(), 10)
        info = sim.event("ready")
        for bid, mine in halves.items():
            (tmp / bid).mkdir()
            cfg = bridge_config(tmp / bid / "bridge.toml", broker.url,
                                socketcand_source(info["port"], info["channel"]) + f"nodes = {mine}\n",
                                bridge=f'id = "{bid}"\nclaims = true\n', mqtt="state_interval_s = 1000.0\n",
                                tables="[pipeline]\nsmoothing = false\n")  # fmt: skip
            procs[bid] = Proc("run", "--config", str(cfg), stderr=tmp / f"{bid}.err")
        await asyncio.sleep(5.0)  # started, calibrated, claimed
        assert broker.proc is not None
        pids = {**{bid: p.proc.pid for bid, p in procs.items()}, "mosquitto": broker.proc.pid, "sim": sim.proc.pid}
        cpu0, n0, w0 = {k: _cpu_s(p) for k, p in pids.items()}, sum(got.values()), time.monotonic()
        await asyncio.sleep(seconds)
        wall = time.monotonic() - w0
        cpu = {k: (_cpu_s(p) - cpu0[k]) / wall for k, p in pids.items()}
        delivered_per_s = (sum(got.values()) - n0) / wall
        stats = {}
        for bid, p in procs.items():
            for _ in range(10):
                p.proc.send_signal(signal.SIGINT)
                try:
                    p.proc.wait(2.0)
                    break
                except subprocess.TimeoutExpired:
                    pass
            p.stop()
            stats[bid] = json.loads((tmp / f"{bid}.err").read_text().strip().splitlines()[-1])
        sim.stop(signal.SIGINT)
        done = sim.event("done", timeout=10.0)
    finally:
        for p in procs.values():
            p.stop()
        sim.stop()
        sub.cancel()
        broker.stop()
    duplicates = sum(n - 1 for n in got.values())
    out = {"boards": boards, "rate_hz": rate_hz, "seconds": round(wall, 1), "delivered_per_s": round(delivered_per_s),
           "duplicates": duplicates, "broker_cpu": round(cpu["mosquitto"], 3), "bridges": {}}  # fmt: skip
    for bid, s in stats.items():
        frames = s["sources"]["can0"].get("frames", 0)
        out["bridges"][bid] = {"boards": len(halves[bid]), "cpu": round(cpu[bid], 3), "frames": frames,
                               "published": s["mqtt"].get("published", 0), "dropped": s["mqtt"]["dropped"],
                               "input_dropped": s["input"]["dropped"],
                               "owned": s["mqtt"]["claims"].get("owned", 0),
                               "states": dict(collections.Counter(v["pipeline_state"] for v in s["nodes"].values()))}  # fmt: skip
    out["sim"] = {"cpu": round(cpu["sim"], 3), "frames": sum(done["frames"].values()), "seconds": done["seconds"],
                  "behind_s": done.get("behind_s"), **done["counters"]}  # fmt: skip
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--boards", type=int, default=16)
    p.add_argument("--rate-hz", type=float, default=1000.0)
    p.add_argument("--seconds", type=float, default=10.0)
    a = p.parse_args()
    print(json.dumps(asyncio.run(run(a.boards, a.rate_hz, a.seconds)), indent=1))


if __name__ == "__main__":
    main()
