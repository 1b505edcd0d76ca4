"""`[pipeline] rest_detector = "zupt"`: the rest policy's detector in the live pipeline
(estimator.MotionEstimator, the compiled port of zupt.ZuptTracker).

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
from bridge.evaluation import harness, zupt
from bridge.pipeline import EstimateKind
from bridge.pipeline.estimator import MotionEstimator
from bridge.pipeline.policy import zupt_config
from bridge.pipeline.units import G0, counts_to_mps2, mean_counts
from device_sim import scenarios
from device_sim.board import SimBoard, Timing
from device_sim.sensor import profile
from protocol import Mode, RawSample, Status, StatusFlag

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
    cfg = _config(start_velocity_sd_mps=0.0)  # the reference starts in the calibration's rest
    _, _, frames = _frames(scenario, rate, seed, 20.0)
    filtered, smoothed, sd_smoothed, raws, pipe = _live(cfg, frames)
    assert isinstance(pipe._est, MotionEstimator)  # noqa: SLF001  which estimator the key chose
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


def test_the_default_is_the_rest_policy_and_a_bad_value_is_one_line() -> None:
    assert config_mod.Config().pipeline.preset == "handheld"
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
    assert isinstance(pipe._est, MotionEstimator)  # noqa: SLF001  the restart keeps the detector
    assert after and all(np.all(np.isfinite(e.position)) for e in after)


@pytest.mark.parametrize("calibration", ["six-position", "rest"])
def test_the_new_detector_s_std_describes_its_error_on_stop_and_go(calibration: str) -> None:
    """The std describes the error, on a short case of evaluate's own (2 seeds, 30 s, 100 Hz). Before:
    with a six-position fit the median |error|/std was 0.10 (the pipeline's qc = 10: the std ten
    times the error); with the rest calibration alone and qc = 0.01 but no sensitivity term,
    2.07 with 49 % covered (a nominal sensitivity's error is a share of each displacement)."""
    cfg = config_mod.Config()
    runs = [harness.run_case("stop_and_go", "datasheet", 100, seed, 30.0, OVERSAMPLE, cfg, calibration=calibration,
                             also=("handheld",)) for seed in (0, 1)]  # fmt: skip
    row = harness.summarise(runs)[0]
    assert 0.3 <= row["handheld-smoothed_median_err_over_std"] <= 1.2, row
    assert row["handheld-smoothed_cover2sd"] >= 0.8, row


# --- what an outside review found (helper-17's reproducers, 2026-12-15) --------------------------


def _tilt(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([0.0, np.sin(a), np.cos(a)]) * G0


def _status(period_us: int = 10000, oversample: int = OVERSAMPLE, booted: bool = True) -> Status:
    flags = StatusFlag.CALIBRATED | StatusFlag.STREAMING | (StatusFlag.BOOTED if booted else StatusFlag(0))
    return Status(node=NODE, version=1, mode=Mode.RAW, oversample=oversample, flags=flags, period_us=period_us)


def _raw(seq: int, f: np.ndarray, rng: np.random.Generator, n: int = OVERSAMPLE) -> RawSample:
    c = 512 + 204.8 * f / G0 + rng.normal(0, 0.01 * 204.8, 3)  # 10 mg of noise per sample
    c = np.clip(np.round(c * n), 0, 1023 * n).astype(int)
    return RawSample(NODE, seq & 0xFFFF, int(c[0]), int(c[1]), int(c[2]))


def _tilted_moves(tilts: list[float], period: float = 0.01) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """3 s still, then per entry a 1 s move along x (2 m/s^2 sine) while the board tilts about x by
    that many degrees, then 2 s still: specific forces and true positions."""
    fs: list[np.ndarray] = []
    truth: list[np.ndarray] = []
    pos, vel, ang = np.zeros(3), np.zeros(3), 0.0

    def emit(f: np.ndarray, a: np.ndarray) -> None:
        nonlocal pos, vel
        fs.append(f)
        vel = vel + a * period
        pos = pos + vel * period
        truth.append(pos.copy())

    for _ in range(int(3.0 / period)):
        emit(_tilt(ang), np.zeros(3))
    for tl in tilts:
        n = int(1.0 / period)
        for i in range(n):
            a = np.array([2.0 * np.sin(2 * np.pi * i / n), 0.0, 0.0])
            emit(_tilt(ang + tl * i / n) + a, a)
        ang += tl
        for _ in range(int(2.0 / period)):
            emit(_tilt(ang), np.zeros(3))
    return fs, truth


@pytest.mark.parametrize("rate", [250, 1000])
def test_a_still_board_stays_at_rest_after_its_calibration(rate: int) -> None:
    """The start-up rest's gravity was its first noisy sample: at 250 Hz and up the exit test
    ended the rest on noise and a phantom move of 4-8 cm followed."""
    rng = np.random.default_rng(0)
    disp = harness.evaluation_dispatcher(_config(), NODE)
    period = 1.0 / rate
    disp.feed(1.7e9, _status(period_us=round(period * 1e6)))
    filtered = []
    for i in range(int(3.0 * rate)):
        filtered += [e for e in disp.feed(1.7e9 + (i + 1) * period, _raw(i, _tilt(0.0), rng)) if e.kind == "filtered"]
    assert len(filtered) > rate  # past the 1 s calibration
    assert all(e.stationary for e in filtered)
    assert max(float(np.linalg.norm(e.position)) for e in filtered) < 1e-3


def test_a_retime_keeps_the_gravity_the_last_rest_levelled_to() -> None:
    """Three moves each tilting the board 3 degrees, then (at rest) a new oversample: the new
    tracker started from the calibration's gravity, 9 degrees stale, and ended 15 m off."""
    fs, truth = _tilted_moves([3.0, 3.0, 3.0, 0.0, 0.0])
    at = 300 + 3 * 300 + 150  # in the rest after the third tilted move
    finals = {}
    for retime in (False, True):
        rng = np.random.default_rng(0)
        disp = harness.evaluation_dispatcher(_config(), NODE)
        disp.feed(1.7e9, _status())
        last = None
        for i, f in enumerate(fs):
            t = 1.7e9 + (i + 1) * 0.01
            if retime and i == at:
                disp.feed(t, _status(oversample=16, booted=False))
            for e in disp.feed(t, _raw(i, f, rng, n=16 if retime and i >= at else OVERSAMPLE)):
                if e.kind == "filtered":
                    last = e
        assert last is not None
        finals[retime] = float(np.linalg.norm(np.array(last.position) - truth[last.seq]))
        report = disp.pipelines[NODE].describe()["rests"]
        assert report["rests"] >= 4, report  # the counts go on across the retime
    assert finals[True] < 0.2 and finals[True] < 2 * finals[False] + 0.05, finals


def test_a_long_gap_grows_the_std_and_a_ring_is_bounded_in_samples() -> None:
    rng = np.random.default_rng(1)
    fs, _ = _tilted_moves([0.0] * 5)
    disp = harness.evaluation_dispatcher(_config(), NODE)
    disp.feed(1.7e9, _status())
    before = after = None
    for i, f in enumerate(fs):
        if 350 <= i < 1350:  # 10 s lost from the middle of the first move
            continue
        for e in disp.feed(1.7e9 + (i + 1) * 0.01, _raw(i, f, rng)):
            if e.kind == "filtered":
                if i < 350:
                    before = e
                elif after is None:
                    after = e
    assert before is not None and after is not None
    assert min(after.std) > 100 * max(before.std) and min(after.std) > 1.0  # the position is not known
    # the END rewind ring at 10 kHz: 3 s would be 30,000 samples; held at the long window
    # (0.3 s, 3,000) there, at max_back_samples (2,000) at 1 kHz
    det = zupt.ZuptDetector(period_s=1e-4, noise_var=np.full(3, 1e-4), gravity=_tilt(0.0))
    assert det.ring_len == det.w_long == 3000
    det = zupt.ZuptDetector(period_s=1e-3, noise_var=np.full(3, 1e-4), gravity=_tilt(0.0))
    assert det.ring_len == 2000


def test_the_state_names_the_detector_and_is_republished_at_each_rest() -> None:
    _, _, frames = _frames("handheld", 100, 0, 12.0)
    disp = harness.evaluation_dispatcher(_config(rest_detector="zupt-foot"), NODE)
    pipe = disp.pipelines[NODE]
    changes = 0
    for t, msg in frames:
        disp.feed(t, msg)
        if pipe.changed and pipe.state == "running":
            pipe.changed = False  # what the service does once it has published the state
            changes += 1
    report = pipe.describe()["rests"]
    assert report["detector"] == "foot"
    assert report["rests"] >= 3 and changes >= report["rests"], (report, changes)
