"""Live, across processes: simulator -> `accelbridge run` with a geodetic frame -> NMEA on TCP ->
a real gpsd -> gpspipe. Its TPV reports agree with the bridge's geodetic topic to the
sentences' resolution, altHAE with alt, and carry gpsd's dead-reckoning status."""

from __future__ import annotations

import asyncio
import json
import pathlib
import signal

import jsonschema
import pytest

from bridge.gps import nmea
from tests.bridge.gps.gpsd import STATUS_DR, gpsd, need_gpsd, tpv_epoch, tpv_reports
from tests.support import (
    REPO,
    PrivateBroker,
    Proc,
    bridge_config,
    bridge_run,
    clean_exit,
    free_port,
    uart_source,
    wait_port,
)

SCHEMA = json.loads((REPO / "bridge" / "geodetic.schema.json").read_text())
LAT, LON, HEIGHT = -33.856784, 151.215297, 25.5  # southern and eastern hemispheres: signs are checked


@pytest.mark.slow
async def test_gpsd_reads_the_bridge_nmea(tmp_path: pathlib.Path, broker: PrivateBroker) -> None:
    need_gpsd()
    sim = Proc("sim", "--realtime", "--duration", "14", "--transport", "uart-tcp", "--node", "3", "--seed", "4",
               stderr=tmp_path / "sim.err")  # fmt: skip
    nmea_port = free_port()
    try:
        ready = sim.event("ready")
        geodetic = (f"[nodes.3.geodetic]\nlat = {LAT}\nlon = {LON}\nheight = {HEIGHT}\nheading_deg = 70.0\n"
                    f'rate_hz = 5.0\ntcp = "127.0.0.1:{nmea_port}"\n')  # fmt: skip
        cfg = bridge_config(tmp_path / "bridge.toml", broker.url, uart_source(ready["url"]), tables=geodetic)
        async with bridge_run(cfg, broker.port, tmp_path / "bridge.err") as (bridge, collector):
            await asyncio.to_thread(wait_port, nmea_port)
            async with gpsd(tmp_path, nmea_port) as gpsd_port:
                tpvs = await tpv_reports(gpsd_port, 25)
            code = bridge.stop(signal.SIGINT)
    finally:
        sim.stop()
    clean_exit(code, tmp_path / "bridge.err")
    assert len(tpvs) == 25, (tmp_path / "gpsd.log").read_text()[-2000:]
    geo = {round(g["t"], 2): g for g in map(json.loads, collector.topic("accelbridge/3/geodetic"))}
    for g in list(geo.values())[::5]:
        jsonschema.validate(g, SCHEMA)
    res = nmea.resolution_deg() / 2 + 5e-10  # the sentence's rounding, then gpsd's 9 printed decimals
    matched = kinds = 0
    seen = set()
    for tpv in tpvs:
        g = geo.get(round(tpv_epoch(tpv), 2))
        if g is None:
            continue
        matched += 1
        seen.add(g["fix"])
        assert abs(tpv["lat"] - g["lat"]) <= res, (tpv, g)
        assert abs(tpv["lon"] - g["lon"]) <= res, (tpv, g)
        assert abs(tpv["altHAE"] - g["alt"]) <= 0.0005 + 5e-5, (tpv, g)  # 3 decimals sent, 4 printed
        assert g["fix"] in ("dead_reckoning", "rest") and tpv.get("status") == STATUS_DR, (tpv, g)
        # gpsd's eph (HDOP x 19 m) is the bridge's 2 h_acc, to HDOP's 2 decimals
        assert abs(tpv["eph"] - 2 * g["h_acc"]) <= 19 * 0.005 + 1e-3, (tpv, g)
        kinds += g["fix"] == "dead_reckoning"
    assert matched >= 20, (matched, sorted(geo)[:5], [t["time"] for t in tpvs[:5]])
    assert kinds > 0, seen  # the walk moves while gpsd listens: dead reckoning, not only rests
    assert LAT - 0.01 < tpvs[-1]["lat"] < LAT + 0.01 and LON - 0.01 < tpvs[-1]["lon"] < LON + 0.01
