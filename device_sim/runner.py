"""Runs boards over a link: paced in real time or as fast as possible, with truth written beside.

Truth files (one row per sample sent, in the calibration frame, see scenarios.py):
- CSV: `node,seq,sample,t,px,py,pz,vx,vy,vz,ax,ay,az` (t in the same epoch seconds as the
  frames' timestamps; sample counts from 0 without wrapping; metres, m/s, m/s^2).
- NPZ: the same columns as arrays of those names.
"""

from __future__ import annotations

import asyncio
import csv
import pathlib
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np

from .board import SimBoard, TruthRow
from .transports import Link

REALTIME_TICK_S: Final = 0.002
FAST_STEP_S: Final = 0.05  # simulated seconds per batch when running as fast as possible
DEFAULT_EPOCH: Final = 1_700_000_000.0  # fast runs are stamped from here: reproducible files

TRUTH_COLUMNS: Final = ("node", "seq", "sample", "t", "px", "py", "pz", "vx", "vy", "vz", "ax", "ay", "az")


class TruthWriter:
    def __init__(self, path: pathlib.Path) -> None:
        self.path = path
        self._npz = path.suffix.lower() == ".npz"
        self._rows: list[list[float]] = []
        self._samples: Counter[int] = Counter()
        self._fh = None if self._npz else path.open("w", newline="")
        self._csv = None if self._fh is None else csv.writer(self._fh)
        if self._csv is not None:
            self._csv.writerow(TRUTH_COLUMNS)

    def write(self, rows: list[TruthRow], epoch: float) -> None:
        for r in rows:
            sample = self._samples[r.node]
            self._samples[r.node] += 1
            values = [r.node, r.seq, sample, epoch + r.t, *r.position, *r.velocity, *r.acceleration]
            if self._csv is not None:
                self._csv.writerow([*values[:3], f"{values[3]:.6f}", *(f"{v:.9g}" for v in values[4:])])
            else:
                self._rows.append(values)

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
        elif self._npz:
            arr = np.array(self._rows, dtype=float).reshape(-1, len(TRUTH_COLUMNS))
            cols = {name: arr[:, i] for i, name in enumerate(TRUTH_COLUMNS)}
            for name in ("node", "seq", "sample"):
                cols[name] = cols[name].astype(np.int64)
            np.savez(self.path, **cols)  # type: ignore[arg-type]


@dataclass
class RunResult:
    frames: Counter[int] = field(default_factory=Counter)
    samples: Counter[int] = field(default_factory=Counter)
    commands: int = 0
    sim_seconds: float = 0.0


async def run_boards(
    boards: list[SimBoard],
    link: Link,
    *,
    duration_s: float,
    realtime: bool,
    epoch: float | None = None,
    truth: TruthWriter | None = None,
    stop: asyncio.Event | None = None,
) -> RunResult:
    """Drive `boards` over an already started `link` until `duration_s` of board time or `stop`."""
    loop = asyncio.get_running_loop()
    link.lossless = not realtime
    if epoch is None:
        epoch = time.time() if realtime else DEFAULT_EPOCH
    result = RunResult()
    base = loop.time()
    sim_t = 0.0
    while sim_t < duration_s and not (stop is not None and stop.is_set()):
        sim_t = min(duration_s, loop.time() - base if realtime else sim_t + FAST_STEP_S)
        while not link.commands.empty():
            cmd = link.commands.get_nowait()
            result.commands += 1
            for board in boards:
                board.handle(cmd, sim_t)
        frames: list[tuple[float, Any]] = []
        for board in boards:
            before = len(board.truth)
            out = board.advance(sim_t)
            frames += out
            result.frames[board.node] += len(out)
            result.samples[board.node] += len(board.truth) - before
            if truth is not None:
                truth.write(board.truth[before:], epoch)
            board.truth.clear()  # the runner owns truth rows from here: memory stays flat
        frames.sort(key=lambda item: item[0])
        if frames:
            await link.send([(epoch + t, m) for t, m in frames])
        await asyncio.sleep(REALTIME_TICK_S if realtime else 0)
    result.sim_seconds = sim_t
    return result
