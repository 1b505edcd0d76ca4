"""`make bench`: the bridge side by side with the obvious implementation; figures to results.md,
and every number of the run to benchmarks/runs/<UTC time>.csv (README's ranges: benchmarks/summary.py).

    python -m benchmarks.run [--quick] [--skip-e2e]

Sections (none of this is a timed test; the test suite checks correctness, this measures speed):
1. protocol   CAN frames/s through decode_can; UART MB/s through the incremental decoder fed in
              64-byte chunks as a serial port delivers them
2. pipeline   samples/s on one core through the full per-node pipeline (calibration, filter,
              rest detection, bias, smoothing, JSON of every estimate) for 1, 8 and 64 nodes, the
              same with bridge/pipeline/estimator.py run interpreted instead of compiled, and
              the naive baseline in the same run: a filterpy 9-state KalmanFilter predict + update
              per sample and json.dumps per estimate, same model and noise settings
2b. the limit the compiled estimator alone on the pipeline section's samples of one node,
              decoded beforehand into int64 arrays and run by `step_raw_many` in one call (no
              Python per sample but the Estimates it returns), beside the pipeline's own cost
3. scaling    cost per sample from 100 Hz to 10 kHz per node
4. replay     samples/s over a candump log, against python-can's LogReader + the naive filter
5. e2e        simulated boards sent in real time, simulated beforehand (`sim --precompute`,
              socketcand) -> `accelbridge run`
              -> Mosquitto -> subscriber:
              loss, latency p50/p99 from the sample's timestamp, the bridge's CPU share and RSS
8. commands   a command's answer: round trip and the bridge's send -> STATUS (benchmarks/commands.py)
"""

from __future__ import annotations

import argparse
import asyncio
import datetime
import json
import os
import pathlib
import platform
import signal
import subprocess
import sys
import tempfile
import time
import tracemalloc
from typing import Any

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bridge import config as config_mod  # noqa: E402
from bridge.core.dispatch import Dispatcher  # noqa: E402
from bridge.pipeline.calibration import CalibrationStore  # noqa: E402
from bridge.pipeline.units import counts_to_mps2, mean_counts  # noqa: E402
from device_sim import scenarios  # noqa: E402
from device_sim.board import SimBoard, Timing  # noqa: E402
from device_sim.sensor import profile  # noqa: E402
from protocol import RawSample, UartDecoder, decode_can, encode_can, encode_uart  # noqa: E402

from .summary import write_run  # noqa: E402

EPOCH = 1_700_000_000.0


def frames_for(nodes: int, samples_per_node: int, period_us: int = 10000) -> list[tuple[float, Any]]:
    out: list[tuple[float, Any]] = []
    dur = samples_per_node * period_us * 1e-6 + 0.001
    for node in range(1, nodes + 1):
        board = SimBoard(node=node, scenario=scenarios.get("stop_and_go", seed=node, duration_s=dur + 5),
                         sensor=profile("datasheet"), timing=Timing(period_us, 8), seed=0)  # fmt: skip
        out += board.advance(dur)
    out.sort(key=lambda item: item[0])
    return [(EPOCH + t, m) for t, m in out]


def timed(fn: Any, *args: Any) -> float:
    t0 = time.perf_counter()
    fn(*args)
    return time.perf_counter() - t0


# --- 1. protocol ---------------------------------------------------------------------------------


