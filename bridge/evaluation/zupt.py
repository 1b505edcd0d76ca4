"""Rest detection for real pauses, and zero-velocity updates gated by the filter.

Theory of operation. Without a gyroscope a tilt cannot be told from an acceleration while the
board moves, so the gravity direction left by the last rest is stale after every hand-held
move (1-2 degrees of tilt leave 20-30 mg in the "gravity-free" acceleration). Two regimes:

* **Moving -> rest** uses only rotation-invariant evidence: Skog's SHOE statistic restricted to
  the accelerometer (Skog et al., "Zero-velocity detection: an algorithm evaluation", IEEE TBME
  2010, eq. 8 without the gyro term) on a short window (`window_s`, 30 ms by default, a fifth
  of the shortest rest):

      T = 1/W * sum_j |f_j - g * mean(f)/|mean(f)||^2 / sigma^2

  It fuses the moving variance (spread about the window mean) and the magnitude test (|mean f|
  against g) and does not care where gravity points. sigma^2 is the calibration's noise; the
  statistic's level at rest (tremor included) is learned at every rest, and a window is quiet
  below `gamma` times that level. A run of quiet windows of `min_rest_s` is a *candidate*.
* A candidate becomes a rest only if the filter agrees: the velocity the filter holds,
  corrected for the tilt that the candidate's gravity reveals (gravity interpolated linearly in
  time between the last rest's and this one's over the motion segment), must be plausible as
  zero under the filter's own velocity covariance plus a model term (Mahalanobis, chi-square 3
  dof, `gate_chi2`). That refuses the quiet middle of a slow move, where the acceleration is
  below any threshold for seconds but the filter knows the board moves at 0.1-0.2 m/s. A
  refused candidate is offered again at the next sample (deferred, not dropped).
* **At rest** the gravity direction is known (the rest's own mean), so the exit also watches
  the mean acceleration as a vector: on a short window (fast moves) and a long one
  (`long_window_s`: slow onsets, where |a| is second order). Their allowances are learned at
  rests (tremor), with floors from the noise. Hysteresis: the SHOE exit is `exit_factor` times
  the entry threshold.
* **Re-levelling**: the rest's mean specific force is its gravity; the filter subtracts it from
  the next move on, and its magnitude updates the g of the statistic.

`ZuptDetector` is per sample and pure Python on floats (the state machine a live pipeline
needs); `track()` runs it with the bridge's Python filter (kalman.AxisKalman) over a whole
trace, offline, with the rewinds and the segment smoother: what `accelbridge evaluate
--detector new` measures. Nothing here does I/O.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Final

import numpy as np

from ..pipeline.policy import LEVEL_BINS, LEVEL_LOG2_LO, LEVEL_LOG2_SPAN, ZuptConfig
from .kalman import A, AxisKalman, P, Step, V, rts


class Event(enum.Enum):
    NONE = 0
    CANDIDATE = 1  # moving, and the last `run` samples look like a rest: accept() or refuse()
    END = 2  # at rest, and motion is seen: the last `back` samples already moved


class ZuptDetector:
    """Per-sample rest detector on specific force (m/s^2, sensor axes, gravity included).

    `noise_var` is the calibration's per-sample variance per axis, `gravity` the calibration
    rest's mean specific force (m/s^2): the detector starts at rest, as the pipeline does after
    calibrating.

    Port-ready: the per-sample path (`update`) works on plain floats and on fixed-size rings
    allocated here (one long window of samples and of per-sample rest statistics); nothing grows
    with the length of a rest or of a move, and no numpy call is made per sample. Window means
    are running sums of `f - g0` (g0: the calibration's gravity, fixed), which keeps the sums
    small (no cancellation against 1 g), re-summed exactly every time the ring wraps so that
    round-off cannot drift.
    """

    def __init__(self, *, period_s: float, noise_var: np.ndarray, gravity: np.ndarray,
                 config: ZuptConfig | None = None) -> None:  # fmt: skip
        cfg = config or ZuptConfig()
        self.cfg = cfg
        self.w = max(3, round(cfg.window_s / period_s))
        self.w_long = max(self.w + 1, round(cfg.long_window_s / period_s))
        self.min_run = max(1, round(cfg.min_rest_s / period_s))
        self.retract_n = 2 * self.w  # a rest that ends this soon after its acceptance was not one
        self.sigma2 = max(float(np.mean(noise_var)), 1e-12) + (cfg.tremor_mg * 1e-3 * 9.80665) ** 2
        g0 = [float(x) for x in gravity]
        self._g0 = g0
        self.g = math.sqrt(g0[0] ** 2 + g0[1] ** 2 + g0[2] ** 2)
        self._grav = list(g0)  # the current rest's (or last rest's) gravity
        # the ring: a long window, or as far back as END may hand samples to the motion
        n = max(self.w_long, min(round(cfg.max_back_s / period_s), cfg.max_back_samples))
        self._n = n
        self.ring_len = n
        self._ring = [0.0] * (3 * n)  # samples minus g0, ring of the last w_long
        self._head = 0  # next slot to write
        self.filled = 0  # samples seen, capped at w_long
        self._s1 = [0.0, 0.0, 0.0]  # sum over the last w samples (minus g0)
        self._s2 = 0.0  # sum of |f - g0|^2 over the last w samples
        self._l1 = [0.0, 0.0, 0.0]  # sum over the last w_long samples
        self._c1 = [0.0, 0.0, 0.0]  # sum over the last min_run samples (a candidate's gravity)
        # learned: the statistic's level at rest, and the window means' spread at rest (m/s^2)
        self.level0 = 3.0 * (self.w - 1) / self.w  # white noise only
        self.level = self.level0
        self.sd_short = math.sqrt(self.sigma2 / self.w)
        self.sd_long = math.sqrt(self.sigma2 / self.w_long)
        self.at_rest = True
        self.run = 0  # quiet samples in a row (moving)
        self._r0 = [0.0, 0.0, 0.0]  # the quiet run's sums: of f - g0 and of i (f - g0), i = 0.. in the run
        self._r1 = [0.0, 0.0, 0.0]
        # the detector starts in the calibration's rest: that rest's gravity counts as a long
        # window of samples at g0 (else the rest's gravity would be its first noisy sample, and
        # the exit test would end the start-up rest on noise at 250 Hz and up)
        self.rest_len = self.w_long
        self._rest_sum = [0.0, 0.0, 0.0]  # of f - g0 over the rest
        # the rest's statistics, for the learned level: a histogram (log-spaced bins) gives
        # their median in fixed memory (the mean is pulled up by a rest's last, already moving,
        # samples and by impacts)
        self._hist = [0] * LEVEL_BINS
        self._stat_n = 0
        self._ds_sum = 0.0
        self._ds_n = 0
        self._dl_sum = 0.0
        self._dl_n = 0
        self._trail_s = 0  # rest samples in a row (before this one) whose short deviation exceeded a third of its bound
        self._trail_l = 0
        self.last_stat = 0.0

    # --- read-outs (floats) -------------------------------------------------------------
    @property
    def gravity(self) -> np.ndarray:
        """The current (or last) rest's mean specific force (m/s^2), for offline callers."""
        return np.array(self._grav)

    @gravity.setter
    def gravity(self, value: np.ndarray) -> None:
        self._grav = [float(x) for x in value]

    @property
    def gamma_in(self) -> float:
        return self.cfg.gamma * self.level

    def long_threshold(self) -> float:
        """Bound on |mean acceleration - rest gravity| over the long window (m/s^2)."""
        return max(self.cfg.long_floor_mps2, self.cfg.vector_sd * self.sd_long)

    def statistic(self) -> float:
        """SHOE (accelerometer part) over the last `w` samples, in units of sigma^2.

        With d = f - g0, m = g0 + mean(d), ref = g m/|m| and e = g0 - ref:
        sum |f_j - ref|^2 = sum |d_j + e|^2 = s2 + 2 e.s1 + w |e|^2."""
        w = self.w
        s1 = self._s1
        mx, my, mz = self._g0[0] + s1[0] / w, self._g0[1] + s1[1] / w, self._g0[2] + s1[2] / w
        norm = math.sqrt(mx * mx + my * my + mz * mz)
        scale = self.g / norm if norm > 0.0 else 1.0
        ex, ey, ez = self._g0[0] - mx * scale, self._g0[1] - my * scale, self._g0[2] - mz * scale
        total = self._s2 + 2.0 * (ex * s1[0] + ey * s1[1] + ez * s1[2]) + w * (ex * ex + ey * ey + ez * ez)
        return max(0.0, total) / (w * self.sigma2)

    def window_mean(self, length: int) -> tuple[float, float, float]:
        """Mean specific force over the last `length` samples (<= filled); one of the three
        running sums when `length` is w, min_run or w_long, else summed from the ring."""
        if length == self.w:
            s = self._s1
        elif length == self.min_run:
            s = self._c1
        elif length == self.w_long:
            s = self._l1
        else:
            s = self._sum_last(length)
        return (self._g0[0] + s[0] / length, self._g0[1] + s[1] / length, self._g0[2] + s[2] / length)

    def _sum_last(self, length: int) -> list[float]:
        n, ring = self._n, self._ring
        out = [0.0, 0.0, 0.0]
        for i in range(1, length + 1):
            j = 3 * ((self._head - i) % n)
            out[0] += ring[j]
            out[1] += ring[j + 1]
            out[2] += ring[j + 2]
        return out

    def run_still(self, length: int, bound_sd: float) -> bool:
        """No axis of the quiet run's last `length` samples (the whole run when `length` is
        the run) has a fitted slope beyond `bound_sd` of the slope's own noise (per sample)."""
        m = self.run
        if length != m or m < 3:
            return False
        # slope of d against i: (sum i d - mean(i) sum d) / sum (i - mean(i))^2
        mean_i = (m - 1) / 2.0
        sxx = m * (m * m - 1) / 12.0
        bound = bound_sd * math.sqrt(self.sigma2 / sxx)
        for a in range(3):
            slope = (self._r1[a] - mean_i * self._r0[a]) / sxx
            if abs(slope) >= bound:
                return False
        return True

    # --- the per-sample path ------------------------------------------------------------
    def _push(self, f0: float, f1: float, f2: float) -> None:
        n, w, ring, head = self._n, self.w, self._ring, self._head
        d0, d1, d2 = f0 - self._g0[0], f1 - self._g0[1], f2 - self._g0[2]
        filled = self.filled
        s1, l1, c1 = self._s1, self._l1, self._c1
        if filled >= w:  # the sample leaving the short window
            j = 3 * ((head - w) % n)
            o0, o1, o2 = ring[j], ring[j + 1], ring[j + 2]
            s1[0] -= o0
            s1[1] -= o1
            s1[2] -= o2
            self._s2 -= o0 * o0 + o1 * o1 + o2 * o2
        if filled >= self.min_run:
            j = 3 * ((head - self.min_run) % n)
            c1[0] -= ring[j]
            c1[1] -= ring[j + 1]
            c1[2] -= ring[j + 2]
        if filled >= self.w_long:
            j = 3 * ((head - self.w_long) % n)
            l1[0] -= ring[j]
            l1[1] -= ring[j + 1]
            l1[2] -= ring[j + 2]
        j = 3 * head
        ring[j], ring[j + 1], ring[j + 2] = d0, d1, d2
        s1[0] += d0
        s1[1] += d1
        s1[2] += d2
        self._s2 += d0 * d0 + d1 * d1 + d2 * d2
        c1[0] += d0
        c1[1] += d1
        c1[2] += d2
        l1[0] += d0
        l1[1] += d1
        l1[2] += d2
        self._head = (head + 1) % n
        self.filled = min(filled + 1, n)
        if self._head == 0 and self.filled == n:  # re-sum exactly once per lap: no drift
            self._s1 = self._sum_last(w)
            sq = 0.0
            for i in range(1, w + 1):
                j = 3 * ((self._head - i) % n)
                sq += ring[j] ** 2 + ring[j + 1] ** 2 + ring[j + 2] ** 2
            self._s2 = sq
            self._c1 = self._sum_last(min(self.min_run, n))
            self._l1 = self._sum_last(self.w_long)

    def update(self, f: np.ndarray | tuple[float, float, float]) -> tuple[Event, int]:
        """One sample. Returns (event, n): CANDIDATE with the run length, END with the number
        of samples (this one included) that belong to the motion already."""
        f0, f1, f2 = float(f[0]), float(f[1]), float(f[2])
        self._push(f0, f1, f2)
        if self.filled < self.w:
            return Event.NONE, 0
        stat = self.statistic()
        self.last_stat = stat
        if not self.at_rest:
            if stat < self.gamma_in:
                i = float(self.run)
                d0, d1, d2 = f0 - self._g0[0], f1 - self._g0[1], f2 - self._g0[2]
                r0, r1 = self._r0, self._r1
                r0[0] += d0
                r0[1] += d1
                r0[2] += d2
                r1[0] += i * d0
                r1[1] += i * d1
                r1[2] += i * d2
                self.run += 1
            else:
                self._reset_run()
            return (Event.CANDIDATE, self.run) if self.run >= self.min_run else (Event.NONE, 0)
        return self._at_rest(f0, f1, f2, stat)

    def _reset_run(self) -> None:
        self.run = 0
        self._r0 = [0.0, 0.0, 0.0]
        self._r1 = [0.0, 0.0, 0.0]

    def _at_rest(self, f0: float, f1: float, f2: float, stat: float) -> tuple[Event, int]:
        cfg = self.cfg
        g = self._grav
        mx, my, mz = self.window_mean(self.w)
        dev_s = math.sqrt((mx - g[0]) ** 2 + (my - g[1]) ** 2 + (mz - g[2]) ** 2)
        long_ok = self.filled >= self.w_long and self.rest_len >= self.w_long
        dev_l = 0.0
        if long_ok:
            mx, my, mz = self.window_mean(self.w_long)
            dev_l = math.sqrt((mx - g[0]) ** 2 + (my - g[1]) ** 2 + (mz - g[2]) ** 2)
        thr_s = cfg.vector_sd * self.sd_short
        thr_l = self.long_threshold()
        cap = self._n  # END hands back at most what the ring still holds
        if stat > cfg.exit_factor * self.gamma_in or dev_s > thr_s:
            return Event.END, min(self.rest_len + 1, self.w + self._trail_s, cap)
        if long_ok and dev_l > thr_l:
            return Event.END, min(self.rest_len + 1, self.w_long // 2 + self._trail_l, cap)
        self.rest_len += 1
        rs = self._rest_sum
        rs[0] += f0 - self._g0[0]
        rs[1] += f1 - self._g0[1]
        rs[2] += f2 - self._g0[2]
        k = self.rest_len
        self._grav = [self._g0[0] + rs[0] / k, self._g0[1] + rs[1] / k, self._g0[2] + rs[2] / k]
        self._trail_s = self._trail_s + 1 if dev_s > thr_s / 3 else 0
        self._trail_l = self._trail_l + 1 if dev_l > thr_l / 3 else 0
        # the learned levels take every rest sample, the last ones (which END may hand to the
        # motion) included, as a median; the spreads count once the rest's mean has settled
        self._hist[self._bin(stat)] += 1
        self._stat_n += 1
        settled = k > self.w_long
        if settled:
            self._ds_sum += dev_s * dev_s
            self._ds_n += 1
            if long_ok:
                self._dl_sum += dev_l * dev_l
                self._dl_n += 1
        return Event.NONE, 0

    def _bin(self, stat: float) -> int:
        x = math.log2(max(stat, 1e-30) / self.level0)
        return min(LEVEL_BINS - 1, max(0, int((x - LEVEL_LOG2_LO) * LEVEL_BINS / LEVEL_LOG2_SPAN)))

    def _median_stat(self) -> float:
        half = self._stat_n / 2.0
        seen = 0
        for i in range(LEVEL_BINS):
            seen += self._hist[i]
            if seen >= half:
                return self.level0 * float(2.0 ** (LEVEL_LOG2_LO + (i + 0.5) * LEVEL_LOG2_SPAN / LEVEL_BINS))
        return self.level0

    def accept(self, run: int) -> None:
        """The candidate's last `run` samples (at most a long window) are a rest: start it
        there (backdated)."""
        run = max(1, min(run, self.filled))
        s = self._sum_last(run)
        self.at_rest = True
        self.rest_len = run
        self._rest_sum = s
        self._grav = [self._g0[0] + s[0] / run, self._g0[1] + s[1] / run, self._g0[2] + s[2] / run]
        self._hist = [0] * LEVEL_BINS
        self._stat_n = 0
        self._ds_sum, self._ds_n, self._dl_sum, self._dl_n = 0.0, 0, 0.0, 0
        self._trail_s = self._trail_l = 0
        self._reset_run()

    def refuse(self) -> None:
        """The filter does not believe the candidate: stay moving (it is offered again)."""

    def end(self, count: int) -> None:
        """The rest is over: END's `count` samples (the one that ended it included) were
        motion. The `count - 1` rest samples among them are taken back out of the rest's
        gravity (re-levelling on the still part only); the learned levels keep them (a median,
        robust to a few moving samples)."""
        cfg = self.cfg
        back = min(max(0, count - 1), self.rest_len, self._n - 1)
        if 0 < back < self.rest_len:
            n, ring = self._n, self._ring
            rs = list(self._rest_sum)
            for i in range(2, back + 2):  # the ring's newest entry is the END sample itself
                j = 3 * ((self._head - i) % n)
                rs[0] -= ring[j]
                rs[1] -= ring[j + 1]
                rs[2] -= ring[j + 2]
            k = self.rest_len - back
            self._grav = [self._g0[0] + rs[0] / k, self._g0[1] + rs[1] / k, self._g0[2] + rs[2] / k]
        wt = cfg.learn_weight
        if self._stat_n >= self.w:
            level = self._median_stat()
            self.level = min(self.level0 * cfg.max_level, max(self.level0, (1 - wt) * self.level + wt * level))
            gn = math.sqrt(self._grav[0] ** 2 + self._grav[1] ** 2 + self._grav[2] ** 2)
            self.g = (1 - wt) * self.g + wt * gn
        if self._ds_n >= self.w:
            rms = math.sqrt(self._ds_sum / self._ds_n / 3)
            floor = math.sqrt(self.sigma2 / self.w)
            self.sd_short = min(cfg.max_spread * floor, max(floor, (1 - wt) * self.sd_short + wt * rms))
        if self._dl_n >= self.w:
            rms = math.sqrt(self._dl_sum / self._dl_n / 3)
            floor = math.sqrt(self.sigma2 / self.w_long)
            self.sd_long = min(cfg.max_spread * floor, max(floor, (1 - wt) * self.sd_long + wt * rms))
        self.at_rest = False
        self._reset_run()
        self.rest_len = 0


def gate_distance(v: np.ndarray, p_vv: np.ndarray, dg: np.ndarray, seg_s: float, tilt_share_s: float,
                  cfg: ZuptConfig) -> tuple[float, np.ndarray]:  # fmt: skip
    """Mahalanobis distance^2 of a zero velocity from the filter's velocity once re-levelled.

    The filter integrated f - g_old over the segment; with gravity moving linearly from g_old to
    g_new = g_old + dg, it should have integrated dg * `tilt_share_s` (the time integral of
    the interpolation weight) less. Returns (d^2, the re-levelled velocity)."""
    v_relevel = v - dg * tilt_share_s
    model = np.abs(dg) * (cfg.relevel_model * seg_s + cfg.relevel_lag_s)
    var = p_vv + cfg.gate_floor_mps**2 + cfg.zupt_sd_mps**2 + model**2 + (cfg.gravity_sd_mps2 * seg_s) ** 2
    return float(np.sum(v_relevel**2 / var)), v_relevel


# --- the estimator around the detector -----------------------------------------------------

FILTERED: Final = "filtered"
SMOOTHED: Final = "smoothed"
#: (kind, sample index, the caller's tag of that sample, x (3 axes, 3 states), P (3, 3, 3), stationary)
Output = tuple[str, int, object, np.ndarray, np.ndarray, bool]
#: both filters' (x, P): the estimate's, and the published covariance's (x, P) (ZuptTracker.pub)
State = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
#: what a rest's acceptance replaced, until it can no longer be retracted: segment start and
#: state, anchor, gravity, the moving samples' speeds, brisk
Undo = tuple[int, State, tuple[Step, Step] | None, np.ndarray, list[float], bool]


class ZuptTracker:
    """The detector, the gate, re-levelling and the segment smoother around one filter
    (kalman.AxisKalman), one sample at a time: what the live pipeline runs
    (estimator.py's Tracker is its compiled port, held equal to it) and what track() loops over offline, so that `evaluate
    --detector new` measures the code a node runs.

    `step(f, tag)` takes one specific force (m/s^2, sensor axes, gravity included) and returns
    its outputs: the causal estimate of this sample (FILTERED, published at once), and, when a
    rest is accepted and can no longer be retracted (`retract_n` samples later), the smoothed
    pass over the motion segment before it (SMOOTHED, from the sample before the segment to the
    acceptance; a later pass may cover a sample again, and then supersedes). `tag` is carried
    into the outputs for the sample (the live adapter's time and seq).

    Memory is bounded: the segment's samples (specific force, speed; at most `history_steps`:
    a longer segment is re-based, its older part never smoothed, counted in `truncated`), and
    at rest a window of `ring_len` samples for END's rewind.
    """

    def __init__(self, *, period_s: float, noise_var: np.ndarray, gravity: np.ndarray, qc: float,
                 config: ZuptConfig | None = None, pos_var: float = 0.0, accel_var: np.ndarray | None = None,
                 history_steps: int = 1 << 62, marks: bool = False,
                 detector: ZuptDetector | None = None) -> None:  # fmt: skip
        cfg = config or ZuptConfig()
        self.cfg = cfg
        self.period_s = period_s
        # `detector`: a rest policy other than the statistic's (the evaluation's oracle, which
        # answers from the simulator's true rests), built on the same period, noise and gravity
        self.det = detector or ZuptDetector(period_s=period_s, noise_var=noise_var, gravity=gravity, config=cfg)
        self.r = np.asarray(noise_var, float).copy()
        self.zupt_r = np.full(3, cfg.zupt_sd_mps**2)
        a_var = self.r if accel_var is None else accel_var
        self.kf = AxisKalman.at_rest(qc, a_var, pos_var, pos_var)
        self.pub = AxisKalman.at_rest(cfg.qc_std, a_var, pos_var, pos_var)  # its P is what is published
        self.history_steps = max(2, history_steps)
        self.k = -1  # index of the latest sample
        self._f: deque[tuple[np.ndarray, object]] = deque()  # (specific force, tag) of samples _base.. k
        self._base = 0
        self.g_seg = np.asarray(gravity, float).copy()  # gravity the moving filter subtracts
        self.rest_start = 0
        # filter state before each of the rest's latest samples (END rewinds at most a long window)
        self.saved: deque[State] = deque(maxlen=self.det.ring_len + 1)
        self.seg_start = 0
        self.seg_state = self.state()
        self.seg_anchor: tuple[Step, Step] | None = None
        self.brisk = False  # the segment had brisk motion (where a hand tilts)
        self.speeds: list[float] = []  # the moving filter's speed at each sample of the segment
        self.undo: Undo | None = None
        self.accepted_at = 0
        self.pending: list[Output] = []  # the last acceptance's smoothed pass, until it is final
        # what happened (track() and the node's state read these); live, only the latest few
        # rests are kept (`accepted` counts them all)
        keep = None if marks else 8
        self.rests: deque[tuple[int, int]] = deque(maxlen=keep)
        self.tilts_deg: deque[float] = deque(maxlen=keep)
        self.accepted = 0
        self.refused = 0
        self.retracted = 0
        self.truncated = 0
        #: rest flag changes ([start, end), value) in order, for track(); None: not kept (live)
        self.marks: list[tuple[int, int, bool]] | None = [] if marks else None

    # --- helpers ----------------------------------------------------------------------------
    def _force(self, j: int) -> np.ndarray:
        return self._f[j - self._base][0]

    def _tag(self, j: int) -> object:
        return self._f[j - self._base][1] if j >= self._base else None

    def _mark(self, start: int, end: int, value: bool) -> None:
        if self.marks is not None and end > start:
            self.marks.append((start, end, value))

    def state(self) -> State:
        """Both filters' x and P (AxisKalman never writes them in place: references suffice)."""
        return self.kf.x, self.kf.p, self.pub.x, self.pub.p

    def set_state(self, st: State) -> None:
        self.kf.x, self.kf.p, self.pub.x, self.pub.p = st

    def _anchor(self) -> tuple[Step, Step]:
        kf, pub = self.kf, self.pub
        return (Step(kf.step_record().f, kf.x, kf.p, kf.x, kf.p), Step(pub.step_record().f, pub.x, pub.p, pub.x, pub.p))

    def _filter(self, a: np.ndarray, zupt: bool) -> tuple[Step, Step]:
        kf, pub = self.kf, self.pub
        kf.predict(self.period_s)
        pub.predict(self.period_s)
        # the published filter takes the estimate's gain: its P is the estimate's error covariance
        pub.update_with(A, a, self.r, kf.p)
        kf.update(A, a, self.r)
        if zupt:
            pub.update_with(V, np.zeros(3), self.zupt_r, kf.p)
            kf.update(V, np.zeros(3), self.zupt_r)
        return self.kf.step_record(), self.pub.step_record()

    def _moving_step(self, j: int) -> None:
        self._filter(self._force(j) - self.g_seg, False)
        self.speeds.append(float(np.linalg.norm(self.kf.x[:, V])))

    def _release(self) -> list[Output]:
        out, self.pending = self.pending, []
        self.undo = None
        return out

    def rebase(self) -> list[Output]:
        """The filter state was set from outside (a fix, a re-anchor): the segment starts again
        after this sample (its older part is never re-run, which would drop the fix), and a
        pending pass is final. Returns that pass."""
        out = self._release()
        self.seg_anchor = self._anchor()
        self.seg_start = self.k + 1
        self.seg_state = self.state()
        self.speeds = []
        self.saved.clear()
        return out

    def drain(self) -> list[Output]:
        """The pending pass, at the end of an input."""
        return self._release()

    def skip(self, dt: float) -> list[Output]:
        """`dt` seconds without samples (a link outage): both filters predict across it (the
        position goes on at its velocity, the uncertainty grows), and the segment re-bases after
        it (a re-run cannot replay time it has no samples for). Returns a pass made final."""
        for kf in (self.kf, self.pub):
            kf.predict(dt)
        return self.rebase()

    @property
    def held(self) -> int:
        """Samples held for the segment and the rewind."""
        return len(self._f)

    # --- the per-sample path --------------------------------------------------------------
    def step(self, f: np.ndarray, tag: object = None) -> list[Output]:
        self.k += 1
        k = self.k
        self._f.append((f, tag))
        out: list[Output] = []
        if self.undo is not None and k - self.accepted_at >= self.det.retract_n:
            out += self._release()  # the rest has lasted: its acceptance is final
        self._decide(k, f, out)
        out.append((FILTERED, k, tag, self.kf.x, self.pub.p, self.det.at_rest))
        # bound what is held: the segment while moving (or while a retraction may re-run it),
        # a rewind's worth at rest
        if self.det.at_rest and self.undo is None:
            keep_from = k - self.det.ring_len
        else:
            if k + 1 - self.seg_start >= self.history_steps:
                self.truncated += 1
                out += self.rebase()
            keep_from = self.seg_start
        while self._base < keep_from:
            self._f.popleft()
            self._base += 1
        return out

    def _decide(self, k: int, f: np.ndarray, out: list[Output]) -> None:
        det, cfg = self.det, self.cfg
        event, count = det.update(f)
        if det.at_rest:
            if event is Event.END and self.undo is not None:
                # a "rest" that ended at once (two SHOE windows after its acceptance) was motion:
                # retract it whole (filter, gravity, segment) and re-run the samples since the
                # segment began; its smoothed pass is dropped
                seg_start, seg_state, self.seg_anchor, g_seg, _speeds, self.brisk = self.undo
                self.undo = None
                self.pending = []
                det.end(count)
                det.gravity = g_seg.copy()
                self._mark(self.rest_start, k, False)
                if self.tilts_deg:
                    self.tilts_deg.pop()
                self.accepted -= 1
                self.retracted += 1
                self.seg_start, self.seg_state, self.g_seg = seg_start, seg_state, g_seg
                self.set_state(seg_state)
                self.speeds = []
                for j in range(seg_start, k + 1):  # from the segment's start: its state is the start's
                    self._moving_step(j)
                self.saved.clear()
                return
            if event is Event.END:
                # the last `count` samples (k included) moved: take their ZUPTs back
                back = min(count - 1, len(self.saved))  # (fewer after a rebase at rest)
                first_moving = k - back
                if back > 0:
                    self.set_state(self.saved[len(self.saved) - back])
                det.end(back + 1)
                self.g_seg = det.gravity.copy()
                self._mark(first_moving, k, False)
                if first_moving > self.rest_start:
                    self.rests.append((self.rest_start, first_moving))
                self.seg_anchor = self._anchor()
                self.seg_start, self.seg_state = first_moving, self.state()
                self.speeds = []
                for j in range(first_moving, k + 1):
                    self._moving_step(j)
                self.saved.clear()
                self.brisk = False
                return
            self.saved.append(self.state())
            self._filter(f - det.gravity, True)
            self._mark(k, k + 1, True)
            return
        self._moving_step(k)
        self.brisk = self.brisk or float(np.linalg.norm(f - self.g_seg)) > cfg.brisk_mps2
        if event is Event.CANDIDATE:
            self._candidate(k, count, out)

    def _candidate(self, k: int, count: int, out: list[Output]) -> None:
        det, kf, cfg, period_s = self.det, self.kf, self.cfg, self.period_s
        seg_start, g_seg, speeds = self.seg_start, self.g_seg, self.speeds
        # The candidate is its latest `min_run` samples: what came before them was refused (or is
        # the slow end of a deceleration, which a rotation-invariant test cannot see), so it
        # counts as motion, and the gravity the rest reveals is measured where it is quietest.
        lost = (k - seg_start) * period_s > cfg.recover_s and count * period_s >= cfg.recover_run_s
        full_count = count
        count = min(count, det.filled) if lost else min(count, det.min_run)
        count = min(count, k + 1 - seg_start)  # (never into the rest before the segment)
        j0 = k - count + 1
        dg = np.array(det.window_mean(count)) - g_seg
        seg_len = max(1, j0 - seg_start)
        weights = _tilt_weights(speeds, j0 - seg_start, k + 1 - seg_start)
        share_s = float(np.sum(weights)) * period_s
        # two hypotheses: the board tilted during the segment (re-level, with the tilt bounded by
        # what a hand does), or it did not (gravity as the last rest left it)
        # The velocity variance the gate uses: white measurement noise integrated over the
        # segment (R dt T per axis). The filter's own P_vv, with qc = 10, is several times
        # larger than its real error on these scenarios (as the published std was) and would
        # let a slow move's 0.1 m/s pass as zero; the smaller of the two is used.
        v_var = np.minimum(kf.p[:, V, V], self.r * period_s * (k - seg_start + 1) * period_s)
        d2_tilt, _ = gate_distance(kf.x[:, V], v_var, dg, seg_len * period_s, share_s, cfg)
        d2_level, _ = gate_distance(kf.x[:, V], v_var, np.zeros(3), seg_len * period_s, 0.0, cfg)
        tilt_deg = min(cfg.max_tilt_deg, cfg.tilt_rate_dps * seg_len * period_s)
        tilt_max = det.long_threshold()
        if self.brisk:
            tilt_max = max(tilt_max, math.sin(math.radians(tilt_deg)) * det.g)
        # a gentle segment did not tilt the board: only the level hypothesis applies there
        dg_norm = float(np.linalg.norm(dg))
        tilt_ok = self.brisk and dg_norm <= tilt_max and d2_tilt <= cfg.gate_chi2
        level_ok = d2_level <= cfg.gate_chi2 and dg_norm <= tilt_max
        still = full_count * period_s >= cfg.still_s and det.run_still(full_count, cfg.still_sd)
        # ...but only with a gravity change a hand could have made (a slow move's acceleration
        # is near constant around its peak)
        lost = lost or (still and dg_norm <= tilt_max)
        if cfg.gate and not lost and not (tilt_ok or level_ok):
            self.refused += 1
            det.refuse()
            return
        # accepted: re-run the segment with interpolated gravity, the rest from j0 with ZUPTs
        self.undo = (seg_start, self.seg_state, self.seg_anchor, g_seg.copy(), speeds[: j0 - seg_start], self.brisk)
        self.accepted_at = k
        det.accept(count)
        g_new = det.gravity.copy()
        relevel = tilt_ok and not (level_ok and d2_level <= d2_tilt)
        g_to = g_new if relevel or lost or not cfg.gate else g_seg
        cos_tilt = float(g_new @ g_seg) / float(np.linalg.norm(g_new) * np.linalg.norm(g_seg))
        self.tilts_deg.append(math.degrees(math.acos(min(1.0, cos_tilt))))
        self.accepted += 1
        self.set_state(self.seg_state)
        steps: list[tuple[Step, Step]] = [] if self.seg_anchor is None else [self.seg_anchor]
        for j in range(seg_start, j0):
            s = weights[j - seg_start]
            steps.append(self._filter(self._force(j) - (g_seg + s * (g_to - g_seg)), False))
        # the interpolation's own error, into the position covariance (honest std after a tilt)
        seg_s = seg_len * period_s
        relevel = (np.abs(g_to - g_seg) * (cfg.relevel_model * seg_s + cfg.relevel_lag_s) * seg_s / 2) ** 2
        p = kf.p.copy()
        p[:, P, P] += relevel
        kf.p = p
        p = self.pub.p.copy()  # the published covariance also takes the correction and scale terms
        p[:, P, P] += relevel + (cfg.correction_share * np.abs(kf.x[:, V]) * seg_s) ** 2
        p[:, P, P] += (cfg.scale_sd * (kf.x[:, P] - self.seg_state[0][:, P])) ** 2
        self.pub.p = p
        self.saved.clear()
        for j in range(j0, k + 1):
            self.saved.append(self.state())
            st = self._filter(self._force(j) - g_new, True)
            if j == j0:
                steps.append(st)
        self._mark(j0, k + 1, True)
        if len(steps) > 1:
            xs, _ = rts([m for m, _ in steps])
            _, ps = rts([q for _, q in steps])
            first = seg_start - (1 if self.seg_anchor is not None else 0)
            self.pending = [(SMOOTHED, first + i, self._tag(first + i), xs[i], ps[i], not seg_start <= first + i < j0)
                            for i in range(len(steps)) if first + i >= 0]  # fmt: skip
        self.rest_start = j0
        self.g_seg = g_new


@dataclass
class Track:
    """What track() gives per sample (N rows), and per rest."""

    filtered: np.ndarray  # (N, 3) causal position: what the live pipeline publishes
    smoothed: np.ndarray  # (N, 3) after re-levelling and RTS of each segment ending in a rest
    std_filtered: np.ndarray  # (N, 3)
    std_smoothed: np.ndarray  # (N, 3)
    rest: np.ndarray  # (N,) bool: in a rest, as finally decided (backdated starts, rewound ends)
    rests: list[tuple[int, int]] = field(default_factory=list)  # [start, end) sample ranges
    tilts_deg: list[float] = field(default_factory=list)  # gravity change at each rest
    refused: int = 0  # candidate samples the gate refused
    retracted: int = 0  # accepted rests that ended within a long window: taken back as motion


def track(f: np.ndarray, period_s: float, *, noise_var: np.ndarray, gravity: np.ndarray, qc: float,
          config: ZuptConfig | None = None, detector: ZuptDetector | None = None) -> Track:  # fmt: skip
    """ZuptTracker over specific forces `f` (N, 3, m/s^2), offline.

    The trace starts right after the calibration rest (at rest, gravity known). `filtered` is
    the live output (causal); `smoothed` the last pass that covered each sample (the filtered
    value where none did), as a consumer of the smoothed topic ends up with. `detector`
    replaces the tracker's rest decisions (ZuptTracker).
    """
    n = len(f)
    tr = ZuptTracker(period_s=period_s, noise_var=noise_var, gravity=gravity, qc=qc, config=config, marks=True,
                     detector=detector)  # fmt: skip
    out_f, out_s, sd_f, sd_s = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
    smoothed_done = np.zeros(n, bool)
    rest = np.zeros(n, bool)
    marks = tr.marks if tr.marks is not None else []

    def take(outputs: list[Output]) -> None:
        for kind, j, _, x, p, _ in outputs:
            pos, sd = x[:, P], np.sqrt(np.maximum(p[:, P, P], 0.0))
            if kind == FILTERED:
                out_f[j], sd_f[j] = pos, sd
            elif j < n:
                out_s[j], sd_s[j] = pos, sd
                smoothed_done[j] = True

    for k in range(n):
        take(tr.step(f[k]))
        for start, end, value in marks:
            rest[start:end] = value
        marks.clear()
    take(tr.drain())
    if tr.det.at_rest and tr.rest_start < n:
        tr.rests.append((tr.rest_start, n))
    out_s[~smoothed_done] = out_f[~smoothed_done]
    sd_s[~smoothed_done] = sd_f[~smoothed_done]
    return Track(out_f, out_s, sd_f, sd_s, rest, list(tr.rests), list(tr.tilts_deg), tr.refused, tr.retracted)


def _tilt_weights(speeds: list[float], moving: int, total: int) -> np.ndarray:
    """Re-levelling weight per segment sample: the share of the path (integrated speed) covered
    by the first `moving` samples; 1 from there to `total` (the candidate rest)."""
    w = np.ones(total)
    if moving > 0:
        path = np.cumsum(speeds[:moving])
        w[:moving] = path / path[-1] if path[-1] > 0 else (np.arange(moving) + 1) / moving
    return w


def detect(f: np.ndarray, period_s: float, *, noise_var: np.ndarray, gravity: np.ndarray,
           config: ZuptConfig | None = None) -> np.ndarray:  # fmt: skip
    """The detector alone (every candidate accepted, no filter): rest flag per sample, with
    backdated starts and rewound ends. For recordings whose velocity means nothing (a foot
    that rotates, no gyroscope)."""
    det = ZuptDetector(period_s=period_s, noise_var=noise_var, gravity=gravity, config=config)
    rest = np.zeros(len(f), bool)
    start = 0
    for k in range(len(f)):
        event, count = det.update(f[k])
        if det.at_rest:
            if event is Event.END:
                first_moving = k - count + 1
                det.end(count)
                rest[first_moving:k] = False
            else:
                rest[k] = True
        elif event is Event.CANDIDATE:
            det.accept(count)
            start = k - count + 1
            rest[start : k + 1] = True
    return rest
