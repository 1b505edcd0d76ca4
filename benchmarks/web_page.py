"""The live page's frame time with 64 nodes in headless Debian Chromium with --disable-gpu
(Playwright), fed by the real WebSink (bridge/sinks/web.py) with synthetic estimates at 100 Hz per
node (moving in circles, a rest every few seconds). Two figures, because the machine may be loaded:

- the p95 of the requestAnimationFrame interval over `--seconds` (the target: under 33 ms), which
  is wall-clock time and so also measures every other process this machine runs;
- what a frame costs in CPU, which does not depend on the load: the renderer main thread's CPU
  time per frame from a Chromium trace (thread time, p50 and p95 over `--trace-seconds`; tracing
  slows the page a little, so this phase is apart from the first), every Chromium thread's CPU
  share in the traced span, and every Chromium process's CPU time (/proc) divided by the frames
  drawn in the first phase.

    .venv/bin/python -m benchmarks.web_page [--nodes 64] [--seconds 10] [--trace-seconds 5]
        [--assets DIR]   # another copy of bridge/sinks/web_page/ (an A/B of the page alone)
        [--nice N]       # every Chromium thread at this niceness (root for N < 0)

`--nice -10` measures the page as a desktop runs it, the browser in the foreground: on a shared
machine the other work then waits for the page rather than the page for it. Chromium starts its
processes in sessions (autogroups) of their own and sets its threads' priorities itself, so each
thread and each autogroup is reniced once the page has loaded and again after the warm-up. The
figures say the niceness they ran at (`browser_nice`).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import pathlib
import sys
import time
from collections import Counter
from typing import Any

import numpy as np

from bridge.config import WebConfig
from bridge.pipeline.estimate import Estimate, EstimateKind
from bridge.sinks.web import ASSETS, WebSink

CHROMIUM = "/usr/bin/chromium"
RATE_HZ = 100.0
WARMUP_S = 3.0
#: trace categories: top-level tasks with their thread (CPU) time, and the frame and phase events
TRACE_CATEGORIES = ["toplevel", "devtools.timeline"]
#: the renderer main thread's phases reported per frame (Chromium's trace event names)
PHASES = {"script": ("FunctionCall", "EvaluateScript", "v8.callFunction", "TimerFire"),
          "style": ("UpdateLayoutTree",), "layout": ("Layout",), "paint": ("Paint", "PaintImage"),
          "layerize": ("Layerize", "PrePaint")}  # fmt: skip
#: a thread's top-level task, on Chromium's own threads and on its thread pools
TOP_LEVEL = ("ThreadControllerImpl::RunTask", "ThreadPool_RunTask")


async def _feed(sink: WebSink, nodes: int, stop: asyncio.Event) -> None:
    seq = 0
    t0 = time.time()
    while not stop.is_set():
        await asyncio.sleep(1.0 / RATE_HZ)
        seq += 1
        t = t0 + seq / RATE_HZ
        for n in range(1, nodes + 1):
            phase = t * 0.5 + n
            moving = (seq // 300 + n) % 3 != 0
            r = 0.3 + 0.01 * n
            p = (r * math.cos(phase), r * math.sin(phase), 0.1 * math.sin(phase * 0.3)) if moving else (r, 0.0, 0.0)
            v = (-r * 0.5 * math.sin(phase), r * 0.5 * math.cos(phase), 0.0) if moving else (0.0, 0.0, 0.0)
            sd = 0.01 + 0.001 * (seq % 300)
            sink.on_estimate(
                Estimate(n, t, seq, EstimateKind.FILTERED, p, v, (0.0, 0.0, 0.0), (sd, sd, sd), not moving)
            )


def _proc_cpu_s(stat: pathlib.Path) -> float:
    fields = stat.read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _descendants() -> list[int]:
    """Every descendant of this process (the browser, its GPU and renderer processes)."""
    parent: dict[int, int] = {}
    for d in pathlib.Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                parent[int(d.name)] = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
    me, out = os.getpid(), []
    for pid in parent:
        p = pid
        while p in parent and p != me:
            p = parent[p]
        if p == me and pid != me:
            out.append(pid)
    return out


def renice_browser(nice: int) -> None:
    """Every thread of every Chromium process at `nice`, and each process's autogroup: Chromium
    starts its children in sessions of their own and sets its threads' priorities itself."""
    for pid in _descendants():
        try:
            for tid in os.listdir(f"/proc/{pid}/task"):
                os.setpriority(os.PRIO_PROCESS, int(tid), nice)
            pathlib.Path(f"/proc/{pid}/autogroup").write_text(str(nice))
        except (OSError, ValueError):  # gone meanwhile
            continue


