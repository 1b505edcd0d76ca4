"""Pipeline input: valid but unexpected frames, absurd fixes, a calibration taken while
moving, non-finite arrival times, extreme periods, and settings changes of a running node.

Each test drives the real Dispatcher (both estimator implementations) or `accelbridge replay`
with frames built from protocol's own message classes."""

from __future__ import annotations

import json
import logging
import math
import pathlib

import jsonschema
import numpy as np
import orjson
import pytest

from bridge import config as config_mod
from bridge.config import RecordConfig
from bridge.core.dispatch import Dispatcher
from bridge.pipeline import NodePipeline
from bridge.pipeline.calibration import CalibrationStore
from bridge.pipeline.node import FIX_GATE_CHI2, FIX_REANCHOR_S, NODE_STATES, PERIOD_MAX_US, PERIOD_MIN_US
from bridge.sinks.recorder import Recorder
from protocol import Axis, IntegratorFlag, Mode, Position, RawSample, Status, StatusFlag, Velocity
from tests.support import KERNELS, REPO, cli

SCHEMA = json.loads((REPO / "bridge" / "estimate.schema.json").read_text())
NODE = 9
PERIOD_US = 10000
REST = (8 * 512, 8 * 512, 8 * 717)  # flat and still: z reads 1 g
FLAGS = StatusFlag.CALIBRATED | StatusFlag.STREAMING
BOOT = FLAGS | StatusFlag.BOOTED


def _status(mode: Mode = Mode.RAW, *, period: int = PERIOD_US, oversample: int = 8, flags: StatusFlag = FLAGS,
            version: int = 1) -> Status:  # fmt: skip
    return Status(NODE, version, mode, oversample, flags, period)


def _dispatcher(kernel: bool, store: CalibrationStore | None = None, **pipeline: float) -> Dispatcher:
    cfg = config_mod.parse({"pipeline": pipeline})
    return Dispatcher(cfg, store=store or CalibrationStore(None), kernel=kernel)


def _rest(seq: int, rng: np.random.Generator, oversample: int = 8) -> RawSample:
    base = np.array(REST) * oversample // 8
    noise = rng.integers(-2, 3, 3)
    return RawSample(NODE, seq & 0xFFFF, *(int(v + d) for v, d in zip(base, noise, strict=True)))


def _check(estimates: list) -> None:
    for e in estimates:
        data = orjson.loads(e.to_json())  # what is published: a NaN would come out as null
        jsonschema.validate(data, SCHEMA)
        for key in ("position", "velocity", "acceleration", "std"):
            assert all(math.isfinite(v) for v in getattr(e, key)), (key, e)
        assert math.isfinite(e.t)


def _calibrated(kernel: bool, t0: float = 1000.0, **pipeline: float) -> tuple[Dispatcher, list]:
    """A raw node through its 1 s rest calibration and some running samples."""
    disp = _dispatcher(kernel, **pipeline)
    rng = np.random.default_rng(1)
    out = disp.feed(t0, _status(flags=BOOT))
    for s in range(150):
        out += disp.feed(t0 + s * 0.01, _rest(s, rng))
    pipe = disp.pipelines[NODE]
    assert pipe.state == "running" and pipe.calibration is not None
    return disp, out


# --- 1: messages that the node's mode does not accept ---------------------------------------


@pytest.mark.parametrize("kernel", KERNELS)
def test_integrator_frames_from_a_raw_node_are_counted_not_fatal(kernel: bool) -> None:
    """The six-frame crash: POSITION x,y,z plus VELOCITY x,y,z for one seq from a calibrated raw node."""
    disp, _ = _calibrated(kernel)
    out = []
    for axis in Axis:
        out += disp.feed(3.0, Position(NODE, 150, axis, IntegratorFlag(0), 1000))
        out += disp.feed(3.0, Velocity(NODE, 150, axis, IntegratorFlag(0), 10))
    pipe = disp.pipelines[NODE]
    assert out == [] and pipe.counters.wrong_mode == 6 and pipe.counters.internal_errors == 0
    rng = np.random.default_rng(2)
    more = [e for s in range(150, 160) for e in disp.feed(3.0, _rest(s, rng))]
    assert more and pipe.state == "running"  # the raw stream goes on as before
    _check(more)


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("mode", [Mode.POSITION, Mode.IDLE])
def test_raw_samples_in_position_or_idle_mode_are_counted_not_fatal(kernel: bool, mode: Mode) -> None:
    disp, _ = _calibrated(kernel)
    disp.feed(3.0, _status(mode))
    rng = np.random.default_rng(3)
    out = [e for s in range(150, 170) for e in disp.feed(3.0, _rest(s, rng))]
    pipe = disp.pipelines[NODE]
    assert out == [] and pipe.counters.wrong_mode == 20 and pipe.counters.internal_errors == 0
    assert pipe.state == ("running" if mode is Mode.POSITION else "idle")


