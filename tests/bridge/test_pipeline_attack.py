"""Hostile but valid input to one node's pipeline (issue 12): other triggers of the classes the
field trial found. The cross-process counterparts, over a real pty, are tests/system/test_attack.py."""

from __future__ import annotations

import numpy as np
import pytest

import bridge.config as config_mod
from bridge.dispatch import Dispatcher
from bridge.pipeline import Estimate
from bridge.pipeline.calibration import CalibrationStore
from bridge.pipeline.units import G0
from protocol import Axis, IntegratorFlag, Mode, Position, Status, StatusFlag, Velocity

NODE = 9
FLAGS = StatusFlag.CALIBRATED | StatusFlag.STREAMING


def _dispatcher(**pipeline: object) -> Dispatcher:
    return Dispatcher(config_mod.parse({"pipeline": {"smoothing": False, **pipeline}}), store=CalibrationStore(None))


def _position(d: Dispatcher, seq: int, p: tuple[int, int, int], t: float = 1.0) -> list[Estimate]:
    out: list[Estimate] = []
    for axis in range(3):
        out += d.feed(t, Position(NODE, seq, Axis(axis), IntegratorFlag(0), p[axis]))
    for axis in range(3):
        out += d.feed(t, Velocity(NODE, seq, Axis(axis), IntegratorFlag(0), 0))
    return out


def test_a_board_that_resets_its_integrator_is_followed_at_once() -> None:
    """RESET_INTEGRATOR from another host (or a board's own reset without BOOTED) moves the board's
    origin: the filter used to glide there over many samples with a std of a millimetre."""
    d = _dispatcher()
    period_us = 10_000
    d.feed(0.0, Status(NODE, 1, Mode.POSITION, 64, FLAGS | StatusFlag.BOOTED, period_us))
    m_per_count = G0 / 204.8 * (period_us * 1e-6) ** 2
    at = round(0.5 / m_per_count)  # half a metre out, still
    out = [e for k in range(200) for e in _position(d, k, (at if k < 100 else 0, 0, 0))]
    assert len(out) == 200
    for k, e in enumerate(out):
        board = (at if k < 100 else 0) * m_per_count
        assert abs(e.position[0] - board) <= 4 * e.std[0] + 1e-3, (k, e)
    assert d.pipelines[NODE].counters.jumps == 1


@pytest.mark.parametrize("period_us", [10_000_000, 1_000_000])
def test_board_positions_beyond_the_bound_are_refused_not_published(period_us: int) -> None:
    """At 10 s one count*sample^2 is 4.8 m: the integrator's full range is 1e10 m, published with
    a std of 1 cm. Beyond 1e6 m (the fixes' bound too) a board position is a bad value."""
    d = _dispatcher()
    d.feed(0.0, Status(NODE, 1, Mode.POSITION, 64, FLAGS | StatusFlag.BOOTED, period_us))
    out = [e for k, v in enumerate([0, 2**31 - 1, 2**31 - 1, -(2**31), 1, 0]) for e in _position(d, k, (v, -v, 0))]
    assert out and all(np.all(np.abs(e.position) <= 1e6) for e in out)
    assert d.pipelines[NODE].counters.bad_value == 3