def _chromium_cpu_s() -> tuple[float, float]:
    """CPU seconds (user + system) of every descendant of this process (the browser, its GPU and
    renderer processes), and of the renderer's main thread alone (the one renderer here)."""
    total, main = 0.0, 0.0
    for pid in _descendants():
        try:
            total += _proc_cpu_s(pathlib.Path(f"/proc/{pid}/stat"))
            if b"--type=renderer" in pathlib.Path(f"/proc/{pid}/cmdline").read_bytes():
                main = max(main, _proc_cpu_s(pathlib.Path(f"/proc/{pid}/task/{pid}/stat")))
        except (OSError, IndexError, ValueError):  # gone meanwhile
            continue
    return total, main


def frame_costs(trace: dict[str, Any]) -> dict[str, Any]:
    """From a Chromium trace: the renderer main thread's CPU time (thread time) per frame, each
    frame running from one requestAnimationFrame callback (FireAnimationFrame) to the next, and
    its phases' CPU time per frame on average."""
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    mains = {(e["pid"], e["tid"]) for e in events if e.get("ph") == "M" and e.get("name") == "thread_name"
             and e["args"].get("name") == "CrRendererMain"}  # fmt: skip
    busiest = Counter((e["pid"], e["tid"]) for e in events if (e.get("pid"), e.get("tid")) in mains)
    if not busiest:
        return {}
    main = busiest.most_common(1)[0][0]
    on_main = [e for e in events if (e.get("pid"), e.get("tid")) == main and e.get("ph") == "X"]
    frames = sorted(e["ts"] for e in on_main if e["name"] == "FireAnimationFrame")
    tasks = sorted((e["ts"], e.get("tdur", 0)) for e in on_main if e["name"] == "ThreadControllerImpl::RunTask")
    if len(frames) < 3:
        return {}
    per_frame = np.zeros(len(frames) - 1)
    at = np.searchsorted(frames, [ts for ts, _ in tasks], side="right") - 1
    for i, (_, tdur) in zip(at, tasks, strict=True):
        if 0 <= i < len(per_frame):
            per_frame[i] += tdur / 1000.0
    span = (frames[0], frames[-1])
    phases = {}
    for name, kinds in PHASES.items():
        ms = sum(e.get("tdur", 0) for e in on_main if e["name"] in kinds and span[0] <= e["ts"] < span[1]) / 1000.0
        phases[f"{name}_ms_per_frame"] = round(ms / len(per_frame), 2)
    # every thread's top-level tasks in the same span: what all of Chromium asked of the CPU, which
    # beside a low frame rate says the frames waited for the scheduler rather than for work
    busy_us = sum(e.get("tdur", 0) for e in events if e.get("ph") == "X" and e["name"] in TOP_LEVEL
                  and span[0] <= e["ts"] < span[1])  # fmt: skip
    return {"traced_frames": len(per_frame), "traced_fps": round(len(per_frame) / ((span[1] - span[0]) / 1e6), 1),
            "traced_chromium_cpu_pct": round(100 * busy_us / (span[1] - span[0])),
            "main_cpu_p50_ms": round(float(np.percentile(per_frame, 50)), 2),
            "main_cpu_p95_ms": round(float(np.percentile(per_frame, 95)), 2), **phases}  # fmt: skip


def _states(nodes: int) -> dict[int, dict[str, Any]]:
    return {n: {"node": n, "state": "running", "online": True, "calibration": {"source": "rest", "tilt_deg": 1.0},
                "counters": {"samples": 1}, "link": {"source": "bench", "connected": True}} for n in range(1, nodes + 1)}  # fmt: skip


