"""`accelbridge evaluate`: the evaluation harness (bridge/evaluation/harness.py) from the command
line: simulated scenarios per rate and seed, the real gait recordings (`--realdata`), the paper's
float replica (`--paper-float`); a table on stdout, `--out` as Markdown or CSV, `--plot` PNGs."""

from __future__ import annotations

import argparse
import csv
import importlib
import io
import math
import pathlib
import sys
from typing import Final

from device_sim import scenarios
from device_sim.cli import sensor_config
from device_sim.sensor import PROFILES

from .. import config as config_mod
from ..errors import UsageError
from ..evaluation.harness import (
    CALIBRATIONS,
    DEFAULT_RATES,
    PRESETS,
    Run,
    markdown,
    plot,
    run_case,
    seed_lines,
    summarise,
)


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("evaluate", help="final and RMS position error per sampling rate, against truth")
    p.add_argument("--scenario", default="paper_sine_xyz")
    p.add_argument("--profile", default="paper", help=f"sensor profile ({', '.join(PROFILES)})")
    p.add_argument("--rates", default=",".join(map(str, DEFAULT_RATES)), help="sampling rates in Hz")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--duration", type=float, help="seconds (default: the scenario's)")
    p.add_argument("--oversample", type=int, default=8)
    p.add_argument("--calibration", choices=CALIBRATIONS, default="rest",
                   help="rest: the bridge calibrates on the first second at rest, as live; six-position: "
                        "first `accelbridge calibrate`'s fit on a simulated tumble of the same device, then "
                        "the rest; truth: the simulator's exact zero-g, sensitivity matrix and gravity (the "
                        "paper's assumption)")  # fmt: skip
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override a sensor field of the profile (as in accelbridge sim)",
    )
    p.add_argument("--temp-ramp", type=float, default=0.0, help="degC per minute from 25 degC (temperature drift)")
    p.add_argument("--config", type=pathlib.Path, help="bridge config (pipeline settings)")
    p.add_argument(
        "--preset",
        choices=PRESETS,
        help="the estimator's preset for the pipeline (methods filtered, smoothed); default: the config's "
        "[estimator] preset",
    )
    p.add_argument(
        "--also",
        default="",
        metavar="PRESET[,PRESET]",
        help=f"also run each of these presets ({', '.join(PRESETS)}) as a live pipeline over the same frames "
        "(methods PRESET-filtered, PRESET-smoothed; the first one's motion onsets are scored)",
    )
    p.add_argument(
        "--oracle-rests",
        action="store_true",
        help="also run the rest policy's offline reference (bridge/evaluation/zupt.py) told the simulator's true rests and the true "
        "gravity at each (methods oracle-filtered, oracle-smoothed: the floor of any rest detector), "
        "and show every method against it",
    )
    p.add_argument(
        "--realdata",
        type=pathlib.Path,
        nargs="?",
        const=pathlib.Path("../shared/data/xio-gait-tracking"),
        metavar="DIR",
        help="score the rest detectors on the gait recordings in DIR (default "
        "../shared/data/xio-gait-tracking) instead of a scenario",
    )
    p.add_argument(
        "--paper-float",
        action="store_true",
        help="the paper's Simulink experiment in floating point (no sensor, no ADC) under each "
        "reading of its 0.166 g noise, beside its table (bridge/evaluation/paper_float.py)",
    )
    p.add_argument("--out", type=pathlib.Path, help="write the table: .md or .csv")
    p.add_argument("--plot", type=pathlib.Path, help="write PNG figures into this directory")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


def run_realdata(args: argparse.Namespace) -> int:
    from ..evaluation import stance

    directory: pathlib.Path = args.realdata
    if not directory.is_dir() or not any(directory.glob("*.csv")):
        raise UsageError(f"--realdata {directory}: no .csv recordings there (see ../shared/data/README.md)")
    if args.out is not None and args.out.suffix != ".md":
        raise UsageError("--out with --realdata must end in .md")
    text = (f"Rest detectors on {directory} (oversample {args.oversample}; labels: |gyro| < "
            f"{stance.GYRO_REST_DPS:g} deg/s for >= {stance.MIN_REST_S:g} s; margin {1e3 * stance.MARGIN_S:g} ms)\n\n"
            + stance.markdown(stance.evaluate_dir(directory, args.oversample)))  # fmt: skip
    print(text)
    if args.out is not None:
        _write(args.out, text)
    return 0


def run_paper_float(args: argparse.Namespace) -> int:
    from ..evaluation import paper_float

    try:
        rates = [float(x) for x in args.rates.split(",") if x.strip()]
    except ValueError:
        raise UsageError(f"--rates {args.rates!r}: give numbers separated by commas") from None
    if not rates or any(not 0 < r <= 10000 for r in rates) or args.seeds < 1:
        raise UsageError("--rates must be within 0..10000 Hz and --seeds >= 1")
    text = (
        f"The paper's Kalman experiment in floating point, {args.seeds} seeds, mean final error\n\n"
        + paper_float.table(rates, args.seeds)
    )
    print(text)
    if args.out is not None:
        _write(args.out, text)
    return 0


