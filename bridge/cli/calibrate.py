"""`accelbridge calibrate --node N`: six-position calibration of a live node.

Put the board on each of its six faces in turn (any order) and hold it still; the command reads
the node's RAW samples from the configured sources (run it instead of the bridge, or beside it on
a shared CAN bus) and prints the fit. The model, the fit and where the result is stored are
bridge/pipeline/six_position.py's docstring.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import pathlib
import sys
from typing import Any

import numpy as np

from .. import config as config_mod
from ..buffer import DropOldest
from ..core.logs import quiet
from ..errors import UsageError
from ..pipeline.calibration import CalibrationStore
from ..pipeline.six_position import FACE_NAMES, FaceCollector, cross_axis_pct
from ..sources import Item, make_source
from ..state import settle


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("calibrate", help="six-position calibration of a node (offset and sensitivity per axis)")
    p.add_argument("--config", type=pathlib.Path, required=True, help="bridge config (sources, state_dir)")
    p.add_argument("--node", type=int, required=True)
    p.add_argument("--hold", type=float, default=1.0, help="seconds of rest needed on each face")
    p.add_argument("--timeout", type=float, default=300.0, help="give up after this many seconds")
    p.set_defaults(func=run)


async def _collect(cfg: config_mod.Config, args: argparse.Namespace) -> FaceCollector:
    quiet()
    buffer: DropOldest[Item] = DropOldest(100_000)
    sources = [make_source(s, buffer) for s in cfg.sources]
    collector = FaceCollector(cfg, args.node, args.hold)
    print(f"calibrating node {args.node}: put it on each of its six faces and hold it still "
          f"for {args.hold:g} s ({', '.join(FACE_NAMES)})", file=sys.stderr, flush=True)  # fmt: skip
    timed_out = False
    async with asyncio.TaskGroup() as tg:
        tasks = [tg.create_task(s.run(), name=f"source:{s.name}") for s in sources]
        try:
            async with asyncio.timeout(args.timeout):
                while len(collector.faces) < 6:
                    for _, _, event in await buffer.get_batch(4096):
                        face = collector.feed(event)
                        if face is not None:
                            missing = [f for f in FACE_NAMES if f not in collector.faces]
                            print(f"  face {face} captured ({len(collector.faces)}/6)"
                                  + (f"; still to do: {', '.join(missing)}" if missing else ""),
                                  file=sys.stderr, flush=True)  # fmt: skip
        except TimeoutError:
            timed_out = True
        finally:
            for task in tasks:
                task.cancel()
    if timed_out:
        missing = [f for f in FACE_NAMES if f not in collector.faces]
        raise UsageError(f"timed out after {args.timeout:g} s; faces not captured: {', '.join(missing)}")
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
