"""The rest policy's settings (ZuptConfig) and the named presets of the one estimator.

A plain module (not compiled): the compiled estimator (estimator.py), its offline reference
(zupt.py) and the config all take the same classes. `zupt_config` is the one place that turns
a preset and a node's calibration into the settings the estimator runs with.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Final

if TYPE_CHECKING:
    from ..config import PipelineConfig

#: chi-square, 3 degrees of freedom, 99.9 %
CHI2_3DOF_999: Final = 16.27
#: The learned rest level is the median of the rest's statistic, read from a histogram of
#: log2(T / white-noise level) over [-4, 6): 64 bins of 11 % (the learned level is smoothed
#: over rests with `learn_weight` anyway, and clamped to [1, max_level] x the white level).
LEVEL_BINS: Final = 64
LEVEL_LOG2_LO: Final = -4.0
LEVEL_LOG2_SPAN: Final = 10.0


@dataclass(frozen=True, slots=True, kw_only=True)
class ZuptConfig:
    window_s: float = 0.03  # SHOE window (OpenShoe / PyShoe use 15-30 ms)
    tremor_mg: float = 0.0  # rms per axis a rest may carry beyond the sensor's noise (hand tremor, a foot's sway)
    min_rest_s: float = 0.06  # quiet windows in a row that make a candidate (with the window: ~0.09 s)
    gamma: float = 3.0  # quiet: T below gamma x the learned rest level
    exit_factor: float = 2.5  # at rest, T above exit_factor x the entry threshold ends it
    long_window_s: float = 0.3  # mean-vector exit test for slow onsets
    max_back_s: float = 3.0  # END hands at most this much of a rest back to the motion (a slow onset's drift)
    max_back_samples: int = 2000  # ...and at most this many samples (memory: 10 kHz would hold 30,000 steps)
    long_floor_mps2: float = 0.015  # ...never tighter than this (1.5 mg)
    vector_sd: float = 6.0  # vector exits: this many learned sd (per axis) of the window mean at rest
    max_level: float = 40.0  # the learned rest level never grows past this x the noise-only level
    learn_weight: float = 0.3  # weight of a new rest in the learned levels
    max_spread: float = 3.0  # learned window-mean spreads stay within this x their white-noise value
    # gate
    gate: bool = True
    gate_chi2: float = CHI2_3DOF_999
    gate_floor_mps: float = 0.002  # velocity a hand "at rest" has (tremor, drift), 1 sd
    max_tilt_deg: float = 4.0  # a candidate whose gravity moved more than this since the last rest is motion
    tilt_rate_dps: float = 5.0  # ...or more than this rate over the segment (a hand turns 1-2 deg per move)
    # a hand tilts while it moves briskly; after a gentle segment (|f - g| never above this)
    # gravity must be back where the last rest left it, within the exit test's bound
    brisk_mps2: float = 0.2
    recover_s: float = 10.0  # no rest for this long: a long candidate is accepted whatever the gate says
    recover_run_s: float = 0.3  # ...when it has lasted this long
    # A candidate this long whose acceleration has not changed (the slope of a line fitted to
    # it, per axis, within `still_sd` of its noise) is still, whatever the filter's velocity says:
    # a slow move's acceleration keeps changing (minimum jerk), a pause's does not. This is what
    # lets the filter recover after it refused a real rest.
    still_s: float = 0.8
    still_sd: float = 3.0
    # A rest re-levels gravity to its mean, so it must last until that mean measures gravity to
    # this (1 sd per axis, from the sensor's white noise): with a noisy sensor a short quiet
    # stretch (a sine's turning point under 0.17 g of noise) is not taken for a rest, whose
    # gravity would be off by more than the tilt it corrects (0: min_rest_s alone).
    gravity_resolution_mps2: float = 0.05
    # a rest longer than this levels to about its last rest_memory_s (an exponential memory):
    # a real sensor's bias drifts (a still board's: 2 mg over 100 s, beyond the long exit's floor)
    rest_memory_s: float = 10.0
    # a rest accepted against the gate (an override) keeps the board-was-moving explanation
    # alive this long, to be chosen if a later candidate contradicts the rest; its smoothed pass
    # waits as long (docs/decisions/revisable-rests.md; 0: every decision final)
    revise_s: float = 10.0
    # the tilt is taken to grow with the distance travelled (a hand turns as it moves), so the
    # re-levelling weight of each sample is the share of the segment's path behind it; the
    # model's error, 1 sd: |dg| x (relevel_model x segment length + relevel_lag_s)
    relevel_model: float = 0.05
    relevel_lag_s: float = 0.02
    # the gravity a rest leaves is itself uncertain (a short rest's mean, a tilt while still):
    # a velocity error of this x the segment's length is plausible at the next rest
    gravity_sd_mps2: float = 0.002
    zupt_sd_mps: float = 0.002
    # The published std (an honest one; docs/accuracy.md). The estimate runs with the
    # caller's qc (the pipeline's 10: a hand's tremor needs the gain); the published covariance
    # is a second filter's over the same measurements and decisions with `qc_std` (the samples
    # measure the acceleration, so the jerk only covers its change within a period: qc = 10
    # made the std 10x the error). Added to the published position variance at each accepted
    # rest (1 sd): a share of the rest's velocity correction times the segment's length (a large
    # correction says the segment's model, gravity, tilt or decisions, was off; the re-run and
    # smoother take out most of it, not all).
    qc_std: float = 0.01
    correction_share: float = 0.25
    # the sensitivity's relative sd per axis that the calibration leaves: a scale error moves the
    # position by that share of each segment's displacement (zupt_config below sets it)
    scale_sd: float = 0.0


#: Settings for a foot-mounted board (`rest_detector = "zupt-foot"`): a stance carries 15-45 mg
#: of sway and impact ringing (measured on ../shared/data's gait recordings), far above a hand's
#: tremor, and without a gyroscope a rotating foot's velocity means nothing, so no gate. Chosen
#: on those two recordings (docs/accuracy.md, "Real recordings"): not an independent test.
FOOT: Final = ZuptConfig(tremor_mg=18.0, vector_sd=10.0, long_floor_mps2=0.25, exit_factor=4.0, min_rest_s=0.1,
                         max_spread=30.0, gate=False)  # fmt: skip

#: the relative sensitivity sd left by a calibration without a six-position fit: the
#: LIS3L02AL's +-10 % as a uniform spread (0.1 / sqrt(3)); a fit leaves its own, taken as none
NOMINAL_SCALE_SD: Final = 0.1 / math.sqrt(3.0)


def zupt_config(zupt_sd_mps: float, *, fitted: bool, foot: bool = False) -> ZuptConfig:
    """The rest policy's settings for a node: hand-held (ZuptConfig's defaults) or foot-mounted
    (FOOT), its ZUPT sd, and the sensitivity's uncertainty by whether the calibration has a
    six-position fit (`fitted`). The live node and `accelbridge evaluate` both take it from here."""
    return dataclasses.replace(FOOT if foot else ZuptConfig(), zupt_sd_mps=zupt_sd_mps,
                               scale_sd=0.0 if fitted else NOMINAL_SCALE_SD)  # fmt: skip


def policy_for(cfg: PipelineConfig, *, fitted: bool, preset: str | None = None) -> ZuptConfig | None:
    """The rest policy a raw node runs with `cfg` (its [estimator] preset, or `preset`), with
    the section's tunables applied; None for the still preset (the moving window)."""
    name = cfg.estimator.preset if preset is None else preset
    if name == "still":
        return None
    return dataclasses.replace(zupt_config(cfg.zupt_sd_mps, fitted=fitted, foot=name == "foot"),
                               **cfg.estimator.overrides())  # fmt: skip
