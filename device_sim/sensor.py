"""The LIS3L02AL accelerometer and the AT90CAN128's 10-bit ADC, as a numeric model.

Input: specific force in the sensor frame (m/s^2) and temperature at each conversion time.
Output: 10-bit ADC codes. Each error source of the seed paper and the datasheet is a field of
SensorConfig; `profile(name)` gives the named sets, and any field can be overridden. Per-device
errors (zero-g, sensitivity, cross-axis, non-linearity, ADC offset/gain/INL) are drawn once per
node from the run's seed; noise is drawn per conversion from a separate stream, so changing
the noise does not change the device.

Numbers (LIS3L02AL datasheet, Vdd 3.3 V; seed paper section 4): zero-g Vdd/2 +-6 %,
sensitivity Vdd/5 per g +-10 %, sensitivity tempco 0.01 %/degC, zero-g tempco +-0.5 mg/degC,
noise density 50 ug/sqrt(Hz), non-linearity +-0.3 % FS typical (1.5 % max), cross-axis +-2 %.
ADC: 3.3 V range divided down to the 2.56 V reference, so 1 code = 3.3 V / 1024.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any, Final

import numpy as np

G0: Final = 9.80665  # m/s^2 per g
ADC_CODES: Final = 1024
ADC_MAX: Final = ADC_CODES - 1


@dataclass(frozen=True, slots=True)
class SensorConfig:
    vdd_v: float = 3.3
    full_scale_g: float = 2.0
    # per-device static errors; *_max are bounds of a uniform draw, *_sd of a Gaussian one
    zero_g_error_max: float = 0.06  # fraction of Vdd/2
    zero_g_error_sd: float = 0.0  # volts (the paper's model: 0.099 V)
    sensitivity_error_max: float = 0.10  # fraction of Vdd/5
    sensitivity_error_sd: float = 0.0  # volts (the paper's model: 0.066 V)
    cross_axis_max: float = 0.02  # fraction coupled from each other axis
    nonlinearity_fs: float = 0.003  # peak deviation as a fraction of full scale
    mount_tilt_max_deg: float = 0.5  # mounting tilt about a random horizontal axis
    # temperature
    sensitivity_tempco_per_c: float = 0.0001  # 0.01 %/degC
    zero_g_tempco_max_g_per_c: float = 0.0005  # +-0.5 mg/degC, drawn per axis
    reference_temp_c: float = 25.0
    # noise
    noise_density_g_rthz: float = 50e-6
    bandwidth_hz: float = 1500.0  # single-pole; noise bandwidth is pi/2 of this
    sample_noise_g: float = 0.0  # white noise per OUTPUT sample (the paper's Kalman experiment: 0.166 g)
    # ADC
    adc_input_range_v: float = 3.3  # the divider maps this onto the reference
    adc_offset_max_lsb: float = 1.0
    adc_gain_error_max: float = 0.002
    adc_noise_sd_v: float = 0.0  # the paper's model: 0.0025 V
    adc_dnl_sd_lsb: float = 0.0  # per-code width error; INL is its running sum
    saturate: bool = True

    def with_overrides(self, overrides: dict[str, Any]) -> SensorConfig:
        known = {f.name: f.type for f in fields(self)}
        clean: dict[str, Any] = {}
        for key, value in overrides.items():
            if key not in known:
                raise KeyError(key)
            clean[key] = bool(value) if known[key] in ("bool", bool) else float(value)
        return replace(self, **clean)


PROFILES: Final[dict[str, str]] = {
    "datasheet": "LIS3L02AL + AT90CAN128 ADC with the datasheet's typical errors (default)",
    "ideal": "no error source at all: exact sensitivity, no noise, ADC quantisation only",
    "paper": "the seed's Kalman experiment: ideal sensor plus 0.166 g white noise per sample",
    "paper-errors": "the seed's error simulation: Gaussian zero-g 0.099 V, sensitivity 0.066 V, ADC 0.0025 V",
    "noise-only": "datasheet noise and quantisation, no static errors (a calibrated device)",
}

_IDEAL: Final = SensorConfig(
    zero_g_error_max=0.0,
    sensitivity_error_max=0.0,
    cross_axis_max=0.0,
    nonlinearity_fs=0.0,
    mount_tilt_max_deg=0.0,
    sensitivity_tempco_per_c=0.0,
    zero_g_tempco_max_g_per_c=0.0,
    noise_density_g_rthz=0.0,
    adc_offset_max_lsb=0.0,
    adc_gain_error_max=0.0,
)


def profile(name: str) -> SensorConfig:
    if name == "datasheet":
        return SensorConfig()
    if name == "ideal":
        return _IDEAL
    if name == "paper":
        return replace(_IDEAL, sample_noise_g=0.166)
    if name == "paper-errors":
        return replace(_IDEAL, zero_g_error_sd=0.099, sensitivity_error_sd=0.066, adc_noise_sd_v=0.0025)
    if name == "noise-only":
        return replace(_IDEAL, noise_density_g_rthz=SensorConfig().noise_density_g_rthz)
    raise KeyError(name)


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rotation: np.ndarray = np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)
    return rotation


@dataclass(frozen=True)
class Device:
    """One drawn device: the static errors of a particular board, in volts and fractions."""

    config: SensorConfig
    zero_g_v: np.ndarray  # (3,) output at 0 g, 25 degC
    sensitivity_v_per_g: np.ndarray  # (3,)
    coupling: np.ndarray  # (3, 3): identity plus cross-axis terms
    mount: np.ndarray  # (3, 3) rotation from the board frame to the sensor frame
    nonlinearity_sign: np.ndarray  # (3,) +-1
    zero_g_tempco_g_per_c: np.ndarray  # (3,)
    adc_offset_lsb: float
    adc_gain: float
    adc_thresholds: np.ndarray | None  # (1023,) transition levels in LSB, None for an ideal ladder

    @classmethod
    def draw(cls, config: SensorConfig, rng: np.random.Generator) -> Device:
        half, sens = config.vdd_v / 2, config.vdd_v / 5

        def u(bound: float, n: int = 3) -> np.ndarray:  # local shorthand: n uniform draws in +-bound
            return rng.uniform(-bound, bound, n)

        zero = half * (1 + u(config.zero_g_error_max)) + rng.normal(0, 1, 3) * config.zero_g_error_sd
        gain = sens * (1 + u(config.sensitivity_error_max)) + rng.normal(0, 1, 3) * config.sensitivity_error_sd
        coupling = np.eye(3) + (u(config.cross_axis_max, 9).reshape(3, 3) * (1 - np.eye(3)))
        tilt_axis = np.array([*rng.normal(0, 1, 2), 0.0])
        tilt = math.radians(rng.uniform(0, config.mount_tilt_max_deg))
        mount = _rotation(tilt_axis, tilt) if tilt > 0 else np.eye(3)
        thresholds = None
        if config.adc_dnl_sd_lsb > 0:
            widths = 1 + rng.normal(0, config.adc_dnl_sd_lsb, ADC_MAX - 1).clip(-0.9, 3)
            thresholds = 0.5 + np.concatenate(([0.0], np.cumsum(widths)))
            thresholds *= (ADC_MAX - 0.5 - 0.5) / (thresholds[-1] - 0.5) if thresholds[-1] != 0.5 else 1
        return cls(
            config=config,
            zero_g_v=zero,
            sensitivity_v_per_g=gain,
            coupling=coupling,
            mount=mount,
            nonlinearity_sign=rng.choice([-1.0, 1.0], 3),
            zero_g_tempco_g_per_c=u(config.zero_g_tempco_max_g_per_c),
            adc_offset_lsb=float(u(config.adc_offset_max_lsb, 1)[0]),
            adc_gain=float(1 + u(config.adc_gain_error_max, 1)[0]),
            adc_thresholds=thresholds,
        )

    def voltages(
        self, force_board: np.ndarray, temp_c: np.ndarray, rng: np.random.Generator, extra_noise_g: float = 0.0
    ) -> np.ndarray:
        """Sensor output in volts for specific forces (..., 3) in the board frame, m/s^2.

        `extra_noise_g` adds white noise per conversion (the board scales the profile's
        per-sample noise by sqrt(oversample) so that the averaged sample has the asked spread).
        """
        cfg = self.config
        f_g = (force_board @ self.mount.T) @ self.coupling.T / G0
        if extra_noise_g:
            f_g = f_g + rng.normal(0.0, extra_noise_g, f_g.shape)
        if cfg.nonlinearity_fs:
            u = np.clip(f_g / cfg.full_scale_g, -1.5, 1.5)
            # u^3 - u peaks at 2/(3*sqrt 3) = 0.385 inside +-FS and is 0 at 0 and +-FS
            f_g = f_g + self.nonlinearity_sign * cfg.nonlinearity_fs * cfg.full_scale_g * (u**3 - u) / 0.3849
        dt = (temp_c - cfg.reference_temp_c)[..., None]
        if cfg.noise_density_g_rthz:
            sd = cfg.noise_density_g_rthz * math.sqrt(math.pi / 2 * cfg.bandwidth_hz)
            f_g = f_g + rng.normal(0.0, sd, f_g.shape)
        sens = self.sensitivity_v_per_g * (1 + cfg.sensitivity_tempco_per_c * dt)
        zero = self.zero_g_v + self.zero_g_tempco_g_per_c * dt * self.sensitivity_v_per_g
        volts: np.ndarray = zero + sens * f_g
        if cfg.adc_noise_sd_v:
            volts = volts + rng.normal(0.0, cfg.adc_noise_sd_v, volts.shape)
        return volts

    def adc(self, volts: np.ndarray) -> np.ndarray:
        """10-bit codes for input voltages; rounding to nearest (first transition at 0.5 LSB)."""
        lsb = volts / self.config.adc_input_range_v * ADC_CODES * self.adc_gain + self.adc_offset_lsb
        if self.adc_thresholds is not None:
            codes = np.searchsorted(self.adc_thresholds, lsb)
        else:
            codes = np.floor(lsb + 0.5)
        if self.config.saturate:
            codes = np.clip(codes, 0, ADC_MAX)
        return codes.astype(np.int64)

    def counts_per_g(self) -> np.ndarray:
        return self.sensitivity_v_per_g / self.config.adc_input_range_v * ADC_CODES * self.adc_gain
