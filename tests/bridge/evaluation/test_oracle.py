"""The rest oracle (`accelbridge evaluate --oracle-rests`): zupt.py's tracker told the simulator's
true rests and gravity keeps exactly those rests, ends at least as close to the truth as the
detector in front of the same tracker, and shows in evaluate's tables."""

from __future__ import annotations

import csv
import math
import pathlib

import numpy as np
import pytest

from bridge import config as config_mod
from bridge.cli import main as cli_main
from bridge.evaluation.harness import run_case
from device_sim import scenarios


def test_scenario_rests_are_its_still_segments_without_turns(tmp_path: pathlib.Path) -> None:
    sc = scenarios.stop_and_go(seed=3, duration_s=20.0)
    rests = sc.rests()
    assert rests[0] == (0.0, scenarios.REST_S) and rests[-1][1] == math.inf  # the closing rests merged
    t = np.linspace(0.0, 25.0, 5001)
    _, v, a = sc.trajectory(t)
    inside = np.zeros(len(t), bool)
    for lo, hi in rests:
        inside |= (t >= lo) & (t < hi)
    assert np.all(v[inside] == 0) and np.all(a[inside] == 0)
    moving = np.any(v != 0, axis=1)
    assert moving[~inside].mean() > 0.99  # outside: moving but at the instants a move starts or ends
    # the tumble holds its faces between turns: six rests, none across a turn
    tumble = scenarios.tumble()
    assert len(tumble.rests()) == 6
    for lo, hi in tumble.rests():
        ts = np.linspace(lo, min(hi, tumble.duration_s), 50)
        assert np.allclose(tumble.rotations(ts), tumble.rotations(ts[:1]))
    path = tmp_path / "moves.csv"
    path.write_text("t,ax,ay,az\n0,0,0,0\n1,1,0,0\n2,0,0,0\n")
    with pytest.raises(ValueError, match="closed form"):
        scenarios.from_csv(path).rests()


def test_the_oracle_keeps_exactly_the_true_rests() -> None:
    cfg = config_mod.parse({})
    run = run_case("handheld", "datasheet", 100, 0, 20.0, 8, cfg, "rest", oracle_rests=True)
    sc = scenarios.get("handheld", seed=0, duration_s=20.0)
    # every true rest of this run is told (the first is the calibration's, after its first second)
    assert len(run.oracle_told) == len(sc.rests()) >= 8
    assert run.oracle_found == run.oracle_told  # accepted at its first sample, ended at the first moving one
    # a sample is at rest when its whole period (10 ms about its mean conversion time) is inside
    assert len(run.t) == run.oracle_told[-1][1]  # the indices are the run's samples
    for (first, end), (lo, hi) in zip(run.oracle_told[1:], sc.rests()[1:], strict=True):
        assert 0.005 <= run.t[first] - lo < 0.015
        assert hi == math.inf or -0.005 < run.t[end] - hi <= 0.005


def test_the_oracle_with_a_preset_calibration_starts_in_the_leading_rest() -> None:
    """--calibration truth: no calibration second, the first sample is the run's first."""
    cfg = config_mod.parse({})
    run = run_case("stop_and_go", "noise-only", 100, 0, 8.0, 8, cfg, "truth", oracle_rests=True)
    assert run.oracle_told[0][0] == 0 and run.t[0] < 0.01
    assert run.oracle_found == run.oracle_told and len(run.oracle_told) >= 2


def test_the_oracle_ends_closer_than_the_detector() -> None:
    """Handheld, 4 mg tremor, a tilt per move: the detector's wrong decisions cost it; measured
    over these three seeds (20 s, 100 Hz, rest calibration) the oracle's mean final error is
    0.63 x the detector's (144 against 228 mm); the still preset ends metres off."""
    cfg = config_mod.parse({"estimator": {"preset": "still"}})
    runs = [run_case("handheld", "datasheet", 100, seed, 20.0, 8, cfg, "rest", also=("handheld",), oracle_rests=True)
            for seed in range(3)]  # fmt: skip
    oracle = np.mean([r.final("oracle-smoothed") for r in runs])
    detector = np.mean([r.final("handheld-smoothed") for r in runs])
    window = np.mean([r.final("smoothed") for r in runs])
    assert oracle <= 0.8 * detector, (oracle, detector)
    assert oracle < window / 20, (oracle, window)


def test_evaluate_oracle_rests_end_to_end(tmp_path: pathlib.Path) -> None:
    md, table = tmp_path / "o.md", tmp_path / "o.csv"
    args = ["evaluate", "--scenario", "stop_and_go", "--profile", "noise-only", "--rates", "100", "--seeds", "2",
            "--duration", "8", "--oracle-rests", "--no-progress"]  # fmt: skip
    assert cli_main([*args, "--out", str(md)]) == 0
    text = md.read_text()
    assert "oracle-smoothed final (m)" in text and "Against the oracle" in text
    assert "| 100 | oracle-smoothed |" in text and "| 100 | smoothed |" in text
    assert cli_main([*args, "--out", str(table)]) == 0
    (row,) = list(csv.DictReader(table.open()))
    assert float(row["oracle-smoothed_over_oracle"]) == 1.0
    assert float(row["smoothed_final_max"]) >= float(row["smoothed_final"]) > 0


def test_oracle_rests_on_a_scenario_without_known_rests_exits_2(tmp_path: pathlib.Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    path = tmp_path / "moves.csv"
    path.write_text("t,ax,ay,az\n" + "".join(f"{i * 0.1:.1f},0,0,0\n" for i in range(100)))
    assert cli_main(["evaluate", "--scenario", str(path), "--oracle-rests", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "--oracle-rests" in err and "closed form" in err and "Traceback" not in err


def test_a_run_that_starts_past_the_lead_rest_has_no_oracle(tmp_path: pathlib.Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    """The paper's command at 10 Hz with a rest calibration: the calibration takes the whole lead
    rest, so the tracker cannot start at rest. That run's oracle columns are NaN, with a note;
    the other rates keep theirs (this raised out of evaluate before)."""
    table = tmp_path / "o.csv"
    args = ["evaluate", "--rates", "10,100", "--seeds", "1", "--calibration", "rest", "--oracle-rests",
            "--no-progress", "--out", str(table)]  # fmt: skip
    assert cli_main(args) == 0
    err = capsys.readouterr().err
    assert "10 Hz, seed 0: no oracle" in err and "Traceback" not in err and "100 Hz, seed 0" not in err
    rows = {row["rate_hz"]: row for row in csv.DictReader(table.open())}
    assert math.isnan(float(rows["10.0"]["oracle-smoothed_final"]))
    assert math.isnan(float(rows["10.0"]["oracle-smoothed_cover2sd"]))
    assert float(rows["100.0"]["oracle-smoothed_final"]) > 0 and float(rows["100.0"]["smoothed_final"]) > 0
