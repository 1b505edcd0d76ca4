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
it is exported here for offline use. MeanWander, the start-up calibration's motion test, is
calibration.py's.
"""

from __future__ import annotations

from .estimator import REST_HYSTERESIS, RestDetector

__all__ = ["REST_HYSTERESIS", "RestDetector"]
