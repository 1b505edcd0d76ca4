"""The socketcand source's two readers and the two event loops, end to end, alternating in one run:
benchmarks/run.py's section 5 (a simulated log played in real time over socketcand -> `accelbridge
run` -> Mosquitto -> mosquitto_sub) once per variant per round, the variants in turn, so that a
change in the machine's load falls on all of them alike. Figures for
docs/decisions/loop-native-links.md.

    python -m benchmarks.links [--boards 16] [--rate-hz 1000] [--seconds 12] [--rounds 3]

Variants: `notifier` (socketcand.py's python-can bus in python-can's Notifier thread, the reader
before the loop one), `loop` (socketcand_loop.py), each on asyncio's loop and, where uvloop is
installed, on uvloop's. Per run: the bridge's CPU seconds per wall second, the share of it on
threads other than the event loop, latency p50/p99 from the sample's timestamp to mosquitto_sub,
the 100 Hz slots delivered, and the drops (input/mqtt); then the median per variant.
"""

from __future__ import annotations

import argparse
import asyncio
import importlib.util
import pathlib
import re
import statistics
import tempfile
from typing import Any

from .run import _e2e


def _figures(row: dict[str, Any]) -> dict[str, float]:
    p50, p99 = (float(v) for v in row["latency p50/p99 ms"].split("/"))
    inp, mqtt = (int(v) for v in row["dropped (input/mqtt)"].split("/"))
    others = re.search(r"other threads \(Notifier\) (\d+) %", row["by thread"])
    return {"cpu %": float(row["bridge CPU"].rstrip(" %")), "other threads %": float(others[1]) if others else 0.0,
            "p50 ms": p50, "p99 ms": p99, "delivered %": float(row["delivered (of the 100 Hz slots)"].rstrip(" %")),
            "dropped": inp + mqtt}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--boards", type=int, default=16)
    ap.add_argument("--rate-hz", type=float, default=1000.0)
    ap.add_argument("--seconds", type=float, default=12.0)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--variants", default="", help="comma-separated reader/loop pairs (default: every one)")
    a = ap.parse_args()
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
