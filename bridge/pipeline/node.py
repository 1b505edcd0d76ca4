"""NodePipeline: one node's messages in, estimates out.

Theory of operation. A node is created when it first speaks. Until its first STATUS the
pipeline knows neither oversample nor period, so samples are counted (`no_status`) and dropped
(the service asks the node for a STATUS). Sample time is `anchor + k * period`, where `anchor`
is the timestamp of the first sample frame seen and k counts samples from there (seq deltas,
unwrapped), so transport jitter never enters the filter; a gap of m samples is predicted
across in one step of (m + 1) periods. An arrival time that is not finite or beyond
ARRIVAL_MAX_S never becomes an anchor (`bad_time`): the next good one does.

States (NodeState) and what each accepts:

    waiting_status  nothing but a STATUS (samples: `no_status`)
    calibrating     raw mode, the start-up rest calibration is being taken (RAW_SAMPLE)
    running         raw mode with a calibration (RAW_SAMPLE), or position mode (POSITION, VELOCITY)
    diverged        as running; the filter blew up and was restarted, and has not yet run
                    RECOVERY_S (and RECOVERY_SAMPLES) without blowing up again
    idle            mode 0: no samples expected
    unsupported     a STATUS this bridge cannot serve (protocol version, period outside
                    PERIOD_MIN_US..PERIOD_MAX_US): every sample is counted (`unsupported`)

A sample the node's mode does not send (RAW_SAMPLE in position or idle mode, POSITION or
VELOCITY in raw or idle mode) is counted (`wrong_mode`) and dropped. A reboot (STATUS with
BOOTED, or seq jumping far back) starts the node again: new timeline, new filter, a new rest
calibration. A changed period or oversample keeps the calibration and the filter's estimate
and goes on from the next sample (a new anchor); a changed mode starts a new origin but keeps
the calibration. Raw nodes first rest-calibrate (calibration.py), waiting for a rest if they
move (docs/decisions.md, "Pipeline input"); position-mode nodes integrate on board, and their
positions enter the filter as position measurements.

Every refused input is counted in PipelineCounters; nothing here raises on remote input (and
bridge/core/dispatch.py guards against a bug that would).

The estimator itself (units, filter, rest detection, ZUPTs, bias, rewind, smoother) is one
class of one source, estimator.Estimator: node.py computes its FilterParams once (from the config,
the period and oversample, the calibration) whenever it starts or retimes one, and calls it per
sample (`step_raw`, or `step_position` with the board's rest flag). setup.py compiles estimator.py
with Cython; where it could not, the same file runs interpreted (`COMPILED` says which), and
tests/bridge/test_kernel.py holds the two to each other.

The smoother (estimator.py). Each filter step is kept in a history; when a motion segment ends
in a rest, RTS runs backwards over it. The history is bounded in bytes (`pipeline.smoother_budget_mb`,
or the node's share of `smoother_total_mb` that the Dispatcher hands it; estimator.STEP_BYTES a
step) and in time (`max_segment_s`): a longer segment drops its oldest steps, is smoothed over its
newest part and counted (`truncated`). The pass itself is a queued job that advances
SMOOTH_STEPS_PER_CALL steps per filter step of the node (the backward pass, then the estimates,
oldest first), so that no single call blocks the event loop for a whole segment
(docs/decisions.md, "Smoother memory").
"""

from __future__ import annotations

import enum
import functools
import importlib.util
import logging
import math
import pathlib
import sys
import time
from dataclasses import asdict, dataclass, replace
from types import ModuleType
from typing import Any, Final

import numpy as np

from protocol import Axis, IntegratorFlag, Mode, Position, RawSample, SeqEvent, SeqTracker, Status, StatusFlag, Velocity
from protocol.messages import ADC_MAX, OVERSAMPLE_MAX, OVERSAMPLE_MIN, PROTOCOL_VERSION

from ..config import AnalogConfig, Config, PipelineConfig
from . import estimator
from .calibration import Calibration, CalibrationStore, RestAccumulator
from .estimate import Estimate
from .estimator import STEP_BYTES, Estimator
from .kalman import P, V
from .params import FilterParams
from .rest import MeanWander
from .units import integrator_to_m, mean_counts
from .zupt_estimator import ZuptEstimator

#: The estimator is the compiled extension (setup.py), not estimator.py run interpreted.
KERNEL_AVAILABLE: Final = estimator.COMPILED
log = logging.getLogger("accelbridge.pipeline")
#: what a node runs: estimator.py's, or zupt.py's tracker with `rest_detector = "zupt"` (raw mode)
AnyEstimator = Estimator | ZuptEstimator

