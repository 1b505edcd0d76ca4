"""A bridge that starts, or restarts, while its board moves: the filter starts with the velocity
unknown until its first rest and runs from the first sample it met (held through the start-up
calibration), a start-up window that is not a rest by every test is never taken as one, and a
calibration that contradicts the stored one is never saved over it (docs/decisions/pipeline.md, "A start in motion"; journal "Pipeline:
a start in motion"). The case: a 40 s shuttle of gentle 0.3 m moves (2 s each, 1.5 s rests), whose
peak-velocity windows pass the rest bounds of calibration.py (sd under 0.02 g) all the same."""

from __future__ import annotations

import dataclasses
import io
import json
import logging
import pathlib
from typing import Any, Final

import numpy as np
import pytest

from bridge import config as config_mod
from bridge.core.dispatch import Dispatcher
from bridge.core.replay import replay
from bridge.pipeline import NodePipeline
from bridge.pipeline.calibration import Calibration, CalibrationStore, RestAccumulator
from device_sim import scenarios
from device_sim.board import SimBoard, Timing
from device_sim.sensor import profile
from protocol import Mode, RawSample, Status, StatusFlag, encode_can
from tests.support import KERNELS, needs_kernel

NODE: Final = 9
DURATION_S: Final = 40.0
#: a join ends within this of the truth, plus twice a clean start's error: measured 23-28 mm at
#: 363, 1932 and 2622 with the default (handheld, its clean start 2.9 mm) and 20-29 mm with the
#: still preset (its clean start 7.6 mm); 9 m before the held samples and the unknown velocity
JOIN_SLACK_M: Final = 0.03
#: where the case is joined: its start, rests (63, 739 is a move's tail), peak velocity (300, 1000),
#: a move's deceleration (363), an onset (161), later moves (1587, 1932, 2622)
JOINS: Final = (0, 63, 161, 300, 363, 739, 1000, 1587, 1932, 2622)


def _shuttle(
    distance_m: float = 0.3, move_s: float = 2.0, rest_s: float = 1.5, duration_s: float = DURATION_S
) -> scenarios.Scenario:
    b = scenarios.PiecewiseBuilder().rest(scenarios.REST_S)
    sign = 1.0
    while b.t + move_s + rest_s <= duration_s:
        b.move(b.p + np.array([sign * distance_m, 0.0, 0.0]), move_s).rest(rest_s)
        sign = -sign
    b.rest(duration_s - b.t + 1.0)
    return scenarios.Scenario("shuttle", "0.3 m there and back, 1.5 s rests", duration_s + 1.0, b.build())


_CASE: dict[str, Any] = {}


def _case() -> tuple[list[tuple[float, Any]], dict[int, np.ndarray]]:
    """The board's frames (100 Hz, oversample 8, datasheet sensor) and its true position per seq."""
    if not _CASE:
        board = SimBoard(node=NODE, scenario=_shuttle(), sensor=profile("datasheet"), timing=Timing(10000, 8), seed=2)
        _CASE["frames"] = [(1.7e9 + t, m) for t, m in board.advance(DURATION_S)]
        _CASE["truth"] = {row.seq: np.array(row.position) for row in board.truth}
    return _CASE["frames"], _CASE["truth"]


def _join(k: int, kernel: bool, store: CalibrationStore | None = None, **pipeline: Any) -> tuple[float, Dispatcher]:
    """The bridge meets the board at sample k (its STATUS, then samples from k on): the final error
    of the position measured from where it was met, and the Dispatcher."""
    frames, truth = _case()
    status = next(m for _, m in frames if isinstance(m, Status))
    joined = [(frames[0][0], status)] + [(t, m) for t, m in frames if isinstance(m, RawSample) and m.seq >= k]
    disp = Dispatcher(config_mod.parse({"pipeline": pipeline}), store=store or CalibrationStore(None), kernel=kernel)
    out = []
    for t, m in joined:
        out += disp.feed(t, m)
    filtered = [e for e in out if e.kind == "filtered"]
    last = filtered[-1]
    return float(np.linalg.norm(np.array(last.position) - (truth[last.seq] - truth[k]))), disp


@pytest.mark.parametrize("kernel", KERNELS)
def test_joining_the_shuttle_anywhere_ends_where_a_clean_start_does(kernel: bool) -> None:
    clean, _ = _join(0, kernel)
    assert clean < 0.01
    for k in JOINS if kernel else JOINS[2:6]:
        error, disp = _join(k, kernel)
        pipe = disp.pipelines[NODE]
        # (before: 9 m at peak velocity, its calibration taken on the move as a rest)
        assert error <= JOIN_SLACK_M + 2 * clean, (k, error)
        assert pipe.calibration is not None and pipe.calibration.at_rest, k
        assert max(pipe.calibration.noise_var_mps2) < 4 * min(pipe.calibration.noise_var_mps2), k
        state = pipe.describe()["start"]
        assert state["velocity_known"] and state["kind"] == ("rest" if k in (0, 63) else "moving"), (k, state)


