"""A floating-point replica of the seed paper's Simulink Kalman experiment ("the
paper's table"): no sensor model, no ADC, no quantisation, no calibration.

Truth: 1 Hz sinusoids of 1 g amplitude on x, y and z from rest (paper_sine_xyz without its lead
rest), 10 s. Measurement: truth acceleration plus white noise, sampled at the rate. The filter
is the paper's configuration as evaluate.py's `paper-kf` replicates it: three [p, v, a] axes
(kalman.AxisKalman), accelerations observed only, P0 = I, qc = R = the per-sample noise
variance. Beside it, plain double integration (trapezoid) of the same samples.

Two readings of the paper's "0.166 g" noise:

* ``sample``: 0.166 g is the standard deviation of every sample, whatever the rate (what
  evaluate's `paper` profile does);
* ``blwn``: 0.166 is the *noise power* of Simulink's Band-Limited White Noise block, whose
  samples have variance power / Ts = power x rate. With the power in g^2/Hz the per-sample sd is
  0.166 g x sqrt(rate) (``blwn-g``: 0.166 read as sqrt(power), so power = 0.166^2 g^2/Hz), or
  with the power itself 0.166 (m/s^2)^2/Hz (``blwn-si``).
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np

from ..pipeline.units import G0
from .kalman import A, AxisKalman, P

DURATION_S: Final = 10.0
FREQ_HZ: Final = 1.0
NOISE: Final = 0.166
READINGS: Final = ("sample", "blwn-g", "blwn-si")


def sample_sd_mps2(reading: str, rate_hz: float) -> float:
    if reading == "sample":
        return NOISE * G0
    if reading == "blwn-g":
        return NOISE * G0 * math.sqrt(rate_hz)
    if reading == "blwn-si":
        return math.sqrt(NOISE * rate_hz)
    raise KeyError(reading)


def run(rate_hz: float, reading: str, seed: int) -> tuple[float, float, float]:
    """Final errors (m): the paper's KF in 3-D, double integration in 3-D, the KF's mean
    |error| per axis."""
    dt = 1 / rate_hz
    n = round(DURATION_S * rate_hz)
    t = np.arange(n + 1) * dt
    w = 2 * math.pi * FREQ_HZ
    acc = G0 * np.sin(w * t)
    pos = G0 / w * (t - np.sin(w * t) / w)
    sd = sample_sd_mps2(reading, rate_hz)
    rng = np.random.default_rng([seed, 0x9A9E])
    z = acc[:, None] + rng.normal(0.0, sd, (n + 1, 3))
    var = sd * sd
    kf = AxisKalman.at_rest(var, np.ones(3), 1.0, 1.0)
    for k in range(n + 1):
        if k:
            kf.predict(dt)
        kf.update(A, z[k], np.full(3, var))
    kf_axes = np.abs(kf.x[:, P] - pos[-1])
    kf_err = float(np.linalg.norm(kf_axes))
    vel = np.concatenate([np.zeros((1, 3)), np.cumsum((z[1:] + z[:-1]) / 2 * dt, axis=0)])
    p_int = np.sum((vel[1:] + vel[:-1]) / 2 * dt, axis=0)
    return kf_err, float(np.linalg.norm(p_int - pos[-1])), float(kf_axes.mean())


def table(rates: list[float], seeds: int) -> str:
    from .harness import PAPER_TABLE  # the published figures live beside the other replication

    head = "| rate (Hz) | paper's table (m) | " + " | ".join(
        f"{r}: KF 3-D / double int. 3-D / KF per axis (m)" for r in READINGS) + " |"  # fmt: skip
    lines = [head, "|---|---|" + "---|" * len(READINGS)]
    for rate in rates:
        cells = [f"{rate:g}", f"{PAPER_TABLE.get(int(rate), '-')}"]
        for reading in READINGS:
            res = np.array([run(rate, reading, s) for s in range(seeds)])
            cells.append(f"{res[:, 0].mean():.3g} / {res[:, 1].mean():.3g} / {res[:, 2].mean():.3g}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
