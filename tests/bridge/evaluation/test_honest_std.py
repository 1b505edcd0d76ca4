"""The published std describes the error of the estimate that goes out, on one short case of
evaluate's own: the paper's experiment (12 s, 0.166 g of noise, the calibration given), 100 Hz,
seed 1. The rest policy's published filter takes the estimate filter's gain
(docs/decisions/honest-std.md); before, it ran its own gain and published the covariance of a
smoother filter than the one whose position goes out: 82 % and 85 % of the samples within 2 std
on y and z."""

from __future__ import annotations

import numpy as np

from bridge import config as config_mod
from bridge.evaluation import harness


def test_two_std_cover_the_error_on_every_axis() -> None:
    run = harness.run_case("paper_sine_xyz", "paper", 100.0, 1, None, 8, config_mod.parse({}), "truth")
    for method in ("filtered", "smoothed"):
        err = np.abs(run.estimates[method] - run.truth)
        cover = np.mean(err <= 2 * run.stds[method], axis=0)
        assert np.all(cover >= harness.COVER_RANGE[0]), (method, cover)
