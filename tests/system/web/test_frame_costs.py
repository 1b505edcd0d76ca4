"""benchmarks/web_page.py's reading of a Chromium trace: the renderer main thread's CPU per frame."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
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


CHILD = """
import os, pathlib, subprocess, sys, threading
from benchmarks.web_page import renice_browser
# a stand-in for Chromium: a child in a session (autogroup) of its own, with a second thread
child = subprocess.Popen([sys.executable, "-c", "import threading, time; threading.Thread(target=time.sleep, args=(60,)).start(); time.sleep(60)"],
                         start_new_session=True, stdin=subprocess.DEVNULL)
while len(os.listdir(f"/proc/{child.pid}/task")) < 2:
    pass
try:
    renice_browser(7)
    tasks = os.listdir(f"/proc/{child.pid}/task")
    print(sorted({os.getpriority(os.PRIO_PROCESS, int(t)) for t in tasks}), len(tasks), os.getpriority(os.PRIO_PROCESS, 0))
    print(pathlib.Path(f"/proc/{child.pid}/autogroup").read_text().split()[-1])
finally:
    child.kill()
"""


def test_the_foreground_option_renices_every_thread_and_autogroup_of_the_browser_alone() -> None:
    out = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, timeout=50, check=True,
                         cwd=Path(__file__).resolve().parents[3]).stdout.split("\n")  # fmt: skip
    threads, tasks, own = out[0].rsplit(" ", 2)
    assert (threads, int(tasks)) == ("[7]", 2)  # both threads of the child, not only its main one
    assert own == "0"  # the benchmark itself keeps its niceness
    if Path("/proc/self/autogroup").exists():
        assert out[1] == "7"
