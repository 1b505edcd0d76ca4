"""Capped exponential backoff with full jitter, for reconnecting sources and the broker."""

from __future__ import annotations

import random
from typing import Final

BACKOFF_INITIAL_S: Final = 0.25
BACKOFF_MAX_S: Final = 10.0
BACKOFF_FACTOR: Final = 2.0


class Backoff:
    def __init__(self, initial_s: float = BACKOFF_INITIAL_S, max_s: float = BACKOFF_MAX_S,
                 factor: float = BACKOFF_FACTOR, rng: random.Random | None = None) -> None:  # fmt: skip
        self.initial_s, self.max_s, self.factor = initial_s, max_s, factor
        self._rng = rng or random.Random()
        self._ceiling = initial_s

    def next_delay(self) -> float:
        """Uniform in [ceiling/2, ceiling]; the ceiling doubles up to max_s."""
        delay = self._rng.uniform(self._ceiling / 2, self._ceiling)
        self._ceiling = min(self.max_s, self._ceiling * self.factor)
        return delay

    def reset(self) -> None:
        self._ceiling = self.initial_s
