"""The estimator of one node: measurements in, filtered and smoothed estimates out.

Theory of operation. Per sample (`step_raw`: a RAW_SAMPLE's sums; `step_position`: a
position-mode board's position in metres):

1. raw mode: sums -> mean counts -> g (per-axis sensitivity, or the 3x3 g_per_count matrix of a
   six-position fit) -> m/s^2 minus gravity (units.py's chain) minus the learnt bias;
2. the rest decision: raw mode asks the rest detector (RestDetector below); position mode takes
   the board's MOVEMENT_END flags (`board_rest`);
3. a rest that just ended in raw mode rewinds: the last rest window was filtered with
   zero-velocity updates the detector lagged into; the filter goes back to the state before it
   and re-runs those samples without them (`_rewind`);
4. predict over dt = (k - k_prev) * period (a gap of m samples is one step of m + 1 periods),
   then a scalar update per axis (acceleration, or position), then at rest a zero-velocity update;
5. at rest in raw mode the sample is kept for the rewind and, one rest window late, teaches
   the bias (`_learn_bias`);
6. divergence (a non-finite state, or a variance above kalman.DIVERGED_VAR): None goes back and
   the caller restarts the filter (`restart`);
7. smoothing: the step is kept in a history bounded in steps (the byte budget / STEP_BYTES, and
   max_segment_s); when a motion segment ends in a rest, the segment goes to a queued RTS job,
   which advances `smooth_steps` steps per later filter step (backward pass, then estimates).

The model is kalman.py's (AxisKalman and rts are its reference: tests/bridge/evaluation/test_kalman.py
holds them to filterpy, and tests/bridge/pipeline/test_estimator.py this to them); the state is x[axis][state]
and p[axis][i][j], flat, states p, v, a. Every arithmetic operation is written in one order, so
that the compiled module (setup.py cythonizes this file, with estimator.pxd giving the C types,
and -ffp-contract=off) and this file run interpreted give the same bits:
tests/bridge/pipeline/test_kernel.py holds them to each other at 1e-9 on random traces.

This file must stay valid plain Python (it runs interpreted where no compiler was at hand) and
valid for Cython (annotation_typing is off: the types are estimator.pxd's). It does no I/O and
knows nothing of the node's lifecycle, timeline or calibration store (node.py).
"""

from __future__ import annotations

from array import array
from collections import deque
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Final

import numpy as np

from .estimate import Estimate
from .model import DIVERGED_VAR
from .params import FilterParams
from .policy import LEVEL_BINS, LEVEL_LOG2_LO, LEVEL_LOG2_SPAN, ZuptConfig
from .units import G0

try:
    import cython
except ImportError:  # a plain CPython without Cython: the module runs interpreted all the same
    from . import _cython_shim as cython

if not cython.compiled:  # compiled, estimator.pxd cimports them from libc.math
    from math import acos, isfinite, log2, sin, sqrt

if TYPE_CHECKING:
    from typing import Protocol

    class Counters(Protocol):
        """The node's counters that the estimator itself bumps (node.PipelineCounters)."""

        rewinds: int
        truncated: int
        bad_value: int


#: True when this module is the extension setup.py built, False when this file runs interpreted.
COMPILED: Final[bool] = cython.compiled
#: Once resting, the detector stays so until the variance or the mean's magnitude exceeds this
#: many times its bound (rest.py, hysteresis: a rest is not ended by the noise that started it).
REST_HYSTERESIS: Final = 2.0
#: One history step, in doubles: f_dt, x_prior (9), p_prior (27), x_post (9), p_post (27), t, seq, stationary.
STEP_DOUBLES: Final = 76
#: Bytes of one history step (node.py sizes the history by it): the same compiled and interpreted.
STEP_BYTES: Final = 8 * STEP_DOUBLES
#: Bytes per segment sample of MotionEstimator at its peak (a rest's acceptance: both filters'
#: re-run steps, STEP_BYTES each, the smoothed Estimates waiting to go out, the held specific
#: force and speed), measured by benchmarks/smoother.py --preset handheld (node.py sizes the
#: segment by it).
MOTION_STEP_BYTES: Final = 2400
#: Steps held by a resting node's history; a motion segment grows it (doubling, up to the cap)
#: and its end hands the whole buffer to a job.
HIST_MIN: Final = 32

# typed copies for the compiled module (estimator.pxd declares them as C variables)
_G0 = G0
_DIVERGED_VAR = DIVERGED_VAR
_HYST = REST_HYSTERESIS
_SD = STEP_DOUBLES
_HMIN = HIST_MIN
# offsets within a history step
_FDT = 0
_XPRI = 1
_PPRI = 10
_XPOST = 37
_PPOST = 46
_T = 73
_SEQ = 74
_ST = 75
# one rewind entry: x (9), p (27), dt, z (3), t, seq
_RS = 42
_RDT = 36
_RZ = 37
_RT = 40
_RSEQ = 41
_FILTERED: Final = "filtered"
_SMOOTHED: Final = "smoothed"
#: a gap in the timeline is filled with the last sample for at most this long (the rest policy
#: counts samples); the filters predict across the rest of a longer one (MotionEstimator)
GAP_FILL_S: Final = 0.1
_LEVEL_BINS = LEVEL_BINS
_LEVEL_LO = LEVEL_LOG2_LO
_LEVEL_SPAN = LEVEL_LOG2_SPAN
_DEG = 3.141592653589793 / 180.0
_RAD = 180.0 / 3.141592653589793


def _zeros(n: int) -> array[float]:
    return array("d", bytes(8 * n))


def _copy(dst: Any, d0: int, src: Any, s0: int, n: int) -> None:
    """dst[d0:d0 + n] = src[s0:s0 + n] (an exact copy either way; a C loop compiled)."""
    if cython.compiled:
        for i in range(n):
            dst[d0 + i] = src[s0 + i]
    else:
        dst[d0 : d0 + n] = src[s0 : s0 + n]


def _solve3(b: Any, rhs: Any) -> None:
    """Solve B X = R for X (3x3, row-major; B symmetric positive definite in practice) with
    partial pivoting, as LAPACK's dgesv does. Both are overwritten: rhs with X."""
    for col in range(3):
        piv = col
        for i in range(col + 1, 3):
            if abs(b[i * 3 + col]) > abs(b[piv * 3 + col]):
                piv = i
        if piv != col:
            for j in range(3):
                t = b[col * 3 + j]
                b[col * 3 + j] = b[piv * 3 + j]
                b[piv * 3 + j] = t
                t = rhs[col * 3 + j]
                rhs[col * 3 + j] = rhs[piv * 3 + j]
                rhs[piv * 3 + j] = t
        for i in range(col + 1, 3):
            m = b[i * 3 + col] / b[col * 3 + col]
            for j in range(col, 3):
                b[i * 3 + j] -= m * b[col * 3 + j]
            for j in range(3):
                rhs[i * 3 + j] -= m * rhs[col * 3 + j]
    for col in range(2, -1, -1):
        for j in range(3):
            s = rhs[col * 3 + j]
            for k in range(col + 1, 3):
                s -= b[col * 3 + k] * rhs[k * 3 + j]
            rhs[col * 3 + j] = s / b[col * 3 + col]


def _rts_step(h: Any, s: int, nx: int, b: Any, ct: Any, g: Any) -> None:
    """kalman.rts_backward for one step: the step at offset s smoothed in place from the one
    at nx (smoothed already). The gain comes from s's unsmoothed posterior, read before s is
    overwritten."""
    dt = h[nx + _FDT]
    hh = dt * dt / 2
    ident = dt == 0.0
    for a in range(3):
        pk = s + _PPOST + 9 * a
        pp = nx + _PPRI + 9 * a
        for i in range(3):
            # (P F^T)[i][j] = sum_l P[i][l] F[j][l]; ct holds its transpose, the solve's right-hand side
            p0 = h[pk + 3 * i]
            p1 = h[pk + 3 * i + 1]
            p2 = h[pk + 3 * i + 2]
            if ident:
                ct[i] = p0
                ct[3 + i] = p1
                ct[6 + i] = p2
            else:
                ct[i] = p0 + p1 * dt + p2 * hh
                ct[3 + i] = p1 + p2 * dt
                ct[6 + i] = p2
        for i in range(9):
            b[i] = h[pp + i]
        _solve3(b, ct)  # P_prior C^T = (P F^T)^T
        for i in range(3):
            for j in range(3):
                g[3 * i + j] = ct[3 * j + i]
        xk = s + _XPOST + 3 * a
        xn = nx + _XPOST + 3 * a
        xp = nx + _XPRI + 3 * a
        dx0 = h[xn] - h[xp]
        dx1 = h[xn + 1] - h[xp + 1]
        dx2 = h[xn + 2] - h[xp + 2]
        for i in range(3):
            h[xk + i] += g[3 * i] * dx0 + g[3 * i + 1] * dx1 + g[3 * i + 2] * dx2
        pn = nx + _PPOST + 9 * a
        for i in range(9):  # D = P_post(k+1) - P_prior(k+1), into b (the solve is done with it)
            b[i] = h[pn + i] - h[pp + i]
        for i in range(3):
            gd0 = g[3 * i] * b[0] + g[3 * i + 1] * b[3] + g[3 * i + 2] * b[6]
            gd1 = g[3 * i] * b[1] + g[3 * i + 1] * b[4] + g[3 * i + 2] * b[7]
            gd2 = g[3 * i] * b[2] + g[3 * i + 1] * b[5] + g[3 * i + 2] * b[8]
            for j in range(3):
                h[pk + 3 * i + j] += gd0 * g[3 * j] + gd1 * g[3 * j + 1] + gd2 * g[3 * j + 2]


class RestDetector:
    """Stationarity from accelerations alone (rest.py's theory of operation): over a window of
    `window` samples, the summed per-axis variance below `var_bound` and the mean's magnitude
    below `accel_mps2`, for `min_samples`; once resting, REST_HYSTERESIS times both bounds.
    Running sums keep it O(1) per sample."""

    def __init__(self, *, window: int, min_samples: int, accel_mps2: float, var_bound: float) -> None:
        self.window = max(2, window)
        self.min_samples = max(1, min_samples)
        self.accel = accel_mps2
        self.var_bound = var_bound
        # a quiet window already spans `window` quiet samples; the rest must last min_samples
        self._need = max(1, self.min_samples - self.window + 1)
        self._buf = _zeros(3 * self.window)
        self.reset()

    @property
    def need(self) -> int:
        """Quiet windows in a row that make a rest (a window already spans `window` samples)."""
        return self._need

    def reset(self) -> None:
        buf = self._buf
        for i in range(3 * self.window):
            buf[i] = 0.0
        self._sx = self._sy = self._sz = 0.0
        self._qx = self._qy = self._qz = 0.0
        self._n = 0
        self._i = 0
        self._quiet = 0
        self.stationary = False

    def update(self, a: Sequence[float] | np.ndarray) -> bool:
        """One sample (3 axes, m/s^2): resting now?"""
        return self._update(float(a[0]), float(a[1]), float(a[2]))

    def _update(self, x: float, y: float, z: float) -> bool:
        buf = self._buf
        j = 3 * self._i
        ox = buf[j]
        oy = buf[j + 1]
        oz = buf[j + 2]
        buf[j] = x
        buf[j + 1] = y
        buf[j + 2] = z
        self._i = (self._i + 1) % self.window
        self._sx += x - ox
        self._sy += y - oy
        self._sz += z - oz
        self._qx += x * x - ox * ox
        self._qy += y * y - oy * oy
        self._qz += z * z - oz * oz
        if self._n < self.window:
            self._n += 1
            if self._n < self.window:
                return self.stationary
        n = float(self.window)
        mx = self._sx / n
        my = self._sy / n
        mz = self._sz / n
        var = 0.0
        v = self._qx / n - mx * mx
        if v > 0.0:
            var += v
        v = self._qy / n - my * my
        if v > 0.0:
            var += v
        v = self._qz / n - mz * mz
        if v > 0.0:
            var += v
        mag = sqrt(mx * mx + my * my + mz * mz)
        scale = _HYST if self.stationary else 1.0
        if var < self.var_bound * scale and mag < self.accel * scale:
            self._quiet += 1
        else:
            self._quiet = 0
        self.stationary = self._quiet >= self._need
        return self.stationary


class _Job:
    """One ended segment's RTS pass: the segment's history ring, handed over whole, smoothed in
    place backwards, then its estimates go out oldest first."""

    def __init__(self, steps: Any, alloc: int, head: int, length: int) -> None:
        self.steps = steps
        self.alloc = alloc
        self.head = head
        self.length = length
        self.k = length - 2  # the next step of the backward pass; < 0: estimates go out
        self.e = 0  # the next estimate out

    def at(self, i: int) -> int:
        """Offset of the segment's i-th step in `steps`."""
        return ((self.head + i) % self.alloc) * _SD