#: Position-mode frames of one seq are held until all six arrive or this many newer seqs show up.
ASSEMBLY_DEPTH: Final = 4
#: Supported sample periods. Below 100 us the rest window alone would hold thousands of steps;
#: above 10 s one prediction step is too long for the constant-acceleration model (the firmware
#: clamps at 1 s, the simulator takes 100 us..10 s). Other periods make the node `unsupported`.
PERIOD_MIN_US: Final = 100
PERIOD_MAX_US: Final = 10_000_000
#: The rest window in samples is rest_window_s / period, at most this: 0.5 s at 100 us (the
#: default window, 0.25 s, fits). Each sample of it is held up to three times (the detector's
#: ring, the rewind window, the bias queue): 10 s at 100 us held 38 MB per node (issue 12).
REST_WINDOW_MAX_SAMPLES: Final = 5000
#: A node's `unsupported` warning is logged at most once per this (s); its state carries the reason.
UNSUPPORTED_LOG_INTERVAL_S: Final = 60.0
#: An arrival time beyond this (seconds, either sign; the year 2286 as epoch time) is absurd.
ARRIVAL_MAX_S: Final = 1e10
#: After a divergence the state says `diverged` until the filter has run this long, and at least
#: RECOVERY_SAMPLES samples, without diverging again.
RECOVERY_S: Final = 1.0
RECOVERY_SAMPLES: Final = 10
#: A filter restarted after a divergence does not know where the node is (a long gap, a blow-up):
#: position and velocity variance start at this (m^2, (m/s)^2; a std of 10 km), so a fix passes the
#: gate and nothing published claims what it cannot know. (1 m^2 was claimed before: issue 12.)
#: Without a rest, velocity variance this large re-diverges the position (DIVERGED_VAR) after
#: sqrt(1e12 / 1e8) = 100 s of motion, and the state keeps saying so.
LOST_VAR: Final = 1e8
#: External fixes: coordinates beyond this (m) or an sd outside [FIX_SD_MIN_M, FIX_SD_MAX_M] are refused
#: (below a micrometre, config's own floor for position_sd_m, sd^2 underflows towards 0: 0/0 in the gate) ...
FIX_POSITION_MAX_M: Final = 1e6
FIX_SD_MIN_M: Final = 1e-6
FIX_SD_MAX_M: Final = 1e4
#: ... and so is one whose innovation's Mahalanobis distance^2 against the filter's covariance plus
#: the fix's own exceeds the chi-square quantile 0.9999 on 3 degrees of freedom (scipy.stats.chi2.ppf).
FIX_GATE_CHI2: Final = 21.107513466160444
#: ... unless the refused fixes agree with each other (each innovation within FIX_GATE_CHI2 of the
#: next newer one's, against both fixes' variances and the filter's: a path the board cannot feel,
#: as a slow move under its rest threshold, agrees as well as a fixed offset) for FIX_REANCHOR_S of the filter's
#: time and at least FIX_REANCHOR_AFTER fixes: then the filter, not the fixes, is taken to be wrong
#: (an over-confident covariance after dead reckoning, an origin that was not where the node was),
#: its position variance grows by the innovation squared and the fix is applied. A burst of
#: multipath glitches (up to a second, however many fixes) is refused and the true fixes after it
#: pass; a source that keeps saying the same thing is believed (docs/decisions.md).
FIX_REANCHOR_AFTER: Final = 3
FIX_REANCHOR_S: Final = 1.5
FIX_STREAK_MAX: Final = 64  # refused fixes remembered (MAX_FIX_RATE_HZ 25 x 1.5 s is 38)
#: Position-mode boards: a position beyond this (m, after unwrapping) is refused (`bad_value`); the
#: board's own positions must also pass FIX_GATE_CHI2 against the filter's prediction, or the filter
#: starts again at the board's position and velocity (`jumps`: the board's origin moved, or the
#: bridge met it mid-travel).
BOARD_POSITION_MAX_M: Final = FIX_POSITION_MAX_M


class NodeState(enum.StrEnum):
    WAITING_STATUS = "waiting_status"
    CALIBRATING = "calibrating"
    RUNNING = "running"
    DIVERGED = "diverged"
    IDLE = "idle"
    UNSUPPORTED = "unsupported"


NODE_STATES: Final = tuple(s.value for s in NodeState)
# the per-sample paths compare against these: looking a member up on an enum class costs ~0.3 us
_RUNNING: Final = NodeState.RUNNING
_DIVERGED: Final = NodeState.DIVERGED
_UNSUPPORTED: Final = NodeState.UNSUPPORTED
#: What each mode sends; anything else is `wrong_mode`.
ACCEPTS: Final[dict[Mode, tuple[type, ...]]] = {Mode.RAW: (RawSample,), Mode.POSITION: (Position, Velocity),
                                               Mode.IDLE: ()}  # fmt: skip


@dataclass(frozen=True, slots=True)
class FixResult:
    """What became of an external fix: true when applied, else `reason` says why not."""

    reason: str = ""  # "", "not_running", "out_of_bounds", "innovation", "diverged"

    def __bool__(self) -> bool:
        return not self.reason


#: Smoothing work per filter step: backward-pass steps or smoothed estimates. The service's
#: dispatch loop looks at its clock every 64 frames, and 64 of one node's calls must stay well
#: under 50 ms where the estimator runs interpreted too: at 32 they took 80 to 132 ms in the
#: (numpy) Python path of before issue 13 (8 to 12 ms compiled), at 8 see docs/decisions.md. A
#: segment of N steps is out 2N/8 samples after it ended (`benchmarks/smoother.py` measures both).
SMOOTH_STEPS_PER_CALL: Final = 8
MB: Final = 1_000_000


