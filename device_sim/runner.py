"""Runs boards over a link: paced in real time or as fast as possible, with truth written beside;
or plays a recorded log over a link (`play`), or boards simulated beforehand (`precompute`, then
`play_rendered` or `play`: the frames a live run sends, for a load that costs the simulator little
CPU while it runs).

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

from protocol import FrameError, RawSample, decode_can_message

from .board import SimBoard, TruthRow
from .transports import Frame, Link, Rendered

REALTIME_TICK_S: Final = 0.002
FAST_STEP_S: Final = 0.05  # simulated seconds per batch when running as fast as possible
#: In real time, at most this much board time is simulated per batch: a simulator slower than real
#: time falls behind (`behind_s`) in batches this size, between which the event loop serves its
#: clients (handshakes, commands), instead of in one batch that grows until it blocks for seconds.
REALTIME_STEP_MAX_S: Final = 0.05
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
    behind_s: float = 0.0  # real time: the most the board time lagged the wall clock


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
    for board in boards:
        board.keep_truth = truth is not None  # rows nobody writes are not made
    base = loop.time()
    sim_t = 0.0
    while sim_t < duration_s and not (stop is not None and stop.is_set()):
        if realtime:
            wall = loop.time() - base
            sim_t = min(duration_s, wall, sim_t + REALTIME_STEP_MAX_S)
            result.behind_s = max(result.behind_s, wall - sim_t)
        else:
            sim_t = min(duration_s, sim_t + FAST_STEP_S)
        while not link.commands.empty():
            cmd = link.commands.get_nowait()
            result.commands += 1
            for board in boards:
                board.handle(cmd, sim_t)
        frames: list[tuple[float, Any]] = []
        for board in boards:
            before = board.samples_sent
            out = board.advance(sim_t)
            frames += out
            result.frames[board.node] += len(out)
            result.samples[board.node] += board.samples_sent - before
            if truth is not None:
                truth.write(board.truth, epoch)
            board.truth.clear()  # the runner owns truth rows from here: memory stays flat
        frames.sort(key=lambda item: item[0])
        if frames:
            await link.send([(epoch + t, m) for t, m in frames])
        behind = realtime and loop.time() - base > sim_t + REALTIME_TICK_S
        await asyncio.sleep(REALTIME_TICK_S if realtime and not behind else 0)
    result.sim_seconds = sim_t
    return result


def load_log(path: pathlib.Path) -> tuple[list[tuple[float, Any]], Counter[str]]:
    """A recorded CAN log (candump .log, .asc, .blf: python-can's LogReader) as protocol frames,
    with the count of frames that are not protocol messages (skipped)."""
    import can

    frames: list[tuple[float, Any]] = []
    skipped: Counter[str] = Counter()
    for msg in can.LogReader(str(path)):
        event = decode_can_message(msg)
        if isinstance(event, FrameError):
            skipped[event.kind.value] += 1
        else:
            frames.append((msg.timestamp, event))
    frames.sort(key=lambda item: item[0])
    return frames, skipped


class _Collected(Link):
    kind = "memory"

    def __init__(self) -> None:
        super().__init__()
        self.frames: list[Frame] = []

    async def start(self) -> dict[str, Any]:
        return {}

    async def send(self, frames: list[Frame]) -> None:
        self.frames += frames


async def precompute(boards: list[SimBoard], *, duration_s: float) -> list[Frame]:
    """Every frame `boards` send in `duration_s` of board time, simulated as fast as possible
    (times from 0, in order): the frames of a live run that obeys no command."""
    link = _Collected()
    await run_boards(boards, link, duration_s=duration_s, realtime=False, epoch=0.0)
    return link.frames


async def play(frames: list[tuple[float, Any]], link: Link, *, realtime: bool,
               stop: asyncio.Event | None = None) -> RunResult:  # fmt: skip
    """Send recorded frames over `link` with their original spacing (realtime) or at once,
    re-stamped from now: what canplayer does for a bus, for any of the simulator's links.
    Commands that arrive are counted and not obeyed (a recording cannot change)."""
    loop = asyncio.get_running_loop()
    link.lossless = not realtime
    result = RunResult()
    if not frames:
        return result
    t_first = frames[0][0]
    epoch = time.time() if realtime else DEFAULT_EPOCH
    base = loop.time()
    i = 0
    played_s = 0.0
    while i < len(frames) and not (stop is not None and stop.is_set()):
        played_s = loop.time() - base if realtime else played_s + FAST_STEP_S
        until = t_first + played_s
        j = i
        while j < len(frames) and frames[j][0] <= until:
            j += 1
        batch = [(epoch + t - t_first, m) for t, m in frames[i:j]]
        for _, m in batch:
            result.frames[m.node] += 1
            if isinstance(m, RawSample):
                result.samples[m.node] += 1
        while not link.commands.empty():
            link.commands.get_nowait()
            result.commands += 1
        if batch:
            await link.send(batch)
        i = j
        result.sim_seconds = played_s
        await asyncio.sleep(REALTIME_TICK_S if realtime else 0)
    return result


async def play_rendered(rendered: Rendered, link: Link, *, stop: asyncio.Event | None = None) -> RunResult:
    """`play` in real time of frames rendered beforehand (`link.render(frames)`): each batch is a
    slice of the rendering, which is all this keeps of the frames."""
    loop = asyncio.get_running_loop()
    link.lossless = False
    result = RunResult()
    n = len(rendered.t_s)
    epoch = time.time()
    base = loop.time()
    rendered.restamp(epoch)
    i = 0
    while i < n and not (stop is not None and stop.is_set()):
        played_s = loop.time() - base
        j = rendered.upto(played_s)
        while not link.commands.empty():
            link.commands.get_nowait()
            result.commands += 1
        if j > i:
            await link.send_rendered(rendered.span(i, j))
        i = j
        result.sim_seconds = played_s
        await asyncio.sleep(REALTIME_TICK_S)
    for counts, mask in ((result.frames, slice(None)), (result.samples, rendered.is_sample[:i])):
        nodes, sent = np.unique(rendered.nodes[:i][mask], return_counts=True)
        counts.update({int(k): int(v) for k, v in zip(nodes, sent, strict=True)})
    return result
