"""Real stance phases as rests: load the gait recordings, label them from the gyroscope, score
an accelerometer-only rest detector against the labels.

The recordings (../shared/data/xio-gait-tracking/, see ../shared/data/README.md) come from a
foot-mounted NGIMU at 400 Hz: time (s), gyroscope (deg/s), accelerometer (g). Our board has no
gyroscope, so the gyroscope only labels: a rest is where |gyro| stays under 30 deg/s for at
least 0.15 s. The accelerations go through the simulator's sensor and ADC model (the LIS3L02AL
on the AT90CAN128: 204.8 counts/g around 512, clipped at +-2 g, datasheet noise, `oversample`
conversions summed per sample) into RAW_SAMPLE frames, through the CAN encoder and decoder, and
into the detectors:

* ``still``: a node with the `still` preset (its moving-window RestDetector, rest calibration
  on the first second), its published `stationary` flag;
* ``foot``: the `foot` preset's rest policy alone, offline (zupt.detect: every candidate
  accepted; no velocity gate, as the preset has none: a foot that rotates without a gyroscope
  has no meaningful velocity), on the same calibrated samples;
* ``foot-live``: a node with the `foot` preset (`[estimator] preset = "foot"`), its published
  `stationary` flag, on the same frames.

Score: a labelled rest is *found* when the detector holds rest for at least half of it; *false
rest* is detector-rest time outside every labelled rest widened by `margin_s` at each edge, as
a share of the moving (unlabelled) time; onset and end delays compare the longest detector rest
overlapping each found label with the label's edges (positive: late).
"""

from __future__ import annotations

import csv
import dataclasses
import math
import pathlib
from typing import Final

import numpy as np

from device_sim.sensor import Device, profile
from protocol import Mode, RawSample, Status, StatusFlag, decode_can, encode_can
from protocol.messages import PROTOCOL_VERSION

from .. import config as config_mod
from ..pipeline import EstimateKind
from ..pipeline.node import NodePipeline
from ..pipeline.policy import FOOT, ZuptConfig
from ..pipeline.units import G0
from . import zupt

RATE_HZ: Final = 400.0
GYRO_REST_DPS: Final = 30.0
MIN_REST_S: Final = 0.15
MARGIN_S: Final = 0.02
FULL_SCALE_G: Final = 2.0
DEFAULT_DIR: Final = pathlib.Path("../shared/data/xio-gait-tracking")
NODE: Final = 1
#: The rest policy's settings for a foot (FOOT, what `[estimator] preset = "foot"` runs).
FOOT_CONFIG: Final = FOOT


@dataclasses.dataclass(frozen=True)
class Recording:
    name: str
    t: np.ndarray  # (N,) s, uniform at RATE_HZ
    gyro_dps: np.ndarray  # (N, 3)
    accel_g: np.ndarray  # (N, 3)


def load(path: pathlib.Path) -> Recording:
    """A recording, resampled onto a uniform 400 Hz grid (it has repeated timestamps and gaps)."""
    with path.open(newline="") as fh:
        reader = csv.reader(fh)
        next(reader)
        rows = np.array([[float(x) for x in row] for row in reader if row])
    t_raw = rows[:, 0]
    keep = np.concatenate(([True], np.diff(t_raw) > 0))  # drop rows repeating the previous time
    t_raw, rows = t_raw[keep], rows[keep]
    t = np.arange(t_raw[0], t_raw[-1], 1 / RATE_HZ)
    cols = [np.interp(t, t_raw, rows[:, i]) for i in range(1, 7)]
    return Recording(path.stem, t, np.stack(cols[:3], axis=1), np.stack(cols[3:], axis=1))


def label_rests(rec: Recording, threshold_dps: float = GYRO_REST_DPS,
                min_s: float = MIN_REST_S) -> list[tuple[int, int]]:  # fmt: skip
    """[start, end) sample ranges where |gyro| < threshold for at least min_s."""
    quiet = np.linalg.norm(rec.gyro_dps, axis=1) < threshold_dps
    return [(a, b) for a, b in _runs(quiet) if (b - a) / RATE_HZ >= min_s]


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    edges = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist(), strict=True))


