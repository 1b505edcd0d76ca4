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
import json
import math
import os
import pathlib
import tempfile
import time
from dataclasses import asdict, dataclass
from typing import Any, Final

import numpy as np

from .units import G0

#: A rest sample spread above this (g, per axis) means the node moved during calibration.
REST_SD_MAX_G: Final = 0.02
#: The rest mean's magnitude must be within this of 1 g.
GRAVITY_TOLERANCE_G: Final = 0.15


@dataclass(frozen=True)
class Calibration:
    zero_g_counts: tuple[float, float, float]
    counts_per_g: tuple[float, float, float]
    gravity_g: tuple[float, float, float]
    noise_var_mps2: tuple[float, float, float]  # per sample, at `oversample`
    oversample: int
    source: str  # "rest", "six_position+rest", "stored"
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
        if sensitivity is not None and sensitivity.source.startswith("six_position"):
            zero, cpg = np.array(sensitivity.zero_g_counts), np.array(sensitivity.counts_per_g)
            matrix = sensitivity.matrix()
            gravity = (mean - zero) / cpg if matrix is None else matrix @ (mean - zero)
            source = "six_position+rest"
        else:
            cpg = counts_per_g
            reading_g = (mean - default_zero) / cpg
            axis = int(np.argmax(np.abs(reading_g)))
            gravity = np.zeros(3)
            gravity[axis] = 1.0 if reading_g[axis] >= 0 else -1.0
            zero = mean - gravity * cpg
            source = "rest"
        g_vec = (mean - default_zero) / counts_per_g if sensitivity is None else gravity
        norm = float(np.linalg.norm(g_vec))
        tilt = math.degrees(math.acos(min(1.0, float(np.max(np.abs(g_vec))) / norm))) if norm > 0 else 0.0
        sd_g = np.sqrt(var) / cpg
        g_norm = float(np.linalg.norm(gravity if matrix is not None else (mean - zero) / cpg))
        at_rest = bool(np.all(sd_g < REST_SD_MAX_G) and abs(g_norm - 1) < GRAVITY_TOLERANCE_G)
        # quantisation alone leaves a floor: an ideal, noiseless device must not get R = 0
        floor = (G0 / cpg) ** 2 / (12 * oversample)
        noise = np.maximum(var / cpg**2 * G0**2, floor)
        return Calibration(tuple(zero), tuple(cpg), tuple(gravity), tuple(noise), oversample, source,  # type: ignore[arg-type]
                           at_rest, time.time(), tilt,
                           () if matrix is None else tuple(float(v) for v in matrix.ravel()))  # fmt: skip


class CalibrationStore:
    def __init__(self, directory: pathlib.Path | None) -> None:
        self.directory = directory

    def _path(self, node: int, kind: str) -> pathlib.Path:
        assert self.directory is not None
        return self.directory / f"node-{node}.{kind}.json"

    def load(self, node: int, kind: str = "rest") -> Calibration | None:
        if self.directory is None:
            return None
        try:
            data = json.loads(self._path(node, kind).read_text())
            return Calibration(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})
        except (OSError, ValueError, TypeError):
            return None

    def save(self, node: int, cal: Calibration, kind: str = "rest") -> None:
        if self.directory is None:
            return
        write_atomic(self._path(node, kind), json.dumps(asdict(cal), indent=2) + "\n")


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
