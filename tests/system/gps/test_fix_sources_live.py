"""Live: the simulator's GPS receiver (NMEA over TCP) feeds the bridge's filter directly
(`fixes = "nmea:tcp://..."`) and through a real gpsd (`fixes = "gpsd:..."`)."""

from __future__ import annotations

import asyncio
import contextlib
import json
import pathlib
import signal

import numpy as np
import pytest

from bridge.gps import frames
from tests.bridge.gps.gpsd import gpsd, need_gpsd, tpv_epoch, tpv_reports
from tests.support import (
    Collector,
    PrivateBroker,
    Proc,
    bridge_config,
    bridge_run,
    clean_exit,
    free_port,
    read_truth,
    uart_source,
    until,
)

ORIGIN = (60.1699, 24.9384, 30.0)
HEADING = 35.0


@pytest.mark.slow
@pytest.mark.parametrize("via", ["nmea", "gpsd", "pty"])
async def test_gps_fixes_from_a_receiver_enter_the_filter(tmp_path: pathlib.Path, broker: PrivateBroker,
                                                          via: str) -> None:  # fmt: skip
    if via in ("gpsd", "nmea"):  # the nmea run has a gpsd read the bridge's own NMEA out
        need_gpsd()
    nmea_out = free_port() if via == "nmea" else 0
    gps_port = free_port()
    # the walk starts when the bridge connects (its rest calibration is the walk's); a pty has to be
    # named in the bridge's config before that, so the pty run holds still from the start instead
    start = ["--scenario", "still", "--gps-pty"] if via == "pty" else ["--scenario", "walk", "--wait-client"]
    sim = Proc("sim", "--realtime", "--duration", "14", "--transport", "uart-tcp", "--node", "3", *start,
               "--truth", str(tmp_path / "truth.csv"), "--gps", "5", "--gps-port", str(gps_port),
               "--gps-origin", ",".join(map(str, ORIGIN)), "--gps-heading", str(HEADING), stderr=tmp_path / "sim.err")  # fmt: skip
    gpsd_port = free_port() if via == "gpsd" else gps_port
    try:
        ready = sim.event("ready")
        device = sim.event("gps_ready")["gps_device"] if via == "pty" else ""
        source = {"gpsd": f"gpsd:127.0.0.1:{gpsd_port}", "nmea": f"nmea:tcp://127.0.0.1:{gps_port}",
                  "pty": f"nmea:{device}@9600"}[via]  # fmt: skip
        tables = (f"[nodes.3.geodetic]\nlat = {ORIGIN[0]}\nlon = {ORIGIN[1]}\nheight = {ORIGIN[2]}\n"
                  f'heading_deg = {HEADING}\nrate_hz = 5.0\ntcp = "{f"127.0.0.1:{nmea_out}" if nmea_out else ""}"\n'
                  f'fixes = "{source}"\n')  # fmt: skip
        cfg = bridge_config(tmp_path / "bridge.toml", broker.url, uart_source(ready["url"]), tables=tables,
                            mqtt="state_interval_s = 0.5")  # fmt: skip
        async with bridge_run(cfg, broker.port, tmp_path / "bridge.err") as (bridge, collector):
            # the bridge retries its fix source (backoff) until the receiver, or gpsd, is there
            if via != "pty":
                assert (await asyncio.to_thread(sim.event, "gps_ready"))["gps_port"] == gps_port
            tpvs: list[dict] = []
            async with gpsd(tmp_path, gps_port, port=gpsd_port) if via == "gpsd" else contextlib.nullcontext():
                # conditions, not counts of time: 15 fixes applied (the bridge's stats say so) and
                # 15 epochs published while they were used
                await until(lambda: _applied(collector) >= 15 and _gps_epochs(collector) >= 15, 40, "15 fixes used")
                if nmea_out:
                    (tmp_path / "out").mkdir()
                    async with gpsd(tmp_path / "out", nmea_out) as out_port:
                        tpvs = await tpv_reports(out_port, 10)
                    # every epoch gpsd reported is published on the geodetic topic too: wait for
                    # the broker to deliver the last ones before the bridge stops
                    await until(lambda: all(round(tpv_epoch(t), 2) in _epochs(collector) for t in tpvs), 20,
                                "the geodetic epochs of gpsd's reports")  # fmt: skip
                code = bridge.stop(signal.SIGINT)
    finally:
        sim.stop()
    stats = clean_exit(code, tmp_path / "bridge.err")["geodetic"]["3"]
    assert stats["gps_fix_applied"] >= 15 and stats["fix_source"]["fixes_applied"] == stats["gps_fix_applied"]
    truth = read_truth(tmp_path / "truth.csv")
    r = frames.board_to_enu((0.0, 0.0, 1.0), HEADING)  # the walk is level
    geo = [json.loads(p) for p in collector.topic("accelbridge/3/geodetic")]
    errs = [np.hypot(*(np.array(g["enu"]) - r @ truth[3, g["seq"]])[:2]) for g in geo if g["fix"] == "gps"]
    assert np.median(errs) < 3.0, errs  # within the receiver's noise (2.5 m CEP) of the truth: the right place
    if nmea_out:  # while fixes are used, gpsd reads a GPS fix (quality 1): no dead-reckoning status
        by_t = {round(g["t"], 2): g for g in geo}
        matched = [(t, by_t[round(tpv_epoch(t), 2)]) for t in tpvs]
        assert len(matched) == len(tpvs) == 10 and any(g["fix"] == "gps" for _, g in matched), matched
        # (a fix more than 2 s late on a loaded machine makes an epoch dead reckoning: gpsd says so too)
        assert all((t.get("status", 1) == 1) == (g["fix"] == "gps") for t, g in matched), matched


def _geo(collector: Collector) -> list[dict]:
    return [json.loads(p) for p in collector.topic("accelbridge/3/geodetic")]


def _gps_epochs(collector: Collector) -> int:
    return sum(g["fix"] == "gps" for g in _geo(collector))


def _epochs(collector: Collector) -> set[float]:
    return {round(g["t"], 2) for g in _geo(collector)}


def _applied(collector: Collector) -> int:
    stats = collector.topic("accelbridge/bridge/stats")
    return int(json.loads(stats[-1]).get("geodetic", {}).get("3", {}).get("gps_fix_applied", 0)) if stats else 0
