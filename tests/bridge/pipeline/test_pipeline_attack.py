"""Hostile but valid input to one node's pipeline: other triggers of the classes the
field trial found. The cross-process counterparts, over a real pty, are tests/system/test_attack.py."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

import bridge.config as config_mod
from bridge.core.commands import CommandRefused, parse_command
from bridge.core.dispatch import Dispatcher
from bridge.pipeline import Estimate
from bridge.pipeline.calibration import CalibrationStore
from bridge.pipeline.units import G0
from protocol import Axis, Command, IntegratorFlag, Mode, Opcode, Position, RawSample, Status, StatusFlag, Velocity
from tests.support import KERNELS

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


@pytest.mark.parametrize("kernel", KERNELS)
def test_the_rest_window_is_bounded_in_samples(kernel: bool) -> None:
    """rest_window_s at its maximum (10 s) with a board at the shortest supported period (100 us)
    held 100,000 samples per node: the compiled estimator allocated 38 MB per node up front, 127
    nodes 4.9 GB. The window is at most REST_WINDOW_MAX_SAMPLES samples."""
    d = Dispatcher(config_mod.parse({"pipeline": {"rest_window_s": 10, "rest_min_s": 5, "calibration_s": 0.05,
                                                  "smoothing": False}}), store=CalibrationStore(None), kernel=kernel)  # fmt: skip
    rng = np.random.default_rng(1)
    # the window holds 5,000 samples once full (after the 500 of calibration): the interpreted build
    # under tracemalloc takes 2 ms a sample, so it gets 12,000 (over twice the cap), compiled 30,000
    noise = rng.integers(-20, 21, size=(30_000 if kernel else 12_000, 3))
    tracemalloc.start()
    try:
        d.feed(0.0, Status(NODE, 1, Mode.RAW, 64, FLAGS | StatusFlag.BOOTED, 100))
        for k, (dx, dy, dz) in enumerate(noise.tolist()):
            d.feed(1.0, RawSample(NODE, k & 0xFFFF, 512 * 64 + dx, 512 * 64 + dy, 717 * 64 + dz))
        held, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert d.pipelines[NODE].state == "running"
    assert held < 3e6, held  # bytes; one node's whole pipeline (1.9 MB compiled, 1.0 MB Python, measured)


@pytest.mark.parametrize(("arg", "ok"), [("1", False), ("99", False), ("100", True), ("10000000", True),
                                         ("10000001", False), ("4294967295", False)])  # fmt: skip
def test_a_period_command_the_bridge_cannot_serve_is_refused(arg: str, ok: bool) -> None:
    """`cmd/set_period` with 1 was forwarded: the board obeyed and the bridge then refused the
    node as `unsupported`, so one MQTT message knocked a node out."""
    if ok:
        assert parse_command("5", "set_period", arg.encode()) == Command(5, Opcode.SET_PERIOD, int(arg))
        return
    with pytest.raises(CommandRefused) as info:
        parse_command("5", "set_period", arg.encode())
    assert info.value.counter == "bad_argument"


@pytest.mark.parametrize("kernel", KERNELS)
def test_a_fix_with_a_vanishing_sd_is_refused(kernel: bool) -> None:
    """sd = 1e-200 m passed the bounds (it is > 0); its square is 0, so the fix was applied as exact
    (position std 0) or, against a P of 0, reached the gate as 0/0."""
    d = Dispatcher(config_mod.parse({"pipeline": {"calibration_s": 0.05}}), store=CalibrationStore(None), kernel=kernel)
    d.feed(0.0, Status(NODE, 1, Mode.RAW, 16, FLAGS | StatusFlag.BOOTED, 1000))
    for k in range(300):
        d.feed(1.0, RawSample(NODE, k, 512 * 16 + k % 3, 512 * 16, 717 * 16))
    pipe = d.pipelines[NODE]
    assert pipe.state == "running"
    for sd in (1e-200, 1e-160, 1e-7):
        assert pipe.apply_fix(np.zeros(3), np.full(3, sd)).reason == "out_of_bounds", sd
    assert pipe.apply_fix(np.zeros(3), np.full(3, 1e-6))


@pytest.mark.parametrize("kernel", KERNELS)
def test_after_a_divergence_the_std_says_the_position_is_lost(kernel: bool) -> None:
    """A seq gap of 30000 samples at the seed's 53.92 ms (27 minutes unseen) diverges the
    prediction; the filter restarted at the origin with a std of 1 m, which no one can know: the
    node may have been carried anywhere. The std stays wide until a fix, and a fix is taken."""
    d = Dispatcher(config_mod.parse({"pipeline": {"calibration_s": 0.5}}), store=CalibrationStore(None), kernel=kernel)
    d.feed(0.0, Status(NODE, 1, Mode.RAW, 16, FLAGS | StatusFlag.BOOTED, 53920))
    for k in range(30):
        d.feed(1.0, RawSample(NODE, k, 512 * 16 + k % 3, 512 * 16, 717 * 16))
    pipe = d.pipelines[NODE]
    assert pipe.state == "running"
    with np.errstate(over="ignore", invalid="ignore"):
        out = [e for k in range(30_030, 30_100) for e in d.feed(1.0, RawSample(NODE, k, 512 * 16 + k % 3, 512 * 16,
                                                                                717 * 16))]  # fmt: skip
    assert pipe.counters.diverged == 1 and out
    assert all(min(e.std) > 1e3 for e in out), [e.std for e in out[:3]]
    assert pipe.apply_fix(np.array([2.0, 3.0, 0.0]), np.full(3, 0.05))
    after = d.feed(1.0, RawSample(NODE, 30_100, 512 * 16, 512 * 16, 717 * 16))
    assert after and max(after[0].std) < 0.1 and abs(after[0].position[0] - 2.0) < 0.1


def test_a_status_flood_does_not_flood_the_log(caplog: pytest.LogCaptureFixture) -> None:
    """A board alternating between a supported and an unsupported period logged a warning per
    STATUS (one line per frame: 10,000 a second from one board). Each reason is said once per node."""
    d = _dispatcher()
    with caplog.at_level("WARNING", logger="accelbridge.pipeline"):
        for i in range(1000):
            d.feed(0.0, Status(NODE, 1, Mode.RAW, 16, FLAGS, 99 if i % 2 else 100))
    assert d.pipelines[NODE].state == "unsupported"  # the last STATUS said 99 us
    assert len([r for r in caplog.records if "unsupported" in r.getMessage()]) == 1
