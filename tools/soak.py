"""`make soak`: the simulator at full rate through the bridge into Mosquitto, with a broker
restart every `--restart-every` seconds; reports estimates lost and duplicated (by sample time,
per node), drops, reconnects and the bridge's RSS curve.

The bridge runs with the default MQTT settings (100 Hz published per node, a 10,000-estimate
outage buffer) and without smoothing, so that every published estimate is a filtered one and
loss can be compared with the bridge's own drop counter.

    python tools/soak.py [--minutes 10] [--nodes 4] [--period-us 1000] [--restart-every 120]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import pathlib
import signal
import sys
import tempfile
import time
from collections import defaultdict

import aiomqtt

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
from tests.support import PrivateBroker, Proc, bridge_config, free_port, socketcand_source


def rss_kb(pid: int) -> int:
    for line in pathlib.Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


async def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--nodes", type=int, default=4)
    ap.add_argument("--period-us", type=int, default=1000)
    ap.add_argument("--restart-every", type=float, default=120.0)
    args = ap.parse_args()
    seconds = args.minutes * 60
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="accelbridge-soak-"))
    broker = PrivateBroker(tmp, persistent=True)
    broker.start()
    port = free_port()
    nodes = [str(n) for n in range(1, args.nodes + 1)]
    sim = Proc("sim", "--transport", "socketcand", "--port", str(port), "--wait-client", "--realtime",
               "--period-us", str(args.period_us), "--duration", str(seconds + 5), "--scenario", "stop_and_go",
               *[a for n in nodes for a in ("--node", n)], stderr=tmp / "sim.err")  # fmt: skip
    ready = sim.event("ready")
    rate = 1e6 / args.period_us
    cfg = bridge_config(tmp / "bridge.toml", broker.url, socketcand_source(ready["port"], ready["channel"]),
                        mqtt="state_interval_s = 1000.0\n", tables="[pipeline]\nsmoothing = false\n")  # fmt: skip
    times: dict[int, list[float]] = defaultdict(list)
    connects = 0

    async def subscribe() -> None:
        nonlocal connects
        while True:
            try:
                async with aiomqtt.Client("127.0.0.1", broker.port, identifier="soak-sub", clean_session=False,
                                          max_queued_incoming_messages=0) as client:  # fmt: skip
                    connects += 1
                    await client.subscribe("accelbridge/+/position", qos=1)
                    async for m in client.messages:
                        e = json.loads(bytes(m.payload))  # type: ignore[arg-type]
                        times[e["node"]].append(e["t"])
            except aiomqtt.MqttError:
                await asyncio.sleep(0.1)

    sub = asyncio.create_task(subscribe())
    await asyncio.sleep(1.0)
    bridge = Proc("run", "--config", str(cfg), stderr=tmp / "bridge.err")
    started = time.monotonic()
    rss: list[tuple[float, int]] = []
    restarts = 0
    next_restart = args.restart_every
    while (elapsed := time.monotonic() - started) < seconds:
        await asyncio.sleep(1.0)
        if int(elapsed) % 10 == 0:
            rss.append((round(elapsed), rss_kb(bridge.proc.pid)))
        if elapsed >= next_restart and elapsed < seconds - 20:
            next_restart += args.restart_every
            await asyncio.to_thread(broker.stop)
            await asyncio.sleep(2.0)
            await asyncio.to_thread(broker.start)
            restarts += 1
            print(f"{elapsed:6.0f} s: broker restarted ({restarts})", flush=True)
    await asyncio.to_thread(sim.event, "done", 60)
    await asyncio.sleep(5.0)
    bridge.stop(signal.SIGINT)
    sim.stop()
    await asyncio.sleep(2.0)
    sub.cancel()
    with contextlib.suppress(BaseException):  # let the subscriber close its socket before the loop goes
        await sub
    broker.stop()
    stats = next(json.loads(line) for line in reversed((tmp / "bridge.err").read_text().splitlines())
                 if line.startswith('{"input"'))  # fmt: skip
    period = 0.01  # published at the default 100 Hz per node: one estimate per 10 ms slot
    lost = dup = received = 0
    for _node, ts in sorted(times.items()):
        ks = [round((t - ts[0]) / period) for t in ts]
        unique = set(ks)
        received += len(unique)
        dup += len(ks) - len(unique)
        lost += max(unique) + 1 - len(unique)
    # warm-up: until every path has run once, the first broker restart (outage buffer, reconnect) included
    settled = args.restart_every + 20 if restarts else 60
    warm = [kb for t, kb in rss if t >= settled] or [kb for _, kb in rss]
    growth = (warm[-1] - warm[0]) / warm[0] * 100 if warm else 0.0
    first = [kb for t, kb in rss if t >= 60] or [kb for _, kb in rss]
    print(f"soak: {seconds:.0f} s, {args.nodes} nodes x {rate:.0f} Hz, {restarts} broker restarts")
    print(f"  estimates received {received}, lost {lost}, duplicated {dup}; bridge dropped {stats['mqtt']['dropped']}, "
          f"input dropped {stats['input']['dropped']}, mqtt connects {stats['mqtt']['connects']}, subscriber connects {connects}")  # fmt: skip
    print(f"  RSS kB (t s, kB): {rss}")
    print(
        f"  RSS from 60 s: {first[0]} -> {first[-1]} kB; after the first restart (t >= {settled:.0f} s): "
        f"{warm[0]} -> {warm[-1]} kB ({growth:+.1f} %)"
    )
    return 0 if lost == stats["mqtt"]["dropped"] and abs(growth) <= 5 else 1


if __name__ == "__main__":
    sys.exit(asyncio.run(main()))
