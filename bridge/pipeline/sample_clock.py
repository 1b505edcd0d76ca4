"""SampleClock: one node's sample times, its seq count reconciled with the arrival clock.

Theory of operation. The board stamps no time; it counts samples (u16 seq, which node.py unwraps
into k, the sample's index on its timeline). Counting alone goes wrong in two ways: an outage
longer than one seq wrap (65536 periods) hides whole wraps, and a board whose oscillator is off
its nominal period drifts away from real time for ever. So the arrival times are used too, but
only through their lower envelope: the earliest arrival of each block of samples
(CLOCK_BLOCK_S, at least CLOCK_BLOCK_MIN samples) is the one the transport delayed least, and a
single late frame (a stalled reader, a backlog) never moves it.

- rate: each block gives a point (k, arrival - k * nominal period); a least-squares line through
  the points, with forgetting (CLOCK_MEMORY_BLOCKS), is the board's true period. `ppm` says how
  much faster than nominal the board runs (positive: fast, its samples come early).
- stamps: between block ends, sample times are a straight line in k at the fitted period; one
  more than CLOCK_DEADBAND_S off the fitted line steers by what is beyond it over
  CLOCK_STEER_BLOCKS blocks, so they stay continuous and increasing while the rate is learnt.
- disagreement: a block whose earliest arrival is off the fitted line by more than `tolerance`
  (CLOCK_TOLERANCE_PERIODS periods or CLOCK_TOLERANCE_S, whichever is larger: far more than a
  transport's jitter, far less than an outage) starts the line again at the arrivals
  (`resync`) once the next block is off by the same to within CLOCK_AGREE_S: the board paused
  its sampling, or its seq skipped. The arrival clock wins. A backlog draining after a stall is
  late too, but by less each block (by more than CLOCK_AGREE_S unless its link is over 99 %
  full): it is left out, as one bogus block is.
- wraps: when the arrival clock saw more than half a seq wrap since the last sample, `outage`
  says what happened: seq's delta plus the whole wraps nearest to the arrival clock's count, when
  the two then agree within `tolerance` (WRAPS: the count is exact); else the arrival clock's
  count (ARRIVAL: the board paused, or the rate is not known well enough yet), unless seq went
  far back (REBOOT: the board restarted during the outage, its BOOTED STATUS lost).

This module does no I/O.
"""

from __future__ import annotations

import enum
import math
from typing import Final, Protocol

from protocol.seq import REORDER_WINDOW, SEQ_MODULO

#: A block of the rate fit lasts this long (s of the node's own time) ...
CLOCK_BLOCK_S: Final = 0.25
#: ... and holds at least this many samples (slow nodes).
CLOCK_BLOCK_MIN: Final = 8
#: The fit forgets a point's weight by 1/e over this many blocks (60 s at 0.25 s blocks).
CLOCK_MEMORY_BLOCKS: Final = 240
#: Seq time and the arrival clock disagree when they are further apart than the larger of these.
CLOCK_TOLERANCE_PERIODS: Final = 10
CLOCK_TOLERANCE_S: Final = 0.05
#: A board is not believed to run off its nominal period by more than this (10 %).
CLOCK_PPM_MAX: Final = 100_000.0
#: Stamps within this of the fitted line are not steered (their spacing stays the fitted period:
#: a line that moves by the jitter of one block's earliest arrival would otherwise show in it) ...
CLOCK_DEADBAND_S: Final = 0.002
#: ... and further off they reach it over this many blocks.
CLOCK_STEER_BLOCKS: Final = 4
#: Two blocks off the line are the board's time moving only if their offsets agree to within
#: this (a block's earliest arrival is that steady); a backlog drains its offset by 0.25 s x
#: (1 - 1 / drain rate) a block: 42 ms at 1.2x real time, 2 ms at 1.008x.
CLOCK_AGREE_S: Final = 0.002
#: A steering segment's period stays within this factor of nominal (stamps always increase).
_STEER_MAX: Final = 0.5


