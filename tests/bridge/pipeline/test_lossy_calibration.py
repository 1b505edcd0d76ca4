"""A raw node met mid-motion while most of its frames are lost (a bus or a link that drops
bursts): its start-up calibration counts the board's time, by seq, not the frames that arrived.

The board is the device simulator's (1 kHz, oversample 8), heard from 3 s on, in bursts: a
quarter second kept, three quarters lost. Counted by frames received, each 1 s window spanned 4 s
of motion and the 10 s deadline 40 s: the node stayed `calibrating` for 40 s."""

from __future__ import annotations

import logging

import pytest

from bridge.config import AnalogConfig, PipelineConfig
from bridge.pipeline.node import NodePipeline, NodeState
from device_sim import scenarios
from device_sim.board import SimBoard, Timing
from device_sim.sensor import profile
from protocol import Mode

NODE = 9
EPOCH = 1.7e9
JOIN_S = 3.0  # after the scenarios' 2 s leading rest: the bridge meets the board moving


def _left_calibrating(scenario: str, keep_s: float, lose_s: float, until_s: float = 20.0) -> tuple[float, NodePipeline]:
    """Board time at which the node left `calibrating` (or until_s), and its pipeline."""
    board = SimBoard(node=NODE, scenario=scenarios.get(scenario, seed=NODE, duration_s=until_s + 1),
                     sensor=profile("datasheet"), timing=Timing(1000, 8), mode=Mode.RAW)  # fmt: skip
    pipe = NodePipeline(NODE, config=PipelineConfig(), analog=AnalogConfig())
    for t, msg in board.advance(until_s):
        if t < JOIN_S or (t - JOIN_S) % (keep_s + lose_s) >= keep_s:
            continue
        pipe.on_message(msg, EPOCH + t)
        if pipe.state is NodeState.RUNNING:
            return t, pipe
    return until_s, pipe


@pytest.mark.parametrize("scenario", ["stop_and_go", "random_smooth"])
def test_lost_frames_do_not_stretch_the_calibration_deadline(scenario: str, caplog: pytest.LogCaptureFixture) -> None:
    deadline = PipelineConfig().calibration_deadline_s
    with caplog.at_level(logging.WARNING, logger="accelbridge.pipeline"):
        left, pipe = _left_calibrating(scenario, keep_s=0.25, lose_s=0.75)
    assert left <= JOIN_S + deadline + PipelineConfig().calibration_s, (left, pipe.counters)
    assert pipe.counters.missing > 2 * pipe.counters.samples  # most frames were lost indeed
    cal = pipe.calibration
    # a quarter second of a move passes the rest bounds: a window that sparse is never taken as a rest
    assert cal is not None and cal.source == "moving_start"
    assert pipe.counters.calibration_sparse >= 5
    assert sum("too few to tell a rest" in r.getMessage() for r in caplog.records) == 1  # said once


def test_a_rest_heard_in_part_calibrates() -> None:
    """Three frames in ten lost, in bursts: a 1 s window still holds most of a rest of the
    scenario, and a rest it is (stop_and_go rests 10.85..12.8 s for this seed)."""
    left, pipe = _left_calibrating("stop_and_go", keep_s=0.7, lose_s=0.3)
    cal = pipe.calibration
    assert cal is not None and cal.source == "rest" and left < 13.0, (left, pipe.counters)
    assert pipe.counters.calibration_moving >= 1


def test_without_loss_the_window_is_the_same() -> None:
    """No frame lost: windows of calibration_s samples, back to back, as before."""
    left, pipe = _left_calibrating("stop_and_go", keep_s=1.0, lose_s=0.0)
    assert pipe.counters.calibration_sparse == 0 and pipe.counters.missing == 0
    cal = pipe.calibration
    assert cal is not None and cal.source == "rest"
    assert left == pytest.approx(JOIN_S + (pipe.counters.calibration_moving + 1) * 1.0, abs=0.002)


def test_a_window_too_short_for_blocks_still_calibrates() -> None:
    """10 Hz: a 1 s window holds 10 samples, too few for MeanWander's blocks; that is no loss, so
    it is no sparse window either: the rest calibrates in its first second."""
    board = SimBoard(node=NODE, scenario=scenarios.get("still", duration_s=5.0), sensor=profile("datasheet"),
                     timing=Timing(100_000, 8), mode=Mode.RAW)  # fmt: skip
    pipe = NodePipeline(NODE, config=PipelineConfig(), analog=AnalogConfig())
    for t, msg in board.advance(3.0):
        pipe.on_message(msg, EPOCH + t)
    cal = pipe.calibration
    assert pipe.state is NodeState.RUNNING and cal is not None and cal.source == "rest"
    assert pipe.counters.calibration_sparse == 0 and pipe.counters.calibrations == 1
