"""The rest oracle behind `accelbridge evaluate --oracle-rests`: zupt.py's tracker told the truth.

The tracker (ZuptTracker: ZUPTs at rest, re-levelling, the re-run of each segment with gravity
interpolated over it, the segment smoother) runs over the same calibrated samples as the
estimators it is compared with, but its rest decisions come from a table instead of its
detector: the simulator's true rests (device_sim.scenarios.Scenario.rests), and at each rest the
true gravity. It is that tracker with every rest decision right: what is left is the
filter's, the calibration's and the re-levelling's (gravity interpolated over a tilted move).
Where the re-levelling is what limits, a detector's wrong decisions can land below it by luck;
elsewhere it is the floor of any rest detector in front of that tracker.

The override lives in one place, `TableDetector`, a ZuptDetector whose decisions are read from
a `RestTable`; the tracker is the one the pipeline runs, unchanged, with its gate off (every
candidate the table offers is a rest). A sample is at rest when its whole period lies inside a
true rest (its mean conversion time half a period from either end). The gravity of a rest is
what a noise-free reading of the drawn device gives for the true attitude there, through the
pipeline's calibration: the value a long rest's mean tends to (the calibration's own offset
and gain errors included, which is what a detector's re-levelling subtracts too).

Nothing here does I/O; the pipeline never imports it (tests/test_layers.py).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from device_sim import scenarios
from device_sim.sensor import ADC_CODES, Device

from ..errors import BridgeError
from ..pipeline.calibration import Calibration
from ..pipeline.policy import ZuptConfig
from ..pipeline.units import G0, counts_to_mps2
from . import zupt


class NoLeadingRest(BridgeError):
    """The filtered samples start inside a move (a rest calibration at a low rate can take the
    whole lead rest): the tracker starts at rest, so there is no oracle for the run."""


@dataclasses.dataclass(frozen=True)
class RestTable:
    """True rests in sample indices: `spans[i]` = [first, end) of rest i, `gravity[i]` its
    specific force at rest (m/s^2, the calibrated frame). The first rest holds sample 0."""

    spans: tuple[tuple[int, int], ...]
    gravity: np.ndarray  # (R, 3)

    def __post_init__(self) -> None:
        ends = [0] + [b for _, b in self.spans]
        if not self.spans or self.spans[0][0] != 0:
            raise NoLeadingRest("the first filtered sample is not at rest (the tracker starts at rest)")
        if any(a < e or b <= a for (a, b), e in zip(self.spans, ends, strict=False)):
            raise ValueError("rests must be ascending, non-empty and apart")
        if self.gravity.shape != (len(self.spans), 3):
            raise ValueError("one gravity per rest")


def rest_table(sc: scenarios.Scenario, t: np.ndarray, period_s: float, gravity_at: GravityReading) -> RestTable:
    """The scenario's true rests over samples at times `t` (seconds, ascending, sample 0 inside
    the leading rest), each sample's period wholly inside; the rests that hold no such sample
    drop out. The leading rest has no move before it: it holds every sample up to its end (with
    a preset calibration the first sample's period starts at t = 0)."""
    half = period_s / 2
    spans: list[tuple[int, int]] = []
    grav: list[np.ndarray] = []
    for a, b in sc.rests():
        first = 0 if a <= 0.0 else int(np.searchsorted(t, a + half, side="left"))
        end = int(np.searchsorted(t, b - half, side="right"))
        if end > first:
            spans.append((first, end))
            mid = (max(a, float(t[0])) + min(b, float(t[-1]))) / 2
            grav.append(gravity_at(sc, mid))
    return RestTable(tuple(spans), np.array(grav).reshape(-1, 3))


@dataclasses.dataclass(frozen=True)
class GravityReading:
    """The drawn device's noise-free reading of the true gravity at a time (m/s^2, through the
    pipeline's calibration): sensor model as device_sim.sensor.Device.voltages, ADC as
    Device.adc before rounding (quantisation and DNL average out under the noise)."""

    device: Device
    calibration: Calibration
    temperature: tuple[float, float]  # (degC at t = 0, degC per minute), as SimBoard's

    def __call__(self, sc: scenarios.Scenario, t_s: float) -> np.ndarray:
        dev = self.device
        quiet = dataclasses.replace(dev, config=dataclasses.replace(dev.config, noise_density_g_rthz=0.0,
                                                                    adc_noise_sd_v=0.0))  # fmt: skip
        force = sc.rotations(np.array([t_s]))[0] @ np.array([0.0, 0.0, G0])
        start, ramp_per_min = self.temperature
        temp = np.array([start + ramp_per_min * max(t_s, 0.0) / 60.0])
        volts = quiet.voltages(force[None], temp, np.random.default_rng(0))[0]
        codes = volts / dev.config.adc_input_range_v * ADC_CODES * dev.adc_gain + dev.adc_offset_lsb
        zero, cpg, _ = self.calibration.arrays()
        reading: np.ndarray = counts_to_mps2(codes, zero, cpg, np.zeros(3), self.calibration.matrix())
        return reading


class TableDetector(zupt.ZuptDetector):
    """ZuptDetector's interface to the tracker, answering from a RestTable: a rest is offered
    (CANDIDATE, one sample: it starts here) at its first sample and ends (END, one sample: this
    one moves) at the first sample after it, with the table's gravity throughout. The window
    sums are kept (the tracker reads the candidate's window mean for its tilt record); the
    statistic and the learned levels are not used."""

    def __init__(self, table: RestTable, *, period_s: float, noise_var: np.ndarray,
                 config: ZuptConfig) -> None:  # fmt: skip
        super().__init__(period_s=period_s, noise_var=noise_var, gravity=table.gravity[0], config=config)
        self.table = table
        self.rest_index = 0
        self.k = -1
        # a table's rest is never taken back: the tracker's retraction window closes at once
        self.retract_n = 1

    def update(self, f: np.ndarray | tuple[float, float, float]) -> tuple[zupt.Event, int]:
        self._push(float(f[0]), float(f[1]), float(f[2]))
        self.k += 1
        spans = self.table.spans
        if self.at_rest:
            return (zupt.Event.END, 1) if self.k >= spans[self.rest_index][1] else (zupt.Event.NONE, 0)
        nxt = self.rest_index + 1
        if nxt < len(spans) and self.k >= spans[nxt][0]:
            return zupt.Event.CANDIDATE, 1
        return zupt.Event.NONE, 0

    def accept(self, run: int) -> None:
        super().accept(run)
        self.rest_index += 1
        self._grav = [float(x) for x in self.table.gravity[self.rest_index]]

    def end(self, count: int) -> None:
        grav = self._grav
        super().end(count)
        self._grav = grav  # the table's gravity, not the rest's mean without its last samples


def oracle_config(config: ZuptConfig) -> ZuptConfig:
    """The tracker's settings with the gate off: every rest the table offers is accepted and
    re-levelled to the table's gravity."""
    return dataclasses.replace(config, gate=False)


def track(f: np.ndarray, t: np.ndarray, sc: scenarios.Scenario, period_s: float, *, gravity_at: GravityReading,
          noise_var: np.ndarray, qc: float, config: ZuptConfig) -> tuple[zupt.Track, RestTable]:  # fmt: skip
    """zupt.track over specific forces `f` (N, 3) at times `t`, its decisions the scenario's
    true rests. Returns the track and the table it was told."""
    table = rest_table(sc, t, period_s, gravity_at)
    cfg = oracle_config(config)
    det = TableDetector(table, period_s=period_s, noise_var=noise_var, config=cfg)
    tr = zupt.track(f, period_s, noise_var=noise_var, gravity=table.gravity[0], qc=qc, config=cfg, detector=det)
    return tr, table
