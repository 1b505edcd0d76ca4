"""benchmarks/web_page.py's reading of a Chromium trace: the renderer main thread's CPU per frame."""

from __future__ import annotations

from typing import Any

import pytest

from benchmarks.web_page import frame_costs


def _x(name: str, ts: float, tdur: float, tid: int = 1, pid: int = 7) -> dict[str, Any]:
    return {"ph": "X", "name": name, "ts": ts, "dur": tdur * 3, "tdur": tdur, "pid": pid, "tid": tid}


def test_cpu_per_frame_is_the_thread_time_of_the_tasks_between_two_frames() -> None:
    meta = [{"ph": "M", "name": "thread_name", "pid": 7, "tid": 1, "args": {"name": "CrRendererMain"}},
            {"ph": "M", "name": "thread_name", "pid": 7, "tid": 2, "args": {"name": "Compositor"}}]  # fmt: skip
    events = [
        _x("FireAnimationFrame", 0, 100),
        _x("ThreadControllerImpl::RunTask", 0, 1000),  # frame 1: 1 ms + 2 ms (wall time is thrice: ignored)
        _x("ThreadControllerImpl::RunTask", 5000, 2000),
        _x("Layout", 5100, 500),
        _x("FireAnimationFrame", 16_667, 100),
        _x("ThreadControllerImpl::RunTask", 16_667, 4000),  # frame 2: 4 ms
        _x("ThreadControllerImpl::RunTask", 20_000, 9000, tid=2),  # another thread: not the page's main
        _x("FireAnimationFrame", 33_333, 100),
        _x("ThreadControllerImpl::RunTask", 40_000, 7000),  # after the last frame began: not a whole frame
    ]
    costs = frame_costs({"traceEvents": meta + events})
    assert costs["traced_frames"] == 2
    assert costs["main_cpu_p50_ms"] == pytest.approx(3.5)
    assert costs["main_cpu_p95_ms"] == pytest.approx(3.95)
    assert costs["layout_ms_per_frame"] == pytest.approx(0.25)
    assert costs["traced_fps"] == pytest.approx(60.0, abs=0.1)
    assert costs["traced_chromium_cpu_pct"] == round(100 * (1000 + 2000 + 4000 + 9000) / 33_333)  # every thread


def test_a_trace_without_the_page_gives_nothing() -> None:
    assert frame_costs({"traceEvents": []}) == {}
