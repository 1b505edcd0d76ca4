"""Per-source fairness: a quiet source's node latency with and without a flooding source.

`.venv/bin/python -m benchmarks.fairness [--flood] [--seconds 35] [--repo DIR] [--runs N]`

The bridge runs with two UART sources over TCP: `quiet`, the simulator's node 1 at 1 kHz in real
time, and `flood`, a stand-in that sends a STATUS for each of ids 2-127 and then their RawSamples
as fast as the link takes them (in a process of its own, so that it costs this process nothing).
A subscriber (paho's thread) stamps each `accelbridge/1/position` on receipt; the latency is the
receipt time minus the estimate's `t`, less its smallest value in the run (the board's clock and
this host's differ by a constant), over the last two thirds of the run (after the calibration).
Prints one JSON line: p50/p99 in ms, the bridge's `input` and `loop` stats and the flood source's
counters (`paused`, `paused_ms`: how often and how long it was not read). `--repo` runs the
bridge from another checkout (an older commit) for a comparison. `--runs N` runs N pairs, without
and with the flood alternately (so both see the same machine), then prints a line of medians.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import signal
import subprocess
import sys
import tempfile
import time
from typing import Any

import numpy as np
import paho.mqtt.client as mqtt

from tests.support import REPO, PrivateBroker, bridge_config, uart_source

FLOOD_SERVER = """
import socket, sys, threading
from protocol import Mode, RawSample, Status, StatusFlag, encode_uart
srv = socket.socket()
srv.bind(("127.0.0.1", 0))
srv.listen()
print(srv.getsockname()[1], flush=True)
def serve(c):
    try:
        if FLOOD:
            c.sendall(b"".join(encode_uart(Status(n, 1, Mode.RAW, 8, StatusFlag(0x0B), 1000)) for n in range(2, 128)))
        seq = 0
        while FLOOD:
            c.sendall(b"".join(encode_uart(RawSample(n, (seq + s) & 0xFFFF, 4096 + s % 3, 4096, 5736))
                               for s in range(8) for n in range(2, 128)))
            seq += 8
        threading.Event().wait()
    except OSError:
        pass
while True:
    threading.Thread(target=serve, args=(srv.accept()[0],), daemon=True).start()
"""


def run(flood: bool, seconds: float, repo: pathlib.Path) -> dict[str, Any]:
    tmp = pathlib.Path(tempfile.mkdtemp())
    broker = PrivateBroker(tmp)
    broker.start()
    server = subprocess.Popen([sys.executable, "-c", f"FLOOD = {flood}\n{FLOOD_SERVER}"], cwd=REPO,
                              stdout=subprocess.PIPE)  # fmt: skip
    sim = subprocess.Popen([sys.executable, "-m", "bridge.cli", "sim", "--transport", "uart-tcp", "--wait-client",
                            "--node", "1", "--realtime", "--duration", str(seconds + 10), "--period-us", "1000"],
                           cwd=repo, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)  # fmt: skip
    bridge = None
    sub = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2)
    try:
        assert server.stdout is not None and sim.stdout is not None
        flood_port = int(server.stdout.readline())
        url = json.loads(sim.stdout.readline())["url"]
        sources = uart_source(url, "quiet") + uart_source(f"socket://127.0.0.1:{flood_port}", "flood")
        cfg = bridge_config(tmp / "bridge.toml", broker.url, sources, mqtt="state_interval_s = 1.0\n")
        latency: list[float] = []
        stats: list[dict[str, Any]] = []

        def on_message(_c: Any, _u: Any, m: mqtt.MQTTMessage) -> None:
            if m.topic == "accelbridge/1/position":
                latency.append(time.time() - json.loads(m.payload)["t"])
            elif m.topic == "accelbridge/bridge/stats":
                stats.append(json.loads(m.payload))

        sub.on_message = on_message
        sub.connect("127.0.0.1", broker.port)
        sub.subscribe("accelbridge/#", 0)
        sub.loop_start()
        bridge = subprocess.Popen([sys.executable, "-m", "bridge.cli", "run", "--config", str(cfg)], cwd=repo,
                                  stderr=subprocess.DEVNULL)  # fmt: skip
        time.sleep(seconds)  # the measurement's length (a benchmark, not a test)
    finally:
        if bridge is not None:
            bridge.send_signal(signal.SIGINT)
            bridge.wait(30)
        sub.loop_stop()
        for proc in (sim, server):
            proc.kill()
            proc.wait()
        broker.stop()
    ms = np.array(latency[len(latency) // 3 :]) * 1e3
    if len(ms):
        ms -= ms.min()
    last = stats[-1] if stats else {}
    p50, p99 = (round(float(np.percentile(ms, q)), 1) if len(ms) else None for q in (50, 99))
    return {"flood": flood, "repo": str(repo), "positions": len(ms), "p50_ms": p50, "p99_ms": p99, "input": last.get("input"),
            "loop": last.get("loop"), "flood_source": last.get("sources", {}).get("flood"),
            "mqtt_buffered": (last.get("mqtt") or {}).get("buffered"), "service": last.get("service")}  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--flood", action="store_true")
    p.add_argument("--seconds", type=float, default=35.0)
    p.add_argument("--repo", type=pathlib.Path, default=REPO)
    p.add_argument("--runs", type=int, default=0, help="pairs of runs without and with the flood, alternated")
    args = p.parse_args()
    if not args.runs:
        print(json.dumps(run(args.flood, args.seconds, args.repo.resolve())), flush=True)
        return
    p99: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(args.runs):
        for flood in (False, True):
            out = run(flood, args.seconds, args.repo.resolve())
            if out["p99_ms"] is not None:  # (no position at all: a machine too loaded to say)
                p99[flood].append(out["p99_ms"])
            print(json.dumps(out), flush=True)
    quiet, flooded = (float(np.median(p99[f])) for f in (False, True))
    print(json.dumps({"repo": str(args.repo.resolve()), "runs": args.runs, "p99_ms_without": p99[False],
                      "p99_ms_with": p99[True], "median_without": quiet, "median_with": flooded,
                      "ratio": round(flooded / quiet, 2)}))  # fmt: skip


if __name__ == "__main__":
    main()
