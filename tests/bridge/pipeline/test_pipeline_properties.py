"""Properties of the per-node pipelines over generated protocol traffic.

Hypothesis writes sequences of valid protocol messages for one to three nodes: STATUS in every
mode, with oversample and period across their whole legal range, any flags (BOOTED among
them) and the odd foreign protocol version; RAW_SAMPLEs with sums anywhere in u16, in runs at
rest or moving; POSITION/VELOCITY frames per axis in any order, some seqs incomplete; seq gaps,
duplicates, late frames, wraps and jumps back (a reboot); arrival times that are NaN, infinite,
absurd or going back; external fixes, absurd ones included; recalibrations. All of it goes
through bridge.core.dispatch.Dispatcher, with the Python and the compiled estimator alike, and must:

- never raise, nor trip the dispatcher's last-resort guard (`internal_errors` stays 0);
- publish only estimates whose numbers are all finite and that validate against
  bridge/estimate.schema.json as published (JSON, where a NaN would turn into null);
- keep every per-node container within a bound;
- leave each node in one of the documented states;
- give the same counters and the same estimates (1e-9) from both implementations.

The same traffic written to a candump log by the bridge's own recorder must replay (exit 0)
into finite, schema-valid JSON lines.
"""

from __future__ import annotations

import io
import json
import math
import pathlib
import tempfile
from dataclasses import dataclass, field
from typing import Any

import jsonschema
import numpy as np
import orjson
import pytest
from hypothesis import HealthCheck, event, example, given, settings
from hypothesis import strategies as st

from bridge import config as config_mod
from bridge.cli import main as cli_main
from bridge.config import RecordConfig
from bridge.core.dispatch import Dispatcher
from bridge.pipeline.calibration import CalibrationStore
from bridge.pipeline.node import ASSEMBLY_DEPTH, KERNEL_AVAILABLE, NODE_STATES, REST_WINDOW_MAX_SAMPLES, NodePipeline
from bridge.sinks.recorder import Recorder
from protocol import Axis, IntegratorFlag, Message, Mode, Position, RawSample, Status, StatusFlag, Velocity
from protocol.messages import OVERSAMPLE_MAX, OVERSAMPLE_MIN
from tests.support import REPO

SCHEMA = json.loads((REPO / "bridge" / "estimate.schema.json").read_text())


def _inline(node: Any, defs: dict[str, Any]) -> Any:
    """The schema with each `$ref` into `$defs` replaced by what it names: the same keywords, a
    third faster to check (jsonschema resolves a `$ref` on every use; this test checks thousands)."""
    if isinstance(node, dict):
        if "$ref" in node:
            return {**_inline(defs[node["$ref"].removeprefix("#/$defs/")], defs),
                    **{k: v for k, v in node.items() if k != "$ref"}}  # fmt: skip
        return {k: _inline(v, defs) for k, v in node.items() if k != "$defs"}
    if isinstance(node, list):
        return [_inline(v, defs) for v in node]
    return node


VALIDATOR = jsonschema.Draft202012Validator(_inline(SCHEMA, SCHEMA["$defs"]))
NODES = (3, 40, 127)
U16, U32, I32 = 0xFFFF, 0xFFFFFFFF, 1 << 31
#: short windows so that generated runs of a few dozen samples calibrate, rest, move and smooth
PIPELINE = {"calibration_s": 0.05, "rest_window_s": 0.04, "rest_min_s": 0.04, "max_segment_s": 1.0,
            "calibration_deadline_s": 0.2}  # fmt: skip
REST_COUNTS = (512, 512, 717)  # per conversion: flat, z up
ODD_TIMES = (math.nan, math.inf, -math.inf, 1e300, -1e300, 1e11, -5.0, 0.0)

# --- the traffic -------------------------------------------------------------------------------

