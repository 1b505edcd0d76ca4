"""Routes decoded events to per-node pipelines; the one stage shared by live runs and replay."""

from __future__ import annotations

from collections import Counter

from protocol import Command, FrameError, Message, RawSample

from .config import Config
from .pipeline import Estimate, NodePipeline
from .pipeline.calibration import Calibration, CalibrationStore
from .pipeline.node import smoother_share


class Dispatcher:
    def __init__(self, config: Config, *, store: CalibrationStore | None = None,
                 presets: dict[int, Calibration] | None = None, kernel: bool | None = None,
                 six_positions: dict[int, Calibration] | None = None) -> None:  # fmt: skip
        self.config = config
        self.six_positions = six_positions or {}  # given from outside (the evaluation); else from the store
        self.kernel = kernel  # None: the compiled estimator when built (node.py)
        self.presets = presets or {}
        self.store = store if store is not None else CalibrationStore(config.state_dir)
        self.pipelines: dict[int, NodePipeline] = {}
        self.errors: Counter[str] = Counter()
        self.node_frames: Counter[tuple[str, int]] = Counter()  # (type, node) of every device frame
        self.commands = 0  # COMMAND frames from another host on the bus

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
        pipe = self.pipelines.get(node)
        if pipe is None:
            pipe = NodePipeline(node, config=self.config.pipeline, analog=self.config.analog(node), store=self.store,
                                preset=self.presets.get(node), kernel=self.kernel,
                                six_position=self.six_positions.get(node))  # fmt: skip
            self.pipelines[node] = pipe
            share = smoother_share(self.config, len(self.pipelines))
            for p in self.pipelines.values():  # a new node: every node's share of smoother_total_mb
                p.set_smoother_budget(share)
        return pipe

    def feed(self, t: float, event: Message | FrameError) -> list[Estimate]:
        if type(event) is RawSample:  # most frames: straight to the pipeline's fast path
            node = event.node
            self.node_frames["RawSample", node] += 1
            pipe = self.pipelines.get(node)
            if pipe is not None:
                out = pipe.on_raw_fast(event, t)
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

    def drain(self) -> list[Estimate]:
        """At the end of an input: the smoothed estimates still being worked out, all of them."""
        return [est for pipe in self.pipelines.values() for est in pipe.drain_smoothing()]
