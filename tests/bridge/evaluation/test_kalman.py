"""The bridge's per-axis vectorised filter against a plain filterpy KalmanFilter (9 states)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import KalmanFilter, rts_smoother
from scipy.linalg import block_diag

from bridge.evaluation.kalman import A, AxisKalman, P, V, process_noise, rts


def _filterpy_9(qc: float, accel_var: np.ndarray) -> KalmanFilter:
    kf = KalmanFilter(dim_x=9, dim_z=3)
    kf.x = np.zeros((9, 1))
    kf.P = np.diag(np.ravel([[0.0, 0.0, accel_var[i]] for i in range(3)]))
    return kf


def _f9(dt: float) -> np.ndarray:
    f = np.array([[1.0, dt, dt * dt / 2], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    return block_diag(f, f, f)


def _h9(component: int) -> np.ndarray:
    h = np.zeros((3, 9))
    for axis in range(3):
        h[axis, 3 * axis + component] = 1.0
    return h


def test_process_noise_is_filterpy_continuous_white_noise() -> None:
    for dt in (0.001, 0.01, 0.2):
        np.testing.assert_allclose(process_noise(dt, 7.0), Q_continuous_white_noise(3, dt, spectral_density=7.0),
                                   rtol=1e-12)  # fmt: skip


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_filter_and_smoother_agree_with_filterpy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    qc, dt = 10.0, 0.01
    accel_var = np.array([1e-4, 2e-4, 3e-4])
    zupt_var = 0.002**2
    ours = AxisKalman.at_rest(qc, accel_var)
    ref = _filterpy_9(qc, accel_var)
    ref.F = _f9(dt)
    ref.Q = block_diag(*(Q_continuous_white_noise(3, dt, spectral_density=qc),) * 3)
    steps, xs_ref, ps_ref = [], [], []
    for k in range(400):
        gap = 1 + int(rng.integers(0, 3) == 0)  # some missing samples: predicted across
        if k:
            ours.predict(gap * dt)
            ref.F = _f9(gap * dt)
            ref.Q = block_diag(*(Q_continuous_white_noise(3, gap * dt, spectral_density=qc),) * 3)
            ref.predict()
        z = rng.normal(0.0, 0.3, 3) + np.sin(k * 0.05)
        ours.update(A, z, accel_var)
        ref.update(z.reshape(3, 1), R=np.diag(accel_var), H=_h9(A))  # a column vector: see filterpy's pitfall
        if k % 50 < 10:  # at rest: the zero-velocity pseudo-measurement
            ours.update(V, np.zeros(3), np.full(3, zupt_var))
            ref.update(np.zeros((3, 1)), R=np.eye(3) * zupt_var, H=_h9(V))
        assert ref.x.shape == (9, 1)
        ref_x = ref.x.reshape(3, 3)
        ref_p = np.stack([ref.P[3 * a : 3 * a + 3, 3 * a : 3 * a + 3] for a in range(3)])
        np.testing.assert_allclose(ours.x, ref_x, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(ours.p, ref_p, rtol=1e-9, atol=1e-15)
        steps.append(ours.step_record())
        xs_ref.append(ref.x.copy())
        ps_ref.append(ref.P.copy())
    # RTS over the same steps. filterpy's module-level smoother takes Fs[k], Qs[k] as the step
    # from k to k+1; our Step records the F that led to it.
    xs, ps = rts(steps[1:])
    fs = [block_diag(*(s.f,) * 3) for s in steps[2:]] + [np.eye(9)]
    qs = [block_diag(*(process_noise(round(s.f[0, 1], 6), qc),) * 3) for s in steps[2:]] + [np.zeros((9, 9))]
    x_ref, p_ref, _, _ = rts_smoother(np.array(xs_ref[1:]), np.array(ps_ref[1:]), Fs=fs, Qs=qs)
    np.testing.assert_allclose(xs, x_ref.reshape(-1, 3, 3), rtol=1e-7, atol=1e-10)
    p_ref_axes = np.stack([[p[3 * a : 3 * a + 3, 3 * a : 3 * a + 3] for a in range(3)] for p in p_ref])
    np.testing.assert_allclose(ps, p_ref_axes, rtol=1e-6, atol=1e-12)
    assert ps[0, 0, P, P] <= steps[1].p_post[0, P, P] + 1e-15  # smoothing never adds uncertainty


def test_position_variance_grows_without_zupt() -> None:
    """Accelerations alone leave position unobservable: its variance grows without bound."""
    kf = AxisKalman.at_rest(10.0, np.full(3, 1e-4))
    seen = []
    for k in range(4000):
        if k:
            kf.predict(0.01)
        kf.update(A, np.zeros(3), np.full(3, 1e-4))
        if k % 1000 == 999:
            seen.append(kf.p[0, P, P])
    # no steady state: every 10 s the variance more than doubles (about T^3 growth)
    assert all(b > 2 * a for a, b in itertools.pairwise(seen)), seen
