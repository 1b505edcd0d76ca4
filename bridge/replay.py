"""`accelbridge replay FILE`: the live pipeline over a recorded log, as fast as it goes.

Deterministic: the same file and config give byte-identical output. Writes one JSON estimate
per line (filtered, and smoothed ones when a motion segment ends in a rest), then a summary
line on stderr. Calibrations are neither read from nor written to the state directory, so a
replay never depends on, or changes, what a live bridge stored.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
from typing import IO

from . import config as config_mod
from .dispatch import Dispatcher
from .errors import UsageError
from .logfiles import FORMATS, LogStop, read_frames
from .pipeline.calibration import CalibrationStore


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("replay", help="run the pipeline over a CAN log or UART capture, write estimates as JSONL")
    p.add_argument("file", type=pathlib.Path)
    p.add_argument("--config", type=pathlib.Path, help="bridge config (pipeline and node settings)")
    p.add_argument("--format", default="auto", choices=FORMATS)
    p.add_argument("--out", type=pathlib.Path, help="JSONL output (default stdout)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


def replay(path: pathlib.Path, cfg: config_mod.Config, out: IO[bytes], fmt: str = "auto",
           progress: bool = False) -> dict[str, object]:  # fmt: skip
    dispatcher = Dispatcher(cfg, store=CalibrationStore(None))
    stop: LogStop | None = None
    written = 0
    bar = _Progress(path) if progress else None
    for t, event in read_frames(path, fmt):
        if isinstance(event, LogStop):
            stop = event
            break
        estimates = dispatcher.feed(0.0 if t is None else t, event)
        if estimates:
            out.write(b"".join(e.to_json() + b"\n" for e in estimates))
            written += len(estimates)
        if bar is not None:
            bar.tick()
    estimates = dispatcher.drain()  # smoothing passes the log ended during (node.py: they run in slices)
    out.write(b"".join(e.to_json() + b"\n" for e in estimates))
    written += len(estimates)
    if bar is not None:
        bar.close()
    summary: dict[str, object] = {
        "estimates": written,
        "frames": dict(dispatcher.frames),
        "errors": dict(dispatcher.errors),
        "nodes": {str(n): p.describe()["counters"] for n, p in sorted(dispatcher.pipelines.items())},
    }
    if stop is not None:
        summary["stopped_early"] = stop.reason
    return summary


class _Progress:
    """A rich progress bar by file position, refreshed every few thousand frames."""

    EVERY = 4096

    def __init__(self, path: pathlib.Path) -> None:
        from rich.progress import Progress

        self._size = max(1, path.stat().st_size)
        self._progress = Progress(transient=True)
        self._task = self._progress.add_task(f"replay {path.name}", total=100)
        self._progress.start()
        self._n = 0

    def tick(self) -> None:
        self._n += 1
        if self._n % self.EVERY == 0:
            # frames are small and even in size: count them against a size estimate
            self._progress.update(self._task, completed=min(99.0, self._n * 24 * 100 / self._size))

    def close(self) -> None:
        self._progress.update(self._task, completed=100)
        self._progress.stop()


def run(args: argparse.Namespace) -> int:
    cfg = config_mod.load(args.config) if args.config else config_mod.parse({})
    progress = not args.no_progress and sys.stderr.isatty()
    if args.out is None:
        summary = replay(args.file, cfg, sys.stdout.buffer, args.format, progress)
    else:
        try:
            fh = args.out.open("wb")
        except OSError as exc:
            raise UsageError(f"--out {args.out}: {exc.strerror}") from exc
        with fh:
            summary = replay(args.file, cfg, fh, args.format, progress)
    print(json.dumps(summary), file=sys.stderr)
    return 0
