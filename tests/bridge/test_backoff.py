"""Backoff: capped exponential with full jitter, between reconnect attempts (bridge/backoff.py)."""

from __future__ import annotations

import random

from bridge.backoff import BACKOFF_INITIAL_S, BACKOFF_MAX_S, Backoff


def test_delays_double_within_jitter_up_to_the_cap() -> None:
    backoff = Backoff(rng=random.Random(1))
    ceiling = BACKOFF_INITIAL_S
    for _ in range(20):
        delay = backoff.next_delay()
        assert ceiling / 2 <= delay <= ceiling  # jittered in [ceiling/2, ceiling]
        ceiling = min(BACKOFF_MAX_S, ceiling * 2)
    assert ceiling == BACKOFF_MAX_S  # (20 doublings reach the cap)
    late = [backoff.next_delay() for _ in range(200)]
    assert max(late) <= BACKOFF_MAX_S and min(late) >= BACKOFF_MAX_S / 2
    assert len(set(late)) > 150  # jittered: reconnecting clients do not march in step


def test_reset_starts_again_from_the_initial_delay() -> None:
    backoff = Backoff(initial_s=1.0, max_s=8.0, rng=random.Random(2))
    for _ in range(10):
        backoff.next_delay()
    backoff.reset()
    assert 0.5 <= backoff.next_delay() <= 1.0
    assert 1.0 <= backoff.next_delay() <= 2.0


def test_two_seeds_spread_apart() -> None:
    a = [Backoff(rng=random.Random(s)).next_delay() for s in range(50)]
    assert len(set(a)) == 50 and min(a) >= BACKOFF_INITIAL_S / 2 and max(a) <= BACKOFF_INITIAL_S
