"""ZuptDetector's per-sample path (bridge/evaluation/zupt.py): what a port into the live estimator
must keep equal. Running window sums against direct numpy sums, the rotation invariance of the
statistic, fixed memory, the median level, and the backdated start and rewound end."""

from __future__ import annotations

import math

import numpy as np

from bridge.evaluation import zupt

PERIOD_S = 0.01
NOISE_MPS2 = 0.0085
G = np.array([0.0, 0.0, 9.80665])


def _detector(**overrides: float) -> zupt.ZuptDetector:
    return zupt.ZuptDetector(period_s=PERIOD_S, noise_var=np.full(3, NOISE_MPS2**2), gravity=G,
                             config=zupt.ZuptConfig(**overrides))  # type: ignore[arg-type]  # fmt: skip


def _direct_statistic(window: np.ndarray, g: float, sigma2: float) -> float:
    m = window.mean(axis=0)
    dev = window - m * (g / np.linalg.norm(m))
    return float(np.sum(dev * dev)) / (len(window) * sigma2)


def test_running_sums_equal_direct_sums_over_many_laps_of_the_ring() -> None:
    rng = np.random.default_rng(7)
    det = _detector()
    n = 5 * det.ring_len + 17  # several laps: the exact re-sum at each wrap must not drift
    f = G + rng.normal(0, 0.3, (n, 3)) + np.outer(np.sin(np.arange(n) * 0.05), [2.0, -1.0, 0.5])
    for k in range(n):
        det.update(f[k])
        if k + 1 < det.w_long:
            continue
        expected = _direct_statistic(f[k + 1 - det.w : k + 1], det.g, det.sigma2)
        assert math.isclose(det.last_stat, expected, rel_tol=1e-9, abs_tol=1e-9)
        for length in (det.w, det.min_run, det.w_long, 7):
            assert np.allclose(det.window_mean(length), f[k + 1 - length : k + 1].mean(axis=0), atol=1e-12)


def test_the_statistic_does_not_care_where_gravity_points() -> None:
    rng = np.random.default_rng(3)
    noise = rng.normal(0, NOISE_MPS2, (40, 3))
    c, s = math.cos(0.4), math.sin(0.4)
    rot = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    stats = []
    for f in (G + noise, (rot @ G) + noise @ rot.T):
        det = _detector()
        for row in f:
            det.update(row)
        stats.append(det.last_stat)
    assert math.isclose(stats[0], stats[1], rel_tol=1e-9)
    assert stats[0] < 3 * det.level0  # still: quiet


def test_memory_is_fixed_however_long_the_rest_or_the_move() -> None:
    rng = np.random.default_rng(1)
    det = _detector()
    sizes = (len(det._ring), len(det._hist))  # noqa: SLF001 -- the port's fixed arrays
    for _ in range(20_000):  # 200 s at rest
        det.update(G + rng.normal(0, NOISE_MPS2, 3))
    assert det.at_rest and (len(det._ring), len(det._hist)) == sizes  # noqa: SLF001
    assert not [v for v in vars(det).values() if isinstance(v, list) and len(v) > max(sizes)]


def test_the_learned_level_is_the_rest_s_median() -> None:
    rng = np.random.default_rng(5)
    det = _detector(tremor_mg=4.0)
    t = np.arange(300) * PERIOD_S
    tremor = 0.03 * np.outer(np.sin(2 * math.pi * 10 * t), [1.0, 0.7, 0.2])  # ~2 mg rms at 10 Hz
    stats = []
    for row in G + tremor + rng.normal(0, NOISE_MPS2, (300, 3)):
        event, _ = det.update(row)
        assert event is zupt.Event.NONE  # tremor within the allowance does not end the rest
        if det.filled >= det.w:
            stats.append(det.last_stat)
    median = det._median_stat()  # noqa: SLF001 -- the histogram's read-out
    assert abs(math.log(median / float(np.median(stats)))) < 0.12  # one bin: 11 %
    before = det.level
    det.end(1)
    expected = (1 - det.cfg.learn_weight) * before + det.cfg.learn_weight * median
    assert math.isclose(det.level, max(det.level0, expected), rel_tol=1e-12)


def test_a_move_ends_the_rest_and_hands_back_its_first_samples() -> None:
    rng = np.random.default_rng(2)
    det = _detector()
    for row in G + rng.normal(0, NOISE_MPS2, (150, 3)):
        det.update(row)
    tau = np.arange(60) * PERIOD_S
    move = G + np.outer(np.sin(math.pi * tau / 0.6) ** 2, [1.5, 0.0, 0.0]) + rng.normal(0, NOISE_MPS2, (60, 3))
    for k, row in enumerate(move):
        event, count = det.update(row)
        if event is zupt.Event.END:
            assert k <= 10 and 1 <= count <= det.ring_len  # within 0.1 s of the onset, backdated
            det.end(count)
            # the rest's gravity is the still part's mean, not pulled by the move's first samples
            assert np.linalg.norm(det.gravity - G) < 4 * NOISE_MPS2 / math.sqrt(100)
            break
    else:
        raise AssertionError("the move never ended the rest")
    assert not det.at_rest


def test_a_pause_after_a_move_is_offered_as_a_candidate_then_accepted_backdated() -> None:
    rng = np.random.default_rng(4)
    det = _detector()
    det.end(1)  # moving
    seen = None
    for k, row in enumerate(G + rng.normal(0, NOISE_MPS2, (50, 3))):
        event, run = det.update(row)
        if event is zupt.Event.CANDIDATE:
            seen = (k, run)
            det.accept(run)
            break
    assert seen is not None and seen[0] < 15 and seen[1] == det.min_run
    assert det.at_rest and det.rest_len == det.min_run
