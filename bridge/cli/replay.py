"""`accelbridge replay FILE`: the live pipeline over a recorded log (bridge/core/replay.py), as fast
as it goes; estimates as JSON lines on stdout or --out, the summary as one JSON line on stderr."""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

from .. import config as config_mod
from ..core.replay import SixPositionOnly, replay
from ..errors import UsageError
from ..sources.logfiles import FORMATS
from ..state import settle


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("replay", help="run the pipeline over a CAN log or UART capture, write estimates as JSONL")
    p.add_argument("file", type=pathlib.Path)
    p.add_argument("--config", type=pathlib.Path, help="bridge config (pipeline and node settings)")
    p.add_argument("--format", default="auto", choices=FORMATS)
    p.add_argument("--out", type=pathlib.Path, help="JSONL output (default stdout)")
    p.add_argument(
        "--mcap", type=pathlib.Path, help="also write the Foxglove channels to this MCAP file (docs/foxglove.md)"
    )
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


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

    def advance(self, frames: int) -> None:
        before, self._n = self._n, self._n + frames
        if self._n // self.EVERY != before // self.EVERY:
            # frames are small and even in size: count them against a size estimate
            self._progress.update(self._task, completed=min(99.0, self._n * 24 * 100 / self._size))

    def close(self) -> None:
        self._progress.update(self._task, completed=100)
        self._progress.stop()


def run(args: argparse.Namespace) -> int:
    cfg = config_mod.load(args.config) if args.config else config_mod.parse({})
    # the config's six-position calibrations (only with --config: a replay must not pick up the
    # user's bridge state by accident); read where they are, never moved by a replay
    if args.config:
        cfg = settle(cfg, lambda line: print(f"accelbridge replay: {line}", file=sys.stderr), move=False)
    store = SixPositionOnly(cfg.state_dir) if args.config else None
    sink = None
    if args.mcap is not None:
        from ..sinks.foxglove import FoxgloveSink

        if args.mcap.suffix.lower() != ".mcap":
            raise UsageError(f"--mcap {args.mcap}: must end in .mcap")
        sink = FoxgloveSink()
        sink.record(args.mcap)
    progress = _Progress(args.file) if not args.no_progress and sys.stderr.isatty() else None
    try:
        if args.out is None:
            summary = replay(args.file, cfg, sys.stdout.buffer, args.format, progress, store, sink)
        else:
            try:
                fh = args.out.open("wb")
            except OSError as exc:
                raise UsageError(f"--out {args.out}: {exc.strerror}") from exc
            with fh:
                summary = replay(args.file, cfg, fh, args.format, progress, store, sink)
    finally:
        if sink is not None:
            sink.close()
    print(json.dumps(summary), file=sys.stderr)
    return 0
