"""Replay: the live pipeline over a recorded log, as fast as it goes (`accelbridge replay FILE`,
bridge/cli/replay.py, is the command).

Deterministic: the same file and config give byte-identical output. Writes one JSON estimate
per line (filtered, and smoothed ones when a motion segment ends in a rest), then a summary
line on stderr.

A recording of the live bridge replays to its live estimates: the recording's sidecar
(`<file>.meta.jsonl`, bridge/sinks/recorder.py) holds every calibration the live pipelines loaded, in
order, and every accepted fix and host command with where in the node's stream it took effect;
replay loads those calibrations and applies those fixes and commands at the same frames. Without
a sidecar, `--config` supplies the six-position calibrations stored in its state directory (what
`accelbridge calibrate` wrote; the rest calibrations there are the live run's own output, newer
than what it started with, so they are not used). Nothing is ever written to the state directory.
"""

from __future__ import annotations

import json
import pathlib
from collections import deque
from dataclasses import dataclass, field
from typing import IO, Any, Protocol

import numpy as np

from protocol import Position, RawSample, Status, Velocity

from .. import config as config_mod
from ..errors import UsageError
from ..pipeline.calibration import Calibration, CalibrationStore, FixedStore, ReadOnlyStore, calibration_from_dict
from ..pipeline.estimate import JSON_LINES_BATCH, write_json_lines
from ..sinks.recorder import sidecar_path
from ..sources.candump import LogSkip
from ..sources.logfiles import Frames
from .dispatch import Dispatcher

#: how far a recorded frame time may be from the time a sidecar names (candump keeps microseconds)
MATCH_TOLERANCE_S = 5e-6
DEVICE_MESSAGES = (Status, RawSample, Position, Velocity)


class Progress(Protocol):
    """Told of the frames read, as they are, and of the end (the command's progress bar)."""

    def advance(self, frames: int) -> None: ...

    def close(self) -> None: ...


@dataclass
class Sidecar:
    """What a live run's sidecar says: loads per (node, kind), in order; fixes and commands per node."""

    loads: dict[tuple[int, str], list[Calibration | None]] = field(default_factory=dict)
    actions: dict[int, deque[dict[str, Any]]] = field(default_factory=dict)
    bad_lines: int = 0
    #: calibrations refused (calibration.calibration_problem), each with its reason: loaded as none
    refused: list[str] = field(default_factory=list)


def read_sidecar(path: pathlib.Path) -> Sidecar | None:
    """The sidecar beside a recording, or None when there is none. Bad lines are counted, skipped."""
    meta = sidecar_path(path)
    try:
        raw = meta.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise UsageError(f"{meta}: cannot read: {exc.strerror}") from None
    out = Sidecar()
    for line in raw.splitlines():
        try:
            rec = json.loads(line)
            if not isinstance(rec, dict):
                raise TypeError("not an object")
            event = rec["event"]
            if event == "calibration":
                try:
                    cal = None if rec["calibration"] is None else _checked(calibration_from_dict(rec["calibration"]))
                except ValueError as exc:  # none a sensor could have: the live store would refuse it too
                    out.refused.append(f"node {_node(rec)} {rec['kind']}: {exc}")
                    cal = None
                out.loads.setdefault((_node(rec), str(rec["kind"])), []).append(cal)
            elif event in ("fix", "command") and rec.get("after_t") is not None:
                # normalised here, so that nothing in a sidecar can fail mid-replay
                action = {"event": event, "node": _node(rec), "after_t": float(rec["after_t"]),
                          "after_n": int(rec["after_n"]), "name": str(rec.get("name", ""))}  # fmt: skip
                if event == "fix":
                    action["position"], action["sd"] = _triple(rec["position"]), _triple(rec["sd"])
                    if rec.get("widen") is not None:
                        action["widen"] = _triple(rec["widen"])
                if event == "fix" or rec.get("applied") is True:
                    out.actions.setdefault(action["node"], deque()).append(action)
        except (ValueError, KeyError, TypeError, OverflowError):
            out.bad_lines += 1
    return out


def _to_sink(sink: FrameSink, t: float, event: Any, estimates: list[Any], dispatcher: Dispatcher,
             last: dict[int, str]) -> None:  # fmt: skip
    if isinstance(event, RawSample):
        sink.on_raw(t, event)
    for est in estimates:
        sink.on_estimate(est)
    pipe = dispatcher.pipelines.get(event.node)
    if pipe is not None and last.get(event.node) != str(pipe.state):
        last[event.node] = str(pipe.state)
        sink.on_state(t, pipe.describe())


def _node(rec: dict[str, Any]) -> int:
    node = rec["node"]
    if not isinstance(node, int) or isinstance(node, bool):
        raise TypeError("node must be an integer")
    return node


def _triple(value: Any) -> list[float]:
    out = [float(v) for v in value]
    if len(out) != 3 or not all(np.isfinite(out)):
        raise ValueError("three finite numbers")
    return out


def _checked(cal: Calibration) -> Calibration:
    for name in ("zero_g_counts", "counts_per_g", "gravity_g", "noise_var_mps2"):
        _triple(getattr(cal, name))
    if not isinstance(cal.source, str) or len(cal.g_per_count) not in (0, 9) or \
            not isinstance(cal.oversample, int) or isinstance(cal.oversample, bool) or cal.oversample < 1:  # fmt: skip
        raise ValueError("not a calibration")
    if not all(np.isfinite([float(v) for v in cal.g_per_count])):
        raise ValueError("not a calibration")
    return cal


