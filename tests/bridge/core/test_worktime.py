"""The dispatcher's clock (bridge/core/worktime.py): the loop thread's CPU time outside the
collections of the older generations. Each test compares it with the thread's own CPU clock
over the same stretch, so the machine's load plays no part."""

from __future__ import annotations

import gc
import threading
import time

from bridge.core.worktime import WorkClock


def _spin(cpu_s: float) -> None:
    end = time.thread_time() + cpu_s
    while time.thread_time() < end:
        pass


def test_a_wait_off_the_cpu_is_not_counted_and_work_on_it_is() -> None:
    with WorkClock() as clock:
        start = clock()
        time.sleep(0.1)  # the process descheduled, as far as this thread's clock can tell
        slept = clock() - start
        _spin(0.02)
        worked = clock() - start - slept
    assert slept < 0.01, slept
    assert worked >= 0.02, worked


def test_a_full_collection_is_taken_off_only_while_the_clock_is_entered() -> None:
    ballast = [[i] for i in range(300_000)]  # tracked objects: a full collection has them to scan
    clock = WorkClock()
    cpu = time.thread_time()
    with clock:
        start = clock()
        gc.collect()
        inside = clock() - start
    collect_s = time.thread_time() - cpu
    assert collect_s > 0.002, collect_s  # (else there was nothing to take off)
    assert inside < collect_s / 4, (inside, collect_s)
    assert clock._on_gc not in gc.callbacks  # noqa: SLF001  (exit removes the hook)
    start = clock()
    gc.collect()
    assert clock() - start > 0.002  # no longer taken off
    del ballast


def test_a_collection_in_another_thread_never_sets_the_clock_back() -> None:
    ballast = [[i] for i in range(300_000)]
    with WorkClock() as clock:
        start = clock()
        other = threading.Thread(target=gc.collect)
        other.start()
        other.join()
        assert clock() >= start
    del ballast