@dataclass
class PipelineCounters:
    samples: int = 0
    estimates: int = 0
    gaps: int = 0
    missing: int = 0
    duplicates: int = 0
    late: int = 0
    reboots: int = 0
    restarts: int = 0  # period, oversample or mode changed
    bad_value: int = 0
    no_status: int = 0
    diverged: int = 0
    incomplete: int = 0
    calibrations: int = 0
    unsupported: int = 0
    rewinds: int = 0  # rest ends whose lagging ZUPTs were taken back
    fixes: int = 0  # external position fixes applied
    fixes_refused: int = 0  # out of bounds, failing the innovation gate, or no filter running
    wrong_mode: int = 0  # samples of a kind the node's mode does not send
    bad_time: int = 0  # non-finite or absurd arrival times where an anchor was needed
    calibration_moving: int = 0  # start-up calibration windows refused because the node moved
    fixes_reanchored: int = 0  # fixes applied after refused ones agreed for FIX_REANCHOR_S (the filter was wrong)
    internal_errors: int = 0  # bugs caught by the dispatcher's last-resort guard (node restarted)
    jumps: int = 0  # position-mode positions the filter could not have predicted: restarted at the board's

    saturated: int = 0  # raw samples with an axis at the ADC's clip (sum 0 or oversample*ADC_MAX)
    truncated: int = 0  # motion segments longer than the smoother's history: smoothed over their newest part