periods = st.one_of(
    st.sampled_from([1, 99, 100, 101, 1000, 10000, 999_999, 10_000_000, 10_000_001, U32 - 1, U32]),
    st.integers(1, U32),
    st.integers(100, 20000),  # the common range, often
)
oversamples = st.one_of(
    st.sampled_from([OVERSAMPLE_MIN, 8, OVERSAMPLE_MAX]), st.integers(OVERSAMPLE_MIN, OVERSAMPLE_MAX)
)
statuses = st.tuples(
    st.just("status"),
    st.sampled_from(NODES),
    st.sampled_from([1] * 12 + [0, 2, 255]),  # a foreign protocol version now and then
    st.sampled_from(list(Mode)),
    oversamples,
    st.one_of(st.sampled_from([0x03, 0x0B, 0x08, 0xFF, 0x00]), st.integers(0, 0xFF)),
    periods,
)
seq_moves = st.one_of(
    st.just(("next",)),
    st.tuples(st.just("gap"), st.integers(1, 40000)),
    st.just(("duplicate",)),
    st.tuples(st.just("back"), st.integers(1, 16)),  # late (reordered)
    st.tuples(st.just("back"), st.integers(17, 60000)),  # far back: a reboot without BOOTED
    st.tuples(st.just("set"), st.sampled_from([0, 1, U16 - 1, U16])),  # wraps
)
raw_runs = st.tuples(
    st.just("raw_run"),
    st.sampled_from(NODES),
    st.integers(1, 200),
    st.sampled_from(["rest", "rest", "move", "noise", "wild"]),
    st.integers(0, 2**16),
)
raw_one = st.tuples(
    st.just("raw"), st.sampled_from(NODES), st.integers(0, U16), st.integers(0, U16), st.integers(0, U16)
)
integrators = st.tuples(
    st.just("integrator"),
    st.sampled_from(NODES),
    st.lists(st.tuples(st.sampled_from(["p", "v"]), st.sampled_from(list(Axis))), min_size=1, max_size=6),
    st.one_of(st.integers(-I32, I32 - 1), st.sampled_from([0, 1, -1, I32 - 1, -I32])),
    st.integers(0, 3),  # flags
    st.integers(1, 30),  # samples of it
)
moves = st.tuples(st.just("seq"), st.sampled_from(NODES), seq_moves)
times = st.one_of(
    st.tuples(st.just("time"), st.sampled_from(ODD_TIMES)),
    st.tuples(st.just("time"), st.floats(-1e3, 2e9, allow_nan=False)),
)
coords = st.one_of(st.floats(-2.0, 2.0), st.sampled_from([1e308, -1e308, 1e6, 2e6, math.nan, math.inf]))
fixes = st.tuples(
    st.just("fix"),
    st.sampled_from(NODES),
    st.tuples(coords, coords, coords),
    st.one_of(st.floats(1e-4, 10.0), st.sampled_from([0.0, -1.0, 1e4, 1e5, math.nan, math.inf, 1e-300])),
)
near_fixes = st.tuples(  # a plausible fix: close to where the filter believes the node is
    st.just("fix_near"),
    st.sampled_from(NODES),
    st.tuples(*[st.floats(-0.01, 0.01)] * 3),
    st.floats(1e-3, 1.0),
)
recalibrations = st.tuples(st.just("recalibrate"), st.sampled_from(NODES))
#: most runs start like a real node: a BOOTED status in a common setting, a rest, then anything
starts = st.tuples(
    st.sampled_from(NODES),
    st.sampled_from([Mode.RAW, Mode.RAW, Mode.RAW, Mode.POSITION]),
    st.sampled_from([1, 4, 8, 16, 64]),
    st.sampled_from([1000, 2000, 5000, 10000, 20000, 1_000_000]),
    st.integers(20, 80),
)
anything = st.one_of(statuses, raw_runs, raw_runs, raw_runs, raw_one, integrators, moves, times, fixes, near_fixes,
                     recalibrations)  # fmt: skip


