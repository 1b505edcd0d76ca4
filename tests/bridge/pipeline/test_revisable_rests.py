"""A rest accepted against the gate is revisable (docs/decisions/revisable-rests.md).

slow_moves at 100 Hz, seed 0, six-position calibration: 3.5 s into a move the board cruises at a
steady 0.1 m/s for 2 s. Its acceleration is flat, so the `still` override accepted the stretch as a
rest although the gate refused it (d^2 136 against 16.3). The ZUPTs zeroed the velocity, the real
rest 4 s later was refused for the velocity the move's braking then left, and the run ended
770 mm off (its oracle: 25 mm). With the moving branch kept alive, that real rest is explained by
it and the false rest is revised: 93 mm.
"""

from __future__ import annotations

import numpy as np
import pytest

from bridge import config as config_mod
from bridge.evaluation import harness
from bridge.pipeline import node
from tests.support import needs_kernel


def test_a_steady_cruise_taken_for_a_rest_is_revised_at_the_next_rest() -> None:
    run = harness.run_case("slow_moves", "datasheet", 100, 0, 60.0, 8, config_mod.parse({}), "six-position")
    assert run.final("smoothed") < 0.2  # main before the change: 0.770 m
    assert run.final("filtered") < 0.2


def test_revise_s_zero_makes_every_decision_final() -> None:
    """`[estimator] revise_s = 0`: the moving branch dies at once, and the false rest stands."""
    cfg = config_mod.parse({"estimator": {"revise_s": 0.0}})
    run = harness.run_case("slow_moves", "datasheet", 100, 0, 60.0, 8, cfg, "six-position")
    assert run.final("smoothed") > 0.5  # the cascade the default revises (0.770 m)


@needs_kernel
def test_the_compiled_and_interpreted_estimators_agree_through_a_revision(monkeypatch: pytest.MonkeyPatch) -> None:
    """test_kernel's traces never force a rest against the gate; this run revises one."""
    cfg = config_mod.parse({})
    compiled = harness.run_case("slow_moves", "datasheet", 100, 0, 60.0, 8, cfg, "six-position")
    monkeypatch.setattr(node, "estimator", node.interpreted_estimator())
    interpreted = harness.run_case("slow_moves", "datasheet", 100, 0, 60.0, 8, cfg, "six-position")
    for kind in ("filtered", "smoothed"):
        a, b = compiled.estimates[kind], interpreted.estimates[kind]
        assert a.shape == b.shape
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9)
    assert compiled.final("smoothed") < 0.2  # the revised run, not the cascade
