"""`sim --precompute`: the boards simulated before the run, then sent in real time from one
pre-rendered byte string (a load generator that costs a few % of a core, for the benchmarks).

Read across processes with python-can's own socketcand interface: the frames are the ones the
same boards send when simulated as they go, in order, each stamped now with the live run's spacing.
"""

from __future__ import annotations

import argparse
import asyncio
import pathlib
import time
from typing import Any

import can

from device_sim import cli as sim_cli
from device_sim.runner import run_boards
from device_sim.transports import Frame, Link, SocketcandServer, socketcand_frame
from protocol import encode_can
from tests.support import Proc, free_port

ARGS = ("--period-us", "1000", "--duration", "1", "--node", "4", "--node", "5")


class _Kept(Link):
    def __init__(self) -> None:
        super().__init__()
        self.frames: list[Frame] = []

    async def start(self) -> dict[str, Any]:
        return {}

    async def send(self, frames: list[Frame]) -> None:
        self.frames += frames


def _as_they_go() -> list[Frame]:
    """The frames of the same boards simulated batch by batch (the runner's own loop)."""
    parser = argparse.ArgumentParser()
    sim_cli.add_parser(parser.add_subparsers())
    boards = sim_cli.build_boards(parser.parse_args(["sim", *ARGS]))
    link = _Kept()
    asyncio.run(run_boards(boards, link, duration_s=1.0, realtime=False, epoch=0.0))
    return link.frames


def test_precomputed_frames_are_the_boards_frames_stamped_now(tmp_path: pathlib.Path) -> None:
    expected = _as_they_go()
    port = free_port()
    sim = Proc("sim", "--precompute", "--transport", "socketcand", "--port", str(port), "--wait-client", *ARGS,
               stderr=tmp_path / "sim.err")  # fmt: skip
    got: list[can.Message] = []
    try:
        assert sim.event("ready", 60)["precomputed"] == len(expected)
        before = time.time()
        bus = can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="vcan0")
        try:
            deadline = time.monotonic() + 30
            while len(got) < len(expected) and time.monotonic() < deadline:
                msg = bus.recv(0.5)
                if msg is not None:
                    got.append(msg)
        finally:
            bus.shutdown()
        done = sim.event("done", 30)
    finally:
        sim.stop()
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [encode_can(m) for _, m in expected]
    assert sum(done["frames"].values()) == len(expected)
    assert before - 1.0 <= got[0].timestamp <= time.time()  # stamped from the start of the send
    spacing = [m.timestamp - got[0].timestamp - (t - expected[0][0]) for m, (t, _) in zip(got, expected, strict=True)]
    assert max(map(abs, spacing)) <= 2e-6  # the live run's spacing, to the stamp's microsecond


def test_a_restamped_rendering_is_each_frame_formatted_at_that_epoch() -> None:
    frames = _as_they_go()
    rendered = SocketcandServer("127.0.0.1", 0).render(frames)
    assert rendered is not None
    for epoch in (1766000000.0000004, 1766000123.9999996):  # (microseconds that round up, and carry)
        rendered.restamp(epoch)
        want = "".join(socketcand_frame(epoch + t - frames[0][0], *encode_can(m)) for t, m in frames).encode()
        assert bytes(rendered.blob) == want
    j = rendered.upto(0.5)
    assert frames[j - 1][0] - frames[0][0] <= 0.5 < frames[j][0] - frames[0][0]
    assert bytes(rendered.span(0, j)) + bytes(rendered.span(j, len(frames))) == want