def to_counts(accel_g: np.ndarray, oversample: int = 8, seed: int = 0) -> np.ndarray:
    """RAW_SAMPLE sums (N, 3): an ideal LIS3L02AL (no static errors, datasheet noise) and the ADC.

    The recording's own noise is in the input already; the sensor's noise per conversion is
    what dithers the 10-bit quantisation when `oversample` conversions are summed, as on the
    board."""
    device = Device.draw(profile("noise-only"), np.random.default_rng([seed, 0x57A4]))
    rng = np.random.default_rng([seed, 0x57A5])
    force = np.clip(accel_g, -FULL_SCALE_G, FULL_SCALE_G) * G0  # the sensor saturates at its full scale
    temp = np.full(len(force), device.config.reference_temp_c)
    sums = np.zeros(force.shape, np.int64)
    for _ in range(oversample):
        sums += device.adc(device.voltages(force, temp, rng))
    return sums


@dataclasses.dataclass(frozen=True)
class Score:
    labelled: int
    found: int
    false_rest_share: float  # of moving time
    onset_delays_s: tuple[float, ...]
    end_delays_s: tuple[float, ...]
    false_of_detected: float = float("nan")  # share of the detector's rest samples outside every label

    @property
    def found_share(self) -> float:
        return self.found / self.labelled if self.labelled else float("nan")


def score(rest: np.ndarray, labels: list[tuple[int, int]], margin_s: float = MARGIN_S, skip: int = 0) -> Score:
    """Score a per-sample rest flag against labels; samples before `skip` (the calibration) are
    neither rest nor moving."""
    n = len(rest)
    labelled = np.zeros(n, bool)
    widened = np.zeros(n, bool)
    m = round(margin_s * RATE_HZ)
    for a, b in labels:
        labelled[a:b] = True
        widened[max(0, a - m) : b + m] = True
    scored = np.arange(n) >= skip
    moving = ~labelled & scored
    false_share = float(np.sum(rest & ~widened & scored)) / max(1, int(np.sum(moving)))
    false_of_detected = float(np.sum(rest & ~widened & scored)) / max(1, int(np.sum(rest & scored)))
    runs = _runs(rest)
    found, onsets, ends = 0, [], []
    for a, b in labels:
        a_s = max(a, skip)
        if b <= a_s:
            continue
        if np.mean(rest[a_s:b]) < 0.5:
            continue
        found += 1
        overlap = [(max(ra, a) - min(rb, b), ra, rb) for ra, rb in runs if ra < b and rb > a]
        _, ra, rb = min(overlap)  # the longest overlap (most negative)
        if a >= skip:
            onsets.append((ra - a) / RATE_HZ)
        ends.append((rb - b) / RATE_HZ)
    count = sum(1 for a, b in labels if b > max(a, skip))
    return Score(count, found, false_share, tuple(onsets), tuple(ends), false_of_detected)


