"""stop_and_go seed 7, the seed the default estimator lost at 250 Hz: its first move is a gentle
one (a glide at under 0.1 m/s whose acceleration passes through zero at its peak speed), and a
rest detector that reads only the stillness of the acceleration takes that glide for a rest.

Two tests: the divergence that once followed that false rest (a bias learned from the move and
fed back until no rest was ever found again) stays fixed; and the false rest itself, whose ZUPT
pins a moving board's velocity to zero and leaves the position off for the rest of the run, is
held against the rest oracle (docs/accuracy.md, the oracle's bound per seed). See
docs/decisions/accuracy-measurement.md for the diagnosis."""

from __future__ import annotations

import numpy as np
import pytest

from bridge import config as config_mod
from bridge.evaluation.harness import SEED_FACTOR, SEED_MARGIN_M, run_case

SEED = 7
RATE_HZ = 250.0


def test_the_glide_seed_does_not_diverge_over_a_minute() -> None:
    """After the false rest the filter still finds every later rest: the final error stays within
    a tenth of a metre (it was 171 m: a bias taught by the move, fed back each rest)."""
    run = run_case("stop_and_go", "datasheet", RATE_HZ, SEED, 60.0, 8, config_mod.parse({}), "six-position")
    err = np.linalg.norm(run.estimates["smoothed"] - run.truth, axis=1)
    assert err[-1] < 0.1, err[-1]
    assert np.all(np.diff(err[len(err) // 2 :]) < 0.01)  # no growth over the second half


def _glide_within_the_oracle_bound(cfg: config_mod.Config) -> None:
    """Over the first three moves (8 s), the pipeline ends within the oracle's bound:
    max(SEED_FACTOR x the oracle's error, the oracle's + SEED_MARGIN_M)."""
    run = run_case("stop_and_go", "datasheet", RATE_HZ, SEED, 8.0, 8, cfg, "six-position", oracle_rests=True)
    oracle = run.final("oracle-smoothed")
    bound = max(SEED_FACTOR * oracle, oracle + SEED_MARGIN_M)
    assert oracle < 0.005, oracle  # the oracle, told the true rests, holds this move
    for method in ("filtered", "smoothed"):
        assert run.final(method) <= bound, (method, run.final(method), bound)


def test_the_default_does_not_take_the_glide_for_a_rest() -> None:
    """The default preset's rest policy (velocity gate, revisable rests) holds this seed."""
    _glide_within_the_oracle_bound(config_mod.parse({}))


@pytest.mark.xfail(
    strict=True,
    reason="the still preset takes the first move's glide for a rest (2.93-3.47 s): its rest test "
    "reads only how still the acceleration is",
)
def test_the_still_preset_does_not_take_the_glide_for_a_rest() -> None:
    _glide_within_the_oracle_bound(config_mod.parse({"estimator": {"preset": "still"}}))