@pytest.mark.parametrize("kernel", KERNELS)
def test_a_restart_in_motion_keeps_the_good_stored_calibration(kernel: bool, tmp_path: pathlib.Path) -> None:
    store = CalibrationStore(tmp_path)
    clean, _ = _join(0, kernel, store)
    good = store.load(NODE)
    assert good is not None and good.at_rest
    for k in (300, 1000):  # the bridge restarts at peak velocity
        error, disp = _join(k, kernel, store)
        pipe = disp.pipelines[NODE]
        assert store.load(NODE) == good, k  # (before: overwritten with x noise 230x y's)
        assert pipe.calibration is not None and pipe.calibration.source == "stored"
        assert pipe.describe()["start"] == {"kind": "moving", "velocity_known": True}
        assert error <= JOIN_SLACK_M + 2 * clean, (k, error)


def test_a_rest_that_contradicts_the_stored_calibration_is_not_saved_unless_asked(
    tmp_path: pathlib.Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A still board whose noise is 20x the stored calibration's: the sensor did not get noisier,
    so the window is taken as motion (a vibrating stand, a conveyor): the stored one is used and
    kept, with a warning. The operator's `recalibrate` at rest replaces it."""
    store = CalibrationStore(tmp_path)
    _join(0, False, store)
    good = store.load(NODE)
    assert good is not None
    quiet = dataclasses.replace(good, noise_var_mps2=tuple(v / 20 for v in good.noise_var_mps2))
    store.save(NODE, quiet)
    with caplog.at_level(logging.WARNING):
        _, disp = _join(0, False, store)
    pipe = disp.pipelines[NODE]
    assert store.load(NODE) == quiet and pipe.calibration is not None and pipe.calibration.source == "stored"
    assert any("contradicts the stored calibration" in r.getMessage() for r in caplog.records)
    # `recalibrate`: the next rest is the operator's word
    frames, _ = _case()
    pipe.recalibrate()
    t0 = frames[-1][0] + 1.0
    for i in range(150):
        disp.feed(t0 + i * 0.01, RawSample(NODE, (5000 + i) & 0xFFFF, *_still(i)))
    saved = store.load(NODE)
    assert saved is not None and saved != quiet and saved.source == "rest" and pipe.calibration == saved


def _still(i: int) -> tuple[int, int, int]:
    """Sums of a board at rest, z up, with a count of noise (oversample 8)."""
    rng = np.random.default_rng(i)
    noise = rng.integers(-8, 9, 3)
    return (512 * 8 + int(noise[0]), 512 * 8 + int(noise[1]), round(716.8 * 8) + int(noise[2]))


@pytest.mark.parametrize("kernel", KERNELS)
def test_the_velocity_is_unknown_until_the_first_rest(kernel: bool) -> None:
    """A node started with a calibration at hand (a preset) in the middle of a constant-velocity
    stretch cannot know it moves: its velocity sd is start_velocity_sd_mps, its position sd grows
    with it, and its state says so until the first rest."""
    cfg = config_mod.parse({})
    preset = Calibration((512.0,) * 3, (204.8,) * 3, (0.0, 0.0, 1.0), (1e-3,) * 3, 8, "rest", True, 0.0)  # type: ignore[arg-type]
    disp = Dispatcher(cfg, kernel=kernel)
    disp.add_pipeline(NodePipeline(NODE, config=cfg.pipeline, analog=cfg.analog(NODE), store=disp.store,
                                   preset=preset, kernel=kernel))  # fmt: skip
    disp.feed(0.0, Status(NODE, 1, Mode.RAW, 8, StatusFlag.STREAMING | StatusFlag.CALIBRATED, 10000))
    pipe = disp.pipelines[NODE]
    out = []
    for i in range(6):  # 0.05 s: shorter than a rest takes to be found (window_s + min_rest_s)
        out += disp.feed(0.01 * i, RawSample(NODE, i, *_still(i)))
    assert pipe.describe()["start"] == {"kind": "calibrated", "velocity_known": False}
    sd = out[-1].std[0]
    assert sd > 0.3  # 0.05 s at 10 m/s sd (before: 0.0 m, the start taken as a rest)
    for i in range(6, 100):
        out += disp.feed(0.01 * i, RawSample(NODE, i, *_still(i)))
    assert pipe.describe()["start"] == {"kind": "calibrated", "velocity_known": True}
    assert out[-1].std[0] < 0.01


def _window(accel_mps2: np.ndarray, seed: int = 0) -> Calibration:
    """RestAccumulator's result for 1 s at 100 Hz (oversample 8) of a board z up that feels
    `accel_mps2` (100 samples, the same on x, y and z: a diagonal move, so that the axes agree)."""
    rng = np.random.default_rng(seed)
    acc = RestAccumulator(100, 0.01)
    for a in accel_mps2:
        g = np.array([a, a, a]) / 9.80665 + np.array([0.0, 0.0, 1.0])
        sums = np.round(8 * (512 + 204.8 * g) + rng.normal(0, 3, 3))  # about 0.4 counts per conversion
        acc.add(sums / 8)
    return acc.result(oversample=8, counts_per_g=np.full(3, 204.8), default_zero=np.full(3, 512.0))


def test_a_start_up_window_is_a_rest_only_if_its_spread_is_its_noise() -> None:
    """Calibration.at_rest: a gentle move's window (a 0.3 m/s^2 hump, well inside the rest bounds,
    its axes alike) is no rest; a still board and a hand's 8 Hz, 4 mg tremor are."""
    t = np.arange(100) * 0.01
    still, tremor, hump = np.zeros(100), 0.04 * np.sin(2 * np.pi * 8.0 * t), 0.3 * np.sin(np.pi * t)
    assert _window(still).at_rest and _window(tremor).at_rest
    moving = _window(hump)
    assert max(np.sqrt(moving.noise_var_mps2)) / 9.80665 < 0.02  # (the bounds alone take it for a rest)
    assert not moving.at_rest


def test_replay_of_a_log_cut_at_peak_velocity(tmp_path: pathlib.Path) -> None:
    """`accelbridge replay` of a candump log that starts at sample 300 (its STATUS first): the
    same pipeline, through the file reader and the CAN codec."""
    frames, truth = _case()
    status = next(m for _, m in frames if isinstance(m, Status))
    cut = [(frames[0][0], status)] + [(t, m) for t, m in frames if isinstance(m, RawSample) and m.seq >= 300]
    log = tmp_path / "cut.log"
    lines = []
    for t, m in cut:
        can_id, data = encode_can(m)
        lines.append(f"({t:.6f}) vcan0 {can_id:03X}#{data.hex().upper()}\n")
    log.write_text("".join(lines))
    out = io.BytesIO()
    summary: dict[str, Any] = replay(log, config_mod.parse({}), out)
    assert summary["nodes"][str(NODE)]["internal_errors"] == 0
    filtered = [e for e in map(json.loads, out.getvalue().splitlines()) if e["kind"] == "filtered"]
    last = filtered[-1]
    clean, _ = _join(0, False)
    error = float(np.linalg.norm(np.array(last["position"]) - (truth[last["seq"]] - truth[300])))
    assert error <= JOIN_SLACK_M + 2 * clean, error  # (before: 9 m)


def _clean_start_at_10khz(seed: int, start_velocity_sd_mps: float) -> float:
    """The final error of a clean start (at rest) of 9 s of the shuttle at 10 kHz: a rest, a move
    there and one back (their sensitivity errors cancel), a rest; the datasheet sensor; the still
    preset (its bias learner is the case)."""
    board = SimBoard(node=NODE, scenario=_shuttle(duration_s=9.0), sensor=profile("datasheet"),
                     timing=Timing(100, 8), seed=seed)  # fmt: skip
    frames = [(1.7e9 + t, m) for t, m in board.advance(9.0)]
    truth = [np.array(row.position) for row in board.truth]  # one per sample, in order (seq wraps at 6.6 s)
    disp = Dispatcher(config_mod.parse({"pipeline": {"start_velocity_sd_mps": start_velocity_sd_mps},
                                        "estimator": {"preset": "still"}}),
                      store=CalibrationStore(None), kernel=True)  # fmt: skip
    i = -1
    last: tuple[Any, np.ndarray] | None = None
    for t, m in frames:
        i += isinstance(m, RawSample)
        for e in disp.feed(t, m):
            if e.kind == "filtered":
                assert e.seq == m.seq  # (a filtered estimate is the sample just fed)
                last = (e, truth[i])
    assert last is not None
    return float(np.linalg.norm(np.array(last[0].position) - (last[1] - truth[0])))


@needs_kernel
def test_a_clean_start_at_10khz_ends_where_the_start_taken_as_at_rest_does() -> None:
    """At 10 kHz the bias learner commits a rest sample 2500 samples (a rest window) after it was
    taken: measured against the bias of then, it overshot by the whole window's learning and the
    bias grew from one rest to the next, from wherever the start left it (both starts; the held
    run's left it further out). Final errors before: 36, 358, 458 mm held and 0.6, 2.5, 358 mm
    with `start_velocity_sd_mps = 0`; after 0.2 to 0.4 mm both."""
    for seed in (2, 3, 4):
        old_start = _clean_start_at_10khz(seed, 0.0)
        held = _clean_start_at_10khz(seed, 10.0)
        assert old_start < 0.005, (seed, old_start)
        assert held <= max(2 * old_start, old_start + 0.005), (seed, held, old_start)
