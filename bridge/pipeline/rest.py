"""Stationarity detection for zero-velocity updates, from accelerations alone.

Without a gyroscope only two tests apply (Skog et al., "Zero-velocity detection: an algorithm
evaluation", IEEE TBME 2010, treat them with a gyro as well): the moving variance of the
gravity-free acceleration and its moving mean's magnitude (the magnitude-of-gravity test).
A node counts as resting when, over a window of `window_s`, the summed per-axis variance is
below `var_factor` times the calibration noise and the mean's magnitude is below
`accel_mps2`, and this has held for `min_s`. Hysteresis: once resting, the node stays so until
the variance exceeds twice that bound or the mean's magnitude twice its bound. The variance test
is what keeps the zero crossing of a smooth move's acceleration from passing for a rest: the
acceleration goes through zero there but changes fast, so its variance over the window is large.
"""

from __future__ import annotations

import numpy as np


class RestDetector:
    def __init__(self, *, window: int, min_samples: int, accel_mps2: float, var_bound: float) -> None:
        self.window = max(2, window)
        self.min_samples = max(1, min_samples)
        self.accel = accel_mps2
        self.var_bound = var_bound
        self._buf = [(0.0, 0.0, 0.0)] * self.window
        self._sum = [0.0, 0.0, 0.0]
        self._sq = [0.0, 0.0, 0.0]
        self._n = 0
        self._i = 0
        self._quiet = 0
        self._need = max(1, self.min_samples - self.window + 1)
        self.stationary = False

    @property
    def need(self) -> int:
        """Quiet windows in a row that make a rest (a window already spans `window` samples)."""
        return self._need

    def reset(self) -> None:
        self.__init__(window=self.window, min_samples=self.min_samples, accel_mps2=self.accel,  # type: ignore[misc]
                      var_bound=self.var_bound)  # fmt: skip

    def update(self, a: np.ndarray) -> bool:
        """One sample (3 axes); running sums keep this O(1) per sample."""
        x, y, z = float(a[0]), float(a[1]), float(a[2])
        ox, oy, oz = self._buf[self._i]
        self._buf[self._i] = (x, y, z)
        self._i = (self._i + 1) % self.window
        s, q = self._sum, self._sq
        s[0] += x - ox
        s[1] += y - oy
        s[2] += z - oz
        q[0] += x * x - ox * ox
        q[1] += y * y - oy * oy
        q[2] += z * z - oz * oz
        if self._n < self.window:
            self._n += 1
            if self._n < self.window:
                return self.stationary
        n = self.window
        mx, my, mz = s[0] / n, s[1] / n, s[2] / n
        var = max(0.0, q[0] / n - mx * mx) + max(0.0, q[1] / n - my * my) + max(0.0, q[2] / n - mz * mz)
        mag = (mx * mx + my * my + mz * mz) ** 0.5
        scale = 2.0 if self.stationary else 1.0
        quiet = var < self.var_bound * scale and mag < self.accel * scale
        self._quiet = self._quiet + 1 if quiet else 0
        # a quiet window already spans `window` quiet samples; the rest must last min_samples
        self.stationary = self._quiet >= self._need
        return self.stationary


class MeanWander:
    """Motion or noise? For a calibration window that fails the rest test (calibration.py's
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
