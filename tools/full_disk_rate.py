"""Estimates/s at a subscriber over 10 s while the recording is on a full 256 kB tmpfs (root only).

    .venv/bin/python tools/full_disk_rate.py can .log     # or: uart .asc, can .blf, ...

Prints one JSON line: the rate, whether the bridge still ran after 10 s, and how often its source
connected (a source torn down by recording errors reconnects again and again).
"""

from __future__ import annotations

import asyncio
import json
import pathlib
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

from tests.support import Collector, PrivateBroker, Proc, bridge_config, socketcand_source, uart_source
from tests.system.test_persistence import fill

WINDOW_S = 10.0


async def measure(link: str, suffix: str) -> dict[str, object]:
    tmp = pathlib.Path(tempfile.mkdtemp())
    disk = tmp / "disk"
    disk.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(disk)], check=True)
    broker = PrivateBroker(tmp)
    try:
        fill(disk)
        broker.start()
        sim = Proc("sim", "--transport", "socketcand" if link == "can" else "uart-tcp", "--wait-client",
                   "--node", "9", "--realtime", "--duration", "40")  # fmt: skip
        ready = sim.event("ready")
        source = socketcand_source(ready["port"], ready["channel"]) if link == "can" else uart_source(ready["url"])
        cfg = bridge_config(tmp / "bridge.toml", broker.url, source, mqtt="publish_rate_hz = 1000.0\n",
                            tables=f'[record]\npath = "{disk}/rec/bridge{suffix}"\n')  # fmt: skip
        collector, subscribed = Collector(), asyncio.Event()
        task = asyncio.create_task(collector.run(broker.port, subscribed))
        await subscribed.wait()
        bridge = Proc("run", "--config", str(cfg), stderr=tmp / "bridge.err")
        while not collector.estimates() and bridge.proc.poll() is None:
            await asyncio.sleep(0.05)
        start = len(collector.estimates())
        t0 = time.monotonic()
        await asyncio.sleep(WINDOW_S)
        rate = (len(collector.estimates()) - start) / (time.monotonic() - t0)
        alive = bridge.proc.poll() is None
        bridge.stop()
        sim.stop()
        task.cancel()
        err = (tmp / "bridge.err").read_text()
        return {"link": link, "suffix": suffix, "estimates_per_s": round(rate, 1), "alive_after_10s": alive,
                "source_connects": err.count(": connected (")}  # fmt: skip
    finally:
        broker.stop()
        subprocess.run(["umount", "-l", str(disk)], check=False)


if __name__ == "__main__":
    print(json.dumps(asyncio.run(measure(sys.argv[1], sys.argv[2]))))
