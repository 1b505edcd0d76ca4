"""Sequence-number bookkeeping for one node's u16 `seq` (gaps, duplicates, reorders, restarts).

This module does no I/O.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Final

SEQ_MODULO: Final = 1 << 16
#: A seq this far behind the last one is a late (reordered) frame; further back is a restart.
REORDER_WINDOW: Final = 16


class SeqEvent(enum.Enum):
    FIRST = "first"
    NEXT = "next"
    GAP = "gap"  # some samples never arrived; `missing` says how many
    DUPLICATE = "duplicate"
    LATE = "late"  # older than the last one seen, within REORDER_WINDOW
    RESTART = "restart"  # jumped far back: the node rebooted or reset its counter


@dataclass(slots=True)
class SeqTracker:
    last: int | None = None
    gaps: int = 0
    missing: int = 0
    duplicates: int = 0
    late: int = 0
    restarts: int = 0
    _last_missing: int = field(default=0, repr=False)

    def observe(self, seq: int) -> SeqEvent:
        """Classify `seq` against the previous one and update the counters."""
        last = self.last
        if last is None:
            self.last = seq
            return SeqEvent.FIRST
        delta = (seq - last) % SEQ_MODULO
        if delta == 1:
            self.last = seq
            return SeqEvent.NEXT
        if delta == 0:
            self.duplicates += 1
            return SeqEvent.DUPLICATE
        if delta >= SEQ_MODULO - REORDER_WINDOW:
            self.late += 1
            return SeqEvent.LATE
        if delta < SEQ_MODULO // 2:
            self.gaps += 1
            self.missing += delta - 1
            self._last_missing = delta - 1
            self.last = seq
            return SeqEvent.GAP
        self.restarts += 1
        self.last = seq
        return SeqEvent.RESTART

    @property
    def last_missing(self) -> int:
        """How many samples the most recent GAP skipped."""
        return self._last_missing

    def continues(self, seq: int) -> bool:
        """`seq` goes on from the last one (at most REORDER_WINDOW on) and is not a counter that
        restarted at 0: what a reboot's first sample cannot look like."""
        last = self.last
        return last is not None and 1 <= (seq - last) % SEQ_MODULO <= REORDER_WINDOW <= seq

    def resume(self, seq: int, missing: int) -> None:
        """`seq` after a gap of `missing` samples that the caller counted by other means (an
        outage that hid whole wraps of the counter: no delta of seq alone can say it)."""
        self.gaps += 1
        self.missing += missing
        self._last_missing = missing
        self.last = seq

    def reset(self) -> None:
        self.last = None