def run_detectors(rec: Recording, oversample: int = 8, seed: int = 0, cfg: config_mod.Config | None = None,
                  detector: ZuptConfig = FOOT_CONFIG) -> dict[str, np.ndarray]:  # fmt: skip
    """Per-sample rest flags of the still preset's node, the foot preset's rest policy offline
    and the foot preset's node, same samples."""
    cfg = cfg or config_mod.parse({})
    sums = to_counts(rec.accel_g, oversample, seed)
    still = _published_flags(sums, oversample, _with_preset(cfg, "still"))
    # the foot preset's rest policy on the same counts, calibrated with the nominal analog chain (the
    # recording's device is a different one; its scale is what the NGIMU measured)
    analog = cfg.analog(NODE)
    f = (sums / oversample - np.array(analog.zero_g_counts)) / np.array(analog.counts_per_g) * G0
    cal_n = math.ceil(cfg.pipeline.calibration_s * RATE_HZ)
    rest_f = f[:cal_n]
    noise = np.maximum(np.var(rest_f, axis=0, ddof=1), (G0 / np.array(analog.counts_per_g)) ** 2 / (12 * oversample))
    foot = np.zeros(len(sums), bool)
    foot[:cal_n] = True  # the calibration rest: both pipelines take it as given
    foot[cal_n:] = zupt.detect(
        f[cal_n:], 1 / RATE_HZ, noise_var=noise, gravity=np.mean(rest_f, axis=0), config=detector
    )
    still[:cal_n] = True
    # a node running the foot preset live: it differs from `foot` (zupt.detect) where the live
    # tracker starts a rest at its latest `min_rest_s` samples (detect backdates it to the whole
    # quiet run) and where a rest is retracted; a published flag is causal (never re-written)
    live = _published_flags(sums, oversample, _with_preset(cfg, "foot"))
    live[:cal_n] = True
    return {"still": still, "foot": foot, "foot-live": live}


def _with_preset(cfg: config_mod.Config, preset: str) -> config_mod.Config:
    estimator = dataclasses.replace(cfg.pipeline.estimator, preset=preset)
    return dataclasses.replace(cfg, pipeline=dataclasses.replace(cfg.pipeline, estimator=estimator))


def _published_flags(sums: np.ndarray, oversample: int, cfg: config_mod.Config) -> np.ndarray:
    """The `stationary` flag a node with `cfg` publishes per sample (its own rest calibration,
    the nominal analog chain), fed the sums as RAW_SAMPLEs through the CAN codec."""
    pipe = NodePipeline(NODE, config=cfg.pipeline, analog=cfg.analog(NODE))
    period_us = round(1e6 / RATE_HZ)
    pipe.on_message(Status(NODE, PROTOCOL_VERSION, Mode.RAW, oversample, StatusFlag.STREAMING, period_us), 0.0)
    flags = np.zeros(len(sums), bool)
    for k, (x, y, z) in enumerate(sums.tolist()):
        can_id, data = encode_can(RawSample(NODE, k & 0xFFFF, x, y, z))
        msg = decode_can(can_id, data)
        assert isinstance(msg, RawSample)
        for est in pipe.on_message(msg, k / RATE_HZ):
            if est.kind == EstimateKind.FILTERED:
                flags[k] = est.stationary
    return flags


def evaluate_dir(directory: pathlib.Path, oversample: int = 8, seed: int = 0) -> dict[str, dict[str, Score]]:
    """Scores per recording (file stem) and detector."""
    out: dict[str, dict[str, Score]] = {}
    cfg = config_mod.parse({})
    skip = math.ceil(cfg.pipeline.calibration_s * RATE_HZ)
    for path in sorted(directory.glob("*.csv")):
        rec = load(path)
        labels = label_rests(rec)
        flags = run_detectors(rec, oversample, seed, cfg)
        out[rec.name] = {name: score(flag, labels, skip=skip) for name, flag in flags.items()}
    return out


def markdown(scores: dict[str, dict[str, Score]]) -> str:
    lines = ["| recording | detector | rests (>= 0.15 s) | found | false rest (of moving time) | "
             "false rest (of detected rest) | onset delay median / max (ms) | end delay median / min..max (ms) |",
             "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for rec, per in scores.items():
        for name, s in per.items():
            on = np.array(s.onset_delays_s) * 1e3
            end = np.array(s.end_delays_s) * 1e3
            on_txt = f"{np.median(on):.0f} / {on.max():.0f}" if len(on) else "-"
            end_txt = f"{np.median(end):.0f} / {end.min():.0f}..{end.max():.0f}" if len(end) else "-"
            lines.append(f"| {rec} | {name} | {s.labelled} | {s.found} ({100 * s.found_share:.0f} %) | "
                         f"{100 * s.false_rest_share:.1f} % | {100 * s.false_of_detected:.1f} % | {on_txt} | {end_txt} |")  # fmt: skip
    return "\n".join(lines) + "\n"
