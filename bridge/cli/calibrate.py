"""`accelbridge calibrate --node N`: six-position calibration of a live node.

Put the board on each of its six faces in turn (any order) and hold it still; the command reads
the node's RAW samples from the configured sources (run it instead of the bridge, or beside it on
a shared CAN bus) and prints the fit. While nothing can be captured it says why, within a few
seconds and again every half minute: nothing from any source (with each source's last error),
only other nodes (a wrong `--node`), the node without a STATUS (it asks for one), not in raw mode,
or not streaming. The model, the fit and where the result is stored are
bridge/pipeline/six_position.py's docstring.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import pathlib
import sys
from collections import Counter
from typing import Any, Final

import numpy as np

from protocol import Command, FrameError, Mode, Opcode, RawSample, Status, StatusFlag

from .. import config as config_mod
from ..buffer import DropOldest
from ..core.logs import quiet
from ..errors import UsageError
from ..pipeline.calibration import CalibrationStore
from ..pipeline.six_position import FACE_NAMES, FaceCollector, cross_axis_pct
from ..sources import Item, Source, make_source
from ..state import settle

REPORT_S: Final = 3.0  # a reason why nothing is captured is said after this long without a face...
REPEAT_S: Final = 30.0  # ...and again this often while it stays the same


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("calibrate", help="six-position calibration of a node (offset and sensitivity per axis)")
    p.add_argument("--config", type=pathlib.Path, required=True, help="bridge config (sources, state_dir)")
    p.add_argument("--node", type=int, required=True)
    p.add_argument("--hold", type=float, default=1.0, help="seconds of rest needed on each face")
    p.add_argument("--timeout", type=float, default=300.0, help="give up after this many seconds")
    p.set_defaults(func=run)


class _Watch:
    """What has come in, to say why no face is being captured: nothing from any source (and why
    each is not connected), only frames that do not decode, other nodes only (a wrong --node), the
    node without a STATUS (asked for one), in a mode other than raw, or not streaming."""

    def __init__(self, node: int, sources: list[Source]) -> None:
        self.node = node
        self.sources = sources
        self.heard: Counter[int] = Counter()  # frames by node
        self.via: dict[str, Source] = {}  # sources the node was heard on
        self.status: Status | None = None
        self.samples = 0
        self.not_ours = 0  # frames that do not decode (another device on the bus, or corrupt)

    def feed(self, source_name: str, event: object) -> None:
        if isinstance(event, FrameError):
            self.not_ours += 1
            return
        node = getattr(event, "node", None)
        if node is None:
            return
        self.heard[node] += 1
        if node != self.node:
            return
        self.via.setdefault(source_name, next(s for s in self.sources if s.name == source_name))
        if isinstance(event, Status):
            self.status = event
        elif isinstance(event, RawSample):
            self.samples += 1

    def problem(self) -> str | None:
        node = self.node
        if not self.heard:
            states = "; ".join(f"{s.name} " + ("connected" if s.connected else "not connected"
                                               + (f": {s.last_error}" if s.last_error else "")) for s in self.sources)  # fmt: skip
            junk = sum(s.counters["malformed_lines"] for s in self.sources)
            if self.not_ours or junk:  # a bus with other traffic, or a link that is not the board's
                return (f"no protocol frame yet: {self.not_ours} frames that do not decode (another device's, "
                        f"or corrupt), {junk} lines that are not frames ({states})")  # fmt: skip
            return f"nothing received from any source yet ({states})"
        if node not in self.heard:
            others = ", ".join(str(n) for n in sorted(self.heard)[:10])
            return f"no frames from node {node}; heard from node(s) {others} (is --node right?)"
        if self.status is None:
            return f"node {node}: frames but no STATUS yet (asked it for one)"
        if self.status.mode != Mode.RAW:
            return (f"node {node} is in {self.status.mode.name.lower()} mode: calibration reads raw samples "
                    f"(send it SET_MODE raw)")  # fmt: skip
        if not self.samples or not self.status.flags & StatusFlag.STREAMING:
            return f"node {node}: no samples (not streaming; send it START)"
        return None

    async def ask_status(self) -> None:
        if self.node in self.heard and self.status is None:
            for source in self.via.values():
                with contextlib.suppress(Exception):  # not connected now: the next report asks again
                    await source.send(Command(self.node, Opcode.REQUEST_STATUS, 0))


async def _collect(cfg: config_mod.Config, args: argparse.Namespace) -> FaceCollector:
    quiet()
    buffer: DropOldest[Item] = DropOldest(100_000)
    sources = [make_source(s, buffer) for s in cfg.sources]
    collector = FaceCollector(cfg, args.node, args.hold)
    watch = _Watch(args.node, sources)
    print(f"calibrating node {args.node}: put it on each of its six faces and hold it still "
          f"for {args.hold:g} s ({', '.join(FACE_NAMES)})", file=sys.stderr, flush=True)  # fmt: skip
    loop = asyncio.get_running_loop()
    said, said_at = "", 0.0
    checked_at = loop.time()
    timed_out = False
    async with asyncio.TaskGroup() as tg:
        tasks = [tg.create_task(s.run(), name=f"source:{s.name}") for s in sources]
        try:
            async with asyncio.timeout(args.timeout):
                while len(collector.faces) < 6:
                    batch: list[Item] = []
                    with contextlib.suppress(TimeoutError):
                        async with asyncio.timeout(REPORT_S):
                            batch = await buffer.get_batch(4096)
                    for name, _, event in batch:
                        watch.feed(name, event)
                        face = collector.feed(event)
                        if face is not None:
                            missing = [f for f in FACE_NAMES if f not in collector.faces]
                            print(f"  face {face} captured ({len(collector.faces)}/6)"
                                  + (f"; still to do: {', '.join(missing)}" if missing else ""),
                                  file=sys.stderr, flush=True)  # fmt: skip
                    now = loop.time()
                    if now - checked_at >= REPORT_S:
                        checked_at = now
                        problem = watch.problem()
                        if problem is not None and (problem != said or now - said_at >= REPEAT_S):
                            print(f"  waiting: {problem}", file=sys.stderr, flush=True)
                            said_at = now
                        said = problem or ""
                        await watch.ask_status()
        except TimeoutError:
            timed_out = True
        finally:
            for task in tasks:
                task.cancel()
    if timed_out:
        missing = [f for f in FACE_NAMES if f not in collector.faces]
        problem = watch.problem()
        raise UsageError(f"timed out after {args.timeout:g} s; faces not captured: {', '.join(missing)}"
                         + (f"; {problem}" if problem else ""))  # fmt: skip
    return collector


def run(args: argparse.Namespace) -> int:
    cfg = config_mod.load(args.config)
    if not 1 <= args.node <= 127:
        raise UsageError("--node must be 1..127")
    if not cfg.sources:
        raise UsageError(f"{args.config}: no [[sources]] to read the node from")
    if not args.hold > 0 or not args.timeout > 0:
        raise UsageError("--hold and --timeout must be > 0")
    cfg = settle(cfg, lambda line: print(f"accelbridge calibrate: {line}", file=sys.stderr))
    collector = asyncio.run(_collect(cfg, args))
    cal = collector.fit()
    CalibrationStore(cfg.state_dir).save(args.node, cal, "six_position")
    nominal = np.array(cfg.analog(args.node).counts_per_g)
    out: dict[str, Any] = {"node": args.node, "zero_g_counts": [round(v, 3) for v in cal.zero_g_counts],
                           "counts_per_g": [round(v, 3) for v in cal.counts_per_g],
                           "sensitivity_vs_nominal_pct": [round(float(v), 2) for v in (np.array(cal.counts_per_g) / nominal - 1) * 100],
                           "cross_axis_pct": cross_axis_pct(cal),
                           "stored": str(cfg.state_dir / f"node-{args.node}.six_position.json")}  # fmt: skip
    print(json.dumps(out))
    return 0