def _write_log(path: pathlib.Path, frames: list[tuple[float, object]]) -> pathlib.Path:
    """A candump log written by the bridge's own recorder (what `record` makes of a UART source)."""
    rec = Recorder(RecordConfig(path))
    for t, msg in frames:
        rec.record_message(t, msg, "uart0")  # type: ignore[arg-type]
    rec.stop()
    assert rec.path is not None and rec.path.exists()  # <stem>-<start>-<n><suffix>: never overwritten
    return rec.path


def _calibrating_frames(t0: float = 1000.0) -> list[tuple[float, object]]:
    rng = np.random.default_rng(4)
    return [(t0, _status(flags=BOOT)), *((t0 + s * 0.01, _rest(s, rng)) for s in range(150))]


def test_replay_of_a_mode_switch_log_exits_0(tmp_path: pathlib.Path) -> None:
    frames = _calibrating_frames()
    frames += [(2.6, _status(Mode.POSITION)), (2.61, _rest(150, np.random.default_rng(5)))]
    frames += [(2.62, cls(NODE, 151, axis, IntegratorFlag(0), 5)) for axis in Axis for cls in (Position, Velocity)]
    log = _write_log(tmp_path / "switch.log", frames)
    result = cli("replay", str(log), "--out", str(tmp_path / "out.jsonl"))
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stderr.strip().splitlines()[-1])
    assert summary["nodes"][str(NODE)]["wrong_mode"] == 1
    lines = [json.loads(x) for x in (tmp_path / "out.jsonl").read_text().splitlines()]
    assert len(lines) > 40
    for e in lines:
        jsonschema.validate(e, SCHEMA)


def test_an_internal_error_restarts_only_that_node() -> None:
    """The last-resort guard: an exception inside one node's pipeline is counted and logged, that
    node restarts its timeline, the others go on."""
    disp = _dispatcher(False)
    rng = np.random.default_rng(6)
    other = 10
    disp.feed(0.0, _status(flags=BOOT))
    disp.feed(0.0, Status(other, 1, Mode.RAW, 8, BOOT, PERIOD_US))
    for s in range(120):
        disp.feed(s * 0.01, _rest(s, rng))
        disp.feed(s * 0.01, RawSample(other, s, *REST))
    broken = disp.pipelines[NODE]

    def boom(*args: object) -> list:
        raise ZeroDivisionError("a bug")

    broken._step_raw = boom  # type: ignore[method-assign]  # noqa: SLF001  a bug in this node's path (fast or not), not a stub of what is tested
    for s in range(120, 125):
        assert disp.feed(s * 0.01, _rest(s, rng)) == []
    assert broken.counters.internal_errors == 5
    assert disp.pipelines[other].counters.internal_errors == 0
    assert disp.feed(1.3, RawSample(other, 130, *REST))  # the other node still estimates
    del broken._step_raw  # noqa: SLF001  the bug goes away: the node works again, on a new timeline
    assert broken.state in NODE_STATES
    assert broken._seq.last is None  # noqa: SLF001  the timeline restarts: no seq kept