class Estimator:
    """One node's filter, rest detector, bias learner, rewind and smoother (the module docstring).

    `counters` gets `rewinds`, `truncated` and `bad_value` bumped as they happen; the caller
    counts samples and estimates. Construct, then `restart` with the starting variances.
    """

    def __init__(self, params: FilterParams, *, node: int, counters: Counters,
                 bias: Sequence[float] = (0.0, 0.0, 0.0), bias_var: Sequence[float] = (0.0, 0.0, 0.0)) -> None:  # fmt: skip
        self.node = node
        self.timeline = 0  # the node's timeline id, stamped on every estimate (node.py sets it)
        self.counters = counters
        self.report_changed = False  # (the rest policy's: this estimator has no report)
        self._x = _zeros(9)
        self._p = _zeros(27)
        self._x_prior = _zeros(9)
        self._p_prior = _zeros(27)
        self._r = _zeros(3)
        self._zero = _zeros(3)
        self._cpg = _zeros(3)
        self._grav = _zeros(3)
        self._m = _zeros(9)
        self._bias = array("d", [float(bias[0]), float(bias[1]), float(bias[2])])
        self._bias_var = array("d", [float(bias_var[0]), float(bias_var[1]), float(bias_var[2])])
        self._sb = _zeros(9)  # RTS scratch: P_prior of the next step, and the gain's right-hand side
        self._sc = _zeros(9)
        self._sg = _zeros(9)
        self._hist = _zeros(0)
        self._hist_alloc = 0
        self._hist_head = 0
        self._hist_len = 0
        self._jobs: deque[_Job] = deque()
        self.configure(params)

    def configure(self, params: FilterParams) -> None:
        """Take `params` (a new node, or the same node retimed: a new period or oversample). The
        filter starts at the origin with zero variance (`restart` and `set_state` say otherwise);
        the bias, its variance and passes under way are kept."""
        if params.window < 2 or params.oversample < 1 or params.history_steps < 2 or params.smooth_steps < 1:
            raise ValueError("window and history_steps must be >= 2, oversample and smooth_steps >= 1")
        if params.g_per_count is not None and len(params.g_per_count) != 9:
            raise ValueError("g_per_count needs 9 values")
        self.params = params
        self._qc = params.qc
        self._zupt_var = params.zupt_var
        self._bias_walk2 = params.bias_walk2
        self._period_s = params.period_s
        self._oversample = params.oversample
        self._smoothing = params.smoothing
        self._smooth_steps = params.smooth_steps
        self._hist_max = params.history_steps
        for i in range(3):
            self._r[i] = params.r[i]
            self._zero[i] = params.zero[i]
            self._cpg[i] = params.counts_per_g[i]
            self._grav[i] = params.gravity[i]
        self._has_m = params.g_per_count is not None
        if params.g_per_count is not None:
            for i in range(9):
                self._m[i] = params.g_per_count[i]
        self._rest = RestDetector(window=params.window, min_samples=params.rest_min_samples,
                                  accel_mps2=params.rest_accel, var_bound=params.var_bound)  # fmt: skip
        self._window = self._rest.window
        self._rec = _zeros(self._window * _RS)
        self._pend = _zeros((self._window + 1) * 3)
        self._start(0.0, 0.0, 0.0, 0.0, 0.0)

    # --- the filter (kalman.py) ------------------------------------------------------------

    def _start(self, pos_var: float, vel_var: float, a0: float, a1: float, a2: float) -> None:
        x, p = self._x, self._p
        for i in range(9):
            x[i] = 0.0
            self._x_prior[i] = 0.0
        for i in range(27):
            p[i] = 0.0
            self._p_prior[i] = 0.0
        for a in range(3):
            p[9 * a] = pos_var
            p[9 * a + 4] = vel_var
        p[8] = a0
        p[17] = a1
        p[26] = a2
        self._f_dt = 0.0
        self._k_prev = 0
        self._have_prev = False
        self._rest.reset()
        self._rec_len = 0
        self._rec_head = 0
        self._pend_len = 0
        self._pend_head = 0
        self._hist_len = 0  # passes under way go on: their segments ended before
        self._hist_head = 0
        self._segment_truncated = False

    def restart(self, pos_var: float, accel_var: Sequence[float] | np.ndarray, vel_var: float | None = None) -> None:
        """A fresh filter at the origin with velocity 0: position variance `pos_var`, velocity
        variance `vel_var` (None: `pos_var`), acceleration variance `accel_var` per axis. The bias
        is kept, and so are passes under way."""
        v = float(pos_var) if vel_var is None else float(vel_var)
        self._start(float(pos_var), v, float(accel_var[0]), float(accel_var[1]), float(accel_var[2]))

    def _predict(self, dt: float) -> None:
        """F = [[1, dt, dt^2/2], [0, 1, dt], [0, 0, 1]], P = F P F^T + Q, symmetrised (_kf_predict,
        which the rest policy's Filter runs too)."""
        x, p = self._x, self._p
        _kf_predict(x, p, self._qc, dt)
        self._f_dt = dt
        _copy(self._x_prior, 0, x, 0, 9)
        _copy(self._p_prior, 0, p, 0, 27)

    def _update(self, comp: int, z0: float, z1: float, z2: float, r0: float, r1: float, r2: float) -> None:
        """A scalar measurement of state `comp` on each axis: z, variance r."""
        x, p = self._x, self._p
        for a in range(3):
            if a == 0:
                z, r = z0, r0
            elif a == 1:
                z, r = z1, r1
            else:
                z, r = z2, r2
            b = 3 * a
            c = 9 * a
            row = c + 3 * comp
            c0 = p[row]
            c1 = p[row + 1]
            c2 = p[row + 2]
            s = p[c + 4 * comp] + r
            k0 = p[c + comp] / s
            k1 = p[c + 3 + comp] / s
            k2 = p[c + 6 + comp] / s
            innovation = z - x[b + comp]
            x[b] = x[b] + k0 * innovation
            x[b + 1] = x[b + 1] + k1 * innovation
            x[b + 2] = x[b + 2] + k2 * innovation
            p[c] = p[c] - k0 * c0
            p[c + 1] = p[c + 1] - k0 * c1
            p[c + 2] = p[c + 2] - k0 * c2
            p[c + 3] = p[c + 3] - k1 * c0
            p[c + 4] = p[c + 4] - k1 * c1
            p[c + 5] = p[c + 5] - k1 * c2
            p[c + 6] = p[c + 6] - k2 * c0
            p[c + 7] = p[c + 7] - k2 * c1
            p[c + 8] = p[c + 8] - k2 * c2

    def _diverged(self) -> bool:
        # one sum catches any NaN or inf; the diagonal's maximum catches a covariance blow-up
        x, p = self._x, self._p
        total = 0.0
        for i in range(9):
            total += x[i]
        sp = 0.0
        for i in range(27):
            sp += p[i]
        total += sp
        worst = 0.0
        for a in range(3):
            for i in range(9 * a, 9 * a + 9, 4):  # the diagonal of each axis' P
                if p[i] > worst:
                    worst = p[i]
        return not isfinite(total) or worst > _DIVERGED_VAR

    # --- per sample ------------------------------------------------------------------------

    def _timestep(self, k: int) -> float:
        """The time since the previous sample (timeline index k: a gap spans its missing periods)."""
        dt = (k - self._k_prev) * self._period_s if self._have_prev else 0.0
        self._k_prev = k
        self._have_prev = True
        return dt

    def _elapse(self, dt: float) -> None:
        """The filter predicted `dt` ahead, and the bias's variance walked as long."""
        if dt > 0:
            self._predict(dt)
            bw = self._bias_walk2 * dt
            for i in range(3):
                self._bias_var[i] += bw

    def step_raw(self, k: int, seq: int, t: float, sx: float, sy: float, sz: float) -> list[Estimate] | None:
        """One RAW_SAMPLE: the sums, k its index on the node's timeline, t its time. Its
        estimates (none for a non-finite acceleration, counted as bad_value), or None when the
        filter diverged (the caller restarts it)."""
        out: list[Estimate] = []
        if self._raw(k, seq, t, sx, sy, sz, out):
            return out
        return None

    def step_raw_many(self, anchor: float, ks: Any, seqs: Any, xs: Any, ys: Any, zs: Any) -> tuple[list[Estimate], int]:
        """A batch of RAW_SAMPLEs (buffers of int64: timeline index, seq, sums; time anchor +
        k * period): the estimates, and how many samples were taken. Fewer than given means the
        last one taken made the filter diverge; the caller restarts it and goes on from there."""
        out: list[Estimate] = []
        n = len(ks)
        period = self._period_s
        for i in range(n):
            k = cython.cast(cython.longlong, ks[i])
            t = anchor + k * period
            if not self._raw(k, cython.cast(cython.longlong, seqs[i]), t, cython.cast(cython.double, xs[i]),
                             cython.cast(cython.double, ys[i]), cython.cast(cython.double, zs[i]), out):  # fmt: skip
                return out, i + 1
        return out, n

    def _raw(self, k: int, seq: int, t: float, sx: float, sy: float, sz: float, out: list[Estimate]) -> bool:
        """units.py's chain (mean_counts, then counts_to_mps2), then the filter: False when it diverged."""
        n = self._oversample
        zero, cpg, grav, bias = self._zero, self._cpg, self._grav, self._bias
        d0 = sx / n - zero[0]
        d1 = sy / n - zero[1]
        d2 = sz / n - zero[2]
        if self._has_m:
            m = self._m
            g0 = m[0] * d0 + m[1] * d1 + m[2] * d2
            g1 = m[3] * d0 + m[4] * d1 + m[5] * d2
            g2 = m[6] * d0 + m[7] * d1 + m[8] * d2
        else:
            g0 = d0 / cpg[0]
            g1 = d1 / cpg[1]
            g2 = d2 / cpg[2]
        z0 = (g0 - grav[0]) * _G0 - bias[0]
        z1 = (g1 - grav[1]) * _G0 - bias[1]
        z2 = (g2 - grav[2]) * _G0 - bias[2]
        if not (isfinite(z0) and isfinite(z1) and isfinite(z2)):
            self.counters.bad_value += 1
            return True
        dt = self._timestep(k)
        stationary = self._rest._update(z0, z1, z2)  # noqa: SLF001  this module's own class (a C call compiled)
        if not stationary and self._rec_len > 0:
            self._rewind()
        if stationary:  # the state before this sample, for a rewind
            o = self._rec_head * _RS
            _copy(self._rec, o, self._x, 0, 9)
            _copy(self._rec, o + 9, self._p, 0, 27)
        self._elapse(dt)
        r = self._r
        self._update(2, z0, z1, z2, r[0], r[1], r[2])
        if stationary:
            zv = self._zupt_var
            self._update(1, 0.0, 0.0, 0.0, zv, zv, zv)
            rec = self._rec
            o = self._rec_head * _RS
            rec[o + _RDT] = dt
            rec[o + _RZ] = z0
            rec[o + _RZ + 1] = z1
            rec[o + _RZ + 2] = z2
            rec[o + _RT] = t
            rec[o + _RSEQ] = seq
            self._rec_head = (self._rec_head + 1) % self._window
            if self._rec_len < self._window:
                self._rec_len += 1
            self._learn_bias(z0, z1, z2)
        return self._finish(seq, t, stationary, out)

    def step_position(self, k: int, seq: int, t: float, px: float, py: float, pz: float,
                      board_rest: bool) -> list[Estimate] | None:  # fmt: skip
        """One position-mode sample: the board's position (m), its rest flag. As step_raw; no
        rest detector, no rewind, no bias (the board integrates on its own)."""
        out: list[Estimate] = []
        if not (isfinite(px) and isfinite(py) and isfinite(pz)):
            self.counters.bad_value += 1
            return out
        dt = self._timestep(k)
        self._elapse(dt)
        r = self._r
        self._update(0, px, py, pz, r[0], r[1], r[2])
        if board_rest:
            zv = self._zupt_var
            self._update(1, 0.0, 0.0, 0.0, zv, zv, zv)
        if self._finish(seq, t, board_rest, out):
            return out
        return None

    def _finish(self, seq: int, t: float, stationary: bool, out: list[Estimate]) -> bool:
        if self._diverged():
            return False
        out.append(self._emit(self._x, 0, self._p, 0, t, seq, _FILTERED, stationary))
        if self._smoothing:
            self._smooth(out, t, seq, stationary)
        return True

    def position_chi2(self, k: int, px: float, py: float, pz: float, r: float) -> float:
        """The Mahalanobis distance^2 of a board position (m; variance r per axis) from the
        filter's prediction to timeline index k (the caller gates it: node.FIX_GATE_CHI2)."""
        dt = (k - self._k_prev) * self._period_s if self._have_prev else 0.0
        h = dt * dt / 2
        q00 = self._qc * (dt * dt * dt * dt * dt / 20)
        x, p = self._x, self._p
        total = 0.0
        for a in range(3):
            b = 3 * a
            c = 9 * a
            pred = x[b] + x[b + 1] * dt + x[b + 2] * h
            row0 = p[c] + dt * p[c + 3] + h * p[c + 6]
            row1 = p[c + 1] + dt * p[c + 4] + h * p[c + 7]
            row2 = p[c + 2] + dt * p[c + 5] + h * p[c + 8]
            p_pp = (row0 + row1 * dt + row2 * h) + q00
            d = (px if a == 0 else py if a == 1 else pz) - pred
            total += d * d / (p_pp + r)
        return total

    # --- rewind and bias -------------------------------------------------------------------

    def _rewind(self) -> None:
        """Re-run the last rest window's samples without their zero-velocity updates.

        The detector needs a window of evidence to say a rest is over, so the first samples of
        a move were filtered as if at rest. Their estimates are out already (the live output is
        causal) but the filter state, the smoother's segment and the bias learn the truth.
        """
        n = self._rec_len
        w = self._window
        first = (self._rec_head - n + w) % w
        rec = self._rec
        _copy(self._x, 0, rec, first * _RS, 9)
        _copy(self._p, 0, rec, first * _RS + 9, 27)
        keep = self._hist_len - n  # the entry before the re-run ones starts the segment
        if keep > 0:
            src = ((self._hist_head + keep - 1) % self._hist_alloc) * _SD
            if src != 0:
                _copy(self._hist, 0, self._hist, src, _SD)
            self._hist_len = 1
        else:
            self._hist_len = 0
        self._hist_head = 0
        r = self._r
        for i in range(n):
            o = ((first + i) % w) * _RS
            dt = rec[o + _RDT]
            if dt > 0:
                self._predict(dt)
            self._update(2, rec[o + _RZ], rec[o + _RZ + 1], rec[o + _RZ + 2], r[0], r[1], r[2])
            if self._smoothing:
                self._hist_push(rec[o + _RT], rec[o + _RSEQ], False)
        self._rec_len = 0
        self._pend_len = 0
        self.counters.rewinds += 1

    def _learn_bias(self, z0: float, z1: float, z2: float) -> None:
        """At rest the true acceleration is zero: what remains is bias. Samples are committed one
        rest window late, so that the onset of a move (still called rest) never teaches it, and
        against the bias at their commit: measured against the bias they were taken with, each
        would teach again what the window since has taught: a delayed feedback that overshoots,
        and swings wider each window once the gain times the window passes pi/2 (5 kHz up with
        the defaults)."""
        cap = self._window + 1
        pend, bias = self._pend, self._bias
        o = ((self._pend_head + self._pend_len) % cap) * 3
        pend[o] = z0 + bias[0]  # the sample without the bias it was taken with
        pend[o + 1] = z1 + bias[1]
        pend[o + 2] = z2 + bias[2]
        self._pend_len += 1
        if self._pend_len > self._window:
            o = self._pend_head * 3
            self._pend_head = (self._pend_head + 1) % cap
            self._pend_len -= 1
            bias_var, r = self._bias_var, self._r
            for i in range(3):
                gain = bias_var[i] / (bias_var[i] + r[i])
                bias[i] += gain * (pend[o + i] - bias[i])
                bias_var[i] *= 1 - gain

    # --- the smoother ----------------------------------------------------------------------

    def _mark_truncated(self) -> None:
        if not self._segment_truncated:
            self._segment_truncated = True
            self.counters.truncated += 1

    def _hist_push(self, t: float, seq: float, stationary: bool) -> None:
        """A full history drops its oldest step; a short ring grows (doubling, never past the
        cap), laid out from slot 0 again."""
        if self._hist_len >= self._hist_max:
            self._mark_truncated()
            drop = self._hist_len - self._hist_max + 1
            self._hist_head = (self._hist_head + drop) % self._hist_alloc
            self._hist_len -= drop
        if self._hist_len == self._hist_alloc:
            cap = 2 * self._hist_alloc if self._hist_alloc else _HMIN
            if cap > self._hist_max:
                cap = self._hist_max
            grown = _zeros(cap * _SD)
            for i in range(self._hist_len):
                _copy(grown, i * _SD, self._hist, ((self._hist_head + i) % self._hist_alloc) * _SD, _SD)
            self._hist = grown
            self._hist_alloc = cap
            self._hist_head = 0
        o = ((self._hist_head + self._hist_len) % self._hist_alloc) * _SD
        self._hist_len += 1
        h = self._hist
        h[o + _FDT] = self._f_dt
        _copy(h, o + _XPRI, self._x_prior, 0, 9)
        _copy(h, o + _PPRI, self._p_prior, 0, 27)
        _copy(h, o + _XPOST, self._x, 0, 9)
        _copy(h, o + _PPOST, self._p, 0, 27)
        h[o + _T] = t
        h[o + _SEQ] = seq
        h[o + _ST] = 1.0 if stationary else 0.0

    def _smooth(self, out: list[Estimate], t: float, seq: int, stationary: bool) -> None:
        """Keep the step; at the end of a motion segment (a rest after steps of motion) its ring
        goes to a new job whole and the history starts again from the rest sample."""
        if self._jobs:
            self._advance(out, self._smooth_steps)
        was_moving = self._hist_len > 1
        self._hist_push(t, seq, stationary)
        if not stationary:
            return
        last = ((self._hist_head + self._hist_len - 1) % self._hist_alloc) * _SD
        if was_moving or self._hist_alloc > _HMIN:
            fresh = _zeros(_HMIN * _SD)
            _copy(fresh, 0, self._hist, last, _SD)  # the rest sample starts the next segment
            if was_moving:
                self._jobs.append(_Job(self._hist, self._hist_alloc, self._hist_head, self._hist_len))
            self._hist = fresh
            self._hist_alloc = _HMIN
        elif last != 0:
            _copy(self._hist, 0, self._hist, last, _SD)
        self._hist_head = 0
        self._hist_len = 1
        self._segment_truncated = False

    def _advance(self, out: list[Estimate], budget: int) -> None:
        """`budget` steps of the queued passes: backward steps, then estimates out."""
        while budget > 0 and self._jobs:
            job = self._jobs[0]
            if job.k >= 0:
                m = budget if budget < job.k + 1 else job.k + 1
                for i in range(m):
                    self._rts_step(job.steps, job.at(job.k - i), job.at(job.k - i + 1))
                job.k -= m
            else:
                m = budget if budget < job.length - job.e else job.length - job.e
                steps = job.steps
                for i in range(m):
                    o = job.at(job.e + i)
                    out.append(self._emit(steps, o + _XPOST, steps, o + _PPOST, steps[o + _T],
                                          cython.cast(cython.longlong, steps[o + _SEQ]), _SMOOTHED,
                                          steps[o + _ST] != 0.0))  # fmt: skip
                job.e += m
                if job.e == job.length:
                    self._jobs.popleft()
            budget -= m

    def _rts_step(self, h: Any, s: int, nx: int) -> None:
        """kalman.rts_backward for one step (the module's _rts_step, with this estimator's scratch)."""
        _rts_step(h, s, nx, self._sb, self._sc, self._sg)

    def _emit(self, xs: Any, xo: int, ps: Any, po: int, t: float, seq: int, kind: str, stationary: bool) -> Estimate:
        """Estimate(node, t, seq, kind, position, velocity, acceleration, std, stationary, timeline)."""
        v0 = ps[po]
        v1 = ps[po + 9]
        v2 = ps[po + 18]
        return Estimate(self.node, t, seq, kind, (xs[xo], xs[xo + 3], xs[xo + 6]), (xs[xo + 1], xs[xo + 4], xs[xo + 7]),
                        (xs[xo + 2], xs[xo + 5], xs[xo + 8]),
                        (sqrt(v0 if v0 > 0.0 else 0.0), sqrt(v1 if v1 > 0.0 else 0.0), sqrt(v2 if v2 > 0.0 else 0.0)),
                        stationary, self.timeline)  # fmt: skip

    # --- outside the per-sample path -------------------------------------------------------

    def fix(self, position: Sequence[float] | np.ndarray, var: Sequence[float] | np.ndarray) -> bool:
        """An external position measurement (node.py gates it first); the smoother sees it in
        the last step. True when the filter diverged (the caller restarts it)."""
        self._update(0, float(position[0]), float(position[1]), float(position[2]),
                     float(var[0]), float(var[1]), float(var[2]))  # fmt: skip
        # the rest window's snapshots predate the fix: a rewind at the rest's end would restore
        # one and drop the fix, so the rewind starts after it (the ZUPTs before stay)
        self._rec_len = 0
        if self._hist_len > 0:
            o = ((self._hist_head + self._hist_len - 1) % self._hist_alloc) * _SD
            _copy(self._hist, o + _XPOST, self._x, 0, 9)
            _copy(self._hist, o + _PPOST, self._p, 0, 27)
        return self._diverged()

    def state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Copies of x (3 axes, 3 states), P (3, 3, 3), the bias and its variance (3 each)."""
        x = np.array([self._x[i] for i in range(9)]).reshape(3, 3)
        p = np.array([self._p[i] for i in range(27)]).reshape(3, 3, 3)
        bias = np.array([self._bias[i] for i in range(3)])
        bias_var = np.array([self._bias_var[i] for i in range(3)])
        return x, p, bias, bias_var

    def set_state(self, x: Sequence[float] | np.ndarray, p: Sequence[float] | np.ndarray) -> None:
        """Overwrite x (9 values) and P (27), row-major: the fix gate's re-anchor, a position-mode
        start at the board's position, tests that provoke a blow-up."""
        xs = np.ascontiguousarray(x, dtype=float).reshape(-1)
        ps = np.ascontiguousarray(p, dtype=float).reshape(-1)
        if xs.shape != (9,) or ps.shape != (27,):
            raise ValueError("x must be 9 and p 27 values")
        for i in range(9):
            self._x[i] = float(xs[i])
        for i in range(27):
            self._p[i] = float(ps[i])
        self._rec_len = 0  # a rewind never restores a state from before this one

    def set_history_steps(self, n: int) -> None:
        """A new cap on the history (node.py set_smoother_budget); a longer history under way
        loses its oldest steps, counted as truncated."""
        if n < 2:
            raise ValueError("history_steps must be >= 2")
        self._hist_max = n
        if self._hist_len > n:
            self._mark_truncated()
            self._hist_head = (self._hist_head + self._hist_len - n) % self._hist_alloc
            self._hist_len = n

    def drain(self) -> list[Estimate]:
        """The smoothed estimates of every pass under way, all at once (the end of an input)."""
        out: list[Estimate] = []
        self._advance(out, 1 << 62)
        return out

    @property
    def pending(self) -> int:
        """Smoothed estimates of ended segments not out yet (their passes are under way)."""
        n = 0
        for job in self._jobs:
            n += job.length - job.e
        return n

    @property
    def history(self) -> int:
        """Steps held for the smoother."""
        return self._hist_len

    @property
    def jobs(self) -> int:
        """Passes queued (ended segments not all out yet)."""
        return len(self._jobs)

    def report(self) -> dict[str, Any] | None:
        """None: the moving-window test keeps no rests to report (MotionEstimator does)."""
        return None


