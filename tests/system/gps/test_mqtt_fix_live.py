"""Live: geodetic GPS fixes on `<base>/<node>/fix` enter the running bridge's filter; refusals
are counted; the geodetic topic says "gps" while they are used."""

from __future__ import annotations

import asyncio
import json
import pathlib
import signal

import aiomqtt
import numpy as np
import pytest

from bridge.gps import frames
from tests.support import PrivateBroker, Proc, bridge_config, bridge_run, clean_exit, uart_source

ORIGIN = (46.0, 7.0, 1500.0)


@pytest.mark.slow
async def test_mqtt_geodetic_fixes_enter_the_filter(tmp_path: pathlib.Path, broker: PrivateBroker) -> None:
    sim = Proc("sim", "--realtime", "--duration", "12", "--transport", "uart-tcp", "--node", "3", "--scenario",
               "still", stderr=tmp_path / "sim.err")  # fmt: skip
    try:
        ready = sim.event("ready")
        tables = (f"[commands]\nfixes = true\nrate_per_s = 50.0\nburst = 50\n"
                  f"[nodes.3.geodetic]\nlat = {ORIGIN[0]}\nlon = {ORIGIN[1]}\nheight = {ORIGIN[2]}\n"
                  f'heading_deg = 0.0\nrate_hz = 5.0\ntcp = ""\n')  # fmt: skip
        cfg = bridge_config(tmp_path / "bridge.toml", broker.url, uart_source(ready["url"]), tables=tables)
        target = np.array([0.0, 2.0, 0.0])  # 2 m north of the origin
        lat, lon, alt = frames.Origin(*ORIGIN).to_geodetic(target)
        good = json.dumps({"lat": lat, "lon": lon, "alt": alt, "h_acc": 1e-4, "v_acc": 1e-4}).encode()
        async with bridge_run(cfg, broker.port, tmp_path / "bridge.err") as (bridge, collector):
            async with aiomqtt.Client("127.0.0.1", broker.port) as client:
                async with asyncio.timeout(30):
                    while not any(json.loads(p)["fix"] == "rest" for p in collector.topic("accelbridge/3/geodetic")):
                        await asyncio.sleep(0.1)
                await client.publish("accelbridge/3/fix", b'{"lat": 95, "lon": 0, "h_acc": 1}', qos=1)
                await client.publish("accelbridge/4/fix", good, qos=1)  # node 4 has no geodetic frame
                async with asyncio.timeout(30):
                    while True:
                        await client.publish("accelbridge/3/fix", good, qos=1)
                        geo = [json.loads(p) for p in collector.topic("accelbridge/3/geodetic")]
                        if geo and geo[-1]["fix"] == "gps" and abs(geo[-1]["enu"][1] - 2.0) < 0.05:
                            break
                        await asyncio.sleep(0.2)
            code = bridge.stop(signal.SIGINT)
    finally:
        sim.stop()
    stats = clean_exit(code, tmp_path / "bridge.err")
    service = stats["service"]
    assert service["gps_fixes_applied"] >= 1
    assert service["gps_fixes_refused_bad_value"] == 1 and service["gps_fixes_refused_no_geodetic_frame"] == 1
    assert stats["geodetic"]["3"]["gps_fix_applied"] == service["gps_fixes_applied"]
    last = json.loads(collector.topic("accelbridge/3/geodetic")[-1])
    assert abs(last["lat"] - lat) < 1e-6 and abs(last["lon"] - lon) < 1e-6
