"""The evaluation harness: tables, CSV, figures, and that its estimators rank as the physics says."""

from __future__ import annotations

import csv
import pathlib

import numpy as np

from bridge import config as config_mod
from bridge.evaluation.harness import run_case
from tests.support import cli


def test_harness_writes_table_csv_and_plots(tmp_path: pathlib.Path) -> None:
    md, table, figs = tmp_path / "t.md", tmp_path / "t.csv", tmp_path / "figs"
    args = ["evaluate", "--rates", "50,100", "--seeds", "2", "--duration", "6", "--no-progress"]
    result = cli(*args, "--out", str(md), "--plot", str(figs))
    assert result.returncode == 0, result.stderr
    assert "| 50 |" in md.read_text() and "| 100 |" in md.read_text() and "floor" in md.read_text()
    assert sorted(p.name for p in figs.glob("*.png")) == ["paper_sine_xyz-100hz.png", "paper_sine_xyz-50hz.png"]
    assert cli(*args, "--out", str(table)).returncode == 0
    rows = list(csv.DictReader(table.open()))
    assert [float(r["rate_hz"]) for r in rows] == [50.0, 100.0] and all(r["seeds"] == "2" for r in rows)


def test_bridge_beats_the_firmware_on_stop_and_go() -> None:
    cfg = config_mod.parse({})
    run = run_case("stop_and_go", "noise-only", 100, 0, 20.0, 8, cfg)
    # measured: filtered 0.0054 m, firmware 0.48 m; the zero estimator (never moved) 0.83 m
    zero = float(np.linalg.norm(run.truth[-1]))
    assert run.final("filtered") < 0.015 and run.final("filtered") < zero / 20
    assert run.final("firmware") > 0.05  # ten times the bridge's
    assert run.rms("smoothed") <= run.rms("filtered") + 1e-9


def test_truth_calibration_reaches_the_noise_floor() -> None:
    cfg = config_mod.parse({})
    finals = [run_case("paper_sine_xyz", "paper", 500, seed, None, 8, cfg, "truth") for seed in range(4)]
    mean_final = sum(r.final("filtered") for r in finals) / len(finals)
    floor = finals[0].final("floor")
    # white noise, doubly integrated, is all that is left: measured 1.03 x the floor over these four
    # seeds (docs/accuracy.md: <= 1.19 x over the rates it tabulates); the zero estimator ends 27 m off
    assert 0.8 * floor < mean_final < 1.25 * floor, mean_final / floor
    assert mean_final < float(np.linalg.norm(finals[0].truth[-1])) / 10


def test_bad_arguments_exit_2() -> None:
    for argv in (["--rates", "x"], ["--rates", "0"], ["--seeds", "0"], ["--scenario", "nope"], ["--out", "t.txt"]):
        result = cli("evaluate", *argv)
        assert result.returncode == 2 and "Traceback" not in result.stderr, argv


def test_bad_numbers_and_output_places_are_refused_before_any_work(tmp_path: pathlib.Path) -> None:
    """Each is refused in one line before a case runs (a clamped oversample ran and misnamed the
    table; an unwritable --out or --plot was a traceback after the whole run)."""
    (tmp_path / "d.md").mkdir()
    quick = ["--rates", "100", "--seeds", "1", "--duration", "2", "--scenario", "still", "--no-progress"]
    for argv, says in ((["--duration", "-1"], "--duration"), (["--duration", "nan"], "--duration"),
                       (["--oversample", "0"], "--oversample"), (["--oversample", "65"], "--oversample"),
                       (["--temp-ramp", "nan"], "--temp-ramp"), (["--out", str(tmp_path / "no" / "t.md")], "--out"),
                       (["--out", str(tmp_path / "d.md")], "--out"), (["--plot", "/proc/no/figs"], "--plot")):  # fmt: skip
        result = cli("evaluate", *quick, *argv)
        assert result.returncode == 2, (argv, result.stderr)
        assert result.stderr.strip().splitlines() == [result.stderr.strip()], argv
        assert result.stderr.startswith(f"accelbridge evaluate: error: {says}"), (argv, result.stderr)
        assert result.stdout == "", argv  # no table: nothing ran


def test_six_position_calibration_beats_the_rest_alone() -> None:
    """The datasheet device: cross-axis coupling and gain errors are what the 3x3 fit removes."""
    cfg = config_mod.parse({})
    rest = [run_case("stop_and_go", "datasheet", 100, seed, 30.0, 8, cfg, "rest") for seed in range(3)]
    six = [run_case("stop_and_go", "datasheet", 100, seed, 30.0, 8, cfg, "six-position") for seed in range(3)]
    rest_err = np.mean([r.final("smoothed") for r in rest])
    six_err = np.mean([r.final("smoothed") for r in six])
    assert six_err < rest_err / 3, (six_err, rest_err)


def test_new_detector_and_uncertainty_figures_in_the_table(tmp_path: pathlib.Path) -> None:
    md = tmp_path / "h.md"
    result = cli("evaluate", "--scenario", "handheld", "--profile", "noise-only", "--rates", "100", "--seeds", "1",
                 "--duration", "6", "--also", "handheld", "--no-progress", "--out", str(md))  # fmt: skip
    assert result.returncode == 0, result.stderr
    text = md.read_text()
    assert "handheld-smoothed final (m)" in text and "Uncertainty" in text and "% / " in text
    for argv in (["--scenario", "handheld:tremor_mg=x"], ["--scenario", "stop_and_go:x=1"], ["--also", "zupt"],
                 ["--realdata", str(tmp_path / "none")]):  # fmt: skip
        bad = cli("evaluate", *argv)
        assert bad.returncode == 2 and "Traceback" not in bad.stderr and "error:" in bad.stderr, argv
