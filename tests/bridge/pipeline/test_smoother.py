"""The smoother's memory and its slices: the history is bounded in bytes per node
and bridge-wide, a segment longer than it is smoothed over its newest part and counted, and the
RTS pass goes out a slice per filter step instead of all at once."""

from __future__ import annotations

import math
import tracemalloc
from typing import Any

import numpy as np
import pytest

from bridge import config as config_mod
from bridge.core.dispatch import Dispatcher
from bridge.evaluation.kalman import P, Step, V, rts, transition
from bridge.pipeline import NodePipeline
from bridge.pipeline.calibration import Calibration
from bridge.pipeline.estimator import STEP_BYTES
from bridge.pipeline.node import SMOOTH_STEPS_PER_CALL
from protocol import Mode, RawSample, Status, StatusFlag
from tests.support import needs_kernel

OVERSAMPLE = 8
PRESET = Calibration((512.0,) * 3, (204.8,) * 3, (0.0, 0.0, 1.0), (1e-3,) * 3, OVERSAMPLE, "rest", True, 0.0)  # type: ignore[arg-type]
PATHS = [False, pytest.param(True, marks=needs_kernel)]


def _moving(node: int, seq: int, period_s: float) -> RawSample:
    g = 0.5 * math.sin(2 * math.pi * 2.0 * seq * period_s)  # never at rest
    return RawSample(
        node, seq & 0xFFFF, round((512 + 204.8 * g) * OVERSAMPLE), 512 * OVERSAMPLE, round(716.8 * OVERSAMPLE)
    )


def _resting(node: int, seq: int) -> RawSample:
    return RawSample(node, seq & 0xFFFF, 512 * OVERSAMPLE, 512 * OVERSAMPLE, round(716.8 * OVERSAMPLE))


def _dispatcher(kernel: bool, period_us: int, nodes: tuple[int, ...] = (1,), **keys: Any) -> Dispatcher:
    bridge = {k: keys.pop(k) for k in list(keys) if k == "smoother_total_mb"}
    # the still preset's segment smoother (its jobs, STEP_BYTES); the rest policy's budget and
    # passes are tests/bridge/pipeline/test_zupt_live.py's
    cfg = config_mod.parse({"bridge": bridge, "pipeline": keys, "estimator": {"preset": "still"}})
    disp = Dispatcher(cfg, kernel=kernel)
    for node in nodes:  # calibrated from the start (PRESET): no rest calibration
        disp.add_pipeline(NodePipeline(node, config=cfg.pipeline, analog=cfg.analog(node), store=disp.store,
                                       preset=PRESET, kernel=kernel))  # fmt: skip
    for node in nodes:
        disp.feed(0.0, Status(node, 1, Mode.RAW, OVERSAMPLE, StatusFlag.STREAMING | StatusFlag.CALIBRATED, period_us))
    return disp


def _history_len(pipe: NodePipeline) -> int:
    return pipe.smoother_history


def _step_bytes(kernel: bool) -> int:
    return STEP_BYTES  # the same compiled and interpreted (estimator.STEP_DOUBLES doubles)


