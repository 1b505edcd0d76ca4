"""The input and the record of tests/bridge/pipeline/test_golden.py: one trace through the Dispatcher that
touches every branch of the estimator, and its estimates as written by the code before the one estimator.

The trace: node 1 raw at 100 Hz (stop and go, lost frames, a provoked divergence, an external
fix), node 2 raw at 200 Hz with a six-position fit on record (the full-matrix conversion), a
reboot half way and segments longer than the smoother's cap, node 3 in position mode at 100 Hz
(board rests, the smoother). The record holds every estimate's discrete fields (node, seq, kind,
stationary) and time, and the numbers of every NUMBERS_EVERY-th one, plus each node's counters.

    python -m tests.bridge.pipeline.golden_trace OUT.json.gz    # write the record with the code at hand
"""

from __future__ import annotations

import dataclasses
import gzip
import json
import pathlib
import sys
import tempfile
from typing import Any, Final

import numpy as np

from bridge import config as config_mod
from bridge.core.dispatch import Dispatcher
from bridge.pipeline.calibration import Calibration, CalibrationStore
from device_sim import scenarios
from device_sim.board import SimBoard, Timing
from device_sim.sensor import profile
from protocol import Mode, RawSample, Status, StatusFlag

#: Numbers of one estimate in this many are kept (all of them would be 3 MB; the filter's state
#: carries every earlier sample's rounding, so a sparse record still sees a change anywhere).
NUMBERS_EVERY: Final = 7
EPOCH: Final = 1.7e9


def _frames(
    scenario: str, node: int, duration_s: float, period_us: int, mode: Mode = Mode.RAW
) -> list[tuple[float, Any]]:
    board = SimBoard(node=node, scenario=scenarios.get(scenario, seed=node, duration_s=duration_s + 1),
                     sensor=profile("datasheet"), timing=Timing(period_us, 8), mode=mode, seed=5)  # fmt: skip
    return [(EPOCH + t, m) for t, m in board.advance(duration_s)]


def trace() -> list[tuple[float, Any]]:
    frames = (_frames("stop_and_go", 1, 24.0, 10000) + _frames("random_smooth", 2, 16.0, 5000)
              + _frames("stop_and_go", 3, 20.0, 10000, Mode.POSITION))  # fmt: skip
    frames.sort(key=lambda f: f[0])
    out = []
    for t, m in frames:
        if isinstance(m, RawSample) and m.node == 1 and 1500 <= m.seq < 1530 and m.seq % 7:
            continue  # lost frames: gaps predicted across
        out.append((t, m))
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
    s = np.array([[204.0, 3.1, -2.2], [-1.7, 199.5, 4.0], [2.5, -3.3, 210.2]])
    store.save(2, Calibration((512.3, 515.8, 508.9), tuple(np.diag(s)), (0.0, 0.0, 0.0), (1e-4,) * 3, 8,  # type: ignore[arg-type]
                              "six_position", True, 0.0, 0.0, tuple(np.linalg.inv(s).ravel())), "six_position")  # fmt: skip


def run(tmp: pathlib.Path, pipeline: dict[str, Any] | None = None, **dispatcher: Any) -> tuple[list[Any], Dispatcher]:
    """The trace's estimates (fed, then drained) and the Dispatcher that made them; `pipeline`
    overrides keys of the [pipeline] section (the record is made without)."""
    # the start as the record's code took it: at rest when its calibration ends, velocity known
    # the record is the still preset's (its rewinds, bias learning, segment cap); a rest_detector
    # in `pipeline` chooses the rest policy instead
    sections: dict[str, Any] = {"pipeline": {"max_segment_s": 6.0, "start_velocity_sd_mps": 0.0, **(pipeline or {})}}
    if "rest_detector" not in sections["pipeline"]:
        sections["estimator"] = {"preset": "still"}
    cfg = config_mod.parse(sections)
    store = CalibrationStore(tmp)
    _six_position(store)
    disp = Dispatcher(cfg, store=store, **dispatcher)
    frames = trace()
    out = []
    for i, (t, m) in enumerate(frames):
        out += disp.feed(t, m)
        if i == len(frames) // 3:  # a numerical blow-up: restarted at LOST_VAR, `diverged`, recovered
            state = disp.pipelines[1].filter_state()
            assert state is not None
            p = state[1].copy()
            p[:, 0, 0] += 1e13
            disp.pipelines[1].set_filter_state(state[0], p)
        if i == len(frames) * 3 // 4:  # a fix 5 cm from the believed position
            state = disp.pipelines[1].filter_state()
            assert state is not None
            assert disp.pipelines[1].apply_fix(state[0][:, 0] + np.array([0.04, -0.03, 0.0]), np.full(3, 0.05))
    return out + disp.drain(), disp


def record(estimates: list[Any], disp: Dispatcher) -> dict[str, Any]:
    rows = []
    for i, e in enumerate(estimates):
        row: list[Any] = [e.node, e.seq, e.kind, e.stationary, e.t]
        if i % NUMBERS_EVERY == 0:
            row.append([*e.position, *e.velocity, *e.acceleration, *e.std])
        rows.append(row)
    counters = {n: dataclasses.asdict(p.counters) for n, p in sorted(disp.pipelines.items())}
    return {"estimates": rows, "counters": counters}


def main(argv: list[str]) -> int:
    with tempfile.TemporaryDirectory() as tmp:
        estimates, disp = run(pathlib.Path(tmp))
    with gzip.open(argv[0], "wt") as f:
        json.dump(record(estimates, disp), f, separators=(",", ":"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