def test_the_guard_logs_rate_limited(caplog: pytest.LogCaptureFixture) -> None:
    disp = _dispatcher(False)
    disp.feed(0.0, _status(flags=BOOT))
    pipe = disp.pipelines[NODE]

    def boom(*args: object) -> list:
        raise KeyError("a bug")

    pipe._on_raw = boom  # type: ignore[method-assign]  # noqa: SLF001  a bug in this node's path
    with caplog.at_level(logging.ERROR, logger="accelbridge.dispatch"):
        for s in range(50):
            disp.feed(0.0, RawSample(NODE, s, *REST))
    assert pipe.counters.internal_errors == 50
    assert len([r for r in caplog.records if "internal error" in r.getMessage()]) == 1


# --- 6: fixes ---------------------------------------------------------------------------------


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize(
    ("position", "sd", "reason"),
    [
        ((1e308, -1e308, 1e308), 0.001, "out_of_bounds"),
        ((2e6, 0.0, 0.0), 1.0, "out_of_bounds"),
        ((0.0, 0.0, 0.0), 0.0, "out_of_bounds"),
        ((0.0, 0.0, 0.0), 2e4, "out_of_bounds"),
        ((math.nan, 0.0, 0.0), 0.1, "out_of_bounds"),
        ((0.0, 0.0, 0.0), math.inf, "out_of_bounds"),
        ((5e5, 0.0, 0.0), 0.001, "innovation"),  # in bounds, but 5e5 m from where the filter knows it is
        ((0.0, 3.0, 0.0), 0.01, "innovation"),
    ],
)
def test_absurd_fixes_are_refused(kernel: bool, position: tuple, sd: float, reason: str) -> None:
    disp, _ = _calibrated(kernel)
    pipe = disp.pipelines[NODE]
    before = pipe.filter_state()
    result = pipe.apply_fix(np.array(position), np.full(3, sd))
    assert not result and result.reason == reason
    assert pipe.counters.fixes == 0 and pipe.counters.fixes_refused == 1
    after = pipe.filter_state()
    assert before is not None and after is not None
    np.testing.assert_array_equal(before[0], after[0])
    rng = np.random.default_rng(7)
    out = [e for s in range(150, 160) for e in disp.feed(3.0, _rest(s, rng))]
    _check(out)
    assert max(abs(v) for e in out for v in e.position) < 0.01


@pytest.mark.parametrize("kernel", KERNELS)
def test_a_plausible_fix_after_long_dead_reckoning_is_taken(kernel: bool) -> None:
    """Far from the believed position, but the filter's covariance says that is possible."""
    disp, _ = _calibrated(kernel)
    pipe = disp.pipelines[NODE]
    state = pipe.filter_state()
    assert state is not None
    x, p = state
    p = p.copy()
    p[:, 0, 0] = 400.0  # 20 m sd after a long move without rests
    pipe.set_filter_state(x, p)
    result = pipe.apply_fix(np.array([30.0, -25.0, 5.0]), np.full(3, 0.05))
    assert result and result.reason == ""
    after = pipe.filter_state()
    assert after is not None and abs(after[0][0, 0] - 30.0) < 0.1
    assert pipe.counters.fixes == 1


@pytest.mark.parametrize("kernel", KERNELS)
def test_the_gate_sits_at_its_chi_square(kernel: bool) -> None:
    """One axis 1 m sd: a fix 8 sigma off, or just beyond sqrt(FIX_GATE_CHI2) (4.6), is refused;
    one just inside is taken. (A gate 10 times wider, 14.5 sigma, would take the first two.)"""
    disp, _ = _calibrated(kernel)
    pipe = disp.pipelines[NODE]
    state = pipe.filter_state()
    assert state is not None
    x, p = state
    p[:, 0, 0] = 1.0  # position variance 1 m^2 on every axis
    pipe.set_filter_state(x, p)
    sd = 1e-3
    edge = math.sqrt(FIX_GATE_CHI2 * (1.0 + sd * sd))  # in filter sigmas, with the fix's own variance
    for k, taken in ((8.0 / edge, False), (1.02, False), (0.98, True)):
        z = x[:, 0] + np.array([k * edge, 0.0, 0.0])
        result = pipe.apply_fix(z, np.full(3, sd))
        assert bool(result) is taken and result.reason == ("" if taken else "innovation"), (k, result)
    assert pipe.counters.fixes == 1 and pipe.counters.fixes_refused == 2 and pipe.counters.fixes_reanchored == 0


