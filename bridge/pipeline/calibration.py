"""Host-side rest calibration, and the per-node store that keeps it across restarts.

At first contact a node must rest for `calibration_s`. Its mean counts per axis give zero-g
and gravity (without a six-position calibration the axis that reads about 1 g holds gravity,
sign kept, and the others read zero-g); the spread of its samples gives the measurement noise,
which becomes the filter's R. With a six-position calibration on record (zero-g and
sensitivity per axis, `source = "six_position"`), the rest mean gives the whole gravity vector
instead, i.e. the mounting tilt.

Files are JSON, one per node, written atomically (temp file, fsync, rename, fsync of the
directory), so a crash leaves either the old or the new calibration, never a torn one.
"""

from __future__ import annotations

import contextlib
import enum
import errno
import json
import logging
import math
import os
import pathlib
import tempfile
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any, Final

import numpy as np

from protocol.messages import ADC_MAX, OVERSAMPLE_MAX, OVERSAMPLE_MIN

from ..backoff import Backoff
from ..fs import describe, write_problem
from .units import G0

log = logging.getLogger("accelbridge.state")

SAVE_RETRY_INITIAL_S: Final = 1.0
SAVE_RETRY_MAX_S: Final = 30.0

#: A rest sample spread above this (g, per axis) means the node moved during calibration.
REST_SD_MAX_G: Final = 0.02
#: The rest mean's magnitude must be within this of 1 g.
GRAVITY_TOLERANCE_G: Final = 0.15
#: A rest's spread is its sensor's noise: on every axis the window's variance is at most this many
#: times what its samples SPREAD_LAGS_S apart differ by (half the mean squared difference, averaged
#: over the lags), which a move slow next to them leaves out. White noise gives 1, and so does a hand's
#: tremor (4 Hz and up: its differences are as large); a still board, with its real 1/f noise and drift,
#: up to 1.9; windows of a gentle move that passes the bounds above 6 and more (docs/decisions/pipeline.md).
SPREAD_RATIO_MAX: Final = 4.0
#: The lags of that test (s; one sample at least): several, so that no tremor period fits them all.
SPREAD_LAGS_S: Final = (0.025, 0.05, 0.1)
#: ... and one sensor's three axes are about as noisy: at rest their noise variances differ by less
#: than this factor (chip noise within 2x, the quantisation's share up to 3x more where the mean sits
#: between two codes); the tail of a move in one axis' window makes it 20x to 700x.
AXIS_NOISE_RATIO_MAX: Final = 16.0
#: A start-up window whose noise variance is above this many times the stored calibration's, on
#: some axis, contradicts it: the sensor did not get noisier, the board moved. (Two rests of one
#: quantisation-limited sensor differ by up to about 4x: where the mean sits between two codes.)
STORED_NOISE_RATIO_MAX: Final = 10.0


class CalibrationSource(enum.StrEnum):
    """Where a calibration came from (its JSON `source`)."""

    REST = "rest"  # the start-up rest alone: zero-g and gravity from the rest mean, nominal sensitivity
    SIX_POSITION = "six_position"  # `accelbridge calibrate`'s fit (offset, 3x3 sensitivity)
    SIX_POSITION_REST = "six_position+rest"  # the fit's sensitivity, gravity from the start-up rest
    STORED = "stored"  # the node moved at start: the last one saved for it
    MOVING_START = "moving_start"  # no rest within calibration_deadline_s: taken while moving


@dataclass(frozen=True)
class Calibration:
    zero_g_counts: tuple[float, float, float]
    counts_per_g: tuple[float, float, float]
    gravity_g: tuple[float, float, float]
    noise_var_mps2: tuple[float, float, float]  # per sample, at `oversample`
    oversample: int
    source: str  # a CalibrationSource value
    at_rest: bool
    created: float
    tilt_deg: float = 0.0  # angle between gravity at the rest and the nearest sensor axis
    #: g per count, 3x3 row-major: the inverse of a six-position fit's sensitivity matrix (cross-axis
    #: coupling and mounting rotation included; gravity_g is then in the board's frame). Empty: per axis.
    g_per_count: tuple[float, ...] = ()

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.array(self.zero_g_counts), np.array(self.counts_per_g), np.array(self.gravity_g)

    def matrix(self) -> np.ndarray | None:
        return np.array(self.g_per_count).reshape(3, 3) if len(self.g_per_count) == 9 else None

    def noise_var_for(self, oversample: int) -> np.ndarray:
        """R per sample at another oversample count: white noise averages as 1/n."""
        return np.array(self.noise_var_mps2) * self.oversample / oversample

    def summary(self) -> dict[str, Any]:
        return {
            "source": self.source,
            "at_rest": bool(self.at_rest),
            "zero_g_counts": [round(float(v), 3) for v in self.zero_g_counts],
            "counts_per_g": [round(float(v), 3) for v in self.counts_per_g],
            "gravity_g": [round(float(v), 4) for v in self.gravity_g],
            "noise_sd_mps2": [float(f"{np.sqrt(v):.4g}") for v in self.noise_var_mps2],
            "tilt_deg": round(float(self.tilt_deg), 2),
            "cross_axis": len(self.g_per_count) == 9,
        }


