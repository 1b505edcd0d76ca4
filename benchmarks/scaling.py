"""Two bridges sharing one socketcand bus (the simulator), half the boards each with claims,
one private Mosquitto, one subscriber: each bridge's CPU, samples/s and published/s, the
broker's CPU and messages/s, duplicates and loss at the subscriber. Figures for docs/scaling.md.

    python -m benchmarks.scaling [--boards 16] [--rate-hz 1000] [--seconds 10] [--generator live] [--bridges 1]

The load: by default the simulator's boards simulated before the run and sent in real time
(`sim --precompute`: the same frames, a few % of a core to send), so that on a busy machine the
figures are the bridges' and not the simulator's; `--generator live` simulates them as they go. `--bridges 1`: one bridge owns every board.
The subscriber is mosquitto_sub (C), stamping each estimate on arrival: delivered is the share
of the 100 Hz slots (one estimate per node per 10 ms, the default publish rate) of the measured
window that arrived, latency is from the sample's time (its frame's stamp) to that arrival.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import json
import pathlib
import signal
import subprocess
import tempfile
import time
from typing import Any

import numpy as np

from tests.support import PrivateBroker, Proc, bridge_config, free_port, scrape, socketcand_source, until_metrics

FRAMES = 'accelbridge_source_events_total{counter="frames",source="can0"}'  # a bridge's own nodes' frames


def _cpu_s(pid: int) -> float:
    fields = pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / 100.0  # utime + stime, clock ticks of 10 ms


def _received(path: pathlib.Path, t0: float, t1: float) -> dict[str, Any]:
    """mosquitto_sub's `%U %p` lines: duplicates over the run; over [t0, t1] the estimates, the
    100 Hz slots they fill and the latency from each sample's time to its arrival."""
    got: collections.Counter[tuple[int, int]] = collections.Counter()
    slots: dict[int, set[int]] = collections.defaultdict(set)
    lat, n = [], 0
    for line in path.read_text().splitlines():
        stamp, _, payload = line.partition(" ")
        e = json.loads(payload)
        got[e["node"], e["seq"], e["timeline"]] += 1
        if t0 <= e["t"] <= t1:
            slots[e["node"]].add(round(e["t"] * 100))
        if t0 <= float(stamp) <= t1:
            lat.append(float(stamp) - e["t"])
            n += 1
    ms = np.array(lat) * 1e3
    p50, p99 = (round(float(np.percentile(ms, q)), 1) if len(ms) else None for q in (50, 99))
    window = range(round(t0 * 100), round(t1 * 100))
    return {"estimates": n, "received": sum(got.values()), "duplicates": sum(k - 1 for k in got.values()),
            "slots": sum(len(s.intersection(window)) for s in slots.values()), "slots_per_node": len(window),
            "latency_p50_ms": p50, "latency_p99_ms": p99}  # fmt: skip


