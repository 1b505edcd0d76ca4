"""The smoother's memory and its longest single call.

    .venv/bin/python benchmarks/smoother.py [--samples N] [--period-us P] [--kernel|--python] [--preset NAME]

Feeds one node a long continuous motion (a preset calibration, so no rest is needed first),
then a rest that ends the segment. Prints the traced memory (tracemalloc) after the motion,
the bytes held per stored step, and the longest single `Dispatcher.feed` call, which is how
long the event loop is blocked by this node (the stall the issue measured): in wall time (on a
shared machine, preemption adds milliseconds to any call) and in this thread's CPU time, also
summed over 64 calls in a row (what the service's dispatch loop runs between two looks at its
clock).
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
import tracemalloc
from collections import deque
from typing import Any

from bridge import config as config_mod
from bridge.core.dispatch import Dispatcher
from bridge.pipeline import NodePipeline
from bridge.pipeline.calibration import Calibration
from protocol import Mode, RawSample, Status, StatusFlag

OVERSAMPLE = 8
PRESET = Calibration((512.0,) * 3, (204.8,) * 3, (0.0, 0.0, 1.0), (1e-3,) * 3, OVERSAMPLE, "rest", True, 0.0)  # type: ignore[arg-type]


def moving(seq: int, period_s: float) -> RawSample:
    """0.5 g sine on x at 2 Hz: never at rest."""
    g = 0.5 * math.sin(2 * math.pi * 2.0 * seq * period_s)
    x = round((512 + 204.8 * g) * OVERSAMPLE)
    return RawSample(1, seq & 0xFFFF, x, 512 * OVERSAMPLE, round((512 + 204.8) * OVERSAMPLE))


def resting(seq: int) -> RawSample:
    return RawSample(1, seq & 0xFFFF, 512 * OVERSAMPLE, 512 * OVERSAMPLE, round((512 + 204.8) * OVERSAMPLE))


def run(samples: int, period_us: int, kernel: bool, pipeline: dict[str, Any], trace: bool = True,
        preset: str | None = None) -> dict[str, Any]:  # fmt: skip
    cfg = config_mod.parse({"pipeline": pipeline, "estimator": {} if preset is None else {"preset": preset}})
    disp = Dispatcher(cfg, kernel=kernel)
    disp.add_pipeline(
        NodePipeline(1, config=cfg.pipeline, analog=cfg.analog(1), store=disp.store, preset=PRESET, kernel=kernel)
    )  # calibrated from the start: no rest calibration
    period_s = period_us * 1e-6
    disp.feed(0.0, Status(1, 1, Mode.RAW, OVERSAMPLE, StatusFlag.STREAMING | StatusFlag.CALIBRATED, period_us))
    if trace:
        tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    worst_s, calls, smoothed = 0.0, 0, 0
    window: deque[float] = deque(maxlen=64)  # the service's dispatch loop checks its 2 ms slice every 64 frames
    worst_64_s = worst_cpu_s = 0.0
    seq = 0
    for seq in range(samples):
        disp.feed(seq * period_s, moving(seq, period_s))
    held = tracemalloc.get_traced_memory()[0] - base
    if trace:  # the history's part: what the estimator holds (compiled, its allocations count on node.py's line)
        snap = tracemalloc.take_snapshot().filter_traces([tracemalloc.Filter(True, "*/pipeline/node.py"),
                                                          tracemalloc.Filter(True, "*/pipeline/estimator.py")])  # fmt: skip
        smoother = sum(st.size for st in snap.statistics("filename"))
    pipe = disp.pipelines[1]
    history = pipe.smoother_history
    tracemalloc.reset_peak()
    for seq in range(samples, samples + 20000):  # a rest: the segment ends, the smoother runs
        t0, c0 = time.perf_counter(), time.thread_time()
        out = disp.feed(seq * period_s, resting(seq))
        dt, cpu = time.perf_counter() - t0, time.thread_time() - c0
        calls += 1
        smoothed += sum(1 for e in out if e.kind == "smoothed")
        worst_s, worst_cpu_s = max(worst_s, dt), max(worst_cpu_s, cpu)
        window.append(cpu)
        worst_64_s = max(worst_64_s, sum(window))
    peak = tracemalloc.get_traced_memory()[1] - base
    tracemalloc.stop()
    if not trace:
        held = peak = smoother = 0
    return {"kernel": kernel, "preset": cfg.pipeline.preset, "period_us": period_us, "samples": samples, "history_steps": history,
            "held_MB": round(held / 1e6, 2), "smoother_MB": round(smoother / 1e6, 2),
            "bytes_per_step": round(smoother / max(1, history)),
            "peak_during_rest_MB": round(peak / 1e6, 2), "smoothed": smoothed,
            "longest_feed_ms": round(worst_s * 1e3, 1), "longest_feed_cpu_ms": round(worst_cpu_s * 1e3, 2),
            "longest_64_feeds_cpu_ms": round(worst_64_s * 1e3, 1), "counters": pipe.counters}  # fmt: skip


def steady(period_us: int, kernel: bool, samples: int) -> dict[str, Any]:
    """Traced bytes of one node at rest, from before its first frame (the node is created, calibrates
    at rest for calibration_s, then rests on): everything but the smoother's motion history."""
    with tempfile.TemporaryDirectory() as state_dir:  # the rest calibration is saved there
        return _steady(period_us, kernel, samples, config_mod.parse({"bridge": {"state_dir": state_dir}}))


def _steady(period_us: int, kernel: bool, samples: int, cfg: config_mod.Config) -> dict[str, Any]:
    disp = Dispatcher(cfg, kernel=kernel)
    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    disp.feed(0.0, Status(1, 1, Mode.RAW, OVERSAMPLE, StatusFlag.STREAMING, period_us))
    for seq in range(samples):
        disp.feed(seq * period_us * 1e-6, resting(seq))
    held = tracemalloc.get_traced_memory()[0] - base
    tracemalloc.stop()
    pipe = disp.pipelines[1]
    return {"kernel": pipe.estimator_module.COMPILED, "period_us": period_us, "samples": samples,
            "state": pipe.state, "node_kB": round(held / 1e3, 1)}  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=27000)
    ap.add_argument("--period-us", type=int, default=100)
    ap.add_argument("--python", action="store_true", help="estimator.py interpreted (default: compiled)")
    ap.add_argument("--set", action="append", default=[], help="pipeline key=value (a float)")
    ap.add_argument("--preset", choices=config_mod.PRESETS, help="the [estimator] preset (default: the config's)")
    ap.add_argument(
        "--no-trace", action="store_true", help="time without tracemalloc (its hooks slow every allocation)"
    )
    ap.add_argument("--steady", action="store_true", help="one resting node's memory instead (all but the smoother)")
    args = ap.parse_args()
    if args.steady:
        print(steady(args.period_us, not args.python, args.samples))
        return 0
    pipeline = {k: float(v) for k, v in (s.split("=", 1) for s in args.set)}
    pipeline.setdefault("max_segment_s", 3600.0)  # only the budget caps it (the range's top)
    print(run(args.samples, args.period_us, not args.python, pipeline, trace=not args.no_trace, preset=args.preset))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