def bench_protocol(n: int) -> list[dict[str, Any]]:
    msgs = [m for _, m in frames_for(4, n // 4 + 10)][:n]
    can_frames = [encode_can(m) for m in msgs]

    def decode_all() -> None:
        for can_id, data in can_frames:
            decode_can(can_id, data)

    t_can = timed(decode_all)
    stream = b"".join(encode_uart(m) for m in msgs)
    chunks = [stream[i : i + 64] for i in range(0, len(stream), 64)]

    def uart_all() -> None:
        dec = UartDecoder()
        for c in chunks:
            dec.feed(c)

    t_uart = timed(uart_all)
    return [
        {"what": "CAN decode", "figure": f"{len(can_frames) / t_can:,.0f} frames/s"},
        {"what": "UART decode (64-byte chunks)",
         "figure": f"{len(stream) / t_uart / 1e6:.2f} MB/s = {len(msgs) / t_uart:,.0f} frames/s"},
    ]  # fmt: skip


# --- 2. pipeline ---------------------------------------------------------------------------------


def run_pipeline(frames: list[tuple[float, Any]], kernel: bool | None = None,
                 pipeline: dict[str, Any] | None = None, preset: str | None = None) -> tuple[float, int, Dispatcher]:  # fmt: skip
    """Seconds to feed `frames` (every estimate serialised), estimates, the Dispatcher; `pipeline`:
    [pipeline] keys over the defaults; `preset`: the [estimator] preset."""
    cfg = config_mod.parse({"pipeline": pipeline or {}, "estimator": {} if preset is None else {"preset": preset}})
    disp = Dispatcher(cfg, store=CalibrationStore(None), kernel=kernel)
    n_est = 0

    def go() -> None:
        nonlocal n_est
        feed = disp.feed
        for t, m in frames:
            for est in feed(t, m):
                est.to_json()
                n_est += 1

    return timed(go), n_est, disp


def naive_inputs(frames: list[tuple[float, Any]], disp: Dispatcher) -> list[tuple[int, float, np.ndarray]]:
    """The same samples as accelerations, with the calibration the pipeline found."""
    out = []
    for t, m in frames:
        if isinstance(m, RawSample):
            cal = disp.pipelines[m.node].calibration
            assert cal is not None
            zero, cpg, gravity = cal.arrays()
            out.append((m.node, t, counts_to_mps2(mean_counts((m.x, m.y, m.z), 8), zero, cpg, gravity)))
    return out


def run_naive(inputs: list[tuple[int, float, np.ndarray]], dt: float) -> float:
    from filterpy.common import Q_continuous_white_noise
    from filterpy.kalman import KalmanFilter
    from scipy.linalg import block_diag

    f1 = np.array([[1.0, dt, dt * dt / 2], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    q = block_diag(*(Q_continuous_white_noise(3, dt, spectral_density=10.0),) * 3)
    h = np.zeros((3, 9))
    h[0, 2] = h[1, 5] = h[2, 8] = 1.0
    filters: dict[int, KalmanFilter] = {}

    def go() -> None:
        for node, t, z in inputs:
            kf = filters.get(node)
            if kf is None:
                kf = filters[node] = KalmanFilter(dim_x=9, dim_z=3)
                kf.F, kf.Q, kf.H, kf.R = block_diag(f1, f1, f1), q, h, np.eye(3) * 1e-4
                kf.P = np.eye(9) * 1e-4
            kf.predict()
            kf.update(z.reshape(3, 1))
            x = kf.x[:, 0]
            json.dumps({"node": node, "t": t, "position": x[0::3].tolist(), "velocity": x[1::3].tolist(),
                        "acceleration": x[2::3].tolist()})  # fmt: skip

    return timed(go)


def bench_pipeline(samples: int) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    rows, scaling = [], []
    for nodes in (1, 8, 64):
        frames = frames_for(nodes, max(300, samples // nodes))
        n = sum(isinstance(m, RawSample) for _, m in frames)
        t, n_est, disp = run_pipeline(frames)
        t_python, _, _ = run_pipeline(frames, kernel=False)  # estimator.py interpreted: where it is not compiled
        t_naive = run_naive(naive_inputs(frames, disp), 0.01)
        tracemalloc.start()
        _, _, disp2 = run_pipeline(frames[: max(1, len(frames) // 4)])
        size = tracemalloc.get_traced_memory()[0]
        tracemalloc.stop()
        del disp2
        rows.append({"nodes": nodes, "samples": n, "bridge samples/s": f"{n / t:,.0f}",
                     "us/sample": f"{t / n * 1e6:.1f}", "Python path us/sample": f"{t_python / n * 1e6:.1f}",
                     "naive samples/s": f"{n / t_naive:,.0f}",
                     "speed-up": f"{t_naive / t:.2f}x", "state kB/node (traced)": f"{size / nodes / 1024:.0f}",
                     "estimates": n_est})  # fmt: skip
    for period_us in (10000, 1000, 100):  # one node, 6 s each: calibration, then stop-and-go motion
        frames = frames_for(1, round(6.0 / (period_us * 1e-6)), period_us)
        n = sum(isinstance(m, RawSample) for _, m in frames)
        t, n_est, _ = run_pipeline(frames)
        scaling.append({"rate per node": f"{1e6 / period_us:,.0f} Hz", "nodes": 1, "samples": n,
                        "us/sample": f"{t / n * 1e6:.1f}", "estimates/sample": f"{n_est / n:.2f}"})  # fmt: skip
    return rows, scaling


# --- 2b. the limit: the estimator alone -------------------------------------------------------


def bench_estimator_alone(samples: int) -> list[dict[str, Any]]:
    """The compiled estimator alone on pre-decoded arrays: what the whole pipeline is held
    against. The node's own FilterParams (its calibration and preset, from a pipeline run over the
    same frames), a fresh estimator, one `step_raw_many` over every sample; best of three."""
    frames = frames_for(1, samples)
    raws = [m for _, m in frames if isinstance(m, RawSample)]
    n = len(raws)
    cols = [np.arange(n, dtype=np.int64)]
    cols += [np.array([getattr(m, a) for m in raws], dtype=np.int64) for a in ("seq", "x", "y", "z")]
    rows = []
    for preset in ("still", "handheld"):
        t_pipe, _, disp = run_pipeline(frames, preset=preset)
        pipe = disp.pipelines[1]
        node_est: Any = pipe._est  # noqa: SLF001  its params and class: the node's own
        assert node_est is not None
        best, n_est = float("inf"), 0
        for _ in range(3):
            est = type(node_est)(node_est.params, node=1, counters=type(pipe.counters)())
            t0 = time.perf_counter()
            out, taken = est.step_raw_many(EPOCH, *cols)
            best = min(best, time.perf_counter() - t0)
            assert taken == n
            n_est = len(out)
        rows.append({"preset": preset, "compiled": pipe.estimator_module.COMPILED, "samples": n,
                     "estimator alone us/sample": f"{best / n * 1e6:.2f}", "estimator alone samples/s": f"{n / best:,.0f}",
                     "pipeline us/sample": f"{t_pipe / n * 1e6:.1f}", "pipeline / alone": f"{t_pipe / best:.1f}x",
                     "estimates": n_est})  # fmt: skip
    return rows


# --- 4. replay -----------------------------------------------------------------------------------


def bench_replay(samples: int, tmp: pathlib.Path) -> list[dict[str, Any]]:
    import can

    log = tmp / "replay.log"
    nodes = 10
    per_node_s = samples / nodes / 1000.0
    t_gen = time.perf_counter()
    subprocess.run([sys.executable, "-m", "bridge.cli", "sim", "--transport", "file", "--out", str(log),
                    "--period-us", "1000", "--duration", f"{per_node_s:.3f}", "--scenario", "stop_and_go",
                    *[a for n in range(1, nodes + 1) for a in ("--node", str(n))]],
                   check=True, capture_output=True, cwd=ROOT)  # fmt: skip
    t_gen = time.perf_counter() - t_gen
    out = tmp / "replay.jsonl"
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "bridge.cli", "replay", str(log), "--out", str(out), "--no-progress"],
                   check=True, capture_output=True, cwd=ROOT)  # fmt: skip
    t_replay = time.perf_counter() - t0
    n = sum(1 for line in log.open() if " 18" in line[:40] or "#" in line)  # RAW_SAMPLE ids 0x181.. (type 3)

    def parse_only() -> int:
        return sum(1 for _ in can.LogReader(str(log)))

    t_parse = timed(parse_only)
    frames = []
    for msg in can.LogReader(str(log)):
        frames.append((msg.timestamp, decode_can(msg.arbitration_id, msg.data)))
    _, _, disp = run_pipeline(frames[:30000])  # long enough for every node's calibration
    inputs = naive_inputs([f for f in frames if f[1].__class__ is RawSample and f[1].node in disp.pipelines
                           and disp.pipelines[f[1].node].calibration is not None], disp)  # fmt: skip
    t_naive = t_parse + run_naive(inputs, 0.001)
    raw = sum(1 for _, m in frames if isinstance(m, RawSample))
    return [{"log": f"{log.stat().st_size / 1e6:.0f} MB candump, {len(frames):,} frames, {raw:,} samples",
             "accelbridge replay": f"{raw / t_replay:,.0f} samples/s ({t_replay:.1f} s, whole process)",
             "LogReader alone": f"{len(frames) / t_parse:,.0f} frames/s",
             "naive (LogReader + filterpy)": f"{len(inputs) / t_naive:,.0f} samples/s",
             "speed-up": f"{(t_naive / len(inputs)) / (t_replay / raw):.2f}x",
             "against LogReader alone": f"{t_parse / t_replay:.2f}x (replay's whole process / LogReader iterating)",
             "generating the log": f"{t_gen:.0f} s", "_n": n}]  # fmt: skip


# --- 5. end to end -------------------------------------------------------------------------------


def _cpu_s(pid: int) -> float:
    fields = pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _thread_cpu_s(pid: int) -> dict[str, float]:
    """CPU seconds of the main thread (the event loop) and of the others together (python-can's
    Notifier, which reads the bus, and the default executor; Python 3.11 names no OS thread)."""
    out: dict[str, float] = {}
    for task in pathlib.Path(f"/proc/{pid}/task").iterdir():
        try:
            fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        key = "event loop" if task.name == str(pid) else "other threads (Notifier)"
        out[key] = out.get(key, 0.0) + (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return out


def _rss_mb(pid: int) -> float:
    for line in pathlib.Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


async def _e2e(nodes: int, period_us: int, seconds: float, tmp: pathlib.Path, *, reader: str = "",
               event_loop: str = "") -> dict[str, Any]:  # fmt: skip
    """`reader` and `event_loop`: the socketcand source's `options.reader` and `bridge.event_loop`
    (the defaults when empty; benchmarks/links.py compares them)."""

    from tests.support import PrivateBroker, Proc, bridge_config, free_port, socketcand_source

    broker = PrivateBroker(tmp)
    broker.start()
    port = free_port()
    # The boards are simulated beforehand and sent in real time, pre-rendered (`--precompute`):
    # simulating 16 boards live costs the simulator a third of a core or more, and on two busy
    # cores it then lags behind its own timestamps, which the latency would count against the
    # bridge. Sending costs it a few % of a core (benchmarks/sim_rate.py --served).
    sim = Proc("sim", "--precompute", "--transport", "socketcand", "--port", str(port), "--wait-client",
               "--realtime", "--period-us", str(period_us), "--duration", str(seconds + 2),
               *[a for n in range(1, nodes + 1) for a in ("--node", str(n))], stderr=tmp / "sim.err")  # fmt: skip
    ready = sim.event("ready", 300)
    cfg = bridge_config(tmp / f"bridge-{nodes}-{period_us}.toml", broker.url,
                        socketcand_source(ready["port"], ready["channel"], reader=reader),
                        bridge=f'event_loop = "{event_loop}"\n' if event_loop else "")  # fmt: skip
    # mosquitto_sub (C) subscribes and stamps each message on arrival: the latency is then the
    # bridge's and the broker's, not also a Python subscriber's
    received = tmp / "received.txt"
    with received.open("w") as sub_out:
        sub = subprocess.Popen(["mosquitto_sub", "-h", "127.0.0.1", "-p", str(broker.port), "-q", "1",
                                "-t", "accelbridge/+/position", "-F", "%U %p"], stdout=sub_out)  # fmt: skip
    await asyncio.sleep(0.5)  # subscribed
    bridge = Proc("run", "--config", str(cfg), stderr=tmp / "bridge.err")
    pid = bridge.proc.pid
    await asyncio.sleep(3.0)  # connect, calibrate
    c0, w0, t0 = _cpu_s(pid), time.monotonic(), time.time()
    th0 = _thread_cpu_s(pid)
    rss0 = _rss_mb(pid)
    await asyncio.sleep(seconds - 4.0)
    cpu = (_cpu_s(pid) - c0) / (time.monotonic() - w0)
    th1 = _thread_cpu_s(pid)
    threads = ", ".join(f"{k} {100 * (v - th0.get(k, 0.0)) / (time.monotonic() - w0):.0f} %"
                        for k, v in sorted(th1.items()))  # fmt: skip
    t1 = time.time()
    rss1 = _rss_mb(pid)
    await asyncio.to_thread(sim.event, "done", 60)
    await asyncio.sleep(1.5)
    bridge.stop(signal.SIGINT)
    sim.stop()
    sub.terminate()
    sub.wait(10)
    broker.stop()
    lat: list[float] = []
    times: dict[int, set[int]] = {}  # sample slots (t / period) received per node
    for line in received.read_text().splitlines():
        stamp, _, payload = line.partition(" ")
        e = json.loads(payload)
        times.setdefault(e["node"], set()).add(round(e["t"] * 100))  # 100 Hz publish slots
        if t0 <= float(stamp) <= t1:  # latency over the steady window
            lat.append(float(stamp) - e["t"])
    steady = np.array(lat)
    stats = json.loads((tmp / "bridge.err").read_text().strip().splitlines()[-1])
    # published at 100 Hz per node (decimated): one estimate per 10 ms slot of the steady window
    window = range(round(t0 * 100), round(t1 * 100))
    got = sum(len(s.intersection(window)) for s in times.values())
    expected = nodes * len(window)
    rate = 1e6 / period_us
    return {"nodes x rate": f"{nodes} x {rate:,.0f} Hz", "samples/s": f"{nodes * rate:,.0f}",
            "published/s": f"{len(steady) / max(1e-9, seconds - 4.0):,.0f}",
            "delivered (of the 100 Hz slots)": f"{100 * got / expected:.1f} %",
            "dropped (input/mqtt)": f"{stats['input']['dropped']}/{stats['mqtt']['dropped']}",
            "bridge p99 ms: sample -> queued / -> acked": "{} / {}".format(
                stats["mqtt"].get("sample_to_queue_ms", {}).get("p99"), stats["mqtt"].get("queue_to_ack_ms", {}).get("p99")),
            "latency p50/p99 ms": f"{np.percentile(steady, 50) * 1e3:.1f}/{np.percentile(steady, 99) * 1e3:.1f}"
            if len(steady) else "-",
            "bridge CPU": f"{cpu * 100:.0f} %", "by thread": threads,
            "RSS MB": f"{rss0:.0f} -> {rss1:.0f}"}  # fmt: skip


def bench_e2e(tmp: pathlib.Path, seconds: float) -> list[dict[str, Any]]:
    rows = []
    for nodes, period_us in ((4, 1000), (16, 1000)):
        d = tmp / f"e2e-{nodes}"
        d.mkdir()
        rows.append(asyncio.run(_e2e(nodes, period_us, seconds, d)))
    return rows


# --- 6. where the time goes ---------------------------------------------------------------------


def _profile(fn: Any, top: int = 12) -> list[dict[str, Any]]:
    import cProfile
    import pstats

    prof = cProfile.Profile()
    prof.enable()
    fn()
    prof.disable()
    stats = pstats.Stats(prof)
    total = sum(v[2] for v in stats.stats.values())  # type: ignore[attr-defined]
    rows = []
    for (file, line, func), (_, calls, tottime, _, _) in sorted(stats.stats.items(),  # type: ignore[attr-defined]
                                                                 key=lambda kv: -kv[1][2])[:top]:  # fmt: skip
        where = f"{pathlib.Path(file).name}:{line}" if line else "(C)"
        rows.append(
            {"function": f"`{func}` {where}", "calls": f"{calls:,}", "own time": f"{100 * tottime / total:.0f} %"}
        )
    return rows


def bench_profiles(tmp: pathlib.Path) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """cProfile's own-time shares (profiler overhead inflates the Python side evenly)."""
    from bridge.core.replay import replay

    frames = frames_for(8, 3000)
    pipeline = _profile(lambda: run_pipeline(frames))
    log = tmp / "profile.log"
    subprocess.run([sys.executable, "-m", "bridge.cli", "sim", "--transport", "file", "--out", str(log),
                    "--period-us", "1000", "--duration", "5", "--node", "1", "--node", "2"],
                   check=True, capture_output=True, cwd=ROOT)  # fmt: skip
    with (tmp / "profile.jsonl").open("wb") as out:
        replaying = _profile(lambda: replay(log, config_mod.parse({}), out))
    return pipeline, replaying


# --- report --------------------------------------------------------------------------------------


def table(rows: list[dict[str, Any]]) -> str:
    if not rows:
        return ""
    cols = [c for c in rows[0] if not c.startswith("_")]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(str(r[c]) for c in cols) + " |" for r in rows]
    return "\n".join(lines)


def _web_page() -> list[dict[str, Any]]:
    """As the machine runs it, and as a desktop does, the browser in the foreground (root only)."""
    from .web_page import measure

    return [asyncio.run(measure(64, 10.0, nice=nice)) for nice in ((0, -10) if os.geteuid() == 0 else (0,))]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller inputs (a minute instead of several)")
    ap.add_argument("--skip-e2e", action="store_true")
    ap.add_argument("--only-e2e", action="store_true", help="just section 5, printed (results.md untouched)")
    ap.add_argument("--skip-web", action="store_true", help="no section 8 (it needs /usr/bin/chromium)")
    ap.add_argument("--only-web", action="store_true", help="just section 8, printed (results.md untouched)")
    args = ap.parse_args()
    if args.only_web:
        print(table(_web_page()))
        return 0
    if args.only_e2e:
        with tempfile.TemporaryDirectory(prefix="accelbridge-bench-") as tmp_s:
            print(table(bench_e2e(pathlib.Path(tmp_s), 14.0)))
        return 0
    scale = 0.1 if args.quick else 1.0
    sections: list[tuple[str, list[dict[str, Any]]]] = []
    with tempfile.TemporaryDirectory(prefix="accelbridge-bench-") as tmp_s:
        tmp = pathlib.Path(tmp_s)
        sections.append(("1. Protocol", bench_protocol(int(200_000 * scale))))
        print(table(sections[-1][1]), flush=True)
        pipe, scaling = bench_pipeline(int(60_000 * scale))
        sections.append(("2. Pipeline (one core, full estimator, JSON per estimate)", pipe))
        print(table(pipe), flush=True)
        sections.append(("2b. The limit: the compiled estimator alone on pre-decoded arrays (one node, step_raw_many, no JSON)",
                         bench_estimator_alone(int(60_000 * scale))))  # fmt: skip
        print(table(sections[-1][1]), flush=True)
        sections.append(("3. Scaling with the rate per node", scaling))
        print(table(scaling), flush=True)
        sections.append(("4. Replay", bench_replay(int(1_000_000 * scale), tmp)))
        print(table(sections[-1][1]), flush=True)
        if not args.skip_e2e:
            sections.append(("5. End to end (simulated boards, precomputed, sent over socketcand -> bridge -> Mosquitto -> subscriber, QoS 1, 100 Hz per node published)",
                             bench_e2e(tmp, 14.0 if not args.quick else 8.0)))  # fmt: skip
            print(table(sections[-1][1]), flush=True)
            from .commands import bench_commands

            sections.append(("8. Command answers (MQTT 5, one at a time, a 100 Hz board over UART/TCP)",
                             bench_commands(tmp, 200 if not args.quick else 40)))  # fmt: skip
            print(table(sections[-1][1]), flush=True)
        pipe_prof, replay_prof = bench_profiles(tmp)
        sections.append(("6. Where the time goes: the pipeline section's loop under cProfile", pipe_prof))
        sections.append(("7. Where the time goes: replay under cProfile", replay_prof))
        print(table(pipe_prof), flush=True)
        if not args.skip_web:
            sections.append(("8. The live page: frame time with 64 nodes (p95 requestAnimationFrame interval, 10 s, headless Chromium --disable-gpu; target p95 < 33 ms), at the machine's niceness and in the foreground (browser_nice -10), and a frame's CPU (renderer main thread from a trace; all of Chromium from /proc)",
                             _web_page()))  # fmt: skip
            print(table(sections[-1][1]), flush=True)
    cpu = next((line.split(":", 1)[1].strip() for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")), platform.processor())  # fmt: skip
    head = (f"# Benchmark results\n\n{datetime.date.today().isoformat()}, {cpu}, {os.cpu_count()} cores, "
            f"Python {platform.python_version()}; `make bench`{' (--quick)' if args.quick else ''}.\n")  # fmt: skip
    body = "\n\n".join(f"## {title}\n\n{table(rows)}" for title, rows in sections)
    (ROOT / "benchmarks" / "results.md").write_text(head + "\n" + body + "\n")
    print(f"wrote {ROOT / 'benchmarks' / 'results.md'}")
    # every run's raw figures, kept: README's ranges come from these (python -m benchmarks.summary)
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H%M%SZ")
    run = ROOT / "benchmarks" / "runs" / f"{stamp}{'-quick' if args.quick else ''}.csv"
    write_run(run, sections)
    print(f"wrote {run} (commit it; python -m benchmarks.summary gives the ranges over all runs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