class RestAccumulator:
    """Collects per-conversion mean counts while a node rests."""

    def __init__(self, needed: int, period_s: float = 0.0) -> None:
        self.needed = needed
        self._sum = np.zeros(3)
        self._sq = np.zeros(3)
        # SPREAD_LAGS_S in samples (none that the window cannot hold twice: no test there)
        lags = {max(1, round(lag / period_s)) for lag in SPREAD_LAGS_S} if period_s > 0 else set()
        self._lags = sorted(lag for lag in lags if 2 * lag < needed)
        self._dsq = np.zeros((len(self._lags), 3))  # squared differences at each lag
        self._recent: deque[np.ndarray] = deque(maxlen=max(self._lags, default=1))
        self.count = 0

    def add(self, counts: np.ndarray) -> bool:
        self._sum += counts
        self._sq += counts * counts
        recent = self._recent
        for i, lag in enumerate(self._lags):
            if len(recent) >= lag:
                d = counts - recent[-lag]
                self._dsq[i] += d * d
        recent.append(counts)
        self.count += 1
        return self.count >= self.needed

    def spread_ratio(self, oversample: int) -> float:
        """The window's variance over what its noise gives (SPREAD_RATIO_MAX), on the worst axis,
        both floored at the quantisation's 1/(12 oversample) counts^2: about 1 at rest, far more for
        a move. 0 where the window is too short for the lags (no evidence either way)."""
        lags = [lag for lag in self._lags if self.count > 2 * lag]
        if not lags:
            return 0.0
        floor = 1.0 / (12 * oversample)
        mean = self._sum / self.count
        var = np.maximum((self._sq / self.count - mean * mean) * self.count / (self.count - 1), floor)
        noise = np.mean([self._dsq[i] / (2 * (self.count - lag)) for i, lag in enumerate(self._lags) if lag in lags],
                        axis=0)  # fmt: skip
        return float(np.max(var / np.maximum(noise, floor)))

    def result(self, *, oversample: int, counts_per_g: np.ndarray, default_zero: np.ndarray,
               sensitivity: Calibration | None = None) -> Calibration:  # fmt: skip
        mean = self._sum / self.count
        var = np.clip(self._sq / self.count - mean * mean, 0, None) * self.count / max(1, self.count - 1)
        matrix = None
        if sensitivity is not None and sensitivity.source in (
            CalibrationSource.SIX_POSITION,
            CalibrationSource.SIX_POSITION_REST,
        ):
            zero, cpg = np.array(sensitivity.zero_g_counts), np.array(sensitivity.counts_per_g)
            matrix = sensitivity.matrix()
            gravity = (mean - zero) / cpg if matrix is None else matrix @ (mean - zero)
            source = CalibrationSource.SIX_POSITION_REST
        else:
            cpg = counts_per_g
            reading_g = (mean - default_zero) / cpg
            axis = int(np.argmax(np.abs(reading_g)))
            gravity = np.zeros(3)
            gravity[axis] = 1.0 if reading_g[axis] >= 0 else -1.0
            zero = mean - gravity * cpg
            source = CalibrationSource.REST
        g_vec = (mean - default_zero) / counts_per_g if sensitivity is None else gravity
        norm = float(np.linalg.norm(g_vec))
        tilt = math.degrees(math.acos(min(1.0, float(np.max(np.abs(g_vec))) / norm))) if norm > 0 else 0.0
        sd_g = np.sqrt(var) / cpg
        g_norm = float(np.linalg.norm(gravity if matrix is not None else (mean - zero) / cpg))
        at_rest = bool(np.all(sd_g < REST_SD_MAX_G) and abs(g_norm - 1) < GRAVITY_TOLERANCE_G
                       and self.spread_ratio(oversample) <= SPREAD_RATIO_MAX)  # fmt: skip
        # quantisation alone leaves a floor: an ideal, noiseless device must not get R = 0
        floor = (G0 / cpg) ** 2 / (12 * oversample)
        noise = np.maximum(var / cpg**2 * G0**2, floor)
        at_rest = at_rest and axes_agree(noise)
        return Calibration(tuple(zero), tuple(cpg), tuple(gravity), tuple(noise), oversample, source,
                           at_rest, time.time(), tilt,
                           () if matrix is None else tuple(float(v) for v in matrix.ravel()))  # fmt: skip