# === the rest-policy estimator: zupt.py's tracker on this module's filter =====================
#
# Filter (state, covariance, predict/update, divergence), Detector (the rotation-invariant
# entry, the vector exits, the learned levels), Tracker (the gate, re-levelling, ZUPTs, the
# END rewind, retraction and the segment smoother over the raw specific force it keeps) and
# MotionEstimator (units, gaps, fixes, restarts: what node.py calls). zupt.py's ZuptTracker is
# the offline reference this is held to (tests/bridge/pipeline/test_zupt_live.py).

_EV_NONE = 0
#: a calibration given (no samples behind it), as rest samples: exact
_PRIOR_EXACT = 1e15
_EV_CANDIDATE = 1
_EV_END = 2
#: a State: both filters' x (9) and P (27): the estimate's, then the published covariance's
_STATE = 72
#: the states END's rewind ring holds at first (it doubles as a rest goes on, to ring_len + 1)
_SV_START = 64
#: one held sample: specific force (3), t, seq, tagged (1: a real sample, 0: a gap's fill)
_FS = 6

# --- the rest decisions, in one table ---------------------------------------------------------
# A candidate's verdict (Tracker._verdict):
_V_WAIT = 0  # too short to measure gravity yet: the run goes on
_V_REFUSE = 1  # the gate refuses it: the filter's velocity says the board moves
_V_LEVEL = 2  # the gate accepts it, gravity where the last rest left it
_V_TILT = 3  # the gate accepts it, gravity re-levelled over the segment (a hand's tilt)
_V_OVERRIDE = 4  # accepted against the gate: still for still_s, or no rest for recover_s
_V_UNGATED = 5  # accepted, no gate (the foot preset)
_V_FIRST = 6  # the first rest after a start with the velocity unknown
#: per verdict: it accepts the rest
_ACCEPTS = (False, False, True, True, True, True, True)
#: per verdict: an acceptance keeps the competing explanation (the board was moving: the segment
#: as it was, filtered on as motion) alive for ZuptConfig.revise_s, to be chosen if the later data
#: contradicts the rest (docs/decisions/revisable-rests.md)
_KEEP_MOVING = (False, False, False, False, True, False, False)
#: per verdict of the live branch at a later candidate: a gate acceptance of the moving branch
#: kept alive replaces it (the earlier rest is revised: it was motion)
_YIELDS = (False, True, False, False, True, False, False)
#: per verdict of the moving branch at that candidate: it wins
_WINS = (False, False, True, True, False, False, False)


def _norm3(a: float, b: float, c: float) -> float:
    return sqrt(a * a + b * b + c * c)


class Filter:
    """Three independent [p, v, a] filters, one per axis (kalman.AxisKalman's model), on flat
    arrays: x[3 a + s], p[9 a + 3 i + j]; the last predict's prior and dt kept for the smoother."""

    def __init__(self, qc: float) -> None:
        self.qc = qc
        self.x = _zeros(9)
        self.p = _zeros(27)
        self.x_prior = _zeros(9)
        self.p_prior = _zeros(27)
        self.f_dt = 0.0

    def at_rest(self, accel_var: Sequence[float], pos_var: float, vel_var: float) -> None:
        for i in range(9):
            self.x[i] = 0.0
        for i in range(27):
            self.p[i] = 0.0
        for a in range(3):
            self.p[9 * a] = pos_var
            self.p[9 * a + 4] = vel_var
            self.p[9 * a + 8] = float(accel_var[a])

    def predict(self, dt: float) -> None:
        _kf_predict(self.x, self.p, self.qc, dt)
        self.f_dt = dt
        _copy(self.x_prior, 0, self.x, 0, 9)
        _copy(self.p_prior, 0, self.p, 0, 27)

    def update(self, comp: int, z0: float, z1: float, z2: float, r0: float, r1: float, r2: float) -> None:
        _kf_update(self.x, self.p, comp, z0, z1, z2, r0, r1, r2)

    def diverged(self) -> bool:
        x, p = self.x, self.p
        total = 0.0
        for i in range(9):
            total += x[i]
        sp = 0.0
        for i in range(27):
            sp += p[i]
        total += sp
        worst = 0.0
        for a in range(3):
            for i in range(9 * a, 9 * a + 9, 4):
                if p[i] > worst:
                    worst = p[i]
        return not isfinite(total) or worst > _DIVERGED_VAR

    def record(self, h: Any, o: int) -> None:
        """This step (dt, prior, posterior) into a history step at offset o (STEP_DOUBLES)."""
        h[o + _FDT] = self.f_dt
        _copy(h, o + _XPRI, self.x_prior, 0, 9)
        _copy(h, o + _PPRI, self.p_prior, 0, 27)
        _copy(h, o + _XPOST, self.x, 0, 9)
        _copy(h, o + _PPOST, self.p, 0, 27)

    def anchor(self, h: Any, o: int) -> None:
        """The current state as a step whose prior is its posterior (a segment's first)."""
        h[o + _FDT] = self.f_dt
        _copy(h, o + _XPRI, self.x, 0, 9)
        _copy(h, o + _PPRI, self.p, 0, 27)
        _copy(h, o + _XPOST, self.x, 0, 9)
        _copy(h, o + _PPOST, self.p, 0, 27)


def _kf_predict(x: Any, p: Any, qc: float, dt: float) -> None:
    """x = F x, P = F P F^T + Q, symmetrised (kalman.AxisKalman.predict): each product written
    out in the order F's rows and columns give it (the zeros and ones of F left out: they change
    no finite value). Estimator._predict and the rest policy's Filter both run it."""
    h = dt * dt / 2
    dt2 = dt * dt
    dt3 = dt2 * dt
    dt4 = dt3 * dt
    dt5 = dt4 * dt
    q00 = qc * (dt5 / 20)
    q01 = qc * (dt4 / 8)
    q02 = qc * (dt3 / 6)
    q11 = qc * (dt3 / 3)
    q12 = qc * (dt2 / 2)
    q22 = qc * dt
    for a in range(3):
        b = 3 * a
        x0 = x[b]
        x1 = x[b + 1]
        x2 = x[b + 2]
        x[b] = x0 + x1 * dt + x2 * h
        x[b + 1] = x1 + x2 * dt
        x[b + 2] = x2
        c = 9 * a
        p00 = p[c]
        p01 = p[c + 1]
        p02 = p[c + 2]
        p10 = p[c + 3]
        p11 = p[c + 4]
        p12 = p[c + 5]
        p20 = p[c + 6]
        p21 = p[c + 7]
        p22 = p[c + 8]
        f00 = p00 + dt * p10 + h * p20
        f01 = p01 + dt * p11 + h * p21
        f02 = p02 + dt * p12 + h * p22
        f10 = p10 + dt * p20
        f11 = p11 + dt * p21
        f12 = p12 + dt * p22
        n00 = (f00 + f01 * dt + f02 * h) + q00
        n01 = (f01 + f02 * dt) + q01
        n02 = f02 + q02
        n10 = (f10 + f11 * dt + f12 * h) + q01
        n11 = (f11 + f12 * dt) + q11
        n12 = f12 + q12
        n20 = (p20 + p21 * dt + p22 * h) + q02
        n21 = (p21 + p22 * dt) + q12
        n22 = p22 + q22
        p[c] = (n00 + n00) * 0.5
        p[c + 1] = (n01 + n10) * 0.5
        p[c + 2] = (n02 + n20) * 0.5
        p[c + 3] = (n10 + n01) * 0.5
        p[c + 4] = (n11 + n11) * 0.5
        p[c + 5] = (n12 + n21) * 0.5
        p[c + 6] = (n20 + n02) * 0.5
        p[c + 7] = (n21 + n12) * 0.5
        p[c + 8] = (n22 + n22) * 0.5


