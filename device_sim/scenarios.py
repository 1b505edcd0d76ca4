"""Motion scenarios with exact ground truth: position, velocity, acceleration and attitude.

A scenario is evaluated at arbitrary times (every ADC conversion has its own), in closed form
where possible: piecewise quintic polynomials (rests, minimum-jerk moves, ramps, C2 random
trajectories) and sinusoids. World frame: z up, gravity (0, 0, -g0). `attitude(t)` is the
rotation from world to board axes; the board starts level (z up) unless a scenario says
otherwise. Every scenario starts with `rest_s` seconds at rest so that the board and the host
can calibrate.

The truth the simulator writes is in the *calibration frame*: the board's axes at t = 0,
origin at the board's position at t = 0 (what the bridge estimates).
"""

from __future__ import annotations

import csv
import math
import pathlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Final, Protocol

import numpy as np

from .sensor import G0

REST_S: Final = 2.0  # leading rest: 1024 conversions on the board, 1 s on the host, margin
HAND_PEAK_MPS2: Final = 5.0  # the handheld scenario's moves peak at most here (half a g)


class Trajectory(Protocol):
    def __call__(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position, velocity, acceleration), each (len(t), 3), world frame."""
        ...


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    duration_s: float
    trajectory: Trajectory
    attitude: Callable[[np.ndarray], np.ndarray] | None = None  # (N,) -> (N, 3, 3)
    path_length_m: float | None = None

    def rotations(self, t: np.ndarray) -> np.ndarray:
        if self.attitude is None:
            return np.broadcast_to(np.eye(3), (len(t), 3, 3))
        return self.attitude(t)

    def specific_force(self, t: np.ndarray) -> np.ndarray:
        """What an ideal accelerometer on the board reads, board frame, m/s^2, (N, 3)."""
        # a Piecewise (most scenarios) evaluates its acceleration alone: the simulator's hot path
        acc = self.trajectory.acceleration(t) if isinstance(self.trajectory, Piecewise) else self.trajectory(t)[2]
        f_world: np.ndarray = acc + np.array([0.0, 0.0, G0])
        if self.attitude is None:  # (the identity: the product would return f_world unchanged)
            return f_world
        f_board: np.ndarray = np.einsum("nij,nj->ni", self.attitude(t), f_world)
        return f_board

    def truth(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(p, v, a) in the calibration frame (board axes and position at t = 0)."""
        pos, vel, acc = self.trajectory(t)
        p0, _, _ = self.trajectory(np.zeros(1))
        r0 = self.rotations(np.zeros(1))[0]
        return (pos - p0) @ r0.T, vel @ r0.T, acc @ r0.T

    def rests(self) -> list[tuple[float, float]]:
        """The true rests: [start, end) seconds, ascending, where the board neither moves nor
        turns (a hand's tremor aside: it averages out and carries no displacement); the last
        one may end at infinity. Raises ValueError for a trajectory whose rests are not known
        in closed form (a CSV)."""
        rests = [(0.0, math.inf)]
        parts = self.trajectory.parts if isinstance(self.trajectory, Sum) else (self.trajectory,)
        for part in parts:
            if isinstance(part, Piecewise):
                still = np.all(part.coeffs[:, 1:] == 0, axis=(1, 2))
                ends = [*part.starts[1:], math.inf]
                mine = [(float(a), float(b)) for a, b, s in zip(part.starts, ends, still, strict=True) if s]
            elif isinstance(part, SineFromRest):
                mine = [(0.0, part.t0)]
            elif isinstance(part, Tremor):
                continue
            else:
                raise ValueError(f"{self.name}: its rests are not known in closed form")
            rests = _intersect(rests, _merge(mine))
        for a, b in _turns(self.attitude):
            rests = _intersect(rests, [(-math.inf, a), (b, math.inf)])
        return [(a, b) for a, b in rests if b > a]


