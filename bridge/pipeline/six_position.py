"""Six-position calibration: sensitivity matrix and offset from six faces held still
(`accelbridge calibrate`, bridge/cli/calibrate.py, runs it on a live node).

Put the board on each of its six faces in turn (any order) and hold it still; the command reads
the node's RAW samples from the configured sources (run it instead of the bridge, or beside it
on a shared CAN bus), waits for a rest on each face, and fits the linear model
`counts = zero + S g` (g in the board's frame, in g) from the six mean count vectors m:

    S[:, i] = (m(+i up) - m(-i up)) / 2,   zero = the mean of the six m

which is exact for that model with six faces. S holds per-axis sensitivity on its diagonal and
cross-axis coupling plus the mounting rotation off it; the bridge applies its inverse, so the
estimates come out in the board's frame. The result goes to the state directory as
`node-N.six_position.json`; the bridge then measures only gravity at its start-up rest.
"""

from __future__ import annotations

import time
from collections import deque
from typing import Final

import numpy as np

from protocol import RawSample, Status

from .. import config as config_mod
from .calibration import Calibration, CalibrationSource
from .units import G0, mean_counts

FACE_NAMES: Final = ("+x", "-x", "+y", "-y", "+z", "-z")
REST_WINDOW_S: Final = 0.4
REST_SD_COUNTS: Final = 1.0  # per axis, of per-conversion mean counts, over the window
MIN_G: Final = 0.7  # the up axis must read at least this


class FaceCollector:
    """Feeds on one node's samples; captures the mean counts of each face held still."""

    def __init__(self, cfg: config_mod.Config, node: int, hold_s: float) -> None:
        self.analog = cfg.analog(node)
        self.node = node
        self.hold_s = hold_s
        self.faces: dict[str, tuple[np.ndarray, np.ndarray, int]] = {}  # name -> (mean, var, n)
        self.oversample: int | None = None
        self.period_s: float | None = None
        self._window: deque[np.ndarray] = deque()
        self._rest: list[np.ndarray] = []
        self.current: str | None = None

    def feed(self, event: object) -> str | None:
        """The face name when one has just been captured."""
        if isinstance(event, Status) and event.node == self.node:
            if (self.oversample, self.period_s) != (event.oversample, event.period_us * 1e-6):
                self.oversample, self.period_s = event.oversample, event.period_us * 1e-6
                self._window = deque(maxlen=max(5, round(REST_WINDOW_S / self.period_s)))
                self._rest = []
            return None
        if not isinstance(event, RawSample) or event.node != self.node or self.oversample is None:
            return None
        assert self.period_s is not None
        counts = mean_counts((event.x, event.y, event.z), self.oversample)
        self._window.append(counts)
        if len(self._window) < (self._window.maxlen or 0):
            return None
        win = np.array(self._window)
        if np.any(win.std(axis=0) > REST_SD_COUNTS):
            self._rest = []
            self.current = None
            return None
        reading = (win.mean(axis=0) - np.array(self.analog.zero_g_counts)) / np.array(self.analog.counts_per_g)
        axis = int(np.argmax(np.abs(reading)))
        if abs(reading[axis]) < MIN_G:
            return None
        name = ("+" if reading[axis] > 0 else "-") + "xyz"[axis]
        if name != self.current:
            self.current, self._rest = name, []
        self._rest.append(counts)
        if name not in self.faces and len(self._rest) * self.period_s >= self.hold_s:
            rest = np.array(self._rest)
            self.faces[name] = (rest.mean(axis=0), rest.var(axis=0), len(rest))
            return name
        return None

    def fit(self) -> Calibration:
        assert self.oversample is not None
        s = np.zeros((3, 3))
        for i, axis in enumerate("xyz"):
            s[:, i] = (self.faces["+" + axis][0] - self.faces["-" + axis][0]) / 2
        zero = np.mean([m for m, _, _ in self.faces.values()], axis=0)
        cpg = np.diag(s).copy()
        var = np.sum([v for _, v, _ in self.faces.values()], axis=0)
        noise = var / len(self.faces) / cpg**2 * G0**2  # per sample, (m/s^2)^2
        return Calibration(tuple(zero), tuple(cpg), (0.0, 0.0, 0.0), tuple(noise), self.oversample,  # type: ignore[arg-type]
                           CalibrationSource.SIX_POSITION, True, time.time(), 0.0,
                           tuple(float(v) for v in np.linalg.inv(s).ravel()))  # fmt: skip


def cross_axis_pct(cal: Calibration) -> list[list[float]]:
    """S[i][j] / S[j][j] in %: how much of axis j's gravity axis i reads (coupling and mounting)."""
    matrix = cal.matrix()
    if matrix is None:
        return []
    s = np.linalg.inv(matrix)
    return [[round(float(100 * s[i, j] / s[j, j]), 2) if i != j else 0.0 for j in range(3)] for i in range(3)]
