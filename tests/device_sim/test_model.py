"""The simulator's sensor, ADC, firmware arithmetic, scenarios and determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from device_sim import scenarios
from device_sim.board import SimBoard, Timing
from device_sim.firmware import MINNOZERO, ZEROTOSTOP, Firmware, wrap32
from device_sim.sensor import G0, Device, SensorConfig, profile
from protocol import Command, Mode, Opcode, RawSample, Status


def test_ideal_device_is_the_nominal_chain() -> None:
    dev = Device.draw(profile("ideal"), np.random.default_rng(0))
    np.testing.assert_allclose(dev.zero_g_v, 1.65)
    np.testing.assert_allclose(dev.counts_per_g(), 204.8)  # 0.66 V/g into 3.3 V -> 1024 codes
    volts = dev.voltages(np.array([[0.0, 0.0, G0]]), np.array([25.0]), np.random.default_rng(0))
    np.testing.assert_allclose(volts, [[1.65, 1.65, 1.65 + 0.66]])
    np.testing.assert_array_equal(dev.adc(np.array([0.0, 1.65, 3.3, 5.0, -1.0])), [0, 512, 1023, 1023, 0])


def test_static_errors_stay_within_datasheet_bounds() -> None:
    cfg = SensorConfig()
    rng = np.random.default_rng(1)
    devs = [Device.draw(cfg, rng) for _ in range(400)]
    zero = np.array([d.zero_g_v for d in devs])
    sens = np.array([d.sensitivity_v_per_g for d in devs])
    assert np.all(np.abs(zero / 1.65 - 1) <= 0.06 + 1e-12) and np.max(np.abs(zero / 1.65 - 1)) > 0.05
    assert np.all(np.abs(sens / 0.66 - 1) <= 0.10 + 1e-12) and np.max(np.abs(sens / 0.66 - 1)) > 0.09


def test_noise_density_gives_the_datasheet_spread() -> None:
    cfg = profile("noise-only")
    dev = Device.draw(cfg, np.random.default_rng(2))
    v = dev.voltages(np.zeros((200_000, 3)), np.full(200_000, 25.0), np.random.default_rng(3))
    sd_g = v.std(axis=0) / 0.66
    expect = 50e-6 * math.sqrt(math.pi / 2 * 1500.0)
    np.testing.assert_allclose(sd_g, expect, rtol=0.02)


def test_temperature_drift_moves_zero_g() -> None:
    cfg = profile("ideal").with_overrides({"zero_g_tempco_max_g_per_c": 0.0005})
    dev = Device.draw(cfg, np.random.default_rng(4))
    rng = np.random.default_rng(0)
    cold = dev.voltages(np.zeros((1, 3)), np.array([25.0]), rng)
    hot = dev.voltages(np.zeros((1, 3)), np.array([45.0]), rng)
    drift_g = (hot - cold)[0] / dev.sensitivity_v_per_g
    np.testing.assert_allclose(drift_g, 20 * dev.zero_g_tempco_g_per_c)
    assert np.all(np.abs(drift_g) <= 0.01 + 1e-12) and np.any(drift_g != 0)


def test_firmware_integer_arithmetic_by_hand() -> None:
    fw = Firmware(oversample=4)
    fw.calibrate([512 * 1024 + 1023, 500 * 1024, 600 * 1024])  # >> 10 drops the remainder
    assert fw.zero == [512, 500, 600]
    assert fw.acceleration([4 * 515, 4 * 503, 4 * 604]) == [0, 0, 4]  # |a| <= 3 is dead band
    out = fw.step([4 * 522, 4 * 500, 4 * 600])  # a = 10: v = 0 + 0 + (10 >> 1) = 5, p = 0 + 0 + (5 >> 1) = 2
    assert (out.velocity[0], out.position[0]) == (5, 2)
    out = fw.step([4 * 522 + 3, 4 * 500, 4 * 600])  # sum // 4 floors the extra 3 away: a = 10 again
    assert (out.velocity[0], out.position[0]) == (15, 12)  # v = 5 + 10 + 0; p = 2 + 5 + (10 >> 1)
    out = fw.step([4 * 506, 4 * 500, 4 * 600])  # a = -6: v = 15 + 10 + (-16 >> 1) = 17
    assert out.velocity[0] == 17 and out.position[0] == 12 + 15 + 1
    for _ in range(ZEROTOSTOP):
        out = fw.step([4 * 512, 4 * 500, 4 * 600])
    assert out.velocity[0] != 0 and not out.movement_end[0]
    out = fw.step([4 * 512, 4 * 500, 4 * 600])  # the 26th zero sample ends the movement
    assert out.velocity[0] == 0 and out.movement_end[0]
    assert MINNOZERO == 3


def test_listing_compatible_reproduces_the_bugs() -> None:
    fw = Firmware(oversample=4, listing_compatible=True)
    fw.calibrate([512 * 1024, 512 * 1024, 512 * 1024])
    assert fw.zero[2] == 512 * 1024  # z never divided
    a1 = fw.acceleration([4 * 520] * 3)
    a2 = fw.acceleration([4 * 520] * 3)
    assert a1[0] == 8 and a2[0] == 1040 - 512  # the accumulator is never reset
    fw2 = Firmware(oversample=1, listing_compatible=True)
    fw2.calibrate([0, 0, 0])
    fw2._accumulator = [0, 0, 0]  # noqa: SLF001  sets the listing's accumulator to isolate the velocity step
    assert fw2.step([10, 0, 0]).velocity[0] == 5  # v = v + ((a - a_prev) >> 1): no rectangle term


def test_wrap32() -> None:
    assert wrap32(2**31) == -(2**31) and wrap32(-(2**31) - 1) == 2**31 - 1 and wrap32(5) == 5


@pytest.mark.parametrize("name", sorted(scenarios.SCENARIOS))
def test_scenarios_are_consistent(name: str) -> None:
    """Truth velocity and acceleration are the derivatives of the truth position; all start at rest."""
    sc = scenarios.get(name, seed=1)
    t = np.linspace(0.5, sc.duration_s - 0.5, 4001)
    p, v, a = sc.truth(t)
    dt = t[1] - t[0]
    np.testing.assert_allclose(np.gradient(p, dt, axis=0)[2:-2], v[2:-2], atol=2e-3 * max(1.0, np.abs(v).max()))
    # the paper's constant-acceleration cases switch acceleration on in a step: allow those samples
    close = np.abs(np.gradient(v, dt, axis=0) - a) <= 2e-2 * max(1.0, np.abs(a).max())
    assert close[2:-2].mean() > 0.999
    p0, v0, _ = sc.truth(np.array([0.0]))
    np.testing.assert_allclose(p0, 0.0, atol=1e-12)
    np.testing.assert_allclose(v0, 0.0, atol=1e-12)


def _frames(seed: int, duration: float = 3.0) -> list:
    board = SimBoard(node=9, scenario=scenarios.get("stop_and_go", seed=1), sensor=SensorConfig(),
                     timing=Timing(10000, 8), seed=seed)  # fmt: skip
    return board.advance(duration)


def test_same_seed_same_frames_other_seed_other_frames() -> None:
    assert _frames(1) == _frames(1)
    assert _frames(1) != _frames(2)


def test_board_streams_and_obeys_commands() -> None:
    board = SimBoard(node=9, scenario=scenarios.get("still", seed=0), sensor=profile("ideal"),
                     timing=Timing(10000, 8), seed=0)  # fmt: skip
    frames = board.advance(1.005)
    raws = [m for _, m in frames if isinstance(m, RawSample)]
    assert isinstance(frames[0][1], Status) and len(raws) == 100
    assert [r.seq for r in raws] == list(range(100))
    # at rest, flat: z reads 1 g above the zero (8 conversions of 512 + 204.8 counts)
    assert all(abs(r.z - 8 * (512 + 204.8)) <= 8 and abs(r.x - 8 * 512) <= 8 for r in raws)
    board.handle(Command(9, Opcode.STOP, 0), 1.0)
    assert not any(isinstance(m, RawSample) for _, m in board.advance(2.0))
    board.handle(Command(9, Opcode.SET_PERIOD, 20000), 2.0)
    board.handle(Command(9, Opcode.START, 0), 2.0)
    board.handle(Command(0, Opcode.REQUEST_STATUS, 0), 2.0)  # broadcast
    frames = board.advance(3.0)
    statuses = [m for _, m in frames if isinstance(m, Status)]
    assert statuses and statuses[0].period_us == 20000
    assert 45 <= sum(isinstance(m, RawSample) for _, m in frames) <= 50
    board.handle(Command(8, Opcode.STOP, 0), 3.0)  # another node's command
    assert any(isinstance(m, RawSample) for _, m in board.advance(3.5))
    board.handle(Command(9, Opcode.SET_MODE, int(Mode.POSITION)), 3.5)
    kinds = {type(m).__name__ for _, m in board.advance(4.0)}
    assert {"Position", "Velocity"} <= kinds and "RawSample" not in kinds