def axes_agree(noise_var: Any) -> bool:
    """The three axes' noise variances are one sensor's at rest (AXIS_NOISE_RATIO_MAX)."""
    noise = np.asarray(noise_var, dtype=float)
    return bool(np.max(noise) <= AXIS_NOISE_RATIO_MAX * np.min(noise))


def contradiction(fresh: Calibration, stored: Calibration) -> str | None:
    """Why a fresh start-up calibration cannot be the same sensor at rest as the stored one, or None."""
    ratio = fresh.noise_var_for(fresh.oversample) / stored.noise_var_for(fresh.oversample)
    axis = int(np.argmax(ratio))
    if not ratio[axis] <= STORED_NOISE_RATIO_MAX:
        return f"{'xyz'[axis]} noise variance {float(ratio[axis]):.3g} times the stored one"
    return None


class MeanWander:
    """Motion or noise? For a calibration window that fails the rest test (RestAccumulator's
    `at_rest`), tell a noisy sensor at rest from a move: the window is cut into BLOCKS blocks, and
    white noise leaves the block means a spread of var/block, where motion (slow next to a block)
    leaves much more. Moving: on some axis var(block means) * block > WANDER_RATIO * var, which
    white noise passes with a probability of about 6e-4 (chi-square, 7 degrees of freedom, 3 axes).

    Blocks are cut by the sample's place in the window (`index`, the board's sample count since
    the window began), not by the samples received: a window with frames lost keeps its blocks
    where they were in time, and the spread is each block's mean weighted by its samples (the
    same figure as above when every block is full). It decides on MIN_BLOCKS blocks of two samples
    or more; fewer (a window mostly lost) decide nothing.
    """

    BLOCKS = 8
    MIN_BLOCKS = 3
    WANDER_RATIO = 4.0

    def __init__(self, samples: int, var_floor: float) -> None:
        self.block = samples // self.BLOCKS
        self.var_floor = var_floor  # quantisation: an ideal, noiseless device still has this
        self._block_sum = np.zeros((self.BLOCKS, 3))
        self._block_n = np.zeros(self.BLOCKS)
        self._sum = np.zeros(3)
        self._sq = np.zeros(3)
        self._n = 0

    def add(self, x: np.ndarray, index: int | None = None) -> None:
        """One sample; `index` is its place in the window (default: the samples added before it)."""
        i = self._n if index is None else index
        self._sum += x
        self._sq += x * x
        self._n += 1
        if self.block < 2 or not 0 <= i < self.BLOCKS * self.block:
            return
        b = i // self.block
        self._block_sum[b] += x
        self._block_n[b] += 1

    def _blocks(self) -> np.ndarray:
        return np.flatnonzero(self._block_n >= 2)

    @property
    def decides(self) -> bool:
        """The window had enough samples for its blocks (else `moving` is true whatever it held)."""
        return len(self._blocks()) >= self.MIN_BLOCKS and self._n >= 2

    def moving(self) -> bool:
        """True when the block means wander; with too few samples for blocks, always true."""
        if not self.decides:
            return True
        used = self._blocks()
        n = self._block_n[used][:, None]
        means = self._block_sum[used] / n
        mean = self._sum / self._n
        var = np.maximum(self._sq / self._n - mean * mean, self.var_floor)
        centre = (means * n).sum(axis=0) / n.sum()
        spread = (n * (means - centre) ** 2).sum(axis=0) / (len(used) - 1)
        return bool(np.any(spread > self.WANDER_RATIO * var))


