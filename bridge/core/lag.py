"""How late the event loop runs, and a clock that leaves out the time it was held.

One task asks to wake every LAG_TICK_S and measures how much later than asked it woke: whatever
held the loop (a slow pipeline step, a long garbage collection, a blocking call in a sink) shows
here, whichever task did it. The lag is exported (stats, metrics) as a histogram, its maximum and
the total time the loop was held.

`service_time()` is the loop's clock minus that held time, including the part not yet measured
(the monitor is late right now). Silences measured on it are the sources' silences, not ours: a
node the service could not read for 5 s because one step of another node took 5 s is not declared
offline for it.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from typing import Any, Final

from ..sinks.mqtt import Histogram

LAG_TICK_S: Final = 0.05
#: upper bounds (s) of the lag histogram: a healthy loop lands in the first two
LAG_BUCKETS_S: Final = (0.001, 0.005, 0.02, 0.1, 0.5, 2.0, 10.0)


class LoopLag:
    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._due = clock() + LAG_TICK_S
        self.held_s = 0.0  # total lag measured so far
        self.max_s = 0.0
        self.histogram = Histogram(LAG_BUCKETS_S)

    def behind(self, now: float) -> float:
        """How late the monitor is at `now`: time the loop is being held, not yet counted."""
        return max(0.0, now - self._due)

    def service_time(self, now: float) -> float:
        """`now` (on the clock this monitor runs on) minus all the time the loop was held."""
        return now - self.held_s - self.behind(now)

    def tick(self, now: float) -> None:
        lag = self.behind(now)
        self.held_s += lag
        self.max_s = max(self.max_s, lag)
        self.histogram.observe(lag)
        self._due = now + LAG_TICK_S

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        self._clock = loop.time
        self.tick(loop.time())  # starts measuring from here (the time before the run is not the loop's)
        self.held_s = self.max_s = 0.0
        self.histogram = Histogram(LAG_BUCKETS_S)
        while True:
            await asyncio.sleep(max(0.0, self._due - loop.time()))
            self.tick(loop.time())

    def stats(self) -> dict[str, Any]:
        """For `bridge/stats`: p50/p99 as histogram upper bounds (ms), the worst, the total held."""
        out: dict[str, Any] = {"held_s": round(self.held_s, 3), "max_ms": round(self.max_s * 1e3, 1)}
        if self.histogram.count:
            for q in (0.5, 0.99):
                bound = self.histogram.quantile(q)
                out[f"p{int(q * 100)}_ms"] = None if bound is None or bound == float("inf") else bound * 1e3
        return out