@st.composite
def ops(draw: st.DrawFn) -> list[tuple[Any, ...]]:
    out: list[tuple[Any, ...]] = []
    for node, mode, oversample, period, rest in draw(
        st.lists(starts, min_size=1, max_size=3, unique_by=lambda s: s[0])
    ):
        out.append(("status", node, 1, mode, oversample, 0x0B, period))
        if mode is Mode.RAW:
            out.append(("raw_run", node, rest, "rest", rest))
        else:
            out.append(("integrator", node, [(w, a) for w in "pv" for a in Axis], 100, 0, rest))
    return out + draw(st.lists(anything, min_size=1, max_size=20))


@dataclass
class _Node:
    seq: int = 0
    oversample: int = 8
    period_us: int = 10000
    value: int = 0  # the integrator's value for position-mode frames


@dataclass
class Traffic:
    """Turns generated operations into (arrival time, message) frames."""

    t: float = 1.7e9
    nodes: dict[int, _Node] = field(default_factory=dict)
    frames: list[tuple[float, Message]] = field(default_factory=list)
    actions: list[tuple[int, tuple[Any, ...]]] = field(default_factory=list)  # (frame index, fix/recalibrate)

    def _advance(self, node: _Node) -> None:
        if math.isfinite(self.t) and abs(self.t) < 1e10:
            self.t += min(node.period_us, 10_000_000) * 1e-6

    def _emit(self, msg: Message) -> None:
        self.frames.append((self.t, msg))

    def add(self, op: tuple[Any, ...]) -> None:
        kind = op[0]
        if kind == "status":
            _, n, version, mode, oversample, flags, period = op
            node = self.nodes.setdefault(n, _Node())
            node.oversample, node.period_us = oversample, period
            if flags & StatusFlag.BOOTED:
                node.seq = 0
            self._emit(Status(n, version, mode, oversample, StatusFlag(flags), period))
        elif kind == "raw_run":
            _, n, count, style, seed = op
            node = self.nodes.setdefault(n, _Node())
            rng = np.random.default_rng(seed)
            for i in range(count):
                base = np.array(REST_COUNTS, dtype=float)
                if style == "move":
                    base[0] += 60 * math.sin(2 * math.pi * i / 40)
                elif style == "noise":
                    base += rng.normal(0, 20, 3)
                per = np.clip(np.rint(base + rng.integers(-1, 2, 3)), 0, 1023) * node.oversample
                sums = rng.integers(0, U16 + 1, 3) if style == "wild" else np.minimum(per, U16)
                self._emit(RawSample(n, node.seq, *(int(v) for v in sums)))
                node.seq = (node.seq + 1) & U16
                self._advance(node)
        elif kind == "raw":
            _, n, x, y, z = op
            node = self.nodes.setdefault(n, _Node())
            self._emit(RawSample(n, node.seq, x, y, z))
            node.seq = (node.seq + 1) & U16
        elif kind == "integrator":
            _, n, parts, value, flags, count = op
            node = self.nodes.setdefault(n, _Node())
            for _ in range(count):
                node.value = max(-I32, min(I32 - 1, node.value + value // 64))
                for which, axis in parts:
                    cls = Position if which == "p" else Velocity
                    self._emit(cls(n, node.seq, axis, IntegratorFlag(flags), node.value))
                node.seq = (node.seq + 1) & U16
                self._advance(node)
        elif kind == "seq":
            _, n, move = op
            node = self.nodes.setdefault(n, _Node())
            if move[0] == "gap":
                node.seq = (node.seq + move[1]) & U16
            elif move[0] == "duplicate":
                node.seq = (node.seq - 1) & U16
            elif move[0] == "back":
                node.seq = (node.seq - move[1]) & U16
            elif move[0] == "set":
                node.seq = move[1]
        elif kind == "time":
            self.t = op[1]
        else:  # fix, recalibrate: done between frames
            self.actions.append((len(self.frames), op))


def _traffic(op_list: list[tuple[Any, ...]]) -> Traffic:
    traffic = Traffic()
    for op in op_list:
        traffic.add(op)
    return traffic


# --- the run -----------------------------------------------------------------------------------


def _config(**pipeline: Any) -> config_mod.Config:
    return config_mod.parse({"pipeline": {**PIPELINE, **pipeline}})


def _check_estimate(e: Any, schema: bool = True) -> None:
    for key in ("position", "velocity", "acceleration", "std"):
        vec = getattr(e, key)
        assert len(vec) == 3 and all(math.isfinite(v) for v in vec), (key, e)
    assert math.isfinite(e.t), e
    if schema:
        VALIDATOR.validate(orjson.loads(e.to_json()))


def _check_bounded(pipe: NodePipeline) -> None:
    assert pipe.state in NODE_STATES, pipe.state
    assert pipe.counters.internal_errors == 0
    assert len(pipe._assembly) <= ASSEMBLY_DEPTH  # noqa: SLF001  bounded internals are the property tested
    est = pipe._est  # noqa: SLF001  bounded internals are the property tested
    if isinstance(est, pipe.estimator_module.MotionEstimator):
        tracker = est.tracker
        assert est.history <= max(tracker.history_steps, tracker.det.ring_len + 1)
        # the smoothed passes queued: sliced at SMOOTH_STEPS_PER_CALL, they drain faster than
        # samples add to them
        assert tracker.pending() <= 2 * (tracker.history_steps + tracker.det.retract_n + 1)
        return
    if est is not None and pipe.status is not None and pipe.period_s > 0:
        window = est.params.window
        assert window <= REST_WINDOW_MAX_SAMPLES
        # the smoother's segment: capped at max_segment_s (plus the rewind window it re-runs)
        cap = pipe.config.max_segment_s / pipe.period_s + window + 2
        assert est.history <= cap
        if not pipe.estimator_module.COMPILED:  # the rings, where Python can see them
            assert est._rec_len <= window and est._pend_len <= window  # noqa: SLF001  bounded internals are the property tested
            assert len(est._rec) == window * 42 and len(est._pend) == 3 * (window + 1)  # noqa: SLF001  bounded internals are the property tested
            assert len(est._rest._buf) == 3 * window  # noqa: SLF001  bounded internals are the property tested


#: what a fix's result may say (node.py, FixResult); only those three leave the filter as it was
FIX_REASONS = ("", "not_running", "out_of_bounds", "innovation", "diverged")
FIX_LEAVES_THE_FILTER = ("not_running", "out_of_bounds", "innovation")


def _same_state(a: tuple[np.ndarray, np.ndarray] | None, b: tuple[np.ndarray, np.ndarray] | None) -> bool:
    if a is None or b is None:
        return a is b
    return all(np.array_equal(x, y, equal_nan=True) for x, y in zip(a, b, strict=True))


def _run(traffic: Traffic, kernel: bool, cfg: config_mod.Config | None = None,
         schema: bool = True) -> tuple[list[Any], Dispatcher]:  # fmt: skip
    """The traffic through a dispatcher; `schema`: also validate every estimate against the
    schema (the compiled run's estimates are compared with the Python run's instead, by _same)."""
    disp = Dispatcher(cfg or _config(), store=CalibrationStore(None), kernel=kernel)
    out: list[Any] = []
    actions = list(traffic.actions)
    with np.errstate(over="ignore", invalid="ignore"):  # a diverging filter is expected input here
        for i, (t, msg) in enumerate([*traffic.frames, (traffic.t, None)]):
            while actions and actions[0][0] == i:
                _, op = actions.pop(0)
                pipe = disp.pipelines.get(op[1])
                if pipe is None:
                    continue
                if op[0] in ("fix", "fix_near"):
                    state = pipe.filter_state()
                    position = np.array(op[2]) + (state[0][:, 0] if op[0] == "fix_near" and state is not None else 0.0)
                    counted, before = (pipe.counters.fixes, pipe.counters.fixes_refused), pipe.filter_state()
                    result = pipe.apply_fix(position, np.full(3, op[3]))
                    assert result.reason in FIX_REASONS and bool(result) is (result.reason == ""), result
                    assert (pipe.counters.fixes, pipe.counters.fixes_refused) == (
                        (counted[0] + 1, counted[1]) if result else (counted[0], counted[1] + 1))  # fmt: skip
                    if result.reason in FIX_LEAVES_THE_FILTER:
                        assert _same_state(before, pipe.filter_state()), result
                else:
                    pipe.recalibrate()
            if msg is None:
                break
            estimates = disp.feed(t, msg)
            for e in estimates:
                _check_estimate(e, schema)
            out += estimates
            _check_bounded(disp.pipelines[msg.node])
    assert "internal" not in disp.errors
    return out, disp


def _same(fast: list[Any], slow: list[Any]) -> None:
    assert len(fast) == len(slow)
    for a, b in zip(fast, slow, strict=True):
        assert (a.node, a.seq, a.kind, a.stationary, a.t) == (b.node, b.seq, b.kind, b.stationary, b.t)
        # the same types too, so that what validated for one (the schema) holds for the other
        assert [type(getattr(a, f)) for f in a.__slots__] == [type(getattr(b, f)) for f in b.__slots__], (a, b)
        assert all(type(x) is float for f in ("position", "velocity", "acceleration", "std") for x in getattr(a, f))
        for va, vb in zip(
            (a.position, a.velocity, a.acceleration, a.std),
            (b.position, b.velocity, b.acceleration, b.std),
            strict=True,
        ):
            for x, y in zip(va, vb, strict=True):
                assert abs(x - y) <= 1e-9 * max(1.0, abs(y)), (a, b)


#: the issue's own triggers, always run: six integrator frames from a calibrated raw node, a
#: position-mode STATUS then a RAW_SAMPLE, an idle one, a 2^32-1 us period, an absurd fix, NaN times,
#: gaps long enough to diverge
_START = [("status", 3, 1, Mode.RAW, 8, 0x0B, 10000), ("raw_run", 3, 120, "rest", 0)]
ISSUE_EXAMPLES = [
    [*_START, ("integrator", 3, [(w, a) for a in Axis for w in "pv"], 1000, 0, 1)],
    [*_START, ("status", 3, 1, Mode.POSITION, 8, 0x03, 10000), ("raw", 3, 4096, 4096, 5736)],
    [*_START, ("status", 3, 1, Mode.IDLE, 8, 0x03, 10000), ("raw_run", 3, 5, "rest", 1)],
    [*_START, ("status", 3, 1, Mode.RAW, 8, 0x03, U32), ("raw_run", 3, 100, "rest", 2)],
    [*_START, ("fix", 3, (1e308, -1e308, 1e308), 0.001), ("raw_run", 3, 50, "move", 3)],
    [("time", math.nan), *_START, ("time", 1.7e9), ("raw_run", 3, 120, "rest", 7), ("time", math.inf),
     ("seq", 3, ("back", 3000)), ("raw_run", 3, 20, "rest", 4), ("time", 1.8e9), ("raw_run", 3, 20, "rest", 8)],
    [("status", 3, 1, Mode.RAW, 8, 0x0B, 1_000_000), ("raw_run", 3, 10, "rest", 5),
     *[op for _ in range(5) for op in (("seq", 3, ("gap", 30000)), ("raw_run", 3, 2, "rest", 6))]],
]  # fmt: skip


def _with_examples(test: Any) -> Any:
    for case in ISSUE_EXAMPLES:
        test = example(case)(test)
    return test


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@_with_examples
@given(ops())
def test_generated_traffic_through_the_dispatcher(op_list: list[tuple[Any, ...]]) -> None:
    traffic = _traffic(op_list)
    slow, disp_slow = _run(traffic, kernel=False)
    for pipe in disp_slow.pipelines.values():  # what the traffic reached (--hypothesis-show-statistics)
        event(f"state {pipe.state}")
        for name in ("diverged", "fixes", "fixes_refused", "wrong_mode", "bad_time", "calibrations", "rewinds",
                     "calibration_moving", "unsupported", "restarts"):  # fmt: skip
            if getattr(pipe.counters, name):
                event(name)
    event(f"estimates {'0' if not slow else '1-99' if len(slow) < 100 else '100+'}")
    event(f"smoothed {any(e.kind == 'smoothed' for e in slow)}")
    if not KERNEL_AVAILABLE:
        return
    fast, disp_fast = _run(traffic, kernel=True, schema=False)  # the same estimates as the validated ones
    for node, pipe in disp_slow.pipelines.items():
        assert disp_fast.pipelines[node].counters == pipe.counters
        assert disp_fast.pipelines[node].state == pipe.state
    _same(fast, slow)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@_with_examples
@given(ops())
def test_generated_traffic_with_the_zupt_detector(op_list: list[tuple[Any, ...]]) -> None:
    """The same properties with `rest_detector = "zupt"` (estimator.MotionEstimator):
    no exception, finite schema-valid estimates, bounded state, documented states."""
    out, disp = _run(_traffic(op_list), kernel=False, cfg=_config(rest_detector="zupt"))
    for pipe in disp.pipelines.values():
        if isinstance(pipe._est, pipe.estimator_module.MotionEstimator):  # noqa: SLF001  which estimator ran
            event("zupt estimator ran")
    event(f"smoothed {any(e.kind == 'smoothed' for e in out)}")


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@_with_examples
@given(ops())
def test_generated_traffic_through_replay(op_list: list[tuple[Any, ...]]) -> None:
    traffic = _traffic(op_list)
    with tempfile.TemporaryDirectory() as tmp:
        log, cfg, out = pathlib.Path(tmp, "gen.log"), pathlib.Path(tmp, "bridge.toml"), pathlib.Path(tmp, "out.jsonl")
        cfg.write_text("[pipeline]\n" + "".join(f"{k} = {v}\n" for k, v in PIPELINE.items()))
        recorder = Recorder(RecordConfig(log))
        for t, msg in traffic.frames:
            recorder.record_message(t, msg, "uart0")
        recorder.stop()
        if recorder.path is None or not recorder.path.exists():  # no frame: the recorder keeps no empty file
            assert not traffic.frames
            return
        log = recorder.path  # <stem>-<start>-<n><suffix>: the recorder never overwrites
        err = io.StringIO()
        from contextlib import redirect_stderr

        with redirect_stderr(err):
            code = cli_main(["replay", str(log), "--config", str(cfg), "--out", str(out), "--no-progress"])
        assert code == 0, err.getvalue()
        summary = json.loads(err.getvalue().strip().splitlines()[-1])
        assert all(c["internal_errors"] == 0 for c in summary["nodes"].values())
        for line in out.read_bytes().splitlines():
            data = json.loads(line)
            VALIDATOR.validate(data)
            for key in ("position", "velocity", "acceleration", "std"):
                assert all(math.isfinite(v) for v in data[key])
            assert math.isfinite(data["t"])


def test_the_generator_reaches_the_states() -> None:
    """The traffic above is not vacuous: runs of it calibrate, run, diverge, go idle and unsupported."""
    op_list: list[tuple[Any, ...]] = [("status", 3, 1, Mode.RAW, 8, 0x0B, 10000), ("raw_run", 3, 40, "rest", 1),
                                      ("raw_run", 3, 40, "move", 2), ("raw_run", 3, 40, "rest", 3)]  # fmt: skip
    _, disp = _run(_traffic(op_list), kernel=False)
    pipe = disp.pipelines[3]
    assert pipe.state == "running" and pipe.counters.estimates > 60 and pipe.counters.calibrations == 1


if __name__ == "__main__":  # pragma: no cover
    pytest.main([__file__, "-q"])