#: options that need an extra: (option, module, extra)
NEEDS_EXTRA: Final = (("plot", "matplotlib", "eval"),)


def _extras_problem(args: argparse.Namespace) -> str | None:
    """Checked before any work: a missing extra must not surface after minutes of simulation."""
    for option, module, extra in NEEDS_EXTRA:
        if getattr(args, option, None) is None:
            continue
        try:
            importlib.import_module(module)
        except ImportError:
            return f"--{option} needs {module}, which is not installed: pip install 'accelbridge[{extra}]'"
    return None


def _check_arguments(args: argparse.Namespace) -> None:
    """The numbers and the output places, before any work: a run can take minutes, and a
    refusal after it (or a clamped value the table then misnames) wastes them."""
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise UsageError(f"--duration must be a number of seconds > 0 (got {args.duration:g})")
    if not 1 <= args.oversample <= 64:
        raise UsageError(f"--oversample must be 1..64 (got {args.oversample})")
    if not math.isfinite(args.temp_ramp):
        raise UsageError("--temp-ramp must be a finite number of degC per minute")
    if args.out is not None:
        if args.out.is_dir():
            raise UsageError(f"--out {args.out}: is a directory")
        if not args.out.parent.is_dir():
            raise UsageError(f"--out {args.out}: no directory {args.out.parent}")
    if args.plot is not None:
        try:
            args.plot.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UsageError(f"--plot {args.plot}: {exc.strerror or exc}") from None


def _write(path: pathlib.Path, text: str) -> None:
    try:
        with path.open("w", newline="") as fh:
            fh.write(text)
    except OSError as exc:
        raise UsageError(f"--out {path}: {exc.strerror or exc}") from None


def run(args: argparse.Namespace) -> int:
    if (problem := _extras_problem(args)) is not None:
        raise UsageError(problem)
    _check_arguments(args)
    if args.realdata is not None:
        return run_realdata(args)
    if args.paper_float:
        return run_paper_float(args)
    cfg = config_mod.load(args.config) if args.config else config_mod.parse({})
    try:
        rates = [float(x) for x in args.rates.split(",") if x.strip()]
    except ValueError:
        raise UsageError(f"--rates {args.rates!r}: give numbers separated by commas") from None
    if not rates or any(not 0 < r <= 10000 for r in rates):
        raise UsageError("--rates must be within 0..10000 Hz")
    if args.seeds < 1:
        raise UsageError("--seeds must be >= 1")
    also = tuple(x.strip() for x in args.also.split(",") if x.strip())
    if bad := [x for x in also if x not in PRESETS]:
        raise UsageError(f"--also {bad[0]!r}: the presets are {', '.join(PRESETS)}")
    try:
        scenarios.get(args.scenario, seed=0, duration_s=args.duration)
    except KeyError as exc:
        raise UsageError(f"unknown scenario {exc.args[0]!r} (see accelbridge sim --list)") from None
    except ValueError as exc:
        raise UsageError(f"scenario {args.scenario}: {exc}") from None
    if args.oracle_rests:
        try:
            scenarios.get(args.scenario, seed=0, duration_s=args.duration).rests()
        except ValueError as exc:
            raise UsageError(f"--oracle-rests: {exc}") from None
    sensor = sensor_config(args.profile, args.set)
    if args.out is not None and args.out.suffix not in (".md", ".csv"):
        raise UsageError("--out must end in .md or .csv")
    cases = [(rate, seed) for rate in rates for seed in range(args.seeds)]
    runs: list[Run] = []
    from rich.progress import Progress

    with Progress(transient=True, disable=args.no_progress or not sys.stderr.isatty()) as progress:
        task = progress.add_task("evaluate", total=len(cases))
        for rate, seed in cases:
            runs.append(run_case(args.scenario, sensor, rate, seed, args.duration, args.oversample, cfg,
                                 args.calibration, args.temp_ramp, also, args.oracle_rests, args.preset))  # fmt: skip
            progress.advance(task)
    for note in (r.oracle_note for r in runs if r.oracle_note):
        print(f"evaluate: {note}", file=sys.stderr)
    rows = summarise(runs)
    profile_text = args.profile + "".join(f", {item}" for item in args.set)
    title = (
        f"{args.scenario} with the {profile_text} profile, {args.seeds} seeds, oversample {args.oversample}, "
        f"preset {args.preset or cfg.pipeline.preset}, calibration {args.calibration}"
        + (f", {args.temp_ramp:g} degC/min" if args.temp_ramp else "")
    )
    text = markdown(rows, title) + "\n".join(seed_lines(runs)) + "\n"
    print(text)
    if args.out is not None:
        if args.out.suffix == ".csv":
            buf = io.StringIO(newline="")
            writer = csv.DictWriter(buf, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
            _write(args.out, buf.getvalue())
        else:
            _write(args.out, text)
    if args.plot is not None:
        for path in plot(runs, args.plot, f"{args.scenario} {args.profile}"):
            print(f"wrote {path}", file=sys.stderr)
    return 0