def _rest_for(disp: Dispatcher, s: int, samples: int, rng: np.random.Generator) -> int:
    """`samples` more rest samples (0.01 s each) from seq `s`: board time passes between fixes."""
    for k in range(s, s + samples):
        disp.feed(1000.0 + k * 0.01, _rest(k, rng))
    return s + samples


@pytest.mark.parametrize("kernel", KERNELS)
def test_a_source_that_keeps_saying_the_same_thing_is_believed(kernel: bool) -> None:
    """An over-confident filter (a wrong origin) refuses the first fixes; once they have agreed
    for FIX_REANCHOR_S of board time they re-anchor it, and an agreeing fix after that passes the
    gate by itself. Any number of them at one instant (a burst) does not."""
    disp, _ = _calibrated(kernel)
    pipe = disp.pipelines[NODE]
    target = np.array([0.0, 3.0, 0.0])
    assert {pipe.apply_fix(target, np.full(3, 0.01)).reason for _ in range(20)} == {"innovation"}
    rng = np.random.default_rng(7)
    s, results = 150, []
    while not (results and results[-1]) and len(results) < 10:
        s = _rest_for(disp, s, 50, rng)
        results.append(pipe.apply_fix(target, np.full(3, 0.01)))
    assert [r.reason for r in results] == ["innovation"] * (math.ceil(FIX_REANCHOR_S / 0.5) - 1) + [""]
    assert pipe.counters.fixes_reanchored == 1 and pipe.counters.fixes == 1
    after = pipe.filter_state()
    assert after is not None and np.allclose(after[0][:, 0], target, atol=0.02)
    assert pipe.apply_fix(target, np.full(3, 0.01))  # agrees now: no refusal, no re-anchoring
    assert pipe.counters.fixes_reanchored == 1
    out = [e for k in range(s, s + 10) for e in disp.feed(1000.0 + k * 0.01, _rest(k, rng))]
    _check(out)
    assert np.allclose(out[-1].position, target, atol=0.02)


def test_an_accepted_fix_or_a_disagreeing_one_ends_the_streak() -> None:
    disp, _ = _calibrated(False)
    pipe = disp.pipelines[NODE]
    rng = np.random.default_rng(7)
    s = 150
    for _ in range(2):  # 1.2 s of refusals, a fix where the node is, 1.2 s more: never 1.5 s in a row
        for _ in range(4):
            assert not pipe.apply_fix(np.array([0.0, 3.0, 0.0]), np.full(3, 0.01))
            s = _rest_for(disp, s, 40, rng)
        assert pipe.apply_fix(np.array([0.0, 0.001, 0.0]), np.full(3, 0.01))  # where it is: taken, streak ended
    for k in range(12):  # 3 s of fixes 3 m off, but each side in turn: they do not agree
        assert not pipe.apply_fix(np.array([0.0, 3.0 if k % 2 else -3.0, 0.0]), np.full(3, 0.01))
        s = _rest_for(disp, s, 25, rng)
    assert pipe.counters.fixes_reanchored == 0


# --- 10: a calibration while moving -------------------------------------------------------------


def _moving(seq: int) -> RawSample:
    """Moved to and fro along x at 2 Hz (at 100 Hz sampling): 0.14 g rms."""
    swing = int(40 * 8 * math.sin(seq * 2 * math.pi / 50))
    return RawSample(NODE, seq & 0xFFFF, REST[0] + swing, REST[1], REST[2])


@pytest.mark.parametrize("kernel", KERNELS)
def test_a_moving_start_waits_for_a_rest(kernel: bool, caplog: pytest.LogCaptureFixture) -> None:
    disp = _dispatcher(kernel)
    rng = np.random.default_rng(8)
    disp.feed(0.0, _status(flags=BOOT))
    with caplog.at_level(logging.WARNING, logger="accelbridge.pipeline"):
        for s in range(300):  # 3 s of motion: not a calibration
            disp.feed(s * 0.01, _moving(s))
    pipe = disp.pipelines[NODE]
    assert pipe.state == "calibrating" and pipe.calibration is None
    assert pipe.counters.calibration_moving >= 2
    assert len([r for r in caplog.records if "moving" in r.getMessage()]) == 1  # said once, with a deadline
    assert "10 s" in caplog.records[0].getMessage() or "10.0 s" in caplog.records[0].getMessage()
    for s in range(300, 600):  # then it rests: that rest calibrates it
        disp.feed(s * 0.01, _rest(s, rng))
    cal = pipe.calibration
    assert pipe.state == "running" and cal is not None and cal.at_rest and cal.source == "rest"


