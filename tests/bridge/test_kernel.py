"""The compiled raw-mode estimator (bridge/pipeline/_kernel.c) against the Python reference path
of node.py: the same estimates to 1e-9 on input that exercises every branch (rests and moves,
rewinds, bias learning, smoothing, the segment cap, sequence gaps, a reboot, a fix)."""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np

from bridge import config as config_mod
from bridge.core.dispatch import Dispatcher
from bridge.pipeline.calibration import Calibration, CalibrationStore
from bridge.pipeline.node import KERNEL_AVAILABLE
from device_sim import scenarios
from device_sim.board import SimBoard, Timing
from device_sim.sensor import profile
from protocol import Mode, RawSample, Status, StatusFlag
from tests.support import needs_kernel


def _frames(scenario: str, node: int, duration_s: float, period_us: int) -> list[tuple[float, object]]:
    board = SimBoard(node=node, scenario=scenarios.get(scenario, seed=node, duration_s=duration_s + 1),
                     sensor=profile("datasheet"), timing=Timing(period_us, 8), seed=5)  # fmt: skip
    return [(1.7e9 + t, m) for t, m in board.advance(duration_s)]


def _input() -> list[tuple[float, object]]:
    frames = _frames("stop_and_go", 1, 40.0, 10000) + _frames("random_smooth", 2, 30.0, 5000)
    frames.sort(key=lambda f: f[0])
    out = []
    for t, m in frames:
        if isinstance(m, RawSample) and m.node == 1 and 1500 <= m.seq < 1530 and m.seq % 7:
            continue  # lost frames: gaps predicted across
        out.append((t, m))
    # node 2 reboots half way (BOOTED): a new timeline, a new calibration, a new filter
    half = len(out) // 2
    t_half = out[half][0]
    boot = Status(2, 1, Mode.RAW, 8, StatusFlag.BOOTED | StatusFlag.STREAMING | StatusFlag.CALIBRATED, 5000)
    rebooted = []
    for t, m in out[half:]:
        if isinstance(m, RawSample) and m.node == 2:
            m = dataclasses.replace(m, seq=(m.seq + 20000) % 65536)
        rebooted.append((t, m))
    return [*out[:half], (t_half, boot), *rebooted]


def _six_position(store: CalibrationStore) -> None:
    """Node 2 has a six-position fit on record: the full-matrix conversion (cross-axis terms)."""
    s = np.array([[204.0, 3.1, -2.2], [-1.7, 199.5, 4.0], [2.5, -3.3, 210.2]])
    zero = (512.3, 515.8, 508.9)
    store.save(2, Calibration(zero, tuple(np.diag(s)), (0.0, 0.0, 0.0), (1e-4,) * 3, 8, "six_position",  # type: ignore[arg-type]
                              True, 0.0, 0.0, tuple(np.linalg.inv(s).ravel())), "six_position")  # fmt: skip


def _run(kernel: bool, frames: list[tuple[float, object]], tmp: pathlib.Path) -> tuple[list, Dispatcher]:
    cfg = config_mod.parse({"pipeline": {"max_segment_s": 6.0}})  # some moves outlast the smoother's cap
    store = CalibrationStore(tmp / ("kernel" if kernel else "python"))
    _six_position(store)
    disp = Dispatcher(cfg, store=store, kernel=kernel)
    out = []
    for i, (t, m) in enumerate(frames):
        out += disp.feed(t, m)  # type: ignore[arg-type]
        if i == len(frames) * 3 // 4:  # a fix 5 cm from the believed position (further fails the gate)
            state = disp.pipelines[1].filter_state()
            assert state is not None
            assert disp.pipelines[1].apply_fix(state[0][:, 0] + np.array([0.04, -0.03, 0.0]), np.full(3, 0.05))
    return out + disp.drain(), disp


@needs_kernel
def test_kernel_equals_the_python_path(tmp_path: pathlib.Path) -> None:
    assert KERNEL_AVAILABLE, "CI: bridge.pipeline._kernel is not importable (did the extension build?)"
    frames = _input()
    fast, disp_fast = _run(True, frames, tmp_path)
    slow, disp_slow = _run(False, frames, tmp_path)
    assert len(fast) == len(slow) > 10000
    kinds = {e.kind for e in slow}
    assert kinds == {"filtered", "smoothed"}
    worst = 0.0
    for a, b in zip(fast, slow, strict=True):
        assert (a.node, a.seq, a.kind, a.stationary) == (b.node, b.seq, b.kind, b.stationary)
        assert a.t == b.t
        for va, vb in zip(
            (a.position, a.velocity, a.acceleration, a.std),
            (b.position, b.velocity, b.acceleration, b.std),
            strict=True,
        ):
            for x, y in zip(va, vb, strict=True):
                worst = max(worst, abs(x - y) / max(1.0, abs(y)))
    assert worst < 1e-9, worst
    assert disp_fast.pipelines[1]._core is not None and disp_slow.pipelines[1]._core is None  # noqa: SLF001  both paths must really have run: one compiled, one Python
    for node in (1, 2):
        c_fast, c_slow = disp_fast.pipelines[node].counters, disp_slow.pipelines[node].counters
        assert c_fast == c_slow
    counters = disp_slow.pipelines[1].counters
    assert counters.rewinds > 0 and counters.gaps > 0 and counters.fixes == 1
    assert disp_slow.pipelines[2].counters.reboots == 1
    assert disp_slow.pipelines[2].counters.truncated > 0  # smoothed over the newest max_segment_s, both alike
    cal2 = disp_slow.pipelines[2].calibration
    assert cal2 is not None and cal2.matrix() is not None  # (after the reboot: the stored six_position+rest)
