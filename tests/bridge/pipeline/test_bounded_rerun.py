"""The rest policy's re-run in slices (estimator.Tracker, docs/decisions/bounded-rerun.md).

An accepted rest re-runs its segment on a copy of both filters over the following samples; the
same input with the whole re-run in the accepting call (rerun_steps past any segment) is the
reference. Sliced as finely as the catch-up deadline allows (rerun_steps = 1), the node must
give the same smoothed estimates in the same order, the same causal estimates (only later), and
the same final state, bit for bit; a retraction while the copy catches up changes only the
causal estimates it held, and only those samples'.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from bridge import config as config_mod
from bridge.evaluation import harness
from bridge.pipeline import estimator
from bridge.pipeline.node import interpreted_estimator
from device_sim import scenarios
from device_sim.board import SimBoard, Timing
from device_sim.sensor import profile
from protocol import Mode, RawSample

NODE = harness.NODE
OVERSAMPLE = 8
ONE_SHOT = 1 << 40


@dataclasses.dataclass
class _Counters:
    rewinds: int = 0
    truncated: int = 0
    bad_value: int = 0


def _input(scenario: str, rate: int, seed: int, duration: float) -> tuple[Any, list[RawSample]]:
    """A calibrated node's FilterParams for the handheld preset, and the scenario's samples."""
    sc = scenarios.get(scenario, seed=seed, duration_s=duration)
    board = SimBoard(node=NODE, scenario=sc, sensor=profile("datasheet"), timing=Timing(round(1e6 / rate), OVERSAMPLE),
                     mode=Mode.RAW, seed=seed)  # fmt: skip
    frames = list(harness._wire(board.advance(duration)))  # noqa: SLF001  the evaluation's own path to the wire
    disp = harness.evaluation_dispatcher(config_mod.parse({"estimator": {"preset": "handheld"}}), NODE)
    for t, msg in frames:
        disp.feed(t, msg)
    est = disp.pipelines[NODE]._est  # noqa: SLF001  its params: a real node's, calibration and all
    assert isinstance(est, estimator.MotionEstimator)
    return est.params, [m for _, m in frames if isinstance(m, RawSample)]


def _run(module: Any, params: Any, raws: list[RawSample], rerun_steps: int) -> dict[str, Any]:
    est = module.MotionEstimator(dataclasses.replace(params, rerun_steps=rerun_steps), node=NODE, counters=_Counters())
    filtered: dict[int, Any] = {}
    smoothed: list[Any] = []
    windows: list[tuple[int, int | None]] = []  # (accepting sample, retracting sample) per acceptance
    spread = 0  # calls that ended with a re-run under way
    caught = 0  # retractions that found a re-run under way
    for k, m in enumerate(raws):
        tr = est.tracker
        accepted, retracted, busy = tr.accepted, tr.retracted, tr.rerun is not None
        out = est.step_raw(k, m.seq, k * params.period_s, m.x, m.y, m.z)
        assert out is not None
        if tr.accepted > accepted:
            windows.append((k, None))
        if tr.retracted > retracted:
            windows[-1] = (windows[-1][0], k)
            caught += busy
        spread += tr.rerun is not None
        for e in out:
            if e.kind == "filtered":
                assert e.seq not in filtered, "one causal estimate per sample"
                filtered[e.seq] = e
            else:
                smoothed.append(e)
    smoothed += est.drain()
    x, p, _, _ = est.state()
    return {"filtered": filtered, "smoothed": smoothed, "x": x, "p": p, "windows": windows, "spread": spread,
            "caught": caught, "accepted": est.tracker.accepted, "retracted": est.tracker.retracted}  # fmt: skip


def _fields(e: Any) -> tuple[Any, ...]:
    return (e.seq, e.t, e.kind, e.position, e.velocity, e.acceleration, e.std, e.stationary)


@pytest.mark.parametrize(("scenario", "rate", "seed"), [("handheld", 250, 0), ("slow_moves", 250, 1)])
def test_a_re_run_in_slices_gives_the_one_shot_s_estimates_and_state_bit_for_bit(scenario: str, rate: int,
                                                                               seed: int) -> None:  # fmt: skip
    params, raws = _input(scenario, rate, seed, 20.0)
    one = _run(estimator, params, raws, ONE_SHOT)
    sliced = _run(estimator, params, raws, 1)
    assert one["spread"] == 0 and sliced["spread"] > 10 * one["accepted"] > 0  # the re-runs did span calls
    assert sliced["windows"] == one["windows"]  # the same decisions
    assert [_fields(e) for e in sliced["smoothed"]] == [_fields(e) for e in one["smoothed"]]
    assert len(one["smoothed"]) > len(raws) // 3
    assert np.array_equal(sliced["x"], one["x"]) and np.array_equal(sliced["p"], one["p"])
    assert sorted(sliced["filtered"]) == sorted(one["filtered"]) == [m.seq for m in raws]
    # only a retraction while the copy caught up changes causal estimates: those it held
    held = {raws[k].seq for a, r in one["windows"] if r is not None for k in range(a, r)}
    differ = {s for s, e in one["filtered"].items() if _fields(e) != _fields(sliced["filtered"][s])}
    assert differ <= held, sorted(differ - held)[:5]
    if not held:
        assert not differ


def test_a_retraction_while_the_copy_catches_up_and_the_interpreted_module_agree() -> None:
    """A run with retractions, sliced: compiled and interpreted alike (1e-9), and the held
    samples' estimates (the retracted rest's, from the motion's re-run) finite and marked as the
    live decision had them."""
    params, raws = _input("handheld", 250, 2, 20.0)
    sliced = _run(estimator, params, raws, 1)
    one = _run(estimator, params, raws, ONE_SHOT)
    assert sliced["retracted"] == one["retracted"] >= 1, "no retraction in this input: choose another seed"
    assert sliced["caught"] >= 1 and one["caught"] == 0
    assert np.array_equal(sliced["x"], one["x"]) and np.array_equal(sliced["p"], one["p"])
    for a, r in sliced["windows"]:
        if r is not None:
            for k in range(a, r):
                e = sliced["filtered"][raws[k].seq]
                assert np.all(np.isfinite(e.position)) and e.stationary
    interp = _run(interpreted_estimator(), params, raws, 1)
    assert sorted(interp["filtered"]) == sorted(sliced["filtered"])
    for s, e in sliced["filtered"].items():
        np.testing.assert_allclose(interp["filtered"][s].position, e.position, rtol=0, atol=1e-9)
        np.testing.assert_allclose(interp["filtered"][s].std, e.std, rtol=0, atol=1e-9)
    assert [e.seq for e in interp["smoothed"]] == [e.seq for e in sliced["smoothed"]]
    np.testing.assert_allclose(interp["x"], sliced["x"], rtol=0, atol=1e-9)
