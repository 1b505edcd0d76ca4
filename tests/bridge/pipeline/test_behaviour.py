"""Pipeline behaviour no other test reaches: position-mode assembly with a frame lost,
a protocol version the bridge does not speak, a start in motion with a stored calibration, and a
mode change in the middle of a stream. Frames come from the simulated board (device_sim)."""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Final

import numpy as np
import pytest

from bridge import config as config_mod
from bridge.core.dispatch import Dispatcher
from bridge.pipeline.calibration import CalibrationStore
from device_sim import scenarios
from device_sim.board import SimBoard, Timing
from device_sim.sensor import profile
from protocol import Mode, Position, RawSample, Status, StatusFlag
from protocol.messages import ADC_MAX, PROTOCOL_VERSION
from tests.support import needs_kernel


def _board(scenario: str, mode: Mode = Mode.RAW, duration_s: float = 10.0, node: int = 9) -> list[tuple[float, object]]:
    board = SimBoard(node=node, scenario=scenarios.get(scenario, seed=1, duration_s=duration_s + 1),
                     sensor=profile("ideal" if mode is Mode.POSITION else "datasheet"), timing=Timing(10000, 8),
                     seed=2, mode=mode)  # fmt: skip
    return [(1.7e9 + t, m) for t, m in board.advance(duration_s)]


def _moving_start(frames: list[tuple[float, object]], after_s: float = 3.0) -> list[tuple[float, object]]:
    """The bridge (re)started while the board moves: its first STATUS, then samples from `after_s`
    on (every scenario opens with a rest, device_sim/scenarios.py REST_S)."""
    t0 = frames[0][0]
    return [frames[0]] + [(t, m) for t, m in frames if isinstance(m, RawSample) and t - t0 >= after_s]


#: the Python path, and the compiled estimator where it is built
BOTH_PATHS: Final = [False, pytest.param(True, marks=needs_kernel)]


def _run(
    frames: list[tuple[float, object]], store: CalibrationStore | None = None, pipeline: dict[str, float] | None = None
) -> tuple[list, Dispatcher]:
    disp = Dispatcher(config_mod.parse({"pipeline": pipeline or {}}), store=store or CalibrationStore(None))
    out = []
    for t, m in frames:
        out += disp.feed(t, m)  # type: ignore[arg-type]
    return out, disp


def test_position_mode_frame_lost_is_counted_incomplete() -> None:
    frames = _board("stop_and_go", Mode.POSITION)
    lost_p = next(i for i, (_, m) in enumerate(frames) if isinstance(m, Position) and m.seq == 300 and m.axis == 1)
    lost_v = next(i for i, (_, m) in enumerate(frames) if not isinstance(m, Position | Status) and m.seq == 400)
    kept = [f for i, f in enumerate(frames) if i not in (lost_p, lost_v)]
    whole, disp_whole = _run(frames)
    out, disp = _run(kept)
    filtered = {e.seq for e in out if e.kind == "filtered"}
    # seq 300 lost a position frame, seq 400 a velocity frame: both are given up (counted) once
    # ASSEMBLY_DEPTH newer seqs have arrived; no other seq is held back or lost
    assert disp.pipelines[9].counters.incomplete == 2 and disp_whole.pipelines[9].counters.incomplete == 0
    assert 300 not in filtered and {299, 301, 399, 401} <= filtered
    assert {e.seq for e in whole if e.kind == "filtered"} - filtered <= {300, 400}


def test_unsupported_protocol_version_is_refused_and_counted() -> None:
    frames = _board("still", duration_s=3.0)
    newer = [(t, Status(m.node, PROTOCOL_VERSION + 1, m.mode, m.oversample, m.flags, m.period_us))
             if isinstance(m, Status) else (t, m) for t, m in frames]  # fmt: skip
    out, disp = _run(newer)
    pipe = disp.pipelines[9]
    samples = sum(isinstance(m, RawSample) for _, m in frames)
    assert out == [] and pipe.state == "unsupported"
    assert pipe.counters.unsupported == samples and pipe.counters.samples == 0
    # the board is updated to the version we speak: it runs again from its next STATUS
    back = Status(9, PROTOCOL_VERSION, Mode.RAW, 8, StatusFlag.STREAMING | StatusFlag.CALIBRATED, 10000)
    t_end = frames[-1][0]
    again = [(t_end + 0.01, back)] + [
        (t_end + 0.02 + t - frames[0][0], m) for t, m in frames if isinstance(m, RawSample)
    ]
    for t, m in again:
        out += disp.feed(t, m)  # type: ignore[arg-type]
    assert pipe.state == "running" and any(e.kind == "filtered" for e in out)


def test_start_in_motion_reloads_the_stored_calibration(tmp_path: pathlib.Path) -> None:
    store = CalibrationStore(tmp_path)
    _, first = _run(_board("still", duration_s=3.0), store)  # a start at rest: calibrated and saved
    saved = store.load(9)
    assert saved is not None and saved.at_rest and first.pipelines[9].calibration.source == "rest"  # type: ignore[union-attr]
    # the bridge restarts while the board moves: the fresh rest calibration is no good
    out, disp = _run(_moving_start(_board("paper_sine_y", duration_s=8.0)), store)
    cal = disp.pipelines[9].calibration
    assert cal is not None and cal.source == "stored"
    assert cal.zero_g_counts == saved.zero_g_counts and cal.gravity_g == saved.gravity_g
    assert store.load(9) == saved  # and the moving one was not written over it
    assert any(e.kind == "filtered" for e in out)


