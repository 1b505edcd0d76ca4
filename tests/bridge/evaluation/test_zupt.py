"""The rest policy's offline reference (bridge/evaluation/zupt.py) and the scenarios built to test it."""

from __future__ import annotations

import math

import numpy as np

from bridge.evaluation import zupt
from bridge.pipeline.rest import RestDetector
from device_sim import scenarios
from device_sim.sensor import G0

PERIOD_S = 0.01
NOISE_MPS2 = 0.0085  # about the datasheet sensor's per-sample noise at oversample 8


def test_handheld_tilts_the_board_at_pauses_and_its_tremor_is_settable() -> None:
    sc = scenarios.get("handheld:tremor_mg=10,band=8-12", seed=3, duration_s=20.0)
    t = np.arange(0.0, sc.duration_s, 0.001)
    rest_rms_mg = np.std(sc.trajectory(t[t < scenarios.REST_S])[2], axis=0) / G0 * 1e3
    assert np.all((rest_rms_mg > 7) & (rest_rms_mg < 13)), rest_rms_mg
    up = sc.rotations(t)[:, :, 2]  # world z in board axes
    tilt_deg = np.degrees(np.arccos(np.clip(up[:, 2], -1, 1)))
    assert 0.9 < tilt_deg.max() < 6.0 and tilt_deg[0] == 0.0
    quiet = scenarios.handheld(3, 20.0, tremor_mg=0.0)
    slow = scenarios.slow_moves(1, 30.0)
    assert np.abs(slow.trajectory(t)[2]).max() < 0.1  # slow moves peak under 0.1 m/s^2
    assert np.abs(quiet.trajectory(t[t < scenarios.REST_S])[2]).max() == 0.0


def _tilted_pause(tilt_deg: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """1 s still, a 0.6 s brisk back-and-forth, then 1.5 s still with the board tilted."""
    rng = np.random.default_rng(seed)
    g = np.array([0.0, 0.0, G0])
    still = np.tile(g, (100, 1))
    tau = np.arange(60) * PERIOD_S
    move = g + np.outer(2.0 * np.sin(2 * math.pi * tau / 0.6), [1.0, 0.3, 0.0])
    c, s = math.cos(math.radians(tilt_deg)), math.sin(math.radians(tilt_deg))
    tilted = np.tile(np.array([[1, 0, 0], [0, c, -s], [0, s, c]]) @ g, (150, 1))
    f = np.vstack([still, move, tilted]) + rng.normal(0, NOISE_MPS2, (310, 3))
    return f, g


def test_a_tilted_pause_is_a_rest_for_the_new_detector_and_not_for_today_s() -> None:
    f, g = _tilted_pause(1.5)
    new = zupt.detect(f, PERIOD_S, noise_var=np.full(3, NOISE_MPS2**2), gravity=g)
    # today's detector as node.py configures it (0.25 s window, 0.3 s minimum, 5 mg, 6x noise)
    window = 25
    var = 3 * NOISE_MPS2**2
    today = RestDetector(window=window, min_samples=30, accel_mps2=0.05 + 3 * math.sqrt(var / window),
                         var_bound=6 * var)  # fmt: skip
    flags = [today.update(a - g) for a in f]
    assert new[-50:].all() and not new[110:150].any()  # the tilted pause is a rest; the move is not
    assert not any(flags[-50:])  # 26 mg of gravity left in the "gravity-free" acceleration


def test_track_relevels_at_the_pause() -> None:
    f, g = _tilted_pause(1.5)
    tr = zupt.track(f, PERIOD_S, noise_var=np.full(3, NOISE_MPS2**2), gravity=g, qc=10.0)
    assert tr.rest[-50:].all()
    assert any(abs(tilt - 1.5) < 0.3 for tilt in tr.tilts_deg), tr.tilts_deg


def _slow_glide() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """1 s still, a 0.5 m minimum-jerk move over 6 s (peak 0.08 m/s^2), 2 s still."""
    b = scenarios.PiecewiseBuilder().rest(1.0).move(np.array([0.5, 0.0, 0.0]), 6.0).rest(2.0)
    t = np.arange(0.0, b.t, PERIOD_S)
    _, v, a = b.build()(t)
    f = a + np.array([0.0, 0.0, G0]) + np.random.default_rng(1).normal(0, NOISE_MPS2, (len(t), 3))
    return t, f, v


def test_the_gate_refuses_the_quiet_middle_of_a_slow_move() -> None:
    _, f, v = _slow_glide()
    kwargs = dict(noise_var=np.full(3, NOISE_MPS2**2), gravity=np.array([0.0, 0.0, G0]), qc=10.0)
    gated = zupt.track(f, PERIOD_S, **kwargs)  # type: ignore[arg-type]
    ungated = zupt.track(f, PERIOD_S, config=zupt.ZuptConfig(gate=False), **kwargs)  # type: ignore[arg-type]
    fast = np.linalg.norm(v, axis=1) > 0.05
    assert ungated.rest[fast].mean() > 0.2  # without the gate, the glide is called a rest
    assert gated.rest[fast].mean() < 0.05 and gated.refused > 0
    assert gated.rest[-50:].all()  # and the rest after it is still found
