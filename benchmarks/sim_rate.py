"""The device simulator's CPU per frame: boards at a rate through the runner's loop, each batch
rendered as socketcand text (what `sim --transport socketcand` writes) and thrown away. The
figure says how much of a core `--node` x `--period-us` needs in real time.

    python -m benchmarks.sim_rate [--boards 16] [--rate-hz 1000] [--seconds 5]
"""

from __future__ import annotations

import argparse
import asyncio
import json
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


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--boards", type=int, default=16)
    p.add_argument("--rate-hz", type=float, default=1000.0)
    p.add_argument("--seconds", type=float, default=5.0)
    a = p.parse_args()
    print(json.dumps(run(a.boards, a.rate_hz, a.seconds)))


if __name__ == "__main__":
    main()
