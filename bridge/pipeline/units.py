"""The analog chain: raw counts to physical units. The only place counts become g or metres."""

from __future__ import annotations

from typing import Final

import numpy as np

G0: Final = 9.80665  # m/s^2 per g (standard gravity)


def mean_counts(sums: tuple[int, int, int], oversample: int) -> np.ndarray:
    """Per-conversion mean counts from a RAW_SAMPLE's sums."""
    return np.array(sums, dtype=float) / oversample


def counts_to_mps2(counts: np.ndarray, zero_g_counts: np.ndarray, counts_per_g: np.ndarray,
                   gravity_g: np.ndarray, g_per_count: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """Specific force minus gravity, m/s^2, from per-conversion mean counts.

    With `g_per_count` (3x3, the inverse of a six-position fit's sensitivity matrix) cross-axis
    coupling and the mounting rotation come out too, and the result is in the board's frame;
    without it each axis is divided by its own sensitivity. The matrix product is written out
    term by term in the order estimator.py uses, so that both round alike.
    """
    d = counts - zero_g_counts
    if g_per_count is None:
        g = d / counts_per_g
    else:
        m = g_per_count
        g = np.array([m[i, 0] * d[0] + m[i, 1] * d[1] + m[i, 2] * d[2] for i in range(3)])
    mps2: np.ndarray = (g - gravity_g) * G0
    return mps2


def integrator_to_m(value: np.ndarray, counts_per_g: np.ndarray, period_s: float, power: int) -> np.ndarray:
    """On-board integrator values to SI: power 1 velocity (count*sample), 2 position (count*sample^2)."""
    return value * (G0 / counts_per_g) * period_s**power