@pytest.mark.parametrize("kernel", KERNELS)
def test_a_noisy_sensor_at_rest_is_not_taken_for_a_move(kernel: bool, tmp_path: pathlib.Path) -> None:
    """0.1 g of white noise per conversion fails calibration.py's rest bound, but its block means
    do not wander: it calibrates in its first second, as before (and is not stored as a rest)."""
    disp = _dispatcher(kernel, CalibrationStore(tmp_path))
    rng = np.random.default_rng(18)
    disp.feed(0.0, _status(oversample=1, flags=BOOT))
    for s in range(100):
        noisy = np.clip(np.rint(np.array(REST) / 8 + rng.normal(0, 20, 3)), 0, 1023)
        disp.feed(s * 0.01, RawSample(NODE, s, *(int(v) for v in noisy)))
    pipe = disp.pipelines[NODE]
    cal = pipe.calibration
    assert pipe.state == "running" and cal is not None and not cal.at_rest and cal.source == "rest"
    assert pipe.counters.calibration_moving == 0 and CalibrationStore(tmp_path).load(NODE) is None


@pytest.mark.parametrize("kernel", KERNELS)
def test_a_moving_start_past_the_deadline_is_accepted_loudly(kernel: bool, caplog: pytest.LogCaptureFixture) -> None:
    disp = _dispatcher(kernel, calibration_deadline_s=2.0)
    disp.feed(0.0, _status(flags=BOOT))
    with caplog.at_level(logging.WARNING, logger="accelbridge.pipeline"):
        for s in range(400):
            disp.feed(s * 0.01, _moving(s))
    pipe = disp.pipelines[NODE]
    cal = pipe.calibration
    assert cal is not None and not cal.at_rest and cal.source == "moving_start"
    assert pipe.describe()["calibration"]["source"] == "moving_start"
    assert pipe.state == "running"
    assert any("moving_start" in r.getMessage() for r in caplog.records)


@pytest.mark.parametrize("kernel", KERNELS)
def test_a_moving_start_uses_the_stored_calibration(kernel: bool, tmp_path: pathlib.Path) -> None:
    store = CalibrationStore(tmp_path)
    disp, _ = _calibrated(kernel)
    stored = disp.pipelines[NODE].calibration
    assert stored is not None
    store.save(NODE, stored)
    disp = _dispatcher(kernel, store)
    disp.feed(0.0, _status(flags=BOOT))
    for s in range(110):
        disp.feed(s * 0.01, _moving(s))
    cal = disp.pipelines[NODE].calibration
    assert cal is not None and cal.source == "stored" and disp.pipelines[NODE].state == "running"


# --- 13a: arrival times -------------------------------------------------------------------------


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 1e300, -1e300])
def test_a_non_finite_or_absurd_arrival_time_never_becomes_a_sample_time(kernel: bool, bad: float) -> None:
    disp = _dispatcher(kernel)
    rng = np.random.default_rng(9)
    disp.feed(bad, _status(flags=BOOT))
    out = []
    for s in range(5):
        out += disp.feed(bad, _rest(s, rng))
    pipe = disp.pipelines[NODE]
    assert pipe.counters.bad_time == 5 and pipe.counters.samples == 0
    for s in range(5, 200):
        out += disp.feed(1000.0 + s * 0.01, _rest(s, rng))
    assert out and out[0].t == pytest.approx(1000.0 + 0.05)  # the first finite time anchors the timeline
    first_filtered = next(e for e in out if e.kind == "filtered")  # (smoothed ones: the calibration's samples)
    assert first_filtered.t == pytest.approx(1000.0 + 1.04)  # the 100th sample completes the calibration
    _check(out)
    # a reboot (seq far back) needs a new anchor: a bad time then waits for a good one again
    out = disp.feed(bad, _rest(3, rng)) + disp.feed(bad, _rest(4, rng))
    assert out == [] and pipe.counters.bad_time == 7
    disp.feed(2000.0, _rest(5, rng))
    assert pipe._clock is not None and pipe._clock.t0 == 2000.0  # noqa: SLF001  the anchor, which no output shows until a sample


