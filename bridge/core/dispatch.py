"""Routes decoded events to per-node pipelines; the one stage shared by live runs and replay.

The pipelines never raise on remote input (node.py). Should a bug make one raise all the same,
`feed` is the last resort: the exception is counted in that node's `internal_errors`, logged
(once per ERROR_LOG_INTERVAL_S per node, with the traceback the first time), and the node
starts a new timeline; the other nodes, and the caller's task, go on.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Sequence
from typing import Final

from protocol import Command, FrameError, Message, RawSample

from ..config import Config
from ..pipeline import Estimate, NodePipeline
from ..pipeline.calibration import CalibrationStore
from ..pipeline.node import smoother_share

log = logging.getLogger("accelbridge.dispatch")
ERROR_LOG_INTERVAL_S: Final = 60.0


class Dispatcher:
    def __init__(self, config: Config, *, store: CalibrationStore | None = None, kernel: bool | None = None) -> None:
        self.config = config
        self.kernel = kernel  # None: the compiled estimator when built (node.py)
        self.store = store if store is not None else CalibrationStore(config.state_dir)
        self.pipelines: dict[int, NodePipeline] = {}
        self.errors: Counter[str] = Counter()
        self.node_frames: Counter[tuple[str, int]] = Counter()  # (type, node) of every device frame
        self.commands = 0  # COMMAND frames from another host on the bus
        self._error_logged: dict[int, float] = {}  # node -> monotonic time of the last internal-error log

    @property
    def frames(self) -> Counter[str]:
        """Frames by type, derived at report time (the per-frame path counts once, by node)."""
        out: Counter[str] = Counter()
        for (kind, _), n in self.node_frames.items():
            out[kind] += n
        if self.commands:
            out["command"] = self.commands
        return out

    def pipeline(self, node: int) -> NodePipeline:
        """The node's pipeline, made from the config and the store when the node first speaks."""
        pipe = self.pipelines.get(node)
        if pipe is None:
            pipe = NodePipeline(node, config=self.config.pipeline, analog=self.config.analog(node), store=self.store,
                                kernel=self.kernel)  # fmt: skip
            self.add_pipeline(pipe)
        return pipe

    def add_pipeline(self, pipe: NodePipeline) -> None:
        """A pipeline made elsewhere, for its node: the evaluation gives its nodes calibrations it
        knows (the simulator's truth, a six-position fit of the same device) this way."""
        self.pipelines[pipe.node] = pipe
        share = smoother_share(self.config, len(self.pipelines))
        for p in self.pipelines.values():  # a new node: every node's share of smoother_total_mb
            p.set_smoother_budget(share)

    def feed(self, t: float, event: Message | FrameError) -> list[Estimate]:
        try:  # (free in CPython 3.11 until something raises)
            if type(event) is RawSample:  # most frames: straight to the pipeline's fast path
                node = event.node
                self.node_frames["RawSample", node] += 1
                pipe = self.pipelines.get(node)
                if pipe is not None:
                    out = pipe.on_raw_values(event.seq, event.x, event.y, event.z, t)
                    if out is not None:
                        return out
                    return pipe.on_message(event, t)
            if isinstance(event, FrameError):
                self.errors[event.kind.value] += 1
                return []
            if isinstance(event, Command):  # another host on the bus; not ours to act on
                self.commands += 1
                return []
            if type(event) is not RawSample:
                self.node_frames[type(event).__name__, event.node] += 1
            return self.pipeline(event.node).on_message(event, t)
        except Exception as exc:  # a bug in one node's pipeline must not stop the others: see the docstring
            self._internal_error(event, exc)
            return []

    def feed_samples(self, t: Sequence[float], node: Sequence[int], seq: Sequence[int], x: Sequence[int],
                     y: Sequence[int], z: Sequence[int]) -> list[Estimate]:  # fmt: skip
        """`feed` of each RAW_SAMPLE (given by its fields, in arrival order), the estimates of all
        of them in order: a RawSample is built only for a sample the node's fast path declines."""
        for nd, count in Counter(node).items():  # every frame is counted, as feed counts it
            self.node_frames["RawSample", nd] += count
        out: list[Estimate] = []
        fast = {nd: pipe.on_raw_values for nd, pipe in self.pipelines.items()}
        i, n = 0, len(t)
        while i < n:
            try:
                for i in range(i, n):  # noqa: B020  (it resumes after the frame the except took)
                    nd = node[i]
                    step = fast.get(nd)
                    got = None if step is None else step(seq[i], x[i], y[i], z[i], t[i])
                    if got is None:
                        got = self.feed(t[i], RawSample(nd, seq[i], x[i], y[i], z[i]))
                        self.node_frames["RawSample", nd] -= 1  # (feed counted it again)
                        pipe = self.pipelines.get(nd)  # (feed made it, or remade it after an error)
                        if pipe is not None:
                            fast[nd] = pipe.on_raw_values
                    if got:
                        out += got
                i = n
            except Exception as exc:  # as feed's guard: a bug in one node's pipeline must not stop the others
                self._internal_error(RawSample(node[i], seq[i], x[i], y[i], z[i]), exc)
                fast = {nd: pipe.on_raw_values for nd, pipe in self.pipelines.items()}
                i += 1
        return out

    def _internal_error(self, event: Message | FrameError, exc: Exception) -> None:
        node = getattr(event, "node", None)
        pipe = self.pipelines.get(node) if isinstance(node, int) else None
        if pipe is None or node is None:  # not in a pipeline: count it where the frame errors go
            self.errors["internal"] += 1
            log.error("internal error on %s: %s: %s", type(event).__name__, type(exc).__name__, exc)
            return
        pipe.counters.internal_errors += 1
        now = time.monotonic()
        last = self._error_logged.get(node)
        if last is None or now - last >= ERROR_LOG_INTERVAL_S:
            self._error_logged[node] = now
            log.error("node %d: internal error in its pipeline (%d so far), the node starts a new timeline: %s: %s",
                      node, pipe.counters.internal_errors, type(exc).__name__, exc,
                      exc_info=exc if last is None else None)  # fmt: skip
        try:
            pipe.restart()
        except Exception:  # the restart itself failed: a fresh pipeline, counters kept
            self.pipelines.pop(node, None)
            self.pipeline(node).counters = pipe.counters

    def drain(self) -> list[Estimate]:
        """At the end of an input: the smoothed estimates still being worked out, all of them."""
        return [est for pipe in self.pipelines.values() for est in pipe.drain_smoothing()]
