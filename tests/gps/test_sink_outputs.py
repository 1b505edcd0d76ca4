"""The sink's outputs in process: NMEA on a pty (read through its linked device) and on a TCP
client, geodetic JSON at rate_hz aligned to whole periods, nothing before the heading is known."""

from __future__ import annotations

import asyncio
import json
import os
import pathlib

import numpy as np
import pynmea2

from bridge import config as config_mod
from bridge.gps.sink import GeodeticSink
from bridge.pipeline import NodePipeline
from bridge.pipeline.calibration import CalibrationStore
from bridge.pipeline.node import FIX_REANCHOR_AFTER
from protocol import Mode, RawSample, Status, StatusFlag
from tests.support import free_port

REST = (8 * 512, 8 * 512, 8 * 717)


def _run(sink: GeodeticSink, pipe: NodePipeline, n: int) -> None:
    pipe.on_message(
        Status(7, 1, Mode.RAW, 8, StatusFlag.CALIBRATED | StatusFlag.STREAMING | StatusFlag.BOOTED, 10000), 0.0
    )
    rng = np.random.default_rng(0)
    for s in range(n):
        noise = rng.integers(-2, 3, 3)
        for est in pipe.on_message(
            RawSample(7, s, *(int(v + d) for v, d in zip(REST, noise, strict=True))), 1e9 + 0.005 + s * 0.01
        ):
            sink(est)


async def test_pty_tcp_and_mqtt_outputs(tmp_path: pathlib.Path) -> None:
    port = free_port()
    link = tmp_path / "nmea7"
    cfg = config_mod.parse({"nodes": {"7": {"geodetic": {"lat": -10.0, "lon": -60.0, "heading_deg": 10.0, "rate_hz": 4,
                                                         "tcp": f"127.0.0.1:{port}", "pty": str(link)}}}})  # fmt: skip
    pipe = NodePipeline(7, config=cfg.pipeline, analog=cfg.analog(7), store=CalibrationStore(None))
    published: list[tuple[str, bytes]] = []
    sink = GeodeticSink(cfg.geodetic, pipelines={7: pipe}, publish=lambda t, p: published.append((t, p)), base="ab")
    await sink.start()
    try:
        assert link.is_symlink()
        fd = os.open(link, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY)
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        async with asyncio.timeout(5):
            while sink.nodes[7].server.clients == 0:  # type: ignore[union-attr]
                await asyncio.sleep(0.01)
        _run(sink, pipe, 300)  # 1 s calibration, then 2 s of estimates at 4 Hz
        tcp = await asyncio.wait_for(reader.readuntil(b"ZDA"), 5)
        tcp += await asyncio.wait_for(reader.readuntil(b"\r\n"), 5)  # the whole ZDA sentence
        pty = os.read(fd, 65536)
        os.close(fd)
        writer.close()
    finally:
        await sink.close()
    assert not link.exists()
    geo = [json.loads(p) for t, p in published if t == "ab/7/geodetic"]
    assert 7 <= len(geo) <= 9
    steps = np.diff([g["t"] for g in geo])
    # the first epoch is the first estimate's, then one per period of estimate time, aligned to whole periods
    assert 0 < steps[0] <= 0.25 + 0.011 and np.allclose(steps[1:], 0.25, atol=0.011)
    assert [t for t, _ in published if t.endswith("/nmea")] and geo[-1]["fix"] == "rest"
    for data in (tcp, pty):
        lines = [ln for ln in data.decode().split("\r\n") if ln.startswith("$")]
        if data is pty:
            lines = lines[:-1] if not data.endswith(b"\r\n") else lines
        msgs = [pynmea2.parse(ln, check=True) for ln in lines]
        gga = next(m for m in msgs if m.sentence_type == "GGA")
        assert abs(gga.latitude + 10.0) < 1e-6 and abs(gga.longitude + 60.0) < 1e-6 and gga.gps_qual == 6


def test_no_output_until_the_heading_is_known() -> None:
    cfg = config_mod.parse({"nodes": {"7": {"geodetic": {"lat": 0.0, "lon": 0.0, "tcp": ""}}}})
    pipe = NodePipeline(7, config=cfg.pipeline, analog=cfg.analog(7), store=CalibrationStore(None))
    published: list[tuple[str, bytes]] = []
    sink = GeodeticSink(cfg.geodetic, pipelines={7: pipe}, publish=lambda t, p: published.append((t, p)), base="ab")
    _run(sink, pipe, 300)
    assert published == [] and sink.stats()["7"]["epochs_waiting_heading"] >= 1
    assert sink.apply_gps(7, 0.0, 0.0, 0.0, (2.0, 2.0, 4.0)) == "heading_learning"


def test_a_recalibration_keeps_the_node_where_it_was() -> None:
    """After `recalibrate` the filter starts again at zero where the node then is: the geodetic
    output stays there, and fixes keep entering relative to the new origin."""
    from bridge.gps import frames

    cfg = config_mod.parse({"nodes": {"7": {"geodetic": {"lat": 0.0, "lon": 0.0, "heading_deg": 0.0, "tcp": ""}}}})
    pipe = NodePipeline(7, config=cfg.pipeline, analog=cfg.analog(7), store=CalibrationStore(None))
    published: list[tuple[str, bytes]] = []
    sink = GeodeticSink(cfg.geodetic, pipelines={7: pipe}, publish=lambda t, p: published.append((t, p)), base="ab")
    lat, lon, alt = frames.Origin(0.0, 0.0, 0.0).to_geodetic(np.array([0.0, 5.0, 0.0]))
    pipe.on_message(
        Status(7, 1, Mode.RAW, 8, StatusFlag.CALIBRATED | StatusFlag.STREAMING | StatusFlag.BOOTED, 10000), 0.0
    )
    rng = np.random.default_rng(0)
    outcomes: list[str] = []
    for s in range(900):
        if s == 500:
            pipe.recalibrate()
        noise = rng.integers(-2, 3, 3)
        for est in pipe.on_message(
            RawSample(7, s, *(int(v + d) for v, d in zip(REST, noise, strict=True))), 1e9 + s * 0.01
        ):
            sink(est)
        if 200 <= s < 480 and s % 20 == 0:  # 5 m from the configured origin: re-anchored, then agreeing
            outcomes.append(sink.apply_gps(7, lat, lon, alt, (1e-4, 1e-4, 1e-4)))
    refused = FIX_REANCHOR_AFTER - 1
    assert outcomes[:refused] == ["refused_innovation"] * refused and set(outcomes[refused:]) == {"applied"}
    geo = [json.loads(p) for t, p in published if t == "ab/7/geodetic"]
    before = [g for g in geo if g["t"] < 1e9 + 5.0]
    after = [g for g in geo if g["t"] > 1e9 + 6.5]
    assert before and after and sink.stats()["7"]["origin_moves"] == 1
    assert abs(before[-1]["enu"][1] - 5.0) < 0.05
    assert abs(after[-1]["enu"][1] - 5.0) < 0.05, after[-1]  # not back at the configured origin
    assert sink.apply_gps(7, lat, lon, alt, (1e-4, 1e-4, 1e-4)) == "applied"