async def run(boards: int, rate_hz: float, seconds: float, generator: str = "precompute",
              bridges: int = 2) -> dict[str, Any]:  # fmt: skip
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="accelbridge-scaling-"))
    broker = PrivateBroker(tmp)
    broker.start()
    nodes = list(range(1, boards + 1))
    halves = {"a": nodes[: boards // 2], "b": nodes[boards // 2 :]} if bridges == 2 else {"a": nodes}
    sim = Proc("sim", "--transport", "socketcand", "--port", str(free_port()), "--wait-client", "--realtime",
               "--period-us", str(round(1e6 / rate_hz)), "--duration", str(seconds + 15),
               *(["--precompute"] if generator == "precompute" else []),
               *[a for n in nodes for a in ("--node", str(n))], stderr=tmp / "sim.err")  # fmt: skip
    procs: dict[str, Proc] = {}
    metrics = {bid: free_port() for bid in halves}
    received = tmp / "received.txt"
    with received.open("w") as sub_out:
        sub = subprocess.Popen(["mosquitto_sub", "-h", "127.0.0.1", "-p", str(broker.port), "-q", "1",
                                "-t", "accelbridge/+/position", "-F", "%U %p"], stdout=sub_out)  # fmt: skip
    try:
        info = sim.event("ready", 600)  # (--precompute: after simulating the whole run)
        for bid, mine in halves.items():
            (tmp / bid).mkdir()
            cfg = bridge_config(tmp / bid / "bridge.toml", broker.url,
                                socketcand_source(info["port"], info["channel"]) + f"nodes = {mine}\n",
                                bridge=f'id = "{bid}"\nclaims = true\nmetrics_port = {metrics[bid]}\n',
                                mqtt="state_interval_s = 1000.0\n",
                                tables="[pipeline]\nsmoothing = false\n")  # fmt: skip
            procs[bid] = Proc("run", "--config", str(cfg), stderr=tmp / f"{bid}.err")
        await asyncio.sleep(5.0)  # started, calibrated, claimed
        assert broker.proc is not None
        pids = {**{bid: p.proc.pid for bid, p in procs.items()}, "mosquitto": broker.proc.pid, "sim": sim.proc.pid}
        frames0 = {bid: (await until_metrics(port, lambda m: FRAMES in m, 60, f"bridge {bid} receiving"))[FRAMES]
                   for bid, port in metrics.items()}  # fmt: skip
        cpu0, w0, t0 = {k: _cpu_s(p) for k, p in pids.items()}, time.monotonic(), time.time()
        await asyncio.sleep(seconds)
        wall, t1 = time.monotonic() - w0, time.time()
        cpu = {k: (_cpu_s(p) - cpu0[k]) / wall for k, p in pids.items()}
        frames1 = {bid: (await asyncio.to_thread(scrape, port))[FRAMES] for bid, port in metrics.items()}
        await asyncio.sleep(1.0)  # the window's last estimates arrive
        stats = {}
        for bid, p in procs.items():
            for _ in range(10):
                p.proc.send_signal(signal.SIGINT)
                try:
                    p.proc.wait(2.0)
                    break
                except subprocess.TimeoutExpired:
                    pass
            p.stop()
            stats[bid] = json.loads((tmp / f"{bid}.err").read_text().strip().splitlines()[-1])
        sim.stop(signal.SIGINT)
        done = sim.event("done", timeout=10.0)
    finally:
        for p in procs.values():
            p.stop()
        sim.stop()
        sub.terminate()
        sub.wait(10)
        broker.stop()
    got = _received(received, t0, t1)
    out = {"boards": boards, "rate_hz": rate_hz, "generator": generator, "seconds": round(wall, 1),
           "delivered_per_s": round(got["estimates"] / wall),
           "delivered_slots": f"{100 * got['slots'] / (boards * got['slots_per_node']):.1f} %",
           "latency_p50_p99_ms": [got["latency_p50_ms"], got["latency_p99_ms"]],
           "received": got["received"], "duplicates": got["duplicates"], "broker_cpu": round(cpu["mosquitto"], 3), "bridges": {}}  # fmt: skip
    for bid, s in stats.items():
        frames = s["sources"]["can0"].get("frames", 0)
        window = (frames1[bid] - frames0[bid]) / wall  # own frames/s; it reads (and filters) the others too
        out["bridges"][bid] = {"boards": len(halves[bid]), "cpu": round(cpu[bid], 3), "frames": frames,
                               "frames_per_s": round(window),
                               "us_cpu_per_own_frame": round(cpu[bid] * 1e6 / max(window, 1), 1),
                               "published": s["mqtt"].get("published", 0), "dropped": s["mqtt"]["dropped"],
                               "input_dropped": s["input"]["dropped"],
                               "owned": s["mqtt"]["claims"].get("owned", 0),
                               "states": dict(collections.Counter(v["pipeline_state"] for v in s["nodes"].values()))}  # fmt: skip
    out["published"] = sum(b["published"] for b in out["bridges"].values())  # the subscriber's "received" (whole run)
    out["sim"] = {"cpu": round(cpu["sim"], 3), "frames": sum(done["frames"].values()), "seconds": done["seconds"],
                  "behind_s": done.get("behind_s"), **done["counters"]}  # fmt: skip
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--boards", type=int, default=16)
    p.add_argument("--rate-hz", type=float, default=1000.0)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--generator", choices=("precompute", "live"), default="precompute")
    p.add_argument("--bridges", type=int, choices=(1, 2), default=2)
    a = p.parse_args()
    print(json.dumps(asyncio.run(run(a.boards, a.rate_hz, a.seconds, a.generator, a.bridges)), indent=1))


if __name__ == "__main__":
    main()