def _kf_update(x: Any, p: Any, comp: int, z0: float, z1: float, z2: float, r0: float, r1: float, r2: float) -> None:
    """A scalar measurement of state `comp` on each axis (Estimator._update)."""
    for a in range(3):
        if a == 0:
            z, r = z0, r0
        elif a == 1:
            z, r = z1, r1
        else:
            z, r = z2, r2
        b = 3 * a
        c = 9 * a
        row = c + 3 * comp
        c0 = p[row]
        c1 = p[row + 1]
        c2 = p[row + 2]
        s = p[c + 4 * comp] + r
        k0 = p[c + comp] / s
        k1 = p[c + 3 + comp] / s
        k2 = p[c + 6 + comp] / s
        innovation = z - x[b + comp]
        x[b] = x[b] + k0 * innovation
        x[b + 1] = x[b + 1] + k1 * innovation
        x[b + 2] = x[b + 2] + k2 * innovation
        p[c] = p[c] - k0 * c0
        p[c + 1] = p[c + 1] - k0 * c1
        p[c + 2] = p[c + 2] - k0 * c2
        p[c + 3] = p[c + 3] - k1 * c0
        p[c + 4] = p[c + 4] - k1 * c1
        p[c + 5] = p[c + 5] - k1 * c2
        p[c + 6] = p[c + 6] - k2 * c0
        p[c + 7] = p[c + 7] - k2 * c1
        p[c + 8] = p[c + 8] - k2 * c2


def _kf_update_with(x: Any, p: Any, gp: Any, comp: int, z0: float, z1: float, z2: float, r0: float, r1: float,
                    r2: float) -> None:  # fmt: skip
    """The same scalar measurement as _kf_update, taken with the gain another filter computes
    from its covariance `gp` (the estimate's), P in Joseph form: P = (I - K H) P (I - K H)^T +
    K r K^T. With the estimate filter's gain, x stays that filter's estimate and P is its error
    covariance under this filter's own process noise (the published std's, rather than the
    covariance of an optimal filter for that noise, which is not the estimate published)."""
    for a in range(3):
        if a == 0:
            z, r = z0, r0
        elif a == 1:
            z, r = z1, r1
        else:
            z, r = z2, r2
        b = 3 * a
        c = 9 * a
        s = gp[c + 4 * comp] + r
        k0 = gp[c + comp] / s
        k1 = gp[c + 3 + comp] / s
        k2 = gp[c + 6 + comp] / s
        innovation = z - x[b + comp]
        x[b] = x[b] + k0 * innovation
        x[b + 1] = x[b + 1] + k1 * innovation
        x[b + 2] = x[b + 2] + k2 * innovation
        row = c + 3 * comp
        c0 = p[row]
        c1 = p[row + 1]
        c2 = p[row + 2]
        m = p[c + 4 * comp] + r  # (H P H^T + r): K K^T's weight
        for i in range(3):
            ki = k0 if i == 0 else (k1 if i == 1 else k2)
            ci = c0 if i == 0 else (c1 if i == 1 else c2)  # P symmetric: column comp = row comp
            o = c + 3 * i
            p[o] = p[o] - ki * c0 - ci * k0 + ki * k0 * m
            p[o + 1] = p[o + 1] - ki * c1 - ci * k1 + ki * k1 * m
            p[o + 2] = p[o + 2] - ki * c2 - ci * k2 + ki * k2 * m