class FrameSink(Protocol):
    """Told of every estimate, raw sample and node state change (bridge/sinks/foxglove.py)."""

    def on_estimate(self, est: Any) -> None: ...

    def on_raw(self, t: float, sample: RawSample) -> None: ...

    def on_state(self, t: float, state: dict[str, Any]) -> None: ...


def replay(path: pathlib.Path, cfg: config_mod.Config, out: IO[bytes], fmt: str = "auto",
           progress: Progress | None = None, store: CalibrationStore | None = None,
           sink: FrameSink | None = None) -> dict[str, object]:  # fmt: skip
    """Feed every frame of `path` to a Dispatcher, estimates to `out` as JSON lines (and to
    `sink`, with the raw samples and each node's state when it changes); the summary."""
    sidecar = read_sidecar(path)
    if sidecar is not None:
        store = FixedStore(sidecar.loads, fallback=store)
    dispatcher = Dispatcher(cfg, store=store if store is not None else CalibrationStore(None))
    actions = sidecar.actions if sidecar is not None else {}
    node_t: dict[int, float] = {}
    node_same: dict[int, int] = {}
    sink_states: dict[int, str] = {}
    applied = late = 0
    written = 0
    bar = progress
    frames = Frames(path, fmt)
    if sink is None and not actions:
        written = _feed_blocks(frames, dispatcher, out, bar)
    else:  # frame by frame: the sink and the sidecar's actions are told of or matched to each one
        for t, event in frames:
            t = 0.0 if t is None else t
            pending = actions.get(event.node) if actions and isinstance(event, DEVICE_MESSAGES) else None
            while pending and t > pending[0]["after_t"] + MATCH_TOLERANCE_S:  # its frame is not in the file
                _apply(dispatcher, pending.popleft())
                late += 1
            estimates = dispatcher.feed(t, event)
            if estimates:
                write_json_lines(out, estimates)
                written += len(estimates)
            if sink is not None and isinstance(event, DEVICE_MESSAGES):
                _to_sink(sink, t, event, estimates, dispatcher, sink_states)
            if pending is not None:
                node = event.node  # type: ignore[union-attr]
                if node_t.get(node) == t:
                    node_same[node] += 1
                else:
                    node_t[node], node_same[node] = t, 1
                while pending and abs(t - pending[0]["after_t"]) <= MATCH_TOLERANCE_S and \
                        node_same[node] >= pending[0]["after_n"]:  # fmt: skip
                    _apply(dispatcher, pending.popleft())
                    applied += 1
            if bar is not None:
                bar.advance(1)
    estimates = dispatcher.drain()  # smoothing passes the log ended during (node.py: they run in slices)
    write_json_lines(out, estimates)
    written += len(estimates)
    if bar is not None:
        bar.close()
    summary: dict[str, object] = {
        "estimates": written,
        "frames": dict(dispatcher.frames),
        "errors": dict(dispatcher.errors),
        "nodes": {str(n): p.describe()["counters"] for n, p in sorted(dispatcher.pipelines.items())},
    }
    if sidecar is not None:
        side: dict[str, object] = {"applied": applied, "late": late, "not_reached": sum(map(len, actions.values())),
                                   "bad_lines": sidecar.bad_lines}  # fmt: skip
        if sidecar.refused:
            side["refused_calibrations"] = sidecar.refused
        summary["sidecar"] = side
    if frames.skipped:
        summary["skipped_lines"] = frames.skipped
    if frames.stop is not None:
        summary["stopped_early"] = frames.stop.reason
    return summary


def _feed_blocks(frames: Frames, dispatcher: Dispatcher, out: IO[bytes], bar: Progress | None) -> int:
    """Every frame to the dispatcher a block at a time, its estimates written at once; how many.
    A block's RAW_SAMPLEs between its other events go in as runs (Dispatcher.feed_samples)."""
    written = 0
    for block in frames.blocks():
        estimates: list[Any] = []
        t, others, end = block.t, block.others, len(block)
        start = 0
        for at in [*sorted(others), end]:
            if at > start:  # a run of RAW_SAMPLEs (never a time of None: only a LogSkip has none)
                run = slice(start, at)
                estimates += dispatcher.feed_samples(t[run], block.node[run], block.seq[run], block.x[run],  # type: ignore[arg-type]
                                                     block.y[run], block.z[run])  # fmt: skip
            if at < end:
                event = others[at]
                if not isinstance(event, LogSkip):
                    when = t[at]
                    estimates += dispatcher.feed(0.0 if when is None else when, event)
            start = at + 1
            if len(estimates) >= JSON_LINES_BATCH:  # written as they come: a block's would hold 20 MB
                write_json_lines(out, estimates)
                written += len(estimates)
                estimates = []
        write_json_lines(out, estimates)
        written += len(estimates)
        if bar is not None:
            bar.advance(end - block.skips)
    return written


def _apply(dispatcher: Dispatcher, action: dict[str, Any]) -> None:
    pipe = dispatcher.pipelines.get(int(action["node"]))
    if pipe is None:
        return
    if action["event"] == "fix":
        if "widen" in action:
            pipe.widen_position(np.array(action["widen"], float))
        pipe.apply_fix(np.array(action["position"], float), np.array(action["sd"], float))
    elif action.get("name") == "recalibrate":
        pipe.recalibrate()


class SixPositionOnly(ReadOnlyStore):
    """A state directory's six-position calibrations only (the rest calibrations there are a live
    run's own output, newer than what it started with)."""

    def _load(self, node: int, kind: str) -> Calibration | None:
        return super()._load(node, kind) if kind == "six_position" else None
