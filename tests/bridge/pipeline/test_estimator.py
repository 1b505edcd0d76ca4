"""estimator.Estimator against the reference model (kalman.py's AxisKalman and rts, which
tests/bridge/evaluation/test_kalman.py holds to filterpy): the same filtered and smoothed estimates on a
position-mode segment that ends in a board rest, and the same filter on raw samples (units.py's
chain, the bias subtracted) when no rest is ever detected. Run on whichever build is installed
(tests/bridge/pipeline/test_kernel.py holds the other one to it)."""

from __future__ import annotations

import dataclasses

import numpy as np

from bridge.evaluation.kalman import A, AxisKalman, P, V, rts
from bridge.pipeline.estimator import Estimator
from bridge.pipeline.params import FilterParams
from bridge.pipeline.units import counts_to_mps2, mean_counts

PERIOD_S = 0.01


@dataclasses.dataclass
class _Counters:
    rewinds: int = 0
    truncated: int = 0
    bad_value: int = 0


def _params(**changes: object) -> FilterParams:
    base = FilterParams(qc=10.0, r=(1e-4, 2e-4, 1.5e-4), zupt_var=4e-6, bias_walk2=1e-6, period_s=PERIOD_S, window=10,
                        rest_min_samples=20, rest_accel=0.05, var_bound=0.01, smoothing=True, history_steps=5000,
                        smooth_steps=8)  # fmt: skip
    return dataclasses.replace(base, **changes)  # type: ignore[arg-type]


def _close(a: tuple[float, ...], b: np.ndarray) -> bool:
    return bool(np.allclose(a, b, rtol=1e-9, atol=1e-12))


def test_a_position_segment_is_filtered_and_smoothed_as_the_reference() -> None:
    params = _params()
    est = Estimator(params, node=3, counters=_Counters())
    est.restart(0.0, (1.0, 1.0, 1.0))
    ref = AxisKalman.at_rest(params.qc, np.ones(3))
    rng = np.random.default_rng(1)
    steps, out = [], []
    n = 300
    r = np.array(params.r)
    for k in range(n):
        z = np.array([0.5, -0.2, 0.1]) * (k * PERIOD_S) ** 2 + rng.normal(0, 0.01, 3)
        rest = k == n - 1
        out += est.step_position(k, k, 100.0 + k * PERIOD_S, *z.tolist(), rest) or []
        if k:
            ref.predict(PERIOD_S)
        ref.update(P, z, r)
        if rest:
            ref.update(V, np.zeros(3), np.full(3, params.zupt_var))
        steps.append(ref.step_record())
        assert _close(out[-1].position, ref.x[:, P]) and _close(out[-1].velocity, ref.x[:, V])
        assert _close(out[-1].acceleration, ref.x[:, A]) and _close(out[-1].std, np.sqrt(ref.p[:, P, P]))
    smoothed = est.drain()
    xs, ps = rts(steps)
    assert [e.seq for e in smoothed] == list(range(n)) and {e.kind for e in smoothed} == {"smoothed"}
    for e, x, p in zip(smoothed, xs, ps, strict=True):
        assert _close(e.position, x[:, P]) and _close(e.velocity, x[:, V]) and _close(e.std, np.sqrt(p[:, P, P]))


def test_raw_samples_are_filtered_as_the_reference() -> None:
    zero, cpg, gravity = np.array([512.0, 511.0, 513.0]), np.array([204.8, 204.0, 205.5]), np.array([0.0, 0.0, 1.0])
    params = _params(var_bound=-1.0, oversample=8, zero=tuple(zero), counts_per_g=tuple(cpg), gravity=tuple(gravity))
    bias = np.array([0.01, -0.02, 0.005])
    est = Estimator(params, node=3, counters=_Counters(), bias=tuple(bias))
    est.restart(0.0, params.r)
    r = np.array(params.r)
    ref = AxisKalman.at_rest(params.qc, r)
    rng = np.random.default_rng(2)
    for k in range(500):
        sums = tuple(int(v) for v in np.round((zero + cpg * gravity + rng.normal(0, 20, 3)) * 8))
        out = est.step_raw(k, k, k * PERIOD_S, *map(float, sums))
        assert out is not None and len(out) == 1 and not out[0].stationary  # var_bound < 0: never a rest
        if k:
            ref.predict(PERIOD_S)
        ref.update(A, counts_to_mps2(mean_counts(sums, 8), zero, cpg, gravity) - bias, r)
        assert _close(out[0].position, ref.x[:, P]) and _close(out[0].acceleration, ref.x[:, A])
    x, p, _, _ = est.state()
    assert np.allclose(x, ref.x, rtol=1e-9, atol=1e-12) and np.allclose(p, ref.p, rtol=1e-9, atol=1e-15)
    assert est.fix([0.1, 0.2, 0.3], [1e-4] * 3) is False
    ref.update(P, np.array([0.1, 0.2, 0.3]), np.full(3, 1e-4))
    assert np.allclose(est.state()[0], ref.x, rtol=1e-9, atol=1e-12)