class CalibrationStore:
    """One JSON file per node and kind in `directory` (None: nothing is read or written).

    Saving never raises: a full or read-only state directory must not stop estimation. A failed
    save is logged once per kind of error (errno), counted (`errors`), kept as pending (the newest
    per node and kind) and written again by `retry()` with capped, jittered backoff.
    """

    def __init__(self, directory: pathlib.Path | None, *, clock: Callable[[], float] = time.monotonic) -> None:
        self.directory = directory
        self.errors = 0
        self.saved = 0
        self.corrupt = 0  # calibration files that exist but cannot be read back (logged each time)
        self._pending: dict[tuple[int, str], Calibration] = {}
        self._logged: set[str] = set()
        self._clock = clock
        self._backoff = Backoff(SAVE_RETRY_INITIAL_S, SAVE_RETRY_MAX_S)
        self._retry_at = 0.0
        #: called with (node, kind, result) on every load: the recorder's sidecar keeps them
        self.load_listeners: list[Callable[[int, str, Calibration | None], None]] = []

    def _path(self, node: int, kind: str) -> pathlib.Path:
        assert self.directory is not None
        return self.directory / f"node-{node}.{kind}.json"

    def load(self, node: int, kind: str = "rest") -> Calibration | None:
        cal = self._load(node, kind)
        for listener in self.load_listeners:
            listener(node, kind, cal)
        return cal

    def _load(self, node: int, kind: str) -> Calibration | None:
        if self.directory is None:
            return None
        pending = self._pending.get((node, kind))
        if pending is not None:  # newer than what the disk holds
            return pending
        path = self._path(node, kind)
        try:
            cal = calibration_from_dict(json.loads(path.read_text()))
            if (kind == "six_position") != (cal.source == CalibrationSource.SIX_POSITION):
                raise ValueError(f"a {kind} file holds a calibration of source {cal.source}")
            return cal
        except FileNotFoundError:
            return None
        except (OSError, ValueError, TypeError, KeyError) as exc:  # there, but unreadable: not the same as none
            self.corrupt += 1
            then = ("runs on the configured [analog] sensitivity until `accelbridge calibrate` writes a new one"
                    if kind == "six_position" else "calibrates afresh and the file is overwritten at its next save")  # fmt: skip
            log.warning("state: %s cannot be used (%s: %s); node %d %s", path, type(exc).__name__, exc, node, then)
            return None

    def save(self, node: int, cal: Calibration, kind: str = "rest") -> None:
        if self.directory is None:
            return
        self._pending[node, kind] = cal
        if not self._write(node, kind, cal):
            return
        self._backoff.reset()

    def _write(self, node: int, kind: str, cal: Calibration) -> bool:
        assert self.directory is not None
        try:
            write_atomic(self._path(node, kind), json.dumps(asdict(cal), indent=2) + "\n")
        except OSError as exc:
            self.errors += 1
            self._retry_at = self._clock() + self._backoff.next_delay()
            reason = errno.errorcode.get(exc.errno or 0, type(exc).__name__)
            if reason not in self._logged:
                self._logged.add(reason)
                log.warning("state: cannot save the %s calibration of node %d in %s: %s (counted, retrying)",
                            kind, node, self.directory, exc.strerror or exc)  # fmt: skip
            return False
        del self._pending[node, kind]
        self.saved += 1
        return True

    def check_writable(self) -> str | None:
        """Why files cannot be written in the state directory (for `run --check` and a warning at
        start), or None. Not an error: the bridge runs without persistence, counting each failure."""
        if self.directory is None:
            return None
        exc = write_problem(self.directory)
        return None if exc is None else f"{self.directory}: {describe(exc)}"

    @property
    def pending(self) -> int:
        return len(self._pending)

    def retry(self) -> None:
        """Write pending calibrations again once their backoff has passed (the service's housekeeping)."""
        if not self._pending or self._clock() < self._retry_at:
            return
        for (node, kind), cal in list(self._pending.items()):
            if not self._write(node, kind, cal):
                return
        log.info("state: pending calibrations saved in %s", self.directory)
        self._backoff.reset()

    def stats(self) -> dict[str, int]:
        return {"saved": self.saved, "errors": self.errors, "pending": self.pending, "corrupt": self.corrupt}


class FixedStore(CalibrationStore):
    """Calibrations given up front, per (node, kind), in the order a run loaded them; never writes.

    Replay's store: the loads a live run recorded in its sidecar come back in the same order, so a
    replay computes with the calibrations the live run used; after the last recorded one for a
    (node, kind) the last stays in force. `fallback` answers for (node, kind)s nothing was recorded for."""

    def __init__(self, loads: dict[tuple[int, str], list[Calibration | None]],
                 fallback: CalibrationStore | None = None) -> None:  # fmt: skip
        super().__init__(None)
        self._loads = {key: list(values) for key, values in loads.items()}
        self._fallback = fallback

    def _load(self, node: int, kind: str) -> Calibration | None:
        values = self._loads.get((node, kind))
        if not values:
            return self._fallback.load(node, kind) if self._fallback is not None else None
        return values.pop(0) if len(values) > 1 else values[0]

    def save(self, node: int, cal: Calibration, kind: str = "rest") -> None:
        return


