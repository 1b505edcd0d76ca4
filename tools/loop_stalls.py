"""Where the event loop's stalls go: run a command under tools/loopstalls/sitecustomize.py, then
summarise what it wrote.

    .venv/bin/python tools/loop_stalls.py run <dir> -- .venv/bin/python -m benchmarks.fairness --flood --seconds 25
    .venv/bin/python tools/loop_stalls.py show <dir> [--stalls MS]

`run` sets STALLPROF=<dir> and puts tools/loopstalls first on PYTHONPATH, so that every Python
process the command starts loads the profiler (see its docstring). `show`, for the bridge's file (the process whose argv has `run`): the histogram of the iterations' work,
the handles that took the most time in all, each stall above `--stalls` ms (seconds from the
first stall, its work, its handle count, the collections in it, its three biggest handles), and
the quantiles of node 1's probes over the last two thirds of the run (the benchmark's window),
and its latency split by stage (simulator, socket, input lane, pipeline, sink queue).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys

import numpy as np


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="what", required=True)
    run = sub.add_parser("run", help="the command after -- with the profiler loaded")
    run.add_argument("dir", type=pathlib.Path)
    run.add_argument("command", nargs=argparse.REMAINDER)
    show = sub.add_parser("show", help="summarise a run's files")
    show.add_argument("dir", type=pathlib.Path)
    show.add_argument("--stalls", type=float, default=120.0)
    args = p.parse_args()
    if args.what == "run":
        command = args.command[1:] if args.command[:1] == ["--"] else args.command
        if not command:
            p.error("run: no command after --")
        args.dir.mkdir(parents=True, exist_ok=True)
        here = pathlib.Path(__file__).resolve().parent / "loopstalls"
        path = os.pathsep.join(filter(None, [str(here), os.environ.get("PYTHONPATH", "")]))
        env = {**os.environ, "STALLPROF": str(args.dir.resolve()), "PYTHONPATH": path}
        sys.exit(subprocess.run(command, env=env, check=False).returncode)
    for path in sorted(args.dir.glob("stalls-*.json")):
        d = json.loads(path.read_text())
        if "run" not in d["argv"]:
            continue
        print(path.name, "iterations by work (upper bound ms: count):",
              {0.5 * 2**b: n for b, n in d["work_hist_0.5ms_x2^b"]})  # fmt: skip
        counts = dict(d["count"])
        for name, total in d["total_s"][:10]:
            print(f"  {total:7.2f} s {counts.get(name, '')!s:>8}  {name[:80]}")
        t0 = d["stalls"][0]["t"] if d["stalls"] else 0.0
        for s in d["stalls"]:
            if s["work_ms"] >= args.stalls:
                big = [(n[:40], round(ms)) for n, ms in s["big_by_name"][:3]]
                print(
                    f"  stall at +{s['t'] - t0:.2f} s: {s['work_ms']} ms, {s['handles']} handles, gc {s['gc']}, {big}"
                )
    for path in sorted(args.dir.glob("probes-*.json")):
        d = json.loads(path.read_text())
        if not d["paho"]:
            continue
        times = [t for t, _ in d["paho"]]
        cut = min(times) + (max(times) - min(times)) / 3
        for key in ("lane", "paho"):
            ms = np.array([x for t, x in d[key] if t >= cut]) * 1e3
            if key == "paho":
                ms -= ms.min()
            q = np.percentile(ms, [50, 90, 99, 100])
            print(f"{path.name} {key}: {len(ms)} p50 {q[0]:.1f} p90 {q[1]:.1f} p99 {q[2]:.1f} max {q[3]:.1f} ms")
        if d.get("stages"):
            _stages(path.name, np.array(d["stages"]), args.dir, d.get("cpu_s"))


def _stages(name: str, rows: np.ndarray, where: pathlib.Path, cpu_s: float | None) -> None:
    """Node 1's latency by stage over the window: the simulator late (its send against board
    time, less the smallest), the socket (send to read), the input lane, the pipeline, the sink's
    queue; and which stage the slowest 1 % spent it in."""
    rows = rows[rows[:, 1].argsort()]
    board, read, fed, queued, written = rows[len(rows) // 3 :].T
    named: list[tuple[str, np.ndarray]] = []
    mid = float(np.median(read))
    for path in where.glob("sends-*.json"):  # the simulator whose sends span this bridge's reads
        sends = np.array(json.loads(path.read_text()))
        if sends[0, 0] <= mid <= sends[-1, 0]:
            sends = sends[sends[:, 1].argsort()]
            sent = sends[np.minimum(np.searchsorted(sends[:, 1], board - 1e-9), len(sends) - 1), 0]
            named += [("simulator", sent - board - (sent - board).min()), ("socket", read - sent)]
    if not named:
        named.append(("up to the read", read - board - (read - board).min()))
    named += [("lane", fed - read), ("pipeline", queued - fed), ("sink queue", written - queued)]
    total = written - board - (written - board).min()
    print(f"{name} stages of {len(total)} positions (ms; bridge CPU {cpu_s or 0:.2f} s):")
    worst = total >= np.percentile(total, 99)
    for label, ms in [*named, ("total", total)]:
        q = np.percentile(ms * 1e3, [50, 90, 99])
        print(
            f"  {label:15} p50 {q[0]:8.1f} p90 {q[1]:8.1f} p99 {q[2]:8.1f}  (slowest 1 %: {ms[worst].mean() * 1e3:.1f})"
        )


if __name__ == "__main__":
    main()