class Detector:
    """zupt.ZuptDetector on this module's arrays (its docstring is the theory): the SHOE
    statistic without the gyroscope term for entry, the short and long mean-vector exits at
    rest, the learned rest level and spreads."""

    def __init__(self, period_s: float, noise_var: Sequence[float], gravity: Sequence[float], cfg: ZuptConfig) -> None:
        self.cfg = cfg
        self.gamma = float(cfg.gamma)
        self.exit_factor = float(cfg.exit_factor)
        self.vector_sd = float(cfg.vector_sd)
        self.long_floor = float(cfg.long_floor_mps2)
        self.learn_weight = float(cfg.learn_weight)
        self.max_level = float(cfg.max_level)
        self.max_spread = float(cfg.max_spread)
        self.w = max(3, round(cfg.window_s / period_s))
        self.w_long = max(self.w + 1, round(cfg.long_window_s / period_s))
        self.min_run = max(1, round(cfg.min_rest_s / period_s))
        self.retract_n = 2 * self.w
        mean_var = (float(noise_var[0]) + float(noise_var[1]) + float(noise_var[2])) / 3
        self.sigma2 = max(mean_var, 1e-12) + (cfg.tremor_mg * 1e-3 * 9.80665) ** 2
        self._g0 = array("d", [float(gravity[0]), float(gravity[1]), float(gravity[2])])
        g0 = self._g0
        self.g = sqrt(g0[0] ** 2 + g0[1] ** 2 + g0[2] ** 2)
        self.grav = array("d", g0)
        n = max(self.w_long, min(round(cfg.max_back_s / period_s), cfg.max_back_samples))
        self._n = n
        # a rest longer than this many samples levels to about its last mem_n (a real sensor's
        # bias drifts: a still board's mean of 100 s sits 2 mg off its last seconds, which the
        # long exit reads as motion); more than the ring, so that END's rewind stays inside it
        self.mem_n = max(2 * n, round(cfg.rest_memory_s / period_s))
        self.ring_len = n
        self._ring = _zeros(3 * n)
        self._head = 0
        self.filled = 0
        self._s1 = _zeros(3)
        self._s2 = 0.0
        self._l1 = _zeros(3)
        self._c1 = _zeros(3)
        self.level0 = 3.0 * (self.w - 1) / self.w
        self.level = self.level0
        self.sd_short = sqrt(self.sigma2 / self.w)
        self.sd_long = sqrt(self.sigma2 / self.w_long)
        self.at_rest = True
        self.run = 0
        self._r0 = _zeros(3)
        self._r1 = _zeros(3)
        self.rest_len = self.w_long
        self._rest_sum = _zeros(3)
        # the start's gravity counts as this many more samples of the rest (accept's prior_n)
        self.prior_n = 0.0
        self._hist = _zeros(LEVEL_BINS)
        self._stat_n = 0
        self._ds_sum = 0.0
        self._ds_n = 0
        self._dl_sum = 0.0
        self._dl_n = 0
        self._trail_s = 0
        self._trail_l = 0
        self.last_stat = 0.0

    def gamma_in(self) -> float:
        return self.gamma * self.level

    def long_threshold(self) -> float:
        t = self.vector_sd * self.sd_long
        return self.long_floor if self.long_floor > t else t

    def statistic(self) -> float:
        w = self.w
        s1, g0 = self._s1, self._g0
        mx = g0[0] + s1[0] / w
        my = g0[1] + s1[1] / w
        mz = g0[2] + s1[2] / w
        norm = sqrt(mx * mx + my * my + mz * mz)
        scale = self.g / norm if norm > 0.0 else 1.0
        ex = g0[0] - mx * scale
        ey = g0[1] - my * scale
        ez = g0[2] - mz * scale
        total = self._s2 + 2.0 * (ex * s1[0] + ey * s1[1] + ez * s1[2]) + w * (ex * ex + ey * ey + ez * ez)
        if total < 0.0:
            total = 0.0
        return total / (w * self.sigma2)

    def window_mean(self, length: int, out: Any) -> None:
        """Mean specific force over the last `length` samples into out (3)."""
        if length == self.w:
            s = self._s1
        elif length == self.min_run:
            s = self._c1
        elif length == self.w_long:
            s = self._l1
        else:
            s = self._sum_last(length)
        g0 = self._g0
        out[0] = g0[0] + s[0] / length
        out[1] = g0[1] + s[1] / length
        out[2] = g0[2] + s[2] / length

    def _sum_last(self, length: int) -> Any:
        n, ring = self._n, self._ring
        out = _zeros(3)
        for i in range(1, length + 1):
            j = 3 * ((self._head - i + n) % n)
            out[0] += ring[j]
            out[1] += ring[j + 1]
            out[2] += ring[j + 2]
        return out

    def run_still(self, length: int, bound_sd: float) -> bool:
        m = self.run
        if length != m or m < 3:
            return False
        mean_i = (m - 1) / 2.0
        sxx = m * (m * m - 1) / 12.0
        bound = bound_sd * sqrt(self.sigma2 / sxx)
        for a in range(3):
            slope = (self._r1[a] - mean_i * self._r0[a]) / sxx
            if abs(slope) >= bound:
                return False
        return True

    def _push(self, f0: float, f1: float, f2: float) -> None:
        n, w, ring, head = self._n, self.w, self._ring, self._head
        g0 = self._g0
        d0 = f0 - g0[0]
        d1 = f1 - g0[1]
        d2 = f2 - g0[2]
        filled = self.filled
        s1, l1, c1 = self._s1, self._l1, self._c1
        if filled >= w:
            j = 3 * ((head - w + n) % n)
            o0 = ring[j]
            o1 = ring[j + 1]
            o2 = ring[j + 2]
            s1[0] -= o0
            s1[1] -= o1
            s1[2] -= o2
            self._s2 -= o0 * o0 + o1 * o1 + o2 * o2
        if filled >= self.min_run:
            j = 3 * ((head - self.min_run + n) % n)
            c1[0] -= ring[j]
            c1[1] -= ring[j + 1]
            c1[2] -= ring[j + 2]
        if filled >= self.w_long:
            j = 3 * ((head - self.w_long + n) % n)
            l1[0] -= ring[j]
            l1[1] -= ring[j + 1]
            l1[2] -= ring[j + 2]
        j = 3 * head
        ring[j] = d0
        ring[j + 1] = d1
        ring[j + 2] = d2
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
        self.filled = filled + 1 if filled + 1 < n else n
        if self._head == 0 and self.filled == n:  # re-sum exactly once per lap: no drift
            self._s1 = self._sum_last(w)
            sq = 0.0
            for i in range(1, w + 1):
                j = 3 * ((self._head - i + n) % n)
                sq += ring[j] ** 2 + ring[j + 1] ** 2 + ring[j + 2] ** 2
            self._s2 = sq
            self._c1 = self._sum_last(self.min_run if self.min_run < n else n)
            self._l1 = self._sum_last(self.w_long)

    def update(self, f0: float, f1: float, f2: float) -> tuple[int, int]:
        """One sample: (event, n) as zupt.ZuptDetector.update."""
        self._push(f0, f1, f2)
        if self.filled < self.w:
            return _EV_NONE, 0
        stat = self.statistic()
        self.last_stat = stat
        if not self.at_rest:
            if stat < self.gamma_in():
                i = float(self.run)
                g0 = self._g0
                d0 = f0 - g0[0]
                d1 = f1 - g0[1]
                d2 = f2 - g0[2]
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
            if self.run >= self.min_run:
                return _EV_CANDIDATE, self.run
            return _EV_NONE, 0
        return self._at_rest(f0, f1, f2, stat)

    def _reset_run(self) -> None:
        self.run = 0
        for i in range(3):
            self._r0[i] = 0.0
            self._r1[i] = 0.0

    def _at_rest(self, f0: float, f1: float, f2: float, stat: float) -> tuple[int, int]:
        g = self.grav
        m = _zeros(3)
        self.window_mean(self.w, m)
        dev_s = sqrt((m[0] - g[0]) ** 2 + (m[1] - g[1]) ** 2 + (m[2] - g[2]) ** 2)
        long_ok = self.filled >= self.w_long and self.rest_len >= self.w_long
        dev_l = 0.0
        if long_ok:
            self.window_mean(self.w_long, m)
            dev_l = sqrt((m[0] - g[0]) ** 2 + (m[1] - g[1]) ** 2 + (m[2] - g[2]) ** 2)
        thr_s = self.vector_sd * self.sd_short
        thr_l = self.long_threshold()
        cap = self._n
        if stat > self.exit_factor * self.gamma_in() or dev_s > thr_s:
            return _EV_END, min(self.rest_len + 1, self.w + self._trail_s, cap)
        if long_ok and dev_l > thr_l:
            return _EV_END, min(self.rest_len + 1, self.w_long // 2 + self._trail_l, cap)
        self.rest_len += 1
        rs, g0 = self._rest_sum, self._g0
        k = self.rest_len
        if k > self.mem_n:  # forget: the sum of about the last mem_n samples
            decay = 1.0 - 1.0 / self.mem_n
            rs[0] = rs[0] * decay + (f0 - g0[0])
            rs[1] = rs[1] * decay + (f1 - g0[1])
            rs[2] = rs[2] * decay + (f2 - g0[2])
            kn = float(self.mem_n)
        else:
            rs[0] += f0 - g0[0]
            rs[1] += f1 - g0[1]
            rs[2] += f2 - g0[2]
            kn = k + self.prior_n
        g[0] = g0[0] + rs[0] / kn
        g[1] = g0[1] + rs[1] / kn
        g[2] = g0[2] + rs[2] / kn
        self._trail_s = self._trail_s + 1 if dev_s > thr_s / 3 else 0
        self._trail_l = self._trail_l + 1 if dev_l > thr_l / 3 else 0
        self._hist[self._bin(stat)] += 1.0
        self._stat_n += 1
        if k > self.w_long:
            self._ds_sum += dev_s * dev_s
            self._ds_n += 1
            if long_ok:
                self._dl_sum += dev_l * dev_l
                self._dl_n += 1
        return _EV_NONE, 0

    def _bin(self, stat: float) -> int:
        x = log2((stat if stat > 1e-30 else 1e-30) / self.level0)
        i = int((x - _LEVEL_LO) * _LEVEL_BINS / _LEVEL_SPAN)
        return _LEVEL_BINS - 1 if i > _LEVEL_BINS - 1 else (0 if i < 0 else i)

    def _median_stat(self) -> float:
        half = self._stat_n / 2.0
        seen = 0.0
        for i in range(_LEVEL_BINS):
            seen += self._hist[i]
            if seen >= half:
                return self.level0 * float(2.0 ** (_LEVEL_LO + (i + 0.5) * _LEVEL_SPAN / _LEVEL_BINS))
        return self.level0

    def accept(self, run: int, prior_n: float = 0.0) -> None:
        """At rest over the last `run` samples; its gravity is their mean, or with `prior_n` > 0
        (the first rest after a start in motion) that mean and the start's gravity counted as
        `prior_n` samples (the calibration's own)."""
        if run > self.filled:
            run = self.filled
        if run < 1:
            run = 1
        s = self._sum_last(run)
        self.at_rest = True
        self.rest_len = run
        self._rest_sum = s
        self.prior_n = prior_n
        g0 = self._g0
        for i in range(3):
            self.grav[i] = g0[i] + s[i] / (run + prior_n)
        for i in range(_LEVEL_BINS):
            self._hist[i] = 0.0
        self._stat_n = 0
        self._ds_sum = 0.0
        self._ds_n = 0
        self._dl_sum = 0.0
        self._dl_n = 0
        self._trail_s = 0
        self._trail_l = 0
        self._reset_run()

    def end(self, count: int) -> None:
        back = count - 1 if count > 1 else 0
        if back > self.rest_len:
            back = self.rest_len
        if back > self._n - 1:
            back = self._n - 1
        if 0 < back < self.rest_len:
            n, ring = self._n, self._ring
            rs = array("d", self._rest_sum)
            for i in range(2, back + 2):
                j = 3 * ((self._head - i + n) % n)
                rs[0] -= ring[j]
                rs[1] -= ring[j + 1]
                rs[2] -= ring[j + 2]
            k = self.rest_len - back
            kn = k + self.prior_n if self.rest_len <= self.mem_n else float(self.mem_n - back)
            g0 = self._g0
            for i in range(3):
                self.grav[i] = g0[i] + rs[i] / kn
        wt = self.learn_weight
        if self._stat_n >= self.w:
            level = self._median_stat()
            v = (1 - wt) * self.level + wt * level
            if v < self.level0:
                v = self.level0
            top = self.level0 * self.max_level
            self.level = top if top < v else v
            gr = self.grav
            gn = sqrt(gr[0] ** 2 + gr[1] ** 2 + gr[2] ** 2)
            self.g = (1 - wt) * self.g + wt * gn
        if self._ds_n >= self.w:
            rms = sqrt(self._ds_sum / self._ds_n / 3)
            floor = sqrt(self.sigma2 / self.w)
            self.sd_short = _clamp((1 - wt) * self.sd_short + wt * rms, floor, self.max_spread * floor)
        if self._dl_n >= self.w:
            rms = sqrt(self._dl_sum / self._dl_n / 3)
            floor = sqrt(self.sigma2 / self.w_long)
            self.sd_long = _clamp((1 - wt) * self.sd_long + wt * rms, floor, self.max_spread * floor)
        self.at_rest = False
        self._reset_run()
        self.rest_len = 0
        self.prior_n = 0.0


def _clamp(v: float, lo: float, hi: float) -> float:
    """min(hi, max(lo, v)), as zupt.py writes it."""
    if v < lo:
        v = lo
    return hi if hi < v else v


class _Pass:
    """One accepted rest's smoothing: both filters' re-run steps (STEP_DOUBLES each, the sample's
    t, seq and publishable flag in the estimate filter's), smoothed backwards in slices, then
    out oldest first once the rest can no longer be retracted (`final`)."""

    def __init__(self, kb: Any, pb: Any, n: int, first: int, seg_start: int, j0: int) -> None:
        self.kb = kb
        self.pb = pb
        self.n = n
        self.first = first
        self.seg_start = seg_start
        self.j0 = j0
        self.k = n - 2  # the next step of the backward pass; < 0: estimates go out
        self.e = 0  # the next estimate out
        self.final = False


def _room(n: int) -> Any:
    """Room for n doubles: where compiled, not zeroed (np.empty: a long segment's re-run steps
    are mapped page by page as the slices write them, not zeroed in the accepting call), zeros
    where interpreted (the reads of unwritten room would then differ, and test_kernel see it)."""
    if cython.compiled:
        return np.empty(n)
    return _zeros(n)


def _save_pair(kf: Filter, pub: Filter, buf: Any, o: int) -> None:
    """Both filters' x and P into a State at offset o."""
    _copy(buf, o, kf.x, 0, 9)
    _copy(buf, o + 9, kf.p, 0, 27)
    _copy(buf, o + 36, pub.x, 0, 9)
    _copy(buf, o + 45, pub.p, 0, 27)


def _load_pair(kf: Filter, pub: Filter, buf: Any, o: int) -> None:
    _copy(kf.x, 0, buf, o, 9)
    _copy(kf.p, 0, buf, o + 9, 27)
    _copy(pub.x, 0, buf, o + 36, 9)
    _copy(pub.p, 0, buf, o + 45, 27)


def _filter_pair(kf: Filter, pub: Filter, period_s: float, r: Any, zr: float, a0: float, a1: float, a2: float,
                 zupt: bool) -> None:  # fmt: skip
    """One sample through both filters: predict, the acceleration, and at rest a ZUPT; the
    published filter takes each measurement with the estimate filter's gain (`_kf_update_with`),
    so its P is the error covariance of the estimate that goes out."""
    kf.predict(period_s)
    pub.predict(period_s)
    _kf_update_with(pub.x, pub.p, kf.p, 2, a0, a1, a2, r[0], r[1], r[2])
    kf.update(2, a0, a1, a2, r[0], r[1], r[2])
    if zupt:
        _kf_update_with(pub.x, pub.p, kf.p, 1, 0.0, 0.0, 0.0, zr, zr, zr)
        kf.update(1, 0.0, 0.0, 0.0, zr, zr, zr)


#: what the live path did to its filters while a re-run caught up, one entry per operation, for
#: the re-run to do in turn: the filter input (3), flags (_Q_*), t, seq, the sample
_QS = 7
_Q_PUSH = 1  # the state went to the END rewind's ring
_Q_INPUT = 2  # the sample was filtered (a gap's fill and a real sample alike)
_Q_ZUPT = 4  # ...with a ZUPT
_Q_TAGGED = 8  # its causal estimate goes out once the re-run has reached it
_Q_STATIONARY = 16


class _Rerun:
    """An accepted rest's re-run of its segment, on a copy of both filters, in slices
    (Tracker._rerun_advance): the segment's moving samples with gravity interpolated from the
    last rest's to this one's, the interpolation's error into P, the rest's samples with ZUPTs,
    then the samples the live path took since (`q`, the same filter inputs), until the copy has
    caught up and becomes the live pair. The same operations in the same order as the one call
    that did it all: the state it switches to is the same, bit for bit."""

    def __init__(self, kf: Filter, pub: Filter, seg_start: int, j0: int, end: int, moving: int) -> None:
        self.kf = kf
        self.pub = pub
        self.j = seg_start  # the next sample of the segment to re-run
        self.seg_start = seg_start
        self.j0 = j0  # the rest's first sample
        self.end = end  # the accepting sample
        self.moving = moving
        self.g_from = _zeros(3)
        self.g_to = _zeros(3)
        self.g_new = _zeros(3)
        self.path = _zeros(0)
        self.inflated = False
        self.keep = False  # the steps are kept for the smoothed pass (kb, pb)
        self.kb = _zeros(0)
        self.pb = _zeros(0)
        self.s = 0  # the next step of kb and pb
        self.first = 0  # the sample of step 0
        self.base = 0  # the oldest sample held at the acceptance: steps before it carry none
        self.q = _zeros(8 * _QS)
        self.qcap = 8
        self.nq = 0
        self.iq = 0  # the next entry of q to replay
        self.q_k = -1  # the sample of q's last entry

    def left(self) -> int:
        """Steps still to run (filter steps and queued entries)."""
        return self.end + 1 - self.j + self.nq - self.iq

    def put(self, k: int, flags: int, a0: float, a1: float, a2: float) -> None:
        if self.nq == self.qcap:
            grown = _zeros(2 * self.qcap * _QS)
            _copy(grown, 0, self.q, 0, self.nq * _QS)
            self.q = grown
            self.qcap = 2 * self.qcap
        o = self.nq * _QS
        q = self.q
        q[o] = a0
        q[o + 1] = a1
        q[o + 2] = a2
        q[o + 3] = float(flags)
        q[o + 4] = 0.0
        q[o + 5] = 0.0
        q[o + 6] = float(k)
        self.nq += 1
        self.q_k = k


class _Branch:
    """The competing explanation of an accepted rest: the board was moving. The segment's
    state as the acceptance found it (its filters, start, anchor, gravity, speeds), filtered on
    as motion with each later sample (`Tracker._alt_step`) until ZuptConfig.revise_s has passed or a later
    decision settles it (`Tracker._candidate`)."""

    def __init__(self, kf: Filter, pub: Filter, seg_start: int, seg_state: Any, seg_anchor: Any, has_anchor: bool,
                 g_seg: Any, brisk: bool, vel_unknown: bool, speeds: Any, born: int) -> None:  # fmt: skip
        self.kf = kf
        self.pub = pub
        self.seg_start = seg_start
        self.seg_state = seg_state
        self.seg_anchor = seg_anchor
        self.has_anchor = has_anchor
        self.g_seg = g_seg
        self.brisk = brisk
        self.vel_unknown = vel_unknown
        self.speeds = speeds
        self.path = _zeros(0)
        self.born = born  # the accepting sample
        self.held: Any = None  # the rest's smoothed pass, held until the branch is settled


class Tracker:
    """zupt.ZuptTracker on this module's filters (its docstring is the theory): the detector,
    the gate, re-levelling, ZUPTs, END's rewind, retraction and the segment smoother, over the
    raw specific force it holds (gravity included: a re-run applies the gravity it decides).

    `step` returns Estimates directly: the causal one of the sample (when it carries a tag: a
    gap's fill does not), and the smoothed pass of an accepted rest once it can no longer be
    retracted, `smooth_steps` backward steps (of both filters) or estimates a call (`_Pass`).

    An accepted rest re-runs its segment on a copy of the filters (`_Rerun`), at least
    `rerun_steps` steps a call and enough to have caught up before the rest can no longer be
    retracted (`_rerun_budget`); meanwhile the live filters stand where the acceptance found them
    and the causal estimates of the samples since wait, to go out as the copy reaches each one
    (docs/decisions/bounded-rerun.md)."""

    def __init__(self, *, node: int, period_s: float, noise_var: Sequence[float], gravity: Sequence[float], qc: float,
                 cfg: ZuptConfig, pos_var: float, accel_var: Sequence[float], history_steps: int, smoothing: bool,
                 smooth_steps: int = 1 << 62, rerun_steps: int = 1 << 62, vel_var: float = 0.0,
                 prior_n: float = 0.0) -> None:  # fmt: skip
        self.node = node
        self.timeline = 0  # the node's timeline id, stamped on every estimate (MotionEstimator sets it)
        self.cfg = cfg
        self.period_s = period_s
        self.smoothing = smoothing
        self.det = Detector(period_s, noise_var, gravity, cfg)
        # the shortest rest whose mean measures gravity to cfg.gravity_resolution_mps2
        white = (float(noise_var[0]) + float(noise_var[1]) + float(noise_var[2])) / 3
        res = cfg.gravity_resolution_mps2
        self.rest_n = self.det.min_run
        if res > 0.0 and white / (res * res) >= self.rest_n:
            self.rest_n = int(white / (res * res)) + 1
        self.r = array("d", [float(noise_var[0]), float(noise_var[1]), float(noise_var[2])])
        self.zupt_r = cfg.zupt_sd_mps**2
        # vel_var > 0: the velocity is unknown (a start that may be in motion): the tracker starts
        # moving with that variance, and its first rest (velocity gate without the cap of
        # `_candidate`, no gravity_resolution wait) takes the start's gravity as prior_n samples
        self.vel_unknown = vel_var > 0.0
        self.prior_n = prior_n
        v0 = vel_var if self.vel_unknown else pos_var
        self.kf = Filter(qc)
        self.kf.at_rest(accel_var, pos_var, v0)
        self.pub = Filter(cfg.qc_std)  # its P is what is published
        self.pub.at_rest(accel_var, pos_var, v0)
        if self.vel_unknown:
            self.det.at_rest = False
            self.det.rest_len = 0
        self.history_steps = max(2, history_steps)
        self.k = -1
        self._fcap = 64
        self._f = _zeros(self._fcap * _FS)
        self._base = 0
        self.g_seg = array("d", [float(gravity[0]), float(gravity[1]), float(gravity[2])])
        self.rest_start = 0
        # END's rewind ring of filter states, grown as a rest goes on: full (ring_len + 1 states of
        # 576 B, 1.15 MB at 1 kHz) only once a rest has lasted that long
        self._sv_max = self.det.ring_len + 1
        self._sv_cap = min(_SV_START, self._sv_max)
        self._saved = _zeros(self._sv_cap * _STATE)
        self._sv_head = 0
        self._sv_len = 0
        self.seg_start = 0
        self.seg_state = _zeros(_STATE)
        self._save(self.seg_state, 0)
        self.seg_anchor = _zeros(_STATE)
        self.has_anchor = False
        self.brisk = False
        self.speeds = array("d")
        # undo: what an acceptance replaced, until it can no longer be retracted
        self.has_undo = False
        self._u_seg_start = 0
        self._u_state = _zeros(_STATE)
        self._u_anchor = _zeros(_STATE)
        self._u_has_anchor = False
        self._u_g = _zeros(3)
        self._u_brisk = False
        self._u_vel_unknown = False
        self.accepted_at = 0
        self.passes: deque[_Pass] = deque()
        self.smooth_steps = smooth_steps
        self.rerun: _Rerun | None = None  # an acceptance's re-run under way
        self.rerun_steps = rerun_steps if rerun_steps > 1 else 1
        self._u_live = _zeros(_STATE)  # the live state the acceptance found: a retraction goes on from it
        self._late: list[Estimate] = []  # a retraction's causal estimates of the samples the re-run held
        self.tilts_deg: list[float] = []
        self.accepted = 0
        self.refused = 0
        self.retracted = 0
        self.revised = 0  # rests taken back at a later candidate (the moving branch won)
        self.truncated = 0
        self._path = _zeros(0)
        self.alt: _Branch | None = None  # the moving branch of the last acceptance, while it lives
        self.revise_n = round(cfg.revise_s / period_s)
        self._sb = _zeros(9)
        self._sc = _zeros(9)
        self._sg = _zeros(9)

    # --- states ----------------------------------------------------------------------------
    def _save(self, buf: Any, o: int) -> None:
        _save_pair(self.kf, self.pub, buf, o)

    def _load(self, buf: Any, o: int) -> None:
        _load_pair(self.kf, self.pub, buf, o)

    def _save_anchor(self) -> None:
        self._save(self.seg_anchor, 0)
        self.has_anchor = True

    def _push_saved(self) -> None:
        rr = self.rerun
        if rr is not None:  # the live filters wait for the re-run: it pushes its own state in turn
            rr.put(self.k, _Q_PUSH, 0.0, 0.0, 0.0)
            return
        self._push_state(self.kf, self.pub)

    def _push_state(self, kf: Filter, pub: Filter) -> None:
        cap = self._sv_cap
        if self._sv_len == cap and cap < self._sv_max:
            self._grow_saved()
            cap = self._sv_cap
        elif self._sv_len == cap:
            self._sv_head = (self._sv_head + 1) % cap
            self._sv_len -= 1
        _save_pair(kf, pub, self._saved, ((self._sv_head + self._sv_len) % cap) * _STATE)
        self._sv_len += 1

    def _grow_saved(self) -> None:
        """The rewind ring at twice its size (at most _sv_max), its states in order from 0."""
        cap = self._sv_cap
        grown_cap = min(2 * cap, self._sv_max)
        grown = _zeros(grown_cap * _STATE)
        for i in range(self._sv_len):
            _copy(grown, i * _STATE, self._saved, ((self._sv_head + i) % cap) * _STATE, _STATE)
        self._saved = grown
        self._sv_cap = grown_cap
        self._sv_head = 0

    # --- held samples ----------------------------------------------------------------------
    def _hold(self, f0: float, f1: float, f2: float, t: float, seq: float, tagged: bool) -> None:
        k = self.k
        if k - self._base + 1 > self._fcap:
            cap = 2 * self._fcap
            grown = _zeros(cap * _FS)
            for j in range(self._base, k):
                _copy(grown, (j % cap) * _FS, self._f, (j % self._fcap) * _FS, _FS)
            self._f = grown
            self._fcap = cap
        o = (k % self._fcap) * _FS
        f = self._f
        f[o] = f0
        f[o + 1] = f1
        f[o + 2] = f2
        f[o + 3] = t
        f[o + 4] = seq
        f[o + 5] = 1.0 if tagged else 0.0

    def _fo(self, j: int) -> int:
        return (j % self._fcap) * _FS

    def held(self) -> int:
        return self.k + 1 - self._base

    # --- the filters -----------------------------------------------------------------------
    def _filter(self, a0: float, a1: float, a2: float, zupt: bool) -> None:
        rr = self.rerun
        if rr is not None:  # the live filters wait for the re-run: it takes this sample in turn
            rr.put(self.k, _Q_INPUT | (_Q_ZUPT if zupt else 0), a0, a1, a2)
            return
        _filter_pair(self.kf, self.pub, self.period_s, self.r, self.zupt_r, a0, a1, a2, zupt)

    def _moving_step(self, j: int) -> None:
        f, o, g = self._f, self._fo(j), self.g_seg
        self._filter(f[o] - g[0], f[o + 1] - g[1], f[o + 2] - g[2], False)
        x = self.kf.x
        self.speeds.append(_norm3(x[1], x[4], x[7]))

    def _release(self) -> list[Estimate]:
        """The last acceptance is final: its re-run is done (`settle`: a no-op unless the state is
        needed sooner than its slices planned) and its pass may go out (in slices, `_advance`)."""
        out = self.settle()
        if self.passes:
            if self.alt is not None and self.alt.born == self.accepted_at:
                self.alt.held = self.passes[len(self.passes) - 1]  # final once the branch is settled
            else:
                self.passes[len(self.passes) - 1].final = True
        self.has_undo = False
        return out

    # --- the competing explanation of the last rest ---------------------------------------
    def _alt_drop(self) -> None:
        """The moving branch is settled against: the rest stands, its smoothed pass may go out."""
        b = self.alt
        if b is None:
            return
        if b.held is not None:
            b.held.final = True
        self.alt = None

    def _alt_birth(self, k: int) -> None:
        """The moving branch of the rest accepted at k: the segment as it was (the undo) and the
        live state the acceptance found, filtered on as motion from the next sample."""
        kf = Filter(self.kf.qc)
        pub = Filter(self.pub.qc)
        _load_pair(kf, pub, self._u_live, 0)
        state = _zeros(_STATE)
        _copy(state, 0, self._u_state, 0, _STATE)
        anchor = _zeros(_STATE)
        _copy(anchor, 0, self._u_anchor, 0, _STATE)
        g = _zeros(3)
        _copy(g, 0, self._u_g, 0, 3)
        self.alt = _Branch(kf, pub, self._u_seg_start, state, anchor, self._u_has_anchor, g, self._u_brisk,
                           self._u_vel_unknown, array("d", self.speeds), k)  # fmt: skip

    def _alt_step(self, k: int) -> None:
        b = self.alt
        if b is None:
            return
        if k - b.born > self.revise_n or k + 1 - b.seg_start >= self.history_steps:
            self._alt_drop()
            return
        f, o, g = self._f, self._fo(k), b.g_seg
        a0 = f[o] - g[0]
        a1 = f[o + 1] - g[1]
        a2 = f[o + 2] - g[2]
        _filter_pair(b.kf, b.pub, self.period_s, self.r, self.zupt_r, a0, a1, a2, False)
        x = b.kf.x
        b.speeds.append(_norm3(x[1], x[4], x[7]))
        if not b.brisk:
            b.brisk = _norm3(a0, a1, a2) > self.cfg.brisk_mps2

    def _swap(self, b: _Branch) -> None:
        """Exchange the live segment's state with the branch's (to judge a candidate in it)."""
        self.kf, b.kf = b.kf, self.kf
        self.pub, b.pub = b.pub, self.pub
        self.seg_start, b.seg_start = b.seg_start, self.seg_start
        self.seg_state, b.seg_state = b.seg_state, self.seg_state
        self.seg_anchor, b.seg_anchor = b.seg_anchor, self.seg_anchor
        self.has_anchor, b.has_anchor = b.has_anchor, self.has_anchor
        self.g_seg, b.g_seg = b.g_seg, self.g_seg
        self.brisk, b.brisk = b.brisk, self.brisk
        self.vel_unknown, b.vel_unknown = b.vel_unknown, self.vel_unknown
        self.speeds, b.speeds = b.speeds, self.speeds
        self._path, b.path = b.path, self._path

    def _revise(self, b: _Branch) -> None:
        """The moving branch won (swapped in): the rest it competed with was motion. Its
        smoothed pass is dropped (the next acceptance smooths the whole segment again)."""
        self.alt = None
        if b.held is not None:
            for i in range(len(self.passes)):
                if self.passes[i] is b.held:
                    del self.passes[i]
                    break
        if self.tilts_deg:
            self.tilts_deg.pop()
        self.accepted -= 1
        self.revised += 1
        self._sv_len = 0

    def pending(self) -> int:
        """Smoothed estimates of accepted rests not out yet."""
        n = 0
        for ps in self.passes:
            n += ps.n - ps.e
        return n

    def _advance(self, out: list[Estimate], budget: int) -> None:
        """`budget` steps of the queued passes: backward steps (both filters), then estimates."""
        while budget > 0 and self.passes:
            ps = self.passes[0]
            if ps.k >= 0:
                m = budget if budget < ps.k + 1 else ps.k + 1
                for i in range(ps.k, ps.k - m, -1):
                    _rts_step(ps.kb, i * _SD, (i + 1) * _SD, self._sb, self._sc, self._sg)
                    _rts_step(ps.pb, i * _SD, (i + 1) * _SD, self._sb, self._sc, self._sg)
                ps.k -= m
            elif ps.final:
                m = budget if budget < ps.n - ps.e else ps.n - ps.e
                kb, pb = ps.kb, ps.pb
                for i in range(ps.e, ps.e + m):
                    o = i * _SD
                    if kb[o + _ST] != 0.0:
                        j = ps.first + i
                        kb_t = kb[o + _T]
                        out.append(self._emit(kb, o + _XPOST, pb, o + _PPOST, kb_t, cython.cast(cython.longlong, kb[o + _SEQ]),
                                              _SMOOTHED, not (ps.seg_start <= j < ps.j0)))  # fmt: skip
                ps.e += m
                if ps.e == ps.n:
                    self.passes.popleft()
            else:
                return  # the newest pass waits until its rest is final
            budget -= m

    def rebase(self) -> list[Estimate]:
        self._alt_drop()
        out = self._release()
        self._save_anchor()
        self.seg_start = self.k + 1
        self._save(self.seg_state, 0)
        self.speeds = array("d")
        self._sv_len = 0
        return out

    def drain(self) -> list[Estimate]:
        self._alt_drop()
        out = self._release()
        self._advance(out, 1 << 62)
        return out

    def skip(self, dt: float) -> list[Estimate]:
        out = self.settle()
        self.kf.predict(dt)
        self.pub.predict(dt)
        # across a gap the velocity is unknown again: the next rest's gate takes the predicted
        # variance whole (no start prior: the gravity in use is the last rest's)
        self.vel_unknown = True
        self.prior_n = 0.0
        return out + self.rebase()

    def diverged(self) -> bool:
        return self.kf.diverged() or self.pub.diverged()

    def _emit(self, x: Any, xo: int, p: Any, po: int, t: float, seq: int, kind: str, stationary: bool) -> Estimate:
        v0 = p[po]
        v1 = p[po + 9]
        v2 = p[po + 18]
        return Estimate(self.node, t, seq, kind, (x[xo], x[xo + 3], x[xo + 6]), (x[xo + 1], x[xo + 4], x[xo + 7]),
                        (x[xo + 2], x[xo + 5], x[xo + 8]),
                        (sqrt(v0 if v0 > 0.0 else 0.0), sqrt(v1 if v1 > 0.0 else 0.0), sqrt(v2 if v2 > 0.0 else 0.0)),
                        stationary, self.timeline)  # fmt: skip

    # --- the per-sample path ---------------------------------------------------------------
    def step(self, f0: float, f1: float, f2: float, t: float, seq: int, tagged: bool, out: list[Estimate]) -> None:
        self.k += 1
        k = self.k
        self._hold(f0, f1, f2, t, float(seq), tagged)
        if self.passes:
            self._advance(out, self.smooth_steps)
        if self.has_undo and k - self.accepted_at >= self.det.retract_n:
            out += self._release()  # the rest has lasted: its acceptance is final
        if self.alt is not None:
            self._alt_step(k)
        self._decide(k, f0, f1, f2)
        if self._late:  # a retraction's estimates of the samples its re-run held
            out += self._late
            self._late = []
        if self.rerun is not None:  # this sample's estimate waits for the re-run to reach it
            self._rerun_hold(k, t, seq, tagged, self.det.at_rest)
            self._rerun_advance(out, self._rerun_budget(k))
        elif tagged:
            self_kf = self.kf
            out.append(self._emit(self_kf.x, 0, self.pub.p, 0, t, seq, _FILTERED, self.det.at_rest))
        if self.det.at_rest and not self.has_undo:
            keep_from = k - self.det.ring_len
        else:
            if k + 1 - self.seg_start >= self.history_steps:
                self.truncated += 1
                out += self.rebase()
            keep_from = self.seg_start
        b = self.alt
        if b is not None and b.seg_start < keep_from:
            keep_from = b.seg_start
        if keep_from > self._base:
            self._base = keep_from

    def _decide(self, k: int, f0: float, f1: float, f2: float) -> None:
        det = self.det
        event, count = det.update(f0, f1, f2)
        if det.at_rest:
            if event == _EV_END and self.has_undo:
                self._retract(k, count)
                return
            if event == _EV_END:
                back = count - 1
                if back > self._sv_len:
                    back = self._sv_len
                first_moving = k - back
                if back > 0:
                    self._load(self._saved, ((self._sv_head + self._sv_len - back) % self._sv_cap) * _STATE)
                det.end(back + 1)
                _copy(self.g_seg, 0, det.grav, 0, 3)
                self._save_anchor()
                self.seg_start = first_moving
                self._save(self.seg_state, 0)
                self.speeds = array("d")
                for j in range(first_moving, k + 1):
                    self._moving_step(j)
                self._sv_len = 0
                self.brisk = False
                return
            self._push_saved()
            g = det.grav
            self._filter(f0 - g[0], f1 - g[1], f2 - g[2], True)
            return
        self._moving_step(k)
        g = self.g_seg
        if not self.brisk:
            self.brisk = _norm3(f0 - g[0], f1 - g[1], f2 - g[2]) > self.cfg.brisk_mps2
        if event == _EV_CANDIDATE:
            self._candidate(k, count)

    def _retract(self, k: int, count: int) -> None:
        """A "rest" that ended at once (two SHOE windows after its acceptance) was motion:
        take it back whole (filter, gravity, segment) and re-run from where it began; its
        smoothed pass is dropped."""
        det = self.det
        self.has_undo = False
        self.alt = None  # the retraction is the moving branch's explanation
        if self.passes and not self.passes[len(self.passes) - 1].final:
            self.passes.pop()  # its smoothed pass is dropped
        det.end(count)
        _copy(det.grav, 0, self._u_g, 0, 3)
        if self.tilts_deg:
            self.tilts_deg.pop()
        self.accepted -= 1
        self.retracted += 1
        self.seg_start = self._u_seg_start
        _copy(self.seg_state, 0, self._u_state, 0, _STATE)
        _copy(self.seg_anchor, 0, self._u_anchor, 0, _STATE)
        self.has_anchor = self._u_has_anchor
        _copy(self.g_seg, 0, self._u_g, 0, 3)
        self.brisk = self._u_brisk
        self.vel_unknown = self._u_vel_unknown
        self._rerun_retract(k)
        self._sv_len = 0

    def _gate(self, v_var: Any, dg0: float, dg1: float, dg2: float, seg_s: float, share_s: float) -> float:
        """zupt.gate_distance: Mahalanobis distance^2 of a zero velocity from the filter's
        velocity once re-levelled by dg over the segment."""
        cfg = self.cfg
        x = self.kf.x
        total = 0.0
        for a in range(3):
            dg = dg0 if a == 0 else (dg1 if a == 1 else dg2)
            v = x[3 * a + 1] - dg * share_s
            model = abs(dg) * (cfg.relevel_model * seg_s + cfg.relevel_lag_s)
            var = v_var[a] + cfg.gate_floor_mps**2 + cfg.zupt_sd_mps**2 + model**2 + (cfg.gravity_sd_mps2 * seg_s) ** 2
            total += v**2 / var
        return total

    def _candidate(self, k: int, count: int) -> None:
        """The decision on a candidate, by the tables above: the live branch's verdict, and while
        the moving branch of the last rest lives, that branch's where the live one refuses or
        accepts only against the gate."""
        v = self._verdict(k, count)
        b = self.alt
        if b is not None and _YIELDS[v[0]]:
            self._swap(b)
            va = self._verdict(k, count)
            if _WINS[va[0]]:
                self._revise(b)
                v = va
            else:
                self._swap(b)
        if v[0] == _V_REFUSE:
            self.refused += 1
            return
        if _ACCEPTS[v[0]]:
            self._accept(k, v[1], v[2], v[3], v[4], v[5], v[6], v[7], v[8], v[0])

    def _verdict(self, k: int, count: int) -> tuple[int, int, int, bool, bool, float, float, bool, int]:
        """(verdict, then _accept's arguments) for the live segment's state."""
        det, kf, cfg, period_s = self.det, self.kf, self.cfg, self.period_s
        seg_start = self.seg_start
        g_seg = self.g_seg
        if count < self.rest_n and not self.vel_unknown:
            return _V_WAIT, 0, 0, False, False, 0.0, 0.0, False, 0  # (a first rest: any is better than none)
        lost = (k - seg_start) * period_s > cfg.recover_s and count * period_s >= cfg.recover_run_s
        full_count = count
        if lost:
            count = count if count < det.filled else det.filled
        else:
            count = count if count < self.rest_n else self.rest_n
        if count > k + 1 - seg_start:
            count = k + 1 - seg_start
        j0 = k - count + 1
        m = _zeros(3)
        det.window_mean(count, m)
        dg0 = m[0] - g_seg[0]
        dg1 = m[1] - g_seg[1]
        dg2 = m[2] - g_seg[2]
        seg_len = j0 - seg_start if j0 - seg_start > 1 else 1
        moving = j0 - seg_start
        total = k + 1 - seg_start
        # the re-levelling weights: the share of the segment's path behind each moving sample
        if len(self._path) < moving:
            self._path = _zeros(2 * moving)
        path = self._path
        speeds = self.speeds
        acc = 0.0
        for i in range(moving):
            acc += speeds[i]
            path[i] = acc
        if moving > 0:
            last = path[moving - 1]
            for i in range(moving):
                path[i] = path[i] / last if last > 0 else (i + 1.0) / moving
        share = 0.0
        for i in range(moving):
            share += path[i]
        share += total - moving
        share_s = share * period_s
        v_var = _zeros(3)
        n_seg = k - seg_start + 1
        for a in range(3):
            pv = kf.p[9 * a + 4]
            rv = self.r[a] * period_s * n_seg * period_s
            v_var[a] = pv if pv <= rv or self.vel_unknown else rv
        seg_s = seg_len * period_s
        d2_tilt = self._gate(v_var, dg0, dg1, dg2, seg_s, share_s)
        d2_level = self._gate(v_var, 0.0, 0.0, 0.0, seg_s, 0.0)
        tilt_deg = cfg.tilt_rate_dps * seg_s
        if cfg.max_tilt_deg < tilt_deg:
            tilt_deg = cfg.max_tilt_deg
        tilt_max = det.long_threshold()
        if self.brisk:
            t2 = sin(tilt_deg * _DEG) * det.g
            if t2 > tilt_max:
                tilt_max = t2
        dg_norm = _norm3(dg0, dg1, dg2)
        tilt_ok = self.brisk and dg_norm <= tilt_max and d2_tilt <= cfg.gate_chi2
        level_ok = d2_level <= cfg.gate_chi2 and dg_norm <= tilt_max
        still = full_count * period_s >= cfg.still_s and det.run_still(full_count, cfg.still_sd)
        lost = lost or (still and dg_norm <= tilt_max)
        if not cfg.gate:
            verdict = _V_UNGATED
        elif self.vel_unknown:
            verdict = _V_FIRST if lost or tilt_ok or level_ok else _V_REFUSE
        elif tilt_ok and not (level_ok and d2_level <= d2_tilt):
            verdict = _V_TILT
        elif level_ok:
            verdict = _V_LEVEL
        elif lost:
            verdict = _V_OVERRIDE
        else:
            verdict = _V_REFUSE
        return verdict, j0, count, tilt_ok, level_ok, d2_tilt, d2_level, lost, moving

    def _accept(self, k: int, j0: int, count: int, tilt_ok: bool, level_ok: bool, d2_tilt: float, d2_level: float,
                lost: bool, moving: int, verdict: int) -> None:  # fmt: skip
        """Re-run the segment with gravity interpolated from the last rest's to this one's,
        the rest from j0 with ZUPTs (in slices: `_rerun_start`); smooth the segment (published
        once final)."""
        det, cfg = self.det, self.cfg
        self._alt_drop()  # a new decision: the last rest stands
        seg_start = self.seg_start
        g_seg = self.g_seg
        self.has_undo = True
        self._u_seg_start = seg_start
        _copy(self._u_state, 0, self.seg_state, 0, _STATE)
        _copy(self._u_anchor, 0, self.seg_anchor, 0, _STATE)
        self._u_has_anchor = self.has_anchor
        _copy(self._u_g, 0, g_seg, 0, 3)
        self._u_brisk = self.brisk
        self._u_vel_unknown = self.vel_unknown
        self.accepted_at = k
        det.accept(count, self.prior_n if self.vel_unknown else 0.0)
        self.vel_unknown = False
        g_new = array("d", det.grav)
        relevel = tilt_ok and not (level_ok and d2_level <= d2_tilt)
        g_to = g_new if relevel or lost or not cfg.gate else array("d", g_seg)
        dot = g_new[0] * g_seg[0] + g_new[1] * g_seg[1] + g_new[2] * g_seg[2]
        cos_tilt = dot / (_norm3(g_new[0], g_new[1], g_new[2]) * _norm3(g_seg[0], g_seg[1], g_seg[2]))
        self.tilts_deg.append(acos(cos_tilt if cos_tilt < 1.0 else 1.0) * _RAD)
        if len(self.tilts_deg) > 8:
            del self.tilts_deg[0]
        self.accepted += 1
        self._rerun_start(j0, k, moving, g_to, g_new)
        self.rest_start = j0
        _copy(self.g_seg, 0, g_new, 0, 3)
        if _KEEP_MOVING[verdict]:
            self._alt_birth(k)

    # --- an acceptance's re-run, in slices -------------------------------------------------
    def settle(self) -> list[Estimate]:
        """Finish a re-run under way now, where the state is needed before its slices would have
        caught up (a fix, a state read or set from outside, a gap predicted across, a truncation,
        the end of the input): the causal estimates it held."""
        out: list[Estimate] = []
        if self.rerun is not None:
            self._rerun_advance(out, 1 << 62)
        return out

    def _rerun_start(self, j0: int, k: int, moving: int, g_to: Any, g_new: Any) -> None:
        """The accepted rest's re-run (`_Rerun`) from the segment's start state; the live filters
        keep the state the acceptance found (a retraction goes on from it: `_u_live`)."""
        self._save(self._u_live, 0)
        seg_start = self.seg_start
        rr = _Rerun(Filter(self.kf.qc), Filter(self.pub.qc), seg_start, j0, k, moving)
        _load_pair(rr.kf, rr.pub, self.seg_state, 0)
        _copy(rr.g_from, 0, self.g_seg, 0, 3)
        _copy(rr.g_to, 0, g_to, 0, 3)
        _copy(rr.g_new, 0, g_new, 0, 3)
        rr.path = self._path
        rr.base = self._base
        rr.first = seg_start - (1 if self.has_anchor else 0)
        rr.keep = self.smoothing
        if rr.keep:
            n_steps = (1 if self.has_anchor else 0) + moving + 1
            rr.kb = _room(n_steps * _SD)  # exactly the segment: MOTION_STEP_BYTES counts it
            rr.pb = _room(n_steps * _SD)
            if self.has_anchor:
                kb, pb = rr.kb, rr.pb
                for i in range(_SD):
                    kb[i] = 0.0
                    pb[i] = 0.0
                _copy(kb, _XPOST, self.seg_anchor, 0, 9)
                _copy(kb, _PPOST, self.seg_anchor, 9, 27)
                _copy(pb, _XPOST, self.seg_anchor, 36, 9)
                _copy(pb, _PPOST, self.seg_anchor, 45, 27)
                self._rerun_mark(rr, 0)  # now: the sample before the segment may be let go next
                rr.s = 1
        self._sv_len = 0
        self.rerun = rr

    def _rerun_mark(self, rr: _Rerun, i: int) -> None:
        """Step i's sample: published (not a gap's fill, held at the acceptance), t, seq."""
        j = rr.first + i
        o = i * _SD
        kb = rr.kb
        kb[o + _ST] = 0.0
        kb[o + _T] = 0.0
        kb[o + _SEQ] = 0.0
        if j >= 0 and j >= rr.base:
            f = self._f
            q = self._fo(j)
            kb[o + _ST] = f[q + 5]
            kb[o + _T] = f[q + 3]
            kb[o + _SEQ] = f[q + 4]

    def _rerun_hold(self, k: int, t: float, seq: int, tagged: bool, stationary: bool) -> None:
        """Sample k's causal estimate waits for the re-run (its last entry, or one of its own for
        the accepting sample, which the segment's re-run filters)."""
        if not tagged:
            return
        rr = self.rerun
        if rr is None:
            return
        if rr.nq == 0 or rr.q_k != k:
            rr.put(k, 0, 0.0, 0.0, 0.0)
        q = rr.q
        o = (rr.nq - 1) * _QS
        flags = cython.cast(cython.longlong, q[o + 3])
        q[o + 3] = float(flags | _Q_TAGGED | (_Q_STATIONARY if stationary else 0))
        q[o + 4] = t
        q[o + 5] = float(seq)

    def _rerun_budget(self, k: int) -> int:
        """Steps for this call: at least rerun_steps, and enough that the re-run has caught up by
        the last call before the rest is final (the END of a final rest needs the true state)."""
        rr = self.rerun
        if rr is None:
            return 0
        left = rr.left()
        calls = self.accepted_at + self.det.retract_n - k  # this one included
        if calls <= 1:
            return left
        share = (left + calls - 1) // calls
        return share if share > self.rerun_steps else self.rerun_steps

    def _rerun_advance(self, out: list[Estimate], budget: int) -> None:
        """`budget` steps of the re-run; once it has caught up, its filters are the live ones."""
        rr = self.rerun
        if rr is None:
            return
        kf, pub, period_s, r, zr = rr.kf, rr.pub, self.period_s, self.r, self.zupt_r
        g_seg, g_to, path, seg_start, f = rr.g_from, rr.g_to, rr.path, rr.seg_start, self._f
        while budget > 0 and rr.j < rr.j0:  # the moving samples, gravity interpolated along the path
            j = rr.j
            w = path[j - seg_start]
            o = self._fo(j)
            _filter_pair(kf, pub, period_s, r, zr, f[o] - (g_seg[0] + w * (g_to[0] - g_seg[0])),
                         f[o + 1] - (g_seg[1] + w * (g_to[1] - g_seg[1])), f[o + 2] - (g_seg[2] + w * (g_to[2] - g_seg[2])),
                         False)  # fmt: skip
            if rr.keep:
                kf.record(rr.kb, rr.s * _SD)
                pub.record(rr.pb, rr.s * _SD)
                self._rerun_mark(rr, rr.s)
                rr.s += 1
            rr.j += 1
            budget -= 1
        if rr.j == rr.j0 and not rr.inflated:
            # the interpolation's own error, into the position covariance (honest std after a tilt)
            cfg = self.cfg
            seg_len = rr.moving if rr.moving > 1 else 1
            seg_s = seg_len * period_s
            u = self.seg_state
            for a in range(3):
                e = (abs(g_to[a] - g_seg[a]) * (cfg.relevel_model * seg_s + cfg.relevel_lag_s) * seg_s / 2) ** 2
                kf.p[9 * a] += e
                corr = (cfg.correction_share * abs(kf.x[3 * a + 1]) * seg_s) ** 2
                pub.p[9 * a] += e + corr
                pub.p[9 * a] += (cfg.scale_sd * (kf.x[3 * a] - u[3 * a])) ** 2
            rr.inflated = True
        g = rr.g_new
        while budget > 0 and rr.inflated and rr.j <= rr.end:  # the rest, with ZUPTs
            j = rr.j
            self._push_state(kf, pub)
            o = self._fo(j)
            _filter_pair(kf, pub, period_s, r, zr, f[o] - g[0], f[o + 1] - g[1], f[o + 2] - g[2], True)
            if j == rr.j0 and rr.keep:
                kf.record(rr.kb, rr.s * _SD)
                pub.record(rr.pb, rr.s * _SD)
                self._rerun_mark(rr, rr.s)
                rr.s += 1
                if rr.s > 1:
                    self.passes.append(_Pass(rr.kb, rr.pb, rr.s, rr.first, seg_start, rr.j0))
            rr.j += 1
            budget -= 1
        while budget > 0 and rr.j > rr.end and rr.iq < rr.nq:  # what the live path took since
            q = rr.q
            o = rr.iq * _QS
            flags = cython.cast(cython.longlong, q[o + 3])
            if flags & _Q_PUSH:
                self._push_state(kf, pub)
            if flags & _Q_INPUT:
                _filter_pair(kf, pub, period_s, r, zr, q[o], q[o + 1], q[o + 2], (flags & _Q_ZUPT) != 0)
            if flags & _Q_TAGGED:
                out.append(self._emit(kf.x, 0, pub.p, 0, q[o + 4], cython.cast(cython.longlong, q[o + 5]), _FILTERED,
                                      (flags & _Q_STATIONARY) != 0))  # fmt: skip
            rr.iq += 1
            budget -= 1
        if rr.j > rr.end and rr.iq == rr.nq:  # caught up: the copy is the live pair
            self.kf = kf
            self.pub = pub
            self.rerun = None

    def _rerun_retract(self, k: int) -> None:
        """A retraction's re-run: the segment as motion, to sample k. To the acceptance that is
        the live state the acceptance found (the same steps from the same start state), so it goes
        on from there, bit for bit the re-run from the segment's start (its speeds are those held).
        A re-run under way is dropped; the causal estimates it still held go out from this one,
        each with the flag it had (`_late`)."""
        rr = self.rerun
        self.rerun = None
        self._load(self._u_live, 0)
        i = rr.iq if rr is not None else 0
        n = rr.nq if rr is not None else 0
        for j in range(self.accepted_at, k + 1):
            if j > self.accepted_at:
                self._moving_step(j)
            while rr is not None and i < n and rr.q[i * _QS + 6] <= j:
                q = rr.q
                o = i * _QS
                flags = cython.cast(cython.longlong, q[o + 3])
                if flags & _Q_TAGGED:
                    self._late.append(self._emit(self.kf.x, 0, self.pub.p, 0, q[o + 4],
                                                 cython.cast(cython.longlong, q[o + 5]), _FILTERED,
                                                 (flags & _Q_STATIONARY) != 0))  # fmt: skip
                i += 1


class MotionEstimator:
    """One raw-mode node's estimator with the rest policy (Tracker): the same methods as
    Estimator, so node.py drives either (protocol: NodeEstimator in node.py).

    What differs from Estimator, by design (docs/decisions/one-estimator.md, "One module for raw nodes"): no bias
    learner (each rest re-levels: its mean specific force is the gravity subtracted next, which
    takes a bias out with the tilt); a smoothed pass goes out once its rest can no longer be
    retracted, and a later pass may cover a sample again (it then supersedes); a fix or a state
    set from outside re-bases the segment; a gap is filled with the last sample for up to
    GAP_FILL_S and predicted across beyond."""

    def __init__(self, params: FilterParams, *, node: int, counters: Counters,
                 bias: Sequence[float] = (0.0, 0.0, 0.0), bias_var: Sequence[float] = (0.0, 0.0, 0.0)) -> None:  # fmt: skip
        del bias  # re-levelling at each rest takes the bias out
        # the calibration's gravity, as samples of a rest (bias_var = its noise / its samples;
        # none: given, exact): the first rest after a start in motion weighs it so
        bv = float(bias_var[0]) + float(bias_var[1]) + float(bias_var[2])
        self._prior_n = _PRIOR_EXACT
        if bv > 0.0:
            self._prior_n = (float(params.r[0]) + float(params.r[1]) + float(params.r[2])) / bv
        self.node = node
        self._timeline = 0
        self.counters = counters
        self._held: list[Estimate] = []  # a pass that a restart ended, out with the next sample
        self.tracker: Tracker | None = None
        self.report_changed = False
        self._m = _zeros(9)
        self._zero = _zeros(3)
        self._cpg = _zeros(3)
        self.configure(params)

    @property
    def timeline(self) -> int:
        """The node's timeline id, stamped on every estimate (node.py sets it; the tracker stamps)."""
        return self._timeline

    @timeline.setter
    def timeline(self, value: int) -> None:
        self._timeline = value
        if self.tracker is not None:
            self.tracker.timeline = value

    def configure(self, params: FilterParams) -> None:
        """Take `params`: a new filter at the origin with zero variance, at rest (`restart` and
        `set_state` say otherwise); a pass under way is kept."""
        if params.oversample < 1 or params.history_steps < 2:
            raise ValueError("oversample must be >= 1 and history_steps >= 2")
        if params.g_per_count is not None and len(params.g_per_count) != 9:
            raise ValueError("g_per_count needs 9 values")
        if params.policy is None:
            raise ValueError("MotionEstimator needs params.policy (a ZuptConfig)")
        self._cfg: ZuptConfig = params.policy
        self.params = params
        self._has_m = params.g_per_count is not None
        if params.g_per_count is not None:
            for i in range(9):
                self._m[i] = params.g_per_count[i]
        for i in range(3):
            self._zero[i] = params.zero[i]
            self._cpg[i] = params.counts_per_g[i]
        self._oversample = params.oversample
        self._period_s = params.period_s
        self._start(0.0, params.r, True)

    def _start(self, pos_var: float, accel_var: Sequence[float], keep_state: bool, vel_var: float = 0.0) -> None:
        """A new tracker for new params or after a divergence. What the old one learned goes on:
        the gravity in use (re-levelled at the last rest), the learned rest level, the counts of
        the report, and with `keep_state` (a retime: node.py sets the state next) both filters'."""
        p = self.params
        old = self.tracker
        gravity = array("d", [p.gravity[0] * _G0, p.gravity[1] * _G0, p.gravity[2] * _G0])
        if old is not None:
            self._held += old.drain()
            gravity = array("d", old.det.grav if old.det.at_rest else old.g_seg)
        tr = Tracker(node=self.node, period_s=p.period_s, noise_var=p.r, gravity=gravity, qc=p.qc, cfg=self._cfg,
                     pos_var=pos_var, accel_var=accel_var, history_steps=p.history_steps,
                     smoothing=p.smoothing, smooth_steps=p.smooth_steps, rerun_steps=p.rerun_steps,
                     vel_var=vel_var, prior_n=self._prior_n)  # fmt: skip
        if old is not None:
            tr.det.level = old.det.level
            tr.det.g = old.det.g
            tr.accepted = old.accepted
            tr.refused = old.refused
            tr.retracted = old.retracted
            tr.tilts_deg = list(old.tilts_deg)
            if keep_state:
                buf = _zeros(_STATE)
                old._save(buf, 0)  # noqa: SLF001  this module's own class
                tr._load(buf, 0)  # noqa: SLF001
                tr._save(tr.seg_state, 0)  # noqa: SLF001
        tr.timeline = self._timeline
        self.tracker = tr
        self._have_prev = False
        self._k_prev = 0
        self._have_last = False
        self._last = _zeros(3)
        self._truncated_seen = 0
        self._reported_a = tr.accepted
        self._reported_r = tr.retracted
        self.report_changed = False

    def restart(self, pos_var: float, accel_var: Sequence[float] | np.ndarray, vel_var: float | None = None) -> None:
        """A fresh filter at the origin (position variance `pos_var`). With `vel_var` > 0 its
        velocity is unknown (a start, or a restart, that may be in motion: node.py then runs it
        from the first sample it held): it starts moving, and its first rest settles the velocity;
        else it starts in the start-up calibration's rest."""
        vv = 0.0 if vel_var is None else float(vel_var)
        self._start(float(pos_var), [float(accel_var[0]), float(accel_var[1]), float(accel_var[2])], False, vv)

    def _tr(self) -> Tracker:
        tr = self.tracker
        if tr is None:  # configure made one
            raise RuntimeError("MotionEstimator without a tracker")
        return tr

    # --- per sample ------------------------------------------------------------------------
    def step_raw(self, k: int, seq: int, t: float, sx: float, sy: float, sz: float) -> list[Estimate] | None:
        """One RAW_SAMPLE (as Estimator.step_raw): its estimates, or None when the filter
        diverged. The detector counts samples, so a gap of the timeline (k jumps) is filled with
        the last specific force held, unpublished, for up to GAP_FILL_S; across the rest of a
        longer gap both filters predict (Tracker.skip), so the std grows with it."""
        out: list[Estimate] = []
        if self._raw(k, seq, float(t), sx, sy, sz, out):  # (a float: a numpy time reaches no estimate)
            return out
        return None

    def _raw(self, k: int, seq: int, t: float, sx: float, sy: float, sz: float, out: list[Estimate]) -> bool:
        n = self._oversample
        zero, cpg = self._zero, self._cpg
        d0 = sx / n - zero[0]
        d1 = sy / n - zero[1]
        d2 = sz / n - zero[2]
        if self._has_m:
            m = self._m
            g0 = m[0] * d0 + m[1] * d1 + m[2] * d2
            g1 = m[3] * d0 + m[4] * d1 + m[5] * d2
            g2 = m[6] * d0 + m[7] * d1 + m[8] * d2
        else:
            g0 = d0 / cpg[0]
            g1 = d1 / cpg[1]
            g2 = d2 / cpg[2]
        f0 = g0 * _G0
        f1 = g1 * _G0
        f2 = g2 * _G0
        if not (isfinite(f0) and isfinite(f1) and isfinite(f2)):
            self.counters.bad_value += 1
            return True
        tr = self._tr()
        start = len(out)
        if self._have_prev and self._have_last and k - self._k_prev > 1:
            period = self._period_s
            missing = k - self._k_prev - 1
            fill = round(GAP_FILL_S / period)
            if missing < fill:
                fill = missing
            last = self._last
            for _ in range(fill):
                tr.step(last[0], last[1], last[2], 0.0, 0, False, out)
            if missing > fill:  # the rest of the gap: predicted across, uncertainty and all
                out += tr.skip((missing - fill) * period)
        self._have_prev = True
        self._k_prev = k
        self._have_last = True
        self._last[0] = f0
        self._last[1] = f1
        self._last[2] = f2
        tr.step(f0, f1, f2, t, seq, True, out)
        if tr.truncated != self._truncated_seen:
            self.counters.truncated += tr.truncated - self._truncated_seen
            self._truncated_seen = tr.truncated
        if tr.diverged():
            return False
        if self._held:  # a pass a restart ended goes out first
            out[start:start] = self._held
            self._held = []
        if tr.accepted != self._reported_a or tr.retracted != self._reported_r:  # the node republishes its state
            self._reported_a = tr.accepted
            self._reported_r = tr.retracted
            self.report_changed = True
        return True

    def step_raw_many(self, anchor: float, ks: Any, seqs: Any, xs: Any, ys: Any, zs: Any) -> tuple[list[Estimate], int]:
        """A batch (as Estimator.step_raw_many)."""
        out: list[Estimate] = []
        n = len(ks)
        period = self._period_s
        for i in range(n):
            k = cython.cast(cython.longlong, ks[i])
            if not self._raw(k, cython.cast(cython.longlong, seqs[i]), anchor + k * period,
                             cython.cast(cython.double, xs[i]), cython.cast(cython.double, ys[i]),
                             cython.cast(cython.double, zs[i]), out):  # fmt: skip
                return out, i + 1
        return out, n

    def step_position(self, k: int, seq: int, t: float, px: float, py: float, pz: float,
                      board_rest: bool) -> list[Estimate] | None:  # fmt: skip
        raise TypeError("position mode runs Estimator (node.py chooses)")

    def position_chi2(self, k: int, px: float, py: float, pz: float, r: float) -> float:
        """The Mahalanobis distance^2 of a position from the published filter's prediction to
        timeline index k."""
        tr = self._tr()
        self._held += tr.settle()  # the true state, not the one a re-run under way will replace
        pub = tr.pub
        dt = (k - self._k_prev) * self._period_s if self._have_prev else 0.0
        h = dt * dt / 2
        q00 = pub.qc * (dt * dt * dt * dt * dt / 20)
        x, p = pub.x, pub.p
        total = 0.0
        for a in range(3):
            b = 3 * a
            c = 9 * a
            pred = x[b] + x[b + 1] * dt + x[b + 2] * h
            row0 = p[c] + dt * p[c + 3] + h * p[c + 6]
            row1 = p[c + 1] + dt * p[c + 4] + h * p[c + 7]
            row2 = p[c + 2] + dt * p[c + 5] + h * p[c + 8]
            p_pp = (row0 + row1 * dt + row2 * h) + q00
            d = (px if a == 0 else py if a == 1 else pz) - pred
            total += d * d / (p_pp + r)
        return total

    # --- outside the per-sample path -------------------------------------------------------
    def fix(self, position: Sequence[float] | np.ndarray, var: Sequence[float] | np.ndarray) -> bool:
        """An external position measurement; True when the filter diverged. The segment
        re-bases after it."""
        tr = self._tr()
        self._held += tr.settle()
        z0, z1, z2 = float(position[0]), float(position[1]), float(position[2])
        r0, r1, r2 = float(var[0]), float(var[1]), float(var[2])
        _kf_update_with(tr.pub.x, tr.pub.p, tr.kf.p, 0, z0, z1, z2, r0, r1, r2)
        tr.kf.update(0, z0, z1, z2, r0, r1, r2)
        self._held += tr.rebase()
        return tr.diverged()

    def state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Copies of x (3 axes, 3 states), the published P (3, 3, 3), and a zero bias and bias
        variance."""
        tr = self._tr()
        self._held += tr.settle()
        x = np.array([tr.kf.x[i] for i in range(9)]).reshape(3, 3)
        p = np.array([tr.pub.p[i] for i in range(27)]).reshape(3, 3, 3)
        return x, p, np.zeros(3), np.zeros(3)

    def set_state(self, x: Sequence[float] | np.ndarray, p: Sequence[float] | np.ndarray) -> None:
        """Overwrite x (9 values) and the published P (27), row-major; the segment re-bases. The
        estimate's own covariance takes the same change as the published one (a re-anchor's
        added variance, a retime's state as it was), or `p` itself where that would not leave it
        a covariance."""
        xs = np.ascontiguousarray(x, dtype=float).reshape(-1)
        ps = np.ascontiguousarray(p, dtype=float).reshape(-1)
        if xs.shape != (9,) or ps.shape != (27,):
            raise ValueError("x must be 9 and p 27 values")
        tr = self._tr()
        self._held += tr.settle()
        own = [tr.kf.p[i] + (float(ps[i]) - tr.pub.p[i]) for i in range(27)]
        ok = all(isfinite(v) for v in own) and own[0] >= 0 and own[4] >= 0 and own[8] >= 0
        for a in range(1, 3):
            ok = ok and own[9 * a] >= 0 and own[9 * a + 4] >= 0 and own[9 * a + 8] >= 0
        for i in range(9):
            tr.kf.x[i] = float(xs[i])
            tr.pub.x[i] = float(xs[i])
        for i in range(27):
            tr.kf.p[i] = own[i] if ok else float(ps[i])
            tr.pub.p[i] = float(ps[i])
        self._held += tr.rebase()

    def set_history_steps(self, n: int) -> None:
        """A new cap on the segment held (node.py set_smoother_budget); applied from the next sample."""
        if n < 2:
            raise ValueError("history_steps must be >= 2")
        self._tr().history_steps = n

    def drain(self) -> list[Estimate]:
        """The pending smoothed pass, at the end of an input."""
        out = self._held + self._tr().drain()
        self._held = []
        return out

    @property
    def pending(self) -> int:
        """Smoothed estimates waiting for their rest to be final."""
        return self._tr().pending() + len(self._held)

    @property
    def history(self) -> int:
        """Samples held for the segment and the rewind."""
        return self._tr().held()

    @property
    def jobs(self) -> int:
        return len(self._tr().passes)

    def report(self) -> dict[str, Any]:
        """For the node's state: rests accepted, refused candidates (samples), retracted rests,
        and the last rest's tilt against the one before (degrees: the gravity it re-levelled to)."""
        tr = self._tr()
        return {"detector": self.params.preset, "rests": tr.accepted, "refused": tr.refused,
                "retracted": tr.retracted, "last_tilt_deg": round(tr.tilts_deg[len(tr.tilts_deg) - 1], 3) if tr.tilts_deg else None}  # fmt: skip
