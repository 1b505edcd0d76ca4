"""The Kalman model's numpy reference, per axis: state [p, v, a], constant acceleration,
white-noise jerk. The live estimator (bridge/pipeline/estimator.py) is held to it by tests; the
evaluation's harness and oracle run it; the pipeline never imports it.

    F = [[1, dt, dt^2/2], [0, 1, dt], [0, 0, 1]]
    Q = qc * [[dt^5/20, dt^4/8, dt^3/6], [dt^4/8, dt^3/3, dt^2/2], [dt^3/6, dt^2/2, dt]]

(Q is filterpy's `Q_continuous_white_noise(3, dt, qc)`.) The seed writes one 9-state filter;
with block-diagonal F, Q, R and per-axis measurements it is exactly three independent 3-state
filters, which is what this runs, vectorised over the axes: x is (3 axes, 3 states), P is
(3, 3, 3). Measurements pick one state component for all three axes (acceleration from the
sensor, velocity = 0 at rest, position from a position-mode node or an external fix); each is a
scalar update per axis, so no matrix is inverted. tests/bridge/evaluation/test_kalman.py holds this to a
plain filterpy KalmanFilter on the same input.

RTS smoothing keeps each step's prior and posterior and runs backwards over a segment.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from ..pipeline.model import DIVERGED_VAR, A, P, V

__all__ = ["DIVERGED_VAR", "A", "AxisKalman", "P", "Step", "V", "process_noise", "rts", "rts_backward", "transition"]


@lru_cache(maxsize=64)
def transition(dt: float) -> np.ndarray:
    m = np.array([[1.0, dt, dt * dt / 2], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    m.setflags(write=False)
    return m


@lru_cache(maxsize=64)
def process_noise(dt: float, qc: float) -> np.ndarray:
    q = qc * np.array(
        [
            [dt**5 / 20, dt**4 / 8, dt**3 / 6],
            [dt**4 / 8, dt**3 / 3, dt**2 / 2],
            [dt**3 / 6, dt**2 / 2, dt],
        ]
    )
    q.setflags(write=False)
    return q


@dataclass
class Step:
    """What RTS needs of one step: F used to get here, prior and posterior."""

    f: np.ndarray
    x_prior: np.ndarray
    p_prior: np.ndarray
    x_post: np.ndarray
    p_post: np.ndarray


@dataclass
class AxisKalman:
    """Three independent [p, v, a] filters, one per axis, stacked: x (3, 3), P (3, 3, 3).

    Invariant: `x` and `p` are replaced by every operation, never written in place (after
    `at_rest` builds them). Priors, step records and snapshots can therefore hold references
    instead of copies, which saves five array copies per sample.
    """

    qc: float
    x: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    p: np.ndarray = field(default_factory=lambda: np.zeros((3, 3, 3)))
    _f: np.ndarray = field(default_factory=lambda: np.eye(3))
    _x_prior: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    _p_prior: np.ndarray = field(default_factory=lambda: np.zeros((3, 3, 3)))

    @classmethod
    def at_rest(cls, qc: float, accel_var: np.ndarray, pos_var: float = 0.0, vel_var: float = 0.0) -> AxisKalman:
        """A filter that knows the node is at the origin and still; acceleration variance given."""
        kf = cls(qc=qc)
        for axis in range(3):
            kf.p[axis] = np.diag([pos_var, vel_var, float(accel_var[axis])])
        return kf

    def predict(self, dt: float) -> None:
        f = transition(dt)
        self._f = f
        self.x = self.x @ f.T
        p = f @ self.p @ f.T + process_noise(dt, self.qc)
        self.p = (p + np.swapaxes(p, 1, 2)) * 0.5  # once per step keeps P symmetric against round-off
        self._x_prior, self._p_prior = self.x, self.p

    def update(self, component: int, z: np.ndarray, r: np.ndarray) -> None:
        """Scalar measurement of state `component` on each axis: z (3,), variance r (3,)."""
        p = self.p
        s = p[:, component, component] + r
        k = p[:, :, component] / s[:, None]  # (3 axes, 3 states)
        innovation = z - self.x[:, component]
        self.x = self.x + k * innovation[:, None]
        self.p = p - k[:, :, None] * p[:, component, None, :]

    def update_with(self, component: int, z: np.ndarray, r: np.ndarray, gain_p: np.ndarray) -> None:
        """The same measurement with the gain that covariance `gain_p` gives (another filter's),
        P in Joseph form: (I - K H) P (I - K H)^T + K r K^T, the error covariance of that
        filter's estimate under this one's process noise (estimator._kf_update_with)."""
        p = self.p
        k = gain_p[:, :, component] / (gain_p[:, component, component] + r)[:, None]
        innovation = z - self.x[:, component]
        self.x = self.x + k * innovation[:, None]
        row = p[:, component, :]  # (axes, 3); P symmetric: the column too
        m = p[:, component, component] + r
        self.p = (p - k[:, :, None] * row[:, None, :] - row[:, :, None] * k[:, None, :]
                  + k[:, :, None] * k[:, None, :] * m[:, None, None])  # fmt: skip

    def step_record(self) -> Step:
        return Step(self._f, self._x_prior, self._p_prior, self.x, self.p)

    def diverged(self) -> bool:
        # one sum catches any NaN or inf; the diagonal's maximum catches a covariance blow-up
        total = float(self.x.sum()) + float(self.p.sum())
        return not math.isfinite(total) or float(self.p.reshape(3, 9)[:, ::4].max()) > DIVERGED_VAR


def rts_backward(steps: list[Step], lo: int, hi: int) -> None:
    """One slice of the Rauch-Tung-Striebel backward pass: smooth steps[hi] down to steps[lo],
    given that steps[hi + 1] is smoothed already (the last step of a segment is its own smoothed
    value). Each smoothed step's x_post and p_post are rebound, never written in place (the
    arrays may be shared: AxisKalman's invariant).

    The gains C_k = P_k F_{k+1}^T P_prior_{k+1}^-1 do not depend on the data: the slice's come
    from one batched solve; only the backward pass itself is a loop.
    """
    if hi < lo:
        return
    nxt = steps[lo + 1 : hi + 2]
    fs_t = np.swapaxes(np.stack([s.f for s in nxt]), 1, 2)  # F_{k+1}^T
    x_prior = np.stack([s.x_prior for s in nxt])
    p_prior = np.stack([s.p_prior for s in nxt])
    pft = np.stack([s.p_post for s in steps[lo : hi + 1]]) @ fs_t[:, None]  # (m, axes, 3, 3)
    c = np.swapaxes(np.linalg.solve(p_prior, np.swapaxes(pft, 2, 3)), 2, 3)
    c_t = np.swapaxes(c, 2, 3)
    for i in range(hi - lo, -1, -1):
        s, n, ck = steps[lo + i], steps[lo + i + 1], c[i]
        s.x_post = s.x_post + np.einsum("aij,aj->ai", ck, n.x_post - x_prior[i])
        s.p_post = s.p_post + ck @ (n.p_post - p_prior[i]) @ c_t[i]


def rts(steps: list[Step]) -> tuple[np.ndarray, np.ndarray]:
    """Rauch-Tung-Striebel over `steps` in one go: smoothed x (N, 3, 3) and P (N, 3, 3, 3).
    (The pipeline runs the same pass in slices, rts_backward; this is the reference.)"""
    own = [dataclasses.replace(s) for s in steps]  # rts_backward rebinds; the caller's steps stay
    rts_backward(own, 0, len(own) - 2)
    return np.stack([s.x_post for s in own]), np.stack([s.p_post for s in own])