class ReadOnlyStore(CalibrationStore):
    """A state directory read but never written (replay --config: what a live bridge stored)."""

    def save(self, node: int, cal: Calibration, kind: str = "rest") -> None:
        return


def calibration_from_dict(data: dict[str, Any]) -> Calibration:
    """A Calibration from its JSON form (asdict, lists for tuples): TypeError when keys do not fit,
    ValueError (the reason) when it is not one a sensor could have (`calibration_problem`)."""
    if not isinstance(data, dict):
        raise TypeError(f"a calibration is a JSON object, not {type(data).__name__}")
    fields: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
    cal = Calibration(**fields)
    problem = calibration_problem(cal)
    if problem is not None:
        raise ValueError(problem)
    return cal


def _numbers(value: Any, n: int) -> list[float] | None:
    """`value` as n finite numbers (bool is not one), or None."""
    if not isinstance(value, tuple | list) or len(value) != n:
        return None
    if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value):
        return None
    out = [float(v) for v in value]
    return out if all(math.isfinite(v) for v in out) else None


def calibration_problem(cal: Calibration) -> str | None:
    """Why `cal` cannot be a calibration of this board's sensor, or None. Read from a state file or a
    recording's sidecar, each field must hold what the pipeline divides by or multiplies with: a
    zero or NaN sensitivity, a singular matrix, a noise of 0, would leave a node running that never
    estimates, or stop a replay."""
    if cal.source not in set(CalibrationSource):
        return f"source {cal.source!r} is none of {', '.join(CalibrationSource)}"
    triples = {name: _numbers(getattr(cal, name), 3) for name in ("zero_g_counts", "counts_per_g", "gravity_g",
                                                                   "noise_var_mps2")}  # fmt: skip
    for name, values in triples.items():
        if values is None:
            return f"{name} must be 3 finite numbers (got {getattr(cal, name)!r})"
    zero, cpg, gravity, noise = (triples[k] or [] for k in ("zero_g_counts", "counts_per_g", "gravity_g",
                                                              "noise_var_mps2"))  # fmt: skip
    if not all(0 <= v <= ADC_MAX for v in zero):
        return f"zero_g_counts {zero} outside the ADC's 0..{ADC_MAX}"
    if not all(1 <= abs(v) <= ADC_MAX for v in cpg):  # 1 g under a count, or more than the ADC spans
        return f"counts_per_g {cpg} outside 1..{ADC_MAX} in size"
    six = cal.source == CalibrationSource.SIX_POSITION  # a fit: no gravity, and its noise is not R
    if not six and not 0.5 <= math.hypot(*gravity) <= 1.5:
        return f"gravity_g {gravity} is not about 1 g"
    if not all(v > 0 if not six else v >= 0 for v in noise):
        return f"noise_var_mps2 {noise} must be above 0"
    if not isinstance(cal.oversample, int) or isinstance(cal.oversample, bool) or \
            not OVERSAMPLE_MIN <= cal.oversample <= OVERSAMPLE_MAX:  # fmt: skip
        return f"oversample {cal.oversample!r} outside {OVERSAMPLE_MIN}..{OVERSAMPLE_MAX}"
    if not isinstance(cal.at_rest, bool):
        return f"at_rest must be true or false (got {cal.at_rest!r})"
    if _numbers((cal.created, cal.tilt_deg), 2) is None:
        return "created and tilt_deg must be finite numbers"
    if len(cal.g_per_count) != 0:
        matrix = _numbers(cal.g_per_count, 9)
        if matrix is None:
            return "g_per_count must be empty or 9 finite numbers"
        m = np.array(matrix).reshape(3, 3)
        if float(np.linalg.det(m)) == 0.0:
            return "g_per_count is singular"
        sensitivity = np.diag(np.linalg.inv(m))
        if not all(1 <= abs(v) <= ADC_MAX for v in sensitivity):
            return f"g_per_count's sensitivity {sensitivity.round(3).tolist()} outside 1..{ADC_MAX} in size"
    return None


def write_atomic(path: pathlib.Path, text: str) -> None:
    """Write `text` to `path` so that a crash leaves the old or the new file, never a mix."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
