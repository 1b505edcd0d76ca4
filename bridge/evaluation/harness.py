"""The evaluation harness behind `accelbridge evaluate` (bridge/cli/evaluate.py): how far each estimator ends from the simulator's truth, per sampling rate.

For every rate and seed a simulated board runs the scenario twice from the same random draw
(same device, same noise): once in RAW mode and once in POSITION mode (the firmware integrating
on board). Every frame goes through the protocol encoder and decoder, exactly as on a bus, and
then through:

  (a) firmware  the seed's method: the board's integer trapezoid integration with its dead band
                and movement-end check, converted to metres (POSITION frames)
  (b) paper-kf  the seed's Kalman configuration replicated: 9 states, accelerations observed only,
                P0 = I, R = Q's scale (qc = sd^2 of the paper's 0.166 g per sample), no rest handling
  (c) filtered  the bridge's real-time filter (the live `position` topic)
  (d) smoothed  the bridge's output after RTS smoothing of each motion segment ending in a rest
                (filtered where no segment has ended)
  (e) floor     the white-noise floor: double integration of the measured per-sample noise s_a
                gives s_a * T^1.5 * sqrt(dt/3) per axis after T seconds of motion; the mean 3-D
                norm of three such axes is 2*sqrt(2/pi) (about 1.60) times that
  (f) oracle    with `--oracle-rests`: the rest policy's offline reference (bridge/evaluation/zupt.py's
                tracker) told the simulator's true rests and the true gravity at each
                (bridge/evaluation/oracle.py): every rest decision right; every method is also
                shown against it
  (g) PRESET-   with `--also PRESET`: a second live pipeline over the same frames with that
      filtered, preset of the estimator (handheld, foot, still)
      smoothed

Printed per rate: mean and spread (sd over seeds) of the final 3-D error and of the RMS 3-D
error over the run (metres). `--out` writes the table as Markdown or CSV, `--plot DIR` PNG
figures like the paper's (position observed vs expected per axis, error over time).
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
from collections.abc import Iterable
from typing import Any, Final

import numpy as np

from device_sim import scenarios
from device_sim.board import SimBoard, Timing
from device_sim.sensor import ADC_CODES, SensorConfig, profile
from protocol import Axis, Mode, Position, RawSample, decode_can, encode_can

from .. import config as config_mod
from ..core.dispatch import Dispatcher
from ..errors import UsageError
from ..pipeline import EstimateKind, NodePipeline
from ..pipeline.calibration import Calibration, CalibrationStore
from ..pipeline.policy import policy_for
from ..pipeline.six_position import FaceCollector
from ..pipeline.units import G0, counts_to_mps2, integrator_to_m, mean_counts
from . import oracle
from .kalman import A, AxisKalman

DEFAULT_RATES: Final = (1, 5, 10, 25, 50, 100, 500, 1000)
CALIBRATIONS: Final = ("rest", "six-position", "truth")
METHODS: Final = ("firmware", "paper-kf", "filtered", "smoothed", "floor", "floor+cal")
#: with `--also PRESET`: that preset's live pipeline over the same frames
NEW_METHODS: Final = tuple(f"{p}-{kind}" for p in config_mod.PRESETS for kind in ("filtered", "smoothed"))
#: with `--oracle-rests`: zupt.py's tracker told the true rests and gravity (bridge/evaluation/oracle.py)
ORACLE_METHODS: Final = ("oracle-filtered", "oracle-smoothed")
#: the oracle's targets: a mean within this factor of the oracle's; no seed beyond the larger of
#: SEED_FACTOR x its own oracle and its oracle + SEED_MARGIN_M
MEAN_FACTOR: Final = 1.5
SEED_FACTOR: Final = 3.0
SEED_MARGIN_M: Final = 0.005
PRESETS: Final = config_mod.PRESETS
PAPER_NOISE_G: Final = 0.166
PAPER_TABLE: Final = {1: 98.3, 5: 44.9, 10: 20.6, 25: 26.5, 50: 21.9, 100: 29.4, 500: 25.4, 1000: 26.5}
EPOCH: Final = 1_700_000_000.0
NODE: Final = 1
MEAN_NORM_3D: Final = 2 * math.sqrt(2 / math.pi)
AXES: Final = ("x", "y", "z")
#: an honest std (per axis, every sample): this share of the samples within 2 std, and the
#: median |error| / std in this range (a Gaussian: 95.4 %, 0.67)
COVER_RANGE: Final = (0.90, 0.99)
MEDIAN_RANGE: Final = (0.4, 1.0)


@dataclasses.dataclass
class Run:
    """One rate and seed: per method the error over time and the truth."""

    rate: float
    seed: int
    t: np.ndarray  # (N,) seconds since the run start, samples after calibration
    truth: np.ndarray  # (N, 3)
    estimates: dict[str, np.ndarray]  # method -> (N, 3)
    floor_axis: float  # per-axis sd of the white-noise floor at the end
    bias_axis: float  # per-axis sd of the position error a rest calibration's bias leaves at the end
    path_m: float | None
    stds: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)  # method -> (N, 3) published std
    onset_delays_s: list[float] = dataclasses.field(default_factory=list)  # first --also preset: rest ends after onsets
    #: with the oracle: the true rests it was told and the rests its tracker kept ([start, end) sample
    #: indices from the first filtered sample; the first is the calibration's, the last may be open)
    oracle_told: list[tuple[int, int]] = dataclasses.field(default_factory=list)
    oracle_found: list[tuple[int, int]] = dataclasses.field(default_factory=list)
    #: with the oracle: why this run has none (its oracle columns are NaN), or ""
    oracle_note: str = ""

    def coverage(self, method: str) -> tuple[float, float]:
        """(share of samples and axes with |error| <= 2 std, median of |error| / std)."""
        err = np.abs(self.estimates[method] - self.truth)
        std = np.maximum(self.stds[method], 1e-12)
        return float(np.mean(err <= 2 * std)), float(np.median(err / std))

    def final(self, method: str) -> float:
        if method == "floor":
            return MEAN_NORM_3D * self.floor_axis
        if method == "floor+cal":
            return MEAN_NORM_3D * math.hypot(self.floor_axis, self.bias_axis)
        return float(np.linalg.norm(self.estimates[method][-1] - self.truth[-1]))

    def rms(self, method: str) -> float:
        if method.startswith("floor"):
            return float("nan")
        err = np.linalg.norm(self.estimates[method] - self.truth, axis=1)
        return float(np.sqrt(np.mean(err**2)))


def _wire(frames: Iterable[tuple[float, Any]]) -> Iterable[tuple[float, Any]]:
    """Every frame through the CAN encoder and decoder: no shortcut around the protocol."""
    for t, msg in frames:
        can_id, data = encode_can(msg)
        yield EPOCH + t, decode_can(can_id, data)


def truth_calibration(board: SimBoard, sc: scenarios.Scenario, oversample: int) -> Calibration:
    """What a perfect linear calibration would find: the drawn device's own zero-g, its whole
    sensitivity matrix (per-axis gain, cross-axis coupling and mounting rotation, so estimates
    are in the board's frame) and the gravity it reads at the start (the scenario's attitude at
    t = 0). Non-linearity is the one static error no linear calibration takes out."""
    dev = board.device
    codes_per_v = ADC_CODES / dev.config.adc_input_range_v * dev.adc_gain
    zero = dev.zero_g_v * codes_per_v + dev.adc_offset_lsb
    force = sc.specific_force(np.array([0.0]))[0]
    gravity = force / G0
    sensitivity = np.diag(dev.counts_per_g()) @ dev.coupling @ dev.mount  # counts = zero + S g
    noise_g = dev.config.sample_noise_g**2 + (dev.config.noise_density_g_rthz**2 * math.pi / 2 * dev.config.bandwidth_hz
                                              + (1 / 12) / dev.counts_per_g()**2) / oversample  # fmt: skip
    return Calibration(tuple(zero), tuple(dev.counts_per_g()), tuple(gravity), tuple(np.broadcast_to(noise_g * G0**2, 3)),
                       oversample, "truth", True, 0.0, 0.0,
                       tuple(float(v) for v in np.linalg.inv(sensitivity).ravel()))  # fmt: skip


def six_position_calibration(cfg: config_mod.Config, sensor: SensorConfig, timing: Timing, seed: int) -> Calibration:
    """`accelbridge calibrate`'s fit, on the simulator's tumble of the same device (same seed and
    node draw the same errors), through the protocol as live."""
    board = SimBoard(node=NODE, scenario=scenarios.tumble(), sensor=sensor, timing=timing, seed=seed)
    collector = FaceCollector(cfg, NODE, hold_s=1.0)
    for _, event in _wire(board.advance(scenarios.tumble().duration_s)):
        collector.feed(event)
    if len(collector.faces) < 6:
        raise UsageError(f"six-position: only {len(collector.faces)} faces found in the tumble")
    return collector.fit()


def evaluation_dispatcher(cfg: config_mod.Config, node: int, *, preset: Calibration | None = None,
                          six_position: Calibration | None = None) -> Dispatcher:  # fmt: skip
    """A Dispatcher whose `node` starts with the calibrations the evaluation knows: `preset` (the
    simulator's truth: no rest calibration at all) and `six_position` (a fit of the same device);
    nothing is read from or written to a state directory."""
    store = CalibrationStore(None)
    dispatcher = Dispatcher(cfg, store=store)
    dispatcher.add_pipeline(NodePipeline(node, config=cfg.pipeline, analog=cfg.analog(node), store=store,
                                         preset=preset, six_position=six_position))  # fmt: skip
    return dispatcher


def run_case(scenario_name: str, sensor_name: str | SensorConfig, rate: float, seed: int, duration: float | None,
             oversample: int, cfg: config_mod.Config, calibration: str = "rest",
             temp_ramp: float = 0.0, also: tuple[str, ...] = (), oracle_rests: bool = False,
             preset: str | None = None) -> Run:  # fmt: skip
    """One rate and seed. `preset` replaces the config's [estimator] preset for the pipeline
    (methods filtered, smoothed); each of `also` runs as a second pipeline over the same frames
    (methods PRESET-filtered, PRESET-smoothed)."""
    if preset is not None:
        cfg = with_preset(cfg, preset)
    sc = scenarios.get(scenario_name, seed=seed, duration_s=duration)
    dur = duration if duration is not None else sc.duration_s
    period_us = round(1e6 / rate)
    n = max(1, min(oversample, 64))
    sensor = profile(sensor_name) if isinstance(sensor_name, str) else sensor_name

    def board(mode: Mode) -> SimBoard:
        return SimBoard(node=NODE, scenario=sc, sensor=sensor, timing=Timing(period_us, n), mode=mode, seed=seed,
                        temperature=(25.0, temp_ramp))  # fmt: skip

    raw_board = board(Mode.RAW)
    raw_frames = list(_wire(raw_board.advance(dur)))
    truth = {row.seq: np.array(row.position) for row in raw_board.truth}
    t_of = {row.seq: row.t for row in raw_board.truth}

    given = truth_calibration(raw_board, sc, n) if calibration == "truth" else None
    six = six_position_calibration(cfg, sensor, Timing(period_us, n), seed) if calibration == "six-position" else None
    filtered, smoothed, std, dispatcher = _live(cfg, raw_frames, given, six)
    raws = [event for _, event in raw_frames if isinstance(event, RawSample)]
    pipe = dispatcher.pipelines[NODE]
    if pipe.calibration is None or not filtered:
        raise UsageError(f"rate {rate} Hz: the run is too short for the {cfg.pipeline.calibration_s} s calibration")
    seqs = sorted(filtered)
    period = period_us * 1e-6

    # (b) the paper's Kalman filter on the same calibrated accelerations
    zero, cpg, gravity = pipe.calibration.arrays()
    qc_paper = (PAPER_NOISE_G * G0) ** 2
    kf = AxisKalman.at_rest(qc_paper, np.ones(3), 1.0, 1.0)
    paper: dict[int, np.ndarray] = {}
    first = seqs[0]
    for msg in raws:
        if msg.seq < first:
            continue
        if msg.seq > first:
            kf.predict(period)
        accel = counts_to_mps2(mean_counts((msg.x, msg.y, msg.z), n), zero, cpg, gravity, pipe.calibration.matrix())
        kf.update(A, accel, np.full(3, qc_paper))
        paper[msg.seq] = kf.x[:, 0].copy()

    # (a) the firmware's own integration, same device and noise
    pos_board = board(Mode.POSITION)
    firmware: dict[int, list[float]] = {}
    for _, event in _wire(pos_board.advance(dur)):
        if isinstance(event, Position):
            firmware.setdefault(event.seq, [0.0, 0.0, 0.0])[int(event.axis)] = event.value
    fw_cpg = np.array(cfg.analog(NODE).counts_per_g)

    others = [(name, _live(with_preset(cfg, name), raw_frames, given, six)) for name in also]
    keep = [s for s in seqs if s in firmware and s in paper and all(s in o[0] for _, o in others)]
    by_method = {
        "firmware": np.array([integrator_to_m(np.array(firmware[s]), fw_cpg, period, 2) for s in keep]),
        "paper-kf": np.array([paper[s] for s in keep]),
        "filtered": np.array([filtered[s] for s in keep]),
        "smoothed": np.array([smoothed.get(s, filtered[s]) for s in keep]),
    }
    stds = {
        "filtered": np.array([std["filtered"][s] for s in keep]),
        "smoothed": np.array([std["smoothed"].get(s, std["filtered"][s]) for s in keep]),
    }
    samples, f = _specific_forces(pipe.calibration, raws, keep, n)
    onsets: list[float] = []
    for i, (name, (o_filtered, o_smoothed, o_std, _)) in enumerate(others):
        by_method[f"{name}-filtered"] = np.array([o_filtered[s] for s in keep])
        by_method[f"{name}-smoothed"] = np.array([o_smoothed.get(s, o_filtered[s]) for s in keep])
        stds[f"{name}-filtered"] = np.array([o_std["filtered"][s] for s in keep])
        stds[f"{name}-smoothed"] = np.array([o_std["smoothed"].get(s, o_std["filtered"][s]) for s in keep])
        if i == 0:
            flags = np.array([o_std["stationary"].get(s, False) for s in keep], bool)
            onsets = _onset_delays(sc, np.array([t_of[s] for s in keep]), flags)
    told: list[tuple[int, int]] = []
    found: list[tuple[int, int]] = []
    oracle_note = ""
    if oracle_rests:
        reading = oracle.GravityReading(raw_board.device, pipe.calibration, (25.0, temp_ramp))
        try:
            tr, table = oracle.track(f, np.array([t_of[m.seq] for m in samples]), sc, period, gravity_at=reading,
                                     noise_var=pipe.calibration.noise_var_for(n), qc=cfg.pipeline.qc,
                                     config=_oracle_policy(cfg, pipe.calibration.matrix() is not None))  # fmt: skip
        except oracle.NoLeadingRest:
            # no floor to hold the run against: its oracle columns are NaN (shown as "nan")
            oracle_note = (f"{rate:g} Hz, seed {seed}: no oracle: the first filtered sample (t = "
                           f"{t_of[keep[0]]:.2f} s) is past the lead rest, which the calibration took")  # fmt: skip
            blank = np.full((len(keep), 3), np.nan)
            by_method.update({"oracle-filtered": blank, "oracle-smoothed": blank})
            stds.update({"oracle-filtered": blank, "oracle-smoothed": blank})
        else:
            index = {m.seq: i for i, m in enumerate(samples)}
            rows = [index[s] for s in keep]
            by_method.update({"oracle-filtered": tr.filtered[rows], "oracle-smoothed": tr.smoothed[rows]})
            stds.update({"oracle-filtered": tr.std_filtered[rows], "oracle-smoothed": tr.std_smoothed[rows]})
            told, found = list(table.spans), list(tr.rests)
    times = np.array([t_of[s] for s in keep])
    s_a = float(np.sqrt(np.mean(pipe.calibration.noise_var_for(n))))
    moving = max(0.0, times[-1] - scenarios.REST_S)
    floor = s_a * moving**1.5 * math.sqrt(period / 3)
    # a rest calibration averages the lead rest: its mean keeps s_a / sqrt(N) of bias, which
    # grows as b T^2 / 2 (zero when the calibration is given)
    rest_samples = scenarios.REST_S / period
    bias = 0.0 if calibration == "truth" else s_a / math.sqrt(rest_samples) * moving**2 / 2
    return Run(
        rate,
        seed,
        times,
        np.array([truth[s] for s in keep]),
        by_method,
        floor,
        bias,
        getattr(sc, "path_length_m", None),
        stds,
        onsets,
        told,
        found,
        oracle_note,
    )


def _onset_delays(sc: scenarios.Scenario, t: np.ndarray, rest: np.ndarray) -> list[float]:
    """Per motion onset of the scenario (a move's start after a rest, tremor aside): seconds
    from the onset to the first sample the new detector no longer calls rest (negative: early)."""
    traj = sc.trajectory.parts[0] if isinstance(sc.trajectory, scenarios.Sum) else sc.trajectory
    if not isinstance(traj, scenarios.Piecewise):
        return []
    still = [bool(np.all(c[1:] == 0)) for c in traj.coeffs]
    out = []
    for seg in range(1, len(still)):
        if not (still[seg - 1] and not still[seg]):
            continue
        onset, rest_from = float(traj.starts[seg]), float(traj.starts[seg - 1])
        i, i0 = int(np.searchsorted(t, onset)), int(np.searchsorted(t, rest_from))
        if i >= len(t) or not rest[i0:i].any():
            continue  # the rest before it was missed: no onset to detect (scored as a missed rest)
        if rest[i - 1]:
            moving = np.flatnonzero(~rest[i:])
            if len(moving):
                out.append(float(t[i + moving[0]] - onset))
        else:  # the rest ended before the move began
            last = i0 + int(np.flatnonzero(rest[i0:i])[-1])
            out.append(float(t[last + 1] - onset))
    return out


Arrays = dict[str, np.ndarray]


def _specific_forces(cal: Calibration, raws: list[RawSample], keep: list[int],
                     n: int) -> tuple[list[RawSample], np.ndarray]:  # fmt: skip
    """The samples the pipeline filtered (from its first one) and their calibrated specific
    force, gravity included (N, 3)."""
    zero, cpg, _ = cal.arrays()
    samples = [m for m in raws if m.seq >= keep[0]]
    f = np.array([counts_to_mps2(mean_counts((m.x, m.y, m.z), n), zero, cpg, np.zeros(3), cal.matrix())
                  for m in samples]).reshape(-1, 3)  # fmt: skip
    return samples, f


def with_preset(cfg: config_mod.Config, preset: str) -> config_mod.Config:
    """`cfg` with its [estimator] preset replaced (the tunables kept)."""
    pipeline = cfg.pipeline
    estimator = dataclasses.replace(pipeline.estimator, preset=preset)
    return dataclasses.replace(cfg, pipeline=dataclasses.replace(pipeline, estimator=estimator))


def _oracle_policy(cfg: config_mod.Config, fitted: bool) -> Any:
    """The rest policy the oracle runs: the config's (handheld's for the still preset, which has none)."""
    return policy_for(cfg.pipeline, fitted=fitted, preset=None if cfg.pipeline.preset != "still" else "handheld")


Live = tuple[dict[int, np.ndarray], dict[int, np.ndarray], dict[str, dict[int, Any]], Dispatcher]


def _live(cfg: config_mod.Config, frames: list[tuple[float, Any]], given: Calibration | None,
          six: Calibration | None) -> Live:  # fmt: skip
    """The live pipeline over `frames`: filtered and smoothed positions by seq, their std (and
    the filtered estimates' stationary flag), and the Dispatcher."""
    dispatcher = evaluation_dispatcher(cfg, NODE, preset=given, six_position=six)
    filtered: dict[int, np.ndarray] = {}
    smoothed: dict[int, np.ndarray] = {}
    std: dict[str, dict[int, Any]] = {"filtered": {}, "smoothed": {}, "stationary": {}}
    for t, event in frames:
        for est in dispatcher.feed(t, event):
            (filtered if est.kind == EstimateKind.FILTERED else smoothed)[est.seq] = np.array(est.position)
            std[est.kind][est.seq] = np.array(est.std)
            if est.kind == EstimateKind.FILTERED:
                std["stationary"][est.seq] = est.stationary
    for est in dispatcher.drain():  # smoothing passes the run ended during (node.py: they run in slices)
        smoothed[est.seq] = np.array(est.position)
        std[est.kind][est.seq] = np.array(est.std)
    return filtered, smoothed, std, dispatcher


def _methods(runs: list[Run]) -> tuple[str, ...]:
    return METHODS + tuple(m for m in NEW_METHODS + ORACLE_METHODS if m in runs[0].estimates)


def oracle_of(method: str) -> str:
    """The oracle's output a method is held against: filtered against filtered (causal), the
    rest against the smoothed."""
    return "oracle-filtered" if method.endswith("filtered") else "oracle-smoothed"


def summarise(runs: list[Run]) -> list[dict[str, Any]]:
    rows = []
    methods = _methods(runs)
    for rate in sorted({r.rate for r in runs}):
        mine = [r for r in runs if r.rate == rate]
        row: dict[str, Any] = {"rate_hz": rate, "seeds": len(mine)}
        for m in methods:
            finals = np.array([r.final(m) for r in mine])
            row[f"{m}_final"] = float(finals.mean())
            row[f"{m}_final_sd"] = float(finals.std())
            row[f"{m}_final_max"] = float(finals.max())
            if "oracle-smoothed" in mine[0].estimates and not m.startswith("floor"):
                ref = np.array([r.final(oracle_of(m)) for r in mine])
                row[f"{m}_over_oracle"] = float(finals.mean() / max(ref.mean(), 1e-12))
                bound = np.maximum(SEED_FACTOR * ref, ref + SEED_MARGIN_M)
                row[f"{m}_worst_over_bound"] = float(np.max(finals / bound))
            if not m.startswith("floor"):
                row[f"{m}_rms"] = float(np.mean([r.rms(m) for r in mine]))
            if m in mine[0].stds:  # uncertainty: pooled over seeds, samples and axes
                err = np.concatenate([np.abs(r.estimates[m] - r.truth).ravel() for r in mine])
                std = np.concatenate([np.maximum(r.stds[m], 1e-12).ravel() for r in mine])
                row[f"{m}_cover2sd"] = float(np.mean(err <= 2 * std)) if not np.isnan(std).any() else float("nan")
                row[f"{m}_median_err_over_std"] = float(np.median(err / std))
                for a, name in enumerate(AXES):  # per axis: the target holds on each
                    err_a = np.concatenate([np.abs(r.estimates[m][:, a] - r.truth[:, a]) for r in mine])
                    std_a = np.concatenate([np.maximum(r.stds[m][:, a], 1e-12) for r in mine])
                    nan = np.isnan(std_a).any()
                    row[f"{m}_cover2sd_{name}"] = float("nan") if nan else float(np.mean(err_a <= 2 * std_a))
                    row[f"{m}_median_err_over_std_{name}"] = float(np.median(err_a / std_a))
        if mine[0].path_m:
            row["path_m"] = float(np.mean([r.path_m for r in mine]))
        delays = np.concatenate([r.onset_delays_s for r in mine]) if any(r.onset_delays_s for r in mine) else None
        if delays is not None:
            row["onsets"] = len(delays)
            row["onset_delay_median_s"] = float(np.median(delays))
            row["onset_delay_p90_s"] = float(np.percentile(delays, 90))
            row["onset_within_20ms"] = float(np.mean(np.abs(delays) <= 0.02))
        row["paper_table"] = PAPER_TABLE.get(int(rate))
        rows.append(row)
    return rows


def markdown(rows: list[dict[str, Any]], title: str) -> str:
    methods = tuple(m for m in METHODS + NEW_METHODS + ORACLE_METHODS if f"{m}_final" in rows[0])
    head = ["rate (Hz)"] + [f"{m} final (m)" for m in methods] + ["paper's table (m)"]
    lines = [f"{title}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [f"{r['rate_hz']:g}"]
        for m in methods:
            cells.append(f"{r[f'{m}_final']:.3g} +- {r[f'{m}_final_sd']:.2g}")
        cells.append("-" if r["paper_table"] is None else f"{r['paper_table']}")
        lines.append("| " + " | ".join(cells) + " |")
    est = [m for m in methods if not m.startswith("floor")]
    lines += ["", "RMS 3-D error over the run (m), mean over seeds:", "",
              "| rate (Hz) | " + " | ".join(est) + " |", "|---|" + "---|" * len(est)]  # fmt: skip
    for r in rows:
        lines.append(f"| {r['rate_hz']:g} | " + " | ".join(f"{r[f'{m}_rms']:.3g}" for m in est) + " |")
    if "path_m" in rows[0]:
        lines += ["", "Final 3-D error as a share of the path length:", "",
                  "| rate (Hz) | path (m) | " + " | ".join(est) + " |", "|---|---|" + "---|" * len(est)]  # fmt: skip
        for r in rows:
            lines.append(f"| {r['rate_hz']:g} | {r['path_m']:.1f} | "
                         + " | ".join(f"{100 * r[f'{m}_final'] / r['path_m']:.2f} %" for m in est) + " |")  # fmt: skip
    cov = [m for m in est if f"{m}_cover2sd" in rows[0]]
    lines += [
        "",
        "Uncertainty (every sample and axis): share with |error| <= 2 std / median |error| / std "
        "(a Gaussian: 95 % / 0.67):",
        "",
        "| rate (Hz) | " + " | ".join(cov) + " |",
        "|---|" + "---|" * len(cov),
    ]
    for r in rows:
        lines.append(f"| {r['rate_hz']:g} | " + " | ".join(
            f"{100 * r[f'{m}_cover2sd']:.1f} % / {r[f'{m}_median_err_over_std']:.2f}" for m in cov) + " |")  # fmt: skip
    lines += uncertainty_lines(rows, cov)
    if "oracle-smoothed_final" in rows[0]:
        lines += _oracle_lines(rows, est)
    if "onsets" in rows[0]:
        lines += [
            "",
            "Motion onsets (the first --also preset's live flag): delay from a move's start to the end of the rest",
            "",
            "| rate (Hz) | onsets | median (ms) | 90th percentile (ms) | within 20 ms |",
            "|---|---|---|---|---|",
        ]
        for r in rows:
            lines.append(f"| {r['rate_hz']:g} | {r['onsets']} | {1e3 * r['onset_delay_median_s']:.0f} | "
                         f"{1e3 * r['onset_delay_p90_s']:.0f} | {100 * r['onset_within_20ms']:.0f} % |")  # fmt: skip
    return "\n".join(lines) + "\n"


def honest(cover: float, median: float) -> bool:
    """Whether a coverage and median |error| / std are within the honest-std target."""
    return COVER_RANGE[0] <= cover <= COVER_RANGE[1] and MEDIAN_RANGE[0] <= median <= MEDIAN_RANGE[1]


def uncertainty_lines(rows: list[dict[str, Any]], methods: list[str]) -> list[str]:
    """Per axis (every sample, pooled over seeds): 2-std coverage / median |error| / std, and
    whether all three axes are within the target."""
    lines = [
        "",
        f"Uncertainty per axis (every sample, pooled over seeds): share within 2 std / median |error| / std; "
        f"target {100 * COVER_RANGE[0]:g}-{100 * COVER_RANGE[1]:g} % and {MEDIAN_RANGE[0]:g}-{MEDIAN_RANGE[1]:g} "
        "on every axis:",
        "",
        "| rate (Hz) | method | x | y | z | target |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        for m in methods:
            pairs = [(r[f"{m}_cover2sd_{a}"], r[f"{m}_median_err_over_std_{a}"]) for a in AXES]
            cells = [f"{100 * c:.1f} % / {q:.2f}" for c, q in pairs]
            ok = "met" if all(honest(c, q) for c, q in pairs) else "missed"
            lines.append(f"| {r['rate_hz']:g} | {m} | " + " | ".join(cells) + f" | {ok} |")
    return lines


def _oracle_lines(rows: list[dict[str, Any]], methods: list[str]) -> list[str]:
    lines = [
        "",
        "Against the oracle (the same tracker told the true rests and gravity at each): final error, "
        f"mean and worst seed; the mean over the oracle's (target <= {MEAN_FACTOR:g}) and the worst "
        f"seed over max({SEED_FACTOR:g} x its own oracle, its oracle + {1e3 * SEED_MARGIN_M:g} mm) (target <= 1):",
        "",
        "| rate (Hz) | method | final mean (m) | worst seed (m) | mean / oracle's | worst seed / bound |",
        "|---|---|---|---|---|---|",
    ]
    order = [m for m in ORACLE_METHODS if m in methods] + [m for m in methods if m not in ORACLE_METHODS]
    for r in rows:
        for m in order:
            lines.append(f"| {r['rate_hz']:g} | {m} | {r[f'{m}_final']:.3g} | {r[f'{m}_final_max']:.3g} | "
                         f"{r[f'{m}_over_oracle']:.2f} | {r[f'{m}_worst_over_bound']:.2f} |")  # fmt: skip
    return lines


def seed_lines(runs: list[Run]) -> list[str]:
    """Final error seed by seed; with the oracle, each method's over its seed's bound
    (max(SEED_FACTOR x its oracle, its oracle + SEED_MARGIN_M), target <= 1)."""
    est = [m for m in _methods(runs) if not m.startswith("floor") and m not in ("firmware", "paper-kf")]
    judged = [m for m in est if m not in ORACLE_METHODS] if "oracle-smoothed" in runs[0].estimates else []
    head = ["rate (Hz)", "seed"] + [f"{m} (m)" for m in est] + [f"{m} / bound" for m in judged]
    lines = ["", "Seed by seed: final 3-D error" + (", and over the seed's bound (target <= 1)" if judged else "")
             + ":", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]  # fmt: skip
    for r in sorted(runs, key=lambda r: (r.rate, r.seed)):
        cells = [f"{r.rate:g}", str(r.seed)] + [f"{r.final(m):.3g}" for m in est]
        for m in judged:
            ref = r.final(oracle_of(m))
            cells.append(f"{r.final(m) / max(SEED_FACTOR * ref, ref + SEED_MARGIN_M):.2f}")
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def plot(runs: list[Run], directory: pathlib.Path, title: str) -> list[pathlib.Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    directory.mkdir(parents=True, exist_ok=True)
    out = []
    for run_ in [r for r in runs if r.seed == runs[0].seed]:
        fig, axes = plt.subplots(4, 1, figsize=(9, 10), sharex=True)
        for i, axis in enumerate(Axis):
            ax = axes[i]
            ax.plot(run_.t, run_.truth[:, i], "k", lw=2, label="expected (truth)")
            for m in ("firmware", "paper-kf", "smoothed"):
                ax.plot(run_.t, run_.estimates[m][:, i], lw=1, label=m)
            ax.set_ylabel(f"{axis.name.lower()} (m)")
        axes[0].legend(loc="upper left", fontsize=8)
        for m in ("firmware", "paper-kf", "filtered", "smoothed"):
            axes[3].semilogy(run_.t, np.linalg.norm(run_.estimates[m] - run_.truth, axis=1) + 1e-6, lw=1, label=m)
        axes[3].set_ylabel("3-D error (m)")
        axes[3].set_xlabel("t (s)")
        axes[3].legend(loc="upper left", fontsize=8)
        fig.suptitle(f"{title}: {run_.rate:g} Hz, seed {run_.seed}")
        path = directory / f"{title.split()[0]}-{run_.rate:g}hz.png"
        fig.savefig(path, dpi=80)
        plt.close(fig)
        out.append(path)
    return out
