"""The socketcand source's two readers and the two event loops, end to end, alternating in one run:
benchmarks/run.py's section 5 (a simulated log played in real time over socketcand -> `accelbridge
run` -> Mosquitto -> mosquitto_sub) once per variant per round, the variants in turn, so that a
change in the machine's load falls on all of them alike. Figures for
docs/decisions/loop-native-links.md.

    python -m benchmarks.links [--boards 16] [--rate-hz 1000] [--seconds 12] [--rounds 3]
    python -m benchmarks.links --link-only [--frames 200000] [--rounds 3]
    python -m benchmarks.links --slcan [--rounds 3]

Variants: `notifier` (socketcand.py's python-can bus in python-can's Notifier thread, the reader
before the loop one), `loop` (socketcand_loop.py), each on asyncio's loop and, where uvloop is
installed, on uvloop's. Per run: the bridge's CPU seconds per wall second, the share of it on
threads other than the event loop, latency p50/p99 from the sample's timestamp to mosquitto_sub,
the 100 Hz slots delivered, and the drops (input/mqtt); then the median per variant.

`--link-only`: the source alone, in this process: a socketcand server in a thread sends a
pre-rendered stream of `--frames` frames as fast as TCP takes it, the source reads and decodes it
into its lane, a task empties the lane; CPU seconds (every thread of the process) and wall
seconds per million frames, from the first frame to the last in the lane.

`--slcan`: python-can's slcan interface on the simulator's pty, 8 boards at 1 kHz as fast as the
simulator goes (`sim --fast`), `bus.recv` in this thread for 8 s: frames/s and CPU per frame
(benchmarks/slcan_rate.py compares it with the loop reader on a pre-rendered stream).
"""

from __future__ import annotations

import argparse
import asyncio
import importlib.util
import math
import pathlib
import re
import statistics
import tempfile
import time
from typing import Any

from bridge.buffer import DropOldest
from bridge.config import SourceConfig
from bridge.sources import Item, make_source
from device_sim.transports import socketcand_frame
from protocol import RawSample, encode_can
from tests.support import ThreadedSocketcandPeer

from .run import _e2e


def _figures(row: dict[str, Any]) -> dict[str, float]:
    """A run's figures; latency NaN when nothing was delivered in the steady window."""
    latency = row["latency p50/p99 ms"]
    p50, p99 = (float(v) for v in latency.split("/")) if latency != "-" else (math.nan, math.nan)
    inp, mqtt = (int(v) for v in row["dropped (input/mqtt)"].split("/"))
    others = re.search(r"other threads \(Notifier\) (\d+) %", row["by thread"])
    return {"cpu %": float(row["bridge CPU"].rstrip(" %")), "other threads %": float(others[1]) if others else 0.0,
            "p50 ms": p50, "p99 ms": p99, "delivered %": float(row["delivered (of the 100 Hz slots)"].rstrip(" %")),
            "dropped": inp + mqtt}  # fmt: skip


async def _link_once(reader: str, stream: bytes, frames: int) -> tuple[float, float]:
    server = ThreadedSocketcandPeer(stream)
    config = SourceConfig(type="can", name="bench", interface="socketcand", channel="vcan0",
                          options=(("host", "127.0.0.1"), ("port", server.port), ("reader", reader)))  # fmt: skip
    out: DropOldest[Item] = DropOldest(32_768)  # the service's INPUT_BUFFER
    src = make_source(config, out)
    task = asyncio.create_task(src.run())
    try:
        while not src.connected:
            await asyncio.sleep(0.01)
        taken = 0
        cpu0, wall0 = time.process_time(), time.monotonic()
        server.go.set()
        while taken + out.dropped < frames:
            taken += len(out.take(4096))
            await asyncio.sleep(0)
        cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
        if out.dropped or src.counters["thread_dropped"]:
            print(f"  ({reader}: {out.dropped} dropped in the lane, {src.counters['thread_dropped']} in the thread)")
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
    return cpu * 1e6 / frames, wall * 1e6 / frames