def smoother_share(config: Config, nodes: int) -> int:
    """Bytes of smoother history per node when `nodes` nodes are known: the per-node budget,
    or an equal share of the bridge-wide cap once that many would not fit under it."""
    per_node = int(config.pipeline.smoother_budget_mb * MB)
    return min(per_node, int(config.smoother_total_mb * MB) // max(1, nodes))


@functools.cache
def interpreted_estimator() -> ModuleType:
    """estimator.py run interpreted, whether or not the compiled module shadows it (loaded from
    the file under another name: NodePipeline(kernel=False), the equivalence tests)."""
    if not estimator.COMPILED:
        return estimator
    path = pathlib.Path(estimator.__file__ or "").with_name("estimator.py")
    name = "bridge.pipeline._estimator_interpreted"
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def estimator_module(kernel: bool | None) -> ModuleType:
    """The estimator to run: compiled (True: it must be built), interpreted (False), or
    whichever is installed (None)."""
    if kernel is None:
        return estimator
    if kernel:
        if not estimator.COMPILED:
            raise RuntimeError("bridge.pipeline.estimator is not compiled (setup.py could not build it)")
        return estimator
    return interpreted_estimator()


class NodePipeline:
    def __init__(
        self,
        node: int,
        *,
        config: PipelineConfig,
        analog: AnalogConfig,
        store: CalibrationStore | None = None,
        six_position: Calibration | None = None,
        preset: Calibration | None = None,
        kernel: bool | None = None,
        smoother_budget_bytes: int | None = None,
    ) -> None:
        # kernel: the compiled estimator (True, required), estimator.py interpreted (False), or whichever is installed
        self.estimator_module = estimator_module(kernel)
        self._make_estimator: type[Estimator] = self.estimator_module.Estimator
        self.node = node
        self.config = config
        self.analog = analog
        self.store = store or CalibrationStore(None)
        self.six_position = six_position or self.store.load(node, "six_position")
        self.counters = PipelineCounters()
        #: refused fixes that agree, oldest first: (board time on the timeline, innovation, variance)
        self._fix_streak: list[tuple[float, np.ndarray, np.ndarray]] = []
        self.status: Status | None = None
        self.calibration: Calibration | None = None
        self.state = NodeState.WAITING_STATUS
        self.reason: str | None = None  # why the node is unsupported
        self.changed = True  # the service republishes the node's state when set
        self.preset = preset  # a calibration given from outside (the evaluation's truth): no rest needed
        self._unsupported_logged = -math.inf  # monotonic time of the last `unsupported` warning
        self._window_logged = False  # the rest window was capped (REST_WINDOW_MAX_SAMPLES): said once
        self._r = np.ones(3)  # measurement variance per axis, set by calibration
        budget = smoother_budget_bytes  # else the per-node budget, until the Dispatcher hands out its share
        self._smoother_budget = int(config.smoother_budget_mb * MB) if budget is None else budget
        self._est: AnyEstimator | None = None
        self._zupt = False  # self._est is a ZuptEstimator
        self._new_timeline()

    # --- lifecycle -------------------------------------------------------------------------

    def _new_timeline(self, *, calibrate: bool = True) -> None:
        """A new timeline and a new filter at a new origin; a raw node without a preset takes a
        new rest calibration unless `calibrate` is false and it has one already."""
        self._restart_timeline()
        self._est = None  # a new filter (a pass under way of the old timeline is dropped with it)
        self._assembly: dict[int, dict[str, Any]] = {}
        self._accumulator: RestAccumulator | None = None
        self._wander: MeanWander | None = None
        self._moving_samples = 0  # samples of calibration windows refused for motion
        self._moving_logged = False
        self._bias = np.zeros(3)  # the new estimator's starting bias and its variance (it learns from there)
        self._bias_var = np.zeros(3)
        self._recovering = 0
        status = self.status
        if status is not None:
            if status.mode is Mode.RAW:
                if self.preset is not None:  # given from outside: never a rest calibration
                    self.calibration, calibrate = self.preset, False
                if self.calibration is not None and not calibrate:
                    self._r = self.calibration.noise_var_for(status.oversample)
                    self._start_filter()
                    self.state = NodeState.RUNNING
                else:
                    self._start_accumulator()
                    self.state = NodeState.CALIBRATING
            else:
                self.state = NodeState.RUNNING if status.mode is Mode.POSITION else NodeState.IDLE
        self.changed = True

    def _restart_timeline(self) -> None:
        """The next sample anchors a new timeline (seq tracking starts afresh)."""
        self._seq = SeqTracker()
        self._board_last: list[int] | None = None  # position mode: the last integrator values, and
        self._board_unwrapped: list[int] = [0, 0, 0]  # the same with their 32-bit wraps taken out
        self._anchor: float | None = None
        self._k = 0

    def _start_accumulator(self) -> None:
        needed = max(2, math.ceil(self.config.calibration_s / self.period_s))
        self._accumulator = RestAccumulator(needed)
        oversample = 1 if self.status is None else self.status.oversample
        self._wander = MeanWander(needed, 1.0 / (12 * oversample))

    def recalibrate(self) -> None:
        """Run the rest calibration again from the next sample (the `recalibrate` command)."""
        self.calibration = None
        self._new_timeline()

    def restart(self) -> None:
        """A new timeline and filter, calibration kept (after an internal error: dispatch.py)."""
        self._new_timeline(calibrate=False)

    @property
    def period_s(self) -> float:
        return 0.0 if self.status is None else self.status.period_us * 1e-6

    # --- input -----------------------------------------------------------------------------

    def on_message(self, msg: Status | RawSample | Position | Velocity, t: float) -> list[Estimate]:
        if isinstance(msg, Status):
            self._on_status(msg)
            return []
        status = self.status
        if status is None:
            self.counters.no_status += 1
            return []
        if self.state is _UNSUPPORTED:
            self.counters.unsupported += 1
            return []
        if not isinstance(msg, ACCEPTS[status.mode]):
            self.counters.wrong_mode += 1
            return []
        if isinstance(msg, RawSample):
            return self._on_raw(msg, t)
        return self._on_integrator(msg, t)

    @staticmethod
    def unsupported_reason(status: Status) -> str | None:
        """Why this bridge cannot serve a node that sends `status`, or None."""
        if status.version != PROTOCOL_VERSION:
            return f"protocol version {status.version} (this bridge speaks {PROTOCOL_VERSION})"
        if not PERIOD_MIN_US <= status.period_us <= PERIOD_MAX_US:
            return f"period_us {status.period_us} outside the supported {PERIOD_MIN_US}..{PERIOD_MAX_US}"
        if not OVERSAMPLE_MIN <= status.oversample <= OVERSAMPLE_MAX:
            return f"oversample {status.oversample} outside {OVERSAMPLE_MIN}..{OVERSAMPLE_MAX}"
        return None

    def _on_status(self, status: Status) -> None:
        reason = self.unsupported_reason(status)
        if reason is not None:
            if self.state is not NodeState.UNSUPPORTED or reason != self.reason:
                self.state, self.reason, self.changed = NodeState.UNSUPPORTED, reason, True
                now = time.monotonic()  # a board flipping its STATUS would log a line per frame
                if now - self._unsupported_logged >= UNSUPPORTED_LOG_INTERVAL_S:
                    self._unsupported_logged = now
                    log.warning("node %d: unsupported: %s (said at most once a minute; the state carries the reason)",
                                self.node, reason)  # fmt: skip
                # nothing runs until a supported STATUS starts a new timeline: free what ran
                self._est = self._accumulator = None
                self._assembly = {}
                self._restart_timeline()
            self.status = status
            return
        old = self.status
        self.status, self.reason = status, None
        if old is None or self.state is NodeState.UNSUPPORTED:
            self._new_timeline()
            return
        if StatusFlag.BOOTED in status.flags:
            self.counters.reboots += 1
            self._new_timeline()
        elif old.mode != status.mode:
            self.counters.restarts += 1
            self._new_timeline(calibrate=False)
        elif (old.oversample, old.period_us) != (status.oversample, status.period_us):
            self.counters.restarts += 1
            self._retime()
        elif old.flags != status.flags:
            self.changed = True

    def _retime(self) -> None:
        """A new period or oversample, same mode: a raw node keeps its calibration (R rescaled to
        the new oversample) and its filter's estimate, and goes on from the next sample on a new
        timeline. The rest detector, the rewind window and the smoother's segment start afresh
        (they count samples of the old period). Anything else starts again."""
        status, cal, state = self.status, self.calibration, self.filter_state()
        est = self._est
        if status is None or status.mode is not Mode.RAW or cal is None or self._accumulator is not None \
                or state is None or est is None:  # fmt: skip
            self._new_timeline()
            return
        self._restart_timeline()
        self._r = cal.noise_var_for(status.oversample)
        est.configure(self._params())  # bias and passes under way go on
        est.set_state(*state)
        self._fast_path_limits()
        self.changed = True

    def _timeline(self, seq: int, t: float) -> float | None:
        """Sample time for `seq`, or None for a duplicate/late frame or one that would need an
        anchor but arrived at a non-finite or absurd time (counted)."""
        good_t = -ARRIVAL_MAX_S <= t <= ARRIVAL_MAX_S  # false for NaN too
        if self._seq.last is None and not good_t:
            self.counters.bad_time += 1
            return None
        event = self._seq.observe(seq)
        if event is SeqEvent.FIRST:
            self._anchor, self._k = t, 0
        elif event is SeqEvent.NEXT:
            self._k += 1
        elif event is SeqEvent.GAP:
            self._k += self._seq.last_missing + 1
            self.counters.gaps += 1
            self.counters.missing += self._seq.last_missing
        elif event is SeqEvent.DUPLICATE:
            self.counters.duplicates += 1
            return None
        elif event is SeqEvent.LATE:
            self.counters.late += 1
            return None
        else:  # RESTART: the counter went far back without a BOOTED status: a reboot all the same
            self.counters.reboots += 1
            self._new_timeline()
            if not good_t:
                self.counters.bad_time += 1
                return None
            self._seq.observe(seq)
            self._anchor, self._k = t, 0
        anchor = self._anchor
        if anchor is None:  # unreachable: every branch that observed a seq has an anchor
            return None
        return anchor + self._k * self.period_s

    def on_raw_fast(self, msg: RawSample, t: float) -> list[Estimate] | None:
        """The common case, or None: the node is running and `msg` is the next sample in
        sequence with sums in range. Anything else goes through on_message."""
        est, tracker = self._est, self._seq
        last = tracker.last
        if est is None or last is None or msg.seq != (last + 1) & 0xFFFF or self.state is not _RUNNING:
            return None
        limit = self._sum_limit
        x, y, z = msg.x, msg.y, msg.z
        if x > limit or y > limit or z > limit:
            return None
        tracker.last = msg.seq  # SeqTracker.observe's NEXT branch, inlined
        self._k += 1
        self.counters.samples += 1
        if x == 0 or y == 0 or z == 0 or x == limit or y == limit or z == limit:
            self.counters.saturated += 1  # (as _on_raw)
        return self._step_raw(est, msg.seq, self._anchor + self._k * self._period_s, x, y, z)  # type: ignore[operator]

    def _step_raw(self, est: AnyEstimator, seq: int, t_sample: float, x: int, y: int, z: int) -> list[Estimate]:
        out = est.step_raw(self._k, seq, t_sample, x, y, z)
        if out is None:
            return self._diverged()
        if self._zupt and est.report_changed:  # type: ignore[union-attr]  # (only a ZuptEstimator when set)
            est.report_changed = False  # type: ignore[union-attr]
            self.changed = True  # a rest accepted or retracted: the retained state says so
        if out and self.state is _DIVERGED:  # (none: a non-finite acceleration, counted as bad_value)
            self._recover()
        self.counters.estimates += len(out)
        return out

    def _on_raw(self, msg: RawSample, t: float) -> list[Estimate]:
        status = self.status
        if status is None:  # on_message let it through only with a status
            return []
        n = status.oversample
        limit = n * ADC_MAX
        if msg.x > limit or msg.y > limit or msg.z > limit:
            self.counters.bad_value += 1
            return []
        t_sample = self._timeline(msg.seq, t)
        if t_sample is None:
            return []
        self.counters.samples += 1
        if self._accumulator is not None:
            counts = mean_counts((msg.x, msg.y, msg.z), n)
            if self._wander is not None:
                self._wander.add(counts)
            if self._accumulator.add(counts):
                self._finish_calibration()
            return []
        if self.calibration is None:
            return []
        sums = (msg.x, msg.y, msg.z)
        if 0 in sums or limit in sums:  # every conversion of an axis clipped: counted (docs/decisions.md)
            self.counters.saturated += 1
        est = self._est
        if est is None:  # a raw node with a calibration has an estimator (_start_filter); a bug if not
            self.counters.internal_errors += 1
            self.restart()
            return []
        return self._step_raw(est, msg.seq, t_sample, msg.x, msg.y, msg.z)

    def _finish_calibration(self) -> None:
        accumulator, status = self._accumulator, self.status
        if accumulator is None or status is None:  # only called while calibrating
            return
        n = status.oversample
        fresh = accumulator.result(
            oversample=n,
            counts_per_g=np.array(self.analog.counts_per_g),
            default_zero=np.array(self.analog.zero_g_counts),
            sensitivity=self.six_position,
        )
        stored = self.store.load(self.node)
        if fresh.at_rest:
            self.calibration = fresh
            self.store.save(self.node, fresh)
        elif stored is not None:
            # moving at start (a bridge restart mid-motion): the stored calibration is better
            self.calibration = Calibration(**{**asdict(stored), "source": "stored"})
        elif self._wander is not None and not self._wander.moving():
            self.calibration = fresh  # not a rest by calibration.py's bounds, but steady: a noisy sensor
        else:
            # moving, nothing stored: wait for a rest, one window after another, until the deadline
            self.counters.calibration_moving += 1
            self._moving_samples += accumulator.count
            deadline = self.config.calibration_deadline_s
            noise = float(np.sqrt(np.max(fresh.noise_var_mps2)))
            if self._moving_samples * self.period_s < deadline:
                if not self._moving_logged:
                    self._moving_logged = True
                    log.warning("node %d: moving during its start-up calibration (noise %.3g m/s^2): waiting for "
                                "a rest, at most %g s", self.node, noise, deadline)  # fmt: skip
                self._start_accumulator()
                return
            log.warning("node %d: no rest within %g s: calibration taken while moving (source moving_start, noise "
                        "%.3g m/s^2); expect drift, recalibrate at rest", self.node, deadline, noise)  # fmt: skip
            self.calibration = replace(fresh, source="moving_start")
        self.counters.calibrations += 1
        rest_samples = accumulator.count
        self._accumulator = self._wander = None
        self._r = self.calibration.noise_var_for(n)
        self._bias_var = self._r / max(1, rest_samples)  # the rest mean's own uncertainty
        self._start_filter()
        self.state = NodeState.RUNNING
        self.changed = True

    def _params(self) -> FilterParams:
        """What the estimator is told about this node now (status, calibration, self._r)."""
        cfg, status, cal = self.config, self.status, self.calibration
        period_us = 0 if status is None else status.period_us
        window = max(2, round(cfg.rest_window_s / self.period_s))
        if window > REST_WINDOW_MAX_SAMPLES:
            if not self._window_logged:
                self._window_logged = True
                log.warning("node %d: rest window %g s is %d samples at %d us: held at %d samples (%g s)", self.node,
                            cfg.rest_window_s, window, period_us, REST_WINDOW_MAX_SAMPLES,
                            REST_WINDOW_MAX_SAMPLES * self.period_s)  # fmt: skip
            window = REST_WINDOW_MAX_SAMPLES
        accel_var = self._accel_var()
        rest_accel, var_bound = FilterParams.rest_bounds(cfg, accel_var, window)
        r = self._r
        raw = status is not None and status.mode is Mode.RAW and cal is not None
        return FilterParams(
            qc=cfg.qc, r=(float(r[0]), float(r[1]), float(r[2])), zupt_var=cfg.zupt_sd_mps**2,
            bias_walk2=cfg.bias_walk_mps2**2, period_s=self.period_s, window=window,
            rest_min_samples=max(1, round(cfg.rest_min_s / self.period_s)), rest_accel=rest_accel,
            var_bound=var_bound, smoothing=cfg.smoothing, history_steps=self._history_steps(),
            smooth_steps=SMOOTH_STEPS_PER_CALL,
            oversample=1 if status is None else status.oversample,
            zero=_vec3(cal.zero_g_counts) if raw and cal else (0.0, 0.0, 0.0),
            counts_per_g=_vec3(cal.counts_per_g) if raw and cal else (1.0, 1.0, 1.0),
            gravity=_vec3(cal.gravity_g) if raw and cal else (0.0, 0.0, 0.0),
            g_per_count=tuple(float(v) for v in cal.g_per_count) if raw and cal and len(cal.g_per_count) == 9 else None,
            rest_detector=cfg.rest_detector,
        )  # fmt: skip

    def _accel_var(self) -> tuple[float, float, float]:
        """The filter's starting acceleration variance: the calibration's noise, else 1 (m/s^2)^2."""
        if self.calibration is None:
            return (1.0, 1.0, 1.0)
        r = self._r
        return (float(r[0]), float(r[1]), float(r[2]))

    def _start_filter(self) -> None:
        """A filter at the origin and at rest: a new estimator, or the node's restarted (after
        a divergence: same calibration, bias kept, position unknown: LOST_VAR)."""
        if self.status is None:  # only called with a status
            return
        pos_var = 0.0 if self.state is not NodeState.DIVERGED else LOST_VAR
        if self._est is None:
            zupt = self.config.rest_detector != "window" and self.status.mode is Mode.RAW
            self._zupt = zupt
            make = ZuptEstimator if zupt else self._make_estimator
            self._est = make(self._params(), node=self.node, counters=self.counters,
                             bias=self._bias.tolist(), bias_var=self._bias_var.tolist())  # fmt: skip
            self._fast_path_limits()
        self._est.restart(pos_var, self._accel_var())

    def _fast_path_limits(self) -> None:
        status = self.status
        if status is not None:
            self._sum_limit = status.oversample * ADC_MAX
            self._period_s = self.period_s

    def _diverged(self) -> list[Estimate]:
        """Restart the filter (same calibration, bias kept); the state says `diverged` until it
        has run RECOVERY_S without diverging again."""
        self.counters.diverged += 1
        self.state, self.changed = NodeState.DIVERGED, True
        self._start_filter()
        self._recovering = max(RECOVERY_SAMPLES, round(RECOVERY_S / self.period_s))
        return []

    def _recover(self) -> None:
        self._recovering -= 1
        if self._recovering <= 0:
            self.state, self.changed = NodeState.RUNNING, True

    def _on_integrator(self, msg: Position | Velocity, t: float) -> list[Estimate]:
        out: list[Estimate] = []
        entry = self._assembly.setdefault(msg.seq, {"t": t, "p": [None] * 3, "v": [None] * 3, "end": [False] * 3})
        if isinstance(msg, Position):
            entry["p"][msg.axis] = msg.value
        else:
            entry["v"][msg.axis] = msg.value
            entry["end"][msg.axis] = IntegratorFlag.MOVEMENT_END in msg.flags
        if all(v is not None for v in entry["p"] + entry["v"]):
            del self._assembly[msg.seq]
            out += self._on_position_sample(msg.seq, entry)
        # a seq still incomplete once ASSEMBLY_DEPTH newer seqs have arrived lost a frame: give it up
        # (u16 seq, so the age is taken mod 2^16; the length bound still caps what is held)
        while self._assembly:
            seq = next(iter(self._assembly))
            age = (msg.seq - seq + 2**15) % 2**16 - 2**15  # < 0: a late frame of an older seq
            if age < ASSEMBLY_DEPTH and len(self._assembly) <= ASSEMBLY_DEPTH:
                break
            stale = self._assembly.pop(seq)
            self.counters.incomplete += 1
            if all(v is not None for v in stale["p"]):
                out += self._on_position_sample(seq, stale)
        return out

    def _on_position_sample(self, seq: int, entry: dict[str, Any]) -> list[Estimate]:
        t_sample = self._timeline(seq, entry["t"])
        if t_sample is None:
            return []
        self.counters.samples += 1
        # the board's integrator is 32 bits and wraps (after 1.03 m at 100 us): consecutive samples
        # differ by far less than 2^31, so the shortest way round is the true step
        values, last = entry["p"], self._board_last
        if last is not None:
            for i in range(3):
                self._board_unwrapped[i] += (values[i] - last[i] + 2**31) % 2**32 - 2**31
        else:
            self._board_unwrapped = list(values)
        self._board_last = list(values)
        cpg = np.array(self.calibration.counts_per_g if self.calibration else self.analog.counts_per_g)
        if self.six_position is not None:
            cpg = np.array(self.six_position.counts_per_g)
        pos = integrator_to_m(np.array(self._board_unwrapped, dtype=float), cpg, self.period_s, 2)
        if not np.all(np.abs(pos) <= BOARD_POSITION_MAX_M):  # (false for NaN too)
            self.counters.bad_value += 1
            return []
        r = self.config.position_sd_m**2
        px, py, pz = float(pos[0]), float(pos[1]), float(pos[2])
        est = self._est
        # the board's position must pass the chi-square gate against the prediction
        if est is None or not est.position_chi2(self._k, px, py, pz, r) <= FIX_GATE_CHI2:
            if est is not None:
                self.counters.jumps += 1
            est = self._start_at_board(
                pos, integrator_to_m(np.array(entry["v"], dtype=float), cpg, self.period_s, 1), r
            )
        out = est.step_position(self._k, seq, t_sample, px, py, pz, all(entry["end"]))
        if out is None:
            return self._diverged()
        if out and self.state is _DIVERGED:
            self._recover()
        self.counters.estimates += len(out)
        return out

    def _start_at_board(self, pos: np.ndarray, vel: np.ndarray, r: float) -> AnyEstimator:
        """A position-mode filter that starts where the board says it is: position within the
        board's sd, velocity the board's with one sample's worth of position sd per period."""
        self._r = np.full(3, r)
        self._start_filter()
        est = self._est
        if est is None:  # _start_filter made one (a position-mode node has a status)
            raise RuntimeError("no estimator after _start_filter")
        accel_var = self._accel_var()
        vel_var = r / self.period_s**2
        x = np.zeros((3, 3))
        x[:, P], x[:, V] = pos, np.where(np.isfinite(vel), vel, 0.0)
        p = np.zeros((3, 3, 3))
        for axis in range(3):
            p[axis] = np.diag([r, vel_var, accel_var[axis]])
        est.set_state(x, p)
        if self.state is not _DIVERGED:
            self.state, self.changed = NodeState.RUNNING, True
        return est

    # --- the smoother ----------------------------------------------------------------------

    def _history_steps(self) -> int:
        """The history's length in steps: the byte budget, and max_segment_s once the period is known."""
        steps = self._smoother_budget // STEP_BYTES
        if self.status is not None and self.status.period_us > 0:
            steps = min(steps, int(self.config.max_segment_s / self.period_s))
        return max(2, steps)

    def set_smoother_budget(self, nbytes: int) -> None:
        """A new byte budget for the history (the Dispatcher's share of smoother_total_mb). A
        segment under way that no longer fits loses its oldest steps, counted as truncated."""
        self._smoother_budget = nbytes
        if self._est is not None:
            self._est.set_history_steps(self._history_steps())

    def drain_smoothing(self) -> list[Estimate]:
        """Every pass under way run to its end, at once: for the end of an input (replay,
        evaluation), where no later sample would carry the rest out."""
        out = self._est.drain() if self._est is not None else []
        self.counters.estimates += len(out)
        return out

    @property
    def smoothing_pending(self) -> int:
        """Smoothed estimates of ended segments not out yet (their passes are under way)."""
        return 0 if self._est is None else self._est.pending

    @property
    def smoother_history(self) -> int:
        """Steps the smoother holds now (bounded by the byte budget and max_segment_s)."""
        return 0 if self._est is None else self._est.history

    def apply_fix(self, position: np.ndarray, sd: np.ndarray) -> FixResult:
        """An external position measurement (the paper's "recalibration points"), metres, with
        its 1-sigma per axis. Refused (counted, the reason returned) when no filter runs, when it
        is out of bounds (FIX_POSITION_MAX_M, FIX_SD_MIN_M..FIX_SD_MAX_M), or when the innovation fails the
        chi-square gate against the filter's covariance (FIX_GATE_CHI2)."""
        result = self._fix(position, sd)
        if result:
            self.counters.fixes += 1
        else:
            self.counters.fixes_refused += 1
        return result

    def _fix(self, position: np.ndarray, sd: np.ndarray) -> FixResult:
        state = self.filter_state()
        if state is None or self.state not in (NodeState.RUNNING, NodeState.DIVERGED):
            return FixResult("not_running")
        z, s = np.asarray(position, dtype=float).reshape(-1), np.asarray(sd, dtype=float).reshape(-1)
        if z.shape != (3,) or s.shape != (3,) or not (np.all(np.abs(z) <= FIX_POSITION_MAX_M)
                                                      and np.all((s >= FIX_SD_MIN_M) & (s <= FIX_SD_MAX_M))):  # fmt: skip
            return FixResult("out_of_bounds")  # (NaN fails every comparison)
        x, p = state
        r = s * s
        innovation = z - x[:, P]
        if not float(np.sum(innovation * innovation / (p[:, P, P] + r))) <= FIX_GATE_CHI2:
            streak = self._agreeing(innovation, r, p[:, P, P])
            if len(streak) < FIX_REANCHOR_AFTER or streak[-1][0] - streak[0][0] < FIX_REANCHOR_S:
                return FixResult("innovation")
            p = p.copy()  # P_pp + e^2 keeps each axis' covariance positive semi-definite
            p[:, P, P] += innovation * innovation
            self.set_filter_state(x, p)
            self.counters.fixes_reanchored += 1
        self._fix_streak = []
        est = self._est
        if est is None:  # filter_state() had one
            return FixResult("not_running")
        if est.fix(z, r):
            self._diverged()
            return FixResult("diverged")
        return FixResult()

    def _agreeing(
        self, innovation: np.ndarray, r: np.ndarray, p_pp: np.ndarray
    ) -> list[tuple[float, np.ndarray, np.ndarray]]:
        """The refused fixes up to this one that agree, each with the next, oldest first. Their clock is the
        board's (samples on this timeline times the period): live and replay alike, and a new
        timeline (its clock starts again) forgets the old one's."""
        now = self._k * self.period_s
        keep: list[tuple[float, np.ndarray, np.ndarray]] = [(now, innovation, r)]
        for t, e, v in reversed(self._fix_streak):
            d = e - keep[-1][1]  # against the next newer one: a source tracing a path agrees, as one staying put
            if t > now or not float(np.sum(d * d / (v + keep[-1][2] + p_pp))) <= FIX_GATE_CHI2:
                break
            keep.append((t, e, v))
        self._fix_streak = keep[FIX_STREAK_MAX - 1 :: -1] if len(keep) > FIX_STREAK_MAX else keep[::-1]
        return self._fix_streak

    def filter_state(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The filter's x (3 axes, 3 states) and P (3, 3, 3), copies."""
        if self._est is None:
            return None
        x, p, _, _ = self._est.state()
        return x, p

    def set_filter_state(self, x: np.ndarray, p: np.ndarray) -> None:
        """Overwrite the filter state (the fix gate's re-anchor; tests provoke a numerical blow-up with it)."""
        if self._est is not None:
            self._est.set_state(x, p)  # (a rewind never restores a state from before this one)

    def widen_position(self, var: np.ndarray) -> bool:
        """Add `var` (m^2 per board axis) to the position variance: an error the fixes carry that
        the filter did not know of (a geodetic origin's). False when there is no filter yet."""
        state = self.filter_state()
        if state is None:
            return False
        x, p = state
        p[:, 0, 0] += var  # P_pp + v: still PSD
        self.set_filter_state(x, p)
        return True

    # --- reporting -------------------------------------------------------------------------

    def describe(self, online: bool = True) -> dict[str, Any]:
        """The retained `<base>/<node>/state` payload."""
        st = self.status
        out: dict[str, Any] = {"node": self.node, "state": str(self.state) if online else "offline", "online": online}
        if self.reason is not None:
            out["reason"] = self.reason
        if st is not None:
            out.update(version=st.version, mode=st.mode.name.lower(), period_us=st.period_us,
                       oversample=st.oversample, flags=int(st.flags))  # fmt: skip
        out["calibration"] = None if self.calibration is None else self.calibration.summary()
        out["counters"] = asdict(self.counters)
        if isinstance(self._est, ZuptEstimator):  # rest_detector = "zupt": its rests and tilts
            out["rests"] = self._est.report()
        return out


def _vec3(v: tuple[float, ...]) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


__all__ = ["NODE_STATES", "Axis", "FixResult", "NodePipeline", "NodeState", "PipelineCounters"]
