"""Scenarios for GPS work: a stop-and-go walk in the horizontal plane, and a tunnel.

The walk: legs of 3-8 m (1.2-1.6 m/s on average, minimum-jerk, so each starts and stops
smoothly; peaks 1.9 times that) in random horizontal directions, with pauses of 1-4 s
between, after the leading rest. Legs are short on purpose: an accelerometer cannot tell
cruising from resting, and a long leg's slow middle (acceleration near zero for a third of a
second) is taken for a rest by the rest detector, whose zero-velocity update then stops the
estimate dead, and the error grows by metres a leg. The board is carried without turning (a
cart, a trolley): its attitude stays level and its heading fixed, as the bridge's estimator
assumes (it does not track rotation).

The tunnel is the same walk with GPS lost for 10, 30 and 60 s (`TUNNEL_OUTAGES`, board time),
with GPS back in between: `accelbridge sim --gps 5 --scenario tunnel` applies them unless
--gps-outage is given. (`python -m bridge.evaluation.gps` runs each outage on its own walk.)
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np

from . import scenarios
from .scenarios import REST_S, PiecewiseBuilder, Scenario

TUNNEL_OUTAGES: Final = ((25.0, 10.0), (50.0, 30.0), (95.0, 60.0))
TUNNEL_S: Final = 160.0
WALK_S: Final = 120.0


def walk(seed: int = 0, duration_s: float = WALK_S, pause_s: tuple[float, float] = (1.0, 4.0)) -> Scenario:
    rng = np.random.default_rng([seed, 1515])
    b = PiecewiseBuilder().rest(REST_S)
    while b.t < duration_s - 1.0:
        length = rng.uniform(3.0, 8.0)
        angle = rng.uniform(0, 2 * math.pi)
        speed = rng.uniform(1.2, 1.6)
        move_s = min(length / speed, max(0.5, duration_s - b.t))
        length = min(length, speed * move_s)  # the last leg is cut short, not hurried
        b.move(b.p + length * np.array([math.cos(angle), math.sin(angle), 0.0]), move_s)
        if b.t < duration_s:
            b.rest(min(rng.uniform(*pause_s), max(0.1, duration_s - b.t)))
    return Scenario("walk", "stop-and-go walk, level, with pauses", duration_s, b.build(), path_length_m=b.path_length)


def tunnel(seed: int = 0, duration_s: float | None = None) -> Scenario:
    sc = walk(seed, duration_s or TUNNEL_S)
    return Scenario("tunnel", "the walk through a tunnel (GPS lost 10, 30, 60 s: use TUNNEL_OUTAGES)",
                    sc.duration_s, sc.trajectory, path_length_m=sc.path_length_m)  # fmt: skip


def register() -> None:
    """Add the walk and the tunnel to the simulator's scenario table (`accelbridge sim --list`)."""
    scenarios.SCENARIOS.setdefault("walk", ("stop-and-go walk for GPS work, level (default 120 s)",
                                            lambda seed, d: walk(seed, d or WALK_S)))  # fmt: skip
    scenarios.SCENARIOS.setdefault("tunnel", ("the walk; with --gps, GPS is lost at 25 s for 10 s, at 50 s for 30 s "
                                              "and at 95 s for 60 s (default 160 s)",
                                              lambda seed, d: tunnel(seed, d)))  # fmt: skip