def _merge(intervals: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """Ascending intervals with the touching ones joined (a rest followed by a rest)."""
    out: list[tuple[float, float]] = []
    for a, b in intervals:
        if out and a <= out[-1][1]:
            out[-1] = (out[-1][0], max(b, out[-1][1]))
        else:
            out.append((a, b))
    return out


def _intersect(xs: list[tuple[float, float]], ys: list[tuple[float, float]]) -> list[tuple[float, float]]:
    return [(max(a, c), min(b, d)) for a, b in xs for c, d in ys if min(b, d) > max(a, c)]


def _turns(attitude: Callable[[np.ndarray], np.ndarray] | None) -> list[tuple[float, float]]:
    """Where an attitude schedule turns the board ([start, end) seconds); none for a fixed one."""
    if isinstance(attitude, AttitudeSchedule):
        return [(float(a), float(a) + attitude.turn_s) for a in attitude.turn_starts]
    if isinstance(attitude, TiltSchedule):
        return [(float(a), float(a + d)) for a, d in zip(attitude.starts, attitude.durations, strict=True)]
    return []


# --- piecewise quintic polynomials ---------------------------------------------------------


def quintic(p0: np.ndarray, v0: np.ndarray, a0: np.ndarray, p1: np.ndarray, v1: np.ndarray,
            a1: np.ndarray, T: float) -> np.ndarray:  # fmt: skip
    """Coefficients (6, 3) of the quintic with the given boundary states over duration T."""
    c0, c1, c2 = p0, v0, a0 / 2
    m = np.array([[T**3, T**4, T**5], [3 * T**2, 4 * T**3, 5 * T**4], [6 * T, 12 * T**2, 20 * T**3]])
    rhs = np.stack([p1 - (c0 + c1 * T + c2 * T**2), v1 - (c1 + 2 * c2 * T), a1 - 2 * c2])
    c345 = np.linalg.solve(m, rhs)
    return np.vstack([c0, c1, c2, c345])


@dataclass(frozen=True)
class Piecewise:
    """Segments starting at `starts` (ascending, first 0) with quintic coefficients (S, 6, 3)."""

    starts: np.ndarray
    coeffs: np.ndarray

    def __call__(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = np.asarray(t, dtype=float)
        idx = np.clip(np.searchsorted(self.starts, t, side="right") - 1, 0, len(self.starts) - 1)
        tau = (t - self.starts[idx])[:, None]
        c = self.coeffs[idx]  # (N, 6, 3)
        pos = c[:, 0] + tau * (c[:, 1] + tau * (c[:, 2] + tau * (c[:, 3] + tau * (c[:, 4] + tau * c[:, 5]))))
        vel = c[:, 1] + tau * (2 * c[:, 2] + tau * (3 * c[:, 3] + tau * (4 * c[:, 4] + tau * 5 * c[:, 5])))
        acc = 2 * c[:, 2] + tau * (6 * c[:, 3] + tau * (12 * c[:, 4] + tau * 20 * c[:, 5]))
        return pos, vel, acc

    def acceleration(self, t: np.ndarray) -> np.ndarray:
        """The third of __call__'s results alone (the same arithmetic, so the same values)."""
        t = np.asarray(t, dtype=float)
        idx = np.clip(np.searchsorted(self.starts, t, side="right") - 1, 0, len(self.starts) - 1)
        tau = (t - self.starts[idx])[:, None]
        c = self.coeffs[idx]
        acc: np.ndarray = 2 * c[:, 2] + tau * (6 * c[:, 3] + tau * (12 * c[:, 4] + tau * 20 * c[:, 5]))
        return acc


class PiecewiseBuilder:
    """Builds a C2 piecewise quintic from rests and moves, keeping the end state."""

    def __init__(self) -> None:
        self.t = 0.0
        self.p = np.zeros(3)
        self.v = np.zeros(3)
        self.a = np.zeros(3)
        self._starts: list[float] = []
        self._coeffs: list[np.ndarray] = []
        self.path_length = 0.0

    def add_segment(self, coeffs: np.ndarray, duration: float) -> None:
        """One segment of `duration` s: (6, 3) polynomial coefficients in powers of the segment's
        own time. rest/move keep the curve C2; a caller adding its own keeps what it needs."""
        self._starts.append(self.t)
        self._coeffs.append(coeffs)
        seg = Piecewise(np.array([0.0]), coeffs[None])
        taus = np.linspace(0, duration, 200)
        pos, vel, acc = seg(taus)
        self.path_length += float(np.sum(np.linalg.norm(np.diff(pos, axis=0), axis=1)))
        self.t += duration
        self.p, self.v, self.a = pos[-1], vel[-1], acc[-1]

    def rest(self, duration: float) -> PiecewiseBuilder:
        if not (np.allclose(self.v, 0, atol=1e-9) and np.allclose(self.a, 0, atol=1e-9)):
            raise ValueError("a rest must follow a stop")
        self.v, self.a = np.zeros(3), np.zeros(3)
        self.add_segment(np.vstack([self.p, np.zeros((5, 3))]), duration)
        return self

    def move(self, to: np.ndarray, duration: float, v1: np.ndarray | None = None,
             a1: np.ndarray | None = None) -> PiecewiseBuilder:  # fmt: skip
        zero = np.zeros(3)
        coeffs = quintic(self.p, self.v, self.a, np.asarray(to, float), zero if v1 is None else v1,
                         zero if a1 is None else a1, duration)  # fmt: skip
        self.add_segment(coeffs, duration)
        return self

    def cruise(self, duration: float) -> PiecewiseBuilder:
        """Constant velocity (acceleration must be zero)."""
        coeffs = np.vstack([self.p, self.v, np.zeros((4, 3))])
        self.add_segment(coeffs, duration)
        return self

    def build(self) -> Piecewise:
        return Piecewise(np.array(self._starts), np.stack(self._coeffs))


# --- sinusoids and sums --------------------------------------------------------------------


@dataclass(frozen=True)
class SineFromRest:
    """a = A sin(w (t - t0)) along `direction` for t >= t0, at rest before; exact v and p."""

    amplitude: float  # m/s^2
    freq_hz: float
    t0: float
    direction: tuple[float, float, float]

    def __call__(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        w = 2 * math.pi * self.freq_hz
        tau = np.clip(np.asarray(t, float) - self.t0, 0, None)
        a = self.amplitude * np.sin(w * tau)
        v = self.amplitude / w * (1 - np.cos(w * tau))
        p = self.amplitude / w * (tau - np.sin(w * tau) / w)
        d = np.array(self.direction)
        return p[:, None] * d, v[:, None] * d, a[:, None] * d


@dataclass(frozen=True)
class Sum:
    parts: tuple[Trajectory, ...]

    def __call__(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        outs = [part(t) for part in self.parts]
        return tuple(sum(o[i] for o in outs) for i in range(3))  # type: ignore[return-value]


# --- attitude ------------------------------------------------------------------------------


def _axis_angle(r: np.ndarray) -> tuple[np.ndarray, float]:
    angle = math.acos(max(-1.0, min(1.0, (np.trace(r) - 1) / 2)))
    if angle < 1e-9:
        return np.array([1.0, 0, 0]), 0.0
    if abs(angle - math.pi) < 1e-6:
        # 180 degrees: the axis is the eigenvector of eigenvalue 1
        w, v = np.linalg.eigh((r + np.eye(3)) / 2)
        return v[:, np.argmax(w)], angle
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2 * math.sin(angle))
    return axis, angle


def _rodrigues(axis: np.ndarray, angles: np.ndarray) -> np.ndarray:
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    s, c = np.sin(angles)[:, None, None], np.cos(angles)[:, None, None]
    rotations: np.ndarray = np.eye(3) + s * k + (1 - c) * (k @ k)
    return rotations


@dataclass(frozen=True)
class AttitudeSchedule:
    """Holds rotations `poses[i]` from `holds[i]` on; turns smoothly (min-jerk) to the next."""

    turn_starts: np.ndarray  # (P-1,)
    turn_s: float
    poses: np.ndarray  # (P, 3, 3) world -> board

    def __call__(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, float)
        out = np.empty((len(t), 3, 3))
        out[:] = self.poses[0]
        for i, start in enumerate(self.turn_starts):
            a, b = self.poses[i], self.poses[i + 1]
            axis, angle = _axis_angle(b @ a.T)
            tau = np.clip((t - start) / self.turn_s, 0, 1)
            s = tau**3 * (10 - 15 * tau + 6 * tau**2)
            mask = t >= start
            out[mask] = _rodrigues(axis, angle * s[mask]) @ a
        return out


def _face(up_axis: int, sign: float) -> np.ndarray:
    """World -> board rotation that points board axis `up_axis` (x0 y1 z2) along +-world z."""
    target = np.zeros(3)
    target[up_axis] = sign
    # rotate world z onto `target` in board coordinates: board = R @ world, R @ ez = target
    ez = np.array([0.0, 0, 1])
    axis = np.cross(ez, target)
    if np.linalg.norm(axis) < 1e-9:
        return np.eye(3) if sign > 0 else np.diag([1.0, -1, -1])
    angle = math.acos(float(np.dot(ez, target)))
    rotation: np.ndarray = _rodrigues(axis / np.linalg.norm(axis), np.array([angle]))[0]
    return rotation


TUMBLE_FACES: Final = [(2, 1.0), (2, -1.0), (0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0)]


# --- the catalogue -------------------------------------------------------------------------


def _still(duration: float) -> Piecewise:
    return PiecewiseBuilder().rest(duration).build()


def stop_and_go(seed: int = 0, duration_s: float = 60.0, rest_range_s: tuple[float, float] = (0.6, 2.0)) -> Scenario:
    rng = np.random.default_rng([seed, 0x5706])
    b = PiecewiseBuilder().rest(REST_S)
    while b.t < duration_s - 4.0:
        step = rng.uniform(-0.4, 0.4, 3) * np.array([1.0, 1.0, 0.5])
        b.move(b.p + step, rng.uniform(0.8, 2.0)).rest(rng.uniform(*rest_range_s))
    b.rest(max(0.5, duration_s - b.t))
    return Scenario("stop_and_go", "smooth moves of up to 0.4 m per axis with rests of 0.6..2 s between",
                    b.t, b.build(), path_length_m=b.path_length)  # fmt: skip


def random_smooth(seed: int = 0, duration_s: float = 30.0) -> Scenario:
    rng = np.random.default_rng([seed, 0x2A4D])
    b = PiecewiseBuilder().rest(REST_S)
    while b.t < duration_s - 3.0:
        last = b.t + 3.0 >= duration_s - 3.0
        v1 = None if last else rng.uniform(-0.4, 0.4, 3)
        a1 = None if last else rng.uniform(-1.0, 1.0, 3)
        b.move(b.p + rng.uniform(-0.5, 0.5, 3), rng.uniform(1.0, 2.5), v1, a1)
    b.rest(max(0.5, duration_s - b.t))
    return Scenario("random_smooth", "C2 random quintic trajectory through random waypoints, no rests",
                    b.t, b.build(), path_length_m=b.path_length)  # fmt: skip


def tumble(hold_s: float = 3.0, turn_s: float = 1.5) -> Scenario:
    poses = np.stack([_face(axis, sign) for axis, sign in TUMBLE_FACES])
    starts = REST_S + hold_s + np.arange(len(poses) - 1) * (hold_s + turn_s)
    duration = REST_S + len(poses) * hold_s + (len(poses) - 1) * turn_s + hold_s
    return Scenario("tumble", "six faces (z+, z-, x+, x-, y+, y-) held for 3 s each: six-position calibration",
                    duration, _still(duration), AttitudeSchedule(starts, turn_s, poses))  # fmt: skip


def _paper_const_accel_x(duration: float) -> Scenario:
    b = PiecewiseBuilder().rest(REST_S)
    c = np.vstack([b.p, np.zeros(3), np.array([G0 / 2, 0, 0]), np.zeros((3, 3))])
    b.add_segment(c, duration - REST_S)
    return Scenario("paper_const_accel_x", "the paper's case 1: constant 1 g on x", duration, b.build())


def _paper_const_vel_xy(duration: float) -> Scenario:
    v = np.array([1.0, 1.0, 0.0])
    b = PiecewiseBuilder().rest(REST_S).move(v * 0.5, 1.0, v1=v).cruise(duration - REST_S - 1.0)
    return Scenario("paper_const_vel_xy", "the paper's case 4: 1 m/s on x and y after a 1 s min-jerk ramp",
                    duration, b.build())  # fmt: skip


def paper_sine_xyz(duration: float = REST_S + 10.0, attitude_tilted: bool = True) -> Scenario:
    parts = tuple(SineFromRest(G0, 1.0, REST_S, d) for d in ((1, 0, 0), (0, 1, 0), (0, 0, 1)))
    # gravity split over the three axes (each reads 1/sqrt 3 g at rest) keeps 1 g + gravity +
    # noise inside the +-2.5 g the ADC spans
    attitude = _tilted_attitude if attitude_tilted else None
    return Scenario("paper_sine_xyz", "1 Hz, 1 g sinusoids on x, y and z (the paper's Kalman table)",
                    duration, Sum(parts), attitude)  # fmt: skip


def _tilted_attitude(t: np.ndarray) -> np.ndarray:
    target = np.ones(3) / math.sqrt(3)  # world z expressed in board axes
    ez = np.array([0.0, 0, 1])
    axis = np.cross(ez, target)
    r = _rodrigues(axis / np.linalg.norm(axis), np.array([math.acos(float(target @ ez))]))[0]
    return np.broadcast_to(r, (len(t), 3, 3))


def from_csv(path: pathlib.Path) -> Scenario:
    """A scenario from a CSV: header `t,ax,ay,az` (m/s^2) or `t,px,py,pz` (m), world frame.

    Rows must be ascending in t. Accelerations are integrated (trapezoid), positions
    differentiated (central differences); values between rows are linearly interpolated.
    """
    with path.open(newline="") as fh:
        reader = csv.reader(fh)
        header = [h.strip() for h in next(reader)]
        rows = np.array([[float(x) for x in row] for row in reader if row])
    if header not in (["t", "ax", "ay", "az"], ["t", "px", "py", "pz"]):
        raise ValueError(f"{path}: header must be t,ax,ay,az or t,px,py,pz (got {','.join(header)})")
    t = rows[:, 0]
    if len(t) < 3 or np.any(np.diff(t) <= 0):
        raise ValueError(f"{path}: need at least 3 rows with ascending t")
    if header[1] == "ax":
        acc = rows[:, 1:]
        vel = np.vstack([np.zeros(3), np.cumsum((acc[1:] + acc[:-1]) / 2 * np.diff(t)[:, None], axis=0)])
        pos = np.vstack([np.zeros(3), np.cumsum((vel[1:] + vel[:-1]) / 2 * np.diff(t)[:, None], axis=0)])
    else:
        pos = rows[:, 1:] - rows[0, 1:]
        vel = np.gradient(pos, t, axis=0)
        acc = np.gradient(vel, t, axis=0)
    tab = (t, pos, vel, acc)
    return Scenario(f"file:{path.name}", f"read from {path}", float(t[-1]), _Tabulated(*tab))


@dataclass(frozen=True)
class _Tabulated:
    t: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    acc: np.ndarray

    def __call__(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        def interp(y: np.ndarray) -> np.ndarray:
            return np.stack([np.interp(t, self.t, y[:, i]) for i in range(3)], axis=1)

        return interp(self.pos), interp(self.vel), interp(self.acc)


# --- hand-held motion: tremor, tilt, pauses, slow moves ------------------------------------


@dataclass(frozen=True)
class Tremor:
    """Band-limited acceleration noise with exact p, v, a: per axis a sum of sinusoids at
    random frequencies inside `band_hz` and random phases, scaled to `rms_mps2` per axis. Its
    position and velocity oscillate around zero (a few micrometres and well under 1 mm/s at
    8-12 Hz) and are zero at t = 0, so the truth keeps its rests."""

    freqs_hz: np.ndarray  # (K, 3)
    phases: np.ndarray  # (K, 3)
    amp_mps2: np.ndarray  # (K, 3)

    @classmethod
    def draw(cls, rng: np.random.Generator, rms_mps2: float, band_hz: tuple[float, float],
             components: int = 12) -> Tremor:  # fmt: skip
        freqs = rng.uniform(band_hz[0], band_hz[1], (components, 3))
        # +-90 degrees: every component starts with zero velocity, so the board starts at rest
        # (random signs keep the components from adding up at t = 0)
        phases = rng.choice([-math.pi / 2, math.pi / 2], (components, 3))
        weights = rng.uniform(0.5, 1.0, (components, 3))
        # a sum of sinusoids of amplitudes A_k has mean square sum(A_k^2) / 2
        amp = weights * rms_mps2 * math.sqrt(2) / np.sqrt(np.sum(weights**2, axis=0))
        return cls(freqs, phases, amp)

    def __call__(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        w = 2 * math.pi * self.freqs_hz  # (K, 3)
        arg = w[None] * np.asarray(t, float)[:, None, None] + self.phases[None]  # (N, K, 3)
        a = np.sum(self.amp_mps2 * np.sin(arg), axis=1)
        v = np.sum(-self.amp_mps2 / w * np.cos(arg), axis=1)
        p = np.sum(-self.amp_mps2 / w**2 * (np.sin(arg) - np.sin(self.phases[None])), axis=1)
        return p, v, a


@dataclass(frozen=True)
class TiltSchedule:
    """Holds `poses[i]` between turns; turn i runs from `starts[i]` for `durations[i]`
    (min-jerk in angle, about a fixed axis). Like AttitudeSchedule, with a duration per turn."""

    starts: np.ndarray  # (P-1,)
    durations: np.ndarray  # (P-1,)
    poses: np.ndarray  # (P, 3, 3) world -> board

    def __call__(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, float)
        out = np.empty((len(t), 3, 3))
        out[:] = self.poses[0]
        for i, (start, dur) in enumerate(zip(self.starts, self.durations, strict=True)):
            a, b = self.poses[i], self.poses[i + 1]
            axis, angle = _axis_angle(b @ a.T)
            mask = t >= start
            if not mask.any():
                break
            tau = np.clip((t[mask] - start) / dur, 0, 1)
            s = tau**3 * (10 - 15 * tau + 6 * tau**2)
            out[mask] = _rodrigues(axis, angle * s) @ a
        return out


def _tilt_step(rng: np.random.Generator, pose: np.ndarray, tilt_deg: tuple[float, float]) -> np.ndarray:
    """The pose after a hand tilt of `tilt_deg` about a random horizontal axis; when the board
    is already tilted by more than the range's top, the step turns it back towards level."""
    up = pose @ np.array([0.0, 0.0, 1.0])  # world z in board axes
    current = math.degrees(math.acos(max(-1.0, min(1.0, float(up[2])))))
    angle = math.radians(rng.uniform(*tilt_deg))
    heading = rng.uniform(0, 2 * math.pi)
    axis = np.array([math.cos(heading), math.sin(heading), 0.0])
    if current > tilt_deg[1]:
        # the axis that rotates world z in board axes back towards the board's z
        back = np.cross(up, np.array([0.0, 0.0, 1.0]))
        axis = back / np.linalg.norm(back)
        turned: np.ndarray = _rodrigues(axis, np.array([angle]))[0] @ pose
        return turned
    tilted: np.ndarray = pose @ _rodrigues(axis, np.array([angle]))[0]
    return tilted


def handheld(seed: int = 0, duration_s: float = 60.0, tremor_mg: float = 4.0,
             tremor_band_hz: tuple[float, float] = (8.0, 12.0), tilt_deg: tuple[float, float] = (1.0, 2.0),
             slow_share: float = 0.15) -> Scenario:  # fmt: skip
    """A hand moving a board about: moves of 0.2-1 m in 0.5-2 s (peaking at most at half a g),
    pauses of 0.15-1 s, tremor
    (`tremor_mg` rms per axis in `tremor_band_hz`, from t = 0, the lead rest included: a hand
    holds it), a tilt of `tilt_deg` during every move that stays through the pause after it
    (so the gravity direction seen at each pause changes), and a share `slow_share` of slow moves
    whose acceleration peaks under 0.1 m/s^2."""
    rng = np.random.default_rng([seed, 0x4A4D])
    b = PiecewiseBuilder().rest(REST_S)
    poses = [np.eye(3)]
    starts: list[float] = []
    durations: list[float] = []
    while b.t < duration_s - 3.0:
        direction = rng.normal(0, 1, 3) * np.array([1.0, 1.0, 0.6])
        direction /= np.linalg.norm(direction)
        if rng.uniform() < slow_share:
            # minimum jerk peaks at 5.77 D / T^2: D = 0.2-0.6 m, peak 0.05-0.095 m/s^2
            dist = rng.uniform(0.2, 0.6)
            move_s = math.sqrt(5.7735 * dist / rng.uniform(0.05, 0.095))
        else:
            # a hand's move peaks at half a g or less: a 1 m move takes at least 1.07 s
            dist = rng.uniform(0.2, 1.0)
            move_s = rng.uniform(max(0.5, math.sqrt(5.7735 * dist / HAND_PEAK_MPS2)), 2.0)
        if b.t + move_s > duration_s - 1.0:
            break
        starts.append(b.t)
        durations.append(move_s)
        poses.append(_tilt_step(rng, poses[-1], tilt_deg))
        b.move(b.p + dist * direction, move_s).rest(rng.uniform(0.15, 1.0))
    b.rest(max(0.5, duration_s - b.t))
    parts: tuple[Trajectory, ...] = (b.build(),)
    if tremor_mg > 0:
        parts += (Tremor.draw(rng, tremor_mg * 1e-3 * G0, tremor_band_hz),)
    attitude = TiltSchedule(np.array(starts), np.array(durations), np.stack(poses)) if starts else None
    text = (
        f"hand-held: 0.2-1 m moves in 0.5-2 s, 0.15-1 s pauses, {tremor_mg:g} mg tremor at "
        f"{tremor_band_hz[0]:g}-{tremor_band_hz[1]:g} Hz, {tilt_deg[0]:g}-{tilt_deg[1]:g} deg tilt per move"
    )
    return Scenario("handheld", text, b.t, Sum(parts) if len(parts) > 1 else parts[0], attitude,
                    path_length_m=b.path_length)  # fmt: skip


def slow_moves(seed: int = 0, duration_s: float = 60.0) -> Scenario:
    """Slow moves (0.2-0.6 m, acceleration peaks of 0.04-0.095 m/s^2, so 3.5-9 s each) with
    pauses of 0.5-2 s and an ordinary move now and then; board level, no tremor. The trap: in
    the middle of a slow move the acceleration is below any rest threshold for seconds while
    the board moves at 0.1-0.2 m/s."""
    rng = np.random.default_rng([seed, 0x510E])
    b = PiecewiseBuilder().rest(REST_S)
    while b.t < duration_s - 4.0:
        direction = rng.normal(0, 1, 3) * np.array([1.0, 1.0, 0.5])
        direction /= np.linalg.norm(direction)
        if rng.uniform() < 0.25:
            dist, move_s = rng.uniform(0.2, 0.5), rng.uniform(0.8, 2.0)
        else:
            dist = rng.uniform(0.2, 0.6)
            move_s = math.sqrt(5.7735 * dist / rng.uniform(0.04, 0.095))
        if b.t + move_s > duration_s - 1.0:
            break
        b.move(b.p + dist * direction, move_s).rest(rng.uniform(0.5, 2.0))
    b.rest(max(0.5, duration_s - b.t))
    return Scenario("slow_moves", "slow moves (acceleration peaks under 0.1 m/s^2) with 0.5-2 s pauses",
                    b.t, b.build(), path_length_m=b.path_length)  # fmt: skip


def _handheld_from_params(seed: int, duration: float | None, params: dict[str, str]) -> Scenario:
    """`handheld:tremor_mg=10,band=6-14,tilt=1-2,slow=0.15`: the scenario's knobs by name."""
    kwargs: dict[str, object] = {}
    for key, value in params.items():
        try:
            if key == "tremor_mg":
                kwargs["tremor_mg"] = float(value)
            elif key in ("band", "tilt"):
                lo, hi = (float(x) for x in value.split("-"))
                if not 0 <= lo <= hi:
                    raise ValueError
                kwargs["tremor_band_hz" if key == "band" else "tilt_deg"] = (lo, hi)
            elif key == "slow":
                kwargs["slow_share"] = float(value)
            else:
                raise ValueError(f"unknown parameter {key!r} (tremor_mg, band, tilt, slow)")
        except ValueError as exc:
            raise ValueError(str(exc) or f"{key}={value}: give a number, or LOW-HIGH for band and tilt") from None
    if float(kwargs.get("tremor_mg", 0.0)) < 0:  # type: ignore[arg-type]
        raise ValueError("tremor_mg must be >= 0")
    return handheld(seed, duration or 60.0, **kwargs)  # type: ignore[arg-type]


SCENARIOS: Final[dict[str, tuple[str, Callable[[int, float | None], Scenario]]]] = {
    "stop_and_go": ("moves with rests between (default 60 s)",
                    lambda seed, d: stop_and_go(seed, d or 60.0)),
    "random_smooth": ("random C2 trajectory without rests (default 30 s)",
                      lambda seed, d: random_smooth(seed, d or 30.0)),
    "tumble": ("six-face tumble for calibration (30.5 s)", lambda seed, d: tumble()),
    "still": ("the board at rest (default 30 s)", lambda seed, d: Scenario("still", "at rest", d or 30.0,
                                                                          _still(d or 30.0))),
    "paper_const_accel_x": ("paper case 1: 1 g on x (default 12 s)",
                            lambda seed, d: _paper_const_accel_x(d or REST_S + 10.0)),
    "paper_sine_y": ("paper case 2: 1 Hz, 1 g sinusoid on y (default 12 s)",
                     lambda seed, d: Scenario("paper_sine_y", "1 Hz 1 g on y", d or REST_S + 10.0,
                                              SineFromRest(G0, 1.0, REST_S, (0, 1, 0)))),
    "paper_sine_y_const_z": ("paper case 3: sinusoid on y plus 0.5 g on z (default 12 s)",
                             lambda seed, d: Scenario("paper_sine_y_const_z", "1 Hz 1 g on y, 0.5 g on z",
                                                      d or REST_S + 10.0, Sum((
                                                          SineFromRest(G0, 1.0, REST_S, (0, 1, 0)),
                                                          _const_accel(REST_S, (0, 0, 0.5 * G0)))))),
    "paper_const_vel_xy": ("paper case 4: 1 m/s on x and y (default 12 s)",
                           lambda seed, d: _paper_const_vel_xy(d or REST_S + 10.0)),
    "paper_sine_xyz": ("1 Hz 1 g sinusoids on all axes, board tilted (the Kalman table; default 12 s)",
                       lambda seed, d: paper_sine_xyz(d or REST_S + 10.0)),
    "handheld": ("hand-held moves, short pauses, 4 mg tremor, 1-2 deg tilt per move (default 60 s; "
                 "handheld:tremor_mg=10,band=6-14,tilt=1-2,slow=0.15)",
                 lambda seed, d: handheld(seed, d or 60.0)),
    "slow_moves": ("slow moves peaking under 0.1 m/s^2 with pauses (default 60 s)",
                   lambda seed, d: slow_moves(seed, d or 60.0)),
}  # fmt: skip


def _const_accel(t0: float, acc: tuple[float, float, float]) -> Piecewise:
    a = np.array(acc)
    coeffs = np.stack([np.zeros((6, 3)), np.vstack([np.zeros((2, 3)), a / 2, np.zeros((3, 3))])])
    return Piecewise(np.array([0.0, t0]), coeffs)


def get(name: str, seed: int = 0, duration_s: float | None = None) -> Scenario:
    """A scenario by name, or from a CSV file when `name` is a path ending in .csv."""
    if name.endswith(".csv"):
        return from_csv(pathlib.Path(name))
    base, _, spec = name.partition(":")
    if spec:
        if base != "handheld":
            raise ValueError(f"{base}: only handheld takes parameters")
        params = dict(item.partition("=")[::2] for item in spec.split(",") if item)
        return _handheld_from_params(seed, duration_s, params)
    return SCENARIOS[name][1](seed, duration_s)