def test_a_nan_timestamp_through_replay_is_not_published(tmp_path: pathlib.Path) -> None:
    frames = _calibrating_frames(t0=math.nan)
    rng = np.random.default_rng(10)
    frames += [(1000.0 + s * 0.01, _rest(s, rng)) for s in range(150, 300)]
    log = _write_log(tmp_path / "nan.log", frames)
    result = cli("replay", str(log), "--out", str(tmp_path / "out.jsonl"))
    assert result.returncode == 0, result.stderr
    lines = [json.loads(x) for x in (tmp_path / "out.jsonl").read_text().splitlines()]
    assert lines
    for e in lines:
        jsonschema.validate(e, SCHEMA)
        assert isinstance(e["t"], float) and 1000.0 <= e["t"] < 1010.0


# --- 13b: periods -------------------------------------------------------------------------------


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("period", [2**32 - 1, PERIOD_MAX_US + 1, PERIOD_MIN_US - 1, 1])
def test_an_unsupported_period_is_a_state_not_a_diverging_filter(kernel: bool, period: int) -> None:
    disp = _dispatcher(kernel)
    rng = np.random.default_rng(11)
    disp.feed(0.0, _status(period=period, flags=BOOT))
    out = [e for s in range(300) for e in disp.feed(s * 0.01, _rest(s, rng))]
    pipe = disp.pipelines[NODE]
    assert out == [] and pipe.state == "unsupported" and pipe.counters.unsupported == 300
    assert "period_us" in pipe.describe()["reason"]
    disp.feed(3.0, _status(flags=BOOT))  # a supported period again: the node starts over
    assert pipe.state == "calibrating"


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("period", [PERIOD_MIN_US, PERIOD_MAX_US])
def test_the_extreme_supported_periods_publish_finite_estimates(kernel: bool, period: int) -> None:
    disp = _dispatcher(kernel, calibration_s=0.05 if period == PERIOD_MIN_US else 20.0)
    rng = np.random.default_rng(12)
    disp.feed(0.0, _status(period=period, flags=BOOT))
    out = []
    for s in range(700):
        out += disp.feed(s * period * 1e-6, _rest(s, rng) if s % 50 else _moving(s))
        assert disp.pipelines[NODE].state in NODE_STATES
    assert out
    _check(out)


@pytest.mark.parametrize("kernel", KERNELS)
def test_repeated_divergence_shows_in_the_state(kernel: bool) -> None:
    """Gaps so long that every prediction blows up: the state says so instead of `running`."""
    disp = _dispatcher(kernel)
    rng = np.random.default_rng(13)
    disp.feed(0.0, _status(period=1_000_000, flags=BOOT))  # 1 s: the calibration takes two samples
    out = [e for s in range(10) for e in disp.feed(float(s), _rest(s, rng))]
    pipe = disp.pipelines[NODE]
    assert pipe.state == "running" and out
    seq, states = 10, []
    with np.errstate(over="ignore", invalid="ignore"):
        for _ in range(20):
            seq += 30000  # each a gap of 30000 samples (8 h): a prediction that diverges
            out += disp.feed(3.0, _rest(seq, rng))
            out += disp.feed(3.0, _rest(seq + 1, rng))
            seq += 1
            states.append(pipe.describe()["state"])
    assert pipe.counters.diverged >= 10
    assert set(states) == {"diverged"}
    _check(out)


# --- 14a: settings changes of a running node ----------------------------------------------------