def test_moving_start_without_a_stored_calibration_waits_then_says_so(tmp_path: pathlib.Path) -> None:
    """No rest and nothing stored: the node waits for a rest until calibration_deadline_s, then
    takes the moving calibration marked `moving_start` (docs/decisions/pipeline.md)."""
    store = CalibrationStore(tmp_path)
    frames = _moving_start(_board("paper_sine_y", duration_s=8.0))
    _, waiting = _run(frames, store)  # 5 s of motion, under the default 10 s deadline
    assert waiting.pipelines[9].calibration is None and waiting.pipelines[9].state == "calibrating"
    assert waiting.pipelines[9].counters.calibration_moving > 0
    out, disp = _run(frames, store, {"calibration_deadline_s": 2.0})
    cal = disp.pipelines[9].calibration
    assert cal is not None and cal.source == "moving_start" and not cal.at_rest
    assert disp.pipelines[9].state == "running" and any(e.kind == "filtered" for e in out)
    assert store.load(9) is None  # not at rest: never saved


def test_mode_change_mid_stream_restarts_the_node() -> None:
    raw = _board("stop_and_go", Mode.RAW, duration_s=5.0)
    pos = _board("stop_and_go", Mode.POSITION, duration_s=5.0)
    shift = raw[-1][0] - pos[0][0] + 0.01
    next_seq = max(m.seq for _, m in raw if isinstance(m, RawSample)) + 1
    switched = []  # the board was told set_mode position: a STATUS (not a boot), then POSITION frames
    for t, m in pos:
        if isinstance(m, Status):
            m = dataclasses.replace(m, flags=m.flags & ~StatusFlag.BOOTED)
        else:
            m = dataclasses.replace(m, seq=(m.seq + next_seq) % 65536)  # the sequence goes on
        switched.append((t + shift, m))
    # the board switches at once; its STATUS saying so comes after the first frames of the new mode
    status_at = next(i for i, (_, m) in enumerate(switched) if isinstance(m, Status))
    early = [f for f in switched if not isinstance(f[1], Status)][:30]
    switched = early + switched[status_at : status_at + 1] + [f for f in switched[status_at + 1 :] if f not in early]
    out, disp = _run(raw + switched)
    pipe = disp.pipelines[9]
    assert (
        pipe.counters.restarts == 1
        and pipe.counters.reboots == 0
        and pipe.status is not None
        and pipe.status.mode is Mode.POSITION
    )
    after = [e for e in out if e.kind == "filtered" and e.t > raw[-1][0]]
    assert len(after) > 400 and all(np.isfinite(e.position).all() for e in after)


@pytest.mark.parametrize("kernel", BOTH_PATHS)
def test_fix_right_after_calibration_holds(kernel: bool) -> None:
    # a fix in the first rest window after calibration, a few samples before that rest ends: the
    # rewind at the rest's end re-ran the window from a snapshot taken before the fix and dropped it
    frames = _board("stop_and_go", duration_s=6.0)
    fix = np.array([0.5, -0.2, 0.1])

    def run(with_fix: bool, rest_end: int) -> list:
        disp = Dispatcher(config_mod.parse({}), store=CalibrationStore(None), kernel=kernel)
        filtered: list = []
        applied = False
        for t, m in frames:
            filtered += [e for e in disp.feed(t, m) if e.kind == "filtered"]  # type: ignore[arg-type]
            if with_fix and not applied and len(filtered) >= rest_end - 12:
                # far from the believed position: the filter is made unsure of it first (as the
                # geodetic sink does with its origin's error), so the gate takes the fix at once
                pipe = disp.pipelines[9]
                state = pipe.filter_state()
                assert state is not None
                state[1][:, 0, 0] += 1.0
                pipe.set_filter_state(*state)
                applied = bool(pipe.apply_fix(fix, np.full(3, 1e-5)))
        assert not with_fix or applied
        return filtered

    plain = run(False, 0)
    rest_end = next(i for i in range(1, len(plain)) if plain[i - 1].stationary and not plain[i].stationary)
    fixed = run(True, rest_end)
    assert len(fixed) == len(plain) and fixed[rest_end - 1].stationary
    shift = np.array(fixed[-1].position) - np.array(plain[-1].position)
    assert np.allclose(shift, fix, atol=0.01), shift


@pytest.mark.parametrize("kernel", BOTH_PATHS)
def test_clipped_samples_are_counted_saturated(kernel: bool) -> None:
    # a sum at the ADC's clip (every conversion read 0 or ADC_MAX) is counted, whichever estimator
    # runs; sums one count inside the range are not
    limit = 8 * ADC_MAX
    clip = {300 + i: {"x": limit} for i in range(10)} | {400 + i: {"z": 0} for i in range(3)}
    inside = {500 + i: {"y": limit - 1, "z": 1} for i in range(5)}
    frames = [(t, dataclasses.replace(m, **(clip | inside).get(m.seq, {}))) if isinstance(m, RawSample) else (t, m)
              for t, m in _board("still", duration_s=7.0)]  # fmt: skip
    disp = Dispatcher(config_mod.parse({}), store=CalibrationStore(None), kernel=kernel)
    for t, m in frames:
        disp.feed(t, m)  # type: ignore[arg-type]
    pipe = disp.pipelines[9]
    assert pipe.state == "running" and pipe.counters.saturated == 13
    assert pipe.describe()["counters"]["saturated"] == 13
