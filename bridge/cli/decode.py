"""`accelbridge decode FILE`: one JSON line per message on stdout, a summary on stderr."""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
from collections import Counter, defaultdict

from protocol import FrameError, Position, RawSample, SeqTracker, message_to_dict, type_name
from protocol.messages import Axis

from ..sources.logfiles import FORMATS, Frames


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("decode", help="print the messages in a CAN log or UART capture as JSON lines")
    p.add_argument("file", type=pathlib.Path)
    p.add_argument("--format", default="auto", choices=FORMATS, help="default: from the file suffix")
    p.add_argument("--errors", action="store_true", help="also print refused frames as JSON lines")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    per_type: Counter[str] = Counter()
    errors: Counter[str] = Counter()
    seqs: dict[int, SeqTracker] = defaultdict(SeqTracker)
    out = sys.stdout
    frames = Frames(args.file, args.format)
    for t, event in frames:
        if isinstance(event, FrameError):
            errors[event.kind.value] += 1
            if args.errors:
                line = {"type": "error", "kind": event.kind.value, "detail": event.detail, "raw": event.raw.hex()}
                out.write(json.dumps(line if t is None else {"t": t, **line}) + "\n")
            continue
        per_type[type_name(event)] += 1
        if isinstance(event, RawSample) or (isinstance(event, Position) and event.axis is Axis.X):
            seqs[event.node].observe(event.seq)
        record = message_to_dict(event)
        out.write(json.dumps(record if t is None else {"t": t, **record}) + "\n")
    summary: dict[str, object] = {
        "messages": dict(sorted(per_type.items())),
        "errors": dict(sorted(errors.items())),
        "seq_gaps": {str(n): s.missing for n, s in sorted(seqs.items())},
    }
    if frames.skipped:
        summary["skipped_lines"] = frames.skipped
    if frames.stop is not None:
        summary["stopped_early"] = frames.stop.reason
    print(json.dumps(summary), file=sys.stderr)
    return 0
