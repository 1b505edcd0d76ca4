"""Rest detection on real stance phases (../shared/data/xio-gait-tracking), scored by stances
found, false rest and delays (bridge/evaluation/stance.py)."""

from __future__ import annotations

import os
import pathlib

import numpy as np
import pytest

from bridge.evaluation import stance

ROOT = pathlib.Path(__file__).resolve().parents[3]


def _data_dir() -> pathlib.Path:
    """../shared/data beside the repository (ACCELBRIDGE_SHARED_DATA overrides). Absent: skip with
    the reason, as ../shared/data/README.md asks (a clone elsewhere has no shared/ beside it)."""
    base = pathlib.Path(os.environ.get("ACCELBRIDGE_SHARED_DATA", ROOT.parent / "shared" / "data"))
    directory = base / "xio-gait-tracking"
    if not (directory / "short_walk.csv").is_file():
        reason = f"{directory}: the gait recordings are not there (../shared/data/README.md)"
        pytest.skip(reason)
    return directory


def test_score_counts_found_false_and_delays() -> None:
    rate = int(stance.RATE_HZ)
    labels = [(400, 600), (1000, 1200)]  # two 0.5 s rests
    rest = np.zeros(1600, bool)
    rest[440:600] = True  # found, 100 ms late onset, on time at the end
    rest[1000:1080] = True  # 40 % of the second: not found
    rest[1400 : 1400 + rate // 10] = True  # 100 ms of false rest
    rest[600:606] = True  # within the 20 ms margin: not false
    s = stance.score(rest, labels)
    assert (s.labelled, s.found) == (2, 1)
    assert s.onset_delays_s == pytest.approx((0.1,)) and s.end_delays_s == pytest.approx((6 / rate,))
    assert s.false_rest_share == pytest.approx(40 / 1200)
    assert s.false_of_detected == pytest.approx(40 / (160 + 80 + 40 + 6))  # of the detected rest samples


def test_gyro_labels_are_quiet_stretches_of_at_least_0_15_s() -> None:
    rec = stance.load(_data_dir() / "short_walk.csv")
    assert np.all(np.diff(rec.t) > 0) and abs(np.median(np.diff(rec.t)) - 1 / stance.RATE_HZ) < 1e-9
    labels = stance.label_rests(rec)
    gyro = np.linalg.norm(rec.gyro_dps, axis=1)
    assert len(labels) >= 14  # 14 stance phases and the standing start (data README)
    for a, b in labels:
        assert (b - a) / stance.RATE_HZ >= 0.15 and gyro[a:b].max() < stance.GYRO_REST_DPS
    stances = [(b - a) / stance.RATE_HZ for a, b in labels[1:]]
    assert 0.25 < float(np.median(stances)) < 0.45


def test_counts_clip_at_2_g_like_the_sensor() -> None:
    accel = np.array([[0.0, 0.0, 1.0], [0.0, 3.0, -3.0]])
    sums = stance.to_counts(accel, oversample=8)
    means = sums / 8
    assert np.all(np.abs(means[0] - [512, 512, 512 + 204.8]) < 2)
    assert abs(means[1, 1] - (512 + 2 * 204.8)) < 2 and abs(means[1, 2] - (512 - 2 * 204.8)) < 2


def test_the_new_detector_finds_stance_phases_that_today_s_misses() -> None:
    rec = stance.load(_data_dir() / "short_walk.csv")
    labels = stance.label_rests(rec)
    flags = stance.run_detectors(rec)
    skip = int(stance.RATE_HZ)  # the calibration second
    today, new = stance.score(flags["still"], labels, skip=skip), stance.score(flags["foot"], labels, skip=skip)
    assert today.found_share < 0.2  # the baseline: only the standing start
    assert new.found_share >= 0.75 and new.false_rest_share <= 0.08, new
    # the live node's published flag (preset = "foot"): causal, so a rest starts
    # when its evidence is complete (about 0.13 s in) and short stances are held less than half
    live = stance.score(flags["foot-live"], labels, skip=skip)
    assert live.found_share >= 0.5 and live.false_rest_share <= 0.1, live
    assert float(np.median(live.onset_delays_s)) < 0.25, live
