"""The analog chain: raw counts to physical units. The only place counts become g or metres."""

from __future__ import annotations

from typing import Final

import numpy as np

G0: Final = 9.80665  # m/s^2 per g (standard gravity)


def mean_counts(sums: tuple[int, int, int], oversample: int) -> np.ndarray:
    """Per-conversion mean counts from a RAW_SAMPLE's sums."""
    return np.array(sums, dtype=float) / oversample


def counts_to_mps2(counts: np.ndarray, zero_g_counts: np.ndarray, counts_per_g: np.ndarray,
                   gravity_g: np.ndarray) -> np.ndarray:  # fmt: skip
    """Specific force minus gravity, m/s^2, from per-conversion mean counts."""
    return ((counts - zero_g_counts) / counts_per_g - gravity_g) * G0


def integrator_to_m(value: np.ndarray, counts_per_g: np.ndarray, period_s: float, power: int) -> np.ndarray:
    """On-board integrator values to SI: power 1 velocity (count*sample), 2 position (count*sample^2)."""
    return value * (G0 / counts_per_g) * period_s**power
