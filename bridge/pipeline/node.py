"""NodePipeline: one node's messages in, estimates out.

Theory of operation. A node is created when it first speaks. Until its first STATUS the
pipeline knows neither oversample nor period, so samples are counted (`no_status`) and dropped
(the service asks the node for a STATUS). k counts samples from the first sample frame seen (seq
deltas, unwrapped); a gap of m samples is predicted across in one step of (m + 1) periods. Sample
time is k on a SampleClock (sample_clock.py), anchored at the first frame's arrival: the seq count,
with the board's rate and any disagreement taken from the arrivals' lower envelope, so transport
jitter never enters the filter and a board off its nominal period does not drift (`clock_ppm`).
After a silence of more than half a seq wrap by the arrival clock (_reconcile), whole wraps are
counted from the arrival clock (`seq_wraps`): seq alone cannot tell an outage of 70 s from one of
4.5 s at 1 kHz. An arrival time that is not finite or beyond ARRIVAL_MAX_S never becomes an anchor
(`bad_time`) nor enters the clock: the next good one does.

States (NodeState) and what each accepts:

    waiting_status  nothing but a STATUS (samples: `no_status`)
    calibrating     raw mode, the start-up rest calibration is being taken (RAW_SAMPLE)
    running         raw mode with a calibration (RAW_SAMPLE), or position mode (POSITION, VELOCITY)
    diverged        as running; the filter blew up and was restarted, and has not yet run
                    RECOVERY_S (and RECOVERY_SAMPLES) without blowing up again
    idle            mode 0: no samples expected
    unsupported     a STATUS this bridge cannot serve (protocol version, period outside
                    PERIOD_MIN_US..PERIOD_MAX_US): every sample is counted (`unsupported`)

A STATUS whose period, oversample, mode or version flaps (STATUS_FLAPS_MAX changes in a row, each
within STATUS_SETTLE_SAMPLES samples of the last) makes the node `unsupported`, its reason saying
so, until the STATUS holds that long (`status_flaps`). A BOOTED STATUS of a running timeline is
confirmed by the next sample: a seq that goes on is no reboot (`booted_ignored`, the state's
reason says so), so a flag stuck on does not restart the calibration for ever.

A sample the node's mode does not send (RAW_SAMPLE in position or idle mode, POSITION or
VELOCITY in raw or idle mode) is counted (`wrong_mode`) and dropped. A reboot (STATUS with
BOOTED and seq back at 0, or seq jumping far back) starts the node again: new timeline, new
filter, a new rest calibration. A changed period or oversample keeps the calibration and the filter's estimate
and goes on from the next sample (a new anchor); a changed mode starts a new origin but keeps
the calibration. Raw nodes first rest-calibrate (calibration.py), waiting for a rest if they
move (docs/decisions/pipeline.md, "A start in motion"); position-mode nodes integrate on board, and their
positions enter the filter as position measurements.

Every refused input is counted in PipelineCounters; nothing here raises on remote input (and
bridge/core/dispatch.py guards against a bug that would).

The estimator itself (units, filter, rest detection, ZUPTs, bias, rewind, smoother) is
estimator.py's: Estimator (the `still` preset, and every position-mode node) or MotionEstimator
(the rest-policy presets, `handheld` and `foot`), both seen through NodeEstimator below. node.py computes its FilterParams once (from the config,
the period and oversample, the calibration) whenever it starts or retimes one, and calls it per
sample (`step_raw`, or `step_position` with the board's rest flag). setup.py compiles estimator.py
with Cython; where it could not, the same file runs interpreted (`COMPILED` says which), and
tests/bridge/pipeline/test_kernel.py holds the two to each other.

The smoother (estimator.py). Each filter step is kept in a history; when a motion segment ends
in a rest, RTS runs backwards over it. The history is bounded in bytes (`pipeline.smoother_budget_mb`,
or the node's share of `smoother_total_mb` that the Dispatcher hands it; estimator.STEP_BYTES a
step) and in time (`max_segment_s`): a longer segment drops its oldest steps, is smoothed over its
newest part and counted (`truncated`). The pass itself is a queued job that advances
SMOOTH_STEPS_PER_CALL steps per filter step of the node (the backward pass, then the estimates,
oldest first), so that no single call blocks the event loop for a whole segment
(docs/decisions/pipeline.md, "Smoother memory").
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
from array import array
from dataclasses import asdict, dataclass, replace
from types import ModuleType
from typing import Any, Final, Protocol

import numpy as np

from protocol import Axis, IntegratorFlag, Mode, Position, RawSample, SeqEvent, SeqTracker, Status, StatusFlag, Velocity
from protocol.messages import ADC_MAX, OVERSAMPLE_MAX, OVERSAMPLE_MIN, PROTOCOL_VERSION

from ..config import AnalogConfig, Config, PipelineConfig
from . import estimator
from .calibration import (
    SPREAD_RATIO_MAX,
    Calibration,
    CalibrationStore,
    MeanWander,
    RestAccumulator,
    axes_agree,
    contradiction,
)
from .estimate import Estimate, EstimateKind
from .estimator import MOTION_STEP_BYTES, STEP_BYTES
from .model import P, V
from .params import FilterParams
from .policy import policy_for
from .sample_clock import Outage, SampleClock
from .units import integrator_to_m, mean_counts

#: The estimator is the compiled extension (setup.py), not estimator.py run interpreted.
KERNEL_AVAILABLE: Final = estimator.COMPILED
log = logging.getLogger("accelbridge.pipeline")


class NodeEstimator(Protocol):
    """What a node calls of its estimator (estimator.Estimator and estimator.MotionEstimator)."""

    report_changed: bool  # a rest was accepted or taken back since the node last looked
    timeline: int  # the node's timeline id, stamped on every estimate (_next_timeline_id)

    def restart(self, pos_var: float, accel_var: Any, vel_var: float | None = None) -> None: ...
    def step_raw(self, k: int, seq: int, t: float, sx: float, sy: float, sz: float) -> list[Estimate] | None: ...
    def step_raw_many(
        self, anchor: float, ks: Any, seqs: Any, xs: Any, ys: Any, zs: Any
    ) -> tuple[list[Estimate], int]: ...
    def step_position(self, k: int, seq: int, t: float, px: float, py: float, pz: float,
                      board_rest: bool) -> list[Estimate] | None: ...  # fmt: skip
    def position_chi2(self, k: int, px: float, py: float, pz: float, r: float) -> float: ...
    def fix(self, position: Any, var: Any) -> bool: ...
    def state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]: ...
    def set_state(self, x: Any, p: Any) -> None: ...
    def set_history_steps(self, n: int) -> None: ...
    def configure(self, params: FilterParams) -> None: ...
    def drain(self) -> list[Estimate]: ...
    def report(self) -> dict[str, Any] | None: ...
    @property
    def pending(self) -> int: ...
    @property
    def history(self) -> int: ...
    @property
    def jobs(self) -> int: ...


#: A raw node's start-up calibration holds its samples (k, seq, t and the three sums: 48 bytes
#: each) so that the filter runs from the first one, where the node was met, once it is calibrated;
#: beyond this many the oldest half is let go (the filter then starts later: 10 to 20 s before its
#: rest at 100 Hz, 1 to 2 s at 1 kHz), which bounds the memory (98 kB a node) and the one call that
#: runs them, smoothing included: 13 to 34 ms compiled, 0.6 s interpreted (docs/decisions/pipeline.md).
HOLD_MAX_SAMPLES: Final = 2048
_HELD: Final = 6  # doubles a held sample
#: A start-up calibration window (calibration_s of the board's time, by seq) is a rest only if at
#: least this share of its samples arrived and they fill MeanWander.MIN_BLOCKS of its blocks: a
#: quarter second of a smooth move passes the rest bounds (docs/decisions/scaling-round2.md).
CALIBRATION_COVER_MIN: Final = 0.5
#: Position-mode frames of one seq are held until all six arrive or this many newer seqs show up.
ASSEMBLY_DEPTH: Final = 4
#: Supported sample periods. Below 100 us the rest window alone would hold thousands of steps;
#: above 10 s one prediction step is too long for the constant-acceleration model (the firmware
#: clamps at 1 s, the simulator takes 100 us..10 s). Other periods make the node `unsupported`.
PERIOD_MIN_US: Final = 100
PERIOD_MAX_US: Final = 10_000_000
#: The rest window in samples is rest_window_s / period, at most this: 0.5 s at 100 us (the
#: default window, 0.25 s, fits). Each sample of it is held up to three times (the detector's
#: ring, the rewind window, the bias queue), so an unbounded window costs memory per node.
REST_WINDOW_MAX_SAMPLES: Final = 5000
#: A node's `unsupported` warning is logged at most once per this (s); its state carries the reason.
UNSUPPORTED_LOG_INTERVAL_S: Final = 60.0
#: A STATUS that changes the node's timing (version, mode, period or oversample) within this many
#: samples of the previous change is a flap, and this many flaps in a row make the node
#: `unsupported` (its reason says flapping) until its STATUS holds for as many samples: each change
#: restarts or retimes the filter, which costs several samples' worth of CPU (docs/decisions/pipeline.md).
STATUS_SETTLE_SAMPLES: Final = 100
STATUS_FLAPS_MAX: Final = 3
#: An arrival time beyond this (seconds, either sign; the year 2286 as epoch time) is absurd.
ARRIVAL_MAX_S: Final = 1e10
#: After a divergence the state says `diverged` until the filter has run this long, and at least
#: RECOVERY_SAMPLES samples, without diverging again.
RECOVERY_S: Final = 1.0
RECOVERY_SAMPLES: Final = 10
#: A filter restarted after a divergence does not know where the node is (a long gap, a blow-up):
#: position and velocity variance start at this (m^2, (m/s)^2; a std of 10 km), so a fix passes the
#: gate and nothing published claims what it cannot know.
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
#: pass; a source that keeps saying the same thing is believed (docs/decisions/pipeline.md).
FIX_REANCHOR_AFTER: Final = 3
FIX_REANCHOR_S: Final = 1.5
FIX_STREAK_MAX: Final = 64  # refused fixes remembered (MAX_FIX_RATE_HZ 25 x 1.5 s is 38)
#: Position-mode boards: a position beyond this (m, after unwrapping) is refused (`bad_value`); the
#: board's own positions must also pass FIX_GATE_CHI2 against the filter's prediction, or the filter
#: starts again at the board's position and velocity (`jumps`: the board's origin moved, or the
#: bridge met it mid-travel).
BOARD_POSITION_MAX_M: Final = FIX_POSITION_MAX_M


class StartKind(enum.StrEnum):
    """How a raw node's filter last started (its state's `start`)."""

    REST = "rest"  # the start-up window was a rest by every test (calibration.py)
    MOVING = "moving"  # it moved at start: a stored calibration, or a later window's, is in use
    CALIBRATED = "calibrated"  # with a calibration at hand, no start-up window (a preset, a mode change)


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
#: under 50 ms where the estimator runs interpreted too (docs/decisions/pipeline.md has the figures). A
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
    calibration_sparse: int = 0  # start-up calibration windows refused because most of their frames were lost
    fixes_reanchored: int = 0  # fixes applied after refused ones agreed for FIX_REANCHOR_S (the filter was wrong)
    internal_errors: int = 0  # bugs caught by the dispatcher's last-resort guard (node restarted)
    jumps: int = 0  # position-mode positions the filter could not have predicted: restarted at the board's

    seq_wraps: int = 0  # whole seq wraps hidden in outages, counted by the arrival clock (in `missing` too)
    status_flaps: int = 0  # STATUS timing changes while flapping (STATUS_FLAPS_MAX): not acted on
    booted_ignored: int = 0  # STATUS BOOTED whose next sample went on with the seq: no reboot
    resyncs: int = 0  # sample times re-anchored on the arrival clock (it disagreed with seq: sample_clock.py)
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
        self._est: NodeEstimator | None = None
        self._policy = False  # self._est runs the rest policy (MotionEstimator)
        self._ppm = 0.0  # the board's clock rate as last measured: a new timeline starts from it
        self._timing_changed_at = -STATUS_SETTLE_SAMPLES  # samples + unsupported at the last timing change
        self._flaps = 0  # timing changes in a row within STATUS_SETTLE_SAMPLES of the one before
        self._flapping = False  # unsupported for flapping: it ends once the STATUS holds
        self.timeline = 0  # the id of the timeline being stamped (_next_timeline_id); 0 before the first
        self._boot_pending = False  # a BOOTED STATUS waits for the next sample's seq to confirm it
        self._status_note: str | None = None  # a STATUS flag not acted on, and why (the state says it)
        self._override_stored = False  # `recalibrate`: the next rest replaces a stored calibration it contradicts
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
        #: k of the first calibration sample of this timeline (the deadline runs from it) and of the
        #: current window's: both count board time (the seq), so lost frames neither stretch a window
        #: past calibration_s nor the deadline past calibration_deadline_s
        self._calibrating_k0: int | None = None
        self._window_k0: int | None = None
        self._moving_logged = False
        self._sparse_logged = False
        self._held = array("d")  # the start-up calibration's samples (HOLD_MAX_SAMPLES, _HELD)
        self.start_kind: StartKind | None = None
        #: the filter has seen a rest since it started (before, its velocity is unknown)
        self.velocity_known = False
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
                    self.start_kind = StartKind.CALIBRATED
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
        clock = getattr(self, "_clock", None)
        if clock is not None and clock.ppm is not None:
            self._ppm = clock.ppm  # the same oscillator after a reboot or a new period
        self._clock: SampleClock | None = None  # made by the first sample (it anchors the timeline)
        self._k = 0
        if getattr(self, "_boot_pending", False):  # a new timeline anyway: nothing to confirm
            self._boot_pending = False
            self._fast_path_limits()

    def _start_accumulator(self) -> None:
        needed = max(2, math.ceil(self.config.calibration_s / self.period_s))
        self._accumulator = RestAccumulator(needed, self.period_s)
        self._window_k0 = None
        oversample = 1 if self.status is None else self.status.oversample
        self._wander = MeanWander(needed, 1.0 / (12 * oversample))

    def recalibrate(self) -> None:
        """Run the rest calibration again from the next sample (the `recalibrate` command): the
        operator's word, so a rest that contradicts the stored calibration replaces it."""
        self.calibration = None
        self._new_timeline()
        self._override_stored = True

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
        if self.state is _UNSUPPORTED and not self._settled():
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
        old = self.status
        if old is not None and _timing(old) != _timing(status) and self._flapping_status(status):
            return
        reason = self.unsupported_reason(status)
        if reason is not None:
            if self.state is not NodeState.UNSUPPORTED or reason != self.reason:
                self._unsupported(reason)
            self.status = status
            return
        self.status, self.reason = status, None
        if old is None or self.state is NodeState.UNSUPPORTED:
            self._new_timeline()
            return
        if StatusFlag.BOOTED in status.flags:
            if self._seq.last is None or _timing(old) != _timing(status):  # nothing to wait for: start again now
                self.counters.reboots += 1
                self._new_timeline()
            else:  # a reboot restarts seq at 0: the next sample's seq confirms it (_timeline)
                self._boot_pending = True
                self._sum_limit = -1  # so the fast path declines every sample until then
        elif old.mode != status.mode:
            self.counters.restarts += 1
            self._new_timeline(calibrate=False)
        elif (old.oversample, old.period_us) != (status.oversample, status.period_us):
            self.counters.restarts += 1
            self._retime()
        elif old.flags != status.flags:
            self.changed = True

    def _unsupported(self, reason: str) -> None:
        self.state, self.reason, self.changed = NodeState.UNSUPPORTED, reason, True
        now = time.monotonic()  # a board flipping its STATUS would log a line per frame
        if now - self._unsupported_logged >= UNSUPPORTED_LOG_INTERVAL_S:
            self._unsupported_logged = now
            log.warning("node %d: unsupported: %s (said at most once a minute; the state carries the reason)",
                        self.node, reason)  # fmt: skip
        # nothing runs until a supported STATUS starts a new timeline: free what ran
        self._est = self._accumulator = None
        self._assembly = {}
        self._boot_pending = False
        self._restart_timeline()

    def _flapping_status(self, status: Status) -> bool:
        """A STATUS that changes the node's timing: true when it is a flap too many (the node is
        `unsupported` for flapping, this STATUS kept for when it ends) or one while flapping."""
        now = self.counters.samples + self.counters.unsupported
        self._flaps = self._flaps + 1 if now - self._timing_changed_at < STATUS_SETTLE_SAMPLES else 0
        self._timing_changed_at = now
        if self._flaps < STATUS_FLAPS_MAX:
            return False
        self.counters.status_flaps += 1
        self.status = status
        if not self._flapping:
            self._flapping = True
            self._unsupported(f"STATUS flapping: its period, oversample, mode or version changed {self._flaps + 1} "
                              f"times, each within {STATUS_SETTLE_SAMPLES} samples of the last; samples are "
                              f"dropped until it holds for {STATUS_SETTLE_SAMPLES} samples")  # fmt: skip
        return True

    def _settled(self) -> bool:
        """An unsupported node that was flapping, whose STATUS has now held STATUS_SETTLE_SAMPLES
        samples: it goes on with that STATUS (a new timeline, calibration kept), true; or false."""
        status = self.status
        if not self._flapping or status is None:
            return False
        if self.counters.samples + self.counters.unsupported - self._timing_changed_at < STATUS_SETTLE_SAMPLES:
            return False
        self._flapping, self._flaps = False, 0
        reason = self.unsupported_reason(status)
        if reason is not None:
            self.reason, self.changed = reason, True  # what it settled on is unsupported itself
            return False
        self.reason = None
        self._new_timeline(calibrate=False)
        return True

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
        tracker, clock = self._seq, self._clock
        if self._boot_pending:
            self._boot_pending = False
            self._fast_path_limits()
            if not tracker.continues(seq):
                return self._rebooted(seq, t, good_t)
            self.counters.booted_ignored += 1  # a flag stuck on, or a STATUS from before a reset
            self._status_note = (
                f"STATUS said BOOTED but seq went on ({self.counters.booted_ignored} times): not a reboot"
            )
            self.changed = True
        if tracker.last is None or clock is None:
            return self._anchor(seq, t, good_t)
        if good_t and clock.periods_since(self._k, t) > clock.half_wrap:
            return self._reconcile(seq, t, clock)
        event = tracker.observe(seq)
        if event is SeqEvent.NEXT:
            self._k += 1
        elif event is SeqEvent.GAP:
            k_last = self._k
            self._k += tracker.last_missing + 1
            clock.skip(k_last, self._k)
            self.counters.gaps += 1
            self.counters.missing += self._seq.last_missing
        elif event is SeqEvent.DUPLICATE:
            self.counters.duplicates += 1
            return None
        elif event is SeqEvent.LATE:
            self.counters.late += 1
            return None
        else:  # RESTART: the counter went far back without a BOOTED status: a reboot all the same
            return self._rebooted(seq, t, good_t)
        t_sample = clock.stamp(self._k)
        if good_t:
            clock.observe(self._k, t)
        return t_sample

    def _anchor(self, seq: int, t: float, good_t: bool) -> float | None:
        """The first sample of a timeline: its arrival anchors the clock."""
        if not good_t:
            self.counters.bad_time += 1
            return None
        self._seq.observe(seq)
        self._k = 0
        self._clock = SampleClock(self.period_s, 0, t, ppm=self._ppm, counters=self.counters)
        self._next_timeline_id(t)
        return t

    def _next_timeline_id(self, t: float) -> None:
        """A new timeline id, stamped on the estimates from now on: the arrival time of its first
        sample in epoch milliseconds, and always above the last (docs/decisions/home-assistant.md,
        "Timeline id"): unique across reboots and bridge restarts, the same in a replay."""
        self.timeline = max(round(t * 1000.0), self.timeline + 1)
        if self._est is not None:
            self._est.timeline = self.timeline

    def _rebooted(self, seq: int, t: float, good_t: bool) -> float | None:
        self.counters.reboots += 1
        self._status_note = None
        self._new_timeline()
        return self._anchor(seq, t, good_t)

    def _reconcile(self, seq: int, t: float, clock: SampleClock) -> float | None:
        """The arrival clock says more than half a seq wrap passed since the last sample: seq
        cannot say how many wraps, the arrival clock can (SampleClock.outage)."""
        last = self._seq.last
        if last is None:  # _timeline checked
            return None
        kind, n, wraps = clock.outage(self._k, t, seq - last)
        if kind is Outage.REBOOT:
            return self._rebooted(seq, t, True)
        self._next_timeline_id(t)  # seq alone no longer tells this sample from one before the outage
        self._k += n
        if kind is Outage.WRAPS:
            clock.skip(self._k - n, self._k)
            self.counters.seq_wraps += wraps
        else:
            clock.resync(self._k, t)
        self._seq.resume(seq, n - 1)
        self.counters.gaps += 1
        self.counters.missing += n - 1
        t_sample = clock.stamp(self._k)
        clock.observe(self._k, t)
        return t_sample

    def on_raw_values(self, seq: int, x: int, y: int, z: int, t: float) -> list[Estimate] | None:
        """The common case of a RAW_SAMPLE given by its fields, or None: the node is running and
        the sample is the next in sequence with sums in range, arriving within half a seq wrap of
        its time and inside its clock's block. Anything else goes through on_message. Given by
        its fields so that a bulk reader builds no RawSample for what this takes
        (Dispatcher.feed_samples)."""
        est, tracker, clock = self._est, self._seq, self._clock
        last = tracker.last
        if est is None or last is None or seq != (last + 1) & 0xFFFF or self.state is not _RUNNING:
            return None
        k = self._k + 1
        if clock is None or k >= clock.block_end:  # (a clock whenever seq has a last) the block closes
            return None
        limit = self._sum_limit
        if x > limit or y > limit or z > limit:
            return None
        t_sample = clock.seg_t + (k - clock.seg_k) * clock.seg_p  # SampleClock.stamp, inlined
        e = t - t_sample
        if e > clock.late_s:  # an outage hid seq wraps: _reconcile
            return None
        tracker.last = seq  # SeqTracker.observe's NEXT branch, inlined
        self._k = k
        if e < clock.emin and t >= -ARRIVAL_MAX_S:  # SampleClock.observe, inlined (NaN: false)
            clock.emin, clock.emin_k = e, k
        self.counters.samples += 1
        if x == 0 or y == 0 or z == 0 or x == limit or y == limit or z == limit:
            self.counters.saturated += 1  # (as _on_raw)
        return self._step_raw(est, seq, t_sample, x, y, z)

    def _step_raw(self, est: NodeEstimator, seq: int, t_sample: float, x: int, y: int, z: int) -> list[Estimate]:
        out = est.step_raw(self._k, seq, t_sample, x, y, z)
        if out is None:
            return self._diverged()
        if est.report_changed:
            est.report_changed = False
            self.changed = True  # a rest accepted or retracted: the retained state says so
        if not self.velocity_known:
            self._saw_rest(out)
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
        accumulator = self._accumulator
        if accumulator is not None:
            counts = mean_counts((msg.x, msg.y, msg.z), n)
            k = self._k
            if self._window_k0 is None:
                self._window_k0 = k
                if self._calibrating_k0 is None:
                    self._calibrating_k0 = k
            if self._wander is not None:
                self._wander.add(counts, k - self._window_k0)
            if self._holds():
                self._hold(msg.seq, t_sample, msg.x, msg.y, msg.z)
            accumulator.add(counts)
            # a window is calibration_s of the board's time, however many of its frames were lost
            if k - self._window_k0 + 1 >= accumulator.needed and accumulator.count >= 2:
                return self._finish_calibration()
            return []
        if self.calibration is None:
            return []
        sums = (msg.x, msg.y, msg.z)
        if 0 in sums or limit in sums:  # every conversion of an axis clipped: counted (docs/decisions/pipeline.md)
            self.counters.saturated += 1
        est = self._est
        if est is None:  # a raw node with a calibration has an estimator (_start_filter); a bug if not
            self.counters.internal_errors += 1
            self.restart()
            return []
        return self._step_raw(est, msg.seq, t_sample, msg.x, msg.y, msg.z)

    def _finish_calibration(self) -> list[Estimate]:
        """A start-up window is complete: take it, or the stored calibration, or wait for the next
        window; once calibrated, start the filter at the first sample held and run it over them."""
        accumulator, status = self._accumulator, self.status
        if accumulator is None or status is None:  # only called while calibrating
            return []
        n = status.oversample
        fresh = accumulator.result(
            oversample=n,
            counts_per_g=np.array(self.analog.counts_per_g),
            default_zero=np.array(self.analog.zero_g_counts),
            sensitivity=self.six_position,
        )
        stored = self.store.load(self.node)
        against = None if stored is None or self._override_stored else contradiction(fresh, stored)
        # the block means of a rest stay put (a move's tail at one end of the window moves them)
        wanders = self._wander is not None and self._wander.decides and self._wander.moving()
        # a window whose frames were mostly lost says too little to be a rest: a smooth move's
        # quarter second looks like one (CALIBRATION_COVER_MIN)
        wander = self._wander
        sparse = accumulator.count < CALIBRATION_COVER_MIN * accumulator.needed or (
            wander is not None and wander.block >= 2 and not wander.decides  # (a window too short for blocks: never)
        )
        if fresh.at_rest and not wanders and against is None and not sparse:
            self.calibration = fresh
            self.start_kind = StartKind.REST
            self.store.save(self.node, fresh)
        elif stored is not None:
            # moving at start (a bridge restart mid-motion): the stored calibration is better, and stays
            if fresh.at_rest and against is not None:
                log.warning("node %d: its start-up window contradicts the stored calibration (%s): taken as "
                            "moving, the stored one is used and kept (`recalibrate` at rest replaces it)",
                            self.node, against)  # fmt: skip
            self.calibration = Calibration(**{**asdict(stored), "source": "stored"})
            self.start_kind = StartKind.MOVING
        elif (not sparse and self._wander is not None and not self._wander.moving()
              and accumulator.spread_ratio(n) <= SPREAD_RATIO_MAX and axes_agree(fresh.noise_var_mps2)):  # fmt: skip
            self.calibration = fresh  # not a rest by calibration.py's bounds, but steady: a noisy sensor
            self.start_kind = StartKind.REST
        else:
            # moving (or too few frames), nothing stored: wait for a rest, window after window, until the deadline
            deadline = self.config.calibration_deadline_s
            noise = float(np.sqrt(np.max(fresh.noise_var_mps2)))
            if sparse:
                self.counters.calibration_sparse += 1
            else:
                self.counters.calibration_moving += 1
                self._moving_samples += accumulator.count
            waited = 0 if self._calibrating_k0 is None else self._k - self._calibrating_k0 + 1
            if waited * self.period_s < deadline:  # board time: lost frames do not stretch the deadline
                if sparse and not self._sparse_logged:
                    self._sparse_logged = True
                    log.warning("node %d: %d of the %d frames of its start-up calibration window arrived: too few "
                                "to tell a rest; waiting for a fuller window, at most %g s", self.node,
                                accumulator.count, accumulator.needed, deadline)  # fmt: skip
                elif not sparse and not self._moving_logged:
                    self._moving_logged = True
                    log.warning("node %d: moving during its start-up calibration (noise %.3g m/s^2): waiting for "
                                "a rest, at most %g s", self.node, noise, deadline)  # fmt: skip
                self._start_accumulator()
                return []
            log.warning("node %d: no rest within %g s: calibration taken while moving (source moving_start, noise "
                        "%.3g m/s^2); expect drift, recalibrate at rest", self.node, deadline, noise)  # fmt: skip
            self.calibration = replace(fresh, source="moving_start")
            self.start_kind = StartKind.MOVING
        if self._moving_samples:  # a later window's rest: the node moved before it
            self.start_kind = StartKind.MOVING
        self._override_stored = False
        self.counters.calibrations += 1
        rest_samples = accumulator.count
        self._accumulator = self._wander = None
        self._r = self.calibration.noise_var_for(n)
        self._bias_var = self._r / max(1, rest_samples)  # the rest mean's own uncertainty
        self._start_filter()
        self.state = NodeState.RUNNING
        self.changed = True
        return self._run_held()

    def _holds(self) -> bool:
        """The filter will start at the first calibration sample, its velocity unknown (either
        preset), so the samples are held until then."""
        return self.config.start_velocity_sd_mps > 0

    def _hold(self, seq: int, t: float, x: int, y: int, z: int) -> None:
        held = self._held
        if len(held) >= HOLD_MAX_SAMPLES * _HELD:
            del held[: HOLD_MAX_SAMPLES // 2 * _HELD]
        held.extend((float(self._k), float(seq), t, float(x), float(y), float(z)))

    def _run_held(self) -> list[Estimate]:
        """The filter over the samples its calibration held, from the first: their filtered
        estimates are late and dropped but the last (this sample's); smoothed ones go out (the
        motion from where the node was met to its first rest, when it moved)."""
        held, self._held = self._held, array("d")
        est = self._est
        if est is None or not held:
            return []
        out: list[Estimate] = []
        last = len(held) - _HELD
        for o in range(0, len(held), _HELD):
            got = est.step_raw(int(held[o]), int(held[o + 1]), held[o + 2], held[o + 3], held[o + 4], held[o + 5])
            if got is None:
                self.counters.estimates += len(out)
                return out + self._diverged()
            self._saw_rest(got)
            out += got if o == last else [e for e in got if e.kind == EstimateKind.SMOOTHED]
        self.counters.estimates += len(out)
        return out

    def _saw_rest(self, out: list[Estimate]) -> None:
        """The velocity is known from the filter's first rest on (its state says so)."""
        for e in out:
            if e.stationary and e.kind == EstimateKind.FILTERED:
                self.velocity_known = self.changed = True
                return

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
            preset=cfg.preset,
            policy=policy_for(cfg, fitted=raw and cal is not None and len(cal.g_per_count) == 9),
        )  # fmt: skip

    def _accel_var(self) -> tuple[float, float, float]:
        """The filter's starting acceleration variance: the calibration's noise, else 1 (m/s^2)^2."""
        if self.calibration is None:
            return (1.0, 1.0, 1.0)
        r = self._r
        return (float(r[0]), float(r[1]), float(r[2]))

    def _start_filter(self) -> None:
        """A filter at the origin with velocity 0: a new estimator, or the node's restarted (after
        a divergence: same calibration, bias kept, position unknown: LOST_VAR). Its velocity is
        unknown (`start_velocity_sd_mps`) until its first rest: a start in motion cannot be told
        from one at rest while the velocity is constant."""
        if self.status is None:  # only called with a status
            return
        pos_var = 0.0 if self.state is not NodeState.DIVERGED else LOST_VAR
        vel_var = max(pos_var, self.config.start_velocity_sd_mps**2)
        if self._est is None:
            policy = self.config.preset != "still" and self.status.mode is Mode.RAW
            self._policy = policy
            module = self.estimator_module
            make = module.MotionEstimator if policy else module.Estimator
            self._est = make(self._params(), node=self.node, counters=self.counters,
                             bias=self._bias.tolist(), bias_var=self._bias_var.tolist())  # fmt: skip
            self._est.timeline = self.timeline
            self._fast_path_limits()
        self._est.restart(pos_var, self._accel_var(), vel_var)
        self.velocity_known = vel_var == 0.0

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

    def _start_at_board(self, pos: np.ndarray, vel: np.ndarray, r: float) -> NodeEstimator:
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
        policy = self.config.preset != "still" and self.status is not None and self.status.mode is Mode.RAW
        steps = self._smoother_budget // (MOTION_STEP_BYTES if policy else STEP_BYTES)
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
        reason = self.reason or self._status_note
        if reason is not None:
            out["reason"] = reason
        if st is not None:
            out.update(version=st.version, mode=st.mode.name.lower(), period_us=st.period_us,
                       oversample=st.oversample, flags=int(st.flags))  # fmt: skip
        ppm = None if self._clock is None else self._clock.ppm
        out["clock_ppm"] = None if ppm is None else round(ppm, 1)  # the board's oscillator, + fast (sample_clock.py)
        out["calibration"] = None if self.calibration is None else self.calibration.summary()
        if self.start_kind is not None:
            out["start"] = {"kind": str(self.start_kind), "velocity_known": self.velocity_known}
        out["counters"] = asdict(self.counters)
        report = None if self._est is None else self._est.report()
        if report is not None:  # the rest policy: its rests and tilts
            out["rests"] = report
        return out


def _timing(status: Status) -> tuple[int, Mode, int, int]:
    """What of a STATUS restarts or retimes a node when it changes."""
    return (status.version, status.mode, status.oversample, status.period_us)


def _vec3(v: tuple[float, ...]) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


__all__ = ["NODE_STATES", "Axis", "FixResult", "NodePipeline", "NodeState", "PipelineCounters"]