def link_only(frames: int, rounds: int) -> None:
    stream = "".join(socketcand_frame(1.0 + i / 1e4, *encode_can(RawSample(node=1 + i % 16, seq=i % 65536, x=500,
                                                                               y=510, z=620)))
                     for i in range(frames)).encode()  # fmt: skip
    loops: list[Any] = [("asyncio", None)]
    if importlib.util.find_spec("uvloop"):
        import uvloop

        loops.append(("uvloop", uvloop.new_event_loop))
    results: dict[tuple[str, str], list[tuple[float, float]]] = {}
    for i in range(rounds):
        for loop_name, factory in loops:
            for reader in ("notifier", "loop"):
                with asyncio.Runner(loop_factory=factory) as runner:
                    cpu, wall = runner.run(_link_once(reader, stream, frames))
                results.setdefault((reader, loop_name), []).append((cpu, wall))
                print(f"round {i + 1} {reader:8} {loop_name:7} CPU {cpu:.2f} s, wall {wall:.2f} s per 10^6 frames",
                      flush=True)  # fmt: skip
    print(f"\nmedians of {rounds} rounds, {frames:,} frames each (seconds per 10^6 frames):")
    print("| reader | loop | CPU s | wall s |\n|---|---|---|---|")
    for (reader, loop_name), rows in results.items():
        print(f"| {reader} | {loop_name} | {statistics.median(c for c, _ in rows):.2f} | "
              f"{statistics.median(w for _, w in rows):.2f} |")  # fmt: skip


def slcan_python_can(rounds: int) -> None:
    import can

    from tests.support import Proc

    for i in range(rounds):
        with tempfile.TemporaryDirectory() as tmp:
            sim = Proc("sim", "--transport", "slcan", *[a for n in range(1, 9) for a in ("--node", str(n))],
                       "--period-us", "1000", "--fast", "--duration", "600",
                       stderr=pathlib.Path(tmp) / "sim.err")  # fmt: skip
            try:
                bus = can.Bus(interface="slcan", channel=sim.event("ready")["device"], bitrate=500000)
                try:
                    for _ in range(200):  # opened, streaming
                        bus.recv(0.5)
                    n, cpu0, wall0 = 0, time.process_time(), time.monotonic()
                    while time.monotonic() - wall0 < 8:
                        n += bus.recv(0.5) is not None
                    cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
                finally:
                    bus.shutdown()
            finally:
                sim.stop()
        print(f"round {i + 1} python-can slcan: {n / wall:,.0f} frames/s, {cpu * 1e6 / max(n, 1):.0f} us CPU per "
              f"frame, {cpu / wall:.2f} of a core", flush=True)  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--boards", type=int, default=16)
    ap.add_argument("--rate-hz", type=float, default=1000.0)
    ap.add_argument("--seconds", type=float, default=12.0)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--variants", default="", help="comma-separated reader/loop pairs (default: every one)")
    ap.add_argument("--link-only", action="store_true", help="the source alone, in this process")
    ap.add_argument("--frames", type=int, default=200_000)
    ap.add_argument("--slcan", action="store_true", help="python-can's slcan reader on the simulator's pty")
    a = ap.parse_args()
    if a.slcan:
        slcan_python_can(a.rounds)
        return
    if a.link_only:
        link_only(a.frames, a.rounds)
        return
    loops = ["asyncio", "uvloop"] if importlib.util.find_spec("uvloop") else ["asyncio"]
    variants = [(r, lp) for lp in loops for r in ("notifier", "loop")]
    if a.variants:
        variants = [tuple(v.split("/")) for v in a.variants.split(",")]  # type: ignore[misc]
    runs: dict[tuple[str, str], list[dict[str, float]]] = {v: [] for v in variants}
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="accelbridge-links-"))
    period_us = round(1e6 / a.rate_hz)
    for i in range(a.rounds):
        for reader, loop in variants:
            d = tmp / f"{i}-{reader}-{loop}"
            d.mkdir()
            row = asyncio.run(_e2e(a.boards, period_us, a.seconds, d, reader=reader, event_loop=loop))
            runs[reader, loop].append(f := _figures(row))
            print(f"round {i + 1} {reader:8} {loop:7} " + "  ".join(f"{k} {v:g}" for k, v in f.items()), flush=True)
    print(f"\nmedians of {a.rounds} rounds, {a.boards} boards x {a.rate_hz:g} Hz, {a.seconds:g} s each:")
    keys = list(next(iter(runs.values()))[0])
    print("| reader | loop | " + " | ".join(keys) + " |")
    print("|---|---|" + "---|" * len(keys))
    for (reader, loop), rows in runs.items():
        print(f"| {reader} | {loop} | " + " | ".join(f"{statistics.median(r[k] for r in rows):g}" for k in keys) + " |")


if __name__ == "__main__":
    main()