class Outage(enum.Enum):
    WRAPS = "wraps"
    ARRIVAL = "arrival"
    REBOOT = "reboot"


class Counters(Protocol):
    resyncs: int


class SampleClock:
    """Sample time of index k on one timeline, from its nominal period and the arrivals."""

    def __init__(self, period_s: float, k: int, t: float, *, counters: Counters, ppm: float = 0.0) -> None:
        self.period_s = period_s  # nominal
        self.block = max(CLOCK_BLOCK_MIN, math.ceil(CLOCK_BLOCK_S / period_s))
        self.tolerance = max(CLOCK_TOLERANCE_PERIODS * period_s, CLOCK_TOLERANCE_S)
        self._counters = counters  # resyncs are counted there
        self._off: float | None = None  # how far the last block was off the line, when it was
        self.t0 = t  # the anchor: arrivals are fitted relative to it (no epoch-sized sums)
        self._forget = 1.0 - 1.0 / CLOCK_MEMORY_BLOCKS
        limit = CLOCK_PPM_MAX * 1e-6 * period_s
        self._slope_max = limit
        self._slope = min(limit, max(-limit, -ppm * 1e-6 * period_s))  # true period - nominal
        self._rated = False  # the slope comes from this timeline's arrivals (two points or more)
        self._reset_fit()
        # the stamp segment: seg_t + (k - seg_k) * seg_p (read directly by node.py's fast path)
        self.seg_t, self.seg_k, self.seg_p = t, k, period_s + self._slope
        self.block_end = k + self.block  # the block closes at the first sample with k >= this
        self.emin = math.inf  # the block's earliest arrival, as arrival - stamp, and its k
        self.emin_k = k
        #: an arrival this much later than its stamp is more than half a seq wrap late (an outage)
        self.half_wrap = SEQ_MODULO // 2
        self.late_s = self.half_wrap * period_s

    def _reset_fit(self) -> None:
        self._w = 0.0  # weight, weighted means of k and y, co-moments (West's algorithm)
        self._mk = self._my = self._ckk = self._cky = 0.0

    @property
    def period_eff(self) -> float:
        """The board's period as the arrivals show it (s)."""
        return self.period_s + self._slope

    @property
    def ppm(self) -> float | None:
        """How much faster than nominal the board runs (parts per million), once measured."""
        return -self._slope / self.period_eff * 1e6 if self._rated else None

    def stamp(self, k: int) -> float:
        return self.seg_t + (k - self.seg_k) * self.seg_p

    def periods_since(self, k: int, t: float) -> float:
        """How many periods of the board's clock the arrival clock saw between sample k and `t`."""
        return (t - self.stamp(k)) / self.period_eff

    def outage(self, k: int, t: float, seq_delta: int) -> tuple[Outage, int, int]:
        """After sample k, one whose seq is `seq_delta` on (mod 2^16) arrived at `t`, more than
        half a wrap later by the arrival clock: what happened, how many periods on it is (its
        gap plus one), and how many whole wraps the gap hid (see the module docstring)."""
        n_arrival = self.periods_since(k, t)
        delta = seq_delta % SEQ_MODULO
        wraps = max(0, round((n_arrival - delta) / SEQ_MODULO))
        n = delta + wraps * SEQ_MODULO
        if n > 0 and abs(n_arrival - n) * self.period_eff <= self.tolerance:
            return Outage.WRAPS, n, wraps
        if self.half_wrap <= delta < SEQ_MODULO - REORDER_WINDOW:
            return Outage.REBOOT, 0, 0
        return Outage.ARRIVAL, max(1, round(n_arrival)), 0

    def observe(self, k: int, t: float) -> None:
        """Sample k arrived at `t` (finite; node.py keeps absurd times out): note it, and close
        the block once it is full. Call after stamping the sample."""
        e = t - self.stamp(k)
        if e < self.emin:
            self.emin, self.emin_k = e, k
        if k >= self.block_end:
            self.close(k)

    def _line(self, k: float) -> float:
        """The fitted envelope at k, relative to t0 and the nominal seq time (the y of a point)."""
        return self._my + self._slope * (k - self._mk)

    def close(self, k: int) -> None:
        """End the block at sample k: fit its point, check it against the line, start a stamp
        segment at k that steers onto the line over one block."""
        s_k = self.stamp(k)
        nominal = self.t0 + k * self.period_s
        if math.isfinite(self.emin):
            kb = self.emin_k
            y = self.emin + self.stamp(kb) - self.t0 - kb * self.period_s
            off = y - self._line(kb)
            if self._w > 0 and abs(off) > self.tolerance:
                # one block off the line may be one bogus early time: the fit leaves it out; two in
                # a row that agree are the board's time moving (a pause, a skipped seq): resync.
                # A draining backlog's offsets shrink block by block: they do not agree
                last, self._off = self._off, off
                if last is None or abs(off - last) > CLOCK_AGREE_S:
                    self._steer(k, s_k, nominal)
                    return
                self._counters.resyncs += 1
                self._reset_fit()
                self._add(kb, y)
                self.seg_t, self.seg_k, self.seg_p = nominal + self._line(k), k, self.period_eff
                self._next_block(k)
                return
            self._off = None
            self._add(kb, y)
        self._steer(k, s_k, nominal)

    def _steer(self, k: int, s_k: float, nominal: float) -> None:
        off = nominal + self._line(k) - s_k if self._w > 0 else 0.0
        # continuous in `off` (no step at the deadband's edge): a replay of the arrivals rounded to
        # the microsecond must give the live run's times
        steer = math.copysign(max(0.0, abs(off) - CLOCK_DEADBAND_S), off)
        p = self.period_eff + steer / (self.block * CLOCK_STEER_BLOCKS)
        lo, hi = self.period_s * (1 - _STEER_MAX), self.period_s * (1 + _STEER_MAX)
        self.seg_t, self.seg_k, self.seg_p = s_k, k, min(hi, max(lo, p))
        self._next_block(k)

    def _next_block(self, k: int) -> None:
        self.block_end = k + self.block
        self.emin, self.emin_k = math.inf, k

    def _add(self, k: float, y: float) -> None:
        lam = self._forget
        w = self._w * lam + 1.0
        dk, dy = k - self._mk, y - self._my
        self._mk += dk / w
        self._my += dy / w
        self._ckk = self._ckk * lam + dk * (k - self._mk)
        self._cky = self._cky * lam + dk * (y - self._my)
        self._w = w
        if self._ckk > 0:
            slope = self._cky / self._ckk
            self._slope = min(self._slope_max, max(-self._slope_max, slope))
            self._rated = True

    def skip(self, k_last: int, k: int) -> None:
        """Samples k_last + 1 .. k - 1 never came (a gap): a gap past the block's end closes it
        at k_last, and k starts a segment on the line without steering (over a long gap the
        steering would be multiplied)."""
        if k < self.block_end:
            return
        self.close(k_last)
        nominal = self.t0 + k * self.period_s
        if self._w > 0:
            self.seg_t = nominal + self._line(k)
        else:
            self.seg_t = self.stamp(k_last) + (k - k_last) * self.period_eff
        self.seg_k, self.seg_p = k, self.period_eff
        self._next_block(k)

    def resync(self, k: int, t: float) -> None:
        """The arrival clock wins: sample k is at `t`, the fit starts again there (rate kept)."""
        self._counters.resyncs += 1
        self._off = None
        self._reset_fit()
        self._add(k, t - self.t0 - k * self.period_s)
        self.seg_t, self.seg_k, self.seg_p = t, k, self.period_eff
        self._next_block(k)
