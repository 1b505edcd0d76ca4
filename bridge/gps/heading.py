"""The board's heading from GPS: a sequence of fixes against the integrated track.

The seed: "the angular orientation of the local system can be inferred through a series of
position updates". Each fix pairs a GPS position (east, north) with the filter's position at
that moment in the level frame (the board's x axis projected on the horizontal, heading.py
does not need the tilt: frames.level_board). With complex numbers g = e + i n for the fixes
and s = a + i b for the track, the heading psi rotates one into the other:

    g = w s + c,   w = sin(psi) + i cos(psi)

c absorbs an origin that is off by a constant. Least squares over the centred pairs gives
w = sum(g' conj(s')) / sum(|s'|^2), psi = 90 deg - arg(w), and from the fixes' own per-axis
sigma the heading's sigma is sigma / sqrt(sum |s'|^2) radians (the track's error is far
smaller than a GPS fix's over the distances involved). The heading is reported once the node
has travelled `min_travel_m` along its track and the heading's sigma is at most `max_sd_deg`
(a walk back and forth spans little: then it keeps learning), and stays learned until the
bridge restarts.
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np

MIN_TRAVEL_M: Final = 20.0
MAX_SD_DEG: Final = 2.5
MAX_FIXES: Final = 2000


class HeadingEstimator:
    def __init__(self, *, min_travel_m: float = MIN_TRAVEL_M, max_sd_deg: float = MAX_SD_DEG) -> None:
        self.min_travel_m = min_travel_m
        self.max_sd_deg = max_sd_deg
        self._g: list[complex] = []
        self._s: list[complex] = []
        self._var: list[float] = []
        self._travel = 0.0

    def add(self, gps_en: np.ndarray, track_level: np.ndarray, sd_m: float) -> tuple[float, float] | None:
        """One fix (east, north metres from the origin) with the track's level-frame position at
        its time, and the fix's per-axis sigma: (heading deg, sigma deg) once learned, else None."""
        s = complex(float(track_level[0]), float(track_level[1]))
        g = complex(float(gps_en[0]), float(gps_en[1]))
        if not (math.isfinite(abs(s)) and math.isfinite(abs(g)) and 0 < sd_m * sd_m < math.inf):
            return None  # one NaN or zero weight would make every later estimate NaN: not kept
        if self._s:
            self._travel += abs(s - self._s[-1])
        if len(self._g) < MAX_FIXES:
            self._g.append(g)
            self._s.append(s)
            self._var.append(sd_m * sd_m)
        if self._travel < self.min_travel_m or len(self._g) < 3:
            return None
        psi, sd = self.estimate()
        return (psi, sd) if sd <= self.max_sd_deg else None

    @property
    def travel_m(self) -> float:
        return self._travel

    def estimate(self) -> tuple[float, float]:
        g, s, var = np.array(self._g), np.array(self._s), np.array(self._var)
        w = 1.0 / var
        gc = g - np.sum(w * g) / np.sum(w)
        sc = s - np.sum(w * s) / np.sum(w)
        z = np.sum(w * gc * np.conj(sc)) / np.sum(w * np.abs(sc) ** 2)
        psi = (90.0 - math.degrees(math.atan2(z.imag, z.real))) % 360.0
        sd_rad = 1.0 / math.sqrt(float(np.sum(w * np.abs(sc) ** 2)))
        return psi, math.degrees(sd_rad)