async def measure(nodes: int = 64, seconds: float = 10.0, trace_seconds: float = 5.0,
                  assets: pathlib.Path | None = None, nice: int = 0) -> dict[str, Any]:  # fmt: skip
    from playwright.async_api import async_playwright

    sink = WebSink(WebConfig(enabled=True, port=0), counters=Counter(), states=lambda: _states(nodes),
                   commands_enabled=False)  # fmt: skip
    await sink.start()
    if assets is not None:  # the page from another directory (the server is the same)
        for path, (name, kind) in ASSETS.items():
            sink._assets[path] = ((assets / name).read_bytes(), kind)  # noqa: SLF001 (a benchmark's A/B)
    stop = asyncio.Event()
    tasks = [asyncio.create_task(sink.run()), asyncio.create_task(_feed(sink, nodes, stop))]
    costs: dict[str, Any] = {}
    try:
        async with async_playwright() as p:
            browser = await p.chromium.launch(executable_path=CHROMIUM, args=["--disable-gpu", "--no-sandbox"])
            page = await browser.new_page(viewport={"width": 1400, "height": 900})
            await page.goto(sink.url)
            while await page.locator("section.node").count() < nodes:  # (the page's CSP forbids eval)
                await asyncio.sleep(0.1)
            if nice:
                renice_browser(nice)
            await asyncio.sleep(WARMUP_S)
            if nice:  # and any thread started since
                renice_browser(nice)
            await page.evaluate("() => { for (const k of ['frames', 'work']) window.accelbridge[k].length = 0; }")
            (cpu0, main0), wall0 = _chromium_cpu_s(), time.monotonic()
            await asyncio.sleep(seconds)
            frames = await page.evaluate("() => window.accelbridge.frames.slice()")
            (cpu1, main1), wall = _chromium_cpu_s(), time.monotonic() - wall0
            work = await page.evaluate("() => window.accelbridge.work.slice()")
            if trace_seconds > 0:
                await browser.start_tracing(page=page, categories=TRACE_CATEGORIES)
                await asyncio.sleep(trace_seconds)
                costs = frame_costs(json.loads(await browser.stop_tracing()))
            await browser.close()
    finally:
        stop.set()
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        await sink.close()
    ms = np.array(frames, dtype=float)
    n = max(1, len(ms))
    return {"nodes": nodes, "seconds": seconds, "frames": len(ms), "fps": round(len(ms) / wall, 1),
            "p50_ms": round(float(np.percentile(ms, 50)), 1), "p95_ms": round(float(np.percentile(ms, 95)), 1),
            "max_ms": round(float(ms.max()), 1), "target_p95_ms": 33,
            "page_draw_p95_ms": round(float(np.percentile(work, 95)), 2),
            **costs,
            "main_cpu_ms_per_frame": round(1000 * (main1 - main0) / n, 2),
            "chromium_cpu_ms_per_frame": round(1000 * (cpu1 - cpu0) / n, 2),
            "chromium_cpu_pct": round(100 * (cpu1 - cpu0) / wall), "load_1min": round(os.getloadavg()[0], 1),
            "browser_nice": nice}  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nodes", type=int, default=64)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--trace-seconds", type=float, default=5.0, help="the traced phase (0: none)")
    ap.add_argument("--assets", type=pathlib.Path, help="serve the page from this directory instead")
    ap.add_argument("--nice", type=int, default=0, help="every Chromium thread's niceness (-20..19; root below 0)")
    args = ap.parse_args()
    if args.nodes < 1 or args.seconds <= 0 or args.trace_seconds < 0:
        print("web_page: --nodes must be at least 1, --seconds positive, --trace-seconds not negative",
              file=sys.stderr)  # fmt: skip
        return 2
    if args.assets is not None and not all((args.assets / name).is_file() for name, _ in ASSETS.values()):
        print(f"web_page: {args.assets} lacks one of {', '.join(n for n, _ in ASSETS.values())}", file=sys.stderr)
        return 2
    if not -20 <= args.nice <= 19:
        print("web_page: --nice must be within -20..19", file=sys.stderr)
        return 2
    if args.nice < 0 and os.geteuid() != 0:
        print(f"web_page: --nice {args.nice} needs root", file=sys.stderr)
        return 2
    print(asyncio.run(measure(args.nodes, args.seconds, args.trace_seconds, args.assets, args.nice)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
