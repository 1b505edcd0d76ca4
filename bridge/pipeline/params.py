"""FilterParams: everything the estimator (estimator.py) is told about one node, computed once.

node.py builds one from the pipeline config, the node's period and oversample and its
calibration (`FilterParams.raw`, `FilterParams.position`) whenever it starts an estimator or
retimes one, and hands it over whole: the estimator reads it into typed fields and never looks
at the config itself. A plain module (not compiled): the compiled and the interpreted estimator
take the same class.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

from ..config import PipelineConfig
from .policy import ZuptConfig

#: The rest policy's re-run of an accepted rest's segment: at least this many filter steps per
#: later sample (more where it must catch up before the rest is final: estimator.Tracker). A
#: step of both filters costs about 0.45 us compiled (docs/decisions/bounded-rerun.md).
RERUN_STEPS_PER_CALL: Final = 256


@dataclass(frozen=True, slots=True)
class FilterParams:
    qc: float  # white-noise jerk spectral density, (m/s^3)^2/Hz
    r: tuple[float, float, float]  # measurement variance per axis: (m/s^2)^2 raw, m^2 position
    zupt_var: float  # zero-velocity update variance, (m/s)^2
    bias_walk2: float  # bias random walk squared, (m/s^2)^2 per s
    period_s: float
    window: int  # rest detector window, samples (>= 2)
    rest_min_samples: int  # a rest lasts at least this many samples
    rest_accel: float  # |mean acceleration| bound of a rest, m/s^2
    var_bound: float  # summed variance bound of a rest, (m/s^2)^2
    smoothing: bool
    history_steps: int  # the smoother's history, steps (>= 2); set_history_steps changes it later
    smooth_steps: int  # smoothing work per filter step (node.SMOOTH_STEPS_PER_CALL)
    oversample: int = 1  # conversions per RAW_SAMPLE (raw mode)
    zero: tuple[float, float, float] = (0.0, 0.0, 0.0)  # zero-g counts (raw mode)
    counts_per_g: tuple[float, float, float] = (1.0, 1.0, 1.0)
    gravity: tuple[float, float, float] = (0.0, 0.0, 0.0)  # g, sensor frame
    g_per_count: tuple[float, ...] | None = None  # 9 values, row-major: a six-position fit's inverse
    preset: str = "still"  # the preset's name (config.PRESETS), reported in the node's state
    policy: ZuptConfig | None = None  # the rest policy's settings: estimator.MotionEstimator runs it (node.py chooses)
    rerun_steps: int = RERUN_STEPS_PER_CALL  # the rest policy's re-run work per filter step, at least

    @staticmethod
    def rest_bounds(cfg: PipelineConfig, accel_var: tuple[float, float, float], window: int) -> tuple[float, float]:
        """(rest_accel, var_bound) for a noise of `accel_var` per axis: the mean of `window`
        noisy samples wanders by sqrt(var/window), which must never be called motion."""
        total = float(sum(accel_var))
        return cfg.rest_accel_mps2 + 3.0 * math.sqrt(total / window), cfg.rest_var_factor * total
