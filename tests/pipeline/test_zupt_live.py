"""`[pipeline] rest_detector = "zupt"`: issue 14's detector in the live pipeline
(bridge/pipeline/zupt_estimator.py around zupt.ZuptTracker).

The live node, fed the simulator's frames through the CAN codec and the Dispatcher, must give
what `accelbridge evaluate --detector new` measures offline (zupt.track over the same
calibrated samples): the same causal estimates and the same smoothed passes, to 1e-9. Then
what a live stream has and an array does not: gaps, fixes, a restart after a divergence, a
smoother budget that truncates, and the key's own validation.
"""

from __future__ import annotations

import numpy as np
import pytest

from bridge import config as config_mod
from bridge.errors import ConfigError
from bridge.evaluation import harness
from bridge.pipeline import EstimateKind, zupt
from bridge.pipeline.units import G0, counts_to_mps2, mean_counts
from bridge.pipeline.zupt_estimator import ZuptEstimator, zupt_config
from device_sim import scenarios
from device_sim.board import SimBoard, Timing
from device_sim.sensor import profile
from protocol import Mode, RawSample

NODE = harness.NODE
OVERSAMPLE = 8


def _config(**pipeline: object) -> config_mod.Config:
    return config_mod.parse({"pipeline": {"rest_detector": "zupt", **pipeline}})


def _frames(scenario: str, rate: float, seed: int, duration: float) -> tuple[SimBoard, scenarios.Scenario, list]:
    sc = scenarios.get(scenario, seed=seed, duration_s=duration)
    board = SimBoard(node=NODE, scenario=sc, sensor=profile("datasheet"), timing=Timing(round(1e6 / rate), OVERSAMPLE),
                     mode=Mode.RAW, seed=seed)  # fmt: skip
    return board, sc, list(harness._wire(board.advance(duration)))  # noqa: SLF001  the evaluation's own path to the wire


def _live(cfg: config_mod.Config, frames: list) -> tuple[dict, dict, dict, list[RawSample], object]:
    disp = harness.evaluation_dispatcher(cfg, NODE)  # a rest calibration first, as a board gets
    filtered: dict[int, np.ndarray] = {}
    smoothed: dict[int, np.ndarray] = {}
    sd_smoothed: dict[int, np.ndarray] = {}
    raws = []
    for t, msg in frames:
        if isinstance(msg, RawSample):
            raws.append(msg)
        for e in [*disp.feed(t, msg)]:
            if e.kind == EstimateKind.FILTERED:
                assert e.seq not in filtered  # one causal estimate per sample
                filtered[e.seq] = np.array(e.position)
            else:
                smoothed[e.seq], sd_smoothed[e.seq] = np.array(e.position), np.array(e.std)  # a later pass supersedes
    for e in disp.drain():
        smoothed[e.seq], sd_smoothed[e.seq] = np.array(e.position), np.array(e.std)
    return filtered, smoothed, sd_smoothed, raws, disp.pipelines[NODE]


@pytest.mark.parametrize(("scenario", "rate", "seed"), [("handheld", 100, 0), ("slow_moves", 250, 1)])
def test_the_live_node_gives_what_evaluate_measures_offline(scenario: str, rate: float, seed: int) -> None:
    cfg = _config()
    _, _, frames = _frames(scenario, rate, seed, 20.0)
    filtered, smoothed, sd_smoothed, raws, pipe = _live(cfg, frames)
    assert isinstance(pipe._est, ZuptEstimator)  # noqa: SLF001  which estimator the key chose
    cal = pipe.calibration
    # what evaluate's _new_detector does: the calibrated samples from the first filtered one
    raws = [m for m in raws if m.seq >= min(filtered)]
    zero, cpg, gravity = cal.arrays()
    f = np.array([counts_to_mps2(mean_counts((m.x, m.y, m.z), OVERSAMPLE), zero, cpg, np.zeros(3), cal.matrix())
                  for m in raws])  # fmt: skip
    tr = zupt.track(f, 1.0 / rate, noise_var=cal.noise_var_for(OVERSAMPLE), gravity=gravity * G0,
                    qc=cfg.pipeline.qc, config=zupt_config(cfg.pipeline.zupt_sd_mps, fitted=cal.matrix() is not None))  # fmt: skip
    seqs = [m.seq for m in raws]
    assert sorted(filtered) == seqs
    live_f = np.array([filtered[s] for s in seqs])
    np.testing.assert_allclose(live_f, tr.filtered, rtol=0, atol=1e-9)
    # the run moved, rested and was smoothed: the comparison is not of zeros
    assert len(tr.rests) >= 3 and np.max(np.abs(live_f)) > 0.1
    assert len(smoothed) > len(seqs) // 3
    report = pipe.describe()["rests"]  # the retained state reports the rests and the last tilt
    assert report["rests"] == pipe._est.tracker.accepted >= 1  # noqa: SLF001  the tracker's own count
    assert isinstance(report["last_tilt_deg"], float) and 0.0 <= report["last_tilt_deg"] < 10.0
    row = {s: i for i, s in enumerate(seqs)}
    for s, pos in smoothed.items():
        np.testing.assert_allclose(pos, tr.smoothed[row[s]], rtol=0, atol=1e-9)
        np.testing.assert_allclose(sd_smoothed[s], tr.std_smoothed[row[s]], rtol=0, atol=1e-9)


