"""The device simulator's CPU per frame: boards at a rate through the runner's loop, each batch
rendered as socketcand text (what `sim --transport socketcand` writes) and thrown away. The
figure says how much of a core `--node` x `--period-us` needs in real time.

    python -m benchmarks.sim_rate [--boards 16] [--rate-hz 1000] [--seconds 5]
    python -m benchmarks.sim_rate --served [--rounds 3] [--boards 16] [--rate-hz 1000] [--seconds 8]

`--served`: the load generator as the benchmarks run it, `sim --transport socketcand --realtime`
live and with `--precompute`, in turn, each with one client in a thread here that reads every
byte: the simulator process's CPU seconds per wall second over `--seconds`, the frames/s the
client received (of `--boards` x `--rate-hz` due) and the batches the server dropped.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import pathlib
import signal
import socket
import tempfile
import threading
import time
from typing import Any

from device_sim import scenarios
from device_sim.board import SimBoard, Timing
from device_sim.runner import run_boards
from device_sim.sensor import profile
from device_sim.transports import Frame, Link, socketcand_frame
from protocol import Mode, encode_can


class _Rendered(Link):
    def __init__(self) -> None:
        super().__init__()
        self.frames = 0
        self.bytes = 0

    async def start(self) -> dict[str, Any]:
        return {}

    async def send(self, frames: list[Frame]) -> None:
        self.bytes += len("".join(socketcand_frame(t, *encode_can(m)) for t, m in frames).encode("ascii"))
        self.frames += len(frames)


def run(boards: int, rate_hz: float, seconds: float) -> dict[str, Any]:
    sims = [SimBoard(node=n, scenario=scenarios.get("stop_and_go", seed=n, duration_s=seconds + 1),
                     sensor=profile("datasheet"), timing=Timing(round(1e6 / rate_hz), 8), mode=Mode.RAW)
            for n in range(1, boards + 1)]  # fmt: skip
    link = _Rendered()
    cpu0 = time.process_time()
    asyncio.run(run_boards(sims, link, duration_s=seconds, realtime=False))
    cpu = time.process_time() - cpu0
    frames_per_cpu_s = link.frames / cpu
    return {"boards": boards, "rate_hz": rate_hz, "frames": link.frames, "cpu_s": round(cpu, 2),
            "frames_per_cpu_s": round(frames_per_cpu_s),
            "core_share_in_real_time": round(boards * rate_hz / frames_per_cpu_s, 3)}  # fmt: skip


def _cpu_s(pid: int) -> float:
    fields = pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / 100.0  # utime + stime, clock ticks of 10 ms


class _Drain(threading.Thread):
    """A socketcand client that does the handshake and counts the frames it reads."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        self.sock = socket.create_connection(("127.0.0.1", port))
        self.frames = 0

    def run(self) -> None:
        s = self.sock
        for send in (None, b"< open vcan0 >", b"< rawmode >"):
            if send:
                s.sendall(send)
            while b">" not in s.recv(256):
                pass
        while data := s.recv(1 << 16):
            self.frames += data.count(b"< frame ")


def served(boards: int, rate_hz: float, seconds: float, precomputed: bool) -> dict[str, Any]:
    from tests.support import Proc, free_port

    with tempfile.TemporaryDirectory() as tmp:
        sim = Proc("sim", "--transport", "socketcand", "--port", str(free_port()), "--wait-client", "--realtime",
                   "--period-us", str(round(1e6 / rate_hz)), "--duration", str(seconds + 4),
                   *(["--precompute"] if precomputed else []),
                   *[a for n in range(1, boards + 1) for a in ("--node", str(n))],
                   stderr=pathlib.Path(tmp) / "sim.err")  # fmt: skip
        try:
            drain = _Drain(sim.event("ready", 300)["port"])
            drain.start()
            time.sleep(2.0)  # streaming
            c0, n0, w0 = _cpu_s(sim.proc.pid), drain.frames, time.monotonic()
            time.sleep(seconds)
            wall = time.monotonic() - w0
            cpu, n = (_cpu_s(sim.proc.pid) - c0) / wall, (drain.frames - n0) / wall
            sim.stop(signal.SIGINT)
            done = sim.event("done", 30)
        finally:
            sim.stop()
    return {"generator": "precompute" if precomputed else "live", "cpu_of_a_core": round(cpu, 3),
            "frames_per_s": round(n), "due_per_s": round(boards * rate_hz),
            "us_cpu_per_frame": round(cpu * 1e6 / max(n, 1), 2), "behind_s": done.get("behind_s"),
            "dropped_batches": done["counters"].get("tx_dropped_batches", 0)}  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--boards", type=int, default=16)
    p.add_argument("--rate-hz", type=float, default=1000.0)
    p.add_argument("--seconds", type=float, default=None, help="default 5 (8 with --served)")
    p.add_argument("--served", action="store_true", help="the simulator process, live and --precompute")
    p.add_argument("--rounds", type=int, default=3)
    a = p.parse_args()
    if not a.served:
        print(json.dumps(run(a.boards, a.rate_hz, a.seconds or 5.0)))
        return
    for _ in range(a.rounds):
        for precomputed in (False, True):
            print(json.dumps(served(a.boards, a.rate_hz, a.seconds or 8.0, precomputed)), flush=True)


if __name__ == "__main__":
    main()
