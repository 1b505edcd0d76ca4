"""CPU time per published estimate in the bridge's MQTT sink, to a real broker (default the
Mosquitto on 127.0.0.1:1883), A/B against another checkout in one run:

    .venv/bin/python -m benchmarks.publish_cost [--messages N] [--qos 0|1|2] [--protocol 5|3.1.1]
        [--burst K] [--url URL] [--ab OLD_TREE --rounds R]

One run: a sink connects, K position estimates (16 nodes, MQTT 5 properties on) are queued per
event-loop iteration until N are published (acknowledged at QoS 1/2, written at QoS 0); the
figure is the process's CPU time (time.process_time: every thread) over N, in microseconds.
`--ab OLD_TREE` runs it in a child process alternately with OLD_TREE's `bridge` (PYTHONPATH) and
this tree's, R rounds each, and prints every run, the medians and `uptime`.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import pathlib
import secrets
import statistics
import subprocess
import sys
import time
from typing import Any

ROOT = pathlib.Path(__file__).resolve().parent.parent
PAYLOAD = (
    b'{"node": 5, "t": 1700000000.016, "seq": 1, "kind": "filtered", "position": [0.1, 0.2, 0.3], '
    b'"velocity": [0.0, 0.0, 0.0], "acceleration": [0.0, 0.0, 0.0], "std": [0.01, 0.01, 0.01], "stationary": false, "schema": 1}'
)


async def measure(url: str, n: int, qos: int, protocol: str, burst: int) -> dict[str, Any]:
    from bridge import config as config_mod  # (imported here: --ab picks the tree by PYTHONPATH)
    from bridge.sinks.mqtt import MqttSink

    base = f"bench/publish_cost/{secrets.token_hex(4)}"
    mqtt: dict[str, object] = {"url": url, "buffer_size": n, "qos": qos, "base_topic": base,
                               "protocol": protocol, "message_expiry_s": 10}  # fmt: skip
    sink = MqttSink(config_mod.parse({"mqtt": mqtt}).mqtt)
    task = asyncio.create_task(sink.run())
    while not sink.connected:
        await asyncio.sleep(0.01)
    await asyncio.sleep(0.2)  # (the connect's own retained states out of the way)
    topics = [f"{base}/{i + 1}/position" for i in range(16)]
    start = sink.counters["published"]
    cpu, wall = time.process_time(), time.perf_counter()
    for i in range(n):
        sink.publish(topics[i % 16], PAYLOAD)
        if i % burst == burst - 1:
            await asyncio.sleep(0)
    while sink.counters["published"] - start < n:
        await asyncio.sleep(0.001)
    cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
    task.cancel()
    with_props = sink._properties(topics[0]) is not None  # noqa: SLF001  (the estimate properties are on)
    import bridge

    return {"cpu_us": cpu / n * 1e6, "wall_us": wall / n * 1e6, "properties": with_props, "tree": bridge.__file__}


def once(args: argparse.Namespace) -> dict[str, Any]:
    return asyncio.run(measure(args.url, args.messages, args.qos, args.protocol, args.burst))


def ab(args: argparse.Namespace) -> int:
    old = pathlib.Path(args.ab).resolve()
    if not (old / "bridge" / "sinks" / "mqtt.py").is_file():
        print(f"publish_cost: {old} has no bridge/sinks/mqtt.py", file=sys.stderr)
        return 2
    # (the file as a script, not -m: sys.path[0] is then benchmarks/, so PYTHONPATH picks `bridge`)
    cmd = [sys.executable, str(pathlib.Path(__file__).resolve()), "--messages", str(args.messages), "--qos",
           str(args.qos), "--protocol", args.protocol, "--burst", str(args.burst), "--url", args.url, "--json"]  # fmt: skip
    runs: dict[str, list[float]] = {"old": [], "new": []}
    print(subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())
    for r in range(args.rounds):
        for side, tree in (("old", old), ("new", ROOT)):
            env = {**os.environ, "PYTHONPATH": f"{tree}{os.pathsep}{ROOT}"}
            out = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, check=True).stdout
            got = json.loads(out.splitlines()[-1])
            assert got["tree"].startswith(str(tree)) and got["properties"], got  # (the tree meant, properties on)
            runs[side].append(got["cpu_us"])
            print(f"round {r + 1} {side}: {got['cpu_us']:.2f} us CPU/publish ({got['wall_us']:.2f} us wall)")
    o, n = statistics.median(runs["old"]), statistics.median(runs["new"])
    print(f"median: old {o:.2f}, new {n:.2f} us CPU per publish ({(n / o - 1) * 100:+.1f} %); "
          f"{args.messages} messages, QoS {args.qos}, MQTT {args.protocol}, burst {args.burst}")  # fmt: skip
    print(subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--messages", type=int, default=50_000)
    ap.add_argument("--qos", type=int, default=1, choices=(0, 1, 2))
    ap.add_argument("--protocol", default="5", choices=("5", "3.1.1"))
    ap.add_argument("--burst", type=int, default=16, help="estimates queued per event-loop iteration")
    ap.add_argument("--url", default="mqtt://127.0.0.1:1883")
    ap.add_argument("--ab", metavar="OLD_TREE")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.messages < 1 or args.burst < 1:
        print("publish_cost: --messages and --burst must be at least 1", file=sys.stderr)
        return 2
    if args.ab:
        return ab(args)
    got = once(args)
    print(json.dumps(got) if args.json else f"{got['cpu_us']:.2f} us CPU per publish ({got['wall_us']:.2f} us wall)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