def test_the_default_key_keeps_the_window_detector_and_a_bad_value_is_one_line() -> None:
    assert config_mod.Config().pipeline.rest_detector == "window"
    with pytest.raises(ConfigError, match=r'pipeline.rest_detector.*"window" or "zupt" or "zupt-foot"'):
        config_mod.parse({"pipeline": {"rest_detector": "shoe"}})


def _fed(cfg: config_mod.Config, frames: list, *, drop: set[int] = frozenset(), fix_at: int | None = None) -> object:
    disp = harness.evaluation_dispatcher(cfg, NODE)
    pipe = disp.pipelines[NODE]
    out = []
    for t, msg in frames:
        if isinstance(msg, RawSample) and msg.seq in drop:
            continue
        out += disp.feed(t, msg)
        if fix_at is not None and isinstance(msg, RawSample) and msg.seq == fix_at:
            x, _ = pipe.filter_state()
            assert pipe.apply_fix(x[:, 0] + 0.01, np.full(3, 0.02))
    out += disp.drain()
    for e in out:
        assert np.all(np.isfinite(e.position)) and np.all(np.isfinite(e.std))
    return pipe, out


def test_gaps_fixes_and_a_small_smoother_budget_keep_it_running_and_bounded() -> None:
    _, _, frames = _frames("handheld", 100, 2, 15.0)
    # 30 samples lost in the middle of the run: filled, not published, the estimate goes on
    pipe, out = _fed(_config(), frames, drop=set(range(500, 530)), fix_at=800)
    seqs = {e.seq for e in out if e.kind == EstimateKind.FILTERED}
    assert not seqs & set(range(500, 530)) and max(seqs) > 1400
    assert pipe.counters.gaps == 1 and pipe.counters.fixes == 1
    assert any(e.kind == EstimateKind.SMOOTHED and e.seq > 800 for e in out)
    # a budget of 0.1 s of segment: long segments re-base (counted) and memory stays bounded
    small, out = _fed(_config(max_segment_s=0.1), frames)
    est = small._est  # noqa: SLF001  the bound is the property tested
    assert small.counters.truncated > 0
    assert est.history <= 10 + est.tracker.det.ring_len + 1


def test_a_divergence_restarts_the_zupt_estimator() -> None:
    _, _, frames = _frames("handheld", 100, 3, 6.0)
    disp = harness.evaluation_dispatcher(_config(), NODE)
    pipe = disp.pipelines[NODE]
    for t, msg in frames[:300]:
        disp.feed(t, msg)
    x, p = pipe.filter_state()
    assert pipe.state == "running"
    pipe.set_filter_state(x, p + np.eye(3) * 1e13)  # a blow-up: variances past DIVERGED_VAR
    after = []
    for t, msg in frames[300:]:
        after += disp.feed(t, msg)
    assert pipe.counters.diverged == 1
    assert isinstance(pipe._est, ZuptEstimator)  # noqa: SLF001  the restart keeps the detector
    assert after and all(np.all(np.isfinite(e.position)) for e in after)


@pytest.mark.parametrize("calibration", ["six-position", "rest"])
def test_the_new_detector_s_std_describes_its_error_on_stop_and_go(calibration: str) -> None:
    """Issue 14's honest std on a short case of evaluate's own (2 seeds, 30 s, 100 Hz). Before:
    with a six-position fit the median |error|/std was 0.10 (the pipeline's qc = 10: the std ten
    times the error); with the rest calibration alone and qc = 0.01 but no sensitivity term,
    2.07 with 49 % covered (a nominal sensitivity's error is a share of each displacement)."""
    cfg = config_mod.Config()
    runs = [harness.run_case("stop_and_go", "datasheet", 100, seed, 30.0, OVERSAMPLE, cfg, calibration=calibration,
                             detector="new") for seed in (0, 1)]  # fmt: skip
    row = harness.summarise(runs)[0]
    assert 0.3 <= row["zupt-smoothed_median_err_over_std"] <= 1.2, row
    assert row["zupt-smoothed_cover2sd"] >= 0.8, row
