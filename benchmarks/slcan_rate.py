"""The slcan source's readers on a real pty, alternating in one run: an slcan adapter in another
process (tests/slcan_peer.py) writes a pre-rendered stream of `--frames` standard frames (8-byte
RawSamples of 16 nodes, as the simulator writes them) as fast as the pty takes it, and the source
in this process reads and decodes them into its lane while a task empties it. Figures for
docs/decisions/slcan-loop.md.

    python -m benchmarks.slcan_rate [--frames 30000] [--rounds 3] [--timestamps]

Variants: `loop` (bridge/sources/slcan_loop.py, the default reader), `notifier` (python-can's
slcanBus read by python-can's Notifier thread, bridge/sources/can.py: `options.reader =
"notifier"`), and `python-can` (python-can's slcanBus alone, `bus.recv` in a loop in this thread:
python-can's reader without the bridge); `loop-uvloop` (asked for with `--variants`) is the loop
reader on uvloop's loop. Per run, from the first frame to the last: frames/s, and
the CPU seconds of this process (every thread) per 10^6 frames; then the median per variant.
`--timestamps`: each line carries the adapter's 4-digit timestamp (`Z1`). The load average is
printed before and after: the pty writer shares the machine's cores with everything else.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import statistics
import time

from bridge.buffer import DropOldest
from bridge.config import SourceConfig
from bridge.sources import Item, make_source
from bridge.sources.slcan import send_line
from protocol import RawSample, encode_can
from tests.slcan_peer import peer

VARIANTS = ("loop", "notifier", "python-can")  # and "loop-uvloop": the loop reader on uvloop's loop


def stream(frames: int, timestamps: bool) -> bytes:
    lines = []
    for i in range(frames):
        line = send_line(*encode_can(RawSample(node=1 + i % 16, seq=i % 65536, x=500, y=510, z=620)))
        lines.append(line[:-1] + f"{i % 60000:04X}\r".encode() if timestamps else line)
    return b"".join(lines)


async def _source_once(reader: str, device: str, frames: int) -> tuple[float, float, int]:
    config = SourceConfig(type="can", name="bench", interface="slcan", channel=device, bitrate=500000,
                          options=(("reader", reader), ("sleep_after_open", 0)))  # fmt: skip
    out: DropOldest[Item] = DropOldest(32_768)  # the service's INPUT_BUFFER
    src = make_source(config, out)
    task = asyncio.create_task(src.run())
    try:
        async with asyncio.timeout(30):
            taken = len(await out.get_batch(4096))
        cpu0, wall0 = time.process_time(), time.monotonic()
        counted = taken
        while counted + out.dropped < frames:
            async with asyncio.timeout(10):  # (waits for frames without spinning: the CPU is the reader's)
                counted += len(await out.get_batch(4096))
            if src.counters["failures"]:
                raise RuntimeError(f"{reader}: the link failed: {src.last_error}")
        cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
        if out.dropped or src.counters["thread_dropped"]:
            print(f"  ({reader}: {out.dropped} dropped in the lane, {src.counters['thread_dropped']} in the thread)")
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
    return cpu, wall, frames - taken


def _python_can_once(device: str, frames: int) -> tuple[float, float, int]:
    import can

    bus = can.Bus(interface="slcan", channel=device, bitrate=500000, sleep_after_open=0)
    try:
        while bus.recv(5.0) is None:
            pass
        n, cpu0, wall0 = 1, time.process_time(), time.monotonic()
        while n < frames and bus.recv(5.0) is not None:
            n += 1
        return time.process_time() - cpu0, time.monotonic() - wall0, n - 1
    finally:
        bus.shutdown()


def once(variant: str, data: bytes, frames: int) -> tuple[float, float]:
    """(frames/s, CPU s per 10^6 frames) of one run."""
    with peer(data) as (_, device):
        if variant == "python-can":
            cpu, wall, n = _python_can_once(device, frames)
        else:
            factory = None
            if variant.endswith("-uvloop"):
                import uvloop

                factory, variant = uvloop.new_event_loop, variant.removesuffix("-uvloop")
            with asyncio.Runner(loop_factory=factory) as runner:
                cpu, wall, n = runner.run(_source_once(variant, device, frames))
    return n / wall, cpu * 1e6 / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30_000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--timestamps", action="store_true", help="lines carry the adapter's 4-digit timestamp")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    a = ap.parse_args()
    data = stream(a.frames, a.timestamps)
    variants = a.variants.split(",")
    print(f"load average before: {' '.join(f'{v:.2f}' for v in os.getloadavg())}", flush=True)
    results: dict[str, list[tuple[float, float]]] = {v: [] for v in variants}
    for i in range(a.rounds):
        for variant in variants:
            rate, cpu = once(variant, data, a.frames)
            results[variant].append((rate, cpu))
            print(f"round {i + 1} {variant:10} {rate:9,.0f} frames/s  CPU {cpu:6.2f} s per 10^6 frames", flush=True)
    print(f"load average after: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    print(f"\nmedians of {a.rounds} rounds, {a.frames:,} frames each{' with timestamps' if a.timestamps else ''}:")
    print("| reader | frames/s | CPU s per 10^6 frames |\n|---|---|---|")
    for variant, rows in results.items():
        print(f"| {variant} | {statistics.median(r for r, _ in rows):,.0f} | "
              f"{statistics.median(c for _, c in rows):.2f} |")  # fmt: skip


if __name__ == "__main__":
    main()
