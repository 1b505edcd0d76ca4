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
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any, Final

import numpy as np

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

    def __init__(self, needed: int) -> None:
        self.needed = needed
        self._sum = np.zeros(3)
        self._sq = np.zeros(3)
        self.count = 0

    def add(self, counts: np.ndarray) -> bool:
        self._sum += counts
        self._sq += counts * counts
        self.count += 1
        return self.count >= self.needed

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
        at_rest = bool(np.all(sd_g < REST_SD_MAX_G) and abs(g_norm - 1) < GRAVITY_TOLERANCE_G)
        # quantisation alone leaves a floor: an ideal, noiseless device must not get R = 0
        floor = (G0 / cpg) ** 2 / (12 * oversample)
        noise = np.maximum(var / cpg**2 * G0**2, floor)
        return Calibration(tuple(zero), tuple(cpg), tuple(gravity), tuple(noise), oversample, source,
                           at_rest, time.time(), tilt,
                           () if matrix is None else tuple(float(v) for v in matrix.ravel()))  # fmt: skip


class MeanWander:
    """Motion or noise? For a calibration window that fails the rest test (RestAccumulator's
    `at_rest`), tell a noisy sensor at rest from a move: the window is cut into BLOCKS blocks, and
    white noise leaves the block means a spread of var/block, where motion (slow next to a block)
    leaves much more. Moving: on some axis var(block means) * block > WANDER_RATIO * var, which
    white noise passes with a probability of about 6e-4 (chi-square, 7 degrees of freedom, 3 axes).
    """

    BLOCKS = 8
    WANDER_RATIO = 4.0

    def __init__(self, samples: int, var_floor: float) -> None:
        self.block = samples // self.BLOCKS
        self.var_floor = var_floor  # quantisation: an ideal, noiseless device still has this
        self._block_sum = np.zeros(3)
        self._in_block = 0
        self._means: list[np.ndarray] = []
        self._sum = np.zeros(3)
        self._sq = np.zeros(3)
        self._n = 0

    def add(self, x: np.ndarray) -> None:
        self._sum += x
        self._sq += x * x
        self._n += 1
        if self.block < 2 or len(self._means) >= self.BLOCKS:
            return
        self._block_sum += x
        self._in_block += 1
        if self._in_block == self.block:
            self._means.append(self._block_sum / self.block)
            self._block_sum = np.zeros(3)
            self._in_block = 0

    def moving(self) -> bool:
        """True when the block means wander; with too few samples for blocks, always true."""
        if len(self._means) < self.BLOCKS or self._n < 2:
            return True
        mean = self._sum / self._n
        var = np.maximum(self._sq / self._n - mean * mean, self.var_floor)
        spread = np.var(np.stack(self._means), axis=0, ddof=1) * self.block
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
            return calibration_from_dict(json.loads(path.read_text()))
        except FileNotFoundError:
            return None
        except (OSError, ValueError, TypeError, KeyError) as exc:  # there, but unreadable: not the same as none
            self.corrupt += 1
            log.warning("state: %s cannot be used (%s: %s); node %d calibrates afresh and the file is "
                        "overwritten at its next save", path, type(exc).__name__, exc, node)  # fmt: skip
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
    """A Calibration from its JSON form (asdict, lists for tuples); TypeError when keys do not fit."""
    if not isinstance(data, dict):
        raise TypeError(f"a calibration is a JSON object, not {type(data).__name__}")
    fields: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
    return Calibration(**fields)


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
