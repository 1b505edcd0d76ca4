"""What an input lane owes the dispatcher is counted on this clock: the loop thread's CPU time,
less what the collector took.

The dispatcher (service.py, `_dispatch`) charges each input lane the time its frames took, and
a lane that overran its quantum sits out rounds to pay it back. That time must be the frames'
own work. On the wall clock it is not: when the process is descheduled (other processes on a
busy host) or a collection of the older generations runs during a lane's turn, the wall time of
that turn includes them, and the lane pays for them. A quiet source charged 50 ms for a
deschedule skips 100 rounds, and its frames wait while the flood's reading runs in each round.
This clock leaves both out. The thread's CPU time does not advance while the thread is not
running. Collections of generations 1 and 2 (whose cost grows with the whole heap, not with
what the frames allocated) are timed by a `gc.callbacks` hook and taken off. Young collections
stay in: their cost is that of what was just allocated.

Use it as a context manager around the loop that reads it: the hook is installed on enter and
removed on exit. Collections in other threads (python-can's Notifier, the metrics server) are
not the loop thread's and are not taken off.
"""

from __future__ import annotations

import gc
import threading
import time
from typing import Any


class WorkClock:
    def __init__(self) -> None:
        self._thread = threading.get_ident()
        self._collected_s = 0.0  # the loop thread's CPU time in collections of generations 1 and 2
        self._started: float | None = None

    def __call__(self) -> float:
        return time.thread_time() - self._collected_s

    def _on_gc(self, phase: str, info: dict[str, Any]) -> None:
        if not info["generation"] or threading.get_ident() != self._thread:
            return
        if phase == "start":
            self._started = time.thread_time()
        elif self._started is not None:
            self._collected_s += time.thread_time() - self._started
            self._started = None

    def __enter__(self) -> WorkClock:
        self._thread = threading.get_ident()
        gc.callbacks.append(self._on_gc)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._on_gc in gc.callbacks:
            gc.callbacks.remove(self._on_gc)