@pytest.mark.parametrize("kernel", KERNELS)
def test_a_period_change_keeps_the_estimate(kernel: bool) -> None:
    disp, _ = _calibrated(kernel)
    pipe = disp.pipelines[NODE]
    pipe.apply_fix(np.array([0.0005, 0.0, 0.0]), np.full(3, 0.0005))  # somewhere not the origin
    cal = pipe.calibration
    state = pipe.filter_state()
    assert state is not None
    disp.feed(3.0, _status(period=20000))
    assert pipe.calibration is cal and pipe.state == "running"
    after = pipe.filter_state()
    assert after is not None
    np.testing.assert_array_equal(after[0], state[0])
    np.testing.assert_array_equal(after[1], state[1])
    rng = np.random.default_rng(14)
    out = [e for s in range(500, 510) for e in disp.feed(50.0 + (s - 500) * 0.02, _rest(s, rng))]
    filtered = [e for e in out if e.kind == "filtered"]
    assert len(filtered) == 10 and filtered[0].t == 50.0  # the new anchor: the next sample's time
    assert filtered[1].t - filtered[0].t == pytest.approx(0.02)
    assert pipe.counters.calibrations == 1 and pipe.counters.restarts == 1


@pytest.mark.parametrize("kernel", KERNELS)
def test_an_oversample_change_keeps_the_calibration_and_rescales_its_noise(kernel: bool) -> None:
    disp, _ = _calibrated(kernel)
    pipe = disp.pipelines[NODE]
    cal = pipe.calibration
    assert cal is not None
    disp.feed(3.0, _status(oversample=32))
    assert pipe.calibration is cal and pipe.state == "running" and pipe.counters.calibrations == 1
    np.testing.assert_allclose(pipe._r, cal.noise_var_for(32))  # noqa: SLF001  the R the filter uses after the oversample change
    rng = np.random.default_rng(15)
    out = [e for s in range(150, 180) for e in disp.feed(3.0, _rest(s, rng, oversample=32))]
    assert len([e for e in out if e.kind == "filtered"]) == 30
    assert pipe.counters.bad_value == 0  # sums up to 32 * 1023 are in range now
    _check(out)
    assert max(abs(v) for e in out for v in e.position) < 0.01


@pytest.mark.parametrize("kernel", KERNELS)
def test_a_mode_change_keeps_the_calibration_and_starts_a_new_origin(kernel: bool) -> None:
    disp, _ = _calibrated(kernel)
    pipe = disp.pipelines[NODE]
    cal = pipe.calibration
    disp.feed(3.0, _status(Mode.POSITION))
    assert pipe.state == "running"
    out = []
    for seq in range(10):
        for axis in Axis:
            out += disp.feed(4.0 + seq * 0.01, Position(NODE, seq, axis, IntegratorFlag(0), 0))
            out += disp.feed(4.0 + seq * 0.01, Velocity(NODE, seq, axis, IntegratorFlag(0), 0))
    assert len(out) == 10
    disp.feed(5.0, _status(Mode.RAW))  # back to raw: no second rest calibration
    assert pipe.calibration is cal and pipe.state == "running" and pipe.counters.calibrations == 1
    rng = np.random.default_rng(16)
    assert [e for s in range(0, 5) for e in disp.feed(6.0, _rest(s, rng)) if e.kind == "filtered"]


@pytest.mark.parametrize("kernel", KERNELS)
def test_a_protocol_version_mismatch_is_unsupported(kernel: bool) -> None:
    disp, _ = _calibrated(kernel)
    disp.feed(3.0, _status(version=2))
    pipe = disp.pipelines[NODE]
    rng = np.random.default_rng(17)
    assert [e for s in range(150, 160) for e in disp.feed(3.0, _rest(s, rng))] == []
    assert pipe.state == "unsupported" and pipe.counters.unsupported == 10
    assert "version" in pipe.describe()["reason"]


def test_states_are_documented() -> None:
    cfg = config_mod.parse({})
    pipe = NodePipeline(1, config=cfg.pipeline, analog=cfg.analog(1), store=CalibrationStore(None))
    assert pipe.state in NODE_STATES
    assert set(NODE_STATES) == {"waiting_status", "calibrating", "running", "diverged", "idle", "unsupported"}
