"""Stationarity detection for zero-velocity updates, from accelerations alone.

Without a gyroscope only two tests apply (Skog et al., "Zero-velocity detection: an algorithm
evaluation", IEEE TBME 2010, treat them with a gyro as well): the moving variance of the
gravity-free acceleration and its moving mean's magnitude (the magnitude-of-gravity test).
A node counts as resting when, over a window of `window_s`, the summed per-axis variance is
below `var_factor` times the calibration noise and the mean's magnitude is below
`accel_mps2`, and this has held for `min_s`. Hysteresis: once resting, the node stays so until
the variance exceeds twice that bound or the mean's magnitude twice its bound
(estimator.REST_HYSTERESIS). The variance test
is what keeps the zero crossing of a smooth move's acceleration from passing for a rest: the
acceleration goes through zero there but changes fast, so its variance over the window is large.

RestDetector lives in estimator.py, where the estimator runs it per sample (compiled with it);
it is exported here for the offline users (zupt.py's comparisons, the tests). MeanWander is the
start-up calibration's motion test.
"""

from __future__ import annotations

import numpy as np

from .estimator import REST_HYSTERESIS, RestDetector

__all__ = ["REST_HYSTERESIS", "MeanWander", "RestDetector"]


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

    @property
    def decides(self) -> bool:
        """The window had enough samples for its blocks (else `moving` is true whatever it held)."""
        return len(self._means) >= self.BLOCKS and self._n >= 2

    def moving(self) -> bool:
        """True when the block means wander; with too few samples for blocks, always true."""
        if len(self._means) < self.BLOCKS or self._n < 2:
            return True
        mean = self._sum / self._n
        var = np.maximum(self._sq / self._n - mean * mean, self.var_floor)
        spread = np.var(np.stack(self._means), axis=0, ddof=1) * self.block
        return bool(np.any(spread > self.WANDER_RATIO * var))
