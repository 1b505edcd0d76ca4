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
        self._buf = np.zeros((self.window, 3))
        self._n = 0
        self._i = 0
        self._quiet = 0
        self.stationary = False

    def reset(self) -> None:
        self._n = self._i = self._quiet = 0
        self.stationary = False

    def update(self, a: np.ndarray) -> bool:
        self._buf[self._i] = a
        self._i = (self._i + 1) % self.window
        self._n = min(self._n + 1, self.window)
        if self._n < self.window:
            return self.stationary
        mean = self._buf.mean(axis=0)
        var = float(self._buf.var(axis=0).sum())
        mag = float(np.sqrt(mean @ mean))
        scale = 2.0 if self.stationary else 1.0
        quiet = var < self.var_bound * scale and mag < self.accel * scale
        self._quiet = self._quiet + 1 if quiet else 0
        # a quiet window already spans `window` quiet samples; the rest must last min_samples
        self.stationary = self._quiet >= max(1, self.min_samples - self.window + 1)
        return self.stationary
