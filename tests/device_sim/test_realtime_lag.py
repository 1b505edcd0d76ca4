"""A simulator slower than real time (a loaded host, a slow link) falls behind in batches of at
most REALTIME_STEP_MAX_S of board time, and says how far behind it got (`behind_s`), rather than
in one batch that grows with the lag: that batch blocked the event loop for seconds, so a second
socketcand client's handshake timed out, and the clients' buffers filled and lost whole batches."""

from __future__ import annotations

import asyncio
from typing import Any

from device_sim import scenarios
from device_sim.board import SimBoard, Timing
from device_sim.runner import REALTIME_STEP_MAX_S, run_boards
from device_sim.sensor import profile
from device_sim.transports import Frame, Link
from protocol import Mode, RawSample

STALL_S = 0.2  # each send takes this long: the simulator cannot keep up with real time


class SlowLink(Link):
    def __init__(self) -> None:
        super().__init__()
        self.batches: list[list[Frame]] = []

    async def start(self) -> dict[str, Any]:
        return {}

    async def send(self, frames: list[Frame]) -> None:
        self.batches.append(frames)
        await asyncio.sleep(STALL_S)


async def test_a_lagging_simulator_sends_bounded_batches_in_order() -> None:
    boards = [SimBoard(node=n, scenario=scenarios.get("still", duration_s=2.0), sensor=profile("datasheet"),
                       timing=Timing(1000, 8), mode=Mode.RAW) for n in (1, 2)]  # fmt: skip
    link = SlowLink()
    ticks = 0

    async def ticker() -> None:  # the event loop stays free between batches
        nonlocal ticks
        while True:
            await asyncio.sleep(0.01)
            ticks += 1

    task = asyncio.create_task(ticker())
    try:
        result = await run_boards(boards, link, duration_s=0.6, realtime=True)
    finally:
        task.cancel()
    spans = [b[-1][0] - b[0][0] for b in link.batches if b]
    assert max(spans) <= REALTIME_STEP_MAX_S + 0.002, spans  # (a period of slack: a sample ends its window)
    assert result.behind_s >= 2 * STALL_S  # it fell behind and says so
    assert ticks >= len(link.batches)
    for node in (1, 2):  # nothing skipped, nothing out of order: the lag only delays
        seqs = [m.seq for b in link.batches for _, m in b if isinstance(m, RawSample) and m.node == node]
        assert seqs == list(range(len(seqs))) and len(seqs) >= 590
