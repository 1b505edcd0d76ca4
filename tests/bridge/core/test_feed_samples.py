"""Dispatcher.feed_samples (RAW_SAMPLEs by their fields, replay's path) is Dispatcher.feed of each:
the same estimates to the bit, the same counters, the same last-resort guard when a pipeline raises."""

from __future__ import annotations

from typing import Any

from bridge import config as config_mod
from bridge.core.dispatch import Dispatcher
from bridge.pipeline import Estimate, NodePipeline
from bridge.pipeline.calibration import CalibrationStore
from device_sim import scenarios
from device_sim.board import SimBoard, Timing
from device_sim.sensor import profile
from protocol import RawSample

FAULT_SEQ = 1500  # a sample well after the calibration, on the fast path


class _Faulty(NodePipeline):
    """The real pipeline, raising once on one sample's fast path (a bug the guard must contain)."""

    def on_raw_values(self, seq: int, x: int, y: int, z: int, t: float) -> list[Estimate] | None:
        if seq == FAULT_SEQ and not self.counters.internal_errors:
            raise RuntimeError("injected")
        return super().on_raw_values(seq, x, y, z, t)


def _frames() -> list[tuple[float, Any]]:
    out: list[tuple[float, Any]] = []
    for node in (1, 2, 3):
        board = SimBoard(node=node, scenario=scenarios.get("stop_and_go", seed=node, duration_s=8.0),
                         sensor=profile("datasheet"), timing=Timing(1000, 8), seed=0)  # fmt: skip
        out += board.advance(3.0)
    out.sort(key=lambda item: item[0])
    return [(1_700_000_000.0 + t, m) for t, m in out]


def _dispatcher(faulty: bool) -> Dispatcher:
    cfg = config_mod.parse({})
    disp = Dispatcher(cfg, store=CalibrationStore(None))
    if faulty:  # node 2's pipeline is the faulty one, made before its first frame
        disp.add_pipeline(_Faulty(2, config=cfg.pipeline, analog=cfg.analog(2), store=disp.store))
    return disp


def _by_runs(disp: Dispatcher, frames: list[tuple[float, Any]]) -> list[Estimate]:
    out: list[Estimate] = []
    run: list[tuple[float, RawSample]] = []
    for t, m in [*frames, (0.0, None)]:
        if type(m) is RawSample:
            run.append((t, m))
            continue
        if run:
            out += disp.feed_samples([t for t, _ in run], *([getattr(s, f) for _, s in run] for f in
                                                           ("node", "seq", "x", "y", "z")))  # fmt: skip
            run = []
        if m is not None:
            out += disp.feed(t, m)
    return out


def test_feed_samples_is_feed_of_each_even_when_a_pipeline_raises() -> None:
    frames = _frames()
    for faulty in (False, True):
        one, runs = _dispatcher(faulty), _dispatcher(faulty)
        expected = [e for t, m in frames for e in one.feed(t, m)]
        assert len(expected) > 5000
        assert _by_runs(runs, frames) == expected
        assert runs.node_frames == one.node_frames and runs.errors == one.errors
        assert {n: p.describe()["counters"] for n, p in runs.pipelines.items()} == \
            {n: p.describe()["counters"] for n, p in one.pipelines.items()}  # fmt: skip
        assert runs.pipelines[2].counters.internal_errors == int(faulty)