def _job_steps(job: Any) -> tuple[list[Step], list[int]]:
    """A queued pass of the interpreted estimator as kalman.Steps (for the reference rts) and seqs:
    its ring of STEP_DOUBLES-double steps, laid out as estimator.py's offsets say."""
    steps, seqs = [], []
    for i in range(job.length):
        o = job.at(i)
        v = np.array(job.steps[o : o + STEP_BYTES // 8])
        steps.append(Step(transition(float(v[0])), v[1:10].reshape(3, 3), v[10:37].reshape(3, 3, 3),
                          v[37:46].reshape(3, 3), v[46:73].reshape(3, 3, 3)))  # fmt: skip
        seqs.append(int(v[74]))
    return steps, seqs


def _smoother_bytes() -> int:
    """What node.py holds (the estimator's allocations count on node.py's call; the pipeline
    no longer runs kalman.py's numpy filter)."""
    snap = tracemalloc.take_snapshot().filter_traces([tracemalloc.Filter(True, "*/pipeline/node.py")])
    return sum(st.size for st in snap.statistics("filename"))


# 100 us is the shortest supported period (node.py PERIOD_MIN_US); 4 us, the trigger, is now unsupported
@pytest.mark.parametrize("kernel", PATHS)
@pytest.mark.parametrize("period_us", [100, 250, 1000])
def test_history_is_bounded_in_bytes(kernel: bool, period_us: int) -> None:
    disp = _dispatcher(kernel, period_us, smoother_budget_mb=1.0)
    pipe = disp.pipelines[1]
    cap = 1_000_000 // _step_bytes(kernel)
    period_s = period_us * 1e-6
    tracemalloc.start()
    try:
        base = _smoother_bytes()
        for seq in range(3 * cap):  # one continuous motion, three times longer than the history
            disp.feed(seq * period_s, _moving(1, seq, period_s))
        held = _smoother_bytes() - base
    finally:
        tracemalloc.stop()
    assert _history_len(pipe) == cap
    assert pipe.counters.truncated == 1 and pipe.describe()["counters"]["truncated"] == 1
    assert held < 1_100_000, held  # the budget, and a little for the node's other state


def test_truncated_segment_is_smoothed_over_its_newest_part() -> None:
    # the start's velocity taken as known: with it unknown until a rest, the segment's covariance
    # reaches 1e3 m^2 and the two RTS codes' rounding exceeds this test's 1e-12 m
    disp = _dispatcher(False, 10000, smoother_budget_mb=0.1, start_velocity_sd_mps=0.0)
    pipe = disp.pipelines[1]
    cap = 100_000 // STEP_BYTES
    seq, snapshot, smoothed = 0, None, []
    for seq in range(3000):
        msg = _moving(1, seq, 0.01) if seq < 500 else _resting(1, seq)
        out = disp.feed(seq * 0.01, msg)
        smoothed += [e for e in out if e.kind == "smoothed"]
        est = pipe._est  # noqa: SLF001  the queued pass, which no output shows yet
        jobs = est._jobs if est is not None else []  # noqa: SLF001  (the interpreted estimator's: kernel=False)
        if snapshot is None and jobs:  # the segment just ended: its pass is queued, not begun
            snapshot = _job_steps(jobs[0])
        if snapshot is not None and not jobs:
            break
    assert snapshot is not None and pipe.counters.truncated == 1
    steps, seqs = snapshot
    assert len(steps) == cap
    assert seqs == list(range(seqs[0], seqs[0] + cap))  # the newest `cap` samples of the segment...
    assert 500 < seqs[-1] < 600  # ...which ended in the rest after sample 500
    assert [e.seq for e in smoothed] == seqs
    xs, ps = rts(steps)  # ...smoothed as one RTS over just those steps
    for i, est in enumerate(smoothed):
        assert np.allclose(est.position, xs[i][:, P], rtol=0, atol=1e-12)
        assert np.allclose(est.velocity, xs[i][:, V], rtol=0, atol=1e-12)
        assert np.allclose(est.std, np.sqrt(ps[i][:, 0, 0]), rtol=0, atol=1e-12)


@pytest.mark.parametrize("kernel", PATHS)
def test_a_long_pass_goes_out_in_slices(kernel: bool) -> None:
    disp = _dispatcher(kernel, 1000)
    pipe = disp.pipelines[1]
    moving = 4000
    calls_with_smoothed, smoothed, worst = 0, [], 0
    handed_off = False
    for seq in range(moving + 2000):
        msg = _moving(1, seq, 0.001) if seq < moving else _resting(1, seq)
        out = disp.feed(seq * 0.001, msg)
        worst = max(worst, len(out))
        part = [e for e in out if e.kind == "smoothed"]
        calls_with_smoothed += bool(part)
        smoothed += part
        handed_off = handed_off or pipe.smoothing_pending > 0
    assert handed_off
    assert worst <= 1 + SMOOTH_STEPS_PER_CALL  # one filtered estimate, at most a slice of smoothed ones
    n = len(smoothed)
    assert n > moving and pipe.counters.truncated == 0
    assert [e.seq for e in smoothed] == list(range(smoothed[0].seq, smoothed[0].seq + n))  # oldest first, all of it
    assert calls_with_smoothed >= n // SMOOTH_STEPS_PER_CALL
    assert pipe.smoothing_pending == 0


@pytest.mark.parametrize("kernel", PATHS)
def test_the_bridge_wide_cap_is_shared_out(kernel: bool) -> None:
    disp = _dispatcher(kernel, 1000, nodes=(1, 2, 3, 4), smoother_budget_mb=1.0, smoother_total_mb=2.0)
    share = 2_000_000 // 4 // _step_bytes(kernel)  # four nodes under 2 MB: half a MB each, not 1
    for seq in range(2 * share):
        for node in (1, 2, 3, 4):
            disp.feed(seq * 0.001, _moving(node, seq, 0.001))
    for node in (1, 2, 3, 4):
        assert _history_len(disp.pipelines[node]) == share
        assert disp.pipelines[node].counters.truncated == 1


def test_budget_keys_default() -> None:
    """Their refusals are rows of tests/bridge/test_config.py's table."""
    cfg = config_mod.parse({})
    assert cfg.pipeline.smoother_budget_mb == 16.0 and cfg.smoother_total_mb == 256.0


@pytest.mark.parametrize("kernel", PATHS)
def test_the_end_of_an_input_drains_the_passes_under_way(kernel: bool) -> None:
    disp = _dispatcher(kernel, 1000)
    pipe = disp.pipelines[1]
    smoothed = []
    for seq in range(3000):  # the input ends soon after the rest that ends the segment
        out = disp.feed(seq * 0.001, _moving(1, seq, 0.001) if seq < 2000 else _resting(1, seq))
        smoothed += [e for e in out if e.kind == "smoothed"]
        if pipe.smoothing_pending:
            break
    pending = pipe.smoothing_pending
    assert pending > 2000 and not smoothed
    drained = disp.drain()
    assert len(drained) == pending and pipe.smoothing_pending == 0
    assert [e.seq for e in drained] == list(range(drained[0].seq, drained[0].seq + pending))
    assert {e.kind for e in drained} == {"smoothed"} and disp.drain() == []


@pytest.mark.parametrize("kernel", PATHS)
def test_a_new_period_keeps_the_passes_under_way(kernel: bool) -> None:
    """A STATUS with a new period (same mode: the filter goes on, retimed) after a segment ended:
    its smoothed estimates still go out (a compiled path once dropped them)."""
    disp = _dispatcher(kernel, 1000)
    pipe = disp.pipelines[1]
    seq = 0
    for seq in range(3000):
        disp.feed(seq * 0.001, _moving(1, seq, 0.001) if seq < 2000 else _resting(1, seq))
        if pipe.smoothing_pending:
            break
    pending = pipe.smoothing_pending
    assert pending > 2000
    disp.feed(seq * 0.001, Status(1, 1, Mode.RAW, OVERSAMPLE, StatusFlag.STREAMING | StatusFlag.CALIBRATED, 2000))
    assert pipe.counters.restarts == 1 and pipe.smoothing_pending == pending
    smoothed = [e for k in range(1, 600) for e in disp.feed(seq * 0.001 + k * 0.002, _resting(1, seq + k))
                if e.kind == "smoothed"]  # fmt: skip
    smoothed += disp.drain()
    # (the retimed rest detector takes a window to call the rest again: a short segment of its own follows)
    assert len([e for e in smoothed if e.seq <= seq]) == pending


@needs_kernel
def test_kernel_truncates_like_the_python_path() -> None:
    """Byte budgets that give both paths the same cap (their steps differ in size), shrunk in the
    middle of a segment: the same estimates to 1e-9, the same counters."""
    cfg = config_mod.parse({"estimator": {"preset": "still"}})  # STEP_BYTES: the still preset's steps
    caps = ((STEP_BYTES, 400), (STEP_BYTES, 400))
    outs, pipes = [], []
    for kernel, (step_bytes, cap) in zip((False, True), caps, strict=True):
        pipe = NodePipeline(1, config=cfg.pipeline, analog=cfg.analog(1), preset=PRESET, kernel=kernel,
                            smoother_budget_bytes=step_bytes * cap)  # fmt: skip
        pipe.on_message(Status(1, 1, Mode.RAW, OVERSAMPLE, StatusFlag.STREAMING, 1000), 0.0)
        out = []
        for seq in range(6000):
            if seq == 1000:  # a share that shrinks under a segment's feet
                pipe.set_smoother_budget(step_bytes * 250)
            if seq == 2500:  # and grows again: the next segment (with its rest's lag) fits whole
                pipe.set_smoother_budget(step_bytes * 1000)
            msg = _moving(1, seq, 0.001) if seq < 1500 or 3000 <= seq < 3100 else _resting(1, seq)
            out += pipe.on_message(msg, seq * 0.001)
        outs.append(out + pipe.drain_smoothing())
        pipes.append(pipe)
    slow, fast = outs
    assert pipes[1].estimator_module.COMPILED and not pipes[0].estimator_module.COMPILED  # both really ran
    assert pipes[0].counters == pipes[1].counters and pipes[0].counters.truncated == 1
    assert 250 + 300 < sum(e.kind == "smoothed" for e in slow) < 250 + 1000
    assert len(slow) == len(fast)
    for a, b in zip(fast, slow, strict=True):
        assert (a.seq, a.kind, a.stationary, a.t) == (b.seq, b.kind, b.stationary, b.t)
        va, vb = np.array(a.position + a.velocity + a.std), np.array(b.position + b.velocity + b.std)
        assert np.all(np.abs(va - vb) <= 1e-9 * np.maximum(1.0, np.abs(vb)))
